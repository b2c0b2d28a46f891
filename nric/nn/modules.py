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


class ShellEnergyModule(nn.Module):
    """``forward(z_ref, z_def) -> W``: the discrete shell energy (NRIC.md §5), batched over leading dims.

    Parameters
    ----------
    faces : (n_faces, 3) int array or Topology
    bending_weight, mu, lam : float
    check : bool
        ``True`` (default): inadmissible NRIC are an error. For CPU tensors the error is raised at once,
        naming the face (:class:`~nric.errors.InadmissibleNRICError`); on other devices the test is an
        asynchronous device-side assertion (no host synchronisation; the error surfaces at the next
        synchronisation; :meth:`diagnose` names the face). Skipped inside ``torch.func`` transforms.
        ``False``: the energy is ``+inf`` there.
    """

    def __init__(self, faces, bending_weight: float = 1e-3, mu: float = 1.0, lam: float = 1.0, check: bool = True):
        super().__init__()
        self.topo = _topology(faces)
        self.energy = ShellEnergy(self.topo, bending_weight=bending_weight, mu=mu, lam=lam)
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


class NRICShape(nn.Module):
    """A mesh (or a batch of meshes of one connectivity) whose NRIC are learnable parameters.

    Parameters
    ----------
    V : (..., n_vertices, 3) array or tensor
        Initial positions (any leading batch shape); they also fix the rigid placement of ``forward()`` (the
        seed face of each component is placed as in ``V``) and, by default, the reference lengths.
    F : (n_faces, 3) int array or Topology
    parametrization : {"admissible", "raw"}
        ``"admissible"`` (default): lengths are ``l0 * exp(w * tanh(u / w))`` of a parameter ``u`` (see
        :mod:`nric.nn.admissible`), so every triangle stays valid for any ``u`` and the optimiser works in
        relative length changes; dihedrals are a free parameter (boundary-edge angles held at 0). ``"raw"``:
        ``lengths`` and ``dihedrals`` are the parameters themselves, as in earlier versions.
    fraction : float
        Box fraction of the admissible map.

    Attributes
    ----------
    length_params : (..., n_edges) nn.Parameter
        ``u`` (admissible parametrisation only).
    dihedrals : (..., n_edges) nn.Parameter
    lengths : (..., n_edges) tensor
        A parameter (raw) or the differentiable image of ``length_params`` (admissible).
    anchor : (..., n_vertices, 3) buffer
    reference_lengths, length_box : (..., n_edges) buffers (admissible parametrisation only)
    """

    def __init__(self, V, F, *, parametrization: str = "admissible", fraction: float = DEFAULT_FRACTION):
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
        self.dihedrals = nn.Parameter(z[..., E:].clone())
        self._integrability = Integrability(self.topo)

    def __getattr__(self, name):
        if name == "lengths" and self.__dict__.get("parametrization") == "admissible":
            return admissible_lengths(self.length_params, self.reference_lengths, self.length_box)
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

    def forward(self) -> torch.Tensor:
        """``(..., n_vertices, 3)`` positions integrated from the NRIC along the dual tree (exact if integrable),
        seed faces placed as in ``anchor``; differentiable, finite values and gradients for any parameters."""
        z = self.z
        return reconstruct_frames(z, self.topo, like=self.anchor.to(z.dtype))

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
                f"n_edges={self.topo.n_edges}, parametrization={self.parametrization!r}")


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
    start : {"linear", "half", "least-squares"}
    """

    def __init__(self, A, B, F, n_steps: int, *, bending_weight: float = 1e-3, mu: float = 1.0, lam: float = 1.0,
                 start: str = "linear"):
        super().__init__()
        from ..geodesic import start_path

        if int(n_steps) != n_steps or n_steps < 2:
            raise ValueError(f"n_steps must be an integer >= 2 (a path with inner shapes), got {n_steps!r}")
        A, B = _positions(A, "A"), _positions(B, "B")
        if A.shape != B.shape:
            raise ValueError(f"A, B: expected the same shape (..., n_vertices, 3), got {tuple(A.shape)} and "
                             f"{tuple(B.shape)}")
        self.topo = _topology(F, A.shape[-2])
        self.n_steps = int(n_steps)
        self.energy = ShellEnergy(self.topo, bending_weight=bending_weight, mu=mu, lam=lam)
        self._integrability = Integrability(self.topo)
        zA, zB = nric_map(A, self.topo).detach(), nric_map(B, self.topo).detach()
        batch = A.shape[:-2]
        flat_A, flat_zA, flat_zB = A.reshape(-1, *A.shape[-2:]), zA.reshape(-1, zA.shape[-1]), zB.reshape(-1, zA.shape[-1])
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

    def step_energies(self) -> torch.Tensor:
        """``(..., K)`` segment energies ``W[z_s, z_{s+1}]`` (``+inf`` where inadmissible)."""
        Z = self.path()
        return self.energy.value(Z[..., :-1, :], Z[..., 1:, :], check=False)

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
        from ..optim import kkt_newton
        from ..path import NRICPathProblem

        E2 = 2 * self.topo.n_edges
        zs = self.z_start.detach().cpu().double().reshape(-1, E2)
        ze = self.z_end.detach().cpu().double().reshape(-1, E2)
        inner = self.z_inner.detach().cpu().double().reshape(-1, self.n_steps - 1, E2)
        results, solved = [], []
        for k in range(zs.shape[0]):  # loop over pairs: one solve each
            problem = NRICPathProblem(self.topo, self.energy, zs[k].numpy(), ze[k].numpy(), self.n_steps,
                                      self._integrability)
            result = kkt_newton(problem, problem.x_from_path(inner[k].numpy()), **solver_options)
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
