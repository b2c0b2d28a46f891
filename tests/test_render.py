"""Camera fitting, tiling and PNG writing of the viewer's pictures (no polyscope needed)."""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from conftest import import_cli

from nric import shapes

import_cli()
from nric_cli.render import Camera, crop_to_content, encode_png, fit_camera, tile, write_png  # noqa: E402


def _decode_png(data: bytes) -> np.ndarray:
    """Reference decoder for the files :func:`encode_png` writes (8-bit RGB or RGBA, filter 0, one IDAT)."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, {}
    while pos < len(data):
        n = int.from_bytes(data[pos:pos + 4], "big")
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        assert zlib.crc32(kind + body) == int.from_bytes(data[pos + 8 + n:pos + 12 + n], "big")
        chunks[kind] = chunks.get(kind, b"") + body
        pos += 12 + n
    w, h = int.from_bytes(chunks[b"IHDR"][:4], "big"), int.from_bytes(chunks[b"IHDR"][4:8], "big")
    channels = {2: 3, 6: 4}[chunks[b"IHDR"][9]]
    raw = np.frombuffer(zlib.decompress(chunks[b"IDAT"]), np.uint8).reshape(h, 1 + w * channels)
    assert np.all(raw[:, 0] == 0)
    return raw[:, 1:].reshape(h, w, channels)


@pytest.mark.parametrize("channels", [3, 4])
def test_png_round_trip(tmp_path, channels):
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (17, 23, channels), dtype=np.uint8)
    assert np.array_equal(_decode_png(encode_png(image)), image)
    path = tmp_path / "x.png"
    write_png(path, image)
    assert np.array_equal(_decode_png(path.read_bytes()), image)
    assert [p.name for p in tmp_path.iterdir()] == ["x.png"]
    with pytest.raises(ValueError, match=r"image: expected an \(h, w, 3 or 4\) uint8 array, got float64"):
        encode_png(image.astype(float))
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        write_png(path, image, inputs=[path])


def _sequence(kind: str):
    if kind == "rolling plate":
        V, _ = shapes.grid(8, 6)
        return np.stack([shapes.roll(V, a) for a in np.linspace(0, 0.4, 5)])
    if kind == "twisting bar":
        V, _ = shapes.cylinder(6, 10, radius=0.3, length=4.0)
        return np.stack([shapes.twist(V, a, axis=2) for a in np.linspace(0, 1.5, 4)]) + [5.0, -2.0, 1.0]
    V, _ = shapes.icosphere(2)
    return np.stack([V * s for s in (1.0, 1.5)])


@pytest.mark.parametrize("aspect", [16 / 9, 1.0, 0.6])
@pytest.mark.parametrize("kind", ["rolling plate", "twisting bar", "sphere"])
def test_the_fitted_camera_frames_every_frame_tightly(kind, aspect):
    P = _sequence(kind)
    fill = 0.88
    camera = fit_camera(P, aspect=aspect, fill=fill)
    xy = camera.project(P.reshape(-1, 3), aspect)
    assert np.abs(xy).max() <= fill + 1e-9  # every position of every frame is in the picture ...
    assert np.abs(xy).max() >= fill - 0.02  # ... and the picture is no larger than needed
    depth = (P.reshape(-1, 3) - camera.position) @ camera.look_dir
    assert depth.min() > 0  # nothing behind the camera
    # Looking mostly along the shortest side of the bounding box, not side-on along the longest.
    extent = P.reshape(-1, 3).max(0) - P.reshape(-1, 3).min(0)
    if extent.max() > 1.5 * extent.min():
        assert abs(camera.look_dir[np.argmin(extent)]) > abs(camera.look_dir[np.argmax(extent)])


def test_the_camera_looks_at_the_side_the_surface_faces():
    V, _ = shapes.grid(4, 4)  # in z = 0 with normals along +z
    for normal in ([0, 0, 1.0], [0, 0, -1.0]):
        camera = fit_camera(V, normals=np.array(normal))
        assert np.sign(camera.position[2] - camera.target[2]) == normal[2]
    up = fit_camera(V).up
    assert up[1] > 0.5  # the plate's second side runs upwards, +y rather than -y


def test_tile_and_crop():
    a = np.full((4, 5, 3), 10, np.uint8)
    b = np.full((4, 5, 3), 200, np.uint8)
    side = np.zeros((12, 2, 3), np.uint8)
    out = tile([[a, b], [b]], side=side, gap=1)
    assert out.shape == (12, 2 * 5 + 1 + 1 + 2, 3)  # side taller than the tiles: the strip grows to hold it
    assert np.all(out[:4, :5] == 10) and np.all(out[:4, 6:11] == 200) and np.all(out[5:9, :5] == 200)
    assert np.all(out[5:9, 5:11] == 255)  # the short row ends in background, not a separator
    assert np.all(out[:, -2:] == 0)
    with pytest.raises(ValueError, match="expected every tile 5x4, got 2x4"):
        tile([[a, a[:, :2]]])
    image = np.full((20, 30, 3), 255, np.uint8)
    assert crop_to_content(image) is None
    image[5:8, 10:12] = 0
    assert crop_to_content(image, pad=2).shape == (3 + 4, 2 + 4, 3)


def test_camera_projection_of_its_target_is_the_centre():
    camera = Camera([0, 0, 5.0], [0, 0, 0.0], [0, 1.0, 0])
    assert np.allclose(camera.project([[0, 0, 0]], 1.0), 0)
    assert camera.project([[1, 0, 0]], 1.0)[0, 0] > 0  # x is to the right when looking down -z with y up
