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
succeeds (capped). Along exactly redundant constraints (six per shape on closed surfaces) the multipliers
are held at their minimum-norm values, so the undetermined part cannot spoil the Hessian of the Lagrangian.
Steps are globalised by an ``l1`` merit line search with one second-order correction against the Maratos
effect, and accepted at rounding level when the predicted decrease is below what ``f`` can resolve.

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

from ..errors import ConvergenceWarning, NRICError, NRICInternalError
from ..linalg import NotPositiveDefiniteError, SPDSolver, csr_view, nested_dissection_order
from .newton import _VALUE_NOISE
from .problem import NUMERICAL_ERRORS, SolverResult, SolverStats

__all__ = ["kkt_newton", "analyse_kkt"]

# rho of M = H_L + rho J^T J relative to the ratio of the mean diagonals, for a direct factor of M: larger ones cost
# the factor accuracy (finger K = 4: 17 instead of 10 iterations when rho is kept 1e4 times larger). An iterative
# M^-1 (nric.time_multigrid) asks for its own (TimeMultigridSolver.rho_ratio).
DEFAULT_RHO_RATIO = 1e4
_MULTIPLIER_DAMPING = 1e-4  # relative to the mean diagonal of J J^T, see _MultiplierProjector
# Constraints from which the projector's J J^T gets a METIS ordering (CHOLMOD keeps the better of it and AMD):
# closed surfaces of 10242 / 5186 vertices at K = 4 / 8 (92k / 109k rows): 24 / 18 % fewer factor entries (38.5M
# -> 29.3M), each factorisation 1.57 -> 1.27 s, for 0.85 s of METIS once; the finger (open) gains nothing.
_PROJECTOR_ORDERING_ROWS = 50000
# A per-shape J_k J_k^T factor above this many bytes is let go after each solve of the block projector (the next
# solve analyses again, with the same ordering): not held through the Newton step's own factorisations.
_PROJECTOR_KEPT_BYTES = 0.1e9
_ROUNDING = 16 * np.finfo(np.float64).eps  # relative size of a predicted change that rounding can hide


def kkt_newton(
    problem,
    x0,
    lam0=None,
    *,
    tol_constraint: float = 1e-11,
    tol_optimality: float = 1e-8,
    max_iter: int = 100,
    max_factorizations: int | None = None,
    max_time: float | None = None,
    rho_ratio: float | None = None,
    max_shift_tries: int = 30,
    spd_backend: str = "auto",
    fallback: bool = True,
    callback=None,
    warn: bool = True,
    spd: SPDSolver | None = None,
    chord_steps: bool = True,
) -> SolverResult:
    """Solve ``min f(x) s.t. c(x) = 0`` by Newton steps on the KKT system (see the module docstring).

    Parameters
    ----------
    problem : object following :mod:`nric.optim.problem`
    x0 : (n,) float array
        Start; need not be feasible.
    lam0 : (m,) float array, or "least-squares", "zero" or "auto", optional
        Start multipliers. Default: the problem's ``start_multipliers`` attribute if it has one, else
        ``"least-squares"``, the estimate from ``grad f(x0)`` (exact at a KKT point). At an infeasible start that
        estimate fits a gradient far from stationarity, and the constraint curvature it weights can make
        ``H_L`` indefinite; from ``"zero"`` the first step is the SQP step with ``H_L = H_f``. ``"auto"``:
        least squares if the start is feasible (``max |c(x0)| <= 1e4 tol_constraint``), else zero. NRIC path
        problems choose ``"auto"`` (finger K = 4 from the linear blend: 6 iterations and factorisations instead
        of 8 and 11, three of them failed, and a shift; a converged path given as start stays converged).
    tol_constraint : float
        Stop once ``max |c| <= tol_constraint`` and ...
    tol_optimality : float
        ... ``max |grad L| <= tol_optimality * s`` with ``s = max(max |grad f(x0)|, |f(x0)| / max |x0|)``
        (relative, so the test means the same for any units of ``x`` and ``f``). Tolerances below what
        rounding lets the iteration resolve end in a stall at the precision floor, which is detected and
        reported (``success`` then says whether the floor is within 100 times the rounding level).
    max_iter, max_factorizations, max_time : int, int, float
        Caps on Newton iterations, factorisations (default ``10 * max_iter``) and wall-clock seconds.
    rho_ratio : float, optional
        ``rho`` (weight of ``J^T J``) relative to the ratio of the mean diagonals of ``H_L`` and ``J^T J``;
        default: the KKT solver's own (``spd.rho_ratio``), else 1e4 (:data:`DEFAULT_RHO_RATIO`).
    fallback : bool
        When the Newton iteration is stuck (no acceptable step after the recovery steps, or no progress for
        several iterations above the precision floor), continue from the best iterate with the augmented
        Lagrangian method (default); otherwise stop there with ``success=False``.
    callback : callable(iteration, x, info_dict), optional
    spd : SPDSolver, optional
        The factorisation of the KKT matrices to use (instead of a new one of ``spd_backend``): one prepared by
        :func:`analyse_kkt` for this problem's pattern keeps its ordering and symbolic analysis, so a solve
        with it skips them. Its factorisation counter restarts at 0. One solve at a time per solver.
    chord_steps : bool
        In the fast local regime, try a step with the previous iteration's factor before a new factorisation
        (kept only if it cuts both KKT residuals fivefold; ``stats.n_chord_steps`` counts them; default). False:
        every iteration factorises (a direct factor only: an iterative solver never reuses one).

    Returns
    -------
    SolverResult
        On failure ``x`` is the best iterate seen (smallest KKT error), and ``message`` says why it stopped; a
        numerical error mid-solve (:data:`nric.optim.problem.NUMERICAL_ERRORS`) ends it so too, with the
        statistics and history so far. Other exceptions of ``problem`` (``ZeroDivisionError``, ``IndexError``)
        are bugs and propagate; :class:`nric.errors.NRICInternalError` says that an invariant of the solver broke.
    """
    s = _KKTNewton(problem, x0, lam0, tol_constraint, tol_optimality, max_iter, max_factorizations, max_time,
                   rho_ratio, max_shift_tries, spd_backend, spd, callback, chord_steps)  # options and state
    s.run()
    if s.settle(fallback):
        return _hand_over(problem, s.x, s.lam, s.stuck, s.stats, s.spd, s.projector, s.t_start, tol_constraint,
                          tol_optimality * s.scale / max(s.optimality(), 1e-300),
                          max_iter, max_time, spd_backend, callback, warn, s.best, tol_optimality * s.scale)
    viol, opt, message = s.report()
    if not s.success and warn:
        warnings.warn(f"kkt_newton: {message} (max |c| = {viol:.2e}, max |grad L| = {opt:.2e})",
                      ConvergenceWarning, stacklevel=2)
    return SolverResult(x=s.x, fun=float(s.f), lam=s.lam if s.m else None, constraint_violation=viol,
                        optimality=opt, success=s.success, message=message, stats=s.stats)


_EPS = np.finfo(np.float64).eps
_STALL_WINDOW = 8  # iterations without progress (beyond rounding) before the iteration counts as stalled
_MAX_RECOVERY = 3  # larger shifts tried after a failed line search before other remedies
_FULL_ORDERING_SIZE = 20000  # unknowns from which METIS orders every unknown rather than groups of them
_TIME_GROUPED_SHAPES = 3  # free shapes up to which such a KKT matrix is ordered by one shape's graph (analyse_kkt)
_WATCHDOG = 4  # full Newton steps allowed before the merit must have fallen below the saved point
# Chord steps (_KKTNewton.chord_step): tried where the Newton step before cut the KKT residuals by _CHORD_TRY or
# more, taken (and followed by another) where the chord step itself cut them by _CHORD_KEEP or more.
_CHORD_TRY = 0.05
_CHORD_KEEP = 0.2


