"""PCG with a multigrid V-cycle in time for the KKT matrices of path problems (issue 17, item 2).

A path problem's KKT-Newton step factorises ``M = H_L + shift I + rho J^T J`` (:mod:`nric.optim.sqp`). Its
unknowns are ``K - 1`` blocks of one shape each (:class:`nric.path.NRICPathProblem`, shape-major), ``H_L`` is
block tridiagonal in time and ``J`` block diagonal. The whole-path Cholesky factor grows like ``(K - 1)^1.8``
(finger: 0.5 GB at K = 8, 2 GB at K = 16, about 7 GB at K = 32). :class:`TimeMultigridSolver` replaces it by
per-shape factors: ``solve(b)`` runs preconditioned CG on ``M``, with a symmetric V(1,1) cycle in time

* levels ``K -> ceil(K/4) -> ... -> 2`` on nested time grids (:data:`COARSENING`; none for ``K <= 4``, see
  :data:`NO_COARSE_LEVEL_UP_TO`; the coarse nodes are fine nodes
  ``round(j K / Kc)``, so every level stays block tridiagonal with blocks of the per-shape pattern);
* smoother: a forward block Gauss-Seidel sweep before the coarse correction, a backward one after (exact
  solves with the diagonal blocks, which carry ``rho J_k^T J_k`` exactly);
* the "KKT coarse" operator ``A_c = P^T H_L P + rho sum_j J_c,j^T J_c,j / N_j``: the multipliers are
  interpolated in time like the unknowns, so a coarse shape carries the hat-weighted average of its fine
  shapes' constraint rows with the lumped multiplier mass ``N_j``. The Galerkin ``P^T M P`` does not work
  here: ``rho J^T J`` asks a coarse correction to be tangent to the constraints of every fine shape in its
  support, and the iteration counts grow with K (finger, to 1e-8: 10 / 18 / 33 / 58 at K = 4 / 8 / 16 / 32,
  against 8 / 8 / 8 / 9 with this operator; /tmp/research17/REPORT.md).

The V-cycle is symmetric positive definite for any SPD coarse operators (and the symmetric GS smoother of an
SPD ``M``), so it is a valid CG preconditioner although ``A_c`` is not a Galerkin product. Memory: about
``2 K`` per-shape factors instead of the whole-path factor.

Indefiniteness (the inertia test of the direct solver): a fine diagonal block that fails to factorise proves
``M`` not positive definite (it is a principal submatrix) and raises :class:`nric.linalg.NotPositiveDefiniteError`
from :meth:`TimeMultigridSolver.factorize`, as a failed whole-path Cholesky does; ``M`` can be indefinite with
every block SPD, and CG's curvature test ``p^T M p <= 0`` then raises the same error from
:meth:`TimeMultigridFactor.solve` (:func:`nric.optim.kkt_newton` treats it like a failed factorisation). A
coarse block that fails proves nothing about ``M``: the cycle then stops one level above it (a weaker but still
SPD preconditioner).

All blocks of all levels share one fill-reducing ordering (METIS on the per-shape pattern, computed once per
solver) and one structure (:class:`nric.linalg.PatternFactors`); each block position keeps only its CHOLMOD
factor, whose symbolic analysis is done at its first factorisation and reused by every later Newton step
(cvxopt's CHOLMOD refactorises numerically into one factor object, so one analysis cannot be shared by factors
that must coexist).
"""

from __future__ import annotations

import sys
import weakref

import numpy as np
import scipy.sparse as sp

from .errors import NRICError, NRICInternalError
from .linalg import NotPositiveDefiniteError, PatternFactors, SPDSolver, csr_view, nested_dissection_order
from .memory import release_free_heap

__all__ = ["TimeMultigridSolver", "TimeMultigridFactor", "time_grids", "time_interpolation", "pcg"]

_SCATTER_CHUNK = 1 << 22  # entries of a matrix scattered into block data at a time (32 MB of values)
_FULL_ORDERING_SIZE = 20000  # as nric.optim.sqp: METIS on every unknown from this block size on, else on groups


# Segments of a level per segment of the next coarser one. 4, not 2: a coarse level costs a factorisation per
# shape at every Newton step, and halving made them 40 % of all (finger K = 32: 26 of 57). Measured against 2,
# same Newton steps and energies: PCG iterations 106 -> 122 (finger K = 32), 66 -> 82 (plate4SD K = 14), wall
# 136.7 -> 132.7 s / 13.7 -> 12.1 s, peak 3.55 -> 3.15 GB / 0.95 -> 0.91 GB; the 5186-vertex limb K = 8: 72 -> 64
# s, 2.58 -> 2.39 GB. 8 doubled the PCG iterations (plate4SD: 152). 3 lies between: 134.7 s / 3.33 GB, 13.9 s,
# 64.2 s / 2.51 GB on those three. The price, from the linear blend (not the default start from K = 8 on these
# meshes): the finger's early, loose steps take more Newton steps, K = 8 7 -> 10 (20.9 -> 28.7 s; by 3: 8, 21.7 s),
# K = 16 9 -> 10 (61.4 -> 73.4 s).
COARSENING = 4


# Paths of at most this many steps get no coarse level: its single shape costs a factor as large as a fine one
# (a quarter of the factor memory at K = 4: 0.64 GB on 40962 vertices) and a factorisation per Newton step, for a
# fifth fewer PCG iterations. Measured on the 5186-vertex limb K = 4, with / without: 18.4 / 18.2 s, PCG 76 / 98,
# 1.06 / 0.96 GB, energies equal to 1.5e-13.
NO_COARSE_LEVEL_UP_TO = 4


