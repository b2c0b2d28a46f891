"""The ``nric`` command, run in-process through ``nric_cli.main.main(argv)``."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import textwrap
import types

import numpy as np
import pytest
import torch
from conftest import REPO, TOL, bbox_diagonal, procedural_meshes, import_cli

from nric.coords import to_nric
from nric.io import load_mesh, save_mesh
from nric.topology import Topology


import_cli()
from nric_cli import main as cli  # noqa: E402

PLATE_A = REPO / "data" / "plate" / "plate_rolledA.ply"
PLATE_B = REPO / "data" / "plate" / "plate_rolledB.ply"


def run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code, err, *fragments):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("nric: error: ") and "Traceback" not in err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


@pytest.fixture
def torus_file(tmp_path):
    V, F = procedural_meshes()["torus"]
    path = tmp_path / "torus.ply"
    save_mesh(path, V, F)
    return path


@pytest.fixture(autouse=True)
def _restore_torch_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


# =========================================================================== help, version, registry
_HELP_PROBE = textwrap.dedent("""
    import importlib.util, sys
    before = set(sys.modules)
    sys.path.insert(0, {repo!r})
    try:
        import nric_cli
    except ImportError:
        spec = importlib.util.spec_from_file_location("nric_cli", {init!r}, submodule_search_locations=[{cli!r}])
        module = importlib.util.module_from_spec(spec)
        sys.modules["nric_cli"] = module
        spec.loader.exec_module(module)
    from nric_cli.main import main
    code = main({argv!r})
    loaded = {{name.split(".")[0] for name in set(sys.modules) - before}}
    outside = sorted(n for n in loaded if n not in sys.stdlib_module_names and n != "nric_cli" and not n.startswith("_"))
    print("RESULT", code, ",".join(outside) or "-")
