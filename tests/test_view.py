"""The polyscope viewer under polyscope's ``openGL_mock`` backend (no screen needed): loading, quantities,
the edge permutation, compare mode, pictures and the command's errors. Real renders: ``test_view_egl.py``."""

from __future__ import annotations

import json
import sys
import types

import numpy as np
import pytest
from conftest import REPO, assert_one_line_error, import_cli, procedural_meshes

from nric import shapes
from nric.coords import to_nric
from nric.io import save_mesh
from nric.topology import Topology

ps = pytest.importorskip("polyscope", reason="the viewer tests need polyscope (pip install nric[viz])")


import_cli()
from nric_cli import view  # noqa: E402
from nric_cli.main import UserError  # noqa: E402
from nric_cli.quantities import QUANTITIES, STEPS, common_range, sequence_quantity  # noqa: E402
from nric_cli.render import start_polyscope  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
MOCK = ["--backend", "openGL_mock"]
PLATE_A = REPO / "data" / "plate" / "plate_rolledA.ply"


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # polyscope may write preference files into the working folder


def _rolling(n_frames=4, amount=0.3):
    """A grid rolled a little more in every frame: ``(frames, F)``."""
    V, F = shapes.grid(5, 4)
    return np.stack([shapes.roll(V, amount * k / (n_frames - 1)) for k in range(n_frames)]), F


def _save_frames(folder, frames, F):
    folder.mkdir(parents=True, exist_ok=True)
    for k, Vk in enumerate(frames):
        save_mesh(folder / f"frame_{k:03d}.ply", Vk, F)
    return folder


def _reference_polyscope_order(F):
    """polyscope's documented default edge order: first appearance walking F[f, m] -> F[f, m+1]."""
    seen, order = set(), []
    for face in F.tolist():  # reference loop, the definition the library's vectorised version must match
        for m in range(3):
            key = tuple(sorted((face[m], face[(m + 1) % 3])))
            if key not in seen:
                seen.add(key)
                order.append(key)
    return order


@pytest.mark.parametrize("name", ["rolled_grid", "torus", "two_components"])
def test_edge_permutation_matches_polyscope_order(name):
    _, F = procedural_meshes()[name]
    topo = Topology.from_faces(F)
    perm = view.edge_permutation(topo)
    assert sorted(perm.tolist()) == list(range(topo.n_edges))
    assert [tuple(e) for e in topo.edges[perm].tolist()] == _reference_polyscope_order(F)


def _buffer_values(buffer):
    return np.array([buffer.get_value(i) for i in range(buffer.size())])


def _painted(viewer, item):
    """The values polyscope holds for ``item``'s quantity (registered under the colour bar's title)."""
    return _buffer_values(item.structure.get_quantity_buffer(item.quantity.name, "values"))


def test_dihedrals_land_on_their_own_edges_inside_polyscope():
    V, F = procedural_meshes()["rolled_grid"]
    topo = Topology.from_faces(F)
    viewer = view.Viewer([("grid", V, F)], backend="openGL_mock")
    viewer.ps.frame_tick()
    structure = viewer.items[0].structure
    # polyscope keeps float32 values, stored in our slot order ...
    assert np.array_equal(_painted(viewer, viewer.items[0]), to_nric(V, topo)[topo.n_edges:].astype(np.float32))
    # ... and polyscope's per-triangle edge table points each half-edge F[f, m] -> F[f, m+1] at our slot.
    table = _buffer_values(structure.get_buffer("triangleAllEdgeInds")).reshape(len(F), 3, 3)
    expected = np.asarray(topo.face_edges)[:, [2, 0, 1]]
    assert np.array_equal(table, np.broadcast_to(expected[:, None, :], table.shape))


