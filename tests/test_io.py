"""Mesh I/O: a failing-input test for every validation error, exact round trips, counts, atomic writes."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, SHARED_DATA, procedural_meshes, require_shared, shared_mesh_paths

from nric import shapes
from nric.errors import MeshValidationError, NonManifoldError, NRICError, OrientationError, TopologyMismatchError
from nric.io import atomic_write, check_output_path, load_mesh, load_meshes, save_mesh, validate_mesh
from nric.topology import Topology

FORMATS = [("ply", True), ("ply", False), ("obj", None), ("off", None)]


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _square():
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    return V, F


def _full_precision_positions(n, seed=3):
    """Coordinates using every mantissa bit and a spread of exponents (a %.9g writer would fail)."""
    rng = np.random.default_rng(seed)
    return rng.standard_normal((n, 3)) * 10.0 ** rng.integers(-3, 4, size=(n, 1)) + np.pi


# =========================================================================== reading shared meshes
@pytest.mark.parametrize("path", shared_mesh_paths(), ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_shared_mesh_loads_and_validates(path):
    V, F = load_mesh(path)
    assert V.dtype == np.float64 and V.shape[1] == 3
    assert F.dtype == np.int64 and F.shape[1] == 3
    assert isinstance(validate_mesh(V, F, name=str(path)), Topology)


def _parse_ascii_ply(path: Path):
    """Independent reader of the shared meshes' ascii PLY (float x y z, list uchar int faces)."""
    lines = path.read_text().splitlines()
    n_v = int(next(line for line in lines if line.startswith("element vertex")).split()[2])
    n_f = int(next(line for line in lines if line.startswith("element face")).split()[2])
    body = lines[lines.index("end_header") + 1:]
    V = np.array([line.split() for line in body[:n_v]]).astype(np.float32)
    F = np.array([line.split() for line in body[n_v:n_v + n_f]]).astype(np.int64)
    assert (F[:, 0] == 3).all()
    return V, F[:, 1:]


def test_vertex_order_and_float32_widening_match_a_direct_parse():
    path = require_shared(SHARED_DATA / "finger" / "finger0.ply")
    V, F = load_mesh(path)
    V32, F_direct = _parse_ascii_ply(path)
    assert V.dtype == np.float64
    assert np.array_equal(V, V32.astype(np.float64))  # bit-exact: float32 values widened
    assert np.array_equal(F, F_direct)
    # Parsing through float64 (numpy, trimesh) equals a correctly rounding float32 parser (as OpenMesh uses)
    # unless a float64 value sits exactly halfway between two float32 values: check that none does.
    lines = path.read_text().splitlines()
    tokens = " ".join(lines[lines.index("end_header") + 1:][:len(V)]).split()
    x64 = np.array(tokens, dtype=np.float64)
    x32 = x64.astype(np.float32).astype(np.float64)
    for direction in (np.inf, -np.inf):
        neighbour = np.nextafter(x64.astype(np.float32), np.float32(direction)).astype(np.float64)
        assert not (x64 == (x32 + neighbour) / 2).any()


def test_plain_obj_matches_trimesh_with_maintained_order(tmp_path):
    import trimesh

    V, F = procedural_meshes()["torus"]
    path = tmp_path / "torus.obj"
    save_mesh(path, V, F)
    mesh = trimesh.load(path, process=False, maintain_order=True, force="mesh")
    V2, F2 = load_mesh(path)
    assert np.array_equal(V2, mesh.vertices) and np.array_equal(F2, mesh.faces)


