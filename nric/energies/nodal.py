"""Deformation energies in vertex positions: an NRIC energy composed with the NRIC map (the nodal baseline).

``W_nodal[x, y] = W[Z(x), Z(y)]`` for the NRIC map ``Z`` (:mod:`nric.coords`) and an NRIC energy ``W``
(:class:`~nric.energies.ShellEnergy` for :class:`NodalShellEnergy`). It is the same energy, not a
re-implementation: ``nodal_shell_energy(x, y) == shell_energy(to_nric(x), to_nric(y))`` for every pair
(unlike GOAST's nodal ``SimpleBendingDeformation``, which drops the factor 3 of ``d_e``).

Derivatives follow by the chain rule, with ``J = dZ/dx`` (the sparse NRIC Jacobian) and the closed-form
second derivatives of :mod:`nric.coords_hessian`:

* gradients ``J(x)^T dW/dz_ref`` and ``J(y)^T dW/dz_def``;
* ``ref_ref = J(x)^T H_rr J(x) + sum_e (dW/dz_ref[e]) Hess Z_e(x)``, ``def_def`` likewise in ``y``, and
  ``ref_def = J(x)^T H_rd J(y)`` (entry ``(r, c) = d2W / dx[r] dy[c]``, indices ``3 v + c`` vertex-major).

Assembly is element-local and batched: every NRIC Hessian entry ``(r, c)`` of the energy (whatever its
pattern, as long as it couples entries of one hinge or one face) is assigned once to a hinge whose five
lengths and angle hold both ``r`` and ``c``; per hinge the ``12 x 12`` matrix ``J_h^T H_h J_h`` plus the
angle's weighted Hessian is formed with batched matrix products and scattered into the fixed vertex-pair
pattern :func:`nric.coords_hessian.hessian_pattern`, shared by all three blocks.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
import torch

from ..coords import _nric_gradients, nric_map
from ..coords_hessian import (
    _add_length_contraction,
    _dihedral_hessian_factors,
    _hinge_chunks,
    _hinge_points,
    _indices as _hessian_indices,
    hessian_pattern,
    hinge_stencils,
)
from ..errors import InadmissibleNRICError
from ..topology import Topology
from .bending import hinge_edges
from .shell import HESSIAN_BLOCKS, EnergyDerivatives, ShellEnergy

__all__ = ["NodalEnergy", "NodalShellEnergy", "nodal_shell_energy"]


# --------------------------------------------------------------------------- elements
class _Elements:
    """One kind of element (hinges or faces): its stencil, the NRIC entries it holds and their Jacobian layout.

    Attributes
    ----------
    stencil : (n_elements, s) int64 array
        Vertices of every element (hinges: ``(i, j, k, l)``; faces: ``F[f]``).
    variables : (n_elements, m) int64 array
        NRIC entries held (hinges: five lengths then the angle; faces: three lengths).
    lengths : (n_elements, m_len) int64 array
        Edges of the length entries (the first ``m_len`` variables).
    signs : (n_elements, m_len, s) float64 array
        ``d lengths[e] / d x_slot = signs * dl[e]``: ``+1`` at the slot of ``edges[e, 1]``, ``-1`` at ``edges[e, 0]``.
    has_dihedral : bool
        The last variable is the angle of the element (hinges, in ``topo.interior_edges`` order).
    """

    def __init__(self, topo: Topology, stencil, lengths, has_dihedral: bool):
        self.stencil = np.ascontiguousarray(stencil, np.int64)
        self.lengths = np.ascontiguousarray(lengths, np.int64)
        self.has_dihedral = has_dihedral
        variables = [self.lengths]
        if has_dihedral:
            variables.append((topo.n_edges + topo.interior_edges)[:, None])
        self.variables = np.concatenate(variables, axis=1)
        ends = topo.edges[self.lengths]  # (n, m_len, 2)
        at = self.stencil[:, None, None, :] == ends[..., None]  # (n, m_len, 2 ends, s)
        if not (at.sum(-1) == 1).all():
            raise AssertionError("element stencil does not hold the ends of its edges")  # internal invariant
        self.signs = at[:, :, 1].astype(np.float64) - at[:, :, 0].astype(np.float64)
        self._device_cache: dict = {}

    @property
    def n(self) -> int:
        return len(self.stencil)

    @property
    def size(self) -> int:
        """``3 s``: rows of the element matrix."""
        return 3 * self.stencil.shape[1]

    def tensors(self, topo: Topology, device, dtype) -> dict:
        key = (str(device), dtype)
        if key not in self._device_cache:
            self._device_cache[key] = {
                "lengths": torch.tensor(self.lengths.reshape(-1), device=device),
                "signs": torch.tensor(self.signs, dtype=dtype, device=device),
                "scatter": torch.tensor(hessian_pattern(topo).scatter_index(self.stencil).reshape(-1), device=device),
            }
        return self._device_cache[key]

    def jacobians(self, dl, dtheta, t: dict, sl: slice) -> torch.Tensor:
        """``(..., n_chunk, m, 3 s)`` Jacobians of the element variables in the element's coordinates."""
        m_len, s = self.lengths.shape[1], self.stencil.shape[1]
        edge_dl = dl.index_select(-2, t["lengths"][m_len * sl.start : m_len * sl.stop])
        edge_dl = edge_dl.unflatten(-2, (-1, m_len))  # (..., c, m_len, 3)
        J = (t["signs"][sl][..., None] * edge_dl[..., :, None, :]).flatten(-2)  # (..., c, m_len, 3 s)
        if self.has_dihedral:
            J = torch.cat([J, dtheta[..., sl, :, :].flatten(-2)[..., None, :]], dim=-2)
        return J