def time_grids(K: int, coarsening: int | None = None) -> list[int]:
    """The segments of every level of the V-cycle in time: ``[K, ceil(K/c), ..., 2]`` with ``c`` the
    ``coarsening`` (default :data:`COARSENING`; ``[K]`` for ``K <=`` :data:`NO_COARSE_LEVEL_UP_TO`)."""
    c = COARSENING if coarsening is None else int(coarsening)
    grids = [int(K)]
    if K <= NO_COARSE_LEVEL_UP_TO:
        return grids
    while grids[-1] > 2:
        grids.append(max(2, -(-grids[-1] // c)))
    return grids


def time_interpolation(K: int, Kc: int) -> np.ndarray:
    """``(K - 1, Kc - 1)`` linear interpolation in time from the inner nodes of a coarse grid of ``Kc``
    segments to the inner nodes of the fine grid of ``K``.

    The coarse nodes are the fine nodes ``round(j K / Kc)`` (nested grids; uniform hats when ``Kc`` divides
    ``K``), so each fine node lies between two consecutive coarse nodes and ``P^T A P`` of a block tridiagonal
    ``A`` is block tridiagonal again (the recursion of the V-cycle needs that)."""
    c = np.round(np.arange(Kc + 1) * K / Kc).astype(np.int64)
    if not np.all(np.diff(c) > 0):
        raise ValueError(f"time_interpolation: coarse grid of {Kc} segments is not nested in {K}")
    W = np.zeros((K - 1, Kc - 1))
    for j in range(Kc):  # loop over coarse segments (time), not over unknowns
        a, b = c[j], c[j + 1]
        k = np.arange(max(a, 1), min(b, K - 1) + 1)
        t = (k - a) / (b - a)
        if 1 <= j <= Kc - 1:
            W[k - 1, j - 1] = np.maximum(W[k - 1, j - 1], 1 - t)
        if j + 1 <= Kc - 1:
            W[k - 1, j] = np.maximum(W[k - 1, j], t)
    return W


class _Pattern:
    """The per-shape pattern that every block of every level is stored on: a symmetric CSR structure
    (``indptr``, ``indices``, sorted keys ``row * n + col``) with the permutation of its entries that
    transposes a block stored on it."""

    def __init__(self, keys: np.ndarray, n: int):
        self.n = n
        self.keys = keys
        rows, cols = np.divmod(keys, n)
        # int32 where it fits: scipy then keeps these arrays in every block's csr instead of a copy per block
        index = np.int32 if len(keys) < 2**31 - 1 else np.int64
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=n))]).astype(index)
        self.indices = cols.astype(index)
        self.nnz = len(keys)
        slot = np.searchsorted(keys, cols * n + rows)
        if not np.array_equal(keys[np.minimum(slot, self.nnz - 1)], cols * n + rows):
            raise ValueError("_Pattern: the block pattern must be symmetric")
        self.transpose = slot.astype(index)  # data[transpose] holds the transposed block
        self._diagonal_slots = None

    @property
    def diagonal_slots(self) -> np.ndarray:
        """Positions of the diagonal entries (every block pattern holds the identity)."""
        if self._diagonal_slots is None:
            self._diagonal_slots = self.slots(np.arange(self.n, dtype=np.int64) * (self.n + 1))
        return self._diagonal_slots

    def slots(self, keys: np.ndarray):
        """Positions of ``keys`` in the pattern, or None if one lies outside it."""
        slot = np.searchsorted(self.keys, keys)
        if np.any(slot >= self.nnz) or not np.array_equal(self.keys[np.minimum(slot, self.nnz - 1)], keys):
            return None
        return slot

    def csr(self, data: np.ndarray) -> sp.csr_matrix:
        """The block of ``data`` (a view where ``data`` is one: a row of the block data, see csr_view)."""
        return csr_view(data, self.indices, self.indptr, (self.n, self.n))

    def compact_csr(self, data: np.ndarray) -> sp.csr_matrix:
        """The block of ``data`` without its zeros, in arrays of its own (a product with it gives the same bits
        as with :meth:`csr`: only ``+ 0`` terms go)."""
        keep = np.flatnonzero(data)
        indptr = np.searchsorted(keep, self.indptr).astype(self.indptr.dtype)
        return sp.csr_matrix((data[keep], self.indices[keep], indptr), shape=(self.n, self.n))


def _local_keys(A: sp.spmatrix, nf: int, mf: int | None = None):
    """Entries of a block matrix (blocks ``mf x nf``, ``mf = nf`` by default): row block, column block, key of
    the position inside its block (``row * nf + col``) and value."""
    A = sp.coo_matrix(A)
    mf = nf if mf is None else mf
    r, c = A.row.astype(np.int64), A.col.astype(np.int64)
    br, lr = np.divmod(r, mf)
    bc, lc = np.divmod(c, nf)
    return br, bc, lr * nf + lc, A.data


class _Level:
    """One level of the hierarchy: ``nb`` diagonal blocks (factorised) and ``nb - 1`` upper off-diagonal
    blocks of a block tridiagonal SPD matrix, with block Gauss-Seidel sweeps."""

    def __init__(self, pattern, Ad, Ao, keep_diagonal=False):
        self.nb = len(Ad)
        self.factors = None  # set by the owner once made (the block data Ao can go first)
        # The coupling blocks hold a fraction of the shared pattern (plate4SD: 12 % on the fine level, 22 % on
        # the coarse ones; the pattern also carries the diagonal blocks' constraint terms), so they are kept
        # compact: the products that are a third of a cycle's work cost that fraction, and the block data on
        # the pattern (``Ao``) is freed once the hierarchy is built.
        self.upper = [pattern.compact_csr(Ao[k]) for k in range(self.nb - 1)]  # A_{k,k+1}
        self.lower = [u.T for u in self.upper]  # A_{k+1,k} (a csc view)
        # The diagonal blocks live in their factors; kept as matrices only on request (tests, matvec).
        self.diag = [pattern.csr(Ad[k]) for k in range(self.nb)] if keep_diagonal else None

    def matvec(self, X):
        """``A X`` (needs ``keep_diagonal``)."""
        return _block_rows_product(self, X, range(self.nb))

    def sweep(self, R, X, order, zero_start=False):
        """Block Gauss-Seidel for ``A X = R`` in place over ``X``, blocks in ``order``; ``zero_start``: ``X``
        is zero where not yet visited (the first forward sweep skips the products with those blocks)."""
        return _half_sweep(self, R, X, order, self.factors, zero_start=zero_start)


def _block_rows_product(level, X, rows):
    """Block rows ``rows`` (consecutive) of ``A X`` (``level`` keeps its diagonal blocks)."""
    Y = np.empty((len(rows), X.shape[1]))
    for i, k in enumerate(rows):
        y = level.diag[k] @ X[k]
        if k > 0:
            y += level.lower[k - 1] @ X[k - 1]
        if k < level.nb - 1:
            y += level.upper[k] @ X[k + 1]
        Y[i] = y
    return Y


def _half_sweep(level, R, X, blocks, factors, below=None, above=None, zero_start=False):
    """Block Gauss-Seidel over ``blocks`` (consecutive, in the order given) for ``A X = R`` in place over ``X``
    (:meth:`_Level.sweep`, or one process's half of it, see :class:`_BlockWorker`); ``below`` / ``above``: the value of the block just outside the range, on the side it names, as it was when
    the sweep began (the other process may be writing it). ``zero_start``: blocks not yet visited are zero."""
    first, last = min(blocks), max(blocks)
    for k in blocks:
        s = R[k].copy()
        if k > 0:
            left = below if (k == first and below is not None) else X[k - 1]
            s -= level.lower[k - 1] @ left
        if k < level.nb - 1 and not zero_start:
            right = above if (k == last and above is not None) else X[k + 1]
            s -= level.upper[k] @ right
        X[k] = factors[k].solve(s)
    return X


