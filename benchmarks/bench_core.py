"""Timings of the foundation on icospheres from 320 to about 80k faces (median of repeats).

    python benchmarks/bench_core.py [--quick] [--repeats 7] [--threads 1]

Prints a table and writes benchmarks/results/bench_core.csv. Rows: topology construction (all tables, one-rings
and dual tree), NRIC map forward + backward, sparse NRIC Jacobian assembly, integrability values + Jacobian,
frame reconstruction, least-squares reconstruction from a perturbed start.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nric import shapes  # noqa: E402
from nric.coords import nric_jacobian, nric_map, to_nric  # noqa: E402
from nric.topology import Topology  # noqa: E402

TARGETS_80K = {"topology": 0.5, "nric_fwd_bwd": 0.030, "integrability_jac": 0.150, "frames": 0.100}


def median_time(fn, repeats):
    fn()  # warm-up (caches, allocator)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bench_level(level, repeats):
    from nric.integrability import Integrability
    from nric.reconstruct import reconstruct

    V, F = shapes.icosphere(level)
    V = shapes.twist(V * np.array([1.0, 0.8, 1.3]), 0.6)
    row = {"faces": len(F), "vertices": len(V)}

    def topo_build():
        t = Topology.from_faces(F, len(V))
        t.one_rings
        t.dual_tree
        t.genus
        return t

    row["topology"] = median_time(topo_build, repeats)
    topo = topo_build()
    Vt = torch.tensor(V, requires_grad=True)
    w = torch.randn(2 * topo.n_edges, dtype=torch.float64)

    def fwd_bwd():
        z = nric_map(Vt, topo)
        (g,) = torch.autograd.grad(z, Vt, w)
        return g

    row["nric_fwd_bwd"] = median_time(fwd_bwd, repeats)
    row["nric_jacobian"] = median_time(lambda: nric_jacobian(V, topo), repeats)
    z = torch.from_numpy(to_nric(V, topo))
    integ = Integrability(topo)

    def integ_jac():
        integ.values(z)
        integ.jacobian_values(z)

    row["integrability_jac"] = median_time(integ_jac, repeats)
    row["frames"] = median_time(lambda: reconstruct(z.numpy(), topo, method="frames", like=V), repeats)
    rng = np.random.default_rng(0)
    V0 = V + rng.uniform(-1, 1, V.shape) * np.abs(V).mean() * 0.005
    row["least_squares"] = median_time(
        lambda: reconstruct(z.numpy(), topo, method="least-squares", V0=V0, like=V), max(1, repeats // 3))
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small meshes only")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_core.csv"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    levels = [2, 3] if args.quick else [2, 3, 4, 5, 6]
    rows = [bench_level(lv, args.repeats) for lv in levels]
    cols = ["topology", "nric_fwd_bwd", "nric_jacobian", "integrability_jac", "frames", "least_squares"]
    print(f"threads={args.threads}, median of {args.repeats} repeats, seconds")
    print(f"{'faces':>8} {'verts':>7} " + " ".join(f"{c:>17}" for c in cols))
    for r in rows:
        print(f"{r['faces']:>8} {r['vertices']:>7} " + " ".join(f"{r[c]:>17.4f}" for c in cols))
    last = rows[-1]
    if last["faces"] >= 80000:
        print("\ntargets at 80k faces:")
        for k, target in TARGETS_80K.items():
            print(f"  {k:<18} {last[k]:.4f} s  (target {target} s)  {'ok' if last[k] <= target else 'MISSED'}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=["faces", "vertices", *cols, "threads"])
        wr.writeheader()
        for r in rows:
            wr.writerow({**r, "threads": args.threads})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
