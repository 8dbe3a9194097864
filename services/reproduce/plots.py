"""Dependency-free PNG figures: numpy rasterisation, a 5 x 7 pixel font and an RGB PNG encoder (runtime/png.py).

- ``plot_wm_vs_distance``: weighted match against distance travelled, one colour per case (like
  [S1] Fig. 7): the median over seeds as a thick line, each seed as a thin pale line, the blank-map
  level dashed, and the paper's final values as open squares at the end of the route.
- ``plot_maps``: the ideal map and the final maps side by side (like [S1] Fig. 6), shade
  255 (1 - p), with the true path (red) and the path the map used (blue).

Images are (h, w, 3) uint8 arrays with row 0 at the top; ``encode_png_rgb`` writes 8-bit RGB PNGs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from services.runtime import png

Colour = tuple[int, int, int]

WHITE: Colour = (255, 255, 255)
BLACK: Colour = (0, 0, 0)
GRID_GREY: Colour = (225, 225, 225)
AXIS_GREY: Colour = (90, 90, 90)
BLANK_GREY: Colour = (150, 150, 150)
EXCLUDED_GREY: Colour = (175, 175, 190)
TRUE_PATH: Colour = (220, 30, 30)
MAP_PATH: Colour = (30, 90, 230)
CASE_COLOURS: dict[int, Colour] = {
    1: (0, 0, 0),  # no error: black
    2: (214, 39, 40),  # dead reckoning as exact: red
    3: (31, 119, 180),  # new model: blue
    4: (44, 160, 44),  # widened old model: green
}
CASE_NAMES: dict[int, str] = {
    1: "CASE 1: NO ERROR",
    2: "CASE 2: DEAD RECKONING",
    3: "CASE 3: NEW MODEL",
    4: "CASE 4: WIDENED OLD MODEL",
}

def encode_png_rgb(image: np.ndarray) -> bytes:
    """8-bit RGB PNG of ``image`` (h, w, 3) uint8, row 0 at the top (services/runtime/png.py, zlib level 6:
    figures are written once, so the smaller file wins)."""
    return png.encode_png_rgb(image, level=6)


# -- 5 x 7 font ----------------------------------------------------------------------------------------
_FONT_ROWS: dict[str, str] = {
    "0": ".###. #...# #..## #.#.# ##..# #...# .###.",
    "1": "..#.. .##.. ..#.. ..#.. ..#.. ..#.. .###.",
    "2": ".###. #...# ....# ...#. ..#.. .#... #####",
    "3": "##### ...#. ..#.. ...#. ....# #...# .###.",
    "4": "...#. ..##. .#.#. #..#. ##### ...#. ...#.",
    "5": "##### #.... ####. ....# ....# #...# .###.",
    "6": "..##. .#... #.... ####. #...# #...# .###.",
    "7": "##### ....# ...#. ..#.. .#... .#... .#...",
    "8": ".###. #...# #...# .###. #...# #...# .###.",
    "9": ".###. #...# #...# .#### ....# ...#. .##..",
    "A": ".###. #...# #...# ##### #...# #...# #...#",
    "B": "####. #...# #...# ####. #...# #...# ####.",
    "C": ".###. #...# #.... #.... #.... #...# .###.",
    "D": "###.. #..#. #...# #...# #...# #..#. ###..",
    "E": "##### #.... #.... ####. #.... #.... #####",
    "F": "##### #.... #.... ####. #.... #.... #....",
    "G": ".###. #...# #.... #.### #...# #...# .####",
    "H": "#...# #...# #...# ##### #...# #...# #...#",
    "I": ".###. ..#.. ..#.. ..#.. ..#.. ..#.. .###.",
    "J": "..### ...#. ...#. ...#. ...#. #..#. .##..",
    "K": "#...# #..#. #.#.. ##... #.#.. #..#. #...#",
    "L": "#.... #.... #.... #.... #.... #.... #####",
    "M": "#...# ##.## #.#.# #.#.# #...# #...# #...#",
    "N": "#...# #...# ##..# #.#.# #..## #...# #...#",
    "O": ".###. #...# #...# #...# #...# #...# .###.",
    "P": "####. #...# #...# ####. #.... #.... #....",
    "Q": ".###. #...# #...# #...# #.#.# #..#. .##.#",
    "R": "####. #...# #...# ####. #.#.. #..#. #...#",
    "S": ".#### #.... #.... .###. ....# ....# ####.",
    "T": "##### ..#.. ..#.. ..#.. ..#.. ..#.. ..#..",
    "U": "#...# #...# #...# #...# #...# #...# .###.",
    "V": "#...# #...# #...# #...# #...# .#.#. ..#..",
    "W": "#...# #...# #...# #.#.# #.#.# #.#.# .#.#.",
    "X": "#...# #...# .#.#. ..#.. .#.#. #...# #...#",
    "Y": "#...# #...# .#.#. ..#.. ..#.. ..#.. ..#..",
    "Z": "##### ....# ...#. ..#.. .#... #.... #####",
    "-": "..... ..... ..... .###. ..... ..... .....",
    "+": "..... ..#.. ..#.. ##### ..#.. ..#.. .....",
    ".": "..... ..... ..... ..... ..... .##.. .##..",
    ",": "..... ..... ..... ..... .##.. ..#.. .#...",
    ":": "..... .##.. .##.. ..... .##.. .##.. .....",
    "=": "..... ..... ##### ..... ##### ..... .....",
    "(": "...#. ..#.. .#... .#... .#... ..#.. ...#.",
    ")": ".#... ..#.. ...#. ...#. ...#. ..#.. .#...",
    "/": "..... ....# ...#. ..#.. .#... #.... .....",
    ">": ".#... ..#.. ...#. ....# ...#. ..#.. .#...",
    "<": "...#. ..#.. .#... #.... .#... ..#.. ...#.",
    "%": "##..# ##.#. ...#. ..#.. .#... .#.## #..##",
    "_": "..... ..... ..... ..... ..... ..... #####",
    " ": "..... ..... ..... ..... ..... ..... .....",
}
GLYPHS: dict[str, np.ndarray] = {
    ch: np.array([[c == "#" for c in row] for row in rows.split()], dtype=bool)
    for ch, rows in _FONT_ROWS.items()
}
_UNKNOWN_GLYPH = np.ones((7, 5), dtype=bool)


def text_width(text: str, scale: int = 1) -> int:
    return max(0, 6 * len(text) - 1) * scale


class Canvas:
    """An RGB image with the few drawing primitives the figures need (clipped to the image)."""

    def __init__(self, width: int, height: int, background: Colour = WHITE) -> None:
        self.img = np.empty((height, width, 3), dtype=np.uint8)
        self.img[:] = background

    @property
    def width(self) -> int:
        return int(self.img.shape[1])

    @property
    def height(self) -> int:
        return int(self.img.shape[0])

    def fill_rect(self, x0: int, y0: int, x1: int, y1: int, colour: Colour) -> None:
        """Fill pixels [x0, x1) x [y0, y1)."""
        xa, xb = max(0, x0), min(self.width, x1)
        ya, yb = max(0, y0), min(self.height, y1)
        if xa < xb and ya < yb:
            self.img[ya:yb, xa:xb] = colour

    def rect(self, x0: int, y0: int, x1: int, y1: int, colour: Colour, *, width: int = 1) -> None:
        """Outline of [x0, x1) x [y0, y1)."""
        self.fill_rect(x0, y0, x1, y0 + width, colour)
        self.fill_rect(x0, y1 - width, x1, y1, colour)
        self.fill_rect(x0, y0, x0 + width, y1, colour)
        self.fill_rect(x1 - width, y0, x1, y1, colour)

    def points(self, xs: np.ndarray, ys: np.ndarray, colour: Colour, width: int = 1) -> None:
        """Square dots of ``width`` pixels centred on the (rounded) points."""
        xi = np.rint(np.asarray(xs, dtype=np.float64)).astype(np.int64)
        yi = np.rint(np.asarray(ys, dtype=np.float64)).astype(np.int64)
        lo = -(width // 2)
        for dx in range(lo, lo + width):
            for dy in range(lo, lo + width):
                x, y = xi + dx, yi + dy
                ok = (x >= 0) & (x < self.width) & (y >= 0) & (y < self.height)
                self.img[y[ok], x[ok]] = colour

    def polyline(
        self, xs: Sequence[float] | np.ndarray, ys: Sequence[float] | np.ndarray, colour: Colour,
        width: int = 1, dash: tuple[int, int] | None = None,
    ) -> None:  # fmt: skip
        """Straight segments through the points (pixel coordinates), sampled at every pixel."""
        x = np.asarray(xs, dtype=np.float64)
        y = np.asarray(ys, dtype=np.float64)
        ok = np.isfinite(x) & np.isfinite(y)
        x, y = x[ok], y[ok]
        if x.size == 0:
            return
        if x.size == 1:
            self.points(x, y, colour, width)
            return
        px: list[np.ndarray] = []
        py: list[np.ndarray] = []
        for k in range(x.size - 1):
            n = max(2, math.ceil(max(abs(x[k + 1] - x[k]), abs(y[k + 1] - y[k]))) + 1)
            t = np.linspace(0.0, 1.0, n)
            px.append(x[k] + t * (x[k + 1] - x[k]))
            py.append(y[k] + t * (y[k + 1] - y[k]))
        ax, ay = np.concatenate(px), np.concatenate(py)
        if dash is not None:
            arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(ax), np.diff(ay)))])
            on = (arc % (dash[0] + dash[1])) < dash[0]
            ax, ay = ax[on], ay[on]
        self.points(ax, ay, colour, width)

    def text(self, x: int, y: int, text: str, colour: Colour = BLACK, scale: int = 1) -> None:
        """``text`` (upper-cased) with its top-left corner at (x, y), 6 ``scale`` pixels per character."""
        for k, ch in enumerate(text.upper()):
            glyph = GLYPHS.get(ch, _UNKNOWN_GLYPH)
            if scale > 1:
                glyph = np.kron(glyph, np.ones((scale, scale), dtype=bool))
            gy, gx = np.nonzero(glyph)
            self.points(x + 6 * scale * k + gx, y + gy, colour)

    def text_right(self, x: int, y: int, text: str, colour: Colour = BLACK, scale: int = 1) -> None:
        self.text(x - text_width(text, scale), y, text, colour, scale)

    def text_centred(self, x: int, y: int, text: str, colour: Colour = BLACK, scale: int = 1) -> None:
        self.text(x - text_width(text, scale) // 2, y, text, colour, scale)

    def png(self) -> bytes:
        return encode_png_rgb(self.img)


def _pale(c: Colour, keep: float = 0.3) -> Colour:
    r, g, b = (round(255 - keep * (255 - v)) for v in c)
    return (r, g, b)


def _nice_step(span: float, target_ticks: int = 7) -> float:
    raw = span / max(1, target_ticks)
    mag = 10.0 ** math.floor(math.log10(raw)) if raw > 0 else 1.0
    for m in (1.0, 2.0, 2.5, 5.0, 10.0):
        if raw <= m * mag:
            return m * mag
    return 10.0 * mag


def _fmt_tick(v: float) -> str:
    return f"{v:.0f}" if abs(v - round(v)) < 1e-9 else f"{v:g}"


def plot_wm_vs_distance(
    curves: Mapping[int, Sequence[tuple[np.ndarray, np.ndarray]]],
    *,
    blank: float | None = None,
    paper: Mapping[int, float] | None = None,
    title: str = "",
    x_max: float = 50.0,
    width: int = 960,
    height: int = 600,
) -> bytes:
    """PNG of WM against distance: ``curves[case]`` is a list of (distance_m, wm) per seed."""
    left, right, top, bottom = 70, 250, 40, 50
    cv = Canvas(width, height)
    x0, x1 = left, width - right
    y0, y1 = top, height - bottom
    all_wm = [float(np.nanmin(w)) for seeds in curves.values() for _, w in seeds if np.isfinite(w).any()]
    extra = [blank] if blank is not None else []
    if paper:
        extra += [paper[c] for c in curves if c in paper]
    lo = min(all_wm + extra + [-50.0])
    step = _nice_step(-lo)
    y_min = step * math.floor(lo / step - 1e-9)
    y_max = 0.0

    def sx(d: np.ndarray | float) -> np.ndarray:
        return x0 + (np.asarray(d, dtype=np.float64) / x_max) * (x1 - x0)

    def sy(v: np.ndarray | float) -> np.ndarray:
        return y0 + (y_max - np.asarray(v, dtype=np.float64)) / (y_max - y_min) * (y1 - y0)

    # Grid, ticks and labels.
    x_step = 10.0
    for k in range(int(x_max / x_step) + 1):
        d = k * x_step
        px = round(float(sx(d)))
        cv.fill_rect(px, y0, px + 1, y1, GRID_GREY)
        cv.fill_rect(px, y1, px + 1, y1 + 5, AXIS_GREY)
        cv.text_centred(px, y1 + 9, _fmt_tick(d), AXIS_GREY)
    n_y = round((y_max - y_min) / step)
    for k in range(n_y + 1):
        v = y_max - k * step
        py = round(float(sy(v)))
        cv.fill_rect(x0, py, x1, py + 1, GRID_GREY)
        cv.fill_rect(x0 - 5, py, x0, py + 1, AXIS_GREY)
        cv.text_right(x0 - 8, py - 3, _fmt_tick(v), AXIS_GREY)
    cv.rect(x0, y0, x1 + 1, y1 + 1, AXIS_GREY)
    cv.text_centred((x0 + x1) // 2, height - 22, "DISTANCE TRAVELLED (M)", BLACK)
    cv.text(8, top - 16, "WEIGHTED MATCH (BITS)", BLACK)
    if title:
        cv.text_centred(width // 2, 10, title, BLACK)

    if blank is not None:
        by = float(sy(blank))
        cv.polyline([x0, x1], [by, by], BLANK_GREY, 2, dash=(8, 6))
    # Per-seed lines first (pale), then the medians on top.
    for c in sorted(curves):
        for dist, wm in curves[c]:
            cv.polyline(sx(dist), sy(wm), _pale(CASE_COLOURS.get(c, BLACK)), 1)
    for c in sorted(curves):
        seeds = curves[c]
        if not seeds:
            continue
        n = min(len(dd) for dd, _ in seeds)
        dist_med = seeds[0][0][:n]
        med = np.nanmedian(np.stack([w[:n] for _, w in seeds]), axis=0)
        cv.polyline(sx(dist_med), sy(med), CASE_COLOURS.get(c, BLACK), 3)
    if paper:
        for c in sorted(curves):
            if c in paper:
                px, py = round(float(sx(48.75))), round(float(sy(paper[c])))
                cv.rect(px - 5, py - 5, px + 6, py + 6, CASE_COLOURS.get(c, BLACK), width=2)

    # Legend.
    lx, ly = x1 + 18, y0 + 4
    for c in sorted(curves):
        cv.fill_rect(lx, ly + 2, lx + 22, ly + 6, CASE_COLOURS.get(c, BLACK))
        cv.text(lx + 30, ly, CASE_NAMES.get(c, f"CASE {c}"), BLACK)
        ly += 18
    cv.polyline([lx, lx + 22], [ly + 3, ly + 3], _pale(BLACK), 1)
    cv.text(lx + 30, ly, "THIN: ONE SEED", BLACK)
    ly += 18
    cv.fill_rect(lx, ly + 2, lx + 22, ly + 5, BLACK)
    cv.text(lx + 30, ly, "THICK: MEDIAN", BLACK)
    ly += 18
    if blank is not None:
        cv.polyline([lx, lx + 22], [ly + 3, ly + 3], BLANK_GREY, 2, dash=(8, 6))
        cv.text(lx + 30, ly, f"BLANK MAP {blank:.1f}", BLACK)
        ly += 18
    if paper:
        cv.rect(lx + 6, ly - 2, lx + 17, ly + 9, AXIS_GREY, width=2)
        cv.text(lx + 30, ly, "PAPER FIG. 6 FINAL", BLACK)
        ly += 18
    return cv.png()


def plot_maps(
    truth: np.ndarray,
    maps: Mapping[int, np.ndarray],
    wms: Mapping[int, float],
    *,
    true_paths: Mapping[int, np.ndarray] | None = None,
    map_paths: Mapping[int, np.ndarray] | None = None,
    resolution_m: float = 0.25,
    cell_px: int = 8,
    title: str = "",
) -> bytes:
    """PNG of the ideal map then ``maps[case]`` (probability grids (rows, cols), row 0 = lowest y).

    Shade 255 (1 - p); in the ideal map occupied is black, free white, excluded blue-grey. Paths
    (n, 3) world poses are drawn in red (true) and blue (used by the map).
    """
    rows, cols = truth.shape
    pw, ph = cols * cell_px, rows * cell_px
    gap, top, label_h, legend_h = 18, 34, 30, 26
    panels = [0, *sorted(maps)]
    width = gap + len(panels) * (pw + gap)
    height = top + label_h + ph + legend_h + 8
    cv = Canvas(width, height)
    if title:
        cv.text_centred(width // 2, 10, title, BLACK)
    scale = cell_px / resolution_m

    for k, c in enumerate(panels):
        px0 = gap + k * (pw + gap)
        py0 = top + label_h
        if c == 0:
            shade = np.where(truth == 1, 0, 255).astype(np.uint8)
            rgb = np.repeat(shade[..., None], 3, axis=2)
            rgb[truth == -1] = EXCLUDED_GREY
            cv.text_centred(px0 + pw // 2, top, "IDEAL MAP", BLACK)
            cv.text_centred(px0 + pw // 2, top + 12, "WM 0", AXIS_GREY)
        else:
            p = np.clip(np.asarray(maps[c], dtype=np.float64), 0.0, 1.0)
            shade = np.rint(255.0 * (1.0 - p)).astype(np.uint8)
            rgb = np.repeat(shade[..., None], 3, axis=2)
            cv.text_centred(px0 + pw // 2, top, f"CASE {c}", CASE_COLOURS.get(c, BLACK))
            cv.text_centred(px0 + pw // 2, top + 12, f"WM {wms.get(c, math.nan):.1f}", AXIS_GREY)
        big = np.repeat(np.repeat(rgb[::-1], cell_px, axis=0), cell_px, axis=1)
        cv.img[py0 : py0 + ph, px0 : px0 + pw] = big
        cv.rect(px0 - 1, py0 - 1, px0 + pw + 1, py0 + ph + 1, AXIS_GREY)
        if c != 0:
            for paths, colour in ((map_paths, MAP_PATH), (true_paths, TRUE_PATH)):
                if paths is not None and c in paths:
                    xy = np.asarray(paths[c])[:, :2]
                    cv.polyline(px0 + xy[:, 0] * scale, py0 + ph - xy[:, 1] * scale, colour, 1)
    ly = top + label_h + ph + 10
    lx = gap
    cv.fill_rect(lx, ly + 2, lx + 22, ly + 5, TRUE_PATH)
    cv.text(lx + 30, ly, "TRUE PATH", BLACK)
    lx += 30 + text_width("TRUE PATH") + 24
    cv.fill_rect(lx, ly + 2, lx + 22, ly + 5, MAP_PATH)
    cv.text(lx + 30, ly, "PATH USED BY THE MAP (DEAD RECKONING)", BLACK)
    lx += 30 + text_width("PATH USED BY THE MAP (DEAD RECKONING)") + 24
    cv.fill_rect(lx, ly, lx + 10, ly + 8, EXCLUDED_GREY)
    cv.text(lx + 18, ly, "INSIDE OBSTACLE (EXCLUDED)", BLACK)
    return cv.png()
