"""Throughput of the torch modules: forward + backward, in shapes per second, by batch size, threads and device.

Measured on the finger mesh (``../shared/data/finger/finger0.ply``, 2046 vertices, 6132 edges; an icosphere of
similar size when the shared data are missing), a batch of noisy copies of it, for

* ``encoder``:        ``NRICMap``, positions -> NRIC;
* ``energy``:         ``ShellEnergyModule(z_ref, z)`` (``check=False``), gradient in ``z``;
* ``energy_checked``: the same with the default ``check=True`` (on the CPU a host test; elsewhere asynchronous);
* ``integrability``:  ``IntegrabilityModule``, the residuals ``G(z)``;
* ``decoder_frames``: ``NRICDecoder(method="frames")``, NRIC -> positions;
* ``decoder_lsq``:    ``NRICDecoder(method="least_squares")`` (scipy on the CPU, one solve per shape; batch 1 only,
  it is a per-shape solver).

Each step is the module's forward pass on a batch and the backward of ``sum(output^2)``; the time is the median of
``--repeats`` steps after a warm-up. Runs with 1 and 2 torch threads on the CPU and, when CUDA is available, on
the GPU (synchronised timing). Prints a table and writes ``benchmarks/results/bench_torch.csv``. Not a test.

Usage::

    PYTHONPATH=. python benchmarks/bench_torch.py [--quick] [--repeats R] [--batches 1 8 64] [--threads 1 2]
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nric import shapes  # noqa: E402
from nric.nn import IntegrabilityModule, NRICDecoder, NRICMap, ShellEnergyModule  # noqa: E402
from nric.topology import Topology  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "bench_torch.csv"
FINGER = ROOT.parent / "shared" / "data" / "finger" / "finger0.ply"


def load_mesh():
    if FINGER.exists():
        from nric.io import load_mesh as load

        V, F = load(FINGER)
        return V, F, "finger0"
    V, F = shapes.icosphere(4)  # 2562 vertices: a stand-in of the finger's size
    return V, F, "icosphere4"


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def median_step(step, repeats, device):
    step()  # warm-up: index caches on the device, allocator
    _sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        _sync(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def workloads(V, F, batch, device, dtype):
    topo = Topology.from_faces(F)
    rng = np.random.default_rng(0)
    scale = 1e-3 * np.linalg.norm(V.max(0) - V.min(0))
    Vb = torch.tensor(V[None] + scale * rng.standard_normal((batch, *V.shape)), dtype=dtype, device=device)
    nmap = NRICMap(topo)
    with torch.no_grad():
        Z = nmap(Vb)
        z_ref = nmap(torch.tensor(V, dtype=dtype, device=device))
    energy, checked = ShellEnergyModule(topo, check=False, reference=V), ShellEnergyModule(topo, reference=V)
    integ = IntegrabilityModule(topo)
    frames = NRICDecoder(topo, reference=V, method="frames").to(device=device, dtype=dtype)
    jobs = {
        "encoder": (nmap, Vb),
        "energy": (lambda z: energy(z_ref, z), Z),
        "energy_checked": (lambda z: checked(z_ref, z), Z),
        "integrability": (integ, Z),
        "decoder_frames": (frames, Z),
    }
    if batch == 1:
        jobs["decoder_lsq"] = (NRICDecoder(topo, reference=V), Z * (1 + 1e-3))
    return jobs


def run_case(V, F, batch, device, dtype, repeats):
    rows = []
    for name, (fn, x) in workloads(V, F, batch, device, dtype).items():
        x = x.detach().clone().requires_grad_()

        def step(fn=fn, x=x):
            x.grad = None
            fn(x).pow(2).sum().backward()

        reps = max(3, repeats // 4) if name == "decoder_lsq" else repeats
        seconds = median_step(step, reps, device)
        rows.append({"module": name, "batch": batch, "seconds": seconds, "shapes_per_s": batch / seconds})
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="batch sizes 1 and 8, fewer repeats")
    parser.add_argument("--repeats", type=int, default=None, help="timed steps per measurement (default 9, quick 3)")
    parser.add_argument("--batches", type=int, nargs="*", default=None, help="batch sizes (default 1 8 64)")
    parser.add_argument("--threads", type=int, nargs="*", default=[1, 2], help="CPU thread counts (default 1 2)")
    parser.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    parser.add_argument("--no-cuda", action="store_true", help="skip the GPU even when there is one")
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"CSV file (default {RESULTS})")
    args = parser.parse_args(argv)
    repeats = args.repeats or (3 if args.quick else 9)
    batches = args.batches or ([1, 8] if args.quick else [1, 8, 64])
    dtype = getattr(torch, args.dtype)
    V, F, mesh = load_mesh()
    cases = [("cpu", t) for t in args.threads]
    if torch.cuda.is_available() and not args.no_cuda:
        cases.append(("cuda", 1))
    print(f"{mesh}: {len(V)} vertices, {len(F)} faces; {args.dtype}; forward + backward, median of {repeats}")
    header = f"{'device':>6} {'thr':>3} {'batch':>5} | " + " | ".join(f"{m:>14}" for m in
                                                                      ("encoder", "energy", "energy_checked",
                                                                       "integrability", "decoder_frames",
                                                                       "decoder_lsq"))
    print("shapes per second")
    print(header)
    print("-" * len(header))
    rows = []
    for device_name, threads in cases:
        torch.set_num_threads(threads)
        device = torch.device(device_name)
        for batch in batches:
            case = run_case(V, F, batch, device, dtype, repeats)
            by = {r["module"]: r["shapes_per_s"] for r in case}
            cells = " | ".join(f"{by[m]:>14.1f}" if m in by else f"{'-':>14}" for m in
                               ("encoder", "energy", "energy_checked", "integrability", "decoder_frames",
                                "decoder_lsq"))
            print(f"{device_name:>6} {threads:>3} {batch:>5} | {cells}", flush=True)
            for r in case:
                rows.append({"mesh": mesh, "device": device_name, "threads": threads, "dtype": args.dtype, **r})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        for r in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
