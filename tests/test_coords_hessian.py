"""Second derivatives of the NRIC map: per-element closed forms and the sparse contraction."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from conftest import TOL, procedural_meshes
from nric import shapes
from nric.coords import nric_jacobian, nric_map
from nric.coords_hessian import (
    StencilPattern,
    dihedral_hessians,
    hessian_pattern,
    hinge_stencils,
    length_hessians,
    nric_hessian_contraction,
    nric_hessian_contraction_values,
)
from nric.topology import Topology

MESHES = procedural_meshes()


def _mesh(name):
    V, F = MESHES[name]
    return torch.tensor(np.asarray(V, float)), Topology.from_faces(F)


def _plain_dihedral(P):
    """The atan2 dihedral of hinges ``P`` ``(..., 4, 3)`` = ``(x_i, x_j, x_k, x_l)`` in plain torch ops."""
    xi, xj, xk, xl = P.unbind(-2)
    d = xj - xi
    Nk = torch.linalg.cross(d, xk - xi)
    Nl = torch.linalg.cross(xl - xj, d)
    s = (torch.linalg.cross(Nk, Nl) * d).sum(-1) / torch.linalg.vector_norm(d, dim=-1)
    return torch.atan2(s, (Nk * Nl).sum(-1))


def _plain_length(P):
    return torch.linalg.vector_norm(P[..., 1, :] - P[..., 0, :], dim=-1)


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def _fd_hessian_of(func, P, h=1e-5):
    """Central differences of the autograd gradient of ``func`` (per element) at ``P`` ``(n, s, 3)``."""

    def grad(Q):
        Q = Q.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(func(Q).sum(), Q)
        return g.reshape(len(Q), -1)

    n, s, _ = P.shape
    cols = []
    for a in range(s):
        for c in range(3):
            step = torch.zeros_like(P)
            step[:, a, c] = h
            cols.append((grad(P + step) - grad(P - step)) / (2 * h))
    return torch.stack(cols, dim=-1)  # (n, 3 s, 3 s), column = perturbed coordinate


@pytest.mark.parametrize("name", ["tetrahedron", "icosphere2", "rolled_grid", "torus"])
def test_dihedral_hessians_match_autograd_and_fd(name):
    V, topo = _mesh(name)
    H = dihedral_hessians(V, topo)
    P = V[torch.tensor(hinge_stencils(topo))]
    # The plain forward is our dihedral convention.
    assert _rel(_plain_dihedral(P), nric_map(V, topo)[topo.n_edges + topo.interior_edges]) < TOL.autograd
    H_auto = torch.func.vmap(torch.func.hessian(lambda x: _plain_dihedral(x.reshape(4, 3))))(P.reshape(-1, 12))
    assert H.shape == (len(topo.interior_edges), 12, 12)
    assert _rel(H, H_auto) < TOL.autograd
    assert _rel(H, _fd_hessian_of(_plain_dihedral, P)) < TOL.fd_rel
    assert torch.equal(H, H.transpose(-1, -2))


@pytest.mark.parametrize("name", ["tetrahedron", "rolled_grid", "cylinder"])
def test_length_hessians_match_autograd_and_fd(name):
    V, topo = _mesh(name)
    H = length_hessians(V, topo)
    P = V[torch.tensor(np.array(topo.edges))]
    H_auto = torch.func.vmap(torch.func.hessian(lambda x: _plain_length(x.reshape(2, 3))))(P.reshape(-1, 6))
    assert H.shape == (topo.n_edges, 6, 6)
    assert _rel(H, H_auto) < TOL.autograd
    assert _rel(H, _fd_hessian_of(_plain_length, P)) < TOL.fd_rel


def test_length_hessian_mixed_block_sign():
    """The (i, j) block is -(I - e e^T) / l (NRIC.md section 1: GOAST's unused class has it positive)."""
    V = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    topo = Topology.from_faces([[0, 1, 2]])
    e = int(np.flatnonzero((topo.edges == [0, 1]).all(1))[0])
    H = length_hessians(V, topo)[e]
    projector = torch.diag(torch.tensor([0.0, 1.0, 1.0], dtype=torch.float64)) / 2.0
    assert torch.allclose(H[:3, 3:], -projector, atol=1e-15)
    assert torch.allclose(H[:3, :3], projector, atol=1e-15)


def test_element_hessians_batched_and_dtype():
    V, topo = _mesh("icosphere2")
    Vb = torch.stack([V, 1.3 * V + 0.1])
    Hb = dihedral_hessians(Vb, topo)
    assert Hb.shape[:2] == (2, len(topo.interior_edges))
    assert torch.allclose(Hb[1], dihedral_hessians(1.3 * V + 0.1, topo), rtol=0, atol=1e-12)
    H32 = dihedral_hessians(V.float(), topo)
    assert H32.dtype == torch.float32
    assert _rel(H32.double(), dihedral_hessians(V, topo)) < 1e-3
    assert length_hessians(V.float(), topo).dtype == torch.float32


def test_element_hessians_are_differentiable():
    V, topo = _mesh("tetrahedron")
    V = V.clone().requires_grad_(True)
    torch.autograd.gradcheck(lambda X: dihedral_hessians(X, topo), (V,))
    torch.autograd.gradcheck(lambda X: length_hessians(X, topo), (V,))


def _dense_autograd_contraction(V, topo, w):
    f = lambda X: (nric_map(X.reshape(-1, 3), topo) * w).sum()  # noqa: E731
    return torch.autograd.functional.hessian(f, V.reshape(-1)).numpy()


@pytest.mark.parametrize("name", sorted(MESHES))
def test_contraction_matches_autograd(name):
    V, topo = _mesh(name)
    rng = np.random.default_rng(3)
    w = torch.tensor(rng.standard_normal(2 * topo.n_edges))
    H = nric_hessian_contraction(V, topo, w)
    assert isinstance(H, sp.csr_matrix) and H.shape == (3 * topo.n_vertices,) * 2
    assert H.has_sorted_indices
    dense = H.toarray()
    reference = _dense_autograd_contraction(V, topo, w)
    assert _rel(dense, reference) < TOL.autograd
    assert np.array_equal(dense, dense.T)
    # Every nonzero of the true Hessian lies inside the pattern.
    outside = np.ones_like(dense, bool)
    pat = hessian_pattern(topo)
    outside[pat.rows, pat.cols] = False
    assert np.abs(reference[outside]).max(initial=0.0) == 0.0


def test_contraction_matches_fd_of_sparse_jacobian():
    V, topo = _mesh("rolled_grid")
    rng = np.random.default_rng(4)
    w = rng.standard_normal(2 * topo.n_edges)
    H = nric_hessian_contraction(V.numpy(), topo, w).toarray()
    X0 = V.numpy()
    h = 1e-6
    fd = np.empty_like(H)
    for col in range(X0.size):  # 3 n_vertices = 126 evaluations of the sparse Jacobian
        step = np.zeros(X0.size)
        step[col] = h
        plus = nric_jacobian((X0.reshape(-1) + step).reshape(-1, 3), topo).T @ w
        minus = nric_jacobian((X0.reshape(-1) - step).reshape(-1, 3), topo).T @ w
        fd[:, col] = (plus - minus) / (2 * h)
    assert _rel(H, fd) < TOL.fd_rel


def test_contraction_ignores_boundary_angles_and_batches():
    V, topo = _mesh("rolled_grid")
    rng = np.random.default_rng(5)
    w = torch.tensor(rng.standard_normal((3, 2 * topo.n_edges)))
    base = nric_hessian_contraction_values(V, topo, w[0])
    w_noisy = w[0].clone()
    w_noisy[topo.n_edges + topo.boundary_edges] = 1e6
    assert torch.equal(nric_hessian_contraction_values(V, topo, w_noisy), base)
    Vb = V + 0.01 * torch.tensor(rng.standard_normal((3,) + tuple(V.shape)))
    batched = nric_hessian_contraction_values(Vb, topo, w)
    assert batched.shape == (3, hessian_pattern(topo).nnz)
    for b in range(3):
        assert torch.allclose(batched[b], nric_hessian_contraction_values(Vb[b], topo, w[b]), rtol=0, atol=1e-13)
    # One weight vector broadcast over a batch of shapes.
    assert torch.allclose(nric_hessian_contraction_values(Vb, topo, w[0])[2],
                          nric_hessian_contraction_values(Vb[2], topo, w[0]), rtol=0, atol=1e-13)


def test_contraction_values_are_differentiable():
    V, topo = _mesh("tetrahedron")
    V = V.clone().requires_grad_(True)
    w = torch.linspace(-1.0, 1.0, 2 * topo.n_edges, dtype=torch.float64, requires_grad=True)
    torch.autograd.gradcheck(lambda X, u: nric_hessian_contraction_values(X, topo, u), (V, w))


def test_contraction_rigid_motion_covariance():
    V, topo = _mesh("torus")
    rng = np.random.default_rng(6)
    w = torch.tensor(rng.standard_normal(2 * topo.n_edges))
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    Q *= np.sign(np.linalg.det(Q))
    moved = V @ torch.tensor(Q).T + torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)
    R = sp.kron(sp.eye(topo.n_vertices), Q)
    H = nric_hessian_contraction(V, topo, w)
    H_moved = nric_hessian_contraction(moved, topo, w)
    assert _rel((R @ H @ R.T).toarray(), H_moved.toarray()) < 1e-12


