"""``nric-view`` (and ``nric view``): look at meshes, their NRIC and interpolation frames in polyscope.

``nric-view A.ply B.ply``          the meshes side by side, dihedral angles painted on the edges;
``nric-view --frames out/plate``   ``frame_000.ply, frame_001.ply, ...`` as one animated mesh with a frame
                                   slider and a play button;
``--edges lengths|none``           another per-edge quantity, or none;
``--screenshot FILE``              render one image (of ``--frame K``) and exit.

polyscope is imported on first use; without it the viewer raises an ImportError naming the ``viz`` extra.

Per-edge data and polyscope's edge order: polyscope numbers edges in order of first appearance while walking
every face's half-edges ``F[f, m] -> F[f, m + 1]``; nric numbers them in the canonical sorted order of
:mod:`nric.topology`. :func:`edge_permutation` maps the one onto the other and is registered with every mesh
before any edge quantity is added, so each value lands on its own edge.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

from .main import LOGGING_FLAGS, ArgumentParser, UserError, add_command, configure_torch_threads, run

__all__ = ["EDGE_QUANTITIES", "Viewer", "edge_permutation", "frame_paths", "import_polyscope", "main"]

log = logging.getLogger("nric.cli")

EXTRA_HINT = "pip install nric[viz]"
EDGE_QUANTITIES = ("dihedrals", "lengths", "none")
BACKENDS = ("auto", "openGL3_glfw", "openGL3_egl", "openGL_mock")
_FRAME_NAME = re.compile(r"frame_(\d+)\.ply$")


def import_polyscope():
    """``polyscope``, or an ImportError that says how to install it."""
    try:
        import polyscope
        import polyscope.imgui  # noqa: F401
    except ImportError as exc:
        raise ImportError(f"the viewer needs polyscope, which is not installed ({exc}); {EXTRA_HINT}") from exc
    return polyscope


def edge_permutation(topo):
    """Our edge slot of every polyscope edge, in polyscope's edge order.

    Parameters
    ----------
    topo : Topology

    Returns
    -------
    perm : (n_edges,) int64 array
        ``perm[k]`` is the nric edge index of polyscope's edge ``k`` (polyscope reads edge data as
        ``data[perm[k]]``), the argument of ``SurfaceMesh.set_edge_permutation``.
    """
    import numpy as np

    # Half-edge F[f, m] -> F[f, m+1] is local edge m + 2 (the one opposite the third corner).
    half_edges = np.asarray(topo.face_edges)[:, [2, 0, 1]].ravel()
    _, first = np.unique(half_edges, return_index=True)
    return half_edges[np.sort(first)].astype(np.int64)


def frame_paths(folder) -> list:
    """``folder/frame_*.ply`` sorted by frame number.

    Raises
    ------
    FileNotFoundError
        No such folder, or no frame files in it.
    """
    import errno

    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(errno.ENOENT, "frames folder not found", str(folder))
    numbered = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _FRAME_NAME.fullmatch(p.name))]
    if not numbered:
        raise FileNotFoundError(errno.ENOENT, "no frame_NNN.ply files in this folder", str(folder))
    return [p for _, p in sorted(numbered)]


class Viewer:
    """Meshes registered with polyscope, each with one or more frames of positions over the same faces.

    Parameters
    ----------
    meshes : sequence of (name, V, F)
        ``V`` is ``(n_vertices, 3)`` for a still mesh or ``(n_frames, n_vertices, 3)`` for an animation;
        ``F`` is ``(n_faces, 3)``. Meshes must be valid (see :func:`nric.io.validate_mesh`).
    edge_quantity : {'dihedrals', 'lengths', 'none'}
        Per-edge NRIC values painted on the edges.
    side_by_side : bool
        Shift meshes along x so they do not overlap (default); else draw them in place.
    backend : str
        polyscope backend; ``'openGL_mock'`` renders nothing and needs no screen (tests).
    """

    def __init__(self, meshes, *, edge_quantity: str = "dihedrals", side_by_side: bool = True,
                 backend: str = "auto"):
        import numpy as np

        from nric.coords import to_nric
        from nric.topology import Topology

        if edge_quantity not in EDGE_QUANTITIES:
            raise ValueError(f"edge_quantity: expected one of {EDGE_QUANTITIES}, got {edge_quantity!r}")
        if not meshes:
            raise ValueError("meshes: expected at least one mesh, got none")
        self.ps = import_polyscope()
        self.psim = self.ps.imgui
        if not self.ps.is_initialized():
            if backend == "openGL_mock":  # tests and scripts: leave no .polyscope.ini / imgui.ini behind
                self.ps.set_use_prefs_file(False)
            self.ps.init(backend)
        self.ps.remove_all_structures()
        self.ps.clear_user_callback()
        self.edge_quantity = edge_quantity
        self.items = []
        offset = 0.0
        gap = 0.1 * max(_diagonal(np.asarray(V)) for _, V, _ in meshes)
        for name, V, F in meshes:  # loop over meshes, not over mesh elements
            frames = np.asarray(V, dtype=np.float64)
            frames = frames[None] if frames.ndim == 2 else frames
            topo = Topology.from_faces(F, frames.shape[1], name=name)
            structure = self.ps.register_surface_mesh(name, frames[0], np.asarray(topo.faces))
            structure.set_edge_permutation(edge_permutation(topo))
            if side_by_side and len(meshes) > 1:
                lo, hi = frames.reshape(-1, 3).min(0), frames.reshape(-1, 3).max(0)
                structure.translate(np.array([offset - lo[0], 0.0, 0.0]))
                offset += hi[0] - lo[0] + gap
            values = None
            if edge_quantity != "none":
                z = to_nric(frames, topo)
                values = z[:, : topo.n_edges] if edge_quantity == "lengths" else z[:, topo.n_edges :]
            self.items.append({"name": name, "frames": frames, "topo": topo, "structure": structure,
                               "values": values})
        self.n_frames = max(len(item["frames"]) for item in self.items)
        self.frame = 0
        self.playing = False
        self.set_frame(0)
        if self.n_frames > 1:
            self.ps.set_user_callback(self._callback)

    def set_frame(self, k: int) -> None:
        """Show frame ``k`` (meshes with fewer frames show their last one)."""
        if not 0 <= k < self.n_frames:
            raise ValueError(f"frame: expected 0 <= frame < {self.n_frames}, got {k}")
        self.frame = int(k)
        for item in self.items:
            j = min(self.frame, len(item["frames"]) - 1)
            if len(item["frames"]) > 1:
                item["structure"].update_vertex_positions(item["frames"][j])
            if item["values"] is not None:
                self._paint_edges(item, j)

    def _paint_edges(self, item, j: int) -> None:
        import numpy as np

        values = item["values"]
        if self.edge_quantity == "dihedrals":
            bound = float(np.abs(values).max()) or 1.0  # one colour scale for all frames
            style = dict(datatype="symmetric", cmap="coolwarm", vminmax=(-bound, bound))
        else:
            style = dict(datatype="standard", cmap="viridis", vminmax=(float(values.min()), float(values.max())))
        item["structure"].add_scalar_quantity(self.edge_quantity, values[j], defined_on="edges", enabled=True,
                                              **style)

    def _callback(self) -> None:
        changed, k = self.psim.SliderInt("frame", self.frame, 0, self.n_frames - 1)
        if changed:
            self.set_frame(k)
        _, self.playing = self.psim.Checkbox("play", self.playing)
        if self.playing:
            self.set_frame((self.frame + 1) % self.n_frames)

    def screenshot(self, path) -> Path:
        """Render the current frame to an image file (format from the suffix, e.g. ``.png``)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.ps.screenshot(str(path), transparent_bg=False)
        return path

    def show(self, n_frames: int | None = None) -> None:
        """Open the window until it is closed (or for ``n_frames`` rendered frames)."""
        self.ps.show(n_frames)


