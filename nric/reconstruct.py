"""Reconstruction ``z -> V``: positions from NRIC.

Two methods:

* ``"frames"`` (:func:`reconstruct_frames`): the direct reconstruction. Face frames are propagated through the
  edge transition rotations (:mod:`nric.frames`) along a breadth-first dual spanning tree, one BFS level at a
  time, and every tree step places the vertex it reaches from the newly framed face. Exact inverse of the
  NRIC map for integrable ``z``; for non-integrable ``z`` the result depends on the tree (only tree edges'
  angles are used). Differentiable in torch.
* ``"least_squares"`` (:func:`reconstruct_least_squares`, alias ``"lsq"``): Gauss-Newton on the weighted
  residuals ``w_e (lengths_e(X) - L_e)`` (all edges) and ``sqrt(bending_weight) w_{E+e} (dihedrals_e(X) -
  Theta_e)`` (interior edges), with ``w_e = 1 / l_e``, ``w_{E+e} = sqrt(l_e^2 / d_e)``, ``d_e = (A_0 + A_1)
  / 3`` from a reference geometry. Works for any ``z``, integrable or not.

Rigid motion. ``reconstruct_frames`` places each component's seed face either like the same face of a
reference mesh ``like`` (its frame and the position of its local node 2), or canonically: local node 2 at
the origin, local node 1 on the +x axis, local node 0 in the xy-plane with y > 0 (the face normal is then
-z; every component is placed this way, so components overlap). The least-squares result keeps the rigid
motion of its start ``V0`` (a tiny regulariser removes the rigid null space); with ``like`` it is rigidly
aligned to ``like`` afterwards (``align=True``).

References
----------
Sassen, Heeren, Hildebrandt, Rumpf. Geometric optimization using nonlinear rotation-invariant coordinates.
CAGD 77 (2020) 101829, Sec. 3.3. NRIC.md Sec. 4.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch

from .coords import nric_jacobian, nric_map
from .errors import ConvergenceWarning
from .frames import _index_tensor, _transition_quaternion, _transition_tables, face_corner_angles, frames_of_faces
from .linalg import NotPositiveDefiniteError, SPDSolver, nested_dissection_order
from .quaternion import quat_to_matrix
from .topology import DualTree, Topology
from .triangle import broadcast_shapes, triangle_area

__all__ = [
    "ReconstructionResult",
    "reconstruct",
    "reconstruct_frames",
    "reconstruct_least_squares",
    "reconstruction_weights",
    "canonical_seed_frame",
    "METHODS",
]

METHODS = ("frames", "least_squares")
_METHOD_ALIASES = {"frames": "frames", "direct": "frames", "least_squares": "least_squares",
                   "least-squares": "least_squares", "lsq": "least_squares", "gauss_newton": "least_squares"}


@dataclass
class ReconstructionResult:
    """Outcome of :func:`reconstruct`.

    Attributes
    ----------
    V : (..., n_vertices, 3) float array or tensor
        Positions; numpy if ``z`` was numpy, else a tensor with ``z``'s dtype and device.
    success : bool
    message : str
    n_iterations : int
        Gauss-Newton iterations (0 for ``"frames"``).
    residual : float
        Least squares: the final ``0.5 * ||r||^2``. Frames: ``max |z(V) - z|`` over all lengths and the
        interior dihedrals (dihedral differences wrapped to ``(-pi, pi]``).
    method : str
        ``"frames"`` or ``"least_squares"``.
    """

    V: object
    success: bool
    message: str
    n_iterations: int
    residual: float
    method: str


# --------------------------------------------------------------------------- validation helpers
def _as_z_tensor(z, topo: Topology, *, name: str = "z") -> torch.Tensor:
    zt = z if isinstance(z, torch.Tensor) else torch.as_tensor(np.asarray(z))
    if not zt.is_floating_point():
        zt = zt.to(torch.float64)
    if zt.ndim < 1 or zt.shape[-1] != 2 * topo.n_edges:
        raise ValueError(
            f"{name}: expected shape (..., 2 * n_edges) = (..., {2 * topo.n_edges}) for a mesh with "
            f"{topo.n_edges} edges, got {tuple(zt.shape)}"
        )
    return zt


def _as_positions(V, topo: Topology, name: str, *, dtype=None, device=None) -> torch.Tensor:
    Vt = V if isinstance(V, torch.Tensor) else torch.as_tensor(np.asarray(V))
    if not Vt.is_floating_point():
        Vt = Vt.to(torch.float64)
    if Vt.ndim < 2 or Vt.shape[-1] != 3 or Vt.shape[-2] != topo.n_vertices:
        raise ValueError(f"{name}: expected shape (..., n_vertices={topo.n_vertices}, 3), got {tuple(Vt.shape)}")
    if dtype is not None or device is not None:
        Vt = Vt.to(dtype=dtype or Vt.dtype, device=device or Vt.device)
    return Vt


def _check_seed_face(seed_face, topo: Topology) -> np.ndarray | None:
    if seed_face is None:
        return None
    arr = np.atleast_1d(np.asarray(seed_face))
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"seed_face: expected a face index or a sequence of them, got {seed_face!r}")
    bad = (arr < 0) | (arr >= topo.n_faces)
    if bad.any():
        raise ValueError(f"seed_face: face indices must lie in [0, {topo.n_faces}), got {int(arr[bad][0])}")
    comp = topo.face_components[arr]
    if len(np.unique(comp)) != len(arr):
        raise ValueError(
            f"seed_face: at most one seed per connected component, got faces {arr.tolist()} in components "
            f"{comp.tolist()}"
        )
    return arr.astype(np.int64)


def _wrap(angle):
    """Wrap angle differences to ``(-pi, pi]``."""
    return angle - 2.0 * math.pi * torch.ceil((angle - math.pi) / (2.0 * math.pi))


def _nric_residual_max(V: torch.Tensor, z: torch.Tensor, topo: Topology) -> float:
    with torch.no_grad():
        zv = nric_map(V.detach(), topo)
        E = topo.n_edges
        ie = torch.as_tensor(np.array(topo.interior_edges), device=V.device)
        d_len = (zv[..., :E] - z[..., :E]).abs()
        d_ang = _wrap(zv[..., E:][..., ie] - z[..., E:][..., ie]).abs()
        parts = [d_len.reshape(-1), d_ang.reshape(-1)]
        return float(torch.cat(parts).max()) if sum(p.numel() for p in parts) else 0.0


# --------------------------------------------------------------------------- frames reconstruction
@dataclass(frozen=True)
class _FramePlan:
    """Index arrays of one dual tree, laid out for level-by-level propagation (built once per tree)."""

    tree: DualTree
    seeds: torch.Tensor  # (n_components,)
    seed_vertices: torch.Tensor  # (n_components, 3) local nodes 0, 1, 2 of each seed face
    step_edges: np.ndarray  # (n_steps,) edge crossed by every tree step (BFS order)
    step_forward: torch.Tensor  # (n_steps,) bool: parent is face 0 of the edge
    level_slices: list  # per level after the seeds: (slice of steps, parent index within the previous level)
    place_step: torch.Tensor  # (n_placements,) step index of each vertex placement
    place_face: torch.Tensor  # (n_placements,) face framed at that step
    place_local: torch.Tensor  # (n_placements,) local index L of the new vertex in that face
    place_vertex: torch.Tensor  # (n_placements,) the new vertex
    place_from: torch.Tensor  # (n_placements,) the placed vertex it hangs from (local node L + 2)
    place_edge: torch.Tensor  # (n_placements,) edge joining them (local edge L + 1)
    place_slices: list  # per level after the seeds: slice of placements
    transition: dict | None  # transition-rotation tables of the step edges (nric.frames), None without steps


def _frame_plan(topo: Topology, seed_faces, device) -> _FramePlan:
    key = ("reconstruct_plan", None if seed_faces is None else tuple(seed_faces.tolist()), str(device))
    return topo.cached(key, lambda: _build_frame_plan(topo, seed_faces, device))


def _build_frame_plan(topo: Topology, seed_faces, device) -> _FramePlan:
    tree = topo.dual_tree if seed_faces is None else topo.make_dual_tree(seed_faces)
    t = lambda a: torch.tensor(np.array(a), dtype=torch.long, device=device)  # noqa: E731
    F = topo.faces
    n_seeds = len(tree.seeds)
    offsets = tree.level_offsets
    pos_in_level = np.empty(topo.n_faces, np.int64)
    for k in range(tree.n_levels):  # loop over BFS levels
        pos_in_level[tree.order[offsets[k]:offsets[k + 1]]] = np.arange(offsets[k + 1] - offsets[k])
    steps = np.arange(n_seeds, topo.n_faces)
    parent, child, via = tree.parent[steps], tree.order[steps], tree.via_edge[steps]
    forward = topo.edge_faces[via, 0] == parent
    level_slices = []
    for k in range(1, tree.n_levels):
        s = slice(offsets[k] - n_seeds, offsets[k + 1] - n_seeds)
        level_slices.append((s, t(pos_in_level[parent[s]])))
    new_vertex = tree.new_vertex[steps]
    placing = np.flatnonzero(new_vertex >= 0)
    face = child[placing]
    local = np.where(forward[placing], topo.edge_local[via[placing], 1], topo.edge_local[via[placing], 0])
    if not np.array_equal(F[face, local], new_vertex[placing]):  # the tree's vertex is opposite its edge
        raise AssertionError("dual tree new_vertex is not opposite the crossed edge")
    place_from = F[face, (local + 2) % 3]
    place_edge = topo.face_edges[face, (local + 1) % 3]
    step_level = np.searchsorted(offsets, steps + 0, side="right") - 1  # level of every step
    bounds = np.searchsorted(step_level[placing], np.arange(1, tree.n_levels + 1))
    place_slices = [slice(bounds[k - 1], bounds[k]) for k in range(1, tree.n_levels)]
    return _FramePlan(
        tree=tree,
        seeds=t(tree.seeds),
        seed_vertices=t(F[tree.seeds]),
        step_edges=via,
        step_forward=torch.tensor(forward, device=device),
        level_slices=level_slices,
        place_step=t(placing),
        place_face=t(face),
        place_local=t(local),
        place_vertex=t(new_vertex[placing]),
        place_from=t(place_from),
        place_edge=t(place_edge),
        place_slices=place_slices,
        transition=_transition_tables(topo, via, device) if len(via) else None,
    )


def _put_rows(X: torch.Tensor, rows: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """``X[..., rows, :] = values``: in place (cheap, autograd records it), or out of place inside ``torch.func``
    transforms, where ``values`` may carry a batch dimension that ``X`` has not (vmap)."""
    try:
        wrapped = torch._C._functorch.is_functorch_wrapped_tensor(values)
    except AttributeError:  # pragma: no cover - older torch
        wrapped = False
    if wrapped:
        return X.index_copy(-2, rows, values)
    X[..., rows, :] = values
    return X


def canonical_seed_frame(dtype=torch.float64, device=None) -> torch.Tensor:
    """``(3, 3)`` frame of the canonical seed placement: ``t = +x``, ``b = +y``, ``n = -z`` (left-handed)."""
    frame = torch.eye(3, dtype=dtype, device=device)
    frame[2, 2] = -1.0  # a fill on the device, not a host-to-device copy
    return frame


def reconstruct_frames(z, topo: Topology, *, seed_face=None, seed_frame=None, seed_position=None,
                       like=None) -> torch.Tensor:
    """Direct reconstruction: propagate face frames through the transition rotations along a dual tree.

    Parameters
    ----------
    z : (..., 2 * n_edges) float tensor or array
        NRIC ``[lengths, dihedrals]``; leading batch dimensions allowed.
    topo : Topology
    seed_face : int or sequence of int, optional
        Seed face per component (default: the lowest-index face of each component).
    seed_frame : (..., n_components, 3, 3) or (3, 3) float tensor, optional
        Frame ``[t | b | n]`` (left-handed, see :mod:`nric.frames`) given to each seed face. Default: that
        face's frame in ``like``, else :func:`canonical_seed_frame`.
    seed_position : (..., n_components, 3) or (3,) float tensor, optional
        Position of each seed face's local node 2. Default: its position in ``like``, else the origin.
    like : (..., n_vertices, 3) float tensor or array, optional
        Reference mesh that supplies the default seed frames and positions.

    Returns
    -------
    V : (..., n_vertices, 3) tensor
        Differentiable in ``z`` (and in ``seed_frame``, ``seed_position``, ``like``). Corner angles of invalid
        triangles count as 0. Dtype: ``z``'s, promoted with the seeds' and ``like``'s.

    Raises
    ------
    ValueError
        Wrong shapes, or a seed face out of range / two seeds in one component.
    """
    z = _as_z_tensor(z, topo)
    seeds = _check_seed_face(seed_face, topo)
    dtype, device = z.dtype, z.device
    if like is not None:
        like = _as_positions(like, topo, "like", device=device)
        dtype = torch.promote_types(dtype, like.dtype)
    plan = _frame_plan(topo, seeds, device)
    n_comp = len(plan.tree.seeds)
    extra = [x for x in (seed_frame, seed_position) if isinstance(x, torch.Tensor)]
    for x in extra:
        dtype = torch.promote_types(dtype, x.dtype)
    z = z.to(dtype)
    if like is not None:
        like = like.to(dtype)

    if seed_frame is None:
        if like is not None:
            seed_frame = frames_of_faces(like, plan.seed_vertices)
        else:
            seed_frame = canonical_seed_frame(dtype, device).expand(n_comp, 3, 3)
    seed_frame = torch.as_tensor(seed_frame, dtype=dtype, device=device)
    if seed_frame.shape[-2:] != (3, 3):
        raise ValueError(f"seed_frame: expected shape (..., n_components={n_comp}, 3, 3) or (3, 3), "
                         f"got {tuple(seed_frame.shape)}")
    if seed_frame.ndim == 2:
        seed_frame = seed_frame.expand(n_comp, 3, 3)
    if seed_frame.shape[-3] != n_comp:
        raise ValueError(f"seed_frame: expected shape (..., n_components={n_comp}, 3, 3) or (3, 3), "
                         f"got {tuple(seed_frame.shape)}")
    if seed_position is None:
        if like is not None:
            seed_position = like[..., plan.seed_vertices[:, 2], :]
        else:
            seed_position = torch.zeros(n_comp, 3, dtype=dtype, device=device)
    seed_position = torch.as_tensor(seed_position, dtype=dtype, device=device)
    if seed_position.ndim == 1:
        seed_position = seed_position.expand(n_comp, 3)
    if seed_position.shape[-1] != 3 or seed_position.shape[-2] != n_comp:
        raise ValueError(f"seed_position: expected shape (..., n_components={n_comp}, 3) or (3,), "
                         f"got {tuple(seed_position.shape)}")

    E = topo.n_edges
    lengths = z[..., :E]
    corner_angles = face_corner_angles(lengths, topo, nan_to_zero=True)  # (..., n_faces, 3)
    fe = _index_tensor(topo, "face_edges", device)
    batch = broadcast_shapes(z.shape[:-1], seed_frame.shape[:-3], seed_position.shape[:-2])

    # Frames, level by level: F_child = F_parent R_e (parent is face 0 of e) or F_parent R_e^T.
    if len(plan.step_edges):
        q = _transition_quaternion(z, plan.transition, nan_to_zero=True)
        R = quat_to_matrix(q)
        R = torch.where(plan.step_forward[:, None, None], R, R.transpose(-1, -2))
    level_frames = [seed_frame.expand(*batch, n_comp, 3, 3)]
    for s, parent_pos in plan.level_slices:  # loop over BFS levels
        level_frames.append(level_frames[-1][..., parent_pos, :, :] @ R[..., s, :, :])
    step_frames = torch.cat(level_frames[1:], dim=-3) if len(level_frames) > 1 else None

    # Seed faces: x_2 = p, x_1 = p + F (l_0, 0, 0), x_0 = p + F l_1 (cos alpha_2, sin alpha_2, 0).
    seed_len = lengths[..., fe[plan.seeds]]  # (..., n_comp, 3)
    seed_alpha2 = corner_angles[..., plan.seeds, 2]
    zero = torch.zeros_like(seed_alpha2)
    xi0 = seed_len[..., 1, None] * torch.stack([torch.cos(seed_alpha2), torch.sin(seed_alpha2), zero], -1)
    xi1 = torch.stack([seed_len[..., 0], zero, zero], -1)
    p = seed_position.expand(*batch, n_comp, 3)
    Fs = seed_frame.expand(*batch, n_comp, 3, 3)
    x0 = p + (Fs @ xi0.expand(*batch, n_comp, 3)[..., None])[..., 0]
    x1 = p + (Fs @ xi1.expand(*batch, n_comp, 3)[..., None])[..., 0]
    X = torch.zeros(*batch, topo.n_vertices, 3, dtype=dtype, device=device)
    X = _put_rows(X, plan.seed_vertices[:, 0], x0)
    X = _put_rows(X, plan.seed_vertices[:, 1], x1)
    X = _put_rows(X, plan.seed_vertices[:, 2], p)

    if step_frames is None or len(plan.place_step) == 0:
        return X
    # Direction from the placed node w = L + 2 to the new node L, in the new face's frame (NRIC.md 4.1):
    # 2 -> 0: (cos alpha_2, sin alpha_2, 0); 0 -> 1: (cos alpha_1, -sin alpha_1, 0); 1 -> 2: (-1, 0, 0).
    L = plan.place_local
    face_alpha = corner_angles[..., plan.place_face, :]
    use_corner = torch.where(L == 0, 2, 1)
    alpha = torch.gather(face_alpha, -1, use_corner.expand(face_alpha.shape[:-1])[..., None])[..., 0]
    last = L == 2
    dx = torch.where(last, -torch.ones_like(alpha), torch.cos(alpha))
    dy = torch.where(last, torch.zeros_like(alpha), torch.where(L == 0, 1.0, -1.0).to(dtype) * torch.sin(alpha))
    d_local = torch.stack([dx, dy, torch.zeros_like(alpha)], -1)
    placing_frames = step_frames[..., plan.place_step, :, :]
    offsets = lengths[..., plan.place_edge, None] * (placing_frames @ d_local[..., None])[..., 0]
    for s in plan.place_slices:  # loop over BFS levels: a vertex hangs from one placed at an earlier level
        if s.stop > s.start:
            X = _put_rows(X, plan.place_vertex[s], X[..., plan.place_from[s], :] + offsets[..., s, :])
    return X


# --------------------------------------------------------------------------- least squares
def reconstruction_weights(reference, topo: Topology) -> np.ndarray:
    """Residual weights ``w`` of the least-squares reconstruction, from a reference geometry.

    Parameters
    ----------
    reference : (n_vertices, 3) float array or tensor, or (2 * n_edges,) NRIC
        Positions, or an NRIC vector whose lengths define the reference triangles.
    topo : Topology

    Returns
    -------
    w : (2 * n_edges,) float64 array
        ``w_e = 1 / l_e`` for every edge and ``w_{E+e} = sqrt(l_e^2 / d_e)``, ``d_e = (A_0 + A_1) / 3``, for
        interior edges (0 on boundary edges).
    """
    ref = reference.detach().cpu() if isinstance(reference, torch.Tensor) else torch.as_tensor(np.asarray(reference))
    ref = ref.to(torch.float64)
    E = topo.n_edges
    if ref.ndim == 1:
        if ref.shape[0] != 2 * E:
            raise ValueError(f"reference: expected NRIC of shape (2 * n_edges,) = ({2 * E},), got {tuple(ref.shape)}")
        lengths = ref[:E]
    else:
        ref = _as_positions(ref, topo, "reference")
        if ref.ndim != 2:
            raise ValueError(f"reference: expected a single mesh (n_vertices, 3), got {tuple(ref.shape)}")
        with torch.no_grad():
            lengths = nric_map(ref, topo)[:E]
    lengths = lengths.numpy()
    fl = lengths[topo.face_edges]
    areas = triangle_area(*torch.from_numpy(fl).unbind(-1)).numpy()
    ie = topo.interior_edges
    d = (areas[topo.edge_faces[ie, 0]] + areas[topo.edge_faces[ie, 1]]) / 3.0
    w = np.zeros(2 * E)
    w[:E] = 1.0 / lengths
    w[E + ie] = np.sqrt(lengths[ie] ** 2 / d)
    if not np.all(np.isfinite(w)):
        bad = int(np.flatnonzero(~np.isfinite(w))[0])
        raise ValueError(f"reference: degenerate geometry gives a non-finite weight at entry {bad} of w "
                         f"(zero length or zero area)")
    return w


class _NormalEquations:
    """``J_r^T J_r + shift I`` for the row-scaled NRIC Jacobian ``J_r = diag(s) J``, on a fixed pattern.

    The pattern (3x3 blocks of every vertex pair sharing a residual row) and the CSR slot of every per-row
    outer-product entry are built once from the structure of :func:`nric.coords.nric_jacobian`, which depends
    on the topology only; each assembly is then one ``bincount``. (Same idea as
    :class:`nric.linalg.PatternAssembler`, but keyed on vertex blocks, which makes the one-off set-up about
    three times faster on large meshes.)
    """

    def __init__(self, J: sp.csr_matrix, topo: Topology):
        E, n = topo.n_edges, topo.n_vertices
        ie = topo.interior_edges
        self.rows = np.concatenate([np.arange(E), E + ie])  # residual rows: every length, interior dihedrals
        nnz = np.diff(J.indptr)[self.rows]
        if not np.all(nnz == np.where(self.rows < E, 6, 12)):
            raise AssertionError("unexpected NRIC Jacobian structure (6 entries per length row, 12 per dihedral row)")
        self.pos_len = J.indptr[:E, None] + np.arange(6)
        self.pos_ang = J.indptr[E + ie, None] + np.arange(12)
        dof_len, dof_ang = J.indices[self.pos_len], J.indices[self.pos_ang]
        if not (np.all(dof_len % 3 == np.tile(np.arange(3), 2)) and np.all(dof_ang % 3 == np.tile(np.arange(3), 4))):
            raise AssertionError("unexpected NRIC Jacobian structure (columns in vertex triples)")
        # Build the pattern on 3x3 vertex blocks (9x fewer keys to sort than coordinate pairs), then place every
        # coordinate pair of a block in CSR order: entry (3v + i, 3w + j) of block b (block row v, holding
        # n_b(v) blocks from b_0(v) on) sits at 9 b_0(v) + 3 i n_b(v) + 3 (b - b_0(v)) + j.
        vert_len, vert_ang = dof_len[:, ::3] // 3, dof_ang[:, ::3] // 3
        block_row = np.concatenate([np.repeat(vert_len, 2, axis=1).ravel(), np.repeat(vert_ang, 4, axis=1).ravel()])
        block_col = np.concatenate([np.tile(vert_len, (1, 2)).ravel(), np.tile(vert_ang, (1, 4)).ravel()])
        keys, block_of_term = np.unique(block_row * n + block_col, return_inverse=True)
        b_row, b_col = keys // n, keys % n
        per_row = np.bincount(b_row, minlength=n)
        b_start = np.concatenate([[0], np.cumsum(per_row)])
        ij = np.arange(9)
        i, j = ij // 3, ij % 3
        v = b_row[block_of_term][:, None]
        block_slot = (9 * b_start[v] + 3 * i * per_row[v] + 3 * (block_of_term[:, None] - b_start[v]) + j)
        # Terms come as (row, a, b) vertex pairs; their 3x3 products (a i, b j) must follow the same layout.
        n_len, n_ang = len(vert_len), len(vert_ang)
        self.slot_len = block_slot[: 4 * n_len].reshape(n_len, 2, 2, 3, 3).transpose(0, 1, 3, 2, 4).reshape(-1)
        self.slot_ang = block_slot[4 * n_len:].reshape(n_ang, 4, 4, 3, 3).transpose(0, 1, 3, 2, 4).reshape(-1)
        self.slots = np.concatenate([self.slot_len, self.slot_ang])
        self.nnz = 9 * len(keys)
        self.shape = (3 * n, 3 * n)
        self.csr_indptr = np.concatenate([[0], np.cumsum(np.repeat(3 * per_row, 3))]).astype(np.int64)
        all_blocks = np.arange(len(keys))[:, None]
        v_all = b_row[:, None]
        all_slots = 9 * b_start[v_all] + 3 * i * per_row[v_all] + 3 * (all_blocks - b_start[v_all]) + j
        self.csr_indices = np.empty(self.nnz, np.int64)
        self.csr_indices[all_slots] = 3 * b_col[:, None] + j
        self.diagonal = None
        self.indptr, self.indices = J.indptr.copy(), J.indices.copy()

    def assemble(self, J: sp.csr_matrix, scale_len, scale_ang, shift: float):
        if not (np.array_equal(J.indptr, self.indptr) and np.array_equal(J.indices, self.indices)):
            raise AssertionError("the NRIC Jacobian changed its sparsity structure between iterations")
        g_len = J.data[self.pos_len] * scale_len[:, None]
        g_ang = J.data[self.pos_ang] * scale_ang[:, None]
        values = np.concatenate([(g_len[:, :, None] * g_len[:, None, :]).ravel(),
                                 (g_ang[:, :, None] * g_ang[:, None, :]).ravel()])
        data = np.bincount(self.slots, weights=values, minlength=self.nnz)
        H = sp.csr_matrix((data, self.csr_indices, self.csr_indptr), shape=self.shape)
        if self.diagonal is None:
            rows = np.repeat(np.arange(self.shape[0]), np.diff(self.csr_indptr))
            self.diagonal = np.flatnonzero(rows == self.csr_indices)
        H.data[self.diagonal] += shift
        return H

    def mean_diagonal(self, H) -> float:
        return float(H.data[self.diagonal].mean())


class _StepSolver:
    """Gauss-Newton steps ``(J^T J + shift I) d = rhs`` with few factorisations.

    The first system is factorised. Later ones may be solved by conjugate gradients preconditioned with the
    last factorisation (the normal matrix changes little between iterations, so a few CG iterations reach
    ``pcg_rtol``); when CG stalls the current matrix is factorised. ``reuse=None`` tries CG only when a
    factorisation costs more than ``pcg_maxiter`` preconditioned solves (large meshes); ``True`` always,
    ``False`` never.
    """

    def __init__(self, backend: str, reuse, pcg_rtol: float = 1e-10, pcg_maxiter: int = 30):
        self.backend = backend
        self.spd = SPDSolver(backend)  # validates the backend name at once; replaced once the pattern is known
        self.ordered = False
        self.reuse = reuse
        self.pcg_rtol, self.pcg_maxiter = pcg_rtol, pcg_maxiter
        self.factor = None
        self.boost = 1.0
        self.n_factorizations = 0
        self.n_pcg = 0
        self.factor_seconds = 0.0
        self.solve_seconds = 0.0

    def _worth_reusing(self) -> bool:
        if self.factor is None or self.reuse is False:
            return False
        return self.reuse is True or self.factor_seconds > self.pcg_maxiter * self.solve_seconds

    def solve(self, H: sp.csr_matrix, diagonal: np.ndarray, shift: float, rhs: np.ndarray) -> np.ndarray:
        if not self.ordered:
            # Nested dissection of the vertex graph (3 unknowns per vertex stay together) when pymetis is
            # there: about half the fill of the backends' own orderings on mesh matrices.
            groups = np.repeat(np.arange(H.shape[0] // 3), 3)
            self.spd = SPDSolver(self.backend, ordering=nested_dissection_order(H, groups=groups))
            self.ordered = True
        unshifted = H.data[diagonal]
        if self._worth_reusing():
            H.data[diagonal] = unshifted + self.boost * shift
            x, ok = self._pcg(H, rhs)
            if ok:
                self.n_pcg += 1
                return x
        for boost in (1.0, 1e2, 1e4, 1e6):  # the shift only has to make J^T J numerically definite
            H.data[diagonal] = unshifted + boost * shift
            t0 = time.perf_counter()
            try:
                self.factor = self.spd.factorize(H)
            except NotPositiveDefiniteError:
                continue
            t1 = time.perf_counter()
            x = np.asarray(self.factor.solve(rhs)).reshape(-1)
            self.factor_seconds, self.solve_seconds = t1 - t0, time.perf_counter() - t1
            self.boost = boost
            self.n_factorizations += 1
            return x
        raise NotPositiveDefiniteError("J^T J + shift I is not positive definite")

    def _pcg(self, H, rhs):
        from scipy.sparse.linalg import LinearOperator, cg

        n = len(rhs)
        precondition = LinearOperator((n, n), matvec=lambda v: np.asarray(self.factor.solve(v)).reshape(-1))
        x0 = np.asarray(self.factor.solve(rhs)).reshape(-1)
        x, info = cg(H, rhs, x0=x0, rtol=self.pcg_rtol, atol=0.0, maxiter=self.pcg_maxiter, M=precondition)
        return x, info == 0 and bool(np.all(np.isfinite(x)))


def _rigid_align(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Best rotation + translation of ``X`` onto ``Y`` (Kabsch, no reflection)."""
    cx, cy = X.mean(0), Y.mean(0)
    U, _, Wt = np.linalg.svd((X - cx).T @ (Y - cy))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Wt))])
    return (X - cx) @ (U @ D @ Wt) + cy