def test_frames_slider_updates_positions_and_edge_values(tmp_path):
    V, F = shapes.grid(4, 4)
    frames = np.stack([shapes.roll(V, a) for a in (0.0, 0.1, 0.2)])
    _save_frames(tmp_path, frames, F)
    save_mesh(tmp_path / "frame_010.ply", shapes.roll(V, 0.3), F)  # numeric, not lexical, order
    paths = view.frame_paths(tmp_path)
    assert [p.name for p in paths] == ["frame_000.ply", "frame_001.ply", "frame_002.ply", "frame_010.ply"]

    topo = Topology.from_faces(F)
    viewer = view.Viewer([("frames", np.concatenate([frames, shapes.roll(V, 0.3)[None]]), F)],
                         quantity="lengths", backend="openGL_mock")
    assert viewer.n_frames == 4
    for k in (2, 3, 0):
        viewer.set_frame(k)
        expected = to_nric(viewer.items[0].frames[k], topo)[: topo.n_edges].astype(np.float32)
        assert np.array_equal(_painted(viewer, viewer.items[0]), expected)
    viewer.show(3)  # the slider / play callback runs for three mock frames
    with pytest.raises(ValueError, match=r"frame: expected 0 <= frame < 4, got 4"):
        viewer.set_frame(4)


# --------------------------------------------------------------------------- quantities
@pytest.mark.parametrize("name", sorted(QUANTITIES))
def test_every_quantity_is_painted_on_its_elements_with_one_range(name):
    frames, F = _rolling()
    topo = Topology.from_faces(F)
    viewer = view.Viewer([("roll", frames, F)], quantity=name, backend="openGL_mock")
    item = viewer.items[0]
    n_elements = {"edges": topo.n_edges, "faces": topo.n_faces, "vertices": topo.n_vertices}
    assert item.quantity.values.shape == (len(frames), n_elements[item.quantity.defined_on])
    lo, hi = viewer.vminmax
    values = item.quantity.values[1:] if name in STEPS else item.quantity.values  # frame 0 has no step
    # The 1st to 99th percentile of every frame's values: no wider than the values, and all but the top (and
    # bottom) 1 % inside it (percentile positions are interpolated: up to one more value on each side).
    if item.quantity.symmetric:
        assert lo == -hi and 0 < hi <= np.abs(values).max()
    else:  # energies and violations start at 0
        assert min(values.min(), 0.0) <= lo < hi <= values.max()
    outside = ((values < lo) | (values > hi)).mean()
    assert outside <= (1 if item.quantity.symmetric else 2) * (0.01 + 1 / values.size), outside
    assert "range: 1st to 99th percentile" in viewer.legend
    for k in range(len(frames)):
        viewer.set_frame(k)
        assert np.array_equal(_painted(viewer, item), item.quantity.values[k].astype(np.float32))
    assert viewer.vminmax == (lo, hi)  # fixed, not recomputed per frame


def test_step_quantities_match_their_definitions():
    frames, F = _rolling(n_frames=5, amount=0.4)
    topo = Topology.from_faces(F)
    n = topo.n_edges
    z = to_nric(frames, topo)
    strain = sequence_quantity("length-strain", frames, topo).values
    change = sequence_quantity("dihedral-change", frames, topo).values
    assert np.all(strain[0] == 0) and np.all(change[0] == 0)  # frame 0 has no previous step
    for k in range(1, len(frames)):
        assert np.allclose(strain[k], z[k, :n] / z[k - 1, :n] - 1, rtol=0, atol=1e-15)
        assert np.allclose(change[k], z[k, n:] - z[k - 1, n:], rtol=0, atol=1e-15)
    assert 0 < np.abs(strain).max() < 1e-2  # rolling is isometric but for chords across the roll ...
    assert np.abs(change[1:, topo.interior_edges]).max() > 1e-2  # ... and bends


def test_step_energies_on_the_surface_add_up_to_the_reports_step_energies():
    from nric.geodesic import interpolate

    V, F = shapes.grid(4, 3)
    result = interpolate(shapes.roll(V, 0.05), shapes.twist(shapes.roll(V, 0.25), 0.6, axis=0), F, n_steps=3,
                         bending_weight=0.01)
    topo = Topology.from_faces(F)
    settings = dict(bending_weight=0.01, mu=1.0, lam=1.0)
    density = sequence_quantity("membrane", result.vertices, topo, **settings).values
    bending = sequence_quantity("bending", result.vertices, topo, **settings).values
    z = to_nric(result.vertices, topo)
    P = result.vertices[:-1][:, topo.faces]  # reference faces of every step
    area = 0.5 * np.linalg.norm(np.cross(P[..., 1, :] - P[..., 0, :], P[..., 2, :] - P[..., 0, :]), axis=-1)
    assert np.all(density[0] == 0) and np.all(bending[0] == 0)
    report = result.report()
    # The report's energies are of the solver's NRIC, the painted ones of the frames reconstructed from it; they
    # agree as far as that NRIC is integrable: max |G| is within the solver's tolerance 1e-11 (3e-13 here, the
    # last steps being chord steps; about 1e-15 after a Newton step). The step energies, sums of squared strains
    # of ~1e-2, measured to agree to 2e-16 here and ~1e-13 on other meshes: rtol 1e-11 is what is checked.
    assert report["max_integrability_violation"] <= 1e-11
    assert np.allclose((density[1:] * area).sum(1), report["step_energies_membrane"], rtol=1e-11, atol=0)
    assert np.allclose(bending[1:].sum(1), report["step_energies_bending"], rtol=1e-11, atol=0)
    assert np.all(bending[:, topo.boundary_edges] == 0) and z.shape[0] == 4


