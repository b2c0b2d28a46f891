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
from .errors import NRICError
from .space import METHODS, SOLVERS, STARTS  # noqa: F401 (the option names, defined with their checks)
from .topology import Topology

__all__ = ["interpolate", "InterpolationResult", "start_path", "place_frames", "path_energy"]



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
            # iterations that reused the factorisation of the one before (kkt_newton's chord steps)
            "n_chord_steps": int(getattr(getattr(self.solver_result, "stats", None), "n_chord_steps", 0)),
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


# ---------------------------------------------------------------------------------------------- main entry
def interpolate(
    A,
    B,
    F,
    n_steps: int,
    *,
    method: str = "geodesic",
    solver: str = "kkt",
    start: str = "auto",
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
    linear_solver: str = "auto",
    max_memory: float | None = None,
) -> InterpolationResult:
    """Interpolate mesh A to mesh B (same faces ``F``) by ``n_steps`` segments.

    ``ShapeSpace(F).interpolate(A, B, n_steps, ...)`` (:class:`nric.space.ShapeSpace`): make the space once to
    interpolate several pairs of one connectivity, and the later calls of one pattern skip the set-up.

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
    start : {"auto", "linear", "half", "least-squares", "multilevel"} or (n_steps + 1, n_vertices, 3) array
        Initial path for the geodesic solvers. ``"auto"`` (default): ``"multilevel"`` for ``solver="kkt"`` of
        ``method="geodesic"`` from K = 8 (even) steps on shapes of at least 10000 unknowns (about 2000 vertices),
        where it was measured to pay (the report's ``settings["start"]`` says which ran), ``"linear"`` otherwise;
        linear blend (of NRIC for ``"geodesic"``, of positions for
        ``"nodal"``), the reference code's half/half start, the linear NRIC blend reconstructed by least
        squares (for ``"nodal"`` too: a start that keeps large rotations intact), ``"multilevel"``
        (``method="geodesic"``: the geodesic of at most 4 steps, refined ``K -> ceil(K/2) -> ...`` by geodesic
        midpoints of neighbouring shapes, :mod:`nric.multilevel`; fewer full-size Newton steps), or the frames
        of a path (a converged one restarts in 0-1 iterations).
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
    linear_solver : {"auto", "direct", "multigrid"}
        How ``solver="kkt"`` solves its KKT systems: ``"direct"``, one Cholesky factor of the whole path's
        matrix (memory about ``(K - 1)^1.8``); ``"multigrid"``, PCG with a V-cycle in time over per-shape
        factors (:mod:`nric.time_multigrid`: memory linear in K, 5-8 iterations per solve for K = 4..32).
        ``"auto"`` (default) sizes both before factorising (:mod:`nric.linear_plan`): direct while its factor
        is small (under 0.25 GB) or less than 3 times the per-shape factors together, multigrid beyond (from
        K = 7) or where the direct factor does not fit ``max_memory``. The report's ``settings`` say which
        ran, why, and the predicted peaks (``linear_solver``, ``linear_solver_reason``, ``memory``).
    max_memory : float, optional
        GB this process may reach at its peak (default: what it holds now plus 80 % of the memory available).
        A linear solver predicted not to fit is not started; when none fits, :class:`nric.memory.MemoryBudgetError`
        (an :class:`NRICError`) says what each needs, before any large allocation. Applies to
        ``solver="kkt"`` of ``method="geodesic"``.
    progress : callable(dict), optional
        Called after every solver iteration with the iteration record.

    Returns
    -------
    InterpolationResult
        ``wall_time_s["setup"]`` includes making the space (topology) and the set-up of the problem
        (structures, fill-reducing ordering, symbolic analysis).
    """
    from .space import ShapeSpace, check_interpolate_options, check_shapes

    t0 = time.perf_counter()
    options = {"method": method, "solver": solver, "start": start, "bending_weight": bending_weight,
               "bending_ratio": bending_ratio, "mu": mu, "lam": lam, "tol": tol, "max_iter": max_iter,
               "max_time": max_time, "skip_tol": skip_tol, "skip_rings": skip_rings, "isometric": isometric,
               "linear_solver": linear_solver, "max_memory": max_memory}
    check_interpolate_options(n_steps, **options)  # before the meshes: the first error is the options'
    A, B = check_shapes(A, B)
    space = ShapeSpace(F, n_vertices=len(A), mu=mu, lam=lam, spd_backend=spd_backend)
    return space.interpolate(A, B, n_steps, progress=progress, skip=skip, _t0=t0, **options)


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
