"""The discrete shell energy of NRIC.md §5 written a second time, from positions, for tests to check the library by.

Gram matrices of edge vectors and dihedral angles from normals in plain numpy: a separate implementation from the
library's NRIC code path (lengths, corner angles, quaternion frames) and from its nodal energy (which wraps it).
"""

from __future__ import annotations

import numpy as np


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
