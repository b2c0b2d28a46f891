"""Many frames: the KKT-Newton path solve with the direct whole-path factor against PCG + V-cycle in time.

    python benchmarks/bench_frames.py [--case finger] [--steps 4,8,16] [--solvers direct,multigrid]
                                      [--skip-direct-above 16] [--timeout 1800]

Every (K, linear solver) runs in a fresh single-threaded process of its own (``common.isolated``), so the peak
resident memory is that run's alone (it includes the interpreter, numpy, torch: about 0.3-0.4 GB). Columns:
wall time of the whole ``interpolate`` call, peak memory, Newton iterations, KKT matrices factorised, M^-1
solves (``n_inner_iterations``), PCG iterations in total, per Newton step and per solve, path energy and its
relative difference to the direct solver's, max |G|. Writes benchmarks/results/bench_frames.csv.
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

from benchmarks.common import SHARED, isolated, print_table, write_csv  # noqa: E402

CASES = {
    "finger": ("finger/finger0.ply", "finger/finger1.ply"),
    "plate121": ("plate/plate121_rolledA.ply", "plate/plate121_rolledB.ply"),
    "plate4SD": ("plate/plate4SD_rolledA.ply", "plate/plate4SD_rolledB.ply"),
}


def run_one(case: str, K: int, linear_solver: str) -> dict:
    """One interpolation (in the calling process); the numbers of the table."""
    from nric.geodesic import interpolate
    from nric.io import load_mesh

    a, b = CASES[case]
    A, F = load_mesh(SHARED / a)
    B, _ = load_mesh(SHARED / b)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        r = interpolate(A, B, F, K, linear_solver=linear_solver)
        wall = time.perf_counter() - t0
    stats = r.solver_result.stats
    return {"case": case, "K": K, "linear_solver": r.settings.get("linear_solver", linear_solver),
            "wall_s": wall, "setup_s": r.wall_time_s["setup"], "optimisation_s": r.wall_time_s["optimisation"],
            "newton_steps": int(r.iterations), "factorizations": int(r.n_factorizations),
            "solves": int(stats.n_inner_iterations), "pcg_iterations": int(stats.n_krylov_iterations),
            "path_energy": float(r.path_energy), "max_G": float(r.max_integrability_violation),
            "success": bool(r.success),
            "time_levels": "-".join(str(k) for k in r.settings.get("linear_solver_stats", {}).get("time_levels", []))}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default="finger", choices=tuple(CASES))
    ap.add_argument("--steps", default="4,8,16")
    ap.add_argument("--solvers", default="direct,multigrid")
    ap.add_argument("--skip-direct-above", type=int, default=16,
                    help="no direct runs above this K (finger K = 32: about 7 GB and 13 minutes extrapolated)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per run")
    ap.add_argument("--csv", type=Path, default=ROOT / "benchmarks" / "results" / "bench_frames.csv")
    args = ap.parse_args(argv)
    rows = []
    for K in [int(k) for k in args.steps.split(",")]:
        reference = None
        for solver in args.solvers.split(","):
            if solver == "direct" and K > args.skip_direct_above:
                continue
            try:
                row, rss = isolated("benchmarks.bench_frames.run_one", args.case, K, solver, timeout=args.timeout)
                row["peak_rss_GB"] = rss / 2**30
            except Exception as exc:  # reported in the table: one failed run must not end the benchmark
                row = {"case": args.case, "K": K, "linear_solver": solver, "error": str(exc)[:200]}
            if "path_energy" in row:
                steps, solves = max(row["newton_steps"], 1), max(row["solves"], 1)
                row["pcg_per_step"] = row["pcg_iterations"] / steps
                row["pcg_per_solve"] = row["pcg_iterations"] / solves
                if solver == "direct":
                    reference = row["path_energy"]
                if reference is not None:
                    row["rel_energy_vs_direct"] = abs(row["path_energy"] - reference) / reference
            rows.append(row)
            print_table(f"{args.case}: KKT-Newton, direct vs PCG + V-cycle in time (so far)", rows[-1:],
                        list(rows[-1]))
            write_csv(args.csv, rows)
    columns = ["K", "linear_solver", "wall_s", "peak_rss_GB", "newton_steps", "factorizations", "solves",
               "pcg_iterations", "pcg_per_step", "pcg_per_solve", "path_energy", "rel_energy_vs_direct", "max_G",
               "success"]
    print_table(f"{args.case}: KKT-Newton path solve, direct whole-path factor vs PCG + V-cycle in time "
                "(single-threaded; times from a shared machine)", rows, columns)
    print(f"\nwritten {args.csv}")


if __name__ == "__main__":
    main()
