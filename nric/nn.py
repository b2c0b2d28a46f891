"""PyTorch modules: NRIC as learnable variables inside ``torch.nn`` pipelines.

``NRICMap``
    ``V -> z`` as a module (closed-form backward, double backward).
``ShellEnergyModule``
    ``W[z_ref, z_def]`` as a module (closed-form backward, double backward), batched.
``NRICShape``
    a mesh held as its edge lengths and dihedral angles (``nn.Parameter`` s); ``forward()`` integrates them back
    to vertex positions through the transition rotations along a dual spanning tree, differentiably;
    ``integrability()`` gives the constraint residual to penalise or constrain.
``DiscreteGeodesic``
    the NRIC of the inner shapes of a path between two meshes as one parameter; ``forward()`` is the path energy
    (for gradient-based training loops), ``integrability()`` the constraints, ``solve()`` runs the KKT-Newton
    solver in place, ``vertices()`` reconstructs the shapes.

All modules follow the dtype and device of their parameters (``module.to(...)``); ``solve`` runs on the CPU in
float64 (scipy's sparse factorisations) and writes the result back.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .coords import nric_map, to_nric
from .energies import ShellEnergy
from .integrability import Integrability
from .reconstruct import reconstruct_frames
from .topology import Topology

__all__ = ["NRICMap", "ShellEnergyModule", "NRICShape", "DiscreteGeodesic"]


def _topology(F, n_vertices=None) -> Topology:
    return F if isinstance(F, Topology) else Topology.from_faces(np.asarray(F), n_vertices)


class NRICMap(nn.Module):
    """``forward(V) -> z``: positions ``(..., n_vertices, 3)`` to NRIC ``(..., 2 * n_edges)``."""

    def __init__(self, faces):
        super().__init__()
        self.topo = _topology(faces)

    def forward(self, V: torch.Tensor) -> torch.Tensor:
        return nric_map(V, self.topo)


class ShellEnergyModule(nn.Module):
    """``forward(z_ref, z_def) -> W``: the discrete shell energy (NRIC.md §5), batched over leading dims.

    Parameters
    ----------
    faces : (n_faces, 3) int array or Topology
    bending_weight, mu, lam : float
    check : bool
        Raise on inadmissible NRIC (default); ``False`` returns ``+inf`` instead.
    """

    def __init__(self, faces, bending_weight: float = 1e-3, mu: float = 1.0, lam: float = 1.0, check: bool = True):
        super().__init__()
        self.topo = _topology(faces)
        self.energy = ShellEnergy(self.topo, bending_weight=bending_weight, mu=mu, lam=lam)
        self.check = check

    def forward(self, z_ref: torch.Tensor, z_def: torch.Tensor) -> torch.Tensor:
        return self.energy.value(z_ref, z_def, check=self.check)


class NRICShape(nn.Module):
    """A mesh whose edge lengths and dihedral angles are learnable parameters.

    Parameters
    ----------
    V : (n_vertices, 3) array or tensor
        Initial positions; also fix the rigid placement (seed face frame and position) of ``forward()``.
    F : (n_faces, 3) int array or Topology

    Attributes
    ----------
    lengths, dihedrals : (n_edges,) nn.Parameter
    """

    def __init__(self, V, F):
        super().__init__()
        V = torch.as_tensor(np.asarray(V.detach().cpu() if isinstance(V, torch.Tensor) else V, np.float64))
        self.topo = _topology(F, len(V))
        z = nric_map(V, self.topo).detach()
        E = self.topo.n_edges
        self.lengths = nn.Parameter(z[:E].clone())
        self.dihedrals = nn.Parameter(z[E:].clone())
        self.register_buffer("anchor", V.clone())
        self._integrability = Integrability(self.topo)

    @property
    def z(self) -> torch.Tensor:
        """``(2 * n_edges,)`` ``[lengths, dihedrals]`` (differentiable)."""
        return torch.cat([self.lengths, self.dihedrals])

    def forward(self) -> torch.Tensor:
        """``(n_vertices, 3)`` positions integrated from the NRIC (exact if integrable), differentiable."""
        return reconstruct_frames(self.z, self.topo, like=self.anchor.to(self.lengths.dtype))

    def integrability(self) -> torch.Tensor:
        """``(3 * n_interior_vertices,)`` residual ``G(z)``; zero exactly when the NRIC are a mesh's."""
        return self._integrability.values(self.z)


