"""Pictures a person can read: the map PNGs (grid, lines, costmap, dynamic layer) scaled up by an integer factor,
with optional title (map id, version, time), axes in metres with the origin marked, a metric scale bar and a
legend of the palette, on margins around the map; only the origin's axes (dotted) are drawn across it.

Pure array code: (h, w) uint8 grey or (h, w, 3) uint8 RGB map pixels in (row 0 = highest y, as every map
image), a larger (H, W, 3) uint8 picture out; text in the bitmap font of services/api/font5x7.py.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.api.font5x7 import GLYPH_H, text_mask, text_width_px
from services.runtime.errors import BadRequestError

RGB = tuple[int, int, int]
LegendEntry = tuple[RGB, str]

MAX_SCALE = 16
# Largest picture served (pixels, margins included): 48 M RGB pixels are 144 MB before compression.
MAX_PICTURE_PIXELS = 48_000_000
INK: RGB = (20, 20, 20)
PAPER: RGB = (255, 255, 255)
ORIGIN_RGB: RGB = (30, 90, 220)
# The grey of never-observed cells in every picture (ROS map images write unknown as 205).
NEUTRAL_RGB: RGB = (205, 205, 205)


@dataclass(frozen=True)
class PictureOptions:
    """What a map picture carries besides the map: ``scale`` pixels per cell (1-16) and four decorations."""

    scale: int = 1
    legend: bool = False
    scalebar: bool = False
    axes: bool = False
    title: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.scale, bool) or not isinstance(self.scale, int) or not 1 <= self.scale <= MAX_SCALE:
            msg = f"scale must be an integer within [1, {MAX_SCALE}], got {self.scale!r}"
            raise BadRequestError(msg)

    @property
    def plain(self) -> bool:
        """No scaling and no decoration: the map's pixels as they are."""
        return self.scale == 1 and not self.decorated

    @property
    def decorated(self) -> bool:
        return self.legend or self.scalebar or self.axes or self.title

    def key(self) -> str:
        """A short, stable name of the options (cache keys, ETags)."""
        flags = "".join(c for c, on in zip("lbat", (self.legend, self.scalebar, self.axes, self.title), strict=True)
                        if on)
        return f"x{self.scale}{flags}"


@dataclass(frozen=True)
class MapFrame:
    """Where the map image lies: the lower-left corner of its cell [0, 0] and the cell size, in map metres."""

    origin_x_m: float
    origin_y_m: float
    resolution_m: float


def check_size(shape_cells: tuple[int, ...], options: PictureOptions) -> None:
    """Refuse (BadRequestError) a picture of a (height, width) cell region of more than MAX_PICTURE_PIXELS map
    pixels at this scale."""
    height_cells, width_cells = shape_cells[0], shape_cells[1]
    pixels = height_cells * width_cells * options.scale * options.scale
    if pixels > MAX_PICTURE_PIXELS:
        msg = (f"a {width_cells} x {height_cells} cell region at scale={options.scale} would be {pixels:,} pixels "
               f"(limit {MAX_PICTURE_PIXELS:,}): use a smaller scale or a bbox")
        raise BadRequestError(msg)


def to_rgb(image: np.ndarray) -> np.ndarray:
    """(h, w, 3) uint8 of a grey (h, w) or RGB (h, w, 3) uint8 image."""
    return image if image.ndim == 3 else np.repeat(image[:, :, None], 3, axis=2)


def upscale(image: np.ndarray, scale: int) -> np.ndarray:
    """Each pixel as a scale x scale block (nearest neighbour: cells stay crisp)."""
    if scale == 1:
        return image
    return np.ascontiguousarray(np.repeat(np.repeat(image, scale, axis=0), scale, axis=1))