def test_blend_violation_is_the_nric_blends_integrability_per_vertex():
    from nric.integrability import Integrability

    frames, F = _rolling(n_frames=5, amount=0.6)
    frames[-1] = shapes.twist(frames[-1], 0.8, axis=0)
    topo = Topology.from_faces(F)
    values = sequence_quantity("blend-violation", frames, topo).values
    assert values.shape == (5, topo.n_vertices)
    boundary = np.asarray(topo.is_boundary_vertex)
    assert np.all(values[:, boundary] == 0)
    assert values[[0, -1]].max() < 1e-12  # the ends are meshes
    z = to_nric(frames, topo)
    blend = 0.5 * (z[0] + z[-1])
    import torch

    G = Integrability(topo).values(torch.from_numpy(blend)).numpy().reshape(-1, 3)
    assert np.allclose(values[2, topo.interior_vertices], np.abs(G).max(1), rtol=0, atol=1e-15)
    assert values[2].max() > 1e-4  # a non-trivial blend is not a mesh


def test_common_range_is_symmetric_or_starts_at_zero():
    frames, F = _rolling()
    topo = Topology.from_faces(F)
    q = sequence_quantity("dihedrals", frames, topo)
    lo, hi = common_range([q], (0.0, 100.0))  # percentiles 0 and 100: every value
    assert lo == -hi and hi == pytest.approx(np.abs(q.values).max())
    e = sequence_quantity("bending", frames, topo)
    assert common_range([e])[0] == 0.0
    still = sequence_quantity("bending", frames[:1], topo)  # one frame: zero everywhere
    lo, hi = common_range([still])
    assert lo == 0.0 and hi > lo


# --------------------------------------------------------------------------- bending weight
def _capture_viewer(monkeypatch):
    """Make ``view.main`` record the Viewer it builds: returns the list it is appended to."""
    built = []

    class Recording(view.Viewer):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            built.append(self)

    monkeypatch.setattr(view, "Viewer", Recording)
    return built


def test_bending_is_painted_with_the_weight_of_the_runs_report(tmp_path, monkeypatch, capsys):
    from nric.energies import ShellEnergy
    from nric_cli import main as cli

    V, F = shapes.grid(4, 3)
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    save_mesh(a, shapes.roll(V, 0.05), F)
    save_mesh(b, shapes.twist(shapes.roll(V, 0.3), 0.5, axis=0), F)
    run = tmp_path / "run"
    weight = 0.05  # 50 x the default for this unit-size sheet
    assert cli.main(["-q", "interpolate", str(a), str(b), "--steps", "3", "--bending-weight", str(weight),
                     "--out", str(run), "--no-progress"]) == 0
    report = json.loads((run / "report.json").read_text())
    assert report["settings"]["bending_weight"] == weight
    capsys.readouterr()
    built = _capture_viewer(monkeypatch)
    assert view.main(["--frames", str(run), "--quantity", "bending", "--screenshot", str(tmp_path / "b.png"),
                      *MOCK]) == 0
    err = capsys.readouterr().err
    assert f"bending energy with bending weight {weight:g} ({run / 'report.json'})" in err  # said at -v 0
    viewer = built[0]
    item = viewer.items[0]
    assert f"bending weight {weight:g} (report.json)" in viewer.legend
    # The painted values are the bending energies of each step with the report's weight: the energy's own
    # terms, edge by edge summed to the step's bending energy, and the report's step energies.
    topo = Topology.from_faces(F)
    z = to_nric(item.frames, topo)
    energy = ShellEnergy(topo, bending_weight=weight)
    terms = [float(energy.terms(z[k - 1], z[k])["bending"]) for k in range(1, len(z))]
    assert np.allclose(item.quantity.values[1:].sum(1), terms, rtol=1e-12, atol=0)
    assert np.allclose(item.quantity.values[1:].sum(1), report["step_energies_bending"], rtol=1e-11, atol=0)
    viewer.set_frame(2)
    assert np.array_equal(_painted(viewer, item), item.quantity.values[2].astype(np.float32))


