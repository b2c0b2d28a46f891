"""The interface between equality-constrained problems and the solvers in :mod:`nric.optim`.

A problem is any object with these members (``x`` a float64 numpy vector of length ``n``):

``n``, ``m``
    number of unknowns and of equality constraints (``m = 0``: unconstrained);
``objective(x, order)``
    ``f`` for ``order=0``, ``(f, g)`` for 1, ``(f, g, H)`` for 2, with ``H`` a symmetric ``csr_matrix``
    (both triangles stored). ``f`` is ``+inf`` where ``x`` is inadmissible; never NaN.
``constraints(x, order)``
    ``c`` (``m``,) for 0, ``(c, J)`` for 1 with ``J`` an ``(m, n)`` ``csr_matrix``;
``constraint_hessian(x, lam)``
    ``sum_r lam[r] * Hess c_r(x)`` as a symmetric ``csr_matrix``.

Solvers return :class:`SolverResult`, shaped like :class:`scipy.optimize.OptimizeResult`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["SolverResult", "SolverStats", "NUMERICAL_ERRORS", "failed_result"]

# Numerical failures deep inside a solve (a factorisation of non-finite values, an overflow) end the solve with
# a success=False result that keeps the best iterate, its statistics and history, never as one of these
# escaping it. ZeroDivisionError and IndexError are not among them: in this code they are bugs, and surface.
NUMERICAL_ERRORS = (np.linalg.LinAlgError, FloatingPointError, OverflowError)


@dataclass
class SolverStats:
    """Counters every solver keeps (reported by the CLI)."""

    n_iterations: int = 0
    n_inner_iterations: int = 0
    n_factorizations: int = 0
    n_function_evaluations: int = 0
    n_hessian_evaluations: int = 0
    max_shift: float = 0.0
    history: list = field(default_factory=list)
    spd_backend: str | None = None  # the factorisation backend the solve used ("cvxopt", "superlu", ...)
    n_krylov_iterations: int = 0  # PCG iterations of an iterative KKT solver (nric.time_multigrid), else 0
    n_chord_steps: int = 0  # iterations that reused the previous iteration's factorisation (kkt_newton)


@dataclass
class SolverResult:
    """Outcome of a solve.

    Attributes
    ----------
    x : (n,) float64 array
    fun : float
        Objective at ``x``.
    lam : (m,) float64 array or None
        Lagrange multipliers of ``L = f - lam . c``.
    constraint_violation : float
        ``max |c(x)|`` (0 for unconstrained problems).
    optimality : float
        ``max |grad L(x)|``, the absolute first-order residual.
    success : bool
    message : str
    stats : SolverStats
    """

    x: np.ndarray
    fun: float
    lam: np.ndarray | None
    constraint_violation: float
    optimality: float
    success: bool
    message: str
    stats: SolverStats

    @property
    def nit(self) -> int:
        return self.stats.n_iterations


def failed_result(x0, fun, m, exc) -> SolverResult:
    """A ``success=False`` result at the start point for a solve that raised one of ``NUMERICAL_ERRORS`` before
    its first iterate (the solvers themselves end a solve that fails later at its best iterate)."""
    return SolverResult(x=np.array(x0, np.float64), fun=float(fun), lam=np.zeros(m) if m else None,
                        constraint_violation=float("inf"), optimality=float("inf"), success=False,
                        message=f"the solver failed with a numerical error ({type(exc).__name__}: {exc})",
                        stats=SolverStats())
