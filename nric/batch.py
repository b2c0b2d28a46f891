"""Collections: many interpolations (and means, extrapolations) as one resumable batch, serially or on Dask.

A batch is a list of :class:`Job` s (read from a CSV table by :func:`read_jobs`, or every pair of a folder by
:func:`all_pairs_jobs`), run by :func:`run` into one output folder::

    OUT/<job name>/frame_000.ply ... report.json     each job exactly as ``nric interpolate`` writes it
    OUT/summary.csv  (and summary.parquet)           one row per job, rewritten after every job
    OUT/energy_matrix.npy|csv, length_matrix.npy|csv  for :func:`distance_matrix` / ``--all-pairs``

Resume: every job's ``report.json`` holds ``batch.job_hash``, a sha256 of the bytes of its input files, its kind,
``n_steps`` and options (not of file names, nor of the nric version). A job whose folder holds a report with the
same hash is not run again, so a killed batch restarted with the same jobs finishes the rest and leaves what was
written untouched. Each result is written to a temporary folder and renamed into place, so a killed worker never
leaves half a result; where two attempts of a job race (Dask re-runs the tasks of a worker it lost), the first
rename wins and the second attempt drops its copy.

Dask (``pip install nric[dask]``): ``client`` is a ``distributed.Client`` (or a scheduler address); each task
runs :func:`run_job` in a worker process, which keeps one :class:`nric.ShapeSpace` per connectivity across its
jobs (topology, orderings, symbolic analyses). Jobs are submitted largest first (vertices x steps, estimated from
the file sizes), so the batch does not end on one long job.

Lengths: ``geodesic_length`` is ``sqrt(path_energy)`` (``path_energy = K * sum_k W_k``, so this is
``sqrt(K * sum_k W_k)``), the length of the discrete geodesic in the Riemannian sense; ``step_length_sum`` is
``sum_k sqrt(W_k)``, never larger (equal when all steps have the same energy, as on a converged geodesic).
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import shutil
import socket
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from .errors import NRICError

__all__ = ["KINDS", "SUMMARY_COLUMNS", "DistanceMatrix", "Job", "all_pairs_jobs", "distance_matrix", "job_hash",
           "jobs_from_rows", "local_cluster", "matrix_from_records", "mesh_files", "pending", "read_jobs", "run",
           "run_job", "write_summary"]

KINDS = ("interpolate", "mean", "extrapolate")
MESH_SUFFIXES = (".ply", ".obj", ".off")
SUMMARY_COLUMNS = ("name", "kind", "inputs", "n_steps", "status", "success", "path_energy", "geodesic_length",
                   "step_length_sum", "energy", "iterations", "wall_time_s", "worker", "message", "job_hash",
                   "folder")

_FLOAT, _INT, _BOOL, _STR = float, int, bool, str
_COMMON = {"bending_weight": _FLOAT, "bending_ratio": _FLOAT, "mu": _FLOAT, "lam": _FLOAT, "tol": _FLOAT,
           "max_iter": _INT, "degenerate_tol": _FLOAT, "format": _STR}
# The options of each kind, with the type a CSV cell is read as (names of the library's keyword arguments).
OPTIONS = {
    "interpolate": {**_COMMON, "method": _STR, "solver": _STR, "start": _STR, "max_time": _FLOAT,
                    "max_memory": _FLOAT, "skip_tol": _FLOAT, "skip_rings": _INT, "isometric": _BOOL,
                    "linear_solver": _STR, "full": _BOOL, "frames": _INT, "resample": _STR, "resample_error": _BOOL},
    "extrapolate": {**_COMMON, "tol_constraint": _FLOAT},
    "mean": {**_COMMON, "weights": list, "start": _STR, "placement": _STR, "max_time": _FLOAT},
}
_ALIASES = {"lambda": "lam", "k": "n_steps", "steps": "n_steps", "n": "n_steps", "mesh_a": "a", "mesh_b": "b",
            "a1": "b", "out": "name", "output": "name"}
_STRUCTURE = ("kind", "name", "a", "b", "meshes", "n_steps")
_SOLVERS = {"kkt": "kkt", "augmented-lagrangian": "augmented-lagrangian", "al": "augmented-lagrangian"}


# =========================================================================== jobs
@dataclass(frozen=True, eq=False)
class Job:
    """One job of a batch.

    Attributes
    ----------
    name : str
        Its result folder inside the batch's output folder.
    kind : {"interpolate", "mean", "extrapolate"}
    inputs : tuple of str
        Mesh files: A and B (interpolate), A and A1 (extrapolate), the meshes (mean).
    n_steps : int or None
        K (interpolate), N (extrapolate); None for a mean.
    options : dict
        Keyword arguments of the operation (``method``, ``bending_weight``, ...; see :data:`OPTIONS`), plus
        ``full``, ``degenerate_tol``, ``format`` and, for interpolations, ``frames``, ``resample``.
    error : str or None
        Why the job cannot run (a bad row): it is reported as failed with this message and never started.
    """

    name: str
    kind: str = "interpolate"
    inputs: tuple = ()
    n_steps: int | None = None
    options: dict = field(default_factory=dict)
    error: str | None = None

    def size(self) -> float:
        """Work estimate for ordering, largest first: the bytes of the input files times the steps."""
        total = 0
        for path in self.inputs:
            try:
                total += os.path.getsize(path)
            except OSError:
                pass
        return float(total) * max(self.n_steps or 1, 1)


def _column(name: str) -> str:
    key = name.strip().lstrip("-").lower().replace("-", "_")
    return _ALIASES.get(key, key)


def _cell(value, kind, name):
    text = str(value).strip()
    if kind is _BOOL:
        if isinstance(value, bool):
            return value
        if text.lower() in ("1", "true", "yes", "y", "on"):
            return True
        if text.lower() in ("0", "false", "no", "n", "off"):
            return False
        raise NRICError(f"{name} must be true or false, got {text!r}")
    if kind is list:
        if isinstance(value, (list, tuple)):
            return [float(w) for w in value]
        return [float(w) for w in text.replace(",", ";").split(";") if w.strip()]
    if kind is _INT:
        if isinstance(value, bool):
            raise NRICError(f"{name} must be an integer, got {text!r}")
        try:
            number = float(text)
        except ValueError:
            raise NRICError(f"{name} must be an integer, got {text!r}") from None
        if not number.is_integer():
            raise NRICError(f"{name} must be an integer, got {text!r}")
        return int(number)
    if kind is _FLOAT:
        try:
            return float(text)
        except ValueError:
            raise NRICError(f"{name} must be a number, got {text!r}") from None
    return text


def _stem(path) -> str:
    return Path(str(path)).stem


def _check_options(kind: str, n_steps, options: dict) -> None:
    """The library's own checks of a row's options (the messages name the argument)."""
    opts = {k: v for k, v in options.items() if k not in ("full", "degenerate_tol", "format", "frames", "resample",
                                                          "resample_error")}
    fmt = options.get("format", "ply")
    if fmt not in ("ply", "obj"):
        raise NRICError(f"format must be 'ply' or 'obj', got {fmt!r}")
    tol = options.get("degenerate_tol")
    if tol is not None and not (math.isfinite(tol) and tol >= 0):
        raise NRICError(f"degenerate_tol must be a finite number >= 0, got {tol}")
    if kind == "interpolate":
        from .space import check_interpolate_options

        if not 1 <= n_steps <= 10000:
            raise NRICError(f"n_steps must be between 1 and 10000, got {n_steps}")
        check_interpolate_options(n_steps, **opts)
        frames, resample = options.get("frames"), options.get("resample")
        if frames is None and (resample is not None or options.get("resample_error")):
            raise NRICError("resample and resample_error apply with frames")
        if frames is not None and not 2 <= frames <= 100000:
            raise NRICError(f"frames must be between 2 and 100000, got {frames}")
        if resample is not None and resample not in ("exact", "spline"):
            raise NRICError(f"resample must be 'exact' or 'spline', got {resample!r}")
    elif kind == "extrapolate":
        from .calculus import check_extrapolate_options

        if not 1 <= n_steps <= 10000:
            raise NRICError(f"n_steps must be between 1 and 10000, got {n_steps}")
        check_extrapolate_options(n_steps, **opts)
    else:
        from .mean import check_mean_options

        check_mean_options(options.get("_n_inputs", 1), **{k: v for k, v in opts.items() if k != "_n_inputs"})


def _job_from_row(row: dict, index: int, base: Path | None, defaults: dict) -> Job:
    """A :class:`Job` from one row (column names as given; empty cells are defaults); a bad row gives a Job with
    ``error`` set."""
    cells = {}
    for key, value in {**defaults, **row}.items():
        if key is None:  # csv.DictReader: cells beyond the header
            continue
        if value is None or (isinstance(value, str) and not value.strip()):
            continue
        cells[_column(key)] = value
    kind = str(cells.pop("kind", "interpolate")).strip().lower()
    given_name = cells.pop("name", None)
    fallback = str(given_name).strip() if given_name is not None else f"row{index}"
    try:
        if kind not in KINDS:
            raise NRICError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")

        def resolve(p):  # absolute: the workers of a scheduler need not share this process's folder
            path = Path(str(p).strip()).expanduser()
            return os.path.abspath(path if path.is_absolute() or base is None else base / path)

        a, b, meshes = cells.pop("a", None), cells.pop("b", None), cells.pop("meshes", None)
        if kind == "mean":
            names = [m for m in str(meshes).split(";") if m.strip()] if meshes is not None else \
                [m for m in (a, b) if m is not None]
            if not names:
                raise NRICError("a mean needs its meshes (column meshes, separated by ';')")
        else:
            if meshes is not None:
                raise NRICError(f"column meshes applies to mean jobs, not to {kind}")
            if a is None or b is None:
                raise NRICError(f"{kind} needs columns a and b (the two meshes)")
            names = [a, b]
        inputs = tuple(resolve(p) for p in names)
        n_steps = None
        raw_steps = cells.pop("n_steps", None)
        if kind != "mean":
            if raw_steps is None:
                raise NRICError(f"{kind} needs K (column K or steps)")
            n_steps = _cell(raw_steps, _INT, "K")
        allowed = OPTIONS[kind]
        options = {}
        for key, value in cells.items():
            if key not in allowed:
                known = any(key in opts for opts in OPTIONS.values())
                raise NRICError(f"option {key} does not apply to {kind} jobs" if known else f"unknown option {key}")
            options[key] = _cell(value, allowed[key], key)
        if "solver" in options:
            options["solver"] = _SOLVERS.get(options["solver"], options["solver"])
        if kind == "mean" and "placement" in options and options["placement"] != "inputs":
            try:
                options["placement"] = int(options["placement"])
            except ValueError:
                raise NRICError(f"placement must be 'inputs' or the index of an input, got "
                                f"{options['placement']!r}") from None
        _check_options(kind, n_steps, {**options, "_n_inputs": len(inputs)} if kind == "mean" else options)
        if given_name is None:
            stems = [_stem(p) for p in inputs]
            if kind == "interpolate":
                name = f"{stems[0]}__{stems[1]}_K{n_steps}"
            elif kind == "extrapolate":
                name = f"extrapolate_{stems[0]}__{stems[1]}_N{n_steps}"
            else:
                name = "mean_" + ("_".join(stems) if len(stems) <= 3 else f"{stems[0]}_and_{len(stems) - 1}_more")
        else:
            name = str(given_name).strip()
        if name in (".", "..") or name.startswith(".") or "/" in name or "\\" in name or os.sep in name:
            raise NRICError(f"out must be a plain folder name (not hidden, no '/'), got {name!r}")
        return Job(name=name, kind=kind, inputs=inputs, n_steps=n_steps, options=options)
    except (NRICError, ValueError) as exc:
        return Job(name=fallback, kind=kind if kind in KINDS else "interpolate", error=f"row {index}: {exc}")


def jobs_from_rows(rows, *, base=None, defaults=None) -> list[Job]:
    """Jobs from dicts (one per job: columns as in :func:`read_jobs`); relative paths are taken from ``base``.

    A row that cannot become a job (a bad option, missing columns) gives a job with ``error`` set: it fails in the
    summary with that message and the others run. Unknown columns raise :class:`nric.errors.NRICError`.
    """
    rows = list(rows)
    defaults = dict(defaults or {})
    known = set(_STRUCTURE) | {k for opts in OPTIONS.values() for k in opts}
    for key in list(defaults) + [k for row in rows for k in row if k is not None]:
        if _column(key) not in known:
            raise NRICError(f"unknown column {key!r}: expected kind, a, b, meshes, K, out or an option of "
                            f"interpolate, extrapolate or mean ({', '.join(sorted(OPTIONS['interpolate']))}, ...)")
    base = Path(base) if base is not None else None
    jobs, seen = [], {}
    for index, row in enumerate(rows, start=1):
        job = _job_from_row(row, index, base, defaults)
        if job.name in seen:
            job = replace(job, name=f"{job.name}.row{index}", error=job.error or (
                f"row {index}: out {job.name!r} is also the folder of row {seen[job.name]}: give each job its own "
                "out"))
        seen.setdefault(job.name, index)
        jobs.append(job)
    return jobs


def read_jobs(path, *, defaults=None) -> list[Job]:
    """The jobs of a CSV table: one row per job.

    Columns (case-insensitive; ``-`` and ``_`` alike, a leading ``--`` ignored, so ``--bending-weight``,
    ``bending-weight`` and ``bending_weight`` are one column): ``kind`` (interpolate, the default; mean;
    extrapolate), ``a`` and ``b`` (the meshes; A and A1 for extrapolate), ``meshes`` (a mean's meshes separated by
    ``;``), ``K`` (or ``steps``), ``out`` (the job's folder name; default ``<a>__<b>_K<K>``) and any option of
    :func:`nric.interpolate` (``method``, ``solver``, ``start``, ``bending_weight``, ``bending_ratio``, ``mu``,
    ``lambda``, ``tol``, ``max_iter``, ``max_time``, ``skip_tol``, ``skip_rings``, ``isometric``,
    ``linear_solver``, ``max_memory``, ``full``, ``frames``, ``resample``, ``resample_error``, ``degenerate_tol``,
    ``format``), of extrapolate (``tol_constraint``) or mean (``weights``, separated by ``;``, ``placement``).
    Empty cells take the default; relative paths are relative to the CSV file's folder (and made absolute).
    ``defaults``: values for every row (a cell overrides them).
    """
    path = Path(path)
    text = path.read_text()
    rows = list(csv.DictReader(io.StringIO(text)))
    return jobs_from_rows(rows, base=path.parent, defaults=defaults)


def mesh_files(folder) -> list[Path]:
    """The mesh files (``.ply``, ``.obj``, ``.off``) directly in ``folder``, sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise NRICError(f"{folder}: expected a folder of meshes, found {'a file' if folder.exists() else 'nothing'}")
    paths = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if len(paths) < 2:
        raise NRICError(f"{folder}: expected at least two meshes (.ply, .obj, .off), found {len(paths)}")
    stems = {}
    for p in paths:
        if p.stem in stems:
            raise NRICError(f"{folder}: {stems[p.stem].name} and {p.name} have one name: give the meshes distinct "
                            "names")
        stems[p.stem] = p
    return paths


def all_pairs_jobs(meshes, n_steps: int, *, symmetric: bool = False, options=None, check: bool = True):
    """The interpolation jobs between every two of ``meshes`` (paths, or a folder of them).

    ``symmetric=False`` (default): both orders, i -> j and j -> i (``n (n - 1)`` jobs), since W is not symmetric
    and neither is the path energy; ``symmetric=True``: i -> j for i < j only (``n (n - 1) / 2`` jobs), the
    matrix mirrored. ``check``: load the meshes first, raising :class:`nric.errors.TopologyMismatchError` where
    one has another connectivity. Returns ``(jobs, paths, pairs)``; ``pairs[k] = (i, j)`` of ``jobs[k]``.
    """
    paths = mesh_files(meshes) if isinstance(meshes, (str, os.PathLike)) else [Path(p) for p in meshes]
    if check:
        from .io import load_meshes

        load_meshes(paths, validate=True)  # the one connectivity check: a mismatch names both files
    row = {k: v for k, v in (options or {}).items()}
    rows, pairs = [], []
    for i, a in enumerate(paths):
        for j, b in enumerate(paths):
            if i == j or (symmetric and j < i):
                continue
            rows.append({"a": str(a), "b": str(b), "K": n_steps, "out": f"{a.stem}__{b.stem}", **row})
            pairs.append((i, j))
    return jobs_from_rows(rows), paths, pairs


# =========================================================================== hashing and resume
def _file_digest(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def job_hash(job: Job) -> str:
    """sha256 of what decides a job's result: the bytes of its input files (in order), its kind, ``n_steps`` and
    options (canonical JSON). File names and the nric version are not part of it. Raises ``OSError`` for a
    missing file."""
    payload = {"kind": job.kind, "n_steps": job.n_steps, "options": job.options,
               "inputs": [_file_digest(p) for p in job.inputs]}
    return hashlib.sha256(json.dumps(payload, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _read_report(folder: Path):
    try:
        return json.loads((Path(folder) / "report.json").read_text())
    except (OSError, ValueError):
        return None


def _folder_hash(folder: Path):
    report = _read_report(folder)
    batch = report.get("batch") if isinstance(report, dict) else None
    return batch.get("job_hash") if isinstance(batch, dict) else None


_BATCH_FILES = ("summary.csv", "summary.parquet", "energy_matrix.npy", "energy_matrix.csv", "length_matrix.npy",
                "length_matrix.csv")


def _clean_temp(out: Path, names) -> None:
    """Remove what killed attempts left: temporary folders ``.<job>.XXXX.tmp`` and temporary summary files."""
    names = set(names)
    for p in out.glob(".*.tmp"):
        if p.is_file() and p.name[1:].rsplit(".", 2)[0] in _BATCH_FILES:  # a killed batch's summary, half written
            p.unlink(missing_ok=True)
            continue
        if p.is_dir() and p.name[1:].rsplit(".", 2)[0] in names:
            # Renamed away first: an attempt still writing there (a task of a killed batch that its worker
            # finishes) then fails to install it, rather than installing what is half deleted.
            trash = p.with_name(f"{p.name}.deleting-{os.getpid()}")
            try:
                p.rename(trash)
            except OSError:
                continue
            shutil.rmtree(trash, ignore_errors=True)


# =========================================================================== one job (in a worker)
_SPACES = None  # this process's shape spaces, one per connectivity and energy (a bounded cache)


def _space(F, n_vertices: int, mu: float, lam: float):
    """The :class:`nric.ShapeSpace` of ``F`` and these energy parameters, kept for the next job of this process."""
    global _SPACES
    import numpy as np

    from .space import ShapeSpace
    from .topology import BoundedCache

    if _SPACES is None:
        _SPACES = BoundedCache(8)
    F = np.ascontiguousarray(F, dtype=np.int64)
    key = (hashlib.sha256(F.tobytes()).hexdigest(), F.shape, int(n_vertices), float(mu), float(lam))
    return _SPACES.get(key, lambda: ShapeSpace(F, n_vertices=n_vertices, mu=mu, lam=lam))


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    else:
        text = str(exc) or type(exc).__name__
        if not isinstance(exc, (NRICError, MemoryError)):
            text = f"{type(exc).__name__}: {text}"
    return " ".join(text.split())


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _record(job: Job, status: str, *, h=None, report=None, message=None, out=None, worker=None) -> dict:
    """One row of the summary."""
    rec = dict.fromkeys(SUMMARY_COLUMNS)
    rec.update(name=job.name, kind=job.kind, inputs=";".join(str(p) for p in job.inputs), n_steps=job.n_steps,
               status=status, message=message, job_hash=h, worker=worker,
               folder=str(Path(out) / job.name) if out is not None and status in ("done", "skipped", "not_converged")
               else None)
    if report:
        rec["success"] = bool(report.get("success"))
        rec["iterations"] = report.get("iterations")
        rec["wall_time_s"] = (report.get("wall_time_s") or {}).get("total")
        rec["message"] = message if message is not None else report.get("message")
        steps = report.get("step_energies")
        if job.kind == "mean":
            rec["energy"] = report.get("energy")
        elif steps is not None and all(w is not None for w in steps):
            energy = report.get("path_energy")
            if energy is None:  # extrapolation: the path energy of the shapes it reached
                energy = len(steps) * float(sum(steps))
            rec["path_energy"] = energy
            rec["geodesic_length"] = math.sqrt(max(energy, 0.0)) if energy is not None else None
            rec["step_length_sum"] = float(sum(math.sqrt(max(w, 0.0)) for w in steps))
    return rec


def _max_memory_option(space_call, budget_gb):
    """``{"max_memory": budget_gb}`` where the solver accepts it (and a budget is set), else ``{}``."""
    if budget_gb is None:
        return {}
    import inspect

    try:
        return {"max_memory": budget_gb} if "max_memory" in inspect.signature(space_call).parameters else {}
    except (TypeError, ValueError):
        return {}


def run_job(job: Job, out, h: str | None = None, *, max_memory: float | None = None, progress=None) -> dict:
    """Run one job into ``out/<job.name>`` and return its summary record (never raises for a job's failure).

    ``h``: the job's hash (:func:`job_hash`; computed here if None). A folder already holding a report with this
    hash is kept (status ``skipped``); otherwise the result is written atomically, and where another attempt of
    the same job put an equivalent folder there first, that one is kept. ``max_memory`` (GB): the solver's memory
    budget, passed on where :func:`nric.interpolate` takes one.
    """
    out = Path(out)
    worker = _worker_name()
    if job.error is not None:
        return _record(job, "failed", message=job.error, worker=worker)
    try:
        h = job_hash(job) if h is None else h
        final = out / job.name
        if _folder_hash(final) == h:
            return _record(job, "skipped", h=h, report=_read_report(final), out=out, worker=worker)
        from .io import load_meshes
        from .outputs import extrapolate_to_folder, interpolate_to_folder, mean_to_folder

        opts = dict(job.options)
        fmt = opts.pop("format", "ply")
        degenerate_tol = opts.pop("degenerate_tol", None)
        meshes, F = load_meshes(job.inputs, degenerate_rtol=degenerate_tol)  # the one connectivity check
        mu, lam = float(opts.get("mu", 1.0)), float(opts.get("lam", 1.0))
        space = _space(F, meshes.shape[1], mu, lam)
        extra = {"batch": {"job_hash": h, "name": job.name, "kind": job.kind}}
        def keep(folder):  # another attempt of this job was there first
            return _folder_hash(folder) == h

        common = {"inputs": list(job.inputs), "fmt": fmt, "report_extra": extra, "space": space, "keep": keep,
                  "progress": progress}
        if job.kind == "interpolate":
            skip = not opts.pop("full", False)
            frames, resample = opts.pop("frames", None), opts.pop("resample", None)
            resample_error = opts.pop("resample_error", False)
            if "max_memory" not in opts:  # a row's own budget, else the worker's share
                opts.update(_max_memory_option(space.interpolate, max_memory))
            run = interpolate_to_folder(final, meshes[0], meshes[1], F, job.n_steps, options=opts, skip=skip,
                                        frames=frames, resample=resample, resample_error=resample_error, **common)
        elif job.kind == "extrapolate":
            run = extrapolate_to_folder(final, meshes[0], meshes[1], F, job.n_steps, options=opts, **common)
        else:
            weights = opts.pop("weights", None)
            run = mean_to_folder(final, list(meshes), F, weights=weights, options=opts, **common)
    except Exception as exc:  # noqa: BLE001  a job's failure is its row of the summary, never the batch's end
        return _record(job, "failed", h=h, message=_one_line(exc), worker=worker)
    report = run.report if run.written else (_read_report(final) or run.report)
    status = "done" if report.get("success", True) else "not_converged"
    return _record(job, status, h=h, report=report, out=out, worker=worker)


def _dask_task(job: Job, out: str, h: str | None, max_memory: float | None) -> dict:
    """:func:`run_job` in a Dask worker: torch threads from ``NRIC_NUM_THREADS`` (default 1, one per core)."""
    try:
        import torch

        torch.set_num_threads(max(int(os.environ.get("NRIC_NUM_THREADS", "1")), 1))
    except (ImportError, ValueError):
        pass
    return run_job(job, out, h, max_memory=max_memory)


# =========================================================================== the summary
def _csv_value(value):
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return value


def _atomic_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_summary(out, records) -> list[Path]:
    """Write ``out/summary.csv`` (and ``out/summary.parquet`` where pyarrow is installed), each atomically."""
    out = Path(out)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=SUMMARY_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for rec in records:
        writer.writerow({k: _csv_value(rec.get(k)) for k in SUMMARY_COLUMNS})
    written = [out / "summary.csv"]
    _atomic_bytes(written[0], buf.getvalue().encode())
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return written
    table = pa.Table.from_pylist([{k: rec.get(k) for k in SUMMARY_COLUMNS} for rec in records],
                                 schema=_parquet_schema(pa))
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    written.append(out / "summary.parquet")
    _atomic_bytes(written[1], sink.getvalue().to_pybytes())
    return written


def _parquet_schema(pa):
    types = {"n_steps": pa.int64(), "success": pa.bool_(), "iterations": pa.int64()}
    floats = ("path_energy", "geodesic_length", "step_length_sum", "energy", "wall_time_s")
    return pa.schema([(k, types.get(k, pa.float64() if k in floats else pa.string())) for k in SUMMARY_COLUMNS])


def _as_result(records):
    try:
        import pandas as pd
    except ImportError:
        return records
    return pd.DataFrame.from_records(records, columns=list(SUMMARY_COLUMNS))


# =========================================================================== the batch
def local_cluster(n_workers: int | None = None, memory_limit="auto", **options):
    """A ``distributed.LocalCluster`` of single-threaded worker processes (one per core by default) set up for
    nric's solves.

    Dask's nanny starts every worker with ``MALLOC_TRIM_THRESHOLD_=65536`` (``distributed.nanny.pre-spawn-environ``),
    which keeps glibc from raising its trim and mmap thresholds as the solver frees its large arrays, so each
    allocation of the next iteration faults its pages in again: a finger solve (K = 4) took 7.7-8.1 s with it
    against 6.9 s without, and 8 jobs on 2 workers ran at 1.47x the serial throughput. The workers here start
    without it (and, as Dask's default, with one BLAS thread each; ``NRIC_NUM_THREADS`` of this process, else 1,
    for torch)."""
    import dask
    from distributed import LocalCluster

    environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {})
    environ.pop("MALLOC_TRIM_THRESHOLD_", None)
    environ.setdefault("NRIC_NUM_THREADS", os.environ.get("NRIC_NUM_THREADS", "1"))
    with dask.config.set({"distributed.nanny.pre-spawn-environ": environ}):
        return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, memory_limit=memory_limit,
                            dashboard_address=None, **options)


def _connect(client):
    """``(client, owned)``: a ``distributed.Client`` for ``client`` (a Client, a scheduler address, or
    ``"local"``: :func:`local_cluster`, one single-threaded worker process per core)."""
    if client is None or not isinstance(client, str):
        return client, False
    from distributed import Client

    if client == "local":
        return Client(local_cluster()), True
    return Client(client), True


def run(jobs, client=None, *, out="nric-batch", progress=None, max_memory: float | None = None,
        summary: bool = True, records: bool = False):
    """Run a batch of jobs into the folder ``out``; returns the summary, one record per job in the jobs' order.

    Parameters
    ----------
    jobs : sequence of Job or dict, or a path
        Jobs, rows as :func:`jobs_from_rows` takes them, or a CSV file (:func:`read_jobs`).
    client : distributed.Client, str or None
        None: every job in this process, one after the other. A ``distributed.Client``, a scheduler address
        (``"tcp://host:8786"``), or ``"local"`` (a local cluster: one single-threaded worker process per core):
        the jobs as Dask tasks, largest first.
    out : path
        The batch folder: one folder per job, ``summary.csv`` (and ``summary.parquet`` with pyarrow), rewritten
        after every job.
    progress : callable(dict), optional
        Called with ``total``, ``done``, ``failed``, ``skipped``, ``running``, ``elapsed_s``, ``left_s`` (an
        estimate, None until one job finished) whenever a job finishes.
    max_memory : float, optional
        GB a job's solver may use (passed on where :func:`nric.interpolate` accepts ``max_memory``).
    summary : bool
        Write the summary files.
    records : bool
        Return the list of records even where pandas is installed (default: a DataFrame then).

    Returns
    -------
    list of dict or pandas.DataFrame
        Columns :data:`SUMMARY_COLUMNS`; ``status`` is ``done``, ``skipped`` (its folder already held this
        result), ``not_converged`` (written, the solver reported ``success=False``) or ``failed`` (nothing
        written; ``message`` says why, in one line); in the summary file of an interrupted batch, ``not_run``.
    """
    if isinstance(jobs, (str, os.PathLike)):
        jobs = read_jobs(jobs)
    jobs = list(jobs)
    if not all(isinstance(j, Job) for j in jobs):
        jobs = jobs_from_rows(jobs)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _clean_temp(out, [j.name for j in jobs])
    t0 = time.perf_counter()
    results: list = [None] * len(jobs)
    hashes: list = [None] * len(jobs)
    todo = []
    for k, job in enumerate(jobs):  # what is already there: never run again
        if job.error is not None:
            results[k] = _record(job, "failed", message=job.error)
            continue
        try:
            hashes[k] = job_hash(job)
        except OSError as exc:
            results[k] = _record(job, "failed", message=_one_line(exc))
            continue
        if _folder_hash(out / job.name) == hashes[k]:
            results[k] = _record(job, "skipped", h=hashes[k], report=_read_report(out / job.name), out=out)
        else:
            todo.append(k)
    todo.sort(key=lambda k: -jobs[k].size())  # largest first: the batch does not end on one long job
    sizes = {k: jobs[k].size() or 1.0 for k in todo}
    state = {"finished_size": 0.0, "running": 0}

    def report_progress():
        if progress is None:
            return
        counts = {s: sum(1 for r in results if r is not None and r["status"] == s)
                  for s in ("done", "failed", "skipped", "not_converged")}
        elapsed = time.perf_counter() - t0
        left_size = sum(sizes[k] for k in todo if results[k] is None)
        rate = state["finished_size"] / elapsed if state["finished_size"] > 0 else None
        progress({"total": len(jobs), "done": counts["done"] + counts["not_converged"], "failed": counts["failed"],
                  "skipped": counts["skipped"], "not_converged": counts["not_converged"],
                  "running": state["running"], "elapsed_s": elapsed,
                  "left_s": left_size / rate if rate else (0.0 if not left_size else None)})

    def finished(k, rec):
        results[k] = rec
        state["finished_size"] += sizes[k]
        if summary:
            write_summary(out, [r for r in results if r is not None])
        report_progress()

    if summary:
        write_summary(out, [r for r in results if r is not None])
    client, owned = _connect(client)
    try:
        if client is None:
            for k in todo:
                state["running"] = 1
                report_progress()
                finished(k, run_job(jobs[k], out, hashes[k], max_memory=max_memory))
            state["running"] = 0
        else:
            _run_dask(client, jobs, todo, hashes, out, max_memory, finished, state, report_progress)
    finally:
        if owned:
            cluster = getattr(client, "cluster", None)
            client.close()
            if cluster is not None:
                cluster.close()
        if summary:
            write_summary(out, [r if r is not None else _record(jobs[k], "not_run", h=hashes[k],
                                                                message="the batch was interrupted")
                                for k, r in enumerate(results)])
    _clean_temp(out, [j.name for j in jobs])
    return results if records else _as_result(results)


def _run_dask(client, jobs, todo, hashes, out, max_memory, finished, state, report_progress):
    from distributed import as_completed

    tag = hashlib.sha256(str(out.resolve()).encode()).hexdigest()[:10]
    futures = {}
    for rank, k in enumerate(todo):
        future = client.submit(_dask_task, jobs[k], str(out.resolve()), hashes[k], max_memory,
                               key=f"nric-batch-{tag}-{jobs[k].name}-{(hashes[k] or '')[:10]}", pure=False,
                               priority=len(todo) - rank)
        futures[future] = k
    try:
        n_threads = sum(client.nthreads().values())
    except Exception:  # noqa: BLE001  (only for the running count of the progress display)
        n_threads = 1
    remaining = len(futures)
    state["running"] = min(remaining, max(n_threads, 1))
    report_progress()
    try:
        for future in as_completed(list(futures)):
            k = futures[future]
            try:
                rec = future.result()
            except Exception as exc:  # noqa: BLE001  the task itself failed: its worker died too often
                rec = _record(jobs[k], "failed", h=hashes[k], message=_one_line(exc))
            remaining -= 1
            with contextlib.suppress(Exception):  # only for the running count of the display
                n_threads = sum(client.nthreads().values())
            state["running"] = min(remaining, max(n_threads, 1))
            finished(k, rec)
    finally:
        pending = [f for f in futures if not f.done()]
        if pending:
            client.cancel(pending)


# =========================================================================== distance matrices
@dataclass
class DistanceMatrix:
    """The path energies and geodesic lengths between every two meshes of a collection.

    Attributes
    ----------
    names : list of str
        The meshes (file stems), in matrix order.
    energy : (n_meshes, n_meshes) float64 array
        ``energy[i, j]``: path energy of the K-step geodesic from mesh i to mesh j; 0 on the diagonal, NaN where
        the job failed. Not symmetric unless ``symmetric`` (then ``energy[j, i] = energy[i, j]`` for i < j).
    length : (n_meshes, n_meshes) float64 array
        ``sqrt(energy)`` (``= sqrt(K * sum_k W_k)``).
    symmetric : bool
    summary : list of dict
        The batch's records.
    """

    names: list
    energy: object
    length: object
    symmetric: bool
    summary: list

    def save(self, out) -> list[Path]:
        """Write ``energy_matrix.npy/.csv`` and ``length_matrix.npy/.csv`` into ``out`` (atomically)."""
        import numpy as np

        out = Path(out)
        written = []
        for name, matrix in (("energy_matrix", self.energy), ("length_matrix", self.length)):
            buf = io.BytesIO()
            np.save(buf, matrix)
            _atomic_bytes(out / f"{name}.npy", buf.getvalue())
            text = io.StringIO()
            writer = csv.writer(text, lineterminator="\n")
            writer.writerow(["", *self.names])
            for label, row in zip(self.names, matrix):
                writer.writerow([label, *(repr(float(v)) if math.isfinite(v) else "" for v in row)])
            _atomic_bytes(out / f"{name}.csv", text.getvalue().encode())
            written += [out / f"{name}.npy", out / f"{name}.csv"]
        return written


def matrix_from_records(paths, pairs, records, *, symmetric: bool = False) -> DistanceMatrix:
    """The :class:`DistanceMatrix` of the records of :func:`all_pairs_jobs`' jobs (``pairs[k]`` of ``records[k]``)."""
    import numpy as np

    n = len(paths)
    energy = np.full((n, n), np.nan)
    np.fill_diagonal(energy, 0.0)
    for (i, j), rec in zip(pairs, records):
        value = rec.get("path_energy") if rec["status"] in ("done", "skipped", "not_converged") else None
        energy[i, j] = np.nan if value is None else float(value)
        if symmetric:
            energy[j, i] = energy[i, j]
    length = np.sqrt(np.maximum(energy, 0.0), where=np.isfinite(energy), out=np.full_like(energy, np.nan))
    return DistanceMatrix([Path(p).stem for p in paths], energy, length, symmetric, list(records))


def pending(jobs, out) -> list[int]:
    """Indices of the jobs that :func:`run` would run into ``out``: valid, and not already there (same hash)."""
    todo = []
    for k, job in enumerate(jobs):
        if job.error is not None:
            continue
        try:
            h = job_hash(job)
        except OSError:
            continue
        if _folder_hash(Path(out) / job.name) != h:
            todo.append(k)
    return todo


def distance_matrix(meshes, n_steps: int, client=None, *, out=None, symmetric: bool = False, progress=None,
                    max_memory: float | None = None, **options) -> DistanceMatrix:
    """Path energies and geodesic lengths between every two of ``meshes`` (paths of one connectivity, or a folder).

    ``symmetric=False`` (default) solves both orders, i -> j and j -> i, since the shell energy W is not
    symmetric; ``symmetric=True`` solves i < j only and mirrors. The diagonal is 0 (a path from a shape to itself
    has zero energy). ``out``: the batch folder (each geodesic's frames, the summary and the matrices); default a
    temporary folder removed at the end. ``options``: of :func:`nric.interpolate`, for every pair.
    """
    import tempfile

    jobs, paths, pairs = all_pairs_jobs(meshes, n_steps, symmetric=symmetric, options=options)
    tmp = None
    if out is None:
        tmp = out = tempfile.mkdtemp(prefix="nric-distance-matrix-")
    try:
        recs = run(jobs, client, out=out, progress=progress, max_memory=max_memory, records=True)
        result = matrix_from_records(paths, pairs, recs, symmetric=symmetric)
        if tmp is None:
            result.save(out)
        return result
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
