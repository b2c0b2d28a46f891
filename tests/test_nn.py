"""The torch modules of nric.nn: map, energy, integrability, learnable shapes and paths (decoder, geodesic and the
admissible parametrisation have their own test files)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import bbox_diagonal, load_shared, procedural_meshes
from torch.func import functional_call

from nric import shapes
from nric.errors import InadmissibleNRICError
from nric.geodesic import interpolate
from nric.nn import DiscreteGeodesic, IntegrabilityModule, NRICMap, NRICShape, ShellEnergyModule
from nric.topology import Topology


@pytest.fixture(scope="module")
def plate():
    A, F = load_shared("plate/plate121_rolledA.ply")
    B, _ = load_shared("plate/plate121_rolledB.ply")
    return A, B, F


def _small_pair(seed: int = 0):
    """A rolled, noisy 3 x 3 sheet and a twisted copy (16 vertices): small enough for gradgradcheck."""
    rng = np.random.default_rng(seed)
    V, F = shapes.grid(3, 3)
    A = shapes.roll(V, 0.15) + 0.01 * rng.standard_normal(V.shape)
    B = shapes.twist(shapes.roll(V, 0.2, axis=1), 0.3, axis=0) + 0.01 * rng.standard_normal(V.shape)
    return A, B, F


# --------------------------------------------------------------------------- an independent shell energy
def _independent_shell_energy(Va, Vb, F, bending_weight, mu, lam):
    """Shell energy from positions with plain numpy: membrane through the metric tensors of each face in the basis
    of two edge vectors (G = g^-1 g~), bending through face normals and the hinge angle. Shares no code with nric."""
    Va, Vb = np.asarray(Va, float), np.asarray(Vb, float)

    def metric(V):
        e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
        g = np.stack([np.stack([(e1 * e1).sum(1), (e1 * e2).sum(1)], -1),
                      np.stack([(e2 * e1).sum(1), (e2 * e2).sum(1)], -1)], -2)
        return g, 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)

    g, area = metric(Va)
    gt, _ = metric(Vb)
    G = np.linalg.solve(g, gt)
    tr, det = np.trace(G, axis1=1, axis2=2), np.linalg.det(G)
    membrane = np.sum(area * (mu / 2 * tr + lam / 4 * det - (mu / 2 + lam / 4) * np.log(det) - mu - lam / 4))

    # Hinges: every pair of faces sharing an edge, found by a dictionary of directed edges.
    owner = {}
    for f, (i, j, k) in enumerate(F):
        for a, b, c in ((i, j, k), (j, k, i), (k, i, j)):
            owner[(a, b)] = (f, c)
    bending = 0.0
    for (a, b), (f, c) in owner.items():
        if a > b or (b, a) not in owner:
            continue
        g_face, d = owner[(b, a)]

        def angle(V, a=a, b=b, c=c, d=d):
            n1 = np.cross(V[b] - V[a], V[c] - V[a])
            n2 = np.cross(V[a] - V[b], V[d] - V[b])
            e = (V[b] - V[a]) / np.linalg.norm(V[b] - V[a])
            return np.arctan2(np.dot(np.cross(n1, n2), e), np.dot(n1, n2))

        length2 = np.sum((Va[b] - Va[a]) ** 2)
        d_e = (area[f] + area[g_face]) / 3.0
        bending += (angle(Va) - angle(Vb)) ** 2 * length2 / d_e
    return membrane + bending_weight * bending


@pytest.mark.parametrize("name", ["icosphere2", "rolled_grid", "torus"])
def test_energy_module_matches_independent_implementation(name):
    V, F = procedural_meshes()[name]
    rng = np.random.default_rng(3)
    W = shapes.twist(V, 0.5, axis=2) * (1.0 + 0.1 * np.sin(V[:, [1]])) + 0.01 * rng.standard_normal(V.shape)
    nmap = NRICMap(F)
    for bw, mu, lam in ((1e-3, 1.0, 1.0), (0.7, 0.4, 2.0)):
        module = ShellEnergyModule(F, bending_weight=bw, mu=mu, lam=lam)
        value = module(nmap(torch.from_numpy(V)), nmap(torch.from_numpy(W))).item()
        expected = _independent_shell_energy(V, W, F, bw, mu, lam)
        assert value == pytest.approx(expected, rel=1e-10)


# --------------------------------------------------------------------------- gradcheck / gradgradcheck
def test_map_energy_integrability_modules_gradcheck_and_gradgradcheck():
    A, B, F = _small_pair()
    nmap, energy, integ = NRICMap(F), ShellEnergyModule(F, bending_weight=0.1), IntegrabilityModule(F)
    Va = torch.tensor(A, requires_grad=True)
    Vb = torch.tensor(B, requires_grad=True)
    for fn, inputs in (
        (nmap, (Va,)),
        (lambda a, b: energy(nmap(a), nmap(b)), (Va, Vb)),
        (lambda a: integ(nmap(a) * 1.01), (Va,)),  # scaled lengths and angles: not integrable, nonzero G
    ):
        assert torch.autograd.gradcheck(fn, inputs)
        assert torch.autograd.gradgradcheck(fn, inputs)


class _Method(torch.nn.Module):
    """``forward()`` calls one method of a module, so ``torch.func.functional_call`` can swap its parameters."""

    def __init__(self, inner, method):
        super().__init__()
        self.inner, self.method = inner, method

    def forward(self):
        return getattr(self.inner, self.method)()


@pytest.mark.parametrize("parametrization", ["admissible", "raw"])
def test_shape_outputs_gradcheck_and_gradgradcheck(parametrization):
    A, _, F = _small_pair()
    shape = NRICShape(A, F, parametrization=parametrization)
    names = [f"inner.{n}" for n, _ in shape.named_parameters()]
    rng = np.random.default_rng(1)
    params = tuple(torch.tensor(p.detach().numpy() + 0.01 * rng.standard_normal(p.shape), requires_grad=True)
                   for p in shape.parameters())
    for method in ("forward", "integrability"):
        wrapper = _Method(shape, method)

        def fn(*ps, wrapper=wrapper):
            return functional_call(wrapper, dict(zip(names, ps)), ())

        assert torch.autograd.gradcheck(fn, params)
        assert torch.autograd.gradgradcheck(fn, params)


def test_discrete_geodesic_outputs_gradcheck_and_gradgradcheck():
    V, F = shapes.grid(2, 2)
    A = shapes.roll(V, 0.1) + 0.01 * np.random.default_rng(0).standard_normal(V.shape)
    B = shapes.roll(V, 0.2, axis=1)
    geo = DiscreteGeodesic(A, B, F, 2)
    z_inner = geo.z_inner.detach().clone().requires_grad_()
    wrappers = {m: _Method(geo, m) for m in ("forward", "integrability", "vertices")}
    for method, wrapper in wrappers.items():
        def fn(z, wrapper=wrapper):
            return functional_call(wrapper, {"inner.z_inner": z}, ())

        assert torch.autograd.gradcheck(fn, (z_inner,)), method
        assert torch.autograd.gradgradcheck(fn, (z_inner,)), method


# --------------------------------------------------------------------------- round trips and solver agreement
def test_shape_round_trip(procedural_mesh):
    _, V, F = procedural_mesh
    for parametrization in ("admissible", "raw"):
        shape = NRICShape(V, F, parametrization=parametrization)
        assert (shape().detach() - torch.from_numpy(V)).abs().max() <= 1e-9 * bbox_diagonal(V)
        assert shape.integrability().abs().max() <= 1e-10


def test_geodesic_module_solves_like_interpolate(plate):
    A, B, F = plate
    geo = DiscreteGeodesic(A, B, F, 4)
    assert geo.integrability().abs().max() > 1e-3  # the linear NRIC blend is not a mesh
    result = geo.solve()
    assert result.success
    assert geo().item() == pytest.approx(interpolate(A, B, F, 4).path_energy, rel=1e-9)
    assert geo.integrability().abs().max() <= 1e-9
    V = geo.vertices()
    assert V.shape == (5, len(A), 3)
    assert torch.allclose(V[0], torch.from_numpy(A), atol=1e-9)


def test_geodesic_module_trains_with_torch_optimizers(plate):
    A, B, F = plate
    geo = DiscreteGeodesic(A, B, F, 3)
    opt = torch.optim.Adam(geo.parameters(), lr=1e-3)
    losses = []
    for _ in range(10):
        opt.zero_grad()
        loss = geo() + 10.0 * (geo.integrability() ** 2).sum()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]
    assert geo.z_inner.grad is not None and torch.isfinite(geo.z_inner.grad).all()


# --------------------------------------------------------------------------- batches
def test_batched_modules_equal_a_loop_over_single_shapes():
    A, B, F = _small_pair()
    rng = np.random.default_rng(5)
    Vs = np.stack([A, B, A + 0.02 * rng.standard_normal(A.shape)])
    Vt = torch.from_numpy(Vs)
    nmap, energy, integ = NRICMap(F), ShellEnergyModule(F, bending_weight=0.2), IntegrabilityModule(F)
    Z = nmap(Vt)
    Zn = Z * 1.02
    checks = [
        (Z, [nmap(v) for v in Vt]),
        (energy(Z, Zn), [energy(a, b) for a, b in zip(Z, Zn)]),
        (integ(Zn), [integ(z) for z in Zn]),
    ]
    shape = NRICShape(Vs, F)
    singles = [NRICShape(v, F) for v in Vs]
    with torch.no_grad():
        for s, p in zip(singles, torch.unbind(shape.length_params)):
            s.length_params.copy_(p + 0.01)
        shape.length_params.add_(0.01)
    checks.append((shape(), [s() for s in singles]))
    checks.append((shape.integrability(), [s.integrability() for s in singles]))
    for batched, loop in checks:
        assert (batched - torch.stack(loop)).abs().max() <= 1e-12


def test_discrete_geodesic_batch_of_pairs_equals_single_paths():
    A, B, F = _small_pair()
    As, Bs = torch.from_numpy(np.stack([A, B])), torch.from_numpy(np.stack([B, A]))
    geo = DiscreteGeodesic(As, Bs, F, 3)
    singles = [DiscreteGeodesic(a, b, F, 3) for a, b in zip(As, Bs)]
    assert geo.z_inner.shape == (2, 2, 2 * Topology.from_faces(F).n_edges)
    assert (geo() - torch.stack([s() for s in singles])).abs().max() <= 1e-12
    results = geo.solve()
    assert len(results) == 2 and all(r.success for r in results)
    for k, s in enumerate(singles):
        s.solve()
        assert (geo.z_inner[k] - s.z_inner).abs().max() <= 1e-9
        assert (geo.vertices()[k] - s.vertices()).abs().max() <= 1e-9


# --------------------------------------------------------------------------- dtypes
def test_float32_within_1e5_of_float64():
    A, B, F = _small_pair()
    nmap, energy, integ = NRICMap(F), ShellEnergyModule(F, bending_weight=0.2), IntegrabilityModule(F)
    V64 = torch.from_numpy(A)
    V32 = V64.float()
    z64, z32 = nmap(V64), nmap(V32)
    assert z32.dtype == torch.float32
    pairs = [(z32, z64)]
    zb64 = nmap(torch.from_numpy(B))
    pairs.append((energy(z32, zb64.float()), energy(z64, zb64)))
    # G is a difference of quaternion components of size 1: compare where it is well away from zero.
    E = integ.topo.n_edges
    bend = torch.cat([torch.ones(E), torch.full((E,), 3.0)]).double()
    pairs.append((integ(z32 * bend.float()), integ(z64 * bend)))
    shape = NRICShape(A, F)
    shape32 = NRICShape(A, F).float()
    pairs.append((shape32(), shape()))
    for low, high in pairs:
        assert low.dtype == torch.float32
        assert (low.double() - high).abs().max() <= 1e-5 * high.abs().max()


def test_float32_stays_float32(plate):
    A, B, F = plate
    geo64 = DiscreteGeodesic(A, B, F, 3)
    geo = DiscreteGeodesic(A, B, F, 3).float()
    assert geo().dtype == torch.float32 and geo.integrability().dtype == torch.float32
    assert abs(geo().item() - geo64().item()) <= 1e-5 * geo64().item()
    assert (geo.vertices().double() - geo64.vertices()).abs().max() <= 1e-5 * geo64.vertices().abs().max()
    geo.solve()  # solved in float64 on the CPU, written back in float32
    assert geo.z_inner.dtype == torch.float32


def test_float64_never_downcast():
    A, _, F = _small_pair()
    energy = ShellEnergyModule(F, reference=A)
    z = NRICMap(F)(torch.from_numpy(A))
    assert energy(z.float(), z).dtype == torch.float64  # mixed input promotes, never truncates


# --------------------------------------------------------------------------- state and errors
def test_state_dict_round_trip(plate):
    A, B, F = plate
    geo = DiscreteGeodesic(A, B, F, 3)
    geo.solve()
    other = DiscreteGeodesic(A, B, F, 3)
    other.load_state_dict(geo.state_dict())
    assert torch.equal(other.z_inner, geo.z_inner)
    shape = NRICShape(A, F)
    with torch.no_grad():
        shape.length_params.add_(0.05)
    copy = NRICShape(A, F)
    copy.load_state_dict(shape.state_dict())
    assert torch.equal(copy(), shape())


def test_energy_module_check_names_the_face(plate):
    A, B, F = plate
    nmap = NRICMap(F)
    zA, zB = nmap(torch.from_numpy(A)), nmap(torch.from_numpy(B))
    bad = zB.clone()
    bad[0] = 10.0  # edge 0 longer than the other two sides of its faces together
    with pytest.raises(InadmissibleNRICError, match=r"z_def: deformed face \d+ .* violates the triangle inequality"):
        ShellEnergyModule(F, reference=A)(zA, bad)
    assert ShellEnergyModule(F, check=False, reference=A)(zA, bad).item() == float("inf")
    assert "triangle inequality" in ShellEnergyModule(F, reference=A).diagnose(zA, bad)


def test_bad_arguments(plate):
    A, B, F = plate
    with pytest.raises(ValueError, match="n_steps must be an integer >= 2"):
        DiscreteGeodesic(A, B, F, 1)
    with pytest.raises(ValueError, match=r"A, B: expected the same shape"):
        DiscreteGeodesic(A, B[:-1], F, 3)
    with pytest.raises(ValueError, match="parametrization: expected one of"):
        NRICShape(A, F, parametrization="lengths")
    with pytest.raises(TypeError, match="V: expected floating-point positions"):
        NRICShape(np.zeros((len(A), 3), np.int64), F)
    with pytest.raises(ValueError, match=r"V: expected shape \(\.\.\., n_vertices, 3\)"):
        NRICShape(A[:, :2], F)
    with pytest.raises(ValueError, match="rebase: only the 'admissible' parametrisation"):
        NRICShape(A, F, parametrization="raw").rebase()
    with pytest.raises(ValueError, match=r"V: expected shape \(\.\.\., n_vertices=121, 3\)"):
        NRICMap(F)(torch.zeros(120, 3, dtype=torch.float64))


# --------------------------------------------------------------------------- the bending weight (one resolution)
def _interpolate_weight(A, B, F, **kwargs):
    """The bending weight nric.interpolate uses for the pair (a cheap linear run reports it)."""
    return interpolate(A, B, F, 2, method="linear", **kwargs).report()["settings"]["bending_weight"]


def test_shell_energy_module_needs_a_weight_or_a_reference():
    A, B, F = _small_pair()
    with pytest.raises(ValueError, match=r"bending_weight=None needs reference="):
        ShellEnergyModule(F)
    with pytest.raises(ValueError, match=r"bending_ratio needs reference="):
        ShellEnergyModule(F, bending_ratio=0.1)
    with pytest.raises(ValueError, match=r"bending_weight or bending_ratio, not both"):
        ShellEnergyModule(F, bending_weight=1e-3, bending_ratio=0.1, reference=A)
    with pytest.raises(ValueError, match=r"reference: expected positions of shape \(n_vertices=16, 3\)"):
        ShellEnergyModule(F, reference=A[:-1])
    for s in (1.0, 1000.0):  # inside the unit-size band and in millimetres
        module = ShellEnergyModule(F, reference=(s * A, s * B))
        assert module.bending_weight == _interpolate_weight(s * A, s * B, F)
        assert module.bending_weight_source == "default"
        stacked = ShellEnergyModule(F, reference=np.stack([s * A, s * B]))
        assert stacked.bending_weight == module.bending_weight
        ratio = ShellEnergyModule(F, reference=s * A, bending_ratio=0.1)
        assert ratio.bending_weight == _interpolate_weight(s * A, s * B, F, bending_ratio=0.1)
    assert ShellEnergyModule(F, reference=(1000 * A, 1000 * B)).bending_weight > 1e3 * 1e-3  # scaled with size^2
    assert ShellEnergyModule(F, bending_weight=0.25).bending_weight == 0.25


def test_discrete_geodesic_resolves_the_weight_per_pair_as_interpolate():
    A, B, F = _small_pair()
    s = 1000.0  # a pair in millimetres next to the same pair in metres
    geo = DiscreteGeodesic(np.stack([A, s * A]), np.stack([B, s * B]), F, 3)
    singles = [DiscreteGeodesic(A, B, F, 3), DiscreteGeodesic(s * A, s * B, F, 3)]
    expected = [_interpolate_weight(A, B, F), _interpolate_weight(s * A, s * B, F)]
    assert geo.bending_weights.tolist() == expected
    assert [g.energy.bending_weight for g in singles] == expected
    energies = geo()
    for k, single in enumerate(singles):
        assert abs(energies[k].item() - single().item()) <= 1e-12 * single().item()
    with pytest.raises(RuntimeError, match="different bending weights"):
        _ = geo.energy
    geo.solve()
    reference = interpolate(s * A, s * B, F, 3, skip=False)
    assert abs(geo()[1].item() - reference.path_energy) <= 1e-10 * reference.path_energy


# --------------------------------------------------------------------------- the rigid placement of NRICShape
def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_placement_is_the_identity_at_init_and_a_rigid_motion_of_its_parameters():
    A, _, F = _small_pair()
    shape = NRICShape(A, F)
    assert shape.rotation_params.shape == (3,) and shape.translation_params.shape == (3,)
    assert (shape() - torch.from_numpy(A)).abs().max() <= 1e-14 * bbox_diagonal(A)
    R0, t0 = _rotation([1.0, -2.0, 0.5], 2.5), np.array([0.3, -0.1, 0.7])
    with torch.no_grad():  # the axis-angle vector and the translation in units of the size
        shape.rotation_params.copy_(torch.tensor(2.5 * np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])))
        shape.translation_params.copy_(torch.from_numpy(t0) / shape.placement_scale)
    c = A.mean(0)
    expected = (A - c) @ R0.T + c + t0
    assert np.abs(shape().detach().numpy() - expected).max() <= 1e-14 * bbox_diagonal(A) * 10
    assert np.abs(shape.rotation.detach().numpy() - R0).max() <= 1e-15 * 10
    fixed = NRICShape(A, F, placement=False)
    assert not hasattr(fixed, "rotation_params") and len(list(fixed.parameters())) == 2
    assert torch.equal(fixed.rotation, torch.eye(3, dtype=torch.float64))


def test_placement_reaches_a_rigidly_moved_target():
    A, _, F = _small_pair()
    target = torch.from_numpy((A - A.mean(0)) @ _rotation([0.2, 1.0, 0.3], 0.4).T + A.mean(0) + 0.2)
    finals = {}
    for placement in (True, False):
        shape = NRICShape(A, F, placement=placement)
        opt = torch.optim.Adam(shape.parameters(), lr=1e-2)
        for _ in range(300):
            opt.zero_grad()
            loss = (shape() - target).pow(2).sum() + 10 * shape.integrability().pow(2).sum()
            loss.backward()
            opt.step()
        finals[placement] = loss.item()
    initial = (torch.from_numpy(A) - target).pow(2).sum().item()
    # Measured: 2.5e-4 and 0.35 of the initial loss (Adam at a constant rate still wanders near the optimum).
    assert finals[True] <= 1e-3 * initial  # a rigid motion away: the placement takes it
    assert finals[False] >= 1e-1 * initial  # the seed face held as in A cannot follow


def test_placement_gradcheck_and_batches():
    A, B, F = _small_pair()
    shape = NRICShape(A, F)
    names = ("rotation_params", "translation_params", "dihedral_params")

    def forward(*values):
        return functional_call(shape, dict(zip(names, values)), ())

    rng = np.random.default_rng(3)
    values = tuple((getattr(shape, n).detach() + 0.1 * torch.from_numpy(rng.standard_normal(getattr(shape, n).shape)))
                   .requires_grad_() for n in names)
    assert torch.autograd.gradcheck(forward, values)
    assert torch.autograd.gradgradcheck(forward, values)
    batch = NRICShape(np.stack([A, B]), F)
    assert batch.rotation_params.shape == (2, 3) and batch.placement_center.shape == (2, 3)
    with torch.no_grad():
        batch.rotation_params.copy_(torch.tensor([[0.1, 0.2, 0.3], [-0.3, 0.0, 0.5]]))
        batch.translation_params.copy_(torch.tensor([[0.1, 0.0, 0.0], [0.0, -0.2, 0.1]]))
    for k, V in enumerate((A, B)):
        single = NRICShape(V, F)
        with torch.no_grad():
            single.rotation_params.copy_(batch.rotation_params[k])
            single.translation_params.copy_(batch.translation_params[k])
        assert (batch()[k] - single()).abs().max() <= 1e-12


def test_placement_integrates_from_the_dual_centre_with_scaled_dihedral_parameters():
    A, _, F = _small_pair()
    V, G = shapes.grid(10, 10)
    shape, fixed = NRICShape(V, G), NRICShape(V, G, placement=False)
    assert fixed.seed_faces is None
    seed = int(shape.seed_faces[0])
    # The seed lies in the middle of the 10 x 10 sheet (a corner face is face 0).
    centre = V[G[seed]].mean(0)
    assert np.abs(centre[:2] - 0.5).max() <= 0.15
    # Dihedrals are dihedral_scale * dihedral_params, the scale diag / mean edge length; values unchanged at init.
    small = NRICShape(A, F)
    E = small.topo.n_edges
    lengths = small.reference_lengths
    assert torch.allclose(small.dihedral_scale, torch.tensor([bbox_diagonal(A)], dtype=torch.float64) / lengths.mean())
    assert (small.z[E:] - fixed.__class__(A, F, placement=False).z[E:]).abs().max() <= 1e-15
    assert (small() - torch.from_numpy(A)).abs().max() <= 1e-14 * bbox_diagonal(A)
