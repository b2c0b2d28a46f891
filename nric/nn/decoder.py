"""``NRICDecoder``: a batch of NRIC vectors to vertex positions, differentiably, independent of any spanning tree.

Two methods share one rigid placement, so they agree exactly on integrable input:

``"frames"``
    the direct reconstruction (:func:`nric.reconstruct.reconstruct_frames`): face frames propagated through the
    transition rotations along the breadth-first dual tree. Exact for integrable ``z``, batched, runs on any
    device without host synchronisation, differentiable to any order. For non-integrable ``z`` it reads only the
    tree edges' angles, so result and gradient depend on the tree.
``"least_squares"``
    the positions ``X*`` whose NRIC fit ``z`` best: a local minimiser of

        Phi(X; z) = 1/2 sum_e w_e^2 (lengths_e(X) - L_e)^2 + 1/2 bending_weight sum_{interior e} w_{E+e}^2
                    wrap(dihedrals_e(X) - Theta_e)^2,

    every length and every interior angle counted alike (no tree), with the reconstruction weights ``w`` of the
    reference mesh (``w_e = 1 / l_e``, ``w_{E+e} = sqrt(l_e^2 / d_e)``, NRIC.md §4.2). Solved per batch item by
    Gauss-Newton (:func:`nric.reconstruct.reconstruct_least_squares`, started from the frames reconstruction),
    polished by Newton steps on the full Hessian, on the CPU in float64 (scipy sparse factorisations). The
    backward is the implicit function theorem at ``X*`` (:mod:`nric.nn.implicit`): one solve with the Newton
    factorisation per backward, exact for any ``z`` (not only integrable ones), and differentiable again (double
    backward). For integrable ``z`` the minimum is ``Phi = 0`` and ``X*`` is the mesh itself.
``"auto"``
    ``"frames"`` for the batch items whose integrability residual ``max |G(z)|`` is at most ``integrable_tol``,
    ``"least_squares"`` for the others (the test reads the residual on the host). The default tolerance follows
    the dtype of ``z`` (:func:`integrable_tolerance`: 1e-8 in float64, about 2.3e-4 in float32), so that the
    rounding of integrable float32 input does not send it to the least squares.

Placement
---------
NRIC fix a mesh up to a rigid motion, per connected component. The decoder places the seed face of every
component (its lowest-index face unless ``seed_face`` says otherwise) exactly like that face of ``reference``:
its local node 2 at the reference's node 2 and its frame ``[t | b | n]`` (:mod:`nric.frames`) equal to the
reference's. Without ``reference`` the seed face sits canonically (node 2 at the origin, node 1 on +x, node 0 in
the xy-plane with y > 0). So ``NRICDecoder(F, reference=V)(nric_map(V))`` is ``V`` itself, and the output of
every method is the same function of ``z`` where both apply.

Inadmissible input (a triangle inequality fails): ``"frames"`` gives finite positions and finite gradients (such
a triangle's corner angles count as 0, with zero derivatives); the least squares raises
:class:`~nric.errors.InadmissibleNRICError` naming the face (its best fit would flatten that triangle, where
angles and derivatives do not exist). ``check=True`` makes ``"frames"`` raise too (a host synchronisation).
Networks that output lengths can stay admissible by construction with :func:`nric.nn.admissible_lengths`.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import torch
from torch import nn

from ..coords import nric_jacobian, nric_map
from ..coords_hessian import nric_hessian_contraction
from ..errors import ConvergenceWarning
from ..frames import frames_of_faces
from ..integrability import _operator as _integrability_operator
from ..integrability import check_admissible
from ..linalg import NotPositiveDefiniteError, SPDSolver
from ..reconstruct import (
    _check_seed_face,
    _frame_plan,
    canonical_seed_frame,
    reconstruct_frames,
    reconstruct_least_squares,
    reconstruction_weights,
)
from ..topology import Topology
from ..topology import as_topology as _as_topology
from .implicit import StationaryProblem, stationary_point

__all__ = ["NRICDecoder", "METHODS", "INTEGRABLE_TOL", "integrable_tolerance"]

METHODS = ("least_squares", "frames", "auto")

#: ``"auto"``: the largest ``max |G(z)|`` of float64 input decoded by frames (other dtypes: see
#: :func:`integrable_tolerance`).
INTEGRABLE_TOL = 1e-8


def integrable_tolerance(dtype: torch.dtype) -> float:
    """:data:`INTEGRABLE_TOL` for NRIC of ``dtype``: scaled with the square root of the machine epsilon.

    1e-8 is about the square root of float64's epsilon (half the digits: frames integration of such ``z`` is
    accurate to about that much). The same rule in float32 gives about 2.3e-4, well above the residual of
    rounded integrable float32 NRIC (a few ulps of the angles per vertex ring, about 1e-6) and well below that
    of NRIC that are not a mesh's. A fixed 1e-8 is below float32 rounding: every float32 input would go to the
    least squares. float64 keeps exactly 1e-8.
    """
    return INTEGRABLE_TOL * math.sqrt(torch.finfo(dtype).eps / torch.finfo(torch.float64).eps)


def _wrap(angle):
    """Angle differences wrapped to ``(-pi, pi]`` (piecewise the identity: derivative 1)."""
    return angle - 2.0 * math.pi * torch.ceil((angle - math.pi) / (2.0 * math.pi))


# --------------------------------------------------------------------------- the least-squares problem
class _LeastSquaresFit(StationaryProblem):
    """Stationary point of ``Phi(X; z)`` for one ``z``; ``y`` is ``X`` flattened vertex-major (``3 v + c``)."""

    def __init__(self, topo: Topology, weights: np.ndarray, bending_weight: float, seed_faces, seed_vertices,
                 max_iter: int, spd_backend: str, reference: np.ndarray | None = None):
        self.topo = topo
        self.reference = reference  # (n_vertices, 3) float64: fallback start of the Gauss-Newton iteration
        self.weights = weights  # (2E,) reconstruction weights of the reference (NRIC.md 4.2)
        self.bending_weight = bending_weight
        E, ie = topo.n_edges, topo.interior_edges
        s = np.zeros(2 * E)
        s[:E] = weights[:E]
        s[E + ie] = math.sqrt(bending_weight) * weights[E + ie]
        self.row_scale = torch.from_numpy(s)  # w_e for lengths, sqrt(eta_b) w_{E+e} for interior angles
        self.seed_faces = seed_faces
        self.seed_vertices = seed_vertices  # (n_components, 3) vertices of every seed face
        self.max_iter = max_iter
        self.spd_backend = spd_backend
        self.factor = None
        self.free = None

    def residual(self, y, z):
        """Weighted residual ``s * (z(X) - z)``, dihedral differences wrapped; zero on boundary angles."""
        E = self.topo.n_edges
        diff = nric_map(y.reshape(-1, 3), self.topo) - z
        diff = torch.cat([diff[..., :E], _wrap(diff[..., E:])], dim=-1)
        return self.row_scale.to(diff.dtype) * diff

    def objective(self, y, params):
        (z,) = params
        r = self.residual(y, z)
        return 0.5 * (r * r).sum()

    # ------------------------------------------------------------------ numerics (float64, CPU)
    def _gauge(self, X: np.ndarray) -> np.ndarray:
        """Coordinates held fixed: per component, the 6 coordinates of its seed face that best pin its rigid
        motions (pivoted QR of the infinitesimal rigid motions restricted to the face's 9 coordinates)."""
        pinned = []
        for verts in self.seed_vertices:  # loop over components (one seed face each)
            P = X[verts]  # (3, 3)
            T = np.zeros((9, 6))
            for a in range(3):  # translation and rotation generators, 3 vertices x 3 coordinates
                T[3 * a:3 * a + 3, :3] = np.eye(3)
                x = P[a] - P.mean(0)
                T[3 * a:3 * a + 3, 3:] = np.array([[0, x[2], -x[1]], [-x[2], 0, x[0]], [x[1], -x[0], 0]])
            _, _, piv = scipy.linalg.qr(T.T, pivoting=True)
            coords = (3 * verts[:, None] + np.arange(3)).reshape(-1)
            pinned.append(coords[np.sort(piv[:6])])
        mask = np.ones(3 * self.topo.n_vertices, bool)
        mask[np.concatenate(pinned)] = False
        return np.flatnonzero(mask)

    def _derivatives(self, X: np.ndarray, z: torch.Tensor):
        Xt = torch.from_numpy(X)
        with torch.no_grad():
            r = self.residual(Xt.reshape(-1), z)
        s = self.row_scale
        J = nric_jacobian(Xt, self.topo)  # (2E, 3n)
        Js = sp.diags(s.numpy()) @ J
        grad = Js.T @ r.numpy()
        H = (Js.T @ Js + nric_hessian_contraction(Xt, self.topo, s * r)).tocsr()
        return 0.5 * float(r @ r), grad, H

    def solve_point(self, params):
        (z,) = params
        z = z.detach().cpu().to(torch.float64)
        # Inadmissible lengths have no smooth best fit (it flattens the offending triangles, where the angles and
        # their derivatives are undefined): refuse them with the face named.
        check_admissible(z, self.topo)
        # Start from the frames reconstruction (close for near-integrable z); where that start is degenerate
        # (inadmissible z can collapse triangles) or Gauss-Newton fails from it, start from the reference.
        starts = [reconstruct_frames(z, self.topo, seed_face=self.seed_faces).numpy(), self.reference]
        for start in starts:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)  # the Newton polish below decides
                fit = reconstruct_least_squares(z, self.topo, V0=start, weights=self.weights,
                                                bending_weight=self.bending_weight, max_iter=self.max_iter,
                                                tol=1e-12, align=False, solver=self.spd_backend)
            if fit.success and np.isfinite(fit.residual):
                break
        X = np.asarray(fit.V, np.float64).reshape(-1)
        self.free = free = self._gauge(X.reshape(-1, 3))
        spd = SPDSolver(self.spd_backend)
        phi, grad, H = self._derivatives(X.reshape(-1, 3), z)
        scale = max(1.0, float(np.abs(grad).max()))
        for _ in range(8):  # Newton polish with the full Hessian (quadratic convergence to rounding)
            H_ff = H[free][:, free]
            try:
                factor = spd.factorize(H_ff)
            except NotPositiveDefiniteError:
                raise RuntimeError(
                    "NRICDecoder: the least-squares fit ended at a point where the Hessian of the residual is not "
                    "positive definite (a saddle, not a minimum); its derivative is not defined there"
                ) from None
            g_free = grad[free]
            if float(np.abs(g_free).max()) <= 1e-14 * scale:
                break
            step = np.zeros_like(X)
            step[free] = -np.asarray(factor.solve(g_free)).reshape(-1)
            X_new = X + step
            phi_new, grad_new, H_new = self._derivatives(X_new.reshape(-1, 3), z)
            if not (phi_new <= phi * (1 + 1e-12) + 1e-300 or
                    np.abs(grad_new[free]).max() < np.abs(g_free).max()):
                break
            X, phi, grad, H = X_new, phi_new, grad_new, H_new
        g_max = float(np.abs(grad[free]).max(initial=0.0))
        if g_max > 1e-8 * scale:
            warnings.warn(f"NRICDecoder: the least-squares fit did not reach a stationary point (max |grad Phi| = "
                          f"{g_max:.2e}); its implicit gradient is inexact", ConvergenceWarning, stacklevel=4)
        self.factor = spd.factorize(H[free][:, free])
        self.phi = phi
        return torch.from_numpy(X)

    def solve_linear(self, rhs):
        out = np.zeros(rhs.shape[0])
        out[self.free] = np.asarray(self.factor.solve(rhs.detach().cpu().double().numpy()[self.free])).reshape(-1)
        return torch.from_numpy(out).to(rhs.dtype)


