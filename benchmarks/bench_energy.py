"""Shell energy timings: NRIC (ShellEnergy) against nodal (NodalShellEnergy) on icospheres.

For each icosphere level (20 * 4**level faces) the undeformed shape is the sphere and the deformed one a smooth
twist and bend of it. Timed (median of ``--repeats`` runs after one warm-up call, which also builds the cached
patterns):

* ``nric_grad``:  ``ShellEnergy.derivatives(order=1)``  (value and both gradients);
* ``nric_hess``:  ``ShellEnergy.derivatives(order=2)`` plus the three blocks assembled into scipy CSR;
* ``nodal_grad``: ``NodalShellEnergy.derivatives(order=1)``;
* ``nodal_hess``: ``NodalShellEnergy.derivatives(order=2)`` plus the three blocks into scipy CSR;
* ``nodal_setup``: the first nodal Hessian call (patterns, element assignment, scatter maps).

Prints a table and writes ``benchmarks/results/bench_energy.csv``. Not a test.

Usage::

    PYTHONPATH=. python benchmarks/bench_energy.py [--quick] [--threads N] [--repeats R] [--levels 2 3 ...]
"""

from __future__ import annotations

import argparse
import csv
import statistics
import time
from pathlib import Path

import torch

from nric import shapes
from nric.coords import nric_map
from nric.energies import HESSIAN_BLOCKS, ShellEnergy
from nric.energies.nodal import NodalShellEnergy
from nric.topology import Topology

RESULTS = Path(__file__).resolve().parent / "results" / "bench_energy.csv"
TARGETS_80K = {"nric_grad": 0.050, "nric_hess": 0.300}  # seconds, for about 80k faces (icosphere level 6)


def _median_time(func, repeats: int) -> float:
    func()  # warm-up: caches, patterns, allocator
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        func()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _shapes(level: int):
    V, F = shapes.icosphere(level)
    W = shapes.bend(shapes.twist(V, 0.8, axis=2), 0.6, axis=2)
    return V, W, F


def bench_level(level: int, repeats: int) -> dict:
    V, W, F = _shapes(level)
    topo = Topology.from_faces(F)
    nric_energy = ShellEnergy(topo)
    nodal_energy = NodalShellEnergy(topo)
    V_ref, V_def = torch.tensor(V), torch.tensor(W)
    with torch.no_grad():
        z_ref, z_def = nric_map(V_ref, topo), nric_map(V_def, topo)

    def nric_hess():
        d = nric_energy.derivatives(z_ref, z_def, order=2, check=False)
        return [nric_energy.assemble_hessian(b, d.hessian[b][2]) for b in HESSIAN_BLOCKS]

    def nodal_hess():
        d = nodal_energy.derivatives(V_ref, V_def, order=2, check=False)
        return [nodal_energy.assemble_hessian(b, d.hessian[b][2]) for b in HESSIAN_BLOCKS]

    start = time.perf_counter()
    nodal_hess()
    nodal_setup = time.perf_counter() - start
    row = {
        "level": level,
        "n_vertices": topo.n_vertices,
        "n_faces": topo.n_faces,
        "nric_grad": _median_time(lambda: nric_energy.derivatives(z_ref, z_def, order=1, check=False), repeats),
        "nric_hess": _median_time(nric_hess, repeats),
        "nodal_grad": _median_time(lambda: nodal_energy.derivatives(V_ref, V_def, order=1, check=False), repeats),
        "nodal_hess": _median_time(nodal_hess, repeats),
        "nodal_setup": nodal_setup,
        "nric_hess_nnz": sum(m.nnz for m in nric_hess()),
        "nodal_hess_nnz": sum(m.nnz for m in nodal_hess()),
    }
    row["grad_ratio"] = row["nodal_grad"] / row["nric_grad"]
    row["hess_ratio"] = row["nodal_hess"] / row["nric_hess"]
    return row


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small meshes only (icosphere levels 2-4)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per measurement (default 7)")
    parser.add_argument("--levels", type=int, nargs="*", help="icosphere levels (default 2-6, or 2-4 with --quick)")
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"CSV file (default {RESULTS})")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    levels = args.levels or (list(range(2, 5)) if args.quick else list(range(2, 7)))

    header = (f"{'level':>5} {'faces':>7} | {'NRIC v+g':>9} {'NRIC hess':>10} | {'nodal v+g':>10} {'nodal hess':>11}"
              f" {'setup':>7} | {'ratio v+g':>9} {'ratio hess':>10}")
    print(f"shell energy, torch threads = {args.threads}, median of {args.repeats} (ms; ratio = nodal / NRIC)")
    print(header)
    print("-" * len(header))
    rows = []
    for level in levels:
        r = bench_level(level, args.repeats)
        rows.append(r)
        ms = {k: 1e3 * r[k] for k in ("nric_grad", "nric_hess", "nodal_grad", "nodal_hess", "nodal_setup")}
        print(f"{level:>5} {r['n_faces']:>7} | {ms['nric_grad']:>9.1f} {ms['nric_hess']:>10.1f} | "
              f"{ms['nodal_grad']:>10.1f} {ms['nodal_hess']:>11.1f} {ms['nodal_setup']:>7.0f} | "
              f"{r['grad_ratio']:>9.2f} {r['hess_ratio']:>10.2f}", flush=True)
    big = [r for r in rows if r["n_faces"] >= 80_000]
    for r in big:
        for key, limit in TARGETS_80K.items():
            status = "meets" if r[key] <= limit else "MISSES"
            print(f"target {key} <= {1e3 * limit:.0f} ms at {r['n_faces']} faces: {1e3 * r[key]:.1f} ms ({status})")

    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]) + ["threads", "repeats"])
        writer.writeheader()
        for r in rows:
            writer.writerow({**{k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()},
                             "threads": args.threads, "repeats": args.repeats})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