def test_obj_relative_indices_count_back_from_the_current_vertex(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nf -3 -2 -1\nv 0 1 0\nf 1 -2 -1\n"
    V, F = load_mesh(_write(tmp_path / "rel.obj", text))
    assert F.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_obj_with_texture_and_normal_indices_keeps_vertices(tmp_path):
    text = ("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvn 0 0 1\n"
            "usemtl a\nf 1/1/1 2/2/1 3/3/1\nusemtl b\nf 1/1/1 3/3/1 4/2/1  # comment\n")
    V, F = load_mesh(_write(tmp_path / "tex.obj", text))
    assert np.array_equal(V, _square()[0]) and F.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_off_header_on_one_line_and_comments(tmp_path):
    V, F = load_mesh(_write(tmp_path / "a.off", "OFF 4 2 0\n# c\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n3 0 2 3\n"))
    assert np.array_equal(V, _square()[0]) and np.array_equal(F, _square()[1])


def test_stl_corners_are_merged_in_order_of_first_appearance(tmp_path):
    import trimesh

    V, F = shapes.icosphere(1)
    path = tmp_path / "ico.stl"
    trimesh.Trimesh(V, F, process=False).export(path)
    V2, F2 = load_mesh(path)
    assert len(V2) == len(V) and len(F2) == len(F)
    # Same triangles as the source, up to the renumbering STL forces (positions are stored as float32).
    assert np.array_equal(V2[F2], V.astype(np.float32).astype(np.float64)[F])


# =========================================================================== failing inputs
@pytest.mark.parametrize("suffix", ["obj", "off", "ply_ascii", "ply_binary_mixed", "ply_binary_quads"])
def test_quad_face_is_refused_before_triangulation(tmp_path, suffix):
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1]], float)
    faces = [[0, 1, 4], [0, 3, 2, 1], [1, 2, 4]] if suffix != "ply_binary_quads" else [[0, 3, 2, 1], [0, 1, 4, 3]]
    quad_at = 1 if suffix != "ply_binary_quads" else 0
    if suffix == "obj":
        text = "".join(f"v {x} {y} {z}\n" for x, y, z in V) + "".join(
            "f " + " ".join(str(i + 1) for i in f) + "\n" for f in faces)
        path = _write(tmp_path / "q.obj", text)
    elif suffix == "off":
        text = f"OFF\n{len(V)} {len(faces)} 0\n" + "".join(f"{x} {y} {z}\n" for x, y, z in V) + "".join(
            f"{len(f)} " + " ".join(map(str, f)) + "\n" for f in faces)
        path = _write(tmp_path / "q.off", text)
    else:
        fmt = "ascii" if suffix == "ply_ascii" else "binary_little_endian"
        header = (f"ply\nformat {fmt} 1.0\nelement vertex {len(V)}\nproperty float x\nproperty float y\n"
                  f"property float z\nelement face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
        if fmt == "ascii":
            body = ("".join(f"{x} {y} {z}\n" for x, y, z in V)
                    + "".join(f"{len(f)} " + " ".join(map(str, f)) + "\n" for f in faces)).encode()
        else:
            body = V.astype("<f4").tobytes() + b"".join(
                np.uint8(len(f)).tobytes() + np.asarray(f, "<i4").tobytes() for f in faces)
        path = tmp_path / "q.ply"
        path.write_bytes(header.encode() + body)
    with pytest.raises(MeshValidationError, match=rf"q\.\w+: face {quad_at} .*4 vertices.*expected triangles"):
        load_mesh(path)


@pytest.mark.parametrize("face, problem", [
    ("f 1 2\x1f3", "has 2 vertices"),  # str.split() would see three tokens here: the pattern sees two
    ("f 1\x1f 2 3", "is not three vertex indices separated by spaces or tabs"),
])
def test_obj_faces_with_other_whitespace_are_named(tmp_path, face, problem):
    # Found by the fuzz test: a control character that Python counts as whitespace ended in an IndexError.
    path = tmp_path / "c.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n" + face + "\n", encoding="utf-8")
    with pytest.raises(MeshValidationError, match=rf"c\.obj: face 1 \(line 5: .*\) {problem}"):
        load_mesh(path)


def test_nan_and_inf_coordinates_are_refused(tmp_path):
    V, F = _square()
    for bad in (np.nan, np.inf):
        W = V.copy()
        W[2, 1] = bad
        with pytest.raises(MeshValidationError, match=r"mesh: vertex coordinates must be finite.* at vertex 2"):
            validate_mesh(W, F)
    path = _write(tmp_path / "nan.obj", "v 0 0 0\nv 1 0 nan\nv 1 1 0\nf 1 2 3\n")
    with pytest.raises(MeshValidationError, match=r"nan\.obj: .*finite.*vertex 1"):
        load_mesh(path)


