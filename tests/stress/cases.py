"""Generated stress families for ``nric interpolate`` and an independent energy to re-check written frames.

Every case is made in code from :mod:`nric.shapes` (no fixed file), so it can be varied and held-out
variants can be drawn the same way. A case is ``(A, B, F, n_steps, extra CLI flags, cap in seconds)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nric import shapes


@dataclass
class Case:
    name: str
    A: np.ndarray
    B: np.ndarray
    F: np.ndarray
    n_steps: int
    flags: list = field(default_factory=list)
    cap_s: float = 120.0
    expect: str = "converge"  # or "fail-cleanly" (a regime where no minimiser exists)


def _plate(n=10, stretch=0.0, diagonal="alternate"):
    """The sheet rolled a quarter turn about y (A) and about x (B), B stretched by ``stretch`` across.

    Both rolls are isometric to the flat sheet. With ``diagonal="alternate"`` half the interior vertices have
    valence 4 (degree-4 hinges, as in origami), which makes the sheet a mechanism: with little bending
    stiffness the optimum then lies in a flat valley of nearly isometric flexes.
    """
    V, F = shapes.grid(n, n, diagonal=diagonal)
    B = shapes.roll(V * np.array([1.0, 1.0 + stretch, 1.0]), 0.25, axis=1)
    return shapes.roll(V, 0.25, axis=0), B, F


def _rotation(rng):
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def sliver_case(aspect):
    V, F = shapes.sliver_sheet(12, 12, aspect=aspect, n_slivers=2)
    return Case(f"slivers aspect {aspect:g}", shapes.roll(V, 0.2, axis=1), shapes.roll(V, 0.2, axis=0), F, 4)


def fold_case(degrees, n_steps=4):
    V, F = shapes.grid(10, 6, width=1.0, height=0.6)
    return Case(f"fold to {degrees:g} deg", V, shapes.fold(V, np.deg2rad(degrees), at=0.5), F, n_steps)


def bar_turn_case(turns=1.0, n_steps=8):
    V, F = shapes.closed_bar()
    return Case(f"bar twisted {turns:g} turn", V, shapes.twist(V, 2 * np.pi * turns, axis=2), F, n_steps)


def limb_case(n_around, n_rings, degrees=120.0, n_steps=4, cap_s=600.0):
    V, F = shapes.capsule(n_around, n_rings, radius=0.2, length=3.0)
    B = shapes.bend_limb(V, np.deg2rad(degrees), joint=1.6, width=0.6)
    return Case(f"limb bent {degrees:g} deg ({len(V)} vertices)", V, B, F, n_steps, cap_s=cap_s)


def scale_case(s, scaled_weight):
    A, B, F = _plate()
    flags = ["--bending-weight", repr(1e-3 * s * s)] if scaled_weight else []
    label = "weight x s^2" if scaled_weight else "default weight"
    return Case(f"plate x {s:g}, {label}", A * s, B * s, F, 8, flags)


def ratio_case(ratio, expect="converge", diagonal="regular"):
    A, B, F = _plate(stretch=0.01, diagonal=diagonal)
    label = f"plate{' (valence-4 hinges)' if diagonal == 'alternate' else ''}, bending ratio {ratio:g}"
    return Case(label, A, B, F, 8, ["--bending-ratio", repr(ratio)], expect=expect)


def scan_case(n_points, n_steps=4, cap_s=300.0):
    V, F = shapes.scan_patch(n_points)
    return Case(f"scan in mm ({len(V)} vertices)", V, shapes.scan_expression(V), F, n_steps, cap_s=cap_s)


def noise_case(level=0.01):
    V, F = shapes.icosphere(2)
    V = shapes.jitter(V, level, seed=3, F=F)
    return Case(f"sphere with {100 * level:g} % noise", V, shapes.twist(shapes.bend(V, 0.8), 0.6), F, 4)


def components_case():
    V1, F1 = shapes.icosphere(1)
    V2, F2 = shapes.grid(5, 5)
    V = np.concatenate([V1, V2 + np.array([3.0, 0.0, 0.0])])
    F = np.concatenate([F1, F2 + len(V1)])
    B = np.concatenate([V1 * np.array([1.3, 0.8, 1.0]), shapes.roll(V2, 0.2) + np.array([3.0, 0.0, 0.0])])
    return Case("two components", V, B, F, 4)


def torus_case():
    V, F = shapes.torus(20, 10)
    return Case("torus twisted", V, shapes.twist(V, 0.5, axis=0), F, 4)


def rigid_motion_pair(seed=0):
    """The plate pair and the same with B moved by a random rigid motion."""
    A, B, F = _plate()
    rng = np.random.default_rng(seed)
    return A, B, B @ _rotation(rng).T + rng.normal(0, 5, 3), F


# --------------------------------------------------------------------------- independent energy
def shell_energy_from_positions(V_ref, V_def, F, bending_weight, mu=1.0, lam=1.0):
    """``W[V_ref, V_def]`` of NRIC.md §5 computed from positions in numpy: Gram matrices of edge vectors and
    dihedral angles from normals (a separate implementation from the library's NRIC code path)."""
    Vr, Vd = np.asarray(V_ref, float), np.asarray(V_def, float)
    F = np.asarray(F)

    def gram(V):
        e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
        return (np.einsum("ij,ij->i", e1, e1), np.einsum("ij,ij->i", e1, e2), np.einsum("ij,ij->i", e2, e2),
                0.5 * np.linalg.norm(np.cross(e1, e2), axis=1))

    g11, g12, g22, area = gram(Vr)
    h11, h12, h22, _ = gram(Vd)
    # G = g^-1 g~ with du = g~ - g formed from exact coordinate differences (as accurate as positions allow).
    er1, er2 = Vr[F[:, 1]] - Vr[F[:, 0]], Vr[F[:, 2]] - Vr[F[:, 0]]
    ed1, ed2 = Vd[F[:, 1]] - Vd[F[:, 0]], Vd[F[:, 2]] - Vd[F[:, 0]]
    d11 = np.einsum("ij,ij->i", ed1 - er1, ed1 + er1)
    d22 = np.einsum("ij,ij->i", ed2 - er2, ed2 + er2)
    d12 = 0.5 * (np.einsum("ij,ij->i", ed1 - er1, ed2 + er2) + np.einsum("ij,ij->i", ed1 + er1, ed2 - er2))
    det_g = g11 * g22 - g12 * g12
    trace = (g22 * d11 - 2 * g12 * d12 + g11 * d22) / det_g  # tr G - 2
    quad = (d11 * d22 - d12 * d12) / det_g  # det(G - I)
    delta = trace + quad  # det G - 1
    psi = -0.5 * mu * quad + (0.5 * mu + 0.25 * lam) * (delta - np.log1p(delta))
    small = np.abs(delta) < 1e-3
    series = sum((-1) ** k * delta ** k / k for k in range(2, 12))
    psi = np.where(small, -0.5 * mu * quad + (0.5 * mu + 0.25 * lam) * series, psi)
    membrane = float(np.sum(area * psi))

    # Bending: interior edges with their two faces, angles by atan2 of the normals.
    directed = np.concatenate([F[:, [1, 2]], F[:, [2, 0]], F[:, [0, 1]]])
    opposite = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
    face = np.tile(np.arange(len(F)), 3)
    key = {(int(i), int(j)): k for k, (i, j) in enumerate(directed)}
    pairs = [(k, key[(int(j), int(i))]) for k, (i, j) in enumerate(directed) if i < j and (int(j), int(i)) in key]
    if not pairs or bending_weight == 0:
        return membrane
    a, b = np.array(pairs).T
    i, j = directed[a, 0], directed[a, 1]

    def dihedral(V):
        n0 = np.cross(V[j] - V[i], V[opposite[a]] - V[i])
        n1 = np.cross(V[opposite[b]] - V[i], V[j] - V[i])
        e = (V[j] - V[i]) / np.linalg.norm(V[j] - V[i], axis=1, keepdims=True)
        n0 /= np.linalg.norm(n0, axis=1, keepdims=True)
        n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
        return np.arctan2(np.einsum("ij,ij->i", np.cross(n0, n1), e), np.einsum("ij,ij->i", n0, n1))

    length2 = np.einsum("ij,ij->i", Vr[j] - Vr[i], Vr[j] - Vr[i])
    d = (area[face[a]] + area[face[b]]) / 3.0
    bending = float(np.sum((dihedral(Vr) - dihedral(Vd)) ** 2 * length2 / d))
    return membrane + bending_weight * bending


def path_energy_from_positions(frames, F, bending_weight, mu=1.0, lam=1.0):
    K = len(frames) - 1
    return K * sum(shell_energy_from_positions(frames[k], frames[k + 1], F, bending_weight, mu, lam)
                   for k in range(K))
