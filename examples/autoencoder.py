"""A small mesh autoencoder whose decoder outputs NRIC, and its latent interpolation against the NRIC geodesic.

Data: a family of 11 x 11 sheets (the connectivity of ``data/plate``) rolled by varying amounts about an axis
parallel to y, and about one parallel to x (two branches meeting at the flat sheet), generated in code with
:func:`nric.shapes.roll`; the example's inputs are their NRIC.

Model: an MLP encoder ``z -> latent (2)`` and an MLP decoder ``latent -> (u, theta)``, turned into NRIC by the
admissible map ``lengths = l_flat * exp(w tanh(u / w))`` (:func:`nric.nn.admissible_lengths`: every triangle valid
for any network output) and ``dihedrals = theta``. Loss: NRIC reconstruction (relative length errors and angle
errors) plus ``gamma * |G(z_dec)|^2``, the integrability residual (:class:`nric.nn.IntegrabilityModule`), so the
decoder learns to output the NRIC of meshes. Positions are never needed for training.

Comparison: between the two most rolled shapes of different branches, the latent line
``decode((1 - t) code_A + t code_B)`` against the time-discrete geodesic (:func:`nric.nn.geodesic_path`). Both
paths are turned into meshes by the least-squares decoder (:class:`nric.nn.NRICDecoder`, tree independent), and
the script reports the path energy ``K sum W`` of each (evaluated on the meshes' NRIC), the integrability residual
of the latent path's decoded NRIC, and the largest vertex distance between the two paths (after a rigid fit).

Run ``python examples/autoencoder.py [--steps N]``. About 15 s on one CPU core.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from nric import shapes  # noqa: E402
from nric.coords import nric_map  # noqa: E402
from nric.nn import (  # noqa: E402
    IntegrabilityModule,
    NRICDecoder,
    NRICMap,
    ShellEnergyModule,
    admissible_lengths,
    geodesic_path,
    length_box,
)
from nric.topology import Topology  # noqa: E402


def rolled_family(resolution: int = 10, n_per_branch: int = 12, max_amount: float = 0.25):
    """``(V (n, n_vertices, 3), F, labels (n, 2))``: sheets rolled about two axes; ``labels`` = (axis, amount)."""
    V, F = shapes.grid(resolution, resolution)
    meshes, labels = [], []
    for axis in (0, 1):
        for amount in np.linspace(max_amount / n_per_branch, max_amount, n_per_branch):
            meshes.append(shapes.roll(V, amount, axis=axis))
            labels.append((axis, amount))
    return np.stack(meshes), F, np.array(labels)


class NRICAutoencoder(nn.Module):
    """MLP encoder and decoder around a 2-dimensional latent space; the decoder's output is admissible NRIC."""

    def __init__(self, topo: Topology, reference_lengths: torch.Tensor, latent: int = 2, hidden: int = 64):
        super().__init__()
        E = topo.n_edges
        self.E = E
        self.register_buffer("l0", reference_lengths)
        self.register_buffer("box", length_box(reference_lengths, topo))
        mask = torch.zeros(E, dtype=torch.float64)
        mask[torch.as_tensor(np.array(topo.interior_edges))] = 1.0
        self.register_buffer("interior", mask)
        self.encoder = nn.Sequential(nn.Linear(2 * E, hidden), nn.Tanh(), nn.Linear(hidden, latent))
        self.decoder = nn.Sequential(nn.Linear(latent, hidden), nn.Tanh(), nn.Linear(hidden, 2 * E))
        self.double()

    def features(self, z):
        """Inputs of the encoder: log length ratios to the flat sheet (scaled) and the angles."""
        return torch.cat([torch.log(z[..., : self.E] / self.l0) / self.box, z[..., self.E:]], -1)

    def encode(self, z):
        return self.encoder(self.features(z))

    def decode(self, code):
        out = self.decoder(code)
        lengths = admissible_lengths(out[..., : self.E], self.l0, self.box)
        return torch.cat([lengths, out[..., self.E:] * self.interior], -1)

    def forward(self, z):
        return self.decode(self.encode(z))


