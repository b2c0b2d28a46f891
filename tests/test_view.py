"""The polyscope viewer under polyscope's ``openGL_mock`` backend (no screen needed)."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from conftest import REPO, procedural_meshes, import_cli

from nric import shapes
from nric.coords import to_nric
from nric.io import save_mesh
from nric.topology import Topology

ps = pytest.importorskip("polyscope", reason="the viewer tests need polyscope (pip install nric[viz])")


import_cli()
from nric_cli import view  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # polyscope may write preference files into the working folder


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


def test_dihedrals_land_on_their_own_edges_inside_polyscope():
    V, F = procedural_meshes()["rolled_grid"]
    topo = Topology.from_faces(F)
    viewer = view.Viewer([("grid", V, F)], backend="openGL_mock")
    viewer.ps.frame_tick()
    structure = viewer.items[0]["structure"]
    painted = _buffer_values(structure.get_quantity_buffer("dihedrals", "values"))
    # polyscope keeps float32 values, stored in our slot order ...
    assert np.array_equal(painted, to_nric(V, topo)[topo.n_edges:].astype(np.float32))
    # ... and polyscope's per-triangle edge table points each half-edge F[f, m] -> F[f, m+1] at our slot.
    table = _buffer_values(structure.get_buffer("triangleAllEdgeInds")).reshape(len(F), 3, 3)
    expected = np.asarray(topo.face_edges)[:, [2, 0, 1]]
    assert np.array_equal(table, np.broadcast_to(expected[:, None, :], table.shape))


def test_frames_slider_updates_positions_and_edge_values(tmp_path):
    V, F = shapes.grid(4, 4)
    frames = np.stack([shapes.roll(V, a) for a in (0.0, 0.1, 0.2)])
    for k, Vk in enumerate(frames):
        save_mesh(tmp_path / f"frame_{k:03d}.ply", Vk, F)
    save_mesh(tmp_path / "frame_010.ply", shapes.roll(V, 0.3), F)  # numeric, not lexical, order
    paths = view.frame_paths(tmp_path)
    assert [p.name for p in paths] == ["frame_000.ply", "frame_001.ply", "frame_002.ply", "frame_010.ply"]

    topo = Topology.from_faces(F)
    viewer = view.Viewer([("frames", np.concatenate([frames, shapes.roll(V, 0.3)[None]]), F)],
                         edge_quantity="lengths", backend="openGL_mock")
    assert viewer.n_frames == 4
    for k in (2, 3, 0):
        viewer.set_frame(k)
        painted = _buffer_values(viewer.items[0]["structure"].get_quantity_buffer("lengths", "values"))
        expected = to_nric(viewer.items[0]["frames"][k], topo)[: topo.n_edges].astype(np.float32)
        assert np.array_equal(painted, expected)
    viewer.show(3)  # the slider / play callback runs for three mock frames
    with pytest.raises(ValueError, match=r"frame: expected 0 <= frame < 4, got 4"):
        viewer.set_frame(4)


def test_screenshot_of_several_meshes(tmp_path):
    out = tmp_path / "shots" / "pair.png"
    meshes = [str(REPO / "data" / "plate" / "plate_rolledA.ply"), str(REPO / "data" / "bar" / "bar_twisted.ply")]
    code = view.main([*meshes, "--screenshot", str(out), "--backend", "openGL_mock"])
    assert code == 0 and out.read_bytes()[:8] == PNG_MAGIC


def test_screenshot_of_a_frame_folder(tmp_path):
    V, F = shapes.cylinder(8, 3)
    for k, angle in enumerate((0.0, 0.5, 1.0)):
        save_mesh(tmp_path / f"frame_{k:03d}.ply", shapes.bend(V, angle), F)
    out = tmp_path / "frame2.png"
    code = view.main(["--frames", str(tmp_path), "--frame", "2", "--screenshot", str(out), "--backend", "openGL_mock"])
    assert code == 0 and out.read_bytes()[:8] == PNG_MAGIC


def test_view_command_errors(tmp_path, capsys):
    assert view.main(["--frames", str(tmp_path), "--backend", "openGL_mock"]) == 2
    assert "no frame_NNN.ply files" in capsys.readouterr().err
    assert view.main(["--backend", "openGL_mock"]) == 2
    assert "give either MESH files or --frames DIR" in capsys.readouterr().err
    mesh = str(REPO / "data" / "plate" / "plate_rolledA.ply")
    assert view.main([mesh, "--frame", "5", "--backend", "openGL_mock", "--screenshot", str(tmp_path / "x.png")]) == 2
    assert "--frame must lie in [0, 1), got 5" in capsys.readouterr().err


def test_missing_polyscope_names_the_extra(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "polyscope", None)
    with pytest.raises(ImportError, match=r"pip install nric\[viz\]"):
        view.import_polyscope()
    assert view.main([str(REPO / "data" / "plate" / "plate_rolledA.ply")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install nric[viz]" in err
