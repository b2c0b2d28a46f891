"""The polyscope scene of ``nric view``: sequences of shapes, a painted quantity, one time slider, pictures.

:class:`Viewer` registers each sequence (one mesh with one or more frames over the same faces) with polyscope,
paints a quantity of :mod:`nric_cli.quantities` with one colour range for all frames and sequences, fits one
camera to every frame (:func:`nric_cli.render.fit_camera`) and renders pictures: one frame with the colour bar
beside it (:meth:`Viewer.picture`) or a strip of frames, one row per sequence (:meth:`Viewer.filmstrip`).
Labels and the colour bar are polyscope's own ImGui drawing, captured with the picture; under the colour bar a
legend (:attr:`Viewer.legend`) says which bending weight the energies use and how the colour range was chosen
(the 1st to 99th percentile of all frames, or ``--range``), which polyscope's bar title has no room for.

polyscope is imported on first use (:func:`import_polyscope`); without it an ImportError names the ``viz``
extra.

Per-edge data and polyscope's edge order: polyscope numbers edges in order of first appearance while walking
every face's half-edges ``F[f, m] -> F[f, m + 1]``; nric numbers them in the canonical sorted order of
:mod:`nric.topology`. :func:`edge_permutation` maps the one onto the other and is registered with every mesh
before any edge quantity is added, so each value lands on its own edge.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from .quantities import QUANTITIES

__all__ = ["COLORBAR_WINDOW", "QUANTITY_CHOICES", "SCREENSHOT_SIZE", "TILE_SIZE", "ShownSequence", "Viewer",
           "edge_permutation", "import_polyscope"]

log = logging.getLogger("nric.cli")

EXTRA_HINT = "pip install nric[viz]"
QUANTITY_CHOICES = (*QUANTITIES, "none")
SCREENSHOT_SIZE = (1280, 720)
TILE_SIZE = (480, 360)
COLORBAR_WINDOW = (400, 480)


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


@dataclass
class ShownSequence:
    """One registered mesh and its frames.

    Attributes
    ----------
    name : str
        polyscope structure name (unique), also the label in pictures.
    frames : (n_frames, n_vertices, 3) float64 array
        Positions as loaded (the structure is translated, the data is not).
    topo : Topology
    structure : polyscope SurfaceMesh
    quantity : SequenceQuantity or None
    offset : (3,) float array
        Translation applied to the structure (side by side).
    """

    name: str
    frames: object
    topo: object
    structure: object
    quantity: object = None
    offset: object = None

    @property
    def n_frames(self) -> int:
        return len(self.frames)


class Viewer:
    """Sequences of shapes registered with polyscope, a quantity painted on them, one time slider.

    Parameters
    ----------
    meshes : sequence of (name, V, F)
        ``V`` is ``(n_vertices, 3)`` for a still mesh or ``(n_frames, n_vertices, 3)`` for a sequence;
        ``F`` is ``(n_faces, 3)``. Meshes must be valid (see :func:`nric.io.validate_mesh`).
    quantity : str
        One of :data:`QUANTITY_CHOICES` (see :mod:`nric_cli.quantities`).
    side_by_side : bool
        Shift meshes along x so they do not overlap (default); else draw them in place.
    backend : str
        polyscope backend (see :func:`nric_cli.render.start_polyscope`); ``'openGL_mock'`` renders nothing
        and needs no screen (tests).
    window : bool
        An interactive window will be shown (else only pictures are rendered, headless where possible).
    ground : bool
        Show polyscope's ground plane.
    energy : dict, optional
        ``bending_weight``, ``mu``, ``lam`` of the shell energy for the energy quantities; without a
        ``bending_weight`` each sequence gets the one :func:`nric.regime.resolve_bending_weight` gives its first
        and last frame.
    energy_source : str, optional
        Where the bending weight came from (``'report.json'``, ``'--bending-weight'``, ``'default'``), shown in
        the colour bar's title.
    value_range : (float, float), optional
        The colour range (``--range``); default: :func:`nric_cli.quantities.common_range`, the 1st to 99th
        percentile of all frames of all sequences, saturated beyond.

    Notes
    -----
    Sequences of different lengths share the time slider by normalised time: at slider frame ``k`` of
    ``n_frames`` a sequence of ``m`` frames shows frame ``round(k (m - 1) / (n_frames - 1))``.
    """

    def __init__(self, meshes, *, quantity: str = "dihedrals", side_by_side: bool = True, backend: str = "auto",
                 window: bool = True, ground: bool = False, energy: dict | None = None,
                 energy_source: str | None = None, value_range=None):
        import numpy as np

        from nric.topology import Topology

        from .quantities import PERCENTILES, common_range, saturated_fraction, sequence_quantity
        from .render import start_polyscope

        if quantity not in QUANTITY_CHOICES:
            raise ValueError(f"quantity: expected one of {QUANTITY_CHOICES}, got {quantity!r}")
        if not meshes:
            raise ValueError("meshes: expected at least one mesh, got none")
        self.ps = import_polyscope()
        self.psim = self.ps.imgui
        self.backend = start_polyscope(self.ps, backend, window=window)
        self.ps.remove_all_structures()
        self.ps.clear_user_callback()
        self.ps.set_ground_plane_mode("tile_reflection" if ground else "none")
        self.quantity = quantity
        self.window = window
        self.items = []
        self._label = None
        offset = 0.0
        gap = 0.1 * max(_diagonal(np.asarray(V)) for _, V, _ in meshes)
        names = set()
        for name, V, F in meshes:  # loop over meshes, not over mesh elements
            frames = np.asarray(V, dtype=np.float64)
            frames = frames[None] if frames.ndim == 2 else frames
            name = _unique(name, names)
            topo = Topology.from_faces(F, frames.shape[1], name=name)
            structure = self.ps.register_surface_mesh(name, frames[0], np.asarray(topo.faces))
            structure.set_edge_permutation(edge_permutation(topo))
            shift = np.zeros(3)
            if side_by_side and len(meshes) > 1:
                lo, hi = frames.reshape(-1, 3).min(0), frames.reshape(-1, 3).max(0)
                shift[0] = offset - lo[0]
                structure.translate(shift)
                offset += hi[0] - lo[0] + gap
            values = None
            if quantity != "none":
                values = sequence_quantity(quantity, frames, topo, **(energy or {}))
            self.items.append(ShownSequence(name, frames, topo, structure, values, shift))
        self.vminmax = None
        self.legend = []  # lines under the colour bar: the bending weight used, how the range was chosen
        if quantity != "none":
            quantities = [item.quantity for item in self.items]
            full = common_range(quantities, (0.0, 100.0))
            if full[1] - full[0] <= 1e-6 * max(abs(full[0]), 1.0):
                log.warning("%s is zero on every frame shown (a single frame has no step): the colours say nothing",
                            quantity)
            if value_range is not None:
                self.vminmax = (float(value_range[0]), float(value_range[1]))
                how = ["range set by --range"]
            else:
                self.vminmax = common_range(quantities)
                lo_q, hi_q = (_ordinal(p) for p in PERCENTILES)
                how = [f"range: {lo_q} to {hi_q} percentile", "of all frames"]
            saturated = saturated_fraction(quantities, self.vminmax)
            if saturated > 0:
                how[-1] += ", saturated beyond"
            log.info("colour range of %s: %.4g to %.4g (%s; %.1f%% of the values beyond it, shown in the end "
                     "colours)", quantity, *self.vminmax, " ".join(how), 100 * saturated)
            weights = sorted({q.bending_weight for q in quantities if q.bending_weight is not None})
            if weights:
                source = f" ({energy_source})" if energy_source else ""
                self.legend.append(f"bending weight {', '.join(f'{w:.3g}' for w in weights)}{source}")
            self.legend += how
        self.n_frames = max(item.n_frames for item in self.items)
        self.n_frames = max(item.n_frames for item in self.items)
        self.frame = 0
        self.playing = False
        self.camera = None
        self.set_frame(0)
        self.fit_camera()
        if window and self.n_frames > 1:
            self.ps.set_user_callback(self._callback)

    # ------------------------------------------------------------------ frames and colours
    def local_frame(self, item: ShownSequence, k: int) -> int:
        """The frame of ``item`` shown at slider frame ``k`` (see the class notes)."""
        if self.n_frames == 1 or item.n_frames == 1:
            return 0
        return int(round(k * (item.n_frames - 1) / (self.n_frames - 1)))

    def set_frame(self, k: int) -> None:
        """Show slider frame ``k`` on every sequence."""
        if not 0 <= k < self.n_frames:
            raise ValueError(f"frame: expected 0 <= frame < {self.n_frames}, got {k}")
        self.frame = int(k)
        for item in self.items:
            j = self.local_frame(item, self.frame)
            if item.n_frames > 1:
                item.structure.update_vertex_positions(item.frames[j])
            if item.quantity is not None:
                self._paint(item, j)

    def _paint(self, item: ShownSequence, j: int, colorbar: bool = False) -> None:
        """Paint frame ``j`` of ``item``'s quantity; a window shows the colour bar of the first sequence."""
        q = item.quantity
        colorbar = colorbar or (self.window and item is self.items[0])
        style = dict(datatype="symmetric", cmap="coolwarm") if q.symmetric else dict(datatype="standard",
                                                                                      cmap="viridis")
        item.structure.add_scalar_quantity(q.name, q.values[j], defined_on=q.defined_on, enabled=True,
                                           vminmax=self.vminmax, onscreen_colorbar_enabled=colorbar, **style)

    def _callback(self) -> None:
        changed, k = self.psim.SliderInt("frame", self.frame, 0, self.n_frames - 1)
        if changed:
            self.set_frame(k)
        _, self.playing = self.psim.Checkbox("play", self.playing)
        if self.playing:
            self.set_frame((self.frame + 1) % self.n_frames)
        for line in self.legend:
            self.psim.TextUnformatted(line)

    # ------------------------------------------------------------------ camera
    def positions(self):
        """``(n, 3)`` every position of every frame of every sequence, as placed in the scene."""
        import numpy as np

        return np.concatenate([(item.frames + item.offset).reshape(-1, 3) for item in self.items])

    def fit_camera(self, aspect: float | None = None) -> None:
        """Point the view at every frame of every sequence (one camera for the whole sequence)."""
        import numpy as np

        from .render import apply_camera, fit_camera

        if aspect is None:
            width, height = self.ps.get_window_size()
            aspect = width / height if width and height else 16 / 9
        first = self.items[0]
        P = first.frames[0][np.asarray(first.topo.faces)]
        vector_area = 0.5 * np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
        normals = vector_area.sum(0)
        area = float(np.linalg.norm(vector_area, axis=1).sum())
        hint = normals if np.linalg.norm(normals) > 0.05 * area else None  # closed surfaces face every way
        self.camera = fit_camera(self.positions(), aspect=aspect, normals=hint)
        apply_camera(self.ps, self.camera)

    # ------------------------------------------------------------------ pictures
    def _render(self, width: int, height: int, label: str | None = None):
        """The current view as an ``(height, width, 3)`` uint8 image, with ``label`` written top left."""
        self._label = label
        self.ps.set_build_gui(False)
        try:
            image = self.ps.screenshot_to_buffer(transparent_bg=False, include_UI=True)
        finally:
            self.ps.set_build_gui(True)
            self._label = None
        if self.backend == "openGL_mock":  # renders nothing: its buffer holds no picture
            image = None
        return _rgb(image, width, height)

    def _draw_label(self) -> None:
        if self._label is None:
            return
        psim = self.psim
        psim.SetNextWindowPos((8, 6))
        flags = (psim.ImGuiWindowFlags_NoDecoration | psim.ImGuiWindowFlags_NoBackground
                 | psim.ImGuiWindowFlags_AlwaysAutoResize | psim.ImGuiWindowFlags_NoInputs)
        psim.Begin("##nric-label", True, flags)
        psim.TextColored((0.1, 0.1, 0.1, 1.0), self._label)
        psim.End()

    def _colorbar(self, width: int, height: int):
        """The colour bar with its title and ticks, cropped from a render that shows nothing else."""
        from .render import Camera, apply_camera, crop_to_content, stack

        item = next((it for it in self.items if it.quantity is not None), None)
        if item is None:
            return None
        camera = self.camera
        self._paint(item, self.local_frame(item, self.frame), colorbar=True)
        # In a window of its own size (polyscope's bar is about 300 pixels high), looking away from the shapes.
        self.ps.set_window_size(*COLORBAR_WINDOW)
        apply_camera(self.ps, Camera(camera.position, 2 * camera.position - camera.target, camera.up))
        try:
            image = crop_to_content(self._render(*COLORBAR_WINDOW))
            self._paint(item, self.local_frame(item, self.frame))  # the legend alone, under the bar
            legend = crop_to_content(self._render(*COLORBAR_WINDOW, "\n".join(self.legend))) if self.legend else None
        finally:
            self.ps.set_window_size(width, height)
            apply_camera(self.ps, camera)
            self._paint(item, self.local_frame(item, self.frame))
        return stack([part for part in (image, legend) if part is not None])

    def _picture_setup(self, width: int, height: int) -> None:
        self.ps.set_window_size(width, height)
        self.ps.clear_user_callback()
        self.ps.set_user_callback(self._draw_label)
        self.fit_camera(width / height)

    def picture(self, k: int, size=SCREENSHOT_SIZE):
        """Slider frame ``k`` of the scene as laid out, with the colour bar on the right: ``(h, w, 3)`` uint8."""
        from .render import tile

        width, height = size
        self._picture_setup(width, height)
        self.set_frame(k)
        label = None if len(self.items) > 1 else self._tile_label(self.items[0], k)
        image = self._render(width, height, label)
        return tile([[image]], side=self._colorbar(width, height), gap=0)

    def filmstrip(self, frames, size=TILE_SIZE):
        """Slider frames ``frames`` left to right, one row per sequence, one camera, one colour bar."""
        from .render import tile

        width, height = size
        self._picture_setup(width, height)
        rows = []
        for item in self.items:  # loop over the (one or two) sequences
            for other in self.items:
                other.structure.set_enabled(other is item)
            row = []
            for k in frames:
                self.set_frame(k)
                row.append(self._render(width, height, self._tile_label(item, k)))
            rows.append(row)
        for item in self.items:
            item.structure.set_enabled(True)
        return tile(rows, side=self._colorbar(width, height))

    def _tile_label(self, item: ShownSequence, k: int) -> str:
        j = self.local_frame(item, k)
        return f"{item.name}   frame {j} of {item.n_frames - 1}" if item.n_frames > 1 else item.name

    def show(self, n_frames: int | None = None) -> None:
        """Open the window until it is closed (or for ``n_frames`` rendered frames)."""
        self.ps.show(n_frames)


def _ordinal(p: float) -> str:
    n = int(p) if float(p).is_integer() else p
    if isinstance(n, int):
        suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
        return f"{n}{suffix}"
    return f"{n}th"


def _unique(name: str, taken: set) -> str:
    candidate, i = name, 2
    while candidate in taken:
        candidate, i = f"{name} [{i}]", i + 1
    taken.add(candidate)
    return candidate


def _rgb(image, width: int, height: int):
    """``(h, w, 3)`` uint8 of a polyscope buffer; a white ``(height, width, 3)`` for None."""
    import numpy as np

    if image is None:
        return np.full((height, width, 3), 255, np.uint8)
    return np.ascontiguousarray(np.asarray(image)[..., :3])  # (a high-DPI window may render more pixels)


def _diagonal(V) -> float:
    import numpy as np

    P = V.reshape(-1, 3)
    return float(np.linalg.norm(P.max(0) - P.min(0)))
