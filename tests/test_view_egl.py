"""Real renders through polyscope's headless EGL backend, as a user without a screen runs them.

Each test runs the command in a fresh interpreter with ``DISPLAY`` and ``WAYLAND_DISPLAY`` removed and no
``--backend`` flag (the test process itself has polyscope started with the mock backend). Skipped, with the
reason, where EGL cannot start.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO, import_cli

from nric import shapes
from nric.io import save_mesh

pytest.importorskip("polyscope", reason="the viewer tests need polyscope (pip install nric[viz])")
Image = pytest.importorskip("PIL.Image", reason="reading the pictures needs Pillow (installed with matplotlib)")
import_cli()

BACKGROUND = np.array([255, 255, 255])
_PROBE = ("import polyscope as ps; ps.set_verbosity(0); ps.set_use_prefs_file(False); ps.init('openGL3_egl'); "
          "print('EGL OK')")


def _headless_env():
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
    env["NRIC_NUM_THREADS"] = "1"
    return env


@pytest.fixture(scope="module")
def egl(tmp_path_factory):
    """Skip unless polyscope's EGL backend starts here."""
    proc = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=120,
                          env=_headless_env(), cwd=tmp_path_factory.mktemp("probe"))
    if proc.returncode != 0 or "EGL OK" not in proc.stdout:
        # polyscope's own error line, not the traceback around it or the atexit noise after it
        lines = (proc.stderr or proc.stdout).splitlines()
        errors = [line for line in lines if "Error" in line or "ERROR" in line]
        reason = " ".join((errors[0] if errors else " ".join(lines[-3:])).split())[-200:]
        pytest.skip(f"polyscope's EGL backend does not start here ({reason}); Debian / Ubuntu: apt-get install "
                    f"libegl1 libegl-mesa0 libgl1-mesa-dri (.ci/run installs them where it can)")


def _nric(cwd, *argv):
    """``python -m nric_cli ARGV`` without a display; returns the finished process."""
    code = ("import sys; from conftest import import_cli; import_cli(); from nric_cli.main import main; "
            "sys.exit(main(sys.argv[1:]))")
    env = _headless_env()
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "tests"), env["PYTHONPATH"]])
    return subprocess.run([sys.executable, "-c", code, *map(str, argv)], capture_output=True, text=True,
                          timeout=300, env=env, cwd=cwd)


def _rgb(path):
    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def _distinct_colours(pixels) -> int:
    return len(np.unique(pixels.reshape(-1, 3), axis=0))


def _shape_pixels(image):
    return image[np.any(image != BACKGROUND, axis=-1)].astype(float)


def _saturation(image) -> float:
    """Mean (max - min) channel spread over the non-background pixels: 0 for greys."""
    pixels = _shape_pixels(image)
    return float((pixels.max(1) - pixels.min(1)).mean())


def _rolled_frames(folder, amounts):
    V, F = shapes.grid(8, 6)
    folder.mkdir()
    for k, a in enumerate(amounts):
        save_mesh(folder / f"frame_{k:03d}.ply", shapes.roll(V, a), F)
    return folder


def test_screenshot_without_flags_renders_the_frame(egl, tmp_path):
    folder = _rolled_frames(tmp_path / "run", [0.0, 0.15, 0.3, 0.45])
    proc = _nric(tmp_path, "view", "--frames", folder, "--frame", "2", "--screenshot", "mid.png")
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "[polyscope]" not in proc.stdout + proc.stderr
    image = _rgb(tmp_path / "mid.png")
    assert image.shape[0] == 720 and image.shape[1] >= 1280  # the picture, plus the colour bar on the right
    assert _distinct_colours(image) > 200  # shading and colours, not a blank or flat image
    rows, cols = np.nonzero(np.any(image[:, :1280] != BACKGROUND, axis=-1)[40:])  # below the label
    span = max((rows.max() - rows.min()) / 680, (cols.max() - cols.min()) / 1280)
    assert span > 0.5, f"the shape spans only {span:.0%} of the picture: the camera does not frame it"
    assert not (tmp_path / ".polyscope.ini").exists() and not (tmp_path / "imgui.ini").exists()


