"""Property-based fuzzing of what a user hands nric: mesh files and command-line arguments.

A mesh file either loads into a valid mesh or raises one of nric's errors (or an ``OSError``) naming the file;
the command line either works or prints one ``nric: error: ...`` line with exit code 2 (1 for a solver that
reports no convergence), never a traceback or an internal error.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, import_cli

from nric.errors import MeshQualityWarning, NRICError
from nric.io import load_mesh, validate_mesh

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

pytestmark = pytest.mark.stress

FUZZ = settings(max_examples=int(__import__("os").environ.get("NRIC_FUZZ_EXAMPLES", 60)), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

_numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.integers(-3, 12).map(float),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, 0.5]),
)
_index = st.one_of(st.integers(-2, 9), st.sampled_from([2**31, 10**12]))


@st.composite
def ascii_meshes(draw):
    """Text of an ascii PLY, OBJ or OFF file: sometimes valid, often broken in one or more ways."""
    fmt = draw(st.sampled_from(["ply", "obj", "off"]))
    n_v = draw(st.integers(0, 8))
    verts = [[draw(_numbers) for _ in range(3)] for _ in range(n_v)]
    n_f = draw(st.integers(0, 8))
    faces = [[draw(_index) for _ in range(draw(st.sampled_from([3, 3, 3, 2, 4])))] for _ in range(n_f)]
    claimed_v = draw(st.one_of(st.just(n_v), st.integers(-1, 10)))
    claimed_f = draw(st.one_of(st.just(n_f), st.integers(-1, 10)))

    def num(x):
        return repr(float(x)) if np.isfinite(x) else str(x)

    if fmt == "ply":
        lines = ["ply", "format ascii 1.0", f"element vertex {claimed_v}", "property float x", "property float y",
                 "property float z", f"element face {claimed_f}", "property list uchar int vertex_indices",
                 "end_header"]
        lines += [" ".join(num(c) for c in v) for v in verts]
        lines += [f"{len(f)} " + " ".join(str(i) for i in f) for f in faces]
    elif fmt == "off":
        lines = ["OFF", f"{claimed_v} {claimed_f} 0"] + [" ".join(num(c) for c in v) for v in verts]
        lines += [f"{len(f)} " + " ".join(str(i) for i in f) for f in faces]
    else:
        lines = ["v " + " ".join(num(c) for c in v) for v in verts]
        lines += ["f " + " ".join(str(i + 1) for i in f) for f in faces]
    text = "\n".join(lines) + "\n"
    cut = draw(st.one_of(st.none(), st.integers(0, max(len(text) - 1, 0))))
    if cut is not None:
        text = text[:cut]
    garbage = draw(st.one_of(st.none(), st.text(max_size=20)))
    if garbage:
        position = draw(st.integers(0, len(text)))
        text = text[:position] + garbage + text[position:]
    return fmt, text


@FUZZ
@given(ascii_meshes())
def test_mesh_files_load_or_raise_nric_errors(tmp_path, sample):
    fmt, text = sample
    path = tmp_path / f"fuzz.{fmt}"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MeshQualityWarning)
            V, F = load_mesh(path)
    except (NRICError, OSError, UnicodeDecodeError) as exc:
        if isinstance(exc, UnicodeDecodeError):
            pytest.fail(f"undecodable text must be an NRICError naming the file: {exc!r}")
        assert str(exc), "errors must say what is wrong"
        return
    assert V.dtype == np.float64 and V.shape[1] == 3 and np.all(np.isfinite(V))
    assert F.dtype == np.int64 and F.shape[1] == 3
    validate_mesh(V, F, warn_slivers=False)  # what loads is a valid mesh


@FUZZ
@given(st.binary(max_size=300), st.sampled_from(["ply", "obj", "off", "stl"]))
def test_binary_garbage_is_refused_cleanly(tmp_path, data, fmt):
    path = tmp_path / f"garbage.{fmt}"
    path.write_bytes(data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MeshQualityWarning)
            V, F = load_mesh(path)
    except (NRICError, OSError) as exc:
        assert str(exc)
        return
    assert np.all(np.isfinite(V)) and F.shape[1] == 3


_values = st.one_of(st.sampled_from(["0", "-1", "1", "2", "nan", "inf", "-inf", "1e-300", "1e300", "x", "", "3.5"]),
                    st.floats(allow_nan=False, width=32).map(repr))
_options = st.lists(st.tuples(st.sampled_from(["--bending-weight", "--bending-ratio", "--mu", "--lambda", "--tol",
                                               "--max-iter", "--max-time", "--degenerate-tol", "--steps",
                                               "--method", "--solver", "--start", "--format"]), _values),
                    max_size=3)


@settings(max_examples=int(__import__("os").environ.get("NRIC_FUZZ_EXAMPLES", 40)), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(_options)
def test_command_line_arguments_never_crash(tmp_path, capsys, options):
    import_cli()
    from nric_cli.main import main

    plate = REPO / "data" / "plate"
    argv = ["interpolate", str(plate / "plate_rolledA.ply"), str(plate / "plate_rolledB.ply"), "--steps", "2",
            "--max-iter", "3", "--out", str(tmp_path / "out"), "--force", "--no-progress"]
    for flag, value in options:
        argv += [flag, value]
    code = main(argv)
    err = capsys.readouterr().err
    assert code in (0, 1, 2), (code, argv, err)
    assert "Traceback" not in err and "internal error" not in err, (argv, err)
    if code == 2:
        errors = [line for line in err.splitlines() if line.startswith("nric: error:")]
        assert len(errors) == 1, err
    out = Path(tmp_path / "out")
    if code in (0, 1):
        assert (out / "report.json").exists()
