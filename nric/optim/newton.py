"""Line-search Newton for unconstrained problems: GOAST's ``LineSearchNewton`` with a capped shift loop.

Each iteration

1. shifts the Hessian: ``shift = 0`` if ``min diag H > -100 eps``, else ``-min diag H + shift_beta``; while the
   Cholesky factorisation of ``H + shift I`` fails, ``shift <- max(shift_increase * shift, shift_beta)``, at
   most ``max_shift_tries`` attempts (GOAST's loop has no cap and spins forever on a NaN Hessian);
2. takes the direction ``p = -(H + shift I)^-1 g``;
3. picks a step length by GOAST's Armijo search (:func:`armijo_step_length`) and stops when it returns 0.

It stops with success once ``|g|_2 < tol`` (relative to ``|g(x0)|_2`` if ``relative``). Fixed unknowns
(``mask``) get identity rows and columns in ``H`` and zero gradient entries, so they never move.

The objective is evaluated with ``order=1`` to test convergence and with ``order=2`` only when a step follows,
so the converged point costs no Hessian.

References
----------
Sassen, Heeren, Hildebrandt, Rumpf. Geometric optimization using nonlinear rotation-invariant coordinates.
CAGD 77 (2020) 101829 (GOAST's ``LineSearchNewton`` and ``StepsizeControl``).
Nocedal, Wright. Numerical Optimization, 2nd ed., Sec. 3.4 (Newton with Hessian modification).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import ConvergenceWarning, NRICError
from ..linalg import NotPositiveDefiniteError, SPDSolver
from .problem import NUMERICAL_ERRORS, SolverResult, SolverStats

__all__ = ["line_search_newton", "armijo_step_length"]

# GOAST's eps_red: a diagonal this close to zero counts as non-negative.
_DIAGONAL_SLACK = 100.0 * np.finfo(np.float64).eps
# Relative rounding error assumed for a computed objective value (a sum of many rounded terms).
_VALUE_NOISE = 32.0 * np.finfo(np.float64).eps


def _noise(f: float) -> float:
    return _VALUE_NOISE * max(abs(f), np.finfo(np.float64).tiny)


def line_search_newton(
    problem,
    x0,
    *,
    tol: float = 1e-8,
    max_iter: int = 300,
    mask=None,
    shift_beta: float = 1e-3,
    shift_increase: float = 10.0,
    max_shift_tries: int = 30,
    sigma: float = 0.1,
    step_max: float = 4.0,
    step_min: float = 1e-15,
    spd_backend: str = "auto",
    relative: bool = False,
    callback=None,
    warn: bool = True,
) -> SolverResult:
    """Minimise ``problem.objective`` by shifted Newton steps with an Armijo line search (module docstring).

    Constraints of ``problem`` (if any) are ignored.

    Parameters
    ----------
    problem : object following :mod:`nric.optim.problem`
        Only ``n`` and ``objective(x, order)`` are used.
    x0 : (n,) float array
        Start; the objective must be finite there.
    tol : float
        Stop once ``|grad f|_2 < tol`` (times ``|grad f(x0)|_2`` if ``relative``); masked entries excluded.
    max_iter : int
        Newton iterations at most.
    mask : (n,) bool array, optional
        ``True`` marks unknowns fixed at their ``x0`` values.
    shift_beta, shift_increase, max_shift_tries : float, float, int
        Hessian shift: the smallest nonzero shift, its growth factor after a failed factorisation, and the
        number of factorisation attempts per iteration before giving up.
    sigma, step_max, step_min : float
        Armijo constant and step-length bounds (:func:`armijo_step_length`).
    spd_backend : {"auto", "cholmod", "superlu"}
        See :class:`nric.linalg.SPDSolver`.
    relative : bool
        Measure ``tol`` relative to the start gradient's norm.
    callback : callable(iteration, x, info_dict), optional
        Called at the start and after every iteration; ``info_dict`` is the new entry of ``stats.history``.
    warn : bool
        Emit a :class:`nric.errors.ConvergenceWarning` when the solve fails.

    Returns
    -------
    SolverResult
        ``lam`` is None, ``constraint_violation`` 0, ``optimality`` the final ``max |grad f|`` (masked);
        ``stats.n_iterations`` counts the Newton iterations begun (GOAST's count: the last may have found no
        step), ``stats.n_factorizations`` every factorisation attempt, failed ones included,
        ``stats.max_shift`` the largest shift used.
    """
    x = _as_start(x0, problem.n, "line_search_newton")
    fixed = _as_mask(mask, problem.n, "line_search_newton")
    _check_newton_parameters("line_search_newton", tol=tol, max_iter=max_iter, shift_beta=shift_beta,
                             shift_increase=shift_increase, max_shift_tries=max_shift_tries, sigma=sigma,
                             step_max=step_max, step_min=step_min)
    stats = SolverStats()
    spd = SPDSolver(spd_backend)
    stats.spd_backend = spd.backend
    t_start = time.perf_counter()
    last = []  # the latest iterate and its gradient, what a numerical failure after it returns

    def record(iteration, x_now, info):
        info["time"] = time.perf_counter() - t_start
        stats.history.append(info)
        last[:] = [x_now, info]
        if callback is not None:
            callback(iteration, x_now, info)

    try:
        outcome = newton_minimize(
            problem.objective, x, tol=tol, relative=relative, max_iter=max_iter, fixed=fixed,
            shift_beta=shift_beta, shift_increase=shift_increase, max_shift_tries=max_shift_tries, sigma=sigma,
            step_max=step_max, step_min=step_min, spd=spd, stats=stats, on_iteration=record,
            caller="line_search_newton",
        )
    except NUMERICAL_ERRORS as exc:
        if not last:
            raise
        x_last, info = last
        k = int(info["iteration"])
        # The gradient itself is not kept (only its norm): its max-norm is at most the 2-norm reported.
        outcome = NewtonOutcome(x_last, info["f"], np.full(problem.n, np.nan), "numerical",
                                f"stopped at iteration {k + 1} by a numerical error ({type(exc).__name__}: {exc})",
                                k + 1)
    stats.n_iterations = outcome.n_iterations
    stats.n_factorizations = spd.n_factorizations
    success = outcome.reason == "converged"
    optimality = float(np.abs(outcome.g).max(initial=0.0)) if outcome.reason != "numerical" else \
        float(last[1]["gradient_norm"])
    if not success and warn:
        warnings.warn(f"line_search_newton: {outcome.message}", ConvergenceWarning, stacklevel=2)
    return SolverResult(x=outcome.x, fun=float(outcome.f), lam=None, constraint_violation=0.0,
                        optimality=optimality, success=success, message=outcome.message, stats=stats)


# --------------------------------------------------------------------------- the Newton loop (shared with AL)
@dataclass
class NewtonOutcome:
    """What :func:`newton_minimize` ends with.

    ``reason`` is one of ``"converged"``, ``"max_iter"``, ``"line_search"`` (no admissible step length),
    ``"shift"`` (the Hessian could not be made positive definite within ``max_shift_tries``), ``"numerical"``
    (:func:`line_search_newton` only: a numerical error ended the iteration, ``g`` is then unknown, NaN).
    ``g`` is the (masked) gradient at ``x``.
    """

    x: np.ndarray
    f: float
    g: np.ndarray
    reason: str
    message: str
    n_iterations: int


def newton_minimize(objective, x, *, tol, relative, max_iter, fixed, shift_beta, shift_increase,
                    max_shift_tries, sigma, step_max, step_min, spd, stats, on_iteration=None,
                    caller="line_search_newton") -> NewtonOutcome:
    """The iteration of :func:`line_search_newton` on a callable ``objective(x, order)``, inputs validated.

    ``spd`` (an :class:`nric.linalg.SPDSolver`) and ``stats`` are updated in place so that a caller running
    several solves (the augmented Lagrangian) keeps one ordering and one set of counters; ``stats`` gets
    function/Hessian evaluation counts and ``max_shift``, the caller books the iterations.
    """
    x = np.array(x, dtype=np.float64)
    free = None if fixed is None else (~fixed).astype(np.float64)

    def gradient_at(x_now):
        f_now, g_now = objective(x_now, 1)
        stats.n_function_evaluations += 1
        g_now = np.asarray(g_now, dtype=np.float64)
        return float(f_now), (g_now if free is None else g_now * free)

    def hessian_at(x_now):
        H_now = objective(x_now, 2)[2]
        stats.n_function_evaluations += 1
        stats.n_hessian_evaluations += 1
        return _masked_symmetric(sp.csr_matrix(H_now), fixed, free)

    def energy_along(x_now, direction):
        def energy(t):
            stats.n_function_evaluations += 1
            value = float(objective(x_now + t * direction, 0))
            return value if not np.isnan(value) else np.inf

        return energy

    f, g = gradient_at(x)
    if not np.isfinite(f):
        raise NRICError(f"{caller}: the objective is not finite at the start point x0 (got {f})")
    grad_norm = float(np.linalg.norm(g))
    threshold = tol * grad_norm if relative else tol
    if on_iteration is not None:
        on_iteration(0, x, {"iteration": 0, "f": f, "gradient_norm": grad_norm, "step": 0.0, "shift": 0.0})
    if grad_norm < threshold:
        return NewtonOutcome(x, f, g, "converged", f"converged in 0 iterations (|grad|_2 = {grad_norm:.2e})", 0)

    step = 1.0
    for k in range(1, max_iter + 1):
        H = hessian_at(x)
        factor, shift = _shifted_cholesky(H, shift_beta, shift_increase, max_shift_tries, spd)
        if factor is None:
            nonfinite = "; the Hessian has non-finite entries" if not np.all(np.isfinite(H.data)) else ""
            message = (f"the Hessian could not be made positive definite at iteration {k}: the Cholesky "
                       f"factorisation of H + shift I failed {max_shift_tries} times (last shift {shift:.3e})"
                       f"{nonfinite}")
            return NewtonOutcome(x, f, g, "shift", message, k)
        stats.max_shift = max(stats.max_shift, shift)
        direction = -factor.solve(g)
        if free is not None:
            direction *= free  # exact zeros already; this keeps roundoff off the fixed unknowns
        slope = float(g @ direction)
        step = armijo_step_length(energy_along(x, direction), f, slope, step, sigma=sigma,
                                  step_min=step_min, step_max=step_max)
        if step == 0.0 and abs(slope) <= _noise(f):
            # The predicted decrease is below the rounding error of f, so no energy comparison can confirm a
            # step; the Newton step is still right if it reduces the gradient (the floor of f is not the
            # floor of grad f). Seen in the augmented Lagrangian near convergence: mu |c|^2 below eps |f|.
            f_full, g_full = gradient_at(x + direction)
            if f_full <= f + _noise(f) and np.linalg.norm(g_full) < grad_norm:
                step = 1.0
        if step == 0.0:
            message = (f"line search failed at iteration {k}: no step length above step_min = {step_min:g} "
                       f"satisfies the Armijo condition (|grad|_2 = {grad_norm:.2e})")
            if on_iteration is not None:
                on_iteration(k, x, {"iteration": k, "f": f, "gradient_norm": grad_norm, "step": 0.0,
                                    "shift": shift})
            return NewtonOutcome(x, f, g, "line_search", message, k)
        x = x + step * direction
        f, g = gradient_at(x)
        grad_norm = float(np.linalg.norm(g))
        if on_iteration is not None:
            on_iteration(k, x, {"iteration": k, "f": f, "gradient_norm": grad_norm, "step": step, "shift": shift})
        if grad_norm < threshold:
            return NewtonOutcome(x, f, g, "converged",
                                 f"converged in {k} iterations (|grad|_2 = {grad_norm:.2e})", k)
    return NewtonOutcome(x, f, g, "max_iter",
                         f"no convergence within {max_iter} iterations (|grad|_2 = {grad_norm:.2e}, "
                         f"tolerance {threshold:.2e})", max_iter)


def _shifted_cholesky(H, beta, increase, max_tries, spd):
    """``(factor, shift)`` of ``H + shift I`` by GOAST's shift rule; ``(None, last shift)`` after ``max_tries``."""
    min_diagonal = float(H.diagonal().min(initial=np.inf))
    if min_diagonal > -_DIAGONAL_SLACK:
        shift = 0.0
    elif np.isfinite(min_diagonal):
        shift = -min_diagonal + beta
    else:  # NaN/-inf diagonal: no meaningful start, the cap ends it
        shift = beta
    identity = sp.identity(H.shape[0], format="csr")
    for _ in range(max_tries):
        try:
            return spd.factorize(H + shift * identity if shift else H), shift
        except NotPositiveDefiniteError:
            shift = max(increase * shift, beta)
    return None, shift


