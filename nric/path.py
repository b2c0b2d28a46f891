"""Discrete paths of shapes with fixed ends: the path energy and the constrained problem in NRIC.

A path of ``n_steps = K`` segments holds ``K + 1`` shapes ``z_0 .. z_K``; ``z_0`` and ``z_K`` are fixed and the
unknowns ``x`` are the *free* entries of the ``K - 1`` inner shapes: every length and the dihedral angle of every
interior edge (boundary-edge angles carry no energy and no constraint, so they would only add empty rows).

The path energy is ``E = K * sum_s W[z_s, z_{s+1}]``; its Hessian is block tridiagonal, assembled on a pattern
built once from the element patterns of the energy. The constraints are ``G(z_k) = 0`` for each inner shape,
block diagonal.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from .linalg import PatternAssembler
from .topology import Topology

__all__ = ["PathProblem", "NRICPathProblem", "free_indices"]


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


class PathProblem:
    """Path energy ``K sum_s W[y_s, y_{s+1}]`` over the free entries of the inner shapes (no constraints).

    Shapes are flat vectors ``y`` of length ``shape_size`` (NRIC vectors, or flattened vertex positions);
    ``native`` turns a stack of them into what ``energy`` takes, ``flat`` turns the energy's gradients back.

    Parameters
    ----------
    energy : ShellEnergy-like
        Batched ``value(y_ref, y_def, check=False)`` and ``derivatives(y_ref, y_def, order, check=False)``
        whose Hessian blocks live in the flat ``shape_size`` index space.
    y_start, y_end : (shape_size,) arrays
    n_steps : int
        ``K >= 1``.
    free : (n_free,) increasing int array
        Entries of a shape that the path optimises; the others stay at their value in ``y_fixed``.
    y_fixed : (shape_size,) array, optional
        Values of the non-free entries in the inner shapes (default 0).
    """

    m = 0

    def __init__(self, energy, y_start, y_end, n_steps: int, free, y_fixed=None, native=None):
        if int(n_steps) != n_steps or n_steps < 1:
            raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
        self.energy = energy
        self.K = int(n_steps)
        y_start = np.asarray(y_start, np.float64).reshape(-1)
        y_end = np.asarray(y_end, np.float64).reshape(-1)
        self.shape_size = size = len(y_start)
        if y_end.shape != (size,):
            raise ValueError(f"y_end: expected shape ({size},), got {y_end.shape}")
        self.free = np.asarray(free, np.int64)
        if np.any(np.diff(self.free) <= 0):
            raise ValueError("free must be strictly increasing")
        self.n_free = len(self.free)
        self._pos = np.full(size, -1, np.int64)
        self._pos[self.free] = np.arange(self.n_free)
        self._base = torch.zeros(self.K + 1, size, dtype=torch.float64)
        if y_fixed is not None:
            self._base[1:-1] = torch.as_tensor(np.asarray(y_fixed, np.float64).reshape(-1))
        self._base[0] = torch.from_numpy(y_start)
        self._base[-1] = torch.from_numpy(y_end)
        self._free_t = torch.from_numpy(self.free)
        self._native = native if native is not None else (lambda Y: Y)
        self.n = (self.K - 1) * self.n_free
        self._hess = None

    # ------------------------------------------------------------------ conversions
    def path(self, x) -> torch.Tensor:
        """``(K + 1, shape_size)`` tensor of all shapes for unknowns ``x``."""
        Z = self._base.clone()
        if self.K > 1:
            Z[1:-1, self._free_t] = torch.as_tensor(np.asarray(x, np.float64)).reshape(self.K - 1, self.n_free)
        return Z

    def x_from_path(self, Z) -> np.ndarray:
        """Unknowns of a path given as ``(K + 1, size)`` (all shapes) or ``(K - 1, size)`` (inner shapes)."""
        Z = np.asarray(Z, np.float64).reshape(-1, self.shape_size)
        inner = Z[1:-1] if len(Z) == self.K + 1 else Z
        if inner.shape != (self.K - 1, self.shape_size):
            raise ValueError(f"path: expected {self.K + 1} or {self.K - 1} shapes of size {self.shape_size}, "
                             f"got {Z.shape}")
        return inner[:, self.free].reshape(-1).copy()

    # ------------------------------------------------------------------ objective
    def step_energies(self, x) -> np.ndarray:
        """``W[y_s, y_{s+1}]`` for every segment (without the factor K)."""
        Y = self._native(self.path(x))
        with torch.no_grad():
            return self.energy.value(Y[:-1], Y[1:], check=False).numpy()

    def objective(self, x, order: int = 0):
        Z = self.path(x)
        Y = self._native(Z)
        K = self.K
        with torch.no_grad():
            if order == 0:
                w = self.energy.value(Y[:-1], Y[1:], check=False)
                f = float(K * w.sum())
                return f if np.isfinite(f) else np.inf
            d = self.energy.derivatives(Y[:-1], Y[1:], order=order, check=False)
        f = float(K * d.value.sum())
        if not np.isfinite(f):
            f = np.inf
        G = torch.zeros_like(Z)
        G[:-1] += d.grad_ref.reshape(K, -1)
        G[1:] += d.grad_def.reshape(K, -1)
        g = (K * G[1:-1, self._free_t]).reshape(-1).numpy().copy()
        if order == 1:
            return f, g
        return f, g, self._assemble_hessian(d.hessian)

    def _assemble_hessian(self, blocks) -> sp.csr_matrix:
        if self._hess is None:
            self._hess = self._build_hessian_pattern(blocks)
        assembler, picks = self._hess
        vals = []
        for key, mask, transpose_too in picks:
            v = blocks[key][2]
            v = (v.numpy() if isinstance(v, torch.Tensor) else np.asarray(v))[mask]
            vals.append(v)
            if transpose_too:
                vals.append(v)
        return assembler.assemble(self.K * np.concatenate(vals))

    def _build_hessian_pattern(self, blocks):
        """COO coordinates of every block contribution, once; ``picks`` select the values that land inside."""
        K, nf, pos = self.K, self.n_free, self._pos
        seg = np.arange(K)[:, None]
        rows_all, cols_all, picks = [], [], []
        # block key -> (shape of the row variable, shape of the column variable) for segment s
        shapes_of = {"ref_ref": (seg, seg), "def_def": (seg + 1, seg + 1), "ref_def": (seg, seg + 1)}
        for key in ("ref_ref", "def_def", "ref_def"):
            if key not in blocks:
                continue
            r_loc, c_loc, _ = blocks[key]
            sa, sb = shapes_of[key]
            pr, pc = pos[np.asarray(r_loc)][None, :], pos[np.asarray(c_loc)][None, :]
            ok = (sa >= 1) & (sa <= K - 1) & (sb >= 1) & (sb <= K - 1) & (pr >= 0) & (pc >= 0)
            gr = ((sa - 1) * nf + pr)[ok]
            gc = ((sb - 1) * nf + pc)[ok]
            rows_all.append(gr)
            cols_all.append(gc)
            if key == "ref_def":
                rows_all.append(gc)
                cols_all.append(gr)
            picks.append((key, ok, key == "ref_def"))
        rows = np.concatenate(rows_all) if rows_all else np.zeros(0, np.int64)
        cols = np.concatenate(cols_all) if cols_all else np.zeros(0, np.int64)
        # Keep the diagonal in the pattern so shifts never change the structure.
        diag = np.arange(self.n)
        assembler = PatternAssembler(np.concatenate([rows, diag]), np.concatenate([cols, diag]), (self.n, self.n))
        return _HessianAssembly(assembler, len(diag)), picks


class NRICPathProblem(PathProblem):
    """NRIC path energy plus integrability ``G(z_k) = 0`` of every inner shape.

    Parameters
    ----------
    topo : Topology
    energy : ShellEnergy
    z_start, z_end : (2 * n_edges,) arrays
    n_steps : int
    constraints : Integrability or None
        ``None`` (or a mesh without interior vertices) gives an unconstrained problem.
    free : (n_free,) increasing int array, optional
        The entries of ``z`` that are unknowns (:func:`free_indices`); the others are held at their values in
        ``z_held`` (default ``z_start``) in every inner shape. The constraints passed should then be those of
        the vertices whose rings touch an unknown (the others hold by themselves); Jacobian and Hessian entries
        of held entries are dropped.
    z_held : (2 * n_edges,) array, optional
    """

    # From an infeasible start (the linear blend) Newton's first step takes zero multipliers, so H_L is the
    # energy's Hessian. The least-squares multipliers fit the gradient there, and the constraint curvature they
    # weight made the first KKT matrix indefinite along the constraints: finger K = 4 took 8 iterations and 11
    # factorisations (3 failed, then a shift) instead of 6 and 6; plate at bending ratio 1e-9, 25 and 47
    # instead of 5 and 5. From a feasible start (a path of meshes, a converged path) least squares is right.
    start_multipliers = "auto"

    def __init__(self, topo: Topology, energy, z_start, z_end, n_steps: int, constraints=None, free=None,
                 z_held=None):
        self.topo = topo
        free = free_indices(topo) if free is None else np.asarray(free, np.int64)
        held = z_start if z_held is None else z_held
        super().__init__(energy, z_start, z_end, n_steps, free, y_fixed=held)
        self.constraints_op = constraints if (constraints is not None and constraints.n_constraints) else None
        self.m = (self.K - 1) * self.constraints_op.n_constraints if self.constraints_op else 0
        # The length and angle of one edge in one shape are ordered together by the nested-dissection ordering
        # of the KKT factorisation (METIS on that quotient graph: a few times faster factorisations than
        # CHOLMOD's own ordering, at a fraction of the cost of METIS on every unknown).
        E = topo.n_edges
        edge_of = np.where(self.free < E, self.free, self.free - E)
        self.dof_groups = (np.arange(self.K - 1)[:, None] * E + edge_of[None, :]).reshape(-1)
        self._jac = None
        self._chess = None

    # ------------------------------------------------------------------ diagnosis
    def diagnose(self, x, collapse=1e-3) -> str | None:
        """What is wrong with the path ``x`` if its inner shapes degenerate, else None.

        A face of an inner shape whose area fell below ``collapse`` times the smaller of its areas in the two
        ends (or whose triangle inequality fails) is collapsing: in the bending-dominated regime the
        optimiser lowers the bending energy, weighted by the areas of each step's first shape, that way.
        """
        from .triangle import triangle_area

        Z = self.path(x)
        E = self.topo.n_edges
        fe = torch.from_numpy(np.array(self.topo.face_edges))
        lengths = Z[:, :E]
        with torch.no_grad():
            areas = triangle_area(lengths[:, fe[:, 0]], lengths[:, fe[:, 1]], lengths[:, fe[:, 2]])
        ends = torch.minimum(areas[0], areas[-1])
        ratio = torch.nan_to_num(areas[1:-1] / ends, nan=0.0)
        if ratio.numel() == 0 or float(ratio.min()) > collapse:
            return None
        k, f = divmod(int(torch.argmin(ratio)), self.topo.n_faces)
        n_bad = int((ratio <= collapse).sum())
        return (f"the path degenerates: {n_bad} faces of inner shapes have collapsed below {collapse:g} of their "
                f"area in the ends (worst: face {f} of shape {k + 1}, {float(ratio[k, f]):.2g}); the bending "
                "energy dominates (lower the bending weight or ratio)")

    # ------------------------------------------------------------------ constraints
    def _inner(self, x) -> torch.Tensor:
        return self.path(x)[1:-1]

    def constraints(self, x, order: int = 0):
        op = self.constraints_op
        Zi = self._inner(x)
        with torch.no_grad():
            c = op.values(Zi).reshape(-1).numpy().copy()
            if order == 0:
                return c
            jv = op.jacobian_values(Zi)
        jv = jv.numpy() if isinstance(jv, torch.Tensor) else np.asarray(jv)
        if self._jac is None:
            self._jac = self._block_diagonal_structure(*op.jacobian_pattern, op.n_constraints, 2 * self.topo.n_edges)
        indptr, indices, shape, keep = self._jac
        values = jv[:, keep] if keep is not None else jv
        return c, sp.csr_matrix((values.reshape(-1).copy(), indices, indptr), shape=shape)

    def constraint_hessian(self, x, lam) -> sp.csr_matrix:
        op = self.constraints_op
        Zi = self._inner(x)
        lam_t = torch.as_tensor(np.asarray(lam, np.float64)).reshape(self.K - 1, op.n_constraints)
        with torch.no_grad():
            hv = op.hessian_contraction_values(Zi, lam_t)
        hv = hv.numpy() if isinstance(hv, torch.Tensor) else np.asarray(hv)
        if self._chess is None:
            self._chess = self._block_diagonal_structure(*op.hessian_pattern, 2 * self.topo.n_edges,
                                                          2 * self.topo.n_edges, square=True)
        indptr, indices, shape, keep = self._chess
        values = hv[:, keep] if keep is not None else hv
        return sp.csr_matrix((values.reshape(-1).copy(), indices, indptr), shape=shape)

    def _block_diagonal_structure(self, rows, cols, n_rows_block, n_cols_block, square=False):
        """CSR structure of ``K - 1`` copies of one block pattern (rows in CSR order, columns mapped to ``x``).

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
        nb = self.K - 1
        counts = np.bincount(rows_b, minlength=n_rows_b)
        # Values arrive per block in the op's CSR order of (row, col) in the full z space; after mapping rows
        # through pos (monotone) that order is still row-major sorted.
        indptr_block = np.concatenate([[0], np.cumsum(counts)])
        nnz = len(rows_b)
        indptr = np.concatenate([indptr_block[:-1] + b * nnz for b in range(nb)] + [[nb * nnz]]).astype(np.int64)
        indices = np.concatenate([pc + b * self.n_free for b in range(nb)]).astype(np.int64)
        n_cols = nb * self.n_free
        return indptr, indices, (nb * n_rows_b, n_cols), (None if keep.all() else np.flatnonzero(keep))


class _HessianAssembly:
    """A PatternAssembler whose last ``n_diag`` coordinates are structural zeros on the diagonal."""

    def __init__(self, assembler: PatternAssembler, n_diag: int):
        self.assembler = assembler
        self.n_diag = n_diag

    def assemble(self, values) -> sp.csr_matrix:
        return self.assembler.assemble(np.concatenate([values, np.zeros(self.n_diag)]))