def _diagonal(V) -> float:
    import numpy as np

    P = V.reshape(-1, 3)
    return float(np.linalg.norm(P.max(0) - P.min(0)))


# --------------------------------------------------------------------------- command line
def _add_arguments(parser) -> None:
    parser.add_argument("meshes", metavar="MESH", type=Path, nargs="*", help="mesh files to show")
    parser.add_argument("--frames", metavar="DIR", type=Path,
                        help="show DIR/frame_000.ply, frame_001.ply, ... as one animated mesh")
    parser.add_argument("--animate", action="store_true",
                        help="show the MESH files as the frames of one animation (same connectivity)")
    parser.add_argument("--edges", choices=EDGE_QUANTITIES, default="dihedrals",
                        help="per-edge quantity painted on the edges (default: %(default)s)")
    parser.add_argument("--frame", metavar="K", type=int, default=0, help="frame shown first (default 0)")
    parser.add_argument("--overlay", action="store_true", help="draw meshes in place instead of side by side")
    parser.add_argument("--screenshot", metavar="FILE", type=Path, help="render one image to FILE and exit")
    parser.add_argument("--backend", choices=BACKENDS, default="auto",
                        help="polyscope backend (openGL_mock renders nothing: for tests)")


def add_parsers(subparsers) -> None:
    parser = add_command(subparsers, "view", handle_view, help="show meshes or interpolation frames (polyscope)",
                         description=__doc__.split("\n\n")[1])
    _add_arguments(parser)


def handle_view(args) -> int:
    if bool(args.meshes) == bool(args.frames):
        raise UserError("give either MESH files or --frames DIR")
    try:
        import_polyscope()
    except ImportError as exc:
        raise UserError(str(exc)) from exc
    configure_torch_threads()
    from nric.io import load_mesh, load_meshes

    if args.frames or args.animate:
        paths = frame_paths(args.frames) if args.frames else args.meshes
        V, F = load_meshes(paths)
        name = str(args.frames) if args.frames else f"{paths[0].stem} .. {paths[-1].stem}"
        meshes = [(name, V, F)]
        log.info("showing %d frames of %s", len(V), name)
    else:
        meshes = [(str(path), *load_mesh(path)) for path in args.meshes]
    viewer = Viewer(meshes, edge_quantity=args.edges, side_by_side=not args.overlay, backend=args.backend)
    if not 0 <= args.frame < viewer.n_frames:
        raise UserError(f"--frame must lie in [0, {viewer.n_frames}), got {args.frame}")
    viewer.set_frame(args.frame)
    if args.screenshot:
        log.info("wrote %s", viewer.screenshot(args.screenshot))
    else:
        viewer.show()
    return 0


def build_parser() -> ArgumentParser:
    parser = ArgumentParser(prog="nric-view", description=__doc__.split("\n\n")[0], parents=[LOGGING_FLAGS])
    _add_arguments(parser)
    parser.set_defaults(handler=handle_view)
    return parser


def main(argv=None) -> int:
    """Entry point of ``nric-view``; returns the exit code."""
    return run(build_parser(), argv)


if __name__ == "__main__":
    import sys

    sys.exit(main())
