"""The multilevel start in time (nric.multilevel): nested levels, exact midpoints, and the same geodesic in fewer
full-size Newton steps."""

import numpy as np
import pytest
from conftest import REPO

from nric.errors import NRICError
from nric.io import load_mesh
from nric.multilevel import multilevel_start, time_levels
from nric.space import ShapeSpace, check_interpolate_options


def _plate():
    A, F = load_mesh(REPO / "data" / "plate" / "plate_rolledA.ply")
    B, _ = load_mesh(REPO / "data" / "plate" / "plate_rolledB.ply")
    return A, B, F


@pytest.mark.parametrize("K, expected", [(1, [1]), (4, [4]), (5, [5]), (6, [6, 3]), (8, [8, 4]), (14, [14, 7]),
                                         (16, [16, 8, 4]), (24, [24, 12, 6, 3]), (33, [33]), (64, [64, 32, 16, 8, 4])])
def test_levels_halve_exactly(K, expected):
    """Only exact halvings: a coarse shape j belongs at time j / Kc, a fine node only when Kc divides K."""
    assert time_levels(K) == expected


def test_refinement_puts_midpoints_between_coarse_nodes():
    """With a stand-in 'solver' (the linear blend of its ends, so a midpoint is the average) the refined path of
    a linear coarse path is the linear path itself, and every shape is visited once."""
    calls = []

    class Result:
        success = True

        class stats:
            n_iterations = 1

    def solve(za, zb, K):
        calls.append(K)
        t = (np.arange(K + 1) / K)[:, None]
        return (1 - t) * za + t * zb, Result()

    za, zb = np.zeros(3), np.array([1.0, 2.0, 3.0])
    Z, _, info = multilevel_start(solve, za, zb, 16)
    t = (np.arange(17) / 16)[:, None]
    np.testing.assert_allclose(Z, (1 - t) * za + t * zb, atol=1e-15)
    # levels 16 <- 8 <- 4: 4 solved in full, 4 midpoints for 8, 8 for 16
    assert calls[0] == 4 and calls.count(2) == info["midpoints"] == 4 + 8
    assert info["levels"] == [16, 8, 4] and info["fallbacks"] == 0
    calls.clear()
    Z, lam, info = multilevel_start(solve, za, zb, 7)  # odd: no coarser level, no solve at all
    assert not calls and "linear blend" in info["note"]
    np.testing.assert_allclose(Z, (1 - (np.arange(8) / 7)[:, None]) * za + (np.arange(8) / 7)[:, None] * zb)


def test_multilevel_start_reaches_the_same_geodesic_in_fewer_full_steps():
    A, B, F = _plate()
    space = ShapeSpace(F, n_vertices=len(A))
    linear = space.interpolate(A, B, 8)
    multilevel = space.interpolate(A, B, 8, start="multilevel")
    assert linear.success and multilevel.success
    assert abs(multilevel.path_energy - linear.path_energy) <= 1e-10 * linear.path_energy
    assert np.abs(multilevel.vertices - linear.vertices).max() <= 1e-7 * np.ptp(A, axis=0).max()
    assert multilevel.max_integrability_violation <= 1e-9
    assert multilevel.iterations < linear.iterations
    info = multilevel.settings["start_multilevel"]
    assert info["levels"] == [8, 4] and info["midpoints"] == 4 and info["unconverged"] == 0
    assert multilevel.report()["settings"]["start"] == "multilevel"


def test_midpoints_are_the_fine_geodesic_to_its_tolerance():
    """Each inserted shape is the geodesic midpoint of its neighbours: a converged fine path, restarted with its
    own nodes as coarse path, keeps its odd shapes (the midpoint problems reproduce them)."""
    A, B, F = _plate()
    space = ShapeSpace(F, n_vertices=len(A))
    fine = space.interpolate(A, B, 4)
    from nric.coords import to_nric

    Z = to_nric(fine.vertices, space.topo)
    mid = space.interpolate(fine.vertices[0], fine.vertices[2], 2)
    assert np.abs(to_nric(mid.vertices, space.topo)[1] - Z[1]).max() <= 1e-6


