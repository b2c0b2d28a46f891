"""Extrapolation (the discrete exponential map) and the logarithm: nric.calculus, ShapeSpace.extrapolate / .log,
``nric extrapolate`` and the differentiable nric.nn.extrapolate.

The identities are checked on geodesics converged to the precision floor (``log``'s ``tol=1e-10``, past which
Newton's last, quadratic, iteration lands on the floor): the exponential map amplifies what the geodesic leaves, so
a loosely converged geodesic would not be shot back. The bound is ``1e-8 x`` the bounding-box diagonal (vertices
after rigid alignment); measured: 4e-15 (plate, K = 4), 3e-15 (closed bar, K = 3), 5e-14 (square4, K = 4).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import REPO, SHARED_DATA, bbox_diagonal, rigid_align

import nric
from nric import shapes
from nric.calculus import ExtrapolationResult, StepSolver, extrapolate
from nric.errors import ConvergenceWarning, NRICError
from nric.io import load_meshes

BOUND = 1e-8  # x bounding-box diagonal: the acceptance bound of issue 18
BENDING = 1e-3


def _case(a, b, K):
    (A, B), F = load_meshes([a, b])
    space = nric.ShapeSpace(F, bending_weight=BENDING)
    v, path = space.log(A, B, K, return_path=True)
    assert path.success, path.message
    return {"A": A, "B": B, "F": F, "K": K, "space": space, "path": path, "v": v,
            "diag": bbox_diagonal(A)}


@pytest.fixture(scope="module")
def plate():
    return _case(REPO / "data/plate/plate_rolledA.ply", REPO / "data/plate/plate_rolledB.ply", 4)


@pytest.fixture(scope="module")
def bar():
    """Closed: six redundant integrability conditions per shape."""
    return _case(REPO / "data/bar/bar_straight.ply", REPO / "data/bar/bar_twisted.ply", 3)


@pytest.fixture(scope="module")
def square():
    a, b = SHARED_DATA / "simple/square4.ply", SHARED_DATA / "simple/square4_bent.ply"
    if not a.exists():
        pytest.skip(f"shared data not available: {a}")
    return _case(a, b, 4)


def _vertex_error(V, W, diag):
    return float(np.abs(rigid_align(V, W) - W).max()) / diag


# ---------------------------------------------------------------------------------------------- identities
@pytest.mark.parametrize("name", ["plate", "bar", "square"])
def test_extrapolating_the_first_two_shapes_reproduces_the_geodesic(name, request):
    c = request.getfixturevalue(name)
    path = c["path"]
    res = c["space"].extrapolate(c["A"], path.vertices[1], c["K"])
    assert isinstance(res, ExtrapolationResult)
    assert res.success, res.message
    assert res.z.shape == path.z.shape and res.vertices.shape == path.vertices.shape
    assert np.array_equal(res.vertices[0], c["A"]) and np.array_equal(res.vertices[1], path.vertices[1])
    for k in range(2, c["K"] + 1):
        assert _vertex_error(res.vertices[k], path.vertices[k], c["diag"]) <= BOUND, k
    # the last shape is B itself, up to a rigid motion
    assert _vertex_error(res.vertices[-1], c["B"], c["diag"]) <= BOUND
    assert res.max_integrability_violation <= 1e-11
    assert [s["step"] for s in res.steps] == list(range(2, c["K"] + 1))
    assert all(s["converged"] and 1 <= s["iterations"] <= 8 for s in res.steps)


@pytest.mark.parametrize("name", ["plate", "bar", "square"])
def test_shooting_with_the_logarithm_returns_B(name, request):
    c = request.getfixturevalue(name)
    v, K = c["v"], c["K"]
    assert v.shape == (2 * c["space"].topo.n_edges,)
    # the convention: v = K (z_1 - z_0) of the geodesic
    assert np.allclose(c["path"].z[0] + v / K, c["path"].z[1], rtol=0, atol=1e-14)
    res = c["space"].extrapolate(c["A"], n_steps=K, variation=v)
    assert res.success, res.message
    assert res.settings["first_step"] == "variation"
    assert _vertex_error(res.vertices[-1], c["B"], c["diag"]) <= BOUND
    assert np.abs(res.z[-1] - c["path"].z[-1]).max() <= BOUND * c["diag"]
    # frame 1 is placed against A: it lies where the geodesic's first inner shape would be, up to the placement
    assert _vertex_error(res.vertices[1], c["path"].vertices[1], c["diag"]) <= BOUND


def test_extrapolation_beyond_the_geodesic_continues_it_smoothly(plate):
    """Past B the shapes go on with the same step energy to first order, and frames move continuously."""
    path = plate["path"]
    res = extrapolate(plate["space"], plate["A"], path.vertices[1], 2 * plate["K"])
    assert res.success, res.message
    w = res.step_energies
    assert np.all(np.abs(w / w[0] - 1) < 0.05)  # a discrete geodesic: nearly constant speed
    jumps = np.abs(np.diff(res.vertices, axis=0)).max(axis=(1, 2))
    assert jumps.max() <= 1.5 * jumps.min()  # no frame jumps out of the sequence


def test_zero_velocity_and_a_rigid_motion_stay_at_the_shape(plate):
    """A1 = A (no velocity) or a rigid motion of A (the same NRIC): every shape is A's, up to its placement."""
    space, A = plate["space"], plate["A"]
    for A1 in (A, A @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]).T + 0.5):
        res = space.extrapolate(A, A1, 3)
        assert res.success, res.message
        assert np.abs(res.z - res.z[0]).max() <= 1e-12
        assert all(_vertex_error(V, A, plate["diag"]) <= BOUND for V in res.vertices)


