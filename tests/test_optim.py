"""Line-search Newton and the augmented Lagrangian method on toy problems built here (no meshes)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.sparse as sp

from nric.errors import ConvergenceWarning, NRICError
from nric.linalg import available_spd_backends
from nric.optim import kkt_newton
from nric.optim.augmented_lagrangian import _AugmentedLagrangianFunctional, augmented_lagrangian
from nric.optim.newton import armijo_step_length, line_search_newton


# --------------------------------------------------------------------------- toy problems
class Rosenbrock:
    """Chained Rosenbrock ``sum 100 (x_{i+1} - x_i^2)^2 + (1 - x_i)^2``: minimiser all ones, tridiagonal Hessian."""

    m = 0

    def __init__(self, n):
        self.n = n

    def objective(self, x, order):
        a, b = x[:-1], x[1:]
        r = b - a * a
        f = float(np.sum(100 * r * r + (1 - a) ** 2))
        if order == 0:
            return f
        g = np.zeros_like(x)
        g[:-1] += -400 * a * r - 2 * (1 - a)
        g[1:] += 200 * r
        if order == 1:
            return f, g
        d = np.zeros_like(x)
        d[:-1] += 1200 * a * a - 400 * b + 2
        d[1:] += 200
        H = sp.diags([-400 * a, d, -400 * a], [-1, 0, 1], format="csr")
        return f, g, H


def unit_norm_constraints(x, dim, order):
    """``|x_i|^2 - 1`` for the points ``x_i`` in R^dim of ``x``, and for ``order=1`` its Jacobian."""
    c = np.sum(x.reshape(-1, dim) ** 2, axis=1) - 1.0
    if order == 0:
        return c
    rows = np.repeat(np.arange(len(c)), dim)
    return c, sp.csr_matrix((2.0 * x, (rows, np.arange(len(x)))), shape=(len(c), len(x)))


def unit_norm_constraint_hessian(lam, dim):
    return sp.diags(np.repeat(2.0 * np.asarray(lam), dim), format="csr")


class CircleQuartic:
    """``1/2 x.Ax + b.x + 1/4 sum x^4`` with ``A`` tridiagonal SPD, subject to ``x_{2i}^2 + x_{2i+1}^2 = 1``."""

    def __init__(self, n_circles, seed=0):
        rng = np.random.default_rng(seed)
        self.n, self.m = 2 * n_circles, n_circles
        ones = np.ones(self.n)
        self.A = sp.diags([-ones[1:], 2.5 * ones, -ones[1:]], [-1, 0, 1], format="csr")
        self.b = 2.0 * rng.standard_normal(self.n)

    def start(self, scale=1.2):
        """Each pair along ``-b`` (near the minimiser), off the circles by ``scale``."""
        pairs = -self.b.reshape(-1, 2)
        return scale * (pairs / np.linalg.norm(pairs, axis=1, keepdims=True)).ravel()

    def objective(self, x, order):
        Ax = self.A @ x
        f = float(0.5 * x @ Ax + self.b @ x + 0.25 * np.sum(x ** 4))
        if order == 0:
            return f
        g = Ax + self.b + x ** 3
        if order == 1:
            return f, g
        return f, g, (self.A + sp.diags(3 * x ** 2)).tocsr()

    def constraints(self, x, order):
        return unit_norm_constraints(x, 2, order)

    def constraint_hessian(self, x, lam):
        return unit_norm_constraint_hessian(lam, 2)


class LogBarrier:
    """``sum x_i - log x_i``: minimiser all ones, ``+inf`` outside ``x > 0``; counts inadmissible evaluations."""

    m = 0

    def __init__(self, n):
        self.n = n
        self.n_infinite = 0

    def objective(self, x, order):
        if np.any(x <= 0):
            self.n_infinite += 1
            f = np.inf
        else:
            f = float(np.sum(x - np.log(x)))
        if order == 0:
            return f
        g = 1.0 - 1.0 / x
        if order == 1:
            return f, g
        return f, g, sp.diags(1.0 / x ** 2, format="csr")


class Quadratic:
    """``1/2 x.Ax`` for a given (possibly indefinite or NaN-polluted) dense ``A``."""

    m = 0

    def __init__(self, A):
        self.A = np.asarray(A, float)
        self.n = len(self.A)

    def objective(self, x, order):
        f = float(0.5 * x @ np.nan_to_num(self.A) @ x)
        if order == 0:
            return f
        g = np.nan_to_num(self.A) @ x
        if order == 1:
            return f, g
        return f, g, sp.csr_matrix(self.A)


class Reduced:
    """The free unknowns of ``problem`` with the fixed ones held at ``x_fixed``: what a mask should mean."""

    def __init__(self, problem, fixed, x_fixed):
        self.problem, self.free = problem, ~fixed
        self.x_fixed = np.array(x_fixed, float)
        self.n, self.m = int(self.free.sum()), problem.m

    def embed(self, y):
        x = self.x_fixed.copy()
        x[self.free] = y
        return x

    def objective(self, y, order):
        out = self.problem.objective(self.embed(y), order)
        if order == 0:
            return out
        if order == 1:
            return out[0], out[1][self.free]
        return out[0], out[1][self.free], out[2][self.free][:, self.free]

    def constraints(self, y, order):
        out = self.problem.constraints(self.embed(y), order)
        return out if order == 0 else (out[0], out[1][:, self.free])

    def constraint_hessian(self, y, lam):
        return self.problem.constraint_hessian(self.embed(y), lam)[self.free][:, self.free]


def rosenbrock_start(n):
    return np.tile([-1.2, 1.0], n // 2)


# --------------------------------------------------------------------------- line-search Newton
def test_lsn_converges_quadratically_to_the_rosenbrock_minimiser():
    problem = Rosenbrock(30)
    result = line_search_newton(problem, rosenbrock_start(30), tol=1e-10)
    assert result.success, result.message
    np.testing.assert_allclose(result.x, np.ones(30), rtol=0, atol=1e-10)
    assert result.optimality < 1e-10 and result.lam is None and result.constraint_violation == 0.0
    grad_norms = np.array([h["gradient_norm"] for h in result.stats.history])
    assert grad_norms[-1] < 1e-10 <= grad_norms[-2]
    # The far-from-solution phase needs shifts (Rosenbrock's Hessian is indefinite there).
    assert result.stats.max_shift > 0
    # Quadratic convergence: the last two steps square the gradient norm (up to a modest constant), with unit
    # step lengths.
    tail = grad_norms[-3:]
    assert tail[0] < 1e-2
    assert np.all(tail[1:] <= 1e3 * tail[:-1] ** 2)
    np.testing.assert_allclose([h["step"] for h in result.stats.history[-2:]], 1.0, atol=1e-3)


def test_lsn_stats_count_iterations_hessians_and_factorizations():
    problem = Rosenbrock(10)
    seen = []
    result = line_search_newton(problem, rosenbrock_start(10), callback=lambda k, x, info: seen.append(k))
    stats = result.stats
    assert result.success
    assert stats.n_iterations == len(stats.history) - 1 == seen[-1] and seen == list(range(len(seen)))
    assert stats.n_hessian_evaluations == stats.n_iterations  # converged point: gradient only
    # Every iteration factorises at least once; shifted ones more than once.
    assert stats.n_factorizations > stats.n_iterations
    assert stats.n_function_evaluations > stats.n_iterations
    assert result.nit == stats.n_iterations


def test_lsn_relative_tolerance_scales_with_the_start_gradient():
    problem = Rosenbrock(10)
    x0 = rosenbrock_start(10)
    g0 = np.linalg.norm(problem.objective(x0, 1)[1])
    result = line_search_newton(problem, x0, tol=1e-6, relative=True)
    assert result.success
    final = result.stats.history[-1]["gradient_norm"]
    assert final < 1e-6 * g0 <= result.stats.history[-2]["gradient_norm"]


def test_lsn_mask_fixes_unknowns_and_matches_the_reduced_problem():
    problem = Rosenbrock(12)
    x0 = rosenbrock_start(12) + 0.1
    fixed = np.zeros(12, bool)
    fixed[[0, 5, 11]] = True
    result = line_search_newton(problem, x0, mask=fixed, tol=1e-6)
    assert result.success, result.message
    assert np.array_equal(result.x[fixed], x0[fixed])
    g = problem.objective(result.x, 1)[1]
    assert np.linalg.norm(g[~fixed]) < 1e-6 and np.abs(g[fixed]).min() > 1e-3  # fixed unknowns are not free
    reduced = Reduced(problem, fixed, x0)
    reference = line_search_newton(reduced, x0[~fixed], tol=1e-6)
    assert reference.success
    np.testing.assert_allclose(result.x[~fixed], reference.x, rtol=0, atol=1e-12)
    assert result.stats.n_iterations == reference.stats.n_iterations


def test_lsn_shift_rule_follows_goast():
    # Negative diagonal entry: one shift -min diag + beta, which already succeeds.
    result = line_search_newton(Quadratic([[-1.0, 0.0], [0.0, 2.0]]), np.array([0.3, 0.4]), max_iter=1, warn=False)
    assert result.stats.n_factorizations == 1
    assert result.stats.max_shift == pytest.approx(1.0 + 1e-3, rel=1e-15)
    # Positive diagonal, eigenvalues -2 and 4: shifts 0, beta, 10 beta, ... until one exceeds 2.
    result = line_search_newton(Quadratic([[1.0, 3.0], [3.0, 1.0]]), np.array([0.3, 0.4]), max_iter=1, warn=False)
    expected = [0.0] + [1e-3 * 10.0 ** j for j in range(5)]
    first_ok = next(i for i, s in enumerate(expected) if s > 2.0)
    assert result.stats.n_factorizations == first_ok + 1
    assert result.stats.max_shift == pytest.approx(expected[first_ok], rel=1e-12)


def test_lsn_caps_the_shift_loop_on_a_nan_hessian():
    A = np.array([[2.0, np.nan], [np.nan, 2.0]])
    x0 = np.array([1.0, -1.0])
    with pytest.warns(ConvergenceWarning, match="positive definite"):
        result = line_search_newton(Quadratic(A), x0, max_shift_tries=7)
    assert not result.success
    assert "7 times" in result.message and "non-finite" in result.message
    assert result.stats.n_factorizations == 7
    assert np.array_equal(result.x, x0)


def test_lsn_caps_the_shift_loop_on_a_strongly_indefinite_hessian():
    with pytest.warns(ConvergenceWarning):
        result = line_search_newton(Quadratic([[1.0, 1e6], [1e6, 1.0]]), np.array([1.0, 0.5]), max_shift_tries=3)
    assert not result.success and "3 times" in result.message and "non-finite" not in result.message
    assert result.stats.n_factorizations == 3


def test_lsn_treats_an_infinite_objective_as_a_rejected_step():
    problem = LogBarrier(5)
    x0 = np.array([10.0, 8.0, 0.2, 1.5, 30.0])  # full Newton steps from the large entries leave x > 0
    iterates = []
    result = line_search_newton(problem, x0, tol=1e-7, callback=lambda k, x, info: iterates.append(x.copy()))
    assert result.success, result.message
    np.testing.assert_allclose(result.x, np.ones(5), rtol=0, atol=1e-7)
    assert problem.n_infinite > 0  # some trial steps were inadmissible ...
    assert all(np.all(x > 0) for x in iterates)  # ... and none was taken


def test_lsn_stops_when_no_step_is_admissible():
    class Cliff(LogBarrier):
        def objective(self, x, order):  # admissible only at the start point
            out = super().objective(x, order)
            if order == 0 and not np.array_equal(x, x_start):
                return np.inf
            return out

    x_start = np.full(3, 4.0)
    with pytest.warns(ConvergenceWarning, match="line search"):
        result = line_search_newton(Cliff(3), x_start)
    assert not result.success and np.array_equal(result.x, x_start)


def test_lsn_reports_max_iter():
    with pytest.warns(ConvergenceWarning, match="within 2 iterations"):
        result = line_search_newton(Rosenbrock(10), rosenbrock_start(10), max_iter=2)
    assert not result.success and result.stats.n_iterations == 2


def test_lsn_already_stationary_start():
    result = line_search_newton(Rosenbrock(6), np.ones(6))
    assert result.success and result.stats.n_iterations == 0 and result.stats.n_factorizations == 0


def test_lsn_rejects_bad_input():
    problem = Rosenbrock(4)
    x0 = np.zeros(4)
    with pytest.raises(NRICError, match=r"x0 must have shape \(n,\) = \(4,\)"):
        line_search_newton(problem, np.zeros(5))
    with pytest.raises(NRICError, match="x0 must be finite.*index 2"):
        line_search_newton(problem, np.array([0.0, 0.0, np.nan, 0.0]))
    with pytest.raises(NRICError, match="mask must be a bool array"):
        line_search_newton(problem, x0, mask=np.array([0, 1, 0, 0]))
    with pytest.raises(NRICError, match=r"mask must have shape \(n,\) = \(4,\), got \(3,\)"):
        line_search_newton(problem, x0, mask=np.zeros(3, bool))
    with pytest.raises(NRICError, match="sigma must be in"):
        line_search_newton(problem, x0, sigma=1.5)
    with pytest.raises(NRICError, match="step_min"):
        line_search_newton(problem, x0, step_min=5.0)
    with pytest.raises(NRICError, match="max_shift_tries"):
        line_search_newton(problem, x0, max_shift_tries=0)
    with pytest.raises(NRICError, match="not finite at the start"):
        line_search_newton(LogBarrier(2), np.array([1.0, -1.0]))


# --------------------------------------------------------------------------- Armijo step-length control
def test_armijo_takes_the_quadratic_fit_and_checks_one_doubling():
    calls = []

    def energy(t):
        calls.append(t)
        return (t - 3.0) ** 2

    assert armijo_step_length(energy, 9.0, -6.0, 1.0) == pytest.approx(3.0, rel=1e-15)
    assert calls == [1.0, pytest.approx(3.0), pytest.approx(6.0)]  # start, fit, one doubling rejected


def test_armijo_clips_to_step_max():
    assert armijo_step_length(lambda t: (t - 10.0) ** 2, 100.0, -20.0, 1.0, step_max=4.0) == 4.0


def test_armijo_expands_a_short_start_until_the_ratio_drops():
    energy = lambda t: -t + 100.0 * t ** 4  # noqa: E731
    t = armijo_step_length(energy, 0.0, -1.0, 1.0, sigma=0.1)
    ratio = lambda s: energy(s) / (-s)  # noqa: E731
    assert ratio(t) >= 0.1 and energy(t) <= 0.0
    assert ratio(2 * t) < 0.1  # the next doubling fails Armijo


def test_armijo_backtracks_through_inadmissible_steps():
    energy = lambda t: np.inf if t > 0.3 else (t - 1.0) ** 2 - 1.0  # noqa: E731
    t = armijo_step_length(energy, 0.0, -2.0, 1.0, sigma=0.1)
    assert t == 0.25
    assert armijo_step_length(lambda t: np.nan, 0.0, -2.0, 1.0) == 0.0  # NaN counts as +inf everywhere


def test_armijo_rejects_ascent_directions():
    assert armijo_step_length(lambda t: t, 0.0, 0.0, 1.0) == 0.0
    assert armijo_step_length(lambda t: t, 0.0, 1.0, 1.0) == 0.0


# --------------------------------------------------------------------------- augmented Lagrangian
@pytest.fixture(scope="module")
def circle_solutions():
    problem = CircleQuartic(20)
    x0 = problem.start()
    return problem, x0, augmented_lagrangian(problem, x0), kkt_newton(problem, x0)


def test_al_agrees_with_kkt_newton(circle_solutions):
    problem, x0, al, kkt = circle_solutions
    assert al.success, al.message
    assert kkt.success, kkt.message
    assert al.constraint_violation <= 5e-10
    np.testing.assert_allclose(al.x, kkt.x, rtol=0, atol=1e-8)
    assert al.fun == pytest.approx(kkt.fun, rel=1e-10)
    # Multipliers: J^T dlam = (residual of AL) + O(dx); J has singular values 2 on the unit circles.
    assert np.abs(al.lam - kkt.lam).max() <= 10 * al.optimality + 1e-8


def test_al_multiplier_sign_and_optimality(circle_solutions):
    problem, x0, al, _ = circle_solutions
    _, g = problem.objective(al.x, 1)
    _, J = problem.constraints(al.x, 1)
    assert np.abs(g - J.T @ al.lam).max() == pytest.approx(al.optimality, rel=1e-10)  # L = f - lam . c
    assert al.optimality <= 5e-7 * al.stats.history[0]["optimality"]


def test_al_stats_and_history_follow_the_update_rule(circle_solutions):
    problem, x0, al, _ = circle_solutions
    stats, history = al.stats, al.stats.history
    assert stats.n_iterations == len(history) - 1 > 1
    assert stats.n_inner_iterations == sum(h["inner_iterations"] for h in history)
    assert stats.n_hessian_evaluations == stats.n_inner_iterations
    assert stats.n_factorizations >= stats.n_inner_iterations
    assert history[0]["mu"] == 10.0 and history[0]["eta"] == pytest.approx(10.0 ** -0.1)
    assert history[0]["tau"] == pytest.approx(0.1)
    for before, after in zip(history[:-1], history[1:]):
        mu = before["mu"]
        if after["violation"] <= before["eta"]:
            assert after["mu"] == mu
            assert after["eta"] == pytest.approx(max(before["eta"] / mu ** 0.9, 5e-10), rel=1e-12)
            assert after["tau"] == pytest.approx(max(before["tau"] / mu, 5e-7), rel=1e-12)
        else:
            assert after["mu"] == min(100 * mu, 1e10)
            assert after["eta"] == pytest.approx(max(after["mu"] ** -0.1, 5e-10), rel=1e-12)
            assert after["tau"] == pytest.approx(max(1 / after["mu"], 5e-7), rel=1e-12)
    final = history[-1]
    assert final["violation"] <= 5e-10 and final["relative_optimality"] <= 5e-7
    assert all(h["violation"] > 5e-10 or h["relative_optimality"] > 5e-7 for h in history[:-1])


def test_al_reports_non_convergence():
    problem = CircleQuartic(5, seed=1)
    with pytest.warns(ConvergenceWarning, match="within 1 outer"):
        result = augmented_lagrangian(problem, problem.start(), max_outer=1)
    assert not result.success and result.stats.n_iterations == 1
    assert result.lam.shape == (problem.m,)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        quiet = augmented_lagrangian(problem, problem.start(), max_outer=1, warn=False)
    assert not quiet.success


def test_al_stops_when_a_subproblem_hessian_is_broken():
    class Broken(CircleQuartic):
        def objective(self, x, order):
            out = super().objective(x, order)
            if order == 2:
                H = out[2].tolil()
                H[0, 1] = H[1, 0] = np.nan
                return out[0], out[1], H.tocsr()
            return out

    problem = Broken(3)
    with pytest.warns(ConvergenceWarning, match="subproblem of outer iteration 1 failed"):
        result = augmented_lagrangian(problem, problem.start())
    assert not result.success and result.stats.n_iterations == 1
    assert result.stats.n_factorizations == 30


def test_al_mask_matches_the_reduced_problem():
    problem = CircleQuartic(6, seed=2)
    fixed = np.zeros(problem.n, bool)
    fixed[[0, 7]] = True  # one coordinate of circles 0 and 3, at a feasible value; the other stays free
    x0 = np.where(fixed, problem.start(1.0), problem.start(1.2))
    result = augmented_lagrangian(problem, x0, mask=fixed)
    assert result.success, result.message
    assert np.array_equal(result.x[fixed], x0[fixed])
    reduced = augmented_lagrangian(Reduced(problem, fixed, x0), x0[~fixed])
    assert reduced.success
    np.testing.assert_allclose(result.x[~fixed], reduced.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.lam, reduced.lam, rtol=0, atol=1e-12)


def test_al_functional_derivatives_match_finite_differences(tol):
    problem = CircleQuartic(4, seed=3)
    rng = np.random.default_rng(4)
    functional = _AugmentedLagrangianFunctional(problem, rng.standard_normal(problem.m), 37.0)
    x = problem.start() + 0.1 * rng.standard_normal(problem.n)
    value, g, H = functional(x, 2)
    assert value == functional(x, 0) == functional(x, 1)[0]
    h = 1e-5
    eye = np.eye(problem.n)
    g_fd = np.array([(functional(x + h * e, 0) - functional(x - h * e, 0)) / (2 * h) for e in eye])
    H_fd = np.array([(functional(x + h * e, 1)[1] - functional(x - h * e, 1)[1]) / (2 * h) for e in eye])
    assert np.abs(g - g_fd).max() <= tol.fd_rel * np.abs(g).max()
    assert np.abs(H.toarray() - H_fd).max() <= tol.fd_rel * np.abs(H.toarray()).max()


def test_al_functional_maps_non_finite_values_to_infinity():
    class NaNConstraints(CircleQuartic):
        def constraints(self, x, order):
            out = super().constraints(x, order)
            return out * np.nan if order == 0 else out

    functional = _AugmentedLagrangianFunctional(NaNConstraints(2), np.zeros(2), 10.0)
    assert functional(np.ones(4), 0) == np.inf


def test_al_rejects_bad_input():
    problem = CircleQuartic(3)
    x0 = problem.start()
    with pytest.raises(NRICError, match=r"lam0 must have shape \(m,\) = \(3,\)"):
        augmented_lagrangian(problem, x0, lam0=np.zeros(4))
    with pytest.raises(NRICError, match=r"x0 must have shape \(n,\) = \(6,\)"):
        augmented_lagrangian(problem, x0[:-1])
    with pytest.raises(NRICError, match="mask must have shape"):
        augmented_lagrangian(problem, x0, mask=np.zeros(5, bool))
    with pytest.raises(NRICError, match="penalty_factor must be > 1"):
        augmented_lagrangian(problem, x0, penalty_factor=1.0)
    with pytest.raises(NRICError, match="mu_max must be >= mu0"):
        augmented_lagrangian(problem, x0, mu0=10.0, mu_max=1.0)

    class Infeasible(CircleQuartic):
        def objective(self, x, order):
            return np.inf if order == 0 else super().objective(x, order)

    with pytest.raises(NRICError, match="not finite at the start"):
        augmented_lagrangian(Infeasible(3), x0)


@pytest.mark.parametrize("seed", range(8))
def test_solvers_converge_whatever_the_rounding_of_the_start(seed):
    # A few ulps of difference in the start stand for another CPU's rounding: convergence must not hinge on
    # them (it did: the unperturbed start stalled for 100 outer iterations while perturbed ones took 13-29).
    problem = CircleQuartic(20)
    x0 = problem.start()
    if seed:
        x0 = x0 * (1 + 4e-16 * np.random.default_rng(seed).standard_normal(problem.n))
    al = augmented_lagrangian(problem, x0)
    kkt = kkt_newton(problem, x0)
    assert al.success and kkt.success, (al.message, kkt.message)
    assert al.nit <= 16 and kkt.nit <= 14
    np.testing.assert_allclose(al.x, kkt.x, rtol=0, atol=1e-8)


def test_al_stops_when_x_stalls_at_the_precision_floor():
    # Tolerances far below what rounding lets the subproblems resolve: the solve must say so, not spin.
    problem = CircleQuartic(20)
    result = augmented_lagrangian(problem, problem.start(), tol_constraint=1e-30, tol_optimality=1e-30, warn=False)
    assert not result.success
    assert "precision floor" in result.message and result.nit < 80  # max_outer is 100
    assert result.constraint_violation < 1e-10


def test_lsn_accepts_newton_steps_below_the_rounding_of_f():
    # f = 1e8 + small quadratic: near the minimiser no energy comparison resolves a step, the gradient does.
    class Offset(Rosenbrock):
        def objective(self, x, order):
            out = super().objective(x, order)
            return out + 1e8 if order == 0 else (out[0] + 1e8,) + tuple(out[1:])

    result = line_search_newton(Offset(10), np.ones(10) + 1e-3, tol=1e-12)
    assert result.success, result.message
    np.testing.assert_allclose(result.x, np.ones(10), rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- KKT-Newton on its own
class SphereProjection:
    """``min s/2 |x - a|^2`` over points ``x_i`` in R^3 with ``|x_i|^2 = 1``: ``x_i = sign(s) a_i / |a_i|`` for
    ``s > 0`` (nearest) and ``-a_i / |a_i|`` for ``s < 0`` (farthest point), multipliers in closed form."""

    def __init__(self, n_points, sign=1.0, seed=0):
        rng = np.random.default_rng(seed)
        self.a = rng.uniform(0.5, 2.0, (n_points, 1)) * rng.standard_normal((n_points, 3))
        self.s, self.n, self.m = float(sign), 3 * n_points, n_points

    def solution(self):
        unit = self.a / np.linalg.norm(self.a, axis=1, keepdims=True)
        x = unit if self.s > 0 else -unit
        # grad f = J^T lam: s (x - a) = 2 lam x  =>  lam = s (1 - a.x) / 2
        return x.ravel(), self.s * (1.0 - np.einsum("ij,ij->i", self.a, x)) / 2.0

    def objective(self, x, order):
        d = x - self.a.ravel()
        f = 0.5 * self.s * float(d @ d)
        if order == 0:
            return f
        if order == 1:
            return f, self.s * d
        return f, self.s * d, sp.identity(self.n, format="csr") * self.s

    def constraints(self, x, order):
        return unit_norm_constraints(x, 3, order)

    def constraint_hessian(self, x, lam):
        return unit_norm_constraint_hessian(lam, 3)


def test_kkt_newton_reaches_the_known_solution_and_multipliers():
    problem = SphereProjection(50)
    x_star, lam_star = problem.solution()
    x0 = 1.3 * x_star + 0.2 * np.random.default_rng(1).standard_normal(problem.n)
    result = kkt_newton(problem, x0)
    assert result.success, result.message
    np.testing.assert_allclose(result.x, x_star, rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.lam, lam_star, rtol=0, atol=1e-10)
    assert result.nit <= 8 and result.stats.max_shift == 0.0
    history = result.stats.history
    assert [h["iteration"] for h in history] == list(range(len(history)))
    # Quadratic convergence of the Newton steps at the end (chord steps off, which converge linearly, at a rate
    # of their factor's distance to the solution): the violation at least squares (up to a constant).
    newton = kkt_newton(problem, x0, chord_steps=False)
    assert newton.success and newton.stats.n_chord_steps == 0
    v = [h["violation"] for h in newton.stats.history if h["violation"] > 0]
    assert v[-1] <= 10 * v[-2] ** 2 or v[-1] <= 1e-14


def test_kkt_newton_corrects_inertia_where_the_hessian_is_indefinite():
    # Farthest point on the sphere, started near the nearest one: H_L is negative definite on the tangent
    # space there, so the Cholesky of H_L + rho J^T J fails until a shift is added.
    problem = SphereProjection(20, sign=-1.0, seed=2)
    x_star, lam_star = problem.solution()
    x0 = (-x_star + 0.3 * np.random.default_rng(3).standard_normal(problem.n))
    result = kkt_newton(problem, x0)
    assert result.success, result.message
    assert result.stats.max_shift > 0 and result.stats.n_factorizations > result.nit
    np.testing.assert_allclose(result.x, x_star, rtol=0, atol=1e-10)
    np.testing.assert_allclose(result.lam, lam_star, rtol=0, atol=1e-8)


def test_kkt_newton_line_search_failure_is_reported_with_the_best_iterate():
    class Cliff(SphereProjection):
        """Finite only at the start: no step can be accepted."""

        def objective(self, x, order):
            out = super().objective(x, order)
            if np.array_equal(x, self.x0):
                return out
            return np.inf if order == 0 else (np.inf,) + tuple(out[1:])

    problem = Cliff(5)
    problem.x0 = x0 = 1.2 * problem.solution()[0]
    with pytest.warns(ConvergenceWarning, match="line search failed at iteration 0"):
        result = kkt_newton(problem, x0, fallback=False)
    assert not result.success and np.array_equal(result.x, x0)
    assert np.isfinite(result.fun) and result.constraint_violation > 0
    # With the fallback the augmented Lagrangian takes over from the same point, and says so.
    quiet = kkt_newton(problem, x0, warn=False)
    assert not quiet.success and quiet.message.startswith("KKT-Newton: line search failed")
    assert "augmented Lagrangian" in quiet.message and np.array_equal(quiet.x, x0)


def test_kkt_newton_caps_factorizations_and_time():
    problem = SphereProjection(30, sign=-1.0, seed=4)
    x0 = -problem.solution()[0] + 0.3
    capped = kkt_newton(problem, x0, max_factorizations=1, warn=False)
    assert not capped.success and "factorisation limit of 1" in capped.message
    assert capped.stats.n_factorizations == 1  # the cap counts what the result reports
    timed = kkt_newton(problem, x0, max_time=1e-9, warn=False)
    assert not timed.success and "time limit" in timed.message and timed.nit <= 1


def test_kkt_newton_tells_the_precision_floor_from_a_stall():
    # Tolerances no machine can reach: the iteration ends at the rounding level and says so.
    problem = SphereProjection(10)
    result = kkt_newton(problem, 1.1 * problem.solution()[0], tol_constraint=1e-300, tol_optimality=1e-300)
    assert result.success and "precision floor" in result.message
    assert result.constraint_violation <= 1e-14 and result.nit < 30


class CoupledSphereProjection(SphereProjection):
    """SphereProjection plus ``eps/2 sum_i (x_i0 x_i1)^2``: its Hessian keeps the (x_i0, x_i1) entries in its
    structure, and they are exactly zero wherever x_i0 = 0 (so they vanish at a start on those planes)."""

    eps = 0.3

    def objective(self, x, order):
        out = super().objective(x, order)
        X = x.reshape(-1, 3)
        p, q = X[:, 0], X[:, 1]
        f = out if order == 0 else out[0]
        f = f + 0.5 * self.eps * float(np.sum((p * q) ** 2))
        if order == 0:
            return f
        g = out[1].copy().reshape(-1, 3)
        g[:, 0] += self.eps * p * q ** 2
        g[:, 1] += self.eps * q * p ** 2
        if order == 1:
            return f, g.ravel()
        i0, i1 = 3 * np.arange(self.m), 3 * np.arange(self.m) + 1
        rows = np.concatenate([np.arange(self.n), i0, i1, i0, i1])
        cols = np.concatenate([np.arange(self.n), i0, i1, i1, i0])
        vals = np.concatenate([np.full(self.n, self.s), self.eps * q ** 2, self.eps * p ** 2,
                               2 * self.eps * p * q, 2 * self.eps * p * q])
        H = sp.coo_matrix((vals, (rows, cols)), shape=(self.n, self.n)).tocsr()  # explicit zeros stay stored
        return f, g.ravel(), H


@pytest.mark.skipif("cvxopt" not in available_spd_backends(), reason="cvxopt not installed")
def test_kkt_newton_analyses_the_structure_once_although_entries_start_at_zero(monkeypatch):
    """Entries of the Hessian that are zero at the start but not later must be in the analysed pattern and in
    the graph METIS orders: one symbolic analysis of the KKT matrix for the whole solve (a thinner first
    analysis cost 70 % longer factorisations on plate4SD K = 14)."""
    from cvxopt import cholmod

    sizes = []
    symbolic = cholmod.symbolic

    def counting(S, *args, **kwargs):
        sizes.append(S.size[0])
        return symbolic(S, *args, **kwargs)

    monkeypatch.setattr(cholmod, "symbolic", counting)
    problem = CoupledSphereProjection(30, seed=4)
    x0 = 1.2 * problem.solution()[0].reshape(-1, 3)
    x0[:, 0] = 0.0  # every coupling entry of the Hessian is exactly zero here
    result = kkt_newton(problem, x0.ravel(), spd_backend="cvxopt")
    assert result.success, result.message
    assert result.nit >= 3
    assert sizes.count(problem.n) == 1


def test_kkt_newton_recovers_from_a_rejected_watchdog_excursion():
    # From zero multipliers the circle problem's watchdog takes full Newton steps up to f = 833 and returns to
    # the saved point. The merit penalty that excursion's multipliers had raised used to stay: short steps
    # followed and the stall test stopped the solve as "no progress".
    problem = CircleQuartic(20)
    x0 = problem.start()
    result = kkt_newton(problem, x0, lam0="zero", warn=False)
    assert result.success, result.message
    assert max(h["f"] for h in result.stats.history) > 100.0  # the excursion happened
    reference = kkt_newton(problem, x0, lam0="least-squares")
    np.testing.assert_allclose(result.x, reference.x, rtol=0, atol=1e-8)


def test_kkt_newton_start_multipliers():
    problem = CircleQuartic(5)
    x0 = problem.start()
    zero = kkt_newton(problem, x0, lam0="zero", max_iter=0, warn=False)
    assert np.all(zero.lam == 0.0)
    auto = kkt_newton(problem, x0, lam0="auto", max_iter=0, warn=False)  # off the circles: zero
    assert np.all(auto.lam == 0.0)
    on_circles = x0 / 1.2
    auto = kkt_newton(problem, on_circles, lam0="auto", max_iter=0, warn=False)
    np.testing.assert_array_equal(auto.lam, kkt_newton(problem, on_circles, max_iter=0, warn=False).lam)
    assert np.abs(auto.lam).max() > 0
    lsq = kkt_newton(problem, x0, max_iter=0, warn=False)  # the default for a problem without a preference
    _, g = problem.objective(x0, 1)
    _, J = problem.constraints(x0, 1)
    np.testing.assert_allclose(lsq.lam, np.linalg.lstsq(J.T.toarray(), g, rcond=None)[0], rtol=1e-3)
    with pytest.raises(NRICError, match=r"lam0 must be an array of shape \(5,\), 'least-squares', 'zero' or 'auto'"):
        kkt_newton(problem, x0, lam0="ones")
    with pytest.raises(NRICError, match=r"lam0 must have shape \(m,\) = \(5,\)"):
        kkt_newton(problem, x0, lam0=np.zeros(4))


def _rolled_grid_path(n_steps=3):
    """A small NRIC path problem (a rolled grid twisted) and its linear-blend start."""
    from nric import shapes
    from nric.coords import to_nric
    from nric.geodesic import start_path
    from nric.space import ShapeSpace

    V, F = shapes.grid(6, 5)
    A, B = shapes.roll(V, 0.05), shapes.twist(shapes.roll(V, 0.5), 0.8, axis=0)
    space = ShapeSpace(F, n_vertices=len(A))
    zA, zB = to_nric(A, space.topo), to_nric(B, space.topo)
    problem = space.path_problem(zA, zB, n_steps, bending_weight=0.01)
    return problem, problem.x_from_path(start_path(zA, zB, n_steps, "linear"))


def _kkt_error(problem, res):
    """``(max |c|, max |grad L|)`` at a result's point and multipliers, evaluated afresh."""
    _, g = problem.objective(res.x, 1)
    c, J = problem.constraints(res.x, 1)
    return float(np.abs(c).max()), float(np.abs(g - J.T @ res.lam).max())


