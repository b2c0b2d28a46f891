"""Sparse assembly on fixed patterns and sparse factorisation backends.

Two things every Newton-type solver here does many times:

* assemble a sparse matrix whose *pattern* never changes from fresh values — :class:`PatternAssembler` computes
  the CSR structure and the scatter map once, then each assembly is a single ``bincount``;
* factorise a symmetric positive definite matrix and learn cheaply when it is *not* positive definite —
  :class:`SPDSolver` / :func:`factorize_spd`, with CHOLMOD's supernodal Cholesky (through cvxopt, or cholespy)
  when installed and a SuperLU fallback, each reusing its symbolic analysis or ordering across calls, and
  optionally a nested-dissection ordering from METIS (:func:`nested_dissection_order`, through pymetis).

The SuperLU path runs in symmetric mode without row pivoting, so ``U`` holds the pivots of an ``LDL^T``
factorisation; all positive means positive definite. This is only used as an SPD test-and-solve, where
pivoting is not needed for stability.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import tempfile
import threading
import warnings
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
    "nested_dissection_order",
    "PatternFactors",
    "cholmod_factor_entries",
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
        uniq, slot = np.unique(key, return_inverse=True)
        self.nnz = len(uniq)
        # int32 where it fits: what scipy stores the matrices' indices in, so each csr() shares the structure's
        # arrays instead of copying them, and the slot of every contribution takes half the memory (the path
        # Hessian of the finger at K = 16: 6.8M contributions to 4.1M entries, 154 -> 49 MB).
        index = np.int32 if max(self.shape + (len(key), self.nnz)) < 2**31 else np.int64
        self._slot = slot.astype(index)
        r, c = np.divmod(uniq, self.shape[1])
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(r, minlength=self.shape[0]))]).astype(index)
        self.indices = c.astype(index)

    @classmethod
    def from_structure(cls, indptr, indices, slot, shape) -> "PatternAssembler":
        """The assembler whose CSR structure is ``(indptr, indices)`` (sorted, no duplicates) and whose ``k``-th
        contribution lands in entry ``slot[k]``: what the constructor makes from the contributions' coordinates,
        for callers that know the structure without sorting them."""
        self = cls.__new__(cls)
        self.shape = (int(shape[0]), int(shape[1]))
        self.nnz = int(len(indices))
        index = np.int32 if max(self.shape + (len(slot), self.nnz)) < 2**31 else np.int64
        self._slot = np.asarray(slot).astype(index)
        self.indptr = np.asarray(indptr).astype(index)
        self.indices = np.asarray(indices).astype(index)
        return self

    def values(self, coo_values) -> np.ndarray:
        """Summed values in CSR order."""
        data = np.zeros(self.nnz)
        self.add_values(data, coo_values)
        return data

    def add_values(self, data, coo_values, start: int = 0) -> None:
        """Add the contributions ``start, start + 1, ...`` (``coo_values``, in the coordinates' order) into
        ``data`` in place, each into its entry in the order given (so that values given in parts sum exactly as
        given at once)."""
        v = np.asarray(coo_values, dtype=np.float64).ravel()
        np.add.at(data, self._slot[start:start + len(v)], v)

    def assemble(self, coo_values) -> sp.csr_matrix:
        return self.csr(self.values(coo_values))

    def csr(self, data) -> sp.csr_matrix:
        return sp.csr_matrix((data, self.indices, self.indptr), shape=self.shape)



# --------------------------------------------------------------------------- SPD factorisation
def available_spd_backends() -> list[str]:
    """Installed SPD backends, in the order ``"auto"`` prefers them.

    ``"cvxopt"`` is CHOLMOD's supernodal Cholesky as bundled with cvxopt (symbolic analysis reused across
    factorisations of one pattern); ``"superlu"`` is scipy's SuperLU, always there; ``"cholespy"`` is CHOLMOD
    through cholespy, used only when asked for: on this kind of matrix it is no faster than SuperLU (it does not
    use the supernodal path and redoes the analysis every time; plate121 K = 14: 6.2-7.5 s against 6.6-7.5 s,
    same iterations and energy), and its CHOLMOD prints a line on stderr for every failed (not positive
    definite) attempt, which cholespy gives no way to switch off.

    A cvxopt that is installed but cannot be imported (a broken build, a missing shared library) is left out
    with a :class:`RuntimeWarning` saying so, once per process and reason: the solves then run on SuperLU,
    several times slower.
    """
    out = []
    for name, module in (("cvxopt", "cvxopt.cholmod"), ("cholespy", "cholespy")):
        try:
            __import__(module)
        except ImportError as exc:
            if name == "cvxopt" and _installed("cvxopt"):
                _announce(f"cvxopt is installed but its CHOLMOD cannot be imported ({type(exc).__name__}: {exc}); "
                          "sparse factorisations fall back to scipy's SuperLU (several times slower)")
            continue
        out.append(name)
    out.insert(len(out) - ("cholespy" in out), "superlu")
    return out


_ANNOUNCED: set = set()  # fallback messages already warned about (every solver object probes the backends)
_ANNOUNCED_LOCK = threading.Lock()


def _announce(message: str) -> None:
    with _ANNOUNCED_LOCK:
        if message in _ANNOUNCED:
            return
        _ANNOUNCED.add(message)
    warnings.warn(message, RuntimeWarning, stacklevel=4)


def _installed(package: str) -> bool:
    """Whether ``package`` can be found (imported or not); False where it is hidden (``sys.modules`` None)."""
    try:
        return importlib.util.find_spec(package) is not None
    except (ImportError, ValueError):
        return False


def _default_backend() -> str:
    env = os.environ.get("NRIC_SPD_BACKEND")
    if env:
        return env
    return available_spd_backends()[0]


# cvxopt's CHOLMOD reads the module-global dict ``cholmod.options`` at every call (it has no per-call options)
# into one global CHOLMOD state. nric needs its defaults (supernodal LL^T, which reports a matrix that is not
# positive definite; AMD compared with the given ordering; print level 0): a caller's own settings are set
# aside for the duration of a call and put back, under this lock so that nric's calls from several threads
# never interleave the save and the restore. cvxopt holds the GIL through each call, so the call itself is
# atomic with respect to other Python threads.
_CVXOPT_LOCK = threading.RLock()


@contextlib.contextmanager
def _cvxopt_defaults(cholmod):
    with _CVXOPT_LOCK:
        options = cholmod.options
        saved = dict(options) if options else None
        if saved:
            options.clear()
        try:
            yield
        finally:
            if saved:
                options.clear()
                options.update(saved)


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

    The symbolic work is done once per pattern: cvxopt's CHOLMOD keeps its symbolic factor and only
    refactorises numerically; SuperLU keeps its fill-reducing ordering. cholespy redoes everything (it exposes
    no refactorisation).

    Parameters
    ----------
    backend : {"auto", "cvxopt", "cholespy", "superlu"}
        ``"auto"``: the first of :func:`available_spd_backends`, or ``$NRIC_SPD_BACKEND``.
    ordering : (n,) int array, optional
        Fill-reducing permutation to use instead of the backend's own (see :func:`nested_dissection_order`).
    """

    def __init__(self, backend: str = "auto", ordering=None):
        self.backend = _default_backend() if backend == "auto" else backend
        if self.backend == "cholmod":  # older spelling: a CHOLMOD backend if one is installed
            cholmods = [name for name in available_spd_backends() if name != "superlu"]
            self.backend = cholmods[0] if cholmods else "superlu"
        if self.backend not in ("cvxopt", "cholespy", "superlu"):
            source = "$NRIC_SPD_BACKEND" if backend == "auto" else "backend"
            raise ValueError(f"{source} must be 'auto', 'cvxopt', 'cholespy' or 'superlu', got {self.backend!r}")
        if self.backend not in available_spd_backends():
            raise ImportError(f"SPD backend {self.backend!r} is not installed (pip install {self.backend})")
        self.ordering = None if ordering is None else np.asarray(ordering, np.int64)
        self._perm = None
        self._symbolic = None
        self._expected = None
        self._embedding = None
        self.n_factorizations = 0

    def expect_pattern(self, P: sp.spmatrix) -> None:
        """Structure the coming matrices share (values that happen to be zero included): the symbolic
        analysis covers it, so no matrix needs a second analysis when a cancelling entry reappears."""
        lower = sp.tril(sp.csr_matrix(P), format="csc")
        lower.sort_indices()
        self._expected = lower

    def factorize(self, A: sp.spmatrix):
        """Factorise symmetric ``A`` (both triangles stored); raise :class:`NotPositiveDefiniteError` if not SPD."""
        self.n_factorizations += 1
        A = sp.csr_matrix(A)
        if not np.all(np.isfinite(A.data)):
            raise NotPositiveDefiniteError("matrix has non-finite entries")
        if self.backend == "cvxopt":
            return self._cvxopt(A)
        if self.backend == "cholespy":
            return _cholmod(A, A.shape[0])
        return self._superlu(A)

    def _cvxopt(self, A):
        import cvxopt
        from cvxopt import cholmod

        n = A.shape[0]
        lower = sp.tril(A, format="csc")
        lower.sort_indices()
        sym = self._symbolic if self._symbolic is not None and self._symbolic[0] == n else None
        if sym is not None and np.array_equal(sym[1], lower.indptr) and np.array_equal(sym[2], lower.indices):
            data = lower.data
        else:
            # Sparse sums drop entries that cancel to zero, so a matrix of a fixed structure can arrive with
            # a few entries missing: embed it into the analysed (or the expected) pattern rather than analyse
            # again (a new analysis costs time, and an ordering made for a thinner pattern costs fill: 70 %
            # longer factorisations seen on plate4SD K = 14). A pattern not contained grows the analysed one.
            expected = self._expected if self._expected is not None and self._expected.shape[0] == n else None
            base = sym[5] if sym is not None else (_csc_keys(expected) if expected is not None else None)
            data = self._embed(lower, base) if base is not None else None
            if data is None or sym is None:
                keys = base if data is not None else (
                    _csc_keys(lower) if base is None else np.union1d(base, _csc_keys(lower)))
                data = self._embed(lower, keys)
                sym = self._analyse_keys(keys, n, data)
        S, F = sym[3], sym[4]
        S.V = cvxopt.matrix(np.asarray(data, np.float64))
        try:
            with _cvxopt_defaults(cholmod):
                cholmod.numeric(S, F)
        except ArithmeticError as exc:
            raise NotPositiveDefiniteError(f"CHOLMOD: not positive definite (column {exc})") from None
        return _CvxoptFactor(F)

    def analyse(self) -> None:
        """The symbolic analysis of the expected pattern (:meth:`expect_pattern`) now, so that the first
        factorisation does only numeric work (cvxopt; the other backends have nothing to do ahead)."""
        if self.backend != "cvxopt" or self._expected is None:
            return
        n = self._expected.shape[0]
        if self._symbolic is None or self._symbolic[0] != n:
            keys = _csc_keys(self._expected)
            self._analyse_keys(keys, n, np.zeros(len(keys)))

    def factor_bytes(self) -> int:
        """Bytes of the factor values CHOLMOD holds (or will hold) for the current analysis (0 without one, or
        where the size cannot be read)."""
        if self._symbolic is None:
            return 0
        entries = cholmod_factor_entries(self._symbolic[4], self._symbolic[0])
        return 0 if entries is None else 8 * int(entries)

    def release(self) -> None:
        """Let go of the symbolic analysis and the numeric factor in it; the ordering and the expected pattern
        stay, so the next :meth:`analyse` or factorisation makes the same analysis again."""
        self._symbolic = None

    def _analyse_keys(self, keys, n, data):
        """CHOLMOD's symbolic factor of the lower-triangle pattern with sorted entry keys ``keys``."""
        import cvxopt
        from cvxopt import cholmod

        cols, rows = np.divmod(keys, n)
        pattern = sp.csc_matrix((np.zeros(len(keys)), (rows, cols)), shape=(n, n))
        pattern.sort_indices()
        S = cvxopt.spmatrix(data, pattern.indices.astype(np.int64), cols, (n, n))
        with _cvxopt_defaults(cholmod):
            if self.ordering is not None and len(self.ordering) == n:
                F = cholmod.symbolic(S, p=cvxopt.matrix(self.ordering.astype(np.int32).tolist(), tc="i"))
            else:
                F = cholmod.symbolic(S)
        self._symbolic = (n, pattern.indptr, pattern.indices, S, F, keys)
        return self._symbolic

    def _embed(self, lower, keys):
        """Values of ``lower`` (csc, sorted) scattered into the pattern with sorted entry keys ``keys`` (see
        :func:`_csc_keys`), or None if some entry lies outside it. The map is cached for the last pattern of
        ``lower`` (it recurs every iteration)."""
        cache = self._embedding
        if cache is not None and cache[3] is keys and np.array_equal(cache[0], lower.indptr) and np.array_equal(
                cache[1], lower.indices):
            slots = cache[2]
        else:
            own = _csc_keys(lower)
            slots = np.searchsorted(keys, own)
            if np.any(slots >= len(keys)) or not np.array_equal(keys[np.minimum(slots, len(keys) - 1)], own):
                return None
            self._embedding = (lower.indptr.copy(), lower.indices.copy(), slots, keys)
        data = np.zeros(len(keys))
        data[slots] = lower.data
        return data

    def _superlu(self, A):
        n = A.shape[0]
        if self.ordering is not None and len(self.ordering) == n and self._perm is None:
            self._perm = self.ordering
        if self._perm is None or len(self._perm) != n:
            expected = self._expected if self._expected is not None and self._expected.shape[0] == n else None
            # The ordering is made for the structure the coming matrices share, as for CHOLMOD: explicit zeros
            # where the expected pattern has entries that this matrix lacks (a Hessian of L at zero
            # multipliers has none of the constraint terms; ordered without them, plate121 K = 14 took 3.8 s
            # per factorisation instead of 0.3 s).
            lu = _superlu_symmetric(_with_structure(A.tocsc(), expected), "MMD_AT_PLUS_A")
            # perm_c maps original column j to position perm_c[j]; the symmetric reordering that
            # reproduces it is its inverse.
            self._perm = np.argsort(lu.perm_c)
            return _SuperLUFactor(lu, None)
        p = self._perm
        Ap = A[p][:, p].tocsc()
        return _SuperLUFactor(_superlu_symmetric(Ap, "NATURAL"), p)