def test_without_a_report_bending_gets_interpolates_default_for_the_meshs_size(tmp_path, monkeypatch, capsys):
    from nric.regime import resolve_bending_weight

    frames, F = _rolling(n_frames=4, amount=0.4)
    frames = frames * 1000.0  # the sheet in millimetres: diagonal ~1300 instead of ~1.3
    folder = _save_frames(tmp_path / "mm", frames, F)
    topo = Topology.from_faces(F)
    expected, how = resolve_bending_weight(frames[0], frames[-1], topo.edges)
    assert how == "default" and expected > 1.0  # the paper's 1e-3 scaled with the squared size (to ~23)
    built = _capture_viewer(monkeypatch)
    assert view.main(["--frames", str(folder), "--quantity", "bending", "--screenshot", str(tmp_path / "b.png"),
                      *MOCK]) == 0
    err = capsys.readouterr().err
    assert f"bending energy with bending weight {expected:.6g} (nric interpolate's default" in err
    viewer = built[0]
    item = viewer.items[0]
    assert item.quantity.bending_weight == expected
    assert f"bending weight {expected:.3g} (default)" in viewer.legend
    reference = sequence_quantity("bending", frames, topo, bending_weight=expected).values
    assert np.array_equal(item.quantity.values, reference)
    # bending energy is linear in the weight: a fixed 1e-3 would paint values expected / 1e-3 times smaller
    fixed = sequence_quantity("bending", frames, topo, bending_weight=1e-3).values
    assert np.allclose(item.quantity.values[1:], fixed[1:] * (expected / 1e-3), rtol=1e-12, atol=0)
    assert item.quantity.values[1:].max() > 1e3 * fixed[1:].max()
    # --bending-weight overrides, and says so
    assert view.main(["--frames", str(folder), "--quantity", "bending", "--bending-weight", "2",
                      "--screenshot", str(tmp_path / "b.png"), *MOCK]) == 0
    assert "bending energy with bending weight 2 (--bending-weight)" in capsys.readouterr().err
    assert built[1].items[0].quantity.bending_weight == 2.0


# --------------------------------------------------------------------------- frame files
def test_frames_written_as_obj_are_found_and_nothing_else_is(tmp_path, monkeypatch, capsys):
    from nric_cli import main as cli

    V, F = shapes.grid(4, 3)
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    save_mesh(a, shapes.roll(V, 0.05), F)
    save_mesh(b, shapes.roll(V, 0.3), F)
    run = tmp_path / "run"
    assert cli.main(["-q", "interpolate", str(a), str(b), "--steps", "2", "--format", "obj", "--out", str(run),
                     "--no-progress"]) == 0
    assert sorted(p.name for p in run.glob("frame_*")) == ["frame_000.obj", "frame_001.obj", "frame_002.obj"]
    # what may lie beside the frames: pictures, notes, other formats, names that only look like frames
    for name in ("frame_001.png", "frame_003.stl", "frame_x.obj", "frame_003.obj.bak", "my_frame_003.obj",
                 "frame_003", "frame_-1.obj"):
        (run / name).write_text("not a frame")
    assert [p.name for p in view.frame_paths(run)] == ["frame_000.obj", "frame_001.obj", "frame_002.obj"]
    built = _capture_viewer(monkeypatch)
    assert view.main(["--frames", str(run), "--frame", "2", "--screenshot", str(tmp_path / "x.png"), *MOCK]) == 0
    assert built[0].n_frames == 3
    assert np.array_equal(built[0].items[0].frames[[0, -1]], np.stack([shapes.roll(V, 0.05), shapes.roll(V, 0.3)]))
    # numeric order across formats (frame 10 after frame 9), one file per frame number
    mixed = _save_frames(tmp_path / "mixed", _rolling(n_frames=3)[0], F)
    save_mesh(mixed / "frame_10.off", shapes.roll(V, 0.5), F)
    save_mesh(mixed / "frame_9.obj", shapes.roll(V, 0.4), F)
    assert [p.name for p in view.frame_paths(mixed)] == ["frame_000.ply", "frame_001.ply", "frame_002.ply",
                                                         "frame_9.obj", "frame_10.off"]
    save_mesh(mixed / "frame_001.obj", shapes.roll(V, 0.1), F)
    capsys.readouterr()
    _one_line_error(view.main(["--frames", str(mixed), *MOCK]), capsys.readouterr().err,
                    "frame 1 is there twice (frame_001.obj and frame_001.ply)")


