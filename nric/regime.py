"""Which of membrane and bending dominates a shell problem, and a bending weight that does not depend on units.

The shell energy ``W = W_mem + eta * W_bend`` mixes two scales: ``W_mem`` grows with the area (length^2) of the
mesh, ``W_bend`` does not depend on its size at all (``theta^2 l^2 / d`` is scale-free). So for the same shape,

    W(s V; eta) = s^2 W(V; eta / s^2):

scaling the coordinates by ``s`` (millimetres instead of metres: ``s = 1000``) is the same as dividing the bending
weight by ``s^2``. The dimensionless quantity that decides the regime is the **bending ratio**

    bending_ratio = bending_weight / mean_edge_length(A)^2,

the weight of the bending energy of one hinge relative to the membrane energy of one face. The paper's
examples (weight 1e-3 on meshes of unit size) sit between 0.01 (the unit sphere) and 0.8 (the finer rolled
plate). Below about 1e-9 the angles are all but free in the energy (membrane-dominated: they are fixed by
integrability alone); above about 10 the optimiser can lower the bending energy by collapsing triangles of the
inner shapes, whose areas weight the bending term (bending-dominated: the path degenerates). Runs outside
``VALIDATED_BENDING_RATIOS`` get a warning.

The **default bending weight** is the paper's 1e-3 for meshes of about unit size — a mean bounding-box
diagonal of A and B within ``UNIT_SIZE`` (0.25 to 8; the paper's examples span 1.1 to 5.1), so its reference
energies hold — and scales with the squared diagonal outside that band, so the same shape stored in
millimetres, metres or micrometres gets the same interpolation (its bending ratio stays that of the band's
edge). ``bending_ratio=`` in :func:`nric.geodesic.interpolate` (``--bending-ratio``) sets the regime directly.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import NRICError

__all__ = [
    "PAPER_BENDING_WEIGHT",
    "UNIT_SIZE",
    "VALIDATED_BENDING_RATIOS",
    "bounding_box_diagonal",
    "mean_edge_length",
    "default_bending_weight",
    "bending_ratio",
    "resolve_bending_weight",
]

PAPER_BENDING_WEIGHT = 1e-3
UNIT_SIZE = (0.25, 8.0)
VALIDATED_BENDING_RATIOS = (1e-9, 10.0)


def bounding_box_diagonal(*shapes) -> float:
    """Diagonal of the bounding box of all vertices of ``shapes`` (each ``(n_vertices, 3)``)."""
    V = np.concatenate([np.asarray(S, np.float64).reshape(-1, 3) for S in shapes])
    return float(np.linalg.norm(V.max(0) - V.min(0)))


def mean_edge_length(V, edges) -> float:
    """Mean length of the ``(n_edges, 2)`` vertex pairs ``edges`` of positions ``V``."""
    V = np.asarray(V, np.float64)
    edges = np.asarray(edges)
    return float(np.linalg.norm(V[edges[:, 1]] - V[edges[:, 0]], axis=1).mean())


def default_bending_weight(A, B=None) -> float:
    """The paper's 1e-3 for meshes of about unit size, scaled with the squared size outside ``UNIT_SIZE``.

    The size is the mean of the bounding-box diagonals of A and B, each taken on its own, so that moving
    either end rigidly changes nothing.
    """
    diagonal = bounding_box_diagonal(A) if B is None else 0.5 * (bounding_box_diagonal(A) + bounding_box_diagonal(B))
    lo, hi = UNIT_SIZE
    if diagonal < lo:
        return PAPER_BENDING_WEIGHT * (diagonal / lo) ** 2
    if diagonal > hi:
        return PAPER_BENDING_WEIGHT * (diagonal / hi) ** 2
    return PAPER_BENDING_WEIGHT


def bending_ratio(bending_weight: float, A, edges) -> float:
    """``bending_weight / mean_edge_length(A)^2`` (see the module docstring)."""
    return float(bending_weight) / mean_edge_length(A, edges) ** 2


def resolve_bending_weight(A, B, edges, bending_weight=None, bending_ratio_=None) -> tuple[float, str]:
    """``(bending_weight, how)``: the weight given, the one of a given bending ratio, or the default.

    ``how`` is ``"given"``, ``"from bending_ratio"`` or ``"default"``. Raises ``ValueError`` for both given,
    or for a negative or non-finite value.
    """
    if bending_weight is not None and bending_ratio_ is not None:
        raise NRICError("give bending_weight or bending_ratio, not both "
                         f"(got bending_weight={bending_weight!r}, bending_ratio={bending_ratio_!r})")
    for name, value in (("bending_weight", bending_weight), ("bending_ratio", bending_ratio_)):
        if value is not None and not (isinstance(value, (int, float, np.floating, np.integer))
                                      and math.isfinite(value) and value >= 0):
            raise NRICError(f"{name} must be a finite number >= 0, got {value!r}")
    if bending_weight is not None:
        return float(bending_weight), "given"
    if bending_ratio_ is not None:
        return float(bending_ratio_) * mean_edge_length(A, edges) ** 2, "from bending_ratio"
    return default_bending_weight(A, B), "default"
