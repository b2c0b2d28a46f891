"""``nric mean MESH... --out MEAN.ply``: the elastic mean of meshes with one connectivity.

Writes the mean mesh (format from the suffix: ``.ply``, ``.obj`` or ``.off``) and a JSON report beside it
(default ``MEAN.json``; ``--report FILE`` elsewhere), each atomically; an existing output is refused unless
``--force``, and an input is never overwritten.
"""

from __future__ import annotations

import json
import logging
import math
import re
import warnings
from pathlib import Path

from .main import (UserError, add_command, add_degenerate_tol_argument, add_energy_arguments, configure_torch_threads,
                   log_warnings)

log = logging.getLogger("nric.cli")

# The library's argument names and the flags that set them (the library checks the options; every message
# begins with the argument's name, the CLI names the flag).
_FLAGS = {"weights": "--weights", "start": "--start", "placement": "--placement",
          "bending_weight": "--bending-weight", "bending_ratio": "--bending-ratio", "mu": "--mu", "lam": "--lambda",
          "tol": "--tol", "max_iter": "--max-iter", "max_time": "--max-time"}


def add_parsers(subparsers) -> None:
    p = add_command(
        subparsers, "mean", handle_mean,
        help="elastic mean of meshes with one connectivity (in NRIC)",
        description="Compute the elastic mean of meshes with the same connectivity: the shape z that minimises "
                    "sum_i w_i W[z_i, z] (each input undeformed, the mean deformed; W the shell energy, membrane + "
                    "bending weight x bending) over its edge lengths and dihedral angles under the integrability "
                    "conditions, solved by Newton's method on the KKT system. Writes the mean mesh and a JSON "
                    "report beside it.",
        epilog="exit code 1: the solver reported success=False (the mean and the report are still written).",
    )
    p.add_argument("meshes", metavar="MESH", type=Path, nargs="+", help="input meshes (same connectivity)")
    p.add_argument("--out", "-o", dest="out", type=Path, required=True, metavar="MEAN.ply",
                   help="mean mesh to write (.ply, .obj or .off)")
    p.add_argument("--weights", type=float, nargs="+", default=None, metavar="W",
                   help="one weight per input, used as given (finite, >= 0, at least one > 0; default 1/n each)")
    add_energy_arguments(p, size_of="mean bounding-box diagonal of the inputs",
                         ratio_of="(mean edge length of the inputs)")
    p.add_argument("--tol", type=float, default=None, help="optimality tolerance, relative to the start")
    p.add_argument("--max-iter", type=int, default=None, help="iteration limit of the solver")
    p.add_argument("--max-time", type=float, default=None, help="wall-clock limit of the solver in seconds")
    p.add_argument("--start", choices=("average", "medoid"), default="medoid",
                   help="start of the solver: medoid (the input closest to all in the weighted energy, default) or "
                        "average (the weighted average of the inputs' NRIC: faster for close poses, may fail on "
                        "poses far apart)")
    p.add_argument("--placement", default="inputs", metavar="inputs|INDEX",
                   help="rigid placement of the mean: 'inputs' (best fit to all inputs as placed, weighted; "
                        "default) or the index of an input (0-based) to lie on")
    add_degenerate_tol_argument(p)
    p.add_argument("--report", type=Path, default=None, help="report file (default: MEAN with suffix .json)")
    p.add_argument("--force", action="store_true", help="replace existing output files (never an input)")
    p.add_argument("--no-progress", action="store_true", help="no progress display on stderr")


def flag_message(message: str) -> str:
    """A library message about an argument with the argument's name replaced by its flag."""
    name = re.match(r"[a-z_]+", message)
    if name is None or name.group(0) not in _FLAGS:
        return message
    return _FLAGS[name.group(0)] + message[name.end():]


def _placement(text: str):
    if text == "inputs":
        return text
    try:
        return int(text)
    except ValueError:
        raise UserError(f"--placement must be 'inputs' or the index of an input, got {text!r}") from None


def handle_mean(args) -> int:
    if args.degenerate_tol is not None and not (math.isfinite(args.degenerate_tol) and args.degenerate_tol >= 0):
        raise UserError(f"--degenerate-tol must be a finite number >= 0, got {args.degenerate_tol}")
    from nric.errors import NRICError
    from nric.mean import check_mean_options

    options = {"start": args.start, "placement": _placement(args.placement), "bending_weight": args.bending_weight,
               "bending_ratio": args.bending_ratio, "mu": args.mu, "lam": args.lam, "tol": args.tol,
               "max_iter": args.max_iter, "max_time": args.max_time}
    try:  # the options before any file is read
        check_mean_options(len(args.meshes), weights=args.weights, **options)
    except NRICError as exc:
        raise UserError(flag_message(str(exc))) from None
    report_path = args.report if args.report is not None else args.out.with_suffix(".json")
    if args.out.suffix.lower() not in (".ply", ".obj", ".off"):
        raise UserError(f"--out {args.out}: expected a .ply, .obj or .off file")
    if report_path.resolve() == args.out.resolve():
        raise UserError(f"--report {report_path}: the same file as --out")
    from nric.io import atomic_write, check_output_path, load_meshes, save_mesh

    inputs = list(args.meshes)
    for path, flag in ((args.out, "--out"), (report_path, "--report")):
        if path.exists() and not args.force:
            raise UserError(f"{flag} {path}: file exists (use --force to replace it)")
        path.parent.mkdir(parents=True, exist_ok=True)
        check_output_path(path, inputs=inputs)  # never over an input, even with --force
    configure_torch_threads()

    from nric.space import ShapeSpace

    from .commands_interpolate import _Progress

    meshes, F = load_meshes(inputs, degenerate_rtol=args.degenerate_tol)  # the one connectivity check
    progress = _Progress(not args.no_progress and log.getEffectiveLevel() <= logging.INFO, "mean/kkt")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = ShapeSpace(F).mean(meshes, args.weights, progress=progress, **options)
    finally:
        progress.close()
    log_warnings(caught)  # the failure is reported below

    report = result.report()
    report["inputs"] = [str(p) for p in inputs]
    report["output"] = str(args.out)
    save_mesh(args.out, result.vertices, result.faces, inputs=inputs)
    with atomic_write(report_path, "w", inputs=inputs) as fh:
        fh.write(json.dumps(report, indent=2) + "\n")
    log.info("wrote the mean of %d meshes to %s (report %s): energy %.10g, max |G| %.1e, %d iterations, "
             "%d factorisations, %.2f s", len(inputs), args.out, report_path, result.energy,
             result.max_integrability_violation, result.iterations, result.n_factorizations,
             result.wall_time_s["total"])
    if not result.success:
        log.warning("the solver did not converge: %s", result.message)
        return 1
    return 0
