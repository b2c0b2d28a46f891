"""``nric batch`` on a real Dask cluster: a ``dask scheduler`` and ``dask worker`` processes started from the shell.

Equal to serial ``nric interpolate`` runs; a worker killed in the middle of a batch; the batch itself killed and
rerun. Needs ``distributed`` (the ``dask`` extra, part of ``test``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from test_batch import cli_env, make_meshes, mtimes, read_summary, run_cli, serial_energy, write_table

distributed = pytest.importorskip("distributed")


def _wait(predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"waited {timeout} s for {what}")
        time.sleep(0.05)


class Cluster:
    """A scheduler and workers, each a ``python -m dask ...`` process (the ``dask`` command) of their own."""

    def __init__(self, tmp_path):
        self.tmp_path = tmp_path
        self.env = cli_env(tmp_path)
        self.file = tmp_path / "scheduler.json"
        self.procs = {}
        self.start("scheduler", "scheduler", "--scheduler-file", str(self.file), "--host", "127.0.0.1", "--port", "0",
                   "--no-dashboard")
        _wait(self.file.exists, 60, "the scheduler")
        self.address = json.loads(self.file.read_text())["address"]
        self.client = distributed.Client(self.address, timeout=60)

    def start(self, name, *argv):
        with open(self.tmp_path / f"{name}.log", "w") as log:
            self.procs[name] = subprocess.Popen([sys.executable, "-m", "dask", *argv], env=self.env, stdout=log,
                                                stderr=subprocess.STDOUT, start_new_session=True)
        return self.procs[name]

    def add_worker(self, name):
        n = len(self.client.scheduler_info()["workers"])
        proc = self.start(name, "worker", self.address, "--name", name, "--nthreads", "1", "--no-nanny",
                          "--no-dashboard", "--memory-limit", "4GB")
        self.client.wait_for_workers(n + 1, timeout=60)
        return proc

    def worker_address(self, name):
        return next(a for a, w in self.client.scheduler_info()["workers"].items() if w["name"] == name)

    def close(self):
        try:
            self.client.close()
        finally:
            for proc in self.procs.values():  # only the processes this fixture started
                if proc.poll() is None:
                    proc.kill()
                proc.wait(timeout=30)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    c = Cluster(tmp_path_factory.mktemp("dask"))
    try:
        c.add_worker("w1")
        c.add_worker("w2")
        yield c
    finally:
        c.close()


def test_six_jobs_on_a_scheduler_equal_serial_runs(cluster, tmp_path, capsys):
    paths = make_meshes(tmp_path / "m", [0.0, 0.1, 0.2, 0.3], n=6, twist=0.3)
    jobs = [(0, 1, 2), (1, 2, 3), (2, 3, 2), (0, 3, 3), (3, 0, 2), (1, 3, 4)]
    table = write_table(tmp_path / "jobs.csv", [{"a": paths[i], "b": paths[j], "K": K, "out": f"j{n}"}
                                                for n, (i, j, K) in enumerate(jobs)])
    out = tmp_path / "out"
    code, _, err = run_cli(capsys, "batch", table, "--out", out, "--scheduler", cluster.address, "--no-progress")
    assert code == 0, err
    assert f"on the Dask scheduler {cluster.address} (2 workers)" in err
    summary = read_summary(out)
    assert [summary[f"j{n}"]["status"] for n in range(6)] == ["done"] * 6
    assert {summary[f"j{n}"]["worker"].split(":")[-1] for n in range(6)} <= {
        str(cluster.procs["w1"].pid), str(cluster.procs["w2"].pid)}
    for n, (i, j, K) in enumerate(jobs):
        energy = serial_energy(paths[i], paths[j], K, tmp_path / f"serial{n}")
        report = json.loads((out / f"j{n}" / "report.json").read_text())
        assert abs(report["path_energy"] - energy) <= 1e-12 * max(1.0, abs(energy)), (n, report["path_energy"], energy)
        assert abs(float(summary[f"j{n}"]["path_energy"]) - energy) <= 1e-12 * max(1.0, abs(energy))


def _batch_process(cluster, table, out):
    return subprocess.Popen([sys.executable, "-m", "nric_cli", "batch", str(table), "--out", str(out), "--scheduler",
                             cluster.address, "--no-progress"], env=cluster.env, stderr=subprocess.PIPE, text=True)


def _slow_jobs(tmp_path, n_jobs):
    paths = make_meshes(tmp_path / "m", [0.1 + 0.05 * k for k in range(n_jobs + 1)], n=14, twist=0.5)
    rows = [{"a": paths[0], "b": p, "K": 5, "out": f"job{k}"} for k, p in enumerate(paths[1:])]
    return write_table(tmp_path / "jobs.csv", rows), [r["out"] for r in rows]


def _check_results(out, names):
    """Every job's result there once, whole: a report naming its frames, all present; no temporary folder left."""
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == sorted(names)
    assert not list(out.glob(".*"))
    for name in names:
        report = json.loads((out / name / "report.json").read_text())
        assert report["batch"]["name"] == name and report["success"]
        assert sorted(p.name for p in (out / name).iterdir()) == sorted(report["frames"] + ["report.json"])


