"""The augmented Lagrangian method of the paper's reference code (GOAST's ``AugmentedLagrangeMethod``).

For ``min f(x)`` subject to ``c(x) = 0`` it minimises, for fixed multipliers ``lam`` and penalty ``mu``,

    L_A(x) = f(x) - lam . c(x) + mu / 2 |c(x)|^2          (+inf where f or c is not finite)

with gradient ``grad f - J^T lam + mu J^T c`` and exact Hessian
``Hess f + sum_r (-lam_r + mu c_r) Hess c_r + mu J^T J``, by :func:`nric.optim.newton.line_search_newton`
to ``|grad L_A|_2 < tau_k``. After each inner solve:

* if ``max |c| <= eta_k``: ``lam <- lam - mu c``, ``eta <- max(eta / mu^eta_exponent, tol_constraint)``,
  ``tau <- max(tau / mu, tol_optimality)``;
* otherwise, unless ``mu`` is already ``mu_max``: ``mu <- min(penalty_factor mu, mu_max)``,
  ``eta <- max(mu^-0.1, tol_constraint)``, ``tau <- max(1 / mu, tol_optimality)``;

starting from ``mu0``, ``eta0 = mu0^-0.1``, ``tau0 = 1 / mu0``. It stops once ``max |c| <= tol_constraint``
and ``max |grad L_A| <= tol_optimality`` (relative to ``max |grad L_A(x0)|`` with ``lam0, mu0`` when
``relative_stopping``), ``grad L_A`` taken with the ``lam`` and ``mu`` of the last inner solve.

Since ``grad L_A = grad f - J^T (lam - mu c)``, ``lam - mu c`` is the multiplier estimate of the Lagrangian
``f - lam . c``; that is the ``lam`` returned (after a converged solve it equals the last update).

References
----------
Nocedal, Wright. Numerical Optimization, 2nd ed., Alg. 17.4 (bound-constrained Lagrangian method).
Sassen, Heeren, Hildebrandt, Rumpf. Geometric optimization using nonlinear rotation-invariant coordinates.
CAGD 77 (2020) 101829 (the parameters of its geodesic solve).
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import scipy.sparse as sp

from ..errors import ConvergenceWarning, NRICError
from ..linalg import SPDSolver
from .newton import _as_mask, _as_start, newton_minimize
from .problem import NUMERICAL_ERRORS, SolverResult, SolverStats

__all__ = ["augmented_lagrangian"]

# GOAST's line-search Newton settings inside its augmented Lagrangian (the reference implementation (Sassen et al. 2020) Sec. 6).
# Subproblems in a row that leave x unchanged before the solve counts as stalled.
_STALL_OUTER = 5
_INNER = dict(shift_beta=1e-3, shift_increase=10.0, max_shift_tries=30, sigma=0.1, step_max=4.0, step_min=1e-15)


class _AugmentedLagrangianFunctional:
    """``L_A`` for the current ``lam`` and ``mu`` as an ``objective(x, order)`` callable."""

    def __init__(self, problem, lam, mu):
        self.problem = problem
        self.lam = lam
        self.mu = mu

    def __call__(self, x, order):
        problem, lam, mu = self.problem, self.lam, self.mu
        if order == 0:
            f = float(problem.objective(x, 0))
            if not np.isfinite(f):
                return np.inf
            c = np.asarray(problem.constraints(x, 0), dtype=np.float64)
            if not np.all(np.isfinite(c)):
                return np.inf
            return f - float(lam @ c) + 0.5 * mu * float(c @ c)
        if order == 1:
            f, g = problem.objective(x, 1)
        else:
            f, g, H = problem.objective(x, 2)
        c, J = problem.constraints(x, 1)
        c = np.asarray(c, dtype=np.float64)
        value = f - float(lam @ c) + 0.5 * mu * float(c @ c)
        if not np.isfinite(value):
            value = np.inf
        weights = mu * c - lam
        gradient = np.asarray(g, dtype=np.float64) + J.T @ weights
        if order == 1:
            return value, gradient
        J = sp.csr_matrix(J)
        hessian = sp.csr_matrix(H) + sp.csr_matrix(problem.constraint_hessian(x, weights)) + mu * (J.T @ J)
        return value, gradient, hessian.tocsr()


def augmented_lagrangian(
    problem,
    x0,
    lam0=None,
    *,
    mu0: float = 10.0,
    penalty_factor: float = 100.0,
    eta_exponent: float = 0.9,
    tol_constraint: float = 5e-10,
    tol_optimality: float = 5e-7,
    max_outer: int = 100,
    mu_max: float = 1e10,
    relative_stopping: bool = True,
    inner_max_iter: int = 300,
    mask=None,
    spd_backend: str = "auto",
    max_time: float | None = None,
    callback=None,
    warn: bool = True,
) -> SolverResult:
    """Solve ``min f(x) s.t. c(x) = 0`` by GOAST's augmented Lagrangian method (see the module docstring).

    Parameters
    ----------
    problem : object following :mod:`nric.optim.problem`
    x0 : (n,) float array
        Start; need not be feasible, but ``f`` and ``c`` must be finite there.
    lam0 : (m,) float array, optional
        Start multipliers of ``L = f - lam . c``; default 0 (GOAST's start; pass the previous ``lam`` to carry
        it over between solves as GOAST does).
    mu0, penalty_factor, mu_max : float
        Start penalty, its growth factor when a subproblem ends infeasible, and its ceiling.
    eta_exponent : float
        ``eta`` shrinks by ``mu^eta_exponent`` after each multiplier update.
    tol_constraint, tol_optimality : float
        Final tolerances ``eta*`` on ``max |c|`` and ``tau*`` on ``max |grad L_A|`` (relative if
        ``relative_stopping``); also the floors of ``eta_k`` and ``tau_k``.
    max_outer : int
        Outer iterations at most.
    inner_max_iter : int
        Newton iterations per subproblem at most.
    mask : (n,) bool array, optional
        ``True`` marks unknowns fixed at their ``x0`` values (GOAST's boundary mask); their entries of
        ``grad L_A`` are left out of every test.
    spd_backend : {"auto", "cvxopt", "cholespy", "superlu"}
    max_time : float, optional
        Wall-clock limit in seconds, checked before each subproblem.
    callback : callable(iteration, x, info_dict), optional
        Called at the start and after every outer iteration with the new entry of ``stats.history``.
    warn : bool
        Emit a :class:`nric.errors.ConvergenceWarning` when the solve fails.

    Returns
    -------
    SolverResult
        ``lam`` the multiplier estimate ``lam - mu c(x)`` (``L = f - lam . c``), ``optimality``
        ``max |grad f - J^T lam|`` = ``max |grad L_A|`` (absolute, masked); ``stats.n_iterations`` the outer
        iterations, ``stats.n_inner_iterations`` the Newton iterations of all subproblems,
        ``stats.n_factorizations`` their factorisation attempts, ``stats.history[k]`` holds ``mu``, ``eta``,
        ``tau``, the violation and the relative optimality after outer iteration ``k``.
    """
    caller = "augmented_lagrangian"
    x = _as_start(x0, problem.n, caller)
    fixed = _as_mask(mask, problem.n, caller)
    m = int(problem.m)
    lam = np.zeros(m) if lam0 is None else np.array(lam0, dtype=np.float64)
    if lam.shape != (m,):
        raise NRICError(f"{caller}: lam0 must have shape (m,) = ({m},), got {np.shape(lam0)}")
    _check_parameters(caller, mu0=mu0, penalty_factor=penalty_factor, eta_exponent=eta_exponent,
                      tol_constraint=tol_constraint, tol_optimality=tol_optimality, max_outer=max_outer,
                      mu_max=mu_max, inner_max_iter=inner_max_iter)
    stats = SolverStats()
    spd = SPDSolver(spd_backend)
    stats.spd_backend = spd.backend
    free = None if fixed is None else (~fixed).astype(np.float64)
    t_start = time.perf_counter()

    mu = float(mu0)
    eta = mu ** -0.1
    tau = 1.0 / mu
    functional = _AugmentedLagrangianFunctional(problem, lam, mu)

    if not np.isfinite(functional(x, 0)):
        raise NRICError(f"{caller}: the objective or the constraints are not finite at the start point x0")
    c = np.asarray(problem.constraints(x, 0), dtype=np.float64)
    _, grad_LA = functional(x, 1)
    stats.n_function_evaluations += 2
    if free is not None:
        grad_LA = grad_LA * free
    violation, lam_estimate = float(np.abs(c).max(initial=0.0)), lam - mu * c
    reference = float(np.abs(grad_LA).max(initial=0.0)) if relative_stopping else 1.0
    if not reference > 0:
        reference = 1.0  # x0 is already stationary: fall back to absolute stopping

    def record(iteration, inner_iterations):
        optimality = float(np.abs(grad_LA).max(initial=0.0))
        info = {"iteration": iteration, "f": float(problem.objective(x, 0)), "violation": violation,
                "optimality": optimality, "relative_optimality": optimality / reference, "mu": mu,
                "eta": eta, "tau": tau, "inner_iterations": inner_iterations,
                "time": time.perf_counter() - t_start}
        stats.n_function_evaluations += 1
        stats.history.append(info)
        if callback is not None:
            callback(iteration, x, info)
        return info

    def converged():
        return violation <= tol_constraint and float(np.abs(grad_LA).max(initial=0.0)) / reference <= tol_optimality

    info = record(0, 0)
    # What the last outer iteration ended with: a numerical failure in the next one returns to it.
    kept = (x, grad_LA, violation, lam_estimate, info)
    failed_inner = None
    stalled = 0  # consecutive outer iterations in which the inner solver could not move x
    k = 0
    try:
        while k < max_outer and not converged():
            if max_time is not None and time.perf_counter() - t_start > max_time:
                failed_inner = f"time limit of {max_time:g} s reached"
                break
            k += 1
            functional.lam, functional.mu = lam, mu
            inner = newton_minimize(functional, x, tol=tau, relative=False, max_iter=inner_max_iter, fixed=fixed,
                                    spd=spd, stats=stats, caller=caller, **_INNER)
            stats.n_inner_iterations += inner.n_iterations
            stalled = stalled + 1 if np.array_equal(inner.x, x) else 0
            # inner.g is the masked grad L_A at inner.x for this lam and mu: no re-evaluation needed.
            x, grad_LA = inner.x, inner.g
            c = np.asarray(problem.constraints(x, 0), dtype=np.float64)
            violation, lam_estimate = float(np.abs(c).max(initial=0.0)), lam - mu * c
            if inner.reason == "shift":
                failed_inner = inner.message
            elif violation <= eta:
                lam = lam_estimate
                eta = max(eta / mu ** eta_exponent, tol_constraint)
                tau = max(tau / mu, tol_optimality)
            elif mu != mu_max:
                mu = min(mu_max, penalty_factor * mu)
                eta = max(mu ** -0.1, tol_constraint)
                tau = max(1.0 / mu, tol_optimality)
            info = record(k, inner.n_iterations)
            kept = (x, grad_LA, violation, lam_estimate, info)
            if failed_inner is not None:
                break
            if stalled >= _STALL_OUTER and not converged():
                # x has not moved for several subproblems: the multiplier and penalty updates alone cannot reach
                # the tolerances, which are below what rounding lets the subproblems resolve.
                failed_inner = (f"stalled at the precision floor: x unchanged for {stalled} outer iterations "
                                f"(max |c| = {violation:.2e}, relative max |grad L_A| = "
                                f"{info['relative_optimality']:.2e})")
                break
    except NUMERICAL_ERRORS as exc:
        x, grad_LA, violation, lam_estimate, info = kept
        failed_inner = f"a numerical error ({type(exc).__name__}: {exc})"
        k = info["iteration"] + 1

    success = failed_inner is None and converged()
    if success:
        message = f"converged in {k} outer iterations ({stats.n_inner_iterations} Newton iterations)"
    elif failed_inner is not None and failed_inner.startswith(("stalled", "time limit")):
        message = failed_inner
    elif failed_inner is not None:
        message = f"subproblem of outer iteration {k} failed: {failed_inner}"
    else:
        message = (f"no convergence within {max_outer} outer iterations (max |c| = {violation:.2e}, "
                   f"relative max |grad L_A| = {info['relative_optimality']:.2e}, mu = {mu:.1e})")
    stats.n_iterations = k
    stats.n_factorizations = spd.n_factorizations
    if not success and warn:
        warnings.warn(f"{caller}: {message}", ConvergenceWarning, stacklevel=2)
    return SolverResult(x=x, fun=info["f"], lam=lam_estimate, constraint_violation=violation,
                        optimality=info["optimality"], success=success, message=message, stats=stats)


def _check_parameters(caller, *, mu0, penalty_factor, eta_exponent, tol_constraint, tol_optimality, max_outer,
                      mu_max, inner_max_iter):
    checks = [
        ("mu0", mu0, mu0 > 0, "> 0"),
        ("penalty_factor", penalty_factor, penalty_factor > 1, "> 1"),
        ("eta_exponent", eta_exponent, eta_exponent > 0, "> 0"),
        ("tol_constraint", tol_constraint, tol_constraint > 0, "> 0"),
        ("tol_optimality", tol_optimality, tol_optimality > 0, "> 0"),
        ("max_outer", max_outer, max_outer >= 0, ">= 0"),
        ("mu_max", mu_max, mu_max >= mu0, f">= mu0 = {mu0!r}"),
        ("inner_max_iter", inner_max_iter, inner_max_iter >= 1, ">= 1"),
    ]
    for name, value, ok, expected in checks:
        if not ok:
            raise NRICError(f"{caller}: {name} must be {expected}, got {value!r}")
