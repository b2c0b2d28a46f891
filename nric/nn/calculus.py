"""The discrete exponential map as a differentiable torch function: ``extrapolate(A, A1, F, n_steps) -> Z``.

The forward pass is the library's (:class:`nric.calculus.StepSolver`): each shape ``z_{k+1}`` solves the discrete
Euler-Lagrange equations ``R(y; z_{k-1}, z_k) = 0`` of the two shapes before it, ``y = (x_{k+1}, lam_k)`` (the free
entries of ``z_{k+1}`` and the multipliers of the kept conditions),

    R_1 = d/dz_k (W[z_{k-1}, z_k] + W[z_k, z_{k+1}] - lam_k . G(z_k)),      R_2 = G(z_{k+1})[kept].

Backward, per step, by the implicit function theorem: ``dy/dp = -M^{-1} dR/dp`` with ``M = dR/dy`` the step's Newton
matrix at the solution (:meth:`~nric.calculus.StepSolver.newton_matrix`: square and non-singular, the redundant
conditions of closed surfaces being dropped and their multipliers fixed), so a vector-Jacobian product is one
transposed solve ``M^T w = (x_bar, 0)`` (sparse LU) and ``p_bar = -d/dp (w_1 . R_1)`` (``R_2`` does not depend on
``p = (z_{k-1}, z_k)``), the latter a Hessian-vector product in torch. Steps chain through autograd, so the whole
path is differentiable in the two given shapes, as positions (through the NRIC map) or as NRIC.

First derivatives only: the backward runs scipy's LU (``once_differentiable``). Everything runs on the CPU in
float64; inputs of other dtypes and devices are copied there and the result copied back, differentiably.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.sparse.linalg import splu
from torch.autograd.function import once_differentiable

from ..calculus import DEFAULT_MAX_ITER, DEFAULT_TOL, DEFAULT_TOL_CONSTRAINT, StepSolver
from ..coords import nric_map
from ..topology import Topology, as_topology

__all__ = ["extrapolate"]


class _Holder:
    """What a step's forward hands to its ``setup_context`` besides the output (multipliers, kept rows)."""

    info = None


class _EulerLagrangeStep(torch.autograd.Function):
    """``(z_prev, z_cur) -> z_next`` through the step's Newton solve, with the implicit-function backward."""

    @staticmethod
    def forward(z_prev, z_cur, stepper, lam0, holder):
        z_next, lam, info = stepper.step(z_prev.detach().numpy(), z_cur.detach().numpy(), lam0)
        if not info["converged"]:
            # Never a shape that is not one: no output, and the caller says which step.
            raise RuntimeError(info["message"])
        holder.info = dict(info, lam=lam)
        return torch.from_numpy(z_next)

    @staticmethod
    def setup_context(ctx, inputs, output):
        z_prev, z_cur, stepper, _, holder = inputs
        ctx.stepper, ctx.lam, ctx.keep = stepper, holder.info["lam"], holder.info["keep"]
        ctx.save_for_backward(z_prev, z_cur, output)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_next):
        z_prev, z_cur, z_next = ctx.saved_tensors
        st, keep = ctx.stepper, ctx.keep
        free = st.free
        g = grad_next.detach().numpy()
        zc, zn = z_cur.detach().numpy(), z_next.detach().numpy()
        _, A = st.constraint_jacobian(zc)
        M = st.newton_matrix(zc, zn, A[keep].T.tocsc(), keep)
        w = splu(M).solve(np.concatenate([g[free], np.zeros(len(keep))]), trans="T")
        w1 = torch.zeros_like(z_cur)
        w1[torch.from_numpy(free)] = torch.from_numpy(w[: len(free)])
        lam = torch.from_numpy(ctx.lam)
        energy, op = st.energy, st.op
        with torch.enable_grad():
            zp = z_prev.detach().requires_grad_(True)
            zk = z_cur.detach().requires_grad_(True)
            phi = (energy.value(zp, zk, check=False) + energy.value(zk, z_next.detach(), check=False)
                   - (lam * op.values(zk)).sum())
            (r1,) = torch.autograd.grad(phi, zk, create_graph=True)  # R_1 on every entry; w1 picks the free rows
            grad_prev, grad_cur = torch.autograd.grad((r1 * w1).sum(), (zp, zk), allow_unused=True)
        grad_prev = torch.zeros_like(z_prev) if grad_prev is None else -grad_prev
        grad_cur = torch.zeros_like(z_cur) if grad_cur is None else -grad_cur
        # The held entries of z_next (boundary-edge angles) are copies of z_cur's.
        held = np.setdiff1d(np.arange(len(g)), free)
        grad_cur[torch.from_numpy(held)] += grad_next[torch.from_numpy(held)]
        return grad_prev, grad_cur, None, None, None


def _space(F, n_vertices):
    from ..space import ShapeSpace

    if isinstance(F, ShapeSpace):
        return F
    return ShapeSpace(F if isinstance(F, Topology) else as_topology(F, n_vertices))