def _masked_symmetric(H, fixed, free):
    """Zero the rows and columns of the fixed unknowns and put 1 on their diagonal (GOAST's mask)."""
    if fixed is None:
        return H
    keep = sp.diags(free)
    return (keep @ H @ keep + sp.diags(fixed.astype(np.float64))).tocsr()


# --------------------------------------------------------------------------- step-length control
def armijo_step_length(energy, f0: float, slope: float, previous_step: float, *, sigma: float = 0.1,
                       step_min: float = 1e-15, step_max: float = 4.0) -> float:
    """GOAST's Armijo step-length control along a descent direction; 0 when none is found.

    With ``phi(t) = energy(t)`` (``+inf`` where inadmissible), ``phi(0) = f0`` and ``phi'(0) = slope``:

    1. start from ``t = clip(previous_step, step_min, step_max)``;
    2. replace it by the minimiser ``slope t^2 / (-2 (phi(t) - f0 - t slope))`` of the quadratic fit, clipped
       to ``step_max``, unless the fit is concave or its minimiser is below ``step_min``;
    3. if the Armijo ratio ``(phi(t) - f0) / (t slope) >= sigma`` and ``phi(t) <= f0``, double ``t`` while both
       hold and ``t <= step_max``, then halve once; otherwise halve until both hold or ``t <= step_min``.

    Parameters
    ----------
    energy : callable(float) -> float
        ``phi``; NaN counts as ``+inf``.
    f0, slope : float
        ``phi(0)`` and ``phi'(0)``; ``slope >= 0`` (not a descent direction) returns 0.
    previous_step : float
        The step length of the previous iteration (1 at the first).

    Returns
    -------
    float
        The step length, or 0 if it would be ``<= step_min``.
    """
    if not slope < 0:
        return 0.0

    def phi(t):
        value = float(energy(t))
        return np.inf if np.isnan(value) else value

    t = min(max(previous_step, step_min), step_max)
    f_t = phi(t)
    fitted = _quadratic_fit_minimiser(f0, f_t, slope, t)
    if fitted >= step_min:
        t = min(fitted, step_max)
        f_t = phi(t)

    def armijo_ratio(t_now, f_now):
        return (f_now - f0) / (t_now * slope)  # -inf for an inadmissible trial

    if armijo_ratio(t, f_t) >= sigma and f_t <= f0:
        while True:  # step too short: expand
            t *= 2.0
            f_t = phi(t)
            if not (armijo_ratio(t, f_t) >= sigma and f_t <= f0 and t <= step_max):
                break
        t *= 0.5
    else:
        while True:  # step too long: backtrack
            if t > step_min:
                t *= 0.5
            f_t = phi(t)
            if not ((armijo_ratio(t, f_t) < sigma or f_t > f0) and t > step_min):
                break
    return t if t > step_min else 0.0