def test_multilevel_is_for_the_geodesic_method():
    with pytest.raises(NRICError, match="start='multilevel' applies to method='geodesic'"):
        check_interpolate_options(8, method="nodal", start="multilevel")
    check_interpolate_options(8, start="multilevel")


def test_carried_multipliers_are_the_fine_problems_at_the_midpoints():
    """A midpoint's multipliers are its two-step problem's scaled by K / 2, exactly (they satisfy the fine
    stationarity of that shape); a coarse shape's, halved, are close to the fine least-squares ones."""
    import scipy.sparse.linalg as sla

    from nric.coords import to_nric
    from nric.geodesic import start_path
    from nric.space import _run_solver

    A, B, F = _plate()
    space = ShapeSpace(F, n_vertices=len(A))
    w = space.resolve_weight(A, B)["bending_weight"]
    zA, zB = to_nric(A, space.topo), to_nric(B, space.topo)

    def solve(za, zb, K):
        problem = space.path_problem(za, zb, K, bending_weight=w)
        result = _run_solver(problem, problem.x_from_path(start_path(za, zb, K, "linear")), "kkt", None, None,
                             "auto", None)
        return problem.path(result.x).numpy(), result

    K = 8
    Z, lam, info = multilevel_start(solve, zA, zB, K)
    problem = space.path_problem(zA, zB, K, bending_weight=w)
    assert info["multipliers"] and lam.shape == (problem.m,)
    x = problem.x_from_path(Z)
    _, g = problem.objective(x, 1)
    _, J = problem.constraints(x, 1)
    exact = sla.lsqr(J.T, g, atol=1e-14, btol=1e-14, iter_lim=20000)[0].reshape(K - 1, -1)
    carried = lam.reshape(K - 1, -1)
    for k in range(K - 1):
        error = np.linalg.norm(carried[k] - exact[k]) / np.linalg.norm(exact[k])
        assert error <= (1e-8 if k % 2 == 0 else 0.05), (k, error)  # inner index 2j: the midpoint 2j + 1


def test_auto_start_is_multilevel_where_it_was_measured_to_pay():
    from types import SimpleNamespace

    from nric.space import MULTILEVEL_MIN_UNKNOWNS, _auto_start

    big, small = SimpleNamespace(n_free=MULTILEVEL_MIN_UNKNOWNS), SimpleNamespace(n_free=MULTILEVEL_MIN_UNKNOWNS - 1)
    assert _auto_start("kkt", 8, big) == "multilevel" and _auto_start("kkt", 16, big) == "multilevel"
    assert _auto_start("kkt", 4, big) == "linear"  # too few steps
    assert _auto_start("kkt", 9, big) == "linear"  # odd: no coarser level
    assert _auto_start("kkt", 16, small) == "linear"  # small shapes: the small solves cost more than they save
    assert _auto_start("augmented-lagrangian", 16, big) == "linear"
    A, B, F = _plate()
    r = ShapeSpace(F, n_vertices=len(A)).interpolate(A, B, 8)  # the default start is "auto"
    assert r.settings["start"] == "linear" and "start_multilevel" not in r.settings


def test_max_time_covers_the_start_solves():
    """max_time bounds the whole solve: the coarse and midpoint solves of the start stop at it too, and the full
    solve gets what they left (here nothing: it stops and says so)."""
    A, B, F = _plate()
    space = ShapeSpace(F, n_vertices=len(A))
    from nric.errors import ConvergenceWarning

    with pytest.warns(ConvergenceWarning, match="time limit"):
        r = space.interpolate(A, B, 16, start="multilevel", max_time=1e-3)
    info = r.settings["start_multilevel"]
    assert info["coarse_iterations"] == 0 and info["unconverged"] == 1 + info["midpoints"]
    assert not r.success and "time" in r.message
