"""``nric interpolate A B --steps K --out DIR``: the shapes between two meshes, written as frames.

Writes ``DIR/frame_000.ply`` ... ``DIR/frame_K.ply`` (zero-padded to at least three digits) and a JSON report
(default ``DIR/report.json``). Everything is written into a temporary folder beside ``DIR`` and renamed into
place at the end, so a failed or interrupted run leaves no partial frames; a non-empty ``DIR`` is refused
unless ``--force``.
"""

from __future__ import annotations

import json
import logging
import math
import re
import sys
import time
from pathlib import Path

from .main import (UserError, add_command, add_degenerate_tol_argument, add_energy_arguments, configure_torch_threads,
                   log_warnings)

log = logging.getLogger("nric.cli")

_SOLVERS = {"kkt": "kkt", "augmented-lagrangian": "augmented-lagrangian", "al": "augmented-lagrangian"}


def add_parsers(subparsers) -> None:
    p = add_command(
        subparsers, "interpolate", handle_interpolate,
        help="interpolate mesh A to mesh B (time-discrete geodesic in NRIC)",
        description="Compute the shapes between two meshes with the same connectivity and write them as "
                    "frames DIR/frame_000.ply ... DIR/frame_K.ply plus a JSON report. The default method "
                    "minimises the discrete path energy over the edge lengths and dihedral angles of the "
                    "inner shapes under the integrability conditions (Sassen et al. 2020).",
        epilog="exit code 1: the solver reported success=False (frames and report are still written).",
    )
    p.add_argument("mesh_a", metavar="A", type=Path, help="start mesh")
    p.add_argument("mesh_b", metavar="B", type=Path, help="end mesh (same connectivity as A)")
    p.add_argument("--steps", "-K", dest="steps", type=int, required=True,
                   help="number of segments K (K + 1 frames, both ends included)")
    p.add_argument("--out", "-o", dest="out", type=Path, required=True, help="output folder")
    p.add_argument("--method", choices=("geodesic", "linear", "nodal"), default="geodesic",
                   help="geodesic: NRIC geodesic (default); linear: linear NRIC blend reconstructed by least "
                        "squares; nodal: the same geodesic computed in vertex positions")
    p.add_argument("--solver", choices=tuple(_SOLVERS), default="kkt",
                   help="for --method geodesic: kkt (Newton on the KKT system, default) or "
                        "augmented-lagrangian (the reference implementation's solver; 'al' for short)")
    p.add_argument("--linear-solver", choices=("auto", "direct", "multigrid"), default="auto",
                   help="for --solver kkt: direct (one Cholesky factor of the whole path), multigrid (PCG with "
                        "a V-cycle in time over per-shape factors: memory linear in K), or auto (default: "
                        "both sized before factorising; direct while its factor is small, or under 3x the "
                        "per-shape factors together (K < 7) and under 0.5 GB; multigrid beyond or where direct "
                        "does not fit --max-memory; report.json says which ran and why)")
    p.add_argument("--max-memory", type=float, default=None, metavar="GB",
                   help="peak memory this run may reach, in GB (default: what it holds plus 80%% of the "
                        "available memory); a linear solver predicted not to fit is not started, and when none "
                        "fits the run ends at once with exit code 2 and what each needs")
    p.add_argument("--start", choices=("auto", "linear", "half", "least-squares", "multilevel"), default="auto",
                   help="initial path for the geodesic solver: linear (the linear NRIC blend), multilevel (the "
                        "path of K/2, K/4, ... steps refined by geodesic midpoints), half, least-squares, or auto "
                        "(default: multilevel for --solver kkt from K = 8, even, on meshes of about 2000 vertices "
                        "and more, else linear)")
    add_energy_arguments(p, size_of="bounding-box diagonal", ratio_of="mean edge length",
                         weight_note=", so units do not change the result",
                         ratio_note=" (about 0.01 to 1 for the paper's examples)")
    p.add_argument("--tol", type=float, default=None, help="optimality tolerance, relative to the start")
    p.add_argument("--max-iter", type=int, default=None, help="iteration limit of the solver")
    p.add_argument("--max-time", type=float, default=None, help="wall-clock limit of the solver in seconds")
    add_degenerate_tol_argument(p)
    p.add_argument("--start-from", type=Path, default=None, metavar="DIR",
                   help="start from the frames of an earlier run (those DIR/report.json lists, else "
                        "DIR/frame_N.ply or .obj; K + 1 of them): a converged path restarts in 0-1 iterations")
    p.add_argument("--full", action="store_true",
                   help="solve for every edge; by default edges equal in A and B beyond a buffer of --skip-rings "
                        "vertex rings around those that differ are held at their common value")
    p.add_argument("--skip-tol", type=float, default=None,
                   help="edges whose lengths (relative) and angles (radians) differ by at most this count as equal "
                        "(default: equal to rounding); trades accuracy for time")
    p.add_argument("--skip-rings", type=int, default=None,
                   help="width of that buffer in vertex rings (default 96; the difference to --full decays about "
                        "exponentially with it)")
    p.add_argument("--isometric", action="store_true",
                   help="the isometric geodesic of the reference code: lengths held at A's (A and B must have equal "
                        "lengths), only the dihedral angles are solved for")
    p.add_argument("--frames", type=int, default=None, metavar="N",
                   help="write N frames resampled from the K-step path instead of its K + 1 shapes (N >= 2; a frame "
                        "at a shape's time is that shape exactly, so N = K + 1 writes the path itself)")
    p.add_argument("--resample", choices=("exact", "spline"), default=None,
                   help="how --frames makes the frames between the path's shapes: exact (geodesic subdivision of each "
                        "segment, the default; cheapest with N - 1 a multiple of K) or spline (cubic spline in NRIC "
                        "through the shapes, reconstructed by least squares)")
    p.add_argument("--resample-error", action="store_true",
                   help="with --frames: also compute the other mode and report the spline's error against the exact "
                        "frames (max vertex deviation / diagonal, path energy excess)")
    p.add_argument("--format", choices=("ply", "obj"), default="ply", help="frame file format (ply)")
    p.add_argument("--report", type=Path, default=None, help="report file (default DIR/report.json)")
    p.add_argument("--force", action="store_true",
                   help="replace a non-empty output folder (the old one is removed only once the new one is in place)")
    p.add_argument("--no-progress", action="store_true", help="no progress display on stderr")


