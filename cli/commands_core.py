"""``nric info``, ``nric encode`` and ``nric decode``: inspect a mesh, and move between a mesh and its NRIC.

The NRIC file written by ``encode`` is an ``.npz`` archive holding

``lengths``    ``(n_edges,)`` float64, edge lengths;
``dihedrals``  ``(n_edges,)`` float64, signed dihedral angles (0 on boundary edges);
``edges``      ``(n_edges, 2)`` int64, the vertex pair ``(i, j)``, ``i < j``, of every slot (canonical order);
``faces``      ``(n_faces, 3)`` int64, the connectivity the slots belong to, checked by ``decode``.
"""

from __future__ import annotations

import errno
import json
import logging
from pathlib import Path

from .main import UserError, add_command, configure_torch_threads

log = logging.getLogger("nric.cli")

NPZ_KEYS = ("lengths", "dihedrals", "edges", "faces")
_METHODS = {"frames": "frames", "least-squares": "least_squares"}  # command-line spelling -> nric.reconstruct
_FORMATS = "PLY, OBJ, OFF or STL"


def add_parsers(subparsers) -> None:
    info = add_command(
        subparsers, "info", handle_info, help="print counts, topology and geometry of a mesh",
        description="Print counts, components, boundary loops, genus, interior vertices, the manifold and "
                    "orientation checks, the bounding box and edge lengths of a mesh. An invalid mesh gets a "
                    "partial report and exit code 2.",
    )
    info.add_argument("mesh", metavar="MESH", type=Path, help=f"mesh file ({_FORMATS})")
    info.add_argument("--json", action="store_true", help="print the report as JSON")
    info.add_argument("--degenerate-tol", type=float, default=None,
                      help="zero-area tolerance relative to the coordinates' magnitude (default: 4 units in the "
                           "last place of the file's precision; 0: only exactly collinear faces)")

    encode = add_command(
        subparsers, "encode", handle_encode, help="write the NRIC (edge lengths, dihedral angles) of a mesh",
        description="Write the NRIC of a mesh to an .npz archive with arrays " + ", ".join(NPZ_KEYS) + ".",
    )
    encode.add_argument("mesh", metavar="MESH", type=Path, help=f"mesh file ({_FORMATS})")
    encode.add_argument("-o", "--output", metavar="Z.npz", type=Path, required=True, help="NRIC archive to write")

    decode = add_command(
        subparsers, "decode", handle_decode, help="reconstruct a mesh from its NRIC",
        description="Reconstruct vertex positions from an NRIC archive written by 'nric encode'. The faces "
                    "come from --like, which must have the archive's connectivity; its positions fix the "
                    "rigid motion (and start the least-squares solver).",
        epilog="exit code 1: the reconstruction reported success=False (the mesh is still written).",
    )
    decode.add_argument("nric", metavar="Z.npz", type=Path, help="NRIC archive from 'nric encode'")
    decode.add_argument("--like", metavar="MESH", type=Path, required=True,
                        help="mesh with the same connectivity (faces, rigid placement)")
    decode.add_argument("-o", "--output", metavar="OUT", type=Path, required=True,
                        help="mesh file to write (.ply, .obj or .off)")
    decode.add_argument("--method", choices=tuple(_METHODS), default="frames",
                        help="frames: exact inverse along a dual spanning tree (default); least-squares: "
                             "Gauss-Newton fit of all lengths and angles")


# --------------------------------------------------------------------------- info
def handle_info(args) -> int:
    import numpy as np

    from nric.errors import MeshValidationError
    from nric.io import DEGENERATE_ULPS, mesh_quality, read_mesh, validate_mesh

    V, F, dtype = read_mesh(args.mesh)
    report = {"file": str(args.mesh), "n_vertices": int(len(V)), "n_faces": int(len(F)),
              "coordinate_precision": np.dtype(dtype).name}
    problem = None
    precision = dtype if np.issubdtype(np.dtype(dtype), np.floating) else np.float64  # integer coordinates
    rtol = args.degenerate_tol if args.degenerate_tol is not None else DEGENERATE_ULPS * float(np.finfo(precision).eps)
    try:
        topo = validate_mesh(V, F, name=str(args.mesh), degenerate_rtol=rtol, warn_slivers=False)
    except MeshValidationError as exc:
        problem = exc
        report.update(valid=False, problem=str(exc))
    else:
        report["valid"] = True
        report.update(topo.summary())
        report.update(_geometry(V, topo))
        report.update(mesh_quality(V, F))
    print(json.dumps(report, indent=2) if args.json else _format_report(report))
    if problem is not None:
        raise problem
    return 0


