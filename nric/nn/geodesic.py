"""A differentiable time-discrete geodesic: ``geodesic_path(A, B, F, n_steps) -> Z`` with gradients in A and B.

The forward pass is the library's solver on a :class:`nric.ShapeSpace`: its :class:`nric.path.NRICPathProblem` (path energy
``E = K sum_s W[z_s, z_{s+1}]`` over the free NRIC entries ``x`` of the ``K - 1`` inner shapes, integrability
``c(x) = G(z_k) = 0`` of each) solved by :func:`nric.optim.kkt_newton`, which returns ``x*`` and the multipliers
``lam*`` of ``L = E - lam . c``. The ends ``z_0 = Z(A)`` and ``z_K = Z(B)`` enter ``E`` through the first and last
segment energies only; the constraints do not depend on them.

Backward: implicit differentiation of the KKT conditions ``grad_x L = 0``, ``c = 0``. With ``y = (x, lam)`` these
are the stationary conditions of the scalar ``L(y; p)``, ``p = (z_0, z_K, energy parameters)``, whose Hessian in
``y`` is the symmetric KKT matrix

    A = [[H_L, -J^T], [-J, 0]],    H_L = Hess E - sum_r lam_r Hess c_r.

A vector-Jacobian product needs one solve ``A (u, v) = (x_bar, lam_bar)``; then ``p_bar = -d/dp (u . grad_x E)``.
The solve uses the stabilised matrix ``M = H_L + rho J^T J`` (SPD at a strict local minimum; one sparse Cholesky,
kept for every backward through the same solution) and MINRES on the Schur complement ``J M^-1 J^T`` for ``v``.

Closed surfaces have nearly redundant constraints (six per shape: ``J`` has singular values near 1e-13 there).
Along them ``v`` (and ``lam*``) are not determined; MINRES returns the least-squares solution and ``v`` is then
projected to minimum norm. The gradient with respect to ``p`` depends on ``u`` only, and ``u`` does not depend
on that choice: a multiplier change along a redundant direction changes ``H_L u`` only by a vector in the range
of ``J^T`` (differentiate the identity ``sum_r a_r c_r = 0`` twice), which ``v`` absorbs.

Double backward goes through :mod:`nric.nn.implicit` and is exact where ``A`` is non-singular (surfaces with
boundary); on closed surfaces second derivatives see the minimum-norm choice of the redundant multipliers.

Everything runs on the CPU in float64 (scipy's sparse factorisations): inputs of other dtypes and devices are
copied there and the result copied back, differentiably.
"""

from __future__ import annotations

import math
import numbers
import warnings

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.linalg import LinearOperator, minres
from torch import nn

from ..coords import nric_map
from ..energies import ShellEnergy
from ..errors import ConvergenceWarning
from ..linalg import NotPositiveDefiniteError, SPDSolver
from ..path import free_indices
from ..topology import as_topology as _as_topology
from .implicit import StationaryProblem, stationary_point

__all__ = ["geodesic_path", "GeodesicPath", "pair_bending_weight"]


def _energy_parameter(value, name: str):
    """A float, or a 0-d float64 CPU tensor (kept differentiable) for tensor input."""
    if isinstance(value, torch.Tensor):
        if value.numel() != 1 or not value.is_floating_point():
            raise ValueError(f"{name}: expected a number or a one-element float tensor, got shape "
                             f"{tuple(value.shape)}, dtype {value.dtype}")
        return value.reshape(()).to(device="cpu", dtype=torch.float64)
    if not (isinstance(value, numbers.Real) and math.isfinite(value)):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return float(value)


