"""Shared fixtures: procedural meshes, the real meshes in ../shared/data, and one set of tolerances."""

from __future__ import annotations

import os
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from nric import shapes

# Small tensor ops on a 2-core machine are faster single-threaded (see benchmarks/bench_threads.py).
torch.set_num_threads(1)

# The solver caches METIS orderings on disk; the tests (and the CLI processes they start) use a cache of their
# own, removed at exit, instead of the user's.
if "NRIC_CACHE_DIR" not in os.environ:
    import atexit
    import shutil
    import tempfile

    os.environ["NRIC_CACHE_DIR"] = _TEST_CACHE = tempfile.mkdtemp(prefix="nric-test-cache-")
    atexit.register(shutil.rmtree, _TEST_CACHE, ignore_errors=True)

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("NRIC_SHARED_DATA", REPO.parent / "shared" / "data"))

TOL = SimpleNamespace(
    fd_rel=1e-6,  # closed form vs central finite differences, relative
    autograd=1e-10,  # closed form vs plain torch autograd, relative
    # Frames reconstruction, times the bounding-box diagonal: rounding grows with the depth of the dual spanning
    # tree (measured at most 7e-15 on every mesh here; 1e-12 leaves a factor 100 for deeper trees and other CPUs).
    roundtrip_frames=1e-12,
    # Least squares, times the diagonal: the Gauss-Newton solver stops once its step is below 1e-10 x diagonal,
    # so its error is bounded by a few such steps (measured at most 7e-13).
    roundtrip_lsq=1e-9,
    # max |G(to_nric(V))|: products of unit quaternions along a ring, a few eps per factor (measured at most
    # 2.2e-15 for valences up to 12; 1e-13 covers valence ~100 and other rounding).
    integrability=1e-13,
)

# (folder, files) groups in correspondence within the shared data.
SHARED_PAIRS = [
    ("plate", "plate121_rolledA.ply", "plate121_rolledB.ply"),
    ("plate", "plate4SD_rolledA.ply", "plate4SD_rolledB.ply"),
    ("finger", "finger0.ply", "finger1.ply"),
    ("sphere", "unitSphere1.ply", "unitSphere1_defX.ply"),
    ("sphere", "defSphere0.ply", "defSphere1.ply"),
    ("simple", "square4.ply", "square4_bent.ply"),
    ("simple", "double_square.ply", "double_square_bent.ply"),
]


def import_cli():
    """``nric_cli`` installed, or else ``cli/`` of this checkout imported under that name."""
    import importlib.util
    import sys

    try:
        import nric_cli
    except ImportError:
        spec = importlib.util.spec_from_file_location(
            "nric_cli", REPO / "cli" / "__init__.py", submodule_search_locations=[str(REPO / "cli")])
        nric_cli = importlib.util.module_from_spec(spec)
        sys.modules["nric_cli"] = nric_cli
        spec.loader.exec_module(nric_cli)
    return nric_cli


def shared_mesh_paths():
    """Every mesh under ../shared/data except the deliberately mismatched pair."""
    if not SHARED_DATA.is_dir():
        return []
    return sorted(p for p in SHARED_DATA.rglob("*") if p.suffix in {".ply", ".obj", ".off", ".stl"}
                  and p.parent.name != "mismatch")


def require_shared(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared data not available: {path}")
    return path


def load_shared(relpath: str):
    """``(V, F)`` of a shared mesh, vertex order preserved."""
    from nric.io import load_mesh

    return load_mesh(require_shared(SHARED_DATA / relpath))


def bbox_diagonal(V) -> float:
    V = np.asarray(V)
    return float(np.linalg.norm(V.max(0) - V.min(0)))


def rigid_align(X, Y):
    """Best rigid motion of ``X`` onto ``Y`` (Kabsch, no reflection); returns the moved ``X``."""
    X, Y = np.asarray(X, float), np.asarray(Y, float)
    cx, cy = X.mean(0), Y.mean(0)
    U, _, Wt = np.linalg.svd((X - cx).T @ (Y - cy))
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Wt))])
    return (X - cx) @ (U @ D @ Wt) + cy


def procedural_meshes():
    """Named generated meshes: closed, with boundary, several components, genus 1."""
    rng = np.random.default_rng(7)
    V_grid, F_grid = shapes.grid(6, 5)
    V_roll = shapes.roll(V_grid, 0.3)
    V_ico, F_ico = shapes.icosphere(2)
    V_cyl, F_cyl = shapes.cylinder(12, 5)
    V_tor, F_tor = shapes.torus(16, 8)
    V_oct, F_oct = shapes.octahedron()
    # Two components: an octahedron and a shifted, bumpy icosphere.
    V_two = np.concatenate([V_oct, V_ico * 0.7 + 3.0])
    F_two = np.concatenate([F_oct, F_ico + len(V_oct)])
    noisy = lambda V, s: V + s * rng.standard_normal(V.shape)  # noqa: E731
    return {
        "tetrahedron": shapes.tetrahedron(),
        "octahedron": (noisy(V_oct, 0.05), F_oct),
        "icosphere2": (noisy(V_ico, 0.02), F_ico),
        "rolled_grid": (noisy(V_roll, 0.01), F_grid),
        "cylinder": (noisy(V_cyl, 0.02), F_cyl),
        "torus": (noisy(V_tor, 0.01), F_tor),
        "two_components": (noisy(V_two, 0.02), F_two),
    }


@pytest.fixture(scope="session")
def tol():
    return TOL


@pytest.fixture(params=sorted(procedural_meshes()))
def procedural_mesh(request):
    V, F = procedural_meshes()[request.param]
    return request.param, np.asarray(V, float), np.asarray(F, np.int64)


def pytest_terminal_summary(terminalreporter):
    """The stress suite's outcome table (tests/stress), when stress cases ran."""
    module = sys.modules.get("test_stress")
    rows = getattr(module, "STRESS_ROWS", None)
    if not rows:
        return
    write = terminalreporter.write_line
    write("")
    write("stress outcomes (nric interpolate, written frames re-checked):")
    write(f"{'case':<42} {'verts':>6} {'K':>3} {'ok':>3} {'it':>4} {'fact':>5} {'time s':>8} {'max|G|':>8} "
          f"{'ratio':>8} {'E check':>8}  message")
    for r in rows:
        check = f"{r['energy_check']:.1e}" if "energy_check" in r else "-"
        write(f"{r['case']:<42} {r['n_vertices']:>6} {r['K']:>3} {'yes' if r['success'] else 'no':>3} "
              f"{r['iterations']:>4} {r['factorizations']:>5} {r['time_s']:>8.2f} {r['max_G']:>8.1e} "
              f"{r['bending_ratio']:>8.2g} {check:>8}  {r['message'][:70]}")


def assert_one_line_error(code, err, program, *fragments):
    """A user error from a command-line tool: exit code 2 and exactly one line ``<program>: error: ...`` holding
    every fragment, no traceback."""
    assert code == 2 and "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{program}: error: "), err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


@pytest.fixture
def forks_allowed(monkeypatch):
    """Forks as from a fresh process: earlier tests of the suite leave idle daemon threads behind (Dask's offload
    pool), which the library's rule (no fork while other threads run) counts."""
    others = [t for t in threading.enumerate() if t is not threading.current_thread()]
    assert all(t.daemon for t in others), f"non-daemon threads left running: {others}"
    monkeypatch.setattr("nric.parallel.fork_unsafe_reason", lambda: None)
