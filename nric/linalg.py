"""Sparse assembly on fixed patterns and sparse factorisation backends.

Two things every Newton-type solver here does many times:

* assemble a sparse matrix whose *pattern* never changes from fresh values — :class:`PatternAssembler` computes
  the CSR structure and the scatter map once, then each assembly is a single ``bincount``;
* factorise a symmetric positive definite matrix and learn cheaply when it is *not* positive definite —
  :func:`factorize_spd`, with CHOLMOD through ``cholespy`` when installed and a SuperLU fallback that keeps
  the fill-reducing ordering across calls (:class:`SPDSolver`).

The SuperLU path runs in symmetric mode without row pivoting, so ``U`` holds the pivots of an ``LDL^T``
factorisation; all positive means positive definite. This is only used as an SPD test-and-solve, where
pivoting is not needed for stability.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

__all__ = [
    "PatternAssembler",
    "NotPositiveDefiniteError",
    "SPDSolver",
    "factorize_spd",
    "available_spd_backends",
]


class NotPositiveDefiniteError(np.linalg.LinAlgError):
    """The matrix handed to a Cholesky-type factorisation is not (numerically) positive definite."""


class PatternAssembler:
    """Assemble ``csr_matrix`` objects with a fixed pattern from coordinate values.

    Parameters
    ----------
    rows, cols : (nnz_coo,) int arrays
        Coordinates of the contributions; duplicates are summed.
    shape : (int, int)
    """

    def __init__(self, rows, cols, shape):
        rows = np.asarray(rows, np.int64).ravel()
        cols = np.asarray(cols, np.int64).ravel()
        if rows.shape != cols.shape:
            raise ValueError(f"rows and cols must have the same length, got {rows.shape} and {cols.shape}")
        self.shape = (int(shape[0]), int(shape[1]))
        key = rows * self.shape[1] + cols
        uniq, self._slot = np.unique(key, return_inverse=True)
        self.nnz = len(uniq)
        r, c = np.divmod(uniq, self.shape[1])
        self.rows, self.cols = r, c
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(r, minlength=self.shape[0]))]).astype(np.int64)
        self.indices = c.astype(np.int64)

    def values(self, coo_values) -> np.ndarray:
        """Summed values in CSR order."""
        v = np.asarray(coo_values, dtype=np.float64).ravel()
        return np.bincount(self._slot, weights=v, minlength=self.nnz)

    def assemble(self, coo_values) -> sp.csr_matrix:
        return self.csr(self.values(coo_values))

    def csr(self, data) -> sp.csr_matrix:
        return sp.csr_matrix((data, self.indices, self.indptr), shape=self.shape)

    def slots(self, rows, cols) -> np.ndarray:
        """Position in CSR data of the given coordinates (which must be in the pattern)."""
        key = np.asarray(rows, np.int64) * self.shape[1] + np.asarray(cols, np.int64)
        ukey = self.rows * self.shape[1] + self.cols
        pos = np.searchsorted(ukey, key)
        if np.any(pos >= len(ukey)) or np.any(ukey[np.minimum(pos, len(ukey) - 1)] != key):
            raise ValueError("slots: some coordinates are not in the pattern")
        return pos


# --------------------------------------------------------------------------- SPD factorisation
def available_spd_backends() -> list[str]:
    out = []
    try:
        import cholespy  # noqa: F401

        out.append("cholmod")
    except ImportError:
        pass
    out.append("superlu")
    return out


def _default_backend() -> str:
    env = os.environ.get("NRIC_SPD_BACKEND")
    if env:
        return env
    return available_spd_backends()[0]


@dataclass
class _CholmodFactor:
    solver: object
    n: int

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.ascontiguousarray(b, dtype=np.float64)
        x = np.zeros_like(b)
        self.solver.solve(b, x)
        return x


@dataclass
class _SuperLUFactor:
    lu: object
    perm: np.ndarray | None

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.asarray(b, dtype=np.float64)
        if self.perm is None:
            return self.lu.solve(b)
        x = np.empty_like(b)
        x[self.perm] = self.lu.solve(b[self.perm])
        return x


class SPDSolver:
    """Repeated SPD factorisations of matrices sharing one pattern (for Newton loops).

    The SuperLU backend computes its fill-reducing ordering on the first call and reuses it afterwards;
    CHOLMOD (``cholespy``) redoes its (cheap, supernodal) analysis every time because cholespy does not
    expose a refactorisation.

    Parameters
    ----------
    backend : {"auto", "cholmod", "superlu"}
    """

    def __init__(self, backend: str = "auto"):
        self.backend = _default_backend() if backend == "auto" else backend
        if self.backend not in ("cholmod", "superlu"):
            raise ValueError(f"backend must be 'auto', 'cholmod' or 'superlu', got {backend!r}")
        if self.backend == "cholmod" and "cholmod" not in available_spd_backends():
            raise ImportError("backend 'cholmod' needs cholespy: pip install cholespy (or nric[fast])")
        self._perm = None
        self.n_factorizations = 0

    def factorize(self, A: sp.spmatrix):
        """Factorise symmetric ``A`` (both triangles stored); raise :class:`NotPositiveDefiniteError` if not SPD."""
        self.n_factorizations += 1
        A = sp.csr_matrix(A)
        n = A.shape[0]
        if self.backend == "cholmod":
            return _cholmod(A, n)
        return self._superlu(A)

    def _superlu(self, A):
        n = A.shape[0]
        if self._perm is None or len(self._perm) != n:
            lu = _superlu_symmetric(A.tocsc(), "MMD_AT_PLUS_A")
            # perm_c maps original column j to position perm_c[j]; the symmetric reordering that
            # reproduces it is its inverse.
            self._perm = np.argsort(lu.perm_c)
            return _SuperLUFactor(lu, None)
        p = self._perm
        Ap = A[p][:, p].tocsc()
        return _SuperLUFactor(_superlu_symmetric(Ap, "NATURAL"), p)


def _cholmod(A: sp.csr_matrix, n: int):
    from cholespy import CholeskySolverD, MatrixType

    if not np.all(np.isfinite(A.data)):
        raise NotPositiveDefiniteError("matrix has non-finite entries")
    # cholespy reads the lower triangle of CSR? It uses CHOLMOD with stype from the full matrix; pass it whole.
    try:
        with _quiet_c_stderr():  # CHOLMOD prints a warning line on every failed attempt
            solver = CholeskySolverD(
                n, A.indptr.astype(np.int32), A.indices.astype(np.int32), A.data.astype(np.float64), MatrixType.CSR
            )
    except ValueError as exc:  # "Matrix is not positive definite!"
        raise NotPositiveDefiniteError(str(exc)) from None
    return _CholmodFactor(solver, n)


class _quiet_c_stderr:
    """Redirect the C-level stderr to /dev/null for the duration (Python's sys.stderr is unaffected)."""

    def __enter__(self):
        try:
            self._saved = os.dup(2)
            self._null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(self._null, 2)
        except OSError:
            self._saved = None
        return self

    def __exit__(self, *exc):
        if self._saved is not None:
            os.dup2(self._saved, 2)
            os.close(self._saved)
            os.close(self._null)
        return False


def _superlu_symmetric(A: sp.csc_matrix, permc_spec: str):
    if not np.all(np.isfinite(A.data)):
        raise NotPositiveDefiniteError("matrix has non-finite entries")
    try:
        lu = sla.splu(A, permc_spec=permc_spec, diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    except RuntimeError as exc:  # exactly singular pivot
        raise NotPositiveDefiniteError(str(exc)) from None
    if not np.array_equal(lu.perm_r, lu.perm_c):
        raise NotPositiveDefiniteError("SuperLU pivoted off the diagonal: matrix is not positive definite")
    d = lu.U.diagonal()
    if not np.all(d > 0):
        raise NotPositiveDefiniteError(f"non-positive pivot {d.min():.3e}")
    return lu


def factorize_spd(A: sp.spmatrix, backend: str = "auto"):
    """Factorise a symmetric positive definite sparse matrix (both triangles stored).

    Returns an object with ``solve(b)``; raises :class:`NotPositiveDefiniteError` when ``A`` is not SPD.
    """
    return SPDSolver(backend).factorize(A)
