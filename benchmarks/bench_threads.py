"""torch intra-op threads: the same small and large workloads with 1 and with the default thread count.

    python benchmarks/bench_threads.py [--repeats 15]

Why: on a 2-core machine torch's default thread pool can make the many small tensor operations of a solver
slower than one thread (and contends with the second process a CI run or a user has going). The CLI, tests and
benchmarks default to one thread (``NRIC_NUM_THREADS`` overrides it for the CLI). Writes
benchmarks/results/bench_threads.csv.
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
from nric.coords import nric_map, to_nric  # noqa: E402
from nric.energies import ShellEnergy  # noqa: E402
from nric.integrability import Integrability  # noqa: E402
from nric.topology import Topology  # noqa: E402


def median_time(fn, repeats):
    fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def workloads():
    out = {}
    for level in (2, 6):
        V, F = shapes.icosphere(level)
        topo = Topology.from_faces(F)
        W = shapes.twist(V, 0.5)
        Vt = torch.tensor(V, requires_grad=True)
        z0 = torch.from_numpy(to_nric(V, topo))
        z1 = torch.from_numpy(to_nric(W, topo))
        energy = ShellEnergy(topo)
        integ = Integrability(topo)
        tag = f"{len(F)} faces"
        out[f"NRIC map fwd+bwd, {tag}"] = lambda Vt=Vt, topo=topo: torch.autograd.grad(nric_map(Vt, topo).sum(), Vt)
        out[f"energy value+grad, {tag}"] = lambda e=energy, a=z0, b=z1: e.derivatives(a, b, order=1)
        out[f"integrability + Jacobian, {tag}"] = lambda i=integ, z=z1: i.jacobian_values(z)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_threads.csv"))
    args = ap.parse_args(argv)
    default_threads = torch.get_num_threads()
    counts = sorted({1, default_threads})
    rows = []
    for name, fn in workloads().items():
        row = {"workload": name}
        for n in counts:
            torch.set_num_threads(n)
            row[f"threads_{n}_ms"] = 1e3 * median_time(fn, args.repeats)
        row["ratio_default_over_1"] = row[f"threads_{counts[-1]}_ms"] / row["threads_1_ms"]
        rows.append(row)
    print(f"median of {args.repeats} repeats; default thread count here: {default_threads}")
    print(f"{'workload':<42}" + "".join(f"{f'{n} thread(s) ms':>18}" for n in counts) + f"{'default/1':>12}")
    for r in rows:
        print(f"{r['workload']:<42}" + "".join(f"{r[f'threads_{n}_ms']:>18.3f}" for n in counts)
              + f"{r['ratio_default_over_1']:>12.2f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