class _BlockWorker:
    """The fine level's blocks ``split ..`` in a forked process (issue 17, item 5: both cores): it factorises them
    and runs its part of every sweep, side by side with this process's blocks ``.. split``.

    The two halves of a sweep run at once, each a Gauss-Seidel sweep over its range with the other range's
    boundary block as it was when the sweep began (a hybrid Gauss-Seidel of two time windows). Forward then
    backward this is still the symmetric smoother of a symmetric V-cycle (each half's backward sweep is its
    forward one's adjoint, and ``D - A_interface`` is positive definite: it is similar to the principal
    submatrix of the two boundary blocks), so PCG keeps an SPD preconditioner; only one coupling in time is
    lagged, so the iteration counts stay near the serial sweep's (finger K = 8 / 16 / 32: 89 -> 93, 85 -> 85,
    122 -> 130).
    Red-black ordering would parallelise every coupling instead and cost a fifth to a third more iterations
    (finger K = 8 / 16: 89 -> 107, 85 -> 112).

    Forked after the fine blocks' data exists, the process reads it (and the coupling blocks, the factor
    pattern and its symbolic analyses, made here beforehand) from the inherited memory; the right-hand sides,
    the iterate and the two boundary blocks travel through one shared mapping, the commands through a pipe. It
    lives as long as the factor (:meth:`stop`)."""

    def __init__(self, level, split, factorize):
        import mmap
        import multiprocessing

        nb, nf = level.nb, level.upper[0].shape[0]
        self.level, self.split, self.nb = level, split, nb
        self._buffer = mmap.mmap(-1, (2 * nb + 2) * nf * 8)  # anonymous and shared with the fork
        arrays = np.frombuffer(self._buffer, np.float64).reshape(2 * nb + 2, nf)
        self.R, self.X, self.edge = arrays[:nb], arrays[nb: 2 * nb], arrays[2 * nb:]
        self._conn, child = multiprocessing.Pipe()
        self._process = multiprocessing.get_context("fork").Process(
            target=_BlockWorker._serve, args=(self, child, factorize), daemon=True)
        self._process.start()
        child.close()
        self._alive = True

    def _serve(self, conn, factorize):
        """The forked process: factorise the blocks ``split ..``, then sweep on command until told to stop."""
        torch = sys.modules.get("torch")
        if torch is not None:
            torch.set_num_threads(1)  # see nric.parallel
        try:
            factors = {k: factorize(k) for k in range(self.split, self.nb)}
        except NotPositiveDefiniteError as exc:
            conn.send(("not positive definite", str(exc)))
            return
        except BaseException as exc:  # reported to the parent, which raises
            conn.send(("error", repr(exc)))
            return
        conn.send(("factorised", len(factors)))
        mine = range(self.split, self.nb)
        while True:  # commands: one per sweep
            command = conn.recv()
            if command == "stop":
                return
            try:
                order = list(mine) if command[0] == "forward" else list(reversed(mine))
                _half_sweep(self.level, self.R, self.X, order, factors, below=self.edge[0],
                            zero_start=command[1])
                conn.send(("done", None))
            except BaseException as exc:
                conn.send(("error", repr(exc)))
                return

    def _reply(self, expected):
        try:
            kind, value = self._conn.recv()
        except (EOFError, OSError):
            kind, value = "error", "the block worker process ended"
        if kind == expected:
            return value
        self.stop()
        if kind == "not positive definite":
            raise NotPositiveDefiniteError(value)
        raise NRICInternalError(f"time multigrid block worker: {value}")

    def factorised(self) -> int:
        """Wait for the worker's factorisations: how many it made (raises NotPositiveDefiniteError as
        the factorisation of a fine block does here)."""
        return self._reply("factorised")

    def sweep(self, factors, R, X, forward: bool, zero_start: bool = False):
        """One sweep of the whole fine level (this process: blocks ``.. split``, the worker the rest) for
        ``A X = R``; ``R``, ``X`` the shared buffers (:attr:`R`, :attr:`X`), ``X`` updated in place."""
        h = self.split
        self.edge[0] = X[h - 1]  # what the worker's first block sees below it
        self.edge[1] = X[h]  # what this process's last block sees above it
        self._conn.send(("forward" if forward else "backward", zero_start))
        order = range(h) if forward else range(h - 1, -1, -1)
        _half_sweep(self.level, R, X, order, factors, above=self.edge[1], zero_start=zero_start)
        self._reply("done")
        return X

    def stop(self):
        if not self._alive:
            return
        self._alive = False
        try:
            self._conn.send("stop")
        except (BrokenPipeError, OSError):
            pass
        self._process.join(timeout=10)
        if self._process.is_alive():
            self._process.kill()
            self._process.join()
        self._conn.close()
        # The process object holds the factorisation closure (the block data), this the fine level: let both go
        # with the factor, not at the solver's next factorisation.
        self._process = self.level = self.R = self.X = self.edge = None