# --------------------------------------------------------------------------- colour range
def test_a_few_outlier_faces_do_not_set_the_colour_range(tmp_path, monkeypatch, capsys):
    V, F = shapes.grid(20, 20)  # 800 faces
    frames = np.stack([shapes.roll(V, a) for a in np.linspace(0.0, 0.5, 5)])
    frames[3, 100] += [0.0, 0.0, 0.05]  # one vertex out of place in frame 3: its 6 faces stretch
    folder = _save_frames(tmp_path / "spike", frames, F)
    built = _capture_viewer(monkeypatch)
    assert view.main(["--frames", str(folder), "--quantity", "membrane", "--screenshot", str(tmp_path / "m.png"),
                      *MOCK]) == 0
    err = capsys.readouterr().err
    viewer = built[0]
    values = viewer.items[0].quantity.values
    topo = Topology.from_faces(F)
    spiked = np.flatnonzero((np.asarray(topo.faces) == 100).any(1))
    assert len(spiked) <= 8  # 16 of the 3200 step values: 0.5 %
    rest = np.delete(values[1:], spiked, axis=1)  # every step, the faces around the vertex left out
    outliers = values[3:5, spiked]  # the steps into and out of frame 3
    assert outliers.min() > 20 * rest.max()  # a few faces hold values far above all others
    lo, hi = viewer.vminmax
    assert lo == 0.0 and rest.max() * 0.5 < hi < outliers.min()  # the range is the others', the spike saturates
    assert np.mean(rest <= hi) > 0.98  # nearly every other face gets its own colour
    assert viewer.legend[-2:] == ["range: 1st to 99th percentile", "of all frames, saturated beyond"]
    assert "colour range of membrane: 0 to" in err and "of the values beyond it" in err
    # the range over every value would have left the rest in the lowest twentieth of the colour map
    assert common_range([viewer.items[0].quantity], (0.0, 100.0))[1] > 20 * rest.max()


def test_range_flag_sets_the_colour_range(tmp_path, monkeypatch, capsys):
    frames, F = _rolling(n_frames=4)
    folder = _save_frames(tmp_path / "run", frames, F)
    built = _capture_viewer(monkeypatch)
    assert view.main(["--frames", str(folder), "--quantity", "dihedrals", "--range", "-0.05", "0.2",
                      "--screenshot", str(tmp_path / "x.png"), *MOCK]) == 0
    viewer = built[0]
    assert viewer.vminmax == (-0.05, 0.2)
    assert viewer.legend[-1].startswith("range set by --range")
    assert "colour range of dihedrals: -0.05 to 0.2 (range set by --range" in capsys.readouterr().err
    assert np.array_equal(_painted(viewer, viewer.items[0]), viewer.items[0].quantity.values[0].astype(np.float32))


def test_bad_range_is_a_one_line_error_naming_the_flag(tmp_path, capsys):
    frames, F = _rolling(n_frames=3)
    folder = _save_frames(tmp_path / "run", frames, F)
    shot = str(tmp_path / "x.png")
    base = ["--frames", str(folder), "--screenshot", shot, *MOCK]
    cases = [
        (["--range", "1", "1"], ["--range: expected two finite numbers LO < HI, got 1 1"]),
        (["--range", "2", "1"], ["--range: expected two finite numbers LO < HI, got 2 1"]),
        (["--range", "0", "inf"], ["--range: expected two finite numbers LO < HI, got 0 inf"]),
        (["--range", "nan", "1"], ["--range: expected two finite numbers LO < HI, got nan 1"]),
        (["--range", "0", "x"], ["--range", "invalid float value: 'x'"]),
        (["--range", "0"], ["--range", "expected 2 arguments"]),
        (["--range", "0", "1", "--quantity", "none"], ["--range needs a --quantity to colour"]),
    ]
    for argv, fragments in cases:
        _one_line_error(view.main([*base, *argv]), capsys.readouterr().err, *fragments)
    assert not (tmp_path / "x.png").exists()


