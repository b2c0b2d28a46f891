"""The NRIC map ``V -> z = [lengths, dihedrals]`` and its closed-form derivatives.

For edge ``e = (i, j)`` (``i < j``) with face 0 ``(i, j, k)`` and face 1 ``(j, i, l)`` (see
:mod:`nric.topology`), with ``d = x_j - x_i`` and the unnormalised face normals
``N_k = d x (x_k - x_i)``, ``N_l = (x_l - x_j) x d``:

* ``lengths[e] = |d|``
* ``dihedrals[e] = atan2(((N_k x N_l) . d) / |d|, N_k . N_l)``: the signed bending angle, 0 for a flat
  hinge, positive at convex edges of an outward-oriented surface, in ``(-pi, pi]``. ``atan2`` keeps full
  relative accuracy near flat and near folded hinges, where ``acos`` loses half the digits.
* boundary edges have ``dihedrals[e] = 0``.

References
----------
Sassen, Heeren, Hildebrandt, Rumpf. Geometric optimization using nonlinear rotation-invariant coordinates.
CAGD 77 (2020) 101829, Sec. 3.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from .topology import Topology

__all__ = ["to_nric", "nric_map", "nric_jacobian", "edge_lengths", "dihedral_angles", "split_z"]


# --------------------------------------------------------------------------- index cache
def _indices(topo: Topology, device) -> dict:
    """Index tensors of the edges and hinges on ``device``, built once per topology and device."""
    def build():
        ie = topo.interior_edges
        t = lambda a: torch.tensor(np.asarray(a), dtype=torch.long, device=device)  # noqa: E731
        hinge = np.stack([topo.edges[ie, 0], topo.edges[ie, 1], topo.edge_opposite[ie, 0], topo.edge_opposite[ie, 1]])
        # Position of every edge's dihedral in [atan2 values of the interior edges, 0]: boundary edges read
        # the trailing zero, so the dihedrals are assembled out of place (vmap- and autograd-friendly).
        slot = np.full(topo.n_edges, len(ie), np.int64)
        slot[ie] = np.arange(len(ie))
        return {
            "edge_ends": t(topo.edges.T.reshape(-1)),  # [all i, all j]
            "interior": t(ie),
            "dihedral_slot": t(slot),
            "hinge": t(hinge.reshape(-1)),  # [i, j, k, l] blocks of n_interior each
            # scatter targets of the backward: j, i for lengths, then i, j, k, l for dihedrals
            "scatter": t(np.concatenate([topo.edges[:, 1], topo.edges[:, 0], hinge.reshape(-1)])),
        }

    return topo.cached(("coords_idx", str(device)), build)


def split_z(z, n_edges: int):
    """Return ``(lengths, dihedrals)`` views of ``z`` with shape ``(..., 2 * n_edges)``."""
    if z.shape[-1] != 2 * n_edges:
        raise ValueError(f"z: expected last dimension 2 * n_edges = {2 * n_edges}, got {z.shape[-1]}")
    return z[..., :n_edges], z[..., n_edges:]


# --------------------------------------------------------------------------- closed-form pieces
# Vectors are kept as triples of (..., n) tensors ("structure of arrays"): on CPU this makes every
# elementwise op and the 3-term dot products several times faster than (..., n, 3) layouts.
def _gather(V: torch.Tensor, index: torch.Tensor, parts: int):
    """Components of ``V[..., index, :]`` split into ``parts`` equal blocks: a list of xyz triples."""
    comps = [V[..., c].index_select(-1, index) for c in range(3)]
    return [tuple(c_.chunk(parts, dim=-1)[p] for c_ in comps) for p in range(parts)]


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _scale(s, a):
    return (s * a[0], s * a[1], s * a[2])


def _hinges(V: torch.Tensor, idx: dict):
    xi, xj, xk, xl = _gather(V, idx["hinge"], 4)
    d = _sub(xj, xi)
    Nk = _cross(d, _sub(xk, xi))
    Nl = _cross(_sub(xl, xj), d)
    return xi, xj, xk, xl, d, Nk, Nl


def _edge_vectors(V: torch.Tensor, idx: dict):
    xi, xj = _gather(V, idx["edge_ends"], 2)
    return _sub(xj, xi)


def _nric_gradients_soa(V: torch.Tensor, topo: Topology):
    idx = _indices(topo, V.device)
    d_all = _edge_vectors(V, idx)
    inv_len = torch.rsqrt(_dot(d_all, d_all))
    dl = _scale(inv_len, d_all)
    xi, xj, xk, xl, d, Nk, Nl = _hinges(V, idx)
    dd = _dot(d, d)
    dn = torch.sqrt(dd)
    gk = _scale(-dn / _dot(Nk, Nk), Nk)
    gl = _scale(-dn / _dot(Nl, Nl), Nl)
    inv_dd = 1.0 / dd
    a_k = _dot(_sub(xk, xj), d) * inv_dd
    a_l = _dot(_sub(xl, xj), d) * inv_dd
    b_k = _dot(_sub(xi, xk), d) * inv_dd
    b_l = _dot(_sub(xi, xl), d) * inv_dd
    gi = tuple(a_k * gk[c] + a_l * gl[c] for c in range(3))
    gj = tuple(b_k * gk[c] + b_l * gl[c] for c in range(3))
    return dl, (gi, gj, gk, gl)


def _nric_gradients(V: torch.Tensor, topo: Topology):
    """Closed-form first derivatives of every NRIC entry, as differentiable torch expressions of ``V``.

    Returns
    -------
    dl : (..., n_edges, 3) tensor
        ``d lengths[e] / d x_j``; the derivative with respect to ``x_i`` is ``-dl``.
    dtheta : (..., n_interior_edges, 4, 3) tensor
        ``d dihedrals[e] / d (x_i, x_j, x_k, x_l)`` for the interior edges.
    """
    dl, g = _nric_gradients_soa(V, topo)
    return torch.stack(dl, -1), torch.stack([torch.stack(gv, -1) for gv in g], -2)


def _forward(V: torch.Tensor, topo: Topology) -> torch.Tensor:
    idx = _indices(topo, V.device)
    d_all = _edge_vectors(V, idx)
    lengths = torch.sqrt(_dot(d_all, d_all))
    _, _, _, _, d, Nk, Nl = _hinges(V, idx)
    sin_part = _dot(_cross(Nk, Nl), d) / torch.sqrt(_dot(d, d))
    angles = torch.atan2(sin_part, _dot(Nk, Nl))
    padded = torch.cat([angles, angles.new_zeros(*angles.shape[:-1], 1)], dim=-1)
    dihedrals = padded.index_select(-1, idx["dihedral_slot"])
    return torch.cat([lengths, dihedrals], dim=-1)


class _NRICMap(torch.autograd.Function):
    """``V -> z`` with closed-form backward and jvp built from differentiable ops (double backward works;
    ``generate_vmap_rule`` plus ``jvp`` let ``torch.func`` transforms run through it)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(V, topo):
        return _forward(V, topo)

    @staticmethod
    def setup_context(ctx, inputs, output):
        V, topo = inputs
        ctx.save_for_backward(V)
        ctx.save_for_forward(V)
        ctx.topo = topo

    @staticmethod
    def backward(ctx, grad_z):
        (V,) = ctx.saved_tensors
        topo = ctx.topo
        return _vjp(V, grad_z, topo), None

    @staticmethod
    def jvp(ctx, V_dot, _topo_dot):
        (V,) = ctx.saved_tensors
        return _jvp(V, V_dot, ctx.topo)


