"""Combinatorics of a triangle mesh with fixed connectivity.

Everything here depends on the faces ``F`` only, never on positions, so two meshes with the same ``F`` share
one :class:`Topology` and one NRIC layout.

Glossary (used with the same names across the package)
------------------------------------------------------
``V``            ``(n_vertices, 3)`` float positions.
``F``            ``(n_faces, 3)`` int vertex indices, counter-clockwise seen from outside.
``edges``        ``(n_edges, 2)`` vertex pairs ``(i, j)`` with ``i < j``, sorted lexicographically: the
                 canonical edge order, a function of ``F`` alone.
local edge ``m`` of a face is the edge opposite its local vertex ``m``: ``{F[f, m+1], F[f, m+2]}`` (mod 3).
``face_edges``   ``(n_faces, 3)`` edge index of local edge ``m``.
``edge_faces``   ``(n_edges, 2)``: column 0 is the face that traverses the edge as ``i -> j`` (the face to
                 the left of ``i -> j``), column 1 the face that traverses ``j -> i``; ``-1`` where missing
                 (boundary edges have exactly one ``-1``).
``edge_opposite`` ``(n_edges, 2)`` the vertex of those faces opposite the edge, ``-1`` where missing.
``lengths``      ``(n_edges,)`` edge lengths; ``dihedrals`` ``(n_edges,)`` signed bending angles (0 on
                 boundary edges); ``z = [lengths, dihedrals]`` ``(2 * n_edges,)``.
``corner_angles`` ``(n_faces, 3)`` interior angle at local vertex ``m``.
interior vertex  a vertex none of whose edges is a boundary edge.
one-ring         the faces around an interior vertex in counter-clockwise order (about the outward normal).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .errors import MeshValidationError, NonManifoldError, OrientationError, TopologyMismatchError

__all__ = ["Topology", "DualTree", "check_same_connectivity", "as_topology", "BoundedCache"]


class BoundedCache:
    """A thread-safe mapping of at most ``maxsize`` entries, the least recently used dropped first.

    What modules derive from a :class:`Topology` (index tensors per device, sparsity patterns, reconstruction
    plans, the integrability operator) is kept here through :meth:`Topology.cached`. Entries are built outside
    the lock (a build may itself look up other entries, and builds are idempotent: two threads racing for one
    key build equal values and both get the one stored first). A dropped entry is only built again. A pickled
    or copied topology gets an empty cache (locks do not travel to other processes).
    """

    def __init__(self, maxsize: int = 128):
        self.maxsize = int(maxsize)
        self._data: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key, build):
        """The entry for ``key``, made by ``build()`` if there is none."""
        with self._lock:
            if key in self._data:
                self._data.move_to_end(key)
                return self._data[key]
        value = build()
        with self._lock:
            if key in self._data:  # another thread built it meanwhile: share that one
                self._data.move_to_end(key)
                return self._data[key]
            self._data[key] = value
            while len(self._data) > self.maxsize:
                self._data.popitem(last=False)
            return value

    def __contains__(self, key) -> bool:
        with self._lock:
            return key in self._data

    def __len__(self) -> int:
        with self._lock:
            return len(self._data)

    def values(self) -> list:
        """The entries now (a list: builds and drops by other threads do not change it)."""
        with self._lock:
            return list(self._data.values())

    def clear(self) -> None:
        with self._lock:
            self._data.clear()

    def __reduce__(self):
        return (type(self), (self.maxsize,))

    def __deepcopy__(self, memo):
        return type(self)(self.maxsize)

    def __copy__(self):
        return type(self)(self.maxsize)

    def __repr__(self):
        return f"BoundedCache({len(self)} of at most {self.maxsize} entries)"


@dataclass(frozen=True, eq=False)
class DualTree:
    """Breadth-first spanning tree of the dual graph (faces joined across interior edges), one per component.

    Faces appear in ``order`` level by level; ``order[level_offsets[k]:level_offsets[k+1]]`` is level ``k``
    (level 0 holds the seed faces, one per component).

    Attributes
    ----------
    seeds : (n_components,) int64 array
        Seed face of each component.
    order : (n_faces,) int64 array
        Faces in breadth-first order.
    parent : (n_faces,) int64 array
        ``parent[k]`` is the face from which ``order[k]`` was reached, ``-1`` for seeds.
    via_edge : (n_faces,) int64 array
        Edge crossed from ``parent[k]`` into ``order[k]``, ``-1`` for seeds.
    new_vertex : (n_faces,) int64 array
        Vertex first reached when ``order[k]`` is framed: the vertex of ``order[k]`` opposite ``via_edge[k]`` if
        no earlier face held it, else ``-1``. Seeds hold their three vertices themselves.
    level_offsets : (n_levels + 1,) int64 array
    """

    seeds: np.ndarray
    order: np.ndarray
    parent: np.ndarray
    via_edge: np.ndarray
    new_vertex: np.ndarray
    level_offsets: np.ndarray

    @property
    def n_levels(self) -> int:
        return len(self.level_offsets) - 1

    def levels(self):
        """Yield ``(faces, parents, via_edges, new_vertices)`` for every level after the seeds."""
        for k in range(1, self.n_levels):
            s = slice(self.level_offsets[k], self.level_offsets[k + 1])
            yield self.order[s], self.parent[s], self.via_edge[s], self.new_vertex[s]


@dataclass(frozen=True, eq=False)
class Topology:
    """Immutable connectivity tables of a manifold, consistently oriented triangle mesh.

    Build with :meth:`from_faces`. See the module docstring for the meaning of every table.
    """

    faces: np.ndarray
    n_vertices: int
    edges: np.ndarray
    face_edges: np.ndarray
    edge_faces: np.ndarray
    edge_opposite: np.ndarray
    edge_local: np.ndarray
    _cache: BoundedCache = field(default_factory=BoundedCache, repr=False)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_faces(cls, F, n_vertices: int | None = None, *, name: str = "F") -> "Topology":
        """Build and validate the tables for faces ``F``.

        Parameters
        ----------
        F : (n_faces, 3) int array-like
        n_vertices : int, optional
            Number of vertices (default ``F.max() + 1``). Every vertex must be used by a face.
        name : str
            How the faces are called in error messages (a file name, an argument name).

        Raises
        ------
        MeshValidationError, NonManifoldError, OrientationError
        """
        F = _as_faces(F, name)
        n_faces = len(F)
        if n_vertices is None:
            n_vertices = int(F.max()) + 1
        n_vertices = int(n_vertices)
        if F.min() < 0 or F.max() >= n_vertices:
            bad = int(np.flatnonzero((F < 0).any(1) | (F >= n_vertices).any(1))[0])
            raise MeshValidationError(
                f"{name}: vertex indices must lie in [0, {n_vertices}), got {F[bad].tolist()} at face {bad}"
            )
        repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 2] == F[:, 0])
        if repeated.any():
            bad = int(np.flatnonzero(repeated)[0])
            raise MeshValidationError(
                f"{name}: a face needs three distinct vertices, got {F[bad].tolist()} at face {bad} "
                f"({int(repeated.sum())} such faces)"
            )
        sorted_faces = np.sort(F, axis=1)
        _, first, counts = np.unique(sorted_faces, axis=0, return_index=True, return_counts=True)
        if (counts > 1).any():
            dup_rows = np.flatnonzero((sorted_faces == sorted_faces[first[counts > 1][0]]).all(1))
            raise MeshValidationError(
                f"{name}: duplicate faces, {F[dup_rows[0]].tolist()} appears at faces {dup_rows.tolist()}"
            )
        used = np.zeros(n_vertices, bool)
        used[F.ravel()] = True
        if not used.all():
            bad = int(np.flatnonzero(~used)[0])
            raise MeshValidationError(
                f"{name}: every vertex must belong to a face, vertex {bad} belongs to none "
                f"({int((~used).sum())} unused vertices)"
            )

        # Half-edge of local edge m runs F[m+1] -> F[m+2].
        tail = F[:, [1, 2, 0]].ravel()
        head = F[:, [2, 0, 1]].ravel()
        lo = np.minimum(tail, head)
        hi = np.maximum(tail, head)
        key = lo * n_vertices + hi
        uniq, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
        if (counts > 2).any():
            e = int(np.flatnonzero(counts > 2)[0])
            i, j = divmod(int(uniq[e]), n_vertices)
            faces_at = np.flatnonzero(inverse.reshape(-1, 3).__eq__(e).any(1))
            raise NonManifoldError(
                f"{name}: non-manifold edge ({i}, {j}) is shared by {int(counts[e])} faces "
                f"{faces_at.tolist()}, expected at most 2"
            )
        n_edges = len(uniq)
        edges = np.stack([uniq // n_vertices, uniq % n_vertices], axis=1)
        face_edges = inverse.reshape(n_faces, 3)
        forward = tail < head  # this half-edge runs i -> j
        side = np.where(forward, 0, 1)
        half_face = np.repeat(np.arange(n_faces), 3)
        half_local = np.tile(np.arange(3), n_faces)

        edge_faces = np.full((n_edges, 2), -1, np.int64)
        # Detect two half-edges landing in the same (edge, side) slot: inconsistent orientation.
        slot = inverse * 2 + side
        slot_sorted = np.sort(slot)
        clash = slot_sorted[1:][slot_sorted[1:] == slot_sorted[:-1]]
        if len(clash):
            e = int(clash[0] // 2)
            faces_at = half_face[inverse == e]
            raise OrientationError(
                f"{name}: faces {faces_at.tolist()} both traverse edge {tuple(edges[e].tolist())} in the same "
                f"direction; expected consistently oriented faces (the mesh may be non-orientable or have "
                f"flipped faces)"
            )
        edge_faces[inverse, side] = half_face
        edge_local = np.full((n_edges, 2), -1, np.int64)
        edge_local[inverse, side] = half_local
        edge_opposite = np.full((n_edges, 2), -1, np.int64)
        edge_opposite[inverse, side] = F.ravel()

        topo = cls(
            faces=F,
            n_vertices=n_vertices,
            edges=edges,
            face_edges=face_edges,
            edge_faces=edge_faces,
            edge_opposite=edge_opposite,
            edge_local=edge_local,
        )
        topo._check_vertex_fans(name)
        for arr in (F, edges, face_edges, edge_faces, edge_opposite, edge_local):
            arr.setflags(write=False)
        return topo

    def cached(self, key, build):
        """What ``build()`` derives from this topology, computed once per ``key`` and kept on it.

        The one cache of everything modules derive from the connectivity (index tensors per device, patterns,
        plans): bounded (least recently used entries dropped first, see :class:`BoundedCache`) and safe to use
        from several threads. ``key`` must name the module and every input ``build`` depends on besides the
        topology (a device, an edge selection).
        """
        return self._cache.get(key, build)

    # ------------------------------------------------------------------ counts
    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @property
    def n_edges(self) -> int:
        return len(self.edges)

    @property
    def n_interior_vertices(self) -> int:
        return len(self.interior_vertices)

    # ------------------------------------------------------------------ edges and vertices
    @cached_property
    def is_boundary_edge(self) -> np.ndarray:
        """``(n_edges,)`` bool: the edge has a single face."""
        return _frozen((self.edge_faces < 0).any(1))

    @cached_property
    def interior_edges(self) -> np.ndarray:
        """Indices of the edges with two faces, increasing."""
        return _frozen(np.flatnonzero(~self.is_boundary_edge))

    @cached_property
    def boundary_edges(self) -> np.ndarray:
        return _frozen(np.flatnonzero(self.is_boundary_edge))

    @cached_property
    def is_boundary_vertex(self) -> np.ndarray:
        """``(n_vertices,)`` bool: the vertex lies on a boundary edge."""
        mask = np.zeros(self.n_vertices, bool)
        mask[self.edges[self.is_boundary_edge].ravel()] = True
        return _frozen(mask)

    @cached_property
    def interior_vertices(self) -> np.ndarray:
        """Indices of the interior vertices, increasing."""
        return _frozen(np.flatnonzero(~self.is_boundary_vertex))

    @cached_property
    def vertex_degree(self) -> np.ndarray:
        return _frozen(np.bincount(self.edges.ravel(), minlength=self.n_vertices))

    @cached_property
    def face_neighbors(self) -> np.ndarray:
        """``(n_faces, 3)`` the face across local edge ``m``, ``-1`` at the boundary."""
        ef = self.edge_faces[self.face_edges]  # (n_faces, 3, 2)
        own = np.arange(self.n_faces)[:, None]
        return _frozen(np.where(ef[..., 0] == own, ef[..., 1], ef[..., 0]))

    # ------------------------------------------------------------------ corners and one-rings
    @cached_property
    def _corner_next(self) -> np.ndarray:
        """Counter-clockwise successor of every corner ``3 f + m`` around its vertex, ``-1`` at a boundary.

        In face ``(v, a, b)`` (counter-clockwise) the next face about ``v`` lies across edge ``{v, b}``, which
        is local edge ``m + 1``.
        """
        F = self.faces
        f = np.repeat(np.arange(self.n_faces), 3)
        m = np.tile(np.arange(3), self.n_faces)
        cross = (m + 1) % 3
        g = self.face_neighbors[f, cross]
        v = F[f, m]
        nxt = np.full(3 * self.n_faces, -1, np.int64)
        ok = g >= 0
        local_in_g = np.argmax(F[g[ok]] == v[ok, None], axis=1)
        nxt[ok] = 3 * g[ok] + local_in_g
        return nxt

    def _check_vertex_fans(self, name: str) -> None:
        """Every vertex's corners must form one fan (a cycle if interior, a path if on the boundary)."""
        nxt = self._corner_next
        n_corners = len(nxt)
        corner_vertex = self.faces.ravel()
        n_corner_at = np.bincount(corner_vertex, minlength=self.n_vertices)
        # Number of fans at a vertex = number of fan starts (corners with no predecessor) for boundary
        # vertices; the corners in cycles are counted by following successors from the fan starts.
        has_pred = np.zeros(n_corners, bool)
        has_pred[nxt[nxt >= 0]] = True
        starts = np.flatnonzero(~has_pred)
        n_starts = np.bincount(corner_vertex[starts], minlength=self.n_vertices)
        boundary = self.is_boundary_vertex
        bad = np.flatnonzero(boundary & (n_starts != 1))
        if len(bad) == 0:
            # Interior vertices: the successor cycle through the smallest corner must visit all corners.
            reach = self._ring_lengths()
            interior = ~boundary
            bad = np.flatnonzero(interior & (reach != n_corner_at))
        if len(bad):
            v = int(bad[0])
            raise NonManifoldError(
                f"{name}: non-manifold vertex {v}: its {int(n_corner_at[v])} faces do not form a single fan "
                f"({len(bad)} such vertices)"
            )

    def _ring_lengths(self) -> np.ndarray:
        """Length of the successor cycle through each interior vertex's first corner (0 for boundary)."""
        first, _ = self._first_corner_and_valence
        nxt = self._corner_next
        n = np.zeros(self.n_vertices, np.int64)
        cur = first.copy()
        alive = ~self.is_boundary_vertex
        max_steps = int(np.bincount(self.faces.ravel(), minlength=self.n_vertices).max())
        for _ in range(max_steps):
            idx = np.flatnonzero(alive)
            if len(idx) == 0:
                break
            n[idx] += 1
            cur[idx] = nxt[cur[idx]]
            alive[idx] = cur[idx] != first[idx]
        return n

    @cached_property
    def _first_corner_and_valence(self):
        corner_vertex = self.faces.ravel()
        order = np.argsort(corner_vertex, kind="stable")
        valence = np.bincount(corner_vertex, minlength=self.n_vertices)
        starts = np.concatenate([[0], np.cumsum(valence)[:-1]])
        return order[starts], valence

    @cached_property
    def one_rings(self) -> "OneRings":
        """Counter-clockwise one-rings of the interior vertices, padded to the largest valence."""
        first, valence = self._first_corner_and_valence
        verts = self.interior_vertices
        val = valence[verts]
        width = int(val.max()) if len(verts) else 0
        corners = np.full((len(verts), width), -1, np.int64)
        cur = first[verts].copy()
        nxt = self._corner_next
        for k in range(width):
            live = k < val
            corners[live, k] = cur[live]
            cur[live] = nxt[cur[live]]
        mask = corners >= 0
        safe = np.where(mask, corners, 0)
        ring_faces = np.where(mask, safe // 3, -1)
        ring_local = np.where(mask, safe % 3, -1)
        f, m = safe // 3, safe % 3
        # Edges of ring face t_k at v: incoming e_k = {v, F[m+1]} (local edge m+2), outgoing e_{k+1} =
        # {v, F[m+2]} (local edge m+1), opposite edge = local edge m.
        ring_edges = np.where(mask, self.face_edges[f, (m + 2) % 3], -1)
        return OneRings(
            vertices=_frozen(verts),
            valence=_frozen(val),
            faces=_frozen(ring_faces),
            local=_frozen(ring_local),
            edges=_frozen(ring_edges),
            mask=_frozen(mask),
        )

    # ------------------------------------------------------------------ components and global invariants
    @cached_property
    def face_components(self) -> np.ndarray:
        """``(n_faces,)`` component label of every face, 0-based, in order of lowest face index."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        ie = self.interior_edges
        a, b = self.edge_faces[ie, 0], self.edge_faces[ie, 1]
        graph = coo_matrix((np.ones(len(ie)), (a, b)), shape=(self.n_faces, self.n_faces))
        _, labels = connected_components(graph, directed=False)
        # Relabel so components are numbered by their lowest face.
        _, first = np.unique(labels, return_index=True)
        rank = np.empty(len(first), np.int64)
        rank[np.argsort(first)] = np.arange(len(first))
        return _frozen(rank[labels])

    @property
    def n_components(self) -> int:
        return int(self.face_components.max()) + 1 if self.n_faces else 0

    @cached_property
    def vertex_components(self) -> np.ndarray:
        lab = np.empty(self.n_vertices, np.int64)
        lab[self.faces.ravel()] = np.repeat(self.face_components, 3)
        return _frozen(lab)

    @cached_property
    def boundary_loops(self) -> list[np.ndarray]:
        """Boundary loops as vertex cycles, each following the boundary with the surface on its left."""
        be = self.boundary_edges
        if len(be) == 0:
            return []
        # Directed boundary half-edge: the direction in which its only face traverses it.
        forward = self.edge_faces[be, 0] >= 0
        tail = np.where(forward, self.edges[be, 0], self.edges[be, 1])
        head = np.where(forward, self.edges[be, 1], self.edges[be, 0])
        succ = np.full(self.n_vertices, -1, np.int64)
        succ[tail] = head
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        g = coo_matrix((np.ones(len(be)), (tail, head)), shape=(self.n_vertices,) * 2)
        _, labels = connected_components(g, directed=False)
        loops = []
        lab_b = labels[tail]
        for lab in np.unique(lab_b):  # loop over loops, not over vertices
            start = int(tail[lab_b == lab].min())
            n_in = int((lab_b == lab).sum())
            cyc = np.empty(n_in, np.int64)
            cur = start
            # Follow successors with repeated pointer doubling would be overkill: loops are short.
            for k in range(n_in):
                cyc[k] = cur
                cur = succ[cur]
            loops.append(cyc)
        return loops

    @property
    def n_boundary_loops(self) -> int:
        return len(self._boundary_loop_components)

    @property
    def euler_characteristic(self) -> int:
        return self.n_vertices - self.n_edges + self.n_faces

    @cached_property
    def component_genus(self) -> np.ndarray:
        """Genus of each component, from its Euler characteristic and boundary loop count."""
        c = self.n_components
        chi = (
            np.bincount(self.vertex_components, minlength=c)
            - np.bincount(self.vertex_components[self.edges[:, 0]], minlength=c)
            + np.bincount(self.face_components, minlength=c)
        )
        loops = np.bincount(self._boundary_loop_components, minlength=c)
        return _frozen((2 - chi - loops) // 2)

    @cached_property
    def _boundary_loop_components(self) -> np.ndarray:
        """Component of each boundary loop (one entry per loop), without ordering the loops' vertices."""
        be = self.boundary_edges
        if len(be) == 0:
            return np.zeros(0, np.int64)
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        a, b = self.edges[be, 0], self.edges[be, 1]
        g = coo_matrix((np.ones(len(be)), (a, b)), shape=(self.n_vertices,) * 2)
        _, labels = connected_components(g, directed=False)
        _, first = np.unique(labels[a], return_index=True)
        return self.vertex_components[a[first]]

    @property
    def genus(self) -> int:
        """Total genus (sum over components)."""
        return int(self.component_genus.sum())

    # ------------------------------------------------------------------ dual spanning tree
    @cached_property
    def dual_tree(self) -> DualTree:
        """Breadth-first dual spanning tree seeded at the lowest-index face of each component."""
        return self.make_dual_tree()

    def make_dual_tree(self, seed_faces=None) -> DualTree:
        """Breadth-first dual spanning tree, grown level by level from one seed face per component.

        Parameters
        ----------
        seed_faces : int or sequence of int, optional
            Seed faces; a component without a given seed is seeded at its lowest-index face.
        """
        comp = self.face_components
        seeds = np.full(self.n_components, -1, np.int64)
        if seed_faces is not None:
            given = np.atleast_1d(np.asarray(seed_faces, np.int64))
            if given.size and (given.min() < 0 or given.max() >= self.n_faces):
                raise ValueError(f"seed_faces must lie in [0, {self.n_faces}), got {given.tolist()}")
            if len(np.unique(comp[given])) != len(given):
                raise ValueError(f"seed_faces must name at most one face per component, got {given.tolist()}")
            seeds[comp[given]] = given
        missing = seeds < 0
        if missing.any():
            _, first = np.unique(comp, return_index=True)
            seeds[missing] = first[missing]

        visited = np.zeros(self.n_faces, bool)
        visited[seeds] = True
        order, parent, via = [seeds], [np.full(len(seeds), -1)], [np.full(len(seeds), -1)]
        offsets = [0, len(seeds)]
        frontier = seeds
        nbr, fe = self.face_neighbors, self.face_edges
        while len(frontier):
            cand = nbr[frontier].ravel()
            par = np.repeat(frontier, 3)
            edge = fe[frontier].ravel()
            ok = cand >= 0
            cand, par, edge = cand[ok], par[ok], edge[ok]
            ok = ~visited[cand]
            cand, par, edge = cand[ok], par[ok], edge[ok]
            cand, first = np.unique(cand, return_index=True)
            # Keep breadth-first order within the level: sort by the position of first discovery.
            keep = np.sort(first)
            cand, par, edge = cand[np.argsort(first)], par[keep], edge[keep]
            if len(cand) == 0:
                break
            visited[cand] = True
            order.append(cand)
            parent.append(par)
            via.append(edge)
            offsets.append(offsets[-1] + len(cand))
            frontier = cand
        order = np.concatenate(order)
        parent = np.concatenate(parent)
        via = np.concatenate(via)
        # The vertex a tree step adds is the one opposite the crossed edge, if no earlier face holds it.
        F = self.faces
        opposite = np.full(len(order), -1, np.int64)
        step = parent >= 0
        ef = self.edge_faces[via[step]]
        side = np.where(ef[:, 0] == order[step], 0, 1)
        opposite[step] = self.edge_opposite[via[step], side]
        seq = np.concatenate([F[seeds].ravel(), opposite[step]])
        where = np.concatenate([np.full(3 * len(seeds), -1), np.flatnonzero(step)])
        _, first_pos = np.unique(seq, return_index=True)
        new_vertex = np.full(len(order), -1, np.int64)
        firsts = first_pos[where[first_pos] >= 0]
        new_vertex[where[firsts]] = seq[firsts]
        return DualTree(
            seeds=_frozen(seeds),
            order=_frozen(order),
            parent=_frozen(parent),
            via_edge=_frozen(via),
            new_vertex=_frozen(new_vertex),
            level_offsets=_frozen(np.asarray(offsets, np.int64)),
        )

    @property
    def simply_connected(self) -> bool:
        """Every component is a disc or a sphere (genus 0, at most one boundary loop).

        Only then do the vertex integrability conditions make an NRIC vector a mesh's: on an annulus or a torus
        the holonomy around the non-contractible loops must vanish too, which no vertex condition sees.
        """
        loops = np.bincount(self._boundary_loop_components, minlength=self.n_components)
        return bool(np.all(self.component_genus == 0) and np.all(loops <= 1))

    # ------------------------------------------------------------------ comparisons
    def same_connectivity(self, other: "Topology") -> bool:
        return self.n_vertices == other.n_vertices and np.array_equal(self.faces, other.faces)

    def summary(self) -> dict:
        """Counts and invariants as plain Python values (for ``nric info``)."""
        return {
            "n_vertices": self.n_vertices,
            "n_edges": self.n_edges,
            "n_faces": self.n_faces,
            "n_components": self.n_components,
            "n_boundary_loops": self.n_boundary_loops,
            "n_boundary_edges": int(self.is_boundary_edge.sum()),
            "n_interior_vertices": self.n_interior_vertices,
            "euler_characteristic": self.euler_characteristic,
            "genus": self.genus,
            "component_genus": self.component_genus.tolist(),
            "closed": bool(not self.is_boundary_edge.any()),
            "simply_connected": self.simply_connected,
            "manifold": True,
            "consistently_oriented": True,
        }


@dataclass(frozen=True, eq=False)
class OneRings:
    """Counter-clockwise one-rings of the interior vertices, padded to the largest valence.

    Row ``r`` describes vertex ``vertices[r]``; column ``k < valence[r]`` is ring face ``t_k``:

    Attributes
    ----------
    vertices : (n_interior,) int64
    valence : (n_interior,) int64
    faces : (n_interior, max_valence) int64
        Ring faces ``t_k`` counter-clockwise, ``-1`` as padding.
    local : (n_interior, max_valence) int64
        Local index of the vertex in ``t_k``.
    edges : (n_interior, max_valence) int64
        ``e_k``, the edge shared by ``t_{k-1}`` and ``t_k`` (local edge ``local + 2`` of ``t_k``); the other
        edge of ``t_k`` at the vertex is ``e_{k+1}`` (local edge ``local + 1``).
    mask : (n_interior, max_valence) bool
    """

    vertices: np.ndarray
    valence: np.ndarray
    faces: np.ndarray
    local: np.ndarray
    edges: np.ndarray
    mask: np.ndarray


def check_same_connectivity(F_a, F_b, n_vertices_a=None, n_vertices_b=None, *, names=("A", "B")) -> None:
    """Raise :class:`TopologyMismatchError` unless two face arrays (and vertex counts) are identical."""
    a, b = names
    if n_vertices_a is not None and n_vertices_b is not None and n_vertices_a != n_vertices_b:
        raise TopologyMismatchError(
            f"{a} and {b} must share connectivity: {a} has {n_vertices_a} vertices, {b} has {n_vertices_b}"
        )
    F_a, F_b = np.asarray(F_a), np.asarray(F_b)
    if F_a.shape != F_b.shape:
        raise TopologyMismatchError(
            f"{a} and {b} must share connectivity: {a} has {len(F_a)} faces, {b} has {len(F_b)}"
        )
    diff = np.flatnonzero((F_a != F_b).any(axis=1))
    if len(diff):
        raise TopologyMismatchError(
            f"{a} and {b} must share connectivity: F differs in {len(diff)} of {len(F_a)} faces "
            f"(first at face {int(diff[0])}: {F_a[diff[0]].tolist()} vs {F_b[diff[0]].tolist()})"
        )


def _as_faces(F, name: str) -> np.ndarray:
    arr = np.asarray(F)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise MeshValidationError(f"{name}: expected faces of shape (n_faces, 3) (triangles), got {arr.shape}")
    if len(arr) == 0:
        raise MeshValidationError(f"{name}: expected at least one face, got none")
    if not np.issubdtype(arr.dtype, np.integer):
        if not np.issubdtype(arr.dtype, np.floating) or not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise MeshValidationError(f"{name}: face indices must be integers, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=np.int64)


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def as_topology(F, n_vertices=None) -> "Topology":
    """``F`` itself if it is a :class:`Topology`, else the topology of faces given as an array or tensor."""
    if isinstance(F, Topology):
        return F
    if hasattr(F, "detach"):  # a torch tensor, on any device
        F = F.detach().cpu().numpy()
    return Topology.from_faces(np.asarray(F), n_vertices)
