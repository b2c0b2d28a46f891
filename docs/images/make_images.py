"""Regenerate the pictures of README.md: ``python docs/images/make_images.py [--out DIR] [--only NAME ...]``.

1. ``twist_filmstrip.png``: a closed bar twisted by 210 degrees, the NRIC geodesic (top) against the linear blend
   of vertex positions (bottom), which pinches the bar to a near line half way and stretches it back; membrane
   energy density of each step painted, one colour range for both rows.
2. ``bar_filmstrip.png``: ``data/bar`` (twisted by 90 degrees), the geodesic against the linear NRIC blend
   (``--method linear``), bending energy of each step.
3. ``bar_plot.png``: ``nric plot`` of the reports of the two runs of 2.
4. ``extrapolate_filmstrip.png``: ``nric extrapolate``, a flat bar (a ribbon) and the same twisted by 45 degrees
   shot on to 180 degrees (top) against extrapolating the vertex positions (bottom), which fans the bar out;
   length strain of each step painted.
5. ``mean_filmstrip.png``: ``nric mean`` of a limb (a capsule) bent by 0, 45 and 135 degrees at its elbow: the
   three poses, their elastic mean, and the average of their vertex positions (which shortens the forearm).
6. ``transfer_filmstrip.png``: ``nric transfer``: the geodesic A -> B (the ribbon bent by 90 degrees, top) and the
   path C -> D it was carried over to (C the ribbon twisted by 90 degrees, bottom).
7. ``resample_filmstrip.png``: a 4-step geodesic (the limb bent from 0 to 135 degrees, top, its 5 frames repeated
   as the time slider goes) resampled to 17 frames by geodesic subdivision (``nric interpolate --frames 17``,
   bottom); the spline mode is run too, for its cost and its error against the exact frames (not pictured).

nric has no position-blend, position-extrapolation or position-average method, so this script writes those
frames itself, as it writes the input meshes of 1 and 4 to 7 (``nric.shapes``); everything else runs the ``nric``
commands README.md lists, printed as they run, each followed by its wall time and the cost its report gives. Work
files go to ``--out`` (default ``out/images``); the pictures to this folder. Pictures need no screen (EGL).
``--only NAME ...`` makes some of them (names as above, without ``.png``); about 90 s for all.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
TWIST = 7 * np.pi / 6  # past 180 degrees; an exact 180 would collapse the blend's far end to the axis
N_STEPS = 8
PICTURES = ("twist_filmstrip", "bar_filmstrip", "bar_plot", "extrapolate_filmstrip", "mean_filmstrip",
            "transfer_filmstrip", "resample_filmstrip")
POSES = (0, 45, 135)  # elbow angles of the limb, degrees


def nric(*argv) -> None:
    """Run ``nric ARGV`` (this interpreter's nric_cli), from the repository root, echoing the command."""
    argv = [str(a) for a in argv]
    print("$ nric " + shlex.join(argv), flush=True)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "nric_cli", *argv], check=True, cwd=REPO)
    print(f"# {time.perf_counter() - t0:.1f} s wall, start-up included", flush=True)


def cost(report: Path, resample: bool = False) -> None:
    """Print the wall time and iterations a report gives (what README quotes as the command's cost); with
    ``resample``, the resampling's times and the spline's error where the report holds them."""
    r = json.loads(Path(report).read_text())
    wall = r.get("wall_time_s", {})
    parts = [f"{k} {v:.2f} s" for k, v in wall.items() if isinstance(v, (int, float))]
    its = r.get("iterations")
    print(f"# cost ({rel_to_repo(Path(report))}): " + ", ".join(parts)
          + (f"; {its} iterations" if its is not None else ""), flush=True)
    if resample and "resample" in r:
        res = r["resample"]
        parts = [f"{k} {v:.2f} s" for k, v in res.get("wall_time_s", {}).items()]
        print(f"#   resampling ({res['mode']}, {res['n_frames']} frames): " + ", ".join(parts), flush=True)
        error = res.get("error")
        if error:
            print(f"#   spline against exact: max vertex deviation {error['max_vertex_deviation']:.1e} x diagonal, "
                  f"path energy {error['relative_energy_excess']:.1e} higher, max |G| of the spline's NRIC "
                  f"{error['max_integrability_violation']:.1e}", flush=True)


