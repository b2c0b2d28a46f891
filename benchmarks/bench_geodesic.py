"""Geodesic solvers side by side: wall time, iterations, factorisations, solves, energy and peak memory.

    python benchmarks/bench_geodesic.py [--quick] [--cases plate121,finger4,...]
                                        [--methods kkt,al,nodal] [--threads 1] [--baseline REV]

``--baseline REV`` runs every case with this checkout's solver and with the solver of git revision ``REV``
(checked out into a temporary worktree), each in a fresh process of its own (so each has its own peak memory),
alternating, on the same input arrays, in the same run; the old rows are marked ``@REV``.

Cases: the speed issue's table. plate121 rolled A -> B with K = 14, plate4SD with K = 8 and 14, finger 0 -> 1
with K = 4 and 8 (meshes from ../shared/data), and two generated closed surfaces: ``sphere2k5``, an icosphere
of 2562 vertices bent and twisted, and ``limb5k``, a capsule of 5186 vertices whose end bends by 120 degrees
(the stress suite's large-deformation case), both with K = 4. Without ``--baseline`` every method runs in this
process and the table gives the ratios to the default solver (kkt). Writes benchmarks/results/bench_geodesic.csv.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("NRIC_CACHE_DIR", "off")  # cold solves (the subprocesses inherit it)

from nric.geodesic import interpolate  # noqa: E402
from nric.io import load_mesh  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
CASES = {
    "plate121": ("plate/plate121_rolledA.ply", "plate/plate121_rolledB.ply", 14),
    "plate4SD": ("plate/plate4SD_rolledA.ply", "plate/plate4SD_rolledB.ply", 8),
    "plate4SD14": ("plate/plate4SD_rolledA.ply", "plate/plate4SD_rolledB.ply", 14),
    "finger4": ("finger/finger0.ply", "finger/finger1.ply", 4),
    "finger8": ("finger/finger0.ply", "finger/finger1.ply", 8),
    "sphere2k5": ("generated", "icosphere level 4, bent 0.8 and twisted 0.6", 4),
    "limb5k": ("generated", "capsule 64 x 82, end bent by 120 degrees", 4),
}


def case_meshes(name):
    """``(A, B, F, K)`` of a case."""
    a, b, K = CASES[name]
    if a != "generated":
        A, F = load_mesh(DATA / a)
        B, _ = load_mesh(DATA / b)
        return A, B, F, K
    from nric import shapes

    if name == "sphere2k5":
        V, F = shapes.icosphere(4)
        return V, shapes.twist(shapes.bend(V, 0.8), 0.6), F, K
    V, F = shapes.capsule(64, 82, radius=0.2, length=3.0)
    return V, shapes.bend_limb(V, np.deg2rad(120.0), joint=1.6, width=0.6), F, K


METHODS = {
    "kkt": dict(method="geodesic", solver="kkt"),
    "al": dict(method="geodesic", solver="augmented-lagrangian"),
    "nodal": dict(method="nodal"),
    "linear": dict(method="linear"),
}


def run_case(name, methods, repeats):
    A, B, F, K = case_meshes(name)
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
            "solves": _solves(res), "path_energy": res.path_energy,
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


def _solves(res):
    """Triangular solves with the KKT factor (the solver's inner iterations), if the solver counts them."""
    stats = getattr(getattr(res, "solver_result", None), "stats", None)
    return int(stats.n_inner_iterations) if stats is not None else None


def _case_in_subprocess(tree, name, m, meshes):
    """One case with the ``nric`` found in ``tree``, in a fresh process (its own timing and peak memory), on
    the arrays saved in ``meshes`` (an ``.npz`` with ``A``, ``B``, ``F``)."""
    import json
    import os
    import subprocess

    K = CASES[name][2]
    code = ("import json, resource, sys, time, warnings; warnings.simplefilter('ignore'); "
            "import numpy as np, torch; torch.set_num_threads(1); "
            "from nric.geodesic import interpolate; "
            f"d = np.load({str(meshes)!r}); A, B, F = d['A'], d['B'], d['F']; "
            f"kw = {METHODS[m]!r}; "
            # warm-up on a small pair: lazy imports and first-call set-up are not part of the solve's time
            f"interpolate(d['wA'], d['wB'], d['wF'], 2, **kw); "
            f"t = time.perf_counter(); r = interpolate(A, B, F, {K}, **kw); "
            "w = time.perf_counter() - t; "
            "st = getattr(getattr(r, 'solver_result', None), 'stats', None); "
            "print(json.dumps(dict(wall_s=w, iterations=r.iterations, "
            "factorizations=r.n_factorizations, solves=None if st is None else int(st.n_inner_iterations), "
            "path_energy=r.path_energy, max_G=r.max_integrability_violation, success=bool(r.success), "
            "peak_rss_GB=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6)))")
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, "-c", code], cwd=str(tree), env=env, capture_output=True, text=True,
                         check=True)
    return {"case": name, "n_steps": K, **json.loads(out.stdout.strip().splitlines()[-1])}


