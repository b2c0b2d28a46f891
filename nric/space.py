"""The shape space of one connectivity: the object every shape operation (interpolate, and next extrapolate,
mean, transport) is a method of.

``ShapeSpace(F)`` owns what depends on the faces alone and is reused across calls: the :class:`Topology` and its
caches, the shell energies (per weight), the integrability operators (per constrained region), the sparsity
structures of the problems it poses (:class:`nric.path.ProblemStructure`, per pattern) and the KKT solver's
fill-reducing ordering and symbolic analysis (per pattern and backend). A pattern is what fixes those
structures: for a path, the number of steps and the set of free entries (the region of change), the energy's
terms and the constraints. All caches are bounded (least recently used first out) and thread-safe, so threads
of a batch runner may share one space; the analysed factorisations are lent to one solve at a time.

A new operation poses an :class:`nric.path.NRICShapeProblem` through :meth:`ShapeSpace.problem`: the shapes
(fixed ones with their values), which are free, the pairs ``(i, j)`` of energy terms ``W[z_i, z_j]`` and their
weights, and solves it with :meth:`ShapeSpace.solve`; a second problem of the same pattern skips the set-up.

``nric.interpolate(A, B, F, n_steps)`` is ``ShapeSpace(F).interpolate(A, B, n_steps)``.
"""

from __future__ import annotations

import contextlib
import hashlib
import threading
import time
from types import SimpleNamespace
import warnings

import numpy as np
import torch

from .coords import to_nric
from .errors import ConvergenceWarning, MeshValidationError, NRICError
from .topology import BoundedCache, Topology, check_same_connectivity

__all__ = ["ShapeSpace", "check_interpolate_options", "METHODS", "SOLVERS", "STARTS"]

METHODS = ("geodesic", "linear", "nodal")
SOLVERS = ("kkt", "augmented-lagrangian")
STARTS = ("auto", "linear", "half", "least-squares", "multilevel")
# start="auto": the multilevel start from K = 8 (even) on shapes of this many unknowns, the linear blend otherwise
MULTILEVEL_MIN_STEPS, MULTILEVEL_MIN_UNKNOWNS = 8, 10000
LINEAR_SOLVERS = ("auto", "direct", "multigrid")  # of the KKT-Newton path solve (see _choose_linear_solver)

# Restricted solves only while the free part is at most this fraction of the edges (else the full problem: the
# energy and reconstruction cost of the whole mesh is paid either way, so a large free part saves little).
_REGION_WORTH = 0.5


# ---------------------------------------------------------------------------------------------- validation
def check_interpolate_options(n_steps, *, method="geodesic", solver="kkt", start="auto", bending_weight=None,
                              bending_ratio=None, mu=1.0, lam=1.0, tol=None, max_iter=None, max_time=None,
                              skip_tol=None, skip_rings=None, isometric=False, linear_solver="auto",
                              max_memory=None) -> int:
    """Check the options of :meth:`ShapeSpace.interpolate` (without the meshes); returns ``n_steps`` as int.

    Every message begins with the name of the argument it is about (the CLI maps those names to its flags).

    Raises
    ------
    NRICError
    """
    from .regime import _check_number  # the one check of a weight argument

    if method not in METHODS:
        raise NRICError(f"method must be one of {METHODS}, got {method!r}")
    if solver not in SOLVERS:
        raise NRICError(f"solver must be one of {SOLVERS}, got {solver!r}")
    if linear_solver not in LINEAR_SOLVERS:
        raise NRICError(f"linear_solver must be one of {LINEAR_SOLVERS}, got {linear_solver!r}")
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
        raise NRICError(f"n_steps must be an integer >= 1, got {n_steps!r}")
    for name, value, lowest in (("mu", mu, "> 0"), ("lam", lam, ">= 0")):
        number = not isinstance(value, bool) and isinstance(value, (int, float, np.floating, np.integer))
        if not (number and np.isfinite(value) and (value > 0 if name == "mu" else value >= 0)):
            raise NRICError(f"{name} must be a finite number {lowest}, got {value!r}")
    for name, value in (("bending_weight", bending_weight), ("bending_ratio", bending_ratio)):
        if isinstance(value, bool):
            raise NRICError(f"{name} must be a number, got {value!r}")
        if value is not None:
            _check_number(name, value)
    if max_memory is not None and (isinstance(max_memory, bool) or not isinstance(
            max_memory, (int, float, np.integer, np.floating)) or not (np.isfinite(max_memory) and max_memory > 0)):
        raise NRICError(f"max_memory must be a positive number of GB, got {max_memory!r}")
    if max_time is not None and not (np.isfinite(max_time) and max_time > 0):
        raise NRICError(f"max_time must be a positive number of seconds, got {max_time!r}")
    if tol is not None and not (np.isfinite(tol) and tol > 0):
        raise NRICError(f"tol must be a positive number, got {tol!r}")
    if max_iter is not None and (isinstance(max_iter, bool) or int(max_iter) != max_iter or max_iter < 1):
        raise NRICError(f"max_iter must be an integer >= 1, got {max_iter!r}")
    if skip_tol is not None and not (np.isfinite(skip_tol) and skip_tol >= 0):
        raise NRICError(f"skip_tol must be a finite number >= 0, got {skip_tol!r}")
    if skip_rings is not None and (isinstance(skip_rings, bool) or not isinstance(skip_rings, (int, np.integer))
                                   or skip_rings < 0):
        raise NRICError(f"skip_rings must be an integer >= 0, got {skip_rings!r}")
    if isinstance(start, str):
        if start not in STARTS:
            raise NRICError(f"start must be one of {STARTS} or an array of frames, got {start!r}")
    elif method == "linear":
        raise NRICError("start frames apply to method='geodesic' or 'nodal'; method='linear' has no start")
    if isinstance(start, str) and start == "multilevel" and method != "geodesic":
        raise NRICError(f"start='multilevel' applies to method='geodesic' only, got method={method!r}")
    if isometric and method != "geodesic":
        raise NRICError(f"isometric=True applies to method='geodesic' only, got method={method!r}")
    return int(n_steps)


