"""What interpolate skips when a scene does not need it: held regions, identical ends, converged starts,
isometric ends; and that skipping changes nothing beyond the solver's tolerance."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import REPO, bbox_diagonal, rigid_align
from test_cli import run

from nric import shapes
from nric.coords import to_nric
from nric.errors import NRICError
from nric.geodesic import interpolate
from nric.region import region_of_change
from nric.topology import Topology


@pytest.fixture(scope="module")
def limb():
    """A long body whose tip bends: most of the surface is bit-for-bit unchanged."""
    V, F = shapes.capsule(16, 90, radius=0.2, length=6.0)
    return V, shapes.bend_limb(V, np.deg2rad(90), joint=5.1, width=0.5), F


@pytest.fixture(scope="module")
def limb_full(limb):
    A, B, F = limb
    return interpolate(A, B, F, 4, skip=False)


def _deviation(result, reference, A):
    return max(np.abs(rigid_align(result.vertices[k], reference.vertices[k]) - reference.vertices[k]).max()
               for k in range(1, len(reference.vertices) - 1)) / bbox_diagonal(A)


def test_region_holds_only_edges_equal_in_both_ends(limb):
    A, B, F = limb
    topo = Topology.from_faces(F)
    zA, zB = to_nric(A, topo), to_nric(B, topo)
    region = region_of_change(topo, zA, zB, rings=0)
    E = topo.n_edges
    difference = np.maximum(np.abs(zA - zB)[:E], np.abs(zA - zB)[E:])
    changed = difference > 1e-9
    # Counted as changed: everything clearly changed, nothing equal to rounding of the NRIC map (~1e-15).
    assert 0 < int(changed.sum()) <= region.n_changed_edges <= int((difference > 1e-15).sum())
    assert np.all(region.free_edges[changed])  # every changed edge is solved for
    # The tip beyond the bend moved rigidly: its NRIC differ by rounding only, and it is held.
    assert np.any((difference > 0) & ~region.free_edges)
    wider = region_of_change(topo, zA, zB, rings=3)
    assert wider.n_free_edges > region.n_free_edges and np.all(wider.free_edges[region.free_edges])
    # The conditions that remain are exactly those of vertices whose ring faces touch a free edge.
    touched = np.unique(topo.faces[wider.free_edges[topo.face_edges].any(1)])
    assert set(wider.constrained_vertices) == set(touched) & set(topo.one_rings.vertices)


def test_a_held_region_solves_the_full_problem_up_to_its_decay(limb, limb_full):
    A, B, F = limb
    region = interpolate(A, B, F, 4, skip_rings=24)
    assert region.success and limb_full.success, (region.message, limb_full.message)
    assert region.settings["region"]["held"] and region.settings["region"]["n_free_edges"] < 0.5 * 4272
    # The difference decays with the buffer's width (about exponentially); 24 rings on this small scene:
    assert 0 <= region.path_energy - limb_full.path_energy <= 1e-8 * limb_full.path_energy
    assert _deviation(region, limb_full, A) <= 1e-5
    assert region.max_integrability_violation <= 1e-9
    # The default buffer would free most of this small mesh: it then solves the full problem.
    default = interpolate(A, B, F, 4)
    assert "held" not in default.settings["region"]
    assert default.path_energy == pytest.approx(limb_full.path_energy, rel=1e-12)


def test_fixed_buffer_and_skip_tol_trade_accuracy(limb, limb_full):
    A, B, F = limb
    narrow = interpolate(A, B, F, 4, skip_rings=2)
    assert narrow.success and narrow.settings["region"]["n_free_edges"] < narrow.settings["region"]["n_edges"]
    excess = (narrow.path_energy - limb_full.path_energy) / limb_full.path_energy
    assert 0 <= excess <= 1e-3  # a held region can only raise the minimum, a little
    assert interpolate(A, B, F, 4, skip_rings=2, skip_tol=1e-3).success
    with pytest.raises(NRICError, match="skip_tol must be a finite number"):
        interpolate(A, B, F, 4, skip_tol=-1.0)


def test_ends_with_the_same_nric_need_no_solve():
    V, F = shapes.icosphere(2)
    rotation = np.linalg.qr(np.random.default_rng(0).standard_normal((3, 3)))[0]
    rotation *= np.sign(np.linalg.det(rotation))
    moved = V @ rotation.T + 2.0
    for B in (V, moved):
        res = interpolate(V, B, F, 4)
        assert res.success and res.iterations == 0 and "nothing to solve" in res.message
        assert res.path_energy == pytest.approx(0.0, abs=1e-12)
        assert np.array_equal(res.vertices[-1], B)


def test_a_converged_path_restarts_in_at_most_one_iteration():
    A, F = shapes.grid(8, 8)
    A, B = shapes.roll(A, 0.2, axis=0), shapes.roll(A, 0.2, axis=1)
    cold = interpolate(A, B, F, 6)
    warm = interpolate(A, B, F, 6, start=cold.vertices)
    assert cold.iterations >= 3 and warm.iterations <= 1 and warm.success
    assert warm.path_energy == pytest.approx(cold.path_energy, rel=1e-10)
    with pytest.raises(NRICError, match="start: expected"):
        interpolate(A, B, F, 6, start=cold.vertices[:-1])


def test_isometric_geodesic_holds_every_length():
    V, F = shapes.grid(8, 5, diagonal="regular")
    A, B = shapes.fold(V, np.deg2rad(70)), shapes.fold(V, np.deg2rad(-50))  # folds are exact isometries
    topo = Topology.from_faces(F)
    iso = interpolate(A, B, F, 4, isometric=True)
    assert iso.success, iso.message
    E = topo.n_edges
    lengths = to_nric(iso.vertices, topo)[:, :E]
    np.testing.assert_allclose(lengths, np.broadcast_to(to_nric(A, topo)[:E], lengths.shape), rtol=1e-12)
    free = interpolate(A, B, F, 4)
    assert free.path_energy <= iso.path_energy * (1 + 1e-12)  # holding lengths can only cost energy
    with pytest.raises(NRICError, match="isometric=True needs ends with equal edge lengths"):
        interpolate(A, shapes.twist(B, 0.3), F, 4, isometric=True)


def test_cli_skip_options(tmp_path, capsys):
    plate = REPO / "data" / "plate"
    a, b = plate / "plate_rolledA.ply", plate / "plate_rolledB.ply"
    out = tmp_path / "first"
    assert run(capsys, "interpolate", a, b, "-K", 4, "--out", out, "--full")[0] == 0
    code, _, err = run(capsys, "interpolate", a, b, "-K", 4, "--out", tmp_path / "again", "--start-from", out)
    assert code == 0, err
    import json

    report = json.loads((tmp_path / "again" / "report.json").read_text())
    assert report["iterations"] <= 1 and report["settings"]["start"] == "frames"
    code, _, err = run(capsys, "interpolate", a, b, "-K", 3, "--out", tmp_path / "x", "--start-from", out)
    assert code == 2 and "expected 4 frames" in err
    code, _, err = run(capsys, "interpolate", a, b, "-K", 4, "--out", tmp_path / "y", "--isometric")
    assert code == 2 and "--isometric needs ends with equal edge lengths" in err


def test_edge_cases_of_skipping_found_in_review(tmp_path):
    V, F = shapes.grid(6, 6)
    A = shapes.roll(V, 0.2)
    noisy = np.stack([A] + [A + 0.05 * np.random.default_rng(k).standard_normal(A.shape) for k in (1, 2)] + [A])
    # Equal ends: a given start path is not the answer, the common shape is.
    res = interpolate(A, A.copy(), F, 3, start=noisy)
    assert res.success and res.path_energy == pytest.approx(0.0, abs=1e-12)
    # Every edge within a huge skip_tol: said as such, not as "the same NRIC".
    B = shapes.fold(V, 0.3, at=0.5)
    loose = interpolate(A, B, F, 3, skip_tol=10.0)
    assert "agrees within skip_tol=10" in loose.message
    # The isometric geodesic is refused where the refinement in positions would change lengths.
    keep = np.ones(len(F), bool)
    keep[20] = False  # a hole: an annulus
    Fa = F[keep]
    used = np.unique(Fa)
    remap = np.full(len(V), -1)
    remap[used] = np.arange(len(used))
    Va, Fa = V[used], remap[Fa]
    with pytest.raises(NRICError, match="isometric=True needs a simply connected mesh"):
        interpolate(Va, shapes.fold(Va, 0.5), Fa, 3, isometric=True)
    # A huge buffer stops growing once the region covers the mesh.
    topo = Topology.from_faces(F)
    region = region_of_change(topo, to_nric(A, topo), to_nric(B, topo), rings=10**9)
    assert region.n_free_edges == topo.n_edges
    with pytest.raises(NRICError, match="rings must be an integer"):
        region_of_change(topo, to_nric(A, topo), to_nric(B, topo), rings="x")
    with pytest.raises(NRICError, match="bending_weight must be a number"):
        interpolate(A, B, F, 3, bending_weight=True)
