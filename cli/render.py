"""Pictures without a window: choosing a polyscope backend, fitting the camera, tiling and writing PNGs.

Backends (:func:`start_polyscope`)
----------------------------------
``auto`` picks what the job needs. Pictures (``--screenshot``, ``--filmstrip``) try polyscope's headless
``openGL3_egl`` first, then a window (``openGL3_glfw``) where there is a display; an interactive window needs a
display. When nothing starts, :class:`~nric_cli.main.UserError` says what is missing (one line, exit code 2).
An explicit backend is tried alone.

Camera (:func:`fit_camera`)
---------------------------
One camera for every frame of the sequence: the view direction comes from the bounding box of all
positions of all frames (its longest side across the picture, the middle one upwards, looking along the
shortest, tilted so the shape reads as 3D, from the side the surface faces), and the distance is the
smallest that keeps every position of every frame inside the picture with a margin.

Images are ``(height, width, 3)`` uint8 arrays; :func:`write_png` writes them atomically (no imaging
library needed). Nothing here imports polyscope or numpy at module level (``nric --help`` stays instant).
"""

from __future__ import annotations

import logging
import os
import struct
import sys
import zlib

from .main import UserError

__all__ = [
    "BACKENDS",
    "Camera",
    "apply_camera",
    "crop_to_content",
    "encode_png",
    "fit_camera",
    "has_display",
    "stack",
    "start_polyscope",
    "tile",
    "write_png",
]

log = logging.getLogger("nric.cli")

BACKENDS = ("auto", "openGL3_glfw", "openGL3_egl", "openGL_mock")
BACKGROUND = (255, 255, 255)
HEADLESS_HINT = ("pictures without a screen need EGL (Debian: apt-get install libegl1 libgl1-mesa-dri) "
                 "or a virtual display (xvfb-run -a nric view ...)")