@dataclass
class _CvxoptFactor:
    factor: object

    def solve(self, b: np.ndarray) -> np.ndarray:
        import cvxopt
        from cvxopt import cholmod

        B = cvxopt.matrix(np.ascontiguousarray(b, dtype=np.float64))
        with _cvxopt_defaults(cholmod):
            cholmod.solve(self.factor, B)
        return np.array(B).reshape(np.shape(b))


class PatternFactors:
    """Many coexisting Cholesky factors of matrices on one symmetric pattern (the blocks of a multigrid
    hierarchy), with one structure and one ordering for all of them.

    With cvxopt, one lower-triangle ``spmatrix`` and the map from the pattern's data to it serve every factor:
    a factor position keeps only its CHOLMOD factor (the symbolic analysis is made into it at its first
    factorisation and reused after). A :class:`SPDSolver` per position would also keep its own copies of the
    pattern, the analysed matrix and the embedding maps: about 15 MB a block on the finger, 0.9 GB at K = 32.
    Other backends get one :class:`SPDSolver` per position.

    Parameters
    ----------
    indptr, indices : the CSR structure of the (symmetric, both triangles) pattern, sorted indices.
    ordering : (n,) fill-reducing permutation (or None: the backend's own).
    """

    def __init__(self, indptr, indices, backend: str = "auto", ordering=None):
        self.backend = SPDSolver(backend).backend
        self.n = len(indptr) - 1
        self.indptr, self.indices = np.asarray(indptr), np.asarray(indices)
        self.ordering = None if ordering is None else np.asarray(ordering, np.int64)
        self._factors = {}  # position -> CHOLMOD factor (cvxopt) or SPDSolver
        self._S = None
        if self.backend == "cvxopt":
            n = self.n
            rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(self.indptr))
            cols = self.indices.astype(np.int64)
            lower = np.flatnonzero(rows >= cols)
            self._lower = lower[np.argsort(cols[lower] * n + rows[lower], kind="stable")]  # csc order
            # int32 where it fits (kept as long as the hierarchy: 40962 vertices, 60 MB less); cvxopt takes int64
            index = np.int32 if max(len(self.indices), n) < 2**31 else np.int64
            self._lower_rows, self._lower_cols = rows[self._lower].astype(index), cols[self._lower].astype(index)
            self._lower = self._lower.astype(index)

    def _matrix(self, data) -> sp.csr_matrix:
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))

    def factorize(self, position, data):
        """The factor at ``position`` (any hashable) of the matrix with ``data`` on the pattern; raises
        :class:`NotPositiveDefiniteError` if it is not positive definite."""
        data = np.asarray(data, np.float64)
        if not np.all(np.isfinite(data)):
            raise NotPositiveDefiniteError("matrix has non-finite entries")
        if self.backend != "cvxopt":
            solver = self._factors.get(position)
            if solver is None:
                solver = self._factors[position] = SPDSolver(self.backend, ordering=self.ordering)
            return solver.factorize(self._matrix(data))
        import cvxopt
        from cvxopt import cholmod

        with _cvxopt_defaults(cholmod):  # the lock also keeps the shared matrix's values with this call
            if self._S is None:
                self._S = cvxopt.spmatrix(data[self._lower], self._lower_rows.astype(np.int64),
                                          self._lower_cols.astype(np.int64), (self.n, self.n))
            else:
                self._S.V = cvxopt.matrix(data[self._lower])
            F = self._factors.get(position)
            if F is None:
                if self.ordering is not None and len(self.ordering) == self.n:
                    p = cvxopt.matrix(self.ordering.astype(np.int32).tolist(), tc="i")
                    F = cholmod.symbolic(self._S, p=p)
                else:
                    F = cholmod.symbolic(self._S)
                self._factors[position] = F
            try:
                cholmod.numeric(self._S, F)
            except ArithmeticError as exc:
                raise NotPositiveDefiniteError(f"CHOLMOD: not positive definite (column {exc})") from None
        return _CvxoptFactor(F)

    def analyse(self, position, data) -> None:
        """The symbolic analysis at ``position`` without a numeric factorisation (cvxopt; nothing otherwise):
        made once here, it serves a forked process that factorises there (:mod:`nric.time_multigrid`), and this
        process holds no numeric factor for it."""
        if self.backend != "cvxopt" or position in self._factors:
            return
        import cvxopt
        from cvxopt import cholmod

        data = np.asarray(data, np.float64)
        with _cvxopt_defaults(cholmod):
            S = cvxopt.spmatrix(data[self._lower], self._lower_rows.astype(np.int64),
                                self._lower_cols.astype(np.int64), (self.n, self.n))
            if self.ordering is not None and len(self.ordering) == self.n:
                p = cvxopt.matrix(self.ordering.astype(np.int32).tolist(), tc="i")
                self._factors[position] = cholmod.symbolic(S, p=p)
            else:
                self._factors[position] = cholmod.symbolic(S)

    def factor_entries(self, data=None) -> int | None:
        """Entries (float64 values) of one factor of this pattern as CHOLMOD's symbolic analysis sizes it
        (cvxopt only; None where it cannot be read). Analyses a throw-away copy: no factor is made."""
        if self.backend != "cvxopt":
            return None
        import cvxopt
        from cvxopt import cholmod

        values = np.ones(len(self._lower)) if data is None else np.asarray(data, np.float64)[self._lower]
        with _cvxopt_defaults(cholmod):
            S = cvxopt.spmatrix(values, self._lower_rows.astype(np.int64), self._lower_cols.astype(np.int64),
                                (self.n, self.n))
            if self.ordering is not None and len(self.ordering) == self.n:
                F = cholmod.symbolic(S, p=cvxopt.matrix(self.ordering.astype(np.int32).tolist(), tc="i"))
            else:
                F = cholmod.symbolic(S)
        return cholmod_factor_entries(F, self.n)