def check_shapes(A, B):
    """``A``, ``B`` as float64 ``(n_vertices, 3)`` arrays with finite coordinates and equal vertex counts."""
    A = np.asarray(A)
    B = np.asarray(B)
    for name, V in (("A", A), ("B", B)):
        if V.ndim != 2 or V.shape[1] != 3:
            raise MeshValidationError(f"{name}: expected vertex positions of shape (n_vertices, 3), got {V.shape}")
        if not np.all(np.isfinite(V)):
            bad = int(np.flatnonzero(~np.isfinite(V).all(1))[0])
            raise MeshValidationError(f"{name}: coordinates must be finite, vertex {bad} is {V[bad].tolist()}")
    if len(A) != len(B):
        check_same_connectivity(np.zeros((0, 3)), np.zeros((0, 3)), len(A), len(B))
    return np.asarray(A, np.float64), np.asarray(B, np.float64)


def _start_frames(start, n_steps, n_vertices):
    """``(start name, frames or None)`` of a ``start`` argument (a name, or the frames of a path)."""
    if isinstance(start, str):
        return start, None
    try:
        frames = np.asarray(start, np.float64)
    except (TypeError, ValueError):
        raise NRICError(f"start: expected {STARTS} or an array of frames, got {start!r}") from None
    if frames.shape != (n_steps + 1, n_vertices, 3) or not np.all(np.isfinite(frames)):
        raise NRICError(f"start: expected {STARTS} or finite frames of shape {(n_steps + 1, n_vertices, 3)}, "
                        f"got an array of shape {frames.shape}")
    return "frames", frames


def _digest(*arrays) -> str:
    """A key for index arrays (free sets, regions): their dtype-normalised bytes, hashed."""
    h = hashlib.sha1()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a, np.int64))
        h.update(np.asarray(a.shape, np.int64).tobytes())
        h.update(a.tobytes())
    return h.hexdigest()


# An idle pooled solver keeps its numeric factor up to this size; a larger one is let go and analysed again when
# lent (same ordering, same analysis). Measured: the multilevel start's K = 4 factor of the 5186-vertex limb (0.49
# GB) was held through the full K = 8 solve (0.7 GB of its 3.4 GB peak); its analysis again takes 0.5 s.
POOLED_FACTOR_BYTES = 0.1e9


class _AnalysedSolvers:
    """KKT factorisations of one pattern, analysed once: the ordering and expected pattern of the first, and a
    pool of solvers whose symbolic analysis is done, each lent to one solve at a time (a cvxopt factor is
    refactorised in place, so two solves must not share one)."""

    def __init__(self, backend, ordering, expected):
        self.backend, self.ordering, self.expected = backend, ordering, expected
        self._idle = []
        self._lock = threading.Lock()

    @classmethod
    def build(cls, problem, backend):
        from .linalg import SPDSolver
        from .optim.sqp import analyse_kkt

        spd = analyse_kkt(problem, *problem.structure_matrices(), SPDSolver(backend))
        pool = cls(spd.backend, spd.ordering, spd._expected)
        pool._idle.append(spd)
        return pool

    def release_idle(self) -> None:
        """Let the idle solvers' factors and analyses go (they are made again when lent: same ordering, same
        analysis)."""
        with self._lock:
            for spd in self._idle:
                spd.release()

    @contextlib.contextmanager
    def lend(self):
        from .linalg import SPDSolver

        with self._lock:
            spd = self._idle.pop() if self._idle else None
        if spd is None:  # another solve holds the others: one more, with the ordering already made
            spd = SPDSolver(self.backend, ordering=self.ordering)
            spd._expected = self.expected
        if spd._symbolic is None:
            spd.analyse()  # a new solver, or one whose large factor was let go: the same analysis again
        keys = None if spd._symbolic is None else spd._symbolic[5]
        try:
            yield spd
        finally:
            # A solve whose matrices left the expected pattern grew the analysis: such a solver is not put back,
            # so that every solve of this pattern starts from the same analysis (and the same rounding).
            if spd._symbolic is None or spd._symbolic[5] is keys:
                if spd.factor_bytes() > POOLED_FACTOR_BYTES:
                    spd.release()
                with self._lock:
                    self._idle.append(spd)


