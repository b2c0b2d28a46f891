"""Deformation energies ``W[z_ref, z_def]`` on NRIC: the shared interface and the discrete shell energy.

``W[z_ref, z_def] = membrane_weight * W_mem + bending_weight * W_bend`` (NRIC.md §5.3): the first argument
is the undeformed shape and every weight comes from it. :mod:`.membrane` and :mod:`.bending` hold the
per-face and per-hinge closed forms; this module gathers element data, scatters derivatives and assembles
sparse Hessians.

Interface (:class:`NRICEnergy`, shared by :class:`ShellEnergy` and :class:`~.quadratic.QuadraticEnergy`)
---------------------------------------------------------------------------------------------------------
Every method is batched: ``z_ref`` and ``z_def`` are ``(..., 2 * n_edges)`` tensors with broadcastable
leading dimensions (the geodesic solver passes all ``K`` segments of a path at once).

``value``        differentiable energy (a custom autograd Function with a closed-form, differentiable
                 backward: gradcheck and gradgradcheck pass).
``derivatives``  value, both gradients and, for ``order=2``, the Hessian blocks ``'ref_ref'``, ``'ref_def'``,
                 ``'def_def'`` as ``(rows, cols, values)`` triplets on a pattern fixed per energy object.
``gradient``     ``(grad_ref, grad_def)``.
``hessian``      one block of one pair as a ``scipy.sparse.csr_matrix``.

The triplet pattern of a block is fixed per energy object (:meth:`NRICEnergy.hessian_pattern`): element
entries in element order, duplicates to be summed. :meth:`NRICEnergy.assemble_hessian` sums values into a
CSR matrix through a map computed once per block (about 2 s for the three blocks at 82k faces, then
bincount-fast).

Inadmissible input
------------------
A reference face is inadmissible if a length is not positive and finite or its area is (near) zero
(``area <= degenerate_area_ratio(dtype) * longest_side**2``: 1e-12 in float64, scaled with the machine
epsilon in other dtypes, about 5.4e-4 in float32); a deformed face if a length is not positive and finite or
it violates the strict triangle inequality (zero or NaN area); an angle the energy reads (interior edges, when
bending is on) if it is not finite. With ``check=True`` (the default) such input
raises :class:`~nric.errors.InadmissibleNRICError` naming the first offending face or edge. With
``check=False`` (what line searches use) the energy of every inadmissible batch entry is ``+inf``, never
NaN, and its gradients and Hessian values are NaN: they do not exist there, and the ``+inf`` value says so.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import torch

from ..errors import InadmissibleNRICError
from ..topology import Topology
from ..triangle import area_from_sorted_sides, broadcast_shapes, sorted_sides
from .bending import bending_hinge_terms, hinge_edges, hinge_weight_terms
from .membrane import membrane_face_terms

__all__ = [
    "HESSIAN_BLOCKS",
    "DEGENERATE_AREA_RATIO",
    "degenerate_area_ratio",
    "EnergyDerivatives",
    "NRICEnergy",
    "ShellEnergy",
    "shell_energy",
]

#: The three Hessian blocks: d2W/dz_ref2, d2W/dz_ref dz_def (entry (r, c) = d2W / dz_ref[r] dz_def[c]),
#: d2W/dz_def2.
HESSIAN_BLOCKS = ("ref_ref", "ref_def", "def_def")

#: A float64 reference face with ``area <= DEGENERATE_AREA_RATIO * longest_side**2`` is (near) degenerate:
#: its weights ``1/A`` would be meaningless. Other dtypes use :func:`degenerate_area_ratio`.
DEGENERATE_AREA_RATIO = 1e-12


def degenerate_area_ratio(dtype: torch.dtype) -> float:
    """The degenerate-area threshold of :data:`DEGENERATE_AREA_RATIO` for lengths of ``dtype``.

    The float64 value scaled with the machine epsilon (float32: about 5.4e-4). A fixed 1e-12 lies below
    float32 rounding: the area of a face that thin is rounding noise of its (rounded) lengths, since the
    triangle-inequality margin ``b + c - a`` it rests on is about ``8 (area / a^2)^2 a``, which is below one
    float32 ulp of ``a`` for every ratio under about 1.2e-4. Scaling with eps keeps float64 unchanged.
    """
    return DEGENERATE_AREA_RATIO * torch.finfo(dtype).eps / torch.finfo(torch.float64).eps


@dataclass
class EnergyDerivatives:
    """Energy and derivatives of a batch of pairs ``(z_ref, z_def)``.

    Attributes
    ----------
    value : (...) tensor
    grad_ref, grad_def : (..., 2 * n_edges) tensor
    hessian : dict or None
        For ``order=2``: block name -> ``(rows, cols, values)``; ``rows``, ``cols`` are ``(nnz,)`` int64
        numpy arrays (fixed per energy object, duplicates allowed and meant to be summed), ``values`` a
        ``(..., nnz)`` tensor. ``'ref_ref'`` and ``'def_def'`` list both triangles; ``'ref_def'`` entry
        ``(r, c)`` is ``d2W / dz_ref[r] dz_def[c]``.
    """

    value: torch.Tensor
    grad_ref: torch.Tensor
    grad_def: torch.Tensor
    hessian: dict | None = None


@dataclass
class _Evaluation:
    """What an energy's ``_evaluate`` returns; ``hessian`` maps block -> ``(..., nnz)`` values."""

    value: torch.Tensor
    grad_ref: torch.Tensor | None = None
    grad_def: torch.Tensor | None = None
    hessian: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- face data and admissibility
