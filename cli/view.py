"""``nric-view`` (and ``nric view``): look at meshes and interpolations in polyscope, or render pictures of them.

``nric-view A.ply B.ply``                   the meshes side by side, dihedral angles painted on the edges;
``nric-view --frames out/plate``            ``frame_000.ply, frame_001.ply, ...`` (or ``.obj``, ``.off``) as one
                                            animated mesh with a frame slider and a play button;
``--compare out/plate_linear``              a second sequence beside the first on the same time slider;
``--quantity Q``                            what is painted (see :mod:`nric_cli.quantities`: NRIC values,
                                            step energies, step changes, the NRIC blend's violation), with one
                                            colour range for all frames and both sequences (the 1st to 99th
                                            percentile, saturated beyond; ``--range LO HI`` by hand);
``--screenshot FILE.png``                   render ``--frame K`` to a picture and exit;
``--filmstrip FILE.png [--frames-shown N]`` a row of N frames (a second row for ``--compare``) and exit.

Pictures need no screen: polyscope's headless EGL backend is tried first (:mod:`nric_cli.render`), and the
backend is started before any mesh is loaded, so a missing renderer is reported at once, in one line. The
scene itself is :class:`nric_cli.viewer.Viewer`. Outputs are written atomically and never over an input.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
from pathlib import Path

from .main import LOGGING_FLAGS, ArgumentParser, UserError, add_command, configure_torch_threads, run
from .render import BACKENDS
from .reports import frame_paths
from .viewer import QUANTITY_CHOICES, SCREENSHOT_SIZE, TILE_SIZE, Viewer, edge_permutation, import_polyscope

__all__ = ["QUANTITY_CHOICES", "Viewer", "edge_permutation", "frame_paths", "import_polyscope", "main"]

log = logging.getLogger("nric.cli")

DEFAULT_FRAMES_SHOWN = 5
_SIZE = re.compile(r"(\d+)x(\d+)")


# --------------------------------------------------------------------------- command line
def _size(text: str):
    match = _SIZE.fullmatch(text.strip())
    if not match or not all(16 <= int(v) <= 8192 for v in match.groups()):
        raise UserError(f"--size: expected WIDTHxHEIGHT in pixels (16 to 8192 each), e.g. 1280x720, got {text!r}")
    return int(match.group(1)), int(match.group(2))


def _add_arguments(parser) -> None:
    parser.add_argument("meshes", metavar="MESH", type=Path, nargs="*", help="mesh files to show")
    parser.add_argument("--frames", metavar="DIR", type=Path,
                        help="show DIR/frame_000.ply, frame_001.ply, ... (or .obj, .off) as one animated mesh")
    parser.add_argument("--animate", action="store_true",
                        help="show the MESH files as the frames of one animation (same connectivity)")
    parser.add_argument("--compare", metavar="DIR2", type=Path,
                        help="a second frames folder beside the first, on the same time slider")
    parser.add_argument("--quantity", "--edges", dest="quantity", choices=QUANTITY_CHOICES, default="dihedrals",
                        metavar="Q", help="painted on the surface, one colour range for all frames: "
                        + ", ".join(QUANTITY_CHOICES) + " (default: %(default)s)")
    parser.add_argument("--range", dest="value_range", metavar=("LO", "HI"), type=float, nargs=2,
                        help="colour range of --quantity, values beyond it saturated (default: the 1st to 99th "
                             "percentile of all frames)")
    parser.add_argument("--frame", metavar="K", type=int, default=0,
                        help="frame shown first, or by --screenshot (default 0)")
    parser.add_argument("--overlay", action="store_true", help="draw meshes in place instead of side by side")
    pictures = parser.add_mutually_exclusive_group()
    pictures.add_argument("--screenshot", metavar="FILE", type=Path,
                          help="render frame K to FILE (.png) and exit; needs no screen")
    pictures.add_argument("--filmstrip", metavar="FILE", type=Path,
                          help="render a row of frames (a second row for --compare) to FILE (.png) and exit")
    parser.add_argument("--frames-shown", metavar="N", type=int,
                        help=f"frames in the filmstrip, evenly spaced, first and last included "
                             f"(default {DEFAULT_FRAMES_SHOWN} or all if fewer)")
    parser.add_argument("--size", metavar="WxH", type=str,
                        help=f"picture size in pixels (default {SCREENSHOT_SIZE[0]}x{SCREENSHOT_SIZE[1]}; for "
                             f"--filmstrip the size of one frame, default {TILE_SIZE[0]}x{TILE_SIZE[1]})")
    parser.add_argument("--ground", action="store_true", help="show the ground plane (off by default)")
    parser.add_argument("--bending-weight", type=float, default=None,
                        help="bending weight of the energy quantities (default: from DIR/report.json, else "
                             "nric interpolate's default for the first and last frame: 1e-3 scaled with the "
                             "squared mesh size)")
    parser.add_argument("--mu", type=float, default=None, help="membrane mu (default: from the report, else 1)")
    parser.add_argument("--lambda", dest="lam", type=float, default=None,
                        help="membrane lambda (default: from the report, else 1)")
    parser.add_argument("--backend", choices=BACKENDS, default="auto",
                        help="polyscope backend (default: EGL for pictures, a window otherwise; "
                             "openGL_mock renders nothing: for tests)")


DESCRIPTION = """\
Show meshes or interpolation frames in polyscope, or render pictures of them without a window.

  nric view A.ply B.ply                                  the meshes side by side
  nric view --frames DIR                                 DIR/frame_000.ply ... with a frame slider
  nric view --frames DIR --compare DIR2                  a second run beside the first, one time slider
  nric view --frames DIR --frame 4 --screenshot OUT.png  one picture (needs no screen)
  nric view --frames DIR --filmstrip OUT.png             a row of frames (needs no screen)