def _shoot(z0, z1, stepper, n_steps):
    Z = [z0, z1]
    lam = None
    for k in range(2, n_steps + 1):  # loop over steps: each needs the two shapes before it
        holder = _Holder()
        try:
            Z.append(_EulerLagrangeStep.apply(Z[-2], Z[-1], stepper, lam, holder))
        except RuntimeError as exc:
            raise RuntimeError(f"extrapolate: step {k} (shape {k} of {n_steps}) did not converge: {exc}") from None
        lam = holder.info["lam"]
    return torch.stack(Z)


def extrapolate(A, A1, F, n_steps: int, *, bending_weight=None, bending_ratio=None, mu: float = 1.0,
                lam: float = 1.0, tol: float = DEFAULT_TOL, tol_constraint: float = DEFAULT_TOL_CONSTRAINT,
                max_iter: int = DEFAULT_MAX_ITER):
    """NRIC of the discrete geodesic shot from A through A1, differentiable in A and A1.

    Parameters
    ----------
    A, A1 : (..., n_vertices, 3) or (..., 2 * n_edges) float tensors
        The first two shapes as positions (through :func:`nric.coords.nric_map`) or as NRIC; the same shape,
        leading batch dimensions allowed (one shot per item). Any dtype and device.
    F : (n_faces, 3) int array, Topology or ShapeSpace
    n_steps : int
        ``K >= 1``: the result holds ``K + 1`` shapes, the two given ones first.
    bending_weight, bending_ratio : float, optional
        Default: :func:`nric.regime.resolve_bending_weight` of A and A1 (positions only; NRIC input needs
        ``bending_weight``), as :func:`nric.calculus.extrapolate` resolves it. Held constant in the derivative.
    mu, lam : float
    tol, tol_constraint, max_iter
        Per step, as in :class:`nric.calculus.StepSolver`.

    Returns
    -------
    Z : (..., K + 1, 2 * n_edges) tensor
        ``Z[..., 0, :]`` and ``Z[..., 1, :]`` are the NRIC of A and A1; same dtype and device as ``A``.

    Raises
    ------
    RuntimeError
        A step did not converge (no partial path is returned).
    """
    from ..calculus import check_extrapolate_options

    n_steps = check_extrapolate_options(n_steps, tol=tol, tol_constraint=tol_constraint, max_iter=max_iter,
                                        bending_weight=bending_weight, bending_ratio=bending_ratio, mu=mu, lam=lam)
    for name, V in (("A", A), ("A1", A1)):
        if not isinstance(V, torch.Tensor) or not V.is_floating_point():
            got = type(V).__name__ if not isinstance(V, torch.Tensor) else f"dtype {V.dtype}"
            raise TypeError(f"{name}: expected a floating-point tensor (positions or NRIC), got {got}")
    if A.shape != A1.shape:
        raise ValueError(f"A, A1: expected equal shapes, got {tuple(A.shape)} and {tuple(A1.shape)}")
    positions = A.ndim >= 2 and A.shape[-1] == 3
    space = _space(F, A.shape[-2] if positions else None)
    topo = space.topo
    n_z = 2 * topo.n_edges
    if positions and A.shape[-2] != topo.n_vertices:
        raise ValueError(f"A: expected positions (..., {topo.n_vertices}, 3) or NRIC (..., {n_z}), got "
                         f"{tuple(A.shape)}")
    if not positions and A.shape[-1] != n_z:
        raise ValueError(f"A: expected positions (..., {topo.n_vertices}, 3) or NRIC (..., {n_z}), got "
                         f"{tuple(A.shape)}")
    if not positions and bending_weight is None:
        raise ValueError("bending_weight: NRIC input needs the bending weight (the default is resolved from "
                         "positions)")
    dtype, device = A.dtype, A.device
    to64 = lambda t: t.to(device="cpu", dtype=torch.float64)
    batch = A.shape[:-2] if positions else A.shape[:-1]
    tail = 2 if positions else 1
    A_flat = to64(A).reshape(-1, *A.shape[len(A.shape) - tail:])
    A1_flat = to64(A1).reshape(-1, *A.shape[len(A.shape) - tail:])
    paths = []
    for b in range(A_flat.shape[0]):  # loop over batch items: one shot each
        if positions:
            weight = space.resolve_weight(A_flat[b].detach().numpy(), A1_flat[b].detach().numpy(), bending_weight,
                                          bending_ratio)["bending_weight"]
            z0, z1 = nric_map(A_flat[b], topo), nric_map(A1_flat[b], topo)
        else:
            weight, z0, z1 = float(bending_weight), A_flat[b], A1_flat[b]
        stepper = StepSolver(space, space.energy(weight, mu, lam), tol=tol, tol_constraint=tol_constraint,
                             max_iter=max_iter)
        paths.append(_shoot(z0, z1, stepper, n_steps))
    Z = torch.stack(paths).reshape(*batch, n_steps + 1, n_z)
    return Z.to(device=device, dtype=dtype)
