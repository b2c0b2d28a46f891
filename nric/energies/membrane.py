"""Nonlinear membrane energy of one triangle, from edge lengths, with closed-form derivatives.

For a face with undeformed lengths ``(a, b, c)`` of its local edges ``(e0, e1, e2)``, deformed lengths
``(a~, b~, c~)`` and areas ``A, A~`` (sorted Heron), NRIC.md §5.1 gives

    tr G  = (a^2 b~^2 + a~^2 b^2 - 1/2 (a^2 + b^2 - c^2)(a~^2 + b~^2 - c~^2)) / (4 A^2)
    det G = A~^2 / A^2
    W_f   = A [mu/2 tr G + lam/4 det G - (mu/2 + lam/4) log det G - mu - lam/4]

with ``G = g^{-1} g~`` the Cauchy-Green tensor of the affine map between the two triangles.

Derivatives
-----------
Write ``u = (a^2, b^2, c^2)`` and ``u~`` likewise, and ``M = 11^T - 2I`` (``-1`` on the diagonal, ``1``
off it), so ``(M u)_i = u_0 + u_1 + u_2 - 2 u_i``. Then ``16 A^2 = p = u^T M u``, ``16 A~^2 = p~ = u~^T M u~``
and ``8 A^2 tr G = X = u^T M u~`` (the tr G numerator above is ``X / 2``: it is symmetric in the edges), so

    W_f = c1 X p^(-1/2) + c2 p~ p^(-1/2) - c3 p^(1/2) log(p~ / p) - c4 p^(1/2),
    c1 = mu/4, c2 = lam/16, c3 = (mu/2 + lam/4)/4, c4 = (mu + lam/4)/4,

a function of the three scalars ``(p, p~, X)``: ``p`` and ``p~`` are quadratic forms and ``X`` is bilinear,
with ``dp/du = 2 M u``, ``dp~/du~ = 2 M u~``, ``dX/du = M u~``, ``dX/du~ = M u``, ``d2p/du2 = d2p~/du~2 = 2 M``,
``d2X/du du~ = M``. The chain rule through ``u = x * x`` (``d/dx = 2 x d/du`` and
``d2/dx2 = 4 x x^T * d2/du2 + 2 diag(d/du)``) gives every length derivative in closed form per face.

Layout
------
Everything is per face and "structure of arrays": a face's three lengths are three ``(..., n_faces)``
tensors (contiguous, so elementwise work runs at memory speed), gradients are triples and Hessian blocks
3 x 3 nested tuples of ``(..., n_faces)`` tensors (symmetric blocks share their mirrored entries).

References
----------
Heeren, Rumpf, Wardetzky, Wirth. Time-discrete geodesics in the space of shells. CGF 31(5) 2012.
Sassen, Heeren, Hildebrandt, Rumpf. Geometric optimization using nonlinear rotation-invariant coordinates.
CAGD 77 (2020) 101829, Sec. 4 and supplement.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

__all__ = ["MembraneFaceTerms", "membrane_face_terms"]


@dataclass
class MembraneFaceTerms:
    """Per-face membrane energy and its derivatives in the face's three edge lengths.

    Attributes
    ----------
    value : (..., n_faces) tensor
    grad_ref, grad_def : tuple of three (..., n_faces) tensors, or None
        ``dW_f / d len_ref[m]`` and ``dW_f / d len_def[m]`` for local edge ``m``; None for ``order=0``.
    hessian : dict
        Block name (``'ref_ref'``, ``'ref_def'``, ``'def_def'``) -> 3 x 3 nested tuple of (..., n_faces)
        tensors; entry ``[m][k]`` of ``'ref_def'`` is ``d2W_f / d len_ref[m] d len_def[k]``.
    """

    value: torch.Tensor
    grad_ref: tuple | None = None
    grad_def: tuple | None = None
    hessian: dict = field(default_factory=dict)


def _m_times(u):
    """``M u`` for ``M = 11^T - 2I``."""
    s = u[0] + u[1] + u[2]
    return tuple(s - 2.0 * ui for ui in u)


def _symmetric(entry):
    """3 x 3 nested tuple from ``entry(i, j)`` evaluated for ``i <= j`` only."""
    upper = {(i, j): entry(i, j) for i in range(3) for j in range(i, 3)}
    return tuple(tuple(upper[min(i, j), max(i, j)] for j in range(3)) for i in range(3))


def _density_from_differences(x, y, u, mu_u, area_ref, mu, lam):
    """``W_f / A`` from the length *differences*, so that it keeps its relative accuracy for small strains.

    The textbook form ``mu/2 tr G + lam/4 det G - (mu/2 + lam/4) log det G - mu - lam/4`` sums O(1) terms to a
    result of the order of the squared strain: its absolute rounding error ``eps`` per unit area swamps the
    value itself when consecutive shapes of a path are close (near-isometric steps, large coordinates), and
    with it every line search that compares energies. With ``du = u~ - u = (y - x)(y + x)`` (exact differences)
    and ``p = 16 A^2``::

        tr G - 2 = 2 u.M du / p,    det G - 1 = delta = (2 u.M du + du.M du) / p,
        density  = -(mu/2) du.M du / p + (mu/2 + lam/4) (delta - log1p(delta)),

    whose two terms are each computed to relative accuracy (``delta - log1p(delta)`` by its series where
    ``delta`` is small).
    """
    du = tuple((yi - xi) * (yi + xi) for xi, yi in zip(x, y))
    mdu = _m_times(du)
    p = 16.0 * area_ref * area_ref
    cross = u[0] * mdu[0] + u[1] * mdu[1] + u[2] * mdu[2]  # u.M du = (M u).du
    quad = du[0] * mdu[0] + du[1] * mdu[1] + du[2] * mdu[2]
    delta = (2.0 * cross + quad) / p
    return (-0.5 * mu) * quad / p + (0.5 * mu + 0.25 * lam) * _delta_minus_log1p(delta)


_SERIES_RADIUS = 1e-2  # where the series of delta - log1p(delta) to delta^10 is exact to rounding


def _delta_minus_log1p(delta):
    """``delta - log(1 + delta)`` without cancellation for small ``delta`` (NaN for ``delta <= -1``)."""
    small = delta.abs() < _SERIES_RADIUS
    series = torch.zeros_like(delta)
    for k in range(10, 1, -1):  # Horner on delta^2 * sum_{k=2..10} (-1)^k delta^(k-2) / k
        series = series * delta + (1.0 if k % 2 == 0 else -1.0) / k
    direct = delta - torch.log1p(torch.where(small, torch.zeros_like(delta), delta))
    return torch.where(small, series * delta * delta, direct)


def membrane_face_terms(len_ref, len_def, area_ref, area_def, mu: float, lam: float, order: int = 0,
                        blocks=()) -> MembraneFaceTerms:
    """Membrane energy of each face and its closed-form derivatives (differentiable torch expressions).

    Parameters
    ----------
    len_ref, len_def : sequence of three (..., n_faces) float tensors
        Undeformed and deformed lengths of local edges ``e0, e1, e2`` of every face.
    area_ref, area_def : (..., n_faces) float tensor
        The matching areas (sorted Heron), computed once by the caller and shared with other terms.
    mu, lam : float
        Lamé-type parameters; the energy is linear in ``(mu, lam)``, so a weight ``eta`` is applied by passing
        ``eta * mu, eta * lam``.
    order : {0, 1, 2}
        0: value; 1: and gradients; 2: and the Hessian blocks named in ``blocks``.
    blocks : iterable of {'ref_ref', 'ref_def', 'def_def'}

    Returns
    -------
    MembraneFaceTerms
    """
    x, y = tuple(len_ref), tuple(len_def)
    u = tuple(xi * xi for xi in x)
    ut = tuple(yi * yi for yi in y)
    mu_u = _m_times(u)  # M u
    mu_ut = _m_times(ut)  # M u~
    # tr G numerator as given; (a^2 + b^2 - c^2) = (M u)_2.
    numerator = u[0] * ut[1] + ut[0] * u[1] - 0.5 * mu_u[2] * mu_ut[2]
    inv_area = 1.0 / area_ref
    terms = MembraneFaceTerms(value=area_ref * _density_from_differences(x, y, u, mu_u, area_ref, mu, lam))
    if order < 1:
        return terms
    ratio = area_def * inv_area
    log_det = 2.0 * torch.log(ratio)

    c1, c2, c3, c4 = mu / 4.0, lam / 16.0, (0.5 * mu + 0.25 * lam) / 4.0, (mu + 0.25 * lam) / 4.0
    q = 4.0 * area_ref  # p^(1/2)
    iq = 0.25 * inv_area
    iq3 = iq * iq * iq
    pt = 16.0 * area_def * area_def
    inv_pt = 1.0 / pt
    linear = c1 * (2.0 * numerator) + c2 * pt  # c1 X + c2 p~
    w_x = c1 * iq
    w_pt = c2 * iq - c3 * q * inv_pt
    w_p = iq * (c3 - 0.5 * c4 - 0.5 * c3 * log_det) - 0.5 * iq3 * linear
    # u-space gradients f_u = 2 w_p M u + w_x M u~, f_u~ = 2 w_pt M u~ + w_x M u.
    two_w_p, two_w_pt = 2.0 * w_p, 2.0 * w_pt
    f_u = tuple(two_w_p * mu_u[i] + w_x * mu_ut[i] for i in range(3))
    f_ut = tuple(two_w_pt * mu_ut[i] + w_x * mu_u[i] for i in range(3))
    terms.grad_ref = tuple(2.0 * x[i] * f_u[i] for i in range(3))
    terms.grad_def = tuple(2.0 * y[i] * f_ut[i] for i in range(3))
    if order < 2:
        return terms

    # Length-space images: 4 x x^T * (g g^T) = G G^T with G = 2 x g = 4 x (M u), and so on.
    w_xp = (-0.5 * c1) * iq3
    g_ref = tuple(4.0 * x[i] * mu_u[i] for i in range(3))  # 2 x (dp/du)
    for block in blocks:
        if block == "ref_ref":
            w_pp = 0.75 * iq3 * iq * iq * linear + 0.25 * iq3 * (c3 * log_det + c4)
            gt_ref = tuple(4.0 * x[i] * mu_ut[i] for i in range(3))  # 2 x (2 M u~)
            half_w_xp = 0.5 * w_xp
            k = 8.0 * w_p  # 2 w_p * 4 x x^T * M

            def entry(i, j):
                h = w_pp * g_ref[i] * g_ref[j] + half_w_xp * (g_ref[i] * gt_ref[j] + gt_ref[i] * g_ref[j])
                if i == j:
                    return h - k * u[i] + 2.0 * f_u[i]
                return h + k * x[i] * x[j]

            terms.hessian[block] = _symmetric(entry)
        elif block == "def_def":
            w_ptpt = c3 * q * inv_pt * inv_pt
            gt_def = tuple(4.0 * y[i] * mu_ut[i] for i in range(3))
            k = 8.0 * w_pt

            def entry(i, j):
                h = w_ptpt * gt_def[i] * gt_def[j]
                if i == j:
                    return h - k * ut[i] + 2.0 * f_ut[i]
                return h + k * y[i] * y[j]

            terms.hessian[block] = _symmetric(entry)
        elif block == "ref_def":
            w_ppt = -0.5 * c2 * iq3 - 0.5 * c3 * iq * inv_pt
            gt_def = tuple(4.0 * y[i] * mu_ut[i] for i in range(3))
            g_def = tuple(4.0 * y[i] * mu_u[i] for i in range(3))
            half_w_xp = 0.5 * w_xp
            k = 4.0 * w_x
            rows = []
            for i in range(3):
                a_i, b_i, kx = w_ppt * g_ref[i], half_w_xp * g_ref[i], k * x[i]
                rows.append(tuple(
                    a_i * gt_def[j] + b_i * g_def[j] + (-kx * y[j] if i == j else kx * y[j]) for j in range(3)
                ))
            terms.hessian[block] = tuple(rows)
        else:
            raise ValueError(f"blocks: expected 'ref_ref', 'ref_def' or 'def_def', got {block!r}")
    return terms
