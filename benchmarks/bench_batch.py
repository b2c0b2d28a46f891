"""Throughput of ``nric batch``: 8 finger-size jobs serially in one process against a local Dask cluster.

    python benchmarks/bench_batch.py [--workers 2] [--quick] [--out benchmarks/results/bench_batch.csv]

The jobs: the 6 ordered pairs of ../shared/data/finger (finger0, finger1, finger_var; 2046 vertices) at K = 4,
and finger0 -> finger1 at two more bending ratios (8 geodesics). Serial: :func:`nric.batch.run` with no client
(one process, one thread, one shape space reused across the jobs). Dask: a ``LocalCluster`` of ``--workers``
single-threaded worker processes, started, and torch and nric imported on them, before the clock starts (as they
are in the serial run's process; this start-up is reported apart). Each worker's first job makes its shape space
(topology, METIS ordering, symbolic analysis), as the serial run's first job does once. ``job_s_mean`` / ``job_s_max``: the solver's own time per job
(two solves side by side each run slower where they share memory bandwidth); ``busy``: the fraction of the
workers' time spent solving. ``--quick``: plate121 pairs instead (seconds). Check ``uptime`` first: another
process on a core halves the Dask number. Writes a CSV row per mode.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

try:  # python -m benchmarks.bench_batch, or python benchmarks/bench_batch.py (common puts the repo on sys.path)
    from .common import SHARED, print_table, set_threads, write_csv
except ImportError:
    from common import SHARED, print_table, set_threads, write_csv


def jobs(quick: bool):
    from nric import batch

    if quick:
        folder, names, K = SHARED / "plate", ["plate121.ply", "plate121_rolledA.ply", "plate121_rolledB.ply"], 3
    else:
        folder, names, K = SHARED / "finger", ["finger0.ply", "finger1.ply", "finger_var.ply"], 4
    paths = [folder / n for n in names]
    rows = [{"a": a, "b": b, "K": K, "out": f"{a.stem}__{b.stem}"} for a in paths for b in paths if a != b]
    rows += [{"a": paths[0], "b": paths[1], "K": K, "bending_ratio": r, "out": f"ratio{r:g}"} for r in (0.05, 0.2)]
    return batch.jobs_from_rows(rows)


def job_times(records, wall: float, n_workers: int) -> dict:
    """The solver's own time per job (report ``wall_time_s.total``: set-up, solve, reconstruction; not the writing
    of the frames), and ``busy``: their sum over ``n_workers`` x the batch's wall time."""
    times = [r["wall_time_s"] for r in records]
    return {"job_s_mean": round(sum(times) / len(times), 2), "job_s_max": round(max(times), 2),
            "busy": round(sum(times) / (n_workers * wall), 3)}


def _warm_up():
    import importlib

    for name in ("torch", "nric.batch", "nric.space"):
        importlib.import_module(name)


def load_average() -> float:
    return os.getloadavg()[0]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="plate121 instead of the finger (seconds)")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results" / "bench_batch.csv")
    args = parser.parse_args(argv)
    set_threads(1)
    os.environ.setdefault("NRIC_NUM_THREADS", "1")
    from distributed import Client

    from nric import batch

    todo = jobs(args.quick)
    rows = []
    work = Path(tempfile.mkdtemp(prefix="nric-bench-batch-"))
    try:
        load = load_average()
        t = time.perf_counter()
        serial = batch.run(todo, out=work / "serial", records=True)
        wall = time.perf_counter() - t
        assert all(r["status"] == "done" for r in serial), serial
        rows.append({"mode": "serial (1 process)", "jobs": len(todo), "wall_s": round(wall, 2), "startup_s": 0.0,
                     "jobs_per_min": round(60 * len(todo) / wall, 2), "ratio": 1.0, **job_times(serial, wall, 1),
                     "load_before": round(load, 2)})

        load = load_average()
        t = time.perf_counter()
        cluster = batch.local_cluster(args.workers)
        client = Client(cluster)
        client.run(_warm_up)  # as the serial run's process, the workers have imported the solver stack
        startup = time.perf_counter() - t
        try:
            t = time.perf_counter()
            dask = batch.run(todo, client, out=work / "dask", records=True)
            wall_dask = time.perf_counter() - t
        finally:
            client.close()
            cluster.close()
        assert all(r["status"] == "done" for r in dask), dask
        worst = max(abs(a["path_energy"] - b["path_energy"]) / abs(a["path_energy"]) for a, b in zip(serial, dask))
        rows.append({"mode": f"dask, {args.workers} workers", "jobs": len(todo), "wall_s": round(wall_dask, 2),
                     "startup_s": round(startup, 2), "jobs_per_min": round(60 * len(todo) / wall_dask, 2),
                     "ratio": round(wall / wall_dask, 3), **job_times(dask, wall_dask, args.workers),
                     "load_before": round(load, 2)})
        print_table(f"nric batch: {len(todo)} {'plate121' if args.quick else 'finger'} jobs (max relative "
                    f"difference of path energies {worst:.1e})", rows,
                    ["mode", "jobs", "wall_s", "startup_s", "jobs_per_min", "ratio", "job_s_mean", "job_s_max",
                     "busy", "load_before"])
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_csv(args.out, rows)
        print(f"wrote {args.out}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