def _rigid_fit_distance(X, Y):
    """Largest vertex distance after the best rigid motion of X onto Y."""
    cx, cy = X.mean(0), Y.mean(0)
    U, _, Wt = np.linalg.svd((X - cx).T @ (Y - cy))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Wt))])
    return float(np.linalg.norm((X - cx) @ (U @ D @ Wt) + cy - Y, axis=1).max())


def main(steps: int = 1500, resolution: int = 10, n_per_branch: int = 12, n_steps: int = 6, gamma: float = 1.0,
         lr: float = 1e-2, verbose: bool = True) -> dict:
    """Train, interpolate, compare; returns the numbers (also printed with ``verbose``)."""
    torch.manual_seed(0)
    start = time.perf_counter()
    V, F, _ = rolled_family(resolution, n_per_branch)
    flat, _ = shapes.grid(resolution, resolution)
    topo = Topology.from_faces(F)
    nmap, integrability = NRICMap(topo), IntegrabilityModule(topo)
    Z = nmap(torch.from_numpy(V))
    l_flat = nric_map(torch.from_numpy(flat), topo)[: topo.n_edges]
    model = NRICAutoencoder(topo, l_flat)
    E = topo.n_edges
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    for step in range(steps):
        opt.zero_grad()
        Zd = model(Z)
        rec = ((torch.log(Zd[:, :E] / Z[:, :E]) / model.box).pow(2).sum(-1) + (Zd[:, E:] - Z[:, E:]).pow(2).sum(-1)).mean()
        G = integrability(Zd).pow(2).sum(-1).mean()
        loss = rec + gamma * G
        if step == 0:
            initial = float(rec.detach())
        loss.backward()
        opt.step()
        if verbose and (step % 300 == 0 or step == steps - 1):
            print(f"step {step:5d}  reconstruction {rec.item():.3e}  integrability {G.item():.3e}")
    train_seconds = time.perf_counter() - start

    # The two most rolled shapes of the two branches, their latent line and their geodesic.
    ia, ib = n_per_branch - 1, 2 * n_per_branch - 1
    A, B = torch.from_numpy(V[ia]), torch.from_numpy(V[ib])
    t = torch.linspace(0, 1, n_steps + 1, dtype=torch.float64)[:, None]
    with torch.no_grad():
        codes = model.encode(Z[[ia, ib]])
        Z_latent = model.decode((1 - t) * codes[0] + t * codes[1])
    Z_geodesic = geodesic_path(A, B, topo, n_steps).detach()
    decoder = NRICDecoder(topo, reference=flat)
    with torch.no_grad():
        X_latent = decoder(Z_latent).numpy()
        X_geodesic = decoder(Z_geodesic).numpy()
    energy = ShellEnergyModule(topo, reference=(A, B))  # the weight geodesic_path(A, B) resolves

    def path_energy(X):
        Zx = nmap(torch.from_numpy(X))
        return float(n_steps * energy(Zx[:-1], Zx[1:]).sum())

    result = {
        "train_seconds": train_seconds,
        "initial_reconstruction": initial,
        "reconstruction": float(rec.detach()),
        "integrability": float(G.detach()),
        "latent_max_integrability": float(integrability(Z_latent).abs().max()),
        "latent_path_energy": path_energy(X_latent),
        "geodesic_path_energy": path_energy(X_geodesic),
        "max_vertex_distance": max(_rigid_fit_distance(X_latent[k], X_geodesic[k]) for k in range(n_steps + 1)),
        "end_distance": max(_rigid_fit_distance(X_latent[k], V[i]) for k, i in ((0, ia), (n_steps, ib))),
        "seconds": time.perf_counter() - start,
    }
    if verbose:
        print("latent path: energy {latent_path_energy:.4f}, max |G| of the decoded NRIC "
              "{latent_max_integrability:.1e}, ends within {end_distance:.2e} of the inputs\n"
              "geodesic:    energy {geodesic_path_energy:.4f}\n"
              "largest vertex distance between the two paths (rigid fit per shape) {max_vertex_distance:.3f}; "
              "{seconds:.1f} s in all".format(**result))
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500)
    args = parser.parse_args()
    torch.set_num_threads(1)
    main(steps=args.steps)