def test_index_out_of_range_is_refused(tmp_path):
    V, F = _square()
    expected = r"sq: vertex indices must lie in \[0, 4\), got \[0, 2, 7\] at face 1"
    with pytest.raises(MeshValidationError, match=expected):
        validate_mesh(V, np.array([[0, 1, 2], [0, 2, 7]]), name="sq")
    path = _write(tmp_path / "oor.obj", "v 0 0 0\nv 1 0 0\nv 1 1 0\nf 1 2 9\n")
    with pytest.raises(MeshValidationError, match=r"oor\.obj: vertex indices must lie in \[0, 3\)"):
        load_mesh(path)
    path = _write(tmp_path / "oor.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n1 1 0\n3 0 1 -1\n")
    with pytest.raises(MeshValidationError, match=r"oor\.off: vertex indices"):
        load_mesh(path)


def test_duplicate_face_is_refused():
    V, F = shapes.octahedron()
    F = np.concatenate([F, F[[3]][:, [1, 2, 0]]])
    with pytest.raises(MeshValidationError, match=r"duplicate faces.*at faces \[3, 8\]"):
        validate_mesh(V, F, name="octa")


@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e6])
def test_zero_area_face_is_refused_at_any_scale(scale):
    V, F = shapes.grid(3, 3)
    V = V * scale
    validate_mesh(V, F)  # the valid mesh passes at this scale
    W = V.copy()
    f = 4
    i, j, k = F[f]
    W[k] = 0.25 * W[i] + 0.75 * W[j]  # collinear corners: the face collapses
    with pytest.raises(MeshValidationError, match=r"face \d+ .*has zero area"):
        validate_mesh(W, F)


def test_zero_area_tolerance_follows_the_source_precision(tmp_path):
    V, F = shapes.grid(3, 3)
    W = V.copy()
    i, j, k = F[4]
    W[k] = (W[i] + W[j]) / 2 + np.array([0.0, 0.0, 1e-9])  # height 1e-9: zero at float32 precision only
    validate_mesh(W, F)  # as float64 data the face is thin but real
    path = tmp_path / "thin.ply"
    save_mesh(path, W, F)
    load_mesh(path)  # written as doubles: still valid
    with pytest.raises(MeshValidationError, match="has zero area"):
        validate_mesh(W.astype(np.float32), F)


def test_non_manifold_edge_is_refused():
    V = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1]], float)
    F = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])  # three faces on edge (0, 1)
    with pytest.raises(NonManifoldError, match=r"tri: non-manifold edge \(0, 1\) is shared by 3 faces"):
        validate_mesh(V, F, name="tri")


def test_non_manifold_vertex_is_refused():
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [-1, 0, 0], [-1, -1, 0]], float)
    F = np.array([[0, 1, 2], [0, 3, 4]])  # bowtie: two fans meet at vertex 0
    with pytest.raises(NonManifoldError, match=r"bowtie: non-manifold vertex 0"):
        validate_mesh(V, F, name="bowtie")


def test_flipped_face_is_refused(tmp_path):
    V, F = shapes.octahedron()
    F = F.copy()
    F[5] = F[5, ::-1]
    save_mesh(tmp_path / "flipped.obj", V, F)  # writing does not judge the mesh; reading does
    with pytest.raises(OrientationError, match=r"flipped\.obj: faces .* same direction"):
        load_mesh(tmp_path / "flipped.obj")
    with pytest.raises(OrientationError):
        validate_mesh(V, F)


def test_mismatched_pair_is_refused_naming_both_files():
    src = require_shared(SHARED_DATA / "mismatch" / "octa_src_small.ply")
    trg = require_shared(SHARED_DATA / "mismatch" / "octa_trg_small.ply")
    with pytest.raises(TopologyMismatchError) as info:
        load_meshes([src, trg])
    message = str(info.value)
    assert str(src) in message and str(trg) in message and "600" in message and "601" in message


def test_sequence_with_different_faces_is_refused(tmp_path):
    V, F = shapes.grid(3, 3)
    save_mesh(tmp_path / "a.ply", V, F)
    save_mesh(tmp_path / "b.ply", V, F[:, [1, 2, 0]])
    save_mesh(tmp_path / "c.ply", V + 1.0, F)
    stack, F_shared = load_meshes([tmp_path / "a.ply", tmp_path / "c.ply"])
    assert stack.shape == (2, len(V), 3) and np.array_equal(F_shared, F)
    with pytest.raises(TopologyMismatchError, match=r"a\.ply and .*b\.ply must share connectivity: F differs"):
        load_meshes([tmp_path / "a.ply", tmp_path / "c.ply", tmp_path / "b.ply"])