# --------------------------------------------------------------------------- the module
class NRICDecoder(nn.Module):
    """NRIC ``(..., 2 * n_edges)`` to vertex positions ``(..., n_vertices, 3)`` (see the module docstring).

    Parameters
    ----------
    F : (n_faces, 3) int array or Topology
    reference : (n_vertices, 3) float array or tensor, optional
        Template mesh of this connectivity: the rigid placement of the output and the weights of the least
        squares. Required for ``"least_squares"`` and ``"auto"``.
    method : {"least_squares", "frames", "auto"}
    bending_weight : float
        Weight (> 0) of the squared angle residuals in the least squares (NRIC.md §4.2; default 1e-3).
    seed_face : int or sequence of int, optional
        Seed face per component (default: the lowest-index face of each component).
    integrable_tol : float, optional
        ``"auto"``: largest ``max |G(z)|`` decoded by frames. Default: :func:`integrable_tolerance` of the
        input's dtype (1e-8 for float64, about 2.3e-4 for float32).
    max_iter : int
        Gauss-Newton iterations of the least squares.
    check : bool
        Raise :class:`~nric.errors.InadmissibleNRICError` for inadmissible ``z`` (a host synchronisation).
    spd_backend : str
        Sparse SPD backend of :class:`nric.linalg.SPDSolver` for the least squares.

    Shape
    -----
    ``forward(z)``: ``z`` ``(..., 2 * n_edges)`` float tensor -> ``(..., n_vertices, 3)`` in ``z``'s dtype and
    device. The least squares runs on the CPU in float64 and copies back.
    """

    def __init__(self, F, reference=None, *, method: str = "least_squares", bending_weight: float = 1e-3,
                 seed_face=None, integrable_tol: float | None = None, max_iter: int = 100, check: bool = False,
                 spd_backend: str = "auto"):
        super().__init__()
        if method not in METHODS:
            raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
        n_vertices = None if reference is None else len(reference)
        self.topo = _as_topology(F, n_vertices)
        if reference is None and method != "frames":
            raise ValueError(f"reference: method {method!r} needs a reference mesh (placement and least-squares "
                             f"weights); pass reference=V of shape (n_vertices, 3) or use method='frames'")
        if not (bending_weight > 0 and math.isfinite(bending_weight)):
            raise ValueError(f"bending_weight: expected a finite number > 0 (lengths alone do not fix a flexible "
                             f"surface, so the least squares needs the angles), got {bending_weight!r}")
        self.method = method
        self.bending_weight = float(bending_weight)
        if integrable_tol is not None and not (integrable_tol >= 0 and math.isfinite(integrable_tol)):
            raise ValueError(f"integrable_tol: expected a finite number >= 0 or None (the dtype's default), got "
                             f"{integrable_tol!r}")
        self.integrable_tol = None if integrable_tol is None else float(integrable_tol)
        self.max_iter = int(max_iter)
        self.check = bool(check)
        self.spd_backend = spd_backend
        self.seed_faces = _check_seed_face(seed_face, self.topo)
        plan = _frame_plan(self.topo, self.seed_faces, "cpu")
        self._seed_vertices = plan.seed_vertices.numpy()
        if reference is not None:
            ref = torch.as_tensor(reference.detach().cpu() if isinstance(reference, torch.Tensor)
                                  else np.asarray(reference), dtype=torch.float64)
            if ref.shape != (self.topo.n_vertices, 3):
                raise ValueError(f"reference: expected shape (n_vertices={self.topo.n_vertices}, 3), "
                                 f"got {tuple(ref.shape)}")
            seed_frame = frames_of_faces(ref, plan.seed_vertices)
            seed_position = ref[plan.seed_vertices[:, 2]]
            weights = reconstruction_weights(ref, self.topo)
            self._reference = ref.numpy()
        else:
            self._reference = None
            n_comp = len(self._seed_vertices)
            seed_frame = canonical_seed_frame().expand(n_comp, 3, 3).clone()
            seed_position = torch.zeros(n_comp, 3, dtype=torch.float64)
            weights = None
        self.register_buffer("seed_frame", seed_frame)
        self.register_buffer("seed_position", seed_position)
        self._weights = weights

    # ------------------------------------------------------------------ methods
    def frames(self, z: torch.Tensor) -> torch.Tensor:
        """Direct reconstruction with this decoder's placement (batched, any device, sync-free)."""
        dtype = torch.promote_types(z.dtype, self.seed_frame.dtype) if z.is_floating_point() else None
        frame = self.seed_frame.to(device=z.device, dtype=dtype or z.dtype)
        position = self.seed_position.to(device=z.device, dtype=dtype or z.dtype)
        V = reconstruct_frames(z, self.topo, seed_face=self.seed_faces, seed_frame=frame, seed_position=position)
        return V.to(z.dtype)

    def least_squares(self, z: torch.Tensor) -> torch.Tensor:
        """Least-squares decoding of every batch item, differentiable by implicit differentiation."""
        if self._weights is None:
            raise ValueError("reference: the least-squares decoder needs a reference mesh; construct the decoder "
                             "with reference=V")
        batch = z.shape[:-1]
        flat = z.reshape(-1, z.shape[-1])
        out = [self._least_squares_one(flat[k]) for k in range(flat.shape[0])]  # loop over batch items (solves)
        V = torch.stack(out) if out else z.new_zeros(0, self.topo.n_vertices, 3)
        return V.reshape(*batch, self.topo.n_vertices, 3)

    def _least_squares_one(self, z: torch.Tensor) -> torch.Tensor:
        problem = _LeastSquaresFit(self.topo, self._weights, self.bending_weight, self.seed_faces,
                                   self._seed_vertices, self.max_iter, self.spd_backend, self._reference)
        z64 = z.to(device="cpu", dtype=torch.float64)
        y = stationary_point(problem, (z64,))
        V = self._place(y.reshape(-1, 3))
        return V.to(device=z.device, dtype=z.dtype)

    def _place(self, X: torch.Tensor) -> torch.Tensor:
        """The rigid motion of every component that puts its seed face where the decoder's placement wants it."""
        sv = torch.from_numpy(self._seed_vertices)
        frame_now = frames_of_faces(X, sv)  # (n_comp, 3, 3), det -1 like the target frames
        rotation = self.seed_frame.to(X) @ frame_now.transpose(-1, -2)  # proper rotation per component
        comp = torch.from_numpy(self.topo.vertex_components.astype(np.int64))
        origin = X[sv[:, 2]]
        local = X - origin[comp]
        return (rotation[comp] @ local[..., None])[..., 0] + self.seed_position.to(X)[comp]

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if not isinstance(z, torch.Tensor) or not z.is_floating_point():
            got = type(z).__name__ if not isinstance(z, torch.Tensor) else f"dtype {z.dtype}"
            raise TypeError(f"z: expected a floating-point tensor, got {got}")
        if z.ndim < 1 or z.shape[-1] != 2 * self.topo.n_edges:
            raise ValueError(f"z: expected shape (..., 2 * n_edges = {2 * self.topo.n_edges}), got {tuple(z.shape)}")
        if self.check:
            check_admissible(z, self.topo)
        if self.method == "frames":
            return self.frames(z)
        if self.method == "least_squares":
            return self.least_squares(z)
        with torch.no_grad():
            G = _integrability_operator(self.topo).values(z.detach())
            tol = integrable_tolerance(z.dtype) if self.integrable_tol is None else self.integrable_tol
            integrable = (G.abs().amax(-1) if G.shape[-1] else G.new_zeros(G.shape[:-1])) <= tol
        flat = z.reshape(-1, z.shape[-1])
        mask = integrable.reshape(-1).cpu()
        pieces = [None] * flat.shape[0]
        if bool(mask.any()):
            idx = torch.nonzero(mask)[:, 0]
            V_frames = self.frames(flat[idx.to(z.device)])
            for j, k in enumerate(idx.tolist()):
                pieces[k] = V_frames[j]
        for k in torch.nonzero(~mask)[:, 0].tolist():  # loop over non-integrable items (one solve each)
            pieces[k] = self._least_squares_one(flat[k])
        V = torch.stack(pieces) if pieces else z.new_zeros(0, self.topo.n_vertices, 3)
        return V.reshape(*z.shape[:-1], self.topo.n_vertices, 3)

    def extra_repr(self) -> str:
        return (f"n_vertices={self.topo.n_vertices}, n_edges={self.topo.n_edges}, method={self.method!r}, "
                f"bending_weight={self.bending_weight}")
