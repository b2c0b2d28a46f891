"""Quaternion integrability conditions ``G(z) = 0`` of NRIC, their Jacobian and Hessian contraction.

NRIC ``z = [lengths, dihedrals]`` belong to an immersed mesh exactly when, around every interior vertex, the
chain of local transition rotations closes up (NRIC.md §3.1). For interior vertex ``v`` with the
counter-clockwise one-ring of :attr:`nric.topology.Topology.one_rings` (ring faces ``t_0 .. t_{m-1}``, ring
edge ``e_k`` shared by ``t_{k-1}`` and ``t_k``), entry ``k`` is

    q_k = q(theta = +dihedrals[e_k], a = lengths[e_k], b = lengths[e_{k+1}], c = lengths[opposite edge of t_k])

(:func:`nric.rotations.local_quaternion`), ``P_v = q_0 (x) q_1 (x) ... (x) q_{m-1}``, and
``G_v = (P_x, P_y, P_z)``, rows ``3r .. 3r+2`` for the ``r``-th interior vertex in increasing vertex index.

Why this assignment (checked numerically, see ``tests/test_integrability.py``: on every mesh in
``../shared/data`` and on the procedural meshes of ``tests/conftest.py``, ``max |G(to_nric(V))| <= 2e-15``):

* ``q_x(theta_k) q_z(gamma_k)`` first crosses the hinge ``e_k`` from ``t_{k-1}`` into ``t_k`` and then turns
  inside ``t_k`` by its corner angle from ``e_k`` to ``e_{k+1}``; walking counter-clockwise, the hinge
  crossed into ``t_k`` is ``e_k``. This is GOAST's entry rule (its ``a_i`` is local edge ``nu + 2`` of
  ``t_i``, our ``e_k``; its ``b_i`` is local edge ``nu + 1``, our ``e_{k+1}``) for a counter-clockwise walk.
  Putting the angle of ``e_{k+1}`` on entry ``k`` instead gives ``|G| ~ 1e-1`` on curved meshes.
* ``a`` versus ``b``: ``q`` is symmetric in them, so the choice only names the Jacobian columns.
* ``+theta`` versus ``-theta``: the zero set cannot tell. Conjugation by the quaternion ``k`` (a half turn
  about z) maps ``q_x(theta) -> q_x(-theta)`` and fixes ``q_z(gamma)``, so ``P(-theta) = k P(theta) k^-1``
  and ``G(-theta) = (-G_x, -G_y, G_z)``: flipping every angle gives the NRIC of the mirror image, which is
  integrable too. We use ``+theta`` as GOAST does.
* Where the ring starts only conjugates ``P_v`` (a cyclic shift), so it changes rows, not zeros; ours starts
  at the vertex's lowest-index face, GOAST's at its lowest-index edge.

For integrable data ``P_v = -1`` to roundoff (the frames turn once by ``2 pi``; measured on the procedural
meshes), whose vector part is zero; constraining the vector part makes ``+-1`` equivalent (NRIC.md §8.6).

Derivatives use ``pre_k = q_0 ... q_{k-1}`` and ``post_k = q_{k+1} ... q_{m-1}`` built incrementally, and the
pullback ``p . (x (x) y) = (conj(x) (x) p) . y = (p (x) conj(y)) . x`` (exact for any quaternions), so a
vector-Jacobian product costs two quaternion products per ring entry and the Hessian contraction
``sum_r lam_r Hess(G_r)`` costs ``O(m^2)`` per vertex with incremental middle products.

Interior vertices are processed in groups of equal valence, so nothing is padded: loops run over the valence
groups and, within a group, over ring positions; memory and work are those of the rings themselves.

References
----------
Sassen, Heeren, Hildebrandt, Rumpf. Geometric optimization using nonlinear rotation-invariant coordinates.
CAGD 77 (2020) 101829, Sec. 4.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
import scipy.sparse as sp
import torch

from .errors import InadmissibleNRICError
from .rotations import _local_quaternion_parts
from .topology import Topology
from .triangle import broadcast_shapes, triangle_inequality_margin

__all__ = ["Integrability", "integrability", "triangle_inequality_margins", "check_admissible"]


# --------------------------------------------------------------------------- quaternion tuples
# Quaternions here are (w, x, y, z) tuples of same-layout tensors: component-wise ops on contiguous arrays
# are about 4x faster than nric.quaternion.qmul on (..., 4) tensors, whose components are strided.
def _qmul(p, q):
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def _qmul_vector(p, q):
    """Vector part ``(x, y, z)`` of ``p (x) q``."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def _conj(p):
    return (p[0], -p[1], -p[2], -p[3])