def cholmod_factor_entries(F, n: int) -> int | None:
    """The number of float64 values CHOLMOD will store for the factor whose symbolic analysis is the cvxopt
    capsule ``F`` (supernodal: ``xsize``; simplicial: the column counts' sum), read before any numeric work.

    cvxopt exposes no accessor, so this reads CHOLMOD's ``cholmod_factor`` struct through the capsule: its
    leading fields (``n, minor, Perm, ColCount, IPerm, nzmax, p, i, x, z, nz, next, prev, nsuper, ssize, xsize``
    then the ``int`` flags ``ordering, is_ll, is_super``) have kept this layout from CHOLMOD 1 to 5. Anything
    that does not check out (another capsule, a dimension that is not ``n``, an implausible size) gives None,
    and the caller falls back to its model."""
    import ctypes

    try:
        name = ctypes.pythonapi.PyCapsule_GetName
        name.restype, name.argtypes = ctypes.c_char_p, [ctypes.py_object]
        get = ctypes.pythonapi.PyCapsule_GetPointer
        get.restype, get.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
        capsule_name = name(F)
        if not capsule_name or not capsule_name.startswith(b"CHOLMOD FACTOR"):
            return None
        address = get(F, capsule_name)
        if not address:
            return None
        fields = (ctypes.c_size_t * 16).from_address(address)
        flags = (ctypes.c_int * 3).from_address(address + 22 * ctypes.sizeof(ctypes.c_size_t))
        if fields[0] != n or flags[2] not in (0, 1):
            return None
        if flags[2] == 1:
            entries = int(fields[15])  # xsize
        else:
            if not fields[3]:
                return None
            counts = np.ctypeslib.as_array((ctypes.c_int64 * n).from_address(fields[3]))
            entries = int(counts.sum())
    except (AttributeError, TypeError, ValueError, OSError):
        return None
    return entries if n <= entries <= n * (n + 1) // 2 else None