def test_one_step_is_the_two_given_shapes(plate):
    res = plate["space"].extrapolate(plate["A"], plate["B"], 1)
    assert res.success and res.iterations == 0 and res.steps == []
    assert np.array_equal(res.vertices, np.stack([plate["A"], plate["B"]]))
    assert res.step_energies.shape == (1,)


# ---------------------------------------------------------------------------------------------- step internals
def test_redundant_conditions_are_six_per_closed_component_and_the_rest_independent():
    V_oct, F_oct = shapes.octahedron()
    V_ico, F_ico = shapes.icosphere(1)
    V = np.concatenate([V_oct, V_ico * 0.7 + 3.0])
    F = np.concatenate([F_oct, F_ico + len(V_oct)])
    space = nric.ShapeSpace(F, bending_weight=BENDING)
    stepper = StepSolver(space, space.energy(BENDING))
    assert stepper.n_redundant == 12
    _, J = stepper.constraint_jacobian(nric.to_nric(V, space.topo))
    drop = stepper.redundant_rows(J)
    assert len(drop) == 12
    s_all = np.linalg.svd(J.toarray(), compute_uv=False)
    keep = np.setdiff1d(np.arange(J.shape[0]), drop)
    s_keep = np.linalg.svd(J[keep].toarray(), compute_uv=False)
    assert s_all[-12] / s_all[0] < 1e-12  # the full Jacobian is rank deficient by 12 ...
    assert s_keep[-1] / s_keep[0] > 1e-6  # ... the kept rows are independent
    # a surface with boundary has none
    _, Fg = shapes.grid(4, 4)
    assert StepSolver(nric.ShapeSpace(Fg), space.energy(BENDING)).n_redundant == 0


def test_a_step_that_does_not_converge_stops_with_success_false_and_no_garbage(plate):
    path = plate["path"]
    with pytest.warns(ConvergenceWarning, match="step 2"):
        res = extrapolate(plate["space"], plate["A"], path.vertices[1], 4, max_iter=1)
    assert not res.success and "step 2" in res.message and "did not converge" in res.message
    assert len(res.z) == 2 and len(res.vertices) == 2  # only the shapes before the failed step
    assert len(res.steps) == 1 and not res.steps[0]["converged"]
    assert np.all(np.isfinite(res.vertices))
    json.dumps(res.report(), allow_nan=False)


def test_a_variation_off_the_constraints_is_projected_first(plate):
    rng = np.random.default_rng(3)
    topo = plate["space"].topo
    v = plate["v"].copy()
    v[: topo.n_edges] += 1e-3 * rng.standard_normal(topo.n_edges) * v[: topo.n_edges].std()
    res = extrapolate(plate["space"], plate["A"], n_steps=2, variation=v)
    assert res.success, res.message
    proj = res.settings["first_step_projection"]
    assert proj["violation_before"] > 1e-9 and proj["violation_after"] <= 1e-11
    assert res.max_integrability_violation <= 1e-11