def _dot(p, q):
    return p[0] * q[0] + p[1] * q[1] + p[2] * q[2] + p[3] * q[3]


def _at(p, positions):
    """Ring position(s) ``positions`` (an int or a slice) of quaternions laid out ``(..., W, n)``."""
    return tuple(c[..., positions, :] for c in p)


def _unsqueeze(p, dim: int):
    return tuple(c.unsqueeze(dim) for c in p)


def _stack(ps, dim: int):
    return tuple(torch.stack([p[i] for p in ps], dim=dim) for i in range(4))


def _same_batch(tensors) -> bool:
    return len({t.shape[:-2] for t in tensors}) == 1


def _broadcast_batch(tensors):
    batch = broadcast_shapes(*(t.shape[:-2] for t in tensors))
    return [t.expand(*batch, *t.shape[-2:]) for t in tensors]


def _broadcast_pair(a, b, n_trailing_b):
    batch = broadcast_shapes(a.shape[:-1], b.shape[:-n_trailing_b])
    return a.expand(*batch, a.shape[-1]), b.expand(*batch, *b.shape[-n_trailing_b:])


# --------------------------------------------------------------------------- the operator
class _RingGroup:
    """The interior vertices of one valence ``W``, their ring index arrays laid out ``(W, n_group)``.

    Grouping by valence means no padding: the work and memory of every operation are those of the rings
    themselves (a mesh with a few high-valence poles no longer pays the largest valence for every vertex).
    """

    def __init__(self, topo: Topology, rings, members: np.ndarray, valence: int, ring_rows=None):
        self.W = int(valence)
        self.members = members  # positions r in the operator's vertex order (constraint rows 3r .. 3r + 2)
        self.n = len(members)
        E = topo.n_edges
        rows = members if ring_rows is None else ring_rows[members]  # rows of ``rings``
        face = rings.faces[rows, : self.W]
        local = rings.local[rows, : self.W]
        self.edge_in = np.ascontiguousarray(rings.edges[rows, : self.W].T)  # e_k: carries theta and side a
        self.edge_out = np.ascontiguousarray(topo.face_edges[face, (local + 1) % 3].T)  # e_{k+1}: side b
        self.edge_opposite = np.ascontiguousarray(topo.face_edges[face, local].T)  # side c
        self.gather = np.stack([E + self.edge_in, self.edge_in, self.edge_out, self.edge_opposite])  # (4, W, n)


