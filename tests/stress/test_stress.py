"""Stress suite: ``nric interpolate`` on generated hard families, run as a user runs it (the CLI, files out).

Each case states its outcome and is held to it. A converging case must converge to tolerance, checked on the
*written* frames: the path energy re-evaluated from them by an independent implementation
(:func:`cases.path_energy_from_positions`) equals the report's, and max |G| of the inner frames is at rounding
level. A failing case (a regime without a minimiser, a known cap) must end with exit code 1, ``success: false``,
a warning line and a message giving one of its named reasons, within its time cap. No case may end in NaN, Inf,
a traceback or a hang. The outcome table is printed at the end of the run (``tests/conftest.py``).

The fast part runs in the default test command; everything: ``python -m pytest tests/stress -m stress``.
"""

from __future__ import annotations

import json
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import cases  # noqa: E402
from conftest import import_cli  # noqa: E402

from nric.errors import MeshQualityWarning  # noqa: E402
from nric.io import load_meshes, save_mesh  # noqa: E402

pytestmark = pytest.mark.stress

STRESS_ROWS: list = []  # read by tests/conftest.py to print the outcome table


def _finite_everywhere(value, where="report"):
    if isinstance(value, dict):
        for k, v in value.items():
            _finite_everywhere(v, f"{where}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _finite_everywhere(v, f"{where}[{i}]")
    elif isinstance(value, float):
        assert math.isfinite(value), f"{where} is {value}"


def run_case(case: cases.Case, tmp_path: Path, capsys):
    import_cli()
    from nric_cli.main import main

    tmp_path.mkdir(parents=True, exist_ok=True)
    a, b = tmp_path / "A.ply", tmp_path / "B.ply"
    save_mesh(a, case.A, case.F)
    save_mesh(b, case.B, case.F)
    out = tmp_path / "out"
    argv = ["interpolate", str(a), str(b), "-K", str(case.n_steps), "--out", str(out), "--no-progress",
            "--max-time", str(case.cap_s), *case.flags]
    t0 = time.perf_counter()
    code = main(argv)
    wall = time.perf_counter() - t0
    err = capsys.readouterr().err
    assert "Traceback" not in err and code in (0, 1), (code, err)
    assert wall <= case.cap_s + 60, f"{case.name}: {wall:.0f} s for a cap of {case.cap_s:g} s"
    report = json.loads((out / "report.json").read_text())
    _finite_everywhere(report)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshQualityWarning)  # slivers are the point of some cases
        frames, F = load_meshes([out / name for name in report["frames"]])
    assert np.all(np.isfinite(frames))
    assert np.array_equal(frames[0], case.A) and np.array_equal(frames[-1], case.B)
    row = {"case": case.name, "n_vertices": len(case.A), "K": case.n_steps, "success": report["success"],
           "iterations": report["iterations"], "factorizations": report["n_factorizations"],
           "time_s": report["wall_time_s"]["total"], "max_G": report["max_integrability_violation"],
           "bending_ratio": report["settings"]["bending_ratio"], "message": report["message"]}
    if report["success"]:
        assert code == 0
        energy = cases.path_energy_from_positions(frames, F, report["settings"]["bending_weight"],
                                                  report["settings"]["mu"], report["settings"]["lambda"])
        row["energy_check"] = abs(energy - report["path_energy"]) / report["path_energy"]
        assert row["energy_check"] <= 1e-8, (energy, report["path_energy"])
        assert report["max_integrability_violation"] <= 1e-9
    else:
        assert code == 1 and report["message"] and "warning" in err, err
    STRESS_ROWS.append(row)
    if case.expect == "converge":
        assert report["success"], report["message"]
    else:
        assert not report["success"], f"{case.name}: expected to fail ({' or '.join(case.fail_reasons)}), converged"
        assert any(reason in report["message"] for reason in case.fail_reasons), \
            f"{case.name}: expected a failure saying {' or '.join(case.fail_reasons)!r}, got {report['message']!r}"
    return report, frames


