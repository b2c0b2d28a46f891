"""Resampling a solved path: nodes bit for bit, exact geodesic subdivision, the NRIC spline and its error."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nric import shapes
from nric.errors import NRICError
from nric.space import ShapeSpace


@pytest.fixture(scope="module")
def sheet():
    """A 4 x 4 sheet bent by 1.5 rad, its space and the geodesics of 2 and 4 steps."""
    V, F = shapes.grid(4, 4)
    space = ShapeSpace(F)
    C = shapes.bend(V, 1.5, axis=1)
    return {"A": V, "C": C, "F": F, "space": space, 2: space.interpolate(V, C, 2), 4: space.interpolate(V, C, 4)}


def test_resample_at_the_nodes_returns_the_nodes(sheet):
    path = sheet[4]
    for mode in ("exact", "spline"):
        result = sheet["space"].resample(path, 5, mode=mode)
        assert result.success, result.message
        assert np.array_equal(result.vertices, path.vertices)
        assert np.array_equal(result.z, path.z)
        assert result.nodes.tolist() == [0, 1, 2, 3, 4]
        assert result.path_energy == pytest.approx(path.path_energy, rel=1e-12)
    # Every second frame of 2 K + 1 is a node, found in integers (no rounding of j / (N - 1) decides it).
    result = sheet["space"].resample(path, 9, mode="spline")
    assert np.array_equal(result.vertices[::2], path.vertices)
    assert np.array_equal(result.z[::2], path.z)
    assert result.nodes.tolist() == [0, -1, 1, -1, 2, -1, 3, -1, 4]


def test_positions_in_nodes_out(sheet):
    # A path given as positions: the nodes come back bit for bit, the dihedrals unwrapped along the path.
    frames = sheet[2].vertices
    result = sheet["space"].resample(frames, 3)
    assert np.array_equal(result.vertices, frames)


def test_exact_midpoint_is_the_segments_two_step_midpoint(sheet):
    space, path = sheet["space"], sheet[2]
    result = space.resample(path, 5)
    assert result.success, result.message
    w = path.settings["bending_weight"]
    for s in range(2):  # loop over segments
        mid = space.interpolate(path.vertices[s], path.vertices[s + 1], 2, bending_weight=w)
        assert np.array_equal(result.vertices[2 * s + 1], mid.vertices[1])
        assert np.array_equal(result.z[2 * s + 1], mid.z[1])


def test_exact_frames_off_the_midpoints(sheet):
    # 7 frames of 4 segments: nodes 0, 2, 4 at frames 0, 3, 6; the others at thirds of a 3-step subdivision.
    space, path = sheet["space"], sheet[4]
    result = space.resample(path, 7)
    assert result.nodes.tolist() == [0, -1, -1, 2, -1, -1, 4]
    w = path.settings["bending_weight"]
    sub = space.interpolate(path.vertices[0], path.vertices[1], 3, bending_weight=w)
    assert np.array_equal(result.vertices[1], sub.vertices[2])  # t = 1/6 = segment 0 at 2/3
    sub = space.interpolate(path.vertices[1], path.vertices[2], 3, bending_weight=w)
    assert np.array_equal(result.vertices[2], sub.vertices[1])  # t = 1/3 = segment 1 at 1/3


def test_spline_error_shrinks_with_k(sheet):
    space, errors = sheet["space"], []
    for K in (2, 4):
        result = space.resample(sheet[K], 9, mode="spline", error=True)
        assert result.success, result.message
        e = result.error
        assert e["vertex_deviation"][0] == 0.0 and e["vertex_deviation"][-1] == 0.0  # nodes: no error
        # The exact frames minimise each segment's energy with the nodes held: the spline's can only be higher.
        assert e["relative_energy_excess"] > -1e-9
        assert e["max_integrability_violation"] > 0  # the spline's NRIC is not integrable between the nodes
        errors.append(e["max_vertex_deviation"])
        json.dumps(result.report(), allow_nan=False)
    assert 0 < errors[0] < 1e-3
    assert errors[1] < errors[0] / 8  # fourth-order spline: measured 2.4e-5 -> 5.1e-7


def test_one_segment_spline_is_the_linear_blend(sheet):
    # Two nodes: the spline is the straight line in NRIC, reconstructed by least squares.
    space = sheet["space"]
    path = space.interpolate(sheet["A"], sheet["C"], 1)
    result = space.resample(path, 3, mode="spline")
    assert result.success, result.message
    assert np.array_equal(result.vertices[[0, 2]], path.vertices)
    target = 0.5 * (path.z[0] + path.z[1])
    E = space.topo.n_edges
    assert np.abs(result.z[1, :E] - target[:E]).max() < 0.05 * target[:E].mean()


def test_errors_name_the_argument(sheet):
    space, path = sheet["space"], sheet[2]
    for bad in (1, 2.5, True):
        with pytest.raises(NRICError, match="^n_frames"):
            space.resample(path, bad)
    with pytest.raises(NRICError, match="^mode"):
        space.resample(path, 5, mode="cubic")
    with pytest.raises(NRICError, match="^path"):
        space.resample(path.vertices[:, :3], 5)


def test_cli_interpolate_frames(tmp_path, capsys, sheet):
    from test_cli import assert_one_line_error, run

    from nric.io import load_mesh, save_mesh

    a, c = tmp_path / "A.ply", tmp_path / "C.ply"
    save_mesh(a, sheet["A"], sheet["F"])
    save_mesh(c, sheet["C"], sheet["F"])
    out = tmp_path / "out"
    code, _, err = run(capsys, "interpolate", a, c, "--steps", 2, "--out", out, "--frames", 5, "--resample",
                       "spline", "--resample-error", "--no-progress")
    assert code == 0, err
    report = json.loads((out / "report.json").read_text())
    assert report["frames"] == [f"frame_{k:03d}.ply" for k in range(5)]
    assert sorted(p.name for p in out.glob("frame_*")) == report["frames"]
    r = report["resample"]
    assert r["mode"] == "spline" and r["n_frames"] == 5 and r["nodes"] == [0, -1, 1, -1, 2]
    assert 0 < r["error"]["max_vertex_deviation"] < 1e-3
    assert "max vertex deviation" in err
    # The frames at the nodes are the path's shapes: frame 2 is the 2-step geodesic's middle shape.
    path = sheet["space"].interpolate(sheet["A"], sheet["C"], 2)
    V, _ = load_mesh(out / "frame_002.ply")
    assert np.array_equal(V, path.vertices[1])
    code, _, err = run(capsys, "interpolate", a, c, "--steps", 2, "--out", out, "--force", "--frames", 1)
    assert_one_line_error(code, err, "--frames")
    code, _, err = run(capsys, "interpolate", a, c, "--steps", 2, "--out", out, "--force", "--resample", "spline")
    assert_one_line_error(code, err, "--resample", "--frames")