class TimeMultigridFactor:
    """``M^-1`` by PCG with the V-cycle in time (made by :meth:`TimeMultigridSolver.factorize`).

    ``tol``: relative residual ``|b - M x| / |b|`` at which :meth:`solve` stops (the caller sets it to what
    its outer iteration needs; :func:`nric.optim.sqp._solve_kkt` sets ``max(rtol / 10, 1e-12)``)."""

    def __init__(self, owner, levels, Ws, nf, tol, max_iter):
        self._owner, self.levels, self.Ws, self.nf = owner, levels, Ws, nf
        self.worker = None  # a _BlockWorker holding part of the fine level (set by the owner)
        self.tol, self.max_iter = tol, max_iter
        self.n_solves = 0
        self.n_iterations = 0  # PCG iterations over all solves with this factor
        self.n_unconverged = 0  # solves that reached max_iter (returned with the last iterate)

    # --------------------------------------------------------------------- preconditioner
    def _cycle(self, level, R):
        lev = self.levels[level]
        if lev.nb == 1:
            return lev.factors[0].solve(R[0])[None, :]
        worker = self.worker if level == 0 else None
        if worker is not None:
            worker.R[:] = R
            worker.X[:] = 0.0
            R, X = worker.R, worker.X
            worker.sweep(lev.factors, R, X, forward=True, zero_start=True)
        else:
            X = lev.sweep(R, np.zeros_like(R), range(lev.nb), zero_start=True)
        if level + 1 < len(self.levels):
            W = self.Ws[level]
            # After a forward sweep from zero, A_kk x_k = r_k - A_k,k-1 x_k-1 holds exactly, so the residual of
            # block k is -A_k,k+1 x_k+1 alone: one product per block instead of a whole matvec (finger K = 4:
            # the products took a third of the cycle). With the worker, its first block saw zero below it.
            residual = np.zeros_like(R)
            for k in range(lev.nb - 1):
                residual[k] = -(lev.upper[k] @ X[k + 1])
            if worker is not None:
                residual[worker.split] -= lev.lower[worker.split - 1] @ X[worker.split - 1]
            X += W @ self._cycle(level + 1, W.T @ residual)
        if worker is not None:
            return worker.sweep(lev.factors, R, X, forward=False).copy()
        return lev.sweep(R, X, range(lev.nb - 1, -1, -1))

    def precondition(self, r: np.ndarray) -> np.ndarray:
        """One V(1,1) cycle from zero: ``B r`` with ``B`` symmetric positive definite."""
        r = np.asarray(r, np.float64)
        return self._cycle(0, r.reshape(self.levels[0].nb, self.nf)).reshape(-1)

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """``M x`` from the fine level's blocks."""
        fine = self.levels[0]
        return fine.matvec(np.asarray(x, np.float64).reshape(fine.nb, self.nf)).reshape(-1)

    # --------------------------------------------------------------------- solve
    def solve(self, b: np.ndarray) -> np.ndarray:
        """``x`` with ``|b - M x| <= tol |b|``; :class:`NotPositiveDefiniteError` if CG meets ``p^T M p <= 0``."""
        b = np.asarray(b, np.float64)
        self.n_solves += 1
        x, iterations = pcg(self.matvec, b, self.precondition, self.tol, self.max_iter)
        self.n_iterations += abs(iterations)
        self._owner.n_krylov_iterations += abs(iterations)
        if iterations < 0:
            self.n_unconverged += 1
            self._owner.n_unconverged += 1
        return x


def pcg(M, b, precondition, tol, max_iter):
    """Preconditioned CG from zero for SPD ``M`` (a matrix, or a function giving ``M p``); ``(x, iterations)``,
    iterations negative if ``max_iter`` was reached before ``|r| <= tol |b|`` (the recursively updated residual).

    Raises :class:`NotPositiveDefiniteError` when a search direction has ``p^T M p <= 0``: that proves ``M``
    is not positive definite (the inertia test the direct solver's Cholesky gives for free)."""
    x = np.zeros_like(b)
    b_norm = float(np.linalg.norm(b))
    if b_norm == 0.0:
        return x, 0
    r = b.copy()
    z = precondition(r)
    rz = float(r @ z)
    p = z
    target = tol * b_norm
    for it in range(1, max_iter + 1):
        q = M(p) if callable(M) else M @ p
        curvature = float(p @ q)
        if not curvature > 0:  # also NaN
            raise NotPositiveDefiniteError(f"PCG: p^T M p = {curvature:.3e} <= 0 at iteration {it}: "
                                           "M is not positive definite")
        alpha = rz / curvature
        x += alpha * p
        r -= alpha * q
        if float(np.linalg.norm(r)) <= target:
            return x, it
        z = precondition(r)
        rz_new = float(r @ z)
        if not rz_new > 0:
            # B is SPD by construction (factorised SPD blocks); r^T B r <= 0 is rounding at a residual that no
            # further iteration can reduce: stop here.
            return x, it
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, -max_iter