def _quadratic_fit_minimiser(f0, f_t, slope, t):
    """Minimiser of the parabola through ``(0, f0)`` with slope ``slope`` and through ``(t, f_t)``.

    0 when the parabola is concave (GOAST's convention: the caller keeps its start); ``+inf`` when it is
    a line (the caller clips to ``step_max``).
    """
    denominator = -2.0 * (f_t - f0 - t * slope)
    if denominator > 0:
        return 0.0
    if denominator == 0:
        return np.inf
    return slope * t * t / denominator  # 0 when f_t = +inf


# --------------------------------------------------------------------------- validation (shared with AL)
def _as_start(x0, n, caller):
    x = np.array(x0, dtype=np.float64)
    if x.shape != (n,):
        raise NRICError(f"{caller}: x0 must have shape (n,) = ({n},), got {np.shape(x0)}")
    if not np.all(np.isfinite(x)):
        bad = np.flatnonzero(~np.isfinite(x))
        raise NRICError(f"{caller}: x0 must be finite, got {len(bad)} non-finite entries (first at index {bad[0]})")
    return x


def _as_mask(mask, n, caller):
    if mask is None:
        return None
    fixed = np.asarray(mask)
    if fixed.dtype != np.bool_:
        raise NRICError(f"{caller}: mask must be a bool array (True = fixed unknown), got dtype {fixed.dtype}")
    if fixed.shape != (n,):
        raise NRICError(f"{caller}: mask must have shape (n,) = ({n},), got {fixed.shape}")
    return fixed.copy() if fixed.any() else None


def _check_newton_parameters(caller, *, tol, max_iter, shift_beta, shift_increase, max_shift_tries, sigma,
                             step_max, step_min):
    checks = [
        ("tol", tol, tol > 0, "> 0"),
        ("max_iter", max_iter, max_iter >= 0, ">= 0"),
        ("shift_beta", shift_beta, shift_beta > 0, "> 0"),
        ("shift_increase", shift_increase, shift_increase > 1, "> 1"),
        ("max_shift_tries", max_shift_tries, max_shift_tries >= 1, ">= 1"),
        ("sigma", sigma, 0 < sigma < 1, "in (0, 1)"),
        ("step_min", step_min, 0 < step_min < step_max, f"in (0, step_max = {step_max})"),
    ]
    for name, value, ok, expected in checks:
        if not ok:
            raise NRICError(f"{caller}: {name} must be {expected}, got {value!r}")