class _PathEnergy:
    """``K sum_s W[z_s, z_{s+1}]`` as a torch expression, with the energy parameters as numbers or tensors.

    The shell energy is linear in ``mu``, ``lam`` and ``bending_weight``, so with tensor parameters it is the
    combination ``mu W_mu + lam W_lam + bending_weight W_bend`` of three fixed-weight energies (same formula as
    :class:`nric.energies.ShellEnergy`, differentiable in the weights).
    """

    def __init__(self, topo, bending_weight, mu, lam):
        self.weights = (bending_weight, mu, lam)
        self.tensor_weights = any(isinstance(w, torch.Tensor) for w in self.weights)
        floats = tuple(float(w.detach()) if isinstance(w, torch.Tensor) else float(w) for w in self.weights)
        self.solver_energy = ShellEnergy(topo, bending_weight=floats[0], mu=floats[1], lam=floats[2])
        if self.tensor_weights:
            mu_only = ShellEnergy(topo, bending_weight=0.0, mu=1.0, lam=0.0)
            mu_lam = ShellEnergy(topo, bending_weight=0.0, mu=1.0, lam=1.0)
            bend = ShellEnergy(topo, bending_weight=1.0, membrane_weight=0.0)
            self.basis = (bend, mu_only, mu_lam)

    def value(self, Z_ref, Z_def, weights):
        if not self.tensor_weights:
            return self.solver_energy.value(Z_ref, Z_def, check=False)
        bw, mu, lam = weights
        bend, mu_only, mu_lam = self.basis
        w_mu = mu_only.value(Z_ref, Z_def, check=False)
        w_lam = mu_lam.value(Z_ref, Z_def, check=False) - w_mu
        return bw * bend.value(Z_ref, Z_def, check=False) + mu * w_mu + lam * w_lam