def _hinge_elements(topo: Topology) -> _Elements:
    return _Elements(topo, hinge_stencils(topo), hinge_edges(topo)[0], has_dihedral=True)


def _face_elements(topo: Topology) -> _Elements:
    return _Elements(topo, topo.faces, topo.face_edges, has_dihedral=False)


def _holders(group: _Elements, n_z: int) -> np.ndarray:
    """``(n_z, width)`` elements of ``group`` holding each NRIC entry, padded with ``-1``."""
    m = group.variables.shape[1]
    var = group.variables.reshape(-1)
    elem = np.repeat(np.arange(group.n), m)
    order = np.argsort(var, kind="stable")
    counts = np.bincount(var, minlength=n_z)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    holders = np.full((n_z, max(int(counts.max()), 1)), -1, np.int64)
    holders[var[order], np.arange(len(var)) - start[var[order]]] = elem[order]
    return holders


def _assign(rows, cols, groups, topo: Topology):
    """Assign NRIC Hessian entries ``(rows[t], cols[t])`` to an element holding both.

    Any holder will do: the assembled matrix is the sum over elements, and symmetric blocks are symmetrised
    per element. Entries on boundary-edge angles (constant 0 in positions) are dropped. Returns, per group,
    the entry numbers and their positions ``element * m * m + m * local_row + local_col`` in that group's
    local Hessians.

    Raises
    ------
    ValueError
        If an entry couples NRIC entries that no hinge or face holds together.
    """
    E = topo.n_edges
    rows = np.asarray(rows, np.int64)
    cols = np.asarray(cols, np.int64)
    has_support = np.zeros(2 * E, bool)
    has_support[:E] = True
    has_support[E + topo.interior_edges] = True
    open_ = np.flatnonzero(has_support[rows] & has_support[cols])
    element_of = np.full(len(rows), -1, np.int64)
    group_of = np.full(len(rows), -1, np.int64)
    hinge_of_edge = np.full(E, -1, np.int64)
    hinge_of_edge[topo.interior_edges] = np.arange(len(topo.interior_edges))

    def try_candidates(g, entries, cand, other):
        """Keep ``cand`` (an element holding one side of each entry) where it also holds ``other``."""
        holds = (cand >= 0) & (groups[g].variables[np.maximum(cand, 0)] == other[entries, None]).any(-1)
        element_of[entries[holds]] = cand[holds]
        group_of[entries[holds]] = g
        return entries[~holds]

    for g, group in enumerate(groups):
        if len(open_) == 0 or group.n == 0:
            continue
        left = []
        for chunk in np.array_split(open_, max(1, len(open_) // 1_000_000)):
            if group.has_dihedral:
                # Most entries sit in the hinge of the row's or the column's edge (which holds that side).
                chunk = try_candidates(g, chunk, hinge_of_edge[rows[chunk] % E], cols)
                chunk = try_candidates(g, chunk, hinge_of_edge[cols[chunk] % E], rows)
            left.append(chunk)
        rest = np.concatenate(left)
        if len(rest):
            holders = _holders(group, 2 * E)
            for k in range(holders.shape[1]):
                rest = try_candidates(g, rest, holders[rows[rest], k], cols)
        open_ = rest
    if len(open_):
        r, c = int(rows[open_[0]]), int(cols[open_[0]])
        raise ValueError(
            f"energy Hessian: entry ({r}, {c}) couples NRIC entries that no hinge or face holds together "
            f"({len(open_)} such entries); nodal assembly needs element-local couplings"
        )
    out = []
    for g, group in enumerate(groups):
        m = group.variables.shape[1]
        entries = np.flatnonzero(group_of == g)
        e = element_of[entries]
        local_r = np.argmax(group.variables[e] == rows[entries, None], axis=-1)
        local_c = np.argmax(group.variables[e] == cols[entries, None], axis=-1)
        out.append((entries, e * m * m + m * local_r + local_c))
    return out


# --------------------------------------------------------------------------- the energy
class NodalEnergy:
    """An NRIC energy as a function of vertex positions: ``W_nodal[x, y] = energy[Z(x), Z(y)]``.

    Same interface as the NRIC energies (``value``, ``derivatives``, ``gradient``, ``hessian``,
    ``hessian_pattern``, ``assemble_hessian``), with positions ``(..., n_vertices, 3)`` in place of NRIC
    vectors and Hessian blocks in the ``(3 n_vertices, 3 n_vertices)`` vertex-major space.

    Parameters
    ----------
    energy : NRICEnergy
        Any energy with the :class:`~nric.energies.NRICEnergy` interface whose Hessian couples only NRIC
        entries of a common hinge or face (true of the shell and quadratic energies).
    """

    def __init__(self, energy):
        missing = [name for name in ("topo", "value", "derivatives") if not hasattr(energy, name)]
        if missing or not isinstance(energy.topo, Topology):
            raise TypeError(
                f"energy: expected an NRIC energy (value, derivatives, topo), got {type(energy).__name__}"
                + (f" without {', '.join(missing)}" if missing else "")
            )
        self.energy = energy
        self.topo: Topology = energy.topo
        self.n_vertices = self.topo.n_vertices
        self._groups = None
        self._assignment: dict = {}
        self._assignment_t: dict = {}

    def __repr__(self):
        return f"NodalEnergy({self.energy!r})"

    # ------------------------------------------------------------------ input handling
    def _prepare(self, V_ref, V_def):
        V_ref = _as_positions(V_ref, "V_ref", self.n_vertices)
        V_def = _as_positions(V_def, "V_def", self.n_vertices, like=V_ref)
        if V_ref.device != V_def.device:
            raise ValueError(f"V_ref and V_def must be on one device, got {V_ref.device} and {V_def.device}")
        dtype = torch.promote_types(V_ref.dtype, V_def.dtype)
        try:
            batch = tuple(np.broadcast_shapes(tuple(V_ref.shape[:-2]), tuple(V_def.shape[:-2])))
        except ValueError:
            raise ValueError(
                f"V_ref and V_def: batch shapes must broadcast, got {tuple(V_ref.shape)} and {tuple(V_def.shape)}"
            ) from None
        shape = batch + (self.n_vertices, 3)
        return V_ref.to(dtype).expand(shape), V_def.to(dtype).expand(shape)

    def _call_energy(self, method, z_ref, z_def, **kwargs):
        try:
            return method(z_ref, z_def, **kwargs)
        except InadmissibleNRICError as err:
            raise InadmissibleNRICError(
                f"V_ref, V_def: the positions give inadmissible NRIC (z_ref = Z(V_ref), z_def = Z(V_def)): {err}"
            ) from None

    # ------------------------------------------------------------------ public API
    def value(self, V_ref, V_def, *, check: bool = True) -> torch.Tensor:
        """Energy ``W[Z(V_ref), Z(V_def)]``, differentiable in both arguments (also twice).

        Parameters
        ----------
        V_ref, V_def : (..., n_vertices, 3) float tensor
            Undeformed and deformed positions, broadcastable batch dimensions.
        check : bool
            Raise :class:`~nric.errors.InadmissibleNRICError` for degenerate input; else ``+inf`` there.

        Returns
        -------
        (...) tensor
        """
        V_ref, V_def = self._prepare(V_ref, V_def)
        return self._call_energy(
            self.energy.value, nric_map(V_ref, self.topo), nric_map(V_def, self.topo), check=check
        )

    def derivatives(self, V_ref, V_def, order: int = 1, *, check: bool = True, blocks=HESSIAN_BLOCKS):
        """Value, gradients and (``order=2``) Hessian blocks in positions, by the chain rule in closed form.

        Parameters
        ----------
        V_ref, V_def : (..., n_vertices, 3) float tensor
        order : {1, 2}
        check : bool
            See :meth:`value`; with ``False`` degenerate entries get ``+inf`` value and NaN derivatives.
        blocks : iterable of {'ref_ref', 'ref_def', 'def_def'}

        Returns
        -------
        EnergyDerivatives
            ``grad_ref``, ``grad_def`` are ``(..., n_vertices, 3)``; ``hessian[block]`` is
            ``(rows, cols, values)`` with ``rows``, ``cols`` ``(nnz,)`` int64 in CSR order of the
            ``(3 n_vertices, 3 n_vertices)`` matrix (no duplicates; one pattern for all blocks) and
            ``values`` ``(..., nnz)``. Not differentiable.
        """
        if order not in (1, 2):
            raise ValueError(f"order: expected 1 or 2, got {order!r}")
        blocks = tuple(blocks) if order == 2 else ()
        for block in blocks:
            if block not in HESSIAN_BLOCKS:
                raise ValueError(f"blocks: expected names among {HESSIAN_BLOCKS}, got {block!r}")
        V_ref, V_def = self._prepare(V_ref, V_def)
        topo = self.topo
        # One forward of the NRIC map per shape, kept on the tape for the gradient J^T dW/dz (its closed-form
        # backward); the energy itself is evaluated on detached copies.
        with torch.enable_grad():
            leaves = {"ref": V_ref.detach().requires_grad_(True), "def": V_def.detach().requires_grad_(True)}
            z = {name: nric_map(V, topo) for name, V in leaves.items()}
        with torch.no_grad():
            d = self._call_energy(
                self.energy.derivatives, z["ref"].detach(), z["def"].detach(), order=order, check=check, blocks=blocks
            )
            grad_ref, grad_def = torch.autograd.grad([z["ref"], z["def"]], [leaves["ref"], leaves["def"]],
                                                     [d.grad_ref, d.grad_def])
            hessian = None
            if order == 2:
                values = self._hessian_values(V_ref.detach(), V_def.detach(), d, blocks)
                pat = hessian_pattern(topo)
                hessian = {block: (pat.rows, pat.cols, values[block]) for block in blocks}
        return EnergyDerivatives(value=d.value, grad_ref=grad_ref, grad_def=grad_def, hessian=hessian)

    def gradient(self, V_ref, V_def, *, check: bool = True):
        """``(grad_ref, grad_def)``, each ``(..., n_vertices, 3)``: see :meth:`derivatives`."""
        d = self.derivatives(V_ref, V_def, order=1, check=check)
        return d.grad_ref, d.grad_def

    def hessian(self, V_ref, V_def, block: str = "def_def", *, check: bool = True) -> sp.csr_matrix:
        """One Hessian block of a single pair as a ``(3 n_vertices, 3 n_vertices)`` CSR matrix.

        ``block='ref_def'`` has entry ``(r, c) = d2W / dV_ref[r] dV_def[c]`` (``r = 3 v + coordinate``).
        """
        if block not in HESSIAN_BLOCKS:
            raise ValueError(f"block: expected one of {HESSIAN_BLOCKS}, got {block!r}")
        V_ref, V_def = self._prepare(V_ref, V_def)
        if V_ref.ndim != 2:
            raise ValueError(
                f"V_ref, V_def: hessian takes a single pair of shape (n_vertices, 3), got batch shape "
                f"{tuple(V_ref.shape[:-2])}; use derivatives(order=2) for batches"
            )
        d = self.derivatives(V_ref, V_def, order=2, check=check, blocks=(block,))
        return self.assemble_hessian(block, d.hessian[block][2])

    def hessian_pattern(self, block: str = "def_def"):
        """``(rows, cols)`` int64 arrays of every Hessian block (one shared, read-only CSR-ordered pattern)."""
        if block not in HESSIAN_BLOCKS:
            raise ValueError(f"block: expected one of {HESSIAN_BLOCKS}, got {block!r}")
        pat = hessian_pattern(self.topo)
        return pat.rows, pat.cols

    def assemble_hessian(self, block: str, values) -> sp.csr_matrix:
        """CSR matrix of ``(nnz,)`` values of ``block`` on :meth:`hessian_pattern` (no sorting, no summing)."""
        if block not in HESSIAN_BLOCKS:
            raise ValueError(f"block: expected one of {HESSIAN_BLOCKS}, got {block!r}")
        return hessian_pattern(self.topo).to_scipy(values)

    # ------------------------------------------------------------------ Hessian assembly
    def _element_groups(self):
        if self._groups is None:
            self._groups = (_hinge_elements(self.topo), _face_elements(self.topo))
        return self._groups

    def _local_index(self, block: str, rows, cols, device):
        """Per element group: ``(entries, positions, bounds)`` placing energy Hessian values in local Hessians.

        Sorted by element, so the entries of elements ``[a, b)`` are ``entries[bounds[a]:bounds[b]]``.
        """
        if block not in self._assignment:
            self._assignment[block] = _assign(rows, cols, self._element_groups(), self.topo)
        key = (block, str(device))
        if key not in self._assignment_t:
            tables = []
            for group, (entries, pos) in zip(self._element_groups(), self._assignment[block]):
                order = np.argsort(pos, kind="stable")
                m2 = group.variables.shape[1] ** 2
                bounds = np.searchsorted(pos[order], np.arange(group.n + 1) * m2)
                tables.append((torch.tensor(entries[order], device=device), torch.tensor(pos[order], device=device),
                               bounds))
            self._assignment_t[key] = tables
        return self._assignment_t[key]

    def _hessian_values(self, V_ref, V_def, d: EnergyDerivatives, blocks) -> dict:
        topo = self.topo
        device, dtype = V_ref.device, V_ref.dtype
        E = topo.n_edges
        batch = V_ref.shape[:-2]
        batch_numel = math.prod(batch)
        hidx = _hessian_indices(topo, device)
        points = {"ref": V_ref, "def": V_def}
        weights = {"ref": d.grad_ref, "def": d.grad_def}  # dW/dz, the weights of the second-order terms
        used = {name for block in blocks for name in block.split("_")}
        jac = {name: _nric_gradients(points[name], topo) for name in used}
        nnz = hessian_pattern(topo).nnz
        out = {block: V_ref.new_zeros(*batch, nnz) for block in blocks}
        for g, group in enumerate(self._element_groups()):
            m, size = group.variables.shape[1], group.size
            active = {}
            for block in blocks:
                rows, cols, vals = d.hessian[block]
                entries, pos, bounds = self._local_index(block, rows, cols, device)[g]
                a, b = block.split("_")
                if len(entries) or (group.has_dihedral and a == b):
                    active[block] = (vals, entries, pos, bounds)
            if group.n == 0 or not active:
                continue
            t = group.tensors(topo, device, dtype)
            w_hinge = {}
            if group.has_dihedral:
                w_hinge = {a: weights[a][..., E:].index_select(-1, hidx["interior"]) for a in used}
            for sl in _hinge_chunks(group.n, batch_numel):
                J = {name: group.jacobians(*jac[name], t, sl) for name in used}
                for block, (vals, entries, pos, bounds) in active.items():
                    a, b = block.split("_")
                    # The energy's Hessian on this chunk's elements, halved for the symmetric blocks (below).
                    h = V_ref.new_zeros(*batch, (sl.stop - sl.start) * m * m)
                    lo, hi = int(bounds[sl.start]), int(bounds[sl.stop])
                    if hi > lo:
                        h.index_add_(-1, pos[lo:hi] - sl.start * m * m, vals.index_select(-1, entries[lo:hi]),
                                     alpha=0.5 if a == b else 1.0)
                    h_J = h.unflatten(-1, (-1, m, m)) @ J[b]
                    if a != b:
                        local = J[a].transpose(-1, -2) @ h_J
                    else:
                        # One product gives A = J^T (H/2) J + X^T (w Y) with A + A^T = the block (the second
                        # term is the dihedrals' weighted Hessian); A + A^T is symmetric to the last bit.
                        left, right = J[a], h_J
                        if group.has_dihedral:
                            X, Y = _dihedral_hessian_factors(*_hinge_points(points[a], hidx, sl), w_hinge[a][..., sl])
                            left, right = torch.cat([left, X], dim=-2), torch.cat([right, Y], dim=-2)
                        local = left.transpose(-1, -2) @ right
                        local = local + local.transpose(-1, -2)
                    index = t["scatter"][size * size * sl.start : size * size * sl.stop]
                    out[block].index_add_(-1, index, local.reshape(*batch, -1))
        for block in blocks:
            a, b = block.split("_")
            if a == b:
                _add_length_contraction(out[block], points[a], topo, weights[a][..., :E])
        return out


class NodalShellEnergy(NodalEnergy):
    """The discrete shell energy of NRIC.md §5 in vertex positions: ``ShellEnergy`` composed with the NRIC map.

    Parameters
    ----------
    topo : Topology
    bending_weight : float
        ``eta_b`` (default 1e-3), with the factor 3 of ``d_e`` (the same energy as the NRIC one).
    mu, lam : float
        Membrane parameters (default 1).
    membrane_weight : float
        ``eta_mem`` (default 1).
    """

    def __init__(self, topo: Topology, bending_weight: float = 1e-3, mu: float = 1.0, lam: float = 1.0,
                 membrane_weight: float = 1.0):
        super().__init__(ShellEnergy(topo, bending_weight=bending_weight, mu=mu, lam=lam,
                                     membrane_weight=membrane_weight))

    @property
    def bending_weight(self) -> float:
        return self.energy.bending_weight

    @property
    def membrane_weight(self) -> float:
        return self.energy.membrane_weight

    @property
    def mu(self) -> float:
        return self.energy.mu

    @property
    def lam(self) -> float:
        return self.energy.lam

    def __repr__(self):
        e = self.energy
        return (
            f"NodalShellEnergy(n_vertices={self.n_vertices}, bending_weight={e.bending_weight}, mu={e.mu}, "
            f"lam={e.lam}, membrane_weight={e.membrane_weight})"
        )


def nodal_shell_energy(V_ref, V_def, topo: Topology, bending_weight: float = 1e-3, mu: float = 1.0,
                       lam: float = 1.0, *, check: bool = True):
    """Discrete shell energy of positions, ``shell_energy(to_nric(V_ref), to_nric(V_def))`` (see
    :class:`NodalShellEnergy`).

    Parameters
    ----------
    V_ref, V_def : (..., n_vertices, 3) float array or tensor
    topo : Topology
    check : bool
        Raise :class:`~nric.errors.InadmissibleNRICError` on degenerate input (default); else ``+inf``.

    Returns
    -------
    float (numpy input, no batch), (...) float64 array (numpy input, batch), or differentiable tensor.
    """
    from .shell import evaluate_like_inputs

    energy = NodalShellEnergy(topo, bending_weight=bending_weight, mu=mu, lam=lam)
    return evaluate_like_inputs(energy, V_ref, V_def, check)


def _as_positions(V, name: str, n_vertices: int, like: torch.Tensor | None = None) -> torch.Tensor:
    from .shell import _as_tensor

    t = _as_tensor(V, name, like)
    if t.ndim < 2 or t.shape[-1] != 3 or t.shape[-2] != n_vertices:
        raise ValueError(f"{name}: expected shape (..., n_vertices = {n_vertices}, 3), got {tuple(t.shape)}")
    return t
