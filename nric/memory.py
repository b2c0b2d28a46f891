"""The memory budget: how much a solve may use, and what the machine (or its container) offers.

One budget serves the solver's choice of linear solver (a whole-path factor that would not fit is not attempted),
``nric interpolate --max-memory`` and the per-worker limit of ``nric batch``. The default is a safe fraction of
what is available *now*, so a solve never swaps or meets the out-of-memory killer.
"""

from __future__ import annotations

import math
import os

from .errors import NRICError

__all__ = ["DEFAULT_FRACTION", "MemoryBudgetError", "available_memory_bytes", "memory_budget_bytes",
           "process_budget_bytes", "process_memory_bytes",
           "total_memory_bytes"]

# Of the memory available when the solve starts: the rest is for the interpreter, the libraries (about 0.3 GB)
# and other processes' growth.
DEFAULT_FRACTION = 0.8


class MemoryBudgetError(NRICError, MemoryError):
    """No method fits the memory budget. Raised before the large allocations, with what each method needs and
    what was allowed (an input error: a smaller problem or a larger budget is the way out)."""


def _cgroup_limit() -> int | None:
    """The container's memory limit (cgroup v2, then v1), or None where there is none."""
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(path) as fh:
                text = fh.read().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < 1 << 60:  # cgroup v1 writes a huge number for "no limit"
            return int(text)
    return None


def _cgroup_usage() -> int | None:
    for path in ("/sys/fs/cgroup/memory.current", "/sys/fs/cgroup/memory/memory.usage_in_bytes"):
        try:
            with open(path) as fh:
                return int(fh.read().strip())
        except (OSError, ValueError):
            continue
    return None


def total_memory_bytes() -> int:
    """Physical memory, or the container's limit where that is lower."""
    total = None
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):  # not POSIX
        pass
    limit = _cgroup_limit()
    candidates = [v for v in (total, limit) if v]
    return min(candidates) if candidates else 8 << 30


def available_memory_bytes() -> int:
    """Memory available now: MemAvailable of /proc/meminfo, bounded by what the container has left."""
    available = None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    available = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError):
        pass
    if available is None:
        try:  # macOS and other POSIX systems without /proc
            available = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
        except (AttributeError, ValueError, OSError):
            available = total_memory_bytes()
    limit, usage = _cgroup_limit(), _cgroup_usage()
    if limit is not None and usage is not None:
        available = min(available, max(limit - usage, 0))
    return int(available)


def memory_budget_bytes(max_memory_gb: float | None = None) -> int:
    """The budget in bytes: ``max_memory_gb`` GB (1e9 bytes) if given, else :data:`DEFAULT_FRACTION` of what is
    available now."""
    if max_memory_gb is None:
        return int(DEFAULT_FRACTION * available_memory_bytes())
    if isinstance(max_memory_gb, bool) or not isinstance(max_memory_gb, (int, float)) \
            or not math.isfinite(max_memory_gb) or max_memory_gb <= 0:
        raise ValueError(f"max_memory must be a positive number of GB, got {max_memory_gb!r}")
    return int(max_memory_gb * 1e9)


def process_memory_bytes() -> int:
    """This process's resident memory now (VmRSS; the peak so far where that is all the platform tells)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    try:
        import resource
        import sys

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return int(peak if sys.platform == "darwin" else peak * 1024)  # bytes on macOS, KiB on Linux
    except (ImportError, OSError, ValueError):
        return 0


def process_budget_bytes(max_memory_gb: float | None = None) -> int:
    """The peak resident memory this process may reach: ``max_memory_gb`` GB if given (the whole process, as a
    user reads it in ``top``), else what it holds now plus :data:`DEFAULT_FRACTION` of what is available."""
    if max_memory_gb is None:
        return process_memory_bytes() + memory_budget_bytes(None)
    return memory_budget_bytes(max_memory_gb)


_LIBC_TRIM = []  # [malloc_trim or None], looked up once


def release_free_heap() -> None:
    """Hand the C heap's free pages back to the system (glibc's ``malloc_trim``; a no-op elsewhere).

    Freed blocks below glibc's mmap threshold (sparse products, per-block temporaries, CHOLMOD's workspaces)
    stay in the heap, counted in the resident memory, until a later allocation reuses them: a Newton step of
    the time multigrid met its new block data with 0.3-0.5 GB of such free heap (5186-vertex limb K = 16).
    Called before the large allocations of a Newton step; takes milliseconds."""
    if not _LIBC_TRIM:
        trim = None
        try:
            import ctypes
            import ctypes.util

            name = ctypes.util.find_library("c")
            if name:
                trim = getattr(ctypes.CDLL(name), "malloc_trim", None)
                if trim is not None:
                    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
        except (ImportError, OSError, AttributeError):
            trim = None
        _LIBC_TRIM.append(trim)
    if _LIBC_TRIM[0] is not None:
        _LIBC_TRIM[0](0)
