"""Parallel transport (pole ladder), the reflection it is made of, and the analogy transfer(A, B, C)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_cli import assert_one_line_error, run

from nric import shapes
from nric.errors import MeshValidationError, NRICError
from nric.geodesic import _kabsch
from nric.io import load_mesh, save_mesh
from nric.space import ShapeSpace
from nric.transport import reflect, shoot


def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


@pytest.fixture(scope="module")
def sheet():
    """A 4 x 4 sheet (25 vertices), flat (A), rolled (B) and bent the other way (C), and its space."""
    V, F = shapes.grid(4, 4)
    return {"A": V, "B": shapes.roll(V, 0.25), "C": shapes.bend(V, 1.0, axis=1), "F": F, "space": ShapeSpace(F)}


@pytest.fixture(scope="module")
def path_ac(sheet):
    return sheet["space"].interpolate(sheet["A"], sheet["C"], 3)


def _diag(V):
    return float(np.linalg.norm(np.ptp(V, axis=0)))


def test_reflection_continues_a_geodesic(sheet, path_ac):
    # The inner shapes of a discrete geodesic satisfy exactly the equations a reflection solves: z_0 reflected
    # through z_1 is z_2, and shooting from the first two shapes gives the path back.
    space = sheet["space"]
    energy = space.energy(path_ac.settings["bending_weight"])
    step = reflect(space, path_ac.z[0], path_ac.z[1], energy=energy)
    assert step.success, step.message
    assert np.abs(step.q - path_ac.z[2]).max() < 1e-9
    Z, ok, message, _ = shoot(space, path_ac.z[0], path_ac.z[1], 3, energy=energy)
    assert ok, message
    assert np.abs(Z - path_ac.z).max() < 1e-9


def test_zero_variation_is_carried_to_zero(sheet, path_ac):
    result = sheet["space"].transport(path_ac, np.zeros(2 * sheet["space"].topo.n_edges))
    assert result.success, result.message
    assert np.array_equal(result.variation, np.zeros_like(result.variation))
    assert np.array_equal(result.z, path_ac.z[-1])
    assert result.n_rungs == 3 and result.n_reflections == 0  # nothing to solve: a node reflects to the next


def test_constant_path_returns_the_variation(sheet):
    # A path of one shape, rigidly moved: every segment has equal NRIC, transport is the identity.
    space, C = sheet["space"], sheet["C"]
    R = _rotation([1.0, 2.0, 0.5], 0.7)
    path = np.stack([C, C @ R.T + [0.3, -1.0, 2.0], C])
    v = space.nric(sheet["B"]) - space.nric(sheet["A"])
    result = space.transport(path, v)
    assert result.success, result.message
    assert result.n_rungs == 0
    boundary = space.topo.n_edges + space.topo.boundary_edges
    expected = v.copy()
    expected[boundary] = 0.0  # boundary-edge dihedrals are no variation
    assert np.allclose(result.variation, expected, rtol=0, atol=1e-9 * np.abs(v).max())


def test_transport_of_the_velocity_along_its_geodesic(sheet):
    # Parallel transport keeps a geodesic's velocity: the first step carried to the end is the last step, up to
    # the O(1/K) offset of the discrete velocities (taken at the segments' midpoints, not at the ends).
    space, errors = sheet["space"], []
    for K in (2, 4):
        path = space.interpolate(sheet["A"], sheet["C"], K)
        first, last = path.z[1] - path.z[0], path.z[-1] - path.z[-2]
        result = space.transport(path, first)
        assert result.success, result.message
        assert result.n_rungs == K
        errors.append(np.abs(result.variation - last).max() / np.abs(last).max())
    assert errors[0] < 5e-3
    assert errors[1] < 0.7 * errors[0]  # halves with K (measured 1.1e-3, 6.4e-4)


def test_transport_is_linear_to_order_eps_squared(sheet, path_ac):
    space = sheet["space"]
    ab = space.interpolate(sheet["A"], sheet["B"], 3)
    v = ab.z[1] - ab.z[0]
    one = space.transport(path_ac, v)
    two = space.transport(path_ac, 2 * v)  # the default eps halves: the same tips
    small = space.transport(path_ac, v, eps=one.eps / 10)
    for result in (one, two, small):
        assert result.success, result.message
        assert result.n_reflections == 8  # 3 rungs and the last reflection, for each of the two tips
    scale = np.abs(one.variation).max()
    assert np.abs(two.variation - 2 * one.variation).max() < 1e-12 * scale
    # Central differences: eps^2 (measured 4.6e-6 between tips of 1e-2 and 1e-3).
    assert np.abs(small.variation - one.variation).max() < 5e-5 * scale
    # The carried variation is tangent at the last shape: its tip is integrable.
    G = space.constraints().values(torch.from_numpy(one.z)).numpy()
    assert np.abs(G).max() < 1e-11
    report = one.report()
    json.dumps(report, allow_nan=False)
    assert report["n_rungs"] == 3 and report["success"]


def test_transfer_a_b_a_returns_b(sheet):
    A, B = sheet["A"], sheet["B"]
    result = sheet["space"].transfer(A, B, A, 3)
    assert result.success, result.message
    assert np.abs(result.vertices - B).max() < 1e-9 * _diag(B)
    assert np.abs(result.z - sheet["space"].nric(B)).max() < 1e-9
    assert result.transport.n_rungs == 0
    assert abs(result.path_energy_cd - result.path_energy_ab) < 1e-8 * result.path_energy_ab
    json.dumps(result.report(), allow_nan=False)


def test_transfer_of_a_rigid_motion_moves_c_rigidly(sheet):
    # B is A moved rigidly: the log is zero, C keeps its shape and is moved like A (about C's centroid).
    A, C = sheet["A"], sheet["C"]
    R = _rotation([0.2, 1.0, 0.3], 0.9)
    B = A @ R + [1.0, 2.0, -0.5]
    result = sheet["space"].transfer(A, B, C, 2)
    assert result.success, result.message
    Rk, _ = _kabsch(A, B)
    expected = (C - C.mean(0)) @ Rk + C.mean(0) + (B.mean(0) - A.mean(0))
    assert np.abs(result.vertices - expected).max() < 1e-9 * _diag(C)


def test_transfer_to_a_moved_copy_of_a_gives_b(sheet):
    # C is A moved rigidly: the geodesic A -> C is constant, D is B's shape (placed where C is).
    space, A, B = sheet["space"], sheet["A"], sheet["B"]
    C = A @ _rotation([1.0, 0.0, 1.0], 0.4) + [0.0, 0.5, 0.0]
    result = space.transfer(A, B, C, 2)
    assert result.success, result.message
    assert np.abs(result.z - space.nric(B)).max() < 1e-9


def test_transfer_carries_the_deformation(sheet):
    # Rolling a bent sheet: the energy of C -> D is that of A -> B to a few per cent, and D is rolled like B is.
    # Three rungs: the odd count that needs the last reflection through C (without it D would be unrolled).
    space = sheet["space"]
    result = space.transfer(sheet["A"], sheet["B"], sheet["C"], 3)
    assert result.success, result.message
    assert result.transport.n_rungs == 3 and result.transport.n_reflections == 4
    assert result.max_integrability_violation < 1e-11
    assert abs(result.path_energy_cd / result.path_energy_ab - 1) < 0.05  # measured 0.4 %
    E = space.topo.n_edges
    roll = space.nric(sheet["B"])[E:] - space.nric(sheet["A"])[E:]
    change = result.z[E:] - space.nric(sheet["C"])[E:]
    assert np.corrcoef(roll, change)[0, 1] > 0.9  # measured 0.997


def test_errors_name_the_argument(sheet, path_ac):
    space = sheet["space"]
    E = space.topo.n_edges
    with pytest.raises(NRICError, match="^variation"):
        space.transport(path_ac, np.zeros(E))
    with pytest.raises(NRICError, match="^variation"):
        space.transport(path_ac, np.full(2 * E, np.nan))
    with pytest.raises(NRICError, match="^eps"):
        space.transport(path_ac, np.ones(2 * E), eps=-1.0)
    with pytest.raises(NRICError, match="^path"):
        space.transport(path_ac.vertices[:, :5], np.zeros(2 * E))
    with pytest.raises(MeshValidationError, match="^C"):
        space.transfer(sheet["A"], sheet["B"], sheet["C"][:5], 2)
    with pytest.raises(NRICError, match="^n_steps"):
        space.transfer(sheet["A"], sheet["B"], sheet["C"], 0)
    V, F = shapes.cylinder(8, 3)
    with pytest.raises(NRICError, match="simply connected"):
        ShapeSpace(F).transport(np.stack([V, V]), np.zeros(2 * ShapeSpace(F).topo.n_edges))


def test_cli_transfer(tmp_path, capsys, sheet):
    paths = {}
    for name in "ABC":
        paths[name] = tmp_path / f"{name}.ply"
        save_mesh(paths[name], sheet[name] if name != "C" else sheet["A"], sheet["F"])  # C = A: D must be B
    out = tmp_path / "D.ply"
    code, _, err = run(capsys, "transfer", paths["A"], paths["B"], paths["C"], "--steps", 2, "--out", out,
                       "--path", tmp_path / "path")
    assert code == 0, err
    D, F = load_mesh(out)
    assert np.array_equal(F, sheet["F"])
    assert np.abs(D - sheet["B"]).max() < 1e-9 * _diag(D)
    report = json.loads((tmp_path / "D.json").read_text())
    assert report["success"] and report["operation"] == "transfer" and report["output"] == str(out)
    assert report["path"]["frames"] == ["frame_000.ply", "frame_001.ply", "frame_002.ply"]
    assert sorted(p.name for p in (tmp_path / "path").iterdir()) == report["path"]["frames"]
    code, _, err = run(capsys, "transfer", paths["A"], paths["B"], paths["C"], "--steps", 2, "--out", out)
    assert_one_line_error(code, err, "--out", "--force")
    code, _, err = run(capsys, "transfer", paths["A"], paths["B"], paths["C"], "--steps", 2, "--out", out,
                       "--force", "--bending-weight", "-1")
    assert_one_line_error(code, err, "--bending-weight")
    code, _, err = run(capsys, "transfer", paths["A"], paths["B"], paths["C"], "--steps", 2, "--out",
                       tmp_path / "D.stl", "--force")
    assert_one_line_error(code, err, "--out", ".ply")


def test_closed_surface(sheet):
    # On a sphere six integrability conditions are redundant (the step solver drops them): the ladder and the
    # shooting still converge, and transfer(A, B, A) is B.
    V, F = shapes.icosphere(1)
    space = ShapeSpace(F)
    B, C = V * [1.2, 1.0, 0.9], V * [1.0, 1.1, 1.0]
    result = space.transfer(V, B, V, 2)
    assert result.success, result.message
    assert np.abs(result.vertices - B).max() < 1e-9 * _diag(B)
    result = space.transfer(V, B, C, 2)
    assert result.success, result.message
    assert result.transport.n_reflections == 2 and result.max_integrability_violation < 1e-11


@pytest.mark.filterwarnings("ignore:interpolate. no convergence")  # the geodesic's own warning, expected
def test_a_geodesic_that_does_not_converge_is_reported(tmp_path, capsys, sheet):
    from nric.errors import ConvergenceWarning

    with pytest.warns(ConvergenceWarning, match="transfer: the geodesic A -> B did not converge"):
        result = sheet["space"].transfer(sheet["A"], sheet["B"], sheet["C"], 3, max_iter=1)
    assert not result.success and result.transport is None
    assert np.all(np.isfinite(result.vertices))
    paths = []
    for name in "ABC":
        paths.append(tmp_path / f"{name}.ply")
        save_mesh(paths[-1], sheet[name], sheet["F"])
    code, _, err = run(capsys, "transfer", *paths, "--steps", 3, "--out", tmp_path / "D.ply", "--max-iter", 1)
    assert code == 1, err
    assert "did not converge" in err
    report = json.loads((tmp_path / "D.json").read_text())
    assert report["success"] is False and (tmp_path / "D.ply").is_file()
