"""Learnable edge lengths that keep every triangle valid, whatever the parameter values.

The lengths of a mesh must satisfy the strict triangle inequality in every face; an optimiser that moves raw
lengths freely (Adam moves every parameter by about its learning rate per step, whatever its scale) soon leaves
that set, and every derivative of a corner angle is then NaN. :func:`admissible_lengths` is a smooth map from
*all* of ``R^n_edges`` into the valid set, used by :class:`~nric.nn.NRICShape` (its default) and available to
any network that outputs lengths.

The map (a log-space box around reference lengths)
--------------------------------------------------
With reference lengths ``l0`` (a valid mesh) and parameters ``u`` (one per edge, ``u = 0`` at the reference),

    lengths = l0 * exp(w * tanh(u / w)),

so ``log(lengths / l0)`` lies strictly inside ``(-w, w)``, and near the reference it is ``u`` itself
(``tanh`` is the identity to third order): ``u`` is the relative change of each length, the natural scale for
an optimiser. The half-width ``w_e`` is ``fraction`` times the smallest of ``1/2 log(min_k (l0_b + l0_c) /
l0_a)`` over the faces ``f`` holding edge ``e`` (``a`` the side opposite corner ``k`` of ``f``): a face whose
three lengths each change by a factor in ``(exp(-w_f), exp(w_f))`` still satisfies
``l_a < l_b + l_c``, since ``l0_a e^w < (l0_b + l0_c) e^-w`` exactly when ``e^(2w) < (l0_b + l0_c) / l0_a``.
``fraction < 1`` keeps a margin even when ``tanh`` rounds to 1. Every value and every derivative is finite.

Reach and re-anchoring
----------------------
The box allows each length to change by a bounded factor (for a right isosceles triangle about 16 %, for an
equilateral one about 37 %, with ``fraction = 0.9``), which covers the near-isometric deformations NRIC are
used for (bending, rolling, twisting keep lengths nearly fixed; angles are unbounded). For larger changes,
re-anchor: :func:`length_parameters` inverts the map, and :meth:`NRICShape.rebase` moves the reference to the
current lengths (the parameters become 0; the map's derivative there is the identity again, so an optimiser's
running statistics stay meaningful).
"""

from __future__ import annotations

import torch

from ..topology import Topology

__all__ = ["length_box", "admissible_lengths", "length_parameters", "DEFAULT_FRACTION"]

#: Fraction of the exact box half-width that is used (keeps a positive margin at saturation).
DEFAULT_FRACTION = 0.9


def _face_index(topo: Topology, device) -> torch.Tensor:
    return topo.cached(("admissible_face_edges", str(device)),
                       lambda: torch.as_tensor(topo.face_edges.T.reshape(-1), dtype=torch.long, device=device))


def length_box(reference_lengths: torch.Tensor, topo: Topology, fraction: float = DEFAULT_FRACTION) -> torch.Tensor:
    """Half-widths ``w`` of the log-space box around valid reference lengths.

    Parameters
    ----------
    reference_lengths : (..., n_edges) float tensor
        Lengths of a valid mesh (every face strictly satisfies the triangle inequality).
    topo : Topology
    fraction : float
        In ``(0, 1)``.

    Returns
    -------
    w : (..., n_edges) tensor
        Same dtype and device; positive.

    Raises
    ------
    ValueError
        ``fraction`` out of range, or the reference has a face without a positive margin (named in the message).
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction: expected a number in (0, 1), got {fraction!r}")
    l0 = reference_lengths
    if l0.shape[-1] != topo.n_edges:
        raise ValueError(f"reference_lengths: expected last dimension n_edges = {topo.n_edges}, got {tuple(l0.shape)}")
    n_faces = topo.n_faces
    sides = l0.index_select(-1, _face_index(topo, l0.device)).unflatten(-1, (3, n_faces))  # (..., 3, F)
    a, b, c = sides.unbind(-2)
    ratio = torch.minimum(torch.minimum((b + c) / a, (a + c) / b), (a + b) / c)  # (..., F), > 1 when valid
    bad = ~(ratio > 1.0)
    if bool(bad.any()):
        f = int(torch.nonzero(bad.reshape(-1, n_faces).any(0))[0, 0])
        raise ValueError(f"reference_lengths: face {f} (vertices {topo.faces[f].tolist()}) has no positive "
                         f"triangle-inequality margin (lengths {sides[..., :, f].reshape(-1, 3)[0].tolist()}); the "
                         f"reference must be a valid mesh")
    w_face = 0.5 * torch.log(ratio)  # (..., F)
    # Smallest over the (one or two) faces of every edge: scatter-min through face_edges.
    w = torch.full_like(l0, float("inf"))
    index = _face_index(topo, l0.device).expand(*l0.shape[:-1], 3 * n_faces)
    w = w.scatter_reduce(-1, index, torch.cat([w_face] * 3, dim=-1), reduce="amin")
    return fraction * w


def admissible_lengths(u: torch.Tensor, reference_lengths: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """``reference_lengths * exp(box * tanh(u / box))``: valid lengths for any ``u`` (see the module docstring).

    Parameters
    ----------
    u : (..., n_edges) float tensor
        Unconstrained parameters (0 gives the reference).
    reference_lengths, box : (..., n_edges) float tensors
        From a valid mesh and :func:`length_box`; broadcast against ``u``.

    Returns
    -------
    lengths : (..., n_edges) tensor, differentiable (any order) in ``u``.
    """
    return reference_lengths * torch.exp(box * torch.tanh(u / box))


def length_parameters(lengths: torch.Tensor, reference_lengths: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """The inverse map: ``u`` with ``admissible_lengths(u) = lengths``.

    Raises
    ------
    ValueError
        Some length lies outside the box (``|log(lengths / reference)| >= box``); the message names the edge.
    """
    t = torch.log(lengths / reference_lengths) / box
    outside = ~(t.abs() < 1.0)
    if bool(outside.any()):
        e = int(torch.nonzero(outside.reshape(-1, outside.shape[-1]).any(0))[0, 0])
        raise ValueError(f"lengths: edge {e} is outside the admissible box around the reference "
                         f"(|log(l / l0)| must be < w_e); re-anchor at a closer reference")
    return box * torch.atanh(t)