class _KKTNewton:
    """One :func:`kkt_newton` solve: its options and its mutable state (the iterate ``x, f, g, H, c, J, lam``,
    the l1 merit penalty ``nu``, the best iterate, the stall and watchdog state, how it ended), with the parts
    of an iteration as methods. :meth:`run` iterates; :func:`kkt_newton` reports (or hands over) the outcome."""

    def __init__(self, problem, x0, lam0, tol_constraint, tol_optimality, max_iter, max_factorizations, max_time,
                 rho_ratio, max_shift_tries, spd_backend, spd, callback, chord_steps=True):
        self.problem, self.callback = problem, callback
        self.chord_steps = bool(chord_steps)
        self.tol_constraint, self.tol_optimality = tol_constraint, tol_optimality
        self.max_iter, self.max_time = max_iter, max_time
        self.max_shift_tries = max_shift_tries
        self.x = np.array(x0, dtype=np.float64)
        self.stats = SolverStats()
        if spd is None:
            spd = SPDSolver(spd_backend)
        self.rho_ratio = float(rho_ratio) if rho_ratio is not None else float(getattr(spd, "rho_ratio",
                                                                                      DEFAULT_RHO_RATIO))
        spd.n_factorizations = 0  # this solve's count (a reused solver has counted earlier ones)
        if hasattr(spd, "n_krylov_iterations"):
            spd.n_krylov_iterations = 0  # an iterative KKT solver (nric.time_multigrid): this solve's count
        self.stats.spd_backend = spd.backend
        self.spd = spd
        self.m = problem.m
        self.t_start = time.perf_counter()
        self.max_factorizations = 10 * max_iter if max_factorizations is None else int(max_factorizations)
        self._start_point()
        self._start_multipliers(lam0)
        f, g, x = self.f, self.g, self.x
        scale = max(float(np.abs(g).max(initial=0.0)), abs(f) / max(float(np.abs(x).max(initial=0.0)), 1e-300))
        self.scale = scale if scale > 0 else 1.0
        self.noise = _Noise(self.m, self.c)
        self.system = None  # assembles H_L + shift I + rho J^T J
        self.memory = _ShiftMemory()
        self.nu = 0.0  # l1 merit penalty
        self.best = None
        self.merits = []  # merit function value at every iterate, for the stall test
        # watchdog state (see maybe_watch) and iterations before it may start again
        self.watch, self.watchdog_pause = None, 0
        self.stalled = False
        self.capped = False  # the factorisation cap ended an iteration
        self.success, self.message, self.stuck = False, f"no convergence within {max_iter} iterations", None
        self.viol = self.opt = None  # the KKT residuals of the current iterate
        self.errors = None  # their ratios to the tolerances, (constraints, optimality): <= 1 converged
        self.lam_new = None  # the multipliers of the step taken (of the last KKT solve, the restoration, ...)
        # (factor, J, rho, KKT errors before the last step, contraction asked of it) for a chord step
        self.chord = None
        self.last_step = None  # (factor, rho, attempt) of the last KKT solve of newton_attempts

    def _start_point(self):
        """``f, g, H, c, J`` at the start point (checked finite) and the multiplier projector for its ``J``."""
        problem, x, m = self.problem, self.x, self.m
        self.f, self.g, self.H = problem.objective(x, 2)
        self.stats.n_function_evaluations += 1
        self.stats.n_hessian_evaluations += 1
        if not np.isfinite(self.f):
            raise NRICError("kkt_newton: the objective is not finite at the start point x0")
        if m:
            c, J = problem.constraints(x, 1)
            if not np.all(np.isfinite(c)):
                raise NRICError("kkt_newton: the constraints are not finite at the start point x0")
            if not np.all(np.isfinite(J.data)):
                raise NRICError("kkt_newton: the constraint Jacobian is not finite at the start point x0")
        else:
            c, J = np.zeros(0), sp.csr_matrix((0, len(x)))
        self.c, self.J = c, J
        self.projector = _projector_for(self.spd, J) if m else None
        if m:
            self.projector.update(J)

    def _start_multipliers(self, lam0):
        """``lam`` from ``lam0`` (see :func:`kkt_newton`)."""
        m, c, J, g = self.m, self.c, self.J, self.g
        if lam0 is None:
            lam0 = getattr(self.problem, "start_multipliers", "least-squares")
        if isinstance(lam0, str):
            if lam0 not in ("least-squares", "zero", "auto"):
                raise NRICError(f"kkt_newton: lam0 must be an array of shape ({m},), 'least-squares', 'zero' or "
                                f"'auto', got {lam0!r}")
            if lam0 == "auto":
                lam0 = "least-squares" if float(np.abs(c).max(initial=0.0)) <= 1e4 * self.tol_constraint else "zero"
            self.lam = self.projector.least_squares(J, g) if (m and lam0 == "least-squares") else np.zeros(m)
        else:
            self.lam = np.array(lam0, dtype=np.float64)
            if self.lam.shape != (m,):
                raise NRICError(f"kkt_newton: lam0 must have shape (m,) = ({m},), got {np.shape(lam0)}")

    def kkt_errors(self, viol, opt):
        """``(max |c|, max |grad L|)`` relative to their tolerances."""
        return viol / self.tol_constraint, opt / (self.tol_optimality * self.scale)

    def factorizations(self):  # of the KKT matrix: what the cap limits and the result reports
        return self.spd.n_factorizations

    def optimality(self):
        """``max |grad L|`` at the current iterate (with constraints)."""
        return float(np.abs(self.g - self.J.T @ self.lam).max(initial=0.0))

    def restore_best(self):
        """Back to the best iterate seen."""
        _, self.x, self.f, self.g, self.c, self.J, self.lam, self.viol, self.opt = self.best

    def run(self):
        """The Newton iteration, until it converges, reaches a cap or stops (``success``, ``message``, ``stuck``)."""
        try:
            for it in range(self.max_iter + 1):
                if self.converged_or_stopped(it):
                    break
                self.stats.n_iterations += 1
                if self.iterate(it):
                    break
        except NUMERICAL_ERRORS as exc:
            # A numerical failure mid-solve (an overflow, a factorisation of non-finite values that escaped the
            # checks) ends the solve at its best iterate, with the statistics and history so far.
            if self.best is None:
                raise
            self.stuck, self.success = None, False
            self.message = (f"stopped at iteration {self.stats.n_iterations} by a numerical error "
                            f"({type(exc).__name__}: {exc})")
            self.restore_best()

    def converged_or_stopped(self, it):
        """Record iterate ``it`` (history, callback, best) and test it: True where the iteration ends there
        (converged, a cap, or stalled)."""
        m, stats, g, J, lam, c = self.m, self.stats, self.g, self.J, self.lam, self.c
        grad_L = g - J.T @ lam if m else g
        self.viol = viol = float(np.abs(c).max(initial=0.0))
        self.opt = opt = float(np.abs(grad_L).max(initial=0.0))
        stats.history.append({"iteration": it, "f": float(self.f), "violation": viol, "optimality": opt,
                              "time": time.perf_counter() - self.t_start})
        if self.callback is not None:
            self.callback(it, self.x, stats.history[-1])
        self.errors = self.kkt_errors(viol, opt)
        error = max(self.errors)
        if self.best is None or error < self.best[0]:
            self.best = (error, self.x, self.f, g, c, J, lam, viol, opt)
        if error <= 1.0:
            self.success, self.message = True, f"converged in {it} iterations"
            return True
        self.merits.append(self.f + self.nu * float(np.abs(c).sum()))
        if it == self.max_iter:
            return True
        if self.factorizations() >= self.max_factorizations:
            self.message = f"factorisation limit of {self.max_factorizations} reached after {it} iterations"
            return True
        if self.max_time is not None and time.perf_counter() - self.t_start > self.max_time:
            self.message = f"time limit of {self.max_time:g} s reached after {it} iterations"
            return True
        if self.watch is None and _stalled(self.merits, self.noise.merit(self.f, self.nu),
                                           [h["violation"] for h in stats.history],
                                           [h["optimality"] for h in stats.history]):
            self.stall_verdict(it)
            return True
        return False

    def stall_verdict(self, it):
        """The iteration stalled: converged if the best iterate is within 100 times the precision floor (then
        back to it), else stuck above the floor."""
        _, x_b, _, g_b, c_b, J_b, lam_b, viol_b, opt_b = self.best
        viol_floor, opt_floor = _precision_floor(self.problem, x_b, lam_b, g_b, c_b, J_b, self.m, self.stats)
        if viol_b <= max(self.tol_constraint, 100 * viol_floor) and opt_b <= max(self.tol_optimality * self.scale,
                                                                                 100 * opt_floor):
            self.success = True
            self.message = (f"converged to the precision floor in {it} iterations (max |c| = {viol_b:.2e}, "
                            f"max |grad L| = {opt_b:.2e}; rounding alone moves them by {viol_floor:.1e} and "
                            f"{opt_floor:.1e})")
            self.restore_best()
        else:
            self.stuck = (f"no progress for {_STALL_WINDOW} iterations above the precision floor "
                          f"(rounding level {viol_floor:.1e} for |c|, {opt_floor:.1e} for |grad L|)")
            self.stalled = True

    def iterate(self, it):
        """One Newton iteration from the current iterate: True where the solve stops there (``message`` or
        ``stuck`` says why)."""
        m = self.m
        if self.chord is not None:
            if self.chord_step():
                return False
        HC, Jm = self.prepare_system()
        accepted, newton, factor = self.newton_attempts(HC, Jm)
        accepted = self.maybe_watch(accepted, newton)
        by_newton = accepted is not None  # a step of the KKT solve (not of the restoration below)
        self.watchdog_pause = max(self.watchdog_pause - 1, 0)
        if accepted is None and m and self.viol > self.tol_constraint:
            accepted = _restoration_step(self.problem, self.x, self.f, self.c, self.J, self.projector, self.noise,
                                         self.nu, m, self.stats)
            if accepted is not None:
                self.lam_new = self.lam
        if accepted is None and self.capped:
            self.message = f"factorisation limit of {self.max_factorizations} reached after {it} iterations"
            return True
        if accepted is None:
            if factor is None:
                self.stuck = "the KKT matrix could not be made positive definite on the constraint null space"
            else:
                self.stuck = f"line search failed at iteration {it} (no decrease of the l1 merit function)"
            return True
        x_new, alpha = accepted
        # The factor of a full Newton step (the first attempt's, shifted or not) may serve a chord step from the
        # new point (chord_step decides); a direct factor only: the time multigrid's blocks are let go, as is
        # this step's constraint Hessian, before the new point's derivatives are made (the multigrid's fine
        # blocks and HC: 0.3 GB of the 5186-vertex limb's K = 16 peak).
        if (m and self.chord_steps and by_newton and alpha == 1.0 and self.watch is None and self.last_step is not None
                and self.last_step[2] == 0 and self.last_step[0] is factor and not hasattr(factor, "tol")):
            self.chord = (factor, self.J, self.last_step[1], self.errors, _CHORD_TRY)
        self.last_step = None
        del HC, factor
        state = _evaluate(self.problem, x_new, m, self.stats, self.projector)
        if self.watch is not None:
            judged = self.judge_watchdog(it, state, alpha)
            if judged is None:
                return True
            state, alpha = judged
        if not np.isfinite(state[1]):
            # The merit was finite there but the derivatives are not (_evaluate): no Newton step can be
            # taken from that point, so it is not taken (and the multiplier projector is never left with a
            # factor of an earlier Jacobian).
            self.stuck = f"the derivatives are not finite at the point accepted at iteration {it}"
            return True
        self.take(state, alpha)
        return False

    def prepare_system(self):
        """The Hessian of the constraint term at the current iterate and the augmented system for it (a new one
        and the KKT ordering where the pattern changed); ``(HC, Jm)``, None without constraints."""
        # The Hessian of L takes the multipliers of the last KKT solve as they are. Along exactly redundant
        # constraints (six per shape on closed surfaces) they are pinned to the minimum-norm values by the
        # solve's Tikhonov anchor; elsewhere, also along nearly redundant combinations, they are what the KKT
        # system determines. Projecting them to damped minimum-norm values instead made the Hessian
        # inexact there: finger K = 4 took 12 instead of 9 iterations, a 5186-vertex capsule 5 instead of 4.
        m, H = self.m, self.H
        HC = self.problem.constraint_hessian(self.x, self.lam) if m else None
        Jm = self.J if m else None
        if self.system is None or not self.system.matches(H, HC, Jm):
            self.system = _AugmentedSystem(H, HC, Jm, form_gram=not hasattr(self.spd, "factorize_parts"))
            if self.spd.ordering is None:
                analyse_kkt(self.problem, H, HC, Jm, self.spd, analyse=False)
        self.system.new_iterate(Jm)
        return HC, Jm

    def newton_attempts(self, HC, Jm):
        """The Newton step, then up to ``_MAX_RECOVERY`` more strongly shifted ones, each with the merit line
        search (none while the watchdog runs full steps): ``(accepted, newton, factor)`` with ``accepted`` the
        ``(x_new, alpha)`` found or None, ``newton`` ``(x + dx, lam+, merit slope)`` of the unshifted attempt or
        None, ``factor`` that of the last attempt (None where it failed). Raises ``nu`` as the multipliers ask."""
        m, x, f, g, c, J, lam = self.m, self.x, self.f, self.g, self.c, self.J, self.lam
        scale, projector, stats = self.scale, self.projector, self.stats
        accepted, newton = None, None
        for attempt in range(1 + _MAX_RECOVERY):
            # attempt 0: the Newton step; later attempts: a larger shift (shorter, more gradient-like steps,
            # as a shrinking trust region would give) after a failed line search.
            factor, shift, rho = _factorize_with_shift(self.system, self.H, HC, Jm, self.rho_ratio, self.memory,
                                                       self.spd, stats, self.max_shift_tries, escalate=attempt,
                                                       max_factorizations=self.max_factorizations)
            if factor is None:
                if self.factorizations() >= self.max_factorizations:
                    self.capped = True
                break
            rtol = min(1e-3, max(self.viol, self.opt / scale) ** 2.0) if m else 0.0
            try:
                dx, lam_new = _solve_kkt(factor, J, rho, g, c, lam, stats=stats, rtol=rtol,
                                         residual_floor=0.1 * self.tol_constraint,
                                         anchor=projector.project(J, lam) if m else None)
            except NotPositiveDefiniteError:
                # An iterative solver (nric.time_multigrid) met p^T M p <= 0: M is not positive definite
                # although its factorisation (of blocks) succeeded. That is a failed inertia test, as a
                # failed Cholesky is; the next attempt asks for a larger shift. (A direct factor never
                # raises here.)
                factor = None
                continue
            self.lam_new = lam_new
            self.last_step = (factor, rho, attempt)
            # l1 merit: penalty above the multipliers' size makes dx a descent direction.
            lam_size = float(np.abs(projector.project(J, lam_new)).max(initial=0.0)) if m else 0.0
            self.nu = nu = max(self.nu, 1.1 * lam_size + 1e-8)
            if attempt == 0:
                newton = (x + dx, lam_new, float(g @ dx) - nu * float(np.abs(c).sum()))
                if self.watch is not None:  # watchdog: full Newton steps, judged against the saved point later
                    accepted = (newton[0], 1.0)
                    break
            accepted = _line_search(self.problem, x, f, g, c, J, dx, nu, self.noise, m, stats, factor, rho)
            if accepted is not None:
                break
            if self.factorizations() >= self.max_factorizations:
                break
        return accepted, newton, factor

    def chord_step(self):
        """A chord step: the Newton step's KKT system solved with the factor of the previous step, at the
        current point's residuals. True where it was taken.

        Tried where the Newton step that made the factor cut both KKT residuals by ``_CHORD_TRY`` or more (see
        :func:`_contraction`), and after every chord step taken: the iteration is in Newton's fast local
        regime, and the KKT matrix barely moved along the step. A chord step contracts the residuals by about
        the distance from the factor's point to the solution, so in the endgame it gains nearly what a Newton
        step would, for a few solves with a factor at hand: no constraint Hessian, no assembly, no
        factorisation (plate121 K = 14: 3 factorisations instead of 5). The system is the previous one's
        throughout (``M`` and ``J`` of its point), with the current point's gradient of the Lagrangian and
        constraints on the right. The step is taken only if both KKT residuals at its end, evaluated exactly,
        are at most ``_CHORD_KEEP`` times the current ones (the convergence test does not change); otherwise
        the chord point is dropped and a Newton step follows from the current point.
        """
        factor, J_old, rho, errors_before, threshold = self.chord
        self.chord = None
        if not _contraction(self.errors, errors_before) <= threshold:
            return False
        m, x, g, c, J, lam, stats = self.m, self.x, self.g, self.c, self.J, self.lam, self.stats
        # _solve_kkt's right-hand side is g - J^T lam with its J: with the old J in the matrix, the current
        # gradient of the Lagrangian is put in as g - J^T lam + J_old^T lam.
        grad_L = g - J.T @ lam
        rtol = min(1e-3, max(self.viol, self.opt / self.scale) ** 2.0)
        dx, lam_new = _solve_kkt(factor, J_old, rho, grad_L + J_old.T @ lam, c, lam, stats=stats, rtol=rtol,
                                 residual_floor=0.1 * self.tol_constraint, anchor=self.projector.project(J, lam))
        current_projection = self.projector.factor  # of the current J: _evaluate replaces it
        state = _evaluate(self.problem, x + dx, m, stats, self.projector)
        if not np.isfinite(state[1]):
            self.projector.factor = current_projection
            return False
        if not _contraction(self.kkt_errors(*_kkt_residuals(state, m, lam_new)), self.errors) <= _CHORD_KEEP:
            # A weak chord step (seen: 0.7 of the error left, where Newton from the same point left 1e-3; or
            # the constraints down 16-fold and the optimality up, after which Newton took a step more) is not
            # taken: the Newton step from the current point is worth more than the evaluation saved.
            self.projector.factor = current_projection
            return False
        self.lam_new = lam_new
        self.take(state, 1.0)
        self.stats.n_chord_steps += 1
        # The next chord step with this factor: its contraction stays about this one's (the factor's point is
        # as far from the solution), so it is tried if this one was kept.
        self.chord = (factor, J_old, rho, self.errors, _CHORD_KEEP)
        return True

    def maybe_watch(self, accepted, newton):
        """Start the watchdog where the merit rejected or cut the Newton step (see below); the step to take."""
        if self.watch is None and self.m and self.watchdog_pause == 0 and newton is not None and (
                accepted is None or accepted[1] < 1.0):
            # The merit function rejected or cut the Newton step. Near a solution that is often the Maratos
            # effect (or a merit too coarse for the step), not a bad step: take it anyway and check within
            # _WATCHDOG steps that the merit has fallen below the saved point's; otherwise return there and
            # take the cut step (Chamberlain, Powell, Lemarechal, Pedersen 1982). Seen membrane-dominated:
            # step lengths of 2e-4 for 20 iterations, where full steps converge in four.
            f, c = self.f, self.c
            self.watch = {"state": (self.x, f, self.g, self.H, c, self.J, self.lam), "cut_step": accepted,
                          "lam_cut": self.lam_new, "nu": self.nu, "f0": f, "c1": float(np.abs(c).sum()),
                          "slope": newton[2], "left": _WATCHDOG, "residuals": (self.viol, self.opt)}
            accepted = (newton[0], 1.0)
            self.lam_new = newton[1]
        elif self.watch is not None and newton is not None and accepted is not None:
            self.lam_new = newton[1]
        return accepted

    def judge_watchdog(self, it, state, alpha):
        """While the watchdog runs: end it where the detour paid off, or after ``_WATCHDOG`` steps (or at a
        non-finite point) go back to the saved point and take the cut step. ``(state, alpha)`` of the point
        to take, or None where the solve is stuck."""
        watch, nu = self.watch, self.nu
        phi_new = state[1] + nu * float(np.abs(state[4]).sum()) if np.isfinite(state[1]) else np.inf
        phi_saved = watch["f0"] + nu * watch["c1"]
        if np.isfinite(phi_new):
            (v_new, o_new), (v_old, o_old) = _kkt_residuals(state, self.m, self.lam_new), watch["residuals"]
            improved = v_new <= v_old and o_new <= o_old
        else:
            improved = False
        if phi_new <= phi_saved + 1e-4 * watch["slope"] + self.noise.merit(watch["f0"], nu) or improved:
            self.watch = None  # the detour paid off: a lower merit, or both KKT residuals below the saved ones
        else:
            watch["left"] -= 1
            if watch["left"] <= 0 or not np.isfinite(phi_new):
                return self.watchdog_return(it)
        return state, alpha

    def watchdog_return(self, it):
        """Back to the watchdog's saved point, and the cut step (or a restoration step) from there: ``(state,
        alpha)``, or None where there is none (``stuck``)."""
        m, watch = self.m, self.watch
        self.x, self.f, self.g, self.H, self.c, self.J, self.lam = watch["state"]
        cut_step, self.lam_new = watch["cut_step"], watch["lam_cut"]
        # The merit penalty goes back with the point: raised by the rejected excursion's multipliers,
        # it held every later step to tiny lengths until the stall test gave up (the circle problem
        # from zero multipliers). Its merits stay in the stall window: dropping them measured 14 ->
        # 20 iterations on slivers of aspect 1e4.
        self.nu = watch["nu"]
        self.watch, self.watchdog_pause = None, _WATCHDOG
        if m:
            self.projector.update(self.J)
        if cut_step is None:
            saved_viol = float(np.abs(self.c).max(initial=0.0))
            cut_step = _restoration_step(self.problem, self.x, self.f, self.c, self.J, self.projector, self.noise,
                                         self.nu, m, self.stats) \
                if m and saved_viol > self.tol_constraint else None
            self.lam_new = self.lam
        if cut_step is None:
            self.stuck = f"line search failed at iteration {it} (no decrease of the l1 merit function)"
            return None
        x_new, alpha = cut_step
        return _evaluate(self.problem, x_new, m, self.stats, self.projector), alpha

    def take(self, state, alpha):
        """Move to the evaluated ``state`` reached with step length ``alpha``, with the better multipliers."""
        lam_old = self.lam
        self.x, self.f, self.g, self.H, self.c, self.J = state[:6]
        if self.m:
            # The multipliers of the full step are as valid an estimate as the damped ones; keep the better.
            g, J, lam_new = self.g, self.J, self.lam_new
            lam_damped = lam_old + alpha * (lam_new - lam_old)
            self.lam = min((lam_damped, lam_new), key=lambda v: float(np.abs(g - J.T @ v).max(initial=0.0)))

    def settle(self, fallback):
        """After :meth:`run`: back to the best iterate where the solve is stuck, or where it failed and the best
        iterate's KKT error is below the last one's. True where a stuck solve goes on with the augmented
        Lagrangian method (``fallback``)."""
        if self.stuck is not None:
            self.restore_best()
            self.message = self.stuck
            # A stall is where the augmented Lagrangian stalls too.
            return bool(fallback and self.m and not self.stalled)
        if not self.success and self.best[0] < max(float(np.abs(self.c).max(initial=0.0)) / self.tol_constraint,
                                                   self.optimality() / (self.tol_optimality * self.scale)):
            self.restore_best()
        return False

    def report(self):
        """``(max |c|, max |grad L|, message)`` of the outcome; the statistics' counters of the KKT solver."""
        viol = float(np.abs(self.c).max(initial=0.0))
        opt = self.optimality() if self.m else float(np.abs(self.g).max(initial=0.0))
        self.stats.n_factorizations = self.spd.n_factorizations
        self.stats.n_krylov_iterations = getattr(self.spd, "n_krylov_iterations", 0)
        message = self.message
        if not self.success:
            message = _with_diagnosis(self.problem, self.x, message)
        return viol, opt, message