def test_a_worker_killed_in_the_middle_of_a_batch(cluster, tmp_path):
    table, names = _slow_jobs(tmp_path, 8)
    victim = cluster.add_worker("victim")
    address = cluster.worker_address("victim")
    out = tmp_path / "out"
    proc = _batch_process(cluster, table, out)
    try:
        _wait(lambda: cluster.client.processing().get(address) or proc.poll() is not None, 60,
              "the victim to run a job")
        assert proc.poll() is None
        victim.send_signal(signal.SIGKILL)  # in the middle of a job
        victim.wait(timeout=30)
        code = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = proc.stderr.read()
    assert code == 0, err
    assert "3 workers" in err
    summary = read_summary(out)
    assert [summary[n]["status"] for n in names] == ["done"] * len(names), summary
    assert str(victim.pid) not in {summary[n]["worker"].split(":")[-1] for n in names}  # its job ran elsewhere
    _check_results(out, names)


def test_the_batch_killed_and_rerun_on_a_scheduler(cluster, tmp_path, capsys):
    table, names = _slow_jobs(tmp_path, 6)
    out = tmp_path / "out"
    proc = _batch_process(cluster, table, out)
    try:
        _wait(lambda: any((out / n / "report.json").exists() for n in names) or proc.poll() is not None, 60,
              "a first job")
        assert proc.poll() is None, proc.stderr.read()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    finished = [n for n in names if (out / n).exists()]
    assert 1 <= len(finished) < len(names)
    before = {n: mtimes(out / n) for n in finished}
    # Rerun at once: tasks of the killed batch may still finish on the workers meanwhile; their result, or this
    # run's, is kept, never both and never half.
    code, _, err = run_cli(capsys, "batch", table, "--out", out, "--scheduler", cluster.address, "--no-progress")
    assert code == 0, err
    summary = read_summary(out)
    assert {summary[n]["status"] for n in finished} == {"skipped"}
    assert {summary[n]["status"] for n in names} <= {"skipped", "done"}
    assert {n: mtimes(out / n) for n in finished} == before
    _wait(lambda: not any(cluster.client.processing().values()), 60, "the killed batch's last tasks")
    _check_results(out, names)


def test_local_cluster_default(tmp_path, capsys):
    """No --scheduler: a local cluster of worker processes, the same results as serially."""
    paths = make_meshes(tmp_path / "m", [0.0, 0.15, 0.3], n=4)
    table = write_table(tmp_path / "jobs.csv", [{"a": paths[0], "b": paths[k], "K": 2} for k in (1, 2)])
    code, _, err = run_cli(capsys, "batch", table, "--out", tmp_path / "out", "--workers", "2", "--no-progress")
    assert code == 0, err
    assert "on a local Dask cluster of 2 single-threaded workers" in err
    summary = read_summary(tmp_path / "out")
    assert len({r["worker"] for r in summary.values()}) >= 1 and all(r["status"] == "done" for r in summary.values())
    assert str(os.getpid()) not in {r["worker"].split(":")[-1] for r in summary.values()}  # not in this process
    serial = serial_energy(paths[0], paths[2], 2, tmp_path / "ref")
    assert abs(float(summary["pose00__pose02_K2"]["path_energy"]) - serial) <= 1e-12
