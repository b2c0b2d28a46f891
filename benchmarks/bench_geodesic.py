"""Geodesic solvers side by side: wall time, iterations, factorisations and energy, in one run.

    python benchmarks/bench_geodesic.py [--quick] [--cases plate121,plate4SD,finger4,finger8]
                                        [--methods kkt,al,nodal] [--threads 1]

Cases (meshes from ../shared/data): plate121 rolled A -> B with K = 14, plate4SD with K = 8, finger 0 -> 1 with
K = 4 and K = 8. For each case every method runs on the same machine in the same process; the table gives the
ratios to the default solver (kkt). Writes benchmarks/results/bench_geodesic.csv.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nric.geodesic import interpolate  # noqa: E402
from nric.io import load_mesh  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
CASES = {
    "plate121": ("plate/plate121_rolledA.ply", "plate/plate121_rolledB.ply", 14),
    "plate4SD": ("plate/plate4SD_rolledA.ply", "plate/plate4SD_rolledB.ply", 8),
    "finger4": ("finger/finger0.ply", "finger/finger1.ply", 4),
    "finger8": ("finger/finger0.ply", "finger/finger1.ply", 8),
}
METHODS = {
    "kkt": dict(method="geodesic", solver="kkt"),
    "al": dict(method="geodesic", solver="augmented-lagrangian"),
    "nodal": dict(method="nodal"),
    "linear": dict(method="linear"),
}


def run_case(name, methods, repeats):
    a, b, K = CASES[name]
    A, F = load_mesh(DATA / a)
    B, _ = load_mesh(DATA / b)
    rows = []
    for m in methods:
        times, res = [], None
        for _ in range(repeats):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                t = time.perf_counter()
                res = interpolate(A, B, F, K, **METHODS[m])
                times.append(time.perf_counter() - t)
        rows.append({
            "case": name, "method": m, "n_steps": K, "n_vertices": len(A),
            "wall_s": float(np.median(times)),
            "optimisation_s": res.wall_time_s["optimisation"],
            "iterations": res.iterations, "factorizations": res.n_factorizations,
            "path_energy": res.path_energy,
            "max_G": res.max_integrability_violation,
            "step_ratio": float(res.step_energies.max() / res.step_energies.min()),
            "success": res.success,
        })
        print(f"  {name:<9} {m:<7} {rows[-1]['wall_s']:8.2f} s  it={res.iterations:<4} "
              f"fact={res.n_factorizations:<5} E={res.path_energy:.10f}  ok={res.success}", flush=True)
    base = next((r for r in rows if r["method"] == "kkt"), rows[0])
    for r in rows:
        r["time_ratio_to_kkt"] = r["wall_s"] / base["wall_s"]
        r["energy_rel_diff_to_kkt"] = (r["path_energy"] - base["path_energy"]) / base["path_energy"]
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="plate121 only, kkt and al")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--methods", default="kkt,al,nodal,linear")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_geodesic.csv"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cases = ["plate121"] if args.quick else args.cases.split(",")
    methods = ["kkt", "al"] if args.quick else args.methods.split(",")
    rows = []
    for c in cases:
        rows += run_case(c, methods, args.repeats)
    cols = ["case", "method", "n_steps", "wall_s", "time_ratio_to_kkt", "iterations", "factorizations",
            "path_energy", "energy_rel_diff_to_kkt", "max_G", "step_ratio", "success"]
    print()
    print(" ".join(f"{c:>14}" for c in cols))
    for r in rows:
        print(" ".join(f"{r[c]:>14.6g}" if isinstance(r[c], float) else f"{str(r[c]):>14}" for c in cols))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