def test_float32_positions_are_accepted(square):
    A32 = square["A"].astype(np.float32)
    A1 = square["path"].vertices[1].astype(np.float32)
    res = square["space"].extrapolate(A32, A1, 2)
    assert res.success and res.vertices.dtype == np.float64 and res.z.dtype == np.float64


def test_report_is_plain_json(plate):
    res = plate["space"].extrapolate(plate["A"], plate["path"].vertices[1], 2)
    rep = json.loads(json.dumps(res.report(), allow_nan=False))
    assert rep["method"] == "extrapolate" and rep["n_steps"] == 2 and rep["n_steps_taken"] == 2
    assert rep["success"] is True and rep["settings"]["bending_weight"] == BENDING
    assert set(rep["steps"][0]) == {"step", "iterations", "factorizations", "optimality", "violation", "energy", "converged", "time"}


# ---------------------------------------------------------------------------------------------- errors
def test_errors_name_the_argument(plate):
    space, A, A1 = plate["space"], plate["A"], plate["path"].vertices[1]
    with pytest.raises(NRICError, match="A1, variation"):
        space.extrapolate(A, n_steps=2)
    with pytest.raises(NRICError, match="A1, variation"):
        space.extrapolate(A, A1, 2, variation=plate["v"])
    with pytest.raises(NRICError, match="^n_steps"):
        space.extrapolate(A, A1, 0)
    with pytest.raises(NRICError, match="^n_steps"):
        space.extrapolate(A, A1)
    with pytest.raises(NRICError, match="^tol must"):
        space.extrapolate(A, A1, 2, tol=-1.0)
    with pytest.raises(NRICError, match="^max_iter"):
        space.extrapolate(A, A1, 2, max_iter=0)
    with pytest.raises(NRICError, match="^variation: expected"):
        space.extrapolate(A, n_steps=2, variation=plate["v"][:-1])
    with pytest.raises(NRICError, match="^variation: the first step"):
        space.extrapolate(A, n_steps=1, variation=-10 * np.abs(plate["v"]) - 1.0)
    with pytest.raises(nric.MeshValidationError, match="A1 has 120"):
        space.extrapolate(A, A1[:-1], 2)
    with pytest.raises(nric.MeshValidationError, match="^A1: coordinates must be finite"):
        space.extrapolate(A, np.where(np.arange(len(A1))[:, None] == 3, np.nan, A1), 2)


def test_not_simply_connected_meshes_are_refused():
    V, F = shapes.cylinder(8, 3)
    with pytest.raises(NRICError, match="simply connected"):
        nric.ShapeSpace(F).extrapolate(V, V, 2)


# ---------------------------------------------------------------------------------------------- CLI
def test_cli_writes_frames_and_report(plate, tmp_path, capsys):
    from test_cli import assert_one_line_error, run

    from nric.io import load_mesh, save_mesh

    a1 = tmp_path / "a1.ply"
    save_mesh(a1, plate["path"].vertices[1], plate["F"])
    a = REPO / "data/plate/plate_rolledA.ply"
    out = tmp_path / "shot"
    code, _, err = run(capsys, "extrapolate", a, a1, "--steps", plate["K"], "--out", out,
                       "--bending-weight", BENDING)
    assert code == 0, err
    names = sorted(p.name for p in out.iterdir())
    assert names == [f"frame_{k:03d}.ply" for k in range(plate["K"] + 1)] + ["report.json"]
    report = json.loads((out / "report.json").read_text())
    assert report["success"] and report["method"] == "extrapolate" and len(report["steps"]) == plate["K"] - 1
    assert report["frames"] == names[:-1] and report["inputs"] == [str(a), str(a1)]
    assert np.array_equal(load_mesh(out / "frame_000.ply")[0], plate["A"])
    assert np.array_equal(load_mesh(out / "frame_001.ply")[0], plate["path"].vertices[1])
    last, _ = load_mesh(out / f"frame_{plate['K']:03d}.ply")
    assert _vertex_error(last, plate["B"], plate["diag"]) <= BOUND  # the geodesic's end, through the files
    assert "shape   2 of 4" in err  # progress on stderr

    # an existing folder needs --force
    code, _, err = run(capsys, "extrapolate", a, a1, "--steps", 2, "--out", out)
    assert_one_line_error(code, err, "not empty", "--force")
    # a step that does not converge: exit 1, the frames before it written
    code, _, err = run(capsys, "extrapolate", a, a1, "--steps", 3, "--out", out, "--force", "--max-iter", 1,
                       "--no-progress")
    assert code == 1, err
    assert sorted(p.name for p in out.iterdir()) == ["frame_000.ply", "frame_001.ply", "report.json"]
    assert json.loads((out / "report.json").read_text())["success"] is False


