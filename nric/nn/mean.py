"""A differentiable elastic mean: ``elastic_mean(inputs, F, weights) -> z`` with gradients in the inputs and weights.

The forward pass is the library's mean (:mod:`nric.mean`): on a :class:`nric.ShapeSpace`, the star problem
``min_x f(x) = sum_i w_i W[z_i, z(x)]`` over the free NRIC entries ``x`` of the one unknown shape, subject to
its integrability ``c(x) = G(z(x)) = 0``, solved by :func:`nric.optim.kkt_newton` (tight tolerances, so that the
implicit gradient is accurate). The inputs ``z_i`` (NRIC, or the NRIC of positions) and the weights enter ``f``
only; the constraints do not depend on them.

Backward: implicit differentiation of the KKT conditions ``grad_x L = 0``, ``c = 0`` of ``L = f - lam . c``,
exactly as for :func:`nric.nn.geodesic_path` (see :mod:`nric.nn.geodesic`): ``y = (x, lam)`` is a stationary
point of ``L(y; p)`` with ``p = (z_1 .. z_n, w, energy parameters)``, and a vector-Jacobian product is one solve
with the KKT matrix at the solution, ``A (u, v) = (x_bar, lam_bar)``, followed by ``p_bar = -d/dp (u . grad_x f)``.
The KKT linear algebra (stabilised Cholesky factor, MINRES on the Schur complement, minimum norm along the six
redundant constraints of a closed surface, iterative refinement) is the geodesic's, shared. The system is one
shape's size whatever the number of inputs. Double backward goes through :mod:`nric.nn.implicit`.

On meshes that are not simply connected (annuli, tori) this is the NRIC mean under vertex integrability, the
start of :meth:`nric.ShapeSpace.mean`'s refinement in positions, which is not differentiated here.

Everything runs on the CPU in float64 (scipy's sparse factorisations): inputs of other dtypes and devices are
copied there and the result copied back, differentiably.
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp
import torch
from torch import nn

from ..coords import nric_map
from ..errors import ConvergenceWarning
from ..linalg import SPDSolver
from ..path import free_indices
from .geodesic import _as_space, _energy_parameter, _GeodesicKKT, _PathEnergy
from .implicit import StationaryProblem, stationary_point

__all__ = ["elastic_mean", "ElasticMean"]


class _MeanKKT(StationaryProblem):
    """The KKT point ``y = (x, lam)`` of one mean; ``params = (Z_inputs (n, 2E), weights (n,), *tensor weights)``."""

    def __init__(self, space, energy: _PathEnergy, start, solver_options, rho_ratio, spd_backend):
        self.space = space
        self.topo = topo = space.topo
        self.energy = energy
        self.start = start
        self.solver_options = solver_options
        self.rho_ratio = rho_ratio
        self.spd_backend = spd_backend
        self.constraints_op = space.constraints()
        E = topo.n_edges
        free = free_indices(topo)
        slot = np.full(2 * E, len(free), np.int64)  # position of every z entry in [x, 0]
        slot[free] = np.arange(len(free))
        self._slot = torch.from_numpy(slot)
        self.n = len(free)
        self.m = self.constraints_op.n_constraints
        self.result = None
        self._kkt = None

    # The KKT linear algebra of the geodesic's adjoint, on this problem (it reads problem, result, lam, n, m,
    # rho_ratio and spd_backend only).
    _factorize = _GeodesicKKT._factorize
    _apply = _GeodesicKKT._apply
    _solve_once = _GeodesicKKT._solve_once
    solve_linear = _GeodesicKKT.solve_linear
    split = _GeodesicKKT.split

    # ------------------------------------------------------------------ torch side
    def shape(self, x):
        """``(2E,)`` the mean's NRIC from the unknowns (boundary angles 0), out of place."""
        return torch.cat([x, torch.zeros_like(x[:1])]).index_select(-1, self._slot)

    def _weights(self, params):
        it = iter(params[2:])
        return tuple(next(it) if isinstance(w, torch.Tensor) else w for w in self.energy.weights)

    def mean_energy(self, x, params):
        Z_inputs, w = params[0], params[1]
        z = self.shape(x)
        return (w * self.energy.value(Z_inputs, z[None].expand(len(Z_inputs), -1), self._weights(params))).sum()

    def objective(self, y, params):
        x, lam = self.split(y)
        return self.mean_energy(x, params) - (lam * self.constraints_op.values(self.shape(x)).reshape(-1)).sum()

    def gradient(self, y, params):
        # grad_y L = (grad f - J^T lam, -c), from the pieces (cheaper than differentiating L whole).
        x, lam = self.split(y)
        g_f = torch.func.grad(lambda x_: self.mean_energy(x_, params))(x)
        c, vjp = torch.func.vjp(lambda x_: self.constraints_op.values(self.shape(x_)).reshape(-1), x)
        (jt_lam,) = vjp(lam)
        return torch.cat([g_f - jt_lam, -c])

    # ------------------------------------------------------------------ numerics (float64, CPU)
    def solve_point(self, params):
        from ..mean import _start_nric, mean_problem

        Z = params[0].detach().cpu().double().numpy()
        w = params[1].detach().cpu().double().numpy()
        solver_energy = self.energy.solver_energy
        z0, _ = _start_nric(self.start, Z, w, solver_energy, self.topo)
        problem, x0 = mean_problem(self.space, Z, w, z0, bending_weight=solver_energy.bending_weight,
                                   mu=solver_energy.mu, lam=solver_energy.lam)
        options = {"tol_constraint": 1e-13, "tol_optimality": 1e-11, "max_iter": 100, "warn": False}
        options.update(self.solver_options)
        result = self.space.kkt_newton(problem, x0, **options)
        self.problem, self.result = problem, result
        # The multipliers of the backward: least squares for grad f = J^T lam at the solution (regularised normal
        # equations, minimum norm along redundant rows), as for the geodesic.
        _, g = problem.objective(result.x, 1)
        _, J = problem.constraints(result.x, 1)
        JJt = (J @ J.T).tocsr()
        eps = 1e-12 * max(float(JJt.diagonal().mean()), 1e-300)
        normal = SPDSolver(self.spd_backend).factorize(JJt + eps * sp.identity(self.m, format="csr"))
        lam = np.asarray(normal.solve(J @ g)).reshape(-1)
        optimality = float(np.abs(g - J.T @ lam).max(initial=0.0))
        self.lam, self.optimality = lam, optimality
        if not result.success:
            message = (f"elastic_mean: the KKT solver did not converge ({result.message}; max |c| = "
                       f"{result.constraint_violation:.2e}, max |grad L| = {optimality:.2e} with least-squares "
                       f"multipliers)")
            if result.constraint_violation > 1e-9:
                raise RuntimeError(message)
            if optimality > 1e-9 * max(1.0, float(np.abs(g).max(initial=0.0))):
                warnings.warn(message + "; the mean is feasible, its gradient may be inexact", ConvergenceWarning,
                              stacklevel=5)
        return torch.from_numpy(np.concatenate([result.x, lam]))


