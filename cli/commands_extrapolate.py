"""``nric extrapolate A A1 --steps N --out DIR``: shoot a discrete geodesic from its first two shapes.

Writes ``DIR/frame_000.ply`` (A exactly), ``DIR/frame_001.ply`` (A1 exactly), ... ``DIR/frame_N.ply`` and a JSON
report (default ``DIR/report.json``), through a temporary folder renamed into place at the end (a failed or
interrupted run leaves no partial frames); a non-empty ``DIR`` is refused unless ``--force``. A step that does not
converge ends the path: the frames before it are written, and the exit code is 1.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from pathlib import Path

from .main import (UserError, add_command, add_degenerate_tol_argument, add_energy_arguments, configure_torch_threads,
                   log_warnings)

log = logging.getLogger("nric.cli")

# The library's argument names and the flags that set them (library messages begin with the argument's name).
_FLAGS = {"n_steps": "--steps", "bending_weight": "--bending-weight", "bending_ratio": "--bending-ratio",
          "mu": "--mu", "lam": "--lambda", "tol": "--tol", "tol_constraint": "--tol-constraint",
          "max_iter": "--max-iter"}


def add_parsers(subparsers) -> None:
    p = add_command(
        subparsers, "extrapolate", handle_extrapolate,
        help="shoot a geodesic from mesh A through mesh A1 (discrete exponential map in NRIC)",
        description="Continue the path A -> A1 (two meshes with one connectivity) as a time-discrete geodesic of "
                    "the shell energy: each next shape solves the discrete Euler-Lagrange equation of the path "
                    "energy given the two before it (one constrained Newton solve per step, integrability kept). "
                    "Writes DIR/frame_000.ply (A), frame_001.ply (A1), ..., frame_N.ply plus a JSON report; every "
                    "frame after A1 is rigidly placed to continue the motion of the two before it.",
        epilog="exit code 1: a step did not converge (the frames before it and the report are still written).",
    )
    p.add_argument("mesh_a", metavar="A", type=Path, help="first shape")
    p.add_argument("mesh_a1", metavar="A1", type=Path, help="second shape (same connectivity as A)")
    p.add_argument("--steps", "-K", "-N", dest="steps", type=int, required=True,
                   help="number of steps N (N + 1 frames, A and A1 included)")
    p.add_argument("--out", "-o", dest="out", type=Path, required=True, help="output folder")
    add_energy_arguments(p, size_of="mean bounding-box diagonal of A and A1", ratio_of="mean edge length of A",
                         weight_note="; to continue a geodesic of 'nric interpolate', give the weight of its "
                                     "report (settings.bending_weight)")
    p.add_argument("--tol", type=float, default=1e-10,
                   help="per step: Euler-Lagrange residual relative to the step's gradient scale (1e-10); every "
                        "step then goes on to the precision floor")
    p.add_argument("--tol-constraint", type=float, default=1e-11,
                   help="per step: max |G| of the integrability conditions (1e-11)")
    p.add_argument("--max-iter", type=int, default=30, help="Newton iterations per step at most (30)")
    add_degenerate_tol_argument(p)
    p.add_argument("--format", choices=("ply", "obj"), default="ply", help="frame file format (ply)")
    p.add_argument("--report", type=Path, default=None, help="report file (default DIR/report.json)")
    p.add_argument("--force", action="store_true",
                   help="replace a non-empty output folder (the old one is removed only once the new one is in place)")
    p.add_argument("--no-progress", action="store_true", help="no progress display on stderr")


def _flag_message(message: str) -> str:
    import re

    name = re.match(r"[a-z_]+", message)
    if name is None or name.group(0) not in _FLAGS:
        return message
    return _FLAGS[name.group(0)] + message[name.end():]


class _StepProgress:
    """One line per step on stderr (rewritten in place on a terminal)."""

    def __init__(self, enabled: bool, n_steps: int):
        self.enabled, self.n_steps = enabled, n_steps
        self.tty = sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self.drawn = False

    def __call__(self, info: dict) -> None:
        if not self.enabled:
            return
        text = (f"extrapolate: shape {info['step']:3d} of {self.n_steps}  {info['iterations']} Newton iterations  "
                f"residual {info['optimality']:.1e}  |G| {info['violation']:.1e}  energy {info['energy']:.6g}  "
                f"{time.perf_counter() - self.t0:6.1f} s")
        sys.stderr.write(("\r" + text + "\x1b[K") if self.tty else text + "\n")
        sys.stderr.flush()
        self.drawn = True

    def close(self) -> None:
        if self.enabled and self.drawn and self.tty:
            sys.stderr.write("\n")
            sys.stderr.flush()


def handle_extrapolate(args) -> int:
    # The CLI's own limit (frames are files), then the library's checks of the options, before any file is read.
    if not 1 <= args.steps <= 10000:
        raise UserError(f"--steps must be between 1 and 10000, got {args.steps}")
    if args.degenerate_tol is not None and not (math.isfinite(args.degenerate_tol) and args.degenerate_tol >= 0):
        raise UserError(f"--degenerate-tol must be a finite number >= 0, got {args.degenerate_tol}")
    from nric.calculus import check_extrapolate_options
    from nric.errors import NRICError

    from .commands_interpolate import _check_output_folder

    options = {"bending_weight": args.bending_weight, "bending_ratio": args.bending_ratio, "mu": args.mu,
               "lam": args.lam, "tol": args.tol, "tol_constraint": args.tol_constraint, "max_iter": args.max_iter}
    try:
        check_extrapolate_options(args.steps, **options)
    except NRICError as exc:
        raise UserError(_flag_message(str(exc))) from None
    inputs = [args.mesh_a, args.mesh_a1]
    _check_output_folder(args.out, inputs, args.force)
    configure_torch_threads()

    from nric.io import atomic_write, check_output_path, load_meshes
    from nric.outputs import extrapolate_to_folder

    (A, A1), F = load_meshes(inputs, degenerate_rtol=args.degenerate_tol)  # the one connectivity check
    if args.report is not None:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        check_output_path(args.report, inputs=inputs)
    progress = _StepProgress(not args.no_progress and log.getEffectiveLevel() <= logging.INFO, args.steps)
    try:  # the same solve-and-write as an extrapolate job of nric batch
        run = extrapolate_to_folder(args.out, A, A1, F, args.steps, inputs=inputs, options=options,
                                    progress=progress, fmt=args.format, write_report=args.report is None)
    except NRICError as exc:  # what only the meshes rule out (a mesh that is not simply connected)
        raise UserError(_flag_message(str(exc))) from None
    finally:
        progress.close()
    log_warnings(run.warnings)  # the failure is reported below
    result, report, out = run.result, run.report, args.out
    if args.report is not None:
        with atomic_write(args.report, "w", inputs=inputs) as fh:
            fh.write(json.dumps(report, indent=2) + "\n")
    log.info("wrote %d frames to %s: %d Newton iterations, max |G| %.1e, step energies %.6g .. %.6g, %.2f s",
             len(result.vertices), out, result.iterations, result.max_integrability_violation,
             min(result.step_energies, default=0.0), max(result.step_energies, default=0.0),
             result.wall_time_s["total"])
    if not result.success:
        log.warning("extrapolation stopped: %s", result.message)
        return 1
    return 0