def analyse_kkt(problem, H, HC, J, spd: SPDSolver, analyse: bool = True) -> SPDSolver:
    """Prepare ``spd`` for the KKT matrices ``M = H - HC + rho J^T J + shift I`` of ``problem``: the
    fill-reducing ordering and the expected pattern, as :func:`kkt_newton` makes them at its first iteration,
    and (``analyse``) the symbolic analysis. ``H``, ``HC``, ``J``: the structures (values do not matter;
    ``HC``, ``J`` None without constraints). Returns ``spd``."""
    if hasattr(spd, "analyse_problem"):
        # Per-shape blocks (nric.time_multigrid): the layout and one block's ordering, never the whole path's.
        return spd.analyse_problem(problem, H, HC, J)
    system = _AugmentedSystem(H, HC, J)
    # METIS on the quotient graph of the problem's groups (the length and angle of one edge in one shape) is
    # cheaper to compute; on the full graph it gives the factor with less fill, which pays from about 2e4
    # unknowns on (finger K = 8: 95 -> 65 s; plate121 K = 14: 0.88 -> 1.12 s).
    groups = getattr(problem, "dof_groups", None) if H.shape[0] < _FULL_ORDERING_SIZE else None
    per_shape = int(getattr(problem, "n_free", 0) or 0)
    n_shapes = H.shape[0] // per_shape if per_shape and H.shape[0] % per_shape == 0 else 0
    if H.shape[0] >= _FULL_ORDERING_SIZE and 2 <= n_shapes <= _TIME_GROUPED_SHAPES:
        # Few shapes: METIS on one shape's graph, each unknown with its copies in the other shapes (its
        # separators cut through every shape anyway). Finger K = 4 / 3: ordering 0.78 -> 0.15 s / 0.37 -> 0.14
        # s, factor entries 15.5M -> 16.8M / 7.3M -> 7.5M, numeric factorisation 0.246 -> 0.240 s / 0.083 ->
        # 0.085 s; the 2562-vertex sphere K = 4: 0.83 -> 0.23 s, 27.9M -> 28.5M, 0.593 -> 0.594 s. From 13
        # shapes on it fills more than it saves (plate4SD K = 14: 91.7M -> 122.5M, 3.7 -> 4.6 s a factorisation).
        groups = np.tile(np.arange(per_shape), n_shapes)
    pattern = system.pattern(H, HC, J)
    spd.ordering = nested_dissection_order(pattern, groups)
    spd.expect_pattern(pattern)
    if analyse:
        spd.analyse()
    return spd


