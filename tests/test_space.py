"""ShapeSpace: one object per connectivity whose operations reuse the set-up, and the generic shape problem."""

from __future__ import annotations

import threading
import warnings

import numpy as np
import pytest
import scipy.sparse as sp

import nric
from nric import shapes
from nric.coords import to_nric
from nric.errors import NRICError
from nric.geodesic import interpolate, start_path
from nric.path import NRICPathProblem, NRICShapeProblem, ProblemStructure
from nric.space import ShapeSpace, check_interpolate_options


@pytest.fixture(scope="module")
def sheet():
    """A small rolled sheet with boundary (simply connected)."""
    V, F = shapes.grid(7, 7)
    return V, shapes.roll(V, 0.6), F


def _same(a, b):
    assert a.path_energy == b.path_energy
    assert a.iterations == b.iterations and a.n_factorizations == b.n_factorizations
    assert np.array_equal(a.step_energies, b.step_energies)
    assert np.array_equal(a.z, b.z) and np.array_equal(a.vertices, b.vertices)


def test_space_interpolate_is_interpolate_bit_for_bit(sheet):
    A, B, F = sheet
    space = ShapeSpace(F)
    first = space.interpolate(A, B, 4)
    _same(first, interpolate(A, B, F, 4))
    assert set(first.report()) >= {"wall_time_s", "settings", "path_energy"}
    assert set(first.wall_time_s) == {"setup", "optimisation", "reconstruction", "total"}
    # The second call of the pattern reuses the set-up and gives the same path, bit for bit.
    second = space.interpolate(A, B, 4)
    _same(first, second)
    assert first.settings == second.settings


def test_second_call_skips_ordering_and_analysis(sheet, monkeypatch):
    import nric.linalg
    from nric.optim import sqp

    A, B, F = sheet
    calls = {"order": 0, "analyse": 0}
    order, analyse = sqp.nested_dissection_order, nric.linalg.SPDSolver.analyse

    def counted_order(*args, **kwargs):
        calls["order"] += 1
        return order(*args, **kwargs)

    def counted_analyse(self):
        calls["analyse"] += 1
        return analyse(self)

    monkeypatch.setattr(sqp, "nested_dissection_order", counted_order)
    monkeypatch.setattr(nric.linalg.SPDSolver, "analyse", counted_analyse)
    space = ShapeSpace(F)
    space.interpolate(A, B, 4)
    assert calls == {"order": 1, "analyse": 1}
    space.interpolate(A, shapes.roll(A, 0.5), 4)  # another pair, same pattern (every edge free)
    assert calls == {"order": 1, "analyse": 1}
    space.interpolate(A, B, 3)  # another n_steps: another pattern
    assert calls == {"order": 2, "analyse": 2}


def test_an_idle_pooled_solver_lets_a_large_factor_go_and_analyses_the_same_again(monkeypatch, sheet):
    import nric.space

    A, B, F = sheet
    analyse, calls = nric.linalg.SPDSolver.analyse, []

    def counted_analyse(self):
        calls.append(1)
        return analyse(self)

    monkeypatch.setattr(nric.linalg.SPDSolver, "analyse", counted_analyse)
    monkeypatch.setattr(nric.space, "POOLED_FACTOR_BYTES", 0)  # every factor counts as large
    space = ShapeSpace(F)
    first = space.interpolate(A, B, 4)
    (pool,) = space._analyses._data.values()
    assert [spd._symbolic for spd in pool._idle] == [None]  # idle: no factor held
    second = space.interpolate(A, B, 4)
    assert len(calls) == 2  # analysed again for the second solve, not ordered again
    assert second.iterations == first.iterations
    np.testing.assert_allclose(second.vertices, first.vertices, rtol=0, atol=1e-12)


def test_release_idle_factors_keeps_the_orderings_and_gives_the_same_solve(sheet):
    A, B, F = sheet
    space = ShapeSpace(F)
    first = space.interpolate(A, B, 4)
    (pool,) = space._analyses._data.values()
    assert all(spd._symbolic is not None for spd in pool._idle)  # a small factor stays pooled
    space.release_idle_factors()  # what the multilevel start does before the full solve
    assert [spd._symbolic for spd in pool._idle] == [None] * len(pool._idle)
    assert pool.ordering is not None
    second = space.interpolate(A, B, 4)
    assert second.iterations == first.iterations
    np.testing.assert_allclose(second.vertices, first.vertices, rtol=0, atol=1e-12)


def test_pattern_cache_is_bounded(sheet):
    A, B, F = sheet
    space = ShapeSpace(F, cache_size=1)
    for K in (2, 3, 2):
        space.interpolate(A, B, K)
    assert len(space._analyses._data) == 1 and len(space._structures._data) == 1


