"""Vertex-based ("local") transition quaternions ``q(theta, a, b, c)`` and their closed-form derivatives.

For a corner of a triangle with sides ``a`` and ``b`` at the corner and ``c`` opposite it, and the bending
angle ``theta`` of the edge crossed into that triangle,

    q(theta, a, b, c) = q_x(theta) (x) q_z(gamma(a, b, c)),

``gamma`` the corner angle between ``a`` and ``b``. With ``C_t, S_t = cos, sin(theta / 2)`` and the
half-angle forms (no ``acos``, see :func:`nric.triangle.half_angle_cos_sin`)

    C_g = sqrt((a + b + c)(a + b - c) / (4ab)),   S_g = sqrt((c - a + b)(c + a - b) / (4ab)),

the quaternion is ``q = (C_t C_g, S_t C_g, -S_t S_g, C_t S_g)``. Derivatives follow the chain rule through
``gamma``: ``d_x q = d_gamma q * gamma_x`` for ``x`` in ``(a, b, c)``, and
``d_xy q = -q / 4 * gamma_x gamma_y + d_gamma q * gamma_xy``, with the corner-angle derivatives of
:func:`corner_angle_derivatives` written with ``D = 4 * area = 4 a b C_g S_g``.

The closed forms live once, in :func:`_local_quaternion_parts`; :func:`local_quaternion_derivatives`,
the autograd Function behind :func:`local_quaternion`, and the integrability operators
(:mod:`nric.integrability`) all use it.

References
----------
Sassen, Heeren, Hildebrandt, Rumpf. Geometric optimization using nonlinear rotation-invariant coordinates.
CAGD 77 (2020) 101829, Sec. 4 and the supplement (derivatives of the quaternion integrability map).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .triangle import half_angle_cos_sin

__all__ = ["local_quaternion", "local_quaternion_derivatives", "corner_angle_derivatives"]


# --------------------------------------------------------------------------- closed-form pieces
class _QuaternionParts(NamedTuple):
    """Pieces of ``q(theta, gamma(a, b, c))``; quaternions as ``(w, x, y, z)`` tuples of same-shape tensors.

    ``q_theta``, ``q_gamma``: ``dq/dtheta``, ``dq/dgamma`` (order >= 1). ``q_theta_gamma``: the mixed second
    derivative (order 2); ``d2q/dtheta2 = d2q/dgamma2 = -q / 4`` need no storage. ``gamma_grad``:
    ``(gamma_a, gamma_b, gamma_c)`` (order >= 1); ``gamma_hess``: ``(gamma_aa, gamma_bb, gamma_cc, gamma_ab,
    gamma_ac, gamma_bc)`` (order 2).
    """

    q: tuple
    q_theta: tuple | None
    q_gamma: tuple | None
    q_theta_gamma: tuple | None
    gamma_grad: tuple | None
    gamma_hess: tuple | None


def _gamma_derivatives(a, b, c, cos_half, sin_half, order: int):
    """Corner-angle derivatives (NRIC.md §2.1) with ``D = 4 a b cos(gamma/2) sin(gamma/2) = 4 * area``.

    ``D**2`` is exactly the unsorted Heron product, so this is the paper's ``D`` computed from the factors
    the half angles already hold.
    """
    d = 4.0 * a * b * cos_half * sin_half
    inv_d = 1.0 / d
    a2, b2, c2 = a * a, b * b, c * c
    s1 = b2 + c2 - a2  # -a^2 + b^2 + c^2
    s2 = a2 + c2 - b2  # a^2 - b^2 + c^2
    grad = (-s2 * inv_d / a, -s1 * inv_d / b, 2.0 * c * inv_d)
    if order < 2:
        return grad, None
    s3 = a2 + b2 - c2
    inv_d3 = inv_d * inv_d * inv_d
    cross = 2.0 * s1 * s2 * inv_d3
    hess = (
        -2.0 * inv_d + s2 * inv_d / a2 + cross,  # gamma_aa
        -2.0 * inv_d + s1 * inv_d / b2 + cross,  # gamma_bb
        2.0 * inv_d - 4.0 * c2 * s3 * inv_d3,  # gamma_cc
        8.0 * a * b * c2 * inv_d3,  # gamma_ab
        -4.0 * a * c * s1 * inv_d3,  # gamma_ac
        -4.0 * b * c * s2 * inv_d3,  # gamma_bc
    )
    return grad, hess


def _local_quaternion_parts(theta, a, b, c, order: int = 0) -> _QuaternionParts:
    """Closed-form ``q`` and its derivative pieces; every entry is a differentiable torch expression.

    Parameters
    ----------
    theta, a, b, c : broadcastable float tensors
    order : {0, 1, 2}
    """
    cos_g, sin_g = half_angle_cos_sin(a, b, c)
    half = 0.5 * theta
    cos_t, sin_t = torch.cos(half), torch.sin(half)
    if order == 0:
        q = (cos_t * cos_g, sin_t * cos_g, -sin_t * sin_g, cos_t * sin_g)
        return _QuaternionParts(q, None, None, None, None, None)
    # q, dq/dtheta and dq/dgamma are all made of the same four half-angle products (up to sign and 1/2).
    cc = 0.5 * cos_t * cos_g
    cs = 0.5 * cos_t * sin_g
    sc = 0.5 * sin_t * cos_g
    ss = 0.5 * sin_t * sin_g
    q = (2.0 * cc, 2.0 * sc, -2.0 * ss, 2.0 * cs)
    q_theta = (-sc, cc, -cs, -ss)
    q_gamma = (-cs, -ss, -sc, cc)
    grad, hess = _gamma_derivatives(a, b, c, cos_g, sin_g, order)
    q_theta_gamma = None
    if order >= 2:
        q_theta_gamma = (0.5 * ss, -0.5 * cs, -0.5 * cc, -0.5 * sc)
    return _QuaternionParts(q, q_theta, q_gamma, q_theta_gamma, grad, hess)


def _stack_last(parts) -> torch.Tensor:
    return torch.stack(torch.broadcast_tensors(*parts), dim=-1)


def _check_order(order) -> int:
    if order not in (0, 1, 2):
        raise ValueError(f"order: expected 0, 1 or 2, got {order!r}")
    return int(order)


# --------------------------------------------------------------------------- public helpers
def corner_angle_derivatives(a, b, c, order: int = 1):
    """Derivatives of the corner angle ``gamma`` between sides ``a`` and ``b`` (opposite ``c``).

    Parameters
    ----------
    a, b, c : (...) broadcastable float tensors
        Side lengths of valid triangles (derivatives are infinite for degenerate ones, NaN for invalid).
    order : {1, 2}

    Returns
    -------
    grad : (..., 3) tensor
        ``(gamma_a, gamma_b, gamma_c)``.
    hess : (..., 3, 3) tensor, only for ``order=2``
        Symmetric second derivatives in the variable order ``(a, b, c)``.
    """
    if order not in (1, 2):
        raise ValueError(f"order: expected 1 or 2, got {order!r}")
    a, b, c = _as_tensors(a, b, c, names=("a", "b", "c"))
    cos_g, sin_g = half_angle_cos_sin(a, b, c)
    grad, hess = _gamma_derivatives(a, b, c, cos_g, sin_g, order)
    grad_t = _stack_last(grad)
    if order == 1:
        return grad_t
    gaa, gbb, gcc, gab, gac, gbc = torch.broadcast_tensors(*hess)
    hess_t = torch.stack(
        [torch.stack([gaa, gab, gac], -1), torch.stack([gab, gbb, gbc], -1), torch.stack([gac, gbc, gcc], -1)],
        dim=-2,
    )
    return grad_t, hess_t


def local_quaternion_derivatives(theta, a, b, c, order: int = 1):
    """Closed-form local quaternion and its derivatives with respect to ``(theta, a, b, c)``.

    Parameters
    ----------
    theta : (...) float tensor
        Bending angle of the edge crossed into the triangle.
    a, b : (...) float tensors
        The two sides at the corner (``q`` is symmetric in them).
    c : (...) float tensor
        The side opposite the corner.
    order : {0, 1, 2}

    Returns
    -------
    tuple of ``order + 1`` tensors, broadcast over the inputs:
        ``q`` : (..., 4), ``(w, x, y, z)``;
        ``dq`` : (..., 4, 4), ``dq[..., v, :]`` the derivative by variable ``v`` in ``(theta, a, b, c)``;
        ``d2q`` : (..., 4, 4, 4), ``d2q[..., v, u, :]``, symmetric in ``(v, u)``.
    All are differentiable torch expressions (so they can be differentiated again).
    """
    order = _check_order(order)
    theta, a, b, c = _as_tensors(theta, a, b, c)
    p = _local_quaternion_parts(theta, a, b, c, order)
    q = _stack_last(p.q)
    if order == 0:
        return (q,)
    q_theta = _stack_last(p.q_theta)
    q_gamma = _stack_last(p.q_gamma)
    g = [gi.unsqueeze(-1) for gi in p.gamma_grad]
    dq = torch.stack([q_theta, q_gamma * g[0], q_gamma * g[1], q_gamma * g[2]], dim=-2)
    if order == 1:
        return q, dq
    q_tg = _stack_last(p.q_theta_gamma)
    gh = [h.unsqueeze(-1) for h in p.gamma_hess]
    hess = {(0, 0): gh[0], (1, 1): gh[1], (2, 2): gh[2], (0, 1): gh[3], (0, 2): gh[4], (1, 2): gh[5]}
    rows = [[-0.25 * q, q_tg * g[0], q_tg * g[1], q_tg * g[2]]]
    for x in range(3):
        row = [q_tg * g[x]]
        for y in range(3):
            gxy = hess[(min(x, y), max(x, y))]
            row.append(-0.25 * q * g[x] * g[y] + q_gamma * gxy)
        rows.append(row)
    d2q = torch.stack([torch.stack(r, dim=-2) for r in rows], dim=-3)
    return q, dq, d2q


# --------------------------------------------------------------------------- autograd Function
class _LocalQuaternion(torch.autograd.Function):
    """``(theta, a, b, c) -> q`` with a closed-form backward made of differentiable ops (double backward)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(theta, a, b, c):
        return _stack_last(_local_quaternion_parts(theta, a, b, c, 0).q)

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.save_for_backward(*inputs)
        ctx.save_for_forward(*inputs)

    @staticmethod
    def backward(ctx, grad_q):
        theta, a, b, c = ctx.saved_tensors
        _, dq = local_quaternion_derivatives(theta, a, b, c, order=1)
        grads = (dq * grad_q.unsqueeze(-2)).sum(-1)
        return tuple(grads.unbind(-1))

    @staticmethod
    def jvp(ctx, *tangents):
        theta, a, b, c = ctx.saved_tensors
        _, dq = local_quaternion_derivatives(theta, a, b, c, order=1)
        out = torch.zeros_like(dq[..., 0, :])
        for v, t in enumerate(tangents):
            if t is not None:
                out = out + dq[..., v, :] * t.unsqueeze(-1)
        return out