def _bending_weight(inputs, positions, topo, bending_weight, bending_ratio):
    """The mean's bending weight (:func:`nric.regime.resolve_shapes_bending_weight`, every input alike): a float,
    or a 0-d float64 CPU tensor where it is a tensor or depends on inputs that require grad."""
    from ..regime import _mean_of, resolve_shapes_bending_weight

    for value, name in ((bending_weight, "bending_weight"), (bending_ratio, "bending_ratio")):
        if value is not None:
            _energy_parameter(value, name)
    grad = torch.is_grad_enabled() and any(isinstance(t, torch.Tensor) and t.requires_grad
                                           for t in (inputs, bending_ratio))
    X = inputs.to(device="cpu", dtype=torch.float64)
    if not grad:
        X = X.detach()
    if positions:
        shapes = list(X) if grad else list(X.numpy())
        weight, _ = resolve_shapes_bending_weight(shapes, topo.edges, bending_weight, bending_ratio)
    elif bending_weight is not None:
        weight = bending_weight
    elif bending_ratio is not None:
        # The mean over the inputs of their mean edge length, as the positions' resolution takes it.
        E = topo.n_edges
        sizes = [Z[:E].mean() for Z in X]
        ratio = bending_ratio.reshape(()).to(torch.float64) if isinstance(bending_ratio, torch.Tensor) else bending_ratio
        weight = ratio * _mean_of(sizes) ** 2
    else:
        raise ValueError("elastic_mean: NRIC inputs carry no size for the default bending weight; give "
                         "bending_weight= or bending_ratio=")
    return _energy_parameter(weight, "bending_weight")


