"""``nric batch`` and :mod:`nric.batch` without Dask: tables, bad rows, resume, kills, all pairs, the API.

The Dask side (a real scheduler and workers) is in ``test_batch_dask.py``.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, SHARED_DATA, import_cli

from nric import batch, shapes
from nric.errors import NRICError
from nric.io import load_mesh, save_mesh

import_cli()
from nric_cli import main as cli

SQUARE = SHARED_DATA / "simple" / "square4.ply"
SQUARE_BENT = SHARED_DATA / "simple" / "square4_bent.ply"
OTHER = SHARED_DATA / "simple" / "double_square_bent.ply"  # another connectivity than the grids and squares


# =========================================================================== helpers (test_batch_dask uses them)
def make_meshes(folder: Path, amounts, n: int = 6, twist: float = 0.0) -> list[Path]:
    """Meshes of one connectivity: an n x n grid rolled by each amount (and twisted), written to ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    V, F = shapes.grid(n, n)
    paths = []
    for k, amount in enumerate(amounts):
        W = shapes.roll(V, amount)
        if twist:
            W = shapes.twist(W, twist * (k + 1) / len(amounts), axis=1)
        path = folder / f"pose{k:02d}.ply"
        save_mesh(path, W, F)
        paths.append(path)
    return paths


def write_table(path: Path, rows: list[dict]) -> Path:
    columns = []
    for row in rows:
        columns += [c for c in row if c not in columns]
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    return path


def read_summary(out: Path) -> dict:
    with open(out / "summary.csv", newline="") as fh:
        return {row["name"]: row for row in csv.DictReader(fh)}


def mtimes(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in sorted(folder.rglob("*")) if p.is_file()}


