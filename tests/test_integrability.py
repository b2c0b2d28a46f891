"""Quaternion integrability: zero on real meshes, the ring assignment, closed-form Jacobian and Hessian
contraction against finite differences and autograd, batching, dtypes, admissibility errors."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest
import torch

from conftest import SHARED_DATA, TOL, load_shared, procedural_meshes, shared_mesh_paths
from nric import shapes
from nric.coords import to_nric
from nric.errors import InadmissibleNRICError
from nric.integrability import Integrability, check_admissible, integrability, triangle_inequality_margins
from nric.quaternion import qmul, qx, qz
from nric.topology import Topology
from nric.triangle import cos_angle


# --------------------------------------------------------------------------- helpers
def rel_err(x, ref) -> float:
    x, ref = np.asarray(x), np.asarray(ref)
    return float(np.abs(x - ref).max() / max(np.abs(ref).max(), 1e-300))


def reference_G(z, F, edges, theta_edge="in", theta_sign=1.0):
    """Independent G: rings walked from the faces, ``acos`` corner angles, ``nric.quaternion`` products.

    ``theta_edge`` picks which ring edge of face ``t_k`` gives entry ``k`` its angle: ``"in"`` (``e_k``,
    shared with ``t_{k-1}``) or ``"out"`` (``e_{k+1}``).
    """
    n_edges = len(edges)
    edge_id = {(int(i), int(j)): e for e, (i, j) in enumerate(edges)}
    eid = lambda u, v: edge_id[(min(u, v), max(u, v))]  # noqa: E731
    count = np.zeros(n_edges, int)
    corners = defaultdict(list)  # v -> [(face, x, y)] with (v, x, y) counter-clockwise
    for f, tri in enumerate(F.tolist()):
        for m in range(3):
            v, x, y = tri[m], tri[(m + 1) % 3], tri[(m + 2) % 3]
            corners[v].append((f, x, y))
            count[eid(x, y)] += 1
    lengths, dihedrals = z[:n_edges], z[n_edges:]
    out = []
    for v in sorted(corners):
        if any(count[eid(v, x)] != 2 for _, x, _ in corners[v]):
            continue  # boundary vertex
        by_first = {x: (f, x, y) for f, x, y in corners[v]}
        _, x, y = min(corners[v])  # start at the lowest face, like Topology.one_rings
        P = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=z.dtype)
        for _ in range(len(corners[v])):
            a, b, c = lengths[eid(v, x)], lengths[eid(v, y)], lengths[eid(x, y)]
            theta = dihedrals[eid(v, x) if theta_edge == "in" else eid(v, y)]
            q = qmul(qx(theta_sign * theta), qz(torch.acos(cos_angle(a, b, c))))
            P = qmul(P, q)
            _, x, y = by_first[y]  # the next face counter-clockwise shares (v, y)
        out.append(P[1:])
    return torch.cat(out) if out else z.new_zeros(0)


def mesh_and_z(name, noise=0.0, seed=0):
    """Topology and a (perturbed, non-integrable if noise > 0) float64 NRIC tensor of a procedural mesh."""
    V, F = procedural_meshes()[name]
    topo = Topology.from_faces(F)
    z = torch.tensor(to_nric(V, topo))
    if noise:
        g = torch.Generator().manual_seed(seed)
        z = perturb(z, topo, noise, g)
    return topo, z


def perturb(z, topo, noise, generator):
    """Lengths scaled by ``1 + noise * N(0, 1)``, interior angles shifted by ``noise * N(0, 1)``."""
    r = noise * torch.randn(z.shape, generator=generator, dtype=z.dtype)
    E = topo.n_edges
    interior = torch.from_numpy(~topo.is_boundary_edge)
    return torch.cat([z[:E] * (1 + r[:E]), z[E:] + torch.where(interior, r[E:], 0.0)])


def small_meshes():
    """Small closed and open meshes for gradcheck: octahedron, a small rolled grid, icosphere(1)."""
    V_oct, F_oct = shapes.octahedron()
    V_grid, F_grid = shapes.grid(3, 3)
    V_ico, F_ico = shapes.icosphere(1)
    return {
        "octahedron": (V_oct, F_oct),
        "grid3x3": (shapes.roll(V_grid, 0.2), F_grid),
        "icosphere1": (V_ico, F_ico),
    }


@pytest.fixture(params=sorted(small_meshes()))
def small(request):
    V, F = small_meshes()[request.param]
    topo = Topology.from_faces(F)
    g = torch.Generator().manual_seed(3)
    return topo, perturb(torch.tensor(to_nric(V, topo)), topo, 0.02, g)


def dense_jacobian(integ, z):
    return integ.jacobian(z).toarray()


# --------------------------------------------------------------------------- G(to_nric(V)) = 0
SHARED = [str(p.relative_to(SHARED_DATA)) for p in shared_mesh_paths()]


@pytest.mark.parametrize("relpath", SHARED)
def test_zero_on_shared_meshes(relpath):
    V, F = load_shared(relpath)
    topo = Topology.from_faces(F)
    G = integrability(to_nric(V, topo), topo)
    assert G.shape == (3 * topo.n_interior_vertices,)
    assert np.abs(G).max(initial=0.0) <= TOL.integrability


def test_zero_on_procedural_meshes(procedural_mesh):
    name, V, F = procedural_mesh
    topo = Topology.from_faces(F)
    G = integrability(to_nric(V, topo), topo)
    assert topo.n_interior_vertices > 0
    assert np.abs(G).max() <= TOL.integrability


def test_nonzero_for_non_integrable_z():
    topo, z = mesh_and_z("icosphere2")
    assert integrability(z, topo).abs().max() <= TOL.integrability
    e = int(topo.interior_edges[17])
    bent = z.clone()
    bent[topo.n_edges + e] += 0.1
    G = integrability(bent, topo).reshape(-1, 3).norm(dim=-1)
    touched = np.isin(topo.interior_vertices, topo.edges[e])
    assert G[torch.from_numpy(touched)].min() > 1e-2  # both ends of the edge see the change
    assert G[torch.from_numpy(~touched)].max() <= TOL.integrability
    stretched = z.clone()
    stretched[e] *= 1.05
    assert integrability(stretched, topo).abs().max() > 1e-3


def test_matches_independent_reference():
    for name in ("octahedron", "rolled_grid", "cylinder"):
        topo, z = mesh_and_z(name, noise=0.03, seed=1)
        ref = reference_G(z, topo.faces, topo.edges)
        assert rel_err(integrability(z, topo), ref) <= 1e-12


def test_ring_assignment():
    """The angle belongs to e_k (not e_{k+1}); its sign is invisible to the zero set (see module docstring)."""
    V, F = procedural_meshes()["icosphere2"]
    topo = Topology.from_faces(F)
    z = torch.tensor(to_nric(V, topo))
    assert reference_G(z, F, topo.edges, "in").abs().max() <= TOL.integrability
    assert reference_G(z, F, topo.edges, "out").abs().max() > 1e-2
    assert reference_G(z, F, topo.edges, "in", -1.0).abs().max() <= TOL.integrability
    # G(-theta) = (-G_x, -G_y, G_z) exactly, also off the zero set.
    _, zp = mesh_and_z("icosphere2", noise=0.05)
    flipped = zp.clone()
    flipped[topo.n_edges:] *= -1
    G, G_flip = integrability(zp, topo).reshape(-1, 3), integrability(flipped, topo).reshape(-1, 3)
    sign = torch.tensor([-1.0, -1.0, 1.0], dtype=G.dtype)
    assert rel_err(G_flip, sign * G) <= 1e-13
    # The b side of entry k is e_{k+1}, the a side of entry k + 1 (cyclically).
    rings = topo.one_rings
    integ = Integrability(topo)
    nxt = np.where(rings.mask, np.roll(rings.edges, -1, axis=1), -1)
    last = rings.valence - 1
    nxt[np.arange(len(last)), last] = rings.edges[:, 0]
    assert sum(g.n for g in integ.groups) == len(rings.vertices) and len(integ.groups) > 1
    for g in integ.groups:  # each valence group holds its vertices' full rings, unpadded
        assert np.all(rings.valence[g.members] == g.W)
        assert np.array_equal(g.edge_out.T, nxt[g.members, : g.W])
        assert np.array_equal(g.edge_in.T, rings.edges[g.members, : g.W])


# --------------------------------------------------------------------------- derivatives
def test_jacobian_vs_finite_differences_and_autograd(small):
    topo, z = small
    integ = Integrability(topo)
    J = dense_jacobian(integ, z)
    assert J.shape == (integ.n_constraints, 2 * topo.n_edges)
    h = 1e-6
    fd = np.stack(
        [
            ((integ.values(z + h * e) - integ.values(z - h * e)) / (2 * h)).numpy()
            for e in torch.eye(len(z), dtype=z.dtype)
        ],
        axis=1,
    )
    assert rel_err(J, fd) <= TOL.fd_rel
    plain = torch.autograd.functional.jacobian(integ._values_plain, z).numpy()
    assert rel_err(J, plain) <= TOL.autograd
    # Nothing outside the pattern; no column of a boundary edge's angle.
    rows, cols = integ.jacobian_pattern
    outside = np.ones_like(J, bool)
    outside[rows, cols] = False
    assert np.abs(plain[outside]).max(initial=0.0) == 0.0
    assert not np.isin(cols, topo.n_edges + topo.boundary_edges).any()


def test_jacobian_pattern_is_unique_csr():
    topo, _ = mesh_and_z("two_components")
    integ = Integrability(topo)
    rows, cols = integ.jacobian_pattern
    key = rows * (2 * topo.n_edges) + cols
    assert np.all(np.diff(key) > 0)
    # Per interior vertex of valence m: m angles, m ring lengths, m opposite lengths in each of 3 rows.
    assert len(rows) == 3 * 3 * int(topo.one_rings.valence.sum())
    J = integ.jacobian(mesh_and_z("two_components", noise=0.01)[1])
    assert J.nnz == len(rows) and J.has_sorted_indices


def test_hessian_contraction_vs_finite_differences_and_autograd(small):
    topo, z = small
    integ = Integrability(topo)
    g = torch.Generator().manual_seed(5)
    lam = torch.randn(integ.n_constraints, generator=g, dtype=z.dtype)
    H = integ.hessian_contraction(z, lam).toarray()
    assert np.abs(H - H.T).max() <= 1e-13 * np.abs(H).max()
    h = 1e-6
    lam_np = lam.numpy()
    fd = np.stack(
        [lam_np @ (dense_jacobian(integ, z + h * e) - dense_jacobian(integ, z - h * e)) / (2 * h)
         for e in torch.eye(len(z), dtype=z.dtype)],
        axis=1,
    )
    assert rel_err(H, fd) <= TOL.fd_rel
    auto = torch.autograd.functional.hessian(lambda y: (lam * integ._values_plain(y)).sum(), z).numpy()
    assert rel_err(H, auto) <= TOL.autograd
    rows, cols = integ.hessian_pattern
    assert np.all(np.diff(rows * (2 * topo.n_edges) + cols) > 0)
    inside = np.zeros_like(H, bool)
    inside[rows, cols] = True
    assert np.array_equal(inside, inside.T)
    assert np.abs(auto[~inside]).max(initial=0.0) == 0.0


def test_derivatives_vs_autograd_of_independent_reference():
    topo, z = mesh_and_z("octahedron", noise=0.02)
    integ = Integrability(topo)
    reference = lambda y: reference_G(y, topo.faces, topo.edges)  # noqa: E731
    J_ref = torch.autograd.functional.jacobian(reference, z)
    assert rel_err(integ.jacobian(z).toarray(), J_ref.numpy()) <= TOL.autograd
    lam = torch.linspace(-1, 1, integ.n_constraints, dtype=z.dtype)
    H_ref = torch.autograd.functional.hessian(lambda y: (lam * reference(y)).sum(), z)
    assert rel_err(integ.hessian_contraction(z, lam).toarray(), H_ref.numpy()) <= TOL.autograd


def test_gradcheck_and_gradgradcheck(small):
    topo, z = small
    integ = Integrability(topo)
    zg = z.clone().requires_grad_()
    assert torch.autograd.gradcheck(integ.values, (zg,), check_forward_ad=True)
    assert torch.autograd.gradgradcheck(integ.values, (zg,))


def test_torch_func_transforms():
    topo, z = mesh_and_z("octahedron", noise=0.02)
    integ = Integrability(topo)
    J = integ.jacobian(z).toarray()
    assert rel_err(torch.func.jacrev(integ.values)(z).numpy(), J) <= TOL.autograd
    assert rel_err(torch.func.jacfwd(integ.values)(z).numpy(), J) <= TOL.autograd
    lam = torch.linspace(-1, 1, integ.n_constraints, dtype=z.dtype)
    H = torch.func.hessian(lambda y: (lam * integ.values(y)).sum())(z)
    assert rel_err(H.numpy(), integ.hessian_contraction(z, lam).toarray()) <= TOL.autograd
    zb = torch.stack([z, z.flip(0)])
    assert torch.equal(torch.func.vmap(integ.values)(zb), integ.values(zb))


# --------------------------------------------------------------------------- batching and dtypes
def test_batched_equals_per_item():
    topo, z = mesh_and_z("torus", noise=0.01)
    integ = Integrability(topo)
    g = torch.Generator().manual_seed(2)
    zb = torch.stack([torch.stack([perturb(z, topo, 0.01, g) for _ in range(3)]) for _ in range(2)])
    lam = torch.randn((2, 3, integ.n_constraints), generator=g, dtype=z.dtype)
    G = integ.values(zb)
    Jv = integ.jacobian_values(zb)
    Hv = integ.hessian_contraction_values(zb, lam)
    G2, Jv2 = integ.values_and_jacobian_values(zb)
    assert G.shape == (2, 3, integ.n_constraints) and Jv.shape == (2, 3, integ.jacobian_nnz)
    assert Hv.shape == (2, 3, integ.hessian_nnz)
    assert torch.equal(G, G2) and torch.equal(Jv, Jv2)
    for i in range(2):
        for j in range(3):
            assert rel_err(G[i, j], integ.values(zb[i, j])) <= 1e-15
            assert rel_err(Jv[i, j], integ.jacobian_values(zb[i, j])) <= 1e-15
            assert rel_err(Hv[i, j], integ.hessian_contraction_values(zb[i, j], lam[i, j])) <= 1e-15
    # lam broadcasts against z's batch dimensions.
    H_shared = integ.hessian_contraction_values(zb, lam[0, 0])
    assert rel_err(H_shared[1, 2], integ.hessian_contraction_values(zb[1, 2], lam[0, 0])) <= 1e-15
    # The backward of batched values is the per-item J^T w.
    zg = zb.clone().requires_grad_()
    (integ.values(zg) * lam).sum().backward()
    for i in range(2):
        J = integ.jacobian(zb[i, 1], check=False)
        assert rel_err(zg.grad[i, 1], J.T @ lam[i, 1].numpy()) <= 1e-13


def test_float32_stays_float32():
    topo, z = mesh_and_z("octahedron", noise=0.01)
    integ = Integrability(topo)
    z32 = z.float()
    lam = torch.ones(integ.n_constraints, dtype=torch.float32)
    assert integ.values(z32).dtype == torch.float32
    assert integ.jacobian_values(z32).dtype == torch.float32
    assert integ.hessian_contraction_values(z32, lam).dtype == torch.float32
    assert integ.hessian_contraction_values(z32, lam.double()).dtype == torch.float64  # promoted, not cut
    assert integ.jacobian(z32).dtype == np.float32
    zg = z32.clone().requires_grad_()
    integ.values(zg).sum().backward()
    assert zg.grad.dtype == torch.float32
    G = integrability(z32.numpy(), topo)
    assert isinstance(G, np.ndarray) and G.dtype == np.float32
    assert rel_err(G, integrability(z.numpy(), topo)) <= 1e-5


def test_numpy_in_numpy_out_torch_in_torch_out():
    topo, z = mesh_and_z("cylinder", noise=0.01)
    G_np = integrability(z.numpy(), topo)
    G_t = integrability(z.requires_grad_(), topo)
    assert isinstance(G_np, np.ndarray) and isinstance(G_t, torch.Tensor) and G_t.requires_grad
    assert np.array_equal(G_np, G_t.detach().numpy())
    assert torch.is_tensor(triangle_inequality_margins(z, topo))
    assert isinstance(triangle_inequality_margins(z.detach().numpy(), topo), np.ndarray)


# --------------------------------------------------------------------------- invalid input
def test_invalid_triangle_gives_inf_values_but_finite_jacobian_when_admissible():
    topo, z = mesh_and_z("icosphere2", noise=0.01)
    integ = Integrability(topo)
    check_admissible(z, topo)
    assert torch.isfinite(integ.jacobian_values(z)).all()
    assert torch.isfinite(integ.hessian_contraction_values(z, torch.ones(integ.n_constraints, dtype=z.dtype))).all()
    bad = z.clone()
    f = 10
    bad[topo.face_edges[f, 0]] = bad[topo.face_edges[f, 1]] + bad[topo.face_edges[f, 2]] + 0.1
    G = integ.values(bad).reshape(-1, 3)
    at_face = torch.from_numpy(np.isin(topo.interior_vertices, topo.faces[f]))
    assert torch.isinf(G[at_face]).all() and (G[at_face] > 0).all()
    assert torch.isfinite(G[~at_face]).all()


def test_flat_sheet_is_exact_and_has_finite_derivatives():
    V, F = shapes.grid(5, 4)
    topo = Topology.from_faces(F)
    z = torch.tensor(to_nric(V, topo))
    integ = Integrability(topo)
    assert integ.values(z).abs().max() <= TOL.integrability
    assert np.isfinite(integ.jacobian(z).data).all()


def test_check_admissible_names_the_face():
    topo, z = mesh_and_z("icosphere2")
    check_admissible(z, topo)
    check_admissible(z.numpy(), topo)
    bad = z.clone()
    e0, e1, e2 = topo.face_edges[7]
    bad[e0] = bad[e1] + bad[e2] + 0.05  # breaks face 7 and the other face of edge e0
    margins = triangle_inequality_margins(bad, topo)
    failing = torch.nonzero(margins <= 0).ravel().tolist()
    assert 7 in failing and sorted(failing) == sorted(topo.edge_faces[e0].tolist())
    worst = int(margins.argmin())
    sides = ", ".join(f"{float(bad[e]):.6g}" for e in topo.face_edges[worst])
    with pytest.raises(
        InadmissibleNRICError,
        match=rf"z: triangle inequality fails at face {worst} .*\({sides}\).* 2 of {topo.n_faces} faces fail",
    ):
        check_admissible(bad, topo)
    with pytest.raises(InadmissibleNRICError, match=rf"path: .* face {worst} .*of item 1"):
        check_admissible(torch.stack([z, bad]), topo, name="path")
    with pytest.raises(InadmissibleNRICError, match="z: triangle inequality"):
        Integrability(topo).jacobian(bad)


def test_check_admissible_lengths_and_angles():
    topo, z = mesh_and_z("octahedron")
    for value, what in ((-0.5, "positive"), (0.0, "positive"), (float("nan"), "positive")):
        bad = z.clone()
        bad[3] = value
        with pytest.raises(InadmissibleNRICError, match=rf"lengths must be {what} and finite, .* at edge 3"):
            check_admissible(bad, topo)
    bad = z.clone()
    bad[topo.n_edges + 2] = float("inf")
    with pytest.raises(InadmissibleNRICError, match="dihedral angles must be finite, .* at edge 2"):
        check_admissible(bad, topo)


def test_triangle_inequality_margins_values():
    topo, z = mesh_and_z("rolled_grid", noise=0.01)
    lengths = z[: topo.n_edges].numpy()
    sides = lengths[topo.face_edges]
    expected = sides.sum(1) - 2 * sides.max(1)
    assert rel_err(triangle_inequality_margins(z.numpy(), topo), expected) <= 1e-15
    batched = triangle_inequality_margins(torch.stack([z, 2 * z]), topo)
    assert batched.shape == (2, topo.n_faces)
    assert rel_err(batched[1], 2 * expected) <= 1e-15


def test_bad_arguments_raise():
    topo, z = mesh_and_z("octahedron")
    integ = Integrability(topo)
    with pytest.raises(ValueError, match=r"z: expected shape \(\.\.\., 2 \* n_edges = 24\), got \(23,\)"):
        integ.values(z[:-1])
    with pytest.raises(TypeError, match="z: expected a floating-point tensor"):
        integ.values(torch.ones(24, dtype=torch.int64))
    with pytest.raises(ValueError, match="lam: expected shape"):
        integ.hessian_contraction_values(z, torch.ones(5, dtype=z.dtype))
    with pytest.raises(ValueError, match="single z"):
        integ.jacobian(torch.stack([z, z]))
    with pytest.raises(TypeError, match="topo"):
        Integrability(topo.faces)


def test_mesh_without_interior_vertices():
    V, F = shapes.grid(2, 1)
    topo = Topology.from_faces(F)
    integ = Integrability(topo)
    z = torch.tensor(to_nric(V, topo))
    assert integ.n_constraints == 0
    assert integ.values(z).shape == (0,) and integ.jacobian_values(z).shape == (0,)
    assert integ.jacobian(z).shape == (0, 2 * topo.n_edges)
    assert integ.hessian_contraction(z, torch.zeros(0, dtype=z.dtype)).nnz == 0
    zg = z.clone().requires_grad_()
    integ.values(zg).sum().backward()
    assert torch.equal(zg.grad, torch.zeros_like(z))
