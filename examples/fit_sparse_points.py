"""Fit a mesh to a few target points through learnable NRIC, with the shell energy as the regulariser.

A flat 11 x 11 sheet (the connectivity of ``data/plate``) is deformed so that 12 of its vertices ("markers") reach
their positions on a rolled copy of the sheet. The unknowns are the sheet's NRIC (:class:`nric.nn.NRICShape`,
admissible by construction); the loss is

    sum over markers |X_m - target_m|^2  +  alpha * W[z_flat, z]  +  beta * |G(z)|^2,

the shell energy ``W`` (membrane + bending, :class:`nric.nn.ShellEnergyModule`) keeping the rest of the sheet
elastic and the integrability residual ``G`` keeping ``z`` the NRIC of a mesh. ``X`` is integrated from ``z``
along the dual tree from its seed face, which stays where it is in the flat sheet (``placement=False``: NRIC know
shapes only up to a rigid motion); the target is first moved rigidly to put its seed face where the sheet's is,
so that the fit starts from a placement that matches it.

Run ``python examples/fit_sparse_points.py [--steps N] [--out DIR]``; it prints the marker error, the error of
all vertices (the markers fix only 12 of 121) and the integrability residual, and with ``--out`` writes the
initial, fitted and target meshes as PLY files. About 5 s on one CPU core.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from nric import shapes  # noqa: E402
from nric.nn import NRICShape, ShellEnergyModule  # noqa: E402


def _align_seed_face(target: np.ndarray, reference: np.ndarray, face: np.ndarray) -> np.ndarray:
    """Move ``target`` rigidly so that the three vertices of ``face`` best match ``reference`` (Kabsch)."""
    X, Y = target[face], reference[face]
    cx, cy = X.mean(0), Y.mean(0)
    U, _, Wt = np.linalg.svd((X - cx).T @ (Y - cy))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Wt))])
    return (target - cx) @ (U @ D @ Wt) + cy


def main(steps: int = 400, resolution: int = 10, n_markers: int = 12, alpha: float = 0.1, beta: float = 10.0,
         lr: float = 1e-2, out: Path | None = None, verbose: bool = True) -> dict:
    """Run the fit; returns the final numbers (also printed with ``verbose``)."""
    torch.manual_seed(0)
    V, F = shapes.grid(resolution, resolution)
    # The target is aligned to the seed face below, so the seed face stays where it is: a learnable placement
    # would add a rigid motion that six markers hardly fix (measured: the reduced fit's marker error 0.027 ->
    # 0.10 of the start's with it).
    shape = NRICShape(V, F, placement=False)
    seed_face = shape.topo.faces[shape.topo.dual_tree.seeds[0]]
    target = _align_seed_face(shapes.roll(V, 0.3, axis=0), V, seed_face)
    rng = np.random.default_rng(1)
    markers = np.sort(rng.choice(len(V), size=n_markers, replace=False))
    target_t = torch.from_numpy(target)
    z_flat = shape.z.detach().clone()
    energy = ShellEnergyModule(F, reference=V)  # default weight for this sheet's size
    opt = torch.optim.Adam(shape.parameters(), lr=lr)
    start = time.perf_counter()
    for step in range(steps):
        opt.zero_grad()
        X = shape()
        fit = (X[markers] - target_t[markers]).pow(2).sum()
        loss = fit + alpha * energy(z_flat, shape.z) + beta * shape.integrability().pow(2).sum()
        loss.backward()
        opt.step()
        if verbose and (step % 100 == 0 or step == steps - 1):
            print(f"step {step:4d}  loss {loss.item():.4e}  marker error {fit.sqrt().item():.3e}")
    with torch.no_grad():
        X = shape()
        result = {
            "steps": steps,
            "seconds": time.perf_counter() - start,
            "marker_rms": float((X[markers] - target_t[markers]).pow(2).sum(-1).mean().sqrt()),
            "vertex_rms": float((X - target_t).pow(2).sum(-1).mean().sqrt()),
            "initial_vertex_rms": float((torch.from_numpy(V) - target_t).pow(2).sum(-1).mean().sqrt()),
            "max_integrability": float(shape.integrability().abs().max()),
        }
    if verbose:
        print("markers: rms {marker_rms:.2e}; all vertices: rms {vertex_rms:.2e} (flat start {initial_vertex_rms:.2e}); "
              "max |G| {max_integrability:.1e}; {seconds:.1f} s".format(**result))
    if out is not None:
        from nric.io import save_mesh

        out.mkdir(parents=True, exist_ok=True)
        save_mesh(out / "initial.ply", V, F)
        save_mesh(out / "fitted.ply", X.numpy(), F)
        save_mesh(out / "target.ply", target, F)
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--out", type=Path, default=None, help="write initial, fitted and target PLY files here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    main(steps=args.steps, out=args.out)