def test_missing_file_and_unknown_format(tmp_path):
    with pytest.raises(FileNotFoundError) as info:
        load_mesh(tmp_path / "absent.ply")
    assert info.value.filename == str(tmp_path / "absent.ply")
    with pytest.raises(NRICError, match=r"weird\.xyz: unknown mesh format '\.xyz'"):
        load_mesh(_write(tmp_path / "weird.xyz", "1 2 3\n"))
    assert issubclass(NRICError, ValueError)


def test_counts_are_checked_against_the_file(tmp_path):
    V, F = _square()
    save_mesh(tmp_path / "sq.ply", V, F, binary=False)
    text = (tmp_path / "sq.ply").read_text()
    _write(tmp_path / "short.ply", text.replace("element vertex 4", "element vertex 5"))
    with pytest.raises(MeshValidationError, match=r"short\.ply: .*declares"):
        load_mesh(tmp_path / "short.ply")
    binary = tmp_path / "sqb.ply"
    save_mesh(binary, V, F)
    (tmp_path / "cut.ply").write_bytes(binary.read_bytes()[:-5])
    with pytest.raises(MeshValidationError, match=r"cut\.ply: "):
        load_mesh(tmp_path / "cut.ply")
    _write(tmp_path / "short.off", "OFF\n5 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n3 0 2 3\n")
    expected = r"short\.off: the OFF header declares 5 vertices and 2 faces \(7 data lines\), the file holds 6"
    with pytest.raises(MeshValidationError, match=expected):
        load_mesh(tmp_path / "short.off")
    _write(tmp_path / "bad.obj", "v 0 0 0\nv 1 0\nv 1 1 0\nf 1 2 3\n")
    with pytest.raises(MeshValidationError, match=r"bad\.obj: 3 'v' lines but only 2"):
        load_mesh(tmp_path / "bad.obj")


# =========================================================================== writing
@pytest.mark.parametrize("fmt,binary", FORMATS, ids=lambda x: str(x))
def test_round_trip_is_bit_exact(tmp_path, fmt, binary):
    _, F = shapes.torus(12, 6)
    V = _full_precision_positions(F.max() + 1)
    path = tmp_path / f"mesh.{fmt}"
    save_mesh(path, V, F, **({} if binary is None else {"binary": binary}))
    V2, F2 = load_mesh(path, validate=False)
    assert V2.dtype == np.float64 and F2.dtype == np.int64
    assert np.array_equal(V2, V) and np.array_equal(F2, F)


@pytest.mark.parametrize("fmt", ["ply", "obj"])
def test_float32_positions_are_widened_exactly(tmp_path, fmt):
    V, F = procedural_meshes()["icosphere2"]
    V32 = V.astype(np.float32)
    save_mesh(tmp_path / f"m.{fmt}", V32, F)
    V2, _ = load_mesh(tmp_path / f"m.{fmt}")
    assert np.array_equal(V2, V32.astype(np.float64))


def test_save_refuses_to_overwrite_an_input(tmp_path):
    V, F = _square()
    source = tmp_path / "in.ply"
    save_mesh(source, V, F)
    before = source.read_bytes()
    link = tmp_path / "link.ply"
    link.symlink_to(source)
    hard = tmp_path / "hard.ply"
    os.link(source, hard)
    for target in (source, link, hard, tmp_path / "." / "in.ply"):
        with pytest.raises(FileExistsError) as info:
            save_mesh(target, V + 1, F, inputs=[source])
        assert "refusing to overwrite" in info.value.strerror and info.value.filename == str(target)
    assert source.read_bytes() == before
    save_mesh(tmp_path / "out.ply", V + 1, F, inputs=[source])  # another path is fine


def test_atomic_write_leaves_no_partial_file(tmp_path):
    target = tmp_path / "out.bin"
    with pytest.raises(RuntimeError, match="disk on fire"):
        with atomic_write(target) as handle:
            handle.write(b"partial")
            raise RuntimeError("disk on fire")
    assert list(tmp_path.iterdir()) == []
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_write(target) as handle:
            handle.write(b"new but broken")
            raise RuntimeError("again")
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]
    with atomic_write(target, "w") as handle:
        handle.write("complete")
    assert target.read_text() == "complete" and sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_atomic_write_serves_npz_and_follows_the_umask(tmp_path):
    target = tmp_path / "z.npz"
    with atomic_write(target) as handle:
        np.savez(handle, lengths=np.arange(3.0))
    with np.load(target) as data:
        assert np.array_equal(data["lengths"], np.arange(3.0))
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask


def test_output_checks(tmp_path):
    with pytest.raises(FileNotFoundError, match="output folder does not exist"):
        check_output_path(tmp_path / "no" / "such" / "x.ply")
    V, F = _square()
    with pytest.raises(NRICError, match=r"cannot write format '\.stl'"):
        save_mesh(tmp_path / "x.stl", V, F)
    with pytest.raises(MeshValidationError, match=r"vertex indices must lie in \[0, 4\)"):
        save_mesh(tmp_path / "x.ply", V, F + 3)
    assert not (tmp_path / "x.ply").exists()


# =========================================================================== shipped data
def _make_data_module():
    spec = importlib.util.spec_from_file_location("make_data", REPO / "data" / "make_data.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_shipped_data_is_what_make_data_writes(tmp_path):
    make_data = _make_data_module()
    written = make_data.write_all(tmp_path)
    total = 0
    for path in written:
        shipped = REPO / "data" / path.relative_to(tmp_path)
        assert shipped.read_bytes() == path.read_bytes(), f"{shipped} is stale: rerun data/make_data.py"
        total += shipped.stat().st_size
    assert total < 300_000


def test_shipped_sets_are_in_correspondence_and_valid():
    make_data = _make_data_module()
    for folder, meshes in make_data.mesh_sets().items():
        paths = [REPO / "data" / folder / name for name in meshes]
        V, F = load_meshes(paths)
        topo = validate_mesh(V[0], F)
        if folder == "bar":
            assert topo.summary()["closed"] and topo.genus == 0
        assert not np.allclose(V[0], V[1])  # the set really holds different shapes


def test_slivers_are_accepted_counted_and_warned_about(tmp_path):
    from nric.errors import MeshQualityWarning
    from nric.io import mesh_quality

    V, F = shapes.sliver_sheet(8, 8, aspect=1e4, n_slivers=2)
    V = shapes.roll(V, 0.2)
    for data in (V, V.astype(np.float32)):  # about 40 float32 ulps thick, as in real scans
        with pytest.warns(MeshQualityWarning, match=r"32 sliver faces .*aspect ratio [0-9.]+e\+03"):
            validate_mesh(data, F, name="sheet")
    quality = mesh_quality(V, F)
    assert quality["n_slivers"] == 32 and 5e3 < quality["worst_aspect_ratio"] < 2e4
    path = tmp_path / "sheet.ply"
    save_mesh(path, V.astype(np.float32).astype(np.float64), F)
    with pytest.warns(MeshQualityWarning):
        W, _ = load_mesh(path)
    assert W.shape == V.shape


def test_zero_area_check_scales_with_the_coordinates_not_the_bounding_box():
    # A mesh far from the origin (scanner coordinates): rounding lives at the scale of the coordinates.
    V, F = shapes.grid(3, 3)
    W = V + np.array([1e3, -2e3, 5e2])
    i, j, k = F[4]
    W[k] = 0.5 * (W[i] + W[j])
    W[k, 2] += 2e-13  # a few float64 ulps of a coordinate of 2e3: collinear up to rounding
    with pytest.raises(MeshValidationError, match="collinear up to rounding"):
        validate_mesh(W, F)
    W[k, 2] += 1e-10  # a thin but real triangle at this precision
    with pytest.warns(UserWarning, match="sliver"):
        validate_mesh(W, F)
    validate_mesh(W, F, warn_slivers=False)
    exact = V.copy()
    exact[k] = 0.5 * (exact[i] + exact[j])
    with pytest.raises(MeshValidationError, match="has zero area"):
        validate_mesh(exact, F, degenerate_rtol=0)


def test_top_level_verbs_are_lazy():
    import subprocess
    import sys

    code = ("import sys, nric; assert 'torch' not in sys.modules and 'scipy.sparse' not in sys.modules; "
            "from nric.geodesic import interpolate; from nric.io import load_mesh; "
            "assert nric.interpolate is interpolate and nric.load_mesh is load_mesh; "
            "assert 'interpolate' in dir(nric)")
    subprocess.run([sys.executable, "-c", code], check=True)
    import nric

    with pytest.raises(AttributeError, match="no attribute 'nonexistent'"):
        nric.nonexistent  # noqa: B018
