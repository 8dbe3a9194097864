"""services/api/render.py against slow per-cell reference twins and independent decoders."""

from __future__ import annotations

import io
import json
import math
import struct
import zipfile
import zlib

import numpy as np
import pytest

from schemas.grid import FREE_THRESH, L_MAX, OCCUPIED_THRESH
from services.api import render
from services.api.backend import Region


def decode_png_grey(data: bytes) -> np.ndarray:
    """Minimal PNG reader for 8-bit greyscale: checks signature, chunk CRCs, IHDR and filter bytes."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, []
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length : pos + 12 + length])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF, kind
        chunks.append((kind, body))
        pos += 12 + length
    assert pos == len(data)
    assert chunks[0][0] == b"IHDR" and chunks[-1] == (b"IEND", b"")
    width, height, depth, colour, compression, filtering, interlace = struct.unpack(">IIBBBBB", chunks[0][1])
    assert (depth, colour, compression, filtering, interlace) == (8, 0, 0, 0, 0)
    raw = zlib.decompress(b"".join(body for kind, body in chunks if kind == b"IDAT"))
    assert len(raw) == height * (width + 1)
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(height, width + 1)
    assert (rows[:, 0] == 0).all(), "only filter type 0 is expected"
    return rows[:, 1:].copy()


def decode_pgm(data: bytes) -> np.ndarray:
    magic, dims, maxval, pixels = data.split(b"\n", 3)
    assert magic == b"P5" and maxval == b"255"
    width, height = (int(v) for v in dims.split())
    assert len(pixels) == width * height
    return np.frombuffer(pixels, dtype=np.uint8).reshape(height, width)


def ref_probability(value: float) -> float:
    clipped = min(max(value, -L_MAX), L_MAX)
    return 1.0 / (1.0 + math.exp(-clipped))


def ref_shades(log_odds: np.ndarray) -> np.ndarray:
    """Slow twin of grey_shades: per cell, rows flipped so the top row is the highest y."""
    height, width = log_odds.shape
    out = np.zeros((height, width), dtype=np.int64)
    for row in range(height):
        for col in range(width):
            value = float(log_odds[row, col])
            shade = 205 if value == 0.0 else round(255 * (1 - ref_probability(value)))
            out[height - 1 - row, col] = shade
    return out


def make_region(
    log_odds: np.ndarray,
    origin: tuple[float, float] = (-1.5, 2.25),
    resolution_m: float = 0.1,
    version: int = 3,
) -> Region:
    return Region("m", np.asarray(log_odds, dtype=np.float32), origin[0], origin[1], resolution_m, version)


def random_log_odds(seed: int, shape: tuple[int, int] = (37, 53)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    cells = rng.uniform(-9.0, 9.0, size=shape).astype(np.float32)
    cells[rng.random(shape) < 0.3] = 0.0
    return np.asarray(cells, dtype=np.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_png_decodes_to_reference_shades(seed: int) -> None:
    cells = random_log_odds(seed)
    decoded = decode_png_grey(render.render_png(make_region(cells)))
    expected = ref_shades(cells)
    assert decoded.shape == cells.shape
    # float32 vs float64 may round a shade sitting on .5 differently; nothing else may differ.
    assert np.abs(decoded.astype(np.int64) - expected).max() <= 1
    assert (decoded == expected).mean() > 0.99
    assert (decoded[cells[::-1] == 0.0] == 205).all()


def test_png_exact_shades_and_flip() -> None:
    cells = np.zeros((3, 2), dtype=np.float32)
    cells[2, 0] = L_MAX  # highest y, left: occupied
    cells[0, 1] = -L_MAX  # lowest y, right: free
    cells[1, 0] = 20.0  # clipped to L_MAX
    decoded = decode_png_grey(render.render_png(make_region(cells)))
    assert decoded.tolist() == [[0, 205], [0, 205], [205, 255]]


def test_png_large_image_round_trips() -> None:
    cells = random_log_odds(7, shape=(1030, 1024))
    decoded = decode_png_grey(render.render_png(make_region(cells)))
    assert (decoded == render.grey_shades(cells)).all()


def test_png_refuses_empty_and_wrong_dtype() -> None:
    with pytest.raises(ValueError, match="at least one pixel"):
        render.encode_png_grey(np.zeros((0, 4), dtype=np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        render.encode_png_grey(np.zeros((2, 2), dtype=np.float32))


def test_npy_round_trip() -> None:
    cells = random_log_odds(3)
    loaded = np.load(io.BytesIO(render.render_npy(make_region(cells))), allow_pickle=False)
    assert loaded.dtype == np.float32 and loaded.shape == cells.shape
    expected = np.vectorize(ref_probability)(cells.astype(np.float64))
    np.testing.assert_allclose(loaded, expected, rtol=1e-6, atol=1e-7)
    # Rows are not flipped: row 0 is the lowest y.
    assert loaded[0, 0] == pytest.approx(ref_probability(float(cells[0, 0])), rel=1e-6)


def test_npy_of_empty_region() -> None:
    loaded = np.load(io.BytesIO(render.render_npy(make_region(np.zeros((0, 0))))))
    assert loaded.shape == (0, 0)


def test_occupancy_grid_values_and_layout() -> None:
    cells = np.zeros((2, 3), dtype=np.float32)
    cells[0, 0] = L_MAX
    cells[0, 1] = -L_MAX
    cells[1, 2] = 1e-6  # observed but p ~ 0.5: 50, not unknown
    cells[1, 0] = math.log(0.7 / 0.3)
    grid = json.loads(render.render_occupancy_grid(make_region(cells, origin=(4.0, -2.0), resolution_m=0.05)))
    assert grid["header"] == {"frame_id": "map", "stamp": {"sec": 0, "nanosec": 0}}
    info = grid["info"]
    assert (info["width"], info["height"], info["resolution"]) == (3, 2, 0.05)
    assert info["origin"] == {
        "position": {"x": 4.0, "y": -2.0, "z": 0.0},
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
    }
    assert grid["data"] == [100, 0, -1, 70, -1, 50]


def test_occupancy_grid_matches_reference() -> None:
    cells = random_log_odds(4)
    data = render.occupancy_grid(make_region(cells), stamp_ns=1_500_000_000)["data"]
    expected = [-1 if v == 0.0 else round(100 * ref_probability(float(v))) for v in cells.ravel()]
    assert isinstance(data, list)
    assert np.abs(np.array(data) - np.array(expected)).max() <= 1
    grid = render.occupancy_grid(make_region(cells), stamp_ns=1_500_000_000)
    assert grid["header"] == {"frame_id": "map", "stamp": {"sec": 1, "nanosec": 500_000_000}}


def logit(p: float) -> float:
    return math.log(p / (1 - p))


def test_pgm_trinary_and_flip() -> None:
    cells = np.array(
        [
            [logit(0.9), logit(0.5) + 1e-3, 0.0],
            [logit(0.1), logit(OCCUPIED_THRESH) - 0.01, logit(FREE_THRESH) + 0.01],
        ],
        dtype=np.float32,
    )
    image = decode_pgm(render.render_pgm(make_region(cells)))
    # Top row of the image is the highest y (array row 1).
    assert image.tolist() == [[254, 205, 205], [0, 205, 205]]


def test_pgm_reads_back_under_map_server_rules() -> None:
    cells = random_log_odds(5)
    image = decode_pgm(render.render_pgm(make_region(cells)))[::-1]
    p_image = (255 - image.astype(np.float64)) / 255  # map_server, negate 0
    p = np.vectorize(ref_probability)(cells.astype(np.float64))
    loaded_occupied = p_image > OCCUPIED_THRESH
    loaded_free = p_image < FREE_THRESH
    known = cells != 0.0
    assert (loaded_occupied == (known & (p > OCCUPIED_THRESH))).all()
    assert (loaded_free == (known & (p < FREE_THRESH))).all()


def test_nav2_yaml() -> None:
    text = render.render_nav2_yaml(make_region(np.zeros((1, 1)), origin=(-12.5, 3.0), resolution_m=0.05))
    assert text.decode().splitlines() == [
        "image: map.pgm",
        "mode: trinary",
        "resolution: 0.05",
        "origin: [-12.5, 3.0, 0.0]",
        "negate: 0",
        "occupied_thresh: 0.65",
        "free_thresh: 0.196",
    ]


def test_nav2_zip_holds_both_parts_deterministically() -> None:
    region = make_region(random_log_odds(6))
    data = render.render_nav2_zip(region)
    assert data == render.render_nav2_zip(region)
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        assert sorted(archive.namelist()) == ["map.pgm", "map.yaml"]
        assert archive.read("map.yaml") == render.render_nav2_yaml(region)
        assert archive.read("map.pgm") == render.render_pgm(region)