class _Progress:
    """One status line on stderr, rewritten in place on a terminal and appended otherwise."""

    def __init__(self, enabled: bool, label: str):
        self.enabled = enabled
        self.label = label
        self.tty = sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self.drawn = False

    def __call__(self, info: dict) -> None:
        if not self.enabled:
            return
        text = (f"{self.label}: iteration {info['iteration']:3d}  energy {info['f']:.10g}  "
                f"|G| {info.get('violation', 0.0):.1e}  |grad| {info.get('optimality', 0.0):.1e}  "
                f"{time.perf_counter() - self.t0:6.1f} s")
        if self.tty:
            sys.stderr.write("\r" + text + "\x1b[K")
        else:
            sys.stderr.write(text + "\n")
        sys.stderr.flush()
        self.drawn = True

    def close(self) -> None:
        if self.enabled and self.drawn and self.tty:
            sys.stderr.write("\n")
            sys.stderr.flush()


def start_frame_files(folder: Path, n_steps: int) -> list[Path]:
    """The K + 1 frames of an earlier run in ``folder``, in path order.

    The run's ``report.json`` lists its frames; without one, only names ``frame_<number>.ply|obj|off`` count (a
    screenshot ``frame_preview.png`` or a plot beside the frames is not a frame), ordered by their number.
    """
    from .reports import FRAME_NAME, frame_paths

    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"--start-from {folder}: expected the folder of an earlier run, found "
                        f"{'a file' if folder.exists() else 'nothing'}")
    paths = None
    report = folder / "report.json"
    if report.is_file():
        try:
            listed = json.loads(report.read_text()).get("frames")
        except (OSError, ValueError, AttributeError) as exc:
            raise UserError(f"--start-from {folder}: cannot read {report}: {exc}") from exc
        if isinstance(listed, list) and all(isinstance(n, str) and FRAME_NAME.fullmatch(n) for n in listed):
            paths = [folder / name for name in listed]
    if paths is None:
        try:
            paths = frame_paths(folder)
        except FileNotFoundError:
            paths = []
    if len(paths) != n_steps + 1:
        raise UserError(f"--start-from {folder}: expected {n_steps + 1} frames (one per shape of -K {n_steps}), "
                        f"found {len(paths)} ({'listed in report.json' if report.is_file() else 'frame_N.ply/.obj'})")
    return paths


def replace_folder(new: Path, out: Path) -> None:
    """:func:`nric.outputs.replace_folder` (imported when called, so ``nric --help`` stays instant)."""
    from nric.outputs import replace_folder as replace

    replace(new, out)


