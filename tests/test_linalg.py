"""Sparse assembly and the SPD factorisation backends (nric.linalg)."""

import numpy as np
import pytest
import scipy.sparse as sp

from nric.linalg import (
    NotPositiveDefiniteError,
    PatternAssembler,
    SPDSolver,
    available_spd_backends,
    nested_dissection_order,
)


def _laplacian_2d(k, shift=0.1):
    """SPD 5-point Laplacian on a k x k grid plus ``shift I``."""
    T = sp.diags([-np.ones(k - 1), 2 * np.ones(k), -np.ones(k - 1)], [-1, 0, 1])
    eye = sp.identity(k)
    return (sp.kron(T, eye) + sp.kron(eye, T) + shift * sp.identity(k * k)).tocsr()


def test_pattern_assembler_sums_duplicates_into_a_fixed_pattern():
    rows, cols = np.array([0, 1, 0, 2, 0]), np.array([0, 1, 0, 2, 2])
    asm = PatternAssembler(rows, cols, (3, 3))
    A = asm.assemble([1.0, 2.0, 3.0, 4.0, 5.0])
    np.testing.assert_array_equal(A.toarray(), [[4, 0, 5], [0, 2, 0], [0, 0, 4]])
    zero = asm.assemble(np.zeros(5))
    assert zero.nnz == asm.nnz == 4  # explicit zeros keep the structure


@pytest.mark.parametrize("backend", available_spd_backends())
def test_spd_solver_solves_and_detects_indefinite_matrices(backend):
    A = _laplacian_2d(12)
    rng = np.random.default_rng(0)
    b = rng.standard_normal(A.shape[0])
    solver = SPDSolver(backend, ordering=nested_dissection_order(A))
    x = solver.factorize(A).solve(b)
    np.testing.assert_allclose(A @ x, b, rtol=0, atol=1e-10 * np.abs(b).max())
    with pytest.raises(NotPositiveDefiniteError):
        solver.factorize(A - 1.0 * sp.identity(A.shape[0], format="csr"))
    # a failed attempt leaves the solver usable
    x = solver.factorize(2 * A).solve(b)
    np.testing.assert_allclose(2 * A @ x, b, rtol=0, atol=1e-10 * np.abs(b).max())
    assert solver.n_factorizations == 3


@pytest.mark.skipif("cvxopt" not in available_spd_backends(), reason="cvxopt not installed")
def test_cvxopt_reuses_its_analysis_when_entries_cancel_or_return():
    """Sparse sums drop entries that cancel to zero: a matrix missing a few entries of the analysed structure
    must reuse that analysis (same symbolic factor), and one with new entries grows it, with right solves."""
    A = _laplacian_2d(10)
    n = A.shape[0]
    b = np.linspace(1.0, 2.0, n)
    thin = A.tolil()
    thin[3, 4] = thin[4, 3] = 0.0
    thin = sp.csr_matrix(thin)
    thin.eliminate_zeros()
    assert thin.nnz == A.nnz - 2

    solver = SPDSolver("cvxopt")
    solver.factorize(A)
    analysed = solver._symbolic[4]
    for M in (thin, A, thin):
        x = solver.factorize(M).solve(b)
        np.testing.assert_allclose(M @ x, b, atol=1e-11)
        assert solver._symbolic[4] is analysed

    wider = A.tolil()
    wider[0, n - 1] = wider[n - 1, 0] = -0.05
    wider = sp.csr_matrix(wider)
    x = solver.factorize(wider).solve(b)
    np.testing.assert_allclose(wider @ x, b, atol=1e-11)
    grown = solver._symbolic[4]
    assert grown is not analysed
    x = solver.factorize(A).solve(b)  # the grown analysis holds A too
    np.testing.assert_allclose(A @ x, b, atol=1e-11)
    assert solver._symbolic[4] is grown


@pytest.mark.skipif("cvxopt" not in available_spd_backends(), reason="cvxopt not installed")
def test_cvxopt_expected_pattern_is_analysed_from_the_first_factorisation():
    A = _laplacian_2d(8)
    thin = A.tolil()
    thin[1, 2] = thin[2, 1] = 0.0
    thin = sp.csr_matrix(thin)
    thin.eliminate_zeros()
    solver = SPDSolver("cvxopt")
    solver.expect_pattern(A)
    b = np.ones(A.shape[0])
    x = solver.factorize(thin).solve(b)
    np.testing.assert_allclose(thin @ x, b, atol=1e-11)
    analysed = solver._symbolic[4]
    x = solver.factorize(A).solve(b)
    np.testing.assert_allclose(A @ x, b, atol=1e-11)
    assert solver._symbolic[4] is analysed


