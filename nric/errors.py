"""Exceptions and warnings raised by nric.

Every error about the caller's input subclasses :class:`ValueError` through :class:`NRICError` (or is an
:class:`OSError` for files), so callers can catch the standard type, and names the argument, what was expected,
what was got and where. A computation whose own invariant breaks raises :class:`NRICInternalError` (a
:class:`RuntimeError`, never an :class:`NRICError`): that is a bug in nric, not the caller's mistake, and the
command line reports it with exit code 3 instead of 2.
"""

from __future__ import annotations

__all__ = [
    "NRICError",
    "MeshValidationError",
    "NonManifoldError",
    "OrientationError",
    "TopologyMismatchError",
    "InadmissibleNRICError",
    "NRICInternalError",
    "ConvergenceWarning",
    "MeshQualityWarning",
]


class NRICError(ValueError):
    """Base class of the errors nric raises for bad input."""


class MeshValidationError(NRICError):
    """A mesh is malformed: wrong shapes, non-finite coordinates, bad indices, degenerate faces."""


class NonManifoldError(MeshValidationError):
    """An edge has more than two faces, or a vertex's faces do not form a single fan."""


class OrientationError(MeshValidationError):
    """Two faces sharing an edge traverse it in the same direction."""


class TopologyMismatchError(MeshValidationError):
    """Meshes that must share connectivity (pairs, sequences) do not."""


class InadmissibleNRICError(NRICError):
    """NRIC that no mesh can have: a triangle inequality fails, a length is not positive, a value is NaN."""


class NRICInternalError(RuntimeError):
    """An invariant a computation relies on broke (a matrix that must be positive definite is not, a table is
    inconsistent): a bug in nric, whatever the input was."""


class ConvergenceWarning(UserWarning):
    """A solver stopped before reaching its tolerances; the result carries ``success=False``."""


class MeshQualityWarning(UserWarning):
    """A valid mesh has faces that may cost accuracy: slivers (very thin triangles)."""