def test_chord_steps_reuse_the_factor_and_reach_the_same_solution():
    problem, x0 = _rolled_grid_path()
    newton = kkt_newton(problem, x0, chord_steps=False, warn=False)
    chord = kkt_newton(problem, x0, warn=False)
    assert newton.success and chord.success
    assert newton.stats.n_chord_steps == 0 and chord.stats.n_chord_steps >= 1
    assert chord.stats.n_factorizations < newton.stats.n_factorizations
    # every iteration either factorised or reused the factor before it
    assert chord.stats.n_factorizations + chord.stats.n_chord_steps >= chord.stats.n_iterations
    # the same tolerances, met at the returned point (evaluated afresh), and the same solution
    f0, g0 = problem.objective(x0, 1)
    scale = max(float(np.abs(g0).max()), abs(f0) / float(np.abs(x0).max()))
    viol, opt = _kkt_error(problem, chord)
    assert viol <= 1e-11 and opt <= 1e-8 * scale
    assert abs(chord.fun - newton.fun) <= 1e-12 * abs(newton.fun)
    assert np.abs(chord.x - newton.x).max() <= 1e-8 * np.abs(newton.x).max()


def test_a_weak_chord_step_is_dropped_for_a_newton_step(monkeypatch):
    """Chord steps tried after every decrease: those that do not cut both residuals fivefold are not taken, and the
    solve still ends at the solution (the multiplier projector back at the current point's J each time)."""
    import nric.optim.sqp as sqp

    problem, x0 = _rolled_grid_path()
    reference = kkt_newton(problem, x0, chord_steps=False, warn=False)
    evaluations, dropped, taken = [0], [], []
    original_step, original_evaluate = sqp._KKTNewton.chord_step, sqp._evaluate

    def counting_evaluate(*args, **kwargs):
        evaluations[0] += 1
        return original_evaluate(*args, **kwargs)

    def counting_step(self):
        before = evaluations[0]
        done = original_step(self)
        (taken if done else dropped).append(evaluations[0] > before)
        return done

    monkeypatch.setattr(sqp, "_CHORD_TRY", 1.0)
    monkeypatch.setattr(sqp, "_evaluate", counting_evaluate)
    monkeypatch.setattr(sqp._KKTNewton, "chord_step", counting_step)
    res = kkt_newton(problem, x0, warn=False)
    assert res.success
    assert any(dropped) and taken  # chord points evaluated and dropped, and chord steps taken
    assert res.stats.n_chord_steps == len(taken)
    assert abs(res.fun - reference.fun) <= 1e-12 * abs(reference.fun)
    assert np.abs(res.x - reference.x).max() <= 1e-8 * np.abs(reference.x).max()