class TimeMultigridSolver:
    """Factorisations of path KKT matrices by per-shape blocks and a V-cycle in time (see the module docstring).

    Used in place of an :class:`nric.linalg.SPDSolver` by :func:`nric.optim.kkt_newton` (``spd=...``): it
    has ``backend``, ``n_factorizations``, ``rho_ratio`` (the penalty kkt_newton uses with it),
    :meth:`factorize_parts` (what kkt_newton calls: ``M`` from ``H``, ``HC``, ``J``, ``rho``, ``shift`` without
    forming it), ``factorize(M, J, rho)`` (an assembled ``M``; the constraint Jacobian and penalty build the coarse
    operators) and :meth:`analyse_problem` (what :func:`nric.optim.sqp.analyse_kkt` calls: the block layout and
    the per-shape ordering, instead of the whole path's).

    Parameters
    ----------
    backend : SPD backend of the blocks (see :class:`nric.linalg.SPDSolver`).
    n_blocks, block_size, constraint_block : int, optional
        ``K - 1`` shapes of ``block_size`` unknowns and ``constraint_block`` constraints each; taken from the
        problem by :meth:`analyse_problem` when not given.
    tol : float
        Default relative residual of a solve (callers tighten or loosen it per factor, see
        :class:`TimeMultigridFactor`).
    max_iter : int
        PCG iterations per solve at most.
    """

    wants_constraints = True  # factorize(M, J, rho): kkt_newton passes the constraint data along
    # The penalty kkt_newton puts on J^T J (relative, see nric.optim.sqp.DEFAULT_RHO_RATIO), 100 times the direct
    # factor's: the Schur iteration's preconditioner ``rho I`` then leaves few slow multiplier directions (finger
    # K = 8: 2 instead of up to 17 MINRES iterations a step, each a PCG solve), while the blocks carry
    # ``rho J_k^T J_k`` exactly, so PCG does not slow down. Finger K = 8: 46.3 -> 24.9 s (one Newton step more,
    # 370 -> 136 V-cycles); 10x: 29.1 s, 1000x: 33.1 s (10 Newton steps). K = 16: 166 s before (and before the
    # compact coupling blocks), 68.4 s with both.
    rho_ratio = 1e6

    def __init__(self, backend: str = "auto", n_blocks=None, block_size=None, constraint_block=None,
                 tol: float = 1e-12, max_iter: int = 500):
        self.backend = SPDSolver(backend).backend
        self.layout = None if n_blocks is None else (int(n_blocks), int(block_size), int(constraint_block))
        self.tol, self.max_iter = float(tol), int(max_iter)
        self.ordering = None  # of one block (shared by every block of every level)
        self.groups = None
        self.n_factorizations = 0  # of whole KKT matrices (what kkt_newton's cap counts)
        self.n_block_factorizations = 0
        self.n_krylov_iterations = 0
        self.n_unconverged = 0
        self.levels_used = None  # time grids (segments) of the last factor's hierarchy
        self._pattern = None
        self._factors = None  # PatternFactors: (level, block) -> factor, one structure and ordering for all
        self._block_maps = {}  # per matrix name: where the entries of its last structure go (see _blocks)
        self._gram_slots = None  # where the entries of a block's J_k^T J_k go (see _add_gram)
        self._jacobian_csr = None  # the CSR structure of a Jacobian block (see _add_gram)
        self.keep_blocks = False  # keep the coarse levels' diagonal blocks as matrices too (tests; more memory)
        # Processes for the fine level: None asks nric.parallel (NRIC_NUM_THREADS, else the cores); 1 keeps it
        # in this process. workers_used: 2 once a factor had a _BlockWorker.
        self.workers, self.workers_used = None, 1
        self._worker = None
        self._jacobian_map = None  # the same for J (see _jacobian_blocks)

    @classmethod
    def for_problem(cls, problem, backend="auto", **options):
        """A solver with the block layout of ``problem`` (an :class:`nric.path.NRICPathProblem`)."""
        solver = cls(backend, **options)
        solver._layout_from(problem)
        return solver

    def _layout_from(self, problem):
        nb = len(problem.free_shapes)
        nf = int(problem.n_free)
        if nb < 1 or problem.n != nb * nf or problem.m % nb:
            raise NRICError("TimeMultigridSolver: the problem is not made of shape blocks (n = n_blocks * n_free, "
                            "m = n_blocks * constraints per shape)")
        self.layout = (nb, nf, problem.m // nb)
        groups = getattr(problem, "dof_groups", None)
        if groups is not None and nf < _FULL_ORDERING_SIZE:
            _, self.groups = np.unique(np.asarray(groups)[:nf], return_inverse=True)

    def analyse_problem(self, problem, H, HC, J):
        """Block layout from ``problem`` and the per-shape pattern and ordering from the structures of ``H``,
        ``HC``, ``J`` (values do not matter). Returns ``self``."""
        if self.layout is None:
            self._layout_from(problem)
        if self._pattern is not None:
            # Analysed already (kkt_newton asks again while ``ordering`` is None, i.e. without pymetis): keep
            # the block solvers and their symbolic analyses.
            return self
        P = _ones(H) + sp.identity(H.shape[0], format="csr")
        if HC is not None:
            P = P + _ones(HC)
        self._set_pattern(P, J)
        return self

    # ------------------------------------------------------------------ pattern and ordering
    def _set_pattern(self, M, J, old=None):
        """The union of ``M``'s block structures (both off-diagonal orientations), the identity, and the
        products of ``J``'s block patterns (the coarse penalties ``J_c^T J_c`` average every fine block's rows);
        with it the shared ordering, and fresh block solvers."""
        nb, nf, mb = self.layout
        # Every inner shape of a path has the same unknowns, energy terms and constraints, so the first two
        # block rows hold every block pattern (diagonal, upper and lower): reading only them keeps the set-up
        # from growing with K. A later matrix with an entry outside is analysed again (factorize, _blocks).
        M = sp.csr_matrix(M)[: nf * min(nb, 2)]
        br, bc, key, _ = _local_keys(M, nf)
        near = np.abs(bc - br) <= 1
        rows, cols = np.divmod(key[near], nf)
        keys = [rows * nf + cols, cols * nf + rows, np.arange(nf, dtype=np.int64) * (nf + 1)]
        if J is not None and J.shape[0]:
            jr, jc, jkey, _ = _local_keys(sp.csr_matrix(J)[: mb * min(nb, 2)], nf, mb)
            lr, lc = np.divmod(jkey, nf)
            ones = sp.csr_matrix((np.ones(len(lr)), (lr, lc)), shape=(mb, nf))
            ones.sum_duplicates()
            ones.data[:] = 1.0
            keys.append(_csr_keys((ones.T @ ones).tocsr()))
        if old is not None:
            keys.append(old.keys)
        self._pattern = _Pattern(_sorted_unique(np.concatenate(keys)), nf)
        ones_pattern = self._pattern.csr(np.ones(self._pattern.nnz))
        self.ordering = nested_dissection_order(ones_pattern, self.groups)
        self._factors = PatternFactors(self._pattern.indptr, self._pattern.indices, self.backend, self.ordering)

    def _blocks(self, M, name="M", subtract_from=None):
        """``(Ad, Ao)``: the diagonal and upper off-diagonal blocks of ``M`` (csr) as data on the block pattern,
        or None if ``M`` has entries outside it. ``name``: which matrix it is (its map is cached under it);
        ``subtract_from``: ``(Ad, Ao)`` of another matrix to subtract ``M``'s blocks from, in place (returned)."""
        nb, nf, _ = self.layout
        nnz = self._pattern.nnz
        cache = self._block_maps.get(name)
        if cache is not None and cache[0] is self._pattern and _same_array(cache[1], M.indptr) and \
                _same_array(cache[2], M.indices):
            far, target = cache[3:]  # the same structure as the last M (every Newton step, in practice)
        else:
            mapped = self._block_map(M)
            if mapped is None:
                return None
            far, target = mapped
            # The structure arrays themselves, not copies: path problems hand every iteration's matrices the
            # same (immutable) structure of their cache, so the check above is an identity test (limb K = 16:
            # 0.12 GB of copies less).
            self._block_maps[name] = (self._pattern, M.indptr, M.indices, far, target)
        if far is not None and np.any(M.data[far] != 0):
            raise NRICError("TimeMultigridSolver: the matrix is not block tridiagonal in time")
        if len(target) == 1:  # every block alike, block diagonal (see above)
            values, slots = M.data.reshape(nb, -1), target[0]
            Ad, Ao = subtract_from if subtract_from is not None else (np.zeros((nb, nnz)),
                                                                      np.zeros((max(nb - 1, 0), nnz)))
            for k in range(nb):  # loop over shapes (time): a block's temporaries at a time, not the path's
                if subtract_from is not None:
                    Ad[k, slots] -= values[k]
                else:
                    Ad[k, slots] = values[k]
            return Ad, Ao
        diagonal_entry, diagonal_slot, upper_entry, upper_slot = target
        subtract = subtract_from is not None
        Ad, Ao = subtract_from if subtract else (np.zeros((nb, nnz)), np.zeros((max(nb - 1, 0), nnz)))
        for out, entry, slot in ((Ad.reshape(-1), diagonal_entry, diagonal_slot), (Ao.reshape(-1), upper_entry,
                                                                                   upper_slot)):
            for a in range(0, len(entry), _SCATTER_CHUNK):  # chunks: a chunk's temporaries, not the matrix's
                values = M.data[entry[a:a + _SCATTER_CHUNK]]
                if subtract:
                    out[slot[a:a + _SCATTER_CHUNK]] -= values  # the positions of one matrix are distinct
                else:
                    out[slot[a:a + _SCATTER_CHUNK]] = values
        return Ad, Ao

    def _block_map(self, M):
        """``(far, target)``: where the entries of ``M`` (canonical csr) go in the block data, or None if one lies
        outside the block pattern. ``far``: entries beyond the block tridiagonal band (None: none), which must
        be zero. ``target``: ``(diagonal_entry, diagonal_slot, upper_entry, upper_slot)``, per kept entry of
        ``M.data`` its flat position in the diagonal blocks (block ``k`` at ``k * nnz``) or in the upper ones,
        the two apart so that the upper blocks can be freed without the diagonal ones (see :class:`_Level`);
        or ``(slot,)`` where ``M`` is block diagonal with every block stored alike (the constraint Hessian): one
        block's slots serve all (limb K = 16: 19M entries, 0.15 GB of map less). int32 where that fits: the
        map is kept for every later step. Made one block row at a time, so that its temporaries are a block
        row's (limb K = 16: 1.2 GB for the constraint Hessian in one go)."""
        nb, nf, _ = self.layout
        nnz = self._pattern.nnz
        index = np.int32 if max(len(M.data), nb * nnz) < 2**31 else np.int64
        parts, far, alike = [], [], True
        for k in range(nb):  # loop over block rows (time)
            start, end = M.indptr[k * nf], M.indptr[(k + 1) * nf]
            rows = np.repeat(np.arange(nf, dtype=np.int64), np.diff(M.indptr[k * nf:(k + 1) * nf + 1]))
            column_block, cols = np.divmod(M.indices[start:end].astype(np.int64), nf)
            d = column_block - k
            keep = (d == 0) | (d == 1)  # the lower blocks are the transposes of the upper ones
            far.append(start + np.flatnonzero(np.abs(d) > 1))
            slot = self._pattern.slots(rows[keep] * nf + cols[keep])
            if slot is None:
                return None
            entry, upper, slot = (start + np.flatnonzero(keep)).astype(index), d[keep] == 1, slot.astype(index)
            alike = alike and len(entry) == end - start and not upper.any() and (
                k == 0 or np.array_equal(slot, parts[0][1]))
            parts.append((entry, slot, upper, k * nnz))
        far = np.concatenate(far).astype(index)
        far = far if len(far) else None
        if alike and len(M.data) == nb * len(parts[0][1]):
            return far, (parts[0][1],)
        diagonal_entry = np.concatenate([e[~u] for e, _, u, _ in parts]).astype(index)
        diagonal_slot = np.concatenate([o + sl[~u] for _, sl, u, o in parts]).astype(index)
        upper_entry = np.concatenate([e[u] for e, _, u, _ in parts]).astype(index)
        upper_slot = np.concatenate([o + sl[u] for _, sl, u, o in parts]).astype(index)
        return far, (diagonal_entry, diagonal_slot, upper_entry, upper_slot)

    def _jacobian_blocks(self, J):
        """``(Jd, pattern)``: the shape blocks of the block diagonal ``J`` as data on their union pattern."""
        nb, nf, mb = self.layout
        J = _canonical(J)
        cache = self._jacobian_map
        if cache is not None and _same_array(cache[0], J.indptr) and _same_array(cache[1], J.indices):
            keep, flat, pattern, n_keys = cache[2:]
        else:
            br, bc, key, _ = _local_keys(J, nf, mb)
            keep = br == bc
            ukeys, slot = np.unique(key[keep], return_inverse=True)
            n_keys = len(ukeys)
            flat = br[keep] * n_keys + slot
            flat = flat.astype(np.int32 if nb * n_keys < 2**31 else np.int64)
            keep = None if keep.all() else keep
            pattern = np.divmod(ukeys, nf)
            self._jacobian_map = (J.indptr, J.indices, keep, flat, pattern, n_keys)  # references: see _blocks
        if keep is not None and np.any(J.data[~keep] != 0):
            raise NRICError("TimeMultigridSolver: the constraint Jacobian is not block diagonal in time")
        Jd = np.zeros((nb, n_keys))
        Jd.reshape(-1)[flat] = J.data if keep is None else J.data[keep]
        return Jd, pattern

    def _add_gram(self, target, scale, jdata, jpattern):
        """``target += scale * J_c^T J_c`` in place, ``target`` data on the block pattern, ``J_c`` one block given
        by its data on the Jacobian block pattern. No block-sized temporaries beyond the product itself (40962
        vertices: 0.35 GB a call as a zero-filled block and its scaled copy, with every factor of the step held)."""
        _, nf, mb = self.layout
        structure = self._jacobian_csr
        if structure is None or structure[0] is not jpattern:
            rows, cols = jpattern  # np.unique's keys row * nf + col: sorted, so already in CSR order
            index = np.int32 if nf < 2**31 else np.int64
            structure = (jpattern, np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=mb))]).astype(index),
                         cols.astype(index))
            self._jacobian_csr = structure
        Jc = sp.csr_matrix((jdata, structure[2], structure[1]), shape=(mb, nf))
        G = Jc.T @ Jc  # csc; J^T J is symmetric, so its arrays read as csr give the same matrix
        G = sp.csr_matrix((G.data, G.indices, G.indptr), shape=(nf, nf))
        if not G.has_sorted_indices:
            G.sort_indices()
        # Every block's product has the same structure but where a value cancels exactly (scipy drops those):
        # the positions are looked up once per structure (plate4SD K = 14: 0.8 s of searches in 16 s otherwise).
        cached = self._gram_slots
        if cached is not None and cached[0] is self._pattern and np.array_equal(cached[1], G.indptr) \
                and np.array_equal(cached[2], G.indices):
            slot = cached[3]
        else:
            slot = self._pattern.slots(_csr_keys(G))
            if slot is None:
                raise NRICError("TimeMultigridSolver: a coarse penalty falls outside the block pattern")
            self._gram_slots = (self._pattern, G.indptr.copy(), G.indices.copy(), slot)
        G.data *= scale
        for a in range(0, len(slot), _SCATTER_CHUNK):  # chunks: no block-sized gather of target
            target[slot[a:a + _SCATTER_CHUNK]] += G.data[a:a + _SCATTER_CHUNK]
        return target

    # ------------------------------------------------------------------ factorisation
    def factorize(self, M, J=None, rho: float = 0.0) -> TimeMultigridFactor:
        """Factor-like object for ``M = H_L + rho J^T J`` (block tridiagonal, ``J`` block diagonal).

        Raises :class:`NotPositiveDefiniteError` if a diagonal block of ``M`` is not positive definite."""
        if self.layout is None:
            raise NRICError("TimeMultigridSolver: no block layout (use for_problem or analyse_problem)")
        self.n_factorizations += 1
        M = _canonical(M)
        if not np.all(np.isfinite(M.data)):
            raise NotPositiveDefiniteError("matrix has non-finite entries")
        nb, nf, mb = self.layout
        if M.shape != (nb * nf, nb * nf):
            raise NRICError(f"TimeMultigridSolver: matrix of shape {M.shape}, expected {(nb * nf, nb * nf)}")
        has_J = J is not None and J.shape[0] > 0 and rho > 0
        if self._pattern is None:
            self._set_pattern(M, J if has_J else None)
        self.stop_worker()
        blocks = self._blocks(M)
        if blocks is None:  # a pattern wider than the analysed one: analyse again (not seen on path problems)
            self._set_pattern(M, J if has_J else None, old=self._pattern)
            blocks = self._blocks(M)
        Ad, Ao = blocks
        Jd, jpattern, Hd = None, None, None
        if nb > 1 and has_J:
            Jd, jpattern = self._jacobian_blocks(J)
            Hd = self._plus_penalty(Ad, Jd, jpattern, -rho)  # H_L's blocks (with the shift): rebuilt per level
        parts = [Ad, Ao, Hd]
        del Ad, Ao, Hd  # handed over (see _hierarchy)
        return self._hierarchy(parts, Jd, jpattern, rho)

    def factorize_parts(self, H, HC, J, rho: float, shift: float = 0.0) -> TimeMultigridFactor:
        """:meth:`factorize` of ``M = H - HC + rho J^T J + shift I`` from its parts (``HC``, ``J`` may be None):
        the blocks of ``H`` and ``HC`` are read into the block data directly and each shape's penalty
        ``J_k^T J_k`` is formed alone, so neither ``M`` nor ``J^T J`` of the whole path exists (nor the
        temporaries of their sums: finger K = 16 peak 2.20 -> 2.02 GB). What
        :func:`nric.optim.kkt_newton` calls."""
        if self.layout is None:
            raise NRICError("TimeMultigridSolver: no block layout (use for_problem or analyse_problem)")
        self.n_factorizations += 1
        nb, nf, mb = self.layout
        H = _canonical(H)
        HC = _canonical(HC) if HC is not None and HC.nnz else None
        for name, A in (("H", H), ("HC", HC)):
            if A is None:
                continue
            if A.shape != (nb * nf, nb * nf):
                raise NRICError(f"TimeMultigridSolver: {name} of shape {A.shape}, expected {(nb * nf, nb * nf)}")
            if not np.all(np.isfinite(A.data)):
                raise NotPositiveDefiniteError("matrix has non-finite entries")
        has_J = J is not None and J.shape[0] > 0 and rho > 0
        if has_J and not np.all(np.isfinite(sp.csr_matrix(J).data)):
            raise NotPositiveDefiniteError("matrix has non-finite entries")

        def union():
            P = _ones(H) + sp.identity(nb * nf, format="csr")
            return P + _ones(HC) if HC is not None else P

        if self._pattern is None:
            self._set_pattern(union(), J if has_J else None)
        self.stop_worker()  # the last factor's worker and its factors: gone before this step's block data
        release_free_heap()  # the last step's temporaries, before this step's block data (see nric.memory)
        parts = self._part_blocks(H, HC)
        if parts is None:  # a pattern wider than the analysed one: analyse again (not seen on path problems)
            self._set_pattern(union(), J if has_J else None, old=self._pattern)
            parts = self._part_blocks(H, HC)
        if shift:
            parts[0][:, self._pattern.diagonal_slots] += shift
        Jd, jpattern = self._jacobian_blocks(J) if has_J else (None, None)
        # H_L's diagonal blocks become M's in place once the first coarse level has been read from them (one
        # block-data array less at the peak: limb K = 16, 0.15 GB).
        parts = [*parts, None]
        return self._hierarchy(parts, Jd, jpattern, rho)

    def _plus_penalty(self, blocks, Jd, jpattern, rho):
        """A copy of the diagonal ``blocks`` plus ``rho J_k^T J_k`` on each (``rho < 0`` takes it off)."""
        out = blocks.copy()
        for k in range(len(out)):  # loop over shapes (time), one block-sized penalty at a time
            self._add_gram(out[k], rho, Jd[k], jpattern)
        return out

    def _part_blocks(self, H, HC):
        """``(Hd, Ho)`` of ``H - HC`` on the block pattern, or None if an entry lies outside it."""
        blocks = self._blocks(H, "H")
        if blocks is None or HC is None:
            return blocks
        return self._blocks(HC, "HC", subtract_from=blocks)

    def _hierarchy(self, parts, Jd, jpattern, rho) -> TimeMultigridFactor:
        """The V-cycle's levels from ``parts = [Ad, Ao, Hd]``: the fine blocks ``Ad`` (diagonal), ``Ao``
        (upper) and ``Hd`` (``Ad`` without the penalty; None: ``Ad`` holds ``H_L``'s blocks and gets the
        penalty ``rho J_k^T J_k`` added in place, where ``Jd`` is given), and the Jacobian blocks ``Jd`` (None: no
        penalty on the coarse levels).

        ``parts`` is handed over (emptied here): the first coarse level is read from the fine block data before
        anything is factorised, so ``Hd`` and the full ``Ao`` are gone while the per-shape factors are made
        (limb K = 16: 0.3 GB less at the peak)."""
        Ad, Ao, Hd = parts
        parts.clear()
        nb, nf, _ = self.layout
        grids = time_grids(nb + 1)
        first = None
        if len(grids) > 1:
            first = _coarse_blocks(time_interpolation(grids[0], grids[1]), Ad if Hd is None else Hd, Ao,
                                   self._pattern.transpose)
        if Hd is None and Jd is not None:
            for k in range(nb):  # loop over shapes (time), one block-sized penalty at a time
                self._add_gram(Ad[k], rho, Jd[k], jpattern)
        Hd = None
        # The fine level keeps its diagonal blocks (views of the block data the level holds anyway): CG multiplies
        # by M through them, so M itself is not kept (finger K = 32: 19M entries, 0.23 GB).
        fine = _Level(self._pattern, Ad, Ao, keep_diagonal=True)
        Ao = None
        split = self._worker_split(nb, grids)
        worker = None
        if split is None:
            fine.factors = [self._factor(0, k, Ad[k]) for k in range(nb)]  # raises: a principal submatrix of M
        else:
            for k in range(split, nb):  # the worker's symbolic analyses, made once here (it inherits them)
                self._factors.analyse((0, k), Ad[k])
            # This process's blocks first: factorised after the fork, their factors (pages the fork shares)
            # would be copied page by page. The worker's factorisations then run beside the coarse levels'.
            fine.factors = [self._factor(0, k, Ad[k]) for k in range(split)] + [None] * (nb - split)
            worker = self._worker = _BlockWorker(fine, split, lambda k: self._factor(0, k, Ad[k]))
        try:  # the worker, if any, ends with whatever ends this
            levels, Ws, Ks = [fine], [], [nb + 1]
            if nb > 1:
                N = np.ones(nb)
                for level, (Kl, Kc) in enumerate(zip(grids, grids[1:])):
                    W = time_interpolation(Kl, Kc)
                    if first is not None:
                        (Hd, Ho), first = first, None
                    else:
                        Hd, Ho = _coarse_blocks(W, Hd, Ho, self._pattern.transpose)
                    if Jd is not None:
                        w1 = W.sum(axis=1)
                        # Each coarse shape keeps m constraints: the hat-weighted average of its fine shapes' rows,
                        # weighted by the fine nodes' lumped multiplier mass.
                        Jd = (W * w1[:, None]).T @ Jd
                        N = W.T @ (N * w1)
                        Acd = Hd.copy()
                        for j in range(Kc - 1):  # loop over coarse shapes (time)
                            self._add_gram(Acd[j], rho / N[j], Jd[j], jpattern)
                    else:
                        Acd = Hd
                    try:
                        coarse = [self._factor(level + 1, j, Acd[j]) for j in range(Kc - 1)]
                    except NotPositiveDefiniteError:
                        # A_c is not a principal submatrix or Galerkin product of M: its failure proves nothing
                        # about M. Stop the hierarchy above it (symmetric GS alone below: still SPD).
                        break
                    levels.append(_Level(self._pattern, Acd, Ho, self.keep_blocks))
                    levels[-1].factors = coarse
                    Ws.append(W)
                    Ks.append(Kc)
        except BaseException:
            if worker is not None:
                worker.stop()
            raise
        self.levels_used = Ks
        factor = TimeMultigridFactor(self, levels, Ws, nf, self.tol, self.max_iter)
        if worker is not None:
            self.n_block_factorizations += worker.factorised()  # raises where one of its blocks failed
            factor.worker = worker
            self.workers_used = 2
            weakref.finalize(factor, worker.stop)  # its factors go with the factor (sqp drops it before the
            # next point's derivatives)
        return factor

    def _worker_split(self, nb, grids):
        """The first fine block of a :class:`_BlockWorker`, or None where the fine level stays in this process:
        one worker asked for (``NRIC_NUM_THREADS=1``), a fork not safe now, another backend than cvxopt, or
        fewer than 4 blocks. Half the blocks each: the coarse levels run between the sweeps, while the worker
        waits, so only the sweeps are to balance."""
        if self.backend != "cvxopt" or nb < 4 or self.workers == 1:
            return None
        from .parallel import fork_unsafe_reason, requested_workers

        if (self.workers or requested_workers()) < 2 or fork_unsafe_reason() is not None:
            return None
        return nb // 2

    def stop_worker(self):
        """End the block worker of the last factor, if any (its factors with it)."""
        if self._worker is not None:
            self._worker.stop()
            self._worker = None

    def _factor(self, level, k, data):
        self.n_block_factorizations += 1
        return self._factors.factorize((level, k), data)


