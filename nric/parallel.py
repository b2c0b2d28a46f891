"""Independent solves on several cores (issue 17, item 5).

cvxopt's CHOLMOD holds the GIL and its OpenBLAS is single-threaded, so threads cannot run two factorisations or
solves at once; forked processes can (two processes factorising and solving side by side: 0.30 s against 0.53 s
serial, measured here). Forked, a worker inherits everything the parent has built (the
space, its structures and analysed solvers, the solve closure itself): a task sends only its arguments and gets
back its result, both small next to the work (a geodesic midpoint of the 2046-vertex finger: 0.3 MB each way
against 0.7 s of solving).

A fork is only safe where nothing else is running in the process: it is used on Linux, from the only thread of a
process that is not itself a daemonic worker (a Dask worker, a multiprocessing pool's worker), and it is skipped
where ``NRIC_NUM_THREADS`` (the override of every thread count of the project) says 1. A worker computes exactly
what the serial loop computes (same code, same data, deterministic orderings), so the results do not depend on
the number of workers (tested bit for bit).
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading

from .errors import NRICError

__all__ = ["THREADS_ENV", "usable_cores", "env_thread_count", "requested_workers", "fork_unsafe_reason", "map_forked"]

THREADS_ENV = "NRIC_NUM_THREADS"


def usable_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def env_thread_count(default: int | None = None) -> int:
    """``$NRIC_NUM_THREADS`` as a positive integer; where unset, ``default`` (None: :func:`usable_cores`)."""
    raw = os.environ.get(THREADS_ENV)
    if raw is None or raw.strip() == "":
        return usable_cores() if default is None else int(default)
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise NRICError(f"{THREADS_ENV} must be a positive integer, got {raw!r}")
    return n


def requested_workers() -> int:
    """The processes asked for: ``$NRIC_NUM_THREADS`` where set, else :func:`usable_cores`."""
    return env_thread_count()


def fork_unsafe_reason() -> str | None:
    """Why this process must not fork workers now, or None where it may."""
    if not sys.platform.startswith("linux"):
        return f"forked workers are used on Linux only (this is {sys.platform})"
    if threading.active_count() > 1:
        return f"{threading.active_count()} threads are running (a fork copies their locks, not the threads)"
    if multiprocessing.current_process().daemon:
        return "this process is a daemonic worker (it may not have children)"
    return None


_TASK = None  # the function the forked workers run: set before the fork, inherited by them


def _worker_start():
    # Each worker is one core's work; torch's OpenMP pool must not be entered after a fork (libgomp's threads
    # are not carried over), so a worker stays single-threaded.
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def _run_task(args):
    return _TASK(*args)


def map_forked(fn, tasks, workers=None):
    """``([fn(*t) for t in tasks], n_workers, note)``: the calls in up to ``workers`` forked processes (default
    :func:`requested_workers`), in order; serially in this process where one worker is asked for, there are fewer
    than two tasks, or a fork is not safe now (``note`` says why; None when forked). ``fn`` and each task stay in
    this process's memory (only the tasks' arguments and the results are pickled). An exception of a call is
    raised here."""
    tasks = list(tasks)
    n = requested_workers() if workers is None else int(workers)
    n = max(1, min(n, len(tasks)))
    reason = None if n > 1 else ("one worker asked for" if len(tasks) > 1 else None)
    if n > 1:
        reason = fork_unsafe_reason()
    if n == 1 or reason is not None:
        return [fn(*t) for t in tasks], 1, reason
    global _TASK
    previous, _TASK = _TASK, fn
    try:
        with multiprocessing.get_context("fork").Pool(n, initializer=_worker_start) as pool:
            results = pool.map(_run_task, tasks, chunksize=1)
    finally:
        _TASK = previous
    return results, n, None
