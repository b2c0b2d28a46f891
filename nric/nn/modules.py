"""The basic torch modules: the NRIC map, the shell energy, integrability, a learnable shape, a learnable path.

Every module takes leading batch dimensions, follows the dtype and device of its inputs or buffers (move a
module with ``.to(device, dtype)``; buffers start in float64 on the CPU) and never downcasts float64 input.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..coords import nric_map
from ..energies import ShellEnergy
from ..errors import InadmissibleNRICError
from ..integrability import Integrability
from ..reconstruct import reconstruct_frames
from ..topology import as_topology as _topology
from .admissible import DEFAULT_FRACTION, admissible_lengths, length_box

__all__ = ["NRICMap", "ShellEnergyModule", "IntegrabilityModule", "NRICShape", "DiscreteGeodesic"]

PARAMETRIZATIONS = ("admissible", "raw")


def _positions(V, name: str) -> torch.Tensor:
    """``V`` as a detached float64 CPU tensor (array or tensor of any device; float32 is widened exactly)."""
    if isinstance(V, torch.Tensor):
        t = V.detach().to("cpu")
    else:
        t = torch.as_tensor(np.asarray(V))
    if not t.is_floating_point():
        raise TypeError(f"{name}: expected floating-point positions, got dtype {t.dtype}")
    t = t.to(torch.float64)
    if t.ndim < 2 or t.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (..., n_vertices, 3), got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: positions must be finite")
    return t.contiguous()


def _in_transform(t: torch.Tensor) -> bool:
    """Inside a torch.func transform (vmap, grad, jacfwd, ...), where no Python bool of a value exists."""
    try:
        return bool(torch._C._functorch.is_functorch_wrapped_tensor(t))
    except AttributeError:  # pragma: no cover - older torch
        return False


class NRICMap(nn.Module):
    """``forward(V) -> z``: positions ``(..., n_vertices, 3)`` to NRIC ``(..., 2 * n_edges)`` (``[lengths,
    dihedrals]``, closed-form backward and jvp, twice differentiable, works under ``torch.func``)."""

    def __init__(self, faces):
        super().__init__()
        self.topo = _topology(faces)

    def forward(self, V: torch.Tensor) -> torch.Tensor:
        return nric_map(V, self.topo)

    def extra_repr(self) -> str:
        return f"n_vertices={self.topo.n_vertices}, n_edges={self.topo.n_edges}"


def _reference_pair(reference, n_vertices: int):
    """``reference`` (positions ``(n_vertices, 3)``, a pair ``(A, B)`` or a ``(2, n_vertices, 3)`` array) as
    ``(A, B or None)`` float64 CPU tensors."""
    if isinstance(reference, (tuple, list)):
        if len(reference) != 2:
            raise ValueError(f"reference: expected positions (n_vertices, 3) or a pair (A, B), got a sequence of "
                             f"{len(reference)} items")
        A, B = _positions(reference[0], "reference[0]"), _positions(reference[1], "reference[1]")
    else:
        V = _positions(reference, "reference")
        if V.ndim == 3 and V.shape[0] == 2:
            A, B = V[0], V[1]
        else:
            A, B = V, None
    for name, X in (("reference", A), ("reference", B)):
        if X is not None and X.shape != (n_vertices, 3):
            raise ValueError(f"{name}: expected positions of shape (n_vertices={n_vertices}, 3) or a pair of them, "
                             f"got {tuple(X.shape)}")
    return A, B


def _resolve_weight(A, B, topo, bending_weight, bending_ratio) -> tuple[float, str]:
    """:func:`nric.regime.resolve_bending_weight` of float64 CPU positions (a float: positions are data here)."""
    from ..regime import resolve_bending_weight

    as_array = lambda X: None if X is None else X.numpy()  # noqa: E731 (a given weight needs no shape)
    weight, how = resolve_bending_weight(as_array(A), as_array(B), topo.edges, bending_weight, bending_ratio)
    return float(weight), how


class ShellEnergyModule(nn.Module):
    """``forward(z_ref, z_def) -> W``: the discrete shell energy (NRIC.md §5), batched over leading dims.

    The bending weight is fixed at construction. NRIC alone do not carry the size the default weight scales
    with (the bounding box of the mesh), and a weight re-resolved from every ``z_ref`` would make ``W`` a
    different functional (no longer ``membrane + w * bending`` with one ``w``), so the default is resolved from
    the ``reference`` shape given here, exactly as :func:`nric.interpolate` resolves it for a pair.

    Parameters
    ----------
    faces : (n_faces, 3) int array or Topology
    bending_weight : float, optional
        The weight as is. ``None`` (default): resolved from ``reference`` by
        :func:`nric.regime.resolve_bending_weight` (the paper's 1e-3 for meshes of about unit size, scaled with
        the squared size otherwise, or from ``bending_ratio``).
    mu, lam : float
    check : bool
        ``True`` (default): inadmissible NRIC are an error. For CPU tensors the error is raised at once,
        naming the face (:class:`~nric.errors.InadmissibleNRICError`); on other devices the test is an
        asynchronous device-side assertion (no host synchronisation; the error surfaces at the next
        synchronisation; :meth:`diagnose` names the face). Skipped inside ``torch.func`` transforms.
        ``False``: the energy is ``+inf`` there.
    reference : (n_vertices, 3) array or tensor, or a pair (A, B), optional
        The shape (or the pair, as for a path from A to B) the default weight and ``bending_ratio`` refer to.
        Required unless ``bending_weight`` is given.
    bending_ratio : float, optional
        ``bending_weight / mean_edge_length(reference)^2`` (instead of ``bending_weight``; see
        :mod:`nric.regime`).

    Attributes
    ----------
    bending_weight : float
        The weight used; ``bending_weight_source`` says where it came from (``"given"``, ``"from
        bending_ratio"``, ``"default"``).

    Raises
    ------
    ValueError
        Neither ``bending_weight`` nor ``reference`` given, both ``bending_weight`` and ``bending_ratio``, or
        a negative or non-finite value.
    """

    def __init__(self, faces, bending_weight: float | None = None, mu: float = 1.0, lam: float = 1.0,
                 check: bool = True, *, reference=None, bending_ratio: float | None = None):
        super().__init__()
        self.topo = _topology(faces)
        if reference is None:
            if bending_ratio is not None:
                raise ValueError("ShellEnergyModule: bending_ratio needs reference= (the mesh whose mean edge length "
                                 "it refers to); pass reference=V, or give bending_weight instead")
            if bending_weight is None:
                raise ValueError(
                    "ShellEnergyModule: bending_weight=None needs reference= (the mesh, or the pair (A, B), whose "
                    "size the default weight scales with; z alone does not carry it); pass reference=V or an "
                    "explicit bending_weight= (the paper's 1e-3 suits meshes of about unit size)")
            A = B = None
        else:
            A, B = _reference_pair(reference, self.topo.n_vertices)
        weight, how = _resolve_weight(A, B, self.topo, bending_weight, bending_ratio)
        self.bending_weight, self.bending_weight_source = weight, how
        self.energy = ShellEnergy(self.topo, bending_weight=weight, mu=mu, lam=lam)
        self.check = bool(check)

    def forward(self, z_ref: torch.Tensor, z_def: torch.Tensor) -> torch.Tensor:
        value = self.energy.value(z_ref, z_def, check=False)
        if self.check and not _in_transform(value):
            if value.device.type == "cpu":
                if not bool(torch.isfinite(value).all()):
                    raise InadmissibleNRICError(self.diagnose(z_ref, z_def))
            else:
                torch._assert_async(torch.isfinite(value).all(),
                                    "ShellEnergyModule: inadmissible NRIC (call diagnose(z_ref, z_def) for the face)")
        return value

    def diagnose(self, z_ref, z_def) -> str:
        """Message naming the first inadmissible face or angle (a host synchronisation)."""
        z_ref, z_def = self.energy._prepare(z_ref, z_def)
        return self.energy._diagnose(z_ref, z_def)

    def extra_repr(self) -> str:
        e = self.energy
        return f"n_edges={e.n_edges}, bending_weight={e.bending_weight}, mu={e.mu}, lam={e.lam}, check={self.check}"


class IntegrabilityModule(nn.Module):
    """``forward(z) -> G``: integrability residuals ``(..., 3 * n_interior_vertices)`` of NRIC ``(..., 2E)``
    (zero exactly for a mesh's NRIC; ``+inf`` in rings with an invalid triangle)."""

    def __init__(self, faces):
        super().__init__()
        self.topo = _topology(faces)
        self.op = Integrability(self.topo)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.op.values(z)

    def extra_repr(self) -> str:
        return f"n_edges={self.topo.n_edges}, n_constraints={self.op.n_constraints}"


def _central_faces(topo) -> np.ndarray:
    """One face per connected component near the centre of the dual graph (the face adjacency graph): up to six
    far-apart faces are found by breadth-first sweeps; the face with the smallest largest depth from them."""
    nbr = np.asarray(topo.face_neighbors)
    comp = np.asarray(topo.face_components)

    def depths(start):
        d = np.full(topo.n_faces, -1, np.int64)
        d[start] = 0
        frontier, level = np.asarray([start]), 0
        while len(frontier):
            cand = nbr[frontier].ravel()
            cand = np.unique(cand[cand >= 0])
            cand = cand[d[cand] < 0]
            level += 1
            d[cand] = level
            frontier = cand
        return d

    seeds = []
    for c in range(int(comp.max()) + 1):
        members = np.flatnonzero(comp == c)
        # Farthest-point sampling of up to six extremal faces, then the face whose largest depth from them
        # is smallest (ties: the smallest sum) approximates the centre in linear time.
        dist = [depths(int(members[0]))]
        sources = []
        for _ in range(6):
            far = int(members[np.argmax(np.min(dist[1:] if sources else dist, axis=0)[members])])
            if far in sources:
                break
            sources.append(far)
            dist.append(depths(far))
        d = np.stack(dist[1:])[:, members]
        key = d.max(0) * (d.shape[0] * topo.n_faces + 1) + d.sum(0)
        seeds.append(int(members[np.argmin(key)]))
    return np.asarray(seeds, np.int64)


class NRICShape(nn.Module):
    """A mesh (or a batch of meshes of one connectivity) whose NRIC are learnable parameters.

    Parameters
    ----------
    V : (..., n_vertices, 3) array or tensor
        Initial positions (any leading batch shape); they also fix the start of the rigid placement of
        ``forward()`` (the seed face of each component is integrated as in ``V``, then moved by the learnable
        placement) and, by default, the reference lengths.
    F : (n_faces, 3) int array or Topology
    parametrization : {"admissible", "raw"}
        ``"admissible"`` (default): lengths are ``l0 * exp(w * tanh(u / w))`` of a parameter ``u`` (see
        :mod:`nric.nn.admissible`), so every triangle stays valid for any ``u`` and the optimiser works in
        relative length changes; dihedrals are a free parameter (boundary-edge angles held at 0). ``"raw"``:
        ``lengths`` and ``dihedrals`` are the parameters themselves, as in earlier versions.
    fraction : float
        Box fraction of the admissible map.
    placement : bool
        ``True`` (default): a learnable rigid motion moves the integrated shape, so a fit can rotate and
        translate it (NRIC fix a shape only up to one; without it the seed face stays where it is in ``V``, and
        a target that is moved rigidly against ``V`` cannot be reached). ``False``: the seed face of every
        component stays as in ``V`` (the earlier behaviour).

    Attributes
    ----------
    length_params : (..., n_edges) nn.Parameter
        ``u`` (admissible parametrisation only).
    dihedrals : (..., n_edges) tensor
        A parameter (raw) or ``dihedral_scale * dihedral_params`` (admissible).
    dihedral_params : (..., n_edges) nn.Parameter
        Dihedrals in units of ``dihedral_scale`` = bounding-box diagonal / mean edge length of ``V`` (admissible
        only): Adam moves every parameter by about its learning rate per step, and a bend of O(1) radians over
        the mesh changes each dihedral by about its share of the edges across it, so in these units the
        dihedrals travel their way in as many steps as the lengths cross their box.
    seed_faces : (n_components,) int array or None
        With ``placement=True``, the integration starts at the face nearest the centre of the dual graph in every
        component (the shortest lever arms from the seed); ``None`` (``placement=False``): the lowest-index
        face, as before.
    rotation_params : (..., 3) nn.Parameter
        Axis-angle vector (radians) of the placement's rotation about ``placement_center``; zero at init
        (``placement=True`` only).
    translation_params : (..., 3) nn.Parameter
        The placement's translation in units of ``placement_scale`` (so that an optimiser's step means the
        same for any mesh size, as ``length_params`` are relative); zero at init (``placement=True`` only).
    rotation : (..., 3, 3) tensor, translation : (..., 3) tensor
        The placement: ``forward() = (X - c) @ rotation^T + c + translation`` for the integrated positions
        ``X`` and ``c = placement_center`` (identity when ``placement=False``).
    lengths : (..., n_edges) tensor
        A parameter (raw) or the differentiable image of ``length_params`` (admissible).
    anchor : (..., n_vertices, 3) buffer
    placement_center : (..., 3) buffer, placement_scale : (..., 1) buffer
        Centroid and bounding-box diagonal of ``V`` (``placement=True`` only).
    reference_lengths, length_box : (..., n_edges) buffers (admissible parametrisation only)
    """

    def __init__(self, V, F, *, parametrization: str = "admissible", fraction: float = DEFAULT_FRACTION,
                 placement: bool = True):
        super().__init__()
        if parametrization not in PARAMETRIZATIONS:
            raise ValueError(f"parametrization: expected one of {PARAMETRIZATIONS}, got {parametrization!r}")
        V = _positions(V, "V")
        self.topo = _topology(F, V.shape[-2])
        if V.shape[-2] != self.topo.n_vertices:
            raise ValueError(f"V: expected {self.topo.n_vertices} vertices (from F), got {V.shape[-2]}")
        self.parametrization = parametrization
        self.fraction = float(fraction)
        z = nric_map(V, self.topo).detach()
        E = self.topo.n_edges
        self.register_buffer("anchor", V.clone())
        if parametrization == "raw":
            self.lengths = nn.Parameter(z[..., :E].clone())
        else:
            interior = torch.zeros(E, dtype=torch.float64)
            interior[torch.as_tensor(np.array(self.topo.interior_edges))] = 1.0
            self.register_buffer("reference_lengths", z[..., :E].clone())
            self.register_buffer("length_box", length_box(self.reference_lengths, self.topo, self.fraction))
            self.register_buffer("_interior_mask", interior)
            self.length_params = nn.Parameter(torch.zeros_like(z[..., :E]))
        self.placement = bool(placement)
        if parametrization == "raw":
            self.dihedrals = nn.Parameter(z[..., E:].clone())
        else:
            # Dihedrals in units of diag / mean edge length (the number of edges across the mesh): Adam moves
            # every parameter by about lr per step, and an O(1)-radian bend spread over the edges across the mesh
            # needs each of them to travel as far as the lengths' whole box; in these units it does so in
            # comparable steps (measured: plate121 A -> B 7.4 % -> 0.01 % of the initial loss in 1000 steps).
            mean_length = z[..., :E].mean(-1, keepdim=True)
            diag = torch.linalg.vector_norm(V.amax(-2) - V.amin(-2), dim=-1, keepdim=True)
            self.register_buffer("dihedral_scale", diag / mean_length)
            self.dihedral_params = nn.Parameter(z[..., E:] / self.dihedral_scale)
        # With a placement, integrate from the centre of the dual graph (smallest breadth-first depth): the
        # shortest lever arms from the seed face, so a dihedral near the seed does not swing the whole mesh.
        self.seed_faces = _central_faces(self.topo) if self.placement else None
        self._integrability = Integrability(self.topo)
        if self.placement:
            # Rotation about the centroid (not the origin): rotation and translation then act nearly
            # independently, which keeps the optimisation well conditioned wherever the mesh sits.
            self.register_buffer("placement_center", V.mean(-2))
            self.register_buffer("placement_scale", torch.linalg.vector_norm(V.amax(-2) - V.amin(-2), dim=-1,
                                                                             keepdim=True))
            self.rotation_params = nn.Parameter(torch.zeros(*V.shape[:-2], 3, dtype=torch.float64))
            self.translation_params = nn.Parameter(torch.zeros(*V.shape[:-2], 3, dtype=torch.float64))

    def __getattr__(self, name):
        if name == "lengths" and self.__dict__.get("parametrization") == "admissible":
            return admissible_lengths(self.length_params, self.reference_lengths, self.length_box)
        if name == "dihedrals" and self.__dict__.get("parametrization") == "admissible":
            return self.dihedral_params * self.dihedral_scale.to(self.dihedral_params.dtype)
        return super().__getattr__(name)

    @property
    def batch_shape(self) -> torch.Size:
        return self.anchor.shape[:-2]

    @property
    def z(self) -> torch.Tensor:
        """``(..., 2 * n_edges)`` ``[lengths, dihedrals]`` (differentiable in the parameters)."""
        if self.parametrization == "raw":
            return torch.cat([self.lengths, self.dihedrals], dim=-1)
        return torch.cat([self.lengths, self.dihedrals * self._interior_mask], dim=-1)

    @property
    def rotation(self) -> torch.Tensor:
        """``(..., 3, 3)`` rotation of the placement: the exponential of the skew matrix of ``rotation_params``
        (smooth everywhere, the identity at 0; differentiable to any order)."""
        if not self.placement:
            eye = torch.eye(3, dtype=self.anchor.dtype, device=self.anchor.device)
            return eye.expand(*self.batch_shape, 3, 3)
        w = self.rotation_params
        zero = torch.zeros_like(w[..., 0])
        x, y, z = w.unbind(-1)
        skew = torch.stack([torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1),
                            torch.stack([-y, x, zero], -1)], -2)
        return torch.linalg.matrix_exp(skew)

    @property
    def translation(self) -> torch.Tensor:
        """``(..., 3)`` translation of the placement (``placement_scale * translation_params``)."""
        if not self.placement:
            return self.anchor.new_zeros(*self.batch_shape, 3)
        return self.placement_scale.to(self.translation_params.dtype) * self.translation_params

    def forward(self) -> torch.Tensor:
        """``(..., n_vertices, 3)`` positions integrated from the NRIC along the dual tree (exact if integrable),
        seed faces placed as in ``anchor``, then moved by the learnable rigid placement; differentiable, finite
        values and gradients for any parameters."""
        z = self.z
        X = reconstruct_frames(z, self.topo, like=self.anchor.to(z.dtype), seed_face=self.seed_faces)
        if not self.placement:
            return X
        c = self.placement_center.to(X.dtype)[..., None, :]
        R = self.rotation.to(X.dtype)
        return (X - c) @ R.transpose(-1, -2) + c + self.translation.to(X.dtype)[..., None, :]

    def integrability(self) -> torch.Tensor:
        """``(..., 3 * n_interior_vertices)`` residual ``G(z)``; zero exactly when the NRIC are a mesh's."""
        return self._integrability.values(self.z)

    @torch.no_grad()
    def rebase(self) -> None:
        """Move the admissible box to the current lengths (``length_params`` become 0, nothing else changes)."""
        if self.parametrization != "admissible":
            raise ValueError("rebase: only the 'admissible' parametrisation has a reference to move")
        current = self.lengths.detach()
        self.reference_lengths.copy_(current)
        self.length_box.copy_(length_box(current, self.topo, self.fraction))
        self.length_params.zero_()

    def extra_repr(self) -> str:
        return (f"batch_shape={tuple(self.batch_shape)}, n_vertices={self.topo.n_vertices}, "
                f"n_edges={self.topo.n_edges}, parametrization={self.parametrization!r}, placement={self.placement}")


class DiscreteGeodesic(nn.Module):
    """Inner shapes of a discrete path from A to B in NRIC (or of a batch of such paths), as one parameter.

    For gradients with respect to the end shapes use :func:`nric.nn.geodesic_path`; here the ends are fixed
    buffers and ``z_inner`` is the variable (for training loops on the path itself and for :meth:`solve`).

    Parameters
    ----------
    A, B : (..., n_vertices, 3) arrays or tensors
        End shapes (the same batch shape: a batch of pairs of one connectivity). Any device.
    F : (n_faces, 3) int array or Topology
    n_steps : int
        ``K``; ``z_inner`` holds ``K - 1`` shapes per pair.
    bending_weight, mu, lam : float
        ``bending_weight=None`` (default): resolved per pair from A and B by
        :func:`nric.regime.resolve_bending_weight`, as :func:`nric.interpolate` does (the paper's 1e-3 for
        meshes of about unit size, scaled with the squared size otherwise).
    bending_ratio : float, optional
        ``bending_weight / mean_edge_length(A)^2`` (instead of ``bending_weight``), per pair.
    start : {"linear", "half", "least-squares"}

    Attributes
    ----------
    bending_weights : (...) float64 buffer
        The weight of every pair (``batch_shape``).

    The ends are fixed, so no rigid placement is learnt (the path energy does not depend on one); :meth:`vertices`
    integrates every shape with the seed face placed as in A.
    """

    def __init__(self, A, B, F, n_steps: int, *, bending_weight: float | None = None, mu: float = 1.0,
                 lam: float = 1.0, bending_ratio: float | None = None, start: str = "linear"):
        super().__init__()
        from ..geodesic import start_path

        if int(n_steps) != n_steps or n_steps < 2:
            raise ValueError(f"n_steps must be an integer >= 2 (a path with inner shapes), got {n_steps!r}")
        A, B = _positions(A, "A"), _positions(B, "B")
        if A.shape != B.shape:
            raise ValueError(f"A, B: expected the same shape (..., n_vertices, 3), got {tuple(A.shape)} and "
                             f"{tuple(B.shape)}")
        from ..space import ShapeSpace

        # The space of the pairs' connectivity: their energies, constraints and the solver's set-up, reused
        # by every solve() of every pair (one pattern: same n_steps, every entry free).
        self.space = ShapeSpace(_topology(F, A.shape[-2]), mu=mu, lam=lam)
        self.topo = self.space.topo
        self.n_steps = int(n_steps)
        self.mu, self.lam = float(mu), float(lam)
        self._integrability = self.space.constraints()
        zA, zB = nric_map(A, self.topo).detach(), nric_map(B, self.topo).detach()
        batch = A.shape[:-2]
        flat_A, flat_zA, flat_zB = A.reshape(-1, *A.shape[-2:]), zA.reshape(-1, zA.shape[-1]), zB.reshape(-1, zA.shape[-1])
        flat_B = B.reshape(-1, *B.shape[-2:])
        weights = [_resolve_weight(a, b, self.topo, bending_weight, bending_ratio)[0]
                   for a, b in zip(flat_A, flat_B)]  # loop over pairs: each pair's size decides its weight
        self._pair_weights = weights  # exact floats: the keys of _energies (the buffer follows .to(dtype))
        self.register_buffer("bending_weights", torch.tensor(weights, dtype=torch.float64).reshape(batch),
                             persistent=False)
        self._energies = {w: self.space.energy(w) for w in set(weights)}
        if len(self._energies) > 1:
            # Pairs of different sizes: W = W_mem + w_pair * W_bend, both parts batched over all pairs.
            self._split = (ShellEnergy(self.topo, bending_weight=0.0, mu=mu, lam=lam),
                           ShellEnergy(self.topo, bending_weight=1.0, membrane_weight=0.0))
        else:
            self._split = None
        starts = [start_path(flat_zA[k].numpy(), flat_zB[k].numpy(), self.n_steps, start, topo=self.topo,
                             V_start=flat_A[k].numpy())[1:-1] for k in range(flat_zA.shape[0])]  # loop over pairs
        Z0 = torch.from_numpy(np.ascontiguousarray(np.stack(starts))).reshape(*batch, self.n_steps - 1, zA.shape[-1])
        self.register_buffer("z_start", zA)
        self.register_buffer("z_end", zB)
        self.register_buffer("anchor", A)
        self.z_inner = nn.Parameter(Z0)
        self.last_result = None

    @property
    def batch_shape(self) -> torch.Size:
        return self.z_start.shape[:-1]

    def path(self) -> torch.Tensor:
        """``(..., K + 1, 2E)`` all shapes, ends fixed."""
        dt = self.z_inner.dtype
        return torch.cat([self.z_start.to(dt)[..., None, :], self.z_inner, self.z_end.to(dt)[..., None, :]], dim=-2)

    @property
    def energy(self) -> ShellEnergy:
        """The shell energy of the pairs (one weight for all of them; see :attr:`bending_weights`)."""
        if self._split is not None:
            raise RuntimeError("energy: the pairs of this batch have different bending weights (see "
                                 "bending_weights); step_energies() evaluates each with its own")
        return next(iter(self._energies.values()))

    def step_energies(self) -> torch.Tensor:
        """``(..., K)`` segment energies ``W[z_s, z_{s+1}]`` (``+inf`` where inadmissible)."""
        Z = self.path()
        ref, deformed = Z[..., :-1, :], Z[..., 1:, :]
        if self._split is None:
            return self.energy.value(ref, deformed, check=False)
        membrane, bending = self._split
        weight = self.bending_weights.to(Z.dtype)[..., None]
        return membrane.value(ref, deformed, check=False) + weight * bending.value(ref, deformed, check=False)

    def forward(self) -> torch.Tensor:
        """Path energy ``K * sum_s W[z_s, z_{s+1}]``, shape ``batch_shape`` (differentiable in ``z_inner``)."""
        return self.n_steps * self.step_energies().sum(-1)

    def integrability(self) -> torch.Tensor:
        """``(..., K - 1, 3 * n_interior_vertices)`` constraint residuals of the inner shapes."""
        return self._integrability.values(self.z_inner)

    @torch.no_grad()
    def solve(self, **solver_options):
        """Minimise the path energy under integrability with :func:`nric.optim.kkt_newton`, in place, one solve
        per pair (float64, CPU; written back in the parameter's dtype and device).

        Returns the :class:`nric.optim.SolverResult` (a list of them for a batch); ``z_inner`` holds the solution.
        """
        E2 = 2 * self.topo.n_edges
        zs = self.z_start.detach().cpu().double().reshape(-1, E2)
        ze = self.z_end.detach().cpu().double().reshape(-1, E2)
        inner = self.z_inner.detach().cpu().double().reshape(-1, self.n_steps - 1, E2)
        results, solved = [], []
        weights = self._pair_weights
        for k in range(zs.shape[0]):  # loop over pairs: one solve each
            problem = self.space.path_problem(zs[k].numpy(), ze[k].numpy(), self.n_steps, bending_weight=weights[k])
            result = self.space.kkt_newton(problem, problem.x_from_path(inner[k].numpy()), **solver_options)
            solved.append(problem.path(result.x)[1:-1])
            results.append(result)
        Z = torch.stack(solved).reshape(self.z_inner.shape)
        self.z_inner.copy_(Z.to(dtype=self.z_inner.dtype, device=self.z_inner.device))
        self.last_result = results[0] if len(self.batch_shape) == 0 else results
        return self.last_result

    def vertices(self) -> torch.Tensor:
        """``(..., K + 1, n_vertices, 3)`` shapes integrated from the path's NRIC (differentiable)."""
        Z = self.path()
        like = self.anchor.to(Z.dtype)[..., None, :, :]
        return reconstruct_frames(Z, self.topo, like=like)

    def extra_repr(self) -> str:
        return f"batch_shape={tuple(self.batch_shape)}, n_steps={self.n_steps}, n_edges={self.topo.n_edges}"
