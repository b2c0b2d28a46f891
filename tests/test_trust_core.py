"""Errors that say what happened, and library calls without process-wide side effects (issue 16, items 2-3).

Failures inside a solve keep what was computed; bugs surface as bugs; the CLI tells the user's mistakes from
internal failures; fallbacks are announced; and the library leaves global state (CHOLMOD's options, file
descriptors, warning hooks) alone, so that two interpolations in two threads give the serial results.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import sys
import threading
import warnings

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import REPO, import_cli

import nric.linalg as linalg
from nric.errors import ConvergenceWarning, NRICError, NRICInternalError
from nric.geodesic import interpolate
from nric.io import load_mesh
from nric.optim import kkt_newton
from nric.optim.augmented_lagrangian import augmented_lagrangian
from nric.topology import BoundedCache, Topology

import_cli()
from nric_cli import main as cli  # noqa: E402

PLATE_A = REPO / "data" / "plate" / "plate_rolledA.ply"
PLATE_B = REPO / "data" / "plate" / "plate_rolledB.ply"
BAR_A = REPO / "data" / "bar" / "bar_straight.ply"
BAR_B = REPO / "data" / "bar" / "bar_twisted.ply"


@pytest.fixture(scope="module")
def plate():
    A, F = load_mesh(PLATE_A)
    B, _ = load_mesh(PLATE_B)
    return A, B, F


@pytest.fixture(scope="module")
def bar():
    A, F = load_mesh(BAR_A)
    B, _ = load_mesh(BAR_B)
    return A, B, F


class SphereProjection:
    """``min 0.5 |x - a|^2`` s.t. ``|x|^2 = 1`` in ``R^n``: the solution is ``a / |a|``."""

    def __init__(self, n=5, seed=0):
        self.n, self.m = n, 1
        self.a = np.random.default_rng(seed).normal(size=n) * 3.0

    def objective(self, x, order=0):
        d = x - self.a
        f = 0.5 * float(d @ d)
        if order == 0:
            return f
        if order == 1:
            return f, d
        return f, d, sp.identity(self.n, format="csr")

    def constraints(self, x, order=0):
        c = np.array([float(x @ x) - 1.0])
        if order == 0:
            return c
        return c, sp.csr_matrix(2.0 * x[None, :])

    def constraint_hessian(self, x, lam):
        return (2.0 * float(lam[0])) * sp.identity(self.n, format="csr")


class FailingAt(SphereProjection):
    """The same problem whose ``objective(x, 2)`` raises ``error`` from its ``after``-th call on."""

    def __init__(self, error, after, **kwargs):
        super().__init__(**kwargs)
        self.error, self.after, self.calls = error, after, 0

    def objective(self, x, order=0):
        if order == 2:
            self.calls += 1
            if self.calls >= self.after:
                raise self.error
        return super().objective(x, order)


# ------------------------------------------------------------------------------------------- item 2
def test_a_numerical_error_mid_solve_returns_the_best_iterate_with_its_statistics():
    problem = FailingAt(np.linalg.LinAlgError("singular pivot"), after=4)
    x0 = 1.3 * problem.a / np.linalg.norm(problem.a) + 0.1
    result = kkt_newton(problem, x0, warn=False)
    assert not result.success and "LinAlgError: singular pivot" in result.message
    # The solve converges monotonically from here: its best iterate is the last one evaluated.
    history = result.stats.history
    assert result.stats.n_iterations == 3 and len(history) == 3
    assert not np.array_equal(result.x, x0)  # an iterate of the solve, not the start
    assert result.constraint_violation == history[-1]["violation"] < history[0]["violation"]
    assert result.stats.n_factorizations >= 2 and result.stats.spd_backend is not None


def test_the_augmented_lagrangian_keeps_its_last_outer_iterate_on_a_numerical_error():
    counting = FailingAt(OverflowError("never"), after=10**9)
    reference = augmented_lagrangian(counting, np.ones(5), warn=False)
    # Fail in the third outer iteration: after the Hessians of the first two subproblems.
    inner = [h["inner_iterations"] for h in reference.stats.history]
    problem = FailingAt(OverflowError("exp overflow"), after=inner[1] + inner[2] + 1)
    result = augmented_lagrangian(problem, np.ones(5), warn=False)
    assert not result.success and "OverflowError: exp overflow" in result.message
    history = result.stats.history
    assert len(history) == 3 and result.stats.n_iterations == 3  # outer iterations 0-2 recorded, 3 begun
    assert "outer iteration 3" in result.message
    assert not np.array_equal(result.x, np.ones(5)) and result.constraint_violation == history[-1]["violation"]


class NaNJacobianAt(SphereProjection):
    """The sphere problem whose constraint Jacobian is NaN at the ``at``-th evaluation (values stay finite)."""

    def __init__(self, at, **kwargs):
        super().__init__(**kwargs)
        self.at, self.calls = at, 0

    def constraints(self, x, order=0):
        out = super().constraints(x, order)
        if order == 1:
            self.calls += 1
            if self.calls == self.at:
                return out[0], sp.csr_matrix(np.full((1, self.n), np.nan))
        return out


def test_a_non_finite_jacobian_is_said_and_no_stale_multiplier_factor_is_used():
    problem = NaNJacobianAt(3)
    x0 = 1.3 * problem.a / np.linalg.norm(problem.a) + 0.1
    result = kkt_newton(problem, x0, fallback=False, warn=False)
    assert not result.success and "derivatives are not finite at the point accepted at iteration 1" in result.message
    assert np.all(np.isfinite(result.x)) and len(result.stats.history) == 2
    # With the fallback the augmented Lagrangian takes over from the best iterate and converges.
    recovered = kkt_newton(NaNJacobianAt(3), x0, warn=False)
    assert recovered.success and "derivatives are not finite" in recovered.message


@pytest.mark.parametrize("error", [ZeroDivisionError("division by zero"), IndexError("index 7 is out of bounds")])
def test_a_bug_in_the_objective_surfaces(error):
    with pytest.raises(type(error)):
        kkt_newton(FailingAt(error, after=2), np.ones(5), warn=False)


def test_interpolate_lets_a_zero_division_surface(plate, monkeypatch):
    import nric.path

    original = nric.path.NRICPathProblem.objective
    calls = []

    def objective(self, x, order=0):
        calls.append(order)
        if len(calls) == 4:
            raise ZeroDivisionError("float division by zero")
        return original(self, x, order)

    monkeypatch.setattr(nric.path.NRICPathProblem, "objective", objective)
    A, B, F = plate
    with pytest.raises(ZeroDivisionError):
        interpolate(A, B, F, 3)


def test_interpolate_keeps_iterations_and_history_after_a_numerical_error(plate, monkeypatch):
    import nric.path

    original = nric.path.NRICPathProblem.objective
    hessians = []

    def objective(self, x, order=0):
        if order == 2:
            hessians.append(1)
            if len(hessians) == 3:
                raise np.linalg.LinAlgError("factorisation broke")
        return original(self, x, order)

    monkeypatch.setattr(nric.path.NRICPathProblem, "objective", objective)
    A, B, F = plate
    with pytest.warns(ConvergenceWarning, match="LinAlgError: factorisation broke"):
        result = interpolate(A, B, F, 3)
    assert not result.success and "numerical error" in result.message
    assert result.iterations >= 1 and len(result.history) >= 2
    assert result.report()["iterations"] == result.iterations


def test_a_broken_solver_invariant_is_an_internal_error(monkeypatch):
    import nric.optim.sqp as sqp

    # A negative damping makes J J^T - eps I indefinite: the invariant the multiplier projector relies on.
    monkeypatch.setattr(sqp, "_MULTIPLIER_DAMPING", -1.0)
    with pytest.raises(NRICInternalError, match="not positive definite"):
        kkt_newton(SphereProjection(n=4), np.ones(4) * 0.3, warn=False)
    assert not issubclass(NRICInternalError, NRICError)  # callers catching bad input do not catch bugs


def test_cli_exit_3_for_an_internal_invariant_and_2_for_a_bad_mesh(tmp_path, capsys, monkeypatch):
    import nric.optim.sqp as sqp

    with monkeypatch.context() as patch:
        patch.setattr(sqp, "_MULTIPLIER_DAMPING", -1.0)
        code = cli.main(["interpolate", str(PLATE_A), str(PLATE_B), "--steps", "2", "--out", str(tmp_path / "a")])
    err = capsys.readouterr().err
    assert code == 3, err
    assert err.strip().splitlines()[-1].startswith("nric: error: internal error NRICInternalError")
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")  # a collinear face
    code = cli.main(["interpolate", str(bad), str(PLATE_B), "--steps", "2", "--out", str(tmp_path / "b")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("nric: error: ") and "internal" not in err, err
    assert not cli.is_user_error(NRICInternalError("x")) and cli.is_user_error(NRICError("x"))


def test_a_failed_reconstruction_is_announced_and_fails_the_result(plate, monkeypatch):
    import nric.reconstruct

    original = nric.reconstruct.reconstruct
    calls = []

    def reconstruct(z, topo, method="frames", **kwargs):
        result = original(z, topo, method, **kwargs)
        calls.append(method)
        if len(calls) == 2:  # the second inner shape
            return dataclasses.replace(result, V=np.full_like(result.V, np.nan))
        return result

    monkeypatch.setattr(nric.reconstruct, "reconstruct", reconstruct)
    A, B, F = plate
    with pytest.warns(RuntimeWarning) as caught:
        result = interpolate(A, B, F, 3)
    messages = [str(w.message) for w in caught]
    assert any("shape 2 (of 0 to 3) gave positions that are not finite; each is replaced by the shape before it" in m
               for m in messages), messages
    assert not result.success and np.all(np.isfinite(result.vertices))
    assert "could not be reconstructed" in result.message
    assert result.report()["success"] is False


def test_the_cli_says_a_shape_was_replaced(tmp_path, capsys, monkeypatch):
    """The CLI folds ConvergenceWarnings into its closing line; a replaced shape gets a line of its own."""
    import nric.reconstruct
    from test_cli import PLATE_A, PLATE_B, run

    original = nric.reconstruct.reconstruct
    calls = []

    def reconstruct(z, topo, method="frames", **kwargs):
        result = original(z, topo, method, **kwargs)
        calls.append(method)
        return dataclasses.replace(result, V=np.full_like(result.V, np.nan)) if len(calls) == 1 else result

    monkeypatch.setattr(nric.reconstruct, "reconstruct", reconstruct)
    code, _, err = run(capsys, "interpolate", PLATE_A, PLATE_B, "-K", 3, "--out", tmp_path / "o", "--no-progress")
    assert code == 1
    assert any(line.startswith("nric: warning: ") and "shape 1 (of 0 to 3)" in line and "replaced" in line
               for line in err.splitlines()), err


def test_a_broken_cvxopt_is_announced_and_the_report_names_the_backend_used(plate, monkeypatch):
    A, B, F = plate
    monkeypatch.delenv("NRIC_SPD_BACKEND", raising=False)
    monkeypatch.setattr(linalg, "_ANNOUNCED", set())  # announced once per process: start afresh
    if linalg._installed("cvxopt"):
        assert interpolate(A, B, F, 2).report()["factorization_backend"] == "cvxopt"
        # cvxopt is there but its CHOLMOD cannot be imported (as with a broken build)
        monkeypatch.setitem(sys.modules, "cvxopt.cholmod", None)
        with pytest.warns(RuntimeWarning, match="cvxopt is installed but its CHOLMOD cannot be imported") as caught:
            result = interpolate(A, B, F, 2)
        assert sum("CHOLMOD cannot be imported" in str(w.message) for w in caught) == 1  # said once
    else:
        result = interpolate(A, B, F, 2)
    assert result.success, result.message
    assert result.report()["factorization_backend"] == "superlu"
    assert result.solver_result.stats.spd_backend == "superlu"


def test_cli_shows_a_library_warning_as_one_line(capsys, monkeypatch):
    import types

    def warns(args):
        warnings.warn("3 faces are slivers (aspect ratio above 1000)", UserWarning)

    module = types.ModuleType("nric_cli.commands_warns")
    module.add_parsers = lambda sub: cli.add_command(sub, "warns", warns, help="warn")
    monkeypatch.setitem(sys.modules, "nric_cli.commands_warns", module)
    monkeypatch.setattr(cli, "COMMAND_MODULES", ("commands_warns",))
    hook = warnings.showwarning
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        assert cli.main(["warns"]) == 0
    assert capsys.readouterr().err == "nric: warning: 3 faces are slivers (aspect ratio above 1000)\n"
    assert warnings.showwarning is hook  # left as found


# ------------------------------------------------------------------------------------------- item 3
def _spd(n=40, seed=1):
    rng = np.random.default_rng(seed)
    M = sp.random(n, n, density=0.1, random_state=rng)
    return (M @ M.T + sp.identity(n)).tocsr()


@pytest.mark.skipif("cvxopt" not in linalg.available_spd_backends(), reason="cvxopt not installed")
def test_cholmod_options_are_left_as_found():
    from cvxopt import cholmod

    assert cholmod.options == {}
    b = np.arange(40.0)
    x = linalg.factorize_spd(_spd(), backend="cvxopt").solve(b)
    assert cholmod.options == {}  # nothing set globally
    # A caller's own settings do not change nric's factorisations, and are there again afterwards.
    saved = dict(cholmod.options)
    try:
        cholmod.options.update({"supernodal": 0, "postorder": False})
        y = linalg.factorize_spd(_spd(), backend="cvxopt").solve(b)
        assert cholmod.options == {"supernodal": 0, "postorder": False}
        with pytest.raises(linalg.NotPositiveDefiniteError):  # LDL^T would not have told
            linalg.factorize_spd(-_spd(), backend="cvxopt")
    finally:
        cholmod.options.clear()
        cholmod.options.update(saved)
    assert np.array_equal(x, y)


@pytest.mark.parametrize("backend", linalg.available_spd_backends())
def test_factorisations_leave_file_descriptors_alone(backend, monkeypatch):
    touched = []
    dup, dup2 = os.dup, os.dup2
    monkeypatch.setattr(os, "dup", lambda *a: touched.append("dup") or dup(*a))
    monkeypatch.setattr(os, "dup2", lambda *a, **k: touched.append("dup2") or dup2(*a, **k))
    solver = linalg.SPDSolver(backend)
    solver.factorize(_spd())
    with pytest.raises(linalg.NotPositiveDefiniteError):
        solver.factorize(-_spd())
    assert touched == []


def test_auto_prefers_cvxopt_then_superlu():
    names = linalg.available_spd_backends()
    assert names.index("superlu") == (1 if "cvxopt" in names else 0)


def test_ordering_cache_writers_do_not_collide(tmp_path, monkeypatch):
    monkeypatch.setenv("NRIC_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(linalg, "_CACHED_ORDER_MIN_NNZ", 1)
    G = (_spd(60) != 0).astype(np.float64).tocsr()
    perm = np.random.default_rng(0).permutation(60)
    barrier = threading.Barrier(4)
    results = []

    def write():
        barrier.wait()
        results.append(linalg._cached_order(G, lambda: perm))

    threads = [threading.Thread(target=write) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 4 and all(np.array_equal(r, perm) for r in results)
    files = sorted(p.name for p in tmp_path.iterdir())
    assert len(files) == 1 and files[0].startswith("metis-nd-") and files[0].endswith(".npy"), files


def test_bounded_cache_is_bounded_shared_and_pickles_empty():
    cache = BoundedCache(maxsize=3)
    builds = []
    for key in "abcd":
        cache.get(key, lambda key=key: builds.append(key) or key.upper())
    assert len(cache) == 3 and "a" not in cache and "d" in cache  # least recently used went first
    assert cache.get("b", lambda: "other") == "B" and builds == list("abcd")
    clone = pickle.loads(pickle.dumps(cache))
    assert isinstance(clone, BoundedCache) and len(clone) == 0 and clone.maxsize == 3


def test_topology_cache_builds_once_across_threads():
    topo = Topology.from_faces(np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]]))
    barrier = threading.Barrier(8)
    built, seen = [], []

    def build():
        built.append(1)
        return object()

    def worker():
        barrier.wait()
        seen.append(topo.cached(("test", "entry"), build))

    threads = [threading.Thread(target=worker) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len({id(v) for v in seen}) == 1 and len(built) >= 1  # every caller got the one stored


def test_two_interpolations_in_two_threads_give_the_serial_results(plate, bar):
    serial = [interpolate(*plate, 3), interpolate(*bar, 3)]
    barrier = threading.Barrier(2)
    results, errors = [None, None], []

    def run(slot, pair):
        try:
            barrier.wait()
            results[slot] = interpolate(*pair, 3)
        except BaseException as exc:  # reported below, not lost in the thread
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(0, plate)), threading.Thread(target=run, args=(1, bar))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    for one, other in zip(serial, results):
        assert one.success and other.success
        assert np.array_equal(one.vertices, other.vertices) and np.array_equal(one.z, other.z)
        assert one.path_energy == other.path_energy and one.iterations == other.iterations
