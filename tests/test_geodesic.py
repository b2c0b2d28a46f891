"""Time-discrete geodesics: reference numbers, NRIC vs nodal, baselines, outputs and errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import bbox_diagonal, load_shared, procedural_meshes

from nric import shapes
from nric.errors import ConvergenceWarning, MeshValidationError, TopologyMismatchError
from nric.geodesic import interpolate, path_energy, start_path
from nric.coords import to_nric
from nric.topology import Topology

# Converged path energy of the paper's C++ reference implementation (NRIC.md §6), plate121 rolled A -> B.
PLATE121_REFERENCE_ENERGY = 0.2718129


@pytest.fixture(scope="module")
def plate():
    """The project's own rolled plates (data/plate): for tests that only need a small pair."""
    from conftest import REPO

    from nric.io import load_mesh

    A, F = load_mesh(REPO / "data" / "plate" / "plate_rolledA.ply")
    B, _ = load_mesh(REPO / "data" / "plate" / "plate_rolledB.ply")
    return A, B, F


@pytest.fixture(scope="module")
def plate121():
    A, F = load_shared("plate/plate121_rolledA.ply")
    B, _ = load_shared("plate/plate121_rolledB.ply")
    return A, B, F


@pytest.mark.parametrize("solver", ["kkt", "augmented-lagrangian"])
def test_plate121_matches_reference_energy(plate121, solver):
    A, B, F = plate121
    res = interpolate(A, B, F, 14, solver=solver, bending_weight=1e-3, mu=1.0, lam=1.0)
    assert res.success, res.message
    assert abs(res.path_energy - PLATE121_REFERENCE_ENERGY) / PLATE121_REFERENCE_ENERGY <= 1e-6
    assert res.max_integrability_violation <= 1e-9
    assert res.step_energies.max() / res.step_energies.min() <= 1.01
    # What is reported is what the written frames give.
    E, w = path_energy(res.vertices, Topology.from_faces(F))
    assert E == pytest.approx(res.path_energy, rel=1e-12)
    np.testing.assert_allclose(w, res.step_energies, rtol=1e-12)
    # every iteration factorises, or reuses the factorisation before it (a chord step of kkt_newton)
    assert res.n_factorizations + res.report()["n_chord_steps"] >= res.iterations >= 1


def test_plate121_solvers_agree_from_every_start(plate121):
    A, B, F = plate121
    energies = [interpolate(A, B, F, 14, start=s).path_energy for s in ("linear", "half", "least-squares")]
    assert np.ptp(energies) <= 1e-9 * energies[0]


def test_kkt_needs_fewer_factorizations_than_augmented_lagrangian(plate121):
    A, B, F = plate121
    kkt = interpolate(A, B, F, 14, solver="kkt")
    al = interpolate(A, B, F, 14, solver="augmented-lagrangian")
    assert kkt.n_factorizations < al.n_factorizations
    assert kkt.path_energy == pytest.approx(al.path_energy, rel=1e-8)


def test_ends_exact_and_no_frame_jumps(plate):
    A, B, F = plate
    res = interpolate(A, B, F, 8)
    assert np.array_equal(res.vertices[0], A) and np.array_equal(res.vertices[-1], B)
    steps = np.linalg.norm(np.diff(res.vertices, axis=0), axis=2).max(axis=1)
    assert steps.max() <= 2.0 * np.median(steps)
    # Inner frames are the optimised shapes up to a rigid motion.
    topo = Topology.from_faces(F)
    z_frames = to_nric(res.vertices, topo)
    E = topo.n_edges
    np.testing.assert_allclose(z_frames[:, :E], res.z[:, :E], atol=1e-9 * bbox_diagonal(A))


