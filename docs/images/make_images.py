"""Regenerate the pictures of README.md: ``python docs/images/make_images.py [--out DIR]`` (about 30 s).

1. ``twist_filmstrip.png``: a closed bar twisted by 210 degrees, the NRIC geodesic (top) against the linear blend
   of vertex positions (bottom), which pinches the bar to a near line half way and stretches it back; membrane
   energy density of each step painted, one colour range for both rows.
2. ``bar_filmstrip.png``: ``data/bar`` (twisted by 90 degrees), the geodesic against the linear NRIC blend
   (``--method linear``), bending energy of each step.
3. ``bar_plot.png``: ``nric plot`` of the reports of the two runs of 2.

nric has no position-blend method (``--method linear`` blends NRIC, not positions), so this script writes
those frames itself; everything else runs the ``nric`` commands README.md lists, printed as they run. Work
files go to ``--out`` (default ``out/images``); the pictures to this folder. Pictures need no screen (EGL).
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
TWIST = 7 * np.pi / 6  # past 180 degrees; an exact 180 would collapse the blend's far end to the axis
N_STEPS = 8


def nric(*argv) -> None:
    """Run ``nric ARGV`` (this interpreter's nric_cli), from the repository root, echoing the command."""
    argv = [str(a) for a in argv]
    print("$ nric " + shlex.join(argv), flush=True)
    subprocess.run([sys.executable, "-m", "nric_cli", *argv], check=True, cwd=REPO)


def twisted_bar(out: Path) -> tuple:
    """A closed 4 x 4 x 24-cell bar straight and twisted by ``TWIST``, written to ``out``: their paths."""
    from nric import shapes
    from nric.io import save_mesh

    V, F = shapes.closed_bar(n_across=4, n_along=24, width=0.45, length=1.5)
    out.mkdir(parents=True, exist_ok=True)
    a, b = out / "bar_straight.ply", out / "bar_twisted210.ply"
    save_mesh(a, V, F)
    save_mesh(b, shapes.twist(V, TWIST, axis=2), F)
    return a, b


def position_blend(a: Path, b: Path, folder: Path, n_steps: int) -> None:
    """``(1 - t) A + t B`` at ``t = k / n_steps`` as ``folder/frame_NNN.ply``: what averaging positions gives."""
    import shutil

    from nric.io import load_mesh, save_mesh

    A, F = load_mesh(a)
    B, _ = load_mesh(b)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    for k in range(n_steps + 1):
        t = k / n_steps
        save_mesh(folder / f"frame_{k:03d}.ply", (1 - t) * A + t * B, F)
    print(f"# wrote the position blend: {n_steps + 1} frames to {folder}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/images"), help="work folder (default out/images)")
    args = parser.parse_args(argv)
    out = args.out if args.out.is_absolute() else REPO / args.out
    rel = out.relative_to(REPO) if out.is_relative_to(REPO) else out

    # 1. The twist past 180 degrees: geodesic against the position blend.
    a, b = twisted_bar(out)
    a, b = a.relative_to(REPO) if a.is_relative_to(REPO) else a, b.relative_to(REPO) if b.is_relative_to(REPO) else b
    nric("interpolate", a, b, "--steps", N_STEPS, "--out", rel / "nric_geodesic", "--force", "--no-progress")
    position_blend(REPO / a, REPO / b, out / "position_blend", N_STEPS)
    nric("view", "--frames", rel / "nric_geodesic", "--compare", rel / "position_blend", "--quantity", "membrane",
         "--size", "400x300", "--filmstrip", "docs/images/twist_filmstrip.png")

    # 2. and 3. data/bar: geodesic against the linear NRIC blend, pictures and plot.
    bar = ("data/bar/bar_straight.ply", "data/bar/bar_twisted.ply")
    nric("interpolate", *bar, "--steps", N_STEPS, "--out", rel / "bar", "--force", "--no-progress")
    nric("interpolate", *bar, "--steps", N_STEPS, "--method", "linear", "--out", rel / "bar_linear", "--force",
         "--no-progress")
    nric("view", "--frames", rel / "bar", "--compare", rel / "bar_linear", "--quantity", "bending",
         "--size", "400x300", "--filmstrip", "docs/images/bar_filmstrip.png")
    nric("plot", rel / "bar" / "report.json", rel / "bar_linear" / "report.json", "-o", "docs/images/bar_plot.png",
         "--dpi", "100")
    return 0


if __name__ == "__main__":
    sys.exit(main())
