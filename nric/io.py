"""Mesh files in and out, and the checks every mesh passes before nric uses it.

Reading never merges, drops or reorders vertices: vertex ``i`` of the file is row ``i`` of ``V`` and face ``f``
is row ``f`` of ``F``, so meshes in correspondence stay in correspondence. Counts are checked against what the
file states (PLY element counts, the OFF header, the number of OBJ ``v``/``f`` lines), and non-triangle faces
are refused before any loader could triangulate them silently.

Formats
-------
``.ply``  ascii and binary, read through trimesh's PLY parser (its raw element tables, so nothing is
          triangulated or merged). ``float`` properties are read as float32 and widened exactly to float64,
          which reproduces the numbers the GOAST reference implementation sees.
``.obj``  read by nric itself: trimesh (5.x) resolves negative (relative) indices against the end of the
          file instead of the current vertex count, regroups faces by material and duplicates vertices
          with ``usemtl``, and needs Pillow for files with texture coordinates.
``.off``  read by nric itself (trimesh triangulates polygons silently and drops the header check).
``.stl``  read through trimesh. STL stores three corners per facet and no vertex indices, so exactly
          coincident corners are merged, numbered in order of first appearance (the only ordering an STL
          file defines). STL is not written.

Writing (:func:`save_mesh`) is atomic and keeps float64 coordinates bit for bit (PLY stores doubles, OBJ and
OFF use ``%.17g``). :func:`atomic_write` is the same mechanism for any other output file.

Validation (:func:`validate_mesh`) raises the specific :mod:`nric.errors` class naming the mesh, what was
expected, what was found and the first offending element: non-finite coordinates, indices out of range,
repeated or duplicate faces, unused vertices, non-manifold edges and vertices, inconsistent orientation
(these through :meth:`nric.topology.Topology.from_faces`) and faces of (near) zero area.
"""

from __future__ import annotations

import errno
import io
import itertools
import os
import re
import secrets
from contextlib import contextmanager, suppress
from pathlib import Path

import numpy as np

from .errors import MeshValidationError, NRICError
from .topology import Topology, check_same_connectivity

__all__ = [
    "MESH_FORMATS",
    "load_mesh",
    "load_meshes",
    "read_mesh",
    "validate_mesh",
    "mesh_quality",
    "face_shape",
    "check_same_connectivity",
    "save_mesh",
    "atomic_write",
    "check_output_path",
]

MESH_FORMATS = (".ply", ".obj", ".off", ".stl")
_WRITABLE = (".ply", ".obj", ".off")

# A face is degenerate when its smallest height is at most DEGENERATE_ULPS units in the last place of its own
# coordinates: below that, rounding the coordinates to the stored precision could have made a collinear
# triangle look like this one. Thin but real triangles (slivers) pass and are reported (see mesh_quality).
DEGENERATE_ULPS = 4
# Faces whose aspect ratio (longest edge over smallest height; 1.15 for an equilateral triangle) exceeds this
# are slivers: valid, but worth a warning.
SLIVER_ASPECT_RATIO = 1e3


# =========================================================================== loading
def load_mesh(path, *, name: str | None = None, validate: bool = True, degenerate_rtol: float | None = None):
    """Read a triangle mesh without merging or reordering vertices.

    Parameters
    ----------
    path : str or path-like
        A ``.ply``, ``.obj``, ``.off`` or ``.stl`` file.
    name : str, optional
        How the mesh is called in error messages (default: the path).
    validate : bool
        Run :func:`validate_mesh` (default). Parse-level problems (missing file, unknown format, counts that
        disagree with the file, non-triangle faces) are raised either way.
    degenerate_rtol : float, optional
        Tolerance of the zero-area check (see :func:`validate_mesh`); the default follows the precision the
        file stores the coordinates in. ``0`` refuses only exactly collinear faces.

    Returns
    -------
    V : (n_vertices, 3) float64 array
    F : (n_faces, 3) int64 array

    Raises
    ------
    FileNotFoundError
        No such file (``.filename`` is the path).
    NRICError
        Unknown file format.
    MeshValidationError, NonManifoldError, OrientationError
        Malformed file or invalid mesh; the message names the file and the first offending element.
    """
    V, F, source_dtype = _read(path, name)
    if validate:
        rtol = degenerate_rtol if degenerate_rtol is not None else _default_degenerate_rtol(source_dtype)
        validate_mesh(V, F, name=str(path) if name is None else name, degenerate_rtol=rtol)
    return V, F


