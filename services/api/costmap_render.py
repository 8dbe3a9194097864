"""The RGB PNG encoder (services/api/render.py only writes greyscale ones) and the npy of a costmap's costs.

Same chunk layout, filter 0 and zlib levels as the grey encoder; pure and deterministic, so the routes can
hand out strong ETags. The costmap's picture is drawn by services/api/map_pictures.py.
"""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np

from services.planning.costmap import COST_INSCRIBED, COST_NO_INFORMATION, Costmap

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_ZLIB_LEVEL_SMALL = 3
_ZLIB_LEVEL_LARGE = 1
_LARGE_PIXELS = 1 << 20


def _chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(data, zlib.crc32(kind)) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def encode_png_rgb(image: np.ndarray) -> bytes:
    """8-bit RGB PNG of (h, w, 3) uint8 pixels, row 0 at the top. Raises ValueError if empty or misshapen."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        msg = f"expected an (h, w, 3) uint8 image, got {image.dtype} {image.shape}"
        raise ValueError(msg)
    height, width = int(image.shape[0]), int(image.shape[1])
    if height == 0 or width == 0:
        msg = "a PNG needs at least one pixel"
        raise ValueError(msg)
    raw = np.zeros((height, 3 * width + 1), dtype=np.uint8)  # a leading filter byte (0) per row
    raw[:, 1:] = image.reshape(height, 3 * width)
    level = _ZLIB_LEVEL_LARGE if height * width > _LARGE_PIXELS else _ZLIB_LEVEL_SMALL
    # IHDR: width, height, bit depth 8, colour type 2 (RGB), compression 0, filter 0, no interlace.
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"".join((
        _PNG_SIGNATURE,
        _chunk(b"IHDR", ihdr),
        _chunk(b"IDAT", zlib.compress(raw.tobytes(), level)),
        _chunk(b"IEND", b""),
    ))  # fmt: skip


def costmap_npy(costmap: Costmap, *, mark_unknown: bool = False) -> bytes:
    """``np.save`` bytes of the (h, w) uint8 costs, row 0 at the lowest y; ``mark_unknown``: the cells the map
    does not know (Costmap.unknown_cells) below inscribed as 255 (no information), so a display can draw them
    neutral instead of in the colour of their penalty cost."""
    cost = costmap.cost
    if mark_unknown and costmap.unknown_cells is not None:
        cost = cost.copy()
        cost[costmap.unknown_cells & (cost < COST_INSCRIBED)] = COST_NO_INFORMATION
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(cost), allow_pickle=False)
    return buffer.getvalue()