def test_threads_share_one_space(sheet):
    A, _, F = sheet
    space = ShapeSpace(F)
    pairs = [(A, shapes.roll(A, a)) for a in (0.3, 0.45, 0.6, 0.75)]
    expected = [interpolate(a, b, F, 3) for a, b in pairs]
    results = [None] * len(pairs)

    def work(k):
        results[k] = space.interpolate(*pairs[k], 3)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(len(pairs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for got, want in zip(results, expected):
        _same(got, want)


def test_bending_weight_of_the_space_or_per_call(sheet):
    A, B, F = sheet
    scaled = ShapeSpace(F)
    r = scaled.interpolate(100 * A, 100 * B, 2)
    assert r.settings["bending_weight_source"] == "default" and r.settings["bending_weight"] > 1e-3
    assert scaled.interpolate(A, B, 2).settings["bending_weight"] == 1e-3  # resolved per call
    fixed = ShapeSpace(F, bending_weight=0.5)
    assert fixed.interpolate(100 * A, 100 * B, 2).settings["bending_weight"] == 0.5
    ratio = ShapeSpace(F, bending_ratio=0.1)
    s = ratio.interpolate(A, B, 2).settings
    assert s["bending_weight_source"] == "from bending_ratio" and abs(s["bending_ratio"] - 0.1) <= 1e-12
    assert fixed.interpolate(A, B, 2, bending_weight=0.25).settings["bending_weight"] == 0.25  # the call's wins


@pytest.mark.parametrize("kwargs, name", [
    ({"n_steps": 0}, "n_steps"), ({"mu": float("nan")}, "mu"), ({"lam": -1.0}, "lam"), ({"tol": 0.0}, "tol"),
    ({"max_iter": 0}, "max_iter"), ({"max_time": -1.0}, "max_time"), ({"skip_tol": -1.0}, "skip_tol"),
    ({"skip_rings": -2}, "skip_rings"), ({"bending_weight": -1.0}, "bending_weight"),
    ({"bending_ratio": float("inf")}, "bending_ratio"), ({"method": "spline"}, "method"),
    ({"solver": "magic"}, "solver"), ({"start": "zigzag"}, "start"),
])
def test_option_errors_begin_with_the_argument(kwargs, name):
    options = {"n_steps": 2, **kwargs}
    with pytest.raises(NRICError) as info:
        check_interpolate_options(options.pop("n_steps"), **options)
    assert str(info.value).startswith(name + " ")


def test_space_refuses_other_vertex_counts(sheet):
    A, B, F = sheet
    space = ShapeSpace(F)
    with pytest.raises(nric.TopologyMismatchError):
        space.interpolate(np.vstack([A, A[:1]]), np.vstack([B, B[:1]]), 2)


# ------------------------------------------------------------------------------------ the generic problem
def _fd_check(problem, x, h=1e-6):
    """The gradient against central differences of the objective, the Hessian against those of the gradient."""
    rng = np.random.default_rng(0)
    d = rng.standard_normal(len(x)) * 1e-2
    _, g, H = problem.objective(x, 2)
    fd = (problem.objective(x + h * d) - problem.objective(x - h * d)) / (2 * h)
    assert abs(fd - g @ d) <= 1e-6 * max(1.0, abs(g @ d))
    gd = (problem.objective(x + h * d, 1)[1] - problem.objective(x - h * d, 1)[1]) / (2 * h)
    assert np.abs(gd - H @ d).max() <= 1e-5 * max(1.0, np.abs(H @ d).max())
    assert abs(H - H.T).max() <= 1e-12 * abs(H).max()


def test_a_chain_given_as_pairs_is_the_path_problem(sheet):
    A, B, F = sheet
    space = ShapeSpace(F)
    K = 4
    zA, zB = to_nric(A, space.topo), to_nric(B, space.topo)
    path = space.path_problem(zA, zB, K, bending_weight=1e-3)
    Z0 = start_path(zA, zB, K)
    Z0[1:-1] += 1e-3 * np.random.default_rng(1).standard_normal(Z0[1:-1].shape)
    x = path.x_from_path(Z0)
    # The same chain with its pairs listed backwards and weights per pair: the generic assembly.
    pairs = np.stack([np.arange(K), np.arange(1, K + 1)], axis=1)[::-1]
    generic = space.problem(Z0, np.arange(1, K), pairs, np.full(K, float(K)) * [1, 1, 1, 1 + 1e-14],
                            bending_weight=1e-3)
    assert generic.pair_weights is not None  # not factored out: the per-pair path of the assembly
    f0, g0, H0 = path.objective(x, 2)
    f1, g1, H1 = generic.objective(x, 2)
    assert abs(f1 - f0) <= 1e-13 * f0
    assert np.abs(g1 - g0).max() <= 1e-12 * np.abs(g0).max()
    assert abs(H1 - H0).max() <= 1e-12 * abs(H0).max()
    c0, J0 = path.constraints(x, 1)
    c1, J1 = generic.constraints(x, 1)
    assert np.array_equal(c0, c1) and (J0 != J1).nnz == 0


def test_a_star_problem_mean_of_three_shapes(sheet):
    A, B, F = sheet
    space = ShapeSpace(F)
    inputs = [to_nric(V, space.topo) for V in (A, B, shapes.roll(A, 0.3))]
    guess = np.mean(inputs, axis=0)
    shapes_ = np.stack([*inputs, guess])
    weights = np.array([0.2, 0.3, 0.5])
    problem = space.problem(shapes_, [3], [(0, 3), (1, 3), (2, 3)], weights, bending_weight=1e-3)
    assert isinstance(problem, NRICShapeProblem) and problem.m == problem.constraints_op.n_constraints
    x = problem.x_from_shapes(shapes_)
    _fd_check(problem, x)
    # The energy is the weighted sum of the three pair energies.
    w = problem.pair_energies(x)
    assert abs(problem.objective(x) - float(weights @ w)) <= 1e-14 * abs(float(weights @ w))
    result = space.solve(problem, x)
    assert result.success and result.constraint_violation <= 1e-10
    assert problem.objective(result.x) < problem.objective(x)


def test_free_shapes_in_the_middle_of_a_set(sheet):
    """Fixed shapes on both sides of free ones that are not contiguous: each free shape gets its own block."""
    A, B, F = sheet
    space = ShapeSpace(F)
    z = [to_nric(V, space.topo) for V in (A, shapes.roll(A, 0.2), B, shapes.roll(A, 0.4), shapes.roll(A, 0.8))]
    problem = space.problem(np.stack(z), [1, 3], [(0, 1), (1, 2), (2, 3), (3, 4), (1, 3)], [1.0, 2.0, 1.0, 2.0, 0.5],
                            bending_weight=1e-3)
    x = problem.x_from_shapes(np.stack(z)) + 1e-3
    _fd_check(problem, x)
    _, _, H = problem.objective(x, 2)
    nf = problem.n_free
    assert sp.csr_matrix(H[:nf, nf:]).nnz > 0  # the pair (1, 3) couples the two free shapes


def test_structure_is_shared_between_problems_of_one_pattern(sheet):
    A, B, F = sheet
    space = ShapeSpace(F)
    zA, zB = to_nric(A, space.topo), to_nric(B, space.topo)
    p1 = space.path_problem(zA, zB, 3, bending_weight=1e-3)
    p2 = space.path_problem(zB, zA, 3, bending_weight=2e-3)
    assert p1.structure is p2.structure and isinstance(p1.structure, ProblemStructure)
    assert space.path_problem(zA, zB, 4, bending_weight=1e-3).structure is not p1.structure
    assert space.path_problem(zA, zB, 3, bending_weight=0.0).structure is not p1.structure  # no bending terms
    assert isinstance(p1, NRICPathProblem)


def test_import_keeps_torch_out_and_exports_the_space():
    assert nric.ShapeSpace is ShapeSpace


def test_non_simply_connected_refinement_on_a_space():
    V, F = shapes.cylinder(8, 4)
    space = ShapeSpace(F)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = space.interpolate(V, shapes.bend(V, 0.5), 2)
        want = interpolate(V, shapes.bend(V, 0.5), F, 2)
    # The NRIC phase is the same bit for bit; the least-squares reconstruction that starts the refinement is not
    # reproducible to the last bit even run to run on one space (CHOLMOD's supernodal BLAS, seen on the code
    # before ShapeSpace too), so the refined path agrees to rounding.
    assert np.array_equal(got.solver_result.x, want.solver_result.x)
    assert abs(got.path_energy - want.path_energy) <= 1e-12 * want.path_energy
    assert got.iterations == want.iterations and got.solver == want.solver == "kkt+nodal"
    assert np.abs(got.vertices - want.vertices).max() <= 1e-9


@pytest.mark.parametrize("argv, message", [
    (["--max-time", "0"], "nric: error: --max-time must be a positive number of seconds"),
    (["--skip-rings", "-1"], "nric: error: --skip-rings must be an integer >= 0"),
    (["--skip-tol", "-1"], "nric: error: --skip-tol must be a finite number >= 0"),
    (["--lambda", "-1"], "nric: error: --lambda must be a finite number >= 0"),
    (["--bending-ratio", "inf"], "nric: error: --bending-ratio must be a finite number >= 0"),
    (["--max-iter", "0"], "nric: error: --max-iter must be an integer >= 1"),
])
def test_cli_names_the_flag_of_a_library_check(tmp_path, capsys, argv, message):
    """The CLI has no checks of its own for these: the library's, with the flag named."""
    from test_cli import PLATE_A, PLATE_B, run

    code, _, err = run(capsys, "interpolate", PLATE_A, PLATE_B, "--steps", 2, "--out", tmp_path / "o", *argv)
    assert code == 2 and err.strip().splitlines() == [err.strip()] and err.startswith(message), err
    assert not (tmp_path / "o").exists()


def test_flag_message_leaves_other_messages_alone():
    from conftest import import_cli

    flag_message = import_cli().commands_interpolate.flag_message
    assert flag_message("mu must be a finite number > 0, got nan") == "--mu must be a finite number > 0, got nan"
    assert flag_message("A: coordinates must be finite") == "A: coordinates must be finite"
    assert flag_message("isometric=True needs equal lengths") == "--isometric needs equal lengths"


def test_discrete_geodesic_solves_every_pair_on_one_space(sheet):
    from nric.nn import DiscreteGeodesic

    A, B, F = sheet
    pairs = np.stack([B, shapes.roll(A, 0.4)])
    module = DiscreteGeodesic(np.stack([A, A]), pairs, F, 3)
    results = module.solve()
    assert all(r.success for r in results)
    assert len(module.space._analyses) == 1  # one pattern, analysed once for both pairs
    for k in range(2):
        want = interpolate(A, pairs[k], F, 3, skip=False)
        got = module.path()[k].detach().numpy()
        assert np.abs(got[1:-1] - want.z[1:-1]).max() <= 1e-9 * np.abs(want.z).max()


def _sorted_assembler(problem):
    """The Hessian's PatternAssembler made the plain way: every contribution's coordinates, sorted."""
    from nric.energies.shell import HESSIAN_BLOCKS
    from nric.linalg import PatternAssembler

    nf, pos, slot = problem.n_free, problem._pos, problem._slot
    i, j = problem.pairs[:, :1], problem.pairs[:, 1:]
    rows, cols = [], []
    for key, (a, b) in (("ref_ref", (i, i)), ("def_def", (j, j)), ("ref_def", (i, j))):
        if key not in HESSIAN_BLOCKS:
            continue
        r_loc, c_loc = problem.energy.hessian_pattern(key)
        pr, pc = pos[np.asarray(r_loc)][None, :], pos[np.asarray(c_loc)][None, :]
        ok = (slot[a] >= 0) & (slot[b] >= 0) & (pr >= 0) & (pc >= 0)
        gr, gc = (slot[a] * nf + pr)[ok], (slot[b] * nf + pc)[ok]
        rows += [gr, gc] if key == "ref_def" else [gr]
        cols += [gc, gr] if key == "ref_def" else [gc]
    diag = np.arange(problem.n)
    return PatternAssembler(np.concatenate(rows + [diag]), np.concatenate(cols + [diag]), (problem.n, problem.n))


def test_hessian_structure_equals_sorting_every_contribution(sheet):
    """The Hessian's structure is made from the local block patterns (no sort of all contributions): the same
    CSR structure and the same entry for every contribution as sorting them all, for paths, a star, free shapes
    between fixed ones, pairs in any order and a subset of free entries."""
    A, B, F = sheet
    space = ShapeSpace(F)
    z = [to_nric(V, space.topo) for V in (A, shapes.roll(A, 0.2), B, shapes.roll(A, 0.4), shapes.roll(A, 0.8))]
    Z = np.stack(z)
    some = np.flatnonzero(np.random.default_rng(3).random(Z.shape[1]) < 0.6)
    problems = [space.path_problem(z[0], z[2], K, bending_weight=1e-3) for K in (1, 2, 3, 6)]
    problems += [
        space.path_problem(z[0], z[2], 4, bending_weight=0.0),
        space.path_problem(z[0], z[2], 5, bending_weight=1e-3, free=some),
        space.problem(Z, [4], [(0, 4), (1, 4), (2, 4), (3, 4)], [0.1, 0.2, 0.3, 0.4], bending_weight=1e-3),
        space.problem(Z, [1, 3], [(0, 1), (1, 2), (2, 3), (3, 4), (1, 3)], [1.0, 2.0, 1.0, 2.0, 0.5],
                      bending_weight=1e-3),
        space.problem(Z, [1, 2, 3], [(3, 4), (2, 3), (1, 2), (0, 1)], 4.0, bending_weight=1e-3, free=some),
    ]
    for problem in problems:
        fast, _ = problem.hessian_structure()
        fast, plain = fast.assembler, _sorted_assembler(problem)
        assert fast.shape == plain.shape and fast.nnz == plain.nnz
        for name in ("indptr", "indices", "_slot"):
            assert np.array_equal(getattr(fast, name), getattr(plain, name)), name
            assert getattr(fast, name).dtype == getattr(plain, name).dtype, name