class _GeodesicKKT(StationaryProblem):
    """The KKT point ``y = (x, lam)`` of one path problem; ``params = (z_start, z_end, *tensor weights)``."""

    def __init__(self, space, energy: _PathEnergy, n_steps, start, solver_options, rho_ratio, spd_backend):
        self.space = _as_space(space)  # a ShapeSpace (its set-up reused), or a topology
        self.topo = topo = self.space.topo
        self.energy = energy
        self.K = n_steps
        self.start = start
        self.solver_options = solver_options
        self.rho_ratio = rho_ratio
        self.spd_backend = spd_backend
        self.constraints_op = self.space.constraints()
        E = topo.n_edges
        free = free_indices(topo)
        self.n_free = len(free)
        slot = np.full(2 * E, len(free), np.int64)  # position of every z entry in [x block, 0]
        slot[free] = np.arange(len(free))
        self._slot = torch.from_numpy(slot)
        self.n = (n_steps - 1) * self.n_free
        self.m = (n_steps - 1) * self.constraints_op.n_constraints
        self.result = None
        self._kkt = None

    # ------------------------------------------------------------------ torch side
    def inner(self, x):
        """``(K - 1, 2E)`` inner shapes from the unknowns (boundary angles 0), out of place."""
        xs = x.reshape(self.K - 1, self.n_free)
        padded = torch.cat([xs, torch.zeros_like(xs[:, :1])], dim=-1)
        return padded.index_select(-1, self._slot)

    def split(self, y):
        return y[: self.n], y[self.n:]

    def _weights(self, params):
        it = iter(params[2:])
        return tuple(next(it) if isinstance(w, torch.Tensor) else w for w in self.energy.weights)

    def path_energy(self, x, params):
        z_start, z_end = params[0], params[1]
        Z = torch.cat([z_start[None], self.inner(x), z_end[None]])
        return self.K * self.energy.value(Z[:-1], Z[1:], self._weights(params)).sum()

    def objective(self, y, params):
        x, lam = self.split(y)
        c = self.constraints_op.values(self.inner(x)).reshape(-1)
        return self.path_energy(x, params) - (lam * c).sum()

    def gradient(self, y, params):
        # grad_y L = (grad E - J^T lam, -c), assembled from the pieces (cheaper than differentiating L whole).
        x, lam = self.split(y)
        g_e = torch.func.grad(lambda x_: self.path_energy(x_, params))(x)
        c, vjp = torch.func.vjp(lambda x_: self.constraints_op.values(self.inner(x_)).reshape(-1), x)
        (jt_lam,) = vjp(lam)
        return torch.cat([g_e - jt_lam, -c])

    # ------------------------------------------------------------------ numerics (float64, CPU)
    def solve_point(self, params):
        from ..geodesic import start_path

        z_start = params[0].detach().cpu().double().numpy()
        z_end = params[1].detach().cpu().double().numpy()
        solver_energy = self.energy.solver_energy
        problem = self.space.path_problem(z_start, z_end, self.K, bending_weight=solver_energy.bending_weight,
                                          mu=solver_energy.mu, lam=solver_energy.lam)
        if isinstance(self.start, str):
            Z0 = start_path(z_start, z_end, self.K, self.start)
            x0 = problem.x_from_path(Z0)
        else:
            x0 = problem.x_from_path(np.asarray(self.start, np.float64))
        options = {"tol_constraint": 1e-13, "tol_optimality": 1e-11, "max_iter": 100, "warn": False}
        options.update(self.solver_options)
        result = self.space.kkt_newton(problem, x0, **options)
        self.problem, self.result = problem, result
        # The multipliers the backward uses: least squares for grad E = J^T lam at the solution (regularised
        # normal equations, minimum norm along redundant rows). The solver's own estimate can lag behind x
        # along nearly redundant rows (seen: max |grad L| 2e-7 with the solver's lam, 3e-11 with these).
        _, g = problem.objective(result.x, 1)
        if self.m:
            _, J = problem.constraints(result.x, 1)
            JJt = (J @ J.T).tocsr()
            eps = 1e-12 * max(float(JJt.diagonal().mean()), 1e-300)
            normal = SPDSolver(self.spd_backend).factorize(JJt + eps * sp.identity(self.m, format="csr"))
            lam = np.asarray(normal.solve(J @ g)).reshape(-1)
            optimality = float(np.abs(g - J.T @ lam).max(initial=0.0))
        else:
            lam, optimality = np.zeros(0), float(np.abs(g).max(initial=0.0))
        self.lam, self.optimality = lam, optimality
        if not result.success:
            message = (f"geodesic_path: the KKT solver did not converge ({result.message}; max |c| = "
                       f"{result.constraint_violation:.2e}, max |grad L| = {optimality:.2e} with least-squares "
                       f"multipliers)")
            if result.constraint_violation > 1e-9:
                raise RuntimeError(message)
            if optimality > 1e-9 * max(1.0, float(np.abs(g).max(initial=0.0))):
                warnings.warn(message + "; the path is feasible, its gradient may be inexact", ConvergenceWarning,
                              stacklevel=5)
        return torch.from_numpy(np.concatenate([result.x, lam]))

    def _factorize(self):
        problem, x, lam = self.problem, self.result.x, self.lam
        _, _, H = problem.objective(x, 2)
        if self.m:
            _, J = problem.constraints(x, 1)
            HL = (H - problem.constraint_hessian(x, lam)).tocsr()
        else:
            J = sp.csr_matrix((0, self.n))
            HL = H.tocsr()
        spd = SPDSolver(self.spd_backend)
        JtJ = (J.T @ J).tocsr()
        dj = JtJ.diagonal()
        mean_h = max(float(np.abs(HL.diagonal()).mean()), 1e-300)
        rho = self.rho_ratio * mean_h / float(dj.mean()) if self.m and dj.mean() > 0 else 0.0
        for _ in range(4):  # rho large enough to make H_L + rho J^T J definite off the tangent space
            try:
                factor = spd.factorize((HL + rho * JtJ).tocsr())
                break
            except NotPositiveDefiniteError:
                if not self.m:
                    break
                rho *= 100.0
        else:
            factor = None
        if factor is None:
            raise RuntimeError("geodesic_path: the Hessian of the Lagrangian is not positive definite on the "
                               "constraints' tangent space (the solution is not a strict local minimum), so the "
                               "geodesic is not differentiable there")
        projector = None
        if self.m:
            JJt = (J @ J.T).tocsr()
            eps = 1e-12 * max(float(JJt.diagonal().mean()), 1e-300)
            projector = SPDSolver(self.spd_backend).factorize(JJt + eps * sp.identity(self.m, format="csr"))
        self._kkt = (HL, J, rho, factor, projector)

    def _apply(self, u, v):
        HL, J = self._kkt[0], self._kkt[1]
        return HL @ u - J.T @ v, -(J @ u)

    def _solve_once(self, gx, gl):
        _, J, rho, factor, projector = self._kkt
        solve = lambda b: np.asarray(factor.solve(b)).reshape(-1)  # noqa: E731
        if not self.m:
            return solve(gx), np.zeros(0)
        b = gx - rho * (J.T @ gl)
        rhs = -gl - J @ solve(b)
        S = LinearOperator((self.m, self.m), matvec=lambda w: J @ solve(J.T @ w), dtype=np.float64)
        P = LinearOperator((self.m, self.m), matvec=lambda w: rho * w, dtype=np.float64)
        v, _ = minres(S, rhs, rtol=1e-14, maxiter=300, M=P)
        v = np.asarray(projector.solve(J @ (J.T @ v))).reshape(-1)  # minimum norm along redundant rows
        u = solve(b + J.T @ v)
        return u, v

    def solve_linear(self, rhs):
        if self._kkt is None:
            self._factorize()
        r = rhs.detach().cpu().double().numpy()
        gx, gl = r[: self.n], r[self.n:]
        u, v = self._solve_once(gx, gl)
        scale = max(float(np.abs(r).max()), 1e-300)
        for _ in range(3):  # iterative refinement on the x rows (the multiplier rows may be inconsistent)
            ax, al = self._apply(u, v)
            res_x, res_l = gx - ax, gl - al
            if float(np.abs(res_x).max(initial=0.0)) <= 1e-15 * scale:
                break
            du, dv = self._solve_once(res_x, res_l)
            u, v = u + du, v + dv
        return torch.from_numpy(np.concatenate([u, v])).to(rhs.dtype)