def cli_env(tmp_path: Path) -> dict:
    """Environment of a subprocess that runs ``python -m nric_cli`` from this checkout (installed or not)."""
    shim = tmp_path / "shim"
    shim.mkdir(exist_ok=True)
    if not (shim / "nric_cli").exists():
        (shim / "nric_cli").symlink_to(REPO / "cli", target_is_directory=True)
    env = dict(os.environ, NRIC_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([str(shim), str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])
    return env


def serial_energy(a, b, K, out: Path, *extra) -> float:
    """Path energy of ``nric interpolate a b -K K`` (in this process)."""
    assert cli.main(["interpolate", str(a), str(b), "-K", str(K), "--out", str(out), "--no-progress", "-q",
                     *extra]) == 0
    return json.loads((out / "report.json").read_text())["path_energy"]


def run_cli(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# =========================================================================== tables
def test_table_columns_aliases_defaults_and_relative_paths(tmp_path):
    a, b = make_meshes(tmp_path / "m", [0.1, 0.2])
    table = write_table(tmp_path / "jobs.csv", [
        {"A": "m/pose00.ply", "B": "m/pose01.ply", "K": "3", "--bending-weight": "2e-3", "lambda": "2",
         "Isometric": "false", "full": "yes", "out": ""},
        {"A": str(a), "B": str(b), "K": "", "--bending-weight": "", "lambda": "", "Isometric": "", "full": "",
         "out": "second"},
    ])
    jobs = batch.read_jobs(table, defaults={"steps": 2, "method": "linear"})
    assert [j.error for j in jobs] == [None, None]
    first, second = jobs
    assert first.name == "pose00__pose01_K3" and second.name == "second"
    assert first.inputs == (str(tmp_path / "m" / "pose00.ply"), str(tmp_path / "m" / "pose01.ply"))
    assert first.n_steps == 3 and second.n_steps == 2  # the cell overrides the default
    assert first.options == {"bending_weight": 2e-3, "lam": 2.0, "isometric": False, "full": True,
                             "method": "linear"}
    assert second.options == {"method": "linear"}


def test_unknown_column_is_an_error_of_the_table(tmp_path):
    table = write_table(tmp_path / "jobs.csv", [{"a": "x.ply", "b": "y.ply", "K": 2, "colour": "red"}])
    with pytest.raises(NRICError, match="unknown column 'colour'"):
        batch.read_jobs(table)


@pytest.mark.parametrize("row, message", [
    ({"a": "x.ply", "b": "y.ply", "K": "two"}, "K must be an integer"),
    ({"a": "x.ply", "K": 2}, "needs columns a and b"),
    ({"a": "x.ply", "b": "y.ply"}, "needs K"),
    ({"a": "x.ply", "b": "y.ply", "K": 0}, "n_steps must be between 1 and 10000"),
    ({"a": "x.ply", "b": "y.ply", "K": 2, "method": "spline"}, "method must be one of"),
    ({"a": "x.ply", "b": "y.ply", "K": 2, "max_time": "-1"}, "max_time"),
    ({"a": "x.ply", "b": "y.ply", "K": 2, "isometric": "maybe"}, "isometric must be true or false"),
    ({"a": "x.ply", "b": "y.ply", "K": 2, "tol_constraint": "1e-9"}, "does not apply to interpolate"),
    ({"a": "x.ply", "b": "y.ply", "K": 2, "kind": "morph"}, "kind must be one of"),
    ({"a": "x.ply", "b": "y.ply", "K": 2, "out": "../elsewhere"}, "plain folder name"),
    ({"kind": "mean", "weights": "1;1", "meshes": "x.ply;y.ply;z.ply"}, "weights"),
])
def test_bad_row_is_a_failed_job_with_one_line(row, message):
    (job,) = batch.jobs_from_rows([row])
    assert job.error is not None and message in job.error and "\n" not in job.error, job.error
    assert job.error.startswith("row 1: ")


def test_duplicate_job_folders_fail_the_later_row():
    rows = [{"a": "x.ply", "b": "y.ply", "K": 2}, {"a": "x.ply", "b": "y.ply", "K": 2, "method": "linear"}]
    first, second = batch.jobs_from_rows(rows)
    assert first.error is None and first.name == "x__y_K2"
    assert "also the folder of row 1" in second.error and second.name != first.name


def test_job_hash_follows_content_and_options_not_names(tmp_path):
    a, b = make_meshes(tmp_path / "m", [0.1, 0.2])
    (job,) = batch.jobs_from_rows([{"a": a, "b": b, "K": 2}])
    copy = tmp_path / "copy.ply"
    copy.write_bytes(a.read_bytes())
    (moved,) = batch.jobs_from_rows([{"a": copy, "b": b, "K": 2}])
    (other,) = batch.jobs_from_rows([{"a": a, "b": b, "K": 2, "mu": 2}])
    assert batch.job_hash(job) == batch.job_hash(moved) != batch.job_hash(other)
    a.write_bytes(b.read_bytes())
    assert batch.job_hash(job) != batch.job_hash(moved)


# =========================================================================== the command
def test_batch_writes_what_interpolate_writes_and_bad_rows_fail_alone(tmp_path, capsys):
    paths = make_meshes(tmp_path / "m", [0.05, 0.15, 0.25])
    table = write_table(tmp_path / "jobs.csv", [
        {"a": paths[0], "b": paths[1], "K": 2, "method": "", "out": "p01"},
        {"a": paths[1], "b": paths[2], "K": 3, "method": "", "out": "p12"},
        {"a": SQUARE, "b": SQUARE_BENT, "K": 2, "method": "linear", "out": "square"},
        {"a": tmp_path / "missing.ply", "b": paths[1], "K": 2, "method": "", "out": "missing"},
        {"a": paths[0], "b": OTHER, "K": 2, "method": "", "out": "mismatch"},
        {"a": paths[0], "b": paths[1], "K": 2, "method": "spline", "out": "bad_option"},
    ])
    out = tmp_path / "out"
    code, _, err = run_cli(capsys, "batch", table, "--out", out, "--serial", "--no-progress")
    assert code == 1, err
    summary = read_summary(out)
    assert [summary[n]["status"] for n in ("p01", "p12", "square")] == ["done"] * 3
    assert {n: summary[n]["status"] for n in ("missing", "mismatch", "bad_option")} == dict.fromkeys(
        ("missing", "mismatch", "bad_option"), "failed")
    assert summary["missing"]["message"] == f"{tmp_path / 'missing.ply'}: No such file or directory"
    assert "must share connectivity" in summary["mismatch"]["message"]
    assert "method must be one of" in summary["bad_option"]["message"]
    assert "job mismatch failed" in err and "3 done" in err and "3 failed" in err
    assert sorted(p.name for p in out.iterdir()) == ["p01", "p12", "square", "summary.csv"] + (
        ["summary.parquet"] if (out / "summary.parquet").exists() else [])
    # Exactly what nric interpolate writes: the same frames (bytes) and report (but for timings and the batch key).
    for name, (a, b, K, extra) in {"p01": (paths[0], paths[1], 2, ()), "p12": (paths[1], paths[2], 3, ()),
                                   "square": (SQUARE, SQUARE_BENT, 2, ("--method", "linear"))}.items():
        ref = tmp_path / f"ref_{name}"
        energy = serial_energy(a, b, K, ref, *extra)
        got = json.loads((out / name / "report.json").read_text())
        want = json.loads((ref / "report.json").read_text())
        assert abs(got["path_energy"] - energy) <= 1e-12 * max(1.0, abs(energy))
        assert abs(float(summary[name]["path_energy"]) - energy) <= 1e-12 * max(1.0, abs(energy))
        assert float(summary[name]["geodesic_length"]) == pytest.approx(np.sqrt(energy), rel=1e-12)
        assert got["batch"]["job_hash"] == summary[name]["job_hash"]
        for key in ("wall_time_s", "batch", "history"):
            got.pop(key, None), want.pop(key, None)
        # The same report and frames, to rounding: a full CI run once saw the batch's K = 3 solve end 7e-16 apart
        # from the separate one (no test may hinge on the last bits).
        assert_same_numbers(got, want)
        for frame in want["frames"]:
            (V1, F1), (V2, F2) = load_mesh(out / name / frame), load_mesh(ref / frame)
            assert np.array_equal(F1, F2) and np.allclose(V1, V2, rtol=0, atol=1e-12 * max(1.0, np.abs(V2).max()))


def assert_same_numbers(got, want, path="report"):
    """``got == want`` for JSON values, floats to 1e-12 relative."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), path
        for key in want:
            assert_same_numbers(got[key], want[key], f"{path}.{key}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), path
        for k, (a, b) in enumerate(zip(got, want)):
            assert_same_numbers(a, b, f"{path}[{k}]")
    elif isinstance(want, float) and not isinstance(want, bool):
        assert got == pytest.approx(want, rel=1e-12, abs=1e-300), path
    else:
        assert got == want, path


def test_rerun_skips_finished_jobs_and_reruns_changed_ones(tmp_path, capsys):
    paths = make_meshes(tmp_path / "m", [0.05, 0.15, 0.25])
    rows = [{"a": paths[0], "b": paths[1], "K": 2, "out": "p01"}, {"a": paths[1], "b": paths[2], "K": 2, "out": "p12"},
            {"a": tmp_path / "late.ply", "b": paths[2], "K": 2, "out": "late"}]
    table = write_table(tmp_path / "jobs.csv", rows)
    out = tmp_path / "out"
    assert run_cli(capsys, "batch", table, "--out", out, "--serial")[0] == 1  # late.ply is missing
    before = {n: mtimes(out / n) for n in ("p01", "p12")}
    (tmp_path / "late.ply").write_bytes(paths[0].read_bytes())  # the missing input appears
    time.sleep(0.01)
    code, _, err = run_cli(capsys, "batch", table, "--out", out, "--serial")
    assert code == 0, err
    summary = read_summary(out)
    assert [summary[n]["status"] for n in ("p01", "p12", "late")] == ["skipped", "skipped", "done"]
    assert {n: mtimes(out / n) for n in ("p01", "p12")} == before  # untouched
    assert summary["p01"]["path_energy"] != "" and "1 done, 2 skipped" in err
    # An input whose content changed, or an option: that job again, the other kept.
    rows[1]["mu"] = 2
    write_table(table, rows)
    assert run_cli(capsys, "batch", table, "--out", out, "--serial")[0] == 0
    summary = read_summary(out)
    assert [summary[n]["status"] for n in ("p01", "p12", "late")] == ["skipped", "done", "skipped"]
    assert mtimes(out / "p01") == before["p01"] and mtimes(out / "p12") != before["p12"]
    assert json.loads((out / "p12" / "report.json").read_text())["settings"]["mu"] == 2.0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_killed_batch_reruns_the_rest_and_keeps_what_was_written(tmp_path, sig, capsys):
    paths = make_meshes(tmp_path / "m", [0.1, 0.2, 0.3, 0.35, 0.4, 0.45, 0.5], n=14, twist=0.5)
    rows = [{"a": paths[0], "b": p, "K": 5, "out": f"job{k}"} for k, p in enumerate(paths[1:])]
    table = write_table(tmp_path / "jobs.csv", rows)
    out = tmp_path / "out"
    # SIGINT at its default in the batch process: a test run started in the background by a shell without job
    # control ignores SIGINT, children inherit that, and Python then installs no KeyboardInterrupt handler (the
    # batch would run to its end).
    proc = subprocess.Popen([sys.executable, "-m", "nric_cli", "batch", str(table), "--out", str(out), "--serial",
                             "--no-progress"], env=cli_env(tmp_path), stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 60
        while not any((out / r["out"] / "report.json").exists() for r in rows):
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.poll() else ""
            time.sleep(0.02)
        proc.send_signal(sig)
        code = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = proc.stderr.read()
    assert code == (130 if sig == signal.SIGINT else -signal.SIGKILL), err
    finished = [r["out"] for r in rows if (out / r["out"]).exists()]
    assert 1 <= len(finished) < len(rows), finished
    assert all((out / n / "report.json").is_file() for n in finished)  # whole results only
    if sig == signal.SIGINT:  # the summary of what finished is there, the rest marked as not run
        summary = read_summary(out)
        assert {n for n, r in summary.items() if r["status"] == "done"} == set(finished)
        assert {r["status"] for n, r in summary.items() if n not in finished} == {"not_run"}
    before = {n: mtimes(out / n) for n in finished}
    code, _, err = run_cli(capsys, "batch", table, "--out", out, "--serial")
    assert code == 0, err
    summary = read_summary(out)
    assert {n for n, r in summary.items() if r["status"] == "skipped"} == set(finished)
    assert {n for n, r in summary.items() if r["status"] == "done"} == {r["out"] for r in rows} - set(finished)
    assert {n: mtimes(out / n) for n in finished} == before
    assert not list(out.glob(".*"))  # no temporary folder left behind


def test_without_distributed_the_batch_runs_serially_and_says_so(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    table = write_table(tmp_path / "jobs.csv", [{"a": SQUARE, "b": SQUARE_BENT, "K": k} for k in (2, 3)])
    code, _, err = run_cli(capsys, "batch", table, "--out", tmp_path / "out", "--workers", "2")
    assert code == 0, err
    assert "distributed is not installed" in err and "serially in this process" in err
    assert [r["status"] for r in read_summary(tmp_path / "out").values()] == ["done", "done"]
    code, _, err = run_cli(capsys, "batch", table, "--out", tmp_path / "out2", "--scheduler", "tcp://127.0.0.1:1")
    assert code == 2 and "--scheduler needs Dask's distributed" in err


@pytest.mark.parametrize("argv, message", [
    (["--out", "OUT"], "give either PAIRS.csv or --all-pairs"),
    (["TABLE", "--all-pairs", "M", "-K", "2", "--out", "OUT"], "give either PAIRS.csv or --all-pairs"),
    (["--all-pairs", "M", "--out", "OUT"], "--all-pairs needs --steps"),
    (["NOTHERE.csv", "--out", "OUT"], "NOTHERE.csv: no such file"),
    (["TABLE", "--out", "OUT", "--set", "method"], "--set expects NAME=VALUE"),
    (["TABLE", "--out", "OUT", "--workers", "0"], "--workers must be at least 1"),
    (["TABLE", "--out", "OUT", "--max-memory", "-1"], "--max-memory must be a positive"),
    (["TABLE", "--out", "OUT", "--serial", "--workers", "2"], "--serial runs in this process"),
    (["TABLE", "--out", "OUT", "--symmetric"], "--symmetric applies with --all-pairs"),
    (["TABLE", "--out", "OUT", "--set", "colour=red"], "unknown column 'colour'"),
    (["--all-pairs", "M", "-K", "2", "--out", "OUT", "--set", "method=spline"], "method must be one of"),
    (["--all-pairs", "MIXED", "-K", "2", "--out", "OUT"], "must share connectivity"),
])
def test_mistakes_in_the_command_are_one_line_and_exit_2(tmp_path, capsys, argv, message):
    make_meshes(tmp_path / "M", [0.1, 0.2])
    make_meshes(tmp_path / "MIXED", [0.1, 0.2])
    (tmp_path / "MIXED" / "zz.ply").write_bytes(OTHER.read_bytes())
    table = write_table(tmp_path / "TABLE", [{"a": SQUARE, "b": SQUARE_BENT, "K": 2}])
    names = {"OUT": tmp_path / "out", "M": tmp_path / "M", "MIXED": tmp_path / "MIXED", "TABLE": table,
             "NOTHERE.csv": tmp_path / "NOTHERE.csv"}
    code, _, err = run_cli(capsys, "batch", *[names.get(a, a) for a in argv])
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("nric: error: ") and message in lines[0], err


# =========================================================================== all pairs
def test_all_pairs_of_19_meshes(tmp_path, capsys):
    folder = tmp_path / "poses"
    make_meshes(folder, np.linspace(0.0, 0.3, 19), n=2)
    out = tmp_path / "out"
    code, _, err = run_cli(capsys, "batch", "--all-pairs", folder, "-K", "2", "--symmetric", "--out", out,
                           "--serial")
    assert code == 0, err
    energy = np.load(out / "energy_matrix.npy")
    length = np.load(out / "length_matrix.npy")
    assert energy.shape == (19, 19) and np.all(np.isfinite(energy))
    assert np.array_equal(np.diag(energy), np.zeros(19)) and np.array_equal(energy, energy.T)  # mirrored
    assert np.array_equal(length, np.sqrt(energy))
    off = energy[~np.eye(19, dtype=bool)]
    assert np.all(off > 0)
    summary = read_summary(out)
    assert len(summary) == 19 * 18 // 2 and {r["status"] for r in summary.values()} == {"done"}
    assert float(summary["pose03__pose11"]["path_energy"]) == energy[3, 11] == energy[11, 3]
    with open(out / "energy_matrix.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["", *[f"pose{k:02d}" for k in range(19)]] and rows[4][0] == "pose03"
    assert float(rows[4][12]) == energy[3, 11]
    # Farther poses are farther apart (rolled by more).
    assert energy[0, 18] > energy[0, 9] > energy[0, 1]


def test_distance_matrix_both_orders(tmp_path):
    paths = make_meshes(tmp_path / "m", [0.0, 0.15, 0.3], n=3, twist=0.4)
    dm = batch.distance_matrix(paths, 2, out=tmp_path / "out")
    assert dm.names == ["pose00", "pose01", "pose02"] and not dm.symmetric
    assert np.array_equal(np.diag(dm.energy), np.zeros(3))
    assert len(dm.summary) == 6 and all(r["status"] == "done" for r in dm.summary)
    off = ~np.eye(3, dtype=bool)
    # W is not symmetric: the two orders differ, a little.
    assert not np.array_equal(dm.energy, dm.energy.T)
    np.testing.assert_allclose(dm.energy, dm.energy.T, rtol=0.05)  # measured 0.9 %
    assert np.all(dm.energy[off] > 0)
    for rec in dm.summary:
        report = json.loads((Path(rec["folder"]) / "report.json").read_text())
        i, j = (dm.names.index(n) for n in rec["name"].split("__"))
        assert dm.energy[i, j] == report["path_energy"]
    assert np.array_equal(np.load(tmp_path / "out" / "energy_matrix.npy"), dm.energy)
    # Without out: a temporary folder, removed.
    again = batch.distance_matrix(paths, 2)
    np.testing.assert_allclose(again.energy, dm.energy, rtol=1e-12, atol=0)
    assert not Path(again.summary[0]["folder"]).exists()


# =========================================================================== the API, means and extrapolations
def test_run_api_records_mean_and_extrapolate_rows(tmp_path):
    paths = make_meshes(tmp_path / "m", [0.05, 0.1, 0.2])
    rows = [{"a": paths[0], "b": paths[2], "K": 2},
            {"kind": "mean", "meshes": ";".join(str(p) for p in paths), "out": "the_mean"},
            {"kind": "extrapolate", "a": paths[0], "b": paths[1], "K": 3}]
    out = tmp_path / "out"
    recs = batch.run(rows, out=out, records=True)
    assert [r["status"] for r in recs] == ["done"] * 3, recs
    assert [r["kind"] for r in recs] == ["interpolate", "mean", "extrapolate"]
    assert sorted(p.name for p in (out / "the_mean").iterdir()) == ["mean.ply", "report.json"]
    mean_report = json.loads((out / "the_mean" / "report.json").read_text())
    assert recs[1]["energy"] == mean_report["energy"] and recs[1]["path_energy"] is None
    ex = json.loads((out / "extrapolate_pose00__pose01_N3" / "report.json").read_text())
    assert ex["method"] == "extrapolate" and len(ex["frames"]) == 4
    assert recs[2]["path_energy"] == pytest.approx(3 * sum(ex["step_energies"]), rel=1e-12)
    # The same as nric mean computes.
    assert cli.main(["mean", *map(str, paths), "--out", str(tmp_path / "ref.ply"), "--no-progress", "-q"]) == 0
    ref = json.loads((tmp_path / "ref.json").read_text())
    assert abs(ref["energy"] - mean_report["energy"]) <= 1e-12 * abs(ref["energy"])
    again = batch.run(rows, out=out)  # a DataFrame where pandas is installed
    statuses = list(again["status"]) if hasattr(again, "columns") else [r["status"] for r in again]
    assert statuses == ["skipped"] * 3


def test_a_second_attempt_keeps_the_first_result(tmp_path):
    """Two attempts of one job (Dask re-runs a lost worker's task): the first rename wins, the second drops its copy."""
    paths = make_meshes(tmp_path / "m", [0.05, 0.2])
    (job,) = batch.jobs_from_rows([{"a": paths[0], "b": paths[1], "K": 2}])
    out = tmp_path / "out"
    first = batch.run_job(job, out)
    before = mtimes(out)
    assert first["status"] == "done"
    h = first["job_hash"]
    # A second attempt that finds nothing at first (it started before the first finished) and then the folder.
    from nric import outputs

    tmp = outputs.temp_folder(out / job.name)
    (tmp / "report.json").write_text("{}")
    assert outputs.install_folder(tmp, out / job.name, keep=lambda f: batch._folder_hash(f) == h) is False
    assert not tmp.exists() and mtimes(out) == before
    second = batch.run_job(job, out)
    assert second["status"] == "skipped" and second["path_energy"] == first["path_energy"]
    assert mtimes(out) == before


# =========================================================================== display and documentation
def test_progress_line_on_a_terminal(monkeypatch, capsys):
    from nric_cli.commands_batch import _BatchProgress

    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    progress = _BatchProgress(True)
    progress({"total": 8, "done": 3, "failed": 1, "skipped": 2, "running": 2, "elapsed_s": 12.0, "left_s": 9.6})
    progress.close()
    err = capsys.readouterr().err
    assert err.startswith("\rbatch: 6/8  done 3  failed 1  skipped 2  running 2") and "about 10 s left" in err
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False)
    quiet = _BatchProgress(True)  # not a terminal: no status line
    quiet({"total": 1, "done": 1, "failed": 0, "skipped": 0, "running": 0, "elapsed_s": 1.0, "left_s": 0.0})
    assert capsys.readouterr().err == ""


def test_readme_names_every_flag_of_batch():
    import re

    readme = (REPO / "README.md").read_text(encoding="utf-8")
    subparsers = next(a for a in cli.build_parser()._actions if a.choices and "batch" in a.choices)
    flags = sorted({s for a in subparsers.choices["batch"]._actions for s in a.option_strings} - {"-h", "--help"})
    assert "--all-pairs" in flags and "--scheduler" in flags
    section = readme.split("### `nric batch")[1].split("\n### ")[0]
    missing = [f for f in flags if f not in ("-v", "--verbose", "-q", "--quiet")
               and not re.search(rf"(?<![\w-]){re.escape(f)}(?![\w-])", section)]
    assert not missing, f"flags of nric batch missing from its README section: {missing}"


def test_one_shape_space_per_connectivity_across_jobs(tmp_path, monkeypatch):
    monkeypatch.setattr(batch, "_SPACES", None)
    paths = make_meshes(tmp_path / "m", [0.05, 0.1, 0.2])
    rows = [{"a": paths[0], "b": paths[k], "K": 2} for k in (1, 2)]
    rows += [{"a": SQUARE, "b": SQUARE_BENT, "K": 2}, {"a": paths[0], "b": paths[2], "K": 2, "mu": 2, "out": "mu2"}]
    recs = batch.run(rows, out=tmp_path / "out", records=True)
    assert [r["status"] for r in recs] == ["done"] * 4
    assert len(batch._SPACES) == 3  # the grids, the squares, the grids with another mu


def test_parquet_summary_holds_the_csv_rows(tmp_path):
    """Where pyarrow is installed the summary is also Parquet, with the same rows and values as the CSV."""
    pq = pytest.importorskip("pyarrow.parquet")
    paths = make_meshes(tmp_path / "in", [0.1, 0.3])
    a, b = (f"in/{p.name}" for p in paths)  # relative to the table's folder
    table = write_table(tmp_path / "jobs.csv", [{"a": a, "b": b, "K": 2, "out": "ab"},
                                                {"a": "in/missing.ply", "b": b, "K": 2, "out": "bad"}])
    batch.run(table, out=tmp_path / "out", records=True)
    rows = read_summary(tmp_path / "out")
    parquet = pq.read_table(tmp_path / "out" / "summary.parquet").to_pylist()
    assert [r["name"] for r in parquet] == list(rows)
    for r in parquet:
        assert r["status"] == rows[r["name"]]["status"]
        if r["status"] == "done":
            assert r["path_energy"] == pytest.approx(float(rows[r["name"]]["path_energy"]), rel=1e-12)
    assert {r["status"] for r in parquet} == {"done", "failed"}
