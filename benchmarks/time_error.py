"""Wall time against error for every method: what accuracy each second buys.

For each scene, a tightly converged NRIC geodesic is the reference. Each method runs over a sweep of its
settings (tolerances, iteration limits, skip tolerances) and each row records wall time and three errors against
the reference at the same K: path-energy excess, largest vertex deviation (x bounding-box diagonal, after rigid
alignment) and max |G| of the result. A K sweep compares paths of K segments with a finer reference (energy
excess, and the deviation of the shape at t = 1/2).
"""

from __future__ import annotations

from .common import path_errors, position_blend, scene, timed

QUICK_SCENES = [("plate", 8), ("limb12x40x4", 4)]
FULL_SCENES = [("plate121", 14), ("finger", 4)]


def settings(quick: bool):
    """``(method label, interpolate keyword arguments)`` of every row of one scene."""
    tols = [1e-2, 1e-6] if quick else [1e-2, 1e-4, 1e-6, 1e-8]
    rows = [("position blend", None), ("NRIC blend + least squares", dict(method="linear"))]
    rows += [("nodal geodesic", dict(method="nodal", start="least-squares", tol=t)) for t in tols]
    rows += [("NRIC geodesic (KKT)", dict(tol=t, skip=False)) for t in tols]
    rows += [("NRIC geodesic (KKT)", dict(max_iter=i, skip=False)) for i in ([1, 2] if quick else [1, 2, 4, 6])]
    rows += [("NRIC geodesic (AL)", dict(solver="augmented-lagrangian", tol=t, skip=False))
             for t in ([1e-4] if quick else [1e-3, 1e-5])]
    region = [dict(skip_rings=4), dict(skip_rings=4, skip_tol=1e-6), dict(skip_tol=1e-3), dict(skip_tol=1e-2)]
    rows += [("NRIC geodesic, region of change", r) for r in (region[:2] if quick else region)]
    return rows


def _label(kwargs) -> str:
    if kwargs is None:
        return "-"
    return ", ".join(f"{k}={v}" for k, v in kwargs.items() if k not in ("method", "solver", "skip", "start")) or "default"


def run(quick: bool):
    from nric.geodesic import interpolate

    rows = []
    for name, K in (QUICK_SCENES if quick else FULL_SCENES):
        A, B, F = scene(name)
        reference, t_ref = timed(interpolate, A, B, F, K, tol=1e-11, skip=False)
        for method, kwargs in settings(quick):
            if kwargs is None:
                result, seconds = timed(position_blend, A, B, F, K)
            else:
                result, seconds = timed(interpolate, A, B, F, K, **kwargs)
            rows.append({"scene": name, "n_vertices": len(A), "K": K, "method": method, "setting": _label(kwargs),
                         "wall_s": seconds, "iterations": result.iterations,
                         "factorizations": result.n_factorizations, "success": bool(result.success),
                         **path_errors(result, reference, A, B), "reference_s": t_ref})
    rows += k_sweep(quick)
    return rows


def k_sweep(quick: bool):
    """Paths of K = 2 .. 16 segments against a K = 32 reference (energy, and the shape at t = 1/2)."""
    import numpy as np

    from nric.geodesic import interpolate

    from .common import rigid_align

    name = "plate" if quick else "plate121"
    A, B, F = scene(name)
    K_ref = 16 if quick else 32
    reference, _ = timed(interpolate, A, B, F, K_ref, tol=1e-11)
    diagonal = float(np.linalg.norm(np.concatenate([A, B]).max(0) - np.concatenate([A, B]).min(0)))
    mid_ref = reference.vertices[K_ref // 2]
    rows = []
    for K in ([2, 4, 8] if quick else [2, 4, 8, 16]):
        result, seconds = timed(interpolate, A, B, F, K)
        mid = result.vertices[K // 2]
        rows.append({"scene": name, "n_vertices": len(A), "K": K, "method": "NRIC geodesic, K sweep",
                     "setting": f"K={K} vs K={K_ref}", "wall_s": seconds, "iterations": result.iterations,
                     "factorizations": result.n_factorizations, "success": bool(result.success),
                     "energy_excess": float((result.path_energy - reference.path_energy) / reference.path_energy),
                     "vertex_deviation": float(np.abs(rigid_align(mid, mid_ref) - mid_ref).max() / diagonal),
                     "max_G": float(result.max_integrability_violation)})
    return rows


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(dict.fromkeys(r["scene"] for r in rows if "K sweep" not in r["method"]))
    measures = [("energy_excess", "path-energy excess (relative)"),
                ("vertex_deviation", "vertex deviation (x diagonal)"), ("max_G", "max |G|")]
    fig, axes = plt.subplots(len(scenes), 3, figsize=(15, 4.2 * len(scenes)), squeeze=False)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    colours = dict(zip(methods, plt.rcParams["axes.prop_cycle"].by_key()["color"] * 3))
    for i, name in enumerate(scenes):
        for j, (key, title) in enumerate(measures):
            ax = axes[i][j]
            for method in methods:
                pts = sorted((r["wall_s"], max(abs(r[key]), 1e-17)) for r in rows
                             if r["scene"] == name and r["method"] == method)
                if pts:
                    xs, ys = zip(*pts)
                    ax.loglog(xs, ys, "o-", color=colours[method], label=method, ms=4)
            ax.set_xlabel("wall time (s)")
            ax.set_title(f"{name}: {title}", fontsize=10)
            ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
