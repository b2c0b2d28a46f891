"""Discrete geodesic calculus in NRIC: the exponential map (extrapolation) and the logarithm.

A time-discrete geodesic ``z_0 .. z_K`` minimises the path energy ``E = K sum_s W[z_s, z_{s+1}]`` subject to the
integrability conditions ``G(z_k) = 0`` of its inner shapes. Its inner shape ``z_k`` therefore satisfies the
discrete Euler-Lagrange equation

    d/dz_k (W[z_{k-1}, z_k] + W[z_k, z_{k+1}]) - J(z_k)^T lam_k = 0,        G(z_{k+1}) = 0,

(derivatives over the free entries: every length and interior dihedral; ``J = dG/dz``, ``lam_k`` the
multipliers, up to the factor ``K``). Given the two shapes ``z_{k-1}``, ``z_k`` before it, these are
``n + m`` equations in the ``n + m`` unknowns ``(z_{k+1}, lam_k)``: one step of the *discrete exponential map*
(Rumpf and Wirth 2015). :func:`extrapolate` takes the steps one after the other, each a Newton solve whose
matrix is

    [[ d2W[z_k, z_{k+1}] / dz_k dz_{k+1},  -J(z_k)^T ],
     [ J(z_{k+1}),                          0        ]]

(the mixed ``ref_def`` Hessian block of the energy), started from ``z_{k+1} = 2 z_k - z_{k-1}``, factorised by
a sparse LU and iterated to the precision floor (the exponential map amplifies what each step leaves).

Closed surfaces have 6 redundant integrability conditions per closed component (``J`` has rank ``m - 6``
there): the multipliers are not unique and 6 equations of ``G(z_{k+1}) = 0`` follow from the others near the
constraint manifold. The step removes both: 6 conditions per closed component, chosen by a pivoted QR of the
null space of ``J(z_k)^T`` (which also spans the redundant combinations of ``J(z_{k+1})``'s rows, the shapes
being close), are dropped from ``G(z_{k+1}) = 0`` and their multipliers held at 0. The square matrix that is
left is non-singular; every condition (the dropped ones too) is checked at the end of each step.

:func:`log` is the other direction: the initial variation ``v = K (z_1 - z_0)`` of the ``K``-step geodesic from
A to B (the NRIC difference of its first step, scaled to unit time), so that ``extrapolate(A, variation=v,
n_steps=K)`` (whose first step is ``z_0 + v / K``) returns B.

References
----------
Rumpf, Wirth. Variational time discretization of geodesic calculus. IMA J. Numer. Anal. 35(3) (2015).
Heeren, Rumpf, Schröder, Wardetzky, Wirth. Exploring the geometry of the space of shells. CGF 33(5) (2014).
Sassen, Heeren, Hildebrandt, Rumpf. Geometric optimization using nonlinear rotation-invariant coordinates.
CAGD 77 (2020) 101829.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import torch
from scipy.sparse.linalg import splu

from .coords import to_nric
from .errors import ConvergenceWarning, MeshValidationError, NRICError
from .topology import check_same_connectivity

__all__ = ["DEFAULT_TOL", "DEFAULT_TOL_CONSTRAINT", "ExtrapolationResult", "StepSolver", "extrapolate", "log"]

#: Relative tolerance of the Euler-Lagrange residual of a step (relative to the gradient scale of the step).
DEFAULT_TOL = 1e-10
#: Tolerance of ``max |G(z_{k+1})|`` of a step (the integrability conditions are dimensionless).
DEFAULT_TOL_CONSTRAINT = 1e-11
#: Newton iterations of one step at most.
DEFAULT_MAX_ITER = 30


@dataclass
class ExtrapolationResult:
    """The shapes ``z_0, z_1, z_2, ...`` of a discrete geodesic shot from its first two.

    Attributes
    ----------
    vertices : (n_shapes, n_vertices, 3) float64 array
        Positions: ``vertices[0]`` is A exactly, ``vertices[1]`` is A1 exactly (when given; from a variation its
        reconstruction, rigidly fitted to A); every later shape is reconstructed (frames) and rigidly fitted to
        the linear continuation ``2 V_{k-1} - V_{k-2}`` of the two before it, so the sequence plays on smoothly.
        ``n_shapes = n_steps + 1`` on success; after a failed step only the shapes before it.
    faces : (n_faces, 3) int64 array
    z : (n_shapes, 2 * n_edges) float64 array
        NRIC of every shape as computed (``z[0]`` of A, ``z[1]`` of A1 or ``z_0 + variation / n_steps``).
    n_steps : int
        Steps asked for (``len(z) - 1`` of them were taken on success).
    steps : list of dict
        One record per computed shape ``k >= 2``: ``step`` (``k``), ``iterations`` (Newton), ``factorizations``
        (sparse LU; the polishing iterations past the tolerances reuse the last one), ``optimality``
        (``max |Euler-Lagrange residual|`` relative to the step's gradient scale), ``violation`` (``max |G(z_k)|``,
        all conditions), ``energy`` (``W[z_{k-1}, z_k]``), ``converged``, ``time`` (seconds).
    step_energies : (n_shapes - 1,) float64 array
        ``W[z_{k-1}, z_k]`` of every step (nearly constant along a discrete geodesic).
    max_integrability_violation : float
        ``max |G(z_k)|`` over the shapes ``k >= 1``.
    success, message
        False and why where a step did not converge (the shapes before it are kept, none after).
    iterations : int
        Newton iterations of all steps.
    wall_time_s : dict
        ``setup``, ``steps``, ``reconstruction``, ``total``.
    settings : dict
        The bending weight (and where it came from), ``mu``, ``lambda``, tolerances, how the first step was given.
    """

    vertices: np.ndarray
    faces: np.ndarray
    z: np.ndarray
    n_steps: int
    steps: list
    step_energies: np.ndarray
    max_integrability_violation: float
    success: bool
    message: str
    iterations: int
    wall_time_s: dict
    settings: dict = field(default_factory=dict)

    def report(self) -> dict:
        """Plain-JSON summary (the CLI's report file); values that are not finite are written as ``null``."""
        from .geodesic import _finite_or_null

        return _finite_or_null({
            "method": "extrapolate",
            "n_steps": int(self.n_steps),
            "n_steps_taken": int(len(self.z) - 1),
            "n_vertices": int(self.vertices.shape[1]),
            "n_edges": int(self.z.shape[1] // 2),
            "n_faces": len(self.faces),
            "step_energies": [float(w) for w in self.step_energies],
            "max_integrability_violation": float(self.max_integrability_violation),
            "iterations": int(self.iterations),
            "steps": [{k: (int(v) if k in ("step", "iterations", "factorizations") else bool(v) if k == "converged" else float(v))
                       for k, v in s.items()} for s in self.steps],
            "wall_time_s": {k: float(v) for k, v in self.wall_time_s.items()},
            "success": bool(self.success),
            "message": self.message,
            "settings": _plain(self.settings),
        })


def _plain(value):
    """Settings as JSON types (numpy scalars to Python numbers)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


# ---------------------------------------------------------------------------------------------- one step
class StepSolver:
    """The discrete Euler-Lagrange step ``(z_{k-1}, z_k) -> (z_{k+1}, lam_k)`` of one space and energy.

    Parameters
    ----------
    space : ShapeSpace
    energy : ShellEnergy
    tol, tol_constraint : float
        A step has converged once ``max |EL residual| <= tol * s`` (``s = max |d/dz_k W[z_{k-1}, z_k]|``, the
        gradient scale of the step) and ``max |G(z_{k+1})| <= tol_constraint``; it then goes on while Newton
        still gains (at most two more iterations), so it ends at the precision floor.
    max_iter : int
    """

    def __init__(self, space, energy, *, tol=DEFAULT_TOL, tol_constraint=DEFAULT_TOL_CONSTRAINT,
                 max_iter=DEFAULT_MAX_ITER):
        from .path import free_indices

        topo = space.topo
        if not topo.simply_connected:
            # Vertex integrability does not make NRIC a mesh's there (free holonomy around the loops), and the
            # frames reconstruction of the extrapolated shapes would not be the shapes.
            raise NRICError(f"extrapolate needs a simply connected mesh (discs and spheres); this one has genus "
                            f"{topo.genus} and {topo.n_boundary_loops} boundary loops")
        self.topo, self.energy = topo, energy
        self.tol, self.tol_constraint, self.max_iter = float(tol), float(tol_constraint), int(max_iter)
        self.free = free_indices(topo)
        self.op = space.constraints()
        self.m = self.op.n_constraints
        loops = np.bincount(topo._boundary_loop_components, minlength=topo.n_components)
        self.n_redundant = 6 * int(np.sum(loops == 0))  # six per closed (sphere-like) component
        self._free_t = torch.from_numpy(self.free)

    # ------------------------------------------------------------------ pieces
    def _full(self, z_template, x):
        z = z_template.copy()
        z[self.free] = x
        return z

    def constraint_jacobian(self, z):
        """``(G(z), J(z)[:, free])``: values ``(m,)`` and the CSR Jacobian over the free entries."""
        zt = torch.from_numpy(np.ascontiguousarray(z))
        with torch.no_grad():
            c = self.op.values(zt).numpy().copy()
        if not self.m:
            return c, sp.csr_matrix((0, len(self.free)))
        J = self.op.jacobian(zt, check=False)
        return c, sp.csr_matrix(J)[:, self.free]

    def redundant_rows(self, J):
        """Indices of the ``n_redundant`` conditions to drop: pivots of a QR of the null space of ``J^T``.

        The null space comes from two inverse iterations with ``J J^T + eps I`` (its other eigenvalues are at
        least about ``1e6`` times ``eps``), so it is accurate to rounding.
        """
        r = self.n_redundant
        if r == 0 or not self.m:
            return np.zeros(0, np.int64)
        JJt = (J @ J.T).tocsc()
        eps = 1e-12 * max(float(JJt.diagonal().mean()), 1e-300)
        lu = splu((JJt + eps * sp.identity(self.m, format="csc")).tocsc())
        X = np.random.default_rng(0).standard_normal((self.m, r))  # seeded: the same rows every run
        for _ in range(2):
            X, _ = np.linalg.qr(lu.solve(X))
        # At a shape off the constraints (NRIC input) these are only nearly null; the pivots still leave a square
        # solvable system, and every condition, the dropped ones too, is checked at the end of the step.
        _, _, pivots = scipy.linalg.qr(X.T, pivoting=True, mode="economic")
        return np.sort(pivots[:r]).astype(np.int64)

    # ------------------------------------------------------------------ the step
    def step(self, z_prev, z_cur, lam0=None):
        """``(z_next, lam, info)``: the shape after ``z_prev``, ``z_cur`` on their discrete geodesic.

        ``info`` holds ``iterations``, ``optimality``, ``violation``, ``converged`` and ``message``; a step that
        did not converge returns its best iterate with ``converged=False``.
        """
        energy, free = self.energy, self.free
        z_prev = np.asarray(z_prev, np.float64)
        z_cur = np.asarray(z_cur, np.float64)
        zc = torch.from_numpy(z_cur)
        with torch.no_grad():
            d_prev = energy.derivatives(torch.from_numpy(z_prev), zc, order=1, check=False)
        g_prev = d_prev.grad_def.numpy()[free]
        # The residual is relative to the gradient of the step; a step of (nearly) zero velocity has none, so the
        # scale is at least the gradient of a strain of 1e-4 (membrane ~ mu * length * strain, bending ~ weight *
        # angle change), which keeps the test above the rounding level of the residual.
        mean_length = float(np.mean(z_cur[: self.topo.n_edges]))
        floor = 1e-4 * (energy.membrane_weight * energy.mu * mean_length + energy.bending_weight)
        scale = max(float(np.abs(g_prev).max(initial=0.0)), floor, 1e-300)
        if not np.all(np.isfinite(g_prev)):
            return z_cur, None, {"iterations": 0, "optimality": np.inf, "violation": np.inf, "converged": False,
                                 "message": "the two given shapes have no finite energy (a triangle collapsed)",
                                 "keep": None, "n_factorizations": 0}
        _, A = self.constraint_jacobian(z_cur)
        drop = self.redundant_rows(A)
        keep = np.setdiff1d(np.arange(self.m), drop)
        At = A.T.tocsr()
        A_keep_t = A[keep].T.tocsc()
        lam = np.zeros(self.m) if lam0 is None else np.array(lam0, np.float64)
        lam[drop] = 0.0

        def residuals(x, lam_):
            z = self._full(z_cur, x)
            with torch.no_grad():
                d = energy.derivatives(zc, torch.from_numpy(z), order=1, check=False)
                G = self.op.values(torch.from_numpy(z)).numpy()
            F1 = g_prev + d.grad_ref.numpy()[free] - At @ lam_
            return z, F1, G

        def measure(F1, G):
            o = float(np.abs(F1).max(initial=0.0)) / scale
            v = float(np.abs(G).max(initial=0.0))
            return (o, v) if np.isfinite(o) and np.isfinite(v) else (np.inf, np.inf)

        # Start: the linear continuation (the first-order extrapolation of the path).
        x = (2.0 * z_cur - z_prev)[free]
        z, F1, G = residuals(x, lam)
        o, v = measure(F1, G)
        if not np.isfinite(o):  # the linear continuation leaves the admissible set: start at z_cur instead
            x = z_cur[free].copy()
            z, F1, G = residuals(x, lam)
            o, v = measure(F1, G)
        merit = max(o / self.tol, v / self.tol_constraint)
        iterations, polish, last_ratio, message = 0, 0, 0.0, ""
        lu, n_factorizations = None, 0
        while True:
            converged = o <= self.tol and v <= self.tol_constraint
            # Past the tolerances, go on while Newton still gains (quadratic convergence: a ratio well below 1/2):
            # the floor is reached when it does not.
            if converged and (polish >= 2 or last_ratio > 0.5):
                break
            if iterations >= self.max_iter:
                message = f"no convergence in {self.max_iter} Newton iterations"
                break
            rhs = -np.concatenate([F1, G[keep]])
            try:
                # Past the tolerances the iterate moves by rounding-level amounts: the last factorisation serves
                # the polishing steps (a chord step there gains as much as a Newton step, at a solve's cost).
                if lu is None or not converged:
                    lu = splu(self.newton_matrix(zc, z, A_keep_t, keep))
                    n_factorizations += 1
                delta = lu.solve(rhs)
            except RuntimeError as exc:  # SuperLU: "Factor is exactly singular"
                message = f"the Newton matrix of the step is singular ({exc})"
                break
            if not np.all(np.isfinite(delta)):
                message = "the Newton step is not finite (singular Newton matrix)"
                break
            dx, dlam = delta[: len(free)], delta[len(free):]
            t, accepted = 1.0, False
            while t >= 1.0 / 1024:  # backtracking on the scaled residual: keeps the iterate admissible
                lam_t = lam.copy()
                lam_t[keep] += t * dlam
                z_t, F1_t, G_t = residuals(x + t * dx, lam_t)
                o_t, v_t = measure(F1_t, G_t)
                merit_t = max(o_t / self.tol, v_t / self.tol_constraint)
                if merit_t < merit:
                    accepted = True
                    break
                t *= 0.5
            if not accepted:
                if not converged:
                    message = "no Newton step lowers the residual (stalled above the tolerances)"
                break
            iterations += 1
            polish += converged
            last_ratio = merit_t / merit
            x, lam, z, F1, G, o, v, merit = x + t * dx, lam_t, z_t, F1_t, G_t, o_t, v_t, merit_t
        converged = o <= self.tol and v <= self.tol_constraint
        if converged:
            message = "converged"
        else:
            message = (f"{message}: max |EL residual| {o:.2e} (relative, tol {self.tol:g}), max |G| {v:.2e} "
                       f"(tol {self.tol_constraint:g})")
        return z, lam, {"iterations": iterations, "optimality": o, "violation": v, "converged": bool(converged),
                        "message": message, "keep": keep, "n_factorizations": n_factorizations}

    def newton_matrix(self, z_cur, z_next, A_keep_t, keep) -> sp.csc_matrix:
        """The step's Newton matrix at ``z_next``: ``[[d2W[z_cur, z_next] / dz_cur dz_next, -J(z_cur)[keep]^T],
        [J(z_next)[keep], 0]]`` over the free entries and the kept conditions (``A_keep_t = J(z_cur)[keep]^T``)."""
        zc = z_cur if isinstance(z_cur, torch.Tensor) else torch.from_numpy(np.asarray(z_cur, np.float64))
        with torch.no_grad():
            d = self.energy.derivatives(zc, torch.from_numpy(z_next), order=2, check=False, blocks=("ref_def",))
        # Entry (r, c) of ref_def is d2W / dz_cur[r] dz_next[c]: the derivative of the Euler-Lagrange row r
        # (a gradient in z_cur) with respect to the unknown z_next[c].
        H = self.energy.assemble_hessian("ref_def", d.hessian["ref_def"][2]).tocsr()[self.free][:, self.free]
        _, B = self.constraint_jacobian(z_next)
        return sp.bmat([[H, -A_keep_t], [B[keep], None]], format="csc")

    def project(self, z, max_iter=20):
        """The integrable NRIC nearest to ``z`` in the free entries, to first order per iteration
        (minimum-norm Gauss-Newton ``z <- z - J^+ G(z)``). Returns ``(z, max |G|)``."""
        z = np.array(z, np.float64)
        v = np.inf
        for _ in range(max_iter):  # loop over Gauss-Newton iterations
            G, J = self.constraint_jacobian(z)
            v_new = float(np.abs(G).max(initial=0.0))
            if not np.isfinite(v_new) or v_new >= v:
                break
            v = v_new
            if v <= self.tol_constraint * 1e-2 or not self.m:
                break
            JJt = (J @ J.T).tocsc()
            eps = 1e-12 * max(float(JJt.diagonal().mean()), 1e-300)
            w = splu((JJt + eps * sp.identity(self.m, format="csc")).tocsc()).solve(G)
            z[self.free] -= J.T @ w
        return z, v


# ---------------------------------------------------------------------------------------------- placement
def _fit(V, target, topo):
    """``V`` moved by the rigid motion (per connected component) that fits it best to ``target``."""
    from .geodesic import _kabsch

    out = V.copy()
    labels = topo.vertex_components
    for c in range(int(labels.max()) + 1):  # loop over components
        sel = labels == c
        R, t = _kabsch(V[sel], target[sel])
        out[sel] = V[sel] @ R + t
    return out


def _reconstruct(z, topo, like):
    from .reconstruct import reconstruct

    return np.asarray(reconstruct(z, topo, method="frames", like=like).V, np.float64)


# ---------------------------------------------------------------------------------------------- checks
def _check_positions(V, name, topo):
    V = np.asarray(V)
    if V.ndim != 2 or V.shape[1] != 3:
        raise MeshValidationError(f"{name}: expected vertex positions of shape (n_vertices, 3), got {V.shape}")
    if not np.issubdtype(V.dtype, np.floating) and not np.issubdtype(V.dtype, np.integer):
        raise MeshValidationError(f"{name}: expected float coordinates, got dtype {V.dtype}")
    if len(V) != topo.n_vertices:
        check_same_connectivity(topo.faces, topo.faces, topo.n_vertices, len(V), names=("F", name))
    if not np.all(np.isfinite(V)):
        bad = int(np.flatnonzero(~np.isfinite(V).all(1))[0])
        raise MeshValidationError(f"{name}: coordinates must be finite, vertex {bad} is {V[bad].tolist()}")
    return np.asarray(V, np.float64)


def check_extrapolate_options(n_steps, *, tol=DEFAULT_TOL, tol_constraint=DEFAULT_TOL_CONSTRAINT,
                              max_iter=DEFAULT_MAX_ITER, bending_weight=None, bending_ratio=None, mu=1.0,
                              lam=1.0) -> int:
    """Check the options of :func:`extrapolate` (without the meshes); returns ``n_steps`` as int.

    Every message begins with the name of the argument it is about (the CLI maps names to flags).
    """
    from .space import check_interpolate_options

    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
        raise NRICError(f"n_steps must be an integer >= 1, got {n_steps!r}")
    for name, value in (("tol", tol), ("tol_constraint", tol_constraint)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not (
                np.isfinite(value) and value > 0):
            raise NRICError(f"{name} must be a positive number, got {value!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise NRICError(f"max_iter must be an integer >= 1, got {max_iter!r}")
    check_interpolate_options(1, bending_weight=bending_weight, bending_ratio=bending_ratio, mu=mu, lam=lam)
    return int(n_steps)


# ---------------------------------------------------------------------------------------------- public
def extrapolate(space, A, A1=None, n_steps=None, *, variation=None, bending_weight=None, bending_ratio=None,
                mu=None, lam=None, tol=DEFAULT_TOL, tol_constraint=DEFAULT_TOL_CONSTRAINT, max_iter=DEFAULT_MAX_ITER,
                progress=None) -> ExtrapolationResult:
    """Shoot a discrete geodesic from A: the discrete exponential map, one Euler-Lagrange solve per step.

    Give the second shape either as positions ``A1`` (``extrapolate(A, A1, n_steps)``: shapes ``A, A1, z_2, ...,
    z_{n_steps}``) or as an NRIC ``variation`` (``extrapolate(A, n_steps=K, variation=v)``: the first step is
    ``z_1 = z_0 + v / K``, so ``v`` is a velocity for unit time and the last shape is the exponential map
    ``Exp_A^K(v)``; this is the convention of :func:`log`, so ``extrapolate(A, n_steps=K, variation=log(A, B, K))``
    returns B). A ``z_1`` that is not integrable (a variation not tangent to the shapes) is first projected onto
    ``G = 0`` (minimum-norm Gauss-Newton over the free entries; ``settings["first_step_projection"]`` says how far).

    Parameters
    ----------
    space : ShapeSpace
    A : (n_vertices, 3) float array
    A1 : (n_vertices, 3) float array, optional
        The second shape (same connectivity); or give ``variation``.
    n_steps : int
        ``K >= 1`` steps: the result holds ``K + 1`` shapes, ``A`` and the second one included.
    variation : (2 * n_edges,) float array, optional
        NRIC velocity of the first step (see above); boundary-edge dihedral entries are ignored (held at 0).
    bending_weight, bending_ratio, mu, lam : float, optional
        The energy (default: the space's, else :func:`nric.regime.resolve_bending_weight` of A and the second
        shape, as :func:`nric.interpolate` resolves it for its ends). To continue a geodesic of
        :func:`nric.interpolate`, give the bending weight its ``settings`` report.
    tol, tol_constraint : float
        Per step: Euler-Lagrange residual relative to the step's gradient scale, and ``max |G|`` (see
        :class:`StepSolver`; every step then goes on to the precision floor).
    max_iter : int
        Newton iterations per step at most.
    progress : callable(dict), optional
        Called after every step with its record (see :attr:`ExtrapolationResult.steps`).

    Returns
    -------
    ExtrapolationResult
        With ``success=False`` (and a :class:`~nric.errors.ConvergenceWarning`) where a step did not converge:
        it holds the shapes before that step only.
    """
    t0 = time.perf_counter()
    topo = space.topo
    mu = space.mu if mu is None else mu
    lam = space.lam if lam is None else lam
    if n_steps is None:
        raise NRICError("n_steps must be given (an integer >= 1)")
    n_steps = check_extrapolate_options(n_steps, tol=tol, tol_constraint=tol_constraint, max_iter=max_iter,
                                        bending_weight=bending_weight, bending_ratio=bending_ratio, mu=mu, lam=lam)
    if (A1 is None) == (variation is None):
        raise NRICError("A1, variation: give exactly one (the second shape as positions, or an NRIC variation)")
    A = _check_positions(A, "A", topo)
    z0 = to_nric(A, topo)
    settings = {}
    solver_args = {"tol": tol, "tol_constraint": tol_constraint, "max_iter": max_iter}
    if A1 is not None:
        A1 = _check_positions(A1, "A1", topo)
        z1, V1 = to_nric(A1, topo), A1
        settings["first_step"] = "shape"
        settings.update(space.resolve_weight(A, A1, bending_weight, bending_ratio))
        energy = space.energy(settings["bending_weight"], mu, lam)
        stepper = StepSolver(space, energy, **solver_args)
    else:
        v = np.asarray(variation, np.float64)
        if v.shape != (2 * topo.n_edges,):
            raise NRICError(f"variation: expected an NRIC variation of shape (2 * n_edges,) = ({2 * topo.n_edges},), "
                            f"got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise NRICError("variation: entries must be finite")
        z1 = z0.copy()
        z1[: topo.n_edges] += v[: topo.n_edges] / n_steps
        z1[topo.n_edges + topo.interior_edges] += v[topo.n_edges + topo.interior_edges] / n_steps
        if np.any(z1[: topo.n_edges] <= 0):
            raise NRICError(f"variation: the first step z_0 + variation / {n_steps} has non-positive lengths "
                            "(a shorter variation, or more steps)")
        settings["first_step"] = "variation"
        # The weight of the pair (A, A + first step): A's size decides it (the step is small).
        settings.update(space.resolve_weight(A, None, bending_weight, bending_ratio))
        energy = space.energy(settings["bending_weight"], mu, lam)
        stepper = StepSolver(space, energy, **solver_args)
        G1 = float(np.abs(stepper.constraint_jacobian(z1)[0]).max(initial=0.0))
        if G1 > tol_constraint:
            z1_projected, G1_after = stepper.project(z1)
            settings["first_step_projection"] = {
                "max_abs_change": float(np.abs(z1_projected - z1).max()), "violation_before": G1,
                "violation_after": G1_after}
            z1 = z1_projected
        V1 = _fit(_reconstruct(z1, topo, A), A, topo)
    settings.update({"mu": float(mu), "lambda": float(lam), "tol": float(tol),
                     "tol_constraint": float(tol_constraint), "max_iter": int(max_iter)})
    t_setup = time.perf_counter()

    Z = [z0, z1]
    records, success, message, lam_k = [], True, "", None
    iterations = 0
    for k in range(2, n_steps + 1):  # loop over steps: each needs the two shapes before it
        ts = time.perf_counter()
        z_next, lam_next, info = stepper.step(Z[-2], Z[-1], lam_k)
        iterations += info["iterations"]
        with torch.no_grad():
            w = float(energy.value(torch.from_numpy(Z[-1]), torch.from_numpy(z_next), check=False))
        record = {"step": k, "iterations": info["iterations"], "factorizations": info["n_factorizations"],
                  "optimality": info["optimality"],
                  "violation": info["violation"], "energy": w, "converged": info["converged"],
                  "time": time.perf_counter() - ts}
        records.append(record)
        if progress is not None:
            progress(dict(record))
        if not info["converged"]:
            success = False
            message = f"step {k} (shape {k} of {n_steps}) did not converge: {info['message']}; stopped after shape {k - 1}"
            break
        Z.append(z_next)
        lam_k = lam_next
    t_steps = time.perf_counter()
    if success:
        message = (f"{n_steps - 1} Euler-Lagrange step{'s' if n_steps != 2 else ''} converged ({iterations} Newton "
                   f"iterations)" if n_steps > 1 else "one step: the two given shapes, nothing to solve")

    Z = np.stack(Z)
    frames = [A, V1]
    for k in range(2, len(Z)):  # loop over steps: each placed against the two before it
        V = _reconstruct(Z[k], topo, A)
        frames.append(_fit(V, 2.0 * frames[-1] - frames[-2], topo))
    frames = np.stack(frames)[: len(Z)]
    t_rec = time.perf_counter()
    Zt = torch.from_numpy(Z)
    with torch.no_grad():
        w = energy.value(Zt[:-1], Zt[1:], check=False).numpy()
        G = space.constraints().values(Zt[1:]).numpy()
    if not success:
        warnings.warn(f"extrapolate: {message}", ConvergenceWarning, stacklevel=3)
    return ExtrapolationResult(
        vertices=frames, faces=topo.faces.copy(), z=Z, n_steps=n_steps, steps=records, step_energies=w,
        max_integrability_violation=float(np.abs(G).max(initial=0.0)), success=success, message=message,
        iterations=iterations, wall_time_s={"setup": t_setup - t0, "steps": t_steps - t_setup,
                                            "reconstruction": t_rec - t_steps, "total": time.perf_counter() - t0},
        settings=settings)


def log(space, A, B, n_steps, *, return_path=False, tol=1e-10, skip=False, **options):
    """The initial variation of the ``n_steps``-step geodesic from A to B: ``v = K (z_1 - z_0)``.

    The discrete logarithm: ``z_0 = Z(A)``, ``z_1`` the first inner shape of :meth:`ShapeSpace.interpolate`'s
    geodesic, and the difference scaled to unit time (``K`` steps of ``1 / K``), so that
    ``extrapolate(A, n_steps=K, variation=v)`` returns B (with the same bending weight: give
    ``bending_weight=path.settings["bending_weight"]``, or make the space with one).

    Parameters
    ----------
    space : ShapeSpace
    A, B : (n_vertices, 3) float arrays
    n_steps : int
        ``K >= 1`` (``K = 1``: ``v = Z(B) - Z(A)``).
    return_path : bool
        Also return the :class:`~nric.geodesic.InterpolationResult` of the geodesic.
    tol : float
        Optimality tolerance of the geodesic (default ``1e-10``). Shooting with ``v`` amplifies what the geodesic
        leaves, so it must reach the precision floor: Newton's last (quadratic) iteration past ``1e-10`` gets there
        (measured on the closed bar, K = 8: B shot back to 1.7e-15 x diagonal, as with ``1e-13``, which costs 14
        iterations instead of 6 in stalls at the floor; ``1e-8`` stops one iteration early: 1.1e-13).
    skip : bool
        Default False: the whole geodesic (a held region would not be the geodesic the exponential map follows).
    **options
        Further options of :meth:`ShapeSpace.interpolate` (``bending_weight``, ``max_iter``, ...).

    Returns
    -------
    v : (2 * n_edges,) float64 array
        Boundary-edge dihedral entries are 0.
    path : InterpolationResult, only with ``return_path=True``
    """
    path = space.interpolate(A, B, n_steps, tol=tol, skip=skip, **options)
    if not path.success:
        warnings.warn(f"log: the geodesic did not converge ({path.message}); its initial variation is inexact",
                      ConvergenceWarning, stacklevel=3)
    v = path.n_steps * (path.z[1] - path.z[0])
    return (v, path) if return_path else v
