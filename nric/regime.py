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

:func:`resolve_bending_weight` is the one place a weight is decided: :func:`nric.geodesic.interpolate`, the
torch modules of :mod:`nric.nn`, the CLI and the viewer call it, so one pair gets one energy everywhere. For
numpy input every function here returns Python floats. Torch tensors (which need not be imported for numpy
use) give 0-d tensors computed with differentiable torch ops in the input's dtype and device, so a weight that
depends on the shapes (the default outside ``UNIT_SIZE``, or one from a bending ratio) carries its derivative
with respect to them; the branch on the size band reads the value on the host.
"""

from __future__ import annotations

import math
import sys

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
    "resolve_shapes_bending_weight",
    "shapes_bending_ratio",
]

PAPER_BENDING_WEIGHT = 1e-3
UNIT_SIZE = (0.25, 8.0)
VALIDATED_BENDING_RATIOS = (1e-9, 10.0)


def _torch_of(*values):
    """The torch module if any of ``values`` is a tensor (torch is never imported for numpy input), else None."""
    torch = sys.modules.get("torch")
    if torch is not None and any(isinstance(v, torch.Tensor) for v in values):
        return torch
    return None


def _as_points(torch, S, like):
    """``S`` as an ``(n, 3)`` tensor in the dtype and device of the tensor ``like`` (arrays are converted)."""
    t = S if isinstance(S, torch.Tensor) else torch.as_tensor(np.asarray(S, np.float64))
    return t.to(device=like.device, dtype=torch.promote_types(t.dtype, like.dtype)).reshape(-1, 3)


def bounding_box_diagonal(*shapes):
    """Diagonal of the bounding box of all vertices of ``shapes`` (each ``(n_vertices, 3)``).

    A float for arrays; a differentiable 0-d tensor if any shape is a tensor.
    """
    torch = _torch_of(*shapes)
    if torch is not None:
        like = next(S for S in shapes if isinstance(S, torch.Tensor))
        V = torch.cat([_as_points(torch, S, like) for S in shapes])
        return torch.linalg.vector_norm(V.amax(0) - V.amin(0))
    V = np.concatenate([np.asarray(S, np.float64).reshape(-1, 3) for S in shapes])
    return float(np.linalg.norm(V.max(0) - V.min(0)))


def mean_edge_length(V, edges):
    """Mean length of the ``(n_edges, 2)`` vertex pairs ``edges`` of positions ``V``.

    A float for an array; a differentiable 0-d tensor for a tensor ``V``.
    """
    torch = _torch_of(V)
    if torch is not None:
        e = torch.as_tensor(np.array(edges, np.int64), device=V.device)  # a copy: topology arrays are read-only
        return torch.linalg.vector_norm(V[e[:, 1]] - V[e[:, 0]], dim=-1).mean()
    V = np.asarray(V, np.float64)
    edges = np.asarray(edges)
    return float(np.linalg.norm(V[edges[:, 1]] - V[edges[:, 0]], axis=1).mean())


def default_bending_weight(A, B=None):
    """The paper's 1e-3 for meshes of about unit size, scaled with the squared size outside ``UNIT_SIZE``.

    The size is the mean of the bounding-box diagonals of A and B, each taken on its own, so that moving
    either end rigidly changes nothing. A float, except outside the band for tensor shapes: a differentiable
    0-d tensor (inside the band the weight does not depend on the shapes).
    """
    diagonal = bounding_box_diagonal(A) if B is None else 0.5 * (bounding_box_diagonal(A) + bounding_box_diagonal(B))
    return _weight_of_size(diagonal)


def _weight_of_size(diagonal):
    """The default weight of shapes whose (mean) bounding-box diagonal is ``diagonal`` (a float or 0-d tensor)."""
    lo, hi = UNIT_SIZE
    # The band is decided on the value (a host read for device tensors).
    size = float(diagonal.detach()) if hasattr(diagonal, "detach") else diagonal
    if size < lo:
        return PAPER_BENDING_WEIGHT * (diagonal / lo) ** 2
    if size > hi:
        return PAPER_BENDING_WEIGHT * (diagonal / hi) ** 2
    return PAPER_BENDING_WEIGHT


def bending_ratio(bending_weight, A, edges) -> float:
    """``bending_weight / mean_edge_length(A)^2`` (see the module docstring), as a float."""
    torch = _torch_of(bending_weight, A)
    if torch is not None:
        with torch.no_grad():
            weight = bending_weight.detach() if isinstance(bending_weight, torch.Tensor) else bending_weight
            return float(weight / mean_edge_length(A.detach() if isinstance(A, torch.Tensor) else A, edges) ** 2)
    return float(bending_weight) / mean_edge_length(A, edges) ** 2


def _check_number(name: str, value) -> None:
    """A finite number >= 0: a Python or numpy real, or a one-element floating-point tensor."""
    torch = _torch_of(value)
    if torch is not None:
        ok = value.numel() == 1 and value.is_floating_point() and math.isfinite(float(value.detach())) \
            and float(value.detach()) >= 0
        if not ok:
            raise NRICError(f"{name} must be a finite number >= 0 or a one-element float tensor holding one, got "
                             f"a tensor of shape {tuple(value.shape)}, dtype {value.dtype}"
                             + (f", value {float(value.detach())!r}" if value.numel() == 1 else ""))
        return
    if not (isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value) and value >= 0):
        raise NRICError(f"{name} must be a finite number >= 0, got {value!r}")


def _given(bending_weight, bending_ratio_):
    """The checked ``(bending_weight, bending_ratio)``, at most one of them not None: floats, or tensors kept as
    tensors (a ratio as a 0-d one)."""
    if bending_weight is not None and bending_ratio_ is not None:
        raise NRICError("give bending_weight or bending_ratio, not both "
                         f"(got bending_weight={bending_weight!r}, bending_ratio={bending_ratio_!r})")
    for name, value in (("bending_weight", bending_weight), ("bending_ratio", bending_ratio_)):
        if value is not None:
            _check_number(name, value)
    if bending_weight is not None:
        return (bending_weight if _torch_of(bending_weight) else float(bending_weight)), None
    if bending_ratio_ is not None:
        return None, (bending_ratio_.reshape(()) if _torch_of(bending_ratio_) else float(bending_ratio_))
    return None, None


def resolve_bending_weight(A, B, edges, bending_weight=None, bending_ratio_=None):
    """``(bending_weight, how)``: the weight given, the one of a given bending ratio, or the default.

    The one resolution of the bending weight, shared by every entry point (see the module docstring).

    Parameters
    ----------
    A, B : (n_vertices, 3) float arrays or tensors
        The shapes the weight is for (``B`` may be None: a single shape). The bending ratio refers to ``A``.
    edges : (n_edges, 2) int array
    bending_weight, bending_ratio_ : float or one-element float tensor, optional
        At most one of them.

    Returns
    -------
    bending_weight : float, or a 0-d tensor
        A given weight is returned as given (a tensor stays one). A weight from a ratio or the default is a
        float for arrays and, where it depends on tensor shapes or a tensor ratio, a differentiable tensor.
    how : {"given", "from bending_ratio", "default"}

    Raises
    ------
    NRICError (a ValueError)
        Both given, or a negative or non-finite value.
    """
    bending_weight, ratio = _given(bending_weight, bending_ratio_)
    if bending_weight is not None:
        return bending_weight, "given"
    if ratio is not None:
        return ratio * mean_edge_length(A, edges) ** 2, "from bending_ratio"
    return default_bending_weight(A, B), "default"


def _mean_of(values):
    """The mean of floats or 0-d tensors, independent of their order to the last bit: floats by the correctly
    rounded ``math.fsum`` (two of them: ``0.5 * (a + b)`` exactly), tensors summed in sorted order."""
    torch = _torch_of(*values)
    if torch is not None:
        like = next(v for v in values if isinstance(v, torch.Tensor))
        stacked = torch.stack([torch.as_tensor(v, dtype=like.dtype, device=like.device).reshape(()) for v in values])
        return torch.sort(stacked).values.sum() / len(values)
    return math.fsum(values) / len(values)


def resolve_shapes_bending_weight(shapes, edges, bending_weight=None, bending_ratio_=None):
    """``(bending_weight, how)`` of an operation on several shapes alike (a mean): :func:`resolve_bending_weight`
    with every shape counted the same way, so the weight does not depend on their order.

    The default is the band rule of :func:`default_bending_weight` applied to the mean of the shapes'
    bounding-box diagonals, each taken on its own (moving one shape rigidly changes nothing); for two shapes it
    is ``default_bending_weight(A, B)``. A bending ratio refers to the mean over the shapes of their mean edge
    length (:func:`shapes_bending_ratio`). Torch shapes give differentiable 0-d tensors, as there.

    Parameters
    ----------
    shapes : sequence of (n_vertices, 3) float arrays or tensors, or an (n_shapes, n_vertices, 3) array
    edges : (n_edges, 2) int array
    bending_weight, bending_ratio_ : float or one-element float tensor, optional
        At most one of them.

    Raises
    ------
    NRICError
        No shapes, both given, or a negative or non-finite value.
    """
    shapes = list(shapes)
    if not shapes:
        raise NRICError("resolve_shapes_bending_weight: expected at least one shape, got none")
    bending_weight, ratio = _given(bending_weight, bending_ratio_)
    if bending_weight is not None:
        return bending_weight, "given"
    if ratio is not None:
        return ratio * _mean_of([mean_edge_length(S, edges) for S in shapes]) ** 2, "from bending_ratio"
    return _weight_of_size(_mean_of([bounding_box_diagonal(S) for S in shapes])), "default"


def shapes_bending_ratio(bending_weight, shapes, edges) -> float:
    """``bending_weight / m^2`` with ``m`` the mean over ``shapes`` of their mean edge length, as a float."""
    torch = _torch_of(bending_weight, *shapes)
    if torch is not None:
        with torch.no_grad():
            weight = bending_weight.detach() if isinstance(bending_weight, torch.Tensor) else bending_weight
            lengths = [mean_edge_length(S.detach() if isinstance(S, torch.Tensor) else S, edges) for S in shapes]
            return float(weight / _mean_of(lengths) ** 2)
    return float(bending_weight) / _mean_of([mean_edge_length(S, edges) for S in shapes]) ** 2