def reconstruct_least_squares(z, topo: Topology, *, like=None, V0=None, weights=None, bending_weight: float = 1e-3,
                              max_iter: int = 100, tol: float = 1e-10, seed_face=None, regularization: float = 1e-8,
                              align: bool = True, solver: str = "auto",
                              reuse_factorization: bool | None = None) -> ReconstructionResult:
    """Gauss-Newton reconstruction of positions whose NRIC best fit ``z`` in the weighted least-squares sense.

    Minimises ``0.5 ||r(X)||^2`` with ``r_e = w_e (lengths_e(X) - L_e)`` for every edge and
    ``r_{E+e} = sqrt(bending_weight) w_{E+e} wrap(dihedrals_e(X) - Theta_e)`` for interior edges.

    Parameters
    ----------
    z : (2 * n_edges,) float array or tensor
    topo : Topology
    like : (n_vertices, 3) float array or tensor, optional
        Reference mesh: source of the weights and the default start; the result is rigidly aligned to it.
    V0 : (n_vertices, 3) float array or tensor, optional
        Start (default ``like``, else the frames reconstruction of ``z``). Its rigid motion is kept.
    weights : (2 * n_edges,) float array, optional
        Residual weights ``w`` (default :func:`reconstruction_weights` of ``like``, else of ``V0``, else of
        ``z``'s own lengths).
    bending_weight : float
        ``eta_b`` multiplying the squared dihedral residuals.
    max_iter : int
    tol : float
        Stop when the step's largest coordinate is below ``tol`` times the bounding-box diagonal, or when the
        energy decrease is below ``tol`` times the energy.
    seed_face : int or sequence of int, optional
        Seeds of the frames reconstruction used as the default start.
    regularization : float
        Shift of ``J^T J``, relative to its mean diagonal, that fixes the rigid motion.
    align : bool
        Rigidly align the result to ``like`` when ``like`` is given (each connected component separately).
    solver : {"auto", "cvxopt", "cholespy", "superlu"}
        Backend of :class:`nric.linalg.SPDSolver` ("auto": the fastest installed; "superlu" is SciPy's and
        always there). The fill-reducing ordering (nested dissection when pymetis is installed) and the
        backend's symbolic analysis are computed once and reused across iterations.
    reuse_factorization : bool or None
        Solve later Gauss-Newton systems by conjugate gradients preconditioned with the last factorisation,
        refactorising only when that stalls (much faster on large meshes). ``None`` (default) does so only when
        a factorisation costs more than 30 solves; ``False`` factorises every step.

    Returns
    -------
    ReconstructionResult
        ``success=False`` (with a :class:`~nric.errors.ConvergenceWarning`) when no stopping criterion was met.
    """
    zt = _as_z_tensor(z, topo)
    if zt.ndim != 1:
        raise ValueError(f"z: the least-squares reconstruction takes a single z of shape ({2 * topo.n_edges},), "
                         f"got {tuple(zt.shape)}")
    if max_iter < 0:
        raise ValueError(f"max_iter: expected a non-negative integer, got {max_iter}")
    if bending_weight < 0:
        raise ValueError(f"bending_weight: expected a non-negative number, got {bending_weight}")
    target = zt.detach().cpu().to(torch.float64).numpy()
    like_np = None
    if like is not None:
        like_np = _as_positions(like, topo, "like").detach().cpu().to(torch.float64).numpy()
        if like_np.ndim != 2:
            raise ValueError(f"like: expected a single mesh (n_vertices, 3), got {like_np.shape}")
    if V0 is not None:
        X = _as_positions(V0, topo, "V0").detach().cpu().to(torch.float64).numpy().copy()
        if X.ndim != 2:
            raise ValueError(f"V0: expected a single mesh (n_vertices, 3), got {X.shape}")
    elif like_np is not None:
        X = like_np.copy()
    else:
        X = reconstruct_frames(zt.detach().cpu().to(torch.float64), topo, seed_face=seed_face).numpy().copy()
    if weights is None:
        weights = reconstruction_weights(like_np if like_np is not None else (X if V0 is not None else target), topo)
    else:
        weights = np.asarray(weights, np.float64)
        if weights.shape != (2 * topo.n_edges,):
            raise ValueError(f"weights: expected shape (2 * n_edges,) = ({2 * topo.n_edges},), got {weights.shape}")

    E = topo.n_edges
    ie = topo.interior_edges
    sqrt_eta = math.sqrt(bending_weight)
    scale_len = weights[:E]
    scale_ang = sqrt_eta * weights[E + ie] if sqrt_eta > 1e-12 else np.zeros(len(ie))
    n_res = E + (len(ie) if sqrt_eta > 1e-12 else 0)
    energy_floor = 0.5 * n_res * (64 * np.finfo(np.float64).eps) ** 2

    row_scale = np.zeros(2 * E)  # s: r = s * (z(X) - z), zero on boundary dihedrals (and all of them if eta_b = 0)
    row_scale[:E] = scale_len
    row_scale[E + ie] = scale_ang

    def residuals(Y):
        with torch.no_grad():
            diff = nric_map(torch.from_numpy(Y), topo).numpy() - target
        diff[E:] -= 2 * np.pi * np.ceil((diff[E:] - np.pi) / (2 * np.pi))  # dihedral differences in (-pi, pi]
        r = row_scale * diff
        e = 0.5 * float(r @ r)
        return r, (e if np.isfinite(e) else np.inf)

    def result(Y, success, message, k, e):
        if like_np is not None and align and np.all(np.isfinite(Y)):
            Y = Y.copy()
            for c in range(topo.n_components):  # loop over components: each has its own rigid motion
                m = topo.vertex_components == c
                Y[m] = _rigid_align(Y[m], like_np[m])
        if not success:
            warnings.warn(f"least-squares reconstruction: {message}", ConvergenceWarning, stacklevel=3)
        V_out = Y if not isinstance(z, torch.Tensor) else torch.as_tensor(Y, dtype=zt.dtype, device=zt.device)
        if k:
            message += f" ({k} iterations, {steps.n_factorizations} factorisations, {steps.n_pcg} PCG solves)"
        return ReconstructionResult(V=V_out, success=bool(success), message=message, n_iterations=k,
                                    residual=float(e), method="least_squares")

    r, energy = residuals(X)
    if not np.isfinite(energy):
        return result(X, False, "the start has a non-finite residual (degenerate faces)", 0, energy)
    if energy <= energy_floor:
        return result(X, True, "the start already fits z to rounding", 0, energy)
    diag = float(np.linalg.norm(X.max(0) - X.min(0)))
    steps = _StepSolver(solver, reuse_factorization)
    normal = None
    shift = None
    tau_prev = 1.0
    tau_min = 1e-6
    for k in range(1, max_iter + 1):  # loop over Gauss-Newton iterations
        J = nric_jacobian(X, topo)
        if normal is None:
            normal = _NormalEquations(J, topo)
        H = normal.assemble(J, scale_len, scale_ang, 0.0)
        if shift is None:
            shift = regularization * normal.mean_diagonal(H)
        grad = J.T @ (row_scale * r)
        try:
            step = -steps.solve(H, normal.diagonal, shift, grad).reshape(-1, 3)
        except NotPositiveDefiniteError:
            return result(X, False, f"J^T J not positive definite even with a shift at iteration {k}", k - 1, energy)
        step_norm = float(np.abs(step).max())
        if not np.isfinite(step_norm):
            return result(X, False, f"non-finite Gauss-Newton step at iteration {k}", k - 1, energy)
        if step_norm <= tol * diag:
            return result(X, True, f"converged: step {step_norm:.2e} <= tol * diagonal", k - 1, energy)
        # Backtracking: start from twice the last accepted step length but never beyond the full Gauss-Newton
        # step, halve until the energy decreases (NRIC.md 4.2 starts at up to 4x; on a zero-residual problem a
        # step of 2 reflects the error instead of reducing it, so it is not tried).
        tau = min(2.0 * tau_prev, 1.0)
        while True:
            trial = X + tau * step
            r_trial, e_trial = residuals(trial)
            if e_trial < energy or tau < tau_min:
                break
            tau *= 0.5
        if not e_trial < energy:
            converged = step_norm <= math.sqrt(tol) * diag
            msg = ("converged: no further decrease at rounding level" if converged else
                   f"line search failed at iteration {k} (step {step_norm:.2e}, energy {energy:.3e})")
            return result(X, converged, msg, k - 1, energy)
        X, r = trial, r_trial
        decrease, energy, tau_prev = energy - e_trial, e_trial, tau
        if energy <= energy_floor:
            return result(X, True, "converged: residual at rounding level", k, energy)
        if tau * step_norm <= tol * diag:
            return result(X, True, f"converged: step {tau * step_norm:.2e} <= tol * diagonal", k, energy)
        if decrease <= tol * energy:
            return result(X, True, "converged: energy stagnated", k, energy)
    return result(X, False, f"no convergence in {max_iter} iterations (energy {energy:.3e})", max_iter, energy)