def _vjp(V: torch.Tensor, grad_z: torch.Tensor, topo: Topology) -> torch.Tensor:
    idx = _indices(topo, V.device)
    n_edges = topo.n_edges
    dl, g = _nric_gradients_soa(V, topo)
    w_len = grad_z[..., :n_edges]
    w_th = grad_z[..., n_edges:].index_select(-1, idx["interior"])
    out = []
    for c in range(3):  # one scatter per coordinate: d/dx_j, d/dx_i, then the four hinge vertices
        contrib = torch.cat([w_len * dl[c], -w_len * dl[c]] + [w_th * gv[c] for gv in g], dim=-1)
        out.append(V.new_zeros(V.shape[:-1]).index_add(-1, idx["scatter"], contrib))
    return torch.stack(out, dim=-1)


def _jvp(V: torch.Tensor, V_dot: torch.Tensor, topo: Topology) -> torch.Tensor:
    """``dz/dV . V_dot`` from the same closed-form gradients as :func:`_vjp`."""
    idx = _indices(topo, V.device)
    dl, g = _nric_gradients_soa(V, topo)
    di, dj = _gather(V_dot, idx["edge_ends"], 2)
    len_dot = _dot(dl, _sub(dj, di))
    hinge_dot = _gather(V_dot, idx["hinge"], 4)
    angle_dot = sum(_dot(gv, vd) for gv, vd in zip(g, hinge_dot))
    padded = torch.cat([angle_dot, angle_dot.new_zeros(*angle_dot.shape[:-1], 1)], dim=-1)
    return torch.cat([len_dot, padded.index_select(-1, idx["dihedral_slot"])], dim=-1)