# Pairs in ../shared/data and the number of segments used for each (small enough for the default run).
PAIRS = [
    pytest.param("simple/square4.ply", "simple/square4_bent.ply", 4, id="square4"),
    pytest.param("simple/double_square.ply", "simple/double_square_bent.ply", 4, id="double_square"),
    pytest.param("sphere/unitSphere1.ply", "sphere/unitSphere1_defX.ply", 4, id="sphere_defX"),
    pytest.param("sphere/unitSphere1.ply", "sphere/unitSphere1_defY.ply", 4, id="sphere_defY"),
    pytest.param("sphere/unitSphere1.ply", "sphere/unitSphere1_defZ.ply", 4, id="sphere_defZ"),
    pytest.param("plate/plate121_rolledA.ply", "plate/plate121_rolledB.ply", 6, id="plate121"),
    pytest.param("sphere/defSphere0.ply", "sphere/defSphere1.ply", 4, id="defSphere", marks=pytest.mark.slow),
    pytest.param("plate/plate4SD_rolledA.ply", "plate/plate4SD_rolledB.ply", 4, id="plate4SD",
                 marks=pytest.mark.slow),
    pytest.param("finger/finger0.ply", "finger/finger1.ply", 4, id="finger", marks=pytest.mark.slow),
]


@pytest.mark.parametrize("path_a, path_b, n_steps", PAIRS)
def test_geodesic_below_linear_and_equal_to_nodal(path_a, path_b, n_steps):
    A, F = load_shared(path_a)
    B, _ = load_shared(path_b)
    geo = interpolate(A, B, F, n_steps, method="geodesic")
    lin = interpolate(A, B, F, n_steps, method="linear")
    # The nodal problem is started from the reconstructed NRIC blend: from the linear blend of positions it can
    # end in another local minimum (plate4SD: 0.602 instead of 0.280).
    nod = interpolate(A, B, F, n_steps, method="nodal", start="least-squares")
    assert geo.success and nod.success, (geo.message, nod.message)
    assert geo.path_energy <= lin.path_energy * (1 + 1e-12)
    # Measured: energies agree to 2e-14, shapes to 2e-8 x diagonal (both solvers stop at relative optimality
    # 1e-8; the shapes are as well determined as the problem's conditioning allows).
    assert abs(geo.path_energy - nod.path_energy) <= 1e-10 * geo.path_energy
    diag = bbox_diagonal(np.concatenate([A, B]))
    for k in range(1, n_steps):
        X = _rigidly_aligned(nod.vertices[k], geo.vertices[k])
        assert np.abs(X - geo.vertices[k]).max() <= 1e-6 * diag, k


def _rigidly_aligned(X, Y):
    from conftest import rigid_align

    return rigid_align(X, Y)


@pytest.mark.parametrize("name", ["two_components", "cylinder", "torus"])
def test_procedural_pairs(name):
    V, F = procedural_meshes()[name]
    B = shapes.twist(V, 0.4) if name != "two_components" else V * np.array([1.0, 1.2, 0.9])
    simply_connected = Topology.from_faces(F).simply_connected
    assert simply_connected == (name == "two_components")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = interpolate(V, B, F, 4)
    # Annuli and tori need more than vertex integrability: the NRIC path is refined in positions, with a warning.
    assert any("not simply connected" in str(w.message) for w in caught) == (not simply_connected)
    assert res.solver == ("kkt" if simply_connected else "kkt+nodal")
    assert res.success, res.message
    assert res.max_integrability_violation <= 1e-9
    lin = interpolate(V, B, F, 4, method="linear")
    assert res.path_energy <= lin.path_energy * (1 + 1e-12)
    nod = interpolate(V, B, F, 4, method="nodal")
    assert res.path_energy == pytest.approx(nod.path_energy, rel=1e-9)


def test_mesh_without_interior_vertices_is_unconstrained():
    V, F = shapes.grid(4, 1)  # a strip: every vertex on the boundary
    assert Topology.from_faces(F).n_interior_vertices == 0
    B = shapes.roll(V, 0.2)
    res = interpolate(V, B, F, 3)
    assert res.success and res.max_integrability_violation == 0.0
    assert np.array_equal(res.vertices[-1], B)


