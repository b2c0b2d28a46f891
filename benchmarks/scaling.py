"""Wall time, factorisations and peak memory against mesh size and against K, with fitted exponents.

Every case runs in a fresh process, so its peak resident memory is its own.
"""

from __future__ import annotations

from .common import available, fit_exponent, isolated


def solve_case(name: str, n_steps: int) -> dict:
    """One default ``interpolate`` run (executed in the child process)."""
    import time
    import warnings

    from nric.geodesic import interpolate

    from .common import scene

    A, B, F = scene(name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        r = interpolate(A, B, F, n_steps)
        wall = time.perf_counter() - t0
    return {"n_vertices": len(A), "wall_s": wall, "iterations": r.iterations,
            "factorizations": r.n_factorizations, "success": bool(r.success), "path_energy": r.path_energy,
            "optimisation_s": r.wall_time_s["optimisation"]}


def run(quick: bool):
    sizes = ["sphere1", "sphere2"] if quick else \
        ["sphere2", "sphere3", "sphere4", "limb32x160x8", "sphere5", "limb64x320x10"]  # 162 .. 20482 vertices
    shared = [] if quick else [s for s in ("plate121", "finger", "defSphere", "plate4SD") if available(s)]
    rows = []
    for name in sizes + shared:
        out, rss = isolated("benchmarks.scaling.solve_case", name, 4)
        rows.append({"study": "mesh size", "scene": name, "K": 4, **out, "peak_rss_GB": rss / 1e9})
    k_scene = "plate" if quick else "plate121"
    for K in ([4, 8] if quick else [4, 8, 16, 32]):
        out, rss = isolated("benchmarks.scaling.solve_case", k_scene, K)
        rows.append({"study": "K", "scene": k_scene, "K": K, **out, "peak_rss_GB": rss / 1e9})
    return rows


def exponents(rows) -> list:
    """Fitted power laws ``wall ~ size^p`` (generated meshes) and ``wall ~ K^p``, also for memory."""
    out = []
    size_rows = [r for r in rows if r["study"] == "mesh size" and r["scene"].startswith(("sphere", "limb"))]
    k_rows = [r for r in rows if r["study"] == "K"]
    for label, sel, x in (("mesh size (vertices)", size_rows, "n_vertices"), ("K", k_rows, "K")):
        if len(sel) >= 2:
            out.append({"against": label, "wall_s exponent": fit_exponent([r[x] for r in sel], [r["wall_s"] for r in sel]),
                        "per-iteration exponent": fit_exponent([r[x] for r in sel],
                                                               [r["optimisation_s"] / max(r["iterations"], 1)
                                                                for r in sel]),
                        "peak memory exponent": fit_exponent([r[x] for r in sel], [r["peak_rss_GB"] for r in sel])})
    return out


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    size_rows = sorted((r for r in rows if r["study"] == "mesh size"), key=lambda r: r["n_vertices"])
    k_rows = sorted((r for r in rows if r["study"] == "K"), key=lambda r: r["K"])
    for ax, sel, x, xlabel in ((axes[0], size_rows, "n_vertices", "vertices (K = 4)"),
                               (axes[1], k_rows, "K", "K (segments)")):
        xs = [r[x] for r in sel]
        ax.loglog(xs, [r["wall_s"] for r in sel], "o-", label="wall time (s)")
        ax.loglog(xs, [r["peak_rss_GB"] for r in sel], "s--", label="peak memory (GB)")
        for r in sel:
            ax.annotate(r["scene"], (r[x], r["wall_s"]), fontsize=6, alpha=0.7)
        ax.set_xlabel(xlabel)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