def draw_segments(  # noqa: PLR0917 (the picture, what to draw, where, how)
    image: np.ndarray, segments_m: Sequence[tuple[float, float, float, float]], frame: MapFrame, scale: int,
    rgb: RGB, width_px: int,
) -> None:
    """Draw segments (x1_m, y1_m, x2_m, y2_m) into an (h, w, 3) map image at ``scale`` pixels per cell, in
    place, ``width_px`` pixels wide (square pen), clipped to the image."""
    h, w = image.shape[:2]
    px_per_m = scale / frame.resolution_m
    half = width_px // 2
    offsets = range(-half, width_px - half)
    for x1, y1, x2, y2 in segments_m:
        n = max(2, math.ceil(2.0 * math.hypot(x2 - x1, y2 - y1) * px_per_m) + 1)
        cols = np.floor((np.linspace(x1, x2, n) - frame.origin_x_m) * px_per_m).astype(np.int64)
        rows = h - 1 - np.floor((np.linspace(y1, y2, n) - frame.origin_y_m) * px_per_m).astype(np.int64)
        for dr in offsets:
            for dc in offsets:
                r, c = rows + dr, cols + dc
                keep = (c >= 0) & (c < w) & (r >= 0) & (r < h)
                image[r[keep], c[keep]] = rgb


def line_width_px(scale: int) -> int:
    """Pen width of drawn lines: 3 pixels at scale 1, growing with the scale (visible at any zoom)."""
    return max(3, 2 * scale + 1)


def nice_step(target: float) -> float:
    """The 1, 2 or 5 x 10^k nearest above ``target`` (> 0): steps of axes and lengths of scale bars."""
    exp = math.floor(math.log10(target))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * 10.0**exp >= target:
            return m * 10.0**exp
    return 10.0 ** (exp + 1)  # not reached


def _label(value: float) -> str:
    text = f"{value:.2f}".rstrip("0").rstrip(".")
    return "0" if text in {"-0", ""} else text


def _put_text(canvas: np.ndarray, text: str, top: int, left: int, size: int) -> None:
    mask = upscale(text_mask(text), size)
    h, w = mask.shape
    region = canvas[top : top + h, left : left + w]
    region[mask[: region.shape[0], : region.shape[1]]] = INK


class _Layout:
    """Margins around the map in the final picture, from what it carries."""

    def __init__(  # noqa: PLR0917 (one picture's parts)
        self, map_h: int, map_w: int, options: PictureOptions, ticks_y: list[str], legend: Sequence[LegendEntry],
        title: str,
    ) -> None:
        self.size = 2 if map_w >= 400 else 1  # font pixels per bitmap pixel
        self.pad = 4 * self.size
        self.text_h = GLYPH_H * self.size
        self.tick = 4 * self.size
        self.top = self.text_h + 2 * self.pad if options.title else self.pad
        self.left = (max((text_width_px(t, self.size) for t in ticks_y), default=0) + self.tick + 2 * self.pad
                     if options.axes else self.pad)
        self.axes_h = self.tick + self.text_h + 2 * self.pad if options.axes else 0
        self.bar_h = 3 * self.size + self.text_h + 3 * self.pad if options.scalebar else 0
        self.swatch = 10 * self.size
        row_h = self.swatch + self.pad
        self.legend_w = (self.swatch + 3 * self.pad + max((text_width_px(t, self.size) for _, t in legend), default=0)
                         if options.legend and legend else 0)
        legend_h = len(legend) * row_h + self.pad if self.legend_w else 0
        self.bottom = max(self.axes_h + self.bar_h, self.pad)
        self.height = self.top + max(map_h, legend_h) + self.bottom
        self.width = max(self.left + map_w + self.legend_w + self.pad,
                         text_width_px(title, self.size) + 2 * self.pad if options.title else 0)


def _ticks(lo_m: float, hi_m: float, px_per_m: float, min_gap_px: float) -> list[float]:
    step = nice_step(max(min_gap_px / px_per_m, 1e-6))
    first = math.ceil(lo_m / step)
    return [k * step for k in range(first, math.floor(hi_m / step) + 1)][:200]