def test_one_step_returns_the_ends(plate):
    A, B, F = plate
    res = interpolate(A, B, F, 1)
    assert res.vertices.shape == (2, len(A), 3) and res.iterations == 0 and res.success
    assert np.array_equal(res.vertices[0], A) and np.array_equal(res.vertices[1], B)


def test_identical_ends_give_zero_energy(plate):
    A, _, F = plate
    res = interpolate(A, A, F, 3)
    assert res.success and res.path_energy == pytest.approx(0.0, abs=1e-13)  # rounding of the output meshes


def test_start_paths(plate):
    A, B, F = plate
    topo = Topology.from_faces(F)
    zA, zB = to_nric(A, topo), to_nric(B, topo)
    half = start_path(zA, zB, 5, "half")
    assert np.array_equal(half[:3], np.repeat(zA[None], 3, 0)) and np.array_equal(half[3:], np.repeat(zB[None], 3, 0))
    lin = start_path(zA, zB, 4, "linear")
    np.testing.assert_allclose(lin[2], 0.5 * (zA + zB))
    lsq = start_path(zA, zB, 4, "least-squares", topo=topo, V_start=A)
    from nric.integrability import integrability

    assert np.abs(integrability(lsq[1:-1], topo)).max() <= 1e-10
    with pytest.raises(ValueError, match="start"):
        start_path(zA, zB, 4, "zigzag")


def test_not_converged_is_reported(plate):
    A, B, F = plate
    with pytest.warns(ConvergenceWarning):
        res = interpolate(A, B, F, 6, max_iter=1)
    assert not res.success and "iterations" in res.message


def test_bad_input(plate):
    A, B, F = plate
    with pytest.raises(ValueError, match="n_steps"):
        interpolate(A, B, F, 0)
    with pytest.raises(ValueError, match="method"):
        interpolate(A, B, F, 2, method="spline")
    with pytest.raises(ValueError, match="solver"):
        interpolate(A, B, F, 2, solver="magic")
    for kwargs, fragment in ((dict(tol=float("nan")), "tol"), (dict(tol=-1.0), "tol"), (dict(max_iter=-5), "max_iter"),
                             (dict(start="bogus"), "start"), (dict(mu=float("inf")), "finite")):
        with pytest.raises(ValueError, match=fragment):
            interpolate(A, B, F, 2, **kwargs)
    with pytest.raises(ValueError, match="n_steps"):
        interpolate(A, B, F, True)
    with pytest.warns(UserWarning, match="applies to method='geodesic' only"):
        interpolate(A, B, F, 1, method="linear", solver="augmented-lagrangian")
    with pytest.raises(TopologyMismatchError):
        interpolate(A, B[:-1], F, 2)
    with pytest.raises(MeshValidationError, match="finite"):
        B2 = B.copy()
        B2[3, 1] = np.nan
        interpolate(A, B2, F, 2)


def test_mismatched_shared_meshes_are_refused():
    from nric.io import load_mesh
    from conftest import SHARED_DATA, require_shared

    A, FA = load_mesh(require_shared(SHARED_DATA / "mismatch" / "octa_src_small.ply"))
    B, FB = load_mesh(require_shared(SHARED_DATA / "mismatch" / "octa_trg_small.ply"))
    with pytest.raises(TopologyMismatchError):
        interpolate(A, B, FA, 2)


def test_report_has_the_documented_keys(plate):
    A, B, F = plate
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rep = interpolate(A, B, F, 3).report()
    for key in ("method", "solver", "n_steps", "n_vertices", "n_edges", "n_faces", "path_energy",
                "step_energies", "max_integrability_violation", "iterations", "n_factorizations",
                "wall_time_s", "success", "message"):
        assert key in rep
    assert set(rep["wall_time_s"]) >= {"setup", "optimisation", "reconstruction"}
