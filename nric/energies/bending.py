"""Discrete-shell bending energy of one hinge, from NRIC, with closed-form derivatives.

For an interior edge ``e`` with undeformed length ``l``, undeformed areas ``A_0, A_1`` of its faces 0 and 1
and dihedral angles ``theta`` (undeformed) and ``theta~`` (deformed), NRIC.md §5.2 gives

    W_e = (theta - theta~)^2 l^2 / d_e,   d_e = (A_0 + A_1) / 3,

so only the undeformed lengths of the hinge's five edges enter, through the hinge weight
``w = l^2 / d_e = 3 l^2 / (A_0 + A_1)``; the deformed shape enters through ``theta~`` alone. Boundary
edges carry no term.

Hinge layout
------------
The five hinge lengths are ``(l, r1, r2, l1, l2)``: the edge itself, then the other two edges of face 0 in
local order after it, then those of face 1 (:func:`hinge_edges`). Face 0 is the triangle ``(l, r1, r2)``
(slots 0, 1, 2), face 1 the triangle ``(l, l1, l2)`` (slots 0, 3, 4). As in :mod:`.membrane`, data is
"structure of arrays": each slot is one contiguous ``(..., n_hinges)`` tensor, gradients are tuples and
Hessians nested tuples of such tensors.

Derivatives
-----------
With ``S = A_0 + A_1``: ``w_y = 6 l e_0 / S - w S_y / S`` and
``w_yy = 6 e_0 e_0^T / S - 6 l (e_0 S_y^T + S_y e_0^T) / S^2 + 2 w S_y S_y^T / S^2 - w S_yy / S``, where the
area derivatives of a triangle with lengths ``y`` and ``v = y * y`` are
``A_y = y (M v) / (8 A)`` and ``A_yy = (diag(M v) + 2 y y^T * M) / (8 A) - A_y A_y^T / A``
(``M = 11^T - 2I``; ``dA/da = a (b^2 + c^2 - a^2) / (8 A)``). With ``delta = theta - theta~`` the hinge energy
is ``delta^2 w`` and its Hessian in ``(y, theta)`` is ``[[delta^2 w_yy, 2 delta w_y], [2 delta w_y^T, 2 w]]``.

References
----------
Grinspun, Hirani, Desbrun, Schröder. Discrete shells. SCA 2003.
Sassen, Heeren, Hildebrandt, Rumpf. Geometric optimization using nonlinear rotation-invariant coordinates.
CAGD 77 (2020) 101829, Sec. 4 and supplement.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..topology import Topology

__all__ = ["hinge_edges", "HingeWeights", "hinge_weight_terms", "BendingHingeTerms", "bending_hinge_terms"]

#: Positions of the two faces' edges among the five hinge lengths.
FACE0_SLOTS = (0, 1, 2)
FACE1_SLOTS = (0, 3, 4)


def hinge_edges(topo: Topology) -> tuple[np.ndarray, np.ndarray]:
    """Edge and face indices of every hinge (interior edge, in ``topo.interior_edges`` order).

    Returns
    -------
    edges : (n_interior_edges, 5) int64 array
        ``(e, r1, r2, l1, l2)``: the edge, the other two edges of face 0 (local order after ``e``), then
        those of face 1.
    faces : (n_interior_edges, 2) int64 array
        Face 0 and face 1 of the edge.
    """
    ie = topo.interior_edges
    faces = topo.edge_faces[ie]
    local = topo.edge_local[ie]
    fe = topo.face_edges
    edges = np.stack(
        [
            ie,
            fe[faces[:, 0], (local[:, 0] + 1) % 3],
            fe[faces[:, 0], (local[:, 0] + 2) % 3],
            fe[faces[:, 1], (local[:, 1] + 1) % 3],
            fe[faces[:, 1], (local[:, 1] + 2) % 3],
        ],
        axis=1,
    ).astype(np.int64)
    return edges, np.ascontiguousarray(faces, dtype=np.int64)


@dataclass
class HingeWeights:
    """Hinge weight ``w = 3 l^2 / (A_0 + A_1)`` and its derivatives in the five hinge lengths.

    Attributes
    ----------
    w : (..., n_hinges) tensor
    w_y : tuple of five (..., n_hinges) tensors, or None
    w_yy : 5 x 5 nested tuple of (..., n_hinges) tensors (symmetric, mirrored entries shared), or None
    """

    w: torch.Tensor
    w_y: tuple | None = None
    w_yy: tuple | None = None


def _area_derivatives(y, area, order: int):
    """``(A_y, A_yy)`` of triangles with side lengths ``y`` (three tensors); ``A_yy`` only for ``order >= 2``.

    ``A_y = y (M v) / (8 A)`` and ``A_yy = (diag(M v) + 2 y y^T * M) / (8 A) - A_y A_y^T / A`` with ``v = y^2``.
    """
    v = tuple(yi * yi for yi in y)
    s = v[0] + v[1] + v[2]
    mv = tuple(s - 2.0 * vi for vi in v)
    inv8a = 1.0 / (8.0 * area)
    a_y = tuple(y[i] * mv[i] * inv8a for i in range(3))
    if order < 2:
        return a_y, None
    inv_a = 1.0 / area
    a_yy = {}
    for i in range(3):
        a_yy[i, i] = (mv[i] - 2.0 * v[i]) * inv8a - a_y[i] * a_y[i] * inv_a
        for j in range(i + 1, 3):
            a_yy[i, j] = a_yy[j, i] = 2.0 * y[i] * y[j] * inv8a - a_y[i] * a_y[j] * inv_a
    return a_y, a_yy


def hinge_weight_terms(len_hinge, area0: torch.Tensor, area1: torch.Tensor, order: int = 0) -> HingeWeights:
    """Hinge weights ``l^2 / d_e`` and their closed-form derivatives (differentiable torch expressions).

    Parameters
    ----------
    len_hinge : sequence of five (..., n_hinges) float tensors
        Undeformed lengths ``(l, r1, r2, l1, l2)``.
    area0, area1 : (..., n_hinges) float tensor
        Undeformed areas of faces 0 and 1 (computed once by the caller, shared with the membrane term).
    order : {0, 1, 2}

    Returns
    -------
    HingeWeights
    """
    y = tuple(len_hinge)
    length = y[0]
    inv_s = 1.0 / (area0 + area1)
    w = 3.0 * length * length * inv_s
    out = HingeWeights(w=w)
    if order < 1:
        return out
    a0_y, a0_yy = _area_derivatives([y[k] for k in FACE0_SLOTS], area0, order)
    a1_y, a1_yy = _area_derivatives([y[k] for k in FACE1_SLOTS], area1, order)
    s_y = (a0_y[0] + a1_y[0], a0_y[1], a0_y[2], a1_y[1], a1_y[2])
    b = tuple(si * inv_s for si in s_y)  # S_y / S
    six_l_s = 6.0 * length * inv_s
    out.w_y = (six_l_s - w * b[0],) + tuple(-w * b[k] for k in range(1, 5))
    if order < 2:
        return out
    # S_yy: face 0 on slots (0, 1, 2), face 1 on slots (0, 3, 4); they share slot 0 (the edge itself).
    s_yy = {}
    for face_yy, slots in ((a0_yy, FACE0_SLOTS), (a1_yy, FACE1_SLOTS)):
        for i, k in enumerate(slots):
            for j, m in enumerate(slots):
                s_yy[k, m] = s_yy[k, m] + face_yy[i, j] if (k, m) in s_yy else face_yy[i, j]
    two_w = 2.0 * w
    w_s = w * inv_s
    six_s = 6.0 * inv_s
    upper = {}
    for k in range(5):
        for m in range(k, 5):
            h = two_w * b[k] * b[m]
            if (k, m) in s_yy:
                h = h - w_s * s_yy[k, m]
            if k == 0:
                h = h - six_l_s * (b[m] if m else 2.0 * b[0]) + (six_s if m == 0 else 0.0)
            upper[k, m] = h
    out.w_yy = tuple(tuple(upper[min(k, m), max(k, m)] for m in range(5)) for k in range(5))
    return out


@dataclass
class BendingHingeTerms:
    """Per-hinge bending energy and derivatives, already multiplied by the bending weight.

    Attributes
    ----------
    value : (..., n_hinges) tensor
    grad_len_ref : tuple of five (..., n_hinges) tensors, or None
        Derivative in the five undeformed hinge lengths.
    grad_dihedral_ref, grad_dihedral_def : (..., n_hinges) tensor or None
    hessian : dict
        ``'ref_ref'``: 6 x 6 nested tuple over ``(l, r1, r2, l1, l2, theta)``;
        ``'ref_def'``: tuple of six, the derivatives of ``d/d theta~`` in those six reference variables;
        ``'def_def'``: one tensor, ``d2 / d theta~^2`` (the only nonzero entry); all entries (..., n_hinges).
    """

    value: torch.Tensor
    grad_len_ref: tuple | None = None
    grad_dihedral_ref: torch.Tensor | None = None
    grad_dihedral_def: torch.Tensor | None = None
    hessian: dict = field(default_factory=dict)


def bending_hinge_terms(weights: HingeWeights, dihedral_ref: torch.Tensor, dihedral_def: torch.Tensor,
                        scale: float = 1.0, order: int = 0, blocks=()) -> BendingHingeTerms:
    """Bending energy ``scale * (theta - theta~)^2 w`` per hinge and its closed-form derivatives.

    Parameters
    ----------
    weights : HingeWeights
        From :func:`hinge_weight_terms` with at least ``order`` derivatives.
    dihedral_ref, dihedral_def : (..., n_hinges) float tensor
    scale : float
        The bending weight.
    order : {0, 1, 2}
    blocks : iterable of {'ref_ref', 'ref_def', 'def_def'}
    """
    delta = dihedral_ref - dihedral_def
    w = weights.w
    sdelta = scale * delta
    sdelta2 = sdelta * delta
    terms = BendingHingeTerms(value=sdelta2 * w)
    if order < 1:
        return terms
    terms.grad_len_ref = tuple(sdelta2 * wk for wk in weights.w_y)
    terms.grad_dihedral_ref = 2.0 * sdelta * w
    terms.grad_dihedral_def = -terms.grad_dihedral_ref
    if order < 2:
        return terms
    two_sdelta = 2.0 * sdelta
    cross = tuple(two_sdelta * wk for wk in weights.w_y)  # d2 / dy dtheta
    two_sw = (2.0 * scale) * w
    for block in blocks:
        if block == "ref_ref":
            upper = {(k, m): sdelta2 * weights.w_yy[k][m] for k in range(5) for m in range(k, 5)}
            rows = [tuple(upper[min(k, m), max(k, m)] for m in range(5)) + (cross[k],) for k in range(5)]
            rows.append(cross + (two_sw,))
            terms.hessian[block] = tuple(rows)
        elif block == "ref_def":
            terms.hessian[block] = tuple(-c for c in cross) + (-two_sw,)
        elif block == "def_def":
            terms.hessian[block] = two_sw
        else:
            raise ValueError(f"blocks: expected 'ref_ref', 'ref_def' or 'def_def', got {block!r}")
    return terms
