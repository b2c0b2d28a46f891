"""The memory budget and the choice of linear solver (nric.memory, nric.linear_plan): sizes read from CHOLMOD's
symbolic analysis, the shared-structure block factors, and a budget that is kept or refused before any factor."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import REPO

import nric.linear_plan as linear_plan
from nric.errors import NRICError
from nric.io import load_mesh
from nric.linalg import PatternFactors, SPDSolver, available_spd_backends, cholmod_factor_entries
from nric.memory import MemoryBudgetError, memory_budget_bytes, process_budget_bytes, process_memory_bytes
from nric.space import ShapeSpace, check_interpolate_options, to_nric

needs_cvxopt = pytest.mark.skipif("cvxopt" not in available_spd_backends(), reason="needs cvxopt's CHOLMOD")


def _grid_laplacian(m=30):
    T = sp.diags([-1.0, 2.1, -1.0], [-1, 0, 1], (m, m))
    A = (sp.kron(T, sp.identity(m)) + sp.kron(sp.identity(m), T)).tocsr()
    A.sort_indices()
    return A


def _plate_problem(K):
    A, F = load_mesh(REPO / "data" / "plate" / "plate_rolledA.ply")
    B, _ = load_mesh(REPO / "data" / "plate" / "plate_rolledB.ply")
    space = ShapeSpace(F, n_vertices=len(A))
    zA, zB = to_nric(A, space.topo), to_nric(B, space.topo)
    w = space.resolve_weight(A, B, None, None)["bending_weight"]
    return space.path_problem(zA, zB, K, bending_weight=w), (A, B, F), space


def test_budget_defaults_and_checks():
    assert memory_budget_bytes(1.5) == 1_500_000_000
    assert 0 < memory_budget_bytes() and process_memory_bytes() > 0
    assert process_budget_bytes() > process_memory_bytes()
    for bad in (0, -1, float("nan"), float("inf"), True, "2"):
        with pytest.raises(ValueError, match="max_memory"):
            memory_budget_bytes(bad)
        with pytest.raises(NRICError, match="^max_memory"):
            check_interpolate_options(4, max_memory=bad)
    assert issubclass(MemoryBudgetError, NRICError) and issubclass(MemoryBudgetError, MemoryError)


@needs_cvxopt
def test_factor_entries_from_the_symbolic_analysis_bound_the_factor():
    """What the symbolic analysis says CHOLMOD will store is at least the factor's nonzeros (supernodes may pad
    with zeros) and not far above; read before any numeric work."""
    from cvxopt import cholmod

    A = _grid_laplacian(30)
    pf = PatternFactors(A.indptr, A.indices)
    entries = pf.factor_entries(A.data)
    factor = pf.factorize("only", A.data)
    nnz_L = len(cholmod.getfactor(factor.factor).V)
    assert nnz_L <= entries <= 2 * nnz_L
    assert cholmod_factor_entries(object(), A.shape[0]) is None  # not a capsule: no guess
    assert pf.factor_entries() == entries  # the structure alone decides


@pytest.mark.parametrize("backend", ["auto", "superlu"])
def test_pattern_factors_coexist_and_match_a_solver_each(backend):
    A = _grid_laplacian(20)
    pf = PatternFactors(A.indptr, A.indices, backend=backend)
    rng = np.random.default_rng(0)
    scales = (1.0, 3.0, 0.5)
    factors = [pf.factorize(k, s * A.data) for k, s in enumerate(scales)]
    b = rng.standard_normal(A.shape[0])
    for s, f in zip(scales, factors):  # each still solves its own matrix after the others were made
        reference = SPDSolver(pf.backend).factorize(s * A).solve(b)
        x = f.solve(b)
        assert np.abs(s * (A @ x) - b).max() <= 1e-12 * np.abs(b).max()
        assert np.abs(x - reference).max() <= 1e-12 * np.abs(reference).max()
    refreshed = pf.factorize(1, 2.0 * A.data)  # the same position is refactorised in place
    assert np.abs(2.0 * (A @ refreshed.solve(b)) - b).max() <= 1e-12 * np.abs(b).max()
    from nric.linalg import NotPositiveDefiniteError

    with pytest.raises(NotPositiveDefiniteError):
        pf.factorize(9, -A.data)
    with pytest.raises(NotPositiveDefiniteError, match="non-finite"):
        pf.factorize(9, np.full(A.nnz, np.nan))


@pytest.fixture
def steady_memory(monkeypatch):
    """Predictions independent of what the test process happens to hold (its resident memory is the base)."""
    monkeypatch.setattr(linear_plan, "process_memory_bytes", lambda: 300_000_000)
    monkeypatch.setattr(linear_plan, "process_budget_bytes",
                        lambda gb=None: int(1e12) if gb is None else memory_budget_bytes(gb))


@needs_cvxopt
def test_plan_sizes_both_and_keeps_the_budget(steady_memory):
    problem, _, _ = _plate_problem(14)
    free = linear_plan.plan_linear_solver(problem, "auto")
    direct, multigrid = free.predicted_peak_bytes["direct"], free.predicted_peak_bytes["multigrid"]
    assert free.choice == "direct" and free.basis["shape_factor"] == "CHOLMOD symbolic analysis"
    assert free.basis["factors_multigrid"] == 13 + 3 + 1  # every level of K = 14 -> 4 -> 2
    assert 300_000_000 < multigrid < direct
    between = (direct + multigrid) / 2 / 1e9
    tight = linear_plan.plan_linear_solver(problem, "auto", max_memory=between)
    assert tight.choice == "multigrid" and "does not fit" in tight.reason
    assert tight.multigrid is not None and tight.multigrid.ordering is not None  # analysed once, reused
    with pytest.raises(MemoryBudgetError, match=r"linear_solver='direct' does not fit.*'multigrid' \(or 'auto'\) fits"):
        linear_plan.plan_linear_solver(problem, "direct", max_memory=between)
    with pytest.raises(MemoryBudgetError, match="no linear solver fits the memory budget: direct .* multigrid .* "
                                                "budget 0.10 GB"):
        linear_plan.plan_linear_solver(problem, "auto", max_memory=0.1)
    assert linear_plan.plan_linear_solver(problem, "multigrid", max_memory=between).choice == "multigrid"


@needs_cvxopt
def test_auto_takes_the_multigrid_for_a_large_factor_from_k_4_but_not_below(steady_memory, monkeypatch):
    """The size rule (DIRECT_LARGE_BYTES, measured on meshes of 5k-40k vertices): at K = 4 (ratio 2.3) a large
    whole-path factor goes to the multigrid; at K = 3 (ratio 1.5) and for a small factor the direct one stays."""
    large = linear_plan.DIRECT_LARGE_BYTES
    monkeypatch.setattr(linear_plan, "DIRECT_LARGE_BYTES", 1.0)  # every factor of the small plate counts as large
    four = linear_plan.plan_linear_solver(_plate_problem(4)[0], "auto")
    assert four.choice == "multigrid" and "is large" in four.reason
    assert linear_plan.plan_linear_solver(_plate_problem(3)[0], "auto").choice == "direct"
    monkeypatch.setattr(linear_plan, "DIRECT_LARGE_BYTES", large)
    assert linear_plan.plan_linear_solver(_plate_problem(4)[0], "auto").choice == "direct"


@needs_cvxopt
def test_the_direct_factor_is_confirmed_by_its_own_analysis(steady_memory):
    """After the whole-path analysis the exact size replaces the model; under "auto" a factor that turns out not
    to fit hands over to the multigrid, and an asked-for direct solver that does not fit is refused."""
    problem, _, space = _plate_problem(14)
    plan = linear_plan.plan_linear_solver(problem, "direct")
    with space.kkt_factorization(problem) as spd:
        exact = cholmod_factor_entries(spd._symbolic[4], problem.n)
        model = plan.basis["whole_path_factor_entries"]
        confirmed = linear_plan.confirm_direct(plan, spd, problem, "direct")
        assert confirmed.basis["whole_path_factor"] == "CHOLMOD symbolic analysis"
        assert confirmed.basis["whole_path_factor_entries"] == exact
        assert 0.5 * model <= exact <= 1.5 * model  # the model is a fair first guess
        plan = linear_plan.plan_linear_solver(problem, "auto")
        plan.budget_bytes = int((plan.predicted_peak_bytes["direct"] - 8 * 1.1 * model + 8 * 1.1 * exact
                                 + plan.predicted_peak_bytes["multigrid"]) / 2)
        if plan.predicted_peak_bytes["multigrid"] < plan.budget_bytes < plan.predicted_peak_bytes["direct"]:
            assert linear_plan.confirm_direct(plan, spd, problem, "auto").choice == "multigrid"
        plan = linear_plan.plan_linear_solver(problem, "direct")
        plan.budget_bytes = 1
        with pytest.raises(MemoryBudgetError, match="from its symbolic analysis"):
            linear_plan.confirm_direct(plan, spd, problem, "direct")


def test_auto_on_a_small_problem_is_direct_without_sizing():
    _, (A, B, F), _ = _plate_problem(4)
    r = ShapeSpace(F, n_vertices=len(A)).interpolate(A, B, 4)
    assert r.settings["linear_solver"] == "direct"
    assert r.settings["linear_solver_reason"].startswith("auto: small problem")
    assert "memory" not in r.settings


@needs_cvxopt
def test_a_sized_run_reports_its_plan_and_a_budget_too_small_is_refused_before_any_factor():
    _, (A, B, F), _ = _plate_problem(6)
    space = ShapeSpace(F, n_vertices=len(A))
    r = space.interpolate(A, B, 6, linear_solver="direct")
    memory = r.report()["settings"]["memory"]
    assert memory["basis"]["whole_path_factor"] == "CHOLMOD symbolic analysis"
    assert set(memory["predicted_peak_GB"]) == {"direct", "multigrid"} and memory["budget_GB"] > 0
    json.dumps(r.report())
    t = time.perf_counter()
    with pytest.raises(MemoryBudgetError, match="no linear solver fits"):
        space.interpolate(A, B, 6, max_memory=0.01)
    assert time.perf_counter() - t < 10


def test_a_budget_too_small_is_refused_before_the_multilevel_start_solves_anything(monkeypatch):
    """The plan is made for the full path before the start's coarse and midpoint solves (they took most of the
    18 s a refused finger K = 16 run spent before the plan moved ahead of them)."""
    import nric.multilevel

    _, (A, B, F), _ = _plate_problem(8)
    space = ShapeSpace(F, n_vertices=len(A))

    def no_start(*args, **kwargs):
        raise AssertionError("the multilevel start ran before the memory plan")

    monkeypatch.setattr(nric.multilevel, "multilevel_start", no_start)
    with pytest.raises(MemoryBudgetError, match="no linear solver fits"):
        space.interpolate(A, B, 8, start="multilevel", max_memory=0.01)


def test_cli_max_memory_too_small_ends_at_once_with_one_line(tmp_path):
    """The acceptance case: a budget nothing fits gives exit code 2, one line on stderr, no output folder."""
    a, b = REPO / "data" / "plate" / "plate_rolledA.ply", REPO / "data" / "plate" / "plate_rolledB.ply"
    out = tmp_path / "out"
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "nric_cli", "interpolate", str(a), str(b), "-K", "6", "-o", str(out),
                           "--max-memory", "0.05", "--no-progress"], capture_output=True, text=True, cwd=REPO,
                          timeout=120)
    assert time.perf_counter() - t < 60
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("nric: error: ") and "memory budget" in lines[0]
    assert "--max-memory" in lines[0] and not out.exists()
    bad = subprocess.run([sys.executable, "-m", "nric_cli", "interpolate", str(a), str(b), "-K", "6", "-o",
                          str(out), "--max-memory", "-1"], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert bad.returncode == 2 and "--max-memory must be a positive number of GB" in bad.stderr


@needs_cvxopt
def test_direct_without_sizing_the_multigrid_only_where_its_size_cannot_change_the_choice(monkeypatch):
    """Under "auto" the multigrid is sized only where a size it could have changes the choice: on a 2562-vertex
    closed surface at K = 4 (the whole-path factor about 0.26 GB by the model, between the small threshold and
    the large one at that K) the full plan says direct as well; at K = 8, where the per-shape factors decide,
    and where the default budget is too small for the model's peak, the plan is made in full."""
    from nric import shapes

    V, F = shapes.icosphere(4)
    B = shapes.twist(shapes.bend(V, 0.8), 0.6)
    space = ShapeSpace(F, n_vertices=len(V))
    zA, zB = to_nric(V, space.topo), to_nric(B, space.topo)
    problem = space.path_problem(zA, zB, 4, bending_weight=1e-3)
    structures = problem.structure_matrices()
    quick = linear_plan.direct_is_certain(problem, structures)
    assert quick is not None and quick.choice == "direct" and "with a margin" in quick.reason
    assert linear_plan.plan_linear_solver(problem, "auto", structures=structures).choice == "direct"
    longer = space.path_problem(zA, zB, 8, bending_weight=1e-3)
    assert linear_plan.direct_is_certain(longer, longer.structure_matrices()) is None
    monkeypatch.setattr(linear_plan, "process_budget_bytes", lambda max_memory=None: process_memory_bytes() + 10**8)
    assert linear_plan.direct_is_certain(problem, structures) is None
    # a small problem stays direct without sizing, as before
    plate, _, _ = _plate_problem(4)
    small = linear_plan.direct_is_certain(plate, plate.structure_matrices())
    assert small is not None and small.reason.startswith("auto: small problem")