def csr_view(data, indices, indptr, shape) -> sp.csr_matrix:
    """A csr matrix on these arrays as they are (canonical: sorted, no duplicates; not checked).

    scipy's constructor copies an array that is a view of one more than twice its size (``_prune_array``): the
    rows of one block of path data, say. A view must stay a view where the block data exists anyway (the time
    multigrid's fine blocks: 0.23 GB of copies on 40962 vertices)."""
    A = sp.csr_matrix(tuple(shape), dtype=np.asarray(data).dtype)
    A.data, A.indices, A.indptr = data, indices, indptr
    A.has_sorted_indices = True
    A.has_canonical_format = True
    return A


def _with_structure(A: sp.csc_matrix, lower) -> sp.csc_matrix:
    """``A`` (symmetric, both triangles) stored on the union of its structure and that of the symmetric matrix
    whose lower triangle is ``lower`` (explicit zeros there); ``A`` itself when ``lower`` is None."""
    if lower is None:
        return A
    A = A.tocsc()
    A.sort_indices()
    ones = sp.csc_matrix((np.ones(lower.nnz), lower.indices, lower.indptr), shape=lower.shape)
    union = (abs(A) + ones + ones.T).tocsc()  # positive sums: no entry cancels
    union.sort_indices()
    data = np.zeros(union.nnz)
    data[np.searchsorted(_csc_keys(union), _csc_keys(A))] = A.data
    return sp.csc_matrix((data, union.indices, union.indptr), shape=A.shape)