def _mean_one(X, w, positions, space, weights, start, solver_options, rho_ratio, spd_backend):
    topo = space.topo
    to64 = lambda t: t.to(device="cpu", dtype=torch.float64)  # noqa: E731
    Z = nric_map(to64(X), topo) if positions else to64(X)
    bending_weight, bending_ratio, mu, lam = weights
    energy_weights = (_bending_weight(X, positions, topo, bending_weight, bending_ratio), mu, lam)
    energy = _PathEnergy(topo, *energy_weights)
    problem = _MeanKKT(space, energy, start, solver_options, rho_ratio, spd_backend)
    tensor_weights = tuple(v for v in energy_weights if isinstance(v, torch.Tensor))
    y = stationary_point(problem, (Z, to64(w), *tensor_weights))
    x, _ = problem.split(y)
    return problem.shape(x).to(device=X.device, dtype=X.dtype), problem


def elastic_mean(inputs, F, weights=None, *, bending_weight=None, bending_ratio=None, mu=1.0, lam=1.0,
                 start="medoid", rho_ratio: float = 1e4, spd_backend: str = "auto", return_info: bool = False,
                 **solver_options):
    """NRIC of the elastic mean ``argmin_z sum_i w_i W[z_i, z]`` s.t. ``G(z) = 0``, differentiable in the inputs,
    the weights and the energy parameters.

    Parameters
    ----------
    inputs : (..., n_inputs, n_vertices, 3) or (..., n_inputs, 2 * n_edges) float tensor
        The inputs as positions or as NRIC (told apart by the last dimension: 3 against ``2 * n_edges``); one solve
        per batch item. Any dtype and device.
    F : (n_faces, 3) int array, Topology or ShapeSpace
        A :class:`nric.ShapeSpace` keeps the solver's set-up (ordering, symbolic analysis) for the next call.
    weights : (n_inputs,) or (..., n_inputs) float tensor or array, optional
        ``w_i >= 0``, used as given (default ``1 / n_inputs``); a tensor that requires grad gets gradients.
    bending_weight, mu, lam : float or one-element tensor
        Shell energy parameters. The default bending weight (``None``) is :meth:`nric.ShapeSpace.mean`'s
        (:func:`nric.regime.resolve_shapes_bending_weight`, every input alike), differentiated where it depends
        on the inputs; NRIC inputs carry no size, so they need ``bending_weight`` or ``bending_ratio``.
    bending_ratio : float or one-element tensor, optional
        The weight in scale-free form, relative to the inputs' mean edge length squared.
    start : {"average", "medoid"}
        Start of the solver (see :mod:`nric.mean`).
    rho_ratio, spd_backend
        As for :func:`nric.nn.geodesic_path` (the adjoint's stabilised matrix and factorisation backend).
    return_info : bool
        Also return the solver results (one :class:`nric.optim.SolverResult` per batch item).
    **solver_options
        Passed to :func:`nric.optim.kkt_newton` (defaults here: ``tol_constraint=1e-13``,
        ``tol_optimality=1e-11``).

    Returns
    -------
    z : (..., 2 * n_edges) tensor
        NRIC of the mean, in the dtype and device of ``inputs`` (decode it with :class:`nric.nn.NRICDecoder`).
    info : list of SolverResult, only with ``return_info=True``

    Raises
    ------
    RuntimeError
        The solver did not converge, or its solution is not a strict local minimum (not differentiable).
    """
    if not isinstance(inputs, torch.Tensor) or not inputs.is_floating_point():
        got = type(inputs).__name__ if not isinstance(inputs, torch.Tensor) else f"dtype {inputs.dtype}"
        raise TypeError(f"inputs: expected a floating-point tensor (..., n_inputs, n_vertices, 3) or (..., n_inputs, "
                        f"2 * n_edges), got {got}")
    space = _as_space(F)
    topo = space.topo
    if inputs.ndim >= 3 and inputs.shape[-1] == 3 and inputs.shape[-2] == topo.n_vertices:
        positions, item = True, 3
    elif inputs.ndim >= 2 and inputs.shape[-1] == 2 * topo.n_edges:
        positions, item = False, 2
    else:
        raise ValueError(f"inputs: expected (..., n_inputs, {topo.n_vertices}, 3) positions or (..., n_inputs, "
                         f"{2 * topo.n_edges}) NRIC (from F), got shape {tuple(inputs.shape)}")
    batch, n_inputs = inputs.shape[:inputs.ndim - item], inputs.shape[inputs.ndim - item]
    if n_inputs < 1:
        raise ValueError("inputs: expected at least one input, got none")
    if weights is None:
        w = torch.full((n_inputs,), 1.0 / n_inputs, dtype=torch.float64)
    else:
        w = weights if isinstance(weights, torch.Tensor) else torch.as_tensor(np.asarray(weights, np.float64))
        if w.shape[-1:] != (n_inputs,):
            raise ValueError(f"weights: expected shape (..., {n_inputs}), got {tuple(w.shape)}")
        wd = w.detach()
        if not bool(torch.isfinite(wd).all()) or bool((wd < 0).any()) or not bool((wd > 0).any(-1).all()):
            raise ValueError(f"weights: expected finite values >= 0, at least one > 0 per mean, got {wd.tolist()}")
    w = w.expand(*batch, n_inputs)
    mu, lam = _energy_parameter(mu, "mu"), _energy_parameter(lam, "lam")
    energy_weights = (bending_weight, bending_ratio, mu, lam)
    X_flat = inputs.reshape(-1, *inputs.shape[inputs.ndim - item:])
    w_flat = w.reshape(-1, n_inputs)
    means, infos = [], []
    for k in range(X_flat.shape[0]):  # loop over batch items: one solve each
        z, problem = _mean_one(X_flat[k], w_flat[k], positions, space, energy_weights, start, solver_options,
                               rho_ratio, spd_backend)
        means.append(z)
        infos.append(problem.result)
    z = torch.stack(means).reshape(*batch, 2 * topo.n_edges)
    return (z, infos) if return_info else z


class ElasticMean(nn.Module):
    """:func:`elastic_mean` as a module: ``forward(inputs, weights=None)`` returns ``(..., 2 * n_edges)`` NRIC.

    Parameters
    ----------
    F : (n_faces, 3) int array, Topology or ShapeSpace
    weights : tensor, optional
        Default weights of ``forward`` (an ``nn.Parameter`` is registered and receives gradients).
    **options
        Further keyword arguments of :func:`elastic_mean` (``bending_weight``, ``bending_ratio``, ``mu``, ``lam``,
        ``start``, solver options).
    """

    def __init__(self, F, weights=None, **options):
        super().__init__()
        self.space = _as_space(F)  # the solver's set-up, kept for every forward
        self.topo = self.space.topo
        self.weights = weights
        self.options = options
        self.last_info = None

    def forward(self, inputs, weights=None):
        z, self.last_info = elastic_mean(inputs, self.space, self.weights if weights is None else weights,
                                         return_info=True, **self.options)
        return z

    def extra_repr(self) -> str:
        return f"n_vertices={self.topo.n_vertices}"