def _coarse_blocks(W, Hd, Ho, transpose):
    """Blocks of ``P^T H P`` (``P = W kron I``) from the blocks of block tridiagonal ``H``: each coarse block is
    a combination of fine blocks (data on the shared pattern), never a whole-path sparse product.

    ``H_c[i, j] = sum_{k, l} W[k, i] W[l, j] H[k, l]`` over ``|k - l| <= 1``; on nested grids ``H_c`` is block
    tridiagonal (``time_interpolation``). Summed fine block by fine block (a fine node has at most two coarse
    neighbours): the temporaries are one block's, not a copy of every coupling block and its transpose
    (limb K = 16: 0.29 GB at the peak, when the previous Newton step's factors are still held)."""
    nb, nc = W.shape
    Hcd, Hco = np.zeros((nc, Hd.shape[1])), np.zeros((max(nc - 1, 0), Hd.shape[1]))
    coarse = [np.flatnonzero(W[k]) for k in range(nb)]
    for k in range(nb):  # loop over fine shapes (time): H[k, k]
        for i in coarse[k]:
            Hcd[i] += W[k, i] ** 2 * Hd[k]
            if i + 1 < nc and W[k, i + 1]:
                Hco[i] += W[k, i] * W[k, i + 1] * Hd[k]
    for k in range(nb - 1):  # loop over fine couplings (time): H[k, k+1] = Ho[k] and H[k+1, k], its transpose
        HoT = Ho[k, transpose]
        for i in coarse[k]:
            for j in coarse[k + 1]:
                w = W[k, i] * W[k + 1, j]
                if i == j:
                    Hcd[i] += w * (Ho[k] + HoT)
                elif j == i + 1:
                    Hco[i] += w * Ho[k]
                elif i == j + 1:
                    Hco[j] += w * HoT
                else:
                    raise NRICError("time multigrid: the coarse grid is not nested (a coupling spans two coarse steps)")
    return Hcd, Hco


