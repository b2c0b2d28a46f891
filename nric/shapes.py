"""Procedural meshes: test fixtures, benchmark inputs and the shapes shipped in ``data/``.

Every generator returns ``(V, F)`` with ``V`` a ``(n_vertices, 3)`` float64 array and ``F`` a
``(n_faces, 3)`` int64 array, faces counter-clockwise seen from outside (for open sheets: seen from +z
before any deformation). Meshes made by the same generator with the same resolution share ``F``, so they
are in correspondence; the deformations below keep ``F`` and move vertices only.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "tetrahedron",
    "octahedron",
    "icosphere",
    "grid",
    "cylinder",
    "torus",
    "roll",
    "bend",
    "twist",
]


def tetrahedron():
    V = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    F = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]], np.int64)
    return V, F


def octahedron():
    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    F = np.array(
        [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]], np.int64
    )
    return V, F


def icosphere(level: int = 2, radius: float = 1.0):
    """Subdivided icosahedron with ``20 * 4**level`` faces."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=level, radius=radius)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def grid(nx: int = 10, ny: int = 10, width: float = 1.0, height: float | None = None, diagonal: str = "alternate"):
    """Flat rectangular sheet in the plane z = 0 with ``nx * ny`` quads split into triangles.

    ``diagonal='alternate'`` flips the split in a checkerboard so the sheet has no preferred direction.
    """
    if nx < 1 or ny < 1:
        raise ValueError(f"grid needs nx, ny >= 1, got nx={nx}, ny={ny}")
    height = width * ny / nx if height is None else height
    xs, ys = np.meshgrid(np.linspace(0, width, nx + 1), np.linspace(0, height, ny + 1), indexing="xy")
    V = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy")
    i, j = i.ravel(), j.ravel()
    v00 = j * (nx + 1) + i
    v10, v01, v11 = v00 + 1, v00 + nx + 1, v00 + nx + 2
    flip = ((i + j) % 2 == 1) if diagonal == "alternate" else np.zeros_like(i, bool)
    t1 = np.where(flip[:, None], np.stack([v00, v10, v01], 1), np.stack([v00, v10, v11], 1))
    t2 = np.where(flip[:, None], np.stack([v10, v11, v01], 1), np.stack([v00, v11, v01], 1))
    F = np.concatenate([t1, t2]).astype(np.int64)
    return V, F


def cylinder(n_around: int = 16, n_along: int = 8, radius: float = 1.0, length: float = 2.0):
    """Open tube along z (two boundary loops), outward normals."""
    V, F = grid(n_around, n_along, width=1.0, height=1.0)
    # Glue the seam: column n_around becomes column 0.
    cols = n_around + 1
    idx = np.arange(len(V))
    col = idx % cols
    row = idx // cols
    keep = col < n_around
    remap = np.where(keep, row * n_around + col, row * n_around)
    F = remap[F]
    phi = 2 * np.pi * (np.arange(n_around) / n_around)
    rows = np.arange(n_along + 1) / n_along
    P, R = np.meshgrid(phi, rows, indexing="xy")
    V = np.stack([radius * np.cos(P).ravel(), radius * np.sin(P).ravel(), length * R.ravel()], axis=1)
    # grid faces are CCW seen from +z in (phi, z) coordinates; that is outward on the tube.
    return V, F.astype(np.int64)


def torus(n_major: int = 24, n_minor: int = 12, major: float = 1.0, minor: float = 0.35):
    """Closed torus of genus 1."""
    V, F = grid(n_major, n_minor, width=1.0, height=1.0)
    cols = n_major + 1
    idx = np.arange(len(V))
    col, row = idx % cols % n_major, idx // cols % n_minor
    F = (row * n_major + col)[F]
    u = 2 * np.pi * np.arange(n_major) / n_major
    v = 2 * np.pi * np.arange(n_minor) / n_minor
    U, W = np.meshgrid(u, v, indexing="xy")
    r = major + minor * np.cos(W)
    V = np.stack([(r * np.cos(U)).ravel(), (r * np.sin(U)).ravel(), (minor * np.sin(W)).ravel()], axis=1)
    # grid faces are CCW in (u, v); with this parametrisation that is outward.
    return V, F.astype(np.int64)


def roll(V, amount: float = 0.5, axis: int = 0):
    """Roll a flat sheet (z = 0) about an axis parallel to the other in-plane axis, isometrically.

    ``amount`` is the turned angle as a fraction of a full turn over the sheet's extent along ``axis``.
    """
    V = np.asarray(V, float)
    s = V[:, axis] - V[:, axis].min()
    extent = s.max()
    phi = 2 * np.pi * amount
    if abs(phi) < 1e-12:
        return V.copy()
    r = extent / phi
    out = V.copy()
    out[:, axis] = r * np.sin(s / r)
    out[:, 2] = V[:, 2] + r * (1 - np.cos(s / r))
    return out


def bend(V, angle: float = np.pi / 2, axis: int = 2):
    """Bend a shape along ``axis`` by a total angle, like a finger joint (isometric along the center line)."""
    V = np.asarray(V, float)
    s = V[:, axis] - V[:, axis].min()
    extent = s.max()
    if abs(angle) < 1e-12:
        return V.copy()
    other = (axis + 1) % 3
    r = extent / angle
    out = V.copy()
    rr = r - V[:, other]
    out[:, axis] = rr * np.sin(s / r)
    out[:, other] = r - rr * np.cos(s / r)
    return out


def twist(V, angle: float = np.pi / 2, axis: int = 2):
    """Twist about ``axis`` by a total angle over the shape's extent along it."""
    V = np.asarray(V, float)
    s = V[:, axis] - V[:, axis].min()
    t = angle * s / max(s.max(), 1e-300)
    a, b = (axis + 1) % 3, (axis + 2) % 3
    out = V.copy()
    out[:, a] = np.cos(t) * V[:, a] - np.sin(t) * V[:, b]
    out[:, b] = np.sin(t) * V[:, a] + np.cos(t) * V[:, b]
    return out
