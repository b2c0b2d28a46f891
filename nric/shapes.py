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
    "closed_bar",
    "fold",
    "capsule",
    "bend_limb",
    "scan_patch",
    "scan_expression",
    "sliver_sheet",
    "jitter",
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


def capsule(n_around: int = 32, n_rings: int = 40, radius: float = 0.25, length: float = 2.0):
    """Closed tube along z with hemispherical caps (genus 0), ``n_around * (n_rings - 1) + 2`` vertices.

    Rings are spaced evenly in arc length along the profile (cap quarter circle, straight side, cap), so the
    faces are close to equilateral-ish quads split in two; the poles are single vertices with a fan.
    """
    if n_around < 3 or n_rings < 3:
        raise ValueError(f"capsule needs n_around >= 3 and n_rings >= 3, got {n_around}, {n_rings}")
    side = max(length - 2 * radius, 0.0)
    cap = 0.5 * np.pi * radius
    total = 2 * cap + side
    t = total * np.arange(1, n_rings) / n_rings  # arc length from the south pole, poles excluded
    in_south, in_north = t < cap, t > cap + side
    ang_s = t / radius
    ang_n = (total - t) / radius
    r = np.where(in_south, radius * np.sin(ang_s), np.where(in_north, radius * np.sin(ang_n), radius))
    z = np.where(in_south, radius * (1 - np.cos(ang_s)),
                 np.where(in_north, radius + side + radius * np.cos(ang_n), t - cap + radius))
    phi = 2 * np.pi * np.arange(n_around) / n_around
    ring = np.stack([np.outer(r, np.cos(phi)), np.outer(r, np.sin(phi)), np.repeat(z[:, None], n_around, 1)], -1)
    V = np.concatenate([[[0.0, 0.0, 0.0]], ring.reshape(-1, 3), [[0.0, 0.0, total - 2 * cap + 2 * radius]]])
    n_ring = n_rings - 1
    south, north = 0, 1 + n_ring * n_around
    j = np.arange(n_around)
    jn = (j + 1) % n_around
    faces = [np.stack([np.full(n_around, south), 1 + jn, 1 + j], 1)]  # CCW seen from below (outside)
    for k in range(n_ring - 1):  # loop over rings (not over faces): quads between ring k and k + 1
        a, b = 1 + k * n_around + j, 1 + k * n_around + jn
        c, d = a + n_around, b + n_around
        faces += [np.stack([a, b, d], 1), np.stack([a, d, c], 1)]
    top = 1 + (n_ring - 1) * n_around
    faces.append(np.stack([np.full(n_around, north), top + j, top + jn], 1))
    return V, np.concatenate(faces).astype(np.int64)


def bend_limb(V, angle: float = 2 * np.pi / 3, joint: float = 1.2, width: float = 0.6, axis: int = 2,
              towards: int = 1):
    """Bend the part of a shape beyond ``joint`` (along ``axis``) by ``angle``, like a limb at an elbow.

    Below ``joint`` nothing moves (bit for bit); over ``[joint, joint + width]`` the centre line follows a
    circular arc (isometric along it), beyond that the limb turns rigidly. The bend turns ``axis`` towards
    ``towards``; the cross-section must be thinner than ``width / angle`` on the inner side.
    """
    V = np.asarray(V, float)
    out = V.copy()
    s = V[:, axis] - joint
    y = V[:, towards]
    if abs(angle) < 1e-12:
        return out
    R = width / angle
    theta = angle * np.clip(s / width, 0.0, 1.0)
    beyond = np.maximum(s - width, 0.0)
    moving = s > 0
    new_t = R * (1 - np.cos(theta)) + y * np.cos(theta) + beyond * np.sin(angle)
    new_a = joint + R * np.sin(theta) - y * np.sin(theta) + beyond * np.cos(angle)
    out[moving, towards] = new_t[moving]
    out[moving, axis] = new_a[moving]
    return out


