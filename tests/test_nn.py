"""The torch modules: NRIC as parameters, differentiable reconstruction and energies, geodesic solve."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import load_shared, procedural_meshes

from nric.geodesic import interpolate
from nric.nn import DiscreteGeodesic, NRICMap, NRICShape, ShellEnergyModule


@pytest.fixture(scope="module")
def plate():
    A, F = load_shared("plate/plate121_rolledA.ply")
    B, _ = load_shared("plate/plate121_rolledB.ply")
    return A, B, F


def test_shape_round_trip_and_gradients():
    V, F = procedural_meshes()["octahedron"]
    shape = NRICShape(V, F)
    assert torch.allclose(shape().detach(), torch.from_numpy(V), atol=1e-12)
    assert shape.integrability().abs().max() <= 1e-12
    # forward is differentiable in the NRIC parameters; check against finite differences.
    z0 = shape.z.detach().clone()
    torch.autograd.gradcheck(lambda z: _reconstruct(shape, z), (z0.clone().requires_grad_(),))


def _reconstruct(shape, z):
    from nric.reconstruct import reconstruct_frames

    return reconstruct_frames(z, shape.topo, like=shape.anchor)


def test_modules_match_functions(plate):
    A, B, F = plate
    nmap = NRICMap(F)
    zA, zB = nmap(torch.from_numpy(A)), nmap(torch.from_numpy(B))
    W = ShellEnergyModule(F)(zA, zB)
    from nric.energies import shell_energy

    assert W.item() == pytest.approx(shell_energy(zA.numpy(), zB.numpy(), nmap.topo), rel=1e-14)
    with pytest.raises(Exception):
        ShellEnergyModule(F)(zA, torch.cat([-zB[:1], zB[1:]]))  # negative length: refused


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


def test_float32_stays_float32(plate):
    A, B, F = plate
    geo = DiscreteGeodesic(A, B, F, 3).float()
    assert geo().dtype == torch.float32 and geo.integrability().dtype == torch.float32
    geo.solve()  # solved in float64 on the CPU, written back in float32
    assert geo.z_inner.dtype == torch.float32


def test_state_dict_round_trip(plate):
    A, B, F = plate
    geo = DiscreteGeodesic(A, B, F, 3)
    geo.solve()
    other = DiscreteGeodesic(A, B, F, 3)
    other.load_state_dict(geo.state_dict())
    assert torch.equal(other.z_inner, geo.z_inner)


def test_bad_arguments(plate):
    A, B, F = plate
    with pytest.raises(ValueError, match="n_steps"):
        DiscreteGeodesic(A, B, F, 1)