def _as_space(F, n_vertices=None):
    """``F`` itself if it is a :class:`nric.ShapeSpace`, else the space of a topology or faces."""
    from ..space import ShapeSpace

    return F if isinstance(F, ShapeSpace) else ShapeSpace(_as_topology(F, n_vertices))


def pair_bending_weight(A, B, topo, bending_weight=None, bending_ratio=None):
    """The bending weight of the pair ``(A, B)`` (tensors ``(n_vertices, 3)``), by
    :func:`nric.regime.resolve_bending_weight`, the resolution :func:`nric.geodesic.interpolate` uses.

    Returns a float, or a 0-d float64 CPU tensor where the weight is a tensor: given as one, or depending on
    shapes or a ratio that require grad (the default outside the unit-size band and a weight from a bending
    ratio depend on A and B, and that dependence is part of the geodesic's derivative; the bounding box is
    piecewise smooth: where several vertices share an extreme coordinate, torch's ``amax`` splits the gradient
    among them).
    """
    from ..regime import resolve_bending_weight

    for value, name in ((bending_weight, "bending_weight"), (bending_ratio, "bending_ratio")):
        if value is not None:
            _energy_parameter(value, name)  # a number or a one-element float tensor (the sign: below)
    grad = torch.is_grad_enabled() and any(isinstance(t, torch.Tensor) and t.requires_grad
                                           for t in (A, B, bending_ratio))
    to64 = lambda t: t.to(device="cpu", dtype=torch.float64)  # noqa: E731
    if grad:
        weight, _ = resolve_bending_weight(to64(A), to64(B), topo.edges, bending_weight, bending_ratio)
    else:  # the arrays interpolate sees: the same float, bit for bit
        weight, _ = resolve_bending_weight(to64(A.detach()).numpy(), to64(B.detach()).numpy(), topo.edges,
                                           bending_weight, bending_ratio)
    return _energy_parameter(weight, "bending_weight")