# --------------------------------------------------------------------------- compare
def test_compare_shares_the_slider_by_time_and_the_colour_range(tmp_path):
    frames, F = _rolling(n_frames=5, amount=0.3)
    other = frames[::2] * 1.0  # 3 frames over the same time span
    other[:, :, 2] *= 3.0  # bent more: larger dihedrals
    viewer = view.Viewer([("a", frames, F), ("a", other, F)], quantity="dihedrals", backend="openGL_mock")
    first, second = viewer.items
    assert (first.name, second.name) == ("a", "a [2]")  # polyscope names must be unique
    assert viewer.n_frames == 5 and [viewer.local_frame(second, k) for k in range(5)] == [0, 0, 1, 2, 2]
    # one range for both sequences, from the values of both (the second, bent more, widens it)
    assert viewer.vminmax == common_range([first.quantity, second.quantity])
    assert viewer.vminmax[1] > common_range([first.quantity])[1] and viewer.vminmax[0] == -viewer.vminmax[1]
    viewer.set_frame(3)
    assert np.array_equal(_painted(viewer, second), second.quantity.values[2].astype(np.float32))
    assert np.array_equal(_painted(viewer, first), first.quantity.values[3].astype(np.float32))
    # side by side: the second sequence is shifted clear of the first over all of its frames
    assert (second.frames + second.offset)[..., 0].min() > (first.frames + first.offset)[..., 0].max()


def test_compare_command_and_filmstrip_of_two_sequences(tmp_path, capsys):
    frames, F = _rolling(n_frames=5)
    a = _save_frames(tmp_path / "geo", frames, F)
    b = _save_frames(tmp_path / "lin", frames[::-1], F)
    out = tmp_path / "strip.png"
    code = view.main(["--frames", str(a), "--compare", str(b), "--quantity", "bending", "--filmstrip", str(out),
                      "--frames-shown", "3", "--size", "64x48", *MOCK])
    assert code == 0, capsys.readouterr().err
    data = out.read_bytes()
    assert data[:8] == PNG_MAGIC
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert (width, height) == (3 * 64 + 2 * 4, 2 * 48 + 4)  # 3 frames, 2 rows (the mock draws no colour bar)
    assert "frames 0, 2, 4" in capsys.readouterr().err


def test_filmstrip_frames_are_evenly_spaced():
    assert view._shown_frames(9, None) == [0, 2, 4, 6, 8]
    assert view._shown_frames(3, None) == [0, 1, 2]
    assert view._shown_frames(9, 4) == [0, 3, 5, 8]
    assert view._shown_frames(9, 1) == [0]
    with pytest.raises(UserError, match=r"--frames-shown: expected 1 to 9 \(the sequence has 9 frames\), got 10"):
        view._shown_frames(9, 10)


# --------------------------------------------------------------------------- pictures and the command
# The mock backend renders nothing (its pictures are blank): these tests check the command's plumbing (files,
# sizes, atomic writes); what is in the pictures is checked with real renders in test_view_egl.py.
def test_screenshot_of_several_meshes(tmp_path):
    out = tmp_path / "shots" / "pair.png"
    meshes = [str(PLATE_A), str(REPO / "data" / "bar" / "bar_twisted.ply")]
    code = view.main([*meshes, "--screenshot", str(out), *MOCK])
    assert code == 0 and out.read_bytes()[:8] == PNG_MAGIC
    assert [p.name for p in out.parent.iterdir()] == ["pair.png"]  # written atomically: no temporary left


