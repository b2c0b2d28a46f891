"""PCG with the V-cycle in time (nric.time_multigrid) as the linear solver of the KKT-Newton path solve."""

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import REPO

from nric.errors import NRICError
from nric.io import load_mesh
from nric.linalg import NotPositiveDefiniteError
from nric.optim import kkt_newton
from nric.optim.sqp import _AugmentedSystem
from nric.space import ShapeSpace, check_interpolate_options, to_nric
from nric.time_multigrid import TimeMultigridSolver, pcg, time_grids, time_interpolation


def _pair(name):
    files = {"plate": ("plate/plate_rolledA.ply", "plate/plate_rolledB.ply"),
             "bar": ("bar/bar_straight.ply", "bar/bar_twisted.ply")}[name]
    A, F = load_mesh(REPO / "data" / files[0])
    B, _ = load_mesh(REPO / "data" / files[1])
    return A, B, F


@pytest.fixture(scope="module")
def first_step():
    """The first Newton step's M = H_f + rho J^T J of the plate, K = 8, at the linear blend (zero multipliers,
    the library's rho rule), with the problem."""
    from nric.geodesic import start_path

    A, B, F = _pair("plate")
    space = ShapeSpace(F, n_vertices=len(A))
    zA, zB = to_nric(A, space.topo), to_nric(B, space.topo)
    K = 8
    problem = space.path_problem(zA, zB, K, bending_weight=space.resolve_weight(A, B, None, None)["bending_weight"])
    x0 = problem.x_from_path(start_path(zA, zB, K, "linear"))
    _, _, H = problem.objective(x0, 2)
    _, J = problem.constraints(x0, 1)
    system = _AugmentedSystem(H, None, J)
    system.new_iterate(J)
    rho = system.choose_rho(H, None, 1e4)
    M = system.assemble(H, None, rho, 0.0)
    problem.x_start = x0
    return problem, M, J, rho


def _reference_interpolation(K, Kc):
    """The research prototype's loop (/tmp/research17/precond.py, interp)."""
    c = np.round(np.arange(Kc + 1) * K / Kc).astype(int)
    W = np.zeros((K - 1, Kc - 1))
    for j in range(Kc):
        a, b = c[j], c[j + 1]
        for k in range(a, b + 1):
            t = (k - a) / (b - a)
            if 1 <= k <= K - 1:
                if 1 <= j <= Kc - 1:
                    W[k - 1, j - 1] = max(W[k - 1, j - 1], 1 - t)
                if 1 <= j + 1 <= Kc - 1:
                    W[k - 1, j] = max(W[k - 1, j], t)
    return W