FAST = [
    pytest.param(lambda: cases.sliver_case(1e2), id="slivers-1e2"),
    pytest.param(lambda: cases.sliver_case(1e4), id="slivers-1e4"),
    pytest.param(lambda: cases.fold_case(170), id="fold-170"),
    pytest.param(lambda: cases.fold_case(179), id="fold-179"),
    pytest.param(lambda: cases.bar_turn_case(1.0), id="bar-full-turn"),
    pytest.param(lambda: cases.scale_case(1e-3, False), id="scale-1e-3"),
    pytest.param(lambda: cases.scale_case(1e3, False), id="scale-1e3"),
    pytest.param(lambda: cases.scale_case(1e-3, True), id="scale-1e-3-weight-s2"),
    pytest.param(lambda: cases.ratio_case(1e-9), id="ratio-1e-9"),
    pytest.param(lambda: cases.ratio_case(10.0), id="ratio-10"),
    pytest.param(lambda: cases.scan_case(1500, n_steps=3), id="scan-mm-small"),
    pytest.param(lambda: cases.noise_case(0.01), id="noise-1pc"),
    pytest.param(lambda: cases.components_case(), id="two-components"),
    pytest.param(lambda: cases.torus_case(), id="torus"),
    pytest.param(lambda: cases.limb_case(16, 24), id="limb-small"),
]

SLOW = [
    pytest.param(lambda: cases.limb_case(64, 82), id="limb-5k"),
    pytest.param(lambda: cases.limb_case(64, 82, degrees=150.0), id="limb-5k-150"),
    pytest.param(lambda: cases.scan_case(7000), id="scan-mm-7k"),
    pytest.param(lambda: cases.bar_turn_case(1.0, n_steps=16), id="bar-full-turn-K16"),
    pytest.param(lambda: cases.fold_case(179, n_steps=12), id="fold-179-K12"),
    pytest.param(lambda: cases.noise_case(0.03), id="noise-3pc"),
] + [pytest.param(lambda s=s, w=w: cases.scale_case(s, w), id=f"scale-{s:g}-{'s2' if w else 'default'}")
     for s in (1e-3, 1e-2, 0.1, 10.0, 100.0, 1e3) for w in (False, True)] + [
    pytest.param(lambda r=r: cases.ratio_case(r), id=f"ratio-{r:g}") for r in (1e-8, 1e-6, 1e-4, 0.01, 1.0, 3.0)
] + [
    # A known hard case, documented rather than hidden: a checkerboard-triangulated sheet is a mechanism
    # (valence-4 hinges), so with bending ratio <= 1e-5 the minimiser sits in a flat, slightly nonconvex valley
    # of isometric flexes, where it stops at its iteration cap (measured: 100 iterations, max |G| 2e-10, the
    # optimality still above the tolerance) or, were the valley flatter on another machine, with no progress.
    pytest.param(lambda r=r: cases.ratio_case(r, ("no convergence within", "no progress"), diagonal="alternate"),
                 id=f"ratio-{r:g}-hinges") for r in (1e-9, 1e-5)
]


@pytest.mark.parametrize("make", FAST)
def test_stress_fast(make, tmp_path, capsys):
    run_case(make(), tmp_path, capsys)


@pytest.mark.slow
@pytest.mark.parametrize("make", SLOW)
def test_stress_slow(make, tmp_path, capsys):
    run_case(make(), tmp_path, capsys)


def test_bending_dominated_beyond_the_range_fails_cleanly(tmp_path, capsys):
    # Bending ratio 300: the optimiser may collapse triangles of the inner shapes; it must say so, not hang.
    case = cases.ratio_case(300.0, ("degenerates", "no progress"))
    case.cap_s = 60.0
    run_case(case, tmp_path, capsys)


def test_rigid_motion_of_one_end_moves_nothing_else(tmp_path, capsys):
    A, B, B_moved, F = cases.rigid_motion_pair(seed=4)
    first, frames = run_case(cases.Case("plate", A, B, F, 6), tmp_path / "a", capsys)
    second, moved = run_case(cases.Case("plate, B moved rigidly", A, B_moved, F, 6), tmp_path / "b", capsys)
    assert second["path_energy"] == pytest.approx(first["path_energy"], rel=1e-10)
    from nric.coords import to_nric
    from nric.topology import Topology

    topo = Topology.from_faces(F)
    np.testing.assert_allclose(to_nric(moved[1:-1], topo), to_nric(frames[1:-1], topo), rtol=0, atol=1e-9)
