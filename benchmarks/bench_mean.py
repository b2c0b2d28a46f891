"""The elastic mean of 10 poses of a 5k-vertex closed mesh: time, peak memory, iterations, max |G|.

    python benchmarks/bench_mean.py [--poses 10] [--seed 1 [2 ...]] [--n-around 64] [--n-rings 82] [--start average]
                                    [--out benchmarks/results/bench_mean.csv]

The poses: a closed capsule (``nric.shapes.capsule``, 64 x 82: 5186 vertices, 15552 edges, radius 0.2, length 3)
whose end is bent at a random angle (20 to 120 degrees) towards a random side at a random joint, and twisted
about its axis by a random angle (up to 60 degrees); ``--seed`` draws another set (the checks below do not
depend on which). The mean runs in a fresh process (``benchmarks.common.isolated``: its own peak RSS, one torch
thread, no cached ordering), then is checked here independently of the solver: ``max |G|`` of the returned
NRIC by :func:`nric.integrability.integrability`, and the first-order residual ``max |grad f - J^T lam|`` with
``grad f`` by autograd of :class:`nric.energies.ShellEnergy` and least-squares multipliers for the library's
sparse Jacobian (normal equations). Writes one CSV row per run and prints the table.

Reference: the reference C++ implementation's NRIC mean (augmented Lagrangian) of 10 poses of a 5k-vertex closed
mesh did not finish its first outer iteration in 6.5 minutes.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import isolated, print_table, write_csv  # noqa: E402


def poses(n_poses: int, seed: int, n_around: int = 64, n_rings: int = 82):
    """``(inputs (n_poses, n_vertices, 3), F)``: the capsule bent and twisted ``n_poses`` ways."""
    from nric import shapes

    V, F = shapes.capsule(n_around, n_rings, radius=0.2, length=3.0)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_poses):  # loop over poses
        angle = np.deg2rad(rng.uniform(20.0, 120.0))
        towards = int(rng.integers(0, 2))
        sign = rng.choice([-1.0, 1.0])
        P = V.copy()
        P[:, towards] *= sign  # bend towards -axis as well: mirror, bend, mirror back
        P = shapes.bend_limb(P, angle, joint=rng.uniform(1.3, 1.9), width=0.6, towards=towards)
        P[:, towards] *= sign
        P = shapes.twist(P, np.deg2rad(rng.uniform(-60.0, 60.0)), axis=2)
        out.append(P)
    return np.stack(out), F


def run_mean(inputs, F, start="medoid"):
    """One mean (in the isolated process): the report and the NRIC and positions of the mean."""
    import torch

    from nric.space import ShapeSpace

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    result = ShapeSpace(F).mean(inputs, start=start)
    wall = time.perf_counter() - t0
    return {"report": result.report(), "z": result.z, "vertices": result.vertices, "wall_s": wall}


def independent_check(z, inputs, F, weights, bending_weight):
    """``(max |G|, max |grad f - J^T lam|, max |grad f|)`` at ``z``, without the solver or the problem classes."""
    import scipy.sparse as sp
    import torch
    from scipy.sparse.linalg import splu

    from nric.coords import to_nric
    from nric.energies import ShellEnergy
    from nric.integrability import Integrability
    from nric.topology import Topology

    topo = Topology.from_faces(F)
    E = topo.n_edges
    Z = torch.from_numpy(to_nric(inputs, topo))
    zt = torch.tensor(z, requires_grad=True)
    energy = ShellEnergy(topo, bending_weight=bending_weight)
    f = (torch.as_tensor(weights) * energy.value(Z, zt[None].expand(len(Z), -1))).sum()
    (g,) = torch.autograd.grad(f, zt)
    constraints = Integrability(topo)
    G = constraints.values(zt.detach()).numpy()
    free = np.concatenate([np.arange(E), E + np.asarray(topo.interior_edges)])
    J = sp.csr_matrix(constraints.jacobian(zt.detach()))[:, free]
    g = g.numpy()[free]
    JJt = (J @ J.T).tocsc()
    eps = 1e-12 * float(JJt.diagonal().mean())  # the six redundant rows of a closed surface: minimum norm
    lam = splu(JJt + eps * sp.identity(JJt.shape[0], format="csc")).solve(J @ g)
    return float(np.abs(G).max()), float(np.abs(g - J.T @ lam).max()), float(np.abs(g).max())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--poses", type=int, default=10)
    parser.add_argument("--seed", type=int, nargs="+", default=[1], help="one run per seed (pose set)")
    parser.add_argument("--n-around", type=int, default=64)
    parser.add_argument("--n-rings", type=int, default=82)
    parser.add_argument("--start", choices=("average", "medoid"), default="medoid")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "bench_mean.csv")
    args = parser.parse_args(argv)

    rows, ok = [], True
    for seed in args.seed:  # loop over pose sets, each mean in a fresh process
        inputs, F = poses(args.poses, seed, args.n_around, args.n_rings)
        out, rss = isolated("benchmarks.bench_mean.run_mean", inputs, F, args.start, timeout=1800)
        report = out["report"]
        violation, residual, g_max = independent_check(out["z"], inputs, F, report["weights"],
                                                       report["settings"]["bending_weight"])
        rows.append({"n_poses": args.poses, "seed": seed, "n_vertices": report["n_vertices"],
                     "n_edges": report["n_edges"], "start": args.start, "wall_s": out["wall_s"],
                     "setup_s": report["wall_time_s"]["setup"], "optimisation_s": report["wall_time_s"]["optimisation"],
                     "peak_rss_gb": rss / 1e9, "iterations": report["iterations"],
                     "factorizations": report["n_factorizations"], "max_G_solver": report["max_integrability_violation"],
                     "max_G_check": violation, "kkt_residual_check": residual, "max_grad_f": g_max,
                     "energy": report["energy"], "success": report["success"], "message": report["message"],
                     "backend": report["factorization_backend"]})
        ok = ok and report["success"] and violation <= 1e-9
        write_csv(args.out, rows)  # after every run: a later failure keeps the earlier rows
    print_table("elastic mean", rows, ["n_poses", "seed", "n_vertices", "wall_s", "setup_s", "peak_rss_gb",
                                       "iterations", "factorizations", "max_G_check", "kkt_residual_check",
                                       "max_grad_f", "energy", "success"])
    print(f"\nwrote {args.out}")
    return 0 if ok else 1

if __name__ == "__main__":
    sys.exit(main())
