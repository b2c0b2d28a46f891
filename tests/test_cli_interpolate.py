"""``nric interpolate``: frames, report, safety of the output folder, user errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import SHARED_DATA
from test_cli import PLATE_A, PLATE_B, assert_one_line_error, run

from nric.geodesic import path_energy
from nric.io import load_mesh, save_mesh
from nric.topology import Topology


def test_writes_frames_and_report(tmp_path, capsys):
    out = tmp_path / "plate"
    code, _, err = run(capsys, "interpolate", PLATE_A, PLATE_B, "--steps", 4, "--out", out)
    assert code == 0, err
    names = sorted(p.name for p in out.iterdir())
    assert names == [f"frame_{k:03d}.ply" for k in range(5)] + ["report.json"]
    report = json.loads((out / "report.json").read_text())
    for key in ("method", "solver", "n_steps", "n_vertices", "n_edges", "n_faces", "path_energy", "step_energies",
                "max_integrability_violation", "iterations", "n_factorizations", "wall_time_s", "success",
                "message"):
        assert key in report
    assert report["success"] and report["n_steps"] == 4 and report["method"] == "geodesic"
    assert {"setup", "optimisation", "reconstruction"} <= set(report["wall_time_s"])
    # The path energy recomputed from the written frames agrees with the report.
    frames = [load_mesh(out / f"frame_{k:03d}.ply") for k in range(5)]
    V = np.stack([f[0] for f in frames])
    E, w = path_energy(V, Topology.from_faces(frames[0][1]))
    assert E == pytest.approx(report["path_energy"], rel=1e-10)
    A, _ = load_mesh(PLATE_A)
    B, _ = load_mesh(PLATE_B)
    assert np.array_equal(V[0], A) and np.array_equal(V[-1], B)
    assert "iteration" in err  # progress display on stderr


@pytest.mark.parametrize("method", ["linear", "nodal"])
def test_other_methods_and_obj(tmp_path, capsys, method):
    out = tmp_path / method
    code, _, err = run(capsys, "interpolate", PLATE_A, PLATE_B, "--steps", 2, "--out", out, "--method", method,
                       "--format", "obj", "--no-progress", "--report", tmp_path / f"{method}.json")
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == [f"frame_{k:03d}.obj" for k in range(3)]
    assert json.loads((tmp_path / f"{method}.json").read_text())["method"] == method


def test_refuses_non_empty_folder_unless_forced(tmp_path, capsys):
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    code, _, err = run(capsys, "interpolate", PLATE_A, PLATE_B, "--steps", 2, "--out", out)
    assert_one_line_error(code, err, "not empty", "--force")
    assert (out / "keep.txt").read_text() == "mine"
    code, _, err = run(capsys, "interpolate", PLATE_A, PLATE_B, "--steps", 2, "--out", out, "--force",
                       "--no-progress")
    assert code == 0, err
    assert not (out / "keep.txt").exists() and (out / "frame_002.ply").exists()


def test_report_in_a_new_folder(tmp_path, capsys):
    report = tmp_path / "reports" / "deep" / "r.json"
    code, _, err = run(capsys, "interpolate", PLATE_A, PLATE_B, "--steps", 2, "--out", tmp_path / "o", "--report",
                       report, "--no-progress")
    assert code == 0, err
    assert json.loads(report.read_text())["n_steps"] == 2 and not (tmp_path / "o" / "report.json").exists()


def test_never_replaces_a_folder_holding_an_input(tmp_path, capsys):
    folder = tmp_path / "inputs"
    folder.mkdir()
    a, b = folder / "a.ply", folder / "b.ply"
    for src, dst in ((PLATE_A, a), (PLATE_B, b)):
        V, F = load_mesh(src)
        save_mesh(dst, V, F)
    code, _, err = run(capsys, "interpolate", a, b, "--steps", 2, "--out", folder, "--force")
    assert_one_line_error(code, err, "input")
    assert a.exists() and b.exists()


def test_failed_run_leaves_nothing(tmp_path, capsys, monkeypatch):
    import nric.geodesic

    def boom(*args, **kwargs):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(nric.geodesic, "interpolate", boom)
    out = tmp_path / "never"
    code, _, err = run(capsys, "interpolate", PLATE_A, PLATE_B, "--steps", 2, "--out", out)
    assert code == 3 and "internal error RuntimeError: solver exploded" in err
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv, fragment", [
    (["--steps", "0"], "--steps"),
    (["--steps", "2", "--bending-weight", "-1"], "bending-weight"),
    (["--steps", "2", "--tol", "0"], "--tol"),
    (["--steps", "2", "--mu", "nan"], "finite"),
    (["--steps", "100000"], "--steps"),
])
def test_bad_arguments(tmp_path, capsys, argv, fragment):
    code, _, err = run(capsys, "interpolate", PLATE_A, PLATE_B, "--out", tmp_path / "o", *argv)
    assert_one_line_error(code, err, fragment)


def test_user_errors(tmp_path, capsys):
    code, _, err = run(capsys, "interpolate", tmp_path / "missing.ply", PLATE_B, "--steps", 2, "--out", tmp_path / "o")
    assert_one_line_error(code, err, "missing.ply")
    # Same vertex count, other faces: one quad's diagonal flipped.
    V, F = load_mesh(PLATE_A)
    topo = Topology.from_faces(F)
    e = int(np.flatnonzero((topo.edge_faces >= 0).all(1))[0])
    (i, j), (c, d) = topo.edges[e], topo.edge_opposite[e]
    flipped = F.copy()
    flipped[topo.edge_faces[e]] = [[c, i, d], [d, j, c]]  # the quad i-d-j-c cut along c-d instead of i-j
    other = tmp_path / "flipped.ply"
    save_mesh(other, load_mesh(PLATE_B)[0], flipped)
    code, _, err = run(capsys, "interpolate", PLATE_A, other, "--steps", 2, "--out", tmp_path / "o")
    assert_one_line_error(code, err, "connectivity", "flipped.ply")
    bad = tmp_path / "nonmanifold.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nv 0 -1 0\n"
                   "f 1 2 3\nf 2 1 4\nf 1 2 5\n")
    code, _, err = run(capsys, "interpolate", bad, bad, "--steps", 2, "--out", tmp_path / "o")
    assert_one_line_error(code, err, "non-manifold")
    assert not (tmp_path / "o").exists()


def test_not_converged_exit_code_one(tmp_path, capsys):
    out = tmp_path / "o"
    code, _, err = run(capsys, "interpolate", PLATE_A, PLATE_B, "--steps", 4, "--out", out, "--max-iter", 1,
                       "--no-progress")
    assert code == 1
    report = json.loads((out / "report.json").read_text())
    assert report["success"] is False and report["message"]


@pytest.mark.skipif(not (SHARED_DATA / "mismatch").is_dir(), reason="needs ../shared/data/mismatch")
def test_shared_mismatch_pair_is_refused(tmp_path, capsys):
    src, trg = SHARED_DATA / "mismatch" / "octa_src_small.ply", SHARED_DATA / "mismatch" / "octa_trg_small.ply"
    code, _, err = run(capsys, "interpolate", src, trg, "--steps", 2, "--out", tmp_path / "o")
    assert_one_line_error(code, err, "connectivity")


def test_start_from_takes_only_frames(tmp_path, capsys):
    """Screenshots and plots beside the frames are not frames (with or without the run's report)."""
    first = tmp_path / "first"
    assert run(capsys, "interpolate", PLATE_A, PLATE_B, "-K", 3, "--out", first, "--no-progress")[0] == 0
    (first / "frame_preview.png").write_bytes(b"\x89PNG not a mesh")
    (first / "frame_energy.ply").write_text("ply\n")
    for with_report in (True, False):
        if not with_report:
            (first / "report.json").unlink()
        out = tmp_path / f"again_{with_report}"
        code, _, err = run(capsys, "interpolate", PLATE_A, PLATE_B, "-K", 3, "--out", out, "--start-from", first,
                           "--no-progress")
        assert code == 0, err
        assert json.loads((out / "report.json").read_text())["iterations"] <= 1


def test_start_from_obj_frames_in_number_order(tmp_path, capsys):
    first = tmp_path / "first"
    assert run(capsys, "interpolate", PLATE_A, PLATE_B, "-K", 2, "--out", first, "--format", "obj",
               "--no-progress")[0] == 0
    (first / "report.json").unlink()
    from nric_cli.commands_interpolate import start_frame_files

    assert [p.name for p in start_frame_files(first, 2)] == ["frame_000.obj", "frame_001.obj", "frame_002.obj"]


def test_start_from_frames_checked_against_a(tmp_path, capsys):
    first = tmp_path / "first"
    assert run(capsys, "interpolate", PLATE_A, PLATE_B, "-K", 2, "--out", first, "--no-progress")[0] == 0
    V, F = load_mesh(first / "frame_001.ply")
    save_mesh(first / "frame_001.ply", V, F[:, ::-1].copy())  # every face flipped: another connectivity
    code, _, err = run(capsys, "interpolate", PLATE_A, PLATE_B, "-K", 2, "--out", tmp_path / "o", "--start-from",
                       first)
    assert_one_line_error(code, err, "frame_001.ply", "plate_rolledA.ply")


def test_force_keeps_the_old_results_until_the_new_are_in_place(tmp_path, capsys, monkeypatch):
    """A crash between removing the old folder and renaming the new one must not lose both."""
    import pathlib

    out = tmp_path / "out"
    assert run(capsys, "interpolate", PLATE_A, PLATE_B, "-K", 2, "--out", out, "--no-progress")[0] == 0
    old_report = (out / "report.json").read_text()
    real_rename = pathlib.Path.rename

    def rename(self, target):
        if pathlib.Path(target) == out and self.name.endswith(".tmp"):
            raise OSError(28, "No space left on device", str(target))
        return real_rename(self, target)

    monkeypatch.setattr(pathlib.Path, "rename", rename)
    code, _, err = run(capsys, "interpolate", PLATE_A, PLATE_B, "-K", 3, "--out", out, "--force", "--no-progress")
    assert code == 2 and "No space left" in err
    assert (out / "report.json").read_text() == old_report and (out / "frame_002.ply").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # nothing left aside, no temporary folder
    monkeypatch.undo()
    code, _, err = run(capsys, "interpolate", PLATE_A, PLATE_B, "-K", 3, "--out", out, "--force", "--no-progress")
    assert code == 0, err
    assert json.loads((out / "report.json").read_text())["n_steps"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
