"""``nric transfer A B C --steps K --out D.ply``: the shape that is to C what B is to A.

The deformation ``A -> B`` (the first step of their K-step geodesic) is carried to C along the geodesic ``A -> C``
by the pole ladder and shot from C for K steps (:func:`nric.transport.transfer`): an expression carried from one
face to another, a pose from one character to another of the same connectivity. Writes ``D`` (format from the
suffix) and a JSON report beside it (default ``D.json``), each atomically; ``--path DIR`` also writes the shot
path ``C .. D`` as frames. An existing output is refused unless ``--force``; an input is never overwritten.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import tempfile
import warnings
from pathlib import Path

from .main import (UserError, add_command, add_degenerate_tol_argument, add_energy_arguments, configure_torch_threads,
                   log_warnings)

log = logging.getLogger("nric.cli")


def add_parsers(subparsers) -> None:
    p = add_command(
        subparsers, "transfer", handle_transfer,
        help="the shape that is to C what B is to A (deformation transfer by parallel transport in NRIC)",
        description="Carry the deformation from mesh A to mesh B over to mesh C (all three with one connectivity): "
                    "the first step of the K-step geodesic A -> B is transported along the geodesic A -> C by the "
                    "pole ladder (reflections through geodesic midpoints) and shot from C for K steps by the "
                    "discrete exponential map. Writes the result D and a JSON report beside it. D is placed where "
                    "C is, moved by the rigid motion that best fits A to B.",
        epilog="exit code 1: a solver reported success=False (D and the report are still written).",
    )
    p.add_argument("mesh_a", metavar="A", type=Path, help="the undeformed mesh")
    p.add_argument("mesh_b", metavar="B", type=Path, help="A deformed (same connectivity)")
    p.add_argument("mesh_c", metavar="C", type=Path, help="the mesh to deform like A -> B (same connectivity)")
    p.add_argument("--steps", "-K", dest="steps", type=int, required=True,
                   help="steps K of the geodesics A -> B and A -> C and of the shot path C -> D")
    p.add_argument("--out", "-o", dest="out", type=Path, required=True, help="result D (.ply, .obj or .off)")
    add_energy_arguments(p, size_of="mean bounding-box diagonal of A and B", ratio_of="mean edge length of A")
    p.add_argument("--tol", type=float, default=None, help="optimality tolerance of the geodesic solves")
    p.add_argument("--max-iter", type=int, default=None, help="iteration limit of the geodesic solves")
    add_degenerate_tol_argument(p)
    p.add_argument("--path", dest="path_dir", type=Path, default=None, metavar="DIR",
                   help="also write the shot path C .. D as DIR/frame_000.ply ... (K + 1 frames)")
    p.add_argument("--report", type=Path, default=None, help="report file (default: D with suffix .json)")
    p.add_argument("--force", action="store_true", help="replace existing outputs (never an input)")


def handle_transfer(args) -> int:
    if not 1 <= args.steps <= 10000:
        raise UserError(f"--steps must be between 1 and 10000, got {args.steps}")
    if args.degenerate_tol is not None and not (math.isfinite(args.degenerate_tol) and args.degenerate_tol >= 0):
        raise UserError(f"--degenerate-tol must be a finite number >= 0, got {args.degenerate_tol}")
    from nric.errors import NRICError
    from nric.space import check_interpolate_options

    from .commands_interpolate import _check_output_folder, flag_message, replace_folder

    options = {"bending_weight": args.bending_weight, "bending_ratio": args.bending_ratio, "tol": args.tol,
               "max_iter": args.max_iter}
    try:  # the options before any file is read
        check_interpolate_options(args.steps, mu=args.mu, lam=args.lam, **options)
    except NRICError as exc:
        raise UserError(flag_message(str(exc))) from None
    if args.out.suffix.lower() not in (".ply", ".obj", ".off"):
        raise UserError(f"--out {args.out}: expected a .ply, .obj or .off file")
    report_path = args.report if args.report is not None else args.out.with_suffix(".json")
    if report_path.resolve() == args.out.resolve():
        raise UserError(f"--report {report_path}: the same file as --out")
    from nric.io import atomic_write, check_output_path, load_meshes, save_mesh

    inputs = [args.mesh_a, args.mesh_b, args.mesh_c]
    for path, flag in ((args.out, "--out"), (report_path, "--report")):
        if path.exists() and not args.force:
            raise UserError(f"{flag} {path}: file exists (use --force to replace it)")
        path.parent.mkdir(parents=True, exist_ok=True)
        check_output_path(path, inputs=inputs)  # never over an input, even with --force
    if args.path_dir is not None:
        _check_output_folder(args.path_dir, inputs, args.force)
    configure_torch_threads()

    from nric.space import ShapeSpace

    (A, B, C), F = load_meshes(inputs, degenerate_rtol=args.degenerate_tol)  # the one connectivity check
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = ShapeSpace(F, mu=args.mu, lam=args.lam).transfer(A, B, C, args.steps, **options)
    except NRICError as exc:  # what only the meshes rule out (a mesh that is not simply connected)
        raise UserError(flag_message(str(exc))) from None
    log_warnings(caught)  # the failure is reported below

    report = result.report()
    report["inputs"] = [str(p) for p in inputs]
    report["output"] = str(args.out)
    if args.path_dir is not None:
        digits = max(3, len(str(args.steps)))
        names = [f"frame_{k:0{digits}d}.ply" for k in range(len(result.path))]
        report["path"] = {"folder": str(args.path_dir), "frames": names}
        out = args.path_dir
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
        try:
            for name, V in zip(names, result.path):
                save_mesh(tmp / name, V, F, inputs=inputs)
            replace_folder(tmp, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    save_mesh(args.out, result.vertices, F, inputs=inputs)
    with atomic_write(report_path, "w", inputs=inputs) as fh:
        fh.write(json.dumps(report, indent=2) + "\n")
    log.info("wrote %s (report %s): path energy A -> B %.6g, C -> D %.6g, max |G| %.1e, %.2f s", args.out,
             report_path, result.path_energy_ab, result.path_energy_cd, result.max_integrability_violation,
             result.wall_time_s["total"])
    if not result.success:
        log.warning("transfer did not succeed: %s", result.message)
        return 1
    return 0