def _geometry(V, topo) -> dict:
    import numpy as np

    lo, hi = V.min(0), V.max(0)
    lengths = np.linalg.norm(V[topo.edges[:, 1]] - V[topo.edges[:, 0]], axis=1)
    a, b, c = (V[topo.faces[:, k]] for k in range(3))
    return {
        "bbox_min": lo.tolist(),
        "bbox_max": hi.tolist(),
        "bbox_diagonal": float(np.linalg.norm(hi - lo)),
        "mean_edge_length": float(lengths.mean()),
        "min_edge_length": float(lengths.min()),
        "max_edge_length": float(lengths.max()),
        "surface_area": float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()),
    }


def _format_report(r: dict) -> str:
    yes_no = lambda flag: "yes" if flag else "no"  # noqa: E731
    vec = lambda v: "[" + ", ".join(f"{x:.6g}" for x in v) + "]"  # noqa: E731
    rows = [("file", r["file"]), ("vertices", r["n_vertices"]), ("faces", r["n_faces"])]
    if not r["valid"]:
        rows.append(("valid", f"no: {r['problem']}"))
    else:
        rows[2:2] = [("edges", r["n_edges"])]
        rows += [
            ("components", r["n_components"]),
            ("boundary loops", r["n_boundary_loops"]),
            ("boundary edges", r["n_boundary_edges"]),
            ("interior vertices", r["n_interior_vertices"]),
            ("euler characteristic", r["euler_characteristic"]),
            ("genus", f"{r['genus']}" + (f" (per component {r['component_genus']})" if r["n_components"] > 1 else "")),
            ("closed", yes_no(r["closed"])),
            ("manifold", yes_no(r["manifold"])),
            ("consistently oriented", yes_no(r["consistently_oriented"])),
            ("bounding box", f"{vec(r['bbox_min'])} .. {vec(r['bbox_max'])} (diagonal {r['bbox_diagonal']:.6g})"),
            ("edge length", f"mean {r['mean_edge_length']:.6g}, min {r['min_edge_length']:.6g}, "
                            f"max {r['max_edge_length']:.6g}"),
            ("surface area", f"{r['surface_area']:.6g}"),
            ("slivers", f"{r['n_slivers']} faces with aspect ratio above 1000 (worst {r['worst_aspect_ratio']:.3g} "
                        f"at face {r['worst_face']})"),
            ("coordinates", r["coordinate_precision"]),
        ]
    width = max(len(label) for label, _ in rows)
    return "\n".join(f"{label:<{width}}  {value}" for label, value in rows)


# --------------------------------------------------------------------------- encode
def handle_encode(args) -> int:
    configure_torch_threads()
    import numpy as np

    from nric.coords import to_nric
    from nric.io import atomic_write, check_output_path, load_mesh, validate_mesh

    _make_parent(args.output)
    check_output_path(args.output, inputs=[args.mesh])
    V, F = load_mesh(args.mesh, validate=False)
    topo = validate_mesh(V, F, name=str(args.mesh))
    z = to_nric(V, topo)
    n_edges = topo.n_edges
    with atomic_write(args.output, "wb", inputs=[args.mesh]) as handle:
        np.savez(handle, lengths=z[:n_edges], dihedrals=z[n_edges:], edges=np.asarray(topo.edges),
                 faces=np.asarray(topo.faces))
    log.info("wrote %s: NRIC of %d edges (%d interior)", args.output, n_edges, len(topo.interior_edges))
    return 0