def sorted_heron_area(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor):
    """Kahan's sorted Heron area of triangles with sides ``a, b, c``, with the longest and shortest side.

    Returns
    -------
    area, longest, shortest : (...) tensors (area NaN for violated triangle inequalities)
    """
    longest, middle, shortest = sorted_sides(a, b, c)
    return area_from_sorted_sides(longest, middle, shortest), longest, shortest


def face_inadmissible(area, longest, shortest, reference: bool) -> torch.Tensor:
    """``(..., n_faces)`` bool: faces that make the input inadmissible (see the module docstring).

    Parameters
    ----------
    area, longest, shortest : (..., n_faces) tensor
        From :func:`sorted_heron_area`.
    reference : bool
        Undeformed faces must not be (near) degenerate; deformed faces only need a positive area.
    """
    threshold = degenerate_area_ratio(longest.dtype) * longest * longest if reference else 0.0
    ok = (shortest > 0) & (longest < math.inf) & (area > threshold)
    return ~ok


def _fmt(values) -> str:
    return "[" + ", ".join(f"{float(v):.6g}" for v in values) + "]"


def _face_message(name: str, f: int, topo: Topology, lengths: list, area: float, reference: bool,
                  dtype: torch.dtype = torch.float64) -> str:
    where = f"face {f} (vertices {topo.faces[f].tolist()}, edges {topo.face_edges[f].tolist()})"
    if not all(math.isfinite(x) and x > 0 for x in lengths):
        return f"{name}: {where} has lengths {_fmt(lengths)}, expected positive finite lengths"
    if reference:
        ratio, dtype_name = degenerate_area_ratio(dtype), str(dtype).replace("torch.", "")
        return (
            f"{name}: reference {where} has near-zero area {area:.3g} with lengths {_fmt(lengths)}, expected "
            f"area > {ratio:.3g} * longest_side^2 = {ratio * max(lengths) ** 2:.3g} ({dtype_name})"
        )
    return (
        f"{name}: deformed {where} violates the triangle inequality: lengths {_fmt(lengths)} (area {area:.3g}), "
        f"expected each length strictly less than the sum of the other two"
    )


