"""Shared pieces of the benchmark suite: scenes, error measures, isolated runs with peak memory, output."""

from __future__ import annotations

import csv
import math
import multiprocessing as mp
import os
import resource
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
SHARED = Path(os.environ.get("NRIC_SHARED_DATA", ROOT.parent / "shared" / "data"))
# Timings are of cold solves: no METIS ordering read back from an earlier run (set NRIC_CACHE_DIR to measure
# warm ones).
os.environ.setdefault("NRIC_CACHE_DIR", "off")


def set_threads(n: int = 1) -> None:
    import torch

    torch.set_num_threads(int(os.environ.get("NRIC_NUM_THREADS", n)))


# --------------------------------------------------------------------------- scenes
def scene(name: str):
    """``(A, B, F)`` of a named scene: shipped data, shared meshes, or generated."""
    from nric import shapes
    from nric.io import load_mesh

    if name == "plate":  # the project's own rolled plates (data/plate)
        A, F = load_mesh(ROOT / "data" / "plate" / "plate_rolledA.ply")
        B, _ = load_mesh(ROOT / "data" / "plate" / "plate_rolledB.ply")
        return A, B, F
    shared = {"plate121": ("plate/plate121_rolledA.ply", "plate/plate121_rolledB.ply"),
              "plate4SD": ("plate/plate4SD_rolledA.ply", "plate/plate4SD_rolledB.ply"),
              "finger": ("finger/finger0.ply", "finger/finger1.ply"),
              "defSphere": ("sphere/defSphere0.ply", "sphere/defSphere1.ply")}
    if name in shared:
        a, b = shared[name]
        A, F = load_mesh(SHARED / a)
        B, _ = load_mesh(SHARED / b)
        return A, B, F
    if name.startswith("limb"):  # limb<n_around>x<n_rings>x<length>: a long body whose tip bends by 90 degrees
        n_around, n_rings, length = name[4:].split("x")
        V, F = shapes.capsule(int(n_around), int(n_rings), radius=0.2, length=float(length))
        return V, shapes.bend_limb(V, np.deg2rad(90), joint=float(length) - 0.9, width=0.5), F
    if name.startswith("sphere"):  # sphere<level>: an icosphere bent and twisted
        V, F = shapes.icosphere(int(name[6:]))
        return V, shapes.twist(shapes.bend(V, 0.8), 0.6), F
    raise ValueError(f"unknown scene {name!r}")


def available(name: str) -> bool:
    try:
        scene(name)
    except (OSError, ValueError):
        return False
    return True


# --------------------------------------------------------------------------- error measures
def rigid_align(X, Y):
    cx, cy = X.mean(0), Y.mean(0)
    U, _, Wt = np.linalg.svd((X - cx).T @ (Y - cy))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Wt))])
    return (X - cx) @ (U @ D @ Wt) + cy


def path_errors(result, reference, A, B) -> dict:
    """Energy excess, largest vertex deviation (x bounding-box diagonal, inner shapes rigidly aligned) and
    max |G| of ``result`` against a tightly converged ``reference`` path of the same K."""
    diagonal = float(np.linalg.norm(np.concatenate([A, B]).max(0) - np.concatenate([A, B]).min(0)))
    K = len(reference.vertices) - 1
    deviation = max((np.abs(rigid_align(result.vertices[k], reference.vertices[k]) - reference.vertices[k]).max()
                     for k in range(1, K)), default=0.0) / diagonal
    excess = (result.path_energy - reference.path_energy) / reference.path_energy
    return {"energy_excess": float(excess), "vertex_deviation": float(deviation),
            "max_G": float(result.max_integrability_violation)}


def position_blend(A, B, F, n_steps, bending_weight=None):
    """The linear blend of positions as a result-like object (the classical baseline)."""
    from types import SimpleNamespace

    from nric.coords import to_nric
    from nric.geodesic import path_energy
    from nric.integrability import integrability
    from nric.regime import default_bending_weight
    from nric.topology import Topology

    t = (np.arange(n_steps + 1) / n_steps)[:, None, None]
    frames = (1 - t) * A + t * B
    topo = Topology.from_faces(F)
    weight = default_bending_weight(A, B) if bending_weight is None else bending_weight
    energy, _ = path_energy(frames, topo, bending_weight=weight)
    G = integrability(to_nric(frames[1:-1], topo), topo) if n_steps > 1 else np.zeros(0)
    return SimpleNamespace(vertices=frames, path_energy=energy, max_integrability_violation=float(np.abs(G).max(initial=0)),
                           iterations=0, n_factorizations=0, success=True, message="position blend")


# --------------------------------------------------------------------------- timing
def timed(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        return out, time.perf_counter() - t0


def _isolated_target(queue, fn_name, args, kwargs):
    set_threads(1)
    import importlib

    module, _, attr = fn_name.rpartition(".")
    fn = getattr(importlib.import_module(module), attr)
    try:
        out = fn(*args, **kwargs)
        queue.put(("ok", out, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024))
    except Exception as exc:  # reported in the table, not raised: one broken case must not end the suite
        queue.put(("error", f"{type(exc).__name__}: {exc}", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024))


def isolated(fn_name: str, *args, timeout: float = 3600, **kwargs):
    """Run ``module.function(*args)`` in a fresh process; ``(result, peak_rss_bytes)`` (memory of that run alone)."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_isolated_target, args=(queue, fn_name, args, kwargs))
    proc.start()
    try:
        status, out, rss = queue.get(timeout=timeout)
    finally:
        proc.join(timeout=10)
        if proc.is_alive():
            proc.kill()
    if status != "ok":
        raise RuntimeError(out)
    return out, rss


def fit_exponent(x, y) -> float:
    """Slope of log y against log x (the exponent of a power law), NaN with fewer than two points."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = (x > 0) & (y > 0)
    if ok.sum() < 2:
        return math.nan
    return float(np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0])


# --------------------------------------------------------------------------- output
def write_csv(path: Path, rows: list) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)


def markdown_table(rows: list, columns: list, formats: dict | None = None) -> str:
    formats = formats or {}

    def cell(r, c):
        v = r.get(c, "")
        if isinstance(v, float):
            return formats.get(c, "{:.3g}").format(v) if math.isfinite(v) else str(v)
        return str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(r, c) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def print_table(title: str, rows: list, columns: list) -> None:
    print(f"\n{title}")
    widths = [max(len(c), *(len(_fmt(r.get(c, ""))) for r in rows)) for c in columns]
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths)))
    for r in rows:
        print("  ".join(_fmt(r.get(c, "")).rjust(w) for c, w in zip(columns, widths)))


def _fmt(v) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)
