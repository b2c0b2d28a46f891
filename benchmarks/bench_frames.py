"""The frames study (issue 17, item 7): the KKT-Newton path solve at K = 4, 8, 16, 32 by linear solver and start.

    python benchmarks/bench_frames.py [--case finger|limb|plate121|plate4SD] [--steps 4,8,16,32]
                                      [--variants direct,multigrid,auto,auto+multilevel]
                                      [--skip-direct-above 16] [--timeout 1800] [--plot]

A variant is a linear solver (``direct``: the whole-path factor; ``multigrid``: PCG + V-cycle in time; ``auto``:
the library's choice, :mod:`nric.linear_plan`) with an optional ``+multilevel`` start (:mod:`nric.multilevel`).
Every (K, variant) runs in a fresh single-threaded process of its own (``common.isolated``), so the peak resident
memory is that run's alone (it includes the interpreter, numpy, torch: about 0.3-0.4 GB), and the variants of one K
run one after the other in one invocation (side by side). Columns: wall time of the whole ``interpolate`` call,
peak memory, the linear solver that ran, Newton iterations, KKT matrices factorised, M^-1 solves
(``n_inner_iterations``), PCG iterations in total, per Newton step and per solve, the multilevel start's seconds,
path energy and its relative difference to the direct solver's, max |G|. At the end, per variant, the exponents of
wall time and peak memory fitted against K (log-log least squares over the K that ran). ``limb``: the stress
suite's 5186-vertex capsule, its limb bent 120 degrees (generated); ``scan40k``: a noisy 40962-vertex closed
surface bent smoothly (generated, :func:`_noisy_closed_surface`; K = 4 needs about 10-13 GB). Writes benchmarks/results/bench_frames.csv
(``--csv``), the fits to ``..._fit.csv`` and, with ``--plot``, ``....png``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OMP_NUM_THREADS", "1")  # single-threaded (the subprocesses inherit it)
os.environ.setdefault("NRIC_CACHE_DIR", "off")  # cold solves: the METIS orderings are part of the cost

from benchmarks.common import SHARED, fit_exponent, isolated, print_table, write_csv  # noqa: E402

CASES = {
    "finger": ("finger/finger0.ply", "finger/finger1.ply"),
    "plate121": ("plate/plate121_rolledA.ply", "plate/plate121_rolledB.ply"),
    "plate4SD": ("plate/plate4SD_rolledA.ply", "plate/plate4SD_rolledB.ply"),
}


def _meshes(case: str):
    from nric.io import load_mesh

    if case == "limb":
        import numpy as np

        from nric import shapes

        V, F = shapes.capsule(64, 82, radius=0.2, length=3.0)  # tests/stress/cases.py limb_case(64, 82)
        return V, shapes.bend_limb(V, np.deg2rad(120.0), joint=1.6, width=0.6), F
    if case == "scan40k":
        return _noisy_closed_surface(6)
    a, b = CASES[case]
    A, F = load_mesh(SHARED / a)
    B, _ = load_mesh(SHARED / b)
    return A, B, F


def _noisy_closed_surface(level: int, noise: float = 0.15, seed: int = 7):
    """Issue 17's mesh-size case: an icosphere (level 6: 40962 vertices) with scan-like noise, each vertex pushed
    along its normal by ``noise`` times the mean edge length (Gaussian), stretched to an ellipsoid 0.5 x 0.5 x 1.5,
    and as B the same bent smoothly by 1.2 rad about z (a global deformation: the region rule does not apply)."""
    import numpy as np

    from nric import shapes

    V, F = shapes.icosphere(level)
    normals = V / np.linalg.norm(V, axis=1, keepdims=True)
    mean_edge = np.linalg.norm(V[F] - V[np.roll(F, 1, axis=1)], axis=2).mean()
    rng = np.random.default_rng(seed)
    A = (V + (noise * mean_edge * rng.standard_normal(len(V)))[:, None] * normals) * np.array([0.5, 0.5, 1.5])
    return A, shapes.bend(A, 1.2, axis=2), F


def run_one(case: str, K: int, variant: str) -> dict:
    """One interpolation (in the calling process); the numbers of the table."""
    from nric.geodesic import interpolate

    linear_solver, _, start = variant.partition("+")
    A, B, F = _meshes(case)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        r = interpolate(A, B, F, K, linear_solver=linear_solver, start=start or "linear")
        wall = time.perf_counter() - t0
    stats = r.solver_result.stats
    return {"case": case, "K": K, "variant": variant, "linear_solver": r.settings.get("linear_solver", linear_solver),
            "wall_s": wall, "setup_s": r.wall_time_s["setup"], "optimisation_s": r.wall_time_s["optimisation"],
            "newton_steps": int(r.iterations), "factorizations": int(r.n_factorizations),
            "solves": int(stats.n_inner_iterations), "pcg_iterations": int(stats.n_krylov_iterations),
            "multilevel_s": r.settings.get("start_multilevel", {}).get("seconds", 0.0),
            "path_energy": float(r.path_energy), "max_G": float(r.max_integrability_violation),
            "success": bool(r.success),
            "time_levels": "-".join(str(k) for k in r.settings.get("linear_solver_stats", {}).get("time_levels", []))}


def _fits(rows):
    """Per variant: the exponents of wall time and peak memory in K over the rows that ran."""
    out = []
    for variant in dict.fromkeys(r["variant"] for r in rows):
        done = [r for r in rows if r["variant"] == variant and "wall_s" in r]
        Ks = [r["K"] for r in done]
        out.append({"variant": variant, "K": ",".join(map(str, Ks)),
                    "wall_exponent": fit_exponent(Ks, [r["wall_s"] for r in done]),
                    "memory_exponent": fit_exponent(Ks, [r["peak_rss_GB"] for r in done]),
                    "wall_exponent_K>=8": fit_exponent([k for k in Ks if k >= 8],
                                                       [r["wall_s"] for r in done if r["K"] >= 8])})
    return out


def _plot(rows, path: Path, case: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for variant in dict.fromkeys(r["variant"] for r in rows):
        done = [r for r in rows if r["variant"] == variant and "wall_s" in r]
        Ks = [r["K"] for r in done]
        axes[0].loglog(Ks, [r["wall_s"] for r in done], "o-", label=variant)
        axes[1].loglog(Ks, [r["peak_rss_GB"] for r in done], "o-", label=variant)
    Ks = sorted({r["K"] for r in rows})
    nice = (0.25, 0.5, 1, 2, 3, 5, 10, 20, 30, 50, 100, 200, 300, 500, 1000, 2000, 5000)
    for ax, label, key in zip(axes, ("wall time [s]", "peak memory [GB]"), ("wall_s", "peak_rss_GB")):
        values = [r[key] for r in rows if key in r]
        ax.set_xticks(Ks, [str(k) for k in Ks])
        ax.minorticks_off()
        ticks = [t for t in nice if min(values) / 1.5 <= t <= max(values) * 1.5]
        ax.set_yticks(ticks, [f"{t:g}" for t in ticks])
        ax.set_xlabel("K (steps)")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend()
    fig.suptitle(f"{case}: KKT-Newton path solve by linear solver and start (one thread)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default="finger", choices=(*CASES, "limb", "scan40k"))
    ap.add_argument("--steps", default="4,8,16,32")
    ap.add_argument("--variants", "--solvers", dest="variants", default="direct,multigrid,auto,auto+multilevel")
    ap.add_argument("--skip-direct-above", type=int, default=16,
                    help="no direct runs above this K (finger K = 32: about 7 GB and 13 minutes extrapolated)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per run")
    ap.add_argument("--csv", type=Path, default=ROOT / "benchmarks" / "results" / "bench_frames.csv")
    ap.add_argument("--plot", action="store_true", help="also write the plot (matplotlib) beside the CSV")
    args = ap.parse_args(argv)
    rows = []
    for K in [int(k) for k in args.steps.split(",")]:
        reference = None
        for variant in args.variants.split(","):
            if variant.startswith("direct") and K > args.skip_direct_above:
                continue
            try:
                row, rss = isolated("benchmarks.bench_frames.run_one", args.case, K, variant, timeout=args.timeout)
                row["peak_rss_GB"] = rss / 2**30
            except Exception as exc:  # reported in the table: one failed run must not end the benchmark
                row = {"case": args.case, "K": K, "variant": variant, "error": str(exc)[:200]}
            if "path_energy" in row:
                steps, solves = max(row["newton_steps"], 1), max(row["solves"], 1)
                row["pcg_per_step"] = row["pcg_iterations"] / steps
                row["pcg_per_solve"] = row["pcg_iterations"] / solves
                if variant == "direct":
                    reference = row["path_energy"]
                if reference is not None:
                    row["rel_energy_vs_direct"] = abs(row["path_energy"] - reference) / reference
            rows.append(row)
            print_table(f"{args.case}: (so far)", rows[-1:], list(rows[-1]))
            write_csv(args.csv, rows)
    columns = ["K", "variant", "linear_solver", "wall_s", "peak_rss_GB", "newton_steps", "factorizations", "solves",
               "pcg_iterations", "pcg_per_step", "pcg_per_solve", "multilevel_s", "path_energy",
               "rel_energy_vs_direct", "max_G", "success"]
    print_table(f"{args.case}: KKT-Newton path solve by linear solver and start (single-threaded; one run, side by "
                "side)", rows, columns)
    fits = _fits(rows)
    print_table(f"{args.case}: exponents fitted in K", fits, list(fits[0]) if fits else [])
    fit_csv = args.csv.with_name(args.csv.stem + "_fit.csv")
    write_csv(fit_csv, fits)
    if args.plot:
        _plot(rows, args.csv.with_suffix(".png"), args.case)
    print(f"\nwritten {args.csv}, {fit_csv}" + (f", {args.csv.with_suffix('.png')}" if args.plot else ""))


if __name__ == "__main__":
    main()