def rel_to_repo(path: Path) -> Path:
    return path.relative_to(REPO) if path.is_relative_to(REPO) else path


def ribbon(out: Path) -> dict:
    """A closed 0.12 x 0.4 x 1.5 bar (4 x 4 x 24 cells on its surface) straight, twisted and bent: their paths."""
    from nric import shapes
    from nric.io import save_mesh

    V, F = shapes.closed_bar(n_across=4, n_along=24, width=0.4, length=1.5)
    V[:, 0] *= 0.3  # thin along x, the axis shapes.bend turns the bar towards: it bends the easy way
    out.mkdir(parents=True, exist_ok=True)
    meshes = {"straight": V, "twisted45": shapes.twist(V, np.pi / 4, axis=2),
              "twisted90": shapes.twist(V, np.pi / 2, axis=2), "bent90": shapes.bend(V, np.pi / 2, axis=2)}
    paths = {}
    for name, W in meshes.items():
        paths[name] = out / f"ribbon_{name}.ply"
        save_mesh(paths[name], W, F)
    return {k: rel_to_repo(v) for k, v in paths.items()}


def limb_poses(out: Path) -> list:
    """A capsule (370 vertices) bent at its elbow by each angle of ``POSES``, as ``out/pose_ANGLE.ply``."""
    from nric import shapes
    from nric.io import save_mesh

    V, F = shapes.capsule(n_around=16, n_rings=24, radius=0.25, length=2.0)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for angle in POSES:
        paths.append(out / f"pose_{angle}.ply")
        save_mesh(paths[-1], shapes.bend_limb(V, np.radians(angle), joint=1.0, width=0.6, towards=0), F)
    return [rel_to_repo(p) for p in paths]


def position_extrapolation(a: Path, a1: Path, folder: Path, n_steps: int) -> None:
    """``A + k (A1 - A)`` for ``k = 0 .. n_steps`` as ``folder/frame_NNN.ply``: what extrapolating positions gives."""
    import shutil

    from nric.io import load_mesh, save_mesh

    A, F = load_mesh(a)
    A1, _ = load_mesh(a1)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    for k in range(n_steps + 1):
        save_mesh(folder / f"frame_{k:03d}.ply", A + k * (A1 - A), F)
    print(f"# wrote the position extrapolation: {n_steps + 1} frames to {folder}")


