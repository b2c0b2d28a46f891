"""``nric batch PAIRS.csv --out DIR`` and ``nric batch --all-pairs FOLDER -K K --out DIR``: many jobs, resumable.

Every job (a row of the table, or a pair of meshes of the folder) is written to ``DIR/<name>/`` exactly as
``nric interpolate`` (``extrapolate``, ``mean``) writes it, plus ``batch.job_hash`` in its ``report.json``; a job
whose folder already holds its result (same hash of input bytes and options) is not run again. The jobs run on a
local Dask cluster (one single-threaded worker process per core), on a running scheduler (``--scheduler``), or,
without the ``dask`` extra or with ``--serial``, one after the other in this process. See :mod:`nric.batch`.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from pathlib import Path

from .main import UserError, add_command, configure_torch_threads

log = logging.getLogger("nric.cli")


def add_parsers(subparsers) -> None:
    p = add_command(
        subparsers, "batch", handle_batch,
        help="many interpolations (means, extrapolations) from a table or every pair of a folder, resumable",
        description="Run a collection of jobs into DIR: one folder per job with the frames and report.json "
                    "exactly as 'nric interpolate' writes them, DIR/summary.csv (and summary.parquet with "
                    "pyarrow), and for --all-pairs the matrices of path energies and geodesic lengths "
                    "(energy_matrix.npy/.csv, length_matrix.npy/.csv; length = sqrt(path energy)). A job whose "
                    "folder holds a report of the same inputs (content hash of the meshes and options) is "
                    "skipped, so rerunning a killed batch finishes the rest. Jobs run on a local Dask cluster "
                    "(pip install 'nric[dask]'), on --scheduler, or serially in this process.",
        epilog="PAIRS.csv columns: kind (interpolate|mean|extrapolate), a, b, meshes (a mean's, ';'-separated), K, "
               "out (the job's folder name), and any option of interpolate by its keyword or flag name "
               "(method, bending-weight, lambda, max_time, full, frames, ...). Relative paths are relative to the "
               "CSV's folder.\n"
               "exit codes: 0 every job done or skipped, 1 a job failed or did not converge (the others finish; "
               "the summary says why), 2 a mistake in the command itself.",
    )
    p.add_argument("table", metavar="PAIRS.csv", type=Path, nargs="?", default=None,
                   help="the jobs, one row each (or use --all-pairs)")
    p.add_argument("--all-pairs", type=Path, default=None, metavar="FOLDER",
                   help="every pair of the meshes in FOLDER (one connectivity): both orders i -> j and j -> i "
                        "(W is not symmetric) unless --symmetric")
    p.add_argument("--steps", "-K", dest="steps", type=int, default=None, metavar="K",
                   help="number of segments K (for --all-pairs; for a table, the K of rows without one)")
    p.add_argument("--out", "-o", dest="out", type=Path, required=True, metavar="DIR", help="batch output folder")
    p.add_argument("--symmetric", action="store_true",
                   help="with --all-pairs: solve i -> j for i < j only and mirror the matrices (half the jobs)")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="NAME=VALUE",
                   help="an option for every job, as a table column would give it (a cell overrides it); "
                        "repeatable, e.g. --set method=linear --set bending-weight=1e-3")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on a running Dask scheduler (tcp://host:8786) and its workers instead of a local "
                        "cluster")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes of the local cluster (default: one per core; 1 runs in this process)")
    p.add_argument("--serial", action="store_true", help="run the jobs one after the other in this process")
    p.add_argument("--max-memory", type=float, default=None, metavar="GB",
                   help="memory budget of the batch, split evenly between the local workers (default 0.8 x the "
                        "available memory)")
    p.add_argument("--no-progress", action="store_true", help="no progress display on stderr")


class _BatchProgress:
    """One status line on stderr, rewritten in place: done / failed / running / time left."""

    def __init__(self, enabled: bool):
        self.enabled = enabled and sys.stderr.isatty()
        self.drawn = False

    def __call__(self, state: dict) -> None:
        if not self.enabled:
            return
        left = state["left_s"]
        finished = state["done"] + state["failed"] + state["skipped"]
        text = (f"batch: {finished}/{state['total']}  done {state['done']}  failed {state['failed']}  "
                f"skipped {state['skipped']}  running {state['running']}  {state['elapsed_s']:6.1f} s  "
                + (f"about {left:.0f} s left" if left is not None else "time left: after the first job"))
        sys.stderr.write("\r" + text + "\x1b[K")
        sys.stderr.flush()
        self.drawn = True

    def close(self) -> None:
        if self.drawn:
            sys.stderr.write("\n")
            sys.stderr.flush()


def _settings(items) -> dict:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise UserError(f"--set expects NAME=VALUE, got {item!r}")
        out[name.strip()] = value.strip()
    return out


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _client(args, n_jobs: int):
    """``(client, description)``: where the jobs run."""
    if args.serial:
        return None, "serially in this process (--serial)"
    if args.scheduler is not None:
        try:
            from distributed import Client
        except ImportError:
            raise UserError("--scheduler needs Dask's distributed: pip install 'nric[dask]'") from None
        try:
            client = Client(args.scheduler, timeout=30)
        except (OSError, TimeoutError) as exc:
            raise UserError(f"--scheduler {args.scheduler}: cannot connect ({exc})") from None
        return client, f"on the Dask scheduler {args.scheduler} ({len(client.nthreads())} workers)"
    try:
        from distributed import Client
    except ImportError:
        log.warning("Dask's distributed is not installed (pip install 'nric[dask]'): running the %d jobs serially "
                    "in this process", n_jobs)
        return None, "serially in this process (distributed is not installed)"
    n_workers = min(args.workers or _cores(), max(n_jobs, 1))
    if n_workers <= 1:
        return None, "in this process (one worker)"
    from nric.memory import memory_budget_bytes

    budget = memory_budget_bytes(args.max_memory)
    from nric.batch import local_cluster

    cluster = local_cluster(n_workers, memory_limit=budget // n_workers, silence_logs=logging.ERROR)
    return Client(cluster), (f"on a local Dask cluster of {n_workers} single-threaded workers, "
                             f"{budget / n_workers / 1e9:.1f} GB each")


def handle_batch(args) -> int:
    if (args.table is None) == (args.all_pairs is None):
        raise UserError("give either PAIRS.csv or --all-pairs FOLDER")
    if args.all_pairs is not None and args.steps is None:
        raise UserError("--all-pairs needs --steps K")
    if args.steps is not None and not 1 <= args.steps <= 10000:
        raise UserError(f"--steps must be between 1 and 10000, got {args.steps}")
    if args.symmetric and args.all_pairs is None:
        raise UserError("--symmetric applies with --all-pairs")
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers must be at least 1, got {args.workers}")
    if args.max_memory is not None and not (math.isfinite(args.max_memory) and args.max_memory > 0):
        raise UserError(f"--max-memory must be a positive number of GB, got {args.max_memory}")
    if args.serial and (args.scheduler is not None or args.workers is not None):
        raise UserError("--serial runs in this process: it takes neither --scheduler nor --workers")
    if args.out.exists() and not args.out.is_dir():
        raise UserError(f"--out {args.out}: expected a folder, found a file")
    defaults = _settings(args.settings)
    configure_torch_threads()

    from nric import batch

    pairs = paths = None
    if args.all_pairs is not None:
        jobs, paths, pairs = batch.all_pairs_jobs(args.all_pairs, args.steps, symmetric=args.symmetric,
                                                  options=defaults)
        bad = next((j for j in jobs if j.error is not None), None)
        if bad is not None:  # the same options for every pair: a mistake in the command
            raise UserError(bad.error.split(": ", 1)[-1])
    else:
        if not args.table.is_file():
            raise UserError(f"{args.table}: no such file")
        if args.steps is not None:
            defaults.setdefault("K", args.steps)
        jobs = batch.read_jobs(args.table, defaults=defaults)
        if not jobs:
            raise UserError(f"{args.table}: no jobs (a header and one row per job expected)")
    args.out.mkdir(parents=True, exist_ok=True)
    todo = batch.pending(jobs, args.out)
    client, where = _client(args, len(todo)) if todo else (None, "nowhere: nothing left to run")
    log.info("batch: %d jobs, %d to run, %s", len(jobs), len(todo), where)
    max_memory = args.max_memory
    if client is not None and args.scheduler is None:  # the local workers share the budget
        from nric.memory import memory_budget_bytes

        max_memory = memory_budget_bytes(args.max_memory) / len(client.nthreads()) / 1e9
    progress = _BatchProgress(not args.no_progress and log.getEffectiveLevel() <= logging.INFO)
    t0 = time.perf_counter()
    try:
        if client is not None and args.scheduler is None:
            cluster = client.cluster
            try:
                records = batch.run(jobs, client, out=args.out, progress=progress, max_memory=max_memory,
                                    records=True)
            finally:
                client.close()
                cluster.close()
        else:
            try:
                records = batch.run(jobs, client, out=args.out, progress=progress, max_memory=max_memory,
                                    records=True)
            finally:
                if client is not None:
                    client.close()
    finally:
        progress.close()
    if pairs is not None:
        matrix = batch.matrix_from_records(paths, pairs, records, symmetric=args.symmetric)
        matrix.save(args.out)
        log.info("wrote the %dx%d matrices of path energies and geodesic lengths (sqrt of the path energy; %s) to "
                 "%s", len(paths), len(paths), "mirrored from i < j" if args.symmetric else "both orders",
                 args.out / "energy_matrix.csv")
    counts = {s: sum(r["status"] == s for r in records) for s in ("done", "skipped", "not_converged", "failed")}
    for rec in records:
        if rec["status"] in ("failed", "not_converged"):
            log.warning("job %s %s: %s", rec["name"], rec["status"].replace("_", " "), rec["message"])
    log.info("batch: %d done, %d skipped (already there), %d not converged, %d failed in %.1f s; summary %s",
             counts["done"], counts["skipped"], counts["not_converged"], counts["failed"], time.perf_counter() - t0,
             args.out / "summary.csv")
    return 1 if counts["failed"] or counts["not_converged"] else 0
