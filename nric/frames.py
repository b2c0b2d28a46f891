"""Face frames and the edge transition rotations between them.

Every face ``f`` with local nodes ``x_0, x_1, x_2`` carries the frame ``F_f = [t | b | n]`` (columns):

* ``t = unit(x_1 - x_2)``: along local edge 0, from local node 2 to local node 1;
* ``n = unit((x_2 - x_1) x (x_0 - x_2))``: the unit face normal;
* ``b = t x n``: in the face plane, pointing from local edge 0 towards node 0.

The frame is **left-handed** (``det F_f = -1``). In frame coordinates ``x = x_2 + F_f xi`` node 2 sits at
``xi = 0``, node 1 at ``(lengths_0, 0, 0)`` and node 0 at ``lengths_1 (cos alpha_2, sin alpha_2, 0)``
(``lengths_m`` is the length of local edge ``m``, ``alpha_m`` the corner angle at local node ``m``).

For an interior edge ``e`` with face 0 ``f = edge_faces[e, 0]`` and face 1 ``g = edge_faces[e, 1]``, and local
indices ``i_f = edge_local[e, 0]``, ``i_g = edge_local[e, 1]`` of ``e`` in them, the transition rotation

    R_e = R_z(gamma_f) R_x(theta_e) R_z(-gamma_g),    F_g = F_f R_e,

    gamma_f = 0 | pi + alpha_{f,2} | pi - alpha_{f,1}     for i_f = 0 | 1 | 2,
    gamma_g = pi | alpha_{g,2}     | -alpha_{g,1}         for i_g = 0 | 1 | 2,

depends on NRIC only: on ``theta_e`` and on the Kahan corner angles computed from the lengths. Its quaternion is
``q_e = q_z(gamma_f) (x) q_x(theta_e) (x) q_z(-gamma_g)``. :func:`edge_transition_quaternion` evaluates it as a
custom autograd Function whose closed-form derivatives live in :func:`edge_transition_derivatives` (first and
second derivatives with respect to the edge's seven local inputs), built on the closed-form corner-angle
derivatives of :func:`corner_angle_derivatives`.

References
----------
Sassen, Heeren, Hildebrandt, Rumpf. Geometric optimization using nonlinear rotation-invariant coordinates.
CAGD 77 (2020) 101829, Sec. 3.2 and the supplement. NRIC.md Sec. 2.1-2.3.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
import torch

from .rotations import corner_angle_derivatives as _corner_angle_derivatives
from .quaternion import qmul, qx_half, qz_half
from .topology import Topology
from .triangle import corner_angle

__all__ = [
    "face_frames",
    "frames_of_faces",
    "face_corner_angles",
    "corner_angle_derivatives",
    "edge_transition_quaternion",
    "edge_transition_derivatives",
    "edge_transition_jacobian",
    "N_LOCAL_INPUTS",
]

#: Local inputs of one transition quaternion: ``(theta_e, lengths of f's local edges 0, 1, 2, lengths of g's
#: local edges 0, 1, 2)``; the shared edge's length appears twice (once per face).
N_LOCAL_INPUTS = 7


# --------------------------------------------------------------------------- frames and corner angles
def _index_tensor(topo: Topology, name: str, device) -> torch.Tensor:
    """``getattr(topo, name)`` as an int64 tensor on ``device``, built once per topology and device."""
    return topo.cached(("frames_index", name, str(device)),
                       lambda: torch.tensor(np.asarray(getattr(topo, name)), dtype=torch.long, device=device))


def face_frames(V: torch.Tensor, topo: Topology) -> torch.Tensor:
    """Left-handed face frames ``[t | b | n]`` from positions.

    Parameters
    ----------
    V : (..., n_vertices, 3) float tensor
    topo : Topology

    Returns
    -------
    frames : (..., n_faces, 3, 3) tensor
        Columns ``t``, ``b``, ``n`` of every face (``det = -1``), same dtype and device as ``V``.
    """
    if not isinstance(V, torch.Tensor):
        raise TypeError(f"V: expected a torch tensor, got {type(V).__name__}")
    if V.ndim < 2 or V.shape[-1] != 3 or V.shape[-2] != topo.n_vertices:
        raise ValueError(f"V: expected shape (..., n_vertices={topo.n_vertices}, 3), got {tuple(V.shape)}")
    return frames_of_faces(V, _index_tensor(topo, "faces", V.device))


def frames_of_faces(V: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Frames ``[t | b | n]`` of the triangles ``faces`` ``(n_selected, 3)`` (vertex indices into ``V``).

    Returns ``(..., n_selected, 3, 3)``; :func:`face_frames` is this for all faces of a topology.
    """
    F = faces
    x0, x1, x2 = V[..., F[:, 0], :], V[..., F[:, 1], :], V[..., F[:, 2], :]
    t = x1 - x2
    t = t / torch.linalg.vector_norm(t, dim=-1, keepdim=True)
    n = torch.linalg.cross(x2 - x1, x0 - x2)
    n = n / torch.linalg.vector_norm(n, dim=-1, keepdim=True)
    b = torch.linalg.cross(t, n)
    return torch.stack([t, b, n], dim=-1)


