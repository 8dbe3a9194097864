"""The PNG pictures of the map routes (grid, lines, costmap, dynamic layer) with services/api/picture.py's
scale and decorations, and each palette's legend.

Without a scale or decoration the grid and dynamic pictures are the plain greyscale PNGs of
services/api/render.py, byte for byte. Unknown is neutral grey (205) in every picture: in the costmap too,
whose "penalise" cost of unknown cells would otherwise paint them as saturated as graded ones.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from typing import Any

import numpy as np

from services.api import render
from services.api.backend import Region
from services.api.picture import (
    NEUTRAL_RGB,
    LegendEntry,
    MapFrame,
    PictureOptions,
    check_size,
    decorate,
    draw_segments,
    line_width_px,
    to_rgb,
    upscale,
)
from services.planning.costmap import COST_INSCRIBED, PALETTE, Costmap, costmap_to_rgb
from services.runtime.errors import BadRequestError
from services.runtime.png import encode_png_grey, encode_png_rgb

LINE_RGB = (220, 30, 30)
GRID_LEGEND: tuple[LegendEntry, ...] = (
    ((0, 0, 0), "occupied (p = 1)"), ((128, 128, 128), "p = 0.5"), ((255, 255, 255), "free (p = 0)"),
    (NEUTRAL_RGB, "unknown (never seen)"),
)
LINES_LEGEND: tuple[LegendEntry, ...] = ((LINE_RGB, "wall line (hough)"), *GRID_LEGEND)
DYNAMIC_LEGEND: tuple[LegendEntry, ...] = (
    ((0, 0, 0), "moving or new (recent)"), ((255, 255, 255), "seen through (recent)"),
    (NEUTRAL_RGB, "no recent evidence"),
)
def _palette_rgb(cost: int) -> tuple[int, int, int]:
    r, g, b = (int(v) for v in PALETTE[cost])
    return r, g, b


COSTMAP_LEGEND: tuple[LegendEntry, ...] = (
    (_palette_rgb(0), "free (cost 0)"),
    (_palette_rgb(126), "cost 126"),
    (_palette_rgb(252), "cost 252 (near obstacles)"),
    (_palette_rgb(COST_INSCRIBED), "inscribed (robot radius)"),
    ((0, 0, 0), "lethal (occupied)"), (NEUTRAL_RGB, "unknown"),
)


def title_text(map_id: str, version: int, what: str, now: dt.datetime | None = None) -> str:
    """``map default v123 grid 2026-12-20 17:40:05 utc``: the map, its version, the picture and the time (UTC)."""
    stamp = (now or dt.datetime.now(dt.UTC)).strftime("%Y-%m-%d %H:%M:%S utc")
    return f"map {map_id} v{version} {what} {stamp}"


def _nonempty(region: Region) -> Region:
    if region.log_odds.size == 0:
        msg = "the region has no cells (the map holds no data yet, or bbox is empty)"
        raise BadRequestError(msg)
    return region


def _frame(region: Region) -> MapFrame:
    return MapFrame(region.origin_x_m, region.origin_y_m, region.resolution_m)


def _finish(image: np.ndarray, frame: MapFrame, options: PictureOptions, legend: Sequence[LegendEntry],
            title: str) -> bytes:  # fmt: skip
    picture = decorate(upscale(image, options.scale), frame, options, legend, title)
    return encode_png_grey(picture) if picture.ndim == 2 else encode_png_rgb(np.ascontiguousarray(picture))


def grid_png(region: Region, options: PictureOptions, title: str = "", legend: Sequence[LegendEntry] = GRID_LEGEND
             ) -> bytes:
    """The region in grey (round(255 (1 - p)), unknown 205, +y up), scaled and decorated as ``options`` say."""
    _nonempty(region)
    if options.plain:
        return render.render_png(region)
    check_size(region.log_odds.shape, options)
    return _finish(render.grey_shades(region.log_odds), _frame(region), options, legend, title)


def dynamic_png(region: Region, options: PictureOptions, title: str = "") -> bytes:
    """The dynamic layer as ``grid_png`` draws a map, with its own legend."""
    return grid_png(region, options, title, DYNAMIC_LEGEND)


def lines_png(region: Region, segments: Sequence[dict[str, Any]], options: PictureOptions, title: str = "") -> bytes:
    """The map in grey with the wall segments over it in red, ``line_width_px`` wide at any scale."""
    _nonempty(region)
    check_size(region.log_odds.shape, options)
    image = upscale(to_rgb(render.grey_shades(region.log_odds)), options.scale).copy()
    frame = _frame(region)
    draw_segments(image, [(s["x1_m"], s["y1_m"], s["x2_m"], s["y2_m"]) for s in segments], frame, options.scale,
                  LINE_RGB, line_width_px(options.scale))
    picture = decorate(image, frame, options, LINES_LEGEND, title)
    return encode_png_rgb(np.ascontiguousarray(picture))


def costmap_rgb(costmap: Costmap) -> np.ndarray:
    """(h, w, 3) uint8 colours of the costmap, +y up; unknown cells (below inscribed) neutral grey."""
    rgb = costmap_to_rgb(costmap.cost)
    if costmap.unknown_cells is not None:
        rgb = rgb.copy()
        rgb[costmap.unknown_cells & (costmap.cost < COST_INSCRIBED)] = NEUTRAL_RGB
    return np.ascontiguousarray(rgb[::-1])


def costmap_png(costmap: Costmap, options: PictureOptions, title: str = "") -> bytes:
    check_size(costmap.cost.shape, options)
    frame = MapFrame(costmap.origin_x_m, costmap.origin_y_m, costmap.resolution_m)
    return _finish(costmap_rgb(costmap), frame, options, COSTMAP_LEGEND, title)