def _csc_keys(M: sp.csc_matrix) -> np.ndarray:
    """``col * n + row`` of every stored entry of a csc matrix with sorted indices (increasing)."""
    cols = np.repeat(np.arange(M.shape[1], dtype=np.int64), np.diff(M.indptr))
    return cols * M.shape[0] + M.indices.astype(np.int64)


def nested_dissection_order(A: sp.spmatrix, groups=None):
    """Fill-reducing nested-dissection permutation of ``A``'s graph, or ``None`` without pymetis.

    ``groups`` (``(n,)`` ints) lumps unknowns that belong together (all unknowns of one mesh edge across a
    path, say): METIS then partitions the much smaller quotient graph and each group stays contiguous.
    """
    try:
        import pymetis
    except ImportError:
        return None
    A = sp.csr_matrix(A)
    n = A.shape[0]
    groups = np.arange(n) if groups is None else np.asarray(groups, np.int64)
    n_groups = int(groups.max()) + 1 if n else 0
    Q = sp.csr_matrix((np.ones(n), (groups, np.arange(n))), shape=(n_groups, n))
    pattern = sp.csr_matrix((np.ones(A.nnz), A.indices, A.indptr), shape=A.shape)
    G = (Q @ pattern @ Q.T).tocsr()
    G.setdiag(0)
    G.eliminate_zeros()
    if G.nnz == 0:
        return np.argsort(groups, kind="stable")
    perm = _cached_order(G, lambda: pymetis.nested_dissection(
        pymetis.CSRAdjacency(G.indptr.astype(np.int32), G.indices.astype(np.int32)))[0])
    rank = np.empty(n_groups, np.int64)
    rank[np.asarray(perm, np.int64)] = np.arange(n_groups)
    return np.lexsort((np.arange(n), rank[groups]))