def _corner_sides(m: int):
    """Local edges ``(a, b, c)`` of the corner at local node ``m``: ``c`` opposite, ``a, b`` adjacent."""
    return (m + 1) % 3, (m + 2) % 3, m


def face_corner_angles(lengths: torch.Tensor, topo: Topology, *, nan_to_zero: bool = False) -> torch.Tensor:
    """Kahan corner angles of every face from edge lengths.

    Parameters
    ----------
    lengths : (..., n_edges) float tensor
    topo : Topology
    nan_to_zero : bool
        Replace the NaN of invalid triangles by 0 (what the direct reconstruction does), with zero derivatives
        there: such faces are evaluated on an equilateral stand-in and then zeroed, so no NaN reaches the
        backward pass either (decided on device, no host synchronisation).

    Returns
    -------
    corner_angles : (..., n_faces, 3) tensor
        Interior angle at local node ``m`` (opposite local edge ``m``).
    """
    fe = _index_tensor(topo, "face_edges", lengths.device)
    face_lengths = lengths[..., fe]  # (..., n_faces, 3)

    def angles(x):
        return torch.stack([corner_angle(*(x[..., k] for k in _corner_sides(m))) for m in range(3)], dim=-1)

    if not nan_to_zero:
        return angles(face_lengths)
    invalid = torch.isnan(angles(face_lengths.detach())).any(-1, keepdim=True)
    safe = torch.where(invalid, torch.ones_like(face_lengths), face_lengths)
    return torch.where(invalid, torch.zeros_like(face_lengths), angles(safe))


def corner_angle_derivatives(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor):
    """First and second derivatives ``(grad (..., 3), hess (..., 3, 3))`` of the angle opposite ``c``.

    The closed forms of NRIC.md §2.1 live in :func:`nric.rotations.corner_angle_derivatives`; this is that
    function at ``order=2``, the form the edge transitions need.
    """
    return _corner_angle_derivatives(a, b, c, order=2)


# --------------------------------------------------------------------------- per-edge index tables
def _transition_tables(topo: Topology, edges, device) -> dict:
    """Index and case tables of the transition quaternions of ``edges``, built once per selection and device."""
    sel = topo.interior_edges if edges is None else np.asarray(edges, np.int64)
    key = ("frames_transition", None if edges is None else sel.tobytes(), str(device))
    return topo.cached(key, lambda: _build_transition_tables(topo, sel, device))


def _build_transition_tables(topo: Topology, sel, device) -> dict:
    f, g = topo.edge_faces[sel, 0], topo.edge_faces[sel, 1]
    i_f, i_g = topo.edge_local[sel, 0], topo.edge_local[sel, 1]
    # gamma_f = const_f + sign_f * alpha_{f, corner_f}; corner 2 for i_f = 1, corner 1 for i_f = 2.
    const_f = np.array([0.0, math.pi, math.pi])[i_f]
    sign_f = np.array([0.0, 1.0, -1.0])[i_f]
    const_g = np.array([math.pi, 0.0, 0.0])[i_g]
    sign_g = np.array([0.0, 1.0, -1.0])[i_g]
    corner = np.array([2, 2, 1])  # corner used per local index (the entry for 0 is a harmless placeholder)
    sides = np.array([_corner_sides(m) for m in range(3)])  # (3 corners, 3 sides a, b, c)
    perm_f = sides[corner[i_f]]  # (n, 3): local edges of f feeding (a, b, c)
    perm_g = sides[corner[i_g]]
    E = topo.n_edges
    columns = np.concatenate([(E + sel)[:, None], topo.face_edges[f], topo.face_edges[g]], axis=1)
    t = lambda x, dt=torch.long: torch.tensor(np.array(x), dtype=dt, device=device)  # noqa: E731
    return {
        "edges": t(sel),
        "columns": t(columns),  # (n, 7) z-index of every local input
        "perm_f": t(perm_f),
        "perm_g": t(perm_g),
        "const_f": t(const_f, torch.float64),
        "sign_f": t(sign_f, torch.float64),
        "const_g": t(const_g, torch.float64),
        "sign_g": t(sign_g, torch.float64),
    }