--quantity paints NRIC values (dihedrals, lengths), step energies (membrane density per face, bending per
edge), step changes (length-strain, dihedral-change) or the NRIC blend's integrability violation per vertex
(blend-violation), with one colour range for every frame and both runs: the 1st to 99th percentile of
their values, saturated beyond (--range LO HI sets it)."""


def add_parsers(subparsers) -> None:
    parser = add_command(subparsers, "view", handle_view, help="show meshes or interpolation frames (polyscope)",
                         description=DESCRIPTION)
    _add_arguments(parser)


def _check_arguments(args) -> None:
    if bool(args.meshes) == bool(args.frames):
        raise UserError("give either MESH files or --frames DIR")
    if args.compare is not None and not (args.frames or args.animate):
        raise UserError("--compare DIR2 needs a sequence to compare with: --frames DIR or --animate MESH ...")
    if args.frames_shown is not None and args.filmstrip is None:
        raise UserError("--frames-shown needs --filmstrip FILE")
    if args.size is not None and not (args.screenshot or args.filmstrip):
        raise UserError("--size needs --screenshot FILE or --filmstrip FILE")
    if args.size is not None:
        _size(args.size)
    for flag, path in (("--screenshot", args.screenshot), ("--filmstrip", args.filmstrip)):
        if path is not None and path.suffix.lower() != ".png":
            raise UserError(f"{flag}: expected a .png file name, got {str(path)!r}")
    for flag, value in (("--bending-weight", args.bending_weight), ("--mu", args.mu), ("--lambda", args.lam)):
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise UserError(f"{flag}: expected a finite non-negative number, got {value}")
    if args.mu is not None and args.mu == 0:
        raise UserError("--mu: expected a positive number, got 0")
    if args.value_range is not None:
        lo, hi = args.value_range
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise UserError(f"--range: expected two finite numbers LO < HI, got {lo:g} {hi:g}")
        if args.quantity == "none":
            raise UserError("--range needs a --quantity to colour (got --quantity none)")


def _energy(args, folders, frames=None) -> tuple:
    """``(settings, source)``: the shell energy of the energy quantities and where its bending weight came from.

    The flags, else the first report found in ``folders``, else the defaults: mu = lambda = 1 and the bending
    weight ``nric interpolate`` would resolve for the first and last of ``frames`` (``(n_frames, n_vertices,
    3)`` of the shown sequence, with ``edges``: see :func:`nric.regime.resolve_bending_weight`). ``source`` is
    ``'--bending-weight'``, the report's path or ``'default'``.
    """
    from .reports import energy_settings, read_report

    found, report_path = {}, None
    for folder in folders:
        path = Path(folder) / "report.json"
        if path.is_file():
            try:
                found = energy_settings(read_report(path))
            except (UserError, OSError) as exc:
                log.warning("ignoring %s: %s", path, exc)
                continue
            if found:
                log.debug("energy settings from %s: %s", path, found)
                report_path = path
                break
    given = {"bending_weight": args.bending_weight, "mu": args.mu, "lam": args.lam}
    settings = {"mu": 1.0, "lam": 1.0, **found, **{k: v for k, v in given.items() if v is not None}}
    if args.bending_weight is not None:
        source = "--bending-weight"
    elif "bending_weight" in found:
        source = str(report_path)
    else:
        source = "default"
        if frames is not None:
            from nric.regime import resolve_bending_weight

            V, edges = frames
            settings["bending_weight"], _ = resolve_bending_weight(V[0], V[-1], edges)
    return settings, source


def _energy_of(args, meshes) -> tuple:
    """:func:`_energy` for the first shown sequence, with one log line saying which bending weight is used."""
    import numpy as np

    from nric.topology import Topology

    folders = [p for p in (args.frames, args.compare) if p is not None]
    if args.quantity not in ("membrane", "bending"):  # no energy painted: nothing to resolve or say
        return _energy(args, folders)
    _, V, F = meshes[0]
    frames = np.asarray(V)
    frames = frames if frames.ndim == 3 else frames[None]  # a still mesh: one frame, no steps
    edges = Topology.from_faces(F, frames.shape[1]).edges
    energy, source = _energy(args, folders, (frames, edges))
    where = {"default": "nric interpolate's default for the first and last frame, nric.regime"}.get(source, source)
    log.info("%s energy with bending weight %.6g (%s), mu %g, lambda %g", args.quantity, energy["bending_weight"],
             where, energy["mu"], energy["lam"])
    return energy, source


def _sequence_name(folder: Path) -> str:
    from .reports import read_report

    name = folder.resolve().name or str(folder)
    path = folder / "report.json"
    if path.is_file():
        try:
            method = read_report(path).get("method")
        except (UserError, OSError):
            method = None
        if isinstance(method, str):
            name = f"{name} ({method})"
    return name


def _shown_frames(n_frames: int, n_shown: int | None):
    import numpy as np

    if n_shown is None:
        n_shown = min(n_frames, DEFAULT_FRAMES_SHOWN)
    if not 1 <= n_shown <= n_frames:
        raise UserError(f"--frames-shown: expected 1 to {n_frames} (the sequence has {n_frames} frames), "
                        f"got {n_shown}")
    if n_shown == 1:
        return [0]
    return [int(k) for k in np.round(np.linspace(0, n_frames - 1, n_shown)).astype(int)]


def handle_view(args) -> int:
    _check_arguments(args)
    try:
        ps = import_polyscope()
    except ImportError as exc:
        raise UserError(str(exc)) from exc
    from .render import start_polyscope

    picture = args.screenshot or args.filmstrip
    start_polyscope(ps, args.backend, window=picture is None)  # fail before loading anything
    configure_torch_threads()
    from nric.io import load_mesh, load_meshes

    inputs = []
    if args.frames or args.animate:
        paths = frame_paths(args.frames) if args.frames else args.meshes
        V, F = load_meshes(paths)
        name = _sequence_name(args.frames) if args.frames else f"{paths[0].stem} .. {paths[-1].stem}"
        meshes = [(name, V, F)]
        inputs += paths
    else:
        meshes = [(str(path), *load_mesh(path)) for path in args.meshes]
        inputs += args.meshes
    if args.compare is not None:
        paths = frame_paths(args.compare)
        meshes.append((_sequence_name(args.compare), *load_meshes(paths)))
        inputs += paths
    n_frames = max(len(V) if V.ndim == 3 else 1 for _, V, _ in meshes)  # the slider's length
    if not 0 <= args.frame < n_frames:
        raise UserError(f"--frame must lie in [0, {n_frames}), got {args.frame}")
    shown = _shown_frames(n_frames, args.frames_shown) if args.filmstrip else None
    if picture is not None:
        from nric.io import check_output_path

        picture.parent.mkdir(parents=True, exist_ok=True)
        check_output_path(picture, inputs=inputs)
    for name, V, _ in meshes:
        if V.ndim == 3:
            log.info("showing %d frames of %s", len(V), name)
    energy, source = _energy_of(args, meshes)
    viewer = Viewer(meshes, quantity=args.quantity, side_by_side=not (args.overlay or args.filmstrip),
                    backend=args.backend, window=picture is None, ground=args.ground, energy=energy,
                    energy_source=source if source == "default" or source.startswith("--") else "report.json",
                    value_range=args.value_range)
    from .render import write_png

    if args.screenshot:
        size = _size(args.size) if args.size else SCREENSHOT_SIZE
        write_png(args.screenshot, viewer.picture(args.frame, size), inputs=inputs)
        log.info("wrote %s", args.screenshot)
    elif args.filmstrip:
        size = _size(args.size) if args.size else TILE_SIZE
        write_png(args.filmstrip, viewer.filmstrip(shown, size), inputs=inputs)
        log.info("wrote %s (frames %s)", args.filmstrip, ", ".join(map(str, shown)))
    else:
        viewer.set_frame(args.frame)
        viewer.show()
    return 0


def build_parser() -> ArgumentParser:
    parser = ArgumentParser(prog="nric-view", description=DESCRIPTION, parents=[LOGGING_FLAGS],
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_arguments(parser)
    parser.set_defaults(handler=handle_view)
    return parser


def main(argv=None) -> int:
    """Entry point of ``nric-view``; returns the exit code."""
    return run(build_parser(), argv)


if __name__ == "__main__":
    import sys

    sys.exit(main())