# ---------------------------------------------------------------------------------------------- the space
class ShapeSpace:
    """The shapes of one connectivity, with everything reused across operations on them.

    Parameters
    ----------
    F : (n_faces, 3) int array or Topology
    n_vertices : int, optional
        Default ``F.max() + 1``; every vertex must be used by a face.
    bending_weight, bending_ratio : float, optional
        The bending weight of every operation (or its scale-free form, see :mod:`nric.regime`); default: resolved
        per call from the shapes by :func:`nric.regime.resolve_bending_weight`, as :func:`nric.interpolate` does.
    mu, lam : float
        Membrane parameters (default 1).
    spd_backend : {"auto", "cvxopt", "cholespy", "superlu"}
        Sparse Cholesky of the solvers (:class:`nric.linalg.SPDSolver`).
    cache_size : int
        Patterns whose structures and analysed factorisations are kept (least recently used dropped first).

    Examples
    --------
    >>> space = ShapeSpace(F)
    >>> path = space.interpolate(A, B, 8)           # set-up: structures, METIS ordering, symbolic analysis
    >>> path2 = space.interpolate(A2, B2, 8)        # same pattern: the set-up is reused
    """

    def __init__(self, F, *, n_vertices=None, bending_weight=None, bending_ratio=None, mu=1.0, lam=1.0,
                 spd_backend: str = "auto", cache_size: int = 4):
        check_interpolate_options(1, bending_weight=bending_weight, bending_ratio=bending_ratio, mu=mu, lam=lam)
        self.topo = F if isinstance(F, Topology) else Topology.from_faces(F, n_vertices, name="F")
        if n_vertices is not None and self.topo.n_vertices != n_vertices:
            raise MeshValidationError(f"F: expected {n_vertices} vertices, the topology has {self.topo.n_vertices}")
        self.bending_weight, self.bending_ratio = bending_weight, bending_ratio
        self.mu, self.lam = float(mu), float(lam)
        self.spd_backend = spd_backend
        self._energies = BoundedCache(4 * cache_size)
        self._constraints = BoundedCache(cache_size)
        self._structures = BoundedCache(cache_size)
        self._analyses = BoundedCache(cache_size)

    def __repr__(self):
        return (f"ShapeSpace(n_vertices={self.topo.n_vertices}, n_edges={self.topo.n_edges}, "
                f"bending_weight={self.bending_weight}, bending_ratio={self.bending_ratio}, mu={self.mu}, "
                f"lam={self.lam})")

    # ------------------------------------------------------------------ owned objects
    @property
    def faces(self) -> np.ndarray:
        return self.topo.faces

    def energy(self, bending_weight: float, mu: float | None = None, lam: float | None = None):
        """The :class:`nric.energies.ShellEnergy` of these weights (one object per weights, cached)."""
        from .energies import ShellEnergy

        mu = self.mu if mu is None else float(mu)
        lam = self.lam if lam is None else float(lam)
        key = (float(bending_weight), mu, lam)
        return self._energies.get(key, lambda: ShellEnergy(self.topo, bending_weight=key[0], mu=mu, lam=lam))

    def constraints(self, vertices=None):
        """The integrability operator of all interior vertices, or of ``vertices`` only (cached)."""
        from .integrability import Integrability, _operator

        if vertices is None:
            return _operator(self.topo)
        vertices = np.asarray(vertices, np.int64)
        return self._constraints.get(("vertices", _digest(vertices)),
                                     lambda: Integrability(self.topo, vertices=vertices))

    def nric(self, V) -> np.ndarray:
        """``(..., 2 * n_edges)`` NRIC of positions ``(..., n_vertices, 3)``."""
        return to_nric(V, self.topo)

    def resolve_weight(self, A, B=None, bending_weight=None, bending_ratio=None, *, warn=True) -> dict:
        """The bending weight of an operation on ``A`` (and ``B``): given here, else the space's, else the
        default of :func:`nric.regime.resolve_bending_weight`. Returns the ``settings`` entries
        ``bending_weight``, ``bending_weight_source`` and ``bending_ratio``; warns outside the validated ratios."""
        from .regime import VALIDATED_BENDING_RATIOS, resolve_bending_weight
        from .regime import bending_ratio as ratio_of

        if bending_weight is None and bending_ratio is None:
            bending_weight, bending_ratio = self.bending_weight, self.bending_ratio
        weight, source = resolve_bending_weight(A, B, self.topo.edges, bending_weight, bending_ratio)
        ratio = ratio_of(weight, A, self.topo.edges)
        lo, hi = VALIDATED_BENDING_RATIOS
        if warn and weight > 0 and not lo <= ratio <= hi:
            regime = ("membrane-dominated: the dihedral angles are fixed by integrability alone" if ratio < lo else
                      "bending-dominated: the inner shapes may collapse triangles to lower the bending energy")
            warnings.warn(f"interpolate: bending ratio {ratio:.3g} (bending_weight {weight:.3g} / mean edge "
                          f"length^2) is outside [{lo:g}, {hi:g}], {regime}", UserWarning, stacklevel=4)
        return {"bending_weight": weight, "bending_weight_source": source, "bending_ratio": ratio}

    # ------------------------------------------------------------------ problems
    def _structure(self, energy, n_shapes, free_shapes, pairs, free, constraints_key):
        """The shared :class:`ProblemStructure` of a pattern (energy terms, shapes, pairs, free set, region)."""
        from .path import ProblemStructure

        terms = (energy.membrane_weight != 0.0, energy.bending_weight != 0.0)
        key = (terms, int(n_shapes), _digest(free_shapes, pairs, free), constraints_key)
        return key, self._structures.get(key, ProblemStructure)

    def problem(self, shapes, free_shapes, pairs, weights, *, bending_weight, mu=None, lam=None, free=None,
                constraint_vertices=None, constrained: bool = True):
        """A :class:`nric.path.NRICShapeProblem` on this space, with the structures of its pattern shared.

        Parameters
        ----------
        shapes : (n_shapes, 2 * n_edges) array
            NRIC of every shape: the fixed ones' values, and the held entries of the free ones.
        free_shapes : (n_free_shapes,) increasing int array
        pairs : (n_pairs, 2) int array
            ``(i, j)`` of every term ``W[z_i, z_j]``.
        weights : float or (n_pairs,) array
        bending_weight, mu, lam : float
            The energy (:meth:`energy`).
        free : (n_free,) increasing int array, optional
            Entries of a shape that are unknowns (default: every length and interior dihedral).
        constraint_vertices : int array, optional
            Interior vertices whose integrability conditions hold the free shapes (default all).
        constrained : bool
            False: no constraints.
        """
        from .path import NRICShapeProblem

        energy = self.energy(bending_weight, mu, lam)
        constraints = self.constraints(constraint_vertices) if constrained else None
        ckey = None if not constrained else ("all" if constraint_vertices is None else _digest(constraint_vertices))
        free_arr = np.zeros(0) if free is None else free
        key, structure = self._structure(energy, len(shapes), free_shapes, pairs, free_arr, ckey)
        problem = NRICShapeProblem(self.topo, energy, shapes, free_shapes, pairs, weights, constraints, free,
                                   structure=structure)
        problem.pattern_key = key
        return problem

    def path_problem(self, z_start, z_end, n_steps: int, *, bending_weight, mu=None, lam=None, free=None,
                     constraint_vertices=None, z_held=None):
        """The :class:`nric.path.NRICPathProblem` ``z_start -> z_end`` in ``n_steps`` (structures shared)."""
        from .path import NRICPathProblem

        energy = self.energy(bending_weight, mu, lam)
        K = int(n_steps)
        segments = np.stack([np.arange(K), np.arange(1, K + 1)], axis=1)
        ckey = "all" if constraint_vertices is None else _digest(constraint_vertices)
        key, structure = self._structure(energy, K + 1, np.arange(1, K), segments,
                                         np.zeros(0) if free is None else free, ckey)
        problem = NRICPathProblem(self.topo, energy, z_start, z_end, K, self.constraints(constraint_vertices),
                                  free=free, z_held=z_held, structure=structure)
        problem.pattern_key = key
        return problem

    @contextlib.contextmanager
    def kkt_factorization(self, problem, spd_backend: str | None = None):
        """An :class:`nric.linalg.SPDSolver` for ``problem``'s KKT matrices with its ordering and symbolic
        analysis done (once per pattern and backend), lent for one solve (pass it as ``kkt_newton(spd=...)``)."""
        backend = self.spd_backend if spd_backend is None else spd_backend
        key = (getattr(problem, "pattern_key", None), backend)
        if key[0] is None:
            raise NRICError("kkt_factorization: the problem was not made by this space (problem(), path_problem())")
        pool = self._analyses.get(key, lambda: _AnalysedSolvers.build(problem, backend))
        with pool.lend() as spd:
            yield spd

    def release_idle_factors(self) -> None:
        """Let go of the factors (and symbolic analyses) that idle pooled KKT solvers hold; orderings stay, so a
        later solve of those patterns only analyses again."""
        for pool in self._analyses.values():
            pool.release_idle()

    def solve(self, problem, x0, *, solver="kkt", tol=None, max_iter=None, spd_backend=None, callback=None,
              max_time=None, start_only=False, spd=None, linear_solver="direct"):
        """Solve a problem of this space (see :func:`_run_solver`); the KKT solver reuses the analysis of the
        problem's pattern unless ``spd`` is given. ``linear_solver="multigrid"``: the KKT matrices of a path
        problem by PCG with the V-cycle in time (:class:`nric.time_multigrid.TimeMultigridSolver`)."""
        backend = self.spd_backend if spd_backend is None else spd_backend
        if linear_solver not in ("direct", "multigrid"):
            raise NRICError(f"linear_solver must be 'direct' or 'multigrid', got {linear_solver!r}")
        if solver == "kkt" and spd is None and problem.n and linear_solver == "multigrid":
            from .time_multigrid import TimeMultigridSolver

            spd = TimeMultigridSolver.for_problem(problem, backend)
        if solver == "kkt" and spd is None and problem.n:
            with self.kkt_factorization(problem, backend) as lent:
                return _run_solver(problem, x0, solver, tol, max_iter, backend, callback, max_time, start_only,
                                   spd=lent)
        return _run_solver(problem, x0, solver, tol, max_iter, backend, callback, max_time, start_only, spd=spd)

    def kkt_newton(self, problem, x0, **options):
        """:func:`nric.optim.kkt_newton` on a problem of this space, with the analysed factorisation of its
        pattern (``options`` as there; ``spd_backend`` defaults to the space's)."""
        from .optim import kkt_newton

        backend = options.pop("spd_backend", self.spd_backend)
        if not problem.n:
            return kkt_newton(problem, x0, spd_backend=backend, **options)
        with self.kkt_factorization(problem, backend) as spd:
            return kkt_newton(problem, x0, spd=spd, **options)

    def transport(self, path, variation, **options):
        """Carry ``variation`` (an NRIC difference ``(2 * n_edges,)`` at the path's first shape, or a shape
        ``(n_vertices, 3)``: its tip) along ``path`` (an InterpolationResult or positions ``(K + 1, n_vertices,
        3)``) by the pole ladder: :func:`nric.transport.transport` on this space (options ``eps``,
        ``bending_weight``, ``bending_ratio``). Returns a :class:`nric.transport.TransportResult`."""
        from .transport import transport

        return transport(self, path, variation, **options)

    def transfer(self, A, B, C, n_steps, **options):
        """The shape that is to C what B is to A (the deformation A -> B carried to C by the pole ladder and
        shot from C, ``n_steps`` steps each): :func:`nric.transport.transfer` on this space (options
        ``bending_weight``, ``bending_ratio``, ``tol``, ``max_iter``). Returns a :class:`nric.transport.TransferResult`."""
        from .transport import transfer

        return transfer(self, A, B, C, n_steps, **options)

    def resample(self, path, n_frames, **options):
        """``n_frames`` shapes along a solved path, the nodes bit for bit: :func:`nric.resample.resample` on this
        space (options ``mode`` ``"exact"`` | ``"spline"``, ``error``, ``bending_weight``, ``bending_ratio``).
        Returns a :class:`nric.resample.ResampleResult`."""
        from .resample import resample

        return resample(self, path, n_frames, **options)

    def extrapolate(self, A, A1=None, n_steps=None, *, variation=None, **options):
        """The discrete exponential map: shoot a geodesic from ``A`` and its second shape ``A1`` (positions), or
        from ``A`` and an NRIC ``variation`` (first step ``z_0 + variation / n_steps``, the convention of
        :meth:`log`): :func:`nric.calculus.extrapolate` on this space. Returns an
        :class:`nric.calculus.ExtrapolationResult`."""
        from .calculus import extrapolate

        return extrapolate(self, A, A1, n_steps, variation=variation, **options)

    def log(self, A, B, n_steps, **options):
        """The discrete logarithm ``K (z_1 - z_0)`` of the ``n_steps``-step geodesic from A to B (a ``(2E,)``
        array; ``return_path=True`` adds the path): :func:`nric.calculus.log` on this space."""
        from .calculus import log

        return log(self, A, B, n_steps, **options)

    def mean(self, shapes, weights=None, **options):
        """The elastic mean ``argmin_z sum_i w_i W[z_i, z]`` s.t. ``G(z) = 0`` of ``shapes`` (each
        ``(n_vertices, 3)``; weights as given, default ``1 / n``): :func:`nric.mean.space_mean` on this space
        (options ``bending_weight``, ``bending_ratio``, ``mu``, ``lam``, ``start``, ``placement``, ``tol``,
        ``max_iter``, ``max_time``, ``spd_backend``, ``progress``). Returns a :class:`nric.mean.MeanResult`."""
        from .mean import space_mean

        return space_mean(self, shapes, weights, **options)

    # ------------------------------------------------------------------ interpolation
    def interpolate(self, A, B, n_steps: int, *, method: str = "geodesic", solver: str = "kkt",
                    start="auto", bending_weight: float | None = None, mu: float | None = None,
                    lam: float | None = None, tol: float | None = None, max_iter: int | None = None,
                    spd_backend: str | None = None, progress=None, bending_ratio: float | None = None,
                    max_time: float | None = None, skip: bool = True, skip_tol: float | None = None,
                    skip_rings: int | None = None, isometric: bool = False, linear_solver: str = "auto",
                    max_memory: float | None = None, _t0: float | None = None):
        """Interpolate A to B by ``n_steps`` segments: :func:`nric.interpolate` on this space (same options;
        ``mu``, ``lam``, ``spd_backend`` and the bending weight default to the space's).

        Returns
        -------
        InterpolationResult
            ``wall_time_s["setup"]`` holds what a second call of the same pattern (same ``n_steps``, same
            region of change) skips: structures, the METIS ordering and the symbolic analysis.
        """
        t0 = time.perf_counter() if _t0 is None else _t0
        mu = self.mu if mu is None else mu
        lam = self.lam if lam is None else lam
        n_steps = check_interpolate_options(
            n_steps, method=method, solver=solver, start=start, bending_weight=bending_weight,
            bending_ratio=bending_ratio, mu=mu, lam=lam, tol=tol, max_iter=max_iter, max_time=max_time,
            skip_tol=skip_tol, skip_rings=skip_rings, isometric=isometric, linear_solver=linear_solver,
            max_memory=max_memory)
        if method != "geodesic" and solver != "kkt":
            warnings.warn(f"interpolate: solver={solver!r} applies to method='geodesic' only; method={method!r} "
                          "uses Newton's method", UserWarning, stacklevel=2)
        A, B = check_shapes(A, B)
        if len(A) != self.topo.n_vertices:
            check_same_connectivity(self.topo.faces, self.topo.faces, self.topo.n_vertices, len(A),
                                    names=("F", "A"))
        start, start_frames = _start_frames(start, n_steps, len(A))
        settings = {"start": start, **self.resolve_weight(A, B, bending_weight, bending_ratio)}
        settings.update({"mu": float(mu), "lambda": float(lam), "tol": tol, "max_iter": max_iter,
                         "max_time": max_time, "skip": bool(skip), "skip_tol": skip_tol,
                         "isometric": bool(isometric)})
        job = _Job(self, A, B, n_steps, method, solver, start, start_frames, settings, tol, max_iter,
                   self.spd_backend if spd_backend is None else spd_backend, progress, max_time, t0)
        job.linear_solver, job.max_memory = linear_solver, max_memory
        if method == "linear":
            job.linear()
        elif method == "geodesic":
            job.geodesic(skip, skip_tol, skip_rings, isometric)
        else:
            job.nodal()
        return job.result()


