"""The elastic mean: a repeated shape is its own mean, invariance under permutations and rigid motions of the
inputs, the KKT conditions checked independently of the solver, weights, bending weight, errors, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import nric
from nric import shapes
from nric.coords import to_nric
from nric.energies import ShellEnergy
from nric.errors import ConvergenceWarning, NRICError, TopologyMismatchError
from nric.integrability import Integrability
from nric.mean import mean_problem
from nric.regime import resolve_bending_weight, resolve_shapes_bending_weight, shapes_bending_ratio
from nric.space import ShapeSpace


def _rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))


@pytest.fixture(scope="module")
def poses():
    """A closed 42-vertex sphere bent three ways and twisted (interior vertices everywhere: 6 redundant rows)."""
    V, F = shapes.icosphere(1)
    return [shapes.bend(V, 0.5), shapes.bend(V, -0.3), shapes.twist(V, 0.6), shapes.bend(V, 0.4, axis=0)], F


@pytest.fixture(scope="module")
def mean(poses):
    P, F = poses
    return ShapeSpace(F).mean(P)


def _diag(V):
    return float(np.linalg.norm(V.max(0) - V.min(0)))


def test_mean_converges_and_reports(mean, poses):
    P, F = poses
    assert mean.success and mean.iterations >= 2 and mean.max_integrability_violation <= 1e-11
    assert mean.vertices.shape == P[0].shape and mean.z.shape == (2 * len(nric.Topology.from_faces(F).edges),)
    # The energy is the weighted sum of the per-input energies, each W[z_i, z] with the input undeformed.
    energy = ShellEnergy(nric.Topology.from_faces(F), bending_weight=mean.settings["bending_weight"])
    zV = torch.from_numpy(to_nric(mean.vertices, energy.topo))
    want = [float(energy.value(torch.from_numpy(to_nric(V, energy.topo)), zV)) for V in P]
    assert np.allclose(mean.input_energies, want, rtol=1e-12, atol=0)
    assert abs(mean.energy - np.mean(want)) <= 1e-12 * mean.energy
    assert np.allclose(mean.input_energies_membrane + mean.input_energies_bending, mean.input_energies, rtol=1e-12)
    report = mean.report()
    json.dumps(report, allow_nan=False)
    assert report["n_inputs"] == 4 and report["success"] and report["weights"] == [0.25] * 4
    assert set(report["wall_time_s"]) == {"setup", "optimisation", "reconstruction", "total"}
    assert report["settings"]["bending_weight_source"] == "default" and report["history"]
    # Lower than every input as the mean (each input's energy sum is that of a feasible point).
    Z = np.stack([to_nric(V, energy.topo) for V in P])
    for k in range(len(P)):
        with torch.no_grad():
            at_input = float(energy.value(torch.from_numpy(Z), torch.from_numpy(Z[k])[None]).mean())
        assert mean.energy < at_input


def test_mean_of_one_shape_repeated_is_that_shape(poses):
    P, F = poses
    V = P[0]
    space = ShapeSpace(F)
    moved = [V, V @ _rotation(1) + 0.3, V @ _rotation(2) - 1.0]  # the same shape, rigid motions apart
    skipped = space.mean(moved)
    assert skipped.success and skipped.iterations == 0 and "nothing to solve" in skipped.message
    assert skipped.solver is None and skipped.report()["solver"] is None
    assert np.abs(skipped.z - to_nric(V, space.topo)).max() <= 1e-14
    on_input = space.mean(moved, placement=1)
    assert np.abs(on_input.vertices - moved[1]).max() <= 1e-12 * _diag(V)
    # The mean's problem solved from a start elsewhere (the same star problem space.mean solves): the shape again.
    z = to_nric(V, space.topo)
    start = to_nric(shapes.jitter(shapes.bend(V, 0.3), 0.01, seed=4), space.topo)
    problem, x0 = mean_problem(space, np.stack([z, z, z]), np.full(3, 1 / 3), start, bending_weight=1e-3)
    assert problem.n == len(x0) and problem.hessian_pattern().shape == (len(x0), len(x0))  # one shape's size
    result = space.solve(problem, x0)
    assert result.success and result.stats.n_iterations > 0
    assert np.abs(problem.shapes(result.x)[-1].numpy() - z).max() <= 1e-9


def test_mean_invariant_under_permutation_and_rigid_motions(mean, poses):
    P, F = poses
    space = ShapeSpace(F)
    order = [2, 0, 3, 1]
    permuted = space.mean([P[k] for k in order])
    assert permuted.success
    assert np.abs(permuted.z - mean.z).max() <= 1e-10
    assert abs(permuted.energy - mean.energy) <= 1e-12 * mean.energy
    assert np.allclose(permuted.input_energies, mean.input_energies[order], rtol=1e-9)
    assert np.abs(permuted.vertices - mean.vertices).max() <= 1e-9 * _diag(P[0])  # placement: all inputs alike
    # Every input moved rigidly on its own: the same NRIC mean and energy.
    moved = [V @ _rotation(10 + k) + np.array([k, -2.0 * k, 0.5]) for k, V in enumerate(P)]
    rigid = space.mean(moved)
    assert rigid.settings["bending_weight"] == mean.settings["bending_weight"]
    assert np.abs(rigid.z - mean.z).max() <= 1e-10
    assert abs(rigid.energy - mean.energy) <= 1e-10 * mean.energy
    # Outside the unit-size band a bending ratio (mean edge lengths) keeps that for any size; the default weight
    # would follow the inputs' axis-aligned boxes there, as interpolate's does.
    large = space.mean([100 * V for V in P], bending_ratio=0.05)
    large_moved = space.mean([100 * V for V in moved], bending_ratio=0.05)
    assert large.settings["bending_weight"] == pytest.approx(large_moved.settings["bending_weight"], rel=1e-13)
    assert np.abs(large_moved.z - large.z).max() <= 1e-8 * 100
    # All inputs moved by one rigid motion: the mean moves with them.
    R, t = _rotation(20), np.array([0.2, 0.1, -3.0])
    together = space.mean([V @ R + t for V in P])
    assert np.abs(together.vertices - (mean.vertices @ R + t)).max() <= 1e-9 * _diag(P[0])


def _kkt_residual(z, Z_inputs, w, topo, bending_weight):
    """``(max |grad L|, max |grad f|, max |G|)`` at ``z`` by autograd of the shell energy and of the integrability
    values, with least-squares multipliers: nothing of the solver or of the problem classes."""
    energy = ShellEnergy(topo, bending_weight=bending_weight)
    constraints = Integrability(topo)
    E = topo.n_edges
    free = np.concatenate([np.arange(E), E + np.asarray(topo.interior_edges)])
    zt = torch.tensor(z, requires_grad=True)
    f = (torch.from_numpy(w) * energy.value(torch.from_numpy(Z_inputs), zt[None].expand(len(w), -1))).sum()
    (g,) = torch.autograd.grad(f, zt)
    J = torch.autograd.functional.jacobian(lambda x: constraints.values(x).reshape(-1), zt.detach())[:, free]
    g = g[free]
    lam = torch.linalg.lstsq(J.T, g[:, None], driver="gelsd").solution[:, 0]
    return (float((g - J.T @ lam).abs().max()), float(g.abs().max()),
            float(constraints.values(zt.detach()).abs().max()))


def test_mean_is_a_kkt_point_checked_independently(mean, poses):
    P, F = poses
    topo = nric.Topology.from_faces(F)
    Z = np.stack([to_nric(V, topo) for V in P])
    w = mean.weights
    residual, g_max, violation = _kkt_residual(mean.z, Z, w, topo, mean.settings["bending_weight"])
    assert violation <= 1e-11
    assert residual <= 1e-9 * g_max  # the solver's tolerance is 1e-8 relative to its start's gradient
    # The check can fail: the average of the inputs' NRIC (the start) is no KKT point, nor is an input.
    for z in (w @ Z, Z[0]):
        r, g, _ = _kkt_residual(z, Z, w, topo, mean.settings["bending_weight"])
        assert r >= 1e-4 * g


def test_weights_as_given(mean, poses):
    P, F = poses
    space = ShapeSpace(F)
    scaled = space.mean(P, [3.0] * 4)  # not normalised: the energy scales, the minimiser does not
    assert np.abs(scaled.z - mean.z).max() <= 1e-10 and abs(scaled.energy - 12 * mean.energy) <= 1e-10 * scaled.energy
    uneven = space.mean(P, [0.7, 0.1, 0.1, 0.1])
    without = space.mean(P[:3], [0.7, 0.1, 0.1])
    dropped = space.mean(P, [0.7, 0.1, 0.1, 0.0])  # a zero weight: that input does not count
    assert np.abs(dropped.z - without.z).max() <= 1e-10
    # More weight on input 0: the mean moves towards it.
    assert uneven.input_energies[0] < mean.input_energies[0]


@pytest.mark.parametrize("kwargs, name", [
    ({"weights": [1.0, -1.0, 1.0, 1.0]}, "weights"), ({"weights": [1.0]}, "weights"),
    ({"weights": [0.0] * 4}, "weights"), ({"weights": [np.nan, 1, 1, 1]}, "weights"),
    ({"start": "median"}, "start"), ({"placement": 4}, "placement"), ({"placement": "first"}, "placement"),
    ({"bending_weight": -1.0}, "bending_weight"), ({"mu": 0.0}, "mu"), ({"tol": -1.0}, "tol"),
    ({"max_iter": 0}, "max_iter"), ({"start": np.zeros((3, 3))}, "start"),
])
def test_option_errors_name_the_argument(poses, kwargs, name):
    P, F = poses
    with pytest.raises(NRICError) as info:
        ShapeSpace(F).mean(P, **kwargs)
    assert str(info.value).startswith(name + " ")


def test_input_errors(poses):
    P, F = poses
    space = ShapeSpace(F)
    with pytest.raises(NRICError, match="at least one shape"):
        space.mean([])
    with pytest.raises(TopologyMismatchError, match=r"shapes\[1\]"):
        space.mean([P[0], P[1][:-1]])
    bad = P[1].copy()
    bad[3, 0] = np.inf
    with pytest.raises(nric.MeshValidationError, match=r"shapes\[1\]: coordinates must be finite, vertex 3"):
        space.mean([P[0], bad])


def test_non_convergence_is_said(poses):
    P, F = poses
    with pytest.warns(ConvergenceWarning, match="mean: no convergence within 1 iterations"):
        r = ShapeSpace(F).mean(P, max_iter=1)
    assert not r.success and r.iterations == 1 and not r.report()["success"]


def test_bending_weight_of_several_shapes(poses):
    P, F = poses
    edges = nric.Topology.from_faces(F).edges
    A, B = 50 * P[0], 80 * P[1]  # outside the unit-size band: the weight depends on the sizes
    assert resolve_shapes_bending_weight([A, B], edges) == resolve_bending_weight(A, B, edges)
    many = [A, B, 60 * P[2], 0.5 * P[3] @ _rotation(3)]
    w, how = resolve_shapes_bending_weight(many, edges)
    assert how == "default" and w > 1e-3
    assert resolve_shapes_bending_weight(many[::-1], edges)[0] == w  # any order, the same bits
    # Translations change nothing (a rotation changes the axis-aligned boxes, as for interpolate's default).
    assert resolve_shapes_bending_weight([S + 7.0 * k for k, S in enumerate(many)], edges)[0] == pytest.approx(w, 1e-12)
    assert resolve_shapes_bending_weight(P, edges) == (1e-3, "default")
    w_r, how_r = resolve_shapes_bending_weight(many, edges, bending_ratio_=0.1)
    assert how_r == "from bending_ratio" and shapes_bending_ratio(w_r, many, edges) == pytest.approx(0.1, 1e-12)
    t, _ = resolve_shapes_bending_weight([torch.tensor(S, requires_grad=True) for S in many], edges)
    assert float(t.detach()) == pytest.approx(w, 1e-14) and t.requires_grad
    with pytest.raises(NRICError, match="not both"):
        resolve_shapes_bending_weight(many, edges, 1e-3, 0.1)
    with pytest.raises(NRICError, match="at least one shape"):
        resolve_shapes_bending_weight([], edges)
    # Above the unit-size band the default weight scales with the size^2: the mean of shapes 1000 times larger is
    # the mean, 1000 times larger (the energy 1e6 times).
    space = ShapeSpace(F)
    small, large = space.mean([10 * V for V in P[:3]]), space.mean([10000 * V for V in P[:3]])
    assert np.abs(large.vertices - 1000 * small.vertices).max() <= 1e-8 * 10000 * _diag(P[0])
    assert large.energy == pytest.approx(1e6 * small.energy, rel=1e-9)


def test_second_mean_of_a_pattern_reuses_the_analysis(poses, monkeypatch):
    from nric.optim import sqp

    P, F = poses
    calls = []
    order = sqp.nested_dissection_order
    monkeypatch.setattr(sqp, "nested_dissection_order", lambda *a, **k: calls.append(1) or order(*a, **k))
    space = ShapeSpace(F)
    space.mean(P[:3])
    space.mean(P[1:])  # the same number of inputs: the same pattern
    assert len(calls) == 1


def test_not_simply_connected_is_refined_in_positions():
    V, F = shapes.cylinder(8, 4)
    inputs = [shapes.bend(V, a) for a in (0.3, 0.6, 0.9)]
    with pytest.warns(UserWarning, match="not simply connected"):
        r = ShapeSpace(F).mean(inputs)
    assert r.success and "refined in positions" in r.message and r.report()["solver"] == "kkt+nodal"
    # Between the inputs: closer to the middle bend than the outer ones are.
    assert r.input_energies[1] < min(r.input_energies[0], r.input_energies[2])


# ------------------------------------------------------------------------------------------------- CLI
def test_cli_mean(tmp_path, poses, mean):
    from cli.main import main
    from nric.io import load_mesh, save_mesh

    P, F = poses
    files = []
    for k, V in enumerate(P):
        files.append(tmp_path / f"pose{k}.ply")
        save_mesh(files[-1], V, F)
    out = tmp_path / "m" / "mean.ply"
    assert main(["mean", *map(str, files), "--out", str(out), "--no-progress", "-q"]) == 0
    V, F_out = load_mesh(out)
    assert np.array_equal(F_out, F) and np.abs(V - mean.vertices).max() <= 1e-12 * _diag(V)
    report = json.loads((tmp_path / "m" / "mean.json").read_text())
    assert report["success"] and report["inputs"] == list(map(str, files)) and report["n_inputs"] == 4
    # An existing output is refused without --force; an input is never overwritten, even with it.
    assert main(["mean", *map(str, files), "--out", str(out), "-q"]) == 2
    assert main(["mean", *map(str, files), "--out", str(files[0]), "--force", "-q"]) == 2
    assert main(["mean", *map(str, files), "--out", str(out), "--weights", "1", "2", "-q"]) == 2
    assert main(["mean", *map(str, files), "--out", str(out), "--placement", "x", "-q"]) == 2
    assert main(["mean", *map(str, files), "--out", str(tmp_path / "bad.stl"), "-q"]) == 2
    # Non-convergence: exit 1, the mean and the report still written.
    other = tmp_path / "it1.ply"
    rep = tmp_path / "r" / "it1.json"
    rep.parent.mkdir()
    assert main(["mean", *map(str, files), "--out", str(other), "--max-iter", "1", "--report", str(rep), "-q"]) == 1
    assert other.exists() and not json.loads(rep.read_text())["success"]


def test_cli_mean_refuses_other_connectivity(tmp_path, poses, capsys):
    from cli.main import main
    from nric.io import save_mesh

    P, F = poses
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    save_mesh(a, P[0], F)
    save_mesh(b, P[1], F[:, [0, 2, 1]])
    assert main(["mean", str(a), str(b), "--out", str(tmp_path / "m.ply")]) == 2
    assert "must share connectivity" in capsys.readouterr().err
    assert not (tmp_path / "m.ply").exists()


# ------------------------------------------------------------------------------------------------ torch
@pytest.fixture(scope="module")
def sheets():
    """Three rolled 3 x 3 sheets, jittered (one interior vertex: a non-singular KKT matrix)."""
    V, F = shapes.grid(3, 3)
    P = np.stack([shapes.roll(V, a) for a in (0.2, 0.5, 0.8)])
    return P + 0.01 * np.random.default_rng(0).standard_normal(P.shape), F


def test_nn_elastic_mean_is_the_librarys(sheets, poses):
    from nric.nn import ElasticMean, elastic_mean

    for P, F in (sheets, (np.stack(poses[0][:3]), poses[1])):
        z = elastic_mean(torch.from_numpy(P), F)
        assert np.abs(z.numpy() - ShapeSpace(F).mean(P).z).max() <= 1e-9
    P, F = sheets
    w = np.array([0.5, 0.2, 0.3])
    z_w = ElasticMean(F)(torch.from_numpy(P), torch.from_numpy(w))
    assert np.abs(z_w.numpy() - ShapeSpace(F).mean(P, w).z).max() <= 1e-9
    # A batch equals a loop; NRIC inputs need a bending weight and then give the same mean.
    batch = torch.from_numpy(np.stack([P, P[::-1]]))
    zb = elastic_mean(batch, F)
    assert zb.shape == (2, z_w.shape[-1]) and (zb[0] - zb[1]).abs().max() <= 1e-9
    topo = nric.Topology.from_faces(F)
    Z = torch.from_numpy(to_nric(P, topo))
    with pytest.raises(ValueError, match="bending_weight= or bending_ratio="):
        elastic_mean(Z, F)
    assert (elastic_mean(Z, F, bending_weight=1e-3) - zb[0]).abs().max() <= 1e-9
    z32 = elastic_mean(torch.from_numpy(P).float(), F)
    assert z32.dtype == torch.float32 and (z32.double() - zb[0]).abs().max() <= 1e-5
    with pytest.raises(ValueError, match=r"weights: expected shape \(\.\.\., 3\)"):
        elastic_mean(torch.from_numpy(P), F, torch.ones(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="inputs: expected"):
        elastic_mean(torch.zeros(3, 5, 3, dtype=torch.float64), F)


def test_nn_gradcheck_in_positions_and_weights(sheets):
    """torch.autograd.gradcheck (finite differences of re-solved means) in the weights and in three directions of
    one input's positions."""
    from nric.nn import elastic_mean

    P, F = sheets
    Pt = torch.from_numpy(P)
    # Two random projections of z: every entry of the Jacobian is still checked against the differences.
    U = torch.from_numpy(np.random.default_rng(7).standard_normal((2, 2 * nric.Topology.from_faces(F).n_edges)))
    w = torch.tensor([0.2, 0.3, 0.5], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda w_: U @ elastic_mean(Pt, F, w_), (w,), rtol=1e-5, atol=1e-8)
    D = torch.from_numpy(np.random.default_rng(1).standard_normal((3, *P.shape[1:])))
    a = torch.zeros(3, dtype=torch.float64, requires_grad=True)

    def moved(a_):
        first = Pt[0] + torch.einsum("k,kvj->vj", a_, D)
        return U @ elastic_mean(torch.cat([first[None], Pt[1:]]), F)

    assert torch.autograd.gradcheck(moved, (a,), rtol=1e-5, atol=1e-8)