def read_mesh(path, name: str | None = None):
    """``(V, F, coordinate_dtype)`` of a mesh file with parse-level checks only (no validation).

    ``coordinate_dtype`` is the precision the file stores coordinates in (``float32`` for PLY ``float``);
    ``V`` is always float64 (widened exactly). Use it to validate with the file's own rounding level.
    """
    return _read(path, name)


def _read(path, name):
    """``(V, F, source_dtype)`` of a mesh file, parse-level checks only."""
    path = Path(path)
    name = str(path) if name is None else name
    if not path.exists():
        raise FileNotFoundError(errno.ENOENT, "mesh file not found", str(path))
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "expected a mesh file, got a folder", str(path))
    suffix = path.suffix.lower()
    reader = _READERS.get(suffix)
    if reader is None:
        raise NRICError(
            f"{name}: unknown mesh format {path.suffix or '(no suffix)'!r}, expected one of {', '.join(MESH_FORMATS)}"
        )
    return reader(path, name)


def load_meshes(paths, *, validate: bool = True, degenerate_rtol: float | None = None):
    """Read meshes that must share connectivity (a pair, a sequence of frames).

    Parameters
    ----------
    paths : sequence of str or path-like
        At least one mesh file.
    validate : bool
        Validate the first mesh fully and the positions of the others (their connectivity equals the first's).

    Returns
    -------
    V : (n_meshes, n_vertices, 3) float64 array
    F : (n_faces, 3) int64 array
        The shared faces.

    Raises
    ------
    TopologyMismatchError
        A mesh's vertex count or faces differ from the first mesh's; the message names both files.
    """
    paths = [Path(p) for p in paths]
    if not paths:
        raise NRICError("load_meshes: expected at least one mesh file, got none")
    V0, F0, dtype0 = _read(paths[0], None)
    topo = None
    if validate:
        rtol = degenerate_rtol if degenerate_rtol is not None else _default_degenerate_rtol(dtype0)
        topo = validate_mesh(V0, F0, name=str(paths[0]), degenerate_rtol=rtol)
    Vs = [V0]
    for path in paths[1:]:  # loop over files, not over mesh elements
        V, F, dtype = _read(path, None)
        check_same_connectivity(F0, F, len(V0), len(V), names=(str(paths[0]), str(path)))
        if validate:
            rtol = degenerate_rtol if degenerate_rtol is not None else _default_degenerate_rtol(dtype)
            _check_finite(V, str(path))
            _check_face_areas(V, topo.faces, str(path), rtol, warn_slivers=True)
        Vs.append(V)
    return np.stack(Vs), F0


# =========================================================================== validation
def validate_mesh(V, F, *, name: str = "mesh", degenerate_rtol: float | None = None,
                  warn_slivers: bool = True) -> Topology:
    """Check that ``(V, F)`` is a mesh nric can work with, and return its :class:`~nric.topology.Topology`.

    Parameters
    ----------
    V : (n_vertices, 3) float array
    F : (n_faces, 3) int array
    name : str
        How the mesh is called in error messages (a file name, an argument name).
    degenerate_rtol : float, optional
        A face counts as having zero area when its smallest height (twice its area over its longest edge) is
        at most ``degenerate_rtol`` times the magnitude of its coordinates (their largest absolute value, or
        its longest edge if that is larger), i.e. when it is collinear up to rounding of the coordinates.
        Default ``4 * eps`` of ``V``'s dtype: a few units in the last place (8.9e-16 for float64, 4.8e-7 for
        float32 data). ``0`` refuses exactly collinear faces only. Thin faces above the threshold
        (slivers) are accepted; :func:`mesh_quality` counts them and ``warn_slivers`` warns about them.
    warn_slivers : bool
        Emit a :class:`~nric.errors.MeshQualityWarning` naming the count and worst aspect ratio of faces with
        an aspect ratio above :data:`SLIVER_ASPECT_RATIO` (default True).

    Returns
    -------
    Topology

    Raises
    ------
    MeshValidationError
        Wrong shapes, non-finite coordinates, indices out of range, a face repeating a vertex, duplicate
        faces, unused vertices, zero-area faces.
    NonManifoldError
        An edge with more than two faces, or a vertex whose faces do not form a single fan.
    OrientationError
        Two faces traverse a shared edge in the same direction.
    """
    V = _as_positions(V, name)
    _check_finite(V, name)
    topo = Topology.from_faces(F, n_vertices=len(V), name=name)
    rtol = degenerate_rtol if degenerate_rtol is not None else _default_degenerate_rtol(V.dtype)
    _check_face_areas(V, topo.faces, name, rtol, warn_slivers)
    return topo