def scan_patch(n_points: int = 2000, size: float = 100.0, hole: float = 0.3, seed: int = 0,
               origin=(350.0, -120.0, 900.0)):
    """An open, irregular, scan-like surface with two boundary loops (a face with an open mouth), in mm.

    Points are a jittered sample of an elliptic disc with an elliptic hole, triangulated by Delaunay, lifted
    onto a dome with a nose-like bump, and placed at ``origin`` (scanner coordinates: large offsets, so that
    coordinates are ~1e3 while the shape is ``size`` across). Deterministic for a given ``seed``.
    """
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(seed)
    a, b = 0.8, 1.0  # outer ellipse semi-axes (unit shape), hole centred below the middle
    hc, ha, hb = np.array([0.0, -0.45]), 0.35 * hole / 0.3, 0.12 * hole / 0.3
    spacing = np.sqrt(np.pi * a * b / n_points)
    n_outer = int(2 * np.pi * np.sqrt((a * a + b * b) / 2) / spacing)
    n_inner = max(int(2 * np.pi * np.sqrt((ha * ha + hb * hb) / 2) / spacing), 8)
    to = 2 * np.pi * (np.arange(n_outer) + 0.3 * rng.uniform(-1, 1, n_outer)) / n_outer
    ti = 2 * np.pi * (np.arange(n_inner) + 0.3 * rng.uniform(-1, 1, n_inner)) / n_inner
    outer = np.stack([a * np.cos(to), b * np.sin(to)], 1)
    inner = hc + np.stack([ha * np.cos(ti), hb * np.sin(ti)], 1)
    gx, gy = np.meshgrid(np.arange(-a, a, spacing), np.arange(-b, b, spacing))
    P = np.stack([gx.ravel(), gy.ravel()], 1) + spacing * rng.uniform(-0.35, 0.35, (gx.size, 2))
    inside = (P[:, 0] / a) ** 2 + (P[:, 1] / b) ** 2 < (1 - 0.6 * spacing) ** 2
    out_of_hole = ((P[:, 0] - hc[0]) / (ha + 0.6 * spacing)) ** 2 + ((P[:, 1] - hc[1]) / (hb + 0.6 * spacing)) ** 2 > 1
    P = np.concatenate([outer, inner, P[inside & out_of_hole]])
    tri = Delaunay(P).simplices
    cen = P[tri].mean(1)
    keep = ((cen[:, 0] / a) ** 2 + (cen[:, 1] / b) ** 2 < 1) & (
        ((cen[:, 0] - hc[0]) / ha) ** 2 + ((cen[:, 1] - hc[1]) / hb) ** 2 > 1)
    F = tri[keep]
    d = P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]]
    flip = d[0][:, 0] * d[1][:, 1] - d[0][:, 1] * d[1][:, 0] < 0
    F[flip] = F[flip][:, [0, 2, 1]]
    used = np.unique(F)
    remap = np.full(len(P), -1)
    remap[used] = np.arange(len(used))
    P, F = P[used], remap[F]
    x, y = P[:, 0], P[:, 1]
    dome = 0.55 * np.sqrt(np.clip(1.15 - (x / a) ** 2 - (y / b) ** 2, 0, None))
    nose = 0.25 * np.exp(-((x / 0.16) ** 2 + ((y + 0.05) / 0.3) ** 2))
    V = np.stack([x, y, dome + nose], 1) * (size / 2) + np.asarray(origin, float)
    return V, F.astype(np.int64)


def scan_expression(V, amount: float = 1.0, size: float = 100.0, origin=(350.0, -120.0, 900.0)):
    """Another expression of :func:`scan_patch`: the mouth opens and its corners rise (a smooth, local motion)."""
    V = np.asarray(V, float)
    P = (V - np.asarray(origin, float)) / (size / 2)
    x, y = P[:, 0], P[:, 1]
    around_mouth = np.exp(-((x / 0.45) ** 2 + ((y + 0.45) / 0.3) ** 2))
    jaw = np.clip(-(y + 0.45) / 0.5, 0, 1) * np.exp(-(x / 0.6) ** 2)
    dy = amount * (-0.18 * jaw + 0.08 * around_mouth * (x / 0.35) ** 2)
    dz = amount * (0.05 * around_mouth - 0.06 * jaw)
    out = P.copy()
    out[:, 1] += dy
    out[:, 2] += dz
    return out * (size / 2) + np.asarray(origin, float)


