"""The shell energy in vertex positions: the same energy as in NRIC, with chain-rule derivatives."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import SHARED_PAIRS, TOL, load_shared, procedural_meshes
from reference_energy import shell_energy_from_positions
from nric import shapes
from nric.coords import nric_jacobian, to_nric
from nric.coords_hessian import hessian_pattern, nric_hessian_contraction
from nric.energies import HESSIAN_BLOCKS, QuadraticEnergy
from nric.energies.nodal import (
    NodalEnergy,
    NodalShellEnergy,
    _assign,
    _face_elements,
    _hinge_elements,
    nodal_shell_energy,
)
from nric.errors import InadmissibleNRICError
from nric.topology import Topology

MESHES = procedural_meshes()
# Two implementations of the same sum over faces and hinges, each accurate to a few ulps per term: measured
# agreement on the shared pairs is at most 5e-16 relative (the margin is for other BLAS and rounding).
ENERGY_AGREEMENT = 1e-12


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def _pair(name, seed=0, noise=0.01):
    """A (noisy) mesh and a smooth, slightly noisy deformation of it, as float64 tensors."""
    V, F = MESHES[name]
    rng = np.random.default_rng(seed)
    V = np.asarray(V, float) + noise * rng.standard_normal(np.shape(V))
    axis = int(np.argmax(V.max(0) - V.min(0)))
    W = shapes.twist(V, 0.6, axis=axis) * 1.05 + 0.01 * rng.standard_normal(V.shape)
    return torch.tensor(V), torch.tensor(W), Topology.from_faces(F)


def _chain_rule_reference(energy, V_ref, V_def, block):
    """``J^T H_z J (+ sum_e dW/dz_e Hess z_e)`` assembled with scipy from the NRIC energy and the sparse Jacobian."""
    topo = energy.topo
    z_ref = torch.tensor(to_nric(V_ref.numpy(), topo))
    z_def = torch.tensor(to_nric(V_def.numpy(), topo))
    H_z = energy.hessian(z_ref, z_def, block)
    grad_ref, grad_def = energy.gradient(z_ref, z_def)
    J_ref, J_def = nric_jacobian(V_ref, topo), nric_jacobian(V_def, topo)
    if block == "ref_ref":
        return J_ref.T @ H_z @ J_ref + nric_hessian_contraction(V_ref, topo, grad_ref)
    if block == "def_def":
        return J_def.T @ H_z @ J_def + nric_hessian_contraction(V_def, topo, grad_def)
    return J_ref.T @ H_z @ J_def


def _sparse_rel(A, B):
    """``max |A - B| / max |B|`` for sparse matrices."""
    return float(abs(A - B).max() / abs(B).max())


# --------------------------------------------------------------------------- the same energy as in NRIC
@pytest.mark.parametrize("folder, file_a, file_b", SHARED_PAIRS)
def test_shared_pairs_equal_nric_energy_and_chain_rule_gradients(folder, file_a, file_b):
    V_a, F = load_shared(f"{folder}/{file_a}")
    V_b, F_b = load_shared(f"{folder}/{file_b}")
    topo = Topology.from_faces(F, len(V_a))
    # Faces may start at another corner in the second file (double_square); the NRIC layout is the same.
    assert np.array_equal(Topology.from_faces(F_b, len(V_b)).edges, topo.edges)
    for x, y in ((V_a, V_b), (V_b, V_a)):
        nodal = nodal_shell_energy(x, y, topo, bending_weight=1e-3)
        # Gram matrices and normals in numpy, not the library's NRIC path that the nodal energy wraps.
        independent = shell_energy_from_positions(x, y, F, 1e-3)
        assert isinstance(nodal, float)
        assert abs(nodal - independent) <= ENERGY_AGREEMENT * abs(independent)
        energy = NodalShellEnergy(topo, bending_weight=1e-3)
        d = energy.derivatives(torch.tensor(x), torch.tensor(y))
        g_ref, g_def = energy.energy.gradient(torch.tensor(to_nric(x, topo)), torch.tensor(to_nric(y, topo)))
        chain_ref = nric_jacobian(x, topo).T @ g_ref.numpy()
        chain_def = nric_jacobian(y, topo).T @ g_def.numpy()
        assert d.grad_ref.shape == d.grad_def.shape == (topo.n_vertices, 3)
        assert _rel(d.grad_ref.numpy().reshape(-1), chain_ref) < 1e-9
        assert _rel(d.grad_def.numpy().reshape(-1), chain_def) < 1e-9


@pytest.mark.parametrize("folder, file_a, file_b", [SHARED_PAIRS[k] for k in (0, 2, 3, 5)])
def test_shared_pairs_hessians_equal_scipy_chain_rule(folder, file_a, file_b):
    V_a, F = load_shared(f"{folder}/{file_a}")
    V_b, _ = load_shared(f"{folder}/{file_b}")
    topo = Topology.from_faces(F, len(V_a))
    energy = NodalShellEnergy(topo)
    V_ref, V_def = torch.tensor(V_a), torch.tensor(V_b)
    d = energy.derivatives(V_ref, V_def, order=2)
    for block in HESSIAN_BLOCKS:
        H = energy.assemble_hessian(block, d.hessian[block][2])
        assert _sparse_rel(H, _chain_rule_reference(energy.energy, V_ref, V_def, block)) < TOL.autograd
        if block != "ref_def":
            assert (H != H.T).nnz == 0


@pytest.mark.parametrize("name", sorted(MESHES))
def test_hessians_equal_scipy_chain_rule(name):
    V_ref, V_def, topo = _pair(name)
    energy = NodalShellEnergy(topo, bending_weight=0.1)
    for block in HESSIAN_BLOCKS:
        H = energy.hessian(V_ref, V_def, block)
        assert _sparse_rel(H, _chain_rule_reference(energy.energy, V_ref, V_def, block)) < TOL.autograd


# --------------------------------------------------------------------------- finite differences
def _perturbations(V, h):
    """``(2 * 3 n, n, 3)``: ``V`` plus and minus ``h`` along every coordinate (vertex-major order)."""
    n = V.shape[0]
    steps = h * torch.eye(3 * n, dtype=V.dtype).reshape(3 * n, n, 3)
    return torch.cat([V + steps, V - steps])


@pytest.mark.parametrize("name, noise", [("tetrahedron", 0.0), ("tetrahedron", 0.01), ("octahedron", 0.01),
                                         ("rolled_grid", 0.01), ("cylinder", 0.01)])
def test_gradient_and_hessian_match_finite_differences(name, noise):
    V_ref, V_def, topo = _pair(name, seed=1, noise=noise)
    energy = NodalShellEnergy(topo, bending_weight=0.1)
    d = energy.derivatives(V_ref, V_def, order=2)
    m = 3 * topo.n_vertices
    h = 1e-6
    for which, V in (("ref", V_ref), ("def", V_def)):
        P = _perturbations(V, h)
        args = (P, V_def) if which == "ref" else (V_ref, P)
        values = energy.value(*args)
        fd_grad = (values[:m] - values[m:]) / (2 * h)
        grad = (d.grad_ref if which == "ref" else d.grad_def).reshape(-1)
        assert _rel(grad, fd_grad) < TOL.fd_rel
        # Columns of the Hessian blocks: central differences of the closed-form gradients.
        g = energy.derivatives(*args, order=1)
        fd_rows = {
            "ref": ((g.grad_ref[:m] - g.grad_ref[m:]) / (2 * h)).reshape(m, m),
            "def": ((g.grad_def[:m] - g.grad_def[m:]) / (2 * h)).reshape(m, m),
        }
        if which == "ref":
            expected = {"ref_ref": fd_rows["ref"], "ref_def": fd_rows["def"]}
        else:
            expected = {"def_def": fd_rows["def"], "ref_def": fd_rows["ref"].T}
        for block, fd in expected.items():
            H = energy.assemble_hessian(block, d.hessian[block][2]).toarray()
            assert _rel(H, fd.numpy()) < TOL.fd_rel, block


def test_single_triangle_uses_face_elements():
    """A mesh without hinges: the membrane Hessian goes through the face elements."""
    V = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.1, 0.0], [0.2, 0.9, 0.1]], dtype=torch.float64)
    W = torch.tensor([[0.0, 0.1, 0.0], [1.3, 0.0, 0.2], [0.1, 1.0, -0.1]], dtype=torch.float64)
    topo = Topology.from_faces([[0, 1, 2]])
    energy = NodalShellEnergy(topo)
    d = energy.derivatives(V, W, order=2)
    for block in HESSIAN_BLOCKS:
        H = energy.assemble_hessian(block, d.hessian[block][2])
        assert _sparse_rel(H, _chain_rule_reference(energy.energy, V, W, block)) < TOL.autograd
    H_auto = torch.autograd.functional.hessian(lambda y: energy.value(V, y.reshape(3, 3)), W.reshape(-1))
    assert _rel(energy.hessian(V, W).toarray(), H_auto.numpy()) < TOL.autograd


def test_generic_nodal_energy_of_the_quadratic_energy():
    V_ref, V_def, topo = _pair("torus", seed=2)
    energy = NodalEnergy(QuadraticEnergy(topo, bending_weight=0.5))
    d = energy.derivatives(V_ref, V_def, order=2)
    assert torch.allclose(d.value, energy.energy.value(to_nric(V_ref, topo), to_nric(V_def, topo)), rtol=1e-14)
    for block in HESSIAN_BLOCKS:
        H = energy.assemble_hessian(block, d.hessian[block][2])
        assert _sparse_rel(H, _chain_rule_reference(energy.energy, V_ref, V_def, block)) < TOL.autograd


# --------------------------------------------------------------------------- properties
def _rigid(V, seed):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    Q *= np.sign(np.linalg.det(Q))
    return V @ torch.tensor(Q).T + torch.tensor(rng.standard_normal(3)), torch.tensor(Q)


@pytest.mark.parametrize("name", ["icosphere2", "rolled_grid", "two_components"])
def test_zero_energy_and_gradient_at_identity(name):
    V_ref, V_def, topo = _pair(name)
    energy = NodalShellEnergy(topo)
    scale = float(energy.derivatives(V_ref, V_def).grad_def.abs().max())
    d = energy.derivatives(V_ref, V_ref)
    assert abs(float(d.value)) < 1e-12 * float(energy.value(V_ref, V_def))
    assert float(d.grad_ref.abs().max()) < 1e-10 * scale
    assert float(d.grad_def.abs().max()) < 1e-10 * scale


@pytest.mark.parametrize("name", ["icosphere2", "cylinder", "torus"])
def test_rigid_motion_invariance_in_either_argument(name):
    V_ref, V_def, topo = _pair(name)
    energy = NodalShellEnergy(topo, bending_weight=0.1)
    d = energy.derivatives(V_ref, V_def)
    moved_ref, Q_ref = _rigid(V_ref, 11)
    moved_def, Q_def = _rigid(V_def, 12)
    for args in ((moved_ref, V_def), (V_ref, moved_def), (moved_ref, moved_def)):
        assert abs(float(energy.value(*args)) - float(d.value)) < 1e-12 * float(d.value)
    m = energy.derivatives(moved_ref, moved_def)
    scale = float(d.grad_def.abs().max())
    assert float((m.grad_ref - d.grad_ref @ Q_ref.T).abs().max()) < 1e-11 * scale
    assert float((m.grad_def - d.grad_def @ Q_def.T).abs().max()) < 1e-11 * scale


def test_batched_and_broadcast_derivatives_equal_single_pairs():
    V_ref, V_def, topo = _pair("rolled_grid")
    energy = NodalShellEnergy(topo, bending_weight=0.1)
    defs = torch.stack([V_def, V_def * 0.9, V_def + 0.05 * torch.sin(V_def)])
    d = energy.derivatives(V_ref, defs, order=2)  # (n, 3) against (3, n, 3): broadcast
    assert d.value.shape == (3,) and d.grad_ref.shape == (3, topo.n_vertices, 3)
    for b in range(3):
        s = energy.derivatives(V_ref, defs[b], order=2)
        assert torch.allclose(d.value[b], s.value, rtol=1e-14, atol=0)
        assert torch.allclose(d.grad_ref[b], s.grad_ref, rtol=0, atol=1e-13)
        assert torch.allclose(d.grad_def[b], s.grad_def, rtol=0, atol=1e-13)
        for block in HESSIAN_BLOCKS:
            assert torch.allclose(d.hessian[block][2][b], s.hessian[block][2], rtol=0, atol=1e-12)
    rows, cols, _ = d.hessian["def_def"]
    pat = hessian_pattern(topo)
    assert rows is pat.rows and cols is pat.cols
    assert energy.hessian_pattern("ref_def")[0] is pat.rows


def test_value_is_twice_differentiable():
    V_ref, V_def, topo = _pair("tetrahedron")
    energy = NodalShellEnergy(topo, bending_weight=0.3)
    args = (V_ref.clone().requires_grad_(True), V_def.clone().requires_grad_(True))
    torch.autograd.gradcheck(energy.value, args)
    torch.autograd.gradgradcheck(energy.value, args)


def test_autograd_gradient_matches_closed_form():
    V_ref, V_def, topo = _pair("icosphere2")
    energy = NodalShellEnergy(topo, bending_weight=0.1)
    Vr = V_ref.clone().requires_grad_(True)
    Vd = V_def.clone().requires_grad_(True)
    g_ref, g_def = torch.autograd.grad(energy.value(Vr, Vd), (Vr, Vd))
    d = energy.derivatives(V_ref, V_def)
    assert _rel(g_ref, d.grad_ref) < TOL.autograd
    assert _rel(g_def, d.grad_def) < TOL.autograd


def test_float32_stays_float32():
    V_ref, V_def, topo = _pair("octahedron")
    energy = NodalShellEnergy(topo)
    d = energy.derivatives(V_ref.float(), V_def.float(), order=2)
    assert d.value.dtype == d.grad_ref.dtype == d.hessian["def_def"][2].dtype == torch.float32
    d64 = energy.derivatives(V_ref, V_def, order=2)
    assert _rel(d.grad_def.double(), d64.grad_def) < 1e-4
    assert _rel(d.hessian["def_def"][2].double(), d64.hessian["def_def"][2]) < 1e-4


# --------------------------------------------------------------------------- bad input
def test_degenerate_input():
    V_ref, V_def, topo = _pair("octahedron")
    flat = V_def.clone()
    flat[4] = flat[0]  # a pole onto an equator vertex: an edge of length zero
    energy = NodalShellEnergy(topo)
    with pytest.raises(InadmissibleNRICError, match="V_ref, V_def"):
        energy.value(V_ref, flat)
    value = energy.value(torch.stack([V_def, flat]), V_ref, check=False)
    assert torch.isfinite(value[0]) and value[1] == float("inf")
    d = energy.derivatives(V_ref, torch.stack([V_def, flat]), order=2, check=False)
    assert torch.isfinite(d.grad_def[0]).all() and torch.isnan(d.grad_def[1]).all()
    assert torch.isnan(d.hessian["def_def"][2][1]).all()


def test_errors_name_the_argument():
    V_ref, V_def, topo = _pair("octahedron")
    energy = NodalShellEnergy(topo)
    with pytest.raises(ValueError, match=r"V_ref: expected shape \(\.\.\., n_vertices = 6, 3\)"):
        energy.value(V_ref[:-1], V_def)
    with pytest.raises(ValueError, match="V_def: expected shape"):
        energy.derivatives(V_ref, V_def[:, :2])
    with pytest.raises(ValueError, match="batch shapes must broadcast"):
        energy.value(torch.stack([V_ref] * 2), torch.stack([V_def] * 3))
    with pytest.raises(ValueError, match="order: expected 1 or 2"):
        energy.derivatives(V_ref, V_def, order=3)
    with pytest.raises(ValueError, match="blocks: expected"):
        energy.derivatives(V_ref, V_def, order=2, blocks=("def_ref",))
    with pytest.raises(ValueError, match="block: expected"):
        energy.hessian(V_ref, V_def, block="dd")
    with pytest.raises(ValueError, match="single pair"):
        energy.hessian(torch.stack([V_ref] * 2), V_def)
    with pytest.raises(TypeError, match="V_ref: expected a float"):
        energy.value(np.array([["a", "b", "c"]] * 6), V_def)
    with pytest.raises(TypeError, match="energy: expected an NRIC energy"):
        NodalEnergy(topo)


def test_non_local_energy_coupling_is_refused():
    _, _, topo = _pair("icosphere2")
    groups = (_hinge_elements(topo), _face_elements(topo))
    far = int(np.flatnonzero(~np.isin(topo.edges, topo.edges[0]).any(1))[-1])
    with pytest.raises(ValueError, match=r"entry \(0, \d+\) couples NRIC entries"):
        _assign(np.array([0]), np.array([far]), groups, topo)