@pytest.mark.parametrize("K", [3, 4, 5, 7, 8, 14, 16, 33])
def test_time_interpolation_nested_hats(K):
    for Kc in sorted({(K + 1) // 2, max(2, (K + 3) // 4)}):  # halved, and the default coarsening by four
        W = time_interpolation(K, Kc)
        np.testing.assert_array_equal(W, _reference_interpolation(K, Kc))
        # each fine node between two consecutive coarse nodes: W^T T W of a tridiagonal T is tridiagonal again
        T = np.diag(np.ones(K - 1)) + np.diag(np.ones(K - 2), 1) + np.diag(np.ones(K - 2), -1)
        C = W.T @ T @ W
        assert np.all(np.triu(C, 2) == 0)


def test_default_time_grids_coarsen_by_four():
    assert [time_grids(K) for K in (2, 3, 4, 5, 8, 14, 16, 32)] == [[2], [3], [4], [5, 2], [8, 2], [14, 4, 2],
                                                                  [16, 4, 2], [32, 8, 2]]
    assert time_grids(8, coarsening=2) == [8, 4, 2]


def test_coarse_operator_is_the_kkt_coarse_operator(first_step, monkeypatch):
    """The block-wise coarse level equals P^T H_L P + rho sum_j J_c,j^T J_c,j / N_j formed from whole-path
    products (what the research prototype did); halving the grid, so that the coarse level has several blocks."""
    import nric.time_multigrid

    monkeypatch.setattr(nric.time_multigrid, "COARSENING", 2)
    problem, M, J, rho = first_step
    solver = TimeMultigridSolver.for_problem(problem)
    solver.keep_blocks = True
    factor = solver.factorize(M, J, rho)
    assert solver.levels_used == [8, 4, 2]
    nb, nf, mb = solver.layout
    W = time_interpolation(8, 4)
    P = sp.kron(sp.csr_matrix(W), sp.identity(nf), format="csr")
    H = M - rho * (J.T @ J)
    w1 = W.sum(axis=1)
    Jb = [J[k * mb:(k + 1) * mb, k * nf:(k + 1) * nf] for k in range(nb)]
    N = W.T @ w1
    Jc = [sum(W[k, j] * w1[k] * Jb[k] for k in range(nb)) for j in range(3)]
    Ac = (P.T @ H @ P + rho * sp.block_diag([Jc[j].T @ Jc[j] / N[j] for j in range(3)])).toarray()
    lev = factor.levels[1]
    blocks = [[None] * 3 for _ in range(3)]
    for k in range(3):
        blocks[k][k] = lev.diag[k]
        if k < 2:
            blocks[k][k + 1], blocks[k + 1][k] = lev.upper[k], lev.lower[k]
    mine = sp.bmat(blocks).toarray()
    assert np.abs(mine - Ac).max() <= 1e-10 * np.abs(Ac).max()
    # and the fine level holds M's blocks
    fine = factor.levels[0]
    X = np.random.default_rng(3).standard_normal((nb, nf))
    assert np.abs(fine.matvec(X).reshape(-1) - M @ X.reshape(-1)).max() <= 1e-12 * np.abs(M).max() * np.abs(X).max()


def test_vcycle_is_symmetric_positive_definite(first_step):
    problem, M, J, rho = first_step
    factor = TimeMultigridSolver.for_problem(problem).factorize(M, J, rho)
    rng = np.random.default_rng(0)
    for _ in range(3):
        x, y = rng.standard_normal(M.shape[0]), rng.standard_normal(M.shape[0])
        Bx, By = factor.precondition(x), factor.precondition(y)
        assert abs(x @ By - y @ Bx) <= 1e-12 * np.linalg.norm(x) * np.linalg.norm(By)
        assert x @ Bx > 0 and y @ By > 0


@pytest.mark.parametrize("tol", [1e-6, 1e-10])
def test_pcg_solves_to_the_tolerance(first_step, tol):
    problem, M, J, rho = first_step
    solver = TimeMultigridSolver.for_problem(problem)
    factor = solver.factorize(M, J, rho)
    factor.tol = tol
    rng = np.random.default_rng(1)
    for b in (rng.standard_normal(M.shape[0]), J.T @ rng.standard_normal(J.shape[0])):
        x = factor.solve(b)
        assert np.linalg.norm(b - M @ x) <= 10 * tol * np.linalg.norm(b)
    # K-independent counts (the research: 8-11 to 1e-10); far fewer than block Gauss-Seidel alone (~24 at K = 8)
    assert 0 < factor.n_iterations <= 2 * 14 and solver.n_krylov_iterations == factor.n_iterations
    assert factor.n_unconverged == 0


def test_indefinite_block_is_detected(first_step):
    """A shift past the smallest eigenvalue of a diagonal block: its factorisation fails, which proves M is
    not positive definite (a principal submatrix)."""
    problem, M, J, rho = first_step
    nf = problem.n_free
    block = M[:nf, :nf].toarray()
    lowest = np.linalg.eigvalsh(block)[0]
    assert lowest > 0
    shifted = (M - 1.01 * lowest * sp.identity(M.shape[0])).tocsr()
    with pytest.raises(NotPositiveDefiniteError):
        TimeMultigridSolver.for_problem(problem).factorize(shifted, J, rho)


@pytest.mark.parametrize("backend", ["auto", "superlu"])
def test_indefinite_with_spd_blocks_is_detected_by_pcg(backend):
    """Block tridiagonal 2 I / -1.8 I: every block SPD, M indefinite (eigenvalues 2 - 3.6 cos(k pi / 8));
    PCG's curvature test reports it."""
    nb, nf = 7, 5
    D, O = 2.0 * np.eye(nf), -1.8 * np.eye(nf)
    M = sp.bmat([[D if i == j else (O if abs(i - j) == 1 else None) for j in range(nb)] for i in range(nb)],
                format="csr")
    assert np.linalg.eigvalsh(M.toarray())[0] < 0
    solver = TimeMultigridSolver(backend, n_blocks=nb, block_size=nf, constraint_block=0)
    factor = solver.factorize(M)
    with pytest.raises(NotPositiveDefiniteError, match="p\\^T M p"):
        factor.solve(np.random.default_rng(2).standard_normal(nb * nf))
    # and the SPD neighbour (off-diagonal -0.9 I) solves
    M_spd = sp.bmat([[D if i == j else (0.5 * O if abs(i - j) == 1 else None) for j in range(nb)]
                     for i in range(nb)], format="csr")
    b = np.ones(nb * nf)
    x, it = pcg(M_spd, b, solver.factorize(M_spd).precondition, 1e-12, 100)
    assert it > 0 and np.linalg.norm(M_spd @ x - b) <= 1e-11 * np.linalg.norm(b)


def test_negative_curvature_in_a_solve_runs_the_inertia_correction(first_step):
    """kkt_newton treats NotPositiveDefiniteError from a solve like a failed factorisation: the next attempt is
    shifted, and the solve still converges."""
    problem = first_step[0]

    class Flaky(TimeMultigridSolver):
        raised = 0

        def factorize_parts(self, H, HC, J, rho, shift=0.0):  # what kkt_newton calls
            factor = super().factorize_parts(H, HC, J, rho, shift)
            if not Flaky.raised:
                Flaky.raised = 1

                def solve(b):
                    raise NotPositiveDefiniteError("PCG: p^T M p <= 0 (simulated)")

                factor.solve = solve
            return factor

    res = kkt_newton(problem, problem.x_start, spd=Flaky.for_problem(problem), warn=False)
    assert Flaky.raised and res.success and res.stats.max_shift > 0


def test_factorize_parts_is_factorize_of_the_assembled_matrix(first_step):
    """The blocks read from H, HC and each shape's J_k^T J_k are those of the assembled M = H - HC + rho J^T J +
    shift I: the two factors give the same preconditioner and the same M products."""
    problem, _, J, rho = first_step
    x0 = problem.x_start
    _, _, H = problem.objective(x0, 2)
    lam = np.random.default_rng(3).standard_normal(problem.m) * 1e-2
    HC = problem.constraint_hessian(x0, lam)
    system = _AugmentedSystem(H, HC, J)
    system.new_iterate(J)
    shift = 1e-3 * system.mean_abs_diagonal(H, HC)
    M = system.assemble(H, HC, rho, shift)
    whole = TimeMultigridSolver.for_problem(problem).factorize(M, J, rho)
    solver = TimeMultigridSolver.for_problem(problem)
    parts = solver.factorize_parts(H, HC, J, rho, shift)
    assert len(solver._block_maps["HC"][-1]) == 1  # block diagonal, every block alike: one block's map
    assert len(solver._block_maps["H"][-1]) == 4
    r = np.random.default_rng(4).standard_normal(M.shape[0])
    assert np.allclose(parts.matvec(r), M @ r, rtol=1e-13, atol=1e-13 * float(np.abs(M @ r).max()))
    a, b = whole.precondition(r), parts.precondition(r)
    assert np.linalg.norm(a - b) <= 1e-10 * np.linalg.norm(a)
    lean = _AugmentedSystem(H, HC, J, form_gram=False)
    lean.new_iterate(J)
    assert lean.JtJ is None
    assert lean.mean_gram_diagonal == pytest.approx(system.mean_gram_diagonal, rel=1e-13)


@pytest.mark.parametrize("name", ["plate", "bar"])
def test_multigrid_interpolation_matches_direct(name):
    A, B, F = _pair(name)
    space = ShapeSpace(F, n_vertices=len(A))
    direct = space.interpolate(A, B, 8, linear_solver="direct")
    mg = space.interpolate(A, B, 8, linear_solver="multigrid")
    assert direct.success and mg.success
    assert abs(mg.path_energy - direct.path_energy) <= 1e-10 * direct.path_energy
    assert mg.max_integrability_violation <= 1e-9
    assert mg.settings["linear_solver"] == "multigrid" and direct.settings["linear_solver"] == "direct"
    stats = mg.settings["linear_solver_stats"]
    assert stats["pcg_iterations"] > 0 and stats["pcg_unconverged_solves"] == 0 and stats["time_levels"] == [8, 2]
    assert mg.solver_result.stats.n_krylov_iterations == stats["pcg_iterations"]
    assert direct.solver_result.stats.n_krylov_iterations == 0
    report = mg.report()
    assert report["settings"]["linear_solver_reason"].startswith("asked for")


@pytest.mark.parametrize("name", ["plate", "bar"])
def test_multigrid_steps_are_newton_steps(name):
    """With the direct factor's penalty the inexact (PCG) steps converge like the exact ones: at most one Newton
    step more. The multigrid's own, 100 times larger penalty takes other (equally valid) steps to the same
    solution. (Newton steps against Newton steps: the direct solve without its chord steps, which the multigrid
    does not take.)"""
    from nric.geodesic import start_path
    from nric.optim.sqp import DEFAULT_RHO_RATIO

    A, B, F = _pair(name)
    space = ShapeSpace(F, n_vertices=len(A))
    zA, zB = to_nric(A, space.topo), to_nric(B, space.topo)
    problem = space.path_problem(zA, zB, 8, bending_weight=space.resolve_weight(A, B, None, None)["bending_weight"])
    x0 = problem.x_from_path(start_path(zA, zB, 8, "linear"))
    direct = space.kkt_newton(problem, x0, warn=False, chord_steps=False)
    same_rho = kkt_newton(problem, x0, spd=TimeMultigridSolver.for_problem(problem), rho_ratio=DEFAULT_RHO_RATIO,
                          warn=False)
    own_rho = kkt_newton(problem, x0, spd=TimeMultigridSolver.for_problem(problem), warn=False)
    assert direct.success and same_rho.success and own_rho.success
    assert direct.stats.n_iterations <= same_rho.stats.n_iterations <= direct.stats.n_iterations + 1
    assert TimeMultigridSolver.rho_ratio > DEFAULT_RHO_RATIO
    for res in (same_rho, own_rho):
        assert abs(res.fun - direct.fun) <= 1e-10 * abs(direct.fun)


def test_auto_is_direct_and_bad_names_are_refused():
    A, B, F = _pair("plate")
    r = ShapeSpace(F, n_vertices=len(A)).interpolate(A, B, 4)
    assert r.settings["linear_solver"] == "direct" and r.settings["linear_solver_reason"].startswith("auto")
    with pytest.raises(NRICError, match="linear_solver"):
        check_interpolate_options(4, linear_solver="cg")


def test_space_solve_takes_the_linear_solver(first_step):
    problem = first_step[0]
    A, B, F = _pair("plate")
    space = ShapeSpace(F, n_vertices=len(A))
    mg = space.solve(problem, problem.x_start, linear_solver="multigrid")
    direct = space.solve(problem, problem.x_start)
    assert mg.success and mg.stats.n_krylov_iterations > 0 and direct.stats.n_krylov_iterations == 0
    assert abs(mg.fun - direct.fun) <= 1e-10 * direct.fun
    with pytest.raises(NRICError, match="linear_solver"):
        space.solve(problem, problem.x_start, linear_solver="auto")


def test_chunked_derivatives_equal_the_batched_ones(first_step, monkeypatch):
    """The path problem evaluates its Hessians in chunks of pairs and shapes on large meshes (nric.path._chunk):
    the same values as in one batch, to rounding (the plate K = 8 in chunks of 3)."""
    import nric.path

    problem = first_step[0]
    x = problem.x_start + 1e-3 * np.random.default_rng(5).standard_normal(problem.n)
    lam = np.random.default_rng(6).standard_normal(problem.m) * 1e-2
    f1, g1, H1 = problem.objective(x, 2)
    HC1 = problem.constraint_hessian(x, lam)
    monkeypatch.setattr(nric.path, "_CHUNK_ENTRIES", 3 * problem.shape_size)
    assert problem._chunk() == 3 < len(problem.pairs)
    f2, g2, H2 = problem.objective(x, 2)
    HC2 = problem.constraint_hessian(x, lam)
    assert f2 == pytest.approx(f1, rel=1e-14) and np.allclose(g2, g1, rtol=1e-14, atol=1e-15 * np.abs(g1).max())
    for A, B in ((H1, H2), (HC1, HC2)):
        assert np.array_equal(A.indptr, B.indptr) and np.array_equal(A.indices, B.indices)
        assert np.allclose(B.data, A.data, rtol=1e-14, atol=1e-14 * np.abs(A.data).max())


def test_tracked_minres_is_scipys_minres_and_carries_the_linear_image():
    """The Schur MINRES of an iterative M^-1 (sqp._minres_tracked): scipy's iterates from the same start, on a
    singular and slightly inconsistent system like the Schur complement of redundant constraints, and ``u(d)``
    built along with ``d`` for a linear ``u``."""
    from scipy.sparse.linalg import LinearOperator, minres

    from nric.optim.sqp import _minres_tracked

    rng = np.random.default_rng(4)
    n, rank = 60, 54
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    S = (Q[:, :rank] * np.geomspace(1e-3, 1.0, rank)) @ Q[:, :rank].T + 1e-12 * np.eye(n)
    U = rng.standard_normal((n + 7, n))
    b = S @ rng.standard_normal(n) + 1e-6 * Q[:, -1]  # a small part outside the range
    x0, rho = rng.standard_normal(n), 3.0
    for rtol, its in ((1e-4, 200), (1e-5, 200), (1e-3, 3), (1e-8, 30)):  # converged, and stopped at max_iter
        d, d_u, k = _minres_tracked(lambda v: (S @ v, U @ v), b - S @ x0, x0, rho, rtol, its)
        count = []
        ref, _ = minres(LinearOperator((n, n), matvec=lambda v: S @ v), b, x0=x0, rtol=rtol, maxiter=its,
                        M=LinearOperator((n, n), matvec=lambda v: rho * v), callback=count.append)
        assert k == len(count)
        np.testing.assert_allclose(x0 + d, ref, rtol=0, atol=1e-12 * np.linalg.norm(ref))
        np.testing.assert_allclose(d_u, U @ d, rtol=0, atol=1e-12 * np.linalg.norm(U @ d))


def test_the_multigrid_kkt_step_is_the_exact_kkt_step(first_step):
    """_solve_kkt with PCG solves (two fewer than with a factor: the start residual and the final step come from
    the Schur products) gives the direct factor's step and multipliers to the inexact Newton tolerance."""
    from nric.linalg import SPDSolver
    from nric.optim.sqp import _solve_kkt

    problem, M, J, rho = first_step
    rng = np.random.default_rng(5)
    g, c, lam = rng.standard_normal(M.shape[0]), 1e-3 * rng.standard_normal(J.shape[0]), np.zeros(J.shape[0])
    exact = SPDSolver().factorize(M)
    dx_ref, lam_ref = _solve_kkt(exact, J, rho, g, c, lam, rtol=1e-12, max_iter=500)
    for rtol in (1e-3, 1e-6, 1e-8):
        factor = TimeMultigridSolver.for_problem(problem).factorize(M, J, rho)
        dx, lam_new = _solve_kkt(factor, J, rho, g, c, lam, rtol=rtol)
        assert factor.tol == max(rtol / 10, 1e-12)  # the step's tolerance is restored
        # the linearised KKT conditions to the levels the former path (a fresh final solve) reached: measured
        # stationarity 1.7 rtol |g|, constraints <= 0.3 rtol |c|, dx 0.1 rtol |dx| or better
        stationarity = M @ dx - J.T @ lam_new + g + rho * (J.T @ c)
        assert np.linalg.norm(stationarity) <= 3 * rtol * np.linalg.norm(g)
        assert np.linalg.norm(J @ dx + c) <= 10 * rtol * np.linalg.norm(c)
        assert np.linalg.norm(dx - dx_ref) <= rtol * np.linalg.norm(dx_ref)


@pytest.mark.parametrize("closed", [False, True])
def test_block_projector_is_the_whole_projector(first_step, closed):
    """Per-shape J_k J_k^T factors (one at a time, the multigrid's projector) give the minimum-norm multipliers of
    the whole J J^T + eps I: the same damping, the same least-squares and projected multipliers; on a closed
    surface too, where six constraint combinations per shape are redundant and the damping decides."""
    from nric import shapes
    from nric.geodesic import start_path
    from nric.optim.sqp import _BlockMultiplierProjector, _MultiplierProjector, _projector_for

    if closed:
        V, F = shapes.icosphere(2)
        space = ShapeSpace(F, n_vertices=len(V))
        zA, zB = to_nric(V, space.topo), to_nric(shapes.bend(V, 0.8), space.topo)
        problem = space.path_problem(zA, zB, 5, bending_weight=1e-3)
        x0 = problem.x_from_path(start_path(zA, zB, 5, "linear"))
        _, J = problem.constraints(x0, 1)
    else:
        problem, _, J, _ = first_step
    solver = TimeMultigridSolver.for_problem(problem)
    block = _projector_for(solver, J)
    assert isinstance(block, _BlockMultiplierProjector)
    whole = _MultiplierProjector("auto")
    block.update(J)
    whole.update(J)
    rng = np.random.default_rng(5)
    lam, g, c = rng.standard_normal(J.shape[0]), rng.standard_normal(J.shape[1]), rng.standard_normal(J.shape[0])
    for a, b in ((block.project(J, lam), whole.project(J, lam)), (block.least_squares(J, g), whole.least_squares(J, g)),
                 (block.factor.solve(c), whole.factor.solve(c))):
        assert np.linalg.norm(a - b) <= 1e-9 * np.linalg.norm(b)
    assert type(_projector_for(solver.__class__(), J)) is _MultiplierProjector  # no layout: the whole J J^T
    import nric.optim.sqp as sqp

    kept = block.spd._symbolic
    assert kept is not None  # a small block factor stays for the next solve
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(sqp, "_PROJECTOR_KEPT_BYTES", 0)  # every block factor counts as large
        again = block.project(J, lam)
        assert block.spd._symbolic is None  # let go after the solve ...
        np.testing.assert_array_equal(block.project(J, lam), again)  # ... and analysed alike for the next
    assert np.linalg.norm(again - whole.project(J, lam)) <= 1e-9 * np.linalg.norm(again)


def test_entries_beyond_the_band_or_the_pattern_are_refused(first_step):
    """A matrix with a nonzero coupling of shapes two steps apart is not block tridiagonal: refused, not
    dropped; an explicit zero there is fine. Its block map is made one block row at a time."""
    problem, M, J, rho = first_step
    solver = TimeMultigridSolver.for_problem(problem)
    solver.factorize(M, J, rho)
    nf = solver.layout[1]
    far = sp.csr_matrix(([1.0, 1.0], ([0, 2 * nf], [2 * nf, 0])), shape=M.shape)
    with pytest.raises(NRICError, match="not block tridiagonal"):
        solver.factorize(M + far, J, rho)
    zero = (M + far).tocsr()
    zero.sort_indices()
    for row, col in ((0, 2 * nf), (2 * nf, 0)):  # explicit zeros where the far entries were
        zero.data[zero.indptr[row] + np.searchsorted(zero.indices[zero.indptr[row]:zero.indptr[row + 1]], col)] = 0
    assert zero.nnz == M.nnz + 2
    solver.factorize(zero, J, rho)


# ---------------------------------------------------------------------------------------------- both cores

def _solver(problem, workers):
    solver = TimeMultigridSolver.for_problem(problem)
    solver.workers = workers
    return solver


def test_block_worker_keeps_the_vcycle_spd_and_the_solves_accurate(first_step, forks_allowed):
    """Half the fine blocks in a forked process (hybrid Gauss-Seidel of two time windows): the V-cycle stays
    symmetric positive definite, PCG reaches the tolerance in about the serial sweep's iterations, and the
    solution is the serial one's to that tolerance."""
    problem, M, J, rho = first_step
    serial_solver, split_solver = _solver(problem, 1), _solver(problem, 2)
    serial, split = serial_solver.factorize(M, J, rho), split_solver.factorize(M, J, rho)
    assert serial.worker is None and split.worker is not None and split_solver.workers_used == 2
    assert split.worker._process.is_alive()
    assert split_solver.n_block_factorizations == serial_solver.n_block_factorizations
    rng = np.random.default_rng(5)
    x, y = rng.standard_normal(M.shape[0]), rng.standard_normal(M.shape[0])
    Bx, By = split.precondition(x), split.precondition(y)
    assert abs(x @ By - y @ Bx) <= 1e-12 * np.linalg.norm(x) * np.linalg.norm(By)
    assert x @ Bx > 0 and y @ By > 0
    assert not np.array_equal(Bx, serial.precondition(x))  # another smoother, not the serial one run twice
    serial.tol = split.tol = 1e-10
    b = rng.standard_normal(M.shape[0])
    xs, xp = serial.solve(b), split.solve(b)
    assert np.linalg.norm(b - M @ xp) <= 1e-9 * np.linalg.norm(b)
    assert np.linalg.norm(xp - xs) <= 1e-8 * np.linalg.norm(xs)
    assert split.n_iterations <= serial.n_iterations + 2
    process = split.worker._process
    del split  # the worker and its factors go with the factor
    assert not process.is_alive()


def test_block_worker_reports_an_indefinite_block(first_step, forks_allowed):
    """A block of the worker's half that is not positive definite fails there and raises here, as the serial
    factorisation does; the worker has ended."""
    problem, M, J, rho = first_step
    nf, nb = problem.n_free, len(problem.free_shapes)
    last = slice((nb - 1) * nf, nb * nf)
    lowest = np.linalg.eigvalsh(M[last, last].toarray())[0]
    shift = np.zeros(M.shape[0])
    shift[last] = 1.01 * lowest
    shifted = (M - sp.diags(shift)).tocsr()
    solver = _solver(problem, 2)
    with pytest.raises(NotPositiveDefiniteError, match="CHOLMOD"):
        solver.factorize(shifted, J, rho)
    assert solver._worker is not None and not solver._worker._alive


def test_one_worker_and_unsafe_forks_keep_the_fine_level_here(first_step, monkeypatch):
    problem, M, J, rho = first_step
    monkeypatch.setenv("NRIC_NUM_THREADS", "1")
    assert TimeMultigridSolver.for_problem(problem).factorize(M, J, rho).worker is None
    monkeypatch.setenv("NRIC_NUM_THREADS", "2")
    monkeypatch.setattr("nric.parallel.fork_unsafe_reason", lambda: "a test says so")
    assert TimeMultigridSolver.for_problem(problem).factorize(M, J, rho).worker is None


def test_multigrid_interpolation_on_two_processes_matches_direct(monkeypatch, forks_allowed):
    monkeypatch.setenv("NRIC_NUM_THREADS", "2")
    A, B, F = _pair("plate")
    space = ShapeSpace(F, n_vertices=len(A))
    direct = space.interpolate(A, B, 8, linear_solver="direct")
    mg = space.interpolate(A, B, 8, linear_solver="multigrid")
    assert direct.success and mg.success
    assert mg.settings["linear_solver_stats"]["processes"] == 2
    assert abs(mg.path_energy - direct.path_energy) <= 1e-10 * direct.path_energy
    assert mg.max_integrability_violation <= 1e-9
