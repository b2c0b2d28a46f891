"""What is skipped when a scene does not need it, and what each rule saves (measured side by side)."""

from __future__ import annotations

import numpy as np

from .common import path_errors, scene, timed


def region_study(name: str, K: int, rings_list, tols, tol_rings=None):
    """Region of change against the full solve: time and error for buffer widths and skip tolerances."""
    from nric.geodesic import interpolate

    A, B, F = scene(name)
    full, t_full = timed(interpolate, A, B, F, K, skip=False)
    rows = [{"scene": name, "n_vertices": len(A), "K": K, "variant": "full (--full)", "wall_s": t_full,
             "speedup": 1.0, "iterations": full.iterations, "energy_excess": 0.0, "vertex_deviation": 0.0,
             "free_edges": 1.0, "success": bool(full.success)}]
    variants = [(f"rings={k}", dict(skip_rings=k)) for k in rings_list]
    variants += [(f"skip_tol={t:g}" + (f", rings={tol_rings}" if tol_rings is not None else ""),
                  dict(skip_tol=t, **({} if tol_rings is None else {"skip_rings": tol_rings}))) for t in tols]
    variants.insert(0, ("default", {}))
    for label, kwargs in variants:
        r, t = timed(interpolate, A, B, F, K, **kwargs)
        err = path_errors(r, full, A, B)
        region = r.settings.get("region", {})
        rows.append({"scene": name, "n_vertices": len(A), "K": K, "variant": label, "wall_s": t,
                     "speedup": t_full / t, "iterations": r.iterations, "energy_excess": err["energy_excess"],
                     "vertex_deviation": err["vertex_deviation"],
                     # fraction of the edges solved for (1 where the region was not worth holding)
                     "free_edges": (region["n_free_edges"] / region["n_edges"]) if region.get("held") else 1.0,
                     "success": bool(r.success)})
    return rows


def rules(quick: bool):
    """One row per rule: the time with the rule and the time of the work it avoids."""
    import torch

    from nric import shapes
    from nric.coords import to_nric
    from nric.energies import ShellEnergy
    from nric.geodesic import interpolate, start_path
    from nric.integrability import Integrability
    from nric.path import NRICPathProblem
    from nric.topology import Topology

    rows = []
    A, B, F = scene("plate" if quick else "plate121")
    K = 8 if quick else 14
    topo = Topology.from_faces(F)
    zA, zB = to_nric(A, topo), to_nric(B, topo)

    # Bending weight 0: no bending terms are built at all.
    def derivative_time(weight):
        problem = NRICPathProblem(topo, ShellEnergy(topo, bending_weight=weight), zA, zB, K, Integrability(topo))
        x = problem.x_from_path(start_path(zA, zB, K))
        problem.objective(x, 2)
        return min(timed(problem.objective, x, 2)[1] for _ in range(5))

    rows.append({"rule": "bending weight 0: no bending terms", "with_rule_s": derivative_time(0.0),
                 "without_s": derivative_time(1e-3), "note": "objective with Hessian, one evaluation"})

    # Value-only calls compute no Hessian.
    problem = NRICPathProblem(topo, ShellEnergy(topo), zA, zB, K, Integrability(topo))
    x = problem.x_from_path(start_path(zA, zB, K))
    with torch.no_grad():
        t0 = min(timed(problem.objective, x, 0)[1] for _ in range(5))
        t2 = min(timed(problem.objective, x, 2)[1] for _ in range(5))
    rows.append({"rule": "value-only objective: no gradient or Hessian", "with_rule_s": t0, "without_s": t2,
                 "note": "line-search trials evaluate values only"})

    # Identical ends, and ends a rigid motion apart: no solve.
    near = interpolate(A, A + 1e-7 * np.random.default_rng(0).standard_normal(A.shape), F, K, skip=False)
    same, t_same = timed(interpolate, A, A, F, K)
    rows.append({"rule": "identical ends (or a rigid motion apart): no solve", "with_rule_s": t_same,
                 "without_s": near.wall_time_s["total"], "note": f"{same.message}"})

    # A converged path as the start: 0-1 iterations.
    cold, t_cold = timed(interpolate, A, B, F, K)
    warm, t_warm = timed(interpolate, A, B, F, K, start=cold.vertices)
    rows.append({"rule": "converged path given as start", "with_rule_s": t_warm, "without_s": t_cold,
                 "note": f"{warm.iterations} iterations instead of {cold.iterations}"})

    # Isometric ends: the reference's geodesic over angles only.
    V, Fp = shapes.grid(10, 6, diagonal="regular")
    Ai, Bi = shapes.fold(V, np.deg2rad(60)), shapes.fold(V, np.deg2rad(-60))  # folds are exact isometries
    full_i, t_full_i = timed(interpolate, Ai, Bi, Fp, K)
    iso, t_iso = timed(interpolate, Ai, Bi, Fp, K, isometric=True)
    rows.append({"rule": "isometric ends: --isometric, angles only", "with_rule_s": t_iso, "without_s": t_full_i,
                 "note": f"energy {iso.path_energy:.6g} vs {full_i.path_energy:.6g} (lengths held)"})

    # No interior vertices: no constraints.
    Vs, Fs = shapes.grid(30, 1)
    strip, t_strip = timed(interpolate, Vs, shapes.roll(Vs, 0.2), Fs, K)
    rows.append({"rule": "no interior vertices: no constraints", "with_rule_s": t_strip, "without_s": float("nan"),
                 "note": f"unconstrained Newton, {strip.iterations} iterations"})
    for r in rows:
        r["saving"] = r["without_s"] / r["with_rule_s"] if r["with_rule_s"] > 0 else float("nan")
    return rows


def run(quick: bool):
    if quick:
        region = region_study("limb12x40x4", 4, [2, 12], [1e-6])
    else:
        region = region_study("limb48x300x10", 4, [8, 16, 32, 64], [])
        region += region_study("finger", 4, [], [1e-6, 1e-4, 1e-3, 1e-2], tol_rings=8)
    return region, rules(quick)


def plot(region_rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for name in dict.fromkeys(r["scene"] for r in region_rows):
        sel = [r for r in region_rows if r["scene"] == name and r["variant"] != "full (--full)"]
        for ax, key, title in ((axes[0], "energy_excess", "path-energy difference to --full"),
                               (axes[1], "vertex_deviation", "vertex deviation to --full (x diagonal)")):
            ax.loglog([r["wall_s"] for r in sel], [max(abs(r[key]), 1e-17) for r in sel], "o", label=name)
            for r in sel:
                ax.annotate(r["variant"], (r["wall_s"], max(abs(r[key]), 1e-17)), fontsize=6)
            ax.set_xlabel("wall time (s)")
            ax.set_title(title, fontsize=10)
            ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