@needs_cvxopt
def test_a_plan_made_without_sizing_still_checks_the_exact_factor_against_the_budget(monkeypatch):
    """The quick direct plan carries its predicted peak: once the direct solver's analysis gives the exact factor,
    a budget it does not fit leads to the full plan (the multigrid sized), never to the direct solve."""
    from nric import shapes

    V, F = shapes.icosphere(4)
    space = ShapeSpace(F, n_vertices=len(V))
    zA, zB = to_nric(V, space.topo), to_nric(shapes.twist(shapes.bend(V, 0.8), 0.6), space.topo)
    problem = space.path_problem(zA, zB, 4, bending_weight=1e-3)
    plan = linear_plan.direct_is_certain(problem, problem.structure_matrices())
    assert plan.choice == "direct" and "direct" in plan.predicted_peak_bytes
    with space.kkt_factorization(problem) as spd:
        fits = linear_plan.confirm_direct(plan, spd, problem, "auto")
        assert fits.choice == "direct" and fits.basis["whole_path_factor"] == "CHOLMOD symbolic analysis"
        # a budget between the process now and the exact direct peak
        tight = process_memory_bytes() + (fits.predicted_peak_bytes["direct"] - process_memory_bytes()) // 2
        plan = linear_plan.direct_is_certain(problem, problem.structure_matrices())
        plan.budget_bytes = tight
        monkeypatch.setattr(linear_plan, "process_budget_bytes", lambda max_memory=None: tight)
        try:
            outcome = linear_plan.confirm_direct(plan, spd, problem, "auto")
        except MemoryBudgetError:
            return  # neither fits: refused, as the full plan would
        assert outcome.choice == "multigrid" and "multigrid" in outcome.predicted_peak_bytes