def local_quaternion(theta, a, b, c) -> torch.Tensor:
    """Differentiable local transition quaternion ``q_x(theta) (x) q_z(gamma(a, b, c))``.

    Parameters
    ----------
    theta, a, b, c : (...) broadcastable float tensors (or Python numbers)
        See :func:`local_quaternion_derivatives`. Any device; float32 stays float32.

    Returns
    -------
    q : (..., 4) tensor
        Unit quaternion ``(w, x, y, z)``; NaN entries where ``(a, b, c)`` violates a triangle inequality.
    """
    theta, a, b, c = _as_tensors(theta, a, b, c)
    theta, a, b, c = torch.broadcast_tensors(theta, a, b, c)
    return _LocalQuaternion.apply(theta, a, b, c)


def _as_tensors(*xs, names=("theta", "a", "b", "c")):
    """Tensors of one floating dtype and device (the promoted dtype of the tensor inputs; float64 default)."""
    tensors = [x for x in xs if isinstance(x, torch.Tensor)]
    for name, x in zip(names, xs):
        if isinstance(x, torch.Tensor) and not x.is_floating_point():
            raise TypeError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
    if tensors:
        dtype = tensors[0].dtype
        for t in tensors[1:]:
            dtype = torch.promote_types(dtype, t.dtype)
        device = tensors[0].device
    else:
        dtype, device = torch.float64, None
    return tuple(
        x.to(dtype) if isinstance(x, torch.Tensor) else torch.as_tensor(x, dtype=dtype, device=device) for x in xs
    )
