"""geodesic_path: gradients by implicit differentiation of the KKT conditions against central differences of
re-solved geodesics, redundant constraints of closed surfaces, energy parameters, module form, batches."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import load_shared

from nric import shapes
from nric.coords import nric_map
from nric.energies import ShellEnergy
from nric.geodesic import interpolate
from nric.integrability import Integrability
from nric.nn import GeodesicPath, NRICDecoder, ShellEnergyModule, geodesic_path
from nric.regime import default_bending_weight
from nric.topology import Topology


def _pair(name):
    if name == "double_square":
        A, F = load_shared("simple/double_square.ply")
        B, _ = load_shared("simple/double_square_bent.ply")
    elif name == "square4":
        A, F = load_shared("simple/square4.ply")
        B, _ = load_shared("simple/square4_bent.ply")
    elif name == "octahedron":  # closed: 6 nearly redundant constraints per shape
        A, F = shapes.octahedron()
        rng = np.random.default_rng(0)
        A = A + 0.05 * rng.standard_normal(A.shape)
        B = shapes.twist(A * np.array([1.0, 0.8, 1.3]), 0.5, axis=2)
    else:
        raise KeyError(name)
    return np.asarray(A, float), np.asarray(B, float), F


def _weights(shape, seed=0):
    return torch.randn(shape, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))


def _central_difference(fn, X, h=1e-6):
    out = np.zeros(X.shape)
    for idx in np.ndindex(*X.shape):  # loop over coordinates: one pair of re-solves each
        Xp, Xm = X.clone(), X.clone()
        Xp[idx] += h
        Xm[idx] -= h
        out[idx] = (fn(Xp) - fn(Xm)) / (2 * h)
    return out


def test_gradient_matches_central_differences_of_resolved_geodesics():
    A, B, F = _pair("double_square")
    K = 3
    At, Bt = torch.tensor(A, requires_grad=True), torch.tensor(B, requires_grad=True)
    Z = geodesic_path(At, Bt, F, K)
    w = _weights(Z.shape)
    gA, gB = torch.autograd.grad((w * Z).sum(), (At, Bt))

    def loss(A_, B_):
        with torch.no_grad():
            return float((w * geodesic_path(A_, B_, F, K)).sum())

    fd_A = _central_difference(lambda X: loss(X, Bt.detach()), At.detach())  # every coordinate of A
    assert np.abs(fd_A - gA.numpy()).max() <= 1e-5 * np.abs(fd_A).max()
    rng = np.random.default_rng(8)
    for _ in range(2):  # B (it enters through the last segment, as A through the first): random directions
        dB = torch.from_numpy(rng.standard_normal(B.shape))
        fd = (loss(At.detach(), Bt.detach() + 1e-6 * dB) - loss(At.detach(), Bt.detach() - 1e-6 * dB)) / 2e-6
        assert abs(fd - float((gB * dB).sum())) <= 1e-5 * abs(fd)


def test_gradcheck_and_gradgradcheck_through_the_solver():
    A, B, F = _pair("square4")
    At, Bt = torch.tensor(A, requires_grad=True), torch.tensor(B, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: geodesic_path(a, b, F, 2), (At, Bt), rtol=1e-5, atol=1e-8)
    # Second derivatives of the inner shape in A (each numerical entry re-solves the geodesic).
    inner = lambda a: geodesic_path(a, Bt.detach(), F, 2)[1]  # noqa: E731
    assert torch.autograd.gradgradcheck(inner, (At,), rtol=1e-4, atol=1e-7)


def test_energy_parameter_gradients_match_central_differences():
    A, B, F = _pair("double_square")
    K = 3
    At, Bt = torch.from_numpy(A), torch.from_numpy(B)
    params = {"bending_weight": 0.05, "mu": 1.3, "lam": 0.7}
    tensors = {k: torch.tensor(v, dtype=torch.float64, requires_grad=True) for k, v in params.items()}
    Z = geodesic_path(At, Bt, F, K, **tensors)
    Z_float = geodesic_path(At, Bt, F, K, **params)
    assert (Z - Z_float).abs().max() <= 1e-12  # tensor weights give the same solution
    w = _weights(Z.shape, 1)
    grads = torch.autograd.grad((w * Z).sum(), list(tensors.values()))
    h = 1e-6
    for (name, value), g in zip(params.items(), grads):
        def at(v, name=name):
            with torch.no_grad():
                return float((w * geodesic_path(At, Bt, F, K, **{**params, name: v})).sum())
        fd = (at(value + h) - at(value - h)) / (2 * h)
        assert abs(fd - float(g)) <= 1e-5 * abs(fd)


def test_closed_surface_gradient_is_independent_of_the_redundant_multipliers():
    from nric.energies import ShellEnergy
    from nric.nn.geodesic import _GeodesicKKT, _PathEnergy

    A, B, F = _pair("octahedron")
    topo = Topology.from_faces(F)
    K = 3
    zA, zB = nric_map(torch.from_numpy(A), topo), nric_map(torch.from_numpy(B), topo)
    energy = _PathEnergy(topo, 1e-3, 1.0, 1.0)
    kkt = _GeodesicKKT(topo, energy, K, "linear", {}, 1e4, "auto")
    kkt.solve_point((zA, zB))
    _, J = kkt.problem.constraints(kkt.result.x, 1)
    U, s, _ = np.linalg.svd(J.toarray())
    redundant = U[:, s < 1e-8 * s.max()]
    assert redundant.shape[1] == 6 * (K - 1)  # six per inner shape
    rhs = _weights(kkt.n + kkt.m, 2)
    rhs[kkt.n:] = 0
    u0 = kkt.solve_linear(rhs)[: kkt.n]
    kkt.lam = kkt.lam + redundant @ np.random.default_rng(3).standard_normal(redundant.shape[1])
    kkt._kkt = None  # refactorise with the shifted multipliers
    u1 = kkt.solve_linear(rhs)[: kkt.n]
    assert (u1 - u0).abs().max() <= 1e-7 * u0.abs().max()
    assert isinstance(energy.solver_energy, ShellEnergy)


def test_closed_surface_directional_derivatives_match_central_differences():
    A, B, F = _pair("octahedron")
    K = 3
    At, Bt = torch.tensor(A, requires_grad=True), torch.tensor(B, requires_grad=True)
    Z = geodesic_path(At, Bt, F, K)
    w = _weights(Z.shape, 4)
    gA, gB = torch.autograd.grad((w * Z).sum(), (At, Bt))
    rng = np.random.default_rng(5)
    h = 1e-6
    for _ in range(3):  # random directions in (A, B)
        dA, dB = torch.from_numpy(rng.standard_normal(A.shape)), torch.from_numpy(rng.standard_normal(B.shape))
        with torch.no_grad():
            plus = float((w * geodesic_path(At + h * dA, Bt + h * dB, F, K)).sum())
            minus = float((w * geodesic_path(At - h * dA, Bt - h * dB, F, K)).sum())
        fd = (plus - minus) / (2 * h)
        assert abs(fd - float((gA * dA).sum() + (gB * dB).sum())) <= 1e-5 * abs(fd)


@pytest.mark.parametrize("pair", [("sphere/unitSphere1.ply", "sphere/unitSphere1_defX.ply", 3),
                                  ("plate/plate121_rolledA.ply", "plate/plate121_rolledB.ply", 4)])
def test_shared_pairs_directional_derivatives(pair):
    A, F = load_shared(pair[0])
    B, _ = load_shared(pair[1])
    K = pair[2]
    At, Bt = torch.tensor(A, requires_grad=True), torch.tensor(B, requires_grad=True)
    Z = geodesic_path(At, Bt, F, K)
    w = _weights(Z.shape, 6)
    gA, gB = torch.autograd.grad((w * Z).sum(), (At, Bt))
    rng = np.random.default_rng(7)
    dA, dB = torch.from_numpy(rng.standard_normal(A.shape)), torch.from_numpy(rng.standard_normal(B.shape))
    h = 1e-6
    with torch.no_grad():
        fd = (float((w * geodesic_path(At + h * dA, Bt + h * dB, F, K)).sum())
              - float((w * geodesic_path(At - h * dA, Bt - h * dB, F, K)).sum())) / (2 * h)
    assert abs(fd - float((gA * dA).sum() + (gB * dB).sum())) <= 1e-5 * abs(fd)


def test_path_ends_energy_and_batches():
    A, B, F = _pair("double_square")
    topo = Topology.from_faces(F)
    At, Bt = torch.from_numpy(A), torch.from_numpy(B)
    Z, info = geodesic_path(At, Bt, F, 4, return_info=True)
    assert Z.shape == (5, 2 * topo.n_edges)
    assert torch.equal(Z[0], nric_map(At, topo)) and torch.equal(Z[-1], nric_map(Bt, topo))
    assert info[0].success
    batched = geodesic_path(torch.stack([At, Bt]), torch.stack([Bt, At]), F, 4)
    assert (batched[0] - Z).abs().max() <= 1e-12
    assert (batched[1] - geodesic_path(Bt, At, F, 4)).abs().max() <= 1e-12
    warm = geodesic_path(At, Bt, F, 4, start=Z.numpy())
    assert (warm - Z).abs().max() <= 1e-9


def test_float32_kept_and_close():
    A, B, F = _pair("double_square")
    Z64 = geodesic_path(torch.from_numpy(A), torch.from_numpy(B), F, 3)
    A32 = torch.tensor(A, dtype=torch.float32, requires_grad=True)
    Z32 = geodesic_path(A32, torch.tensor(B, dtype=torch.float32), F, 3)
    assert Z32.dtype == torch.float32
    assert (Z32.double() - Z64).abs().max() <= 1e-5 * Z64.abs().max()
    Z32.sum().backward()
    assert A32.grad.dtype == torch.float32 and torch.isfinite(A32.grad).all()


def test_module_in_a_sequential_pipeline():
    A, B, F = _pair("double_square")
    pipeline = torch.nn.Sequential(GeodesicPath(F, 3), NRICDecoder(F, reference=A, method="frames"))
    pair = torch.from_numpy(np.stack([A, B])).requires_grad_()
    frames = pipeline(pair)
    assert frames.shape == (4, len(A), 3)
    assert (frames[0] - pair[0]).abs().max() <= 1e-9
    frames[1:-1].pow(2).sum().backward()
    assert torch.isfinite(pair.grad).all() and pair.grad.abs().max() > 0
    assert pipeline[0].last_info[0].success


def test_bad_arguments():
    A, B, F = _pair("square4")
    At, Bt = torch.from_numpy(A), torch.from_numpy(B)
    with pytest.raises(ValueError, match="n_steps: expected an integer >= 2"):
        geodesic_path(At, Bt, F, 1)
    with pytest.raises(TypeError, match="A: expected a floating-point tensor"):
        geodesic_path(A, Bt, F, 2)
    with pytest.raises(ValueError, match=r"A, B: expected equal shapes"):
        geodesic_path(At, Bt[:-1], F, 2)
    with pytest.raises(ValueError, match="bending_weight: expected a number or a one-element float tensor"):
        geodesic_path(At, Bt, F, 2, bending_weight=torch.ones(2, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"pair: expected a tensor of shape \(\.\.\., 2, n_vertices, 3\)"):
        GeodesicPath(F, 2)(At)


def test_geodesic_is_a_kkt_point_and_its_derivative_matches_differences():
    """Checked independently of the solver: the KKT residual of the path energy under integrability, computed
    here with autograd (energy gradient and constraint Jacobian, least-squares multipliers), and a central
    difference of re-solved geodesics."""
    A, B, F = _pair("double_square")
    topo = Topology.from_faces(F)
    K, E = 4, topo.n_edges
    At, Bt = torch.tensor(A, requires_grad=True), torch.from_numpy(B)
    Z = geodesic_path(At, Bt, F, K)
    energy = ShellEnergy(topo, bending_weight=default_bending_weight(A, B))
    constraints = Integrability(topo)
    free = np.concatenate([np.arange(E), E + np.asarray(topo.interior_edges)])  # lengths, interior angles
    columns = (2 * E * np.arange(K - 1)[:, None] + free).reshape(-1)

    def kkt_residual(Z_path):
        inner = Z_path[1:-1].detach().clone().requires_grad_()
        path = torch.cat([Z_path[:1].detach(), inner, Z_path[-1:].detach()])
        (g,) = torch.autograd.grad(K * energy.value(path[:-1], path[1:]).sum(), inner)
        J = torch.autograd.functional.jacobian(lambda x: constraints.values(x).reshape(-1), inner.detach())
        J = J.reshape(-1, (K - 1) * 2 * E)[:, columns]  # (n_constraints, n_free), block diagonal
        g = g.reshape(-1)[columns]
        lam = torch.linalg.lstsq(J.T, g[:, None], driver="gelsd").solution[:, 0]
        return float((g - J.T @ lam).abs().max()), float(g.abs().max()), \
            float(constraints.values(inner.detach()).abs().max())

    residual, g_max, violation = kkt_residual(Z.detach())
    assert violation <= 1e-12  # every inner shape is a mesh's NRIC
    assert residual <= 1e-10 * g_max  # stationary on the constraint manifold (the solver stops at 1e-11)
    t = torch.linspace(0, 1, K + 1, dtype=torch.float64)[:, None]
    blend_residual, _, _ = kkt_residual((1 - t) * Z[0].detach() + t * Z[-1].detach())
    assert blend_residual >= 1e-4 * g_max  # the check can fail: the linear blend is no KKT point

    # The derivative: autograd against a central difference of re-solved geodesics, in a random direction.
    w = _weights(Z.shape, 9)
    (gA,) = torch.autograd.grad((w * Z).sum(), At)
    dA = torch.from_numpy(np.random.default_rng(11).standard_normal(A.shape))
    h = 1e-6
    with torch.no_grad():
        fd = (float((w * geodesic_path(At + h * dA, Bt, F, K)).sum())
              - float((w * geodesic_path(At - h * dA, Bt, F, K)).sum())) / (2 * h)
    assert abs(fd - float((gA * dA).sum())) <= 1e-5 * abs(fd)


@pytest.mark.parametrize("scale", [1.0, 1000.0])
def test_default_weight_gives_interpolates_path_energy_in_any_unit(scale):
    """The same pair in metres and in millimetres: geodesic_path, GeodesicPath and ShellEnergyModule resolve the
    bending weight as nric.interpolate does (nric.regime.resolve_bending_weight), so the energies agree."""
    A, B, F = _pair("double_square")
    A, B = scale * A, scale * B
    K = 3
    At, Bt = torch.from_numpy(A), torch.from_numpy(B)
    result = interpolate(A, B, F, K)
    Z, info = geodesic_path(At, Bt, F, K, return_info=True)
    assert info[0].fun == pytest.approx(result.path_energy, rel=1e-10)
    module = GeodesicPath(F, K)
    module(torch.stack([At, Bt]))
    assert module.last_info[0].fun == pytest.approx(result.path_energy, rel=1e-10)
    energy = ShellEnergyModule(F, reference=(A, B))
    assert energy.bending_weight == result.report()["settings"]["bending_weight"]
    assert float(K * energy(Z[:-1], Z[1:]).sum()) == pytest.approx(result.path_energy, rel=1e-10)
    by_ratio = interpolate(A, B, F, K, bending_ratio=0.05)
    _, info = geodesic_path(At, Bt, F, K, bending_ratio=0.05, return_info=True)
    assert info[0].fun == pytest.approx(by_ratio.path_energy, rel=1e-10)


def test_size_dependent_weights_are_differentiated():
    """In millimetres the default weight grows with the size of A and B, and a bending ratio's weight with the
    mean edge length of A: both are part of the geodesic's derivative (and a tensor ratio gets a gradient)."""
    A, B, F = _pair("double_square")
    s, K, h = 1000.0, 3, 1e-6
    # Noise breaks the ties in the bounding box (the extreme coordinates of a flat sheet are shared by several
    # vertices, where the diagonal is not differentiable: a central difference sees one side only).
    rng = np.random.default_rng(14)
    A, B = s * (A + 1e-3 * rng.standard_normal(A.shape)), s * (B + 1e-3 * rng.standard_normal(B.shape))
    dA = torch.from_numpy(np.random.default_rng(12).standard_normal(A.shape))
    for options in ({}, {"bending_ratio": 0.05}):
        At = torch.tensor(A, requires_grad=True)
        Z = geodesic_path(At, torch.from_numpy(B), F, K, **options)
        w = _weights(Z.shape, 10)
        (gA,) = torch.autograd.grad((w * Z).sum(), At)
        with torch.no_grad():
            fd = (float((w * geodesic_path(At + s * h * dA, torch.from_numpy(B), F, K, **options)).sum())
                  - float((w * geodesic_path(At - s * h * dA, torch.from_numpy(B), F, K, **options)).sum())) / (2 * h)
        assert abs(fd - s * float((gA * dA).sum())) <= 1e-5 * abs(fd)
    ratio = torch.tensor(0.05, dtype=torch.float64, requires_grad=True)
    At, Bt = torch.from_numpy(A), torch.from_numpy(B)
    Z = geodesic_path(At, Bt, F, K, bending_ratio=ratio)
    w = _weights(Z.shape, 13)
    (g_ratio,) = torch.autograd.grad((w * Z).sum(), ratio)
    with torch.no_grad():
        fd = (float((w * geodesic_path(At, Bt, F, K, bending_ratio=0.05 + 1e-6)).sum())
              - float((w * geodesic_path(At, Bt, F, K, bending_ratio=0.05 - 1e-6)).sum())) / 2e-6
    assert abs(fd - float(g_ratio)) <= 1e-5 * abs(fd)
