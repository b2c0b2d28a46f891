"""Exceptions and warnings raised by nric.

Every user-facing error subclasses :class:`ValueError` (or :class:`OSError` for files), so callers can catch
the standard type, and names the argument, what was expected, what was got and where.
"""

from __future__ import annotations

__all__ = [
    "NRICError",
    "MeshValidationError",
    "NonManifoldError",
    "OrientationError",
    "TopologyMismatchError",
    "InadmissibleNRICError",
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


class ConvergenceWarning(UserWarning):
    """A solver stopped before reaching its tolerances; the result carries ``success=False``."""


class MeshQualityWarning(UserWarning):
    """A valid mesh has faces that may cost accuracy: slivers (very thin triangles)."""