def test_superlu_orders_for_the_expected_pattern_not_the_first_matrix():
    # The Hessian of L at zero multipliers lacks every constraint term; an ordering made for that thinner
    # graph cost the SuperLU fallback 3.8 s instead of 0.3 s per factorisation on plate121 K = 14.
    A = _laplacian_2d(12)
    first = sp.diags(A.diagonal()).tocsr()  # all coupling missing
    solver = SPDSolver("superlu")
    solver.expect_pattern(A)
    b = np.ones(A.shape[0])
    np.testing.assert_allclose(first @ solver.factorize(first).solve(b), b, atol=1e-12)
    reference = SPDSolver("superlu")
    reference.factorize(A)
    np.testing.assert_array_equal(solver._perm, reference._perm)
    np.testing.assert_allclose(A @ solver.factorize(A).solve(b), b, atol=1e-11)


def test_nested_dissection_order_is_a_permutation_and_keeps_groups_together():
    pytest.importorskip("pymetis")
    A = _laplacian_2d(9)
    n = A.shape[0]
    perm = nested_dissection_order(A)
    np.testing.assert_array_equal(np.sort(perm), np.arange(n))
    groups = np.arange(n) // 3
    perm = nested_dissection_order(A, groups)
    np.testing.assert_array_equal(np.sort(perm), np.arange(n))
    assert np.all(np.diff(groups[perm].reshape(-1, 3), axis=1) == 0)


def test_large_orderings_are_cached_on_disk_and_recomputed_when_damaged(tmp_path, monkeypatch):
    pytest.importorskip("pymetis")
    import nric.linalg as linalg

    monkeypatch.setenv("NRIC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(linalg, "_CACHED_ORDER_MIN_NNZ", 1)
    A = _laplacian_2d(15)
    first = nested_dissection_order(A)
    files = list((tmp_path / "cache").glob("metis-nd-*.npy"))
    assert len(files) == 1
    np.testing.assert_array_equal(np.load(files[0]), first)  # METIS is deterministic: the cache holds its result
    import pymetis

    def no_metis(*args, **kwargs):
        raise AssertionError("METIS ran although the ordering is cached")

    with monkeypatch.context() as patched:
        patched.setattr(pymetis, "nested_dissection", no_metis)
        np.testing.assert_array_equal(nested_dissection_order(A), first)
    files[0].write_bytes(b"not an array")
    np.testing.assert_array_equal(nested_dissection_order(A), first)  # a damaged entry is recomputed
    np.testing.assert_array_equal(np.load(files[0]), first)
    monkeypatch.setattr(linalg, "_CACHED_ORDERS_KEPT", 2)
    for k in (16, 17, 18):
        nested_dissection_order(_laplacian_2d(k))
    assert len(list((tmp_path / "cache").glob("metis-nd-*.npy"))) == 2  # bounded
    monkeypatch.setenv("NRIC_CACHE_DIR", "off")
    assert linalg.order_cache_dir() is None
    np.testing.assert_array_equal(nested_dissection_order(A), first)


def test_kkt_ordering_of_few_shapes_keeps_each_unknowns_copies_together():
    """A KKT matrix of at most three shapes (above the size where METIS orders every unknown) is ordered by one
    shape's graph, each unknown with its copies in the other shapes; more shapes get METIS on the whole graph."""
    pytest.importorskip("pymetis")
    pytest.importorskip("cvxopt")
    from types import SimpleNamespace

    from nric.linalg import SPDSolver
    from nric.optim.sqp import _FULL_ORDERING_SIZE, analyse_kkt

    shape = _laplacian_2d(85)
    nf = shape.shape[0]
    for n_shapes, together in ((3, True), (5, False)):
        chain = sp.diags([np.ones(n_shapes - 1), 2 * np.ones(n_shapes), np.ones(n_shapes - 1)], [-1, 0, 1])
        H = sp.kron(chain, shape, format="csr") + sp.identity(n_shapes * nf)
        assert H.shape[0] >= _FULL_ORDERING_SIZE
        problem = SimpleNamespace(n_free=nf, dof_groups=np.arange(n_shapes * nf))
        spd = analyse_kkt(problem, H, None, None, SPDSolver("cvxopt"), analyse=False)
        perm = spd.ordering
        np.testing.assert_array_equal(np.sort(perm), np.arange(n_shapes * nf))
        grouped = bool(np.all(np.diff((perm % nf).reshape(-1, n_shapes), axis=1) == 0))
        assert grouped == together