def _contraction(errors, errors_before) -> float:
    """How much a step cut the KKT residuals (each relative to its tolerance): the largest ratio of a residual
    after to before, over those still above their tolerance (0 where none is), a residual below its tolerance
    before counting as at it. Both residuals must fall: the larger one alone can fall while the other grows."""
    return max((a / max(b, 1.0) for a, b in zip(errors, errors_before) if a > 1.0), default=0.0)


def _kkt_residuals(state, m, lam):
    """``(max |c|, max |grad L|)`` at an evaluated state, with the multipliers ``lam`` of the step to it."""
    x, f, g, H, c, J = state
    viol = float(np.abs(c).max(initial=0.0))
    if not m:
        return viol, float(np.abs(g).max(initial=0.0))
    return viol, float(np.abs(g - J.T @ lam).max(initial=0.0))


def _evaluate(problem, x, m, stats, projector):
    """``(x, f, g, H, c, J)`` at ``x``, updating the multiplier projector to the new ``J``; ``f = inf`` and the
    rest None where the objective, its gradient or the constraint Jacobian is not finite (such a point is
    inadmissible: rejected like a point of infinite objective)."""
    f, g, H = problem.objective(x, 2)
    stats.n_function_evaluations += 1
    stats.n_hessian_evaluations += 1
    if not np.isfinite(f) or not np.all(np.isfinite(g)):
        return x, np.inf, None, None, None, None
    if m:
        c, J = problem.constraints(x, 1)
        if not np.all(np.isfinite(J.data)):
            return x, np.inf, None, None, None, None
        projector.update(J)
    else:
        c, J = np.zeros(0), sp.csr_matrix((0, len(x)))
    return x, f, g, H, c, J


