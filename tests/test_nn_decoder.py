"""NRICDecoder: round trips, tree independence of the least squares, implicit gradients (gradcheck and
gradgradcheck), batches, dtypes, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import bbox_diagonal, procedural_meshes, rigid_align

from nric import shapes
from nric.coords import nric_map
from nric.errors import InadmissibleNRICError
from nric.nn import NRICDecoder, NRICMap
from nric.topology import Topology


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))


def _noisy_nric(V, F, scale, seed=0):
    """NRIC of ``V`` with relative noise on the lengths and absolute noise on the interior angles."""
    topo = Topology.from_faces(F)
    z = nric_map(torch.from_numpy(V), topo)
    rng = np.random.default_rng(seed)
    E = topo.n_edges
    noise = torch.from_numpy(rng.standard_normal(z.shape))
    out = z.clone()
    out[:E] *= 1 + scale * noise[:E]
    out[E + topo.interior_edges] += scale * noise[E + topo.interior_edges]
    return out


def _small_sheet(seed=0):
    V, F = shapes.grid(2, 2)
    V = shapes.roll(V, 0.2) + 0.02 * np.random.default_rng(seed).standard_normal(V.shape)
    return V, F


@pytest.mark.parametrize("method", ["frames", "least_squares", "auto"])
def test_decoder_of_nric_map_reproduces_the_mesh(procedural_mesh, method):
    _, V, F = procedural_mesh
    moved = V @ _rotation(4).T + np.array([0.3, -1.0, 2.0])
    z = NRICMap(F)(torch.from_numpy(moved))
    decoder = NRICDecoder(F, reference=V, method=method)
    out = decoder(z).numpy()
    diag = bbox_diagonal(V)
    assert np.abs(out - V).max() <= 1e-9 * diag  # placed like the reference: V itself
    comp = Topology.from_faces(F).vertex_components
    for c in np.unique(comp):  # up to a rigid motion of each component, also the moved copy
        m = comp == c
        assert np.abs(rigid_align(out[m], moved[m]) - moved[m]).max() <= 1e-9 * diag


def test_canonical_placement_without_reference():
    V, F = procedural_meshes()["icosphere2"]
    out = NRICDecoder(F, method="frames")(NRICMap(F)(torch.from_numpy(V))).numpy()
    assert np.abs(rigid_align(out, V) - V).max() <= 1e-9 * bbox_diagonal(V)
    seed = Topology.from_faces(F).faces[0]
    assert np.abs(out[seed[2]]).max() <= 1e-15  # seed face's node 2 at the origin, node 1 on +x
    assert abs(out[seed[1], 1]) <= 1e-15 and abs(out[seed[1], 2]) <= 1e-15 and out[seed[1], 0] > 0


def test_least_squares_does_not_depend_on_the_spanning_tree():
    V, F = procedural_meshes()["rolled_grid"]
    z = _noisy_nric(V, F, 0.02)
    topo = Topology.from_faces(F)
    other_seed = topo.n_faces - 1
    X0 = NRICDecoder(F, reference=V)(z).numpy()
    X1 = NRICDecoder(F, reference=V, seed_face=other_seed)(z).numpy()
    diag = bbox_diagonal(V)
    assert np.abs(rigid_align(X1, X0) - X0).max() <= 1e-9 * diag
    F0 = NRICDecoder(F, reference=V, method="frames")(z).numpy()
    F1 = NRICDecoder(F, reference=V, method="frames", seed_face=other_seed)(z).numpy()
    assert np.abs(rigid_align(F1, F0) - F0).max() > 1e-3 * diag  # the tree reconstruction does depend on it


def test_least_squares_is_a_stationary_point_of_the_fit():
    V, F = procedural_meshes()["cylinder"]
    z = _noisy_nric(V, F, 0.03)
    decoder = NRICDecoder(F, reference=V)
    X = decoder(z).requires_grad_()
    from nric.nn.decoder import _LeastSquaresFit

    fit = _LeastSquaresFit(decoder.topo, decoder._weights, decoder.bending_weight, None, decoder._seed_vertices,
                           100, "auto")
    phi = fit.objective(X.reshape(-1), (z,))
    (g,) = torch.autograd.grad(phi, X)
    assert phi.item() > 1e-6  # the noisy NRIC are not a mesh's
    assert g.abs().max() <= 1e-12 * max(1.0, phi.item())


def test_least_squares_gradcheck_and_gradgradcheck():
    V, F = _small_sheet()
    z = _noisy_nric(V, F, 0.02).requires_grad_()
    decoder = NRICDecoder(F, reference=V)
    assert torch.autograd.gradcheck(decoder, (z,))
    assert torch.autograd.gradgradcheck(decoder, (z,))


def test_frames_gradcheck_and_gradgradcheck():
    V, F = procedural_meshes()["octahedron"]
    z = _noisy_nric(V, F, 0.02).requires_grad_()
    decoder = NRICDecoder(F, reference=V, method="frames")
    assert torch.autograd.gradcheck(decoder, (z,))
    assert torch.autograd.gradgradcheck(decoder, (z,))


def test_inadmissible_input_finite_with_frames_and_named_by_least_squares():
    V, F = _small_sheet()
    z = NRICMap(F)(torch.from_numpy(V))
    topo = Topology.from_faces(F)
    e = int(topo.face_edges[3, 0])
    z[e] = 1.1 * (z[topo.face_edges[3, 1]] + z[topo.face_edges[3, 2]])  # a triangle inequality fails
    zz = z.clone().requires_grad_()
    out = NRICDecoder(F, reference=V, method="frames")(zz)
    assert torch.isfinite(out).all()
    out.pow(2).sum().backward()
    assert torch.isfinite(zz.grad).all()
    for decoder in (NRICDecoder(F, reference=V), NRICDecoder(F, reference=V, method="frames", check=True)):
        with pytest.raises(InadmissibleNRICError, match=r"triangle inequality fails at face 3 "):
            decoder(z)


def test_batch_equals_loop_and_auto_splits_the_batch():
    V, F = procedural_meshes()["rolled_grid"]
    z_exact = NRICMap(F)(torch.from_numpy(V))
    Z = torch.stack([_noisy_nric(V, F, 0.01, seed=1), z_exact, _noisy_nric(V, F, 0.02, seed=2)]).reshape(3, 1, -1)
    for method in ("least_squares", "frames", "auto"):
        decoder = NRICDecoder(F, reference=V, method=method)
        batched = decoder(Z)
        assert batched.shape == (3, 1, len(V), 3)
        loop = torch.stack([decoder(z) for z in Z.reshape(3, -1)])
        assert (batched.reshape(3, -1, 3) - loop).abs().max() <= 1e-12
    auto = NRICDecoder(F, reference=V, method="auto")(Z).reshape(3, -1, 3)
    lsq = NRICDecoder(F, reference=V)(Z).reshape(3, -1, 3)
    frames = NRICDecoder(F, reference=V, method="frames")(Z).reshape(3, -1, 3)
    # Each item decoded the way its residual asks for (the least squares may take another path to the same
    # fit when run on a sub-batch, so agreement is to rounding, not bit for bit).
    assert torch.equal(auto[1], frames[1])
    torch.testing.assert_close(auto[[0, 2]], lsq[[0, 2]], rtol=0, atol=1e-12)


def test_float32_within_1e5_and_kept():
    V, F = procedural_meshes()["rolled_grid"]
    z = _noisy_nric(V, F, 0.01)
    for method in ("least_squares", "frames"):
        decoder = NRICDecoder(F, reference=V, method=method)
        out64 = decoder(z)
        out32 = decoder(z.float())
        assert out32.dtype == torch.float32
        assert (out32.double() - out64).abs().max() <= 1e-5 * out64.abs().max()


def test_bad_arguments():
    V, F = _small_sheet()
    with pytest.raises(ValueError, match="reference: method 'least_squares' needs a reference mesh"):
        NRICDecoder(F)
    with pytest.raises(ValueError, match="method: expected one of"):
        NRICDecoder(F, reference=V, method="tree")
    with pytest.raises(ValueError, match=r"reference: expected shape \(n_vertices=9, 3\)"):
        NRICDecoder(F, reference=V[:, :2])
    with pytest.raises(ValueError, match=r"bending_weight: expected a finite number > 0"):
        NRICDecoder(F, reference=V, bending_weight=0.0)
    decoder = NRICDecoder(F, reference=V)
    with pytest.raises(ValueError, match=r"z: expected shape \(\.\.\., 2 \* n_edges = 32\)"):
        decoder(torch.zeros(5, dtype=torch.float64))
    with pytest.raises(TypeError, match="z: expected a floating-point tensor"):
        decoder(np.zeros(32))


def test_auto_tolerance_follows_the_dtype(monkeypatch):
    """Integrable float32 NRIC (a mesh's, rounded) take frames under "auto"; float64 keeps 1e-8."""
    from nric.integrability import Integrability
    from nric.nn.decoder import INTEGRABLE_TOL, integrable_tolerance

    assert integrable_tolerance(torch.float64) == INTEGRABLE_TOL == 1e-8
    V, F = procedural_meshes()["rolled_grid"]
    Vt = torch.from_numpy(V)
    z32 = NRICMap(F)(Vt.float())
    residual = float(Integrability(Topology.from_faces(F)).values(z32).abs().max())
    assert residual > INTEGRABLE_TOL  # float32 rounding alone is above the float64 tolerance
    assert residual <= 1e-2 * integrable_tolerance(torch.float32)  # and far below the float32 one
    noisy32 = _noisy_nric(V, F, 0.01).float()
    decoder = NRICDecoder(F, reference=V, method="auto")
    solved = []
    original = NRICDecoder._least_squares_one
    monkeypatch.setattr(NRICDecoder, "_least_squares_one", lambda self, z: solved.append(z) or original(self, z))
    out = decoder(torch.stack([z32, noisy32]))
    assert len(solved) == 1 and torch.equal(solved[0], noisy32)  # only the non-integrable item is solved
    assert out.dtype == torch.float32
    assert torch.equal(out[0], decoder.frames(z32))
    assert (out[0].double() - Vt).abs().max() <= 1e-5 * bbox_diagonal(V)
    with pytest.raises(ValueError, match="integrable_tol: expected a finite number >= 0 or None"):
        NRICDecoder(F, reference=V, method="auto", integrable_tol=-1.0)
