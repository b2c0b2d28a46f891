"""Second derivatives of the NRIC map ``V -> z`` in vertex positions, and their sparse contraction.

Per element, in closed form and batched over leading dimensions (differentiable torch expressions):

* :func:`length_hessians`: ``(..., n_edges, 6, 6)`` Hessian of ``lengths[e]`` in ``(x_i, x_j)``,
  ``[[P, -P], [-P, P]] / l`` with ``P = I - e e^T`` (note the sign of the mixed block: NRIC.md section 1
  warns that GOAST's unused ``NRICMapHessian`` gets it wrong);
* :func:`dihedral_hessians`: ``(..., n_interior_edges, 12, 12)`` Hessian of ``dihedrals[e]`` in
  ``(x_i, x_j, x_k, x_l)`` = ``(edges[e, 0], edges[e, 1], edge_opposite[e, 0], edge_opposite[e, 1])``, the
  Discrete-Shells dihedral-angle Hessian, obtained by differentiating the gradient of
  :func:`nric.coords._nric_gradients` once more.

Both are consistent with the ``atan2`` dihedral convention of :mod:`nric.coords`. The local layout of a
``(3 s, 3 s)`` element matrix is slot-major: row ``3 * slot + c``.

The contraction ``sum_e w_e * Hess z_e(V)`` (the second-order term of any chain rule through the NRIC map)
is assembled on a fixed sparsity pattern (:class:`StencilPattern`, vertex-major ``3 v + c`` like
:func:`nric.coords.nric_jacobian`): :func:`nric_hessian_contraction_values` gives batched values
``(..., nnz)`` on ``hessian_pattern(topo)``; :func:`nric_hessian_contraction` gives a scipy CSR matrix.

The dihedral Hessian, derived from the gradient of :func:`nric.coords._nric_gradients`
--------------------------------------------------------------------------------------
With ``l = |x_j - x_i|`` and ``e = (x_j - x_i) / l``, describe face 0 ``(i, j, k)`` by the foot parameter
``t = ((x_k - x_i) . e) / l``, the altitude vector ``r = x_k - x_i - t l e`` (length ``h``, unit ``r^``) and
the unit normal ``n^ = e x r^``. Its part of the gradient is ``c (x) (-n^ / h)`` with slot coefficients
``c = (t - 1, -t, 1, 0)`` over ``(i, j, k, l)``. Differentiating once more (``du/dr`` and ``du/de`` reduce to
in-plane outer products) gives, with ``eps = (-1, 1, 0, 0)`` and ``a (x) v`` the 12-vector of slot weights
``a`` times the 3-vector ``v``,

    H_face = sym(c (x) n^,  c (x) r^ / h^2) + sym(eps (x) n^,  eps (x) r^ / (2 l^2) + c (x) e / (h l)),

``sym(x, y) = x y^T + y x^T``. Face 1 ``(j, i, l)`` is the same construction along ``-e`` (coefficients
``(-t', t' - 1, 0, 1)``, ``eps' = -eps``); the antisymmetric parts of the two faces' ``eps eps^T`` terms
cancel, which is why each face may use the symmetric part. So ``Hess theta = X^T Y + Y^T X`` with
``X, Y`` ``(4, 12)``: four rank-2 terms per hinge, one small matrix product (:func:`_dihedral_hessian_factors`).

References
----------
Grinspun, Hirani, Desbrun, Schroeder. Discrete shells. SCA 2003.
Tamstorf, Grinspun. Discrete bending forces and their Jacobians. Graphical Models 75 (2013) 362-370.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
import torch

from .topology import Topology

__all__ = [
    "length_hessians",
    "dihedral_hessians",
    "StencilPattern",
    "hessian_pattern",
    "nric_hessian_contraction_values",
    "nric_hessian_contraction",
]


# --------------------------------------------------------------------------- closed-form element Hessians
def _outer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., :, None] * b[..., None, :]


def _projector_over_length(d: torch.Tensor) -> torch.Tensor:
    """``(I - e e^T) / |d|`` for ``e = d / |d|``: the Hessian of ``|d|`` in ``d``, shape ``(..., 3, 3)``."""
    dn = torch.linalg.vector_norm(d, dim=-1)[..., None, None]
    eye = torch.eye(3, dtype=d.dtype, device=d.device)
    return eye / dn - _outer(d, d) / dn**3


def _indices(topo: Topology, device) -> dict:
    """Edge-end and hinge-corner index tensors on ``device``, built once per topology and device."""
    def build():
        t = lambda a: torch.tensor(np.asarray(a), dtype=torch.long, device=device)  # noqa: E731
        hinges = hinge_stencils(topo)
        return {
            "ei": t(topo.edges[:, 0]),
            "ej": t(topo.edges[:, 1]),
            "interior": t(topo.interior_edges),
            **{name: t(hinges[:, s]) for s, name in enumerate(("hi", "hj", "hk", "hl"))},
        }

    return topo.cached(("coords_hessian_idx", str(device)), build)


def _check_positions(V, topo: Topology) -> None:
    if not isinstance(V, torch.Tensor):
        raise TypeError(f"V: expected a torch tensor, got {type(V).__name__}")
    if V.ndim < 2 or V.shape[-1] != 3 or V.shape[-2] != topo.n_vertices:
        raise ValueError(f"V: expected shape (..., n_vertices={topo.n_vertices}, 3), got {tuple(V.shape)}")
    if not V.is_floating_point():
        raise TypeError(f"V: expected a floating-point tensor, got dtype {V.dtype}")


def _edge_vectors(V: torch.Tensor, idx: dict) -> torch.Tensor:
    return V[..., idx["ej"], :] - V[..., idx["ei"], :]


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross3(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dihedral_hessian_factors(xi, xj, xk, xl, weight=None):
    """Factors ``(X, Y)``, each ``(..., 4, 12)``, with ``weight * Hess dihedral = X^T Y + Y^T X``.

    Takes ``(..., 3)`` corner positions of hinges ``(i, j, k, l)`` and optional ``(...)`` weights (folded
    into ``Y``). Rows are (face 0, face 1) x (the two rank-2 terms of the module docstring); columns are
    slot-major ``3 * slot + c``. Scalars are computed per coordinate ("structure of arrays"), which is several
    times faster on CPU than ``(..., 3)`` layouts.
    """
    xi, xj, xk, xl = (x.unbind(-1) for x in (xi, xj, xk, xl))
    d = tuple(b - a for a, b in zip(xi, xj))
    inv_dd = 1.0 / _dot(d, d)
    inv_len = torch.sqrt(inv_dd)
    e = tuple(c * inv_len for c in d)
    # Face 0 is (i, j, k) along +e; face 1 is (j, i, l), the same construction along -e.
    p0 = tuple(b - a for a, b in zip(xi, xk))
    p1 = tuple(b - a for a, b in zip(xj, xl))
    t0 = _dot(p0, d) * inv_dd
    t1 = -_dot(p1, d) * inv_dd
    r0 = tuple(p - t0 * c for p, c in zip(p0, d))
    r1 = tuple(p + t1 * c for p, c in zip(p1, d))
    inv_h0 = torch.rsqrt(_dot(r0, r0))
    inv_h1 = torch.rsqrt(_dot(r1, r1))
    r0 = tuple(c * inv_h0 for c in r0)
    r1 = tuple(c * inv_h1 for c in r1)
    n0 = _cross3(e, r0)
    n1 = _cross3(r1, e)  # (-e) x r1
    w = inv_dd.new_ones(()) if weight is None else weight
    a0, a1 = w * inv_h0 * inv_h0, w * inv_h1 * inv_h1
    b = 0.5 * w * inv_dd
    g0, g1 = w * inv_h0 * inv_len, -w * inv_h1 * inv_len
    stack = torch.stack
    N = stack([stack(n0, -1), stack(n0, -1), stack(n1, -1), stack(n1, -1)], -2)  # (..., 4, 3)
    U1 = stack([stack([a0 * c for c in r0], -1), stack([b * c for c in r0], -1),
                stack([a1 * c for c in r1], -1), stack([b * c for c in r1], -1)], -2)
    zero3 = torch.zeros_like(N[..., 0, :])
    U2 = stack([zero3, stack([g0 * c for c in e], -1), zero3, stack([g1 * c for c in e], -1)], -2)
    one, zero = torch.ones_like(t0), torch.zeros_like(t0)
    c0 = stack([t0 - 1.0, -t0, one, zero], -1)  # slot coefficients (i, j, k, l) of face 0
    c1 = stack([-t1, t1 - 1.0, zero, one], -1)
    eps0 = stack([-one, one, zero, zero], -1)
    zero4 = torch.zeros_like(c0)
    C = stack([c0, eps0, c1, -eps0], -2)  # (..., 4 rows, 4 slots)
    C2 = stack([zero4, c0, zero4, c1], -2)
    X = C[..., :, :, None] * N[..., :, None, :]
    Y = C[..., :, :, None] * U1[..., :, None, :] + C2[..., :, :, None] * U2[..., :, None, :]
    shape = X.shape[:-2] + (12,)
    return X.reshape(shape), Y.reshape(shape)


def _dihedral_hessian_from_points(xi, xj, xk, xl) -> torch.Tensor:
    """``(..., 12, 12)`` Hessian of the dihedral angle of hinges given by ``(..., 3)`` corner positions."""
    X, Y = _dihedral_hessian_factors(xi, xj, xk, xl)
    A = X.transpose(-1, -2) @ Y
    # A + A^T is symmetric to the last bit, so assembled matrices are exactly symmetric.
    return A + A.transpose(-1, -2)


def length_hessians(V: torch.Tensor, topo: Topology) -> torch.Tensor:
    """Hessian of every edge length in the positions of its two vertices.

    Parameters
    ----------
    V : (..., n_vertices, 3) float tensor
    topo : Topology

    Returns
    -------
    (..., n_edges, 6, 6) tensor
        Row/column ``3 * slot + c`` with slots ``(edges[e, 0], edges[e, 1])``: ``[[P, -P], [-P, P]] / l``,
        ``P = I - e e^T``.
    """
    _check_positions(V, topo)
    P = _projector_over_length(_edge_vectors(V, _indices(topo, V.device)))
    return torch.cat([torch.cat([P, -P], dim=-1), torch.cat([-P, P], dim=-1)], dim=-2)


def dihedral_hessians(V: torch.Tensor, topo: Topology) -> torch.Tensor:
    """Hessian of every interior dihedral angle in the positions of its hinge's four vertices.

    Parameters
    ----------
    V : (..., n_vertices, 3) float tensor
    topo : Topology

    Returns
    -------
    (..., n_interior_edges, 12, 12) tensor
        Row/column ``3 * slot + c`` with slots ``(i, j, k, l) = (edges[e, 0], edges[e, 1],
        edge_opposite[e, 0], edge_opposite[e, 1])`` for ``e = topo.interior_edges[h]``.
    """
    _check_positions(V, topo)
    idx = _indices(topo, V.device)
    return _dihedral_hessian_from_points(
        V[..., idx["hi"], :], V[..., idx["hj"], :], V[..., idx["hk"], :], V[..., idx["hl"], :]
    )


# --------------------------------------------------------------------------- fixed sparsity patterns
@dataclass(frozen=True, eq=False)
class StencilPattern:
    """Sparsity pattern, in the ``(3 n_vertices, 3 n_vertices)`` vertex-major space, of a sum of element
    matrices each coupling the vertices of one stencil (an edge, a face, a hinge).

    The pattern holds every ``3 x 3`` block ``(a, b)`` for which ``a`` and ``b`` lie in a common stencil.
    Entries are in CSR order (by row, then column), so ``values (..., nnz)`` on this pattern become a scipy
    CSR matrix without sorting.

    Attributes
    ----------
    n_vertices : int
    rows, cols : (nnz,) int64 arrays
    indptr : (3 n_vertices + 1,) int64 array
    block_keys : (n_blocks,) int64 array
        ``a * n_vertices + b`` of every block, sorted.
    """

    n_vertices: int
    rows: np.ndarray
    cols: np.ndarray
    indptr: np.ndarray
    block_keys: np.ndarray
    _block_start: np.ndarray
    _blocks_in_row: np.ndarray

    @classmethod
    def from_stencils(cls, n_vertices: int, stencils) -> "StencilPattern":
        """Build the pattern of the union of ``stencils``, a sequence of ``(n_elements, s)`` vertex arrays."""
        n = int(n_vertices)
        keys = [np.arange(n, dtype=np.int64) * (n + 1)]  # the diagonal blocks, always
        for st in stencils:
            st = np.asarray(st, np.int64)
            keys.append((st[:, :, None] * n + st[:, None, :]).ravel())
        block_keys = np.sort(np.concatenate(keys))
        block_keys = block_keys[np.concatenate([[True], block_keys[1:] != block_keys[:-1]])]
        block_row = block_keys // n
        blocks_in_row = np.bincount(block_row, minlength=n)
        block_start = np.concatenate([[0], np.cumsum(blocks_in_row)[:-1]])
        rank = np.arange(len(block_keys)) - block_start[block_row]
        # Scalar entry (r, c) of block (a, b) sits at 9 block_start[a] + 3 r n_blocks(a) + 3 rank + c.
        r = np.arange(3)[None, :, None]
        c = np.arange(3)[None, None, :]
        row_base = (9 * block_start[block_row] + 3 * rank)[:, None, None]
        pos = row_base + 3 * r * blocks_in_row[block_row][:, None, None] + c
        shape = pos.shape
        rows = np.empty(pos.size, np.int64)
        cols = np.empty(pos.size, np.int64)
        rows[pos.ravel()] = np.broadcast_to(3 * block_row[:, None, None] + r, shape).ravel()
        cols[pos.ravel()] = np.broadcast_to(3 * (block_keys % n)[:, None, None] + c, shape).ravel()
        indptr = np.concatenate([[0], np.cumsum(np.repeat(3 * blocks_in_row, 3))]).astype(np.int64)
        for a in (rows, cols, indptr, block_keys, block_start, blocks_in_row):
            a.setflags(write=False)
        return cls(n, rows, cols, indptr, block_keys, block_start, blocks_in_row)

    @property
    def nnz(self) -> int:
        return len(self.rows)

    @property
    def shape(self) -> tuple[int, int]:
        return (3 * self.n_vertices, 3 * self.n_vertices)

    def scatter_index(self, stencil) -> np.ndarray:
        """Positions in the pattern of the entries of element matrices on ``stencil``.

        Parameters
        ----------
        stencil : (n_elements, s) int array

        Returns
        -------
        (n_elements, 3 s * 3 s) int64 array
            Position of local entry ``(3 alpha + r, 3 beta + c)`` (row-major flattened).

        Raises
        ------
        ValueError
            If a vertex pair of ``stencil`` is not in the pattern.
        """
        st = np.asarray(stencil, np.int64)
        n = self.n_vertices
        a, b = st[:, :, None], st[:, None, :]
        keys = a * n + b
        blk = np.searchsorted(self.block_keys, keys)
        blk_c = np.minimum(blk, len(self.block_keys) - 1)
        if not np.array_equal(self.block_keys[blk_c], keys):
            bad = np.argwhere(self.block_keys[blk_c] != keys)[0]
            raise ValueError(
                f"stencil: vertex pair ({int(a[bad[0], bad[1], 0])}, {int(b[bad[0], 0, bad[2]])}) of element "
                f"{int(bad[0])} is not in the pattern"
            )
        rank = blk - self._block_start[a]
        r = np.arange(3)
        pos = (
            9 * self._block_start[a][:, :, None, :, None]
            + 3 * r[None, None, :, None, None] * self._blocks_in_row[a][:, :, None, :, None]
            + 3 * rank[:, :, None, :, None]
            + r[None, None, None, None, :]
        )
        s = st.shape[1]
        return np.ascontiguousarray(pos.reshape(len(st), 9 * s * s))

    def to_scipy(self, values) -> sp.csr_matrix:
        """CSR matrix with ``values`` ``(nnz,)`` (tensor or array) on this pattern."""
        vals = values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else np.asarray(values)
        if vals.shape != (self.nnz,):
            raise ValueError(f"values: expected shape ({self.nnz},) for a single matrix, got {vals.shape}")
        indices, indptr = self._scipy_index
        return sp.csr_matrix((vals, indices, indptr), shape=self.shape)

    @cached_property
    def _scipy_index(self):
        """``(indices, indptr)`` in the index dtype scipy would choose, converted once."""
        dtype = np.int32 if max(self.nnz, self.shape[0]) < 2**31 else np.int64
        return self.cols.astype(dtype), self.indptr.astype(dtype)


def hinge_stencils(topo: Topology) -> np.ndarray:
    """``(n_interior_edges, 4)`` vertices ``(i, j, k, l)`` of every interior hinge."""
    ie = topo.interior_edges
    return np.stack([topo.edges[ie, 0], topo.edges[ie, 1], topo.edge_opposite[ie, 0], topo.edge_opposite[ie, 1]], 1)


def hessian_pattern(topo: Topology) -> StencilPattern:
    """The pattern of any Hessian, in positions, of a function of ``z`` whose terms couple NRIC entries of one
    hinge or one face: every block of vertex pairs sharing a hinge or an edge (a face's vertex pairs are its
    edges). Built once per topology and cached on it."""
    return topo.cached("coords_hessian_pattern",
                       lambda: StencilPattern.from_stencils(topo.n_vertices, [topo.edges, hinge_stencils(topo)]))


def _scatter_indices(topo: Topology, device) -> dict:
    def build():
        pat = hessian_pattern(topo)
        edge_pos = pat.scatter_index(topo.edges).reshape(topo.n_edges, 2, 3, 2, 3)
        # The length Hessian is [[P, -P], [-P, P]] / l: scatter the 3 x 3 block P / l into four blocks.
        blocks = edge_pos.transpose(0, 1, 3, 2, 4).reshape(topo.n_edges, 4, 9)
        t = lambda a: torch.tensor(np.asarray(a), dtype=torch.long, device=device)  # noqa: E731
        return {
            "edge_same": t(blocks[:, [0, 3]].reshape(-1)),  # (i, i), (j, j)
            "edge_mixed": t(blocks[:, [1, 2]].reshape(-1)),  # (i, j), (j, i)
            "hinge": t(pat.scatter_index(hinge_stencils(topo)).reshape(-1)),
        }

    return topo.cached(("coords_hessian_scatter", str(device)), build)


# --------------------------------------------------------------------------- chunked hinge assembly
#: Hinges per block in the chunked assembly: keeps every temporary below glibc's mmap threshold (32 MiB),
#: so big element arrays are not page-faulted in afresh on every call, and in cache while they are combined.
HINGE_CHUNK = 4096


def _hinge_chunks(n_hinges: int, batch_numel: int):
    """Slices of at most ``HINGE_CHUNK / batch_numel`` hinges covering ``range(n_hinges)``."""
    step = max(64, HINGE_CHUNK // max(1, batch_numel))
    for start in range(0, n_hinges, step):
        yield slice(start, min(start + step, n_hinges))


def _hinge_points(V: torch.Tensor, idx: dict, sl: slice):
    return tuple(V[..., idx[name][sl], :] for name in ("hi", "hj", "hk", "hl"))


def _dihedral_contraction_half(V: torch.Tensor, idx: dict, w_hinge: torch.Tensor, sl: slice) -> torch.Tensor:
    """``A`` ``(..., n_chunk, 12, 12)`` with ``A + A^T = w_h Hess dihedral_h`` for the hinges in ``sl``.

    ``w_hinge`` is ``(..., n_chunk)``, already restricted to ``sl``.
    """
    X, Y = _dihedral_hessian_factors(*_hinge_points(V, idx, sl), w_hinge)
    return X.transpose(-1, -2) @ Y


def _hinge_scatter(out: torch.Tensor, topo: Topology, local_fn, batch_numel: int) -> torch.Tensor:
    """Add ``local_fn(sl)`` ``(..., n_chunk, 12, 12)`` of every hinge block into ``out`` ``(..., nnz)`` in place."""
    index = _scatter_indices(topo, out.device)["hinge"]
    n_hinges = len(topo.interior_edges)
    for sl in _hinge_chunks(n_hinges, batch_numel):
        local = local_fn(sl)
        out.index_add_(-1, index[144 * sl.start : 144 * sl.stop], local.reshape(*out.shape[:-1], -1))
    return out


def _add_length_contraction(out: torch.Tensor, V: torch.Tensor, topo: Topology, w_len: torch.Tensor) -> torch.Tensor:
    """Add ``sum_e w_len[e] Hess lengths[e]`` (``w_len`` ``(..., n_edges)``) into ``out`` in place."""
    idx = _indices(topo, V.device)
    scatter = _scatter_indices(topo, V.device)
    E = topo.n_edges
    P = (_projector_over_length(_edge_vectors(V, idx)) * w_len[..., None, None]).reshape(*out.shape[:-1], E, 1, 9)
    P2 = P.expand(*P.shape[:-2], 2, 9).reshape(*out.shape[:-1], -1)
    out.index_add_(-1, scatter["edge_same"], P2)
    out.index_add_(-1, scatter["edge_mixed"], P2, alpha=-1)
    return out


# --------------------------------------------------------------------------- contraction
def nric_hessian_contraction_values(V: torch.Tensor, topo: Topology, w: torch.Tensor) -> torch.Tensor:
    """Values of ``sum_e w_e Hess z_e(V)`` on the fixed pattern :func:`hessian_pattern`.

    Parameters
    ----------
    V : (..., n_vertices, 3) float tensor
    topo : Topology
    w : (..., 2 * n_edges) tensor
        Weights of the NRIC entries (broadcast against the batch dimensions of ``V``); the entries of
        boundary-edge dihedrals are ignored (those dihedrals are constant 0).

    Returns
    -------
    (..., nnz) tensor
        Differentiable in ``V`` and ``w``; exactly symmetric as a matrix.
    """
    _check_positions(V, topo)
    E = topo.n_edges
    if not isinstance(w, torch.Tensor) or w.ndim < 1 or w.shape[-1] != 2 * E:
        got = tuple(w.shape) if isinstance(w, torch.Tensor) else type(w).__name__
        raise ValueError(f"w: expected a tensor with last dimension 2 * n_edges = {2 * E}, got {got}")
    w = w.to(V.dtype)
    idx = _indices(topo, V.device)
    try:
        batch = tuple(np.broadcast_shapes(tuple(V.shape[:-2]), tuple(w.shape[:-1])))
    except ValueError:
        raise ValueError(
            f"V, w: batch shapes must broadcast, got {tuple(V.shape)} and {tuple(w.shape)}"
        ) from None
    V = V.expand(*batch, *V.shape[-2:])
    w = w.expand(*batch, w.shape[-1])
    batch_numel = int(np.prod(batch))
    w_hinge = w[..., E:][..., idx["interior"]]

    def local(sl):
        A = _dihedral_contraction_half(V, idx, w_hinge[..., sl], sl)
        return A + A.transpose(-1, -2)

    out = V.new_zeros(*batch, hessian_pattern(topo).nnz)
    _hinge_scatter(out, topo, local, batch_numel)
    return _add_length_contraction(out, V, topo, w[..., :E])


def nric_hessian_contraction(V, topo: Topology, w) -> sp.csr_matrix:
    """``sum_e w_e Hess z_e(V)`` as a scipy CSR matrix of shape ``(3 n_vertices, 3 n_vertices)``.

    Columns and rows are vertex-major (``3 v + c``) like :func:`nric.coords.nric_jacobian`.

    Parameters
    ----------
    V : (n_vertices, 3) float array or tensor
    topo : Topology
    w : (2 * n_edges,) float array or tensor
    """
    Vt = V.detach() if isinstance(V, torch.Tensor) else torch.as_tensor(np.asarray(V, dtype=np.float64))
    wt = w.detach() if isinstance(w, torch.Tensor) else torch.as_tensor(np.asarray(w, dtype=np.float64))
    if Vt.ndim != 2:
        raise ValueError(
            f"V: nric_hessian_contraction takes a single mesh (n_vertices, 3), got shape {tuple(Vt.shape)}"
        )
    if wt.ndim != 1:
        raise ValueError(f"w: expected shape (2 * n_edges,) = ({2 * topo.n_edges},), got {tuple(wt.shape)}")
    with torch.no_grad():
        vals = nric_hessian_contraction_values(Vt, topo, wt.to(Vt.device))
    return hessian_pattern(topo).to_scipy(vals)