class _Noise:
    """Rounding levels of the merit function's parts: ``f`` relative, each ``c_i`` absolute."""

    def __init__(self, m, c0):
        self.c1 = 16 * _EPS * m * max(1.0, float(np.abs(c0).max(initial=0.0)))

    def merit(self, f, nu):
        return _VALUE_NOISE * abs(f) + nu * self.c1


def _stalled(merits, merit_noise, violations, optimalities, window=_STALL_WINDOW):
    """No decrease of the merit beyond rounding and no new best KKT residuals over the last ``window`` steps."""
    if len(merits) <= window:
        return False
    recent = merits[-window - 1:]
    if recent[0] - min(recent[1:]) > 10 * merit_noise:
        return False
    before_v, before_o = min(violations[:-window]), min(optimalities[:-window])
    return min(violations[-window:]) >= 0.5 * before_v and min(optimalities[-window:]) >= 0.5 * before_o


def _precision_floor(problem, x, lam, g, c, J, m, stats):
    """How much rounding the unknowns by a few ulps moves ``max |c|`` and ``max |grad L|``: the floor below
    which no iteration can push them."""
    rng = np.random.default_rng(0)
    x_near = x * (1 + 4 * _EPS * rng.choice([-1.0, 1.0], size=len(x)))
    _, g_near = problem.objective(x_near, 1)
    stats.n_function_evaluations += 1
    if not m:
        return 0.0, float(np.abs(g_near - g).max(initial=0.0))
    c_near, J_near = problem.constraints(x_near, 1)
    grad_floor = np.abs((g_near - J_near.T @ lam) - (g - J.T @ lam)).max(initial=0.0)
    return float(np.abs(c_near - c).max(initial=0.0)), float(grad_floor)


def _line_search(problem, x, f, g, c, J, dx, nu, noise, m, stats, factor, rho):
    """Backtracking on the l1 merit with one second-order correction; ``(x_new, alpha)`` or None.

    Acceptance allows the rounding level of the merit on top of the Armijo decrease: near a solution (and for
    near-isometric path steps) the predicted decrease can be far below what ``f`` and ``c`` resolve.
    """
    c1 = float(np.abs(c).sum())
    phi = f + nu * c1
    slope = float(g @ dx) - nu * c1
    if slope >= 0:  # roundoff near the solution: accept the Newton step as is
        slope = -abs(slope)
    slack = noise.merit(f, nu)

    def merit_at(x_try):
        f_try, c_try = _eval_trial(problem, x_try, m, stats)
        return f_try + nu * float(np.abs(c_try).sum()), f_try, c_try

    x_try = x + dx
    phi_try, f_try, c_try = merit_at(x_try)
    if phi_try <= phi + 1e-4 * slope + slack:
        return x_try, 1.0
    if m and np.isfinite(f_try):
        # Second-order correction: pull the trial point back onto the constraints with the same factor.
        try:
            dx_soc, _ = _solve_kkt(factor, J, rho, np.zeros_like(g), c_try, np.zeros(m), stats=stats)
        except NotPositiveDefiniteError:  # an iterative M^-1 met negative curvature: no correction, backtrack
            dx_soc = None
        if dx_soc is not None and merit_at(x_try + dx_soc)[0] <= phi + 1e-4 * slope + slack:
            return x_try + dx_soc, 1.0
    alpha = 1.0
    while alpha >= 1e-10:
        alpha *= 0.5
        x_try = x + alpha * dx
        if merit_at(x_try)[0] <= phi + 1e-4 * alpha * slope + slack:
            return x_try, alpha
    return None


def _restoration_step(problem, x, f, c, J, projector, noise, nu, m, stats):
    """A minimum-norm Gauss-Newton step towards ``c = 0`` when the Newton step found no decrease of the merit:
    accepted if it reduces ``sum |c|`` beyond rounding with a finite objective. ``(x_new, 1.0)`` or None."""
    dx = -(J.T @ projector.factor.solve(c))
    c1 = float(np.abs(c).sum())
    alpha = 1.0
    while alpha >= 1e-6:
        f_try, c_try = _eval_trial(problem, x + alpha * dx, m, stats)
        if np.isfinite(f_try) and float(np.abs(c_try).sum()) <= (1 - 1e-4 * alpha) * c1 - noise.c1:
            return x + alpha * dx, 1.0
        alpha *= 0.5
    return None