class Integrability:
    """Quaternion integrability operator of one topology, with its index arrays and sparsity patterns.

    Build once per :class:`~nric.topology.Topology` (or use :func:`integrability`, which caches one on the
    topology) and evaluate on many ``z``: every method takes ``z`` with any leading batch dimensions.
    Interior vertices are processed in groups of equal valence (loops run over ring positions of a group).

    Parameters
    ----------
    topo : Topology
    vertices : (n,) int array, optional
        Only the conditions of these interior vertices (increasing), e.g. where a path is not held fixed;
        default all interior vertices.

    Attributes
    ----------
    n_constraints : int
        ``3 * n_interior_vertices`` (of the selected vertices).
    vertices : (n_interior,) int64 array
        The vertices whose conditions the rows hold, in row order.
    n_variables : int
        ``2 * n_edges``.
    """

    def __init__(self, topo: Topology, vertices=None):
        if not isinstance(topo, Topology):
            raise TypeError(f"topo: expected a nric.Topology, got {type(topo).__name__}")
        self.topo = topo
        rings = topo.one_rings
        if vertices is None:
            ring_rows = np.arange(len(rings.vertices))
        else:
            vertices = np.asarray(vertices, np.int64).reshape(-1)
            ring_rows = np.searchsorted(rings.vertices, vertices)
            ok = (ring_rows < len(rings.vertices)) & (rings.vertices[np.minimum(ring_rows, len(rings.vertices) - 1)]
                                                      == vertices) if len(rings.vertices) else vertices < 0
            if not np.all(ok) or np.any(np.diff(vertices) <= 0):
                raise ValueError("vertices: expected increasing indices of interior vertices")
        self.vertices = np.asarray(rings.vertices, np.int64)[ring_rows]
        self.n_interior = len(ring_rows)
        self.n_constraints = 3 * self.n_interior
        self.n_variables = 2 * topo.n_edges
        valence = np.asarray(rings.valence, np.int64)[ring_rows]
        self.max_valence = int(valence.max()) if self.n_interior else 0
        self.groups = [_RingGroup(topo, rings, np.flatnonzero(valence == w), w, ring_rows)
                       for w in np.unique(valence)]
        order = np.concatenate([g.members for g in self.groups]) if self.groups else np.zeros(0, np.int64)
        self._inverse = np.argsort(order)  # group-concatenated vertex order -> interior order
        self._device_cache: dict = {}

    # ------------------------------------------------------------------ index tensors per device
    def _idx(self, device) -> dict:
        key = str(device)
        if key not in self._device_cache:
            t = lambda a: torch.tensor(np.array(a), dtype=torch.long, device=device)  # noqa: E731
            self._device_cache[key] = {
                "gather": [t(g.gather.reshape(-1)) for g in self.groups],
                "members": [t(g.members) for g in self.groups],
                "inverse": t(self._inverse),
            }
        return self._device_cache[key]

    def _idx_lazy(self, device, name: str, build):
        cache = self._idx(device)
        if name not in cache:
            cache[name] = torch.tensor(np.array(build()), dtype=torch.long, device=device)
        return cache[name]

    # ------------------------------------------------------------------ shared pieces
    def _quaternions(self, z: torch.Tensor, gi: int, order: int):
        """Ring quaternions of group ``gi`` and their derivative pieces, each ``(..., W, n_group)``."""
        g = self.groups[gi]
        # index_select is several times faster than advanced indexing for large index arrays.
        ring = z.index_select(-1, self._idx(z.device)["gather"][gi]).unflatten(-1, g.gather.shape)
        theta, a, b, c = ring.unbind(-3)
        parts = _local_quaternion_parts(theta, a, b, c, order)
        return parts.q, parts

    @staticmethod
    def _pre_post(q, W):
        """``pre_k = q_0 ... q_{k-1}`` and ``post_k = q_{k+1} ... q_{W-1}`` stacked as ``(..., W, n)``."""
        one = torch.ones_like(q[0][..., 0, :])
        zero = torch.zeros_like(one)
        identity = (one, zero, zero, zero)
        pre = [identity]
        for k in range(W - 1):
            pre.append(_qmul(pre[-1], _at(q, k)))
        post = [identity]
        for k in range(W - 1, 0, -1):
            post.append(_qmul(_at(q, k), post[-1]))
        return _stack(pre, -2), _stack(post[::-1], -2)

    @staticmethod
    def _prev(x: torch.Tensor, dim: int) -> torch.Tensor:
        """``y[.., l, ..] = x[.., l - 1, ..]`` cyclically along the ring position axis ``dim``."""
        return torch.roll(x, 1, dims=dim)

    def _to_interior_order(self, per_group, z_like: torch.Tensor) -> torch.Tensor:
        """Concatenate per-group ``(..., n_group, 3)`` blocks and flatten to ``(..., 3 * n_interior)``."""
        joined = torch.cat(per_group if _same_batch(per_group) else _broadcast_batch(per_group), dim=-2)
        return joined.index_select(-2, self._idx(z_like.device)["inverse"]).flatten(-2)

    def _values_plain(self, z: torch.Tensor) -> torch.Tensor:
        """``G(z)`` as plain differentiable torch ops (NaN mapped to ``+inf``)."""
        if self.n_interior == 0:
            return z.new_zeros(*z.shape[:-1], 0)
        out = []
        for gi, g in enumerate(self.groups):  # loop over valence groups
            q, _ = self._quaternions(z, gi, 0)
            P = _at(q, 0)
            for k in range(1, g.W):
                P = _qmul(P, _at(q, k))
            out.append(torch.stack(P[1:], dim=-1))
        G = self._to_interior_order(out, z)
        return torch.where(torch.isnan(G), torch.inf, G)

    def _vjp(self, z: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """``J(z)^T w`` in differentiable torch ops, ``w`` of shape ``(..., 3 * n_interior)``."""
        if self.n_interior == 0:
            return z.new_zeros(broadcast_shapes(z.shape, (*w.shape[:-1], 1)))
        idx = self._idx(z.device)
        w3 = w.unflatten(-1, (self.n_interior, 3))
        out = None
        for gi, g in enumerate(self.groups):  # loop over valence groups
            q, parts = self._quaternions(z, gi, 1)
            pre, post = self._pre_post(q, g.W)
            wx, wy, wz = w3.index_select(-2, idx["members"][gi]).unsqueeze(-3).unbind(-1)  # (..., 1, n_g)
            u = (torch.zeros_like(wx), wx, wy, wz)
            gq = _qmul(_qmul(_conj(pre), u), _conj(post))  # w . (pre X post) = gq . X
            g_theta = _dot(gq, parts.q_theta)
            g_gamma = _dot(gq, parts.q_gamma)
            ga, gb, gc = parts.gamma_grad
            src = torch.stack(torch.broadcast_tensors(g_theta, g_gamma * ga, g_gamma * gb, g_gamma * gc), dim=-3)
            if out is None:
                out = src.new_zeros(*src.shape[:-3], self.n_variables)
            else:
                out, src = _broadcast_pair(out, src, 3)
            out = out.index_add(-1, idx["gather"][gi], src.flatten(-3))
        return out

    def _jvp(self, z: torch.Tensor, z_dot: torch.Tensor) -> torch.Tensor:
        """``J(z) z_dot`` in differentiable torch ops (forward-mode rule of :meth:`values`)."""
        if self.n_interior == 0:
            return z_dot.new_zeros(*broadcast_shapes(z.shape[:-1], z_dot.shape[:-1]), 0)
        out = []
        for gi, g in enumerate(self.groups):  # loop over valence groups
            q, parts = self._quaternions(z, gi, 1)
            pre, post = self._pre_post(q, g.W)
            ring = z_dot.index_select(-1, self._idx(z.device)["gather"][gi]).unflatten(-1, g.gather.shape)
            theta_dot, a_dot, b_dot, c_dot = ring.unbind(-3)
            ga, gb, gc = parts.gamma_grad
            gamma_dot = ga * a_dot + gb * b_dot + gc * c_dot
            q_dot = tuple(qt * theta_dot + qg * gamma_dot for qt, qg in zip(parts.q_theta, parts.q_gamma))
            G_dot = _qmul_vector(_qmul(pre, q_dot), post)
            out.append(torch.stack([c.sum(-2) for c in G_dot], dim=-1))
        return self._to_interior_order(out, z)

    # ------------------------------------------------------------------ values
    def values(self, z) -> torch.Tensor:
        """Integrability residuals ``G(z)``, differentiable (closed-form, twice-differentiable backward).

        Parameters
        ----------
        z : (..., 2 * n_edges) float tensor

        Returns
        -------
        G : (..., 3 * n_interior_vertices) tensor
            Vector parts of the ring products, ``+inf`` where a ring holds an invalid triangle (NaN).
        """
        z = self._check_z(z)
        return _IntegrabilityValues.apply(z, self)

    # ------------------------------------------------------------------ Jacobian
    @cached_property
    def _jacobian_layout(self):
        """CSR pattern and the gather ``perm`` from the group-concatenated local layout.

        Per group the local layout is ``(3 rows, 3 kinds, W, n_group)``; kinds: 0 the length of ``e_k`` (both
        entries holding it summed), 1 the length of the opposite edge of ``t_k``, 2 the angle of ``e_k``. In a
        manifold ring these columns never coincide, so after summing the two entries of each ring-edge length
        every ``(row, col)`` is unique.
        """
        E = self.topo.n_edges
        rows_all, cols_all = [], []
        for g in self.groups:
            W, n = g.W, g.n
            rows = (3 * g.members + np.arange(3)[:, None])[:, None, None, :]  # (3, 1, 1, n)
            rows_all.append(np.broadcast_to(rows, (3, 3, W, n)).reshape(-1))
            cols = np.stack([g.edge_in, g.edge_opposite, E + g.edge_in])  # (3, W, n)
            cols_all.append(np.broadcast_to(cols[None], (3, 3, W, n)).reshape(-1))
        r = np.concatenate(rows_all) if rows_all else np.zeros(0, np.int64)
        c = np.concatenate(cols_all) if cols_all else np.zeros(0, np.int64)
        perm = np.lexsort((c, r))
        r, c = r[perm], c[perm]
        key = r * (2 * E) + c
        if len(key) > 1 and not np.all(np.diff(key) > 0):
            raise RuntimeError("integrability: repeated Jacobian entries in a ring (the topology is not manifold)")
        indptr = np.zeros(self.n_constraints + 1, np.int64)
        np.cumsum(np.bincount(r, minlength=self.n_constraints), out=indptr[1:])
        for a in (r, c, perm, indptr):
            a.setflags(write=False)
        return r, c, perm, indptr

    @property
    def jacobian_pattern(self):
        """``(rows, cols)`` int64 arrays of the Jacobian's nonzeros, unique, in CSR (row-major sorted) order."""
        r, c, _, _ = self._jacobian_layout
        return r, c

    @property
    def jacobian_nnz(self) -> int:
        return len(self._jacobian_layout[0])

    def jacobian_values(self, z) -> torch.Tensor:
        """Jacobian entries on :attr:`jacobian_pattern`, duplicates already summed.

        Parameters
        ----------
        z : (..., 2 * n_edges) float tensor

        Returns
        -------
        values : (..., nnz) tensor
            Differentiable torch expression; NaN where a ring holds an invalid triangle (call
            :func:`check_admissible` first to get an error instead).
        """
        return self._values_and_jacobian(self._check_z(z))[1]

    def values_and_jacobian_values(self, z):
        """``(values(z), jacobian_values(z))`` sharing the ring products (cheaper than two calls).

        The values are plain torch expressions here (autograd differentiates them directly).
        """
        return self._values_and_jacobian(self._check_z(z))

    def _values_and_jacobian(self, z: torch.Tensor):
        if self.n_interior == 0:
            return z.new_zeros(*z.shape[:-1], 0), z.new_zeros(*z.shape[:-1], 0)
        values, local_all = [], []
        for gi, g in enumerate(self.groups):  # loop over valence groups
            q, parts = self._quaternions(z, gi, 1)
            pre, post = self._pre_post(q, g.W)
            values.append(torch.stack(_qmul_vector(_at(pre, -1), _at(q, -1)), dim=-1))
            x_theta = _qmul_vector(_qmul(pre, parts.q_theta), post)
            x_gamma = _qmul_vector(_qmul(pre, parts.q_gamma), post)
            ga, gb, gc = parts.gamma_grad
            local = []
            for i in range(3):
                side_length = x_gamma[i] * ga + self._prev(x_gamma[i] * gb, -2)
                local.append(torch.stack([side_length, x_gamma[i] * gc, x_theta[i]], dim=-3))
            local_all.append(torch.stack(local, dim=-4).flatten(-4))  # (..., 3 rows * 3 kinds * W * n_g)
        G = self._to_interior_order(values, z)
        G = torch.where(torch.isnan(G), torch.inf, G)
        perm = self._idx_lazy(z.device, "jac_perm", lambda: self._jacobian_layout[2])
        return G, torch.cat(local_all, dim=-1).index_select(-1, perm)

    def jacobian(self, z, *, check: bool = True) -> sp.csr_matrix:
        """Sparse Jacobian ``dG/dz`` of one ``z``, shape ``(3 * n_interior_vertices, 2 * n_edges)``.

        Parameters
        ----------
        z : (2 * n_edges,) float tensor or array
        check : bool
            Raise :class:`~nric.errors.InadmissibleNRICError` for inadmissible ``z`` rather than return NaN.
        """
        zt = self._single_z(z, "jacobian", check)
        with torch.no_grad():
            data = self.jacobian_values(zt).cpu().numpy()
        r, c, _, indptr = self._jacobian_layout
        return sp.csr_matrix((data, c.copy(), indptr.copy()), shape=(self.n_constraints, self.n_variables))

    # ------------------------------------------------------------------ Hessian contraction
    @cached_property
    def _hessian_layout(self):
        """Pattern of ``sum_r lam_r Hess(G_r)`` and the scatter map into it.

        Local DOFs of a vertex, layout ``(3 kinds, W)``: the angle of ``e_k``, the length of ``e_k``, the
        length of the edge opposite in ``t_k``. Every pair of local DOFs couples (each entry couples with
        every other through the product), so the pattern is the union of dense per-vertex blocks. The map
        sends, group after group, the merged local block ``(3, W, 3, W, n_group)`` and then the per-entry
        second-derivative blocks ``(4 vars, 4 vars, W, n_group)`` (vars ``theta, a, b, c``) to pattern slots.
        """
        E, n_var = self.topo.n_edges, self.n_variables
        keys_cross, keys_diag = [], []
        for g in self.groups:
            local_cols = np.stack([E + g.edge_in, g.edge_in, g.edge_opposite])  # (3, W, n)
            keys_cross.append((local_cols[:, :, None, None, :] * n_var + local_cols[None, None]).reshape(-1))
            var_cols = np.stack([E + g.edge_in, g.edge_in, g.edge_out, g.edge_opposite])  # (4, W, n)
            keys_diag.append((var_cols[:, None] * n_var + var_cols[None, :]).reshape(-1))
        parts = [k for pair in zip(keys_cross, keys_diag) for k in pair]
        all_keys = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        keys, scatter = np.unique(all_keys, return_inverse=True)
        rows, cols = keys // n_var, keys % n_var
        indptr = np.zeros(n_var + 1, np.int64)
        np.cumsum(np.bincount(rows, minlength=n_var), out=indptr[1:])
        for a in (rows, cols, indptr, scatter):
            a.setflags(write=False)
        return rows, cols, indptr, scatter

    @property
    def hessian_pattern(self):
        """``(rows, cols)`` of the Hessian contraction in the ``2E x 2E`` space: unique, CSR order, both
        triangles (the pattern is symmetric)."""
        rows, cols, _, _ = self._hessian_layout
        return rows, cols

    @property
    def hessian_nnz(self) -> int:
        return len(self._hessian_layout[0])

    def hessian_contraction_values(self, z, lam) -> torch.Tensor:
        """``sum_r lam_r * Hess(G_r)(z)`` on :attr:`hessian_pattern`.

        Parameters
        ----------
        z : (..., 2 * n_edges) float tensor
        lam : (..., 3 * n_interior_vertices) float tensor
            Weights of the constraint rows; batch dimensions broadcast with ``z``'s.

        Returns
        -------
        values : (..., nnz) tensor
            In the promoted dtype of ``z`` and ``lam``.
        """
        z = self._check_z(z)
        lam = self._check_lam(lam, z)
        dtype = torch.promote_types(z.dtype, lam.dtype)  # never downcast either
        z, lam = z.to(dtype), lam.to(dtype)
        batch = broadcast_shapes(z.shape[:-1], lam.shape[:-1])
        if self.n_interior == 0:
            return z.new_zeros(*batch, 0)
        idx = self._idx(z.device)
        lam3 = lam.unflatten(-1, (self.n_interior, 3))
        pieces = []
        for gi, g in enumerate(self.groups):  # loop over valence groups
            full, diag = self._group_hessian(z, lam3.index_select(-2, idx["members"][gi]), gi)
            pieces += [full.expand(*batch, *full.shape[-5:]).flatten(-5), diag.expand(*batch, *diag.shape[-4:]).flatten(-4)]
        scatter = self._idx_lazy(z.device, "hess_scatter", lambda: self._hessian_layout[3])
        out = z.new_zeros(*batch, self.hessian_nnz)
        return out.index_add(-1, scatter, torch.cat(pieces, dim=-1))

    def _group_hessian(self, z, lam_group, gi):
        """Merged cross block ``(..., 3, W, 3, W, n)`` and same-entry blocks ``(..., 4, 4, W, n)`` of a group."""
        W = self.groups[gi].W
        q, parts = self._quaternions(z, gi, 2)
        pre, post = self._pre_post(q, W)
        lx, ly, lz = lam_group.unsqueeze(-3).unbind(-1)
        u = (torch.zeros_like(lx), lx, ly, lz)
        u_pre = _qmul(_conj(pre), u)  # lam . (pre_k X) = u_pre_k . X
        g = _qmul(u_pre, _conj(post))  # lam . (pre_k X post_k) = g_k . X
        ga, gb, gc = parts.gamma_grad
        gaa, gbb, gcc, gab, gac, gbc = parts.gamma_hess

        # Same-entry blocks: g_k . d2q_k over (theta, a, b, c).
        g_q = _dot(g, q)
        g_tg = _dot(g, parts.q_theta_gamma)
        g_g = _dot(g, parts.q_gamma)
        gx = (ga, gb, gc)
        gxy = ((gaa, gab, gac), (gab, gbb, gbc), (gac, gbc, gcc))
        diag_rows = [[-0.25 * g_q] + [g_tg * gx[j] for j in range(3)]]
        for i in range(3):
            diag_rows.append([g_tg * gx[i]] + [-0.25 * g_q * gx[i] * gx[j] + g_g * gxy[i][j] for j in range(3)])
        diag = torch.stack([torch.stack(torch.broadcast_tensors(*r), dim=-3) for r in diag_rows], dim=-4)

        # Cross blocks j < i in the (theta, gamma) pieces: lam . (pre_j D_a q_j mid_ji D_b q_i post_i)
        # = (conj(mid_ji) conj(D_a q_j) u_pre_j) . (D_b q_i post_i), the left factor grown one q at a time.
        dq = _stack([parts.q_theta, parts.q_gamma], -3)  # (..., 2, W, n)
        left = _qmul(_conj(dq), _unsqueeze(u_pre, -3))
        right = _qmul(dq, _unsqueeze(post, -3))
        shape = broadcast_shapes(left[0].shape, right[0].shape)
        h = left[0].new_zeros(*shape[:-3], 2, W, 2, W, shape[-1])  # (..., alpha, j, beta, i, n)
        for d in range(1, W):
            if d == 1:
                left = _at(left, slice(0, W - 1))
            else:
                q_mid = _unsqueeze(_at(q, slice(d - 1, W - 1)), -3)
                left = _qmul(_conj(q_mid), _at(left, slice(0, W - d)))
            r_i = _at(right, slice(d, W))
            block = sum(lc.unsqueeze(-3) * rc.unsqueeze(-4) for lc, rc in zip(left, r_i))  # (.., a, b, W-d, n)
            h.diagonal(offset=d, dim1=-4, dim2=-2).copy_(block.transpose(-1, -2))
        h = h + h.transpose(-5, -3).transpose(-4, -2)

        # Chain rule to the local DOFs (theta_k, length of e_k, opposite length of t_k): side a of entry k is
        # e_k, side b of entry k is e_{k+1}, so the length of e_l collects a of entry l and b of entry l - 1.
        def merge(theta_part, gamma_part, dim, factor_shape):
            fa, fb, fc = (t.reshape(factor_shape) for t in (ga, gb, gc))
            length = gamma_part * fa + self._prev(gamma_part * fb, dim)
            return torch.stack([theta_part, length, gamma_part * fc], dim=dim - 1)

        z_batch, n = ga.shape[:-2], ga.shape[-1]
        y = merge(h.select(-5, 0), h.select(-5, 1), -4, (*z_batch, W, 1, 1, n))  # (..., 3, W_j, 2, W_i, n)
        full = merge(y.select(-3, 0), y.select(-3, 1), -2, (*z_batch, 1, 1, W, n))  # (..., 3, W, 3, W, n)
        return full, diag

    def hessian_contraction(self, z, lam, *, check: bool = True) -> sp.csr_matrix:
        """Sparse symmetric ``sum_r lam_r Hess(G_r)(z)`` of one ``z``, shape ``(2 * n_edges, 2 * n_edges)``."""
        zt = self._single_z(z, "hessian_contraction", check)
        lam_t = self._check_lam(lam, zt)
        if lam_t.ndim != 1:
            raise ValueError(f"lam: hessian_contraction takes a single lam (3 * n_interior,), got {tuple(lam_t.shape)}")
        with torch.no_grad():
            data = self.hessian_contraction_values(zt, lam_t).cpu().numpy()
        _, cols, indptr, _ = self._hessian_layout
        return sp.csr_matrix((data, cols.copy(), indptr.copy()), shape=(self.n_variables, self.n_variables))

    # ------------------------------------------------------------------ validation
    def _check_z(self, z, name: str = "z") -> torch.Tensor:
        if not isinstance(z, torch.Tensor):
            z = torch.as_tensor(np.asarray(z))
        if not z.is_floating_point():
            raise TypeError(f"{name}: expected a floating-point tensor, got dtype {z.dtype}")
        if z.ndim < 1 or z.shape[-1] != self.n_variables:
            raise ValueError(
                f"{name}: expected shape (..., 2 * n_edges = {self.n_variables}), got {tuple(z.shape)}"
            )
        return z

    def _check_lam(self, lam, z: torch.Tensor) -> torch.Tensor:
        if not isinstance(lam, torch.Tensor):
            lam = torch.as_tensor(np.asarray(lam), device=z.device)
        if not lam.is_floating_point():
            raise TypeError(f"lam: expected a floating-point tensor, got dtype {lam.dtype}")
        if lam.ndim < 1 or lam.shape[-1] != self.n_constraints:
            raise ValueError(
                f"lam: expected shape (..., 3 * n_interior_vertices = {self.n_constraints}), got {tuple(lam.shape)}"
            )
        return lam.to(device=z.device)

    def _single_z(self, z, what: str, check: bool) -> torch.Tensor:
        zt = self._check_z(z).detach()
        if zt.ndim != 1:
            raise ValueError(f"z: {what} takes a single z of shape (2 * n_edges,), got {tuple(zt.shape)}")
        if check:
            check_admissible(zt, self.topo)
        return zt


class _IntegrabilityValues(torch.autograd.Function):
    """``z -> G(z)``; backward ``J^T w`` from pre/post products, in differentiable ops (double backward)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(z, integ):
        return integ._values_plain(z)

    @staticmethod
    def setup_context(ctx, inputs, output):
        z, integ = inputs
        ctx.save_for_backward(z)
        ctx.save_for_forward(z)
        ctx.integ = integ

    @staticmethod
    def backward(ctx, grad_G):
        (z,) = ctx.saved_tensors
        return ctx.integ._vjp(z, grad_G), None

    @staticmethod
    def jvp(ctx, z_dot, _):
        (z,) = ctx.saved_tensors
        return ctx.integ._jvp(z, z_dot)


# --------------------------------------------------------------------------- free functions
def _topology_index(topo: Topology, name: str, device) -> torch.Tensor:
    """``getattr(topo, name)`` as an int64 tensor on ``device``, built once per topology and device."""
    return topo.cached(("integrability_index", name, str(device)),
                       lambda: torch.tensor(np.array(getattr(topo, name)), dtype=torch.long, device=device))


def _operator(topo: Topology) -> Integrability:
    return topo.cached("integrability", lambda: Integrability(topo))


def integrability(z, topo: Topology):
    """Integrability residuals ``G(z)``: numpy in, numpy out; torch in, differentiable torch out.

    Parameters
    ----------
    z : (..., 2 * n_edges) float array or tensor
    topo : Topology

    Returns
    -------
    G : (..., 3 * n_interior_vertices) float array or tensor
    """
    integ = _operator(topo)
    if isinstance(z, torch.Tensor):
        return integ.values(z)
    arr = np.asarray(z)
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    with torch.no_grad():
        return integ.values(torch.from_numpy(np.ascontiguousarray(arr))).numpy()


def triangle_inequality_margins(z, topo: Topology):
    """``a + b + c - 2 max(a, b, c)`` of every face (positive exactly for non-degenerate triangles).

    Parameters
    ----------
    z : (..., 2 * n_edges) float array or tensor
    topo : Topology

    Returns
    -------
    margins : (..., n_faces) float array or tensor (like ``z``)
    """
    is_numpy = not isinstance(z, torch.Tensor)
    zt = torch.as_tensor(np.asarray(z)) if is_numpy else z
    if zt.ndim < 1 or zt.shape[-1] != 2 * topo.n_edges:
        raise ValueError(f"z: expected shape (..., 2 * n_edges = {2 * topo.n_edges}), got {tuple(zt.shape)}")
    face_edges = _topology_index(topo, "face_edges", zt.device)
    sides = zt[..., face_edges]  # (..., n_faces, 3)
    margins = triangle_inequality_margin(sides[..., 0], sides[..., 1], sides[..., 2])
    return margins.numpy() if is_numpy else margins


def check_admissible(z, topo: Topology, name: str = "z") -> None:
    """Raise :class:`~nric.errors.InadmissibleNRICError` unless ``z`` could be the NRIC of a mesh.

    Checks, in this order: every length positive and finite; every interior-edge angle finite; every face
    satisfies its triangle inequalities strictly. The message names the worst offender and the count.

    Parameters
    ----------
    z : (..., 2 * n_edges) float array or tensor
    topo : Topology
    name : str
        How ``z`` is called in the message.
    """
    zt = torch.as_tensor(np.asarray(z)) if not isinstance(z, torch.Tensor) else z.detach()
    n_edges = topo.n_edges
    if zt.ndim < 1 or zt.shape[-1] != 2 * n_edges:
        raise ValueError(f"{name}: expected shape (..., 2 * n_edges = {2 * n_edges}), got {tuple(zt.shape)}")
    zt = zt.reshape(-1, 2 * n_edges)
    batched = z.ndim > 1
    lengths = zt[:, :n_edges]

    def where(flat_index: int, size: int):
        item, slot = divmod(flat_index, size)
        return item, slot, (f" of item {item}" if batched else "")

    bad = ~(torch.isfinite(lengths) & (lengths > 0))
    if bool(bad.any()):
        item, e, at = where(int(torch.nonzero(bad.reshape(-1))[0]), n_edges)
        i, j = topo.edges[e]
        raise InadmissibleNRICError(
            f"{name}: edge lengths must be positive and finite, got {float(lengths[item, e])!r} at edge {e} "
            f"({i}, {j}){at}; {int(bad.sum())} such lengths"
        )
    interior = _topology_index(topo, "interior_edges", zt.device)
    angles = zt[:, n_edges:][:, interior]
    bad = ~torch.isfinite(angles)
    if bool(bad.any()):
        item, k, at = where(int(torch.nonzero(bad.reshape(-1))[0]), len(interior))
        e = int(topo.interior_edges[k])
        raise InadmissibleNRICError(
            f"{name}: dihedral angles must be finite, got {float(angles[item, k])!r} at edge {e} "
            f"{tuple(topo.edges[e].tolist())}{at}; {int(bad.sum())} such angles"
        )
    margins = triangle_inequality_margins(zt, topo)
    fails = ~(margins > 0)
    if bool(fails.any()):
        flat = margins.reshape(-1)
        worst = int(torch.argmin(flat))
        item, f, at = where(worst, topo.n_faces)
        fe = topo.face_edges[f]
        sides = ", ".join(f"{float(lengths[item, e]):.6g}" for e in fe)
        raise InadmissibleNRICError(
            f"{name}: triangle inequality fails at face {f} (vertices {topo.faces[f].tolist()}){at}: edge "
            f"lengths ({sides}) of edges {fe.tolist()}, margin a + b + c - 2 max = {float(flat[worst]):.3g} "
            f"(must be > 0); {int(fails.sum())} of {topo.n_faces} faces fail"
            + (f" in {zt.shape[0]} items" if batched else "")
        )