def test_screenshot_of_a_frame_folder_reads_the_energy_from_the_report(tmp_path, capsys):
    V, F = shapes.cylinder(8, 3)
    folder = _save_frames(tmp_path / "run", np.stack([shapes.bend(V, a) for a in (0.0, 0.5, 1.0)]), F)
    (folder / "report.json").write_text('{"method": "geodesic", "settings": {"bending_weight": 0.25, "mu": 2,'
                                        ' "lambda": 0.5}}')
    args = view.build_parser().parse_args(["--frames", str(folder)])
    report = str(folder / "report.json")
    assert view._energy(args, [folder]) == ({"bending_weight": 0.25, "mu": 2.0, "lam": 0.5}, report)
    args = view.build_parser().parse_args(["--frames", str(folder), "--mu", "3"])
    assert view._energy(args, [folder]) == ({"bending_weight": 0.25, "mu": 3.0, "lam": 0.5}, report)
    assert view._sequence_name(folder) == "run (geodesic)"
    out = tmp_path / "frame2.png"
    code = view.main(["--frames", str(folder), "--frame", "2", "--quantity", "membrane", "--screenshot", str(out),
                      "--size", "320x200", *MOCK])
    assert code == 0, capsys.readouterr().err
    data = out.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert (int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")) == (320, 200)  # --size


def _one_line_error(code, err, *fragments):
    assert_one_line_error(code, err, "nric-view", *fragments)


def test_view_command_errors(tmp_path, capsys):
    frames, F = _rolling(n_frames=3)
    folder = _save_frames(tmp_path / "run", frames, F)
    mesh = str(PLATE_A)
    shot = str(tmp_path / "x.png")
    (tmp_path / "empty").mkdir()
    cases = [
        (["--frames", str(tmp_path / "missing"), *MOCK], ["frames folder not found"]),
        (["--frames", str(tmp_path / "empty"), *MOCK], ["no frame_NNN.ply (.obj, .off) files"]),
        ([*MOCK], ["give either MESH files or --frames DIR"]),
        ([mesh, "--frame", "5", "--screenshot", shot, *MOCK], ["--frame must lie in [0, 1), got 5"]),
        ([mesh, "--compare", str(folder), *MOCK], ["--compare DIR2 needs a sequence"]),
        (["--frames", str(folder), "--frames-shown", "2", *MOCK], ["--frames-shown needs --filmstrip FILE"]),
        (["--frames", str(folder), "--size", "10x10", "--screenshot", shot, *MOCK], ["--size: expected WIDTHxHEIGHT",
                                                                                      "got '10x10'"]),
        (["--frames", str(folder), "--size", "640x480", *MOCK], ["--size needs --screenshot FILE or --filmstrip"]),
        (["--frames", str(folder), "--screenshot", str(tmp_path / "x.jpg"), *MOCK], ["--screenshot: expected a .png",
                                                                                     "x.jpg"]),
        (["--frames", str(folder), "--screenshot", shot, "--filmstrip", shot, *MOCK], ["not allowed with argument"]),
        (["--frames", str(folder), "--filmstrip", shot, "--frames-shown", "7", *MOCK],
         ["--frames-shown: expected 1 to 3", "got 7"]),
        (["--frames", str(folder), "--quantity", "energy", *MOCK], ["--quantity", "invalid choice: 'energy'"]),
        (["--frames", str(folder), "--mu", "-1", "--screenshot", shot, *MOCK], ["--mu: expected a finite non-negative",
                                                                                "got -1.0"]),
    ]
    for argv, fragments in cases:
        _one_line_error(view.main(argv), capsys.readouterr().err, *fragments)
    target = folder / "frame_000.png"
    target.symlink_to(folder / "frame_000.ply")  # a .png name that is an input file
    _one_line_error(view.main(["--frames", str(folder), "--screenshot", str(target), *MOCK]),
                    capsys.readouterr().err, "refusing to overwrite", "frame_000.ply")
    assert (folder / "frame_000.ply").read_bytes()[:3] == b"ply"


def test_missing_polyscope_names_the_extra(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "polyscope", None)
    with pytest.raises(ImportError, match=r"pip install nric\[viz\]"):
        view.import_polyscope()
    assert view.main([str(PLATE_A)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install nric[viz]" in err


# --------------------------------------------------------------------------- backends
class _FakePolyscope(types.SimpleNamespace):
    """Stands in for polyscope where no backend starts: records what was tried."""

    def __init__(self, fails=("openGL3_egl", "openGL3_glfw")):
        super().__init__(tried=[], fails=set(fails), verbosity=None, prefs=None)

    def is_initialized(self):
        return False

    def set_verbosity(self, v):
        self.verbosity = v

    def set_use_prefs_file(self, b):
        self.prefs = b

    def init(self, backend):
        self.tried.append(backend)
        if backend in self.fails:
            raise RuntimeError(f"[polyscope]  [EXCEPTION] {backend} could not be initialized")


def test_pictures_try_egl_first_then_a_window_then_say_what_is_missing(monkeypatch):
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    fake = _FakePolyscope(fails=())
    assert start_polyscope(fake, "auto", window=False) == "openGL3_egl"
    assert fake.tried == ["openGL3_egl"] and fake.verbosity == 0 and fake.prefs is False
    fake = _FakePolyscope()
    with pytest.raises(UserError) as info:
        start_polyscope(fake, "auto", window=False)
    assert fake.tried == ["openGL3_egl"]  # no display: no window backend to try
    message = str(info.value)
    assert "could not start a renderer (openGL3_egl: openGL3_egl could not be initialized)" in message
    assert "apt-get install libegl1" in message and "[polyscope]" not in message and "\n" not in message
    monkeypatch.setenv("DISPLAY", ":0")
    fake = _FakePolyscope(fails=("openGL3_egl",))
    assert start_polyscope(fake, "auto", window=False) == "openGL3_glfw"
    assert fake.tried == ["openGL3_egl", "openGL3_glfw"]


def test_a_window_needs_a_display_and_egl_has_none(monkeypatch, capsys):
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(UserError, match=r"no display to open a window on .* --screenshot FILE or --filmstrip FILE"):
        start_polyscope(_FakePolyscope(), "auto", window=True)
    with pytest.raises(UserError, match=r"--backend openGL3_egl renders without a window"):
        start_polyscope(_FakePolyscope(), "openGL3_egl", window=True)
    fake = _FakePolyscope()
    with pytest.raises(UserError, match=r"could not start a renderer \(openGL3_glfw: "):
        start_polyscope(fake, "openGL3_glfw", window=False)  # an explicit backend is tried alone
    assert fake.tried == ["openGL3_glfw"]
    # Through the command: one line, exit code 2, no traceback.
    fake = _FakePolyscope()
    fake.imgui = None
    monkeypatch.setattr(view, "import_polyscope", lambda: fake)
    code = view.main([str(PLATE_A), "--screenshot", "x.png"])
    _one_line_error(code, capsys.readouterr().err, "could not start a renderer", "openGL3_egl")


# --------------------------------------------------------------------------- README
def _flags(parser):
    return sorted({s for action in parser._actions for s in action.option_strings})


def _mentioned(flag, text):
    import re

    return re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", text) is not None


def test_readme_documents_the_viewer_and_its_pictures():
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    view_parser = view.build_parser()
    assert "--range" in _flags(view_parser) and "--frames-shown" in _flags(view_parser)
    missing = [f for f in _flags(view_parser) if not _mentioned(f, readme)]
    assert not missing, f"flags of nric view missing from README.md: {missing}"
    from nric_cli import main as cli

    subparsers = next(a for a in cli.build_parser()._actions if a.choices and "plot" in a.choices)
    missing = [f for f in _flags(subparsers.choices["plot"]) if not _mentioned(f, readme)]
    assert not missing, f"flags of nric plot missing from README.md: {missing}"
    for quantity in QUANTITIES:
        assert f"`{quantity}`" in readme, quantity  # the quantities table
    pictures = sorted((REPO / "docs" / "images").glob("*.png"))
    assert pictures
    for picture in pictures:  # every picture shown, and the command that regenerates it listed
        assert f"](docs/images/{picture.name})" in readme, picture.name
        assert f"docs/images/{picture.name}" in readme.split("### Pictures in this README")[1], picture.name
        assert picture.stat().st_size < 300_000, picture.name
    assert "python docs/images/make_images.py" in readme
    # the quick start's viewer line installs the extra polyscope comes with
    quick = readme.split("## Quick start")[1].split("\n## ")[0]
    viewer_lines = [line for line in quick.splitlines() if "nric-view --frames" in line]
    assert viewer_lines and all('".[viz]"' in line for line in viewer_lines), viewer_lines
    # STL is read with its coincident corners merged (nric.io._read_stl), which README must not deny
    import re

    assert not re.search(r"\.stl`[^.]*read without merging", readme)
    assert "coincident corners are merged" in readme
