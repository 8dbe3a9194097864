"""The one PNG encoder: 8-bit greyscale or RGB, filter 0 (None) on every row, zlib, no ancillary chunks.

Pure and deterministic (the same pixels give the same bytes), so the api's routes can hand out strong
ETags. Used by the map pictures (services/api/render.py, costmap_render.py) and the reproduction figures
(services/reproduce/plots.py).
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Level 3: on map-like tiles it is ~30% faster than the default 6 for ~4% more bytes. Above ~1 M pixels
# level 1: large regions are downloads, not interactive tiles.
_ZLIB_LEVEL_SMALL = 3
_ZLIB_LEVEL_LARGE = 1
_LARGE_PIXELS = 1 << 20
_GREY, _RGB = 0, 2  # IHDR colour types


def _chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(data, zlib.crc32(kind)) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def _encode(rows: np.ndarray, width: int, height: int, colour_type: int, level: int | None) -> bytes:
    """PNG of (height, bytes per row) uint8 samples; ``level`` None: by pixel count (the map routes')."""
    if height == 0 or width == 0:
        msg = "a PNG needs at least one pixel"
        raise ValueError(msg)
    # Filter type 0 on every row: maps are long runs of equal shades, which deflate compresses well
    # without a predictor, and it keeps encoding a single copy.
    raw = np.zeros((height, rows.shape[1] + 1), dtype=np.uint8)  # a leading filter byte (0) per row
    raw[:, 1:] = rows
    if level is None:
        level = _ZLIB_LEVEL_LARGE if width * height > _LARGE_PIXELS else _ZLIB_LEVEL_SMALL
    # IHDR: width, height, bit depth 8, colour type, compression 0, filter 0, no interlace.
    ihdr = struct.pack(">IIBBBBB", width, height, 8, colour_type, 0, 0, 0)
    return b"".join((
        _SIGNATURE,
        _chunk(b"IHDR", ihdr),
        _chunk(b"IDAT", zlib.compress(raw.tobytes(), level)),
        _chunk(b"IEND", b""),
    ))  # fmt: skip


def encode_png_grey(image: np.ndarray, level: int | None = None) -> bytes:
    """8-bit greyscale PNG of (h, w) uint8 pixels, row 0 at the top. Raises ValueError if empty."""
    if image.ndim != 2 or image.dtype != np.uint8:
        msg = f"expected a 2-D uint8 image, got {image.ndim}-D {image.dtype}"
        raise ValueError(msg)
    height, width = int(image.shape[0]), int(image.shape[1])
    return _encode(image, width, height, _GREY, level)


def encode_png_rgb(image: np.ndarray, level: int | None = None) -> bytes:
    """8-bit RGB PNG of (h, w, 3) uint8 pixels, row 0 at the top. Raises ValueError if empty or misshapen."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        msg = f"expected an (h, w, 3) uint8 image, got {image.dtype} {image.shape}"
        raise ValueError(msg)
    height, width = int(image.shape[0]), int(image.shape[1])
    return _encode(image.reshape(height, 3 * width), width, height, _RGB, level)