def _hand_over(problem, x, lam, reason, stats, spd, projector, t_start, tol_constraint, tol_optimality_rel,
               max_iter, max_time, spd_backend, callback, warn, best, opt_tol):
    """Continue a stuck KKT-Newton solve with the augmented Lagrangian method from its best iterate."""
    from .augmented_lagrangian import augmented_lagrangian

    left = None if max_time is None else max(max_time - (time.perf_counter() - t_start), 1.0)
    offset = len(stats.history)

    def relay(k, x_k, info):
        info = dict(info, iteration=offset + k)
        stats.history.append({key: info[key] for key in ("iteration", "f", "violation", "optimality", "time")})
        if callback is not None:
            callback(offset + k, x_k, info)

    al = augmented_lagrangian(problem, x, lam0=lam, mu0=1e3, tol_constraint=tol_constraint,
                              tol_optimality=min(max(tol_optimality_rel, 1e-12), 1.0), max_outer=max(max_iter, 10),
                              inner_max_iter=50, spd_backend=spd_backend, max_time=left, callback=relay,
                              warn=False)
    stats.n_iterations += al.stats.n_iterations
    stats.n_inner_iterations += al.stats.n_inner_iterations
    stats.n_factorizations = spd.n_factorizations + al.stats.n_factorizations
    stats.n_krylov_iterations = getattr(spd, "n_krylov_iterations", 0)
    message = f"KKT-Newton: {reason}; augmented Lagrangian from the best iterate: {al.message}"
    x_out, lam_out, viol, opt, fun = al.x, al.lam, al.constraint_violation, al.optimality, al.fun
    if not al.success and best[0] < max(viol / tol_constraint, opt / opt_tol):
        _, x_out, fun, g, c, J, lam_out, viol, opt = best
    if not al.success:
        message = _with_diagnosis(problem, x_out, message)
        if warn:
            warnings.warn(f"kkt_newton: {message} (max |c| = {viol:.2e}, max |grad L| = {opt:.2e})",
                          ConvergenceWarning, stacklevel=3)
    return SolverResult(x=x_out, fun=float(fun), lam=lam_out, constraint_violation=viol, optimality=opt,
                        success=al.success, message=message, stats=stats)