def test_filmstrip_colours_change_between_frames_and_rows(egl, tmp_path):
    # Bending energy of each step: a tiny first step and a large second one (and the reverse in the second row).
    geo = _rolled_frames(tmp_path / "geo", [0.0, 0.02, 0.3])
    back = _rolled_frames(tmp_path / "back", [0.3, 0.02, 0.0])
    width, height, gap = 240, 180, 4
    proc = _nric(tmp_path, "view", "--frames", geo, "--compare", back, "--quantity", "bending",
                 "--filmstrip", tmp_path / "strip.png", "--frames-shown", "3", "--size", f"{width}x{height}")
    assert proc.returncode == 0, proc.stderr
    strip = _rgb(tmp_path / "strip.png")
    assert strip.shape[0] == 2 * height + gap and strip.shape[1] > 3 * width + 2 * gap  # + the colour bar
    tiles = [[strip[r * (height + gap):r * (height + gap) + height, c * (width + gap):c * (width + gap) + width]
              for c in range(3)] for r in range(2)]
    for row in tiles:
        for t in row:
            assert _distinct_colours(t) > 50 and np.any(t != BACKGROUND, axis=-1).mean() > 0.05
    # viridis runs from dark purple (68, 1, 84) through green to yellow (253, 231, 37): the share of the upper
    # half's colours (green well above blue; the grey label text has green = blue)
    def upper_half_share(t):
        pixels = _shape_pixels(t)
        return float(((pixels[:, 1] > 120) & (pixels[:, 1] - pixels[:, 2] > 60)).mean())

    bright = [[upper_half_share(t) for t in row] for row in tiles]
    assert bright[0][1] < 0.005 and bright[0][2] > 0.02, bright  # the colours change along the strip ...
    assert bright[1][1] > 0.02 and bright[1][2] < 0.005, bright  # ... and the second row shows the other run
    colour_bar = strip[:, 3 * width + 2 * gap:]
    assert _distinct_colours(colour_bar) > 50  # the colour bar with its ticks is drawn


def _shape_fraction(image) -> float:
    return float(np.any(image != BACKGROUND, axis=-1).mean())


def test_screenshot_of_two_meshes_shows_both(egl, tmp_path):
    meshes = [REPO / "data" / "plate" / "plate_rolledA.ply", REPO / "data" / "bar" / "bar_twisted.ply"]
    proc = _nric(tmp_path, "view", *meshes, "--screenshot", "pair.png", "--size", "640x360")
    assert proc.returncode == 0, proc.stderr
    image = _rgb(tmp_path / "pair.png")[40:, :640]  # below the label, left of the colour bar
    assert _distinct_colours(image) > 100
    # side by side: each half of the picture holds a shape, neither a speck
    halves = image[:, :320], image[:, 320:]
    assert all(_shape_fraction(h) > 0.03 for h in halves), [_shape_fraction(h) for h in halves]
    pixels = _shape_pixels(image)
    red = (pixels[:, 0] - pixels[:, 2] > 60).mean()  # coolwarm's convex end: the bar's sharp edges
    assert red > 0.02, red


def _stretching_with_a_spike(folder):
    """A sheet stretched more towards one side in every frame, one vertex far out of place in frame 3."""
    V, F = shapes.grid(20, 20)
    frames = []
    for a in np.linspace(0.0, 0.3, 5):
        W = V.copy()
        W[:, 0] *= 1.0 + a * W[:, 0]  # strain grows along x: the membrane density varies over the sheet
        frames.append(W)
    frames[3][100] += [0.0, 0.0, 0.05]
    folder.mkdir()
    for k, W in enumerate(frames):
        save_mesh(folder / f"frame_{k:03d}.ply", W, F)
    return folder