def _same_array(a: np.ndarray, b: np.ndarray) -> bool:
    return a is b or np.array_equal(a, b)


def _sorted_unique(keys: np.ndarray) -> np.ndarray:
    """``np.unique(keys)`` by a sort: numpy 2.4 hashes where no inverse is asked for, 21 s against 0.3 s for
    12M keys (finger K = 16's block pattern took 4.5 s of a 6.5 s set-up)."""
    keys = np.sort(keys)
    return keys[np.concatenate([[True], keys[1:] != keys[:-1]])] if len(keys) else keys


def _canonical(A) -> sp.csr_matrix:
    """``A`` as csr without duplicate or unsorted entries (the block maps scatter ``A.data`` by position; a
    copy where ``A`` needs changes, so the caller's matrix is left as it is)."""
    A = sp.csr_matrix(A)
    if not A.has_canonical_format:
        A = A.copy()
        A.sum_duplicates()
    return A


def _ones(A) -> sp.csr_matrix:
    A = sp.csr_matrix(A)
    return sp.csr_matrix((np.ones(len(A.data)), A.indices, A.indptr), shape=A.shape)


def _csr_keys(A: sp.csr_matrix) -> np.ndarray:
    rows = np.repeat(np.arange(A.shape[0], dtype=np.int64), np.diff(A.indptr))
    return rows * A.shape[1] + A.indices.astype(np.int64)