def _geodesic_one(A, B, space, n_steps, energy_weights, start, solver_options, rho_ratio, spd_backend):
    dtype, device = A.dtype, A.device
    topo = space.topo
    to64 = lambda t: t.to(device="cpu", dtype=torch.float64)  # noqa: E731
    z_start = nric_map(to64(A), topo)
    z_end = nric_map(to64(B), topo)
    bending_weight, bending_ratio, mu, lam = energy_weights
    energy_weights = (pair_bending_weight(A, B, topo, bending_weight, bending_ratio), mu, lam)
    energy = _PathEnergy(topo, *energy_weights)
    problem = _GeodesicKKT(space, energy, n_steps, start, solver_options, rho_ratio, spd_backend)
    tensor_weights = tuple(w for w in energy_weights if isinstance(w, torch.Tensor))
    y = stationary_point(problem, (z_start, z_end, *tensor_weights))
    x, _ = problem.split(y)
    Z = torch.cat([z_start[None], problem.inner(x), z_end[None]])
    return Z.to(device=device, dtype=dtype), problem


def geodesic_path(A, B, F, n_steps: int, *, bending_weight=None, mu=1.0, lam=1.0, bending_ratio=None,
                  start="linear", rho_ratio: float = 1e4, spd_backend: str = "auto", return_info: bool = False,
                  **solver_options):
    """NRIC of the time-discrete geodesic from A to B, differentiable in A, B and the energy parameters.

    Parameters
    ----------
    A, B : (..., n_vertices, 3) float tensors
        End shapes (the same batch shape; one solve per batch item). Any dtype and device.
    F : (n_faces, 3) int array, Topology or ShapeSpace
        A :class:`nric.ShapeSpace` keeps the solver's set-up (ordering, symbolic analysis) for the next call.
    n_steps : int
        ``K >= 2`` segments.
    bending_weight, mu, lam : float or one-element tensor
        Shell energy parameters (NRIC.md §5); tensors that require grad get gradients. The default bending
        weight (``None``) is :func:`nric.interpolate`'s, resolved per pair by
        :func:`nric.regime.resolve_bending_weight`: the paper's 1e-3 for meshes of about unit size, scaled with
        the squared size otherwise (then it depends on A and B, and the gradient includes that dependence).
    bending_ratio : float or one-element tensor, optional
        The weight in scale-free form, ``bending_weight / mean_edge_length(A)^2`` (instead of
        ``bending_weight``; see :mod:`nric.regime`); differentiable in A and in a tensor ratio.
    start : {"linear", "half"} or (K + 1, 2 * n_edges) array
        Start path of the solver (or the path itself, e.g. a previous solution for a warm start).
    rho_ratio : float
        Weight of ``J^T J`` in the adjoint's stabilised matrix, relative to the ratio of mean diagonals.
    spd_backend : str
        :class:`nric.linalg.SPDSolver` backend of the adjoint factorisation.
    return_info : bool
        Also return the solver results (one :class:`nric.optim.SolverResult` per batch item).
    **solver_options
        Passed to :func:`nric.optim.kkt_newton` (defaults here: ``tol_constraint=1e-13``,
        ``tol_optimality=1e-11``, so that the implicit gradient is accurate).

    Returns
    -------
    Z : (..., K + 1, 2 * n_edges) tensor
        NRIC of every shape of the path; ``Z[..., 0, :]`` and ``Z[..., -1, :]`` are exactly ``nric_map(A)`` and
        ``nric_map(B)``. Same dtype and device as ``A``.
    info : list of SolverResult, only with ``return_info=True``

    Raises
    ------
    RuntimeError
        The solver did not converge, or its solution is not a strict local minimum (not differentiable).
    """
    if int(n_steps) != n_steps or n_steps < 2:
        raise ValueError(f"n_steps: expected an integer >= 2 (a path with inner shapes), got {n_steps!r}")
    for name, V in (("A", A), ("B", B)):
        if not isinstance(V, torch.Tensor) or not V.is_floating_point():
            got = type(V).__name__ if not isinstance(V, torch.Tensor) else f"dtype {V.dtype}"
            raise TypeError(f"{name}: expected a floating-point tensor of shape (..., n_vertices, 3), got {got}")
    if A.shape != B.shape or A.ndim < 2 or A.shape[-1] != 3:
        raise ValueError(f"A, B: expected equal shapes (..., n_vertices, 3), got {tuple(A.shape)} and "
                         f"{tuple(B.shape)}")
    space = _as_space(F, A.shape[-2])
    topo = space.topo
    if topo.n_vertices != A.shape[-2]:
        raise ValueError(f"A: expected {topo.n_vertices} vertices (from F), got {A.shape[-2]}")
    mu, lam = _energy_parameter(mu, "mu"), _energy_parameter(lam, "lam")
    # The bending weight is resolved per pair (it may depend on the pair's size) in _geodesic_one; the first
    # pair's resolution validates bending_weight and bending_ratio before any solve.
    weights = (bending_weight, bending_ratio, mu, lam)
    batch = A.shape[:-2]
    A_flat, B_flat = A.reshape(-1, *A.shape[-2:]), B.reshape(-1, *B.shape[-2:])
    paths, infos = [], []
    for k in range(A_flat.shape[0]):  # loop over pairs: one solve each
        Z, problem = _geodesic_one(A_flat[k], B_flat[k], space, int(n_steps), weights, start, solver_options,
                                   rho_ratio, spd_backend)
        paths.append(Z)
        infos.append(problem.result)
    Z = torch.stack(paths).reshape(*batch, int(n_steps) + 1, 2 * topo.n_edges)
    return (Z, infos) if return_info else Z


