"""Mesh input and output. (Basic version: the full validation layer is being written.)"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["load_mesh"]


def load_mesh(path):
    """Load ``(V, F)`` from PLY/OBJ/OFF/STL without merging or reordering vertices."""
    import trimesh

    path = Path(path)
    mesh = trimesh.load(path, process=False, maintain_order=True, force="mesh")
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