def position_average(paths, out: Path) -> None:
    """The average of the vertex positions of ``paths``, written to ``out``."""
    from nric.io import load_mesh, save_mesh

    meshes = [load_mesh(p) for p in paths]
    save_mesh(out, np.mean([V for V, _ in meshes], axis=0), meshes[0][1])
    print(f"# wrote the position average of {len(paths)} meshes to {out}")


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
    parser.add_argument("--only", nargs="+", choices=PICTURES, metavar="NAME",
                        help="make these pictures only: " + ", ".join(PICTURES))
    args = parser.parse_args(argv)
    out = args.out if args.out.is_absolute() else REPO / args.out
    rel = rel_to_repo(out)
    wanted = set(args.only or PICTURES)

    # 1. The twist past 180 degrees: geodesic against the position blend.
    if "twist_filmstrip" in wanted:
        a, b = (rel_to_repo(p) for p in twisted_bar(out))
        nric("interpolate", a, b, "--steps", N_STEPS, "--out", rel / "nric_geodesic", "--force", "--no-progress")
        position_blend(REPO / a, REPO / b, out / "position_blend", N_STEPS)
        nric("view", "--frames", rel / "nric_geodesic", "--compare", rel / "position_blend", "--quantity", "membrane",
             "--size", "400x300", "--filmstrip", "docs/images/twist_filmstrip.png")

    # 2. and 3. data/bar: geodesic against the linear NRIC blend, pictures and plot.
    if {"bar_filmstrip", "bar_plot"} & wanted:
        bar = ("data/bar/bar_straight.ply", "data/bar/bar_twisted.ply")
        nric("interpolate", *bar, "--steps", N_STEPS, "--out", rel / "bar", "--force", "--no-progress")
        nric("interpolate", *bar, "--steps", N_STEPS, "--method", "linear", "--out", rel / "bar_linear", "--force",
             "--no-progress")
        nric("view", "--frames", rel / "bar", "--compare", rel / "bar_linear", "--quantity", "bending",
             "--size", "400x300", "--filmstrip", "docs/images/bar_filmstrip.png")
        nric("plot", rel / "bar" / "report.json", rel / "bar_linear" / "report.json", "-o",
             "docs/images/bar_plot.png", "--dpi", "100")

    ribbons = ribbon(out) if {"extrapolate_filmstrip", "transfer_filmstrip"} & wanted else None
    poses = limb_poses(out / "mean") if {"mean_filmstrip", "resample_filmstrip"} & wanted else None

    # 4. Geodesic shooting: the ribbon twisted by 45 degrees, shot on for 4 steps, against extrapolated positions.
    if "extrapolate_filmstrip" in wanted:
        nric("extrapolate", ribbons["straight"], ribbons["twisted45"], "--steps", 4, "--out", rel / "geodesic_shot",
             "--force", "--no-progress")
        cost(out / "geodesic_shot" / "report.json")
        position_extrapolation(REPO / ribbons["straight"], REPO / ribbons["twisted45"],
                               out / "position_extrapolation", 4)
        nric("view", "--frames", rel / "geodesic_shot", "--compare", rel / "position_extrapolation", "--quantity",
             "length-strain", "--size", "360x230", "--filmstrip", "docs/images/extrapolate_filmstrip.png")

    # 5. The elastic mean of three poses of a limb, beside the poses and the average of their positions. The
    #    poses lie far apart (0 to 135 degrees): the default start (the average of their NRIC) does not converge
    #    within 100 iterations here, the medoid (the 45 degree pose) does in a few.
    if "mean_filmstrip" in wanted:
        nric("mean", *poses, "--start", "medoid", "--placement", 1, "--out", rel / "mean" / "mean.ply", "--force",
             "--no-progress")
        cost(out / "mean" / "mean.json")
        position_average([REPO / p for p in poses], out / "mean" / "average.ply")
        nric("view", "--animate", *poses, rel / "mean" / "mean.ply", rel / "mean" / "average.ply", "--quantity",
             "none", "--size", "300x460", "--filmstrip", "docs/images/mean_filmstrip.png")

    # 6. Transfer: the bend A -> B carried over to the twisted ribbon C; the geodesic A -> B shown above C -> D.
    if "transfer_filmstrip" in wanted:
        abc = (ribbons["straight"], ribbons["bent90"], ribbons["twisted90"])
        nric("transfer", *abc, "--steps", 4, "--out", rel / "transfer" / "D.ply", "--path", rel / "transfer" / "C_to_D",
             "--force")
        cost(out / "transfer" / "D.json")
        nric("interpolate", *abc[:2], "--steps", 4, "--out", rel / "transfer" / "A_to_B", "--force", "--no-progress")
        nric("view", "--frames", rel / "transfer" / "A_to_B", "--compare", rel / "transfer" / "C_to_D", "--quantity",
             "none", "--frames-shown", 3, "--size", "360x320", "--filmstrip", "docs/images/transfer_filmstrip.png")

    # 7. Resampling: a 4-step geodesic of the limb (0 to 135 degrees) to 17 frames.
    if "resample_filmstrip" in wanted:
        nric("interpolate", poses[0], poses[-1], "--steps", 4, "--out", rel / "resample" / "K4", "--force",
             "--no-progress")
        cost(out / "resample" / "K4" / "report.json")
        nric("interpolate", poses[0], poses[-1], "--steps", 4, "--frames", 17, "--out", rel / "resample" / "resampled",
             "--force", "--no-progress")
        cost(out / "resample" / "resampled" / "report.json", resample=True)
        nric("interpolate", poses[0], poses[-1], "--steps", 4, "--frames", 17, "--resample", "spline",
             "--resample-error", "--out", rel / "resample" / "spline", "--force", "--no-progress")  # cost, error only
        cost(out / "resample" / "spline" / "report.json", resample=True)
        nric("view", "--frames", rel / "resample" / "K4", "--compare", rel / "resample" / "resampled", "--quantity",
             "none", "--frames-shown", 9, "--size", "220x310", "--filmstrip", "docs/images/resample_filmstrip.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