class GeodesicPath(nn.Module):
    """:func:`geodesic_path` as a module: ``forward(A, B)`` or ``forward(pair)`` with ``pair`` ``(..., 2, n_vertices, 3)``
    (for ``nn.Sequential``), returning ``(..., K + 1, 2 * n_edges)`` NRIC.

    Parameters
    ----------
    F : (n_faces, 3) int array or Topology
    n_steps : int
    bending_weight, mu, lam : float or tensor
        ``nn.Parameter`` values are registered as parameters and receive gradients. ``bending_weight=None``
        (default): resolved per pair as in :func:`geodesic_path` (:func:`nric.regime.resolve_bending_weight`).
    bending_ratio : float or tensor, optional
        Scale-free form of the bending weight (instead of ``bending_weight``).
    **options
        Further keyword arguments of :func:`geodesic_path`.
    """

    def __init__(self, F, n_steps: int, *, bending_weight=None, mu=1.0, lam=1.0, bending_ratio=None, **options):
        super().__init__()
        if int(n_steps) != n_steps or n_steps < 2:
            raise ValueError(f"n_steps: expected an integer >= 2 (a path with inner shapes), got {n_steps!r}")
        self.space = _as_space(F)  # the solver's set-up, kept for every forward
        self.topo = self.space.topo
        self.n_steps = int(n_steps)
        if bending_weight is not None and bending_ratio is not None:
            raise ValueError("GeodesicPath: give bending_weight or bending_ratio, not both "
                             f"(got bending_weight={bending_weight!r}, bending_ratio={bending_ratio!r})")
        self.bending_weight, self.mu, self.lam, self.bending_ratio = bending_weight, mu, lam, bending_ratio
        self.options = options
        self.last_info = None

    def forward(self, A, B=None):
        if B is None:
            if not isinstance(A, torch.Tensor) or A.ndim < 3 or A.shape[-3] != 2:
                raise ValueError(f"pair: expected a tensor of shape (..., 2, n_vertices, 3), got "
                                 f"{tuple(A.shape) if isinstance(A, torch.Tensor) else type(A).__name__}")
            A, B = A.select(-3, 0), A.select(-3, 1)
        Z, self.last_info = geodesic_path(A, B, self.space, self.n_steps, bending_weight=self.bending_weight,
                                          bending_ratio=self.bending_ratio, mu=self.mu, lam=self.lam,
                                          return_info=True, **self.options)
        return Z

    def extra_repr(self) -> str:
        return f"n_vertices={self.topo.n_vertices}, n_steps={self.n_steps}"
