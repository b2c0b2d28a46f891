"""Tests of the NRIC deformation energies: closed-form derivatives, invariances, values, admissibility."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from conftest import TOL, load_shared, procedural_meshes
from nric import Topology, shapes
from nric.coords import dihedral_angles, to_nric
from nric.energies import HESSIAN_BLOCKS, QuadraticEnergy, ShellEnergy, shell_energy
from nric.energies import shell as shell_module
from nric.energies.shell import sorted_heron_area
from nric.errors import InadmissibleNRICError
from nric.triangle import triangle_area

# --------------------------------------------------------------------------- fixtures and helpers
FD_MESHES = ("octahedron", "rolled_grid", "cylinder")


def _mesh_pair(name: str, seed: int = 0):
    """``(topo, z_ref, z_def)`` of a procedural mesh and a smooth, non-isometric deformation of it."""
    V, F = procedural_meshes()[name]
    V = np.asarray(V, float)
    topo = Topology.from_faces(F)
    rng = np.random.default_rng(seed)
    c = V.mean(0)
    Vd = c + (V - c) * (1.0 + 0.15 * np.sin(2.0 * V[:, [0]] + 1.0)) + 0.03 * rng.standard_normal(V.shape)
    Vd = shapes.twist(Vd, 0.4, axis=2)
    return topo, torch.tensor(to_nric(V, topo)), torch.tensor(to_nric(Vd, topo))


def _perturbed(z: torch.Tensor, topo: Topology, scale: float, seed: int) -> torch.Tensor:
    """Random admissible perturbation of ``z`` (relative on lengths, absolute on angles)."""
    g = torch.Generator().manual_seed(seed)
    n = topo.n_edges
    noise = torch.randn(z.shape, generator=g, dtype=z.dtype)
    out = z.clone()
    out[..., :n] *= 1.0 + scale * noise[..., :n]
    out[..., n:] += scale * noise[..., n:]
    return out


def _energies(topo: Topology, z_ref: torch.Tensor):
    """Every energy configuration whose derivatives the tests check."""
    return {
        "shell": ShellEnergy(topo, bending_weight=0.3),
        "shell_lame": ShellEnergy(topo, bending_weight=1e-3, mu=0.7, lam=2.5, membrane_weight=1.3),
        "membrane_only": ShellEnergy(topo, bending_weight=0.0),
        "bending_only": ShellEnergy(topo, bending_weight=1.0, membrane_weight=0.0),
        "quadratic": QuadraticEnergy(topo, bending_weight=0.3, membrane_weight=1.5),
        "quadratic_fixed": QuadraticEnergy(topo, bending_weight=0.3, weights_from=_perturbed(z_ref, topo, 0.02, 9)),
    }


def _rel(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))


def _dense(energy, z_ref, z_def, block):
    return energy.hessian(z_ref, z_def, block).toarray()


def _positions_energy(Vr, Vd, topo: Topology, mu=1.0, lam=1.0):
    """Independent ``(W_mem, W_bend)`` from vertex positions: first fundamental forms, θ via nric.coords."""
    F = topo.faces

    def first_form(V):
        e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
        g = np.array([[(e1 * e1).sum(1), (e1 * e2).sum(1)], [(e1 * e2).sum(1), (e2 * e2).sum(1)]])
        return np.moveaxis(g, -1, 0), 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)

    g, area = first_form(np.asarray(Vr, float))
    gt, _ = first_form(np.asarray(Vd, float))
    G = np.linalg.solve(g, gt)
    trace = np.trace(G, axis1=1, axis2=2)
    det = np.linalg.det(gt) / np.linalg.det(g)
    w_mem = (area * (mu / 2 * trace + lam / 4 * det - (mu / 2 + lam / 4) * np.log(det) - mu - lam / 4)).sum()
    ie = topo.interior_edges
    delta = dihedral_angles(Vr, topo)[ie] - dihedral_angles(Vd, topo)[ie]
    length = np.linalg.norm(Vr[topo.edges[ie, 1]] - Vr[topo.edges[ie, 0]], axis=1)
    faces = topo.edge_faces[ie]
    d = (area[faces[:, 0]] + area[faces[:, 1]]) / 3.0
    return w_mem, (delta**2 * length**2 / d).sum()


def _plain_shell_energy(z_ref, z_def, topo: Topology, bending_weight, mu=1.0, lam=1.0, membrane_weight=1.0):
    """Plain-torch shell energy of NRIC (2 x 2 first fundamental forms from lengths), for autograd."""
    n = topo.n_edges
    fe = torch.tensor(topo.face_edges)

    def form(z):
        a, b, c = z[..., :n][..., fe].unbind(-1)
        # basis (edge 0, edge 1) at local node 2: |v_a| = a, |v_b| = b, v_a . v_b = (a^2 + b^2 - c^2) / 2
        off = 0.5 * (a * a + b * b - c * c)
        return torch.stack([torch.stack([a * a, off], -1), torch.stack([off, b * b], -1)], -2)

    g, gt = form(z_ref), form(z_def)
    det_g = torch.linalg.det(g)
    trace = torch.diagonal(torch.linalg.solve(g, gt), dim1=-2, dim2=-1).sum(-1)
    det = torch.linalg.det(gt) / det_g
    area = 0.5 * torch.sqrt(det_g)
    psi = mu / 2 * trace + lam / 4 * det - (mu / 2 + lam / 4) * torch.log(det) - mu - lam / 4
    value = membrane_weight * (area * psi).sum(-1)
    ie = torch.tensor(topo.interior_edges)
    ef = torch.tensor(topo.edge_faces[topo.interior_edges])
    length = z_ref[..., ie]
    delta = z_ref[..., n + ie] - z_def[..., n + ie]
    d = (area[..., ef[:, 0]] + area[..., ef[:, 1]]) / 3.0
    return value + bending_weight * (delta**2 * length**2 / d).sum(-1)


# --------------------------------------------------------------------------- finite differences
@pytest.mark.parametrize("mesh", FD_MESHES)
def test_gradients_match_finite_differences(mesh):
    topo, z_ref, z_def = _mesh_pair(mesh)
    dim = 2 * topo.n_edges
    h = 1e-6
    eye = torch.eye(dim, dtype=torch.float64)
    for name, energy in _energies(topo, z_ref).items():
        d = energy.derivatives(z_ref, z_def, order=1)
        fd_ref = (energy.value(z_ref + h * eye, z_def) - energy.value(z_ref - h * eye, z_def)) / (2 * h)
        fd_def = (energy.value(z_ref, z_def + h * eye) - energy.value(z_ref, z_def - h * eye)) / (2 * h)
        assert _rel(d.grad_ref, fd_ref) <= TOL.fd_rel, (name, "ref", _rel(d.grad_ref, fd_ref))
        assert _rel(d.grad_def, fd_def) <= TOL.fd_rel, (name, "def", _rel(d.grad_def, fd_def))


@pytest.mark.parametrize("mesh", FD_MESHES)
def test_hessians_match_finite_differences(mesh):
    """All three blocks, mixed included, against central differences of the closed-form gradients."""
    topo, z_ref, z_def = _mesh_pair(mesh, seed=1)
    dim = 2 * topo.n_edges
    h = 1e-6
    eye = torch.eye(dim, dtype=torch.float64)
    for name, energy in _energies(topo, z_ref).items():
        plus_ref, minus_ref = energy.gradient(z_ref + h * eye, z_def), energy.gradient(z_ref - h * eye, z_def)
        plus_def, minus_def = energy.gradient(z_ref, z_def + h * eye), energy.gradient(z_ref, z_def - h * eye)
        # Row k of the FD matrix is the gradient difference for a step along coordinate k.
        fd = {
            "ref_ref": ((plus_ref[0] - minus_ref[0]) / (2 * h)).T,
            "def_def": ((plus_def[1] - minus_def[1]) / (2 * h)).T,
            "ref_def": ((plus_def[0] - minus_def[0]) / (2 * h)).T,  # column c: d grad_ref / d z_def[c]
        }
        also_ref_def = (plus_ref[1] - minus_ref[1]) / (2 * h)  # row r: d grad_def / d z_ref[r]
        for block in HESSIAN_BLOCKS:
            H = _dense(energy, z_ref, z_def, block)
            assert _rel(H, fd[block]) <= TOL.fd_rel, (name, block, _rel(H, fd[block]))
        assert _rel(_dense(energy, z_ref, z_def, "ref_def"), also_ref_def) <= TOL.fd_rel, name


# --------------------------------------------------------------------------- autograd
def _small_real_pair():
    V, F = load_shared("simple/double_square.ply")
    Vb, _ = load_shared("simple/double_square_bent.ply")
    topo = Topology.from_faces(F)
    return topo, torch.tensor(to_nric(V, topo)), torch.tensor(to_nric(Vb, topo))


@pytest.mark.parametrize("source", ["double_square", "tetrahedron", "small_rolled_grid"])
def test_gradcheck_and_gradgradcheck(source):
    if source == "double_square":
        topo, z_ref, z_def = _small_real_pair()
    else:
        V, F = shapes.tetrahedron() if source == "tetrahedron" else shapes.grid(3, 2)
        if source == "small_rolled_grid":
            V = shapes.roll(V, 0.2)
        topo = Topology.from_faces(F)
        z_ref = torch.tensor(to_nric(V, topo))
        z_def = torch.tensor(to_nric(shapes.twist(np.asarray(V, float) * 1.1, 0.5), topo))
    z_ref = _perturbed(z_ref, topo, 0.02, 1).requires_grad_()
    z_def = _perturbed(z_def, topo, 0.02, 2).requires_grad_()
    for name, energy in _energies(topo, z_ref.detach()).items():
        fn = lambda a, b: energy.value(a, b)  # noqa: E731
        assert torch.autograd.gradcheck(fn, (z_ref, z_def)), name
        assert torch.autograd.gradgradcheck(fn, (z_ref, z_def)), name


@pytest.mark.parametrize("mesh", ["octahedron", "rolled_grid"])
def test_hessian_blocks_match_autograd(mesh):
    topo, z_ref, z_def = _mesh_pair(mesh, seed=2)
    n = 2 * topo.n_edges
    for name, energy in _energies(topo, z_ref).items():
        H = torch.autograd.functional.hessian(lambda a, b: energy.value(a, b), (z_ref, z_def))
        d = energy.derivatives(z_ref, z_def, order=2)
        for block, (i, j) in zip(HESSIAN_BLOCKS, [(0, 0), (0, 1), (1, 1)]):
            rows, cols, values = d.hessian[block]
            M = sp.coo_matrix((values.numpy(), (rows, cols)), shape=(n, n)).toarray()
            assert _rel(M, H[i][j].numpy()) <= TOL.autograd, (name, block)


@pytest.mark.parametrize("mesh", ["octahedron", "rolled_grid"])
def test_closed_form_matches_plain_torch_autograd(mesh):
    """Value, gradients and Hessians against autograd through an independent plain-torch energy."""
    topo, z_ref, z_def = _mesh_pair(mesh, seed=3)
    energy = ShellEnergy(topo, bending_weight=0.2, mu=0.8, lam=1.7, membrane_weight=1.2)
    plain = lambda a, b: _plain_shell_energy(a, b, topo, 0.2, 0.8, 1.7, 1.2)  # noqa: E731
    d = energy.derivatives(z_ref, z_def, order=2)
    assert abs(float(d.value) - float(plain(z_ref, z_def))) <= TOL.autograd * abs(float(d.value))
    a, b = z_ref.clone().requires_grad_(), z_def.clone().requires_grad_()
    g_ref, g_def = torch.autograd.grad(plain(a, b), (a, b))
    assert _rel(d.grad_ref, g_ref) <= TOL.autograd
    assert _rel(d.grad_def, g_def) <= TOL.autograd
    H = torch.autograd.functional.hessian(plain, (z_ref, z_def))
    for block, (i, j) in zip(HESSIAN_BLOCKS, [(0, 0), (0, 1), (1, 1)]):
        assert _rel(_dense(energy, z_ref, z_def, block), H[i][j].numpy()) <= TOL.autograd, block


def test_hessians_symmetric_and_pattern_fixed():
    topo, z_ref, z_def = _mesh_pair("cylinder")
    energy = ShellEnergy(topo, bending_weight=0.1)
    d1 = energy.derivatives(z_ref, z_def, order=2)
    d2 = energy.derivatives(z_def, z_ref, order=2)
    for block in HESSIAN_BLOCKS:
        assert d1.hessian[block][0] is d2.hessian[block][0] and d1.hessian[block][1] is d2.hessian[block][1]
        assert d1.hessian[block][0].dtype == np.int64 and d1.hessian[block][2].shape == d1.hessian[block][0].shape
    for block in ("ref_ref", "def_def"):
        H = energy.hessian(z_ref, z_def, block)
        assert abs(H - H.T).max() <= 1e-14 * abs(H).max()
    # The mixed block is genuinely unsymmetric.
    M = energy.hessian(z_ref, z_def, "ref_def")
    assert abs(M - M.T).max() > 1e-6 * abs(M).max()


# --------------------------------------------------------------------------- properties
@pytest.mark.parametrize("mesh", sorted(procedural_meshes()))
def test_zero_at_identity_and_psd(mesh):
    V, F = procedural_meshes()[mesh]
    topo = Topology.from_faces(F)
    z = torch.tensor(to_nric(V, topo))
    for name, energy in _energies(topo, z).items():
        if name == "quadratic_fixed":
            continue  # weights from another shape: still zero at identity, checked below
        d = energy.derivatives(z, z, order=2)
        scale = float(energy.derivatives(z, _perturbed(z, topo, 0.05, 3)).grad_def.norm())
        assert abs(float(d.value)) <= 1e-13 * topo.n_faces
        assert float(d.grad_ref.norm()) <= 1e-12 * scale and float(d.grad_def.norm()) <= 1e-12 * scale, name
        if topo.n_edges <= 200:
            H = _dense(energy, z, z, "def_def")
            eig = np.linalg.eigvalsh(H)
            assert eig[0] >= -1e-10 * eig[-1], (name, eig[0], eig[-1])
    fixed = _energies(topo, z)["quadratic_fixed"]
    assert float(fixed.value(z, z)) == 0.0 and float(fixed.gradient(z, z)[1].abs().max()) == 0.0


def _random_rigid(rng):
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    if np.linalg.det(Q) < 0:
        Q[:, 0] *= -1
    return Q, rng.standard_normal(3) * 3.0


def test_rigid_motion_invariance():
    rng = np.random.default_rng(5)
    for mesh in ("icosphere2", "rolled_grid", "torus"):
        V, F = procedural_meshes()[mesh]
        V = np.asarray(V, float)
        topo = Topology.from_faces(F)
        Vd = shapes.twist(V * np.array([1.1, 0.95, 1.05]), 0.6)
        energy = ShellEnergy(topo, bending_weight=0.05)
        w = float(energy.value(to_nric(V, topo), to_nric(Vd, topo)))
        for moved in ("ref", "def"):
            R, t = _random_rigid(rng)
            Vr = V @ R.T + t if moved == "ref" else V
            Vm = Vd @ R.T + t if moved == "def" else Vd
            w_moved = float(energy.value(to_nric(Vr, topo), to_nric(Vm, topo)))
            assert abs(w_moved - w) <= 1e-12 * abs(w), (mesh, moved)


def test_scaling_both_shapes():
    topo, z_ref, z_def = _mesh_pair("cylinder")
    energy = ShellEnergy(topo, bending_weight=0.1)
    n = topo.n_edges
    s = 1.7
    scale = torch.ones(2 * n, dtype=torch.float64)
    scale[:n] = s
    t0 = energy.terms(z_ref, z_def)
    t1 = energy.terms(z_ref * scale, z_def * scale)
    assert abs(float(t1["membrane"]) - s**2 * float(t0["membrane"])) <= 1e-12 * s**2 * float(t0["membrane"])
    assert abs(float(t1["bending"]) - float(t0["bending"])) <= 1e-12 * float(t0["bending"])
    assert float(t0["membrane"] + t0["bending"]) == pytest.approx(float(energy.value(z_ref, z_def)), rel=1e-15)


@pytest.mark.parametrize(
    "pair", [("plate/plate121_rolledA.ply", "plate/plate121_rolledB.ply"), ("finger/finger0.ply", "finger/finger1.ply")]
)
def test_values_match_positions_based_implementation(pair):
    Va, F = load_shared(pair[0])
    Vb, _ = load_shared(pair[1])
    topo = Topology.from_faces(F)
    w_mem, w_bend = _positions_energy(Va, Vb, topo)
    terms = ShellEnergy(topo, bending_weight=1.0).terms(to_nric(Va, topo), to_nric(Vb, topo))
    assert abs(float(terms["membrane"]) - w_mem) <= 1e-12 * abs(w_mem)
    assert abs(float(terms["bending"]) - w_bend) <= 1e-12 * abs(w_bend)
    # Default weights: W = W_mem + 1e-3 W_bend, through the functional form with numpy input.
    w = shell_energy(to_nric(Va, topo), to_nric(Vb, topo), topo)
    assert isinstance(w, float)
    assert abs(w - (w_mem + 1e-3 * w_bend)) <= 1e-12 * abs(w)


def test_plate_bending_matches_reference_number():
    """NRIC.md §5.2: the NRIC bending energy of rolledA -> rolledB at weight 1 is 213.2124 (3 x 71.0708)."""
    Va, F = load_shared("plate/plate121_rolledA.ply")
    Vb, _ = load_shared("plate/plate121_rolledB.ply")
    topo = Topology.from_faces(F)
    bend = ShellEnergy(topo, bending_weight=1.0).terms(to_nric(Va, topo), to_nric(Vb, topo))["bending"]
    assert float(bend) == pytest.approx(213.2124, abs=1e-4)


def test_sorted_heron_matches_triangle_area_bitwise():
    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(2, 10000, generator=g, dtype=torch.float64) + 0.01
    c = (a - b).abs() + torch.rand(10000, generator=g, dtype=torch.float64) * (a + b - (a - b).abs())
    for x, y, w in [(a, b, c), (c, a, b), (b, c, a), (a, a, a)]:
        area, longest, shortest = sorted_heron_area(x, y, w)
        assert torch.equal(area, triangle_area(x, y, w))
        assert torch.equal(longest, torch.maximum(torch.maximum(x, y), w))
        assert torch.equal(shortest, torch.minimum(torch.minimum(x, y), w))


# --------------------------------------------------------------------------- batching, dtypes, wrappers
def test_batched_matches_single_and_broadcasts():
    topo, z_ref, z_def = _mesh_pair("rolled_grid")
    K = 4
    s = torch.linspace(0, 1, K + 1, dtype=torch.float64)[:, None]
    path = z_ref + s * (z_def - z_ref)
    for energy in (ShellEnergy(topo, bending_weight=0.1), QuadraticEnergy(topo, bending_weight=0.1)):
        d = energy.derivatives(path[:-1], path[1:], order=2)
        assert d.value.shape == (K,) and d.grad_ref.shape == (K, 2 * topo.n_edges)
        for k in range(K):
            dk = energy.derivatives(path[k], path[k + 1], order=2)
            assert torch.allclose(d.value[k], dk.value, rtol=1e-14, atol=0)
            assert torch.allclose(d.grad_ref[k], dk.grad_ref, rtol=1e-13, atol=1e-15)
            assert torch.allclose(d.grad_def[k], dk.grad_def, rtol=1e-13, atol=1e-15)
            for block in HESSIAN_BLOCKS:
                assert torch.allclose(d.hessian[block][2][k], dk.hessian[block][2], rtol=1e-13, atol=1e-15)
        # (2E,) against (K, 2E): broadcasting, and autograd sums the gradient over the batch.
        a = z_ref.clone().requires_grad_()
        total = energy.value(a, path[1:]).sum()
        (g,) = torch.autograd.grad(total, a)
        assert torch.allclose(g, energy.derivatives(z_ref, path[1:]).grad_ref.sum(0), rtol=1e-12, atol=1e-14)


def test_float32_kept_and_numpy_input():
    topo, z_ref, z_def = _mesh_pair("icosphere2")
    energy = ShellEnergy(topo)
    w64 = energy.value(z_ref, z_def)
    w32 = energy.value(z_ref.float(), z_def.float())
    assert w32.dtype == torch.float32
    assert float(w32) == pytest.approx(float(w64), rel=1e-4)
    d = energy.derivatives(z_ref.float(), z_def.float(), order=2)
    assert d.grad_ref.dtype == torch.float32 and d.hessian["def_def"][2].dtype == torch.float32
    assert energy.hessian(z_ref.float(), z_def.float()).dtype == np.float32
    # Mixed precision promotes, never downcasts.
    assert energy.value(z_ref.float(), z_def).dtype == torch.float64
    w_np = shell_energy(z_ref.numpy(), z_def.numpy(), topo)
    assert isinstance(w_np, float) and w_np == pytest.approx(float(w64), rel=1e-15)
    batch = shell_energy(np.stack([z_ref.numpy(), z_def.numpy()]), z_def.numpy(), topo)
    assert isinstance(batch, np.ndarray) and batch.shape == (2,) and batch[1] == pytest.approx(0.0, abs=1e-13)
    assert isinstance(shell_energy(z_ref, z_def, topo), torch.Tensor)


def test_hessian_csr_matches_triplets():
    topo, z_ref, z_def = _mesh_pair("torus")
    energy = ShellEnergy(topo, bending_weight=0.1)
    d = energy.derivatives(z_ref, z_def, order=2)
    n = 2 * topo.n_edges
    for block in HESSIAN_BLOCKS:
        rows, cols, values = d.hessian[block]
        H = energy.hessian(z_ref, z_def, block)
        assert isinstance(H, sp.csr_matrix) and H.shape == (n, n) and H.has_sorted_indices
        ref = sp.coo_matrix((values.numpy(), (rows, cols)), shape=(n, n)).tocsr()
        assert abs(H - ref).max() <= 1e-14 * abs(ref).max()
    with pytest.raises(ValueError, match="single pair"):
        energy.hessian(torch.stack([z_ref, z_ref]), z_def)
    with pytest.raises(ValueError, match="block"):
        energy.hessian(z_ref, z_def, "def_ref")


def test_order1_computes_no_hessian():
    topo, z_ref, z_def = _mesh_pair("octahedron")
    d = ShellEnergy(topo).derivatives(z_ref, z_def, order=1)
    assert d.hessian is None
    d = ShellEnergy(topo).derivatives(z_ref, z_def, order=2, blocks=("def_def",))
    assert set(d.hessian) == {"def_def"}


def test_bending_weight_zero_skips_bending(monkeypatch):
    topo, z_ref, z_def = _mesh_pair("cylinder")
    energy = ShellEnergy(topo, bending_weight=0.0)

    def forbidden(*args, **kwargs):
        raise AssertionError("bending evaluated although bending_weight == 0")

    for name in ("hinge_weight_terms", "bending_hinge_terms", "hinge_edges"):
        monkeypatch.setattr(shell_module, name, forbidden)
    energy.value(z_ref.clone().requires_grad_(), z_def).backward()
    d = energy.derivatives(z_ref, z_def, order=2)
    for block in HESSIAN_BLOCKS:
        energy.hessian(z_ref, z_def, block)
        assert len(d.hessian[block][0]) == 9 * topo.n_faces
    assert not any(isinstance(k, tuple) and k[0] == "hinges" for k in energy._index_cache)
    assert "hinge_tables" not in energy._index_cache
    # NaN angles are never read without bending.
    z_nan = z_def.clone()
    z_nan[topo.n_edges:] = float("nan")
    assert torch.isfinite(energy.value(z_ref, z_nan))


def test_boundary_angles_never_enter():
    topo, z_ref, z_def = _mesh_pair("rolled_grid")
    n = topo.n_edges
    be = torch.tensor(topo.boundary_edges)
    assert len(be) > 0
    energy = ShellEnergy(topo, bending_weight=1.0)
    z_junk = z_def.clone()
    z_junk[n + be] = 1e3
    assert float(energy.value(z_ref, z_junk)) == float(energy.value(z_ref, z_def))
    d = energy.derivatives(z_ref, z_junk, order=2)
    assert float(d.grad_def[n + be].abs().max()) == 0.0 and float(d.grad_ref[n + be].abs().max()) == 0.0
    rows, cols, _ = d.hessian["ref_ref"]
    assert not np.isin(rows, n + topo.boundary_edges).any()


# --------------------------------------------------------------------------- inadmissible input
def test_inadmissible_deformed_face_named():
    topo, z_ref, z_def = _mesh_pair("icosphere2")
    energy = ShellEnergy(topo)
    f = 17
    e0, e1, e2 = topo.face_edges[f]
    bad = z_def.clone()
    bad[e0] = bad[e1] + bad[e2] + 0.1  # violates the triangle inequality (and may break neighbours too)
    first = int(np.flatnonzero(np.isin(topo.face_edges, [e0]).any(1))[0])
    with pytest.raises(InadmissibleNRICError, match=rf"z_def: deformed face {first} .*triangle inequality"):
        energy.value(z_ref, bad)
    with pytest.raises(InadmissibleNRICError, match=rf"face {first}"):
        energy.derivatives(z_ref, bad, order=2)
    with pytest.raises(InadmissibleNRICError, match="triangle inequality"):
        shell_energy(z_ref.numpy(), bad.numpy(), topo)
    assert float(energy.value(z_ref, bad, check=False)) == float("inf")
    assert shell_energy(z_ref.numpy(), bad.numpy(), topo, check=False) == float("inf")
    # Batched: only the offending entry is +inf, its derivatives NaN, the others untouched.
    batch = torch.stack([z_def, bad, z_def])
    value = energy.value(z_ref, batch, check=False)
    assert torch.isinf(value[1]) and torch.isfinite(value[[0, 2]]).all()
    d = energy.derivatives(z_ref, batch, order=2, check=False)
    assert torch.isnan(d.grad_def[1]).all() and torch.isfinite(d.grad_def[[0, 2]]).all()
    assert torch.isnan(d.hessian["def_def"][2][1]).all()
    with pytest.raises(InadmissibleNRICError, match=r"z_def\[1\]: deformed face"):
        energy.value(z_ref, batch)


def test_inadmissible_reference_face_named():
    V, F = shapes.grid(3, 3)
    topo = Topology.from_faces(F)
    V = V.copy()
    z_def = torch.tensor(to_nric(shapes.roll(V, 0.2), topo))
    f = 4
    # Collapse face f onto a line: move its vertex 0 onto the midpoint of the opposite edge.
    a, b, c = F[f]
    V[a] = 0.5 * (V[b] + V[c])
    z_ref = torch.tensor(to_nric(V, topo))
    energy = ShellEnergy(topo)
    with pytest.raises(InadmissibleNRICError, match=rf"z_ref: reference face {f} .*near-zero area"):
        energy.value(z_ref, z_def)
    assert float(energy.value(z_ref, z_def, check=False)) == float("inf")
    assert float(QuadraticEnergy(topo).value(z_ref, z_def, check=False)) == float("inf")
    with pytest.raises(InadmissibleNRICError, match=rf"reference face {f}"):
        QuadraticEnergy(topo, weights_from=z_ref)


def test_degenerate_reference_threshold_follows_the_dtype():
    """A float32 face this thin (area / longest^2 = 8.6e-5: its area is rounding noise of its float32 lengths)
    is refused; the same lengths in float64 are a valid face (the float64 threshold stays 1e-12)."""
    from nric.energies.shell import DEGENERATE_AREA_RATIO, degenerate_area_ratio

    assert degenerate_area_ratio(torch.float64) == DEGENERATE_AREA_RATIO == 1e-12
    assert degenerate_area_ratio(torch.float32) == pytest.approx(1e-12 * 2.0 ** -23 / 2.0 ** -52, rel=1e-12)
    topo = Topology.from_faces(np.array([[0, 1, 2]]))
    # Lengths 1, 0.5 and 0.5 + one float32 ulp (exact in both dtypes): b + c - a is one ulp of 0.5.
    lengths = [1.0, 0.5, float(np.nextafter(np.float32(0.5), np.float32(1.0)))]
    energy = ShellEnergy(topo)
    for dtype in (torch.float32, torch.float64):
        z_ref = torch.tensor(lengths + [0.0, 0.0, 0.0], dtype=dtype)
        area = float(sorted_heron_area(*z_ref[:3])[0])
        assert 1e-12 < area < 1e-4  # above the old threshold, below the float32 one
        if dtype == torch.float32:
            with pytest.raises(InadmissibleNRICError, match=r"reference face 0 .*near-zero area .*\(float32\)"):
                energy.value(z_ref, z_ref)
            assert float(energy.value(z_ref, z_ref, check=False)) == float("inf")
        else:
            assert float(energy.value(z_ref, z_ref)) == 0.0
    V, F = shapes.grid(3, 3)  # an ordinary float32 mesh still passes
    grid = Topology.from_faces(F)
    z = torch.tensor(to_nric(shapes.roll(V, 0.2), grid), dtype=torch.float32)
    assert torch.isfinite(ShellEnergy(grid).value(z, 1.01 * z))


def test_inadmissible_lengths_and_angles_named():
    topo, z_ref, z_def = _mesh_pair("octahedron")
    n = topo.n_edges
    energy = ShellEnergy(topo, bending_weight=0.1)
    bad = z_def.clone()
    bad[3] = -bad[3]
    first = int(np.flatnonzero((topo.face_edges == 3).any(1))[0])
    with pytest.raises(InadmissibleNRICError, match=rf"z_def: face {first} .*positive finite lengths"):
        energy.value(z_ref, bad)
    bad = z_ref.clone()
    bad[n + 5] = float("nan")
    with pytest.raises(InadmissibleNRICError, match=r"z_ref: dihedral angle of interior edge 5"):
        energy.gradient(bad, z_def)
    assert float(energy.value(bad, z_def, check=False)) == float("inf")


def test_invalid_arguments_rejected():
    topo, z_ref, z_def = _mesh_pair("octahedron")
    energy = ShellEnergy(topo)
    with pytest.raises(ValueError, match=r"z_def: expected shape \(\.\.\., 2 \* n_edges = 24\)"):
        energy.value(z_ref, z_def[:-1])
    with pytest.raises(ValueError, match="broadcast"):
        energy.value(torch.stack([z_ref] * 2), torch.stack([z_def] * 3))
    with pytest.raises(ValueError, match="order"):
        energy.derivatives(z_ref, z_def, order=3)
    with pytest.raises(ValueError, match="bending_weight"):
        ShellEnergy(topo, bending_weight=-1.0)
    with pytest.raises(ValueError, match="mu"):
        ShellEnergy(topo, mu=0.0)
    with pytest.raises(ValueError, match="weights_from"):
        QuadraticEnergy(topo, weights_from=z_ref[:-1])
    with pytest.raises(TypeError, match="topo"):
        ShellEnergy(topo.faces)


# --------------------------------------------------------------------------- quadratic energy
def test_quadratic_weights_and_forms():
    Va, F = load_shared("plate/plate121_rolledA.ply")
    Vb, _ = load_shared("plate/plate121_rolledB.ply")
    topo = Topology.from_faces(F)
    za, zb = torch.tensor(to_nric(Va, topo)), torch.tensor(to_nric(Vb, topo))
    n = topo.n_edges
    eta_m, eta_b = 1.5, 0.3
    fixed = QuadraticEnergy(topo, bending_weight=eta_b, membrane_weight=eta_m, weights_from=za)
    omega = fixed.weights()
    # Squared reconstruction weights from positions: 1 / l^2, l^2 / d_e, 0 at boundary edges.
    length = np.linalg.norm(Va[topo.edges[:, 1]] - Va[topo.edges[:, 0]], axis=1)
    area = 0.5 * np.linalg.norm(np.cross(Va[F[:, 1]] - Va[F[:, 0]], Va[F[:, 2]] - Va[F[:, 0]]), axis=1)
    ie = topo.interior_edges
    expected = np.zeros(2 * n)
    expected[:n] = eta_m / length**2
    expected[n + ie] = eta_b * length[ie] ** 2 * 3.0 / area[topo.edge_faces[ie]].sum(1)
    assert _rel(omega, expected) <= 1e-13
    assert float(omega[n + topo.boundary_edges].abs().max()) == 0.0
    d = fixed.derivatives(zb, za, order=2)
    diff = zb - za
    assert float(d.value) == pytest.approx(float((omega * diff**2).sum()), rel=1e-14)
    assert torch.allclose(d.grad_ref, 2 * omega * diff, rtol=1e-14, atol=0)
    assert torch.allclose(d.grad_def, -2 * omega * diff, rtol=1e-14, atol=0)
    H = fixed.hessian(zb, za, "ref_def").toarray()
    assert np.allclose(np.diag(H), -2 * omega.numpy(), rtol=1e-14, atol=0)
    assert np.count_nonzero(H - np.diag(np.diag(H))) == 0
    # Weights from the first argument: the same number at z_ref = za, and the angle part is the bending energy.
    moving = QuadraticEnergy(topo, bending_weight=eta_b, membrane_weight=eta_m)
    assert torch.allclose(moving.weights(za), omega, rtol=1e-15, atol=0)
    assert float(moving.value(za, zb)) == pytest.approx(float(fixed.value(za, zb)), rel=1e-14)
    bend_only = QuadraticEnergy(topo, bending_weight=eta_b, membrane_weight=0.0)
    shell_bend = ShellEnergy(topo, bending_weight=eta_b, membrane_weight=0.0)
    assert float(bend_only.value(za, zb)) == pytest.approx(float(shell_bend.value(za, zb)), rel=1e-14)


def test_quadratic_reference_cache(monkeypatch):
    topo, z_ref, z_def = _mesh_pair("rolled_grid")
    energy = QuadraticEnergy(topo, bending_weight=0.1)
    from nric.energies import quadratic as quadratic_module

    calls = []
    original = quadratic_module.hinge_weight_terms
    monkeypatch.setattr(quadratic_module, "hinge_weight_terms", lambda *a: calls.append(a[-1]) or original(*a))
    d1 = energy.derivatives(z_ref, z_def, order=2)
    d2 = energy.derivatives(z_ref.clone(), _perturbed(z_def, topo, 0.01, 4), order=2)
    assert calls == [2]  # the second call reused the reference terms
    z_moved = z_ref.clone()
    z_moved[0] *= 1.01  # a changed reference is noticed
    d3 = energy.derivatives(z_moved, z_def, order=1)
    assert calls == [2, 1]
    fresh = QuadraticEnergy(topo, bending_weight=0.1)
    for d, (a, b) in ((d2, (z_ref, _perturbed(z_def, topo, 0.01, 4))), (d3, (z_moved, z_def))):
        e = fresh.derivatives(a, b, order=1)
        assert torch.equal(d.grad_ref, e.grad_ref) and torch.equal(d.value, e.value)
    assert torch.isfinite(d1.value)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # raised inside torch.func itself
def test_torch_func_transforms():
    topo, z_ref, z_def = _mesh_pair("octahedron", seed=4)
    for name, energy in _energies(topo, z_ref).items():
        fn = lambda a, b: energy.value(a, b, check=False)  # noqa: E731
        g_ref, g_def = torch.func.grad(fn, argnums=(0, 1))(z_ref, z_def)
        d = energy.derivatives(z_ref, z_def, order=2)
        assert _rel(g_ref, d.grad_ref) <= TOL.autograd and _rel(g_def, d.grad_def) <= TOL.autograd, name
        H = torch.func.hessian(fn, argnums=(0, 1))(z_ref, z_def)
        for block, (i, j) in zip(HESSIAN_BLOCKS, [(0, 0), (0, 1), (1, 1)]):
            assert _rel(_dense(energy, z_ref, z_def, block), H[i][j].numpy()) <= TOL.autograd, (name, block)
        batch = torch.stack([z_def, z_ref])
        assert torch.allclose(torch.func.vmap(lambda b: fn(z_ref, b))(batch), energy.value(z_ref, batch), rtol=1e-14)


def _membrane_density_exact(x, y, mu, lam):
    """The textbook membrane energy of one face in 60-digit arithmetic (reference for rounding tests)."""
    import mpmath

    with mpmath.workdps(60):
        a, b, c = (mpmath.mpf(float(v)) for v in x)
        at, bt, ct = (mpmath.mpf(float(v)) for v in y)

        def area(p, q, r):
            return mpmath.sqrt((p + q + r) * (-p + q + r) * (p - q + r) * (p + q - r)) / 4

        A, At = area(a, b, c), area(at, bt, ct)
        trace = (a * a * bt * bt + at * at * b * b - (a * a + b * b - c * c) * (at * at + bt * bt - ct * ct) / 2) / (
            4 * A * A)
        det = At * At / (A * A)
        mu, lam = mpmath.mpf(mu), mpmath.mpf(lam)
        return float(A * (mu * trace / 2 + lam * det / 4 - (mu / 2 + lam / 4) * mpmath.log(det) - mu - lam / 4))


@pytest.mark.parametrize("strain", [1e-1, 1e-4, 1e-7, 1e-10])
def test_membrane_energy_keeps_relative_accuracy_at_small_strain(strain):
    # Consecutive shapes of a fine path differ by tiny strains; line searches compare such energies, so the
    # value must be accurate relative to itself, not to the O(1) terms of the textbook formula.
    from nric.energies import membrane_face_terms

    rng = np.random.default_rng(7)
    x = torch.from_numpy(rng.uniform(0.9, 1.3, (3, 50)) * np.array([[1.0], [0.95], [1.3]]))
    y = x * (1 + strain * torch.from_numpy(rng.standard_normal((3, 50))))
    mu, lam = 1.0, 0.7
    value = membrane_face_terms(x.unbind(0), y.unbind(0), triangle_area(*x), triangle_area(*y), mu, lam).value
    exact = np.array([_membrane_density_exact(x[:, f], y[:, f], mu, lam) for f in range(50)])
    assert np.all(exact > 0)
    np.testing.assert_allclose(value.numpy(), exact, rtol=1e-12, atol=0)