def _check_edges(edges, topo: Topology) -> np.ndarray | None:
    if edges is None:
        return None
    arr = np.asarray(edges)
    if arr.ndim != 1 or not (np.issubdtype(arr.dtype, np.integer) or arr.size == 0):
        raise ValueError(f"edges: expected a 1-D array of edge indices, got shape {arr.shape}, dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    if arr.size and (arr.min() < 0 or arr.max() >= topo.n_edges):
        bad = int(arr[(arr < 0) | (arr >= topo.n_edges)][0])
        raise ValueError(f"edges: indices must lie in [0, {topo.n_edges}), got {bad}")
    boundary = topo.is_boundary_edge[arr]
    if boundary.any():
        raise ValueError(
            f"edges: transition rotations exist for interior edges only, got boundary edge "
            f"{int(arr[boundary][0])} ({int(boundary.sum())} boundary edges in the selection)"
        )
    return arr


def _check_z(z, topo: Topology) -> None:
    if not isinstance(z, torch.Tensor):
        raise TypeError(f"z: expected a torch tensor, got {type(z).__name__}")
    if z.ndim < 1 or z.shape[-1] != 2 * topo.n_edges:
        raise ValueError(f"z: expected shape (..., 2 * n_edges = {2 * topo.n_edges}), got {tuple(z.shape)}")
    if not z.is_floating_point():
        raise TypeError(f"z: expected a floating-point tensor, got dtype {z.dtype}")


# --------------------------------------------------------------------------- closed-form pieces
def _local_inputs(z: torch.Tensor, tab: dict):
    """``(theta, face lengths of f, face lengths of g)``: ``(..., n)``, ``(..., n, 3)``, ``(..., n, 3)``."""
    u = z[..., tab["columns"]]  # (..., n, 7)
    return u[..., 0], u[..., 1:4], u[..., 4:7]


def _gamma_and_derivatives(face_lengths, perm, const, sign, nan_to_zero: bool, order: int):
    """``gamma = const + sign * alpha(face_lengths[perm])`` with derivatives w.r.t. the face's 3 lengths.

    ``sign = 0`` marks a constant ``gamma`` (``i_f = 0`` or ``i_g = 0``). Where ``gamma`` is constant (or the
    angle is NaN and ``nan_to_zero``), every quantity is evaluated on an equilateral stand-in and then zeroed,
    so no NaN leaks into other entries' derivatives through ``0 * NaN``.
    """
    idx = perm.expand(face_lengths.shape)
    abc = torch.gather(face_lengths, -1, idx)
    active = sign != 0
    stand_in = ~active
    if nan_to_zero:
        detached = abc.detach()
        stand_in = stand_in | torch.isnan(corner_angle(detached[..., 0], detached[..., 1], detached[..., 2]))
    safe = torch.where(stand_in[..., None], torch.ones_like(abc), abc)
    alpha = corner_angle(safe[..., 0], safe[..., 1], safe[..., 2])
    alpha = torch.where(stand_in, torch.zeros_like(alpha), alpha)
    sign = sign.to(face_lengths.dtype)
    gamma = const.to(face_lengths.dtype) + sign * alpha
    if order == 0:
        return gamma, None, None
    g_abc, h_abc = corner_angle_derivatives(safe[..., 0], safe[..., 1], safe[..., 2])
    scale = torch.where(stand_in, torch.zeros_like(alpha), sign.expand_as(alpha))
    # From (a, b, c) order to the face's local-edge order: d gamma / d lengths[perm[k]] = g_abc[k].
    grad = torch.zeros_like(face_lengths).scatter(-1, idx, g_abc * scale[..., None])
    if order == 1:
        return gamma, grad, None
    P = torch.nn.functional.one_hot(perm, 3).to(face_lengths.dtype)  # (n, 3 abc, 3 local)
    hess = torch.einsum("nki,...nkl,nlj->...nij", P, h_abc * scale[..., None, None], P)
    return gamma, grad, hess


def _half(angle):
    half = 0.5 * angle
    return torch.cos(half), torch.sin(half)


def edge_transition_derivatives(z: torch.Tensor, topo: Topology, edges=None, *, order: int = 1,
                                nan_to_zero: bool = False):
    """Transition quaternions and their closed-form derivatives with respect to the seven local inputs.

    The local inputs of edge ``e`` are ``u = (theta_e, lengths of f's local edges 0..2, lengths of g's local
    edges 0..2)`` with ``f, g`` its faces 0 and 1; ``columns[k, j]`` is the ``z``-index of ``u_j``. The shared
    edge's length appears twice, so derivatives with respect to ``z`` are obtained by *summing* over duplicate
    columns (``edge_transition_jacobian`` does this).

    Parameters
    ----------
    z : (..., 2 * n_edges) float tensor
    topo : Topology
    edges : (n_selected,) int array-like, optional
        Interior edges to evaluate (default: all interior edges, increasing).
    order : {0, 1, 2}
        Highest derivative order returned.
    nan_to_zero : bool
        Replace NaN corner angles (invalid triangles) by 0, with zero derivatives there.

    Returns
    -------
    q : (..., n_selected, 4) tensor
    jac : (..., n_selected, 4, 7) tensor or None
        ``d q / d u``.
    hess : (..., n_selected, 4, 7, 7) tensor or None
        ``d^2 q / d u^2`` (symmetric in the last two axes).
    columns : (n_selected, 7) int64 tensor
        ``z``-index of every local input.

    All outputs are differentiable torch expressions of ``z``.
    """
    _check_z(z, topo)
    if order not in (0, 1, 2):
        raise ValueError(f"order: expected 0, 1 or 2, got {order!r}")
    sel = _check_edges(edges, topo)
    tab = _transition_tables(topo, sel, z.device)
    return _derivatives(z, tab, order, nan_to_zero) + (tab["columns"],)


def _derivatives(z, tab, order: int, nan_to_zero: bool):
    theta, len_f, len_g = _local_inputs(z, tab)
    gf, dgf, hgf = _gamma_and_derivatives(len_f, tab["perm_f"], tab["const_f"], tab["sign_f"], nan_to_zero, order)
    gg, dgg, hgg = _gamma_and_derivatives(len_g, tab["perm_g"], tab["const_g"], tab["sign_g"], nan_to_zero, order)
    cf, sf = _half(gf)
    ct, st = _half(theta)
    cg, sg = _half(-gg)
    A, X, B = qz_half(cf, sf), qx_half(ct, st), qz_half(cg, sg)
    AX = qmul(A, X)
    q = qmul(AX, B)
    if order == 0:
        return q, None, None
    # Derivatives of the three factors with respect to their angles (gamma_g enters as -gamma_g).
    dA = 0.5 * qz_half(-sf, cf)
    dX = 0.5 * qx_half(-st, ct)
    dB = -0.5 * qz_half(-sg, cg)
    q_t = qmul(qmul(A, dX), B)
    q_f = qmul(qmul(dA, X), B)
    q_g = qmul(AX, dB)
    # d(theta, gamma_f, gamma_g) / du, laid out on the local inputs (theta | f lengths | g lengths).
    pad = torch.nn.functional.pad
    e_theta = pad(torch.ones_like(theta)[..., None], (0, 6))
    M = torch.stack([e_theta, pad(dgf, (1, 3)), pad(dgg, (4, 0))], dim=-2)  # (..., n, 3, 7)
    Q1 = torch.stack([q_t, q_f, q_g], dim=-1)  # (..., n, 4, 3)
    jac = Q1 @ M
    if order == 1:
        return q, jac, None
    # Second derivatives in (theta, gamma_f, gamma_g); the pure ones are -q/4 (half-angle rotations).
    q_tf = qmul(qmul(dA, dX), B)
    q_tg = qmul(qmul(A, dX), dB)
    q_fg = qmul(qmul(dA, X), dB)
    mq = -0.25 * q
    Q2 = torch.stack(
        [
            torch.stack([mq, q_tf, q_tg], -1),
            torch.stack([q_tf, mq, q_fg], -1),
            torch.stack([q_tg, q_fg, mq], -1),
        ],
        dim=-2,
    )  # (..., n, 4, 3, 3)
    hess = torch.einsum("...nai,...nqab,...nbj->...nqij", M, Q2, M)
    Hf7 = pad(hgf, (1, 3, 1, 3))
    Hg7 = pad(hgg, (4, 0, 4, 0))
    hess = hess + q_f[..., None, None] * Hf7[..., None, :, :] + q_g[..., None, None] * Hg7[..., None, :, :]
    return q, jac, hess


# --------------------------------------------------------------------------- autograd Function
class _EdgeTransitionQuaternion(torch.autograd.Function):
    """``z -> q_e`` with closed-form backward and jvp in differentiable ops (double backward works)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(z, tab, nan_to_zero):
        q, _, _ = _derivatives(z, tab, 0, nan_to_zero)
        return q

    @staticmethod
    def setup_context(ctx, inputs, output):
        z, tab, nan_to_zero = inputs
        ctx.save_for_backward(z)
        ctx.save_for_forward(z)
        ctx.tab = tab
        ctx.nan_to_zero = nan_to_zero

    @staticmethod
    def backward(ctx, grad_q):
        (z,) = ctx.saved_tensors
        return _transition_vjp(z, grad_q, ctx.tab, ctx.nan_to_zero), None, None

    @staticmethod
    def jvp(ctx, z_dot, _tab_dot, _flag_dot):
        (z,) = ctx.saved_tensors
        _, jac, _ = _derivatives(z, ctx.tab, 1, ctx.nan_to_zero)
        return (jac @ z_dot[..., ctx.tab["columns"]][..., None])[..., 0]


def _transition_vjp(z, grad_q, tab, nan_to_zero):
    _, jac, _ = _derivatives(z, tab, 1, nan_to_zero)
    grad_u = torch.einsum("...nk,...nkj->...nj", grad_q, jac)  # (..., n, 7)
    cols = tab["columns"]
    out = torch.zeros_like(z)
    flat_cols = cols.reshape(-1)
    return out.index_add(-1, flat_cols, grad_u.reshape(*grad_u.shape[:-2], -1))


def _transition_quaternion(z: torch.Tensor, tables: dict, nan_to_zero: bool) -> torch.Tensor:
    """:func:`edge_transition_quaternion` on prebuilt tables (no validation: for callers that cache them)."""
    return _EdgeTransitionQuaternion.apply(z, tables, bool(nan_to_zero))


def edge_transition_quaternion(z: torch.Tensor, topo: Topology, edges=None, *, nan_to_zero: bool = False):
    """Unit quaternions ``q_e = q_z(gamma_f) (x) q_x(theta_e) (x) q_z(-gamma_g)`` of the transition rotations.

    ``R(q_e)`` maps face 0's frame to face 1's: ``F_g = F_f R(q_e)`` (see the module docstring).

    Parameters
    ----------
    z : (..., 2 * n_edges) float tensor
        NRIC ``[lengths, dihedrals]``; any leading batch dimensions, any device, float64 or float32.
    topo : Topology
    edges : (n_selected,) int array-like, optional
        Interior edges (default: all interior edges, increasing). A boundary edge raises ``ValueError``.
    nan_to_zero : bool
        Use 0 for the corner angle of invalid triangles instead of propagating NaN.

    Returns
    -------
    q : (..., n_selected, 4) tensor
        Differentiable (closed-form backward; twice differentiable).
    """
    _check_z(z, topo)
    sel = _check_edges(edges, topo)
    tab = _transition_tables(topo, sel, z.device)
    return _EdgeTransitionQuaternion.apply(z, tab, bool(nan_to_zero))


def edge_transition_jacobian(z, topo: Topology, edges=None, *, nan_to_zero: bool = False) -> sp.csr_matrix:
    """Sparse Jacobian ``d q / d z`` of shape ``(4 * n_selected, 2 * n_edges)`` for a single ``z``.

    Row ``4 k + c`` is component ``c`` (``w, x, y, z``) of the ``k``-th selected edge. Values come from
    :func:`edge_transition_derivatives`; duplicate columns (the shared length) are summed.
    """
    zt = z if isinstance(z, torch.Tensor) else torch.as_tensor(np.asarray(z, dtype=np.float64))
    zt = zt.detach()
    if zt.ndim != 1:
        raise ValueError(f"z: edge_transition_jacobian takes a single z (2 * n_edges,), got shape {tuple(zt.shape)}")
    with torch.no_grad():
        _, jac, _, cols = edge_transition_derivatives(zt, topo, edges, order=1, nan_to_zero=nan_to_zero)
    jac = jac.cpu().numpy()  # (n, 4, 7)
    cols = cols.cpu().numpy()
    n = jac.shape[0]
    rows = np.broadcast_to(4 * np.arange(n)[:, None, None] + np.arange(4)[None, :, None], jac.shape)
    colsb = np.broadcast_to(cols[:, None, :], jac.shape)
    return sp.csr_matrix((jac.ravel(), (rows.ravel(), colsb.ravel())), shape=(4 * n, 2 * topo.n_edges))
