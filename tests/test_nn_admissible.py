"""Admissible learnable NRIC: valid triangles for any parameter value, finite gradients, the Adam fit of the issue."""

from __future__ import annotations

import pytest
import torch
from conftest import REPO, load_shared, procedural_meshes

from nric import shapes
from nric.io import load_mesh
from nric.coords import nric_map
from nric.integrability import triangle_inequality_margins
from nric.nn import NRICShape, admissible_lengths, length_box, length_parameters
from nric.reconstruct import reconstruct_frames
from nric.topology import Topology


def _reference(name="rolled_grid"):
    V, F = procedural_meshes()[name]
    topo = Topology.from_faces(F)
    lengths = nric_map(torch.from_numpy(V), topo)[: topo.n_edges]
    return V, F, topo, lengths


@pytest.mark.parametrize("scale", [0.1, 3.0, 1e3, 1e8])
def test_every_parameter_value_gives_valid_triangles(scale):
    _, _, topo, l0 = _reference("icosphere2")
    box = length_box(l0, topo)
    g = torch.Generator().manual_seed(int(scale) % 1000)
    u = scale * torch.randn(16, topo.n_edges, generator=g, dtype=torch.float64)
    u[0] = scale  # every length pushed to its upper bound, and below to its lower bound
    u[1] = -scale
    u = u.requires_grad_()
    lengths = admissible_lengths(u, l0, box)
    z = torch.cat([lengths, torch.zeros_like(lengths)], -1)
    margins = triangle_inequality_margins(z, topo)
    assert bool((margins > 0).all())
    lengths.sum().backward()
    assert torch.isfinite(u.grad).all()


def test_box_is_identity_to_first_order_and_inverts():
    _, _, topo, l0 = _reference()
    box = length_box(l0, topo)
    assert bool((box > 0).all())
    u = 1e-4 * torch.randn(topo.n_edges, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    lengths = admissible_lengths(u, l0, box)
    # w tanh(u / w) = u - u^3 / (3 w^2) + ...: the identity to third order.
    assert bool(((torch.log(lengths / l0) - u).abs() <= u.abs() ** 3 / (3 * box**2) + 1e-15).all())
    assert (length_parameters(lengths, l0, box) - u).abs().max() <= 1e-15
    with pytest.raises(ValueError, match=r"lengths: edge \d+ is outside the admissible box"):
        length_parameters(l0 * torch.exp(1.01 * box / 0.9), l0, box)


def test_admissible_map_gradcheck_and_gradgradcheck():
    _, _, topo, l0 = _reference("octahedron")
    box = length_box(l0, topo)
    u = (0.3 * torch.randn(topo.n_edges, dtype=torch.float64, generator=torch.Generator().manual_seed(2)))
    u.requires_grad_()
    assert torch.autograd.gradcheck(lambda u: admissible_lengths(u, l0, box), (u,))
    assert torch.autograd.gradgradcheck(lambda u: admissible_lengths(u, l0, box), (u,))


def test_box_rejects_bad_input():
    _, _, topo, l0 = _reference("octahedron")
    bad = l0.clone()
    bad[topo.face_edges[2, 0]] = 10.0
    with pytest.raises(ValueError, match=r"reference_lengths: face \d+ .* has no positive triangle-inequality margin"):
        length_box(bad, topo)
    with pytest.raises(ValueError, match=r"fraction: expected a number in \(0, 1\)"):
        length_box(l0, topo, fraction=1.0)


def test_raw_parametrisation_gives_finite_gradients_past_a_violated_triangle():
    """The failure of the issue: a violated triangle must not make a finite forward with a NaN backward."""
    V, F = shapes.grid(3, 3)
    topo = Topology.from_faces(F)
    z = nric_map(torch.from_numpy(V), topo)
    e = int(topo.face_edges[4, 0])
    z[e] = 3.0  # far beyond the other two sides of its faces
    z.requires_grad_()
    X = reconstruct_frames(z, topo, like=torch.from_numpy(V))
    assert torch.isfinite(X).all()
    (X ** 2).sum().backward()
    assert torch.isfinite(z.grad).all()


def test_rebase_moves_the_reference_and_keeps_the_shape():
    V, F, _, _ = _reference()
    shape = NRICShape(V, F)
    with torch.no_grad():
        shape.length_params.add_(0.05 * torch.randn(shape.length_params.shape, dtype=torch.float64))
    before = shape().detach().clone()
    lengths = shape.lengths.detach().clone()
    shape.rebase()
    assert bool((shape.length_params == 0).all())
    assert (shape.reference_lengths - lengths).abs().max() == 0
    assert (shape() - before).abs().max() <= 1e-14


DATA = REPO / "data"


def _adam_fit(A, B, F, steps=1000):
    """The README's fit: NRICShape(A) to B, Adam lr 1e-3, loss |shape() - B|^2 + 10 |G|^2; the losses."""
    shape = NRICShape(A, F)
    target = torch.from_numpy(B)
    opt = torch.optim.Adam(shape.parameters(), lr=1e-3)
    losses = []
    for _ in range(steps):
        opt.zero_grad()
        loss = (shape() - target).pow(2).sum() + 10.0 * shape.integrability().pow(2).sum()
        loss.backward()
        assert all(torch.isfinite(p.grad).all() for p in shape.parameters())
        opt.step()
        losses.append(loss.item())
    return shape, losses


def test_adam_fit_rolled_plate_runs_1000_steps_with_finite_gradients():
    """plate121_rolledA (a tube along y) to rolledB (a tube along x): 180 dihedrals change by 0.63 rad."""
    A, F = load_shared("plate/plate121_rolledA.ply")
    B, _ = load_shared("plate/plate121_rolledB.ply")
    shape, losses = _adam_fit(A, B, F)
    z = shape.z.detach()
    assert bool((triangle_inequality_margins(z, shape.topo) > 0).all())
    # B's NRIC integrated from A's seed face give B turned by 176 degrees: the learnable placement turns it
    # back. Without it (placement=False) the fit stalls at 22 % of the initial loss (19.5 -> 4.2); a placement
    # alone reaches 7.4 %; integrating from the dual graph's centre with dihedrals in units of diag / mean
    # edge length reaches 5.9e-4 of it (measured).
    assert losses[0] == pytest.approx(19.503051132308, rel=1e-9)
    assert losses[-1] <= 0.01 * losses[0]
    assert all(b <= a * (1 + 1e-3) for a, b in zip(losses[::50], losses[50::50]))  # decreasing, 50 steps apart


def test_readme_fit_reaches_one_percent_of_its_initial_loss():
    """The README's snippet as written (data/plate, Adam lr 1e-3), run for 1000 steps."""
    A, F = load_mesh(DATA / "plate" / "plate_rolledA.ply")
    B, _ = load_mesh(DATA / "plate" / "plate_rolledB.ply")
    shape, losses = _adam_fit(A, B, F)
    assert losses[-1] <= 0.01 * losses[0]  # measured: 1.2e-3 of it
    assert shape.rotation_params.abs().max() > 0  # the placement took part
