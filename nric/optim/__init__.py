"""Solvers for (equality-constrained) sparse nonlinear problems; see :mod:`nric.optim.problem`."""
from .problem import SolverResult, SolverStats  # noqa: F401
from .sqp import kkt_newton  # noqa: F401
from .newton import line_search_newton  # noqa: F401
from .augmented_lagrangian import augmented_lagrangian  # noqa: F401
