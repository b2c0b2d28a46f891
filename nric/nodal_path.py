"""The nodal baseline: the same path energy minimised over vertex positions.

The shell energy is invariant under a rigid motion of either argument, so each inner shape has a six-dimensional
family of equivalent positions and the Hessian is singular along it. We fix that family by a gauge that any
shape can satisfy after a rigid motion: all positions are expressed in a frame built from one well-shaped face
``(p, q, r)`` of A (one per connected component, since each component moves on its own), and in every inner
shape ``p`` sits at the origin, ``q`` on the first axis and ``r`` in the plane of the first two axes (six
coordinates per component fixed at zero). The remaining unknowns define each shape up to
nothing, and the energy is unchanged.
"""

from __future__ import annotations

import numpy as np

from .path import PathProblem
from .topology import Topology

__all__ = ["NodalPathProblem", "solve_nodal_geodesic"]


def _gauge_faces(topo: Topology, A) -> np.ndarray:
    """Per component, the face of A with the best shape quality (area over squared longest edge): (n_comp, 3)."""
    F = topo.faces
    P = A[F]
    area2 = np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
    longest = np.max(np.linalg.norm(P - np.roll(P, 1, axis=1), axis=2), axis=1)
    quality = area2 / np.maximum(longest, 1e-300) ** 2
    comp = topo.face_components
    order = np.lexsort((-quality, comp))  # best face first within each component
    first = np.flatnonzero(np.r_[True, comp[order][1:] != comp[order][:-1]])
    return F[order[first]]


def _gauge_transform(V, gauges, vertex_components):
    """Move each component rigidly so its ``p`` is at 0, ``q`` on +x and ``r`` in the xy-plane (y > 0).

    Each component of a shell can move rigidly on its own without changing the energy, so each gets its frame.
    """
    out = np.empty_like(V)
    for c, (p, q, r) in enumerate(gauges):  # loop over components
        e1 = V[q] - V[p]
        e1 = e1 / np.linalg.norm(e1)
        n = np.cross(V[q] - V[p], V[r] - V[p])
        e3 = n / np.linalg.norm(n)
        R = np.stack([e1, np.cross(e3, e1), e3], axis=1)
        sel = vertex_components == c
        out[sel] = (V[sel] - V[p]) @ R
    return out


class NodalPathProblem(PathProblem):
    """Path energy over the positions of the inner shapes, in the gauge described in the module docstring.

    Parameters
    ----------
    topo : Topology
    energy : NodalShellEnergy
    A, B : (n_vertices, 3) arrays
    n_steps : int
    """

    def __init__(self, topo: Topology, energy, A, B, n_steps: int):
        self.topo = topo
        A = np.asarray(A, np.float64)
        B = np.asarray(B, np.float64)
        self.gauge = _gauge_faces(topo, A)
        self.A_gauged = self.gauged(A)
        self.B_gauged = self.gauged(B)
        p, q, r = self.gauge.T
        fixed = np.concatenate([3 * p, 3 * p + 1, 3 * p + 2, 3 * q + 1, 3 * q + 2, 3 * r + 2])
        free = np.setdiff1d(np.arange(3 * topo.n_vertices), fixed)
        n = topo.n_vertices
        super().__init__(energy, self.A_gauged, self.B_gauged, n_steps, free,
                         native=lambda Y: Y.reshape(len(Y), n, 3))
        # a vertex's coordinates in one shape stay together in the fill-reducing ordering
        self.dof_groups = (np.arange(self.K - 1)[:, None] * n + (free // 3)[None, :]).reshape(-1)

    def gauged(self, V) -> np.ndarray:
        """``V`` moved rigidly (each component on its own) into the gauge."""
        return _gauge_transform(np.asarray(V, np.float64), self.gauge, self.topo.vertex_components)

    def positions(self, x) -> np.ndarray:
        """``(K + 1, n_vertices, 3)`` positions of the whole path (ends in the gauge frame)."""
        return self.path(x).numpy().reshape(self.K + 1, self.topo.n_vertices, 3)


def solve_nodal_geodesic(topo: Topology, A, B, n_steps: int, *, bending_weight=1e-3, mu=1.0, lam=1.0,
                         tol=None, max_iter=None, spd_backend="auto", callback=None, start=None, max_time=None):
    """Nodal geodesic by Newton's method; returns ``(positions (K + 1, n, 3), SolverResult)``.

    ``start`` (``(K + 1, n, 3)``, optional) is the initial path; default: the linear blend of positions.
    """
    from .energies.nodal import NodalShellEnergy
    from .optim import kkt_newton

    energy = NodalShellEnergy(topo, bending_weight=bending_weight, mu=mu, lam=lam)
    problem = NodalPathProblem(topo, energy, A, B, n_steps)
    K = problem.K
    if start is None:
        t = (np.arange(K + 1) / K)[:, None, None]
        start = (1 - t) * problem.A_gauged + t * problem.B_gauged
    inner = np.stack([problem.gauged(S) for S in np.asarray(start)[1:-1]]) if K > 1 else np.zeros((0,))
    kwargs = {"max_time": max_time}
    if tol is not None:
        kwargs["tol_optimality"] = tol
    if max_iter is not None:
        kwargs["max_iter"] = max_iter
    if K == 1:
        from .optim.problem import SolverResult, SolverStats

        res = SolverResult(x=np.zeros(0), fun=problem.objective(np.zeros(0)), lam=None, constraint_violation=0.0,
                           optimality=0.0, success=True, message="no inner shapes (n_steps = 1)",
                           stats=SolverStats())
        return problem.positions(res.x), res
    x0 = problem.x_from_path(inner.reshape(K - 1, -1))
    from .optim.problem import NUMERICAL_ERRORS, failed_result

    try:
        res = kkt_newton(problem, x0, spd_backend=spd_backend, callback=callback, warn=False, **kwargs)
    except NUMERICAL_ERRORS as exc:
        res = failed_result(x0, problem.objective(x0, 0), 0, exc)
    return problem.positions(res.x), res
