"""Per-face and per-edge parts of the shell energy (``nric.energies.element_energies``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import procedural_meshes

from nric import Topology, shapes
from nric.coords import to_nric
from nric.energies import QuadraticEnergy, ShellEnergy, element_energies
from nric.errors import InadmissibleNRICError

ENERGY_SETTINGS = {
    "default": {},
    "lame": dict(bending_weight=0.3, mu=0.7, lam=2.5, membrane_weight=1.3),
    "membrane_only": dict(bending_weight=0.0),
    "bending_only": dict(bending_weight=1.0, membrane_weight=0.0),
}


def _pair(name: str):
    V, F = procedural_meshes()[name]
    V = np.asarray(V, float)
    topo = Topology.from_faces(F)
    c = V.mean(0)
    Vd = shapes.twist(c + (V - c) * (1.0 + 0.2 * np.sin(2.0 * V[:, [0]])), 0.5, axis=2)
    return topo, V, torch.tensor(to_nric(V, topo)), torch.tensor(to_nric(Vd, topo))


@pytest.mark.parametrize("settings", sorted(ENERGY_SETTINGS))
@pytest.mark.parametrize("name", ["rolled_grid", "icosphere2", "torus"])
def test_element_sums_equal_the_energy_terms(name, settings):
    topo, _, z_ref, z_def = _pair(name)
    energy = ShellEnergy(topo, **ENERGY_SETTINGS[settings])
    parts = element_energies(energy, z_ref, z_def)
    terms = energy.terms(z_ref, z_def)
    assert parts["membrane"].shape == (topo.n_faces,) and parts["bending"].shape == (topo.n_edges,)
    for key in ("membrane", "bending"):
        total, expected = float(parts[key].sum()), float(terms[key])
        assert abs(total - expected) <= 1e-12 * max(abs(expected), 1e-300), (key, total, expected)
    assert np.all(parts["bending"].numpy()[topo.boundary_edges] == 0)
    if settings == "default":  # both terms carry energy: the test above compared non-trivial sums
        assert float(terms["membrane"]) > 0 and float(terms["bending"]) > 0


def test_batches_and_numpy_input():
    topo, V, z_ref, z_def = _pair("cylinder")
    energy = ShellEnergy(topo, bending_weight=0.1)
    Z = torch.stack([z_ref, z_def, 0.5 * (z_ref + z_def)])
    parts = element_energies(energy, Z[:-1].numpy(), Z[1:].numpy())  # the two steps of a path at once
    assert parts["membrane"].shape == (2, topo.n_faces) and parts["bending"].shape == (2, topo.n_edges)
    for b in range(2):
        single = element_energies(energy, Z[b], Z[b + 1])
        assert torch.allclose(parts["membrane"][b], single["membrane"], rtol=1e-13, atol=0)
        assert torch.allclose(parts["bending"][b], single["bending"], rtol=1e-13, atol=0)
    P = V[topo.faces]
    areas = 0.5 * np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
    assert np.allclose(parts["area_ref"][0].numpy(), areas, rtol=1e-10, atol=0)


def test_identical_shapes_have_zero_element_energies():
    topo, _, z_ref, _ = _pair("octahedron")
    parts = element_energies(ShellEnergy(topo, bending_weight=0.5), z_ref, z_ref)
    assert float(parts["membrane"].abs().max()) < 1e-14 and float(parts["bending"].abs().max()) == 0.0


def test_inadmissible_input_and_wrong_energy_are_refused():
    topo, _, z_ref, z_def = _pair("rolled_grid")
    energy = ShellEnergy(topo)
    bad = z_def.clone()
    bad[int(topo.face_edges[3, 0])] = 100.0  # breaks the triangle inequality of face 3
    with pytest.raises(InadmissibleNRICError, match="triangle inequality"):
        element_energies(energy, z_ref, bad)
    parts = element_energies(energy, z_ref, bad, check=False)
    assert not torch.isfinite(parts["membrane"]).all()
    with pytest.raises(TypeError, match="energy: expected a nric.energies.ShellEnergy, got QuadraticEnergy"):
        element_energies(QuadraticEnergy(topo), z_ref, z_def)