# --------------------------------------------------------------------------- backends
def has_display() -> bool:
    """Whether a window can be opened: always off Linux; on Linux, ``$DISPLAY`` or ``$WAYLAND_DISPLAY`` is set."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _backend_candidates(backend: str, window: bool) -> list:
    if backend != "auto":
        return [backend]
    if window:
        if not has_display():
            raise UserError("no display to open a window on (DISPLAY and WAYLAND_DISPLAY are unset); "
                            "render pictures instead with --screenshot FILE or --filmstrip FILE")
        return ["openGL3_glfw"]
    return ["openGL3_egl"] + (["openGL3_glfw"] if has_display() else [])


def start_polyscope(ps, backend: str = "auto", *, window: bool = True) -> str:
    """Initialise polyscope once per process; returns the backend that started.

    Parameters
    ----------
    ps : module
        ``polyscope``.
    backend : str
        One of :data:`BACKENDS`.
    window : bool
        An interactive window is wanted (else only pictures are rendered).

    Raises
    ------
    UserError
        No backend could start (naming each one tried and why), or a window is wanted without a display.
    """
    if backend not in BACKENDS:
        raise UserError(f"--backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if ps.is_initialized():
        return ps.get_render_engine_backend_name()
    if window and backend == "openGL3_egl":
        raise UserError("--backend openGL3_egl renders without a window: add --screenshot FILE or --filmstrip FILE")
    candidates = _backend_candidates(backend, window)
    debug = log.isEnabledFor(logging.DEBUG)
    ps.set_verbosity(2 if debug else 0)  # polyscope prints its own messages: only with -vv
    if not window or backend == "openGL_mock":  # no window whose size and place are worth remembering
        ps.set_use_prefs_file(False)
    failures = []
    for candidate in candidates:
        try:
            ps.init(candidate)
        except Exception as exc:  # polyscope raises RuntimeError with its own message
            failures.append(f"{candidate}: {_polyscope_message(exc)}")
            log.debug("backend %s failed: %s", candidate, exc)
            continue
        log.debug("polyscope started with backend %s", candidate)
        return candidate
    hint = f"; {HEADLESS_HINT}" if not window else ""
    raise UserError(f"could not start a renderer ({'; '.join(failures)}){hint}")


def _polyscope_message(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    for prefix in ("[polyscope]", "[EXCEPTION]"):
        text = text.replace(prefix, "")
    return " ".join(text.split()) or type(exc).__name__


# --------------------------------------------------------------------------- camera
class Camera:
    """A fixed view: ``position`` looks at ``target`` with ``up`` upwards (three (3,) float arrays)."""

    def __init__(self, position, target, up):
        import numpy as np

        self.position = np.asarray(position, dtype=np.float64)
        self.target = np.asarray(target, dtype=np.float64)
        self.up = np.asarray(up, dtype=np.float64)

    @property
    def look_dir(self):
        import numpy as np

        d = self.target - self.position
        return d / np.linalg.norm(d)

    def project(self, points, aspect: float, fov_vertical_deg: float = 45.0):
        """``(n, 2)`` normalised image coordinates in ``[-1, 1]`` (x right, y up) of ``(n, 3)`` points."""
        import numpy as np

        forward = self.look_dir
        right = np.cross(forward, self.up)
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        rel = np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.position
        depth = rel @ forward
        tan_v = np.tan(np.radians(fov_vertical_deg) / 2)
        return np.stack([(rel @ right) / (depth * tan_v * aspect), (rel @ up) / (depth * tan_v)], axis=1)


def fit_camera(points, *, aspect: float = 16 / 9, fov_vertical_deg: float = 45.0, normals=None,
               fill: float = 0.88) -> Camera:
    """The camera that frames ``points`` (every position of every frame), see the module docstring.

    Parameters
    ----------
    points : (..., 3) float array
    aspect : float
        Picture width / height.
    fov_vertical_deg : float
        polyscope's vertical field of view.
    normals : (3,) float array, optional
        Area-weighted normal sum of the surface: the camera goes to the side it points to.
    fill : float
        Fraction of the picture's half-width and half-height the farthest point may reach.
    """
    import numpy as np

    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    P = P[np.isfinite(P).all(1)]
    if len(P) == 0:
        raise ValueError("points: expected at least one finite point")
    center = 0.5 * (P.min(0) + P.max(0))
    order = np.argsort(-(P.max(0) - P.min(0)), kind="stable")  # world axes by decreasing extent
    axes = _complete_frame(np.eye(3)[order[0]], np.eye(3)[order[1]])  # right-handed
    large, mid, small = axes
    if aspect < 1:  # a tall picture: the largest extent runs upwards
        large, mid = mid, large
    if normals is not None and np.dot(normals, small) < 0:
        small = -small
    up_hint = mid if _canonical_sign(mid) > 0 else -mid
    away = small + 0.45 * up_hint + 0.25 * large  # from the target towards the camera: tilted three-quarter view
    away /= np.linalg.norm(away)
    up = up_hint - np.dot(up_hint, away) * away
    up /= np.linalg.norm(up)
    right = np.cross(-away, up)
    tan_v = np.tan(np.radians(fov_vertical_deg) / 2) * fill
    tan_h = tan_v * aspect
    # Centre the target on the projected extent, then back off until every point fits.
    x, y = (P - center) @ right, (P - center) @ up
    target = center + 0.5 * (x.max() + x.min()) * right + 0.5 * (y.max() + y.min()) * up
    rel = P - target
    x, y, z = rel @ right, rel @ up, rel @ away
    distance = float(np.max(np.maximum(z + np.abs(x) / tan_h, z + np.abs(y) / tan_v)))
    scale = float(np.linalg.norm(P.max(0) - P.min(0))) or 1.0
    distance = max(distance, float(z.max()) + 1e-3 * scale)
    return Camera(target + distance * away, target, up)


def _complete_frame(a, b):
    import numpy as np

    a = a / np.linalg.norm(a)
    b = b - np.dot(b, a) * a
    if np.linalg.norm(b) < 1e-12:
        b = np.eye(3)[int(np.argmin(np.abs(a)))]
        b = b - np.dot(b, a) * a
    b /= np.linalg.norm(b)
    return np.stack([a, b, np.cross(a, b)])


def _canonical_sign(v) -> float:
    """+1 or -1: the sign of the first clearly nonzero of (y, z, x), so "up" prefers +y, then +z."""
    import numpy as np

    for i in (1, 2, 0):
        if abs(v[i]) > 1e-9:
            return float(np.sign(v[i]))
    return 1.0


def apply_camera(ps, camera: Camera) -> None:
    """Point polyscope's view along ``camera``."""
    ps.look_at_dir(camera.position, camera.target, camera.up)


