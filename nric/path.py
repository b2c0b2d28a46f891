"""Problems over sets of shapes: weighted pair energies, some shapes fixed, integrability on the free ones.

:class:`ShapeProblem` is the generic one: ``n_shapes`` shapes, of which ``free_shapes`` are unknowns (their
``free`` entries: in NRIC every length and the dihedral angle of every interior edge, since boundary-edge angles
carry no energy and no constraint), and an energy ``sum_p w_p W[z_{i_p}, z_{j_p}]`` over a list of pairs. Its
gradient gathers every pair's two gradients into its two shapes and its Hessian is block sparse over the
shapes, assembled on a pattern built once (:class:`ProblemStructure`, shared by problems of one pattern).
:class:`NRICShapeProblem` adds ``G(z_k) = 0`` for every free shape (block diagonal).

A path of ``n_steps = K`` segments is the chain ``z_0 .. z_K`` with ``z_0`` and ``z_K`` fixed, pairs
``(s, s + 1)`` and weight ``K``: ``E = K * sum_s W[z_s, z_{s+1}]`` (:class:`PathProblem`,
:class:`NRICPathProblem`), Hessian block tridiagonal. A mean of fixed shapes ``0 .. n - 1`` is the star of pairs
``(i, n, w_i)`` with the one free shape ``n``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from .linalg import PatternAssembler
from .topology import Topology

# Shape entries x pairs (or shapes) whose derivatives are evaluated in one batch (ShapeProblem._chunk): NRIC of the
# finger (2 x 6132 edges) in chunks of 4, of a 5k-vertex scan one at a time, of the 121-vertex plate all at once.
_CHUNK_ENTRIES = 50000

__all__ = ["ShapeProblem", "PathProblem", "NRICShapeProblem", "NRICPathProblem", "ProblemStructure",
           "free_indices", "path_shapes"]


def free_indices(topo: Topology, edges=None, lengths: bool = True) -> np.ndarray:
    """Indices into ``z`` of the entries a path optimises: lengths, then interior-edge dihedrals.

    ``edges`` (bool mask over edges, optional) restricts them to those edges; ``lengths=False`` leaves the
    lengths out (the isometric geodesic, over angles only).
    """
    free = np.ones(topo.n_edges, bool) if edges is None else np.asarray(edges, bool)
    interior = np.zeros(topo.n_edges, bool)
    interior[topo.interior_edges] = True
    parts = [np.flatnonzero(free)] if lengths else []
    parts.append(topo.n_edges + np.flatnonzero(free & interior))
    return np.concatenate(parts).astype(np.int64)


class ProblemStructure:
    """The sparsity structures of a shape problem, built once and shared by every problem of one pattern.

    A problem is one *pattern* when its shapes, pairs, free shapes, free entries, energy terms and constraints
    are the same (a :class:`nric.space.ShapeSpace` keys them so): the Hessian's scatter map, the constraint
    Jacobian's and the constraint Hessian's CSR structures do not depend on the values. Builds are idempotent,
    so two threads racing for one field both get equal structures.
    """

    def __init__(self):
        self.hessian = None
        self.jacobian = None
        self.constraint_hessian = None


class ShapeProblem:
    """Weighted pair energy ``sum_p w_p W[y_{i_p}, y_{j_p}]`` over the free entries of the free shapes.

    The generic problem every shape-space operation poses: ``n_shapes`` shapes (flat vectors ``y`` of length
    ``shape_size``: NRIC vectors, or flattened positions), some fixed and some free, and a list of *pairs*
    ``(i, j)`` with weights, each contributing ``w W[y_i, y_j]`` (``y_i`` is the undeformed argument). The
    unknowns ``x`` are the ``free`` entries of every free shape, shape after shape; the other entries of a free
    shape stay at their value in ``shapes``. A path is the chain ``(s, s + 1)`` with ends fixed and weight
    ``K`` (:class:`PathProblem`); a mean is a star ``(i, m, w_i)`` from fixed inputs to one free shape.

    The gradient gathers each pair's two gradients into its two shapes; the Hessian is block sparse over the
    shapes (diagonal blocks from ``ref_ref`` and ``def_def``, off-diagonal ones from ``ref_def`` of the pairs
    whose both shapes are free), assembled on a pattern built once (:class:`ProblemStructure`).

    Parameters
    ----------
    energy : ShellEnergy-like
        Batched ``value(y_ref, y_def, check=False)`` and ``derivatives(y_ref, y_def, order, check=False)``
        whose Hessian blocks live in the flat ``shape_size`` index space.
    shapes : (n_shapes, shape_size) array
        Values of the fixed shapes, and of the entries of free shapes that are not unknowns.
    free_shapes : (n_free_shapes,) increasing int array
        The shapes that are unknowns (the others are fixed).
    pairs : (n_pairs, 2) int array
        ``(i, j)`` of every energy term ``W[y_i, y_j]``.
    weights : float or (n_pairs,) array
        ``w_p``. One weight for all pairs is applied after the sum (so a path's energy is ``K * sum_s W``
        bit for bit, as written).
    free : (n_free,) increasing int array
        Entries of a shape that are unknowns.
    native : callable, optional
        Turns a stack of flat shapes into what ``energy`` takes.
    structure : ProblemStructure, optional
        Shared structures of problems of the same pattern (default: this problem's own).
    """

    m = 0

    def __init__(self, energy, shapes, free_shapes, pairs, weights, free, native=None, structure=None):
        self.energy = energy
        shapes = np.asarray(shapes, np.float64)
        if shapes.ndim != 2:
            raise ValueError(f"shapes: expected an array (n_shapes, shape_size), got shape {shapes.shape}")
        self.n_shapes, self.shape_size = size = shapes.shape
        size = self.shape_size
        self.free_shapes = np.asarray(free_shapes, np.int64).reshape(-1)
        if np.any(np.diff(self.free_shapes) <= 0) or (len(self.free_shapes) and (
                self.free_shapes[0] < 0 or self.free_shapes[-1] >= self.n_shapes)):
            raise ValueError(f"free_shapes must be strictly increasing shape indices, got {self.free_shapes}")
        self.pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        if len(self.pairs) and (self.pairs.min() < 0 or self.pairs.max() >= self.n_shapes):
            raise ValueError(f"pairs: shape indices must lie in [0, {self.n_shapes})")
        w = np.asarray(weights, np.float64)
        if w.ndim == 0 or (len(w) and np.all(w == w[0])):
            # One weight: applied once to the sum, as the path energy K * sum_s W has always been computed.
            self.scale, self.pair_weights = float(w.reshape(-1)[0]) if w.size else 1.0, None
        else:
            if w.shape != (len(self.pairs),):
                raise ValueError(f"weights: expected a number or shape ({len(self.pairs)},), got {w.shape}")
            self.scale, self.pair_weights = 1.0, w
        self.free = np.asarray(free, np.int64)
        if np.any(np.diff(self.free) <= 0):
            raise ValueError("free must be strictly increasing")
        self.n_free = len(self.free)
        self._pos = np.full(size, -1, np.int64)
        self._pos[self.free] = np.arange(self.n_free)
        self._slot = np.full(self.n_shapes, -1, np.int64)  # position of a shape among the free shapes
        self._slot[self.free_shapes] = np.arange(len(self.free_shapes))
        self._base = torch.from_numpy(shapes.copy())
        self._free_t = torch.from_numpy(self.free)
        nb = len(self.free_shapes)
        contiguous = nb and self.free_shapes[-1] - self.free_shapes[0] == nb - 1
        # A contiguous run (a path's inner shapes) is a slice: a view, as the path problem always took it.
        self._free_sel = slice(int(self.free_shapes[0]), int(self.free_shapes[-1]) + 1) if contiguous else \
            torch.from_numpy(self.free_shapes)
        self._i = torch.from_numpy(self.pairs[:, 0].copy())
        self._j = torch.from_numpy(self.pairs[:, 1].copy())
        chain = len(self.pairs) == self.n_shapes - 1 and np.array_equal(self.pairs[:, 0], np.arange(len(self.pairs))) \
            and np.array_equal(self.pairs[:, 1], np.arange(1, self.n_shapes))
        self._chain = bool(chain)
        self._native = native if native is not None else (lambda Y: Y)
        self.n = nb * self.n_free
        self.structure = structure if structure is not None else ProblemStructure()

    # ------------------------------------------------------------------ conversions
    def shapes(self, x) -> torch.Tensor:
        """``(n_shapes, shape_size)`` tensor of all shapes for unknowns ``x``."""
        Z = self._base.clone()
        nb = len(self.free_shapes)
        if nb:
            X = torch.as_tensor(np.asarray(x, np.float64)).reshape(nb, self.n_free)
            if isinstance(self._free_sel, slice):
                Z[self._free_sel, self._free_t] = X
            else:
                Z[self._free_sel[:, None], self._free_t[None, :]] = X
        return Z

    def x_from_shapes(self, Z) -> np.ndarray:
        """Unknowns of the shapes given as ``(n_shapes, size)`` (all) or ``(n_free_shapes, size)`` (free ones)."""
        Z = np.asarray(Z, np.float64).reshape(-1, self.shape_size)
        nb = len(self.free_shapes)
        inner = Z[self.free_shapes] if len(Z) == self.n_shapes else Z
        if inner.shape != (nb, self.shape_size):
            raise ValueError(f"shapes: expected {self.n_shapes} or {nb} shapes of size {self.shape_size}, "
                             f"got {Z.shape}")
        return inner[:, self.free].reshape(-1).copy()

    def _pair_arguments(self, Y):
        if self._chain:  # views, as the path problem always took them
            return Y[:-1], Y[1:]
        return Y[self._i], Y[self._j]

    # ------------------------------------------------------------------ objective
    def pair_energies(self, x) -> np.ndarray:
        """``W[y_i, y_j]`` of every pair (without the weights)."""
        Y = self._native(self.shapes(x))
        with torch.no_grad():
            return self.energy.value(*self._pair_arguments(Y), check=False).numpy()

    def _weighted_sum(self, values) -> float:
        if self.pair_weights is None:
            return float(self.scale * values.sum())
        return float((torch.from_numpy(self.pair_weights) * values).sum())

    def objective(self, x, order: int = 0):
        Z = self.shapes(x)
        Y = self._native(Z)
        with torch.no_grad():
            if order == 0:
                w = self.energy.value(*self._pair_arguments(Y), check=False)
                f = self._weighted_sum(w)
                return f if np.isfinite(f) else np.inf
            d = self._chunked_derivatives(*self._pair_arguments(Y), order)
        f = self._weighted_sum(d.value)
        if not np.isfinite(f):
            f = np.inf
        n_pairs = len(self.pairs)
        grad_ref, grad_def = d.grad_ref.reshape(n_pairs, -1), d.grad_def.reshape(n_pairs, -1)
        if self.pair_weights is not None:
            w = torch.from_numpy(self.pair_weights)[:, None]
            grad_ref, grad_def = w * grad_ref, w * grad_def
        G = torch.zeros_like(Z)
        if self._chain:
            G[:-1] += grad_ref
            G[1:] += grad_def
        else:
            G.index_add_(0, self._i, grad_ref)
            G.index_add_(0, self._j, grad_def)
        g = (self.scale * G[self._free_sel, self._free_t] if isinstance(self._free_sel, slice) else
             self.scale * G[self._free_sel][:, self._free_t]).reshape(-1).numpy().copy()
        if order == 1:
            return f, g
        return f, g, self._assemble_hessian(d.hessian)

    def _chunk(self) -> int:
        """Pairs or shapes evaluated together: all on small meshes, fewer on large ones, so that the
        temporaries of the closed-form derivatives stay bounded (finger K = 32: the constraint Hessian's 0.6 GB
        at once, 0.1 GB in chunks of four)."""
        return max(1, _CHUNK_ENTRIES // max(self.shape_size, 1))

    def _chunked_derivatives(self, z_ref, z_def, order):
        """``energy.derivatives`` over the pairs in chunks (:meth:`_chunk`), the results joined."""
        n, step = z_ref.shape[0], self._chunk()
        if n <= step:
            return self.energy.derivatives(z_ref, z_def, order=order, check=False)
        parts = [self.energy.derivatives(z_ref[a:a + step], z_def[a:a + step], order=order, check=False)
                 for a in range(0, n, step)]  # loop over chunks of pairs (time), not over mesh elements
        hessian = None
        if order == 2:
            hessian = {key: (*parts[0].hessian[key][:2], torch.cat([q.hessian[key][2] for q in parts]))
                       for key in parts[0].hessian}
        return type(parts[0])(value=torch.cat([q.value for q in parts]),
                              grad_ref=torch.cat([q.grad_ref for q in parts]),
                              grad_def=torch.cat([q.grad_def for q in parts]), hessian=hessian)

    def _assemble_hessian(self, blocks) -> sp.csr_matrix:
        if self.structure.hessian is None:
            self.structure.hessian = self._build_hessian_pattern(blocks)
        assembly, picks = self.structure.hessian
        assembler = assembly.assembler
        # One block's contributions at a time into the entries (not all of them joined first: on the finger at
        # K = 32 that was three or four copies of 13M contributions at once), summed in the same order.
        data = np.zeros(assembler.nnz)
        start = 0
        w = None if self.pair_weights is None else self.pair_weights[:, None]
        for key, mask, transpose_too in picks:
            v = blocks[key][2]
            v = v.numpy() if isinstance(v, torch.Tensor) else np.asarray(v)
            v = v.reshape(len(self.pairs), -1)
            v = self.scale * (v if w is None else w * v)[mask]
            for _ in range(2 if transpose_too else 1):
                assembler.add_values(data, v, start)
                start += len(v)
        return assembler.csr(data)

    def hessian_structure(self):
        """The Hessian's assembly, built now from the energy's block patterns (without evaluating it)."""
        if self.structure.hessian is None:
            from .energies.shell import HESSIAN_BLOCKS

            blocks = {key: (*self.energy.hessian_pattern(key), None) for key in HESSIAN_BLOCKS}
            self.structure.hessian = self._build_hessian_pattern(blocks)
        return self.structure.hessian

    def hessian_pattern(self) -> sp.csr_matrix:
        """The Hessian's structure as a CSR matrix of zeros."""
        assembler, _ = self.hessian_structure()
        return assembler.assembler.csr(np.zeros(assembler.assembler.nnz))

    def _build_hessian_pattern(self, blocks):
        """COO coordinates of every block contribution, once; ``picks`` select the values that land inside.

        The contributions are every pair's copy of one local pattern per block kind, shifted to the pair's
        shapes, so the CSR structure and the position of each contribution in it are made from the local
        patterns (sorted once, one pair's size) and block offsets: no sort of all contributions (finger K = 32:
        4.2 -> 0.6 s). The structure and the positions are those of sorting them all (tests/test_space.py)."""
        nf, pos, slot = self.n_free, self._pos, self._slot
        first, second = self.pairs[:, 0], self.pairs[:, 1]
        shapes_of = {"ref_ref": (first, first), "def_def": (second, second), "ref_def": (first, second)}
        picks, kinds = [], []  # kinds: (row shapes, column shapes, local rows, local columns) per pair
        for key in ("ref_ref", "def_def", "ref_def"):
            if key not in blocks:
                continue
            r_loc, c_loc, _ = blocks[key]
            sa, sb = slot[shapes_of[key][0]], slot[shapes_of[key][1]]
            pr, pc = pos[np.asarray(r_loc)], pos[np.asarray(c_loc)]
            pair_ok, entry_ok = (sa >= 0) & (sb >= 0), (pr >= 0) & (pc >= 0)
            kinds.append((sa[pair_ok], sb[pair_ok], pr[entry_ok], pc[entry_ok]))
            if key == "ref_def":  # and its transpose, the lower block
                kinds.append((sb[pair_ok], sa[pair_ok], pc[entry_ok], pr[entry_ok]))
            picks.append((key, pair_ok[:, None] & entry_ok[None, :], key == "ref_def"))
        # The diagonal stays in the pattern so that shifts never change the structure.
        n_shapes_free = self.n // nf if nf else 0
        every = np.arange(n_shapes_free, dtype=np.int64)
        kinds.append((every, every, np.arange(nf, dtype=np.int64), np.arange(nf, dtype=np.int64)))
        return _HessianAssembly(_block_pattern_assembler(kinds, nf, self.n)), picks


def _block_pattern_assembler(kinds, nf, n):
    """The :class:`PatternAssembler` of the contributions ``kinds``, each ``(a, b, rows, cols)``: block
    ``(a[p], b[p])`` (of ``nf x nf`` blocks) receives ``(rows, cols)`` for every ``p``, in that order (kinds after
    one another, pairs after one another) -- as if all were given to ``PatternAssembler`` as coordinates."""
    local = []  # per kind: its sorted local keys and each contribution's index among them
    for _, _, rows, cols in kinds:
        keys, inverse = np.unique(rows * nf + cols, return_inverse=True)
        local.append((keys, inverse.reshape(-1)))
    # The kinds that meet in each block; blocks meeting the same kinds share one union pattern.
    blocks = {}
    for t, (a, b, _, _) in enumerate(kinds):
        for block in zip(a.tolist(), b.tolist()):  # loop over pairs (time): a few per shape
            blocks.setdefault(block, set()).add(t)
    blocks = {block: frozenset(members) for block, members in blocks.items()}
    unions = {}
    for members in set(blocks.values()):
        keys = np.unique(np.concatenate([local[t][0] for t in members]))
        row_counts = np.bincount(keys // nf, minlength=nf)
        in_row = np.arange(len(keys)) - np.repeat(np.cumsum(row_counts) - row_counts, row_counts)
        where = {t: in_row[np.searchsorted(keys, local[t][0])] for t in members}
        unions[members] = (keys, row_counts, in_row, where)
    order = sorted(blocks)  # by block row, then block column: CSR order
    block_id = {block: i for i, block in enumerate(order)}
    n_rows = n // nf if nf else 0
    counts = np.zeros((n_rows, nf), np.int64)
    for a, b in order:
        counts[a] += unions[blocks[(a, b)]][1]
    indptr = np.concatenate([[0], np.cumsum(counts.reshape(-1))])
    offsets = np.empty((len(order), nf), np.int64)  # where each block's part of its rows starts
    filled = indptr[:-1].reshape(n_rows, nf).copy()
    nnz = int(indptr[-1])
    indices = np.empty(nnz, np.int64)
    for i, (a, b) in enumerate(order):  # loop over blocks (a few per shape)
        keys, row_counts, in_row, _ = unions[blocks[(a, b)]]
        offsets[i] = filled[a]
        indices[offsets[i][keys // nf] + in_row] = b * nf + keys % nf
        filled[a] += row_counts
    slots = []
    for t, (a, b, rows, _) in enumerate(kinds):
        if not len(a):  # no pair of this kind has both shapes free
            continue
        ids = np.fromiter((block_id[block] for block in zip(a.tolist(), b.tolist())), np.int64, len(a))
        # A kind's blocks can belong to different unions (a path's first and last shapes): a union, its positions
        members = [blocks[order[i]] for i in ids]
        q_of = {m: unions[m][3][t][local[t][1]] for m in set(members)}
        slots.append((offsets[ids][:, rows] + np.stack([q_of[m] for m in members])).reshape(-1))
    slot = np.concatenate(slots) if slots else np.zeros(0, np.int64)
    return PatternAssembler.from_structure(indptr, indices, slot, (n, n))


class PathProblem(ShapeProblem):
    """Path energy ``K sum_s W[y_s, y_{s+1}]`` over the free entries of the inner shapes (no constraints).

    The chain ``0 .. K`` of :class:`ShapeProblem` with both ends fixed and weight ``K`` on every segment.

    Parameters
    ----------
    energy : ShellEnergy-like
    y_start, y_end : (shape_size,) arrays
    n_steps : int
        ``K >= 1``.
    free : (n_free,) increasing int array
        Entries of a shape that the path optimises; the others stay at their value in ``y_fixed``.
    y_fixed : (shape_size,) array, optional
        Values of the non-free entries in the inner shapes (default 0).
    structure : ProblemStructure, optional
    """

    def __init__(self, energy, y_start, y_end, n_steps: int, free, y_fixed=None, native=None, structure=None):
        if int(n_steps) != n_steps or n_steps < 1:
            raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
        K = int(n_steps)
        shapes = path_shapes(y_start, y_end, K, y_fixed)
        segments = np.stack([np.arange(K), np.arange(1, K + 1)], axis=1)
        super().__init__(energy, shapes, np.arange(1, K), segments, float(K), free, native=native,
                         structure=structure)
        self.K = K

    def path(self, x) -> torch.Tensor:
        """``(K + 1, shape_size)`` tensor of all shapes for unknowns ``x``."""
        return self.shapes(x)

    def x_from_path(self, Z) -> np.ndarray:
        """Unknowns of a path given as ``(K + 1, size)`` (all shapes) or ``(K - 1, size)`` (inner shapes)."""
        Z = np.asarray(Z, np.float64).reshape(-1, self.shape_size)
        if len(Z) not in (self.K + 1, self.K - 1):
            raise ValueError(f"path: expected {self.K + 1} or {self.K - 1} shapes of size {self.shape_size}, "
                             f"got {Z.shape}")
        return self.x_from_shapes(Z)

    def step_energies(self, x) -> np.ndarray:
        """``W[y_s, y_{s+1}]`` for every segment (without the factor K)."""
        return self.pair_energies(x)


class NRICShapeProblem(ShapeProblem):
    """A :class:`ShapeProblem` on NRIC vectors plus integrability ``G(z_k) = 0`` of every free shape.

    Parameters
    ----------
    topo : Topology
    energy : ShellEnergy
    shapes, free_shapes, pairs, weights : see :class:`ShapeProblem`
    constraints : Integrability or None
        ``None`` (or a mesh without interior vertices) gives an unconstrained problem.
    free : (n_free,) increasing int array, optional
        The entries of ``z`` that are unknowns (default :func:`free_indices` of the whole mesh); the others are
        held at their values in ``shapes``. The constraints passed should then be those of the vertices whose
        rings touch an unknown (the others hold by themselves); Jacobian and Hessian entries of held entries
        are dropped.
    structure : ProblemStructure, optional
    """

    # From an infeasible start (the linear blend) Newton's first step takes zero multipliers, so H_L is the
    # energy's Hessian. The least-squares multipliers fit the gradient there, and the constraint curvature they
    # weight made the first KKT matrix indefinite along the constraints: finger K = 4 took 8 iterations and 11
    # factorisations (3 failed, then a shift) instead of 6 and 6; plate at bending ratio 1e-9, 25 and 47
    # instead of 5 and 5. From a feasible start (a path of meshes, a converged path) least squares is right.
    start_multipliers = "auto"
    _fixed_name = "the fixed shapes"

    def __init__(self, topo: Topology, energy, shapes, free_shapes, pairs, weights, constraints=None, free=None,
                 structure=None):
        self.topo = topo
        free = free_indices(topo) if free is None else np.asarray(free, np.int64)
        super().__init__(energy, shapes, free_shapes, pairs, weights, free, structure=structure)
        self.constraints_op = constraints if (constraints is not None and constraints.n_constraints) else None
        nb = len(self.free_shapes)
        self.m = nb * self.constraints_op.n_constraints if self.constraints_op else 0
        # The length and angle of one edge in one shape are ordered together by the nested-dissection ordering
        # of the KKT factorisation (METIS on that quotient graph: a few times faster factorisations than
        # CHOLMOD's own ordering, at a fraction of the cost of METIS on every unknown).
        E = topo.n_edges
        edge_of = np.where(self.free < E, self.free, self.free - E)
        self.dof_groups = (np.arange(nb)[:, None] * E + edge_of[None, :]).reshape(-1)

    # ------------------------------------------------------------------ diagnosis
    def diagnose(self, x, collapse=1e-3) -> str | None:
        """What is wrong with the shapes ``x`` if the free ones degenerate, else None.

        A face of a free shape whose area fell below ``collapse`` times its smallest area in the fixed shapes
        (or whose triangle inequality fails) is collapsing: in the bending-dominated regime the optimiser lowers
        the bending energy, weighted by the areas of each pair's first shape, that way.
        """
        from .triangle import triangle_area

        Z = self.shapes(x)
        E = self.topo.n_edges
        fe = torch.from_numpy(np.array(self.topo.face_edges))
        lengths = Z[:, :E]
        with torch.no_grad():
            areas = triangle_area(lengths[:, fe[:, 0]], lengths[:, fe[:, 1]], lengths[:, fe[:, 2]])
        fixed = np.setdiff1d(np.arange(self.n_shapes), self.free_shapes)
        if len(fixed) == 0 or len(self.free_shapes) == 0:
            return None
        ends = areas[torch.from_numpy(fixed)].amin(0)
        ratio = torch.nan_to_num(areas[torch.from_numpy(self.free_shapes)] / ends, nan=0.0)
        if ratio.numel() == 0 or float(ratio.min()) > collapse:
            return None
        k, f = divmod(int(torch.argmin(ratio)), self.topo.n_faces)
        n_bad = int((ratio <= collapse).sum())
        return (f"the {self._kind} degenerates: {n_bad} faces of {self._free_name} have collapsed below {collapse:g} "
                f"of their area in {self._fixed_name} (worst: face {f} of shape {int(self.free_shapes[k])}, "
                f"{float(ratio[k, f]):.2g}); the bending energy dominates (lower the bending weight or ratio)")

    _kind = "problem"
    _free_name = "free shapes"

    # ------------------------------------------------------------------ constraints
    def _inner(self, x) -> torch.Tensor:
        return self.shapes(x)[self._free_sel]

    def constraints(self, x, order: int = 0):
        op = self.constraints_op
        Zi = self._inner(x)
        with torch.no_grad():
            c = op.values(Zi).reshape(-1).numpy().copy()
            if order == 0:
                return c
            jv = op.jacobian_values(Zi)
        jv = jv.numpy() if isinstance(jv, torch.Tensor) else np.asarray(jv)
        indptr, indices, shape, keep = self.jacobian_structure()
        values = jv[:, keep] if keep is not None else jv
        return c, sp.csr_matrix((values.reshape(-1).copy(), indices, indptr), shape=shape)

    def constraint_hessian(self, x, lam) -> sp.csr_matrix:
        op = self.constraints_op
        Zi = self._inner(x)
        lam_t = torch.as_tensor(np.asarray(lam, np.float64)).reshape(len(self.free_shapes), op.n_constraints)
        step = self._chunk()
        with torch.no_grad():
            if len(Zi) <= step:
                hv = op.hessian_contraction_values(Zi, lam_t)
            else:  # in chunks of shapes: see _chunk
                hv = torch.cat([op.hessian_contraction_values(Zi[a:a + step], lam_t[a:a + step])
                                for a in range(0, len(Zi), step)])
        hv = hv.numpy() if isinstance(hv, torch.Tensor) else np.asarray(hv)
        indptr, indices, shape, keep = self.constraint_hessian_structure()
        values = hv[:, keep] if keep is not None else hv
        return sp.csr_matrix((values.reshape(-1).copy(), indices, indptr), shape=shape)

    def jacobian_structure(self):
        """CSR ``(indptr, indices, shape, keep)`` of the constraint Jacobian (shared by the pattern)."""
        if self.structure.jacobian is None:
            op = self.constraints_op
            self.structure.jacobian = self._block_diagonal_structure(*op.jacobian_pattern, op.n_constraints,
                                                                     2 * self.topo.n_edges)
        return self.structure.jacobian

    def constraint_hessian_structure(self):
        """CSR ``(indptr, indices, shape, keep)`` of the constraint Hessian contraction."""
        if self.structure.constraint_hessian is None:
            op = self.constraints_op
            self.structure.constraint_hessian = self._block_diagonal_structure(
                *op.hessian_pattern, 2 * self.topo.n_edges, 2 * self.topo.n_edges, square=True)
        return self.structure.constraint_hessian

    def structure_matrices(self):
        """``(H, HC, J)`` with the structures of the objective Hessian, the constraint Hessian and the Jacobian
        and zero values (``HC``, ``J`` None without constraints): what a solver's symbolic analysis needs."""
        H = self.hessian_pattern()
        if not self.m:
            return H, None, None
        indptr, indices, shape, _ = self.jacobian_structure()
        J = sp.csr_matrix((np.zeros(len(indices)), indices, indptr), shape=shape)
        indptr, indices, shape, _ = self.constraint_hessian_structure()
        HC = sp.csr_matrix((np.zeros(len(indices)), indices, indptr), shape=shape)
        return H, HC, J

    def _block_diagonal_structure(self, rows, cols, n_rows_block, n_cols_block, square=False):
        """CSR structure of one block pattern per free shape (rows in CSR order, columns mapped to ``x``).

        ``self.free`` is increasing, so the column map keeps each row's columns sorted. Entries in held
        columns (and, for the square Hessian, rows) are dropped: ``keep`` selects the values that remain (None
        if all do).
        """
        rows = np.asarray(rows, np.int64)
        cols = np.asarray(cols, np.int64)
        pc = self._pos[cols]
        keep = pc >= 0
        if square:
            pr = self._pos[rows]
            keep &= pr >= 0
            rows_b, n_rows_b = pr[keep], self.n_free
        else:
            rows_b, n_rows_b = rows[keep], n_rows_block
        pc = pc[keep]
        nb = len(self.free_shapes)
        counts = np.bincount(rows_b, minlength=n_rows_b)
        # Values arrive per block in the op's CSR order of (row, col) in the full z space; after mapping rows
        # through pos (monotone) that order is still row-major sorted.
        indptr_block = np.concatenate([[0], np.cumsum(counts)])
        nnz = len(rows_b)
        n_cols = nb * self.n_free
        # int32 where it fits, as scipy stores it: the matrices of every iteration share these arrays
        index = np.int32 if max(nb * nnz, n_cols, nb * n_rows_b) < 2**31 else np.int64
        indptr = np.concatenate([indptr_block[:-1] + b * nnz for b in range(nb)] + [[nb * nnz]]).astype(index)
        indices = np.concatenate([pc + b * self.n_free for b in range(nb)] + [np.zeros(0, np.int64)]).astype(index)
        return indptr, indices, (nb * n_rows_b, n_cols), (None if keep.all() else np.flatnonzero(keep))


class NRICPathProblem(NRICShapeProblem):
    """NRIC path energy ``K sum_s W[z_s, z_{s+1}]`` plus integrability ``G(z_k) = 0`` of every inner shape.

    The chain ``0 .. K`` of :class:`NRICShapeProblem` with both ends fixed and weight ``K`` on every segment.

    Parameters
    ----------
    topo : Topology
    energy : ShellEnergy
    z_start, z_end : (2 * n_edges,) arrays
    n_steps : int
    constraints : Integrability or None
    free : (n_free,) increasing int array, optional
        See :class:`NRICShapeProblem`; the held entries take their values in ``z_held`` (default ``z_start``)
        in every inner shape.
    z_held : (2 * n_edges,) array, optional
    structure : ProblemStructure, optional
    """

    _kind = "path"
    _free_name = "inner shapes"
    _fixed_name = "the ends"

    def __init__(self, topo: Topology, energy, z_start, z_end, n_steps: int, constraints=None, free=None,
                 z_held=None, structure=None):
        if int(n_steps) != n_steps or n_steps < 1:
            raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
        K = int(n_steps)
        shapes = path_shapes(z_start, z_end, K, z_start if z_held is None else z_held)
        segments = np.stack([np.arange(K), np.arange(1, K + 1)], axis=1)
        super().__init__(topo, energy, shapes, np.arange(1, K), segments, float(K), constraints, free,
                         structure=structure)
        self.K = K

    path = PathProblem.path
    x_from_path = PathProblem.x_from_path
    step_energies = PathProblem.step_energies


def path_shapes(y_start, y_end, n_steps: int, y_held=None) -> np.ndarray:
    """``(K + 1, size)``: ``y_start``, ``K - 1`` copies of ``y_held`` (default 0), ``y_end``."""
    y_start = np.asarray(y_start, np.float64).reshape(-1)
    y_end = np.asarray(y_end, np.float64).reshape(-1)
    if y_end.shape != y_start.shape:
        raise ValueError(f"y_end: expected shape {y_start.shape}, got {y_end.shape}")
    shapes = np.zeros((int(n_steps) + 1, len(y_start)))
    if y_held is not None:
        shapes[1:-1] = np.asarray(y_held, np.float64).reshape(-1)
    shapes[0], shapes[-1] = y_start, y_end
    return shapes


class _HessianAssembly:
    """The path Hessian's PatternAssembler: the energy blocks' coordinates, then the diagonal as structural zeros
    (no values arrive for those: shifts never change the structure)."""

    def __init__(self, assembler: PatternAssembler):
        self.assembler = assembler