def decorate(
    image: np.ndarray, frame: MapFrame, options: PictureOptions, legend: Sequence[LegendEntry] = (),
    title: str = "",
) -> np.ndarray:
    """The map image (already at ``options.scale`` pixels per cell) on a white sheet with the decorations
    ``options`` asks for; the image as it is when it asks for none."""
    if not options.decorated:
        return image
    rgb = to_rgb(image)
    map_h, map_w = rgb.shape[:2]
    px_per_m = options.scale / frame.resolution_m
    x0, y0 = frame.origin_x_m, frame.origin_y_m
    x1, y1 = x0 + map_w / px_per_m, y0 + map_h / px_per_m
    xt = _ticks(x0, x1, px_per_m, 80.0) if options.axes else []
    yt = _ticks(y0, y1, px_per_m, 50.0) if options.axes else []
    lay = _Layout(map_h, map_w, options, [_label(v) for v in yt], legend, title)
    canvas = np.empty((lay.height, lay.width, 3), dtype=np.uint8)
    canvas[:] = PAPER
    top, left, s = lay.top, lay.left, lay.size
    canvas[top : top + map_h, left : left + map_w] = rgb
    if options.title:
        _put_text(canvas, title, lay.pad, lay.pad, s)
    if options.axes:
        # A frame round the map, ticks with labels in metres, and the map frame's axes through the origin.
        canvas[top - 1, left - 1 : left + map_w + 1] = INK
        canvas[top + map_h, left - 1 : left + map_w + 1] = INK
        canvas[top - 1 : top + map_h + 1, left - 1] = INK
        canvas[top - 1 : top + map_h + 1, left + map_w] = INK
        for v in xt:
            c = left + round((v - x0) * px_per_m)
            canvas[top + map_h : top + map_h + lay.tick, c] = INK
            label = _label(v)
            _put_text(canvas, label, top + map_h + lay.tick + lay.pad // 2,
                      max(0, c - text_width_px(label, s) // 2), s)
        for v in yt:
            r = top + map_h - 1 - round((v - y0) * px_per_m)
            canvas[r, left - lay.tick : left] = INK
            label = _label(v)
            _put_text(canvas, label, max(0, r - lay.text_h // 2), left - lay.tick - lay.pad // 2
                      - text_width_px(label, s), s)
        _put_text(canvas, "m", top + map_h + lay.tick + lay.pad // 2, lay.pad, s)
        if x0 <= 0.0 < x1:
            c = left + math.floor(-x0 * px_per_m)
            canvas[top : top + map_h : 2, c] = ORIGIN_RGB  # dotted: the map shows through
        if y0 <= 0.0 < y1:
            r = top + map_h - 1 - math.floor(-y0 * px_per_m)
            canvas[r, left : left + map_w : 2] = ORIGIN_RGB
    if options.scalebar:
        length_m = nice_step(max(map_w / px_per_m / 5.0, 1e-6))
        bar_px = max(1, round(length_m * px_per_m))
        bar_top = top + map_h + lay.axes_h + lay.pad
        thick = 3 * s
        canvas[bar_top : bar_top + thick, left : left + bar_px] = INK
        canvas[bar_top + 1 : bar_top + thick - 1, left + bar_px // 2 : left + bar_px - 1] = PAPER
        _put_text(canvas, f"{_label(length_m)} m", bar_top + thick + lay.pad, left, s)
    if lay.legend_w:
        lx = left + map_w + 2 * lay.pad
        for k, (colour, text) in enumerate(legend):
            ty = top + lay.pad + k * (lay.swatch + lay.pad)
            canvas[ty : ty + lay.swatch, lx : lx + lay.swatch] = INK
            canvas[ty + 1 : ty + lay.swatch - 1, lx + 1 : lx + lay.swatch - 1] = colour
            _put_text(canvas, text, ty + (lay.swatch - lay.text_h) // 2, lx + lay.swatch + lay.pad, s)
    return canvas