def test_float32_stays_float32():
    V, topo = _mesh("octahedron")
    w = torch.ones(2 * topo.n_edges, dtype=torch.float32)
    vals = nric_hessian_contraction_values(V.float(), topo, w)
    assert vals.dtype == torch.float32
    ref = nric_hessian_contraction_values(V, topo, w.double())
    assert _rel(vals.double(), ref) < 1e-5


def test_stencil_pattern_layout():
    V, F = shapes.octahedron()
    topo = Topology.from_faces(F)
    pat = StencilPattern.from_stencils(topo.n_vertices, [topo.faces])
    key = pat.rows * pat.shape[1] + pat.cols
    assert np.all(np.diff(key) > 0), "entries must be in strict CSR order"
    idx = pat.scatter_index(topo.faces[:2])
    assert idx.shape == (2, 81)
    expected_rows = 3 * np.repeat(topo.faces[0], 3) + np.tile(np.arange(3), 3)
    assert np.array_equal(pat.rows[idx[0].reshape(9, 9)[:, 0]], expected_rows)
    M = pat.to_scipy(np.arange(pat.nnz, dtype=float))
    assert M.nnz == pat.nnz and M.shape == pat.shape


def test_errors_name_the_argument():
    V, topo = _mesh("octahedron")
    with pytest.raises(ValueError, match="w: expected"):
        nric_hessian_contraction_values(V, topo, torch.ones(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="V: expected shape"):
        dihedral_hessians(V[:-1], topo)
    with pytest.raises(ValueError, match="single mesh"):
        nric_hessian_contraction(torch.stack([V, V]), topo, np.ones(2 * topo.n_edges))
    with pytest.raises(ValueError, match=r"w: expected shape"):
        nric_hessian_contraction(V, topo, np.ones((2, 2 * topo.n_edges)))
    pat = StencilPattern.from_stencils(topo.n_vertices, [topo.edges])
    with pytest.raises(ValueError, match="not in the pattern"):
        pat.scatter_index([[0, 1]])  # opposite vertices of the octahedron share no edge
    with pytest.raises(ValueError, match="values: expected shape"):
        pat.to_scipy(np.zeros(3))
