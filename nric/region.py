"""Where a path has nothing to solve: the region in which the two ends agree.

An arm bending on a still body changes the NRIC of the arm and the joint only. Beyond a buffer of ``rings``
vertex rings around the edges that change, :func:`region_of_change` holds every edge at its common value in all
inner shapes; the unknowns (and the integrability conditions) are those of the rest. Edges count as unchanged
when their length and angle agree to rounding (default) or within ``skip_tol`` (relative for lengths, radians
for angles). Held edges give zero energy and satisfy their vertices' conditions by themselves (they are a
mesh's NRIC there), so the restricted problem is the full one with those unknowns fixed: its result equals the
full solve up to how much the optimum would have moved the held region, which decays with the buffer's width
(measured in ``benchmarks``: :data:`DEFAULT_RINGS`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import NRICError

from .topology import Topology

__all__ = ["Region", "region_of_change", "DEFAULT_RINGS"]

#: Width of the buffer (vertex rings) around the changed edges. The difference to the full solve decays about
#: exponentially with it (on the benchmark's 14k-vertex limb scene: path energy 1.9e-5, 1.6e-8, 2.7e-12 and
#: vertices 4e-5, 9e-7, 1.6e-8 x diagonal at 8, 32, 64 rings); 96 keeps both within the solver's tolerance there.
#: Where the buffer would free more than half the mesh the full problem is solved instead.
DEFAULT_RINGS = 96
_ROUNDING = 64 * np.finfo(np.float64).eps


@dataclass
class Region:
    """Edges solved for (``free_edges``, bool per edge) and interior vertices whose conditions remain."""

    free_edges: np.ndarray
    constrained_vertices: np.ndarray
    n_changed_edges: int
    rings: int

    @property
    def n_free_edges(self) -> int:
        return int(self.free_edges.sum())

    def summary(self) -> dict:
        return {"n_changed_edges": self.n_changed_edges, "n_free_edges": self.n_free_edges,
                "n_edges": int(len(self.free_edges)), "n_constrained_vertices": int(len(self.constrained_vertices)),
                "rings": self.rings}


def region_of_change(topo: Topology, z_start, z_end, *, rings: int = DEFAULT_RINGS, skip_tol: float | None = None,
                     coordinate_scale: float | None = None):
    """The edges a path between ``z_start`` and ``z_end`` has to solve for (see the module docstring).

    Parameters
    ----------
    topo : Topology
    z_start, z_end : (2 * n_edges,) arrays
        NRIC of the two ends.
    rings : int
        Buffer width in vertex rings around the changed edges.
    skip_tol : float, optional
        Edges whose lengths differ by at most ``skip_tol`` times their length and whose angles by at most
        ``skip_tol`` radians count as unchanged; default: equal to rounding.
    coordinate_scale : float, optional
        Largest absolute coordinate of the two meshes: NRIC computed from positions carry rounding of about
        ``eps * coordinate_scale`` in lengths and ``eps * coordinate_scale / length`` in angles, which the default
        tolerance allows for (so that a part moved rigidly counts as unchanged).

    Returns
    -------
    Region
    """
    if isinstance(rings, bool) or not isinstance(rings, (int, np.integer)) or rings < 0:
        raise NRICError(f"rings must be an integer >= 0, got {rings!r}")
    if skip_tol is not None and not (np.isfinite(skip_tol) and skip_tol >= 0):
        raise NRICError(f"skip_tol must be a finite number >= 0, got {skip_tol!r}")
    E = topo.n_edges
    za, zb = np.asarray(z_start, np.float64), np.asarray(z_end, np.float64)
    la, lb, ta, tb = za[:E], zb[:E], za[E:], zb[E:]
    length = np.maximum(la, lb)
    scale = length if coordinate_scale is None else np.maximum(length, float(coordinate_scale))
    len_tol = _ROUNDING * scale
    ang_tol = _ROUNDING * np.maximum(1.0, scale / np.maximum(length, np.finfo(np.float64).tiny))
    if skip_tol is not None:
        len_tol = np.maximum(len_tol, float(skip_tol) * length)
        ang_tol = np.maximum(ang_tol, float(skip_tol))
    changed = (np.abs(la - lb) > len_tol) | (np.abs(ta - tb) > ang_tol)
    n_vertices = topo.n_vertices
    region = np.zeros(n_vertices, bool)
    region[topo.edges[changed].ravel()] = True
    i, j = topo.edges[:, 0], topo.edges[:, 1]
    for _ in range(int(rings)):  # loop over buffer rings
        grow = region.copy()
        grow[j[region[i]]] = True
        grow[i[region[j]]] = True
        if np.array_equal(grow, region):  # the region covers its components: wider buffers change nothing
            break
        region = grow
    free = region[i] | region[j]
    # A vertex's conditions read the lengths and angles of its ring edges and the lengths opposite in its ring
    # faces: they remain wherever one of those is free.
    face_has_free = free[topo.face_edges].any(axis=1)
    touched = np.zeros(n_vertices, bool)
    touched[topo.faces[face_has_free].ravel()] = True
    interior = np.asarray(topo.one_rings.vertices, np.int64)
    return Region(free_edges=free, constrained_vertices=interior[touched[interior]],
                  n_changed_edges=int(changed.sum()), rings=int(rings))