# --------------------------------------------------------------------------- front door
def reconstruct(z, topo: Topology, method: str = "frames", *, like=None, seed_face=None, weights=None, V0=None,
                bending_weight: float = 1e-3, max_iter: int = 100, tol: float = 1e-10, seed_frame=None,
                seed_position=None, regularization: float = 1e-8, align: bool = True,
                solver: str = "auto", reuse_factorization: bool | None = None) -> ReconstructionResult:
    """Positions from NRIC.

    Parameters
    ----------
    z : (..., 2 * n_edges) float array or tensor
        NRIC ``[lengths, dihedrals]``. Batched ``z`` is accepted by ``"frames"`` only.
    topo : Topology
    method : {"frames", "least_squares"}
        ``"direct"`` and ``"lsq"`` / ``"gauss_newton"`` are accepted as aliases.
    like : (..., n_vertices, 3) float array or tensor, optional
        Reference mesh: rigid placement (frames: seed frame and position; least squares: alignment), weights
        and default start of the least squares.
    seed_face : int or sequence of int, optional
        Seed face per component of the frames reconstruction (also the least-squares default start).
    weights, V0, bending_weight, max_iter, tol, regularization, align, solver, reuse_factorization
        Least-squares settings, see :func:`reconstruct_least_squares`.
    seed_frame, seed_position
        Frames settings, see :func:`reconstruct_frames`.

    Returns
    -------
    ReconstructionResult
        ``V`` is numpy when ``z`` is numpy, else a tensor (differentiable for ``"frames"``).

    Raises
    ------
    ValueError
        Unknown method, wrong shapes, bad seed face.
    """
    key = _METHOD_ALIASES.get(str(method).lower()) if isinstance(method, str) else None
    if key is None:
        raise ValueError(f"method: expected one of {sorted(_METHOD_ALIASES)}, got {method!r}")
    if key == "least_squares":
        return reconstruct_least_squares(z, topo, like=like, V0=V0, weights=weights, bending_weight=bending_weight,
                                         max_iter=max_iter, tol=tol, seed_face=seed_face,
                                         regularization=regularization, align=align, solver=solver,
                                         reuse_factorization=reuse_factorization)
    zt = _as_z_tensor(z, topo)
    V = reconstruct_frames(zt, topo, seed_face=seed_face, seed_frame=seed_frame, seed_position=seed_position,
                           like=like)
    residual = _nric_residual_max(V, zt.to(V.dtype), topo)
    finite = bool(torch.isfinite(V).all())
    message = (f"frames reconstruction; max |z(V) - z| = {residual:.2e}" if finite else
               "frames reconstruction produced non-finite positions (invalid lengths?)")
    V_out = V if isinstance(z, torch.Tensor) else V.detach().cpu().numpy()
    return ReconstructionResult(V=V_out, success=finite, message=message, n_iterations=0, residual=residual,
                                method="frames")
