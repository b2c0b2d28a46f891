"""Reconstruction z -> V: frames (direct) and least squares (nric.reconstruct)."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
import torch

from conftest import TOL, SHARED_DATA, bbox_diagonal, load_shared, procedural_meshes, rigid_align, shared_mesh_paths
from nric import shapes
from nric.coords import to_nric
from nric.errors import ConvergenceWarning
from nric.frames import face_frames
from nric.linalg import available_spd_backends
from nric.reconstruct import (
    ReconstructionResult,
    canonical_seed_frame,
    reconstruct,
    reconstruct_frames,
    reconstruct_least_squares,
    reconstruction_weights,
)
from nric.topology import Topology


def _shared_params():
    return [pytest.param(str(p.relative_to(SHARED_DATA)), id=p.name) for p in shared_mesh_paths()]


def _per_component_alignment_error(X, V, topo) -> float:
    """Largest deviation after aligning every component rigidly (each is placed independently)."""
    err = 0.0
    for c in range(topo.n_components):  # loop over components
        m = topo.vertex_components == c
        err = max(err, float(np.abs(rigid_align(X[m], V[m]) - V[m]).max()))
    return err


def _check_round_trip(V, F):
    topo = Topology.from_faces(F, len(V))
    z = to_nric(V, topo)
    diag = bbox_diagonal(V)
    res = reconstruct(z, topo, method="frames", like=V)
    assert isinstance(res, ReconstructionResult) and res.success and res.method == "frames"
    assert isinstance(res.V, np.ndarray) and res.V.shape == V.shape
    assert np.abs(res.V - V).max() <= TOL.roundtrip_frames * diag
    assert res.residual <= TOL.roundtrip_frames * diag
    free = reconstruct(z, topo, method="frames")
    assert _per_component_alignment_error(free.V, V, topo) <= TOL.roundtrip_frames * diag


# --------------------------------------------------------------------------- frames: round trips
@pytest.mark.parametrize("relpath", _shared_params())
def test_frames_round_trip_on_shared_meshes(relpath):
    V, F = load_shared(relpath)
    _check_round_trip(V, F)


def test_frames_round_trip_on_procedural_meshes(procedural_mesh):
    _, V, F = procedural_mesh
    _check_round_trip(V, F)


def test_frames_canonical_placement_of_each_seed_face():
    V, F = procedural_meshes()["two_components"]
    topo = Topology.from_faces(F, len(V))
    X = reconstruct_frames(torch.tensor(to_nric(V, topo)), topo).numpy()
    for s in topo.dual_tree.seeds:  # loop over components
        x0, x1, x2 = X[F[s]]
        assert np.abs(x2).max() == 0.0
        assert x1[0] > 0 and abs(x1[1]) <= 1e-15 and abs(x1[2]) <= 1e-15
        assert x0[1] > 0 and abs(x0[2]) <= 1e-15
    assert torch.equal(canonical_seed_frame(), torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)))


def test_frames_any_seed_face_and_explicit_seed_pose():
    V, F = procedural_meshes()["torus"]
    topo = Topology.from_faces(F, len(V))
    z = torch.tensor(to_nric(V, topo))
    Vt = torch.tensor(V)
    diag = bbox_diagonal(V)
    for seed in (0, 77, topo.n_faces - 1):
        X = reconstruct_frames(z, topo, seed_face=seed, like=Vt)
        assert float((X - Vt).abs().max()) <= TOL.roundtrip_frames * diag
    seed = 77
    frame = face_frames(Vt, topo)[seed]
    X = reconstruct_frames(z, topo, seed_face=seed, seed_frame=frame, seed_position=Vt[F[seed, 2]])
    assert float((X - Vt).abs().max()) <= TOL.roundtrip_frames * diag


def test_frames_batched_z_matches_single_reconstructions():
    V, F = shapes.grid(6, 5)
    topo = Topology.from_faces(F, len(V))
    shapes_ = np.stack([shapes.roll(V, 0.2), shapes.roll(V, 0.45), shapes.bend(V, 1.0, axis=0)])
    z = torch.tensor(to_nric(shapes_, topo))
    like = torch.tensor(shapes_)
    X = reconstruct_frames(z, topo, like=like)
    assert X.shape == (3, topo.n_vertices, 3)
    for k in range(3):  # loop over the batch
        assert torch.allclose(X[k], reconstruct_frames(z[k], topo, like=like[k]), atol=1e-15)
        assert float((X[k] - like[k]).abs().max()) <= TOL.roundtrip_frames * bbox_diagonal(shapes_[k])
    res = reconstruct(z.numpy(), topo, like=shapes_)
    assert res.V.shape == (3, topo.n_vertices, 3) and res.success


def test_frames_float32_stays_float32():
    V, F = procedural_meshes()["cylinder"]
    topo = Topology.from_faces(F, len(V))
    z32 = torch.tensor(to_nric(V, topo), dtype=torch.float32)
    X = reconstruct_frames(z32, topo, like=torch.tensor(V, dtype=torch.float32))
    assert X.dtype == torch.float32
    assert float((X.double() - torch.tensor(V)).abs().max()) <= 1e-4 * bbox_diagonal(V)
    # Mixed precision promotes instead of downcasting the reference.
    assert reconstruct_frames(z32, topo, like=torch.tensor(V)).dtype == torch.float64


def test_frames_result_is_torch_for_torch_input_and_reports_residual():
    V, F = procedural_meshes()["rolled_grid"]
    topo = Topology.from_faces(F, len(V))
    z = torch.tensor(to_nric(V, topo))
    res = reconstruct(z, topo, like=V)
    assert isinstance(res.V, torch.Tensor) and res.V.dtype == z.dtype
    assert res.n_iterations == 0 and 0.0 <= res.residual <= TOL.roundtrip_frames
    # Non-integrable data: frames follow the tree and leave a visible residual.
    bad = z.clone()
    bad[topo.n_edges + topo.interior_edges] += 0.05
    assert reconstruct(bad, topo, like=V).residual > 1e-3


# --------------------------------------------------------------------------- frames: differentiability
@pytest.mark.parametrize("name", ["octahedron", "rolled_grid"])
def test_reconstruct_frames_gradcheck(name):
    V, F = procedural_meshes()[name]
    if name == "rolled_grid":
        V, F = shapes.grid(3, 2)
        V = shapes.roll(V, 0.25) + 0.01 * np.random.default_rng(2).standard_normal(V.shape)
    topo = Topology.from_faces(F, len(V))
    Vt = torch.tensor(V)
    z = to_nric(Vt, topo).detach().requires_grad_()
    fn = lambda zz: reconstruct_frames(zz, topo, like=Vt)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (z,))
    assert torch.autograd.gradgradcheck(fn, (z,))


def test_reconstruct_frames_gradient_reaches_the_seed_pose():
    V, F = shapes.octahedron()
    topo = Topology.from_faces(F, len(V))
    Vt = torch.tensor(V, requires_grad=True)
    X = reconstruct_frames(to_nric(Vt.detach(), topo), topo, like=Vt)
    X.sum().backward()
    # Translating the reference translates every reconstructed vertex: d sum(X) / d like sums to n per axis.
    assert torch.allclose(Vt.grad.sum(0), torch.full((3,), float(topo.n_vertices), dtype=Vt.dtype))


# --------------------------------------------------------------------------- least squares
def _noisy(V, seed=0):
    rng = np.random.default_rng(seed)
    return V + rng.uniform(-1.0, 1.0, V.shape) * np.abs(V).mean() * 0.005


@pytest.mark.parametrize("name", ["icosphere2", "rolled_grid", "torus", "two_components", "cylinder"])
def test_least_squares_recovers_the_mesh_from_a_noisy_start(name):
    V, F = procedural_meshes()[name]
    topo = Topology.from_faces(F, len(V))
    z = to_nric(V, topo)
    diag = bbox_diagonal(V)
    V0 = _noisy(V)
    res = reconstruct(z, topo, method="least_squares", V0=V0, like=V)
    assert res.success and res.method == "least_squares" and res.n_iterations >= 1
    assert np.abs(res.V - V).max() <= TOL.roundtrip_lsq * diag
    assert 0.0 <= res.residual < 1e-20
    free = reconstruct(z, topo, method="lsq", V0=V0)  # no reference: weights from V0, rigid motion of V0
    assert free.success
    assert _per_component_alignment_error(free.V, V, topo) <= TOL.roundtrip_lsq * diag
    assert np.abs(free.V - V).max() <= 0.05 * diag  # stays at V0's placement, not an arbitrary one


def test_least_squares_recovers_finger_from_a_noisy_start():
    V, F = load_shared("finger/finger0.ply")
    topo = Topology.from_faces(F, len(V))
    z = to_nric(V, topo)
    res = reconstruct(z, topo, method="least_squares", V0=_noisy(V, 1), like=V)
    assert res.success
    assert np.abs(res.V - V).max() <= TOL.roundtrip_lsq * bbox_diagonal(V)


@pytest.mark.parametrize("solver", available_spd_backends())
def test_least_squares_backends_and_factorisation_reuse_agree(solver):
    V, F = procedural_meshes()["torus"]
    topo = Topology.from_faces(F, len(V))
    z = to_nric(V, topo)
    V0 = _noisy(V, 3)
    runs = [reconstruct_least_squares(z, topo, V0=V0, like=V, solver=solver, reuse_factorization=reuse)
            for reuse in (False, True)]
    for res in runs:
        assert res.success
        assert np.abs(res.V - V).max() <= TOL.roundtrip_lsq * bbox_diagonal(V)
    counts = [re.search(r"(\d+) factorisations, (\d+) PCG solves", res.message).groups() for res in runs]
    assert counts[0][1] == "0" and int(counts[1][1]) > 0  # reuse: later steps by preconditioned CG
    assert int(counts[1][0]) < int(counts[0][0])


@pytest.mark.parametrize("pair", [("plate/plate121_rolledA.ply", "plate/plate121_rolledB.ply"),
                                  ("finger/finger0.ply", "finger/finger1.ply")], ids=["plate121", "finger"])
def test_least_squares_on_linear_nric_blend_converges_with_positive_residual(pair):
    VA, F = load_shared(pair[0])
    VB, _ = load_shared(pair[1])
    topo = Topology.from_faces(F, len(VA))
    z = 0.5 * (to_nric(VA, topo) + to_nric(VB, topo))
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        res = reconstruct(z, topo, method="least_squares", like=VA)
    assert res.success, res.message
    assert np.isfinite(res.residual) and res.residual > 0
    assert np.all(np.isfinite(res.V))
    # The fit is a local minimum: a small perturbation does not lower the residual energy.
    again = reconstruct(z, topo, method="least_squares", V0=_noisy(res.V, 4), like=VA)
    assert again.residual >= res.residual * (1 - 1e-6)


def test_least_squares_reports_failure_with_a_convergence_warning():
    VA, F = load_shared("plate/plate121_rolledA.ply")
    VB, _ = load_shared("plate/plate121_rolledB.ply")
    topo = Topology.from_faces(F, len(VA))
    z = 0.5 * (to_nric(VA, topo) + to_nric(VB, topo))
    with pytest.warns(ConvergenceWarning, match="no convergence in 2 iterations"):
        res = reconstruct(z, topo, method="least_squares", like=VA, max_iter=2)
    assert not res.success and res.n_iterations == 2 and res.residual > 0


def test_least_squares_exact_start_returns_at_once_and_torch_in_torch_out():
    V, F = procedural_meshes()["octahedron"]
    topo = Topology.from_faces(F, len(V))
    z = torch.tensor(to_nric(V, topo))
    res = reconstruct(z, topo, method="least_squares", like=V)
    assert res.success and res.n_iterations == 0
    assert isinstance(res.V, torch.Tensor) and res.V.dtype == torch.float64
    assert float((res.V - torch.tensor(V)).abs().max()) <= TOL.roundtrip_lsq * bbox_diagonal(V)


def test_least_squares_default_start_is_the_frames_reconstruction():
    V, F = procedural_meshes()["icosphere2"]
    topo = Topology.from_faces(F, len(V))
    z = to_nric(V, topo)
    res = reconstruct(z, topo, method="least_squares")
    assert res.success
    assert _per_component_alignment_error(res.V, V, topo) <= TOL.roundtrip_lsq * bbox_diagonal(V)


def test_reconstruction_weights_from_positions_and_from_nric_agree():
    V, F = procedural_meshes()["rolled_grid"]
    topo = Topology.from_faces(F, len(V))
    w = reconstruction_weights(V, topo)
    assert np.allclose(w, reconstruction_weights(to_nric(V, topo), topo), rtol=1e-14, atol=0)
    E = topo.n_edges
    lengths = to_nric(V, topo)[:E]
    assert np.allclose(w[:E], 1 / lengths, rtol=1e-15)
    assert np.all(w[E + topo.boundary_edges] == 0) and np.all(w[E + topo.interior_edges] > 0)


# --------------------------------------------------------------------------- errors
def test_errors_name_the_argument():
    V, F = procedural_meshes()["rolled_grid"]
    topo = Topology.from_faces(F, len(V))
    z = to_nric(V, topo)
    with pytest.raises(ValueError, match=r"z: expected shape \(\.\.\., 2 \* n_edges\)"):
        reconstruct(z[:-1], topo)
    with pytest.raises(ValueError, match=r"z: expected shape"):
        reconstruct(z[:-2], topo, method="least_squares")
    with pytest.raises(ValueError, match="method: expected one of"):
        reconstruct(z, topo, method="magic")
    with pytest.raises(ValueError, match=r"seed_face: face indices must lie in \[0, 60\), got 60"):
        reconstruct(z, topo, seed_face=topo.n_faces)
    with pytest.raises(ValueError, match="seed_face: face indices must lie"):
        reconstruct(z, topo, seed_face=-1)
    with pytest.raises(ValueError, match="seed_face: at most one seed per connected component"):
        reconstruct(z, topo, seed_face=[0, 1])
    with pytest.raises(ValueError, match="like: expected shape"):
        reconstruct(z, topo, like=V[:-1])
    with pytest.raises(ValueError, match="V0: expected shape"):
        reconstruct(z, topo, method="least_squares", V0=V[:, :2])
    with pytest.raises(ValueError, match="single z"):
        reconstruct(np.stack([z, z]), topo, method="least_squares")
    with pytest.raises(ValueError, match="weights: expected shape"):
        reconstruct(z, topo, method="least_squares", weights=np.ones(3))
    with pytest.raises(ValueError, match="seed_frame: expected shape"):
        reconstruct_frames(torch.tensor(z), topo, seed_frame=torch.eye(2))
    with pytest.raises(ValueError, match="backend must be"):
        reconstruct(z, topo, method="least_squares", V0=_noisy(V), solver="cuda")
