"""Quadratic deformation energy on NRIC: weighted squared differences, a cheap warm-start energy.

NRIC.md §5.4: ``W[z, z~] = sum_i omega_i (z_i - z~_i)^2`` (no 1/2), with ``omega`` the squared
reconstruction weights of the reference shape, lengths scaled by ``membrane_weight`` and angles by
``bending_weight``:

    omega_e = membrane_weight / l_e^2,    omega_{n_edges + e} = bending_weight * l_e^2 / d_e  (interior e),

``d_e = (A_0 + A_1) / 3`` and 0 at boundary edges.

Two readings of "reference shape" are offered:

* ``weights_from=None`` (default): the weights come from the first argument, like every energy of §5
  (``W[z_ref, z_def]``, weights of ``z_ref``). The angle part is then exactly the bending energy of
  :mod:`.bending`, and the derivatives in ``z_ref`` include those of the weights. The reference-only
  quantities (``1 / l``, hinge weights and their derivatives) are cached for the last reference (compared
  by value), so repeated calls with a fixed first argument skip them.
* ``weights_from=z``: ``omega`` is frozen from ``z`` once (GOAST's ``QuadraticDeformation``), so the energy is
  a fixed quadratic form: gradients ``+-2 omega (z - z~)``, Hessian blocks ``2 omega``, ``-2 omega``, ``2 omega``.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
import torch

from ..topology import Topology
from .bending import hinge_weight_terms
from .shell import NRICEnergy, _Accumulator, _as_tensor

__all__ = ["QuadraticEnergy"]


class QuadraticEnergy(NRICEnergy):
    """``sum_i omega_i (z_ref_i - z_def_i)^2`` with squared reconstruction weights (NRIC.md §5.4).

    Parameters
    ----------
    topo : Topology
    bending_weight : float
        Scale of the angle weights ``l^2 / d_e`` (default 1e-3, as the shell energy).
    membrane_weight : float
        Scale of the length weights ``1 / l^2`` (default 1).
    weights_from : (2 * n_edges,) float array or tensor, optional
        Freeze the weights from this NRIC vector; by default they come from ``z_ref`` at every call.

    Notes
    -----
    Same interface as :class:`~nric.energies.ShellEnergy` (value, derivatives, gradient, hessian), same
    admissibility rules and ``check`` semantics.
    """

    def __init__(self, topo: Topology, bending_weight: float = 1e-3, membrane_weight: float = 1.0, *,
                 weights_from=None):
        super().__init__(topo)
        for name, v in (("bending_weight", bending_weight), ("membrane_weight", membrane_weight)):
            if not (isinstance(v, numbers.Real) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a finite non-negative number, got {v!r}")
        self.bending_weight = float(bending_weight)
        self.membrane_weight = float(membrane_weight)
        self._fixed = None
        self._fixed_cast: dict = {}
        self._reference_cache = None
        if weights_from is not None:
            z = _as_tensor(weights_from, "weights_from")
            if z.shape != (2 * self.n_edges,):
                raise ValueError(
                    f"weights_from: expected shape (2 * n_edges = {2 * self.n_edges},), got {tuple(z.shape)}"
                )
            with torch.no_grad():
                self._raise_if_inadmissible_reference(z)
                self._fixed = self._weights_of(z.detach())

    def __repr__(self):
        mode = "fixed" if self._fixed is not None else "from z_ref"
        return (
            f"QuadraticEnergy(n_edges={self.n_edges}, bending_weight={self.bending_weight}, "
            f"membrane_weight={self.membrane_weight}, weights {mode})"
        )

    @property
    def _reads_dihedrals(self) -> bool:
        return self.bending_weight != 0.0

    # ------------------------------------------------------------------ weights
    def weights(self, z_ref=None) -> torch.Tensor:
        """``omega`` ``(..., 2 * n_edges)``: the frozen weights, or those of ``z_ref`` (0 on boundary angles)."""
        if self._fixed is not None and z_ref is None:
            return self._fixed.clone()
        if z_ref is None:
            raise ValueError("z_ref: required, this energy takes its weights from the reference argument")
        z = _as_tensor(z_ref, "z_ref")
        with torch.no_grad():
            self._raise_if_inadmissible_reference(z)
            return self._weights_of(z)

    def _weights_of(self, z: torch.Tensor) -> torch.Tensor:
        n = self.n_edges
        length = z[..., :n]
        omega_len = self.membrane_weight / (length * length)
        omega_angle = torch.zeros_like(length)
        if self.bending_weight != 0.0:
            acc = _Accumulator.start(self, z, z, 0, ())
            w = hinge_weight_terms(*acc.hinge_data()).w
            omega_angle = omega_angle.index_copy(-1, self._hinge_index(z.device)["interior"], self.bending_weight * w)
        return torch.cat([omega_len, omega_angle], dim=-1)

    def _raise_if_inadmissible_reference(self, z: torch.Tensor) -> None:
        value = self._evaluate(z, z, order=0).value
        self._raise_if_inadmissible(value, z, z)

    def _slots(self) -> np.ndarray:
        """Entries of ``z`` with nonzero weight: all lengths, and the interior angles if bending is on."""
        if "slots" not in self._index_cache:
            slots = np.arange(self.n_edges)
            if self.bending_weight != 0.0:
                slots = np.concatenate([slots, self.n_edges + self._hinge_tables()[0][:, 0]])
            self._index_cache["slots"] = slots
        return self._index_cache["slots"]

    # ------------------------------------------------------------------ evaluation
    def _evaluate(self, z_ref, z_def, order=0, blocks=(), cache=False):
        acc = _Accumulator.start(self, z_ref, z_def, order, blocks)
        if self._fixed is not None:
            self._add_fixed(acc)
        else:
            inv_len, weights = self._reference_terms(acc, cache)
            if self.membrane_weight != 0.0:
                self._add_lengths(acc, inv_len)
            if self.bending_weight != 0.0:
                acc.add_bending(self.bending_weight, weights)
        return acc.finish()

    def _reference_terms(self, acc: _Accumulator, cache: bool):
        """``(1 / l, hinge weights)`` of the reference, reused while the reference lengths come back unchanged.

        The cache compares the reference lengths by value (cheap next to the hinge-weight Hessians). Only
        :meth:`derivatives` uses it (``cache=True``): autograd and ``torch.func`` must see the computation.
        """
        order = min(acc.order, 2)
        cached = self._reference_cache
        if (
            cache
            and cached is not None
            and cached[1] >= order
            and cached[0].shape == acc.len_ref.shape
            and cached[0].dtype == acc.len_ref.dtype
            and cached[0].device == acc.len_ref.device
            and torch.equal(cached[0], acc.len_ref)
        ):
            return cached[2], cached[3]
        inv_len = 1.0 / acc.len_ref
        weights = None
        if self.bending_weight != 0.0:
            weights = hinge_weight_terms(*acc.hinge_data(), order)
        if cache:
            self._reference_cache = (acc.len_ref.detach().clone(), order, inv_len, weights)
        return inv_len, weights

    def _add_lengths(self, acc: _Accumulator, inv_len: torch.Tensor) -> None:
        """``eta (1 - r)^2`` per edge with ``r = l~ / l``; its derivatives in ``l`` and ``l~``."""
        eta = self.membrane_weight
        ratio = acc.len_def * inv_len
        gap = 1.0 - ratio
        value = eta * gap * gap
        grad_ref = grad_def = None
        hessian = {}
        if acc.order >= 1:
            two_gap_inv = 2.0 * eta * gap * inv_len
            grad_ref = two_gap_inv * ratio
            grad_def = -two_gap_inv
            inv_sq = 2.0 * eta * inv_len * inv_len
            formulas = {
                "ref_ref": lambda: inv_sq * ratio * (3.0 * ratio - 2.0),
                "ref_def": lambda: inv_sq * (1.0 - 2.0 * ratio),
                "def_def": lambda: inv_sq,
            }
            hessian = {block: formulas[block]() for block in acc.blocks}
        key = ("edges", str(acc.z_ref.device))
        if key not in self._index_cache:
            self._index_cache[key] = torch.arange(self.n_edges, device=acc.z_ref.device)
        acc.add_diagonal(self._index_cache[key], value, grad_ref, grad_def, hessian)

    def _add_fixed(self, acc: _Accumulator) -> None:
        key = (acc.z_ref.dtype, str(acc.z_ref.device))
        if key not in self._fixed_cast:
            slots = torch.as_tensor(self._slots(), device=acc.z_ref.device)
            self._fixed_cast[key] = (slots, self._fixed.to(device=acc.z_ref.device, dtype=acc.z_ref.dtype)[slots])
        slots, omega = self._fixed_cast[key]
        diff = acc.z_ref.index_select(-1, slots) - acc.z_def.index_select(-1, slots)
        value = omega * diff * diff
        grad_ref = grad_def = None
        hessian = {}
        if acc.order >= 1:
            grad_ref = 2.0 * omega * diff
            grad_def = -grad_ref
            hessian = {block: (-2.0 if block == "ref_def" else 2.0) * omega for block in acc.blocks}
        acc.add_diagonal(slots, value, grad_ref, grad_def, hessian)

    def _pattern_parts(self, block):
        if self._fixed is not None:
            slots = self._slots()
            return [(slots, slots)]
        parts = []
        if self.membrane_weight != 0.0:
            edges = np.arange(self.n_edges)
            parts.append((edges, edges))
        if self.bending_weight != 0.0:
            parts.append(self._bending_pattern(block))
        return parts
