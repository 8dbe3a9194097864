"""The grid cells a straight segment passes through (Amanatides & Woo 1987), and the first surface a ray
meets; jitted.

Used by the real-like scoring (clients/sim/scoring.py: which cells an ideal sensor could have seen) and
the naive baseline map (clients/sim/naive.py: the cells along a beam's axis). Coordinates are in cell
units: ``u = (x - origin_x) / s`` (column), ``v = (y - origin_y) / s`` (row), so cell ``(row, col) =
(floor(v), floor(u))`` covers ``[col, col + 1) x [row, row + 1)`` as in schemas/grid.py.
``tests/unit/test_real_like_scoring.py`` checks the walk against a slow twin (every cell whose box the
segment meets in more than a point, by clipping) and ``first_surface`` against the sonar simulator's rays.
"""

from __future__ import annotations

import math

import numba
import numpy as np


def max_cells(length_cells: float) -> int:
    """Buffer size that holds the cells of any segment of ``length_cells``: at most one step per unit
    crossed in each axis, plus the first cell."""
    return 2 * math.ceil(length_cells) + 3


@numba.njit(cache=True, nogil=True)
def segment_cells(u0: float, v0: float, u1: float, v1: float, out: np.ndarray) -> int:
    """Cells ``(row, col)`` from (u0, v0) to (u1, v1), in order from the first: written to ``out``
    ``(k, 2) int64`` (k >= max_cells(length)); returns how many.

    The walk takes exactly |drow| row steps and |dcol| column steps, whichever boundary comes first along
    the segment, so it always ends in the end point's cell (no round-off drift). A segment through a cell
    corner steps the column first (one of the two diagonal neighbours, either is right).
    """
    r, c = math.floor(v0), math.floor(u0)
    r_end, c_end = math.floor(v1), math.floor(u1)
    du, dv = u1 - u0, v1 - v0
    step_r = 1 if dv > 0.0 else -1
    step_c = 1 if du > 0.0 else -1
    n_r, n_c = abs(r_end - r), abs(c_end - c)
    # Parametric t in [0, 1] of the next row / column boundary, and between boundaries.
    if n_c > 0:
        t_max_c = ((c + (1 if step_c > 0 else 0)) - u0) / du
        t_delta_c = abs(1.0 / du)
    else:
        t_max_c = t_delta_c = np.inf
    if n_r > 0:
        t_max_r = ((r + (1 if step_r > 0 else 0)) - v0) / dv
        t_delta_r = abs(1.0 / dv)
    else:
        t_max_r = t_delta_r = np.inf
    k = 0
    out[k, 0], out[k, 1] = r, c
    while n_r > 0 or n_c > 0:
        if n_c == 0 or (n_r > 0 and t_max_r < t_max_c):
            r += step_r
            t_max_r += t_delta_r
            n_r -= 1
        else:
            c += step_c
            t_max_c += t_delta_c
            n_c -= 1
        k += 1
        out[k, 0], out[k, 1] = r, c
    return k + 1


@numba.njit(cache=True, nogil=True)
def first_surface(ox: float, oy: float, dx: float, dy: float, seg: np.ndarray) -> float:
    """Distance along the unit ray from (ox, oy) in direction (dx, dy) to the first of the segments
    ``(n, 4)`` [x1, y1, x2, y2] it meets, inf if none; a surface at distance <= 1e-9 (the ray's own start
    point on it) is not met. The sonar simulator has its own loop with the angle of incidence; this one is
    the scoring's, so that the two can change apart."""
    best = np.inf
    for k in range(seg.shape[0]):
        ax, ay = seg[k, 0], seg[k, 1]
        ex, ey = seg[k, 2] - ax, seg[k, 3] - ay
        denom = dx * ey - dy * ex
        if denom == 0.0:
            continue
        wx, wy = ax - ox, ay - oy
        t = (wx * ey - wy * ex) / denom
        if t <= 1e-9 or t >= best:
            continue
        s = (wx * dy - wy * dx) / denom
        if 0.0 <= s <= 1.0:
            best = t
    return best