def run_side_by_side(rev, cases, methods):
    """Every case with this checkout's solver and with revision ``rev``'s (a temporary git worktree), each in
    its own process, alternating, so that both see the same machine state."""
    import subprocess
    import tempfile

    rows = []
    with tempfile.TemporaryDirectory(prefix="nric-baseline-") as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), rev], check=True,
                       capture_output=True)
        try:
            for name in cases:
                A, B, F, _ = case_meshes(name)
                meshes = Path(tmp) / f"{name}.npz"
                wA, wB, wF, _ = case_meshes("plate121") if DATA.exists() else (A, B, F, None)
                np.savez(meshes, A=A, B=B, F=F, wA=wA, wB=wB, wF=wF)
                for m in methods:
                    for label, where in ((m, ROOT), (f"{m}@{rev}", tree)):
                        row = dict(_case_in_subprocess(where, name, m, meshes), method=label)
                        rows.append(row)
                        print(f"  {name:<10} {label:<14} {row['wall_s']:8.2f} s  it={row['iterations']:<4} "
                              f"fact={row['factorizations']:<5} solves={row['solves']} "
                              f"E={row['path_energy']:.12f} "
                              f"rss={row['peak_rss_GB']:.2f} GB", flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], capture_output=True)
    for r in rows:
        ours = next(o for o in rows if o["case"] == r["case"] and o["method"] == r["method"].split("@")[0])
        r["time_ratio_to_kkt"] = r["wall_s"] / ours["wall_s"]
        r["energy_rel_diff_to_kkt"] = (r["path_energy"] - ours["path_energy"]) / ours["path_energy"]
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="plate121 only, kkt and al")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--methods", default="kkt,al,nodal,linear")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_geodesic.csv"))
    ap.add_argument("--baseline", default=None, help="git revision whose solver runs the same cases (same run)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cases = ["plate121"] if args.quick else args.cases.split(",")
    methods = ["kkt", "al"] if args.quick else args.methods.split(",")
    rows = []
    if args.baseline:
        rows = run_side_by_side(args.baseline, cases, [m for m in methods if m in ("kkt", "al", "nodal")])
    else:
        for c in cases:
            rows += run_case(c, methods, args.repeats)
    cols = ["case", "method", "n_steps", "wall_s", "time_ratio_to_kkt", "iterations", "factorizations",
            "solves", "path_energy", "energy_rel_diff_to_kkt", "max_G", "peak_rss_GB", "success"]
    print()
    print(" ".join(f"{c:>14}" for c in cols))
    for r in rows:
        print(" ".join(f"{r.get(c, ''):>14.6g}" if isinstance(r.get(c), float) else f"{str(r.get(c, '')):>14}"
                       for c in cols))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
        wr.writeheader()
        wr.writerows(rows)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