# --------------------------------------------------------------------------- images
def crop_to_content(image, background=BACKGROUND, pad: int = 6):
    """The smallest box holding every pixel that differs from ``background``, plus ``pad`` pixels; None if none."""
    import numpy as np

    differs = np.any(image[..., :3] != np.asarray(background, np.uint8), axis=-1)
    rows, cols = np.flatnonzero(differs.any(1)), np.flatnonzero(differs.any(0))
    if len(rows) == 0:
        return None
    r0, r1 = max(rows[0] - pad, 0), min(rows[-1] + pad + 1, image.shape[0])
    c0, c1 = max(cols[0] - pad, 0), min(cols[-1] + pad + 1, image.shape[1])
    return image[r0:r1, c0:c1, :3]


def tile(rows, *, side=None, gap: int = 4, background=BACKGROUND, separator=(225, 225, 225)):
    """One image from rows of equally sized tiles, with an optional ``side`` image centred on the right.

    Parameters
    ----------
    rows : list of lists of (h, w, 3) uint8 arrays
    side : (h', w', 3) uint8 array, optional
        The colour bar.
    gap : int
        Pixels of ``separator`` colour between tiles.
    """
    import numpy as np

    h, w = rows[0][0].shape[:2]
    n_rows, n_cols = len(rows), max(len(r) for r in rows)
    height = n_rows * h + (n_rows - 1) * gap
    width = n_cols * w + (n_cols - 1) * gap
    side_w = 0 if side is None else side.shape[1] + gap
    height_all = max(height, 0 if side is None else side.shape[0])
    out = np.empty((height_all, width + side_w, 3), np.uint8)
    out[...] = np.asarray(background, np.uint8)
    out[:height, :width] = np.asarray(separator, np.uint8)
    for i, row in enumerate(rows):
        for j, image in enumerate(row):
            if image.shape[:2] != (h, w):
                raise ValueError(f"rows: expected every tile {w}x{h}, got {image.shape[1]}x{image.shape[0]}")
            y, x = i * (h + gap), j * (w + gap)
            out[y:y + h, x:x + w] = image[..., :3]
        if len(row) < n_cols:  # a short row: background, not separator, after its last tile
            out[i * (h + gap):i * (h + gap) + h, len(row) * (w + gap) - gap:width] = np.asarray(background, np.uint8)
    if side is not None:
        y = (height_all - side.shape[0]) // 2
        out[y:y + side.shape[0], width + gap:width + gap + side.shape[1]] = side[..., :3]
    return out


def stack(images, *, gap: int = 4, background=BACKGROUND):
    """``images`` ((h_i, w_i, 3) uint8) one under the other, left-aligned, on ``background``; None for none."""
    import numpy as np

    images = [image[..., :3] for image in images if image is not None]
    if not images:
        return None
    height = sum(image.shape[0] for image in images) + gap * (len(images) - 1)
    out = np.empty((height, max(image.shape[1] for image in images), 3), np.uint8)
    out[...] = np.asarray(background, np.uint8)
    y = 0
    for image in images:
        out[y:y + image.shape[0], :image.shape[1]] = image
        y += image.shape[0] + gap
    return out


def encode_png(image) -> bytes:
    """PNG bytes of an ``(h, w, 3)`` or ``(h, w, 4)`` uint8 array (8-bit RGB / RGBA, no filter)."""
    import numpy as np

    image = np.ascontiguousarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ValueError(f"image: expected an (h, w, 3 or 4) uint8 array, got {image.dtype} {image.shape}")
    h, w, channels = image.shape
    raw = np.zeros((h, 1 + w * channels), np.uint8)  # each scanline starts with filter type 0
    raw[:, 1:] = image.reshape(h, w * channels)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, 2 if channels == 3 else 6, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw.tobytes(), 9))
            + chunk(b"IEND", b""))


def write_png(path, image, *, inputs=()) -> None:
    """Write ``image`` to ``path`` atomically (see :func:`nric.io.atomic_write`)."""
    from nric.io import atomic_write

    data = encode_png(image)
    with atomic_write(path, "wb", inputs=inputs) as handle:
        handle.write(data)