def _with_diagnosis(problem, x, message):
    """``message`` plus what the problem can say about ``x`` (e.g. degenerating shapes), if anything."""
    diagnose = getattr(problem, "diagnose", None)
    note = diagnose(x) if diagnose is not None else None
    return f"{message}; {note}" if note else message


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

    ``J^T J`` is formed once per iterate (:meth:`new_iterate`), not once per factorisation attempt. The
    pattern is the same every iteration in practice (the SPD backend re-analyses only if it changes), and
    scipy's compiled kernels make one assembly a few milliseconds.
    """

    def __init__(self, H, HC, J, form_gram: bool = True):
        self.n = H.shape[0]
        self._eye = sp.identity(self.n, format="csr")
        self.JtJ = None
        self.mean_gram_diagonal = 0.0
        # Without ``form_gram`` (a solver that forms its penalty per shape, TimeMultigridSolver.factorize_parts)
        # only the mean diagonal of J^T J is kept: the column sums of squares of J.
        self.form_gram = form_gram

    def matches(self, H, HC, J) -> bool:
        return H.shape[0] == self.n

    def new_iterate(self, J) -> None:
        if J is None:
            self.JtJ, self.mean_gram_diagonal = None, 0.0
        elif self.form_gram:
            self.JtJ = (J.T @ J).tocsr()
            self.mean_gram_diagonal = float(self.JtJ.diagonal().mean())
        else:
            J = sp.csr_matrix(J)
            if not J.has_canonical_format:
                J = J.copy()
                J.sum_duplicates()
            self.mean_gram_diagonal = float(np.square(J.data).sum() / max(J.shape[1], 1))

    def pattern(self, H, HC, J) -> sp.csr_matrix:
        """Structure of ``M`` (for the fill-reducing ordering)."""
        # Ones on every stored entry: values that happen to be zero (identical shapes in the half/half start,
        # say) must not thin the graph METIS orders, or later iterates pay for the fill it did not see.
        P = _ones(H) + self._eye
        if HC is not None:
            P = P + _ones(HC)
        if J is not None:
            ones_J = _ones(J)
            P = P + (ones_J.T @ ones_J)
        return P.tocsr()

    def choose_rho(self, H, HC, ratio) -> float:
        """``rho`` balancing the mean diagonals of ``H_L`` and ``J^T J``, times ``ratio``."""
        mean_j = self.mean_gram_diagonal
        if mean_j <= 0:
            return 0.0
        return ratio * self.mean_abs_diagonal(H, HC) / mean_j

    def assemble(self, H, HC, rho: float, shift: float) -> sp.csr_matrix:
        M = H - HC if HC is not None else H.copy()
        if self.JtJ is not None and rho:
            M = M + rho * self.JtJ
        if shift:
            M = M + shift * self._eye
        return M.tocsr()

    def mean_abs_diagonal(self, H, HC) -> float:
        dh = H.diagonal() - (HC.diagonal() if HC is not None else 0.0)
        return max(float(np.abs(dh).mean()), 1e-300)


def _ones(A) -> sp.csr_matrix:
    A = sp.csr_matrix(A)
    return sp.csr_matrix((np.ones(len(A.data)), A.indices, A.indptr), shape=A.shape)


class _ShiftMemory:
    """What the inertia correction needed last time: the growth of ``rho`` and the shift (reused so that the
    same failing factorisations are not repeated every iteration)."""

    def __init__(self):
        self.rho_factor = 1.0
        self.shift = 0.0  # of the last successful normal attempt
        self.current = 0.0  # of the last successful attempt this iteration (escalations start from it)


def _factorize_with_shift(system, H, HC, J, rho_ratio, memory, spd, stats, max_tries, escalate=0,
                          rho_growth=100.0, max_rho_factor=1e2, max_factorizations=None):
    """Cholesky of ``H_L + shift I + rho J^T J``; on failure grow ``rho``, then the shift.

    A failure with a modest ``rho`` often only means that ``rho J^T J`` does not yet outweigh negative
    curvature of ``H_L`` across nearly redundant constraint directions: a larger ``rho`` fixes that without
    biasing the step. One growth step (x100) is tried: where that fails, a further x100 failed as well in
    every case seen (finger K = 4, a twisted bar: two factorisations wasted per such iteration). Only if that
    is not enough is ``H_L`` shifted (inertia correction), starting from a third of the last shift that
    worked (as interior point codes do); while shifts are needed, ``rho`` is not grown again.
    ``escalate = k > 0`` asks for a
    shift at least ``10^k`` times the last one (after a failed line search). Returns ``(factor, shift, rho)``;
    ``factor`` is None if nothing worked within ``max_tries`` shifts.
    """
    diag = system.mean_abs_diagonal(H, HC)
    base = system.choose_rho(H, HC, rho_ratio) if J is not None else 0.0

    def attempt(rho_factor, shift):
        if max_factorizations is not None and spd.n_factorizations >= max_factorizations:
            return None  # the solve's cap: no more attempts
        try:
            if hasattr(spd, "factorize_parts"):
                # An iterative solver in time (nric.time_multigrid) reads the parts into its per-shape blocks (the
                # whole-path M is never formed) and builds its coarse operators from J and rho.
                factor = spd.factorize_parts(H, HC, J, base * rho_factor, shift)
            else:
                M = system.assemble(H, HC, base * rho_factor, shift)
                factor = spd.factorize(M, J, base * rho_factor) if getattr(spd, "wants_constraints", False) \
                    else spd.factorize(M)
        except NotPositiveDefiniteError:
            return None
        stats.max_shift = max(stats.max_shift, shift)
        memory.current = shift
        return factor, shift, base * rho_factor

    if escalate:
        trial, growth = max(memory.current, 1e-4 * diag) * 10.0 ** escalate, 10.0
    else:
        # No shift first (Ipopt's rule: the Newton step needs none near a solution, and a shift kept by
        # habit would slow convergence to linear), and rho one growth step below what worked last time: a
        # rho larger than needed costs accuracy (the finger: 17 instead of 10 iterations when kept at 1e4).
        rho_factor = max(memory.rho_factor / rho_growth, 1.0)
        while True:
            done = attempt(rho_factor, 0.0)
            if done is not None:
                memory.rho_factor, memory.shift = rho_factor, 0.0
                return done
            if J is None or rho_factor >= max_rho_factor or memory.shift > 0:
                break
            rho_factor = min(rho_factor * rho_growth, max_rho_factor)
        memory.rho_factor = rho_factor
        if memory.shift > 0:
            trial, growth = max(memory.shift / 3.0, 1e-7 * diag), 8.0
        else:
            trial, growth = 1e-4 * diag, 10.0  # its size is not known yet: start small, grow fast
    for _ in range(max_tries):
        if max_factorizations is not None and spd.n_factorizations >= max_factorizations:
            break
        done = attempt(memory.rho_factor, trial)
        if done is not None:
            if not escalate:
                memory.shift = trial
            return done
        trial *= growth
    return None, trial, base * memory.rho_factor


def _solve_kkt(factor, J, rho, g, c, lam, stats=None, rtol=0.0, max_iter=60, anchor=None, residual_floor=0.0):
    """Newton step on the KKT system from the factor of ``M = H_L + shift I + rho J^T J``.

    The first solve gives the stabilised step ``dx = -M^-1 (g - J^T lam + rho J^T c)``,
    ``lam+ = lam - rho (c + J dx)``: the KKT step with ``-(1/rho) I`` in the constraint block, exact up to a
    relative error ``1 / (rho s^2)`` along a constraint direction of singular value ``s``. Nearly redundant
    constraint directions (closed surfaces have six per shape, ``s`` near zero) converge slowly with that
    alone, so MINRES on the Schur complement ``J M^-1 J^T`` then refines ``lam+`` to relative residual
    ``rtol`` (inexact Newton: loose far from the solution, tight near it). MINRES, not CG: with redundant
    constraints the Schur complement is singular and the linearised constraints slightly inconsistent, where
    MINRES converges to the least-squares solution and CG would diverge.

    Along exactly redundant combinations (the null space of ``J^T``) the Schur system does not determine
    ``lam`` at all, and MINRES on an inconsistent right-hand side adds to that part of ``lam`` a multiple of
    the inconsistency that grows with the conditioning; carried from step to step it grows without bound (a
    torus: to 1e2 where the multipliers are 1e-2), and although ``J^T`` cannot see it at ``x``, the next
    ``J`` can. A Tikhonov term ``delta (lam - anchor)`` with ``delta`` far below every other eigenvalue
    (``1e-10 / rho``) pins that part to ``anchor`` (the minimum-norm multipliers) without touching the rest.
    """
    if rtol > 0 and hasattr(factor, "tol"):
        # An iterative M^-1 (nric.time_multigrid) solves to a tenth of the step's own tolerance: measured on the
        # finger and the plates to leave the Schur-MINRES iteration counts as with the exact factor (with a
        # floor at 1e-12, about where the true residual stops falling). Solves with rtol = 0 (the second-order
        # correction) keep the tolerance of the step before them.
        factor.tol = max(rtol / 10, 1e-12)
    if J.shape[0] == 0:
        return -factor.solve(g), np.zeros(0)
    base = g + rho * (J.T @ c)
    dx = -factor.solve(base - J.T @ lam)
    lam = lam - rho * (c + J @ dx)
    n_solves = 1
    if rtol > 0:
        from scipy.sparse.linalg import LinearOperator, minres

        m = J.shape[0]
        # dx is recomputed from lam with the factor, so the linearised stationarity residual is zero for any
        # lam; the Schur residual is exactly the linearised constraint residual J dx + c. Below
        # ``residual_floor`` (a tenth of the constraint tolerance) it cannot matter: MINRES stops when
        # |r| <= rtol |rho S| |lam| (scipy's test), so that level is reached with rtol = floor rho / |lam|.
        step_tol = getattr(factor, "tol", None)
        lam_norm = float(np.linalg.norm(lam))
        if residual_floor > 0 and lam_norm > 0:
            rtol = min(max(rtol, residual_floor * rho / lam_norm), 1e-3)
        if step_tol is not None:
            dx, lam, its = _schur_minres_tracked(factor, J, rho, base, c, lam, rtol, max_iter, anchor, step_tol)
            if stats is not None:
                stats.n_inner_iterations += 2 + its
            return dx, lam
        r_target = -c + J @ factor.solve(base)
        counter = [0]

        def count(_):
            counter[0] += 1

        delta = 1e-10 / rho if anchor is not None else 0.0
        if delta:
            r_target = r_target + delta * anchor
        S = LinearOperator((m, m), matvec=lambda v: J @ factor.solve(J.T @ v) + delta * v, dtype=np.float64)
        P = LinearOperator((m, m), matvec=lambda v: rho * v, dtype=np.float64)
        lam, _ = minres(S, r_target, x0=lam, rtol=rtol, maxiter=max_iter, M=P, callback=count)
        dx = factor.solve(J.T @ lam - base)
        n_solves += 2 + counter[0]
    if stats is not None:
        stats.n_inner_iterations += n_solves
    return dx, lam


def _schur_minres_tracked(factor, J, rho, base, c, lam, rtol, max_iter, anchor, step_tol):
    """The multiplier refinement of :func:`_solve_kkt` for an iterative ``M^-1`` (``factor.tol``: the step's
    tolerance ``step_tol``): ``(dx, lam, iterations)``.

    The same MINRES from the same start as there, with two PCG solves fewer per Newton step: the residual at
    the start comes from the one solve ``dx(lam) = M^-1 (J^T lam - base)`` (not from ``M^-1 base`` and the
    product at the start apart), and the final ``dx`` is not solved for again: every Schur product
    ``J M^-1 J^T v`` has ``M^-1 J^T v`` in hand, and the recurrence that combines the ``v`` into the multipliers'
    correction combines those into the step's (``dx`` is linear in ``lam``). The step's accuracy is the former
    one's (test_time_multigrid). PCG iterations of whole solves, one thread: plate4SD K = 14 102 -> 66 (5 Newton
    steps both, 16-18 -> 13.5-14 s), finger K = 8 108 -> 61, K = 16 162 -> 63 (5 -> 4 steps, 78.6 -> 48.7 s)."""
    delta = 1e-10 / rho if anchor is not None else 0.0
    dx = factor.solve(J.T @ lam - base)  # at the step's tolerance: it carries the step
    residual = -c - J @ dx
    if delta:
        residual = residual - delta * (lam - anchor)
    # The products need a tenth of the iteration's own (floored) tolerance, not of the step's: finger K = 8,
    # last step, 11 -> 9 PCG iterations a product.
    factor.tol = max(rtol / 10, step_tol)

    def product(v):
        u = factor.solve(J.T @ v)
        return J @ u + delta * v, u

    try:
        d_lam, d_dx, its = _minres_tracked(product, residual, lam, rho, rtol, max_iter)
    finally:
        factor.tol = step_tol
    return dx + d_dx, lam + d_lam, its


def _minres_tracked(product, b, x0, rho, rtol, max_iter):
    """MINRES for ``S d = b`` (``S`` symmetric, preconditioned by ``rho I``), the correction ``d`` to ``x0``:
    ``(d, d_u, iterations)``, where ``product(v)`` returns ``(S v, u(v))`` for a linear ``u`` and ``d_u`` is
    ``u(d)`` built along with ``d``.

    Paige and Saunders' recurrences and stopping tests as in :func:`scipy.sparse.linalg.minres` started from
    ``x0`` (its tests measure the iterate ``x0 + d``), so it stops where that would."""
    eps = np.finfo(np.float64).eps
    n = len(b)
    d, d_u = np.zeros(n), None
    r1 = b.copy()
    y = rho * r1
    beta1 = float(r1 @ y)
    if beta1 <= 0 or float(np.linalg.norm(b)) == 0:
        return d, 0.0, 0
    beta1 = np.sqrt(beta1)
    oldb, beta, dbar, epsln, phibar = 0.0, beta1, 0.0, 0.0, beta1
    tnorm2, gmax, gmin, cs, sn = 0.0, 0.0, np.finfo(np.float64).max, -1.0, 0.0
    w, w2 = np.zeros(n), np.zeros(n)
    wu = wu2 = 0.0
    r2 = r1
    istop, itn = 0, 0
    while itn < max_iter:  # MINRES iterations
        itn += 1
        v = (1.0 / beta) * y
        y, u = product(v)
        if itn >= 2:
            y = y - (beta / oldb) * r1
        alfa = float(v @ y)
        y = y - (alfa / beta) * r2
        r1, r2 = r2, y
        y = rho * r2
        oldb, beta = beta, float(r2 @ y)
        if beta < 0:
            raise NRICInternalError("MINRES: the Schur complement is not symmetric")
        beta = np.sqrt(beta)
        tnorm2 += alfa ** 2 + oldb ** 2 + beta ** 2
        if itn == 1 and beta / beta1 <= 10 * eps:
            istop = -1  # the Krylov space is exhausted: stop after this iteration
        oldeps = epsln
        delta = cs * dbar + sn * alfa
        gbar = sn * dbar - cs * alfa
        epsln = sn * beta
        dbar = -cs * beta
        root = float(np.hypot(gbar, dbar))
        gamma = max(float(np.hypot(gbar, beta)), eps)
        cs, sn = gbar / gamma, beta / gamma
        phi, phibar = cs * phibar, sn * phibar
        w1, w2 = w2, w
        w = (v - oldeps * w1 - delta * w2) / gamma
        wu1, wu2 = wu2, wu
        wu = (u - oldeps * wu1 - delta * wu2) / gamma
        d = d + phi * w
        d_u = phi * wu if d_u is None else d_u + phi * wu
        gmax, gmin = max(gmax, gamma), min(gmin, gamma)
        Anorm = np.sqrt(tnorm2)
        ynorm = float(np.linalg.norm(x0 + d))
        test1 = np.inf if ynorm == 0 or Anorm == 0 else phibar / (Anorm * ynorm)
        test2 = np.inf if Anorm == 0 else root / Anorm
        if istop == 0:
            if 1 + test2 <= 1 or test2 <= rtol:
                istop = 2
            if 1 + test1 <= 1 or test1 <= rtol:
                istop = 1
            if gmax / gmin >= 0.1 / eps or Anorm * ynorm * eps >= beta1:
                istop = 4
        if istop != 0:
            break
    return d, (0.0 if d_u is None else d_u), itn


class _MultiplierProjector:
    """Minimum-norm multipliers through one factorisation of ``J J^T + eps I`` per Jacobian.

    ``eps`` is ``_MULTIPLIER_DAMPING`` (1e-4) of the mean diagonal: it leaves the well-determined multipliers
    nearly unchanged and damps those of nearly redundant constraint combinations (closed surfaces: singular
    values around 1e-3 of the largest), whose large values would otherwise set the merit penalty and the
    Tikhonov anchor of the KKT solve. Used for the start multipliers, the anchor, the merit penalty and the
    restoration step.
    """

    def __init__(self, backend):
        self.spd = SPDSolver(backend)
        self.factor = None

    def update(self, J):
        JJt = (J @ J.T).tocsr()
        n = JJt.shape[0]
        if n >= _PROJECTOR_ORDERING_ROWS and (self.spd.ordering is None or len(self.spd.ordering) != n):
            self.spd.ordering = nested_dissection_order(JJt)  # once per size: the pattern is the solve's
        d = max(float(JJt.diagonal().mean()), 1e-300)
        self.factor = _factorize_damped(self.spd, JJt, _MULTIPLIER_DAMPING * d)

    def least_squares(self, J, g):
        """``argmin |J^T lam - g|`` of minimum norm."""
        return self.factor.solve(J @ g)

    def project(self, J, lam):
        """The minimum-norm multipliers with the same ``J^T lam``."""
        return self.factor.solve(J @ (J.T @ lam))



def _factorize_damped(spd, JJt, eps):
    """The factor of ``J J^T + eps I`` (``JJt`` csr)."""
    try:
        return spd.factorize(JJt + eps * sp.identity(JJt.shape[0], format="csr"))
    except NotPositiveDefiniteError as exc:
        # J is finite here (checked at the start point and in _evaluate), and the damping makes J J^T + eps I
        # positive definite. Never keep the factor of an earlier Jacobian: J J^T overflowing is a numerical
        # failure (it ends the solve at its best iterate), any other failure a broken invariant.
        if not np.all(np.isfinite(JJt.data)):
            raise
        raise NRICInternalError(f"kkt_newton: the damped J J^T of a finite constraint Jacobian is not positive "
                                f"definite ({exc})") from exc


def _projector_for(spd, J):
    """The multiplier projector for the solver ``spd``: per shape (:class:`_BlockMultiplierProjector`) with
    an iterative solver in time (its block layout, and ``J`` block diagonal), else the whole ``J J^T``."""
    layout = getattr(spd, "layout", None)
    if layout is not None and getattr(spd, "wants_constraints", False):
        nb, nf, mb = layout
        if J.shape == (nb * mb, nb * nf):
            return _BlockMultiplierProjector(spd.backend, nb, nf, mb)
    return _MultiplierProjector(spd.backend)


class _BlockMultiplierProjector(_MultiplierProjector):
    """:class:`_MultiplierProjector` for a ``J`` that is block diagonal (a path problem's: shape ``k``'s
    constraints involve shape ``k`` only), with the same damping (of the whole ``J J^T``'s mean diagonal).

    ``J J^T`` is block diagonal too: each solve factorises its blocks one after the other into one factor (all
    blocks share one pattern: one ordering and symbolic analysis), each block's solve right after its
    factorisation. So one shape's factor exists at a time, where the whole one would stay through the Newton
    step's own factorisations (5186-vertex limb K = 16: 0.47 GB, as much as 9 of the iterative solver's
    per-shape factors); the price is a factorisation of the blocks per solve instead of one per Jacobian (two
    solves per Newton step: the anchor and the merit penalty), measured at 0.7 s a pass on finger K = 32 against
    18 s a Newton step. Used with :class:`nric.time_multigrid.TimeMultigridSolver`, which serves the scales where
    that matters; the direct path keeps the whole factor (its results unchanged to the last bit).
    """

    def __init__(self, backend, n_blocks, block_columns, block_rows):
        super().__init__(backend)
        self.nb, self.nf, self.mb = int(n_blocks), int(block_columns), int(block_rows)
        self.blocks = None
        self.damping = 0.0

    def update(self, J):
        J = sp.csr_matrix(J)
        if not J.has_canonical_format:  # the blocks are views of J's arrays, marked canonical (csr_view)
            J = J.copy()
            J.sum_duplicates()
        nb, nf, mb = self.nb, self.nf, self.mb
        blocks = []
        for k in range(nb):  # loop over shapes (time): views of J's rows, columns shifted to the block
            a, b = J.indptr[k * mb], J.indptr[(k + 1) * mb]
            indices = J.indices[a:b] - k * nf
            if len(indices) and (indices.min() < 0 or indices.max() >= nf):
                raise NRICInternalError("kkt_newton: the constraint Jacobian of a path problem is not block diagonal")
            blocks.append(csr_view(J.data[a:b], indices, J.indptr[k * mb:(k + 1) * mb + 1] - a, (mb, nf)))
        if mb >= _PROJECTOR_ORDERING_ROWS and self.spd.ordering is None:
            self.spd.ordering = nested_dissection_order((blocks[0] @ blocks[0].T).tocsr())  # one block's pattern
        # diag(J J^T) holds the rows' sums of squares: its mean is that of the whole matrix, as in the parent
        d = max(float(np.square(J.data).sum()) / max(J.shape[0], 1), 1e-300)
        self.blocks, self.damping = blocks, _MULTIPLIER_DAMPING * d
        self.factor = self

    def solve(self, b):
        """``(J J^T + eps I)^-1 b``, block by block."""
        b = np.asarray(b, np.float64).reshape(self.nb, self.mb)
        out = np.empty_like(b)
        for k, Jk in enumerate(self.blocks):  # loop over shapes (time), one factor at a time
            out[k] = _factorize_damped(self.spd, (Jk @ Jk.T).tocsr(), self.damping).solve(b[k])
        if self.spd.factor_bytes() > _PROJECTOR_KEPT_BYTES:
            self.spd.release()  # not needed until the next solve, which analyses again (same ordering)
        return out.reshape(-1)
