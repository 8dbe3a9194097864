"""Encoders from a map Region to the bytes the API serves: PNG, npy, OccupancyGrid JSON, Nav2 export.

Every function is pure (array in, bytes out) and deterministic: the same region always gives the
same bytes, which is what lets the routes hand out strong ETags and cache by map version.

Conventions (schemas/grid.py): ``log_odds`` is (height, width) float32 with row 0 at the lowest y;
0.0 exactly is unknown. Images (PNG, PGM) flip rows so +y is at the top; npy and OccupancyGrid keep
row 0 at the origin.
"""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np

from schemas.grid import FREE_THRESH, L_MAX, OCCUPIED_THRESH
from services.api.backend import Region
from services.runtime.png import encode_png_grey

# Grey of a never-observed cell, as in ROS map images (map_saver writes unknown as 205).
UNKNOWN_SHADE = 205
PGM_OCCUPIED = 0
PGM_FREE = 254
PGM_UNKNOWN = 205

# Fixed timestamp for zip members so an export's bytes depend only on the map content.
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def probabilities(log_odds: np.ndarray) -> np.ndarray:
    """Occupancy probability of each cell: (h, w) float32 from (h, w) log-odds, clipped to +-L_MAX."""
    clipped = np.clip(np.asarray(log_odds, dtype=np.float32), -L_MAX, L_MAX)
    return (np.float32(1.0) / (np.float32(1.0) + np.exp(-clipped))).astype(np.float32, copy=False)


def grey_shades(log_odds: np.ndarray) -> np.ndarray:
    """Image rows for display: (h, w) uint8, row 0 = highest y; round(255 * (1 - p)), unknown 205."""
    p = probabilities(log_odds)
    shades = np.rint(np.float32(255.0) * (np.float32(1.0) - p)).astype(np.uint8)
    shades[log_odds == 0.0] = UNKNOWN_SHADE
    return np.ascontiguousarray(shades[::-1])


def trinary_shades(log_odds: np.ndarray) -> np.ndarray:
    """Nav2 trinary image rows: (h, w) uint8, row 0 = highest y; occupied 0, free 254, unknown 205.

    Thresholds follow map_server's reading of the image (negate 0: p = (255 - shade) / 255), so
    loading the export gives back occupied where p > OCCUPIED_THRESH and free where p < FREE_THRESH.
    """
    p = probabilities(log_odds)
    shades = np.full(p.shape, PGM_UNKNOWN, dtype=np.uint8)
    shades[p > OCCUPIED_THRESH] = PGM_OCCUPIED
    shades[p < FREE_THRESH] = PGM_FREE
    shades[log_odds == 0.0] = PGM_UNKNOWN
    return np.ascontiguousarray(shades[::-1])


def render_png(region: Region) -> bytes:
    """Greyscale PNG of the region, +y up, shade round(255 * (1 - p)), unknown 205."""
    return encode_png_grey(grey_shades(region.log_odds))


def render_npy(region: Region) -> bytes:
    """``np.save`` bytes of the (h, w) float32 probabilities, row 0 at the lowest y."""
    buffer = io.BytesIO()
    np.save(buffer, probabilities(region.log_odds), allow_pickle=False)
    return buffer.getvalue()


def occupancy_values(log_odds: np.ndarray) -> np.ndarray:
    """nav_msgs/OccupancyGrid cell values: (h, w) int8, -1 unknown, else round(100 p) in 0..100."""
    values: np.ndarray = np.rint(np.float32(100.0) * probabilities(log_odds)).astype(np.int8)
    values[log_odds == 0.0] = -1
    return values


def occupancy_grid(region: Region, stamp_ns: int = 0) -> dict[str, object]:
    """A dict shaped like ROS nav_msgs/OccupancyGrid (frame "map"), data row-major from cell (0, 0).

    stamp_ns: the map's time (the routes pass the newest integrated scan's stamp); 0, the default, is what
    ROS reads as "latest".
    """
    height, width = region.log_odds.shape
    stamp = {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000}
    return {
        "header": {"frame_id": "map", "stamp": stamp},
        "info": {
            "map_load_time": dict(stamp),
            "resolution": region.resolution_m,
            "width": width,
            "height": height,
            "origin": {
                "position": {"x": region.origin_x_m, "y": region.origin_y_m, "z": 0.0},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            },
        },
        "data": occupancy_values(region.log_odds).ravel().tolist(),
    }


# Each cell value's JSON text: joining these is twice as fast as json.dumps of the list, and the same bytes.
_OCCUPANCY_TEXT = [str(v).encode() for v in range(-1, 101)]


def render_occupancy_grid(region: Region, stamp_ns: int = 0) -> bytes:
    """UTF-8 JSON of ``occupancy_grid(region, stamp_ns)`` (compact, keys in its order, data last)."""
    grid = occupancy_grid(region, stamp_ns)
    data: list[int] = grid.pop("data")  # type: ignore[assignment]
    head = json.dumps(grid, separators=(",", ":")).encode()
    cells = b",".join([_OCCUPANCY_TEXT[v + 1] for v in data])
    return head[:-1] + b',"data":[' + cells + b"]}"


def render_pgm(region: Region) -> bytes:
    """Binary (P5) PGM of the trinary image, +y up. Raises ValueError for an empty region."""
    image = trinary_shades(region.log_odds)
    height, width = image.shape
    if height == 0 or width == 0:
        msg = "a PGM needs at least one pixel"
        raise ValueError(msg)
    return f"P5\n{width} {height}\n255\n".encode() + image.tobytes()


def render_nav2_yaml(region: Region, image_name: str = "map.pgm") -> bytes:
    """map_server YAML for the trinary PGM; origin is the lower-left pixel's corner."""
    text = (
        f"image: {image_name}\n"
        "mode: trinary\n"
        f"resolution: {float(region.resolution_m)!r}\n"
        f"origin: [{float(region.origin_x_m)!r}, {float(region.origin_y_m)!r}, 0.0]\n"
        "negate: 0\n"
        f"occupied_thresh: {OCCUPIED_THRESH!r}\n"
        f"free_thresh: {FREE_THRESH!r}\n"
    )
    return text.encode()


def render_nav2_zip(region: Region) -> bytes:
    """Zip holding map.yaml and map.pgm, ready for ``nav2_map_server``."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as archive:
        for name, data in (("map.yaml", render_nav2_yaml(region)), ("map.pgm", render_pgm(region))):
            info = zipfile.ZipInfo(name, date_time=_ZIP_EPOCH)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            archive.writestr(info, data)
    return buffer.getvalue()
