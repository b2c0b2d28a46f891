"""Face frames, edge transition rotations and their closed-form derivatives (nric.frames)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from conftest import TOL, load_shared, procedural_meshes, shared_mesh_paths, SHARED_DATA
from nric import shapes
from nric.coords import to_nric
from nric.frames import (
    corner_angle_derivatives,
    edge_transition_derivatives,
    edge_transition_jacobian,
    edge_transition_quaternion,
    face_corner_angles,
    face_frames,
)
from nric.quaternion import qmul, quat_to_matrix, qx, qz
from nric.topology import Topology
from nric.triangle import corner_angle


def _rel(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def _mesh(name):
    V, F = procedural_meshes()[name]
    topo = Topology.from_faces(F, len(V))
    return torch.tensor(V), topo


def _all_meshes():
    out = [pytest.param(name, id=name) for name in sorted(procedural_meshes())]
    out += [pytest.param(str(p.relative_to(SHARED_DATA)), id=p.name) for p in shared_mesh_paths()]
    return out


def _load(name):
    if name in procedural_meshes():
        return _mesh(name)
    V, F = load_shared(name)
    return torch.tensor(V), Topology.from_faces(F, len(V))


def _reference_quaternion(z, topo):
    """q_e from plain differentiable torch ops (NRIC.md 2.3), independent of nric.frames."""
    E = topo.n_edges
    lengths, dihedrals = z[..., :E], z[..., E:]
    fe = torch.as_tensor(np.array(topo.face_edges))
    fl = lengths[..., fe]
    alpha = torch.stack([corner_angle(fl[..., (m + 1) % 3], fl[..., (m + 2) % 3], fl[..., m]) for m in range(3)], -1)
    ie = topo.interior_edges
    f, g = torch.as_tensor(topo.edge_faces[ie, 0]), torch.as_tensor(topo.edge_faces[ie, 1])
    i_f, i_g = torch.as_tensor(topo.edge_local[ie, 0]), torch.as_tensor(topo.edge_local[ie, 1])
    ie = np.array(ie)
    gamma_f = torch.where(i_f == 0, 0.0, torch.where(i_f == 1, math.pi + alpha[..., f, 2], math.pi - alpha[..., f, 1]))
    gamma_g = torch.where(i_g == 0, math.pi, torch.where(i_g == 1, alpha[..., g, 2], -alpha[..., g, 1]))
    return qmul(qmul(qz(gamma_f), qx(dihedrals[..., torch.as_tensor(ie)])), qz(-gamma_g))


def _dense_hessian(hess_local, cols, n_z):
    """``d^2 q / dz^2`` (n, 4, n_z, n_z) from the local 7x7 blocks (duplicate columns summed)."""
    n = hess_local.shape[0]
    out = torch.zeros(n, 4, n_z, n_z, dtype=hess_local.dtype)
    k = torch.arange(n)[:, None]
    c = torch.arange(4)[None, :]
    for i in range(7):  # loop over local inputs
        for j in range(7):
            out.index_put_((k, c, cols[:, i, None], cols[:, j, None]), hess_local[:, :, i, j], accumulate=True)
    return out


# --------------------------------------------------------------------------- frames
@pytest.mark.parametrize("name", sorted(procedural_meshes()))
def test_face_frames_are_left_handed_with_the_documented_local_coordinates(name):
    V, topo = _mesh(name)
    frames = face_frames(V, topo)
    assert torch.allclose(torch.linalg.det(frames), -torch.ones(topo.n_faces, dtype=V.dtype), atol=1e-12)
    eye = torch.eye(3, dtype=V.dtype).expand(topo.n_faces, 3, 3)
    assert torch.allclose(frames.transpose(-1, -2) @ frames, eye, atol=1e-12)
    z = to_nric(V, topo)
    lengths = z[: topo.n_edges][torch.as_tensor(np.array(topo.face_edges))]
    alpha = face_corner_angles(z[: topo.n_edges], topo)
    F = torch.as_tensor(np.array(topo.faces))
    x0, x1, x2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    xi1 = (frames.transpose(-1, -2) @ (x1 - x2)[..., None])[..., 0]
    xi0 = (frames.transpose(-1, -2) @ (x0 - x2)[..., None])[..., 0]
    zero = torch.zeros_like(alpha[:, 2])
    expect0 = lengths[:, 1, None] * torch.stack([torch.cos(alpha[:, 2]), torch.sin(alpha[:, 2]), zero], -1)
    expect1 = torch.stack([lengths[:, 0], zero, zero], -1)
    scale = float(lengths.max())
    assert float((xi0 - expect0).abs().max()) <= 1e-13 * scale
    assert float((xi1 - expect1).abs().max()) <= 1e-13 * scale


def test_face_frames_follow_batch_dtype_and_reject_bad_shapes():
    V, topo = _mesh("icosphere2")
    batch = torch.stack([V, 2.0 * V + 1.0])
    frames = face_frames(batch, topo)
    assert frames.shape == (2, topo.n_faces, 3, 3)
    assert torch.allclose(frames[0], frames[1], atol=1e-13)  # frames ignore scaling and translation
    assert face_frames(V.float(), topo).dtype == torch.float32
    with pytest.raises(ValueError, match="V: expected shape"):
        face_frames(V[:-1], topo)


def test_face_corner_angles_sum_to_pi_and_nan_to_zero():
    V, topo = _mesh("torus")
    z = to_nric(V, topo)
    alpha = face_corner_angles(z[: topo.n_edges], topo)
    assert torch.allclose(alpha.sum(-1), torch.full((topo.n_faces,), math.pi, dtype=V.dtype), atol=1e-13)
    bad = z[: topo.n_edges].clone()
    bad[topo.face_edges[0, 0]] = 10.0  # breaks the triangle inequality of face 0
    assert torch.isnan(face_corner_angles(bad, topo)[0]).all()
    cleaned = face_corner_angles(bad, topo, nan_to_zero=True)
    assert torch.isfinite(cleaned).all() and (cleaned[0] == 0).all()


# --------------------------------------------------------------------------- transition rotations
@pytest.mark.parametrize("name", _all_meshes())
def test_transition_rotation_maps_face_zero_frame_to_face_one_frame(name):
    V, topo = _load(name)
    z = to_nric(V, topo)
    R = quat_to_matrix(edge_transition_quaternion(z, topo))
    ie = topo.interior_edges
    frames = face_frames(V, topo)
    f, g = frames[topo.edge_faces[ie, 0]], frames[topo.edge_faces[ie, 1]]
    assert float((f @ R - g).abs().max()) <= 1e-12


def test_transition_quaternion_matches_plain_torch_reference_and_is_unit():
    V, topo = _mesh("cylinder")
    z = to_nric(V, topo)
    q = edge_transition_quaternion(z, topo)
    assert q.shape == (len(topo.interior_edges), 4)
    assert _rel(q, _reference_quaternion(z, topo)) <= TOL.autograd
    assert torch.allclose(q.norm(dim=-1), torch.ones(len(q), dtype=q.dtype), atol=1e-14)


def test_transition_quaternion_edge_selection_batch_and_float32():
    V, topo = _mesh("rolled_grid")
    z = to_nric(V, topo)
    full = edge_transition_quaternion(z, topo)
    ie = topo.interior_edges
    pick = ie[[5, 0, 17]]
    sub = edge_transition_quaternion(z, topo, pick)
    assert torch.equal(sub, full[[5, 0, 17]])
    batch = torch.stack([z, 1.3 * z])  # scaling lengths and dihedrals: a different valid input
    qb = edge_transition_quaternion(batch, topo)
    assert qb.shape == (2, len(ie), 4)
    assert torch.allclose(qb[0], full, atol=0) and torch.allclose(qb[1], edge_transition_quaternion(1.3 * z, topo))
    q32 = edge_transition_quaternion(z.float(), topo)
    assert q32.dtype == torch.float32
    assert float((q32.double() - full).abs().max()) <= 1e-5


def test_transition_quaternion_errors():
    V, topo = _mesh("rolled_grid")
    z = to_nric(V, topo)
    with pytest.raises(ValueError, match=r"z: expected shape \(\.\.\., 2 \* n_edges"):
        edge_transition_quaternion(z[:-1], topo)
    with pytest.raises(ValueError, match="boundary edge"):
        edge_transition_quaternion(z, topo, topo.boundary_edges[:2])
    with pytest.raises(ValueError, match="edges: indices must lie in"):
        edge_transition_quaternion(z, topo, [topo.n_edges])
    with pytest.raises(ValueError, match="order: expected 0, 1 or 2"):
        edge_transition_derivatives(z, topo, order=3)
    with pytest.raises(TypeError, match="z: expected a floating-point tensor"):
        edge_transition_quaternion(torch.zeros(2 * topo.n_edges, dtype=torch.long), topo)


def test_transition_quaternion_invalid_triangles_nan_or_zero_angle():
    V, topo = _mesh("icosphere2")
    z = to_nric(V, topo).clone()
    e_bad = topo.interior_edges[3]
    z[e_bad] = 10.0  # violates the triangle inequality in both faces of that edge
    q = edge_transition_quaternion(z, topo)
    assert torch.isnan(q).any(dim=-1).any()
    zg = z.clone().requires_grad_()
    q0 = edge_transition_quaternion(zg, topo, nan_to_zero=True)
    assert torch.isfinite(q0).all()
    q0.sum().backward()
    assert torch.isfinite(zg.grad).all()


# --------------------------------------------------------------------------- corner-angle derivatives
def _random_triangles(n, seed=0):
    rng = np.random.default_rng(seed)
    P = rng.standard_normal((n, 3, 3))
    # Thin triangles: an obtuse sliver (angle about 170 degrees) and a needle (one side 1/50 of the others).
    P[0] = [[0, 0, 0], [1, 0, 0], [0.3, 0.05, 0]]
    P[1] = [[0, 0, 0], [1, 0, 0], [1.01, 0.02, 0]]
    P[2] = 2.5 * P[0][:, [2, 0, 1]]
    P[3] = 0.1 * P[1][:, [1, 2, 0]]
    a = np.linalg.norm(P[:, 1] - P[:, 2], axis=1)
    b = np.linalg.norm(P[:, 2] - P[:, 0], axis=1)
    c = np.linalg.norm(P[:, 0] - P[:, 1], axis=1)
    return torch.tensor(a), torch.tensor(b), torch.tensor(c)


def test_corner_angle_derivatives_against_finite_differences():
    a, b, c = _random_triangles(64)
    grad, hess = corner_angle_derivatives(a, b, c)
    x = torch.stack([a, b, c], -1)
    h = 1e-7 * x  # thin triangles have large third derivatives: keep the truncation error small
    fd_grad = torch.zeros_like(grad)
    fd_hess = torch.zeros_like(hess)
    for k in range(3):  # loop over the three sides
        step = torch.zeros_like(x)
        step[:, k] = h[:, k]
        xp, xm = x + step, x - step
        fd_grad[:, k] = (corner_angle(*xp.unbind(-1)) - corner_angle(*xm.unbind(-1))) / (2 * h[:, k])
        fd_hess[:, :, k] = (corner_angle_derivatives(*xp.unbind(-1))[0]
                            - corner_angle_derivatives(*xm.unbind(-1))[0]) / (2 * h[:, k, None])
    for exact, fd in ((grad, fd_grad), (hess, fd_hess)):
        err = (exact - fd).abs().amax(dim=tuple(range(1, exact.ndim)))
        size = exact.abs().amax(dim=tuple(range(1, exact.ndim)))
        assert float((err / size).max()) <= TOL.fd_rel


def test_corner_angle_derivatives_against_autograd():
    a, b, c = _random_triangles(32, seed=1)
    grad, hess = corner_angle_derivatives(a, b, c)
    f = lambda x: corner_angle(x[0], x[1], x[2])  # noqa: E731
    x = torch.stack([a, b, c], -1)
    auto_grad = torch.func.vmap(torch.func.grad(f))(x)
    auto_hess = torch.func.vmap(torch.func.hessian(f))(x)
    assert _rel(grad, auto_grad) <= TOL.autograd
    assert _rel(hess, auto_hess) <= TOL.autograd
    assert torch.allclose(hess, hess.transpose(-1, -2), atol=0)


# --------------------------------------------------------------------------- transition-quaternion derivatives
@pytest.fixture(scope="module")
def small_mesh():
    V, F = shapes.icosphere(0)
    V = V + 0.05 * np.random.default_rng(3).standard_normal(V.shape)
    topo = Topology.from_faces(F)
    return torch.tensor(V), topo


@pytest.fixture(scope="module")
def small_sheet():
    V, F = shapes.grid(3, 3)
    V = shapes.roll(V, 0.2) + 0.02 * np.random.default_rng(4).standard_normal(V.shape)
    topo = Topology.from_faces(F)
    return torch.tensor(V), topo


@pytest.mark.parametrize("mesh", ["small_mesh", "small_sheet"])
def test_transition_jacobian_against_finite_differences_and_autograd(mesh, request):
    V, topo = request.getfixturevalue(mesh)
    z = to_nric(V, topo)
    Jz = torch.tensor(edge_transition_jacobian(z, topo).toarray())
    fd = torch.zeros_like(Jz)
    h = 1e-6
    for k in range(len(z)):  # loop over NRIC entries (small mesh)
        step = torch.zeros_like(z)
        step[k] = h
        fd[:, k] = ((edge_transition_quaternion(z + step, topo) - edge_transition_quaternion(z - step, topo))
                    / (2 * h)).reshape(-1)
    assert _rel(Jz, fd) <= TOL.fd_rel
    auto = torch.func.jacrev(lambda zz: _reference_quaternion(zz, topo))(z).reshape(Jz.shape)
    assert _rel(Jz, auto) <= TOL.autograd


@pytest.mark.parametrize("mesh", ["small_mesh", "small_sheet"])
def test_transition_hessian_against_finite_differences_and_autograd(mesh, request):
    V, topo = request.getfixturevalue(mesh)
    z = to_nric(V, topo)
    n_z = len(z)
    q, jac, hess, cols = edge_transition_derivatives(z, topo, order=2)
    assert torch.allclose(hess, hess.transpose(-1, -2), atol=1e-15)
    Hz = _dense_hessian(hess, cols, n_z)
    h = 1e-6
    fd = torch.zeros_like(Hz)
    for k in range(n_z):  # loop over NRIC entries (small mesh)
        step = torch.zeros_like(z)
        step[k] = h
        Jp = torch.tensor(edge_transition_jacobian(z + step, topo).toarray()).reshape(-1, 4, n_z)
        Jm = torch.tensor(edge_transition_jacobian(z - step, topo).toarray()).reshape(-1, 4, n_z)
        fd[..., k] = (Jp - Jm) / (2 * h)
    assert _rel(Hz, fd) <= TOL.fd_rel
    # Plain autograd Hessian of a random contraction of q (catches any wrong entry with probability 1).
    weights = torch.randn(Hz.shape[:2], dtype=z.dtype, generator=torch.Generator().manual_seed(5))
    auto = torch.autograd.functional.hessian(lambda zz: (weights * _reference_quaternion(zz, topo)).sum(), z)
    assert _rel(torch.einsum("nc,ncij->ij", weights, Hz), auto) <= TOL.autograd


def test_transition_derivatives_batched_match_single(small_sheet):
    V, topo = small_sheet
    z = to_nric(V, topo)
    batch = torch.stack([z, 0.9 * z])
    qb, jb, hb, _ = edge_transition_derivatives(batch, topo, order=2)
    for k, zk in enumerate((z, 0.9 * z)):
        q, j, h, _ = edge_transition_derivatives(zk, topo, order=2)
        for batched, single in ((qb[k], q), (jb[k], j), (hb[k], h)):
            assert torch.allclose(batched, single, atol=0)


@pytest.mark.parametrize("nan_to_zero", [False, True])
def test_transition_quaternion_gradcheck_and_gradgradcheck(small_sheet, nan_to_zero):
    V, topo = small_sheet
    z = to_nric(V, topo).clone().requires_grad_()
    fn = lambda zz: edge_transition_quaternion(zz, topo, nan_to_zero=nan_to_zero)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (z,), check_forward_ad=True)
    assert torch.autograd.gradgradcheck(fn, (z,))
    batch = torch.stack([z.detach(), 1.1 * z.detach()]).requires_grad_()
    assert torch.autograd.gradcheck(fn, (batch,))


def test_transition_quaternion_works_with_torch_func(small_mesh):
    V, topo = small_mesh
    z = to_nric(V, topo)
    weights = torch.randn(len(topo.interior_edges), 4, dtype=z.dtype, generator=torch.Generator().manual_seed(0))
    energy = lambda zz: (weights * edge_transition_quaternion(zz, topo)).sum()  # noqa: E731
    reference = lambda zz: (weights * _reference_quaternion(zz, topo)).sum()  # noqa: E731
    assert _rel(torch.func.grad(energy)(z), torch.func.grad(reference)(z)) <= TOL.autograd
    assert _rel(torch.func.hessian(energy)(z), torch.func.hessian(reference)(z)) <= TOL.autograd