def test_a_few_outlier_faces_leave_the_rest_in_colour(egl, tmp_path):
    folder = _stretching_with_a_spike(tmp_path / "spike")

    def shot(name, *extra):
        proc = _nric(tmp_path, "view", "--frames", folder, "--quantity", "membrane", "--frame", "2",
                     "--screenshot", name, "--size", "480x360", *extra)
        assert proc.returncode == 0, proc.stderr
        return proc, _rgb(tmp_path / name)[40:, :480]

    proc, robust = shot("robust.png")
    assert "saturated beyond" in proc.stderr
    # The range of every value (the spike's), as the viewer chose it before: given by hand with --range.
    from nric.io import load_meshes
    from nric.topology import Topology
    from nric_cli.quantities import sequence_quantity

    frames, F = load_meshes(sorted(folder.glob("frame_*.ply")))
    values = sequence_quantity("membrane", frames, Topology.from_faces(F)).values
    assert values.max() > 5 * values[2].max()  # the spike's faces, in the steps into and out of frame 3
    _, squeezed = shot("squeezed.png", "--range", "0", repr(float(values.max())))

    def green_spread(image):
        """The 5th to 95th percentile spread of the green channel: viridis' green rises from 1 to 231 along
        the map (the flat sheet's shading is nearly uniform), so this is how much of the map is used."""
        green = _shape_pixels(image)[:, 1]
        return float(np.percentile(green, 95) - np.percentile(green, 5))

    assert _shape_fraction(robust) > 0.1 and _shape_fraction(squeezed) > 0.1
    # Frame 2 does not hold the spike: with the robust range its gradient of strain spans most of the colour
    # map (measured: 135 of 230 levels of green); the range set by the spike squeezes it into the map's dark
    # end (measured: 41).
    assert green_spread(robust) > 100 and green_spread(squeezed) < 0.5 * green_spread(robust), \
        (green_spread(robust), green_spread(squeezed))


# --------------------------------------------------------------------------- CI installs EGL where it can
def _ci_egl_block() -> str:
    """The lines of .ci/run that install EGL: from ``egl_packages=`` to the end of the block that calls it."""
    lines = (REPO / ".ci" / "run").read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("egl_packages="))
    end = next(i for i in range(start, len(lines)) if lines[i] == "fi")
    return "\n".join(lines[start:end + 1])


@pytest.mark.parametrize("apt_status", [0, 100])
def test_ci_installs_egl_where_it_can_and_never_fails_for_it(tmp_path, apt_status):
    import shutil

    if shutil.which("bash") is None:
        pytest.skip("needs bash")
    fake = tmp_path / "bin"
    fake.mkdir()
    log = tmp_path / "apt.log"
    scripts = {
        "uname": "echo Linux",
        "id": "echo 0",  # as root, as CI runs
        "dpkg-query": "exit 1",  # nothing installed
        "apt-get": f'echo "$@" >> {log}; exit {apt_status}',
    }
    for name, body in scripts.items():
        (fake / name).write_text(f"#!/bin/sh\n{body}\n")
        (fake / name).chmod(0o755)
    env = {**os.environ, "PATH": f"{fake}{os.pathsep}{os.environ['PATH']}"}
    script = f"set -euo pipefail\n{_ci_egl_block()}\necho reached the tests"
    proc = subprocess.run(["bash", "-c", script], capture_output=True, text=True, env=env, timeout=60, check=False)
    assert proc.returncode == 0 and "reached the tests" in proc.stdout, proc.stderr  # never fatal
    calls = log.read_text().splitlines()
    assert calls[0] == "update -qq"
    if apt_status == 0:
        assert calls[1:] == ["install -y -qq --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri"]
        assert "ci: EGL for the picture tests: installed libegl1 libegl-mesa0 libgl1-mesa-dri" in proc.stdout
    else:  # a failed update stops there
        assert calls[1:] == []
        assert "apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri failed" in proc.stderr
        assert "tests/test_view_egl.py will skip" in proc.stderr