def sliver_sheet(nx: int = 12, ny: int = 12, aspect: float = 1e4, n_slivers: int = 2):
    """A flat sheet like :func:`grid` with ``n_slivers`` columns ``aspect`` times thinner than the others.

    The triangles of those columns have an aspect ratio of about ``aspect`` (slivers, as scans and
    simulation output have them), while the sheet stays a valid, consistently oriented mesh.
    """
    V, F = grid(nx, ny, width=1.0, height=1.0)
    widths = np.ones(nx)
    widths[np.linspace(1, nx - 2, n_slivers).astype(int)] = 1.0 / aspect
    xs = np.concatenate([[0.0], np.cumsum(widths)])
    xs /= xs[-1]
    col = np.arange(len(V)) % (nx + 1)
    V = V.copy()
    V[:, 0] = xs[col]
    return V, F


def jitter(V, amount: float = 0.01, seed: int = 0, F=None):
    """Add Gaussian noise of ``amount`` times the mean edge length (or of the bbox diagonal without ``F``)."""
    V = np.asarray(V, float)
    rng = np.random.default_rng(seed)
    if F is not None:
        F = np.asarray(F)
        scale = np.linalg.norm(V[F] - V[np.roll(F, 1, axis=1)], axis=2).mean()
    else:
        scale = np.linalg.norm(V.max(0) - V.min(0))
    return V + amount * scale * rng.standard_normal(V.shape)


def closed_bar(n_across: int = 3, n_along: int = 12, width: float = 0.25, length: float = 1.0):
    """Closed box ``width x width x length`` along z, centred on the z axis, its six sides split into cells.

    Every side is a :func:`grid` laid on the box with its ``(u, v)`` axes chosen so that
    ``u x v`` points outwards; vertices shared by neighbouring sides are merged by their integer lattice
    coordinates, so the surface is closed and consistently oriented.

    Returns
    -------
    V : (n_vertices, 3) float64 array
    F : (n_faces, 3) int64 array
    """
    a, c = n_across, n_along
    # (u axis, v axis, fixed axis, fixed value) per side, with u x v = outward normal.
    sides = [
        (2, 1, 0, 0), (1, 2, 0, a),  # x = 0 (normal -x), x = a (+x)
        (0, 2, 1, 0), (2, 0, 1, a),  # y = 0 (-y), y = a (+y)
        (1, 0, 2, 0), (0, 1, 2, c),  # z = 0 (-z), z = c (+z)
    ]
    extent = np.array([a, a, c])
    lattice, faces, offset = [], [], 0
    for u, v, fixed, value in sides:  # six sides, not a loop over mesh elements
        Vg, Fg = grid(int(extent[u]), int(extent[v]), width=float(extent[u]), height=float(extent[v]))
        P = np.zeros((len(Vg), 3), np.int64)
        P[:, u] = np.rint(Vg[:, 0])
        P[:, v] = np.rint(Vg[:, 1])
        P[:, fixed] = value
        lattice.append(P)
        faces.append(Fg + offset)
        offset += len(Vg)
    lattice = np.concatenate(lattice)
    unique, inverse = np.unique(lattice, axis=0, return_inverse=True)
    F = inverse.ravel()[np.concatenate(faces)].astype(np.int64)
    scale = np.array([width / a, width / a, length / c])
    V = unique * scale - np.array([width / 2, width / 2, 0.0])
    return V.astype(np.float64), F


def fold(V, angle: float, at: float = 0.5, axis: int = 0, normal: int = 2):
    """Fold a shape along the plane ``V[:, axis] == at``: the part beyond it turns by ``angle`` about that line.

    The crease is sharp (isometric): edges on the crease line get a dihedral angle of ``angle``, so
    ``angle`` near ``pi`` folds a sheet almost flat onto itself.
    """
    V = np.asarray(V, float)
    out = V.copy()
    s = V[:, axis] - at
    h = V[:, normal]
    beyond = s > 0
    c, sn = np.cos(angle), np.sin(angle)
    out[beyond, axis] = at + c * s[beyond] - sn * h[beyond]
    out[beyond, normal] = sn * s[beyond] + c * h[beyond]
    return out
