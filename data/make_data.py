"""Generate the small meshes shipped in ``data/`` (deterministic; rerun to reproduce them bit for bit).

Each folder holds one set of meshes in correspondence (same ``F``, vertex ``i`` is the same material point):

``plate/``     an 11 x 11 vertex flat sheet (121 vertices, 200 faces) rolled two ways: a quarter turn about an
               axis parallel to y (``plate_rolledA``) and about an axis parallel to x (``plate_rolledB``).
               Both are isometric to the flat sheet; the README's main command interpolates A -> B.
``cylinder/``  an open tube (16 around, 8 along) and the same tube bent by 90 degrees.
``bar/``       a closed box-shaped bar (3 x 3 x 12 cells on its surface) and the same bar twisted by 90 degrees.

Usage: ``python data/make_data.py [--out DIR]`` (default: the folder of this script). Files are ascii PLY with
float64 coordinates written through :func:`nric.io.save_mesh`, so the text is exact and diffs stay readable.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(HERE.parent))

from nric import shapes  # noqa: E402
from nric.io import save_mesh, validate_mesh  # noqa: E402


def mesh_sets() -> dict:
    """``{folder: {file name: (V, F)}}`` of every shipped mesh."""
    V_plate, F_plate = shapes.grid(10, 10)
    V_cyl, F_cyl = shapes.cylinder(16, 8, radius=0.25, length=2.0)
    V_bar, F_bar = shapes.closed_bar()
    return {
        "plate": {
            "plate_rolledA.ply": (shapes.roll(V_plate, 0.25, axis=0), F_plate),
            "plate_rolledB.ply": (shapes.roll(V_plate, 0.25, axis=1), F_plate),
        },
        "cylinder": {
            "cylinder_straight.ply": (V_cyl, F_cyl),
            "cylinder_bent.ply": (shapes.bend(V_cyl, np.pi / 2, axis=2), F_cyl),
        },
        "bar": {
            "bar_straight.ply": (V_bar, F_bar),
            "bar_twisted.ply": (shapes.twist(V_bar, np.pi / 2, axis=2), F_bar),
        },
    }


def write_all(out: Path) -> list[Path]:
    written = []
    for folder, meshes in mesh_sets().items():
        (out / folder).mkdir(parents=True, exist_ok=True)
        for file_name, (V, F) in meshes.items():
            path = out / folder / file_name
            validate_mesh(V, F, name=str(path))
            save_mesh(path, V, F, binary=False)
            written.append(path)
    return written


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE, help="target folder (default: %(default)s)")
    args = parser.parse_args(argv)
    for path in write_all(args.out):
        print(f"wrote {path} ({path.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