def _index_add(out: torch.Tensor, index: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    """``out.index_add(-1, index, src)``; in place when autograd does not record."""
    if torch.is_grad_enabled():
        return out.index_add(-1, index, src)
    return out.index_add_(-1, index, src)


# --------------------------------------------------------------------------- autograd Function
class _EnergyFunction(torch.autograd.Function):
    """``(z_ref, z_def) -> W`` with closed-form backward and jvp built from differentiable ops.

    Double backward differentiates the closed-form gradient; ``generate_vmap_rule`` plus ``jvp`` let
    ``torch.func`` transforms (``grad``, ``jacrev``, ``jacfwd``, ``hessian``, ``vmap``) through it.
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(z_ref, z_def, energy):
        return energy._evaluate(z_ref, z_def, order=0).value

    @staticmethod
    def setup_context(ctx, inputs, output):
        z_ref, z_def, energy = inputs
        ctx.save_for_backward(z_ref, z_def)
        ctx.save_for_forward(z_ref, z_def)
        ctx.energy = energy

    @staticmethod
    def backward(ctx, grad_value):
        z_ref, z_def = ctx.saved_tensors
        ev = ctx.energy._evaluate(z_ref, z_def, order=1)
        grad_ref = grad_def = None
        if ctx.needs_input_grad[0]:
            grad_ref = (grad_value[..., None] * ev.grad_ref).sum_to_size(z_ref.shape)
        if ctx.needs_input_grad[1]:
            grad_def = (grad_value[..., None] * ev.grad_def).sum_to_size(z_def.shape)
        return grad_ref, grad_def, None

    @staticmethod
    def jvp(ctx, tangent_ref, tangent_def, _):
        z_ref, z_def = ctx.saved_tensors
        ev = ctx.energy._evaluate(z_ref, z_def, order=1)
        out = 0.0
        if tangent_ref is not None:
            out = out + (ev.grad_ref * tangent_ref).sum(-1)
        if tangent_def is not None:
            out = out + (ev.grad_def * tangent_def).sum(-1)
        return out


# --------------------------------------------------------------------------- shared interface
class NRICEnergy:
    """Base of the energies ``W[z_ref, z_def]`` on NRIC: batching, checks, autograd and sparse assembly.

    Subclasses implement ``_evaluate(z_ref, z_def, order, blocks)`` returning an :class:`_Evaluation` (with
    ``+inf`` value for inadmissible batch entries), ``_pattern_parts(block)`` (the ``(rows, cols)`` pieces
    in the order of the values ``_evaluate`` concatenates) and ``_reads_dihedrals``.
    """

    def __init__(self, topo: Topology):
        if not isinstance(topo, Topology):
            raise TypeError(f"topo: expected a nric.Topology, got {type(topo).__name__}")
        self.topo = topo
        self.n_edges = topo.n_edges
        self._index_cache: dict = {}
        self._patterns: dict = {}
        self._csr_maps: dict = {}

    # ------------------------------------------------------------------ index tensors
    # Element data is "structure of arrays": slot m of every element is one contiguous (..., n_elements)
    # tensor, so gathers and scatters use slot-major index vectors (all elements' slot 0, then slot 1, ...).
    def _face_index(self, device) -> torch.Tensor:
        """``(3 * n_faces,)`` slot-major edge index of the faces' local edges."""
        key = ("faces", str(device))
        if key not in self._index_cache:
            self._index_cache[key] = torch.tensor(self.topo.face_edges.T.reshape(-1), device=device)
        return self._index_cache[key]

    def _hinge_index(self, device) -> dict:
        """Hinge index tensors, built on first use only (never when no term reads hinges)."""
        key = ("hinges", str(device))
        if key not in self._index_cache:
            edges, faces = self._hinge_tables()
            t = lambda a: torch.tensor(np.ascontiguousarray(a), device=device)  # noqa: E731
            self._index_cache[key] = {
                "edges": t(edges.T.reshape(-1)),
                "interior": t(edges[:, 0]),
                "dihedral": t(self.n_edges + edges[:, 0]),
                "face0": t(faces[:, 0]),
                "face1": t(faces[:, 1]),
            }
        return self._index_cache[key]

    def _hinge_tables(self):
        """``hinge_edges(topo)``, computed on first use."""
        if "hinge_tables" not in self._index_cache:
            self._index_cache["hinge_tables"] = hinge_edges(self.topo)
        return self._index_cache["hinge_tables"]

    # ------------------------------------------------------------------ input handling
    def _prepare(self, z_ref, z_def):
        z_ref = _as_tensor(z_ref, "z_ref")
        z_def = _as_tensor(z_def, "z_def", like=z_ref)
        if z_ref.device != z_def.device:
            raise ValueError(f"z_ref and z_def must be on one device, got {z_ref.device} and {z_def.device}")
        dtype = torch.promote_types(z_ref.dtype, z_def.dtype)
        z_ref, z_def = z_ref.to(dtype), z_def.to(dtype)
        n = 2 * self.n_edges
        for name, z in (("z_ref", z_ref), ("z_def", z_def)):
            if z.ndim < 1 or z.shape[-1] != n:
                raise ValueError(
                    f"{name}: expected shape (..., 2 * n_edges = {n}) for a mesh with {self.n_edges} edges, "
                    f"got {tuple(z.shape)}"
                )
        try:
            broadcast_shapes(z_ref.shape, z_def.shape)
        except RuntimeError:
            raise ValueError(
                f"z_ref and z_def: batch shapes must broadcast, got {tuple(z_ref.shape)} and {tuple(z_def.shape)}"
            ) from None
        return z_ref, z_def

    def _face_data(self, lengths: torch.Tensor):
        """Face lengths and areas of ``(..., n_edges)`` lengths.

        Returns
        -------
        x : tuple of three (..., n_faces) tensors
            Lengths of local edges 0, 1, 2.
        area, longest, shortest : (..., n_faces) tensors
        """
        x = lengths.index_select(-1, self._face_index(lengths.device)).unflatten(-1, (3, self.topo.n_faces))
        x = x.unbind(-2)
        return (x, *sorted_heron_area(*x))

    def _raise_if_inadmissible(self, value: torch.Tensor, z_ref: torch.Tensor, z_def: torch.Tensor) -> None:
        if bool(torch.isfinite(value).all()):
            return
        raise InadmissibleNRICError(self._diagnose(z_ref, z_def))

    def _diagnose(self, z_ref: torch.Tensor, z_def: torch.Tensor) -> str:
        """Message naming the first offending face or edge of the first inadmissible batch entry."""
        z_ref, z_def = (z.detach() for z in torch.broadcast_tensors(z_ref, z_def))
        batch_shape = z_ref.shape[:-1]
        n = self.n_edges
        zr, zd = z_ref.reshape(-1, 2 * n), z_def.reshape(-1, 2 * n)
        checks = []
        for name, z, reference in (("z_ref", zr, True), ("z_def", zd, False)):
            x, area, longest, shortest = self._face_data(z[:, :n])
            bad = face_inadmissible(area, longest, shortest, reference)
            checks.append((name, "face", bad, (torch.stack(x, -1), area, reference)))
        if self._reads_dihedrals:
            interior = self._hinge_index(zr.device)["interior"]
            for name, z in (("z_ref", zr), ("z_def", zd)):
                checks.append((name, "edge", ~torch.isfinite(z[:, n:].index_select(-1, interior)), None))
        bad_any = torch.stack([bad.any(-1) for _, _, bad, _ in checks]).any(0)
        if not bad_any.any():
            return "energy is not finite although no face or angle is inadmissible (overflow?)"
        b = int(torch.nonzero(bad_any)[0, 0])
        batch = "" if len(batch_shape) == 0 else str([int(i) for i in np.unravel_index(b, tuple(batch_shape))])
        for name, kind, bad, extra in checks:
            hits = torch.nonzero(bad[b])
            if len(hits) == 0:
                continue
            k = int(hits[0, 0])
            count = f" ({int(bad[b].sum())} inadmissible {kind}s in this entry)"
            label = f"{name}{batch}"
            if kind == "face":
                x, area, reference = extra
                return _face_message(label, k, self.topo, x[b, k].tolist(), float(area[b, k]), reference,
                                     area.dtype) + count
            e = int(self._hinge_tables()[0][k, 0])
            angle = float((zr if name == "z_ref" else zd)[b, n + e])
            return (
                f"{label}: dihedral angle of interior edge {e} {tuple(self.topo.edges[e].tolist())} is {angle}, "
                f"expected a finite number" + count
            )
        return "inadmissible input"  # unreachable: bad_any found an entry

    # ------------------------------------------------------------------ public API
    def value(self, z_ref, z_def, *, check: bool = True) -> torch.Tensor:
        """Energy ``W[z_ref, z_def]``, differentiable in both arguments (also twice).

        Parameters
        ----------
        z_ref, z_def : (..., 2 * n_edges) float tensor
            Undeformed and deformed NRIC, broadcastable batch dimensions.
        check : bool
            Raise :class:`~nric.errors.InadmissibleNRICError` for inadmissible input; with ``False``
            the value is ``+inf`` there.

        Returns
        -------
        (...) tensor

        Notes
        -----
        Under ``torch.func.vmap`` (and so ``jacfwd``, ``hessian``) pass ``check=False``: the check needs a
        Python bool of the result.
        """
        z_ref, z_def = self._prepare(z_ref, z_def)
        value = _EnergyFunction.apply(z_ref, z_def, self)
        if check:
            self._raise_if_inadmissible(value, z_ref, z_def)
        return value

    def derivatives(self, z_ref, z_def, order: int = 1, *, check: bool = True, blocks=HESSIAN_BLOCKS):
        """Value, gradients in both arguments and (``order=2``) sparse Hessian blocks, in closed form.

        Parameters
        ----------
        z_ref, z_def : (..., 2 * n_edges) float tensor
        order : {1, 2}
        check : bool
            See :meth:`value`; with ``False`` inadmissible entries get value ``+inf`` and NaN derivatives.
        blocks : iterable of {'ref_ref', 'ref_def', 'def_def'}
            Hessian blocks to compute for ``order=2`` (default all three).

        Returns
        -------
        EnergyDerivatives
            Not differentiable (computed under ``torch.no_grad``); use :meth:`value` with autograd for that.
        """
        if order not in (1, 2):
            raise ValueError(f"order: expected 1 or 2, got {order!r}")
        blocks = tuple(blocks) if order == 2 else ()
        for block in blocks:
            if block not in HESSIAN_BLOCKS:
                raise ValueError(f"blocks: expected names among {HESSIAN_BLOCKS}, got {block!r}")
        z_ref, z_def = self._prepare(z_ref, z_def)
        with torch.no_grad():
            ev = self._evaluate(z_ref, z_def, order=order, blocks=blocks, cache=True)
            if check:
                self._raise_if_inadmissible(ev.value, z_ref, z_def)
            # Masked unconditionally: deciding on the host whether any entry is bad would synchronise.
            bad = ~torch.isfinite(ev.value)[..., None]
            nan = float("nan")
            grad_ref = ev.grad_ref.masked_fill(bad, nan)
            grad_def = ev.grad_def.masked_fill(bad, nan)
            hess = {k: v.masked_fill(bad, nan) for k, v in ev.hessian.items()}
            hessian = None
            if order == 2:
                hessian = {k: (*self.hessian_pattern(k), hess[k]) for k in blocks}
        return EnergyDerivatives(value=ev.value, grad_ref=grad_ref, grad_def=grad_def, hessian=hessian)

    def gradient(self, z_ref, z_def, *, check: bool = True):
        """``(grad_ref, grad_def)``, each ``(..., 2 * n_edges)``: see :meth:`derivatives`."""
        d = self.derivatives(z_ref, z_def, order=1, check=check)
        return d.grad_ref, d.grad_def

    def hessian(self, z_ref, z_def, block: str = "def_def", *, check: bool = True) -> sp.csr_matrix:
        """One Hessian block of a single pair as a ``(2 * n_edges, 2 * n_edges)`` CSR matrix.

        ``block='ref_def'`` has entry ``(r, c) = d2W / dz_ref[r] dz_def[c]``.
        """
        if block not in HESSIAN_BLOCKS:
            raise ValueError(f"block: expected one of {HESSIAN_BLOCKS}, got {block!r}")
        z_ref, z_def = self._prepare(z_ref, z_def)
        shape = broadcast_shapes(z_ref.shape, z_def.shape)
        if len(shape) != 1:
            raise ValueError(
                f"z_ref, z_def: hessian takes a single pair of shape (2 * n_edges,), got batch shape {shape[:-1]}; "
                f"use derivatives(order=2) for batches"
            )
        d = self.derivatives(z_ref, z_def, order=2, check=check, blocks=(block,))
        return self.assemble_hessian(block, d.hessian[block][2])

    def hessian_pattern(self, block: str):
        """``(rows, cols)`` int64 arrays of a Hessian block (read-only, cached, duplicates allowed)."""
        if block not in self._patterns:
            parts = self._pattern_parts(block) or [(np.zeros(0, np.int64), np.zeros(0, np.int64))]
            rows = np.concatenate([r for r, _ in parts]).astype(np.int64)
            cols = np.concatenate([c for _, c in parts]).astype(np.int64)
            rows.setflags(write=False)
            cols.setflags(write=False)
            self._patterns[block] = (rows, cols)
        return self._patterns[block]

    def assemble_hessian(self, block: str, values) -> sp.csr_matrix:
        """Sum the ``(nnz,)`` triplet values of ``block`` into a CSR matrix, via a map cached per block."""
        if block not in self._csr_maps:
            rows, cols = self.hessian_pattern(block)
            n = 2 * self.n_edges
            # torch's unique is several times faster than numpy's on millions of int64 keys.
            keys, inverse = (t.numpy() for t in torch.unique(torch.from_numpy(rows * n + cols), return_inverse=True))
            indptr = np.zeros(n + 1, np.int64)
            np.cumsum(np.bincount(keys // n, minlength=n), out=indptr[1:])
            self._csr_maps[block] = (indptr, keys % n, inverse.reshape(-1))
        indptr, indices, inverse = self._csr_maps[block]
        vals = values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else np.asarray(values)
        if vals.shape != inverse.shape:
            raise ValueError(f"values: expected shape ({len(inverse)},) for block {block!r}, got {vals.shape}")
        data = np.bincount(inverse, weights=vals, minlength=len(indices)).astype(vals.dtype, copy=False)
        n = 2 * self.n_edges
        return sp.csr_matrix((data, indices.copy(), indptr.copy()), shape=(n, n))

    def _face_pattern(self):
        """``(rows, cols)`` of per-face 3 x 3 blocks, entries row-major, elements innermost."""
        fe = self.topo.face_edges
        return (np.concatenate([fe[:, i] for i in range(3) for _ in range(3)]),
                np.concatenate([fe[:, j] for _ in range(3) for j in range(3)]))

    def _bending_pattern(self, block: str):
        """``(rows, cols)`` of the bending Hessian entries, matching :meth:`_Accumulator.add_bending`."""
        edges, _ = self._hinge_tables()
        theta = self.n_edges + edges[:, 0]
        slots = np.concatenate([edges, theta[:, None]], axis=1)  # (l, r1, r2, l1, l2, theta)
        if block == "ref_ref":
            return (np.concatenate([slots[:, k] for k in range(6) for _ in range(6)]),
                    np.concatenate([slots[:, m] for _ in range(6) for m in range(6)]))
        if block == "ref_def":
            return slots.T.reshape(-1), np.tile(theta, 6)
        return theta, theta

    # ------------------------------------------------------------------ subclass hooks
    _reads_dihedrals = False

    def _evaluate(self, z_ref, z_def, order=0, blocks=(), cache=False) -> _Evaluation:  # pragma: no cover
        """``cache=True`` (from :meth:`derivatives`, no autograd, no transforms) allows reusing reference terms."""
        raise NotImplementedError

    def _pattern_parts(self, block):  # pragma: no cover - abstract
        raise NotImplementedError


def _as_tensor(z, name: str, like: torch.Tensor | None = None) -> torch.Tensor:
    if isinstance(z, torch.Tensor):
        t = z
    else:
        arr = np.asarray(z)
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise TypeError(f"{name}: expected a float array or tensor, got dtype {arr.dtype}")
        t = torch.as_tensor(arr, device=None if like is None else like.device)
    if not t.is_floating_point():
        t = t.to(torch.get_default_dtype() if like is None else like.dtype)
    return t


# --------------------------------------------------------------------------- the shell energy
class ShellEnergy(NRICEnergy):
    """Discrete shell energy on NRIC: nonlinear membrane plus bending (NRIC.md §5).

    ``W[z_ref, z_def] = membrane_weight * W_mem + bending_weight * W_bend``; all weights come from
    ``z_ref``. A zero weight skips its term entirely (no bending index is ever built for
    ``bending_weight=0``).

    Parameters
    ----------
    topo : Topology
    bending_weight : float
        ``eta_b`` (NRIC.md default 1e-3).
    mu, lam : float
        Membrane parameters (default 1).
    membrane_weight : float
        ``eta_mem`` (default 1).
    """

    def __init__(self, topo: Topology, bending_weight: float = 1e-3, mu: float = 1.0, lam: float = 1.0,
                 membrane_weight: float = 1.0):
        super().__init__(topo)
        params = {"bending_weight": bending_weight, "membrane_weight": membrane_weight, "mu": mu, "lam": lam}
        for name, v in params.items():
            if not (isinstance(v, numbers.Real) and math.isfinite(v)):
                raise ValueError(f"{name}: expected a finite number, got {v!r}")
        for name in ("bending_weight", "membrane_weight"):
            if params[name] < 0:
                raise ValueError(f"{name}: expected a non-negative weight, got {params[name]}")
        if not (mu > 0 and lam >= 0):
            raise ValueError(f"mu, lam: expected mu > 0 and lam >= 0, got mu={mu}, lam={lam}")
        self.bending_weight = float(bending_weight)
        self.membrane_weight = float(membrane_weight)
        self.mu = float(mu)
        self.lam = float(lam)

    def __repr__(self):
        return (
            f"ShellEnergy(n_edges={self.n_edges}, bending_weight={self.bending_weight}, mu={self.mu}, "
            f"lam={self.lam}, membrane_weight={self.membrane_weight})"
        )

    @property
    def _reads_dihedrals(self) -> bool:
        return self.bending_weight != 0.0

    def terms(self, z_ref, z_def, *, check: bool = True) -> dict:
        """The two summands of :meth:`value` (not differentiable).

        Returns
        -------
        dict
            ``'membrane'``: ``membrane_weight * W_mem`` and ``'bending'``: ``bending_weight * W_bend``, each a
            ``(...)`` tensor (``+inf`` for inadmissible entries with ``check=False``).
        """
        z_ref, z_def = self._prepare(z_ref, z_def)
        with torch.no_grad():
            ev = self._evaluate(z_ref, z_def, order=0, split=True)
            if check:
                self._raise_if_inadmissible(ev.value, z_ref, z_def)
        return ev.parts

    # ------------------------------------------------------------------ evaluation
    def _evaluate(self, z_ref, z_def, order=0, blocks=(), cache=False, split=False):
        acc = _Accumulator.start(self, z_ref, z_def, order, blocks)
        parts = {}
        if self.membrane_weight != 0.0:
            eta = self.membrane_weight
            mem = membrane_face_terms(
                acc.x_ref, acc.x_def, acc.area_ref, acc.area_def, eta * self.mu, eta * self.lam, order, blocks
            )
            parts["membrane"] = acc.add_faces(mem)
        if self.bending_weight != 0.0:
            parts["bending"] = acc.add_bending(self.bending_weight)
        ev = acc.finish()
        if split:
            zero = torch.zeros_like(ev.value)
            ev.parts = {k: torch.where(acc.bad, ev.value, parts.get(k, zero)) for k in ("membrane", "bending")}
        return ev

    def _pattern_parts(self, block):
        parts = []
        if self.membrane_weight != 0.0:
            parts.append(self._face_pattern())
        if self.bending_weight != 0.0:
            parts.append(self._bending_pattern(block))
        return parts


class _Accumulator:
    """Sums element terms of one evaluation into value, gradients and Hessian value lists.

    :meth:`start` computes the face lengths and areas of both shapes once (shared by every term) and the
    admissibility mask; each ``add_*`` adds one kind of element term; :meth:`finish` concatenates.
    """

    @classmethod
    def start(cls, energy: NRICEnergy, z_ref, z_def, order, blocks):
        self = cls()
        self.energy = energy
        self.z_ref, self.z_def = torch.broadcast_tensors(z_ref, z_def)
        self.order, self.blocks = order, blocks
        n = self.n = energy.n_edges
        self.len_ref, self.len_def = self.z_ref[..., :n], self.z_def[..., :n]
        self.x_ref, self.area_ref, longest, shortest = energy._face_data(self.len_ref)
        bad_ref = face_inadmissible(self.area_ref, longest, shortest, True)
        self.x_def, self.area_def, longest, shortest = energy._face_data(self.len_def)
        self.bad = (bad_ref | face_inadmissible(self.area_def, longest, shortest, False)).any(-1)
        self.value = self.z_ref.new_zeros(self.z_ref.shape[:-1])
        self.grad_ref = self.grad_def = None
        if order >= 1:
            self.grad_ref = torch.zeros_like(self.z_ref)
            self.grad_def = torch.zeros_like(self.z_ref)
        self.hessian = {block: [] for block in blocks}
        return self

    def _add_value(self, value: torch.Tensor) -> torch.Tensor:
        total = value.sum(-1)
        self.value = self.value + total
        return total

    def add_faces(self, terms) -> torch.Tensor:
        """Add per-face terms (:class:`~.membrane.MembraneFaceTerms`); returns their ``(...)`` sum."""
        total = self._add_value(terms.value)
        if self.order >= 1:
            index = self.energy._face_index(self.z_ref.device)
            self.grad_ref = _index_add(self.grad_ref, index, torch.cat(terms.grad_ref, -1))
            self.grad_def = _index_add(self.grad_def, index, torch.cat(terms.grad_def, -1))
        for block in self.blocks:
            self.hessian[block].extend(h for row in terms.hessian[block] for h in row)
        return total

    def add_diagonal(self, index, value, grad_ref=None, grad_def=None, hessian=None) -> torch.Tensor:
        """Add terms that each read one slot of both shapes: ``(..., n_slots)`` values, gradients and
        Hessian values (``hessian[block]`` is the entry at ``(index, index)``)."""
        total = self._add_value(value)
        if self.order >= 1:
            self.grad_ref = _index_add(self.grad_ref, index, grad_ref)
            self.grad_def = _index_add(self.grad_def, index, grad_def)
        for block in self.blocks:
            self.hessian[block].append(hessian[block].expand(self.value.shape + hessian[block].shape[-1:]))
        return total

    def hinge_data(self):
        """``(five hinge lengths, area of face 0, area of face 1)`` of the reference, each (..., n_hinges)."""
        hidx = self.energy._hinge_index(self.z_ref.device)
        y = self.len_ref.index_select(-1, hidx["edges"]).unflatten(-1, (5, -1)).unbind(-2)
        return y, self.area_ref.index_select(-1, hidx["face0"]), self.area_ref.index_select(-1, hidx["face1"])

    def add_bending(self, scale: float, weights=None) -> torch.Tensor:
        """Add ``scale * W_bend``; ``weights`` are precomputed hinge weights of ``z_ref`` (else computed)."""
        energy, n, order = self.energy, self.n, self.order
        hidx = energy._hinge_index(self.z_ref.device)
        if weights is None:
            weights = hinge_weight_terms(*self.hinge_data(), order)
        theta_ref = self.z_ref.index_select(-1, hidx["dihedral"])
        theta_def = self.z_def.index_select(-1, hidx["dihedral"])
        self.bad = self.bad | ~torch.isfinite(theta_ref).all(-1) | ~torch.isfinite(theta_def).all(-1)
        bend = bending_hinge_terms(weights, theta_ref, theta_def, scale, order, self.blocks)
        total = self._add_value(bend.value)
        if order >= 1:
            self.grad_ref = _index_add(self.grad_ref, hidx["edges"], torch.cat(bend.grad_len_ref, -1))
            self.grad_ref = _index_add(self.grad_ref, hidx["dihedral"], bend.grad_dihedral_ref)
            self.grad_def = _index_add(self.grad_def, hidx["dihedral"], bend.grad_dihedral_def)
        for block in self.blocks:
            h = bend.hessian[block]
            if block == "ref_ref":
                self.hessian[block].extend(entry for row in h for entry in row)
            elif block == "ref_def":
                self.hessian[block].extend(h)
            else:
                self.hessian[block].append(h)
        return total

    def finish(self) -> _Evaluation:
        value = torch.where(self.bad | torch.isnan(self.value), torch.full_like(self.value, math.inf), self.value)
        empty = self.z_ref.new_zeros(self.z_ref.shape[:-1] + (0,))
        hessian = {k: torch.cat(v, dim=-1) if v else empty for k, v in self.hessian.items()}
        return _Evaluation(value=value, grad_ref=self.grad_ref, grad_def=self.grad_def, hessian=hessian)


# --------------------------------------------------------------------------- functional form
def shell_energy(z_ref, z_def, topo: Topology, bending_weight: float = 1e-3, mu: float = 1.0, lam: float = 1.0,
                 *, check: bool = True):
    """Discrete shell energy ``W[z_ref, z_def]`` (see :class:`ShellEnergy`).

    Parameters
    ----------
    z_ref, z_def : (..., 2 * n_edges) float array or tensor
    topo : Topology
    check : bool
        Raise :class:`~nric.errors.InadmissibleNRICError` on inadmissible input (default); else ``+inf``.

    Returns
    -------
    float (numpy input, no batch), (...) float64 array (numpy input, batch), or differentiable tensor.
    """
    return evaluate_like_inputs(ShellEnergy(topo, bending_weight=bending_weight, mu=mu, lam=lam), z_ref, z_def, check)


def evaluate_like_inputs(energy, ref, deformed, check: bool):
    """``energy.value`` as the functional wrappers return it: a tensor for torch input, else float or array."""
    if isinstance(ref, torch.Tensor) or isinstance(deformed, torch.Tensor):
        return energy.value(ref, deformed, check=check)
    with torch.no_grad():
        value = energy.value(np.asarray(ref), np.asarray(deformed), check=check).numpy()
    return float(value) if value.ndim == 0 else value
