"""Newton's method on the KKT system of an equality-constrained problem (SQP), with one SPD factorisation a step.

For ``min f(x)`` subject to ``c(x) = 0`` with Lagrangian ``L = f - lam . c`` each step solves

    [ H_L  -J^T ] [ dx   ]   [ -g ]
    [ J     0   ] [ lam+ ] = [ -c ]

without an indefinite factorisation. Adding ``rho J^T (J dx + c) = 0`` to the first row gives the SPD matrix
``M = H_L + delta I + rho J^T J`` (SPD when ``H_L + delta I`` is positive definite on the null space of ``J``
and ``rho`` is large enough). One solve with its factor gives the stabilised step (the KKT step with
``-(1/rho) I`` in the constraint block); MINRES on the Schur system

    (J M^-1 J^T) lam+ = -c + J M^-1 (g + rho J^T c),

whose matrix has eigenvalues ``s / (1 + rho s)``, close to ``1 / rho`` except along nearly redundant
constraints, then refines the multipliers to a tolerance that tightens as the iterates converge (inexact
Newton). A failed Cholesky factorisation is the inertia test: ``rho``, then a shift ``delta``, grows until it
succeeds (capped). The Hessian of the Lagrangian uses minimum-norm, damped multipliers, so nearly redundant
constraints (six per shape on closed surfaces) cannot spoil it. Steps are globalised by an ``l1`` merit line
search with one second-order correction against the Maratos effect, and accepted at rounding level when the
predicted decrease is below what ``f`` can resolve.

References
----------
Golub, Greif. On solving block-structured indefinite linear systems. SIAM J. Sci. Comput. 24 (2003).
Wright. Superlinear convergence of a stabilized SQP method to a degenerate solution. COAP 11 (1998).
Nocedal, Wright. Numerical Optimization, 2nd ed., Ch. 18 (SQP, merit functions, second-order correction).
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import scipy.sparse as sp

from ..errors import ConvergenceWarning
from ..linalg import NotPositiveDefiniteError, SPDSolver, nested_dissection_order
from .problem import SolverResult, SolverStats

__all__ = ["kkt_newton"]

_MULTIPLIER_DAMPING = 1e-4  # relative to the mean diagonal of J J^T, see _MultiplierProjector
_ROUNDING = 16 * np.finfo(np.float64).eps  # relative size of a predicted change that rounding can hide


def kkt_newton(
    problem,
    x0,
    lam0=None,
    *,
    tol_constraint: float = 1e-11,
    tol_optimality: float = 1e-8,
    max_iter: int = 100,
    rho_ratio: float = 1e4,
    max_shift_tries: int = 30,
    spd_backend: str = "auto",
    callback=None,
    warn: bool = True,
) -> SolverResult:
    """Solve ``min f(x) s.t. c(x) = 0`` by Newton steps on the KKT system (see the module docstring).

    Parameters
    ----------
    problem : object following :mod:`nric.optim.problem`
    x0 : (n,) float array
        Start; need not be feasible.
    lam0 : (m,) float array, optional
        Start multipliers; default: least-squares estimate from ``grad f(x0)``.
    tol_constraint : float
        Stop once ``max |c| <= tol_constraint`` and ...
    tol_optimality : float
        ... ``max |grad L| <= tol_optimality * max(1, max |grad f(x0)|)``.
    rho_ratio : float
        ``rho`` (weight of ``J^T J``) relative to the ratio of the mean diagonals of ``H_L`` and ``J^T J``.
    callback : callable(iteration, x, info_dict), optional

    Returns
    -------
    SolverResult
    """
    x = np.array(x0, dtype=np.float64)
    stats = SolverStats()
    spd = SPDSolver(spd_backend)
    m = problem.m
    t_start = time.perf_counter()

    f, g, H = problem.objective(x, 2)
    stats.n_function_evaluations += 1
    stats.n_hessian_evaluations += 1
    if not np.isfinite(f):
        raise ValueError("kkt_newton: the objective is not finite at the start point x0")
    if m:
        c, J = problem.constraints(x, 1)
    else:
        c, J = np.zeros(0), sp.csr_matrix((0, len(x)))
    projector = _MultiplierProjector(spd.backend) if m else None
    if m:
        projector.update(J)
    lam = projector.least_squares(J, g) if (lam0 is None and m) else (
        np.zeros(m) if lam0 is None else np.array(lam0, dtype=np.float64))
    scale = max(1.0, float(np.abs(g).max(initial=0.0)))
    system = None  # assembles H_L + shift I + rho J^T J
    nu = 0.0  # l1 merit penalty
    n_rounding_steps = 0
    shift = 0.0
    success, message = False, f"no convergence within {max_iter} iterations"

    for it in range(max_iter + 1):
        grad_L = g - J.T @ lam if m else g
        viol = float(np.abs(c).max(initial=0.0))
        opt = float(np.abs(grad_L).max(initial=0.0))
        stats.history.append({"iteration": it, "f": float(f), "violation": viol, "optimality": opt,
                              "time": time.perf_counter() - t_start})
        if callback is not None:
            callback(it, x, stats.history[-1])
        if viol <= tol_constraint and opt <= tol_optimality * scale:
            success, message = True, f"converged in {it} iterations"
            break
        if it == max_iter:
            break
        stats.n_iterations += 1

        # Redundant constraints (closed surfaces have six per shape) leave part of lam undetermined; that part
        # does not change grad L but would change the Hessian of L, so the Hessian uses the minimum-norm lam.
        HC = problem.constraint_hessian(x, projector.project(J, lam)) if m else None
        Jm = J if m else None
        if system is None or not system.matches(H, HC, Jm):
            system = _AugmentedSystem(H, HC, Jm)
            if spd.ordering is None:
                spd.ordering = nested_dissection_order(system.pattern(H, HC, Jm),
                                                       getattr(problem, "dof_groups", None))
        rho = system.choose_rho(H, HC, Jm, rho_ratio) if m else 0.0
        factor, shift, rho = _factorize_with_shift(system, H, HC, Jm, rho, shift, spd, stats, max_shift_tries)
        if factor is None:
            message = "KKT matrix could not be made positive definite on the constraint null space"
            break

        def kkt_solve(rhs_g, rhs_c, lam_start, rtol=0.0):
            return _solve_kkt(factor, J, rho, rhs_g, rhs_c, lam_start, stats=stats, rtol=rtol)

        dx, lam_new = kkt_solve(g, c, lam, rtol=min(1e-3, max(viol, opt / scale) ** 2.0) if m else 0.0)
        # l1 merit: penalty above the multipliers' size makes dx a descent direction.
        c1 = float(np.abs(c).sum())
        lam_size = float(np.abs(projector.project(J, lam_new)).max(initial=0.0)) if m else 0.0
        nu = max(nu, 1.1 * lam_size + 1e-8)
        phi = f + nu * c1
        slope = float(g @ dx) - nu * c1
        at_rounding_level = abs(slope) <= _ROUNDING * max(abs(phi), np.finfo(float).tiny)
        if at_rounding_level:
            n_rounding_steps += 1
            if n_rounding_steps > 3:
                # Several Newton steps in a row predicted changes below the rounding error of f without
                # reaching the tolerances: the rest is noise in the evaluation of the gradient.
                success = viol <= tol_constraint
                message = (f"stopped at rounding level after {it} iterations (max |grad L| = {opt:.2e}, "
                           f"max |c| = {viol:.2e})")
                stats.n_iterations -= 1
                break
        else:
            n_rounding_steps = 0
        if slope >= 0:  # roundoff near the solution: accept the Newton step as is
            slope = -abs(slope)

        alpha, accepted = 1.0, False
        x_try = x + dx
        f_try, c_try = _eval_trial(problem, x_try, m, stats)
        phi_try = f_try + nu * float(np.abs(c_try).sum())
        if phi_try <= phi + 1e-4 * slope:
            accepted = True
        elif at_rounding_level and phi_try <= phi + 8 * _ROUNDING * abs(phi):
            # f cannot tell the step from no step; the Newton step is still right (it reduces the gradient).
            accepted = True
        elif m and np.isfinite(f_try):
            # Second-order correction: pull the trial point back onto the constraints with the same factor.
            dx_soc, _ = kkt_solve(np.zeros_like(g), c_try, np.zeros(m))
            x_soc = x_try + dx_soc
            f_soc, c_soc = _eval_trial(problem, x_soc, m, stats)
            if f_soc + nu * float(np.abs(c_soc).sum()) <= phi + 1e-4 * slope:
                x_try, f_try, c_try, accepted = x_soc, f_soc, c_soc, True
        while not accepted:
            alpha *= 0.5
            if alpha < 1e-12:
                break
            x_try = x + alpha * dx
            f_try, c_try = _eval_trial(problem, x_try, m, stats)
            accepted = f_try + nu * float(np.abs(c_try).sum()) <= phi + 1e-4 * alpha * slope
        if not accepted:
            message = f"line search failed at iteration {it} (no decrease of the l1 merit function)"
            break
        x = x_try
        lam = lam + alpha * (lam_new - lam)
        f, g, H = problem.objective(x, 2)
        stats.n_function_evaluations += 1
        stats.n_hessian_evaluations += 1
        if m:
            c, J = problem.constraints(x, 1)
            projector.update(J)

    viol = float(np.abs(c).max(initial=0.0))
    opt = float(np.abs(g - J.T @ lam).max(initial=0.0)) if m else float(np.abs(g).max(initial=0.0))
    stats.n_factorizations = spd.n_factorizations
    if not success and warn:
        warnings.warn(f"kkt_newton: {message} (max |c| = {viol:.2e}, max |grad L| = {opt:.2e})",
                      ConvergenceWarning, stacklevel=2)
    return SolverResult(x=x, fun=float(f), lam=lam if m else None, constraint_violation=viol,
                        optimality=opt, success=success, message=message, stats=stats)


def _eval_trial(problem, x, m, stats):
    stats.n_function_evaluations += 1
    f = problem.objective(x, 0)
    if not np.isfinite(f):
        return np.inf, np.zeros(m)
    c = problem.constraints(x, 0) if m else np.zeros(0)
    if not np.all(np.isfinite(c)):
        return np.inf, np.zeros(m)
    return float(f), c


class _AugmentedSystem:
    """``M = H - HC + rho J^T J + shift I`` from sparse products and sums.

    The pattern is the same every iteration in practice (the SPD backend re-analyses only if it changes), and
    scipy's compiled kernels make one assembly a few milliseconds.
    """

    def __init__(self, H, HC, J):
        self.n = H.shape[0]
        self._eye = sp.identity(self.n, format="csr")
        self._pattern = None

    def matches(self, H, HC, J) -> bool:
        return H.shape[0] == self.n

    def pattern(self, H, HC, J) -> sp.csr_matrix:
        """Structure of ``M`` (for the fill-reducing ordering)."""
        P = abs(H) + self._eye
        if HC is not None:
            P = P + abs(HC)
        if J is not None:
            absJ = abs(J)
            P = P + (absJ.T @ absJ)
        return P.tocsr()

    def choose_rho(self, H, HC, J, ratio) -> float:
        """``rho`` balancing the mean diagonals of ``H_L`` and ``J^T J``, times ``ratio``."""
        dj = np.asarray(J.multiply(J).sum(axis=0)).ravel()
        mean_j = float(dj.mean())
        if mean_j <= 0:
            return 0.0
        return ratio * self.mean_abs_diagonal(H, HC) / mean_j

    def assemble(self, H, HC, J, rho: float, shift: float) -> sp.csr_matrix:
        M = H - HC if HC is not None else H.copy()
        if J is not None and rho:
            M = M + rho * (J.T @ J)
        if shift:
            M = M + shift * self._eye
        return M.tocsr()

    def mean_abs_diagonal(self, H, HC) -> float:
        dh = H.diagonal() - (HC.diagonal() if HC is not None else 0.0)
        return max(float(np.abs(dh).mean()), 1e-12)


def _factorize_with_shift(system, H, HC, J, rho, shift, spd, stats, max_tries, rho_growth=(100.0, 100.0)):
    """Cholesky of ``H_L + shift I + rho J^T J``; on failure grow ``rho``, then the shift.

    A failure with a modest ``rho`` often only means that ``rho J^T J`` does not yet outweigh negative
    curvature of ``H_L`` across nearly redundant constraint directions: a larger ``rho`` fixes that without
    biasing the step. Only if that is not enough is ``H_L`` shifted (inertia correction). Returns
    ``(factor, shift, rho)``; ``factor`` is None if nothing worked.
    """
    diag_scale = system.mean_abs_diagonal(H, HC)
    attempts = [rho * g for g in np.cumprod((1.0,) + tuple(rho_growth))] if J is not None else [rho]
    rho_last = attempts[-1]
    for rho_try in attempts:
        try:
            factor = spd.factorize(system.assemble(H, HC, J, rho_try, 0.0))
            return factor, 0.0, rho_try
        except NotPositiveDefiniteError:
            pass
    # Restart the shift search from a reduced previous shift (as interior point codes do); a first shift
    # starts at 1e-4 of the mean diagonal and grows faster, since its size is not known yet.
    first = shift == 0.0
    trial = 1e-4 * diag_scale if first else max(1e-8 * diag_scale, shift / 3.0)
    for _ in range(max_tries):
        try:
            factor = spd.factorize(system.assemble(H, HC, J, rho_last, trial))
            stats.max_shift = max(stats.max_shift, trial)
            return factor, trial, rho_last
        except NotPositiveDefiniteError:
            trial *= 10.0 if first else 8.0
    return None, trial, rho_last


def _solve_kkt(factor, J, rho, g, c, lam, stats=None, rtol=0.0, max_iter=60):
    """Newton step on the KKT system from the factor of ``M = H_L + shift I + rho J^T J``.

    The first solve gives the stabilised step ``dx = -M^-1 (g - J^T lam + rho J^T c)``,
    ``lam+ = lam - rho (c + J dx)``: the KKT step with ``-(1/rho) I`` in the constraint block, exact up to a
    relative error ``1 / (rho s^2)`` along a constraint direction of singular value ``s``. Nearly redundant
    constraint directions (closed surfaces have six per shape, ``s`` near zero) converge slowly with that
    alone, so MINRES on the Schur complement ``J M^-1 J^T`` then refines ``lam+`` to relative residual
    ``rtol`` (inexact Newton: loose far from the solution, tight near it). MINRES, not CG: with redundant
    constraints the Schur complement is singular and the linearised constraints slightly inconsistent, where
    MINRES converges to the least-squares solution and CG would diverge.
    """
    if J.shape[0] == 0:
        return -factor.solve(g), np.zeros(0)
    base = g + rho * (J.T @ c)
    dx = -factor.solve(base - J.T @ lam)
    lam = lam - rho * (c + J @ dx)
    n_solves = 1
    if rtol > 0:
        from scipy.sparse.linalg import LinearOperator, minres

        m = J.shape[0]
        r_target = -c + J @ factor.solve(base)
        counter = [0]

        def count(_):
            counter[0] += 1

        S = LinearOperator((m, m), matvec=lambda v: J @ factor.solve(J.T @ v), dtype=np.float64)
        P = LinearOperator((m, m), matvec=lambda v: rho * v, dtype=np.float64)
        lam, _ = minres(S, r_target, x0=lam, rtol=rtol, maxiter=max_iter, M=P, callback=count)
        dx = factor.solve(J.T @ lam - base)
        n_solves += 2 + counter[0]
    if stats is not None:
        stats.n_inner_iterations += n_solves
    return dx, lam


class _MultiplierProjector:
    """Minimum-norm multipliers through one factorisation of ``J J^T + eps I`` per Jacobian.

    ``eps`` is ``_MULTIPLIER_DAMPING`` (1e-4) of the mean diagonal: it leaves the well-determined multipliers
    nearly unchanged (only the Hessian of L uses these) and damps those of nearly redundant constraint
    combinations (closed surfaces: singular values around 1e-3 of the largest), whose huge, erratic values
    would otherwise make the Hessian of the Lagrangian useless.
    """

    def __init__(self, backend):
        self.spd = SPDSolver(backend)
        self.factor = None

    def update(self, J):
        JJt = (J @ J.T).tocsr()
        d = max(float(JJt.diagonal().mean()), 1e-300)
        self.factor = self.spd.factorize(JJt + _MULTIPLIER_DAMPING * d * sp.identity(JJt.shape[0], format="csr"))

    def least_squares(self, J, g):
        """``argmin |J^T lam - g|`` of minimum norm."""
        return self.factor.solve(J @ g)

    def project(self, J, lam):
        """The minimum-norm multipliers with the same ``J^T lam``."""
        return self.factor.solve(J @ (J.T @ lam))