class DiscreteGeodesic(nn.Module):
    """Inner shapes of a discrete path from A to B in NRIC, as one parameter ``z_inner``.

    Parameters
    ----------
    A, B : (n_vertices, 3) arrays
    F : (n_faces, 3) int array or Topology
    n_steps : int
        ``K``; ``z_inner`` holds ``K - 1`` shapes.
    bending_weight, mu, lam : float
    start : {"linear", "half", "least-squares"}
    """

    def __init__(self, A, B, F, n_steps: int, *, bending_weight: float = 1e-3, mu: float = 1.0, lam: float = 1.0,
                 start: str = "linear"):
        super().__init__()
        from .geodesic import start_path

        if int(n_steps) != n_steps or n_steps < 2:
            raise ValueError(f"n_steps must be an integer >= 2 (a path with inner shapes), got {n_steps!r}")
        A = np.asarray(A, np.float64)
        B = np.asarray(B, np.float64)
        self.topo = _topology(F, len(A))
        self.n_steps = int(n_steps)
        self.energy = ShellEnergy(self.topo, bending_weight=bending_weight, mu=mu, lam=lam)
        self._integrability = Integrability(self.topo)
        zA, zB = to_nric(A, self.topo), to_nric(B, self.topo)
        Z0 = start_path(zA, zB, self.n_steps, start, topo=self.topo, V_start=A)
        self.register_buffer("z_start", torch.from_numpy(zA))
        self.register_buffer("z_end", torch.from_numpy(zB))
        self.register_buffer("anchor", torch.from_numpy(A))
        self.z_inner = nn.Parameter(torch.from_numpy(np.ascontiguousarray(Z0[1:-1])))
        self.last_result = None

    def path(self) -> torch.Tensor:
        """``(K + 1, 2E)`` all shapes, ends fixed."""
        dt = self.z_inner.dtype
        return torch.cat([self.z_start.to(dt)[None], self.z_inner, self.z_end.to(dt)[None]])

    def step_energies(self) -> torch.Tensor:
        Z = self.path()
        return self.energy.value(Z[:-1], Z[1:], check=False)

    def forward(self) -> torch.Tensor:
        """Path energy ``K * sum_s W[z_s, z_{s+1}]`` (differentiable in ``z_inner``)."""
        return self.n_steps * self.step_energies().sum()

    def integrability(self) -> torch.Tensor:
        """``(K - 1, 3 * n_interior_vertices)`` constraint residuals of the inner shapes."""
        return self._integrability.values(self.z_inner)

    @torch.no_grad()
    def solve(self, **solver_options):
        """Minimise the path energy under integrability with :func:`nric.optim.kkt_newton`, in place.

        Returns the :class:`nric.optim.SolverResult`; ``z_inner`` holds the solution afterwards.
        """
        from .optim import kkt_newton
        from .path import NRICPathProblem

        problem = NRICPathProblem(self.topo, self.energy, self.z_start.cpu().double().numpy(),
                                  self.z_end.cpu().double().numpy(), self.n_steps, self._integrability)
        x0 = problem.x_from_path(self.z_inner.detach().cpu().double().numpy())
        result = kkt_newton(problem, x0, **solver_options)
        Z = problem.path(result.x)[1:-1]
        self.z_inner.copy_(Z.to(self.z_inner.dtype).to(self.z_inner.device))
        self.last_result = result
        return result

    def vertices(self) -> torch.Tensor:
        """``(K + 1, n_vertices, 3)`` shapes integrated from the path's NRIC (differentiable)."""
        Z = self.path()
        return reconstruct_frames(Z, self.topo, like=self.anchor.to(Z.dtype))
