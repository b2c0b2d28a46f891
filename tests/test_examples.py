"""The examples in examples/ run (in a reduced setting here; the full ones under the slow marker)."""

from __future__ import annotations

import importlib.util
import math

import pytest
from conftest import REPO


def _example(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", REPO / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_fit_sparse_points_reduced(tmp_path):
    r = _example("fit_sparse_points").main(steps=80, resolution=5, n_markers=6, verbose=False, out=tmp_path)
    assert r["marker_rms"] < 0.05 * r["initial_vertex_rms"]
    assert r["vertex_rms"] < 0.25 * r["initial_vertex_rms"]
    assert r["max_integrability"] < 1e-2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fitted.ply", "initial.ply", "target.ply"]


def test_autoencoder_reduced():
    r = _example("autoencoder").main(steps=300, resolution=5, n_per_branch=4, n_steps=2, verbose=False)
    assert r["reconstruction"] < 0.1 * r["initial_reconstruction"]
    assert r["latent_max_integrability"] < 0.05
    assert r["end_distance"] < 0.05
    assert all(math.isfinite(r[k]) for k in ("latent_path_energy", "geodesic_path_energy", "max_vertex_distance"))


@pytest.mark.slow
def test_examples_full_settings():
    fit = _example("fit_sparse_points").main(verbose=False)
    assert fit["marker_rms"] < 5e-3 and fit["vertex_rms"] < 0.1 * fit["initial_vertex_rms"]
    assert fit["seconds"] < 60
    ae = _example("autoencoder").main(verbose=False)
    assert ae["end_distance"] < 1e-3
    assert ae["geodesic_path_energy"] < ae["latent_path_energy"]  # the geodesic is the cheaper path
    assert ae["seconds"] < 60