def _check_output_folder(out: Path, inputs, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: expected a folder, found a file")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise UserError(f"--out {out}: folder is not empty (use --force to replace it)")
        resolved = out.resolve()
        for path in inputs:
            if resolved in Path(path).resolve().parents:
                raise UserError(f"--out {out}: refusing to replace a folder that holds the input {path}")


# The library's argument names and the flags that set them: the library checks the options (once, in
# nric.space.check_interpolate_options; every message begins with the argument's name), the CLI names the flag.
_FLAGS = {"n_steps": "--steps", "method": "--method", "solver": "--solver", "start": "--start",
          "bending_weight": "--bending-weight", "bending_ratio": "--bending-ratio", "mu": "--mu", "lam": "--lambda",
          "tol": "--tol", "max_iter": "--max-iter", "max_time": "--max-time", "skip_tol": "--skip-tol",
          "skip_rings": "--skip-rings", "isometric": "--isometric", "linear_solver": "--linear-solver",
          "max_memory": "--max-memory"}


def flag_message(message: str) -> str:
    """A library message about an argument, with the argument's name (where it begins the message) replaced by
    its flag: ``"max_time must be ..."`` -> ``"--max-time must be ..."``, ``"isometric=True needs ..."`` ->
    ``"--isometric needs ..."``."""
    name = re.match(r"([a-z_]+)(=True)?", message)
    if name is None or name.group(1) not in _FLAGS:
        return message
    return _FLAGS[name.group(1)] + message[name.end():]


def _options(args) -> dict:
    """The options of :func:`nric.interpolate` that the flags give."""
    return {"method": args.method, "solver": _SOLVERS[args.solver], "start": args.start,
            "bending_weight": args.bending_weight, "bending_ratio": args.bending_ratio, "mu": args.mu,
            "lam": args.lam, "tol": args.tol, "max_iter": args.max_iter, "max_time": args.max_time,
            "skip_tol": args.skip_tol, "skip_rings": args.skip_rings, "isometric": args.isometric,
            "linear_solver": args.linear_solver, "max_memory": args.max_memory}


def handle_interpolate(args) -> int:
    # The CLI's own limit (frames are files), then the library's checks of the options, before any file is read.
    if not 1 <= args.steps <= 10000:
        raise UserError(f"--steps must be between 1 and 10000, got {args.steps}")
    if args.degenerate_tol is not None and not (math.isfinite(args.degenerate_tol) and args.degenerate_tol >= 0):
        raise UserError(f"--degenerate-tol must be a finite number >= 0, got {args.degenerate_tol}")
    if args.frames is None and (args.resample is not None or args.resample_error):
        raise UserError(f"{'--resample' if args.resample is not None else '--resample-error'} applies with --frames N")
    if args.frames is not None and not 2 <= args.frames <= 100000:
        raise UserError(f"--frames must be between 2 and 100000, got {args.frames}")
    from nric.errors import NRICError
    from nric.space import check_interpolate_options

    options = _options(args)
    try:
        check_interpolate_options(args.steps, **options)
    except NRICError as exc:
        raise UserError(flag_message(str(exc))) from None
    inputs = [args.mesh_a, args.mesh_b]
    _check_output_folder(args.out, inputs, args.force)
    configure_torch_threads()

    from nric.io import atomic_write, check_output_path, load_meshes
    from nric.outputs import interpolate_to_folder

    # load_meshes is the one place that checks files against each other: A, B and the frames of --start-from
    # (each against A, so a mismatch names both files).
    start_frames = start_frame_files(args.start_from, args.steps) if args.start_from is not None else []
    meshes, F_a = load_meshes([args.mesh_a, args.mesh_b, *start_frames], degenerate_rtol=args.degenerate_tol)
    A, B = meshes[0], meshes[1]
    start = meshes[2:] if start_frames else args.start
    if args.report is not None:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        check_output_path(args.report, inputs=inputs)

    label = args.method if args.method != "geodesic" else f"geodesic/{options['solver']}"
    progress = _Progress(not args.no_progress and log.getEffectiveLevel() <= logging.INFO, label)
    try:  # the same solve-and-write as every job of nric batch
        run = interpolate_to_folder(args.out, A, B, F_a, args.steps, inputs=inputs, options=options, start=start,
                                    skip=not args.full, progress=progress, frames=args.frames,
                                    resample=args.resample, resample_error=args.resample_error, fmt=args.format,
                                    write_report=args.report is None)
    except NRICError as exc:  # options that only the meshes rule out (--isometric on ends of other lengths)
        message = flag_message(str(exc))
        if message == str(exc):
            raise
        raise UserError(message) from None
    finally:
        progress.close()
    log_warnings(run.warnings)  # the failure is reported below
    result, resampled, report = run.result, run.resampled, run.report
    frames, out = report["frames"], args.out
    if args.report is not None:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(args.report, "w", inputs=inputs) as fh:
            fh.write(json.dumps(report, indent=2) + "\n")

    log.info("wrote %d frames to %s: path energy %.10g, max |G| %.1e, %d iterations, %d factorisations, "
             "%.2f s", len(frames), out, result.path_energy, result.max_integrability_violation,
             result.iterations, result.n_factorizations, result.wall_time_s["total"])
    if resampled is not None and resampled.error is not None:
        log.info("resampled %d frames (%s): the spline's max vertex deviation from the exact frames %.2e of the "
                 "diagonal, path energy excess %.2e relative", len(frames), resampled.mode,
                 resampled.error["max_vertex_deviation"], resampled.error["relative_energy_excess"])
    if not result.success:
        log.warning("the solver did not converge: %s", result.message)
        return 1
    if resampled is not None and not resampled.success:
        log.warning("resampling did not succeed: %s", resampled.message)
        return 1
    return 0