# --------------------------------------------------------------------------- decode
def handle_decode(args) -> int:
    configure_torch_threads()
    import numpy as np

    from nric.errors import TopologyMismatchError
    from nric.io import check_output_path, load_mesh, save_mesh, validate_mesh
    from nric.topology import check_same_connectivity

    _make_parent(args.output)
    check_output_path(args.output, inputs=[args.nric, args.like])
    arrays = load_nric_archive(args.nric)
    V_like, F_like = load_mesh(args.like, validate=False)
    topo = validate_mesh(V_like, F_like, name=str(args.like))
    check_same_connectivity(arrays["faces"], topo.faces, names=(str(args.nric), str(args.like)))
    edges = arrays["edges"]
    if edges.shape != topo.edges.shape or not np.array_equal(edges, topo.edges):
        slot = _first_difference(edges, topo.edges)
        raise TopologyMismatchError(
            f"{args.nric}: its edge slots must be the canonical edges of {args.like}'s faces: "
            f"{len(edges)} slots vs {topo.n_edges} edges, first difference at slot {slot}"
        )
    try:
        from nric.reconstruct import reconstruct
    except ImportError as exc:
        raise UserError(f"decode needs nric.reconstruct, which cannot be imported ({exc})") from exc
    z = np.concatenate([arrays["lengths"], arrays["dihedrals"]]).astype(np.float64)
    result = reconstruct(z, topo, method=_METHODS[args.method], like=V_like)
    V = _to_numpy(result.V)
    save_mesh(args.output, V, topo.faces, inputs=[args.nric, args.like])
    log.info("wrote %s (%s reconstruction, residual %s)", args.output, args.method, _format_number(result.residual))
    if not result.success:
        log.warning("reconstruction did not succeed: %s", result.message)
        return 1
    return 0


def load_nric_archive(path) -> dict:
    """The arrays of an NRIC ``.npz`` written by ``nric encode``, with their shapes checked.

    Raises
    ------
    FileNotFoundError
    NRICError
        Not an ``.npz`` archive, missing arrays, or arrays of inconsistent shapes.
    """
    import zipfile

    import numpy as np

    from nric.errors import NRICError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(errno.ENOENT, "NRIC archive not found", str(path))
    try:
        with np.load(path, allow_pickle=False) as data:
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise ValueError("a single .npy array, not an .npz archive")
            arrays = {key: data[key] for key in data.files}
    except (zipfile.BadZipFile, ValueError, EOFError) as exc:
        raise NRICError(f"{path}: not an NRIC archive written by 'nric encode' ({exc})") from None
    except AttributeError:  # np.load returned a plain array, which is no context manager
        raise NRICError(f"{path}: not an NRIC archive written by 'nric encode' (a single .npy array)") from None
    missing = [key for key in NPZ_KEYS if key not in arrays]
    if missing:
        raise NRICError(f"{path}: missing arrays {missing}; expected {list(NPZ_KEYS)} as 'nric encode' writes")
    n_edges = len(arrays["edges"])
    expected = {"lengths": (n_edges,), "dihedrals": (n_edges,), "edges": (n_edges, 2)}
    for key, shape in expected.items():
        if arrays[key].shape != shape:
            raise NRICError(f"{path}: array {key!r} should have shape {shape} (one entry per edge slot), "
                            f"got {arrays[key].shape}")
    if arrays["faces"].ndim != 2 or arrays["faces"].shape[1] != 3:
        raise NRICError(f"{path}: array 'faces' should have shape (n_faces, 3), got {arrays['faces'].shape}")
    return arrays


def _first_difference(a, b) -> int:
    import numpy as np

    n = min(len(a), len(b))
    diff = np.flatnonzero((np.asarray(a[:n]) != np.asarray(b[:n])).any(axis=1)) if a.ndim == b.ndim == 2 else []
    return int(diff[0]) if len(diff) else n


def _to_numpy(x):
    import numpy as np

    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _format_number(x) -> str:
    try:
        return f"{float(x):.3g}"
    except (TypeError, ValueError):
        return str(x)


def _make_parent(path: Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