# --------------------------------------------------------------------------- public API
def nric_map(V: torch.Tensor, topo: Topology) -> torch.Tensor:
    """Differentiable NRIC map on torch tensors.

    Parameters
    ----------
    V : (..., n_vertices, 3) float tensor
        Vertex positions; any leading batch dimensions, any device, float64 or float32.
    topo : Topology

    Returns
    -------
    z : (..., 2 * n_edges) tensor
        ``[lengths, dihedrals]`` in the edge order of ``topo``, same dtype and device as ``V``.
    """
    _check_positions(V, topo)
    return _NRICMap.apply(V, topo)


def to_nric(V, topo: Topology):
    """NRIC of positions ``V``: numpy in, numpy out; torch in, differentiable torch out.

    Parameters
    ----------
    V : (..., n_vertices, 3) float array or tensor
    topo : Topology

    Returns
    -------
    z : (..., 2 * n_edges) float array or tensor, ``[lengths, dihedrals]``.
    """
    if isinstance(V, torch.Tensor):
        return nric_map(V, topo)
    arr = np.asarray(V)
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    with torch.no_grad():
        return nric_map(torch.from_numpy(np.ascontiguousarray(arr)), topo).numpy()


def edge_lengths(V, topo: Topology):
    """``(..., n_edges)`` edge lengths (numpy or torch, like ``V``)."""
    z = to_nric(V, topo)
    return z[..., : topo.n_edges]


def dihedral_angles(V, topo: Topology):
    """``(..., n_edges)`` signed dihedral (bending) angles, 0 on boundary edges."""
    z = to_nric(V, topo)
    return z[..., topo.n_edges :]


def nric_jacobian(V, topo: Topology) -> sp.csr_matrix:
    """Sparse Jacobian ``dz/dV`` of shape ``(2 * n_edges, 3 * n_vertices)``.

    Columns are vertex-major (``3 * v + c``, matching ``V.reshape(-1)``); each length row has 6 entries and
    each interior dihedral row 12. The values come from the same closed-form helper as the torch backward.
    """
    Vt = V if isinstance(V, torch.Tensor) else torch.as_tensor(np.asarray(V, dtype=np.float64))
    Vt = Vt.detach()
    _check_positions(Vt, topo)
    if Vt.ndim != 2:
        raise ValueError(f"V: nric_jacobian takes a single mesh (n_vertices, 3), got shape {tuple(Vt.shape)}")
    with torch.no_grad():
        dl, dtheta = _nric_gradients(Vt, topo)
    dl = dl.cpu().numpy()
    dtheta = dtheta.cpu().numpy()
    E = topo.n_edges
    ie = topo.interior_edges
    c3 = np.arange(3)
    i, j = topo.edges[:, 0], topo.edges[:, 1]
    rows_l = np.repeat(np.arange(E), 6)
    cols_l = np.concatenate([3 * i[:, None] + c3, 3 * j[:, None] + c3], axis=1).ravel()
    vals_l = np.concatenate([-dl, dl], axis=1).ravel()
    hv = np.stack([topo.edges[ie, 0], topo.edges[ie, 1], topo.edge_opposite[ie, 0], topo.edge_opposite[ie, 1]], 1)
    rows_t = np.repeat(E + ie, 12)
    cols_t = (3 * hv[:, :, None] + c3).ravel()
    vals_t = dtheta.reshape(-1)
    J = sp.csr_matrix(
        (np.concatenate([vals_l, vals_t]), (np.concatenate([rows_l, rows_t]), np.concatenate([cols_l, cols_t]))),
        shape=(2 * E, 3 * topo.n_vertices),
    )
    return J


def _check_positions(V: torch.Tensor, topo: Topology) -> None:
    if V.ndim < 2 or V.shape[-1] != 3 or V.shape[-2] != topo.n_vertices:
        raise ValueError(
            f"V: expected shape (..., n_vertices={topo.n_vertices}, 3), got {tuple(V.shape)}"
        )
    if not V.is_floating_point():
        raise TypeError(f"V: expected a floating-point tensor, got dtype {V.dtype}")