def _default_degenerate_rtol(dtype) -> float:
    dtype = np.dtype(dtype)
    if not np.issubdtype(dtype, np.floating):
        dtype = np.dtype(np.float64)
    return DEGENERATE_ULPS * float(np.finfo(dtype).eps)


def _as_positions(V, name: str) -> np.ndarray:
    arr = np.asarray(V)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise MeshValidationError(f"{name}: expected vertex positions of shape (n_vertices, 3), got {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise MeshValidationError(f"{name}: vertex positions must be real numbers, got dtype {arr.dtype}")
    return arr


def _check_finite(V: np.ndarray, name: str) -> None:
    finite = np.isfinite(V).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise MeshValidationError(
            f"{name}: vertex coordinates must be finite, got {V[bad[0]].tolist()} at vertex {int(bad[0])} "
            f"({len(bad)} such vertices)"
        )


def face_shape(V, F):
    """``(smallest_height, longest_edge, coordinate_scale)`` of every face, each ``(n_faces,)`` float64.

    ``coordinate_scale`` is the largest absolute coordinate of the face's corners, or its longest edge if that
    is larger: the magnitude whose last bits rounding can change.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    double_area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    longest = np.sqrt(np.max(np.stack([((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1), ((a - c) ** 2).sum(1)]), 0))
    height = np.divide(double_area, longest, out=np.zeros_like(double_area), where=longest > 0)
    scale = np.maximum(np.abs(np.stack([a, b, c], 1)).max(axis=(1, 2)), longest)
    return height, longest, scale


def mesh_quality(V, F) -> dict:
    """Triangle quality of a mesh: ``n_slivers`` (aspect ratio above :data:`SLIVER_ASPECT_RATIO`),
    ``worst_aspect_ratio`` (longest edge over smallest height), ``worst_face`` (its index) and
    ``min_height_ulps`` (the smallest height in units of its face's coordinate rounding, float64)."""
    height, longest, scale = face_shape(V, F)
    with np.errstate(divide="ignore", invalid="ignore"):
        aspect = np.where(height > 0, longest / np.where(height > 0, height, 1.0), np.inf)
    worst = int(np.argmax(aspect)) if len(aspect) else -1
    ulps = height / (np.finfo(np.float64).eps * np.where(scale > 0, scale, 1.0))
    return {
        "n_slivers": int(np.count_nonzero(aspect > SLIVER_ASPECT_RATIO)),
        "worst_aspect_ratio": float(aspect[worst]) if worst >= 0 else 0.0,
        "worst_face": worst,
        "min_height_ulps": float(ulps.min()) if len(ulps) else np.inf,
    }


def _check_face_areas(V: np.ndarray, F: np.ndarray, name: str, rtol: float, warn_slivers: bool = False) -> None:
    height, longest, scale = face_shape(V, F)
    bad = np.flatnonzero((height <= rtol * scale) | ~(height > 0))
    if len(bad):
        f = int(bad[0])
        raise MeshValidationError(
            f"{name}: face {f} {F[f].tolist()} has zero area: its smallest height {height[f]:.3g} is at most "
            f"{rtol:.3g} x the magnitude {scale[f]:.6g} of its coordinates (collinear up to rounding); expected "
            f"non-degenerate triangles ({len(bad)} such faces; degenerate_rtol=0 refuses exactly collinear "
            "faces only)"
        )
    if warn_slivers:
        with np.errstate(divide="ignore"):
            aspect = longest / height
        slivers = np.flatnonzero(aspect > SLIVER_ASPECT_RATIO)
        if len(slivers):
            import warnings

            from .errors import MeshQualityWarning

            worst = int(slivers[np.argmax(aspect[slivers])])
            warnings.warn(f"{name}: {len(slivers)} sliver faces (aspect ratio above {SLIVER_ASPECT_RATIO:g}); the "
                          f"worst is face {worst} with aspect ratio {aspect[worst]:.3g}", MeshQualityWarning,
                          stacklevel=3)


# =========================================================================== readers
def _read_ply(path: Path, name: str):
    from trimesh.exchange import ply as trimesh_ply

    data = path.read_bytes()
    fmt, elements = _ply_header(data, name)
    counts = {el_name: count for el_name, count, _ in elements}
    if "vertex" not in counts or "face" not in counts:
        raise MeshValidationError(
            f"{name}: expected PLY elements 'vertex' and 'face', got {[e[0] for e in elements]}"
        )
    if counts["face"] == 0:
        raise MeshValidationError(f"{name}: expected at least one face, the PLY header declares none")
    if counts["vertex"] == 0:
        raise MeshValidationError(f"{name}: expected vertices, the PLY header declares none")
    if fmt == "ascii":
        _ply_ascii_check_line_count(data, elements, name)
    try:
        raw = trimesh_ply.load_ply(io.BytesIO(data))["metadata"]["_ply_raw"]
    except Exception as exc:  # trimesh raises bare ValueError/KeyError/IndexError on malformed files
        if fmt != "ascii":
            _ply_binary_find_polygon(data, fmt, elements, name)
        raise MeshValidationError(f"{name}: malformed PLY file ({type(exc).__name__}: {exc})") from exc

    try:
        vertex_data, face_data = raw["vertex"]["data"], raw["face"]["data"]
    except (KeyError, TypeError) as exc:  # trimesh left an element without data
        raise MeshValidationError(f"{name}: malformed PLY file (no data for element {exc})") from None
    missing = [axis for axis in "xyz" if axis not in _field_names(vertex_data)]
    if missing:
        raise MeshValidationError(f"{name}: PLY vertices need properties x, y, z; missing {missing}")
    columns = [np.asarray(vertex_data[axis]).reshape(-1) for axis in "xyz"]
    source_dtype = np.result_type(*columns)
    V = np.stack(columns, axis=1).astype(np.float64)  # float32 -> float64 is exact
    faces = _ply_face_lists(face_data, name)
    _check_count(name, "vertices", counts["vertex"], len(V), "the PLY header")
    _check_count(name, "faces", counts["face"], len(faces), "the PLY header")
    F = _triangles_or_raise(faces, name)
    return V, F, source_dtype


def _field_names(data) -> list:
    if isinstance(data, dict):
        return list(data)
    return list(data.dtype.names or ())


def _ply_header(data: bytes, name: str):
    """``(format, [(element, count, properties), ...])`` from a PLY header."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise MeshValidationError(f"{name}: not a PLY file (expected 'ply' ... 'end_header' at the start)")
    fmt = None
    elements = []
    for line in data[:end].decode("ascii", errors="replace").splitlines()[1:]:  # header lines
        tokens = line.split()
        if not tokens:
            continue
        if tokens[0] == "format" and len(tokens) >= 2:
            fmt = tokens[1]
        elif tokens[0] == "element" and len(tokens) >= 3:
            try:
                elements.append((tokens[1], int(tokens[2]), []))
            except ValueError:
                raise MeshValidationError(f"{name}: malformed PLY header line {line!r}") from None
        elif tokens[0] == "property" and elements:
            elements[-1][2].append(tuple(tokens[1:]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshValidationError(f"{name}: unknown PLY format {fmt!r}, expected ascii or binary")
    return fmt, elements


def _ply_face_lists(face_data, name: str):
    """The face index lists: an ``(n_faces, k)`` int array, or an object array of per-face lists."""
    if isinstance(face_data, dict):
        for key in ("vertex_indices", "vertex_index"):
            if key in face_data:
                return np.asarray(face_data[key])
        raise MeshValidationError(f"{name}: PLY faces need a 'vertex_indices' list, got {list(face_data)}")
    names = face_data.dtype.names or ()
    key = next((k for k in ("vertex_indices", "vertex_index") if k in names), None)
    if key is None:
        raise MeshValidationError(f"{name}: PLY faces need a 'vertex_indices' list, got {list(names)}")
    field = face_data[key]
    if field.dtype.names:  # binary list: ('f0' count, 'f1' fixed-width indices)
        lengths = np.asarray(field["f0"])
        indices = np.asarray(field["f1"])
        if indices.ndim == 1:
            indices = indices[:, None]
        bad = np.flatnonzero(lengths != indices.shape[1])
        if len(bad):
            raise MeshValidationError(
                f"{name}: face {int(bad[0])} has {int(lengths[bad[0]])} vertices; expected triangles")
        return indices
    return np.asarray(field)


def _triangles_or_raise(faces, name: str) -> np.ndarray:
    if isinstance(faces, np.ndarray) and faces.dtype != object:
        if faces.ndim != 2 or (len(faces) and faces.shape[1] != 3):
            width = faces.shape[1] if faces.ndim == 2 else 1
            raise MeshValidationError(
                f"{name}: face 0 has {width} vertices (all {len(faces)} faces do); expected triangles")
        return faces.reshape(-1, 3).astype(np.int64)
    # Ragged lists: the parser already walked them one by one, so does this rare error path.
    sizes = np.fromiter((len(f) for f in faces), dtype=np.int64, count=len(faces))
    bad = np.flatnonzero(sizes != 3)
    f = int(bad[0])
    raise MeshValidationError(
        f"{name}: face {f} has {int(sizes[f])} vertices {list(np.asarray(faces[f]).tolist())}; expected "
        f"triangles ({len(bad)} non-triangle faces)"
    )


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _ply_binary_find_polygon(data: bytes, fmt: str, elements, name: str) -> None:
    """Raise for the first non-triangle face of a binary PLY whose face lists have varying lengths.

    Reads the face counts as if every face were a triangle: all positions up to the first non-triangle face
    are then exact, so the first count different from 3 is that face. Returns quietly where the layout has
    other variable-length parts (then nothing can be said without a sequential parse).
    """
    endian = "<" if fmt == "binary_little_endian" else ">"
    start = data.find(b"end_header")
    start = data.find(b"\n", start) + 1
    for el_name, count, props in elements:
        if el_name == "face":
            break
        if any(p[0] == "list" for p in props):
            return
        start += count * sum(np.dtype(_PLY_TYPES.get(p[0], "V0")).itemsize for p in props)
    before = 0
    stride = 0
    count_dtype = None
    for prop in props:
        if prop[0] == "list":
            if count_dtype is not None or prop[-1] not in ("vertex_indices", "vertex_index"):
                return
            count_dtype = np.dtype(endian + _PLY_TYPES[prop[1]])
            stride += count_dtype.itemsize + 3 * np.dtype(_PLY_TYPES[prop[2]]).itemsize
        else:
            size = np.dtype(_PLY_TYPES[prop[0]]).itemsize
            stride += size
            if count_dtype is None:
                before += size
    if count_dtype is None:
        return
    buf = np.frombuffer(data, dtype=np.uint8)
    pos = start + before + stride * np.arange(count)
    inside = pos + count_dtype.itemsize <= len(buf)
    pos = pos[inside]
    sizes = buf[pos[:, None] + np.arange(count_dtype.itemsize)].copy().view(count_dtype).ravel()
    bad = np.flatnonzero(sizes != 3)
    if len(bad):
        f = int(bad[0])
        raise MeshValidationError(f"{name}: face {f} has {int(sizes[f])} vertices; expected triangles")
    if not inside.all():
        raise MeshValidationError(
            f"{name}: the PLY header declares {count} faces, the file ends after face {int(inside.sum()) - 1}")


def _ply_ascii_check_line_count(data: bytes, elements, name: str) -> None:
    end = data.find(b"end_header")
    body = data[data.find(b"\n", end) + 1:]
    n_lines = len(re.findall(rb"^[ \t]*\S", body, re.M))
    expected = sum(count for _, count, _ in elements)
    if n_lines != expected:
        raise MeshValidationError(
            f"{name}: the PLY header declares {expected} data lines "
            f"({', '.join(f'{c} {e}' for e, c, _ in elements)}), the file holds {n_lines}"
        )


def _check_count(name, what, expected, got, where):
    if expected != got:
        raise MeshValidationError(f"{name}: {where} declares {expected} {what}, the file holds {got}")


_OBJ_TAG = re.compile(r"^[ \t]*(v|f)[ \t]", re.M)
_OBJ_VERTEX = re.compile(r"^[ \t]*v[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)", re.M)
_OBJ_FACE = re.compile(r"^[ \t]*f[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)[ \t]*(\S*)", re.M)
_OBJ_FACE_LINE = re.compile(r"^[ \t]*f[ \t]([^\n]*)", re.M)
_OBJ_TOKEN = re.compile(r"[^ \t\r]+")


def _read_obj(path: Path, name: str):
    text = path.read_text(encoding="utf-8", errors="replace").replace("\\\n", " ")
    text = re.sub(r"#[^\n]*", "", text)
    tags = np.array(_OBJ_TAG.findall(text), dtype="U1")
    is_vertex = tags == "v"
    n_v_lines, n_f_lines = int(is_vertex.sum()), int((~is_vertex).sum())
    vertex_rows = _OBJ_VERTEX.findall(text)
    if len(vertex_rows) != n_v_lines:
        raise MeshValidationError(
            f"{name}: {n_v_lines} 'v' lines but only {len(vertex_rows)} with three coordinates; "
            f"expected 'v x y z' on every vertex line")
    try:
        V = np.array(vertex_rows, dtype=np.float64).reshape(-1, 3)
    except ValueError as exc:
        raise MeshValidationError(f"{name}: unreadable vertex coordinate ({exc})") from None
    if n_f_lines == 0:
        raise MeshValidationError(f"{name}: expected at least one 'f' line, got none")
    # Columns: three vertex tokens and whatever follows them (empty for a triangle).
    face_rows = np.array(_OBJ_FACE.findall(text), dtype=str).reshape(-1, 4)
    if len(face_rows) != n_f_lines or (face_rows[:, 3] != "").any():
        _obj_raise_non_triangle(text, name)
    tokens = face_rows[:, :3]
    index_text = np.char.partition(tokens, "/")[..., 0]
    try:
        idx = index_text.astype(np.int64)
    except ValueError:
        raise MeshValidationError(f"{name}: face indices must be integers, got e.g. {tokens[0].tolist()}") from None
    # Relative (negative) indices count back from the vertices defined so far.
    vertices_before = np.cumsum(is_vertex)[~is_vertex][:, None]
    if (idx == 0).any():
        f = int(np.flatnonzero((idx == 0).any(1))[0])
        raise MeshValidationError(f"{name}: face {f} uses index 0; OBJ indices start at 1 (or count back from -1)")
    F = np.where(idx > 0, idx - 1, vertices_before + idx)
    return V, F, np.dtype(np.float64)


def _obj_raise_non_triangle(text: str, name: str):
    # Error path only: find the first 'f' line without exactly three vertices, with its line number.
    # Tokens are what the face pattern reads: runs of characters other than spaces and tabs (str.split would
    # also split at other Unicode whitespace, such as the control character 0x1f, which the pattern does not).
    lines = _OBJ_FACE_LINE.findall(text)
    sizes = np.array([len(_OBJ_TOKEN.findall(line)) for line in lines])
    bad = np.flatnonzero(sizes != 3)
    if len(bad):
        f = int(bad[0])
        problem = f"has {int(sizes[f])} vertices; expected triangles ({len(bad)} non-triangle faces)"
    else:  # three tokens, but not three whitespace-separated tokens as the pattern reads them
        parsed = [_OBJ_FACE.match("f " + line) for line in lines]
        f = next((i for i, m in enumerate(parsed) if m is None or m.group(4)), 0)
        problem = "is not three vertex indices separated by spaces or tabs"
    match = next(itertools.islice(_OBJ_FACE_LINE.finditer(text), f, f + 1))
    line_no = text.count("\n", 0, match.start()) + 1
    raise MeshValidationError(f"{name}: face {f} (line {line_no}: {('f ' + lines[f].strip())!r}) {problem}")


_OFF_LINE = re.compile(r"^[ \t]*(\S[^\n]*?)[ \t\r]*$", re.M)


def _read_off(path: Path, name: str):
    text = re.sub(r"#[^\n]*", "", path.read_text(encoding="utf-8", errors="replace"))
    lines = _OFF_LINE.findall(text)
    if not lines or not re.fullmatch(r"[A-Z]*OFF", lines[0].split()[0]):
        raise MeshValidationError(f"{name}: not an OFF file (expected 'OFF' on the first line)")
    head = lines[0].split()[1:]
    body = 1
    if not head:
        if len(lines) < 2:
            raise MeshValidationError(f"{name}: OFF header has no vertex/face count line")
        head, body = lines[1].split(), 2
    try:
        n_vertices, n_faces = int(head[0]), int(head[1])
    except (ValueError, IndexError):
        raise MeshValidationError(f"{name}: malformed OFF count line {' '.join(head)!r}") from None
    if len(lines) - body != n_vertices + n_faces:
        raise MeshValidationError(
            f"{name}: the OFF header declares {n_vertices} vertices and {n_faces} faces "
            f"({n_vertices + n_faces} data lines), the file holds {len(lines) - body} data lines")
    vertex_block = "\n".join(lines[body:body + n_vertices])
    face_lines = lines[body + n_vertices:body + n_vertices + n_faces]
    vertex_rows = re.findall(r"^(\S+)[ \t]+(\S+)[ \t]+(\S+)", vertex_block, re.M)
    _check_count(name, "vertices", n_vertices, len(vertex_rows), "the OFF header")
    _check_count(name, "faces", n_faces, len(face_lines), "the OFF header")
    try:
        V = np.array(vertex_rows, dtype=np.float64).reshape(-1, 3)
        face_tokens = re.findall(r"^(\S+)(?:[ \t]+(\S+))?(?:[ \t]+(\S+))?(?:[ \t]+(\S+))?", "\n".join(face_lines), re.M)
        face_tokens = np.array(face_tokens, dtype=str).reshape(-1, 4)
        sizes = face_tokens[:, 0].astype(np.int64)
    except ValueError as exc:
        raise MeshValidationError(f"{name}: unreadable OFF data ({exc})") from None
    bad = np.flatnonzero(sizes != 3)
    if len(bad):
        f = int(bad[0])
        raise MeshValidationError(
            f"{name}: face {f} ('{face_lines[f]}') has {int(sizes[f])} vertices; expected triangles "
            f"({len(bad)} non-triangle faces)")
    try:
        F = face_tokens[:, 1:].astype(np.int64)
    except ValueError:
        raise MeshValidationError(f"{name}: OFF face indices must be integers") from None
    return V, F, np.dtype(np.float64)


def _read_stl(path: Path, name: str):
    import trimesh

    data = path.read_bytes()
    try:
        mesh = trimesh.load(io.BytesIO(data), file_type="stl", process=False, force="mesh")
    except Exception as exc:
        raise MeshValidationError(f"{name}: malformed STL file ({type(exc).__name__}: {exc})") from exc
    n_binary = int(np.frombuffer(data[80:84], "<u4")[0]) if len(data) >= 84 else -1
    if len(data) != 84 + 50 * n_binary:  # not binary, so ascii: count the facets it states
        n_facets = len(re.findall(rb"^[ \t]*facet[ \t]", data, re.M))
        _check_count(name, "facets", n_facets, len(mesh.faces), "counting 'facet' lines,")
    corners = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces).ravel()]
    # Number distinct corner positions in order of first appearance.
    _, first, inverse = np.unique(corners, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    V = corners[first[order]]
    F = rank[inverse.ravel()].reshape(-1, 3).astype(np.int64)
    return V, F, np.dtype(np.float32)  # STL stores float32


_READERS = {".ply": _read_ply, ".obj": _read_obj, ".off": _read_off, ".stl": _read_stl}


# =========================================================================== writing
@contextmanager
def atomic_write(path, mode: str = "wb", *, inputs=(), encoding: str | None = None):
    """Open a temporary file beside ``path`` and move it onto ``path`` only when the block succeeds.

    On any exception the temporary file is removed and an existing ``path`` is left untouched, so readers
    never see a partial file.

    Parameters
    ----------
    path : str or path-like
        Target file; its folder must exist.
    mode : {'wb', 'w'}
    inputs : sequence of str or path-like
        Files the caller read from; writing onto any of them (same path, symlink or hard link) is refused.
    encoding : str, optional
        Text encoding for ``mode='w'`` (default utf-8).

    Raises
    ------
    FileExistsError
        ``path`` is one of ``inputs``.
    FileNotFoundError
        The target folder does not exist.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode: expected 'wb' or 'w', got {mode!r}")
    path = Path(path)
    check_output_path(path, inputs=inputs)
    folder = path.parent
    tmp = folder / f".{path.name}.{secrets.token_hex(6)}.tmp"
    # os.open with 0o666 lets the umask decide the permissions, as for a plain open().
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        with os.fdopen(fd, mode, encoding=(encoding or "utf-8") if mode == "w" else None) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        with suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def check_output_path(path, *, inputs=()) -> None:
    """Raise unless ``path`` can be written: its folder exists and it is none of ``inputs``.

    :func:`atomic_write` runs this itself; call it early to fail before a long computation.

    Raises
    ------
    FileExistsError
        ``path`` names one of ``inputs`` (same path, symlink or hard link).
    FileNotFoundError
        The folder of ``path`` does not exist.
    """
    path = Path(path)
    for source in inputs:
        source = Path(source)
        same = path.resolve() == source.resolve()
        if not same and path.exists() and source.exists():
            with suppress(OSError):
                same = os.path.samefile(path, source)
        if same:
            which = "an input file" if str(source) == str(path) else f"the input file {source} (the same file)"
            raise FileExistsError(errno.EEXIST, f"refusing to overwrite {which}; choose another output path",
                                  str(path))
    if not path.parent.is_dir():
        raise FileNotFoundError(errno.ENOENT, "output folder does not exist", str(path.parent))


def save_mesh(path, V, F, *, inputs=(), binary: bool = True) -> None:
    """Write a triangle mesh atomically, keeping vertex order and float64 coordinates exactly.

    Parameters
    ----------
    path : str or path-like
        ``.ply``, ``.obj`` or ``.off``.
    V : (n_vertices, 3) float array
        float64 is written bit-exactly (PLY doubles, ``%.17g`` text); float32 is widened exactly first.
    F : (n_faces, 3) int array
    inputs : sequence of str or path-like
        Files this output was computed from; overwriting any of them is refused.
    binary : bool
        PLY only: binary little-endian (default) or ascii.

    Raises
    ------
    NRICError
        Unknown or unwritable format.
    MeshValidationError
        Wrong shapes or indices out of range.
    FileExistsError
        ``path`` is one of ``inputs``.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _WRITABLE:
        why = " (STL stores no shared vertices, so correspondence would be lost)" if suffix == ".stl" else ""
        raise NRICError(f"{path}: cannot write format {path.suffix or '(no suffix)'!r}{why}; "
                        f"expected one of {', '.join(_WRITABLE)}")
    V = _as_positions(V, str(path)).astype(np.float64)
    F = np.asarray(F)
    if F.ndim != 2 or F.shape[1] != 3 or not np.issubdtype(F.dtype, np.integer):
        raise MeshValidationError(f"{path}: expected integer faces of shape (n_faces, 3), got {F.dtype} {F.shape}")
    if len(F) and (F.min() < 0 or F.max() >= len(V)):
        bad = int(np.flatnonzero(((F < 0) | (F >= len(V))).any(1))[0])
        raise MeshValidationError(
            f"{path}: vertex indices must lie in [0, {len(V)}), got {F[bad].tolist()} at face {bad}")
    if len(V) >= 2**31:
        raise MeshValidationError(f"{path}: {len(V)} vertices do not fit 32-bit PLY/OBJ indices")
    F = F.astype(np.int64)
    if suffix == ".ply" and binary:
        payload = _ply_binary_bytes(V, F)
        with atomic_write(path, "wb", inputs=inputs) as handle:
            handle.write(payload)
        return
    text = {".ply": _ply_ascii_text, ".obj": _obj_text, ".off": _off_text}[suffix](V, F)
    with atomic_write(path, "w", inputs=inputs) as handle:
        handle.write(text)


def _ply_header_text(fmt: str, n_vertices: int, n_faces: int) -> str:
    return (
        f"ply\nformat {fmt} 1.0\ncomment written by nric\n"
        f"element vertex {n_vertices}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {n_faces}\nproperty list uchar int vertex_indices\nend_header\n"
    )


def _ply_binary_bytes(V: np.ndarray, F: np.ndarray) -> bytes:
    faces = np.empty(len(F), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    faces["n"] = 3
    faces["v"] = F
    return (_ply_header_text("binary_little_endian", len(V), len(F)).encode("ascii")
            + V.astype("<f8").tobytes() + faces.tobytes())


# One C-level format over all rows: no Python loop over vertices or faces.
def _rows(template: str, values: np.ndarray) -> str:
    return (template * len(values)) % tuple(values.ravel().tolist())


def _ply_ascii_text(V, F) -> str:
    return (_ply_header_text("ascii", len(V), len(F)) + _rows("%.17g %.17g %.17g\n", V)
            + _rows("3 %d %d %d\n", F))


def _obj_text(V, F) -> str:
    return "# written by nric\n" + _rows("v %.17g %.17g %.17g\n", V) + _rows("f %d %d %d\n", F + 1)


def _off_text(V, F) -> str:
    return f"OFF\n{len(V)} {len(F)} 0\n" + _rows("%.17g %.17g %.17g\n", V) + _rows("3 %d %d %d\n", F)