@pytest.mark.parametrize("argv, fragments", [
    (["--steps", "0"], ["--steps must be between 1 and 10000"]),
    (["--steps", "2", "--tol", "-1"], ["--tol must be a positive number"]),
    (["--steps", "2", "--max-iter", "0"], ["--max-iter must be an integer >= 1"]),
    (["--steps", "2", "--mu", "0"], ["--mu must be a finite number > 0"]),
    (["--steps", "2", "--bending-weight", "1", "--bending-ratio", "1"], ["not allowed with argument"]),
])
def test_cli_user_errors_are_one_line(argv, fragments, tmp_path, capsys):
    from test_cli import assert_one_line_error, run

    a = REPO / "data/plate/plate_rolledA.ply"
    code, _, err = run(capsys, "extrapolate", a, a, "--out", tmp_path / "x", *argv)
    assert_one_line_error(code, err, *fragments)
    assert not (tmp_path / "x").exists()


def test_cli_refuses_meshes_of_other_connectivity_and_annuli(tmp_path, capsys):
    from test_cli import assert_one_line_error, run

    code, _, err = run(capsys, "extrapolate", REPO / "data/plate/plate_rolledA.ply", REPO / "data/bar/bar_straight.ply",
                       "--steps", 2, "--out", tmp_path / "x")
    assert_one_line_error(code, err, "share connectivity")
    cyl = REPO / "data/cylinder/cylinder_straight.ply"
    code, _, err = run(capsys, "extrapolate", cyl, REPO / "data/cylinder/cylinder_bent.ply", "--steps", 2,
                       "--out", tmp_path / "y")
    assert_one_line_error(code, err, "simply connected")


# ---------------------------------------------------------------------------------------------- torch
def _tiny_disc():
    V, F = shapes.grid(2, 2)  # 9 vertices, one interior
    rng = np.random.default_rng(0)
    V = np.asarray(V, float) + 0.02 * rng.standard_normal(V.shape)
    return V, shapes.roll(V, 0.1) + 0.005 * rng.standard_normal(V.shape), F


def _tiny_closed():
    V, F = shapes.octahedron()
    rng = np.random.default_rng(1)
    V = np.asarray(V, float) + 0.05 * rng.standard_normal((6, 3))
    return V, V * np.array([1.05, 1.0, 0.97]) + 0.01 * rng.standard_normal((6, 3)), F


def _directional_check(f, inputs, n_directions=2, h=1e-6, seed=0):
    """Central differences of the scalar ``f`` along random directions against its autograd gradient."""
    inputs = [x.detach().clone().requires_grad_(True) for x in inputs]
    grads = torch.autograd.grad(f(*inputs), inputs)
    rng = np.random.default_rng(seed)
    for _ in range(n_directions):
        d = [torch.from_numpy(rng.standard_normal(tuple(x.shape))) for x in inputs]
        with torch.no_grad():
            plus = f(*[x + h * dx for x, dx in zip(inputs, d)])
            minus = f(*[x - h * dx for x, dx in zip(inputs, d)])
        fd = float((plus - minus) / (2 * h))
        ad = float(sum((g * dx).sum() for g, dx in zip(grads, d)))
        assert abs(fd - ad) <= 1e-6 * max(1.0, abs(ad)), (fd, ad)