@pytest.mark.slow
def test_nn_gradcheck_every_coordinate(sheets):
    from nric.nn import elastic_mean

    P, F = sheets
    Pt = torch.from_numpy(P)
    a = Pt[0].clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda a_: elastic_mean(torch.stack([a_, Pt[1], Pt[2]]), F), (a,), rtol=1e-5,
                                    atol=1e-8)


def test_nn_closed_surface_and_size_dependent_weight(poses):
    """A closed surface (six redundant constraints) in millimetres (the default weight depends on the inputs):
    directional derivatives against central differences of re-solved means."""
    from nric.nn import elastic_mean

    P, F = poses
    X = torch.tensor(100 * np.stack(P[:3]), requires_grad=True)
    z = elastic_mean(X, F)
    w = torch.randn(z.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    (g,) = torch.autograd.grad((w * z).sum(), X)
    rng = np.random.default_rng(6)
    h = 1e-5
    for _ in range(2):  # random directions
        d = torch.from_numpy(rng.standard_normal(X.shape))
        with torch.no_grad():
            fd = (float((w * elastic_mean(X + h * d, F)).sum()) - float((w * elastic_mean(X - h * d, F)).sum())) / (2 * h)
        assert abs(fd - float((g * d).sum())) <= 1e-5 * abs(fd)


def test_poses_far_apart_converge_from_the_default_start():
    """A limb bent by 0, 45 and 135 degrees: from the average of the NRIC (the reference code's start) the solver
    was measured not to converge in 100 iterations; the default start (the medoid) converges."""
    import nric
    from nric import shapes

    V, F = shapes.capsule(n_around=16, n_rings=24, radius=0.25, length=2.0)
    poses = [shapes.bend_limb(V, np.radians(a), joint=1.0, width=0.6, towards=0) for a in (0, 45, 135)]
    result = nric.ShapeSpace(F).mean(poses)
    assert result.success, result.message
    assert result.settings["start"] == "medoid"
    assert result.max_integrability_violation <= 1e-9