# Orderings of graphs from this many edges are kept on disk (METIS takes 0.7 s for finger K = 4 and 1.6 s for
# plate4SD K = 14; a repeated run on the same meshes and K reads them back in milliseconds).
_CACHED_ORDER_MIN_NNZ = 200_000
_CACHED_ORDERS_KEPT = 64  # at most this many orderings on disk (about 0.7 MB each for finger K = 8)


def order_cache_dir():
    """Where METIS orderings are cached: ``$NRIC_CACHE_DIR`` (``off`` disables the cache), else
    ``$XDG_CACHE_HOME/nric`` or ``~/.cache/nric``; None when disabled."""
    from pathlib import Path

    env = os.environ.get("NRIC_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "none") else Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "nric"


def _cached_order(G: sp.csr_matrix, compute):
    """``compute()`` (a permutation of ``G``'s nodes), through an on-disk cache keyed by ``G``'s structure.

    METIS is deterministic, so a cached ordering is the one it would compute; a missing, unreadable or
    inconsistent entry is recomputed, and a cache that cannot be written is skipped silently (it only saves
    time). Entries are written atomically (temporary file, then rename)."""
    import hashlib

    folder = order_cache_dir() if G.nnz >= _CACHED_ORDER_MIN_NNZ else None
    if folder is None:
        return np.asarray(compute(), np.int64)
    digest = hashlib.sha1()
    digest.update(np.asarray(G.shape, np.int64).tobytes())
    digest.update(np.ascontiguousarray(G.indptr, np.int64).tobytes())
    digest.update(np.ascontiguousarray(G.indices, np.int64).tobytes())
    path = folder / f"metis-nd-{digest.hexdigest()}.npy"
    n = G.shape[0]
    try:
        perm = np.load(path, allow_pickle=False)
        if perm.shape == (n,) and np.array_equal(np.sort(perm), np.arange(n)):
            return perm.astype(np.int64)
    except (OSError, ValueError):
        pass
    perm = np.asarray(compute(), np.int64)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        # A name of its own for every writer (threads of one process included), outside the pattern that the
        # pruning below globs, so that no writer removes or overwrites another's file before its rename.
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp", dir=folder)
        try:
            with os.fdopen(fd, "wb") as handle:
                np.save(handle, perm, allow_pickle=False)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        entries = sorted(folder.glob("metis-nd-*.npy"), key=_mtime_or_zero)
        for old in entries[:-_CACHED_ORDERS_KEPT]:  # a bounded cache: the least recently written go
            old.unlink(missing_ok=True)
    except OSError:
        pass
    return perm


def _mtime_or_zero(path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:  # removed meanwhile by another process pruning the same folder
        return 0.0


def _cholmod(A: sp.csr_matrix, n: int):
    from cholespy import CholeskySolverD, MatrixType

    # CHOLMOD prints a warning line on stderr for every failed attempt, and cholespy gives no control of its
    # print level; the library never redirects the process's file descriptors (other threads write there too),
    # which is why "auto" does not choose cholespy (see available_spd_backends).
    try:
        solver = CholeskySolverD(
            n, A.indptr.astype(np.int32), A.indices.astype(np.int32), A.data.astype(np.float64), MatrixType.CSR
        )
    except ValueError as exc:  # "Matrix is not positive definite!"
        raise NotPositiveDefiniteError(str(exc)) from None
    return _CholmodFactor(solver, n)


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