@pytest.mark.parametrize("mesh", [_tiny_disc, _tiny_closed])
def test_nn_extrapolate_is_the_library_and_its_gradient_matches_finite_differences(mesh):
    from nric.nn import extrapolate as nn_extrapolate

    V, V1, F = mesh()
    space = nric.ShapeSpace(F, bending_weight=BENDING)
    A, A1 = torch.tensor(V), torch.tensor(V1)
    Z = nn_extrapolate(A, A1, space, 3)
    assert Z.shape == (4, 2 * space.topo.n_edges) and Z.dtype == torch.float64
    assert np.array_equal(Z.numpy(), space.extrapolate(V, V1, 3).z)  # the library's shapes, bit for bit
    weights = torch.from_numpy(np.random.default_rng(5).standard_normal(Z.shape[-1]))
    _directional_check(lambda a, a1: (nn_extrapolate(a, a1, space, 3)[-1] * weights).sum(), [A, A1])


def test_nn_extrapolate_in_nric_and_float32():
    from nric.nn import extrapolate as nn_extrapolate

    V, V1, F = _tiny_disc()
    space = nric.ShapeSpace(F, bending_weight=BENDING)
    z0, z1 = (torch.from_numpy(nric.to_nric(X, space.topo)) for X in (V, V1))
    weights = torch.from_numpy(np.random.default_rng(6).standard_normal(z0.shape[-1]))
    _directional_check(lambda a, b: (nn_extrapolate(a, b, space, 2, bending_weight=BENDING)[-1] * weights).sum(),
                       [z0, z1])
    with pytest.raises(ValueError, match="^bending_weight"):
        nn_extrapolate(z0, z1, space, 2)
    A32 = torch.tensor(V, dtype=torch.float32, requires_grad=True)
    Z32 = nn_extrapolate(A32, torch.tensor(V1, dtype=torch.float32), space, 2)
    assert Z32.dtype == torch.float32
    Z32[-1].sum().backward()
    assert A32.grad is not None and A32.grad.dtype == torch.float32 and torch.isfinite(A32.grad).all()
    # batches: one shot per item
    Zb = nn_extrapolate(torch.tensor(np.stack([V, V1])), torch.tensor(np.stack([V1, V])), space, 2)
    assert Zb.shape == (2, 3, 2 * space.topo.n_edges)
    assert torch.equal(Zb[0], nn_extrapolate(torch.tensor(V), torch.tensor(V1), space, 2))


def test_nn_extrapolate_raises_where_a_step_does_not_converge():
    from nric.nn import extrapolate as nn_extrapolate

    V, V1, F = _tiny_disc()
    with pytest.raises(RuntimeError, match="step 2"):
        nn_extrapolate(torch.tensor(V), torch.tensor(V1), F, 3, bending_weight=BENDING, max_iter=1)
    with pytest.raises(TypeError, match="^A1"):
        nn_extrapolate(torch.tensor(V), V1, F, 3)


def test_nn_extrapolate_gradcheck_of_one_step():
    """torch.autograd.gradcheck (float64) of one step on the 9-vertex disc, in both shapes (a projection of the
    result, so one backward; the full Jacobians of longer shots are the slow test below)."""
    from nric.nn import extrapolate as nn_extrapolate

    V, V1, F = _tiny_disc()
    space = nric.ShapeSpace(F, bending_weight=BENDING)
    weights = torch.from_numpy(np.random.default_rng(7).standard_normal(2 * space.topo.n_edges))
    inputs = (torch.tensor(V, requires_grad=True), torch.tensor(V1, requires_grad=True))
    assert torch.autograd.gradcheck(lambda a, a1: (nn_extrapolate(a, a1, space, 2)[-1] * weights).sum(), inputs,
                                    eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("mesh", [_tiny_disc, _tiny_closed])
def test_nn_extrapolate_gradcheck(mesh):
    from nric.nn import extrapolate as nn_extrapolate

    V, V1, F = mesh()
    space = nric.ShapeSpace(F, bending_weight=BENDING)
    inputs = (torch.tensor(V, requires_grad=True), torch.tensor(V1, requires_grad=True))
    assert torch.autograd.gradcheck(lambda a, a1: nn_extrapolate(a, a1, space, 3)[-1], inputs, eps=1e-6,
                                    atol=1e-6, rtol=1e-4)