""")


# Help and version must stay instant however large the library grows: that holds as long as they load the
# standard library and the CLI's own modules only (numpy alone takes ~0.1 s, torch ~1 s), which is checked
# here instead of a wall time that would depend on the machine.
@pytest.mark.parametrize("argv", [["--help"], ["info", "--help"], ["decode", "--help"], ["interpolate", "--help"],
                                  ["view", "--help"], ["--version"]])
def test_help_and_version_load_only_the_standard_library(argv):
    script = _HELP_PROBE.format(repo=str(REPO), init=str(REPO / "cli" / "__init__.py"), cli=str(REPO / "cli"),
                                argv=argv)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    result = proc.stdout.strip().splitlines()[-1].split()
    assert result[0] == "RESULT" and result[1] == "0", proc.stdout + proc.stderr
    assert result[2] == "-", f"{' '.join(argv)} imported {result[2]}"


def test_version(capsys):
    code, out, _ = run(capsys, "--version")
    assert code == 0 and out.startswith("nric ")


def test_a_new_command_module_only_needs_add_parsers(capsys, monkeypatch):
    seen = {}

    def handler(args):
        seen["name"] = args.name
        return 0

    module = types.ModuleType("nric_cli.commands_hello")
    module.add_parsers = lambda sub: cli.add_command(sub, "hello", handler, help="say hello").add_argument("name")
    monkeypatch.setitem(sys.modules, "nric_cli.commands_hello", module)
    monkeypatch.setattr(cli, "COMMAND_MODULES", ("commands_core", "commands_hello", "not_written_yet"))
    code, _, _ = run(capsys, "hello", "world")
    assert code == 0 and seen == {"name": "world"}


# =========================================================================== info
def test_info_json_reports_topology_and_geometry(capsys, torus_file):
    code, out, err = run(capsys, "info", "--json", torus_file)
    assert code == 0 and err == ""
    report = json.loads(out)
    V, F = load_mesh(torus_file)
    topo = Topology.from_faces(F)
    for key, value in topo.summary().items():
        assert report[key] == value, key
    assert report["genus"] == 1 and report["valid"] is True
    assert report["bbox_min"] == V.min(0).tolist() and report["bbox_max"] == V.max(0).tolist()
    lengths = np.linalg.norm(V[topo.edges[:, 1]] - V[topo.edges[:, 0]], axis=1)
    assert report["mean_edge_length"] == pytest.approx(lengths.mean(), rel=1e-14)


def test_info_text(capsys):
    code, out, _ = run(capsys, "info", PLATE_A)
    assert code == 0
    rows = dict(line.split(None, 1) if not line.startswith(("boundary", "interior", "euler", "consistently",
                                                            "bounding", "edge length", "surface"))
                else (line[:22].strip(), line[22:].strip()) for line in out.strip().splitlines())
    topo = Topology.from_faces(load_mesh(PLATE_A)[1])
    assert rows["vertices"].strip() == str(topo.n_vertices) and rows["edges"].strip() == str(topo.n_edges)
    assert rows["boundary loops"] == str(topo.n_boundary_loops)
    assert rows["interior vertices"] == str(topo.n_interior_vertices)
    assert rows["manifold"].strip() == "yes" and rows["consistently oriented"] == "yes"


def test_info_on_an_invalid_mesh_reports_and_exits_2(capsys, tmp_path):
    V, F = procedural_meshes()["octahedron"]
    F = F.copy()
    F[2] = F[2, ::-1]
    path = tmp_path / "flipped.obj"
    save_mesh(path, V, F)
    code, out, err = run(capsys, "info", "--json", path)
    report = json.loads(out)
    assert report["valid"] is False and "same direction" in report["problem"]
    assert report["n_vertices"] == len(V) and report["n_faces"] == len(F)
    assert_one_line_error(code, err, "flipped.obj", "same direction")


# =========================================================================== encode / decode
def test_encode_writes_lengths_dihedrals_edges_faces(capsys, torus_file, tmp_path):
    out_path = tmp_path / "sub" / "z.npz"
    code, _, err = run(capsys, "encode", torus_file, "-o", out_path)
    assert code == 0 and "wrote" in err
    V, F = load_mesh(torus_file)
    topo = Topology.from_faces(F)
    z = to_nric(V, topo)
    with np.load(out_path, allow_pickle=False) as data:
        assert sorted(data.files) == ["dihedrals", "edges", "faces", "lengths"]
        assert np.array_equal(data["lengths"], z[: topo.n_edges])
        assert np.array_equal(data["dihedrals"], z[topo.n_edges:])
        assert np.array_equal(data["edges"], topo.edges) and np.array_equal(data["faces"], F)
    assert [p.name for p in out_path.parent.iterdir()] == ["z.npz"]  # no temporary left behind


@pytest.mark.parametrize("method,tol", [("frames", TOL.roundtrip_frames), ("least-squares", TOL.roundtrip_lsq)])
@pytest.mark.parametrize("mesh", ["plate", "torus"])
def test_encode_decode_round_trip(capsys, tmp_path, torus_file, mesh, method, tol):
    source = PLATE_A if mesh == "plate" else torus_file
    z_path, out_path = tmp_path / "z.npz", tmp_path / "out.obj"
    assert run(capsys, "encode", source, "-o", z_path)[0] == 0
    code, _, err = run(capsys, "decode", z_path, "--like", source, "-o", out_path, "--method", method)
    assert code == 0, err
    V, F = load_mesh(source)
    V_out, F_out = load_mesh(out_path)
    assert np.array_equal(F_out, F)
    assert np.abs(V_out - V).max() <= tol * bbox_diagonal(V)


def test_decode_refuses_a_mismatched_like_mesh(capsys, tmp_path, torus_file):
    z_path = tmp_path / "z.npz"
    run(capsys, "encode", PLATE_A, "-o", z_path)
    code, _, err = run(capsys, "decode", z_path, "--like", torus_file, "-o", tmp_path / "o.ply")
    assert_one_line_error(code, err, "must share connectivity", str(z_path), str(torus_file))
    assert not (tmp_path / "o.ply").exists()


def test_decode_refuses_edited_edge_slots(capsys, tmp_path):
    z_path, bad = tmp_path / "z.npz", tmp_path / "bad.npz"
    run(capsys, "encode", PLATE_A, "-o", z_path)
    with np.load(z_path) as data:
        arrays = dict(data)
    arrays["edges"] = arrays["edges"][::-1].copy()
    np.savez(bad, **arrays)
    code, _, err = run(capsys, "decode", bad, "--like", PLATE_A, "-o", tmp_path / "o.ply")
    assert_one_line_error(code, err, "edge slots", "slot 0")


# =========================================================================== user errors
def _user_error_cases(tmp_path):
    quad = tmp_path / "quad.obj"
    quad.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    not_npz = tmp_path / "z.npz"
    not_npz.write_text("hello")
    incomplete = tmp_path / "partial.npz"
    np.savez(incomplete, lengths=np.ones(3))
    return {
        "missing file": (["info", tmp_path / "absent.ply"], ["absent.ply", "not found"]),
        "quad face": (["encode", quad, "-o", tmp_path / "q.npz"], ["quad.obj", "face 0", "4 vertices"]),
        "unknown format": (["info", not_npz], ["unknown mesh format '.npz'"]),
        "missing -o": (["encode", PLATE_A], ["required", "-o/--output", "nric encode --help"]),
        "unknown command": (["interpolat"], ["invalid choice"]),
        "unknown option": (["info", PLATE_A, "--jsn"], ["unrecognized arguments: --jsn"]),
        "bad method": (["decode", not_npz, "--like", PLATE_A, "-o", "x.ply", "--method", "magic"], ["invalid choice"]),
        "overwrite input": (["encode", PLATE_A, "-o", PLATE_A], ["refusing to overwrite"]),
        "not an npz": (["decode", not_npz, "--like", PLATE_A, "-o", tmp_path / "o.ply"], ["not an NRIC archive"]),
        "incomplete npz": (["decode", incomplete, "--like", PLATE_A, "-o", tmp_path / "o.ply"], ["missing arrays"]),
        "mismatch": (["view", "--animate", PLATE_A, REPO / "data" / "bar" / "bar_straight.ply",
                      "--backend", "openGL_mock", "--screenshot", tmp_path / "s.png"], ["must share connectivity"]),
    }


USER_ERROR_CASES = ["missing file", "quad face", "unknown format", "missing -o", "unknown command", "unknown option",
                    "bad method", "overwrite input", "not an npz", "incomplete npz", "mismatch"]


@pytest.mark.parametrize("case", USER_ERROR_CASES)
def test_user_errors_give_one_line_and_exit_code_2(capsys, tmp_path, monkeypatch, case):
    monkeypatch.chdir(tmp_path)
    argv, fragments = _user_error_cases(tmp_path)[case]
    code, _, err = run(capsys, *argv)
    assert_one_line_error(code, err, *fragments)


def test_bad_thread_setting_is_a_user_error(capsys, monkeypatch, tmp_path):
    monkeypatch.setenv("NRIC_NUM_THREADS", "many")
    code, _, err = run(capsys, "encode", PLATE_A, "-o", tmp_path / "z.npz")
    assert_one_line_error(code, err, "NRIC_NUM_THREADS", "'many'")


@pytest.mark.parametrize("env,expected", [(None, 1), ("2", 2)])
def test_torch_threads_follow_the_environment(capsys, monkeypatch, tmp_path, env, expected):
    if env is None:
        monkeypatch.delenv("NRIC_NUM_THREADS", raising=False)
    else:
        monkeypatch.setenv("NRIC_NUM_THREADS", env)
    torch.set_num_threads(3)
    assert run(capsys, "encode", PLATE_A, "-o", tmp_path / "z.npz")[0] == 0
    assert torch.get_num_threads() == expected


def test_quiet_and_verbose(capsys, tmp_path):
    logger = logging.getLogger("nric")
    handlers, level = list(logger.handlers), logger.level
    code, _, err = run(capsys, "-q", "encode", PLATE_A, "-o", tmp_path / "z.npz")
    assert logger.handlers == handlers and logger.level == level  # in-process runs leave logging as found
    assert code == 0 and err == ""
    code, _, err = run(capsys, "encode", "-vv", tmp_path / "absent.ply", "-o", tmp_path / "y.npz")
    assert code == 2 and "Traceback" in err and err.strip().splitlines()[-1].startswith("nric: error: ")


def test_internal_errors_are_not_disguised_as_user_errors(capsys, monkeypatch):
    def broken(args):
        raise RuntimeError("a bug")

    module = types.ModuleType("nric_cli.commands_broken")
    module.add_parsers = lambda sub: cli.add_command(sub, "broken", broken, help="raise")
    monkeypatch.setitem(sys.modules, "nric_cli.commands_broken", module)
    monkeypatch.setattr(cli, "COMMAND_MODULES", ("commands_broken",))
    # One line, its own exit code 3, and the traceback with -vv; never a bare traceback.
    assert cli.main(["broken"]) == 3
    err = capsys.readouterr().err
    assert err.startswith("nric: error: internal error RuntimeError: a bug") and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert cli.main(["-vv", "broken"]) == 3
    assert "Traceback" in capsys.readouterr().err


def test_is_user_error_classification():
    from nric.errors import InadmissibleNRICError, TopologyMismatchError

    assert cli.is_user_error(TopologyMismatchError("x")) and cli.is_user_error(InadmissibleNRICError("x"))
    assert cli.is_user_error(FileNotFoundError(2, "gone", "f.ply")) and cli.is_user_error(cli.UserError("x"))
    assert not cli.is_user_error(ValueError("plain")) and not cli.is_user_error(KeyError("k"))
    assert cli.one_line(FileNotFoundError(2, "mesh file not found", "a.ply")) == "a.ply: mesh file not found"
    assert os.linesep not in cli.one_line(ValueError("two\nlines"))