class _Job:
    """One interpolation on a space: the phases of :meth:`ShapeSpace.interpolate`, each setting the fields
    that :meth:`result` reports."""

    def __init__(self, space, A, B, n_steps, method, solver, start, start_frames, settings, tol, max_iter,
                 spd_backend, progress, max_time, t0):
        self.space, self.topo = space, space.topo
        self.A, self.B, self.K = A, B, n_steps
        self.method, self.solver, self.start, self.start_frames = method, solver, start, start_frames
        self.settings, self.tol, self.max_iter, self.spd_backend = settings, tol, max_iter, spd_backend
        self.callback = None if progress is None else (lambda it, x, info: progress(info))
        self.max_time, self.t0 = max_time, t0
        self.energy = space.energy(settings["bending_weight"], settings["mu"], settings["lambda"])
        self.zA, self.zB = to_nric(A, self.topo), to_nric(B, self.topo)
        self.sres = self.sres2 = None
        self.linear_solver, self.max_memory = "auto", None
        self.start_seconds = 0.0  # spent on the start's own solves (start="multilevel")

    def _solve_nodal(self, start_positions, max_time):
        from .nodal_path import solve_nodal_geodesic

        s = self.settings
        return solve_nodal_geodesic(self.topo, self.A, self.B, self.K, bending_weight=s["bending_weight"],
                                    mu=s["mu"], lam=s["lambda"], tol=self.tol, max_iter=self.max_iter,
                                    spd_backend=self.spd_backend, callback=self.callback, start=start_positions,
                                    max_time=max_time)

    def linear(self):
        from .geodesic import _reconstruct_path, start_path

        Z = start_path(self.zA, self.zB, self.K, "linear")
        self.t_setup = self.t_opt = time.perf_counter()
        self.frames, ok = _reconstruct_path(Z, self.topo, self.A, self.B, force_lsq=True)
        self.t_rec = time.perf_counter()
        self.success, self.iters, self.nfac, self.solver_name = ok, 0, 0, None
        self.message = ("linear blend reconstructed by least squares" if ok else
                        "least-squares reconstruction did not converge for some blends")
        self.Z_report = Z  # the blend itself, so its integrability violation is reported

    def geodesic(self, skip, skip_tol, skip_rings, isometric):
        from .geodesic import _reconstruct_path, start_path

        topo, zA, zB, K = self.topo, self.zA, self.zB, self.K
        scale = float(max(np.abs(self.A).max(initial=0.0), np.abs(self.B).max(initial=0.0)))
        free, vertices, skip_note = _unknowns(topo, zA, zB, skip, skip_tol, skip_rings, isometric, self.settings,
                                              scale)
        problem = self.space.path_problem(zA, zB, K, bending_weight=self.settings["bending_weight"],
                                          mu=self.settings["mu"], lam=self.settings["lambda"], free=free,
                                          constraint_vertices=vertices, z_held=zA)
        if self.start == "auto":
            self.start = self.settings["start"] = _auto_start(self.solver, K, problem)
        with contextlib.ExitStack() as lent:
            solve_needed = problem.n > 0 and not skip_note
            spd = None
            if solve_needed and self.solver == "kkt":
                # Sized before the start's own solves: a run that does not fit the budget ends within seconds.
                spd = self._linear_solver(problem, lent)
            if self.start_frames is not None:
                Z0 = to_nric(self.start_frames, topo)
            elif self.start == "multilevel" and solve_needed:
                Z0 = self._multilevel_start(free, vertices)
            else:
                Z0 = start_path(zA, zB, K, "linear" if self.start == "multilevel" else self.start, topo=topo,
                                V_start=self.A)
            x0 = problem.x_from_path(Z0)
            self.t_setup = time.perf_counter()
            if not solve_needed:
                # Nothing to solve: every inner shape is the common NRIC (a given start path is not the answer).
                x = problem.x_from_path(start_path(zA, zB, K, "linear")) if skip_note else x0
                self.success, self.iters, self.nfac = True, 0, 0
                self.message = skip_note or "no inner shapes (n_steps = 1)"
            else:
                # On annuli and tori the NRIC path is only the start of the refinement in positions below: a
                # looser tolerance there is enough (the refinement decides the accuracy).
                lam0 = getattr(self, "lam0", None)
                # max_time covers the start's solves too: the full solve gets what they left
                left = self.max_time if self.max_time is None or not self.start_seconds else \
                    max(self.max_time - self.start_seconds, 1e-3)
                self.sres = _run_solver(problem, x0, self.solver, self.tol, self.max_iter, self.spd_backend,
                                        self.callback, left, start_only=not topo.simply_connected,
                                        spd=spd, lam0=lam0 if lam0 is not None and len(lam0) == problem.m else None)
                x = self.sres.x
                self.success, self.message = self.sres.success, self.sres.message
                if getattr(spd, "wants_constraints", False):
                    self.settings["linear_solver_stats"] = {
                        "pcg_iterations": int(self.sres.stats.n_krylov_iterations),
                        "pcg_unconverged_solves": int(spd.n_unconverged),
                        "block_factorizations": int(spd.n_block_factorizations),
                        "time_levels": [int(k) for k in (spd.levels_used or [])],
                        "processes": int(spd.workers_used)}
                self.iters, self.nfac = self.sres.stats.n_iterations, self.sres.stats.n_factorizations
        Z = problem.path(x).numpy()
        self.t_opt = time.perf_counter()
        self.solver_name = self.solver
        if topo.simply_connected:
            self.frames, ok = _reconstruct_path(Z, topo, self.A, self.B)
            self.Z_report = Z
            if not ok:
                self.success = False
                self.message += "; some shapes could not be reconstructed exactly"
        else:
            self._refine_in_positions(Z)
        self.t_rec = time.perf_counter()

    def _multilevel_start(self, free, vertices):
        """The start path by coarse solve and midpoint refinement in time (:mod:`nric.multilevel`), each solve
        of the same energy and region, to the looser tolerances of a start."""
        from .geodesic import start_path
        from .multilevel import multilevel_start
        from .parallel import map_forked

        s = self.settings

        t_start = time.perf_counter()

        def solve(za, zb, K):
            problem = self.space.path_problem(za, zb, K, bending_weight=s["bending_weight"], mu=s["mu"],
                                              lam=s["lambda"], free=free, constraint_vertices=vertices,
                                              z_held=self.zA)
            x0 = problem.x_from_path(start_path(za, zb, K, "linear"))
            left = None if self.max_time is None else max(self.max_time - (time.perf_counter() - t_start), 1e-3)
            with self.space.kkt_factorization(problem, self.spd_backend) as spd:
                result = _run_solver(problem, x0, "kkt", None, None, self.spd_backend, None, left, start_only=True,
                                     spd=spd)
            return problem.path(result.x).numpy(), result

        used = {"workers": 1, "serial_because": None}

        def map_midpoints(solve, tasks):
            # The midpoints of a level are independent solves of one small pattern: on several cores at once
            # (nric.parallel), each returning its path and what the start needs of its result.
            results, n_workers, why = map_forked(lambda *task: _midpoint_outcome(*solve(*task)), tasks)
            used["workers"] = max(used["workers"], n_workers)
            used["serial_because"] = used["serial_because"] or why
            return results

        Z, self.lam0, info = multilevel_start(solve, self.zA, self.zB, self.K, map_midpoints=map_midpoints)
        info["workers"] = used["workers"]
        if used["serial_because"]:
            info["serial_because"] = used["serial_because"]
        # The start's own factors (its coarse path and the midpoints, kept in the space's pool for the next
        # call of those patterns) are not needed by the full solve, which is the peak: let them go (5186-vertex
        # limb K = 16: 0.16 GB). A later call analyses them again from the kept ordering (0.5 s).
        self.space.release_idle_factors()
        self.start_seconds = time.perf_counter() - t_start
        s["start_multilevel"] = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in info.items()}
        return Z

    def _linear_solver(self, problem, lent):
        """The KKT systems' solver, chosen and sized before any numeric factorisation (nric.linear_plan);
        the choice, its reason and the predicted peaks go into the settings."""
        plan = _choose_linear_solver(self.linear_solver, problem, self.spd_backend, self.max_memory)
        spd = None
        if plan.choice == "direct":
            # Set-up, reused by the next call of this pattern: structures, ordering, symbolic analysis.
            spd = lent.enter_context(self.space.kkt_factorization(problem, self.spd_backend))
            if plan.predicted_peak_bytes:
                from .linear_plan import confirm_direct

                plan = confirm_direct(plan, spd, problem, self.linear_solver)
        if plan.choice == "multigrid":
            from .time_multigrid import TimeMultigridSolver

            # Per-shape blocks: no whole-path ordering or analysis (the one of a block is made by the plan, or
            # at the first factorisation).
            spd = plan.multigrid or TimeMultigridSolver.for_problem(problem, self.spd_backend)
        self.settings["linear_solver"], self.settings["linear_solver_reason"] = plan.choice, plan.reason
        if plan.predicted_peak_bytes:
            self.settings["memory"] = plan.report()
        return spd

    def _refine_in_positions(self, Z):
        """Vertex integrability does not make NRIC a mesh's on annuli or tori (the holonomy around their loops
        is free), so the NRIC geodesic is only a start: reconstruct it by least squares and finish with the
        nodal solver, which is exact for every topology and converges fast from there."""
        from .geodesic import _reconstruct_path, place_frames

        topo = self.topo
        warnings.warn("interpolate: the mesh is not simply connected (genus "
                      f"{topo.genus}, {topo.n_boundary_loops} boundary loops); the NRIC geodesic is refined "
                      "in vertex positions", UserWarning, stacklevel=4)
        start_frames, _ = _reconstruct_path(Z, topo, self.A, self.B, force_lsq=True)
        left = None if self.max_time is None else max(self.max_time - (time.perf_counter() - self.t_setup), 1.0)
        frames_raw, self.sres2 = self._solve_nodal(start_frames, left)
        self.frames = place_frames(frames_raw, self.A, self.B, topo)
        self.Z_report = to_nric(self.frames, topo)
        self.success = self.sres2.success  # the refinement is the answer; the NRIC phase only started it
        self.message = f"NRIC: {self.message}; refined in positions (not simply connected): {self.sres2.message}"
        self.iters += self.sres2.stats.n_iterations
        self.nfac += self.sres2.stats.n_factorizations
        self.solver_name = f"{self.solver}+nodal"

    def nodal(self):
        from .geodesic import _reconstruct_path, place_frames, start_path

        A, B, K = self.A, self.B, self.K
        if self.start == "frames":
            start_positions = self.start_frames
        elif self.start in ("linear", "auto"):  # the classical start: linear blend of positions
            start_positions = None
        elif self.start == "half":
            start_positions = np.repeat(B[None], K + 1, axis=0)
            start_positions[: 1 + (K - 1) // 2] = A
        else:  # least-squares: the linear NRIC blend, reconstructed, which keeps rotations intact
            start_positions, _ = _reconstruct_path(start_path(self.zA, self.zB, K, "linear"), self.topo, A, B,
                                                   force_lsq=True)
        self.t_setup = time.perf_counter()
        frames_raw, self.sres = self._solve_nodal(start_positions, self.max_time)
        self.t_opt = time.perf_counter()
        self.frames = place_frames(frames_raw, A, B, self.topo)
        self.t_rec = time.perf_counter()
        self.success, self.message = self.sres.success, self.sres.message
        self.iters, self.nfac = self.sres.stats.n_iterations, self.sres.stats.n_factorizations
        self.solver_name = "newton"
        self.Z_report = to_nric(self.frames, self.topo)

    def result(self):
        """The :class:`InterpolationResult`, with energies from the output meshes (what is reported is what was
        written)."""
        from .geodesic import InterpolationResult

        Zf = torch.from_numpy(to_nric(self.frames, self.topo))
        with torch.no_grad():
            w = self.energy.value(Zf[:-1], Zf[1:], check=False).numpy()
            parts = self.energy.terms(Zf[:-1], Zf[1:], check=False)
        if not np.all(np.isfinite(w)):
            bad = int(np.flatnonzero(~np.isfinite(w))[0])
            self.success = False
            self.message += (f"; the energy of the written frames is not finite (step {bad} -> {bad + 1}: a "
                             "triangle collapsed or turned over)")
        history = [] if self.sres is None else list(self.sres.stats.history)
        if self.sres2 is not None:
            offset = history[-1]["iteration"] + 1 if history else 0
            history += [dict(h, iteration=h["iteration"] + offset) for h in self.sres2.stats.history]
        G = self.space.constraints().values(torch.from_numpy(np.ascontiguousarray(self.Z_report[1:-1]))).numpy() \
            if self.K > 1 else np.zeros(0)
        t_end = time.perf_counter()
        if not self.success:
            warnings.warn(f"interpolate: {self.message}", ConvergenceWarning, stacklevel=4)
        return InterpolationResult(
            vertices=self.frames, faces=self.topo.faces.copy(), z=np.asarray(self.Z_report), method=self.method,
            solver=self.solver_name, n_steps=self.K, path_energy=float(self.K * w.sum()), step_energies=w,
            max_integrability_violation=float(np.abs(G).max(initial=0.0)), success=bool(self.success),
            message=self.message, iterations=int(self.iters), n_factorizations=int(self.nfac),
            wall_time_s={"setup": self.t_setup - self.t0, "optimisation": self.t_opt - self.t_setup,
                         "reconstruction": self.t_rec - self.t_opt, "total": t_end - self.t0},
            settings=self.settings, solver_result=self.sres, step_energies_membrane=parts["membrane"].numpy(),
            step_energies_bending=parts["bending"].numpy(), history=history)


def _auto_start(solver, n_steps, problem):
    """``start="auto"`` of the geodesic: "multilevel" for the KKT solver from ``MULTILEVEL_MIN_STEPS`` (even) steps
    on shapes of ``MULTILEVEL_MIN_UNKNOWNS`` unknowns, else "linear".

    Measured (bench_frames, one run each, s): the 5186-vertex limb bent 120 degrees K = 8 129 -> 99.8, K = 16
    653 -> 443; the finger K = 8 29.3 -> 29.9, K = 16 143 -> 131, K = 32 285 -> 310; on small meshes the many small
    solves cost more than the Newton steps they save (the 121-vertex plate K = 16: 0.94 -> 1.19)."""
    from .multilevel import time_levels

    if solver != "kkt" or n_steps < MULTILEVEL_MIN_STEPS or len(time_levels(n_steps)) < 2 \
            or problem.n_free < MULTILEVEL_MIN_UNKNOWNS:
        return "linear"
    return "multilevel"


def _choose_linear_solver(requested, problem, backend="auto", max_memory=None):
    """The :class:`nric.linear_plan.LinearSolverPlan` of the KKT-Newton path solve: "direct" (the whole-path
    Cholesky factor) or "multigrid" (PCG with the V-cycle in time, :mod:`nric.time_multigrid`).

    Under "auto" without a budget the multigrid is not sized (a per-shape ordering and analysis and the block
    maps: 0.2 s on the finger, 0.75 s on the 2562-vertex sphere, for solves of seconds) where no size it could
    have changes the choice: the whole-path factor by the model of :mod:`nric.linear_plan` from the structure
    alone, with a margin for that model's error, is below the threshold that matters at this K (see
    :func:`nric.linear_plan.direct_is_certain`), and its predicted peak fits the default budget. The direct
    solver's own analysis then checks its exact factor against the budget (:func:`nric.linear_plan.confirm_direct`)."""
    from .linear_plan import direct_is_certain, plan_linear_solver

    nb = len(problem.free_shapes)
    if nb < 1:
        from .linear_plan import LinearSolverPlan

        return LinearSolverPlan("direct", "no inner shapes (multigrid needs them)" if requested == "multigrid"
                                else "no inner shapes", 0)
    structures = None
    if requested == "auto" and max_memory is None:
        structures = problem.structure_matrices()
        plan = direct_is_certain(problem, structures)
        if plan is not None:
            return plan
    return plan_linear_solver(problem, requested, backend, max_memory, structures=structures)


def _unknowns(topo, zA, zB, skip, skip_tol, skip_rings, isometric, settings, coordinate_scale=None):
    """``(free, constraint_vertices, note)`` of the NRIC path problem: which entries are solved for, the
    vertices whose conditions remain (None: all), and a message if nothing needs solving (``free`` None means
    all)."""
    from .path import free_indices
    from .region import DEFAULT_RINGS, region_of_change

    E = topo.n_edges
    if isometric:
        if not topo.simply_connected:
            raise NRICError("isometric=True needs a simply connected mesh (its result is exact only there; on "
                            f"this mesh, genus {topo.genus} with {topo.n_boundary_loops} boundary loops, the "
                            "refinement in positions would change the lengths)")
        gap = float(np.max(np.abs(zA[:E] - zB[:E]) / np.maximum(zA[:E], zB[:E])))
        if gap > 1e-6:
            raise NRICError(f"isometric=True needs ends with equal edge lengths (to 1e-6 relative); they differ by "
                            f"up to {gap:.3g} relative")
        return free_indices(topo, lengths=False), None, None
    if not skip:
        return None, None, None
    region = region_of_change(topo, zA, zB, rings=DEFAULT_RINGS if skip_rings is None else skip_rings,
                              skip_tol=skip_tol, coordinate_scale=coordinate_scale)
    settings["region"] = region.summary()
    if region.n_changed_edges == 0:
        if skip_tol is None:
            note = ("the ends have the same NRIC (equal, or a rigid motion apart): every inner shape is the "
                    "same, nothing to solve")
        else:
            note = (f"every edge of A and B agrees within skip_tol={skip_tol:g}: the inner shapes are held at A's "
                    "NRIC, not solved for (a smaller skip_tol, or skip=False, solves)")
        return None, None, note
    if region.n_free_edges > _REGION_WORTH * E:
        return None, None, None
    settings["region"]["held"] = True
    return free_indices(topo, edges=region.free_edges), region.constrained_vertices, None


def _midpoint_outcome(Z, result):
    """A start solve's path and what :func:`nric.multilevel.multilevel_start` reads of its result (small to send
    back from a worker process)."""
    return Z, SimpleNamespace(lam=getattr(result, "lam", None), success=bool(result.success),
                              stats=SimpleNamespace(n_iterations=int(result.stats.n_iterations)))


def _run_solver(problem, x0, solver, tol, max_iter, spd_backend, callback, max_time=None, start_only=False,
                spd=None, lam0=None):
    """The solve of an NRIC shape problem. A numerical failure mid-solve ends it inside the solver, at its best
    iterate with the statistics and history so far; only one before the first iterate (the start's own
    evaluation) gets here, and returns the start. Anything else (ZeroDivisionError, IndexError, an
    NRICInternalError) is a bug and propagates."""
    from .optim import augmented_lagrangian, kkt_newton
    from .optim.problem import NUMERICAL_ERRORS, failed_result

    run, iteration_limit = ((kkt_newton, "max_iter") if solver == "kkt" else (augmented_lagrangian, "max_outer"))
    kwargs = {"max_time": max_time}
    if spd is not None:
        kwargs["spd"] = spd
    if lam0 is not None and solver == "kkt":
        kwargs["lam0"] = lam0
    if start_only:
        kwargs.update(tol_constraint=1e-8, tol_optimality=1e-5)
    if tol is not None:
        kwargs["tol_optimality"] = tol
    if max_iter is not None:
        kwargs[iteration_limit] = max_iter
    try:
        return run(problem, x0, spd_backend=spd_backend, callback=callback, warn=False, **kwargs)
    except NUMERICAL_ERRORS as exc:
        return failed_result(x0, problem.objective(x0, 0), problem.m, exc)
