"""Newton's method on the KKT system of an equality-constrained problem (SQP), with one SPD factorisation a step.

For ``min f(x)`` subject to ``c(x) = 0`` with Lagrangian ``L = f - lam . c`` each step solves

    [ H_L  -J^T ] [ dx   ]   [ -g ]
    [ J     0   ] [ lam+ ] = [ -c ]

exactly, without an indefinite factorisation. Adding ``rho J^T (J dx + c) = 0`` to the first row gives the SPD
matrix ``M = H_L + delta I + rho J^T J`` (SPD exactly when ``H_L + delta I`` is positive definite on the null
space of ``J`` and ``rho`` is large enough), and the multipliers solve the Schur system

    (J M^-1 J^T) lam+ = -c + J M^-1 (g + rho J^T c),

whose matrix has eigenvalues ``s / (1 + rho s)``, all close to ``1 / rho``: preconditioned CG converges in a
handful of iterations, each costing one pair of triangular solves with the factor of ``M``. A failed Cholesky
factorisation is the inertia test: ``delta`` grows until it succeeds (capped). Steps are globalised by an
``l1`` merit line search with one second-order correction against the Maratos effect.

References
----------
Golub, Greif. On solving block-structured indefinite linear systems. SIAM J. Sci. Comput. 24 (2003).
Nocedal, Wright. Numerical Optimization, 2nd ed., Ch. 18 (SQP, merit functions, second-order correction).
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import scipy.sparse as sp

from ..errors import ConvergenceWarning
from ..linalg import NotPositiveDefiniteError, SPDSolver
from .problem import SolverResult, SolverStats

__all__ = ["kkt_newton"]


def kkt_newton(
    problem,
    x0,
    lam0=None,
    *,
    tol_constraint: float = 1e-11,
    tol_optimality: float = 1e-9,
    max_iter: int = 100,
    rho_ratio: float = 1e3,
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
    lam = _least_squares_multipliers(J, g, spd) if (lam0 is None and m) else (
        np.zeros(m) if lam0 is None else np.array(lam0, dtype=np.float64))
    scale = max(1.0, float(np.abs(g).max(initial=0.0)))
    nu = 0.0  # l1 merit penalty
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

        HL = H - problem.constraint_hessian(x, lam) if m else H
        JtJ = (J.T @ J).tocsr() if m else None
        rho = _choose_rho(HL, JtJ, rho_ratio) if m else 0.0
        factor, shift = _factorize_with_shift(HL, JtJ, rho, shift, spd, stats, max_shift_tries)
        if factor is None:
            message = "KKT matrix could not be made positive definite on the constraint null space"
            break

        def kkt_solve(rhs_g, rhs_c, lam_start):
            return _solve_kkt(factor, J, rho, rhs_g, rhs_c, lam_start)

        dx, lam_new = kkt_solve(g, c, lam)
        # l1 merit: penalty above the multipliers' size makes dx a descent direction.
        c1 = float(np.abs(c).sum())
        nu = max(nu, 1.1 * float(np.abs(lam_new).max(initial=0.0)) + 1e-8)
        phi = f + nu * c1
        slope = float(g @ dx) - nu * c1
        if slope >= 0:  # roundoff near the solution: accept the Newton step as is
            slope = -abs(slope)

        alpha, accepted = 1.0, False
        x_try = x + dx
        f_try, c_try = _eval_trial(problem, x_try, m, stats)
        phi_try = f_try + nu * float(np.abs(c_try).sum())
        if phi_try <= phi + 1e-4 * slope:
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


def _choose_rho(HL, JtJ, ratio):
    dh = float(np.abs(HL.diagonal()).mean())
    dj = float(JtJ.diagonal().mean())
    if dj <= 0:
        return 0.0
    return ratio * max(dh, 1e-12) / dj


def _factorize_with_shift(HL, JtJ, rho, shift, spd, stats, max_tries):
    """Cholesky of ``HL + shift I + rho JtJ``; grow the shift on failure (inertia correction)."""
    n = HL.shape[0]
    base = HL + rho * JtJ if JtJ is not None else HL
    base = base.tocsr()
    eye = sp.identity(n, format="csr")
    diag_scale = max(float(np.abs(base.diagonal()).mean()), 1e-12)
    # Always try without a shift first; after a shifted step, restart the search from a reduced shift (as
    # interior point codes do) rather than from the smallest one.
    trial = 0.0
    for _ in range(max_tries):
        try:
            A = base + trial * eye if trial else base
            factor = spd.factorize(A)
            stats.max_shift = max(stats.max_shift, trial)
            return factor, trial
        except NotPositiveDefiniteError:
            if trial == 0.0:
                trial = max(1e-8 * diag_scale, shift / 3.0)
            else:
                trial *= 8.0
    return None, trial


def _solve_kkt(factor, J, rho, g, c, lam_start, rtol=1e-13, max_cg=200):
    """Exact KKT step via the SPD factor and CG on the multiplier Schur complement."""
    if J.shape[0] == 0:
        return -factor.solve(g), np.zeros(0)
    base = g + rho * (J.T @ c)
    Mb = factor.solve(base)
    r_target = -c + J @ Mb

    def S(v):
        return J @ factor.solve(J.T @ v)

    lam = np.array(lam_start, dtype=np.float64)
    r = r_target - S(lam)
    precond = rho if rho > 0 else 1.0
    z = precond * r
    p = z.copy()
    rz = float(r @ z)
    norm0 = max(float(np.linalg.norm(r_target)), 1e-300)
    for _ in range(max_cg):
        if np.linalg.norm(r) <= rtol * norm0:
            break
        Sp = S(p)
        pSp = float(p @ Sp)
        if pSp <= 0:
            break
        a = rz / pSp
        lam += a * p
        r -= a * Sp
        z = precond * r
        rz_new = float(r @ z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    dx = factor.solve(J.T @ lam - base)
    return dx, lam


def _least_squares_multipliers(J, g, spd):
    """``argmin |J^T lam - g|``: the multipliers that best explain the start gradient."""
    JJt = (J @ J.T).tocsr()
    d = max(float(JJt.diagonal().mean()), 1e-300)
    try:
        fac = SPDSolver(spd.backend).factorize(JJt + 1e-10 * d * sp.identity(JJt.shape[0], format="csr"))
    except NotPositiveDefiniteError:
        return np.zeros(J.shape[0])
    return fac.solve(J @ g)
