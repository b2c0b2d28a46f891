"""Time-discrete geodesics between two meshes in NRIC, and the baselines it is compared with.

``interpolate(A, B, F, n_steps)`` is the main entry point. Methods:

``"geodesic"``
    minimise the path energy ``K sum_s W[z_s, z_{s+1}]`` over the NRIC of the ``K - 1`` inner shapes subject to
    integrability ``G(z_k) = 0`` (the NRIC method of Sassen et al. 2020), then integrate each shape back to
    positions. Solvers: ``"kkt"`` (default; Newton on the KKT system, :func:`nric.optim.kkt_newton`) and
    ``"augmented-lagrangian"`` (the reference implementation's method, :func:`nric.optim.augmented_lagrangian`).
``"nodal"``
    the same energy minimised over vertex positions (the classical approach; rigid motions fixed by a gauge).
``"linear"``
    linear blend of the NRIC, each blend reconstructed by least squares.

References
----------
Sassen, Heeren, Hildebrandt, Rumpf. Geometric optimization using nonlinear rotation-invariant coordinates.
CAGD 77 (2020) 101829.
Heeren, Rumpf, Schröder, Wardetzky, Wirth. Exploring the geometry of the space of shells. CGF 33(5) (2014).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from .coords import to_nric
from .errors import ConvergenceWarning, MeshValidationError, NRICError
from .topology import Topology, check_same_connectivity

__all__ = ["interpolate", "InterpolationResult", "start_path", "place_frames", "path_energy"]

METHODS = ("geodesic", "linear", "nodal")
SOLVERS = ("kkt", "augmented-lagrangian")
STARTS = ("linear", "half", "least-squares")


@dataclass
class InterpolationResult:
    """A discrete path of ``n_steps + 1`` shapes from A to B.

    Attributes
    ----------
    vertices : (n_steps + 1, n_vertices, 3) float64 array
        Positions; ``vertices[0]`` is A and ``vertices[-1]`` is B, exactly as given.
    faces : (n_faces, 3) int64 array
    z : (n_steps + 1, 2 * n_edges) float64 array
        NRIC of every shape: the optimised values for the geodesic, the blend itself for ``"linear"`` (so its
        integrability violation is what is reported), those of the output meshes for ``"nodal"``.
    path_energy : float
        ``K * sum(step_energies)``.
    step_energies : (n_steps,) float64 array
        ``W[z_s, z_{s+1}]``, evaluated on the NRIC of the output meshes.
    max_integrability_violation : float
        ``max |G(z_k)|`` over the inner shapes of ``z``.
    step_energies_membrane, step_energies_bending : (n_steps,) float64 arrays
        The two summands of ``step_energies`` (bending already times the bending weight).
    history : list of dict
        One record per solver iteration: ``iteration``, ``f`` (objective), ``violation`` (max |G|),
        ``optimality`` (max |grad L|), ``time`` (seconds since the solve began); empty for ``"linear"``.
    factorization_backend : str or None
        The sparse factorisation backend the solve actually used (``"cvxopt"``, ``"superlu"``, ``"cholespy"``),
        None where no solver ran (``"linear"``, nothing to solve).
    """

    vertices: np.ndarray
    faces: np.ndarray
    z: np.ndarray
    method: str
    solver: str | None
    n_steps: int
    path_energy: float
    step_energies: np.ndarray
    max_integrability_violation: float
    success: bool
    message: str
    iterations: int
    n_factorizations: int
    wall_time_s: dict
    settings: dict = field(default_factory=dict)
    solver_result: object = None
    step_energies_membrane: np.ndarray | None = None
    step_energies_bending: np.ndarray | None = None
    history: list = field(default_factory=list)
    factorization_backend: str | None = None

    def __post_init__(self):
        if self.factorization_backend is None and self.solver_result is not None:
            stats = getattr(self.solver_result, "stats", None)
            self.factorization_backend = getattr(stats, "spd_backend", None)

    def report(self) -> dict:
        """Plain-JSON summary (the CLI's report file); a value that is not finite is written as ``null``
        (JSON has no NaN or Infinity; the message says why it is missing)."""
        n_edges = self.z.shape[1] // 2
        return _finite_or_null({
            "method": self.method,
            "solver": self.solver,
            "n_steps": self.n_steps,
            "n_vertices": int(self.vertices.shape[1]),
            "n_edges": int(n_edges),
            "n_faces": int(len(self.faces)),
            "path_energy": float(self.path_energy),
            "step_energies": [float(w) for w in self.step_energies],
            "step_energies_membrane": _floats(self.step_energies_membrane),
            "step_energies_bending": _floats(self.step_energies_bending),
            "max_integrability_violation": float(self.max_integrability_violation),
            "iterations": int(self.iterations),
            "n_factorizations": int(self.n_factorizations),
            "wall_time_s": {k: float(v) for k, v in self.wall_time_s.items()},
            "success": bool(self.success),
            "message": self.message,
            "factorization_backend": self.factorization_backend,
            "settings": self.settings,
            "history": [{k: float(v) if k != "iteration" else int(v) for k, v in h.items()
                         if k in _HISTORY_KEYS} for h in self.history],
        })


def _finite_or_null(value):
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_null(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


_HISTORY_KEYS = ("iteration", "f", "violation", "optimality", "time")


def _floats(values):
    return None if values is None else [float(v) for v in values]


# ---------------------------------------------------------------------------------------------- helpers
def start_path(z_start, z_end, n_steps: int, kind: str = "linear", *, topo=None, V_start=None, energy=None):
    """Initial NRIC path ``(n_steps + 1, 2E)``.

    ``"linear"``: ``z_k = (1 - k/K) z_0 + (k/K) z_K``. ``"half"``: the first ``floor((K-1)/2)`` inner shapes are
    ``z_0``, the rest ``z_K`` (the reference implementation's start). ``"least-squares"``: the linear blend with
    every inner shape replaced by the NRIC of its least-squares reconstruction (integrable), warm-started from the
    previous shape (needs ``topo`` and ``V_start``).
    """
    K = int(n_steps)
    z_start = np.asarray(z_start, np.float64)
    z_end = np.asarray(z_end, np.float64)
    t = (np.arange(K + 1) / K)[:, None]
    if kind == "linear":
        return (1 - t) * z_start + t * z_end
    if kind == "half":
        Z = np.repeat(z_end[None], K + 1, axis=0)
        Z[: 1 + (K - 1) // 2] = z_start
        return Z
    if kind == "least-squares":
        if topo is None or V_start is None:
            raise NRICError("start 'least-squares' needs topo and V_start")
        from .reconstruct import reconstruct

        Z = (1 - t) * z_start + t * z_end
        V_prev = np.asarray(V_start, np.float64)
        for k in range(1, K):  # loop over path steps
            rec = reconstruct(Z[k], topo, method="least_squares", V0=V_prev, like=V_start)
            V_prev = np.asarray(rec.V)
            Z[k] = to_nric(V_prev, topo)
        return Z
    raise NRICError(f"start must be one of {STARTS}, got {kind!r}")


def _kabsch(X, Y, weights=None):
    """Rotation ``R`` and translation ``t`` minimising ``sum w |X R + t - Y|^2`` (proper rotations only)."""
    w = np.ones(len(X)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    cx, cy = w @ X, w @ Y
    C = ((X - cx) * w[:, None]).T @ (Y - cy)
    U, _, Wt = np.linalg.svd(C)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Wt)) or 1.0])
    R = U @ D @ Wt
    return R, cy - cx @ R


def place_frames(frames, A, B, topo: Topology | None = None):
    """Rigidly place inner frames so the sequence plays smoothly from A to B.

    Frame ``k`` (``t = k/K``) is moved by the rigid motion that best fits it to the position blend
    ``(1 - t) A + t B``; that target moves continuously with ``t``, so consecutive frames do not jump. With
    ``topo``, every connected component is fitted on its own (NRIC do not fix how components sit relative to
    each other). The first and last frames are replaced by A and B exactly.
    """
    frames = np.array(frames, dtype=np.float64)
    K = len(frames) - 1
    out = frames.copy()
    labels = np.zeros(len(A), np.int64) if topo is None else topo.vertex_components
    groups = [np.flatnonzero(labels == c) for c in range(int(labels.max()) + 1)]
    for k in range(1, K):  # loop over path steps
        t = k / K
        target = (1 - t) * A + t * B
        for sel in groups:  # loop over components
            R, tr = _kabsch(frames[k][sel], target[sel])
            out[k][sel] = frames[k][sel] @ R + tr
    out[0] = A
    out[-1] = B
    return out


def path_energy(vertices, topo: Topology, *, bending_weight=1e-3, mu=1.0, lam=1.0):
    """``(path_energy, step_energies)`` of a sequence of meshes ``(K + 1, n_vertices, 3)``."""
    from .energies import ShellEnergy

    V = np.asarray(vertices, np.float64)
    K = len(V) - 1
    Z = torch.from_numpy(to_nric(V, topo))
    energy = ShellEnergy(topo, bending_weight=bending_weight, mu=mu, lam=lam)
    with torch.no_grad():
        w = energy.value(Z[:-1], Z[1:], check=False).numpy()
    return float(K * w.sum()), w


def _validate_pair(A, B, F):
    A = np.asarray(A)
    B = np.asarray(B)
    for name, V in (("A", A), ("B", B)):
        if V.ndim != 2 or V.shape[1] != 3:
            raise MeshValidationError(f"{name}: expected vertex positions of shape (n_vertices, 3), got {V.shape}")
        if not np.all(np.isfinite(V)):
            bad = int(np.flatnonzero(~np.isfinite(V).all(1))[0])
            raise MeshValidationError(f"{name}: coordinates must be finite, vertex {bad} is {V[bad].tolist()}")
    if len(A) != len(B):
        check_same_connectivity(F, F, len(A), len(B))
    topo = Topology.from_faces(F, len(A), name="F")
    return np.asarray(A, np.float64), np.asarray(B, np.float64), topo


# ---------------------------------------------------------------------------------------------- main entry
def interpolate(
    A,
    B,
    F,
    n_steps: int,
    *,
    method: str = "geodesic",
    solver: str = "kkt",
    start: str = "linear",
    bending_weight: float | None = None,
    mu: float = 1.0,
    lam: float = 1.0,
    tol: float | None = None,
    max_iter: int | None = None,
    spd_backend: str = "auto",
    progress=None,
    bending_ratio: float | None = None,
    max_time: float | None = None,
    skip: bool = True,
    skip_tol: float | None = None,
    skip_rings: int | None = None,
    isometric: bool = False,
) -> InterpolationResult:
    """Interpolate mesh A to mesh B (same faces ``F``) by ``n_steps`` segments.

    Parameters
    ----------
    A, B : (n_vertices, 3) float arrays
        End shapes in correspondence.
    F : (n_faces, 3) int array
        The faces of *both* ends: A and B share one connectivity by construction, so only their vertex counts
        can be checked here. Meshes read from two files are checked against each other (faces and counts) by
        :func:`nric.io.load_meshes`, which is what ``nric interpolate`` uses.
    n_steps : int
        Number of segments ``K >= 1``; the result holds ``K + 1`` shapes.
    method : {"geodesic", "linear", "nodal"}
    solver : {"kkt", "augmented-lagrangian"}
        For ``method="geodesic"``. ``"kkt"`` also solves the nodal problem (as unconstrained Newton).
    start : {"linear", "half", "least-squares"} or (n_steps + 1, n_vertices, 3) array
        Initial path for the geodesic solvers: linear blend (of NRIC for ``"geodesic"``, of positions for
        ``"nodal"``), the reference code's half/half start, the linear NRIC blend reconstructed by least
        squares (for ``"nodal"`` too: a start that keeps large rotations intact), or the frames of a path (a
        converged one restarts in 0-1 iterations).
    bending_weight, mu, lam : float
        Energy parameters (Sassen et al. 2020, Sec. 5): ``W = W_mem(mu, lam) + bending_weight * W_bend``.
        Default bending weight: the paper's 1e-3 for meshes of about unit size, scaled with the squared size
        otherwise, so units do not change the result (:mod:`nric.regime`).
    bending_ratio : float, optional
        The bending weight in scale-free form, ``bending_weight / mean_edge_length(A)^2`` (instead of
        ``bending_weight``). The ratio used is reported either way; outside ``[1e-9, 10]`` a warning says
        that membrane or bending dominates.
    tol : float, optional
        Optimality tolerance (relative to the problem's gradient scale); constraint tolerance is ``1e-11``.
    max_iter : int, optional
    max_time : float, optional
        Wall-clock limit of the solver in seconds (it then stops with ``success=False``).
    skip : bool
        Solve only where the ends differ (:mod:`nric.region`): edges that are equal in A and B (to rounding, or
        within ``skip_tol``) beyond ``skip_rings`` vertex rings of the changed ones are held at their common
        value (``method="geodesic"``). Identical ends, or ends that differ by a rigid motion, need no solve.
        ``False`` solves for everything (``--full``).
    skip_tol : float, optional
        Edges whose lengths agree to ``skip_tol`` (relative) and angles to ``skip_tol`` (radians) count as
        unchanged (default: to rounding). Trades accuracy for time.
    skip_rings : int, optional
        Width of the buffer around the changed edges (default :data:`nric.region.DEFAULT_RINGS`).
    isometric : bool
        The reference implementation's isometric geodesic: every length held at its value in A (the ends must
        have equal lengths to 1e-6 relative), optimised over the dihedral angles only.
    spd_backend : {"auto", "cvxopt", "cholespy", "superlu"}
        Sparse Cholesky used by the solvers (see :class:`nric.linalg.SPDSolver`).
    progress : callable(dict), optional
        Called after every solver iteration with the iteration record.

    Returns
    -------
    InterpolationResult
    """
    from .energies import ShellEnergy

    t0 = time.perf_counter()
    if method not in METHODS:
        raise NRICError(f"method must be one of {METHODS}, got {method!r}")
    if solver not in SOLVERS:
        raise NRICError(f"solver must be one of {SOLVERS}, got {solver!r}")
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
        raise NRICError(f"n_steps must be an integer >= 1, got {n_steps!r}")
    n_steps = int(n_steps)
    if not all(np.isfinite([mu, lam])) or mu <= 0 or lam < 0:
        raise NRICError(f"need finite mu > 0, lam >= 0; got {mu}, {lam}")
    if max_time is not None and not (np.isfinite(max_time) and max_time > 0):
        raise NRICError(f"max_time must be a positive number of seconds, got {max_time!r}")
    if tol is not None and not (np.isfinite(tol) and tol > 0):
        raise NRICError(f"tol must be a positive number, got {tol!r}")
    if max_iter is not None and (isinstance(max_iter, bool) or int(max_iter) != max_iter or max_iter < 1):
        raise NRICError(f"max_iter must be an integer >= 1, got {max_iter!r}")
    start_frames = None
    if isinstance(start, str):
        if start not in STARTS:
            raise NRICError(f"start must be one of {STARTS} or an array of frames, got {start!r}")
    else:
        try:
            start_frames = np.asarray(start, np.float64)
        except (TypeError, ValueError):
            raise NRICError(f"start: expected {STARTS} or an array of frames, got {start!r}") from None
        if start_frames.shape != (n_steps + 1, np.shape(A)[0], 3) or not np.all(np.isfinite(start_frames)):
            raise NRICError(f"start: expected {STARTS} or finite frames of shape {(n_steps + 1, np.shape(A)[0], 3)}, "
                             f"got an array of shape {start_frames.shape}")
        start = "frames"
    if start_frames is not None and method == "linear":
        raise NRICError("start frames apply to method='geodesic' or 'nodal'; method='linear' has no start")
    if isometric and method != "geodesic":
        raise NRICError(f"isometric=True applies to method='geodesic' only, got method={method!r}")
    if method != "geodesic" and solver != "kkt":
        warnings.warn(f"interpolate: solver={solver!r} applies to method='geodesic' only; method={method!r} "
                      "uses Newton's method", UserWarning, stacklevel=2)
    A, B, topo = _validate_pair(A, B, F)
    from .regime import VALIDATED_BENDING_RATIOS, bending_ratio as ratio_of, resolve_bending_weight

    for name, value in (("bending_weight", bending_weight), ("bending_ratio", bending_ratio)):
        if isinstance(value, bool):
            raise NRICError(f"{name} must be a number, got {value!r}")
    bending_weight, weight_source = resolve_bending_weight(A, B, topo.edges, bending_weight, bending_ratio)
    ratio = ratio_of(bending_weight, A, topo.edges)
    lo, hi = VALIDATED_BENDING_RATIOS
    if bending_weight > 0 and not lo <= ratio <= hi:
        regime = ("membrane-dominated: the dihedral angles are fixed by integrability alone" if ratio < lo else
                  "bending-dominated: the inner shapes may collapse triangles to lower the bending energy")
        warnings.warn(f"interpolate: bending ratio {ratio:.3g} (bending_weight {bending_weight:.3g} / mean edge "
                      f"length^2) is outside [{lo:g}, {hi:g}], {regime}", UserWarning, stacklevel=2)
    settings = {"start": start, "bending_weight": bending_weight, "bending_weight_source": weight_source,
                "bending_ratio": ratio, "mu": mu, "lambda": lam, "tol": tol, "max_iter": max_iter,
                "max_time": max_time, "skip": bool(skip), "skip_tol": skip_tol, "isometric": bool(isometric)}
    energy = ShellEnergy(topo, bending_weight=bending_weight, mu=mu, lam=lam)
    zA, zB = to_nric(A, topo), to_nric(B, topo)
    callback = None if progress is None else (lambda it, x, info: progress(info))
    sres2 = None  # the refinement in positions, for meshes that are not simply connected

    if method == "linear":
        Z = start_path(zA, zB, n_steps, "linear")
        t_setup = time.perf_counter()
        t_opt = t_setup
        frames, rec_ok = _reconstruct_path(Z, topo, A, B, force_lsq=True)
        t_rec = time.perf_counter()
        success, message, iters, nfac, solver_name, sres = rec_ok, (
            "linear blend reconstructed by least squares" if rec_ok else
            "least-squares reconstruction did not converge for some blends"), 0, 0, None, None
        Z_report = Z  # the blend itself, so its integrability violation is reported
    elif method == "geodesic":
        from .integrability import Integrability
        from .path import NRICPathProblem

        scale = float(max(np.abs(A).max(initial=0.0), np.abs(B).max(initial=0.0)))
        free, constraints, skip_note = _unknowns(topo, zA, zB, skip, skip_tol, skip_rings, isometric, settings, scale)
        problem = NRICPathProblem(topo, energy, zA, zB, n_steps, constraints, free=free, z_held=zA)
        Z0 = to_nric(start_frames, topo) if start_frames is not None else \
            start_path(zA, zB, n_steps, start, topo=topo, V_start=A)
        x0 = problem.x_from_path(Z0)
        t_setup = time.perf_counter()
        if problem.n == 0 or skip_note:
            sres = None
            # Nothing to solve: every inner shape is the common NRIC (a given start path is not the answer).
            x = problem.x_from_path(start_path(zA, zB, n_steps, "linear")) if skip_note else x0
            success, iters, nfac = True, 0, 0
            message = skip_note or "no inner shapes (n_steps = 1)"
        else:
            # On annuli and tori the NRIC path is only the start of the refinement in positions below: a
            # looser tolerance there is enough (the refinement decides the accuracy).
            start_only = not topo.simply_connected
            sres = _run_solver(problem, x0, solver, tol, max_iter, spd_backend, callback, max_time,
                               start_only=start_only)
            x = sres.x
            success, message = sres.success, sres.message
            iters, nfac = sres.stats.n_iterations, sres.stats.n_factorizations
        Z = problem.path(x).numpy()
        t_opt = time.perf_counter()
        solver_name = solver
        if topo.simply_connected:
            frames, rec_ok = _reconstruct_path(Z, topo, A, B)
            Z_report = Z
            if not rec_ok:
                success = False
                message += "; some shapes could not be reconstructed exactly"
        else:
            # Vertex integrability does not make NRIC a mesh's on annuli or tori (the holonomy around their
            # loops is free), so the NRIC geodesic is only a start: reconstruct it by least squares and finish
            # with the nodal solver, which is exact for every topology and converges fast from there.
            from .nodal_path import solve_nodal_geodesic

            warnings.warn("interpolate: the mesh is not simply connected (genus "
                          f"{topo.genus}, {topo.n_boundary_loops} boundary loops); the NRIC geodesic is refined "
                          "in vertex positions", UserWarning, stacklevel=2)
            start_frames, _ = _reconstruct_path(Z, topo, A, B, force_lsq=True)
            left = None if max_time is None else max(max_time - (time.perf_counter() - t_setup), 1.0)
            frames_raw, sres2 = solve_nodal_geodesic(topo, A, B, n_steps, bending_weight=bending_weight, mu=mu,
                                                     lam=lam, tol=tol, max_iter=max_iter, spd_backend=spd_backend,
                                                     callback=callback, start=start_frames, max_time=left)
            frames, rec_ok = place_frames(frames_raw, A, B, topo), True
            Z_report = to_nric(frames, topo)
            success = sres2.success  # the refinement is the answer; the NRIC phase only started it
            message = f"NRIC: {message}; refined in positions (not simply connected): {sres2.message}"
            iters += sres2.stats.n_iterations
            nfac += sres2.stats.n_factorizations
            solver_name = f"{solver}+nodal"
        t_rec = time.perf_counter()
    else:  # nodal
        from .nodal_path import solve_nodal_geodesic

        if start == "frames":
            start_positions = start_frames
        elif start == "linear":  # the classical start: linear blend of positions
            start_positions = None
        elif start == "half":
            start_positions = np.repeat(B[None], n_steps + 1, axis=0)
            start_positions[: 1 + (n_steps - 1) // 2] = A
        elif start == "least-squares":  # the linear NRIC blend, reconstructed: keeps rotations intact
            start_positions, _ = _reconstruct_path(start_path(zA, zB, n_steps, "linear"), topo, A, B,
                                                   force_lsq=True)
        else:
            raise NRICError(f"start must be one of {STARTS}, got {start!r}")
        t_setup = time.perf_counter()
        frames_raw, sres = solve_nodal_geodesic(topo, A, B, n_steps, bending_weight=bending_weight, mu=mu,
                                                lam=lam, tol=tol, max_iter=max_iter, spd_backend=spd_backend,
                                                callback=callback, start=start_positions, max_time=max_time)
        t_opt = time.perf_counter()
        frames = place_frames(frames_raw, A, B, topo)
        t_rec = time.perf_counter()
        success, message = sres.success, sres.message
        iters, nfac = sres.stats.n_iterations, sres.stats.n_factorizations
        solver_name = "newton"
        Z_report = to_nric(frames, topo)

    # Energies from the output meshes, so what is reported is what was written.
    Zf = torch.from_numpy(to_nric(frames, topo))
    with torch.no_grad():
        w = energy.value(Zf[:-1], Zf[1:], check=False).numpy()
        parts = energy.terms(Zf[:-1], Zf[1:], check=False)
    if not np.all(np.isfinite(w)):
        bad = int(np.flatnonzero(~np.isfinite(w))[0])
        success = False
        message += (f"; the energy of the written frames is not finite (step {bad} -> {bad + 1}: a triangle "
                    "collapsed or turned over)")
    history = [] if sres is None else list(sres.stats.history)
    if sres2 is not None:
        offset = history[-1]["iteration"] + 1 if history else 0
        history += [dict(h, iteration=h["iteration"] + offset) for h in sres2.stats.history]
    from .integrability import Integrability

    G = Integrability(topo).values(torch.from_numpy(np.ascontiguousarray(Z_report[1:-1]))).numpy() \
        if n_steps > 1 else np.zeros(0)
    max_violation = float(np.abs(G).max(initial=0.0))
    t_end = time.perf_counter()
    if not success:
        warnings.warn(f"interpolate: {message}", ConvergenceWarning, stacklevel=2)
    return InterpolationResult(
        vertices=frames,
        faces=topo.faces.copy(),
        z=np.asarray(Z_report),
        method=method,
        solver=solver_name,
        n_steps=n_steps,
        path_energy=float(n_steps * w.sum()),
        step_energies=w,
        max_integrability_violation=max_violation,
        success=bool(success),
        message=message,
        iterations=int(iters),
        n_factorizations=int(nfac),
        wall_time_s={"setup": t_setup - t0, "optimisation": t_opt - t_setup, "reconstruction": t_rec - t_opt,
                     "total": t_end - t0},
        settings=settings,
        solver_result=sres,
        step_energies_membrane=parts["membrane"].numpy(),
        step_energies_bending=parts["bending"].numpy(),
        history=history,
    )


def _unknowns(topo, zA, zB, skip, skip_tol, skip_rings, isometric, settings, coordinate_scale=None):
    """``(free, constraints, note)`` of the NRIC path problem: which entries are solved for, the conditions
    that remain, and a message if nothing needs solving (``free`` None means all)."""
    from .integrability import Integrability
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
        return free_indices(topo, lengths=False), Integrability(topo), None
    if not skip:
        return None, Integrability(topo), None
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
        return None, Integrability(topo), note
    if region.n_free_edges > _REGION_WORTH * E:
        return None, Integrability(topo), None
    settings["region"]["held"] = True
    return (free_indices(topo, edges=region.free_edges),
            Integrability(topo, vertices=region.constrained_vertices), None)


# Restricted solves only while the free part is at most this fraction of the edges (else the full problem: the
# energy and reconstruction cost of the whole mesh is paid either way, so a large free part saves little).
_REGION_WORTH = 0.5


def _run_solver(problem, x0, solver, tol, max_iter, spd_backend, callback, max_time=None, start_only=False):
    """The solve of the NRIC path problem. A numerical failure mid-solve ends it inside the solver, at its best
    iterate with the statistics and history so far; only one before the first iterate (the start's own
    evaluation) gets here, and returns the start. Anything else (ZeroDivisionError, IndexError, an
    NRICInternalError) is a bug and propagates."""
    from .optim.problem import NUMERICAL_ERRORS, failed_result

    try:
        return _run_solver_unguarded(problem, x0, solver, tol, max_iter, spd_backend, callback, max_time,
                                     start_only)
    except NUMERICAL_ERRORS as exc:
        return failed_result(x0, problem.objective(x0, 0), problem.m, exc)


def _run_solver_unguarded(problem, x0, solver, tol, max_iter, spd_backend, callback, max_time, start_only):
    from .optim import augmented_lagrangian, kkt_newton

    run, iteration_limit = ((kkt_newton, "max_iter") if solver == "kkt" else (augmented_lagrangian, "max_outer"))
    kwargs = {"max_time": max_time}
    if start_only:
        kwargs.update(tol_constraint=1e-8, tol_optimality=1e-5)
    if tol is not None:
        kwargs["tol_optimality"] = tol
    if max_iter is not None:
        kwargs[iteration_limit] = max_iter
    return run(problem, x0, spd_backend=spd_backend, callback=callback, warn=False, **kwargs)


def _reconstruct_path(Z, topo, A, B, force_lsq=False, integrable_tol=1e-8):
    """Positions of every shape of an NRIC path, rigidly placed; ends are A and B exactly.

    Returns ``(frames, ok)``; ``ok`` is False where a least-squares reconstruction did not converge or gave
    positions that are not finite. Such a shape is never written as NaN: the shape before it takes its place,
    and a warning names every shape replaced so (the callers then report ``success=False``).
    """
    from .integrability import Integrability
    from .reconstruct import reconstruct

    K = len(Z) - 1
    frames = np.empty((K + 1, topo.n_vertices, 3))
    frames[0], frames[-1] = A, B
    ok = True
    integ = Integrability(topo)
    V_prev = A
    replaced = []
    for k in range(1, K):  # loop over path steps
        zk = Z[k]
        viol = float(np.abs(integ.values(torch.from_numpy(np.ascontiguousarray(zk))).numpy()).max(initial=0.0))
        if not force_lsq and viol <= integrable_tol:
            rec = reconstruct(zk, topo, method="frames", like=A)
        else:
            rec = reconstruct(zk, topo, method="least_squares", V0=V_prev, like=A)
            ok = ok and bool(rec.success)
        V_k = np.asarray(rec.V, np.float64)
        if not np.all(np.isfinite(V_k)):
            # Never write NaN: keep the previous shape, and say so below.
            V_k, ok = V_prev.copy(), False
            replaced.append(k)
        V_prev = V_k
        frames[k] = V_prev
    if replaced:
        # Not a ConvergenceWarning: the CLI folds those into its closing "did not converge" line, and a frame that
        # is a copy of its neighbour must be said on its own.
        shown = ", ".join(map(str, replaced[:10])) + (f" and {len(replaced) - 10} more" if len(replaced) > 10 else "")
        warnings.warn(f"interpolate: the reconstruction of shape{'s' if len(replaced) > 1 else ''} {shown} (of 0 "
                      f"to {K}) gave positions that are not finite; each is replaced by the shape before it",
                      RuntimeWarning, stacklevel=3)
    return place_frames(frames, A, B, topo), ok
