"""Discrete parallel transport along a path of shapes (the pole ladder), and the analogy built on it.

Every operation here works on shapes, not on tangent vectors: a *variation* at a shape ``z`` is represented by
its *tip*, a shape near ``z`` (``z + eps v`` for an NRIC difference ``v``, or a given mesh), and the one primitive
is the **reflection through a midpoint**: given shapes ``p`` and ``m``, the shape ``q`` such that ``m`` is the
discrete geodesic midpoint of ``p .. q`` (one step of the discrete exponential map, ``n_steps = 2``). ``q`` solves
the Euler-Lagrange equations of the 2-step path ``p, m, q`` at its middle shape, with ``q`` integrable:

    d/dm (W[p, m] + W[m, q]) + J(m)^T lam = 0        (every free entry of m: lengths, interior dihedrals)
    G(q) = 0

unknowns ``q`` (free entries) and ``lam`` (one multiplier per integrability condition of ``m``): one step of
the discrete exponential map (Rumpf and Wirth 2015), solved by :class:`nric.calculus.StepSolver` (Newton with a
sparse LU of ``[[D_1 D_2 W[m, q], -J(m)^T], [J(q), 0]]``; closed surfaces handled there).

**Pole ladder** (Lorenzi and Pennec 2013): to carry the tip ``p_k`` at ``z_k`` to ``z_{k+1}``, reflect it through
the midpoint ``m_k`` of the segment ``z_k .. z_{k+1}`` (a 2-step geodesic, :meth:`ShapeSpace.interpolate` with
``n_steps = 2``). In flat space that gives ``z_{k+1} - (p_k - z_k)``: the tip of ``-v`` at ``z_{k+1}``. The
textbook ladder reflects once more, through ``z_{k+1}``, to get ``+v`` back; reflecting the tip of ``-v``
through the next midpoint is the same rung applied to ``-v``, exactly (the tip of ``-v`` *is* that shape), so
the reflections through the nodes are left out and only one, through the last node, is added when the number
of rungs is odd. That halves the cost: one midpoint and one reflection per segment. The pole ladder is exact in
symmetric spaces and of third order otherwise (Pennec 2018). An NRIC difference ``v`` is carried as the two
tips ``z_0 +- eps v`` (the midpoints are shared) and returned as their central difference over ``2 eps``: linear
in ``v`` up to ``O(eps^2)``.

Segments whose ends have the same NRIC (equal to rounding, as :func:`nric.region.region_of_change` counts them:
equal shapes or a rigid motion apart) are not rungs: transport along them is the identity. So transport along a
constant path returns the variation, and a zero variation (tip = the shape itself) is carried to zero exactly:
the reflection of a segment's first shape through its midpoint is its second shape by construction.

**Transfer** (the analogy ``A : B = C : D``): the first step ``z_1`` of the geodesic ``A -> B`` in ``K`` steps is
the tip of ``log_A(B) / K``; it is carried along the geodesic ``A -> C`` (``K`` steps) by the pole ladder and
shot from ``C`` by ``K - 1`` reflections (the discrete exponential map, ``z_{k+1}`` = reflection of
``z_{k-1}`` through ``z_k``), whose last shape is ``D``. ``transfer(A, B, A)`` is ``B``: the path ``A -> A`` is
constant, and shooting the first step of a discrete geodesic reproduces it (its inner shapes satisfy exactly
the equations each reflection solves).

References
----------
Lorenzi, Pennec. Efficient parallel transport of deformations in time series of images: from Schild's to pole
ladder. J Math Imaging Vis 50 (2014) 5-17.
Pennec. Parallel transport with pole ladder: a third order scheme in affine connection spaces which is exact in
affine symmetric spaces. arXiv:1805.11436 (2018).
Rumpf, Wirth. Variational time discretization of geodesic calculus. IMA J. Numer. Anal. 35(3) (2015).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from .errors import ConvergenceWarning, NRICError

__all__ = ["TransferResult", "TransportResult", "reflect", "shoot", "transfer", "transport"]

# Default size of a variation's tips: their largest change of a length (relative to the mean edge length) or of
# an angle (radians). The central difference of the two tips is linear in v to O(eps^2); a reflection's rounding
# floor, relative to its gradient scale, is about 1e-14 / eps (measured on a 4 x 4 sheet and the plate: 1.2e-12
# and 2.6e-13 at 1e-2, 1.3e-10 and 2.0e-11 at 1e-4), against the step's tolerance 1e-10.
DEFAULT_EPS = 1e-2


@dataclass
class _Step:
    q: np.ndarray
    success: bool
    message: str
    iterations: int


# ---------------------------------------------------------------------------------------------- the primitive
def reflect(space, p, m, *, energy=None, stepper=None) -> _Step:
    """The shape ``q`` such that ``m`` is the discrete geodesic midpoint of ``p .. q`` (see the module docstring).

    One step of the discrete exponential map, :meth:`nric.calculus.StepSolver.step` (Newton with a sparse LU,
    started from the flat reflection ``2 m - p``, iterated to the precision floor; on closed surfaces the six
    redundant integrability conditions per component are dropped there).

    Parameters
    ----------
    space : ShapeSpace
    p : (2 * n_edges,) float64 array
        The first shape (need not be integrable: it is only an undeformed argument of ``W``).
    m : (2 * n_edges,) float64 array
        The midpoint (integrable).
    energy : ShellEnergy
        The energy of the paths (:meth:`ShapeSpace.energy`); or give ``stepper``.
    stepper : nric.calculus.StepSolver, optional
        A step solver of this space and energy, reused across reflections.

    Returns
    -------
    _Step
        ``q``, ``success``, ``message``, ``iterations``.
    """
    p = np.asarray(p, np.float64)
    m = np.asarray(m, np.float64)
    if np.array_equal(p, m):  # W[m, m] has zero gradients: q = m with lam = 0 solves the equations exactly
        return _Step(m.copy(), True, "the shape is the midpoint: its reflection is itself", 0)
    if stepper is None:
        from .calculus import StepSolver

        stepper = StepSolver(space, energy)
    q, _, info = stepper.step(p, m)
    return _Step(q, bool(info["converged"]), info["message"], int(info["iterations"]))


def shoot(space, z0, z1, n_steps: int, *, energy=None, stepper=None):
    """The discrete exponential map: ``z_0 .. z_K`` with ``z_{k+1}`` the reflection of ``z_{k-1}`` through ``z_k``.

    Returns ``(Z, success, message, iterations)``, ``Z`` of shape ``(n_steps + 1, 2 * n_edges)`` (after a step
    that did not converge, its best iterate repeated).
    """
    if stepper is None:
        from .calculus import StepSolver

        stepper = StepSolver(space, energy)
    K = int(n_steps)
    Z = np.empty((K + 1, len(z0)))
    Z[0], Z[1] = z0, z1
    iterations = 0
    for k in range(1, K):  # loop over steps
        step = reflect(space, Z[k - 1], Z[k], stepper=stepper)
        Z[k + 1] = step.q
        iterations += step.iterations
        if not step.success:
            Z[k + 2:] = step.q
            return Z, False, f"step {k + 1} of {K}: {step.message}", iterations
    return Z, True, f"shot {K} steps", iterations


# ---------------------------------------------------------------------------------------------- paths
def _path_arrays(space, path, bending_weight=None, bending_ratio=None):
    """``(V, Z, settings)`` of a path given as an InterpolationResult or as positions ``(K + 1, n_vertices, 3)``.

    The energy of a result is the one it was solved with; for positions it is resolved from the first and last
    shapes (as :meth:`ShapeSpace.interpolate` resolves it from its ends). Dihedrals of positions are unwrapped
    along the path so a hinge turning through +-pi does not jump by 2 pi between shapes.
    """
    topo = space.topo
    if hasattr(path, "vertices") and hasattr(path, "z"):
        V = np.asarray(path.vertices, np.float64)
        Z = np.asarray(path.z, np.float64)
        s = dict(getattr(path, "settings", {}) or {})
        if bending_weight is None and bending_ratio is None and "bending_weight" in s:
            bending_weight = s["bending_weight"]
        settings = {"bending_weight": bending_weight, "mu": s.get("mu", space.mu), "lambda": s.get("lambda", space.lam)}
    else:
        try:
            V = np.asarray(path, np.float64)
        except (TypeError, ValueError):
            raise NRICError(f"path: expected an InterpolationResult or positions (n_shapes, n_vertices, 3), got "
                            f"{type(path).__name__}") from None
        Z = None
        settings = {"bending_weight": bending_weight, "mu": space.mu, "lambda": space.lam}
    if V.ndim != 3 or V.shape[1:] != (topo.n_vertices, 3) or len(V) < 2:
        raise NRICError(f"path: expected positions of shape (n_shapes >= 2, {topo.n_vertices}, 3), got {V.shape}")
    if not np.all(np.isfinite(V)):
        raise NRICError("path: positions must be finite")
    if Z is None:
        Z = space.nric(V)
        E = topo.n_edges
        Z[:, E:] = np.unwrap(Z[:, E:], axis=0)
    if Z.shape != (len(V), 2 * topo.n_edges):
        raise NRICError(f"path: z has shape {Z.shape}, expected {(len(V), 2 * topo.n_edges)}")
    resolved = space.resolve_weight(V[0], V[-1], settings["bending_weight"], bending_ratio)
    settings.update(resolved)
    return V, Z, settings


def _positions(X, name, n_vertices):
    """``X`` as float64 ``(n_vertices, 3)`` finite positions, else an error naming the argument."""
    from .errors import MeshValidationError

    try:
        X = np.asarray(X, np.float64)
    except (TypeError, ValueError):
        raise MeshValidationError(f"{name}: expected vertex positions (n_vertices, 3), got {type(X).__name__}") from None
    if X.shape != (n_vertices, 3):
        raise MeshValidationError(f"{name}: expected vertex positions of shape ({n_vertices}, 3) (the space's "
                                  f"vertices), got {X.shape}")
    if not np.all(np.isfinite(X)):
        bad = int(np.flatnonzero(~np.isfinite(X).all(1))[0])
        raise MeshValidationError(f"{name}: coordinates must be finite, vertex {bad} is {X[bad].tolist()}")
    return X


def _check_simply_connected(space, what):
    topo = space.topo
    if not topo.simply_connected:
        # Vertex integrability makes NRIC a mesh's only there (the holonomy around a loop is free otherwise), so a
        # reflected NRIC would not be a shape.
        raise NRICError(f"{what} needs a simply connected mesh (discs and spheres); this one has genus {topo.genus} "
                        f"and {topo.n_boundary_loops} boundary loops")


def _same_shape(space, za, zb, Va, Vb) -> bool:
    """Equal NRIC to rounding (equal shapes, or a rigid motion apart), as the region of change counts them."""
    from .region import region_of_change

    scale = float(max(np.abs(Va).max(initial=0.0), np.abs(Vb).max(initial=0.0)))
    return region_of_change(space.topo, za, zb, rings=0, coordinate_scale=scale).n_changed_edges == 0


def _place_like(space, z, like):
    """Positions of integrable ``z``, rigidly fitted to ``like`` (frames reconstruction, then Kabsch)."""
    from .geodesic import _kabsch
    from .reconstruct import reconstruct

    rec = reconstruct(z, space.topo, method="frames", like=like)
    V = np.asarray(rec.V, np.float64)
    if not np.all(np.isfinite(V)):
        return V, False
    R, t = _kabsch(V, like)
    return V @ R + t, bool(rec.success)


def _finite_or_null(value):
    from .geodesic import _finite_or_null as f

    return f(value)


# ---------------------------------------------------------------------------------------------- transport
@dataclass
class TransportResult:
    """A variation carried along a path by the pole ladder.

    Attributes
    ----------
    vertices : (n_vertices, 3) float64 array
        The transported tip (of ``z_0 + eps v`` for a difference): a shape near the path's last shape, rigidly
        fitted to it.
    z : (2 * n_edges,) float64 array
        Its NRIC.
    variation : (2 * n_edges,) float64 array
        The transported NRIC difference at the path's last shape: ``(p_+ - p_-) / (2 eps)`` of the tips
        ``z_0 +- eps v`` carried, or ``z - z_K`` for a variation given as a shape.
    eps : float
        The scale of the tips (1 for a variation given as a shape).
    tips : (n_steps + 1, 2 * n_edges) float64 array
        The tip carried at every shape of the path; ``signs[k]`` says whether it is that of ``+v`` or ``-v``
        there (the ladder alternates, see :mod:`nric.transport`), the last one is always ``+v``.
    signs : (n_steps + 1,) int array
    n_rungs : int
        Segments that were rungs (the others have equal ends).
    n_reflections, iterations : int
        Reflections solved and their Newton iterations.
    """

    vertices: np.ndarray
    z: np.ndarray
    variation: np.ndarray
    eps: float
    tips: np.ndarray
    signs: np.ndarray
    success: bool
    message: str
    n_rungs: int
    n_reflections: int
    iterations: int
    wall_time_s: dict
    settings: dict = field(default_factory=dict)

    def report(self) -> dict:
        """Plain-JSON summary (non-finite values as ``null``)."""
        return _finite_or_null({
            "operation": "transport", "scheme": "pole ladder", "n_steps": int(len(self.tips) - 1),
            "eps": float(self.eps), "n_rungs": int(self.n_rungs), "n_reflections": int(self.n_reflections),
            "iterations": int(self.iterations),
            "max_abs_variation": float(np.abs(self.variation).max(initial=0.0)),
            "success": bool(self.success), "message": self.message,
            "wall_time_s": {k: float(v) for k, v in self.wall_time_s.items()}, "settings": self.settings,
        })


def _tip_of(space, Z0, V0, variation, eps):
    """``(tips, eps)`` of a variation: a shape (its NRIC, eps 1) or an NRIC difference (``z_0 +- eps v``)."""
    topo = space.topo
    E = topo.n_edges
    v = np.asarray(variation, np.float64)
    if v.shape == (topo.n_vertices, 3):
        if not np.all(np.isfinite(v)):
            raise NRICError("variation: the shape's positions must be finite")
        zt = space.nric(v)
        zt[E:] = Z0[E:] + np.angle(np.exp(1j * (zt[E:] - Z0[E:])))  # the dihedrals nearest the path's first shape
        return [zt], 1.0
    if v.shape != (2 * E,):
        raise NRICError(f"variation: expected an NRIC difference of shape ({2 * E},) or a shape "
                        f"({topo.n_vertices}, 3), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise NRICError("variation: must be finite")
    v = v.copy()
    v[E + topo.boundary_edges] = 0.0  # boundary-edge dihedrals carry no energy and no constraint
    size = max(float(np.abs(v[:E]).max(initial=0.0)) / float(np.mean(Z0[:E])), float(np.abs(v[E:]).max(initial=0.0)))
    if eps is None:
        eps = DEFAULT_EPS / size if size > 0 else 1.0
    elif isinstance(eps, bool) or not (isinstance(eps, (int, float, np.floating)) and np.isfinite(eps) and eps > 0):
        raise NRICError(f"eps must be a positive number, got {eps!r}")
    eps = float(eps)
    if size == 0:
        return [Z0.copy()], eps
    return [Z0 + eps * v, Z0 - eps * v], eps


def transport(space, path, variation, *, eps=None, bending_weight=None, bending_ratio=None) -> TransportResult:
    """Carry ``variation`` from the first shape of ``path`` to its last by the pole ladder.

    Parameters
    ----------
    space : ShapeSpace
    path : InterpolationResult or (n_steps + 1, n_vertices, 3) float array
        The path (a geodesic gives parallel transport; the ladder takes any path, segment by segment).
    variation : (2 * n_edges,) or (n_vertices, 3) float array
        An NRIC difference ``v`` at the path's first shape, or a shape: the tip itself (``eps = 1``, a finite
        variation). A difference is carried as the two tips ``z_0 +- eps v`` (sharing the midpoints) and the
        result is their central difference ``(p_+ - p_-) / (2 eps)``: linear in ``v`` up to ``O(eps^2)``.
        It should be tangent to the integrable NRIC at ``z_0`` (a difference of nearby meshes' NRIC, a
        geodesic's step): the carried tips are integrable, so a normal part is not carried.
    eps : float, optional
        Scale of the tips of a difference; default such that they change no length by more than ``1e-2`` of the
        mean edge length and no angle by more than ``1e-2`` radians. Each reflection is solved to the
        Euler-Lagrange residual ``1e-10`` relative to its own gradient scale, which shrinks with ``eps``: its
        rounding floor is about ``1e-14 / eps`` (measured), so tips much below ``1e-4`` stall with
        ``success=False``. A tip equal to ``z_0`` to rounding is no variation.
    bending_weight, bending_ratio : float, optional
        The energy: default that of the InterpolationResult, else resolved from the path's ends.

    Returns
    -------
    TransportResult
    """
    t0 = time.perf_counter()
    _check_simply_connected(space, "transport")
    V, Z, settings = _path_arrays(space, path, bending_weight, bending_ratio)
    tips, eps = _tip_of(space, Z[0], V[0], variation, eps)
    return _ladder(space, V, Z, settings, tips, eps, t0, warn=True)


class _Ladder:
    """The rungs of one path: the midpoints of its segments, each solved once and shared by every tip carried."""

    def __init__(self, space, V, Z, settings):
        from .calculus import StepSolver

        self.space, self.V, self.Z, self.settings = space, V, Z, settings
        self.stepper = StepSolver(space, space.energy(settings["bending_weight"], settings["mu"],
                                                      settings["lambda"]))
        K = len(Z) - 1
        self.constant = [_same_shape(space, Z[k], Z[k + 1], V[k], V[k + 1]) for k in range(K)]
        self.n_rungs = K - sum(self.constant)
        self._midpoints = {}
        self.t_midpoints = 0.0
        self.n_reflections = self.iterations = 0

    def midpoint(self, k):
        """``(z, None)`` of segment ``k``'s 2-step geodesic midpoint, or ``(None, message)``."""
        if k not in self._midpoints:
            tm = time.perf_counter()
            s = self.settings
            mid = self.space.interpolate(self.V[k], self.V[k + 1], 2, bending_weight=s["bending_weight"],
                                         mu=s["mu"], lam=s["lambda"])
            self.t_midpoints += time.perf_counter() - tm
            self._midpoints[k] = (mid.z[1], None) if mid.success else \
                (None, f"segment {k}: the midpoint did not converge: {mid.message}")
        return self._midpoints[k]

    def reflect(self, p, m):
        step = reflect(self.space, p, m, stepper=self.stepper)
        self.n_reflections += 1
        self.iterations += step.iterations
        return step

    def carry(self, tip):
        """``(tips, signs, message)`` of one tip at the first shape; ``message`` None on success."""
        Z, V = self.Z, self.V
        K = len(Z) - 1
        tips = np.empty_like(Z)
        signs = np.ones(K + 1, np.int64)
        # A tip equal to the first shape to rounding is no variation: the shape itself (its steps would be below
        # the precision the reflections can resolve).
        tips[0] = Z[0] if _same_shape(self.space, tip, Z[0], V[0], V[0]) else tip
        sign = 1
        for k in range(K):  # loop over segments: one rung each
            if self.constant[k]:
                tips[k + 1], signs[k + 1] = tips[k] - Z[k] + Z[k + 1], sign  # the identity across the segment
                continue
            sign = -sign
            signs[k + 1] = sign
            if np.array_equal(tips[k], Z[k]):
                # The reflection of a segment's first shape through the midpoint solved for that segment is its
                # second shape, by construction of the midpoint: no midpoint needed.
                tips[k + 1] = Z[k + 1]
                continue
            m, failure = self.midpoint(k)
            if failure is not None:
                tips[k + 1:] = tips[k]
                return tips, signs, failure
            step = self.reflect(tips[k], m)
            tips[k + 1] = step.q
            if not step.success:
                tips[k + 2:] = step.q
                return tips, signs, f"segment {k}: {step.message}"
        if sign < 0 and not np.array_equal(tips[-1], Z[-1]):
            # An odd number of rungs leaves the tip of -v: one reflection through the last shape gives +v.
            step = self.reflect(tips[-1], Z[-1])
            tips[-1] = step.q
            if not step.success:
                return tips, signs, f"the last reflection: {step.message}"
        signs[-1] = 1
        return tips, signs, None


def _ladder(space, V, Z, settings, tips0, eps, t0, warn=False):
    """The pole ladder of the tips ``tips0`` (one, or ``z_0 +- eps v``) along the path ``V``, ``Z``."""
    ladder = _Ladder(space, V, Z, settings)
    carried = []
    failure = None
    for tip in tips0:  # loop over tips (one, or the two of a central difference)
        tips, signs, failure = ladder.carry(tip)
        carried.append(tips)
        if failure is not None:
            break
    tips = carried[0]
    end = tips[-1]
    variation = (carried[0][-1] - carried[1][-1]) / (2 * eps) if len(carried) == 2 else (end - Z[-1]) / eps
    t_solve = time.perf_counter()
    placed, ok = _place_like(space, end, V[-1])
    success, message = failure is None, failure or ""
    if not ok and success:
        success, message = False, "the transported tip could not be reconstructed"
    K = len(Z) - 1
    if success:
        message = (f"pole ladder: {ladder.n_rungs} rungs of {K} segments, {len(tips0)} tips, "
                   f"{ladder.n_reflections} reflections, {ladder.iterations} Newton iterations" if ladder.n_rungs else
                   f"the path is constant ({K} segments with equal ends): transport is the identity")
    t_end = time.perf_counter()
    if warn and not success:
        warnings.warn(f"transport: {message}", ConvergenceWarning, stacklevel=3)
    return TransportResult(
        vertices=placed, z=end, variation=variation, eps=eps, tips=tips, signs=signs, success=success,
        message=message, n_rungs=ladder.n_rungs, n_reflections=ladder.n_reflections, iterations=ladder.iterations,
        wall_time_s={"midpoints": ladder.t_midpoints, "reflections": t_solve - t0 - ladder.t_midpoints,
                     "reconstruction": t_end - t_solve, "total": t_end - t0},
        settings={k: settings[k] for k in ("bending_weight", "bending_weight_source", "bending_ratio", "mu",
                                           "lambda")})


# ---------------------------------------------------------------------------------------------- transfer
@dataclass
class TransferResult:
    """The shape ``D`` that is to ``C`` what ``B`` is to ``A``.

    Attributes
    ----------
    vertices : (n_vertices, 3) float64 array
        ``D``, placed where ``C`` is, moved by ``A -> B``'s rigid motion: fitted to ``C``, then turned by the
        rotation that best fits ``A`` to ``B`` about its centroid and moved by ``centroid(B) - centroid(A)``.
    z : (2 * n_edges,) float64 array
        Its NRIC.
    path : (n_steps + 1, n_vertices, 3) float64 array
        The shot path ``C .. D`` (each shape fitted to C, then moved as ``vertices``).
    path_z : (n_steps + 1, 2 * n_edges) float64 array
    path_energy_ab, path_energy_cd : float
        ``K sum W`` of the geodesic ``A -> B`` and of the shot path ``C -> D`` (an analogy keeps them close
        where ``A`` and ``C`` are alike).
    """

    vertices: np.ndarray
    z: np.ndarray
    path: np.ndarray
    path_z: np.ndarray
    n_steps: int
    path_energy_ab: float
    path_energy_cd: float
    max_integrability_violation: float
    success: bool
    message: str
    iterations: int
    wall_time_s: dict
    transport: TransportResult | None = None
    settings: dict = field(default_factory=dict)

    def report(self) -> dict:
        """Plain-JSON summary (non-finite values as ``null``)."""
        return _finite_or_null({
            "operation": "transfer", "n_steps": int(self.n_steps), "n_vertices": int(self.vertices.shape[0]),
            "n_edges": int(len(self.z) // 2), "path_energy_ab": float(self.path_energy_ab),
            "path_energy_cd": float(self.path_energy_cd),
            "max_integrability_violation": float(self.max_integrability_violation),
            "iterations": int(self.iterations), "success": bool(self.success), "message": self.message,
            "wall_time_s": {k: float(v) for k, v in self.wall_time_s.items()},
            "transport": None if self.transport is None else self.transport.report(), "settings": self.settings,
        })


def transfer(space, A, B, C, n_steps: int, *, bending_weight=None, bending_ratio=None, tol=None,
             max_iter=None) -> TransferResult:
    """The analogy ``A : B = C : D``: carry the deformation ``A -> B`` to ``C`` (see :mod:`nric.transport`).

    Parameters
    ----------
    space : ShapeSpace
    A, B, C : (n_vertices, 3) float arrays
    n_steps : int
        ``K >= 1``: steps of the geodesics ``A -> B`` and ``A -> C`` and of the shot path ``C -> D``.
    bending_weight, bending_ratio : float, optional
        One energy for every part, resolved from ``A`` and ``B`` (default as :func:`nric.interpolate`).
    tol, max_iter : optional
        Of the geodesic solves (:meth:`ShapeSpace.interpolate`).

    Returns
    -------
    TransferResult
    """
    from .geodesic import _kabsch
    from .space import check_interpolate_options

    t0 = time.perf_counter()
    K = check_interpolate_options(n_steps, bending_weight=bending_weight, bending_ratio=bending_ratio, tol=tol,
                                  max_iter=max_iter)
    A, B, C = (_positions(X, name, space.topo.n_vertices) for name, X in (("A", A), ("B", B), ("C", C)))
    _check_simply_connected(space, "transfer")
    s = space.resolve_weight(A, B, bending_weight, bending_ratio)
    w, mu, lam = s["bending_weight"], space.mu, space.lam
    energy = space.energy(w, mu, lam)
    opts = {"bending_weight": w, "mu": mu, "lam": lam, "tol": tol, "max_iter": max_iter}
    ab = space.interpolate(A, B, K, **opts)
    ac = space.interpolate(A, C, K, **opts)
    t_geo = time.perf_counter()
    success, message = ab.success and ac.success, ""
    if not success:
        bad = "A -> B" if not ab.success else "A -> C"
        message = f"the geodesic {bad} did not converge: {(ab if not ab.success else ac).message}"
    tr = None
    if success:
        # The tip is A -> B's first shape as solved (its NRIC, unwrapped as the solver left it), eps = 1.
        V_ac, Z_ac, s_ac = _path_arrays(space, ac, w)
        tip = ab.z[1].copy()
        if _same_shape(space, tip, ab.z[0], A, B):  # B is A moved rigidly: no deformation to carry
            tip = Z_ac[0].copy()
        tr = _ladder(space, V_ac, Z_ac, s_ac, [tip], 1.0, time.perf_counter())
    t_tr = time.perf_counter()
    zC = space.nric(C)
    if tr is not None and not tr.success:
        success, message = False, f"transport: {tr.message}"
    iterations = ab.iterations + ac.iterations + (tr.iterations if tr is not None else 0)
    if success:
        Z, ok, msg, it = shoot(space, ac.z[-1], tr.z, K, energy=energy)
        iterations += it
        if not ok:
            success, message = False, f"shooting from C: {msg}"
    else:
        Z = np.repeat(zC[None], K + 1, axis=0)
    t_shoot = time.perf_counter()
    # Placement: every shape fitted to C, then moved by A -> B's rigid motion about C's centroid.
    R, _ = _kabsch(A, B)
    shift = B.mean(0) - A.mean(0)
    frames = np.empty((K + 1, len(A), 3))
    frames[0] = C
    for k in range(1, K + 1):  # loop over steps
        Vk, ok = _place_like(space, Z[k], C)
        if not ok and success:
            success, message = False, f"shape {k} of the shot path could not be reconstructed"
        frames[k] = Vk
    cC = C.mean(0)
    frames[1:] = (frames[1:] - cC) @ R + cC + shift
    G = space.constraints().values(torch.from_numpy(np.ascontiguousarray(Z[1:]))).numpy()
    with torch.no_grad():
        wcd = energy.value(torch.from_numpy(Z[:-1]), torch.from_numpy(Z[1:]), check=False).numpy()
    if success:
        message = (f"A -> B and A -> C geodesics ({K} steps), pole ladder ({tr.n_rungs} rungs), "
                   f"shot {K} steps from C")
    t_end = time.perf_counter()
    if not success:
        warnings.warn(f"transfer: {message}", ConvergenceWarning, stacklevel=3)
    return TransferResult(
        vertices=frames[-1].copy(), z=Z[-1].copy(), path=frames, path_z=Z, n_steps=K,
        path_energy_ab=float(ab.path_energy), path_energy_cd=float(K * wcd.sum()),
        max_integrability_violation=float(np.abs(G).max(initial=0.0)), success=bool(success), message=message,
        iterations=int(iterations), transport=tr,
        wall_time_s={"geodesics": t_geo - t0, "transport": t_tr - t_geo, "shooting": t_shoot - t_tr,
                     "reconstruction": t_end - t_shoot, "total": t_end - t0},
        settings={k: s[k] for k in ("bending_weight", "bending_weight_source", "bending_ratio")} | {
            "mu": mu, "lambda": lam, "tol": tol, "max_iter": max_iter})
