"""Which linear solver a KKT-Newton path solve uses, and whether it fits the memory budget (issue 17).

Two ways to solve the Newton systems of a path of ``K - 1`` inner shapes:

* ``"direct"``: one Cholesky factor of the whole path's KKT matrix. Cheapest for small ``K * E``, but its fill
  grows like ``(K - 1)^1.8`` (finger: 0.1 / 0.5 / 2 / ~7 GB at K = 4 / 8 / 16 / 32);
* ``"multigrid"``: PCG with a V-cycle in time over per-shape factors (:mod:`nric.time_multigrid`), memory linear
  in ``K`` (about ``4/3 (K - 1)`` factors of one shape: the coarse levels coarsen by four), more work per Newton step.

:func:`plan_linear_solver` sizes both before any numeric factorisation: the per-shape factor from CHOLMOD's
symbolic analysis of one block (exact: the ``xsize`` CHOLMOD allocates), the whole-path factor first from a model
(``WHOLE_PATH_FILL``: fitted on the finger at K = 4, 8, 16 and plate4SD at K = 14) and then, once the direct
solver's own symbolic analysis is made, exactly (:func:`confirm_direct`). "auto" takes the direct factor while
it is small or not much larger than the multigrid's factors together, and the multigrid beyond; a method that
would not fit the budget is never started, and when neither fits, :class:`nric.memory.MemoryBudgetError` says
what each needs. The time crossover lies between K = 4 and K = 8 (ratios 2.3 and 3.9; wall seconds, direct
against multigrid, one thread, fresh processes): finger K = 4 6.5 / 9.1, K = 8 29.3 / 24.9; plate4SD K = 8
9.7 / 8.7, K = 14 28.3 / 16.9; the 5186-vertex limb K = 8 132 / 84.8. Below ``DIRECT_SMALL_BYTES`` of
whole-path factor the direct solver stays (the 121-vertex plate at K = 14: 1.1 s).

The other memory of a solve (the Hessian, constraint and Jacobian values, the KKT matrix and the temporaries of
its sums) is ``BYTES_PER_ENTRY`` (the multigrid: ``MULTIGRID_BYTES_PER_ENTRY``, see there) per stored entry of the
Hessian, constraint Hessian and Jacobian structures,
measured as the peak resident memory of whole solves beyond the factors: 80-92 bytes on the finger at K = 4 and
8 and on plate4SD at K = 14 (predicted against measured peaks, direct: 0.84 / 0.77 GB, 1.85 / 1.68 GB,
1.90 / 1.80 GB; multigrid, finger K = 8: 1.36 / 1.27 GB). The whole-path model gave 79.1M and 95.8M factor
entries where the analysis found 75.8M and 91.7M.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .memory import MemoryBudgetError, process_budget_bytes, process_memory_bytes

__all__ = ["LinearSolverPlan", "plan_linear_solver", "confirm_direct", "structure_entries", "direct_is_certain"]

WHOLE_PATH_FILL = (1.3, 1.8)  # factor entries ~ 1.3 * (one shape's factor entries) * (K - 1)^1.8
# auto: multigrid once the whole-path factor is this many times theirs (the model makes the ratio a function of K:
# 2.3 at K = 4, 3.2 at K = 5, 3.9 at K = 6, 5.4 at K = 8, 7.7 at K = 14: _model_ratio) ...
DIRECT_TO_MULTIGRID_RATIO = 3.0
DIRECT_SMALL_BYTES = 0.25e9  # ... and more than this (small factors: the direct solve is fastest)
# ... or, from K = 4 (the ratio 2.3), a whole-path factor over DIRECT_LARGE_BYTES: on large meshes the factor's flops
# outgrow its entries. Measured at K = 4, direct / multigrid, s (model factor): the 2562-vertex sphere 8.8 / 10.0
# (0.32 GB), the 5186-vertex limb 23.4 / 18.6 (0.55 GB), a 10242-vertex noisy closed surface 44.2 / 24.7 (1.2 GB),
# its 40962-vertex version 310 / 178 (5.9 GB; 10.8 / 8.2 GB peak); the finger (0.15 GB) 7.0 / 6.9.
DIRECT_TO_MULTIGRID_RATIO_LARGE = 2.0
DIRECT_LARGE_BYTES = 0.5e9
BYTES_PER_ENTRY = 95.0  # the rest of a solve, per entry of the H, HC, J structures (see the docstring)
# The same for the multigrid, which forms no whole-path matrix and holds its block data only while needed. Measured
# rest (peak less the process at the plan, the factors and the block arrays) per entry: the 5186-vertex limb K = 4
# 32, K = 16 19; finger K = 32 15; the 40962-vertex surface K = 4 44 (its peak 5.96 GB, predicted 6.02).
MULTIGRID_BYTES_PER_ENTRY = 45.0
MULTIGRID_BLOCK_ARRAYS = 2  # float64 arrays of one block pattern per inner shape beyond the rest (coarse levels)
FACTOR_OVERHEAD = 1.1  # CHOLMOD's integer structure and workspace beyond the factor's values
_MODEL_FILL_PER_ENTRY = 3.3  # one shape's factor entries per entry of its pattern, where CHOLMOD cannot be read


@dataclass
class LinearSolverPlan:
    """The choice and the sizes behind it (``report()`` goes into ``report.json``)."""

    choice: str
    reason: str
    budget_bytes: int
    predicted_peak_bytes: dict = field(default_factory=dict)
    basis: dict = field(default_factory=dict)
    multigrid: object = None  # the analysed TimeMultigridSolver when it was sized (reused by the solve)

    def report(self) -> dict:
        return {"budget_GB": round(self.budget_bytes / 1e9, 3),
                "predicted_peak_GB": {k: round(v / 1e9, 3) for k, v in self.predicted_peak_bytes.items()},
                "basis": dict(self.basis)}


def _gb(x: float) -> str:
    return f"{x / 1e9:.2f} GB"


def structure_entries(H, HC, J) -> int:
    """Stored entries of the Hessian, constraint-Hessian and Jacobian structures (``HC``, ``J`` None without
    constraints): what the memory of a solve beyond its factors is counted in."""
    return H.nnz + (HC.nnz if HC is not None else 0) + (J.nnz if J is not None else 0)


# How far the structure-only model of the whole-path factor may err, as a factor: one shape's factor entries per
# pattern entry are 3.3 by the model, measured 3.8 (the 2562-vertex sphere), 3.1 (the 5186-vertex limb); the
# whole-path fill 1.3 (K - 1)^1.8 of them, measured 0.78 x that on the sphere at K = 4.
MODEL_MARGIN = 1.5


def _model_ratio(nb: int) -> float:
    """The whole-path factor over the multigrid's factors by the model (a function of the number of inner shapes
    alone), counted against the fine factors and at least one coarse one: the count the thresholds were measured
    with (paths of K <= 4 have no coarse level since, nric.time_multigrid.NO_COARSE_LEVEL_UP_TO; their choice is
    as before)."""
    from .time_multigrid import time_grids

    c, a = WHOLE_PATH_FILL
    return c * nb ** a / max(sum(K - 1 for K in time_grids(nb + 1)), nb + 1)


def direct_is_certain(problem, structures) -> "LinearSolverPlan | None":
    """The "auto" plan without sizing the multigrid, where its sizes cannot change the choice; else None.

    :func:`plan_linear_solver`'s rule compares the two solvers' factors by a ratio that depends on ``K`` alone (the
    whole-path model over the V-cycle's block count) and the whole-path factor with thresholds: none at ratios up
    to ``DIRECT_TO_MULTIGRID_RATIO_LARGE``, ``DIRECT_LARGE_BYTES`` up to ``DIRECT_TO_MULTIGRID_RATIO``,
    ``DIRECT_SMALL_BYTES`` beyond. Direct, then, where the structure-only model of the whole-path factor is below
    ``DIRECT_SMALL_BYTES`` (a small problem: as before this rule), or where the ratio is at most
    ``DIRECT_TO_MULTIGRID_RATIO`` and the model times ``MODEL_MARGIN`` is below ``DIRECT_LARGE_BYTES`` with a
    predicted peak within the default budget: the rule says direct there whatever the per-shape analysis finds."""
    nb = len(problem.free_shapes)
    entries = structure_entries(*structures)
    c, a = WHOLE_PATH_FILL
    factor = 8 * _MODEL_FILL_PER_ENTRY * (entries / nb) * c * nb ** a
    ratio = _model_ratio(nb)
    size = f"whole-path factor about {factor / 1e9:.2f} GB by the model"
    if factor < DIRECT_SMALL_BYTES:
        return LinearSolverPlan("direct", f"auto: small problem ({size}): direct", 0)
    if ratio > DIRECT_TO_MULTIGRID_RATIO or MODEL_MARGIN * factor >= DIRECT_LARGE_BYTES:
        return None
    assumed_entries = MODEL_MARGIN * factor / 8
    peak = process_memory_bytes() + BYTES_PER_ENTRY * entries + 8 * FACTOR_OVERHEAD * assumed_entries
    budget = process_budget_bytes(None)
    if peak > budget:
        return None
    # The predicted peak goes with the plan, so that confirm_direct checks the exact factor against the budget
    # (and plans in full, multigrid sized, where it does not fit).
    return LinearSolverPlan("direct", f"auto: {size}, {ratio:.1f} x the per-shape factors and below "
                            f"{_gb(DIRECT_LARGE_BYTES)} with a margin: direct", budget, {"direct": peak},
                            {"whole_path_factor": f"model x {MODEL_MARGIN:g} (before its analysis)",
                             "multigrid": "not sized (it could not change the choice)",
                             "whole_path_factor_entries": int(assumed_entries), "structure_entries": int(entries)})


def plan_linear_solver(problem, requested: str, backend: str = "auto", max_memory=None,
                       structures=None) -> LinearSolverPlan:
    """Choose "direct" or "multigrid" for the KKT-Newton solve of the path problem ``problem``.

    ``requested``: "auto", "direct" or "multigrid"; ``max_memory``: GB the process may reach at its peak (None:
    what it holds now plus 80 % of the available memory); ``structures``: ``problem.structure_matrices()`` where
    the caller has them already. Raises :class:`MemoryBudgetError` when the requested
    method, or under "auto" every method, is predicted not to fit."""
    from .time_multigrid import TimeMultigridSolver, time_grids

    budget = process_budget_bytes(max_memory)
    nb = len(problem.free_shapes)
    H, HC, J = problem.structure_matrices() if structures is None else structures
    entries = structure_entries(H, HC, J)
    now = process_memory_bytes()
    base = now + BYTES_PER_ENTRY * entries
    if nb < 1:
        return LinearSolverPlan("direct", "no inner shapes", budget)
    mg = TimeMultigridSolver.for_problem(problem, backend).analyse_problem(problem, H, HC, J)
    block_pattern = mg._pattern.nnz
    e_block = mg._factors.factor_entries()
    basis = {"shape_factor": "CHOLMOD symbolic analysis" if e_block is not None else "model (no CHOLMOD)"}
    if e_block is None:
        e_block = int(_MODEL_FILL_PER_ENTRY * block_pattern)
    n_blocks = sum(K - 1 for K in time_grids(nb + 1))  # the factors of every level of the V-cycle
    mg_peak = (now + MULTIGRID_BYTES_PER_ENTRY * entries + 8 * FACTOR_OVERHEAD * e_block * n_blocks
               + 8 * MULTIGRID_BLOCK_ARRAYS * block_pattern * nb)
    c, a = WHOLE_PATH_FILL
    e_direct = c * e_block * max(nb, 1) ** a
    direct_factor = 8 * FACTOR_OVERHEAD * e_direct
    direct_peak = base + direct_factor
    basis["whole_path_factor"] = f"model {c} x shape factor x (K - 1)^{a} (before its analysis)"
    basis.update(shape_factor_entries=int(e_block), factors_multigrid=int(n_blocks),
                 whole_path_factor_entries=int(e_direct), structure_entries=int(entries))
    plan = LinearSolverPlan("direct", "", budget, {"direct": direct_peak, "multigrid": mg_peak}, basis, mg)
    fits = {"direct": direct_peak <= budget, "multigrid": mg_peak <= budget}
    needs = (f"direct {_gb(direct_peak)} (predicted), multigrid {_gb(mg_peak)}, budget {_gb(budget)}")
    if requested in ("direct", "multigrid"):
        if not fits[requested]:
            raise MemoryBudgetError(
                f"linear_solver={requested!r} does not fit the memory budget: needs {needs}"
                + ("" if requested == "multigrid" or not fits["multigrid"] else
                   "; linear_solver='multigrid' (or 'auto') fits") + " (the budget: max_memory, --max-memory)")
        plan.choice, plan.reason = requested, f"asked for; {needs}"
        return plan
    ratio = _model_ratio(nb)
    if not fits["direct"] and not fits["multigrid"]:
        raise MemoryBudgetError(f"no linear solver fits the memory budget: {needs} (the budget: max_memory, --max-memory; "
                                "fewer steps or a smaller mesh need less)")
    if not fits["direct"]:
        plan.choice, plan.reason = "multigrid", f"auto: the whole-path factor does not fit ({needs})"
    elif fits["multigrid"] and ratio > DIRECT_TO_MULTIGRID_RATIO and direct_factor > DIRECT_SMALL_BYTES:
        plan.choice = "multigrid"
        plan.reason = (f"auto: the whole-path factor ({_gb(direct_factor)}) is {ratio:.1f} x the per-shape factors "
                       f"together (> {DIRECT_TO_MULTIGRID_RATIO:g}: multigrid is as fast or faster there); {needs}")
    elif fits["multigrid"] and ratio > DIRECT_TO_MULTIGRID_RATIO_LARGE and direct_factor > DIRECT_LARGE_BYTES:
        plan.choice = "multigrid"
        plan.reason = (f"auto: the whole-path factor ({_gb(direct_factor)}, {ratio:.1f} x the per-shape factors) is "
                       f"large (> {_gb(DIRECT_LARGE_BYTES)}: multigrid is faster there); {needs}")
    else:
        plan.choice = "direct"
        plan.reason = (f"auto: the whole-path factor ({_gb(direct_factor)}, {ratio:.1f} x the per-shape factors) "
                       f"is the fastest; {needs}")
    return plan


def confirm_direct(plan: LinearSolverPlan, spd, problem, requested: str) -> LinearSolverPlan:
    """After the direct solver's symbolic analysis (``spd``: an analysed :class:`nric.linalg.SPDSolver`), its
    factor's exact size replaces the model. ``plan.choice`` becomes "multigrid" under "auto" when the exact
    factor does not fit; :class:`MemoryBudgetError` when the direct solver was asked for and does not fit."""
    from .linalg import cholmod_factor_entries

    symbolic = getattr(spd, "_symbolic", None)
    if symbolic is None or "direct" not in plan.predicted_peak_bytes:
        return plan
    entries = cholmod_factor_entries(symbolic[4], problem.n)
    if entries is None:
        return plan
    old = plan.predicted_peak_bytes["direct"]
    base = old - 8 * FACTOR_OVERHEAD * plan.basis["whole_path_factor_entries"]
    peak = base + 8 * FACTOR_OVERHEAD * entries
    plan.predicted_peak_bytes["direct"] = peak
    plan.basis.update(whole_path_factor="CHOLMOD symbolic analysis", whole_path_factor_entries=int(entries))
    if peak <= plan.budget_bytes:
        return plan
    if requested == "auto" and "multigrid" not in plan.predicted_peak_bytes:
        # A plan made without sizing the multigrid (direct_is_certain): the full one now, against the exact factor.
        full = plan_linear_solver(problem, requested, getattr(spd, "backend", "auto"))
        return confirm_direct(full, spd, problem, requested) if full.choice == "direct" else full
    needs = (f"direct {_gb(peak)} (from its symbolic analysis), multigrid "
             f"{_gb(plan.predicted_peak_bytes['multigrid'])}, budget {_gb(plan.budget_bytes)}")
    if requested == "auto" and plan.predicted_peak_bytes["multigrid"] <= plan.budget_bytes:
        plan.choice, plan.reason = "multigrid", f"auto: the whole-path factor does not fit ({needs})"
        return plan
    raise MemoryBudgetError(f"linear_solver={requested!r}: the whole-path factor does not fit the memory budget: "
                            f"needs {needs} (the budget: max_memory, --max-memory)")

