"""Numba kernels of the HIMM histogram grid and the VFH polar histogram (docs/algorithms.md §6). Private: call vfh.py.

Arrays in, arrays out; the kernels never raise. A certainty grid is ``(ny, nx) uint8`` indexed ``[iy, ix]``,
row 0 at the lowest y; cell (ix, iy) covers ``[ox + ix res, ox + (ix + 1) res)`` in x (likewise in y).
Cells outside the grid are skipped, never addressed.
"""

# ruff: noqa: PLR0917  (numba kernels: arrays and scalars in, positionally, as the callers pass them)

from __future__ import annotations

import math

import numpy as np
from numba import njit

_kernel = njit(cache=True, nogil=True)
_TWO_PI = 2.0 * math.pi


@_kernel
def _grow_cell(grid: np.ndarray, ix: int, iy: int, increment: int, cv_max: int, growth: bool) -> None:
    """I+ then the growth-rate operator: C <- min(cv_max, floor(C' + 0.5 sum of the 8 neighbours)), C' = C + I+."""
    ny, nx = grid.shape
    c = min(cv_max, int(grid[iy, ix]) + increment)
    if growth:
        s = 0
        for q in range(-1, 2):
            for p in range(-1, 2):
                jx, jy = ix + p, iy + q
                if (p != 0 or q != 0) and 0 <= jx < nx and 0 <= jy < ny:
                    s += int(grid[jy, jx])
        # All values are integers, so floor(c + 0.5 s) = c + s // 2.
        c = min(cv_max, c + s // 2)
    grid[iy, ix] = c


@_kernel
def _clear_line(grid: np.ndarray, x0: int, y0: int, x1: int, y1: int, decrement: int) -> None:
    """Bresenham line from cell (x0, y0) to (x1, y1), the end cell excluded: C <- max(0, C - I-)."""
    ny, nx = grid.shape
    dx = abs(x1 - x0)
    dy = -abs(y1 - y0)
    sx = 1 if x0 < x1 else -1
    sy = 1 if y0 < y1 else -1
    err = dx + dy
    x, y = x0, y0
    while x != x1 or y != y1:
        if 0 <= x < nx and 0 <= y < ny:
            grid[y, x] = max(0, int(grid[y, x]) - decrement)
        e2 = 2 * err
        if e2 >= dy:
            err += dy
            x += sx
        if e2 <= dx:
            err += dx
            y += sy


@_kernel
def _himm_update(
    grid: np.ndarray, ox: float, oy: float, res: float, poses: np.ndarray, ranges: np.ndarray,
    max_ranges: np.ndarray, increment: int, decrement: int, cv_max: int, growth: bool, no_echo_clears: bool,
) -> int:
    """Apply the readings in order (docs/algorithms.md §6.1); returns how many changed the grid.

    A reading is an echo if ``0 <= r < max_range``; otherwise (NaN, inf, at or past max range) it is a no-echo,
    which clears its axis up to max range when ``no_echo_clears`` and is skipped otherwise. Readings with a
    non-finite pose or max range are skipped. The sensor's own cell is on the line and is decremented too.
    """
    applied = 0
    limit = 1e9  # cells; keeps int conversion defined for absurd inputs
    for i in range(poses.shape[0]):
        xs, ys, th = poses[i, 0], poses[i, 1], poses[i, 2]
        rmax = max_ranges[i]
        if not (math.isfinite(xs) and math.isfinite(ys) and math.isfinite(th) and math.isfinite(rmax)):
            continue
        r = ranges[i]
        echo = r >= 0.0 and r < rmax  # False for NaN
        if not echo:
            if not no_echo_clears or rmax <= 0.0:
                continue
            r = rmax
        ex = (xs + r * math.cos(th) - ox) / res
        ey = (ys + r * math.sin(th) - oy) / res
        sx = (xs - ox) / res
        sy = (ys - oy) / res
        if max(abs(ex), abs(ey), abs(sx), abs(sy)) > limit:
            continue
        cx, cy = math.floor(ex), math.floor(ey)
        ny, nx = grid.shape
        if echo and 0 <= cx < nx and 0 <= cy < ny:
            _grow_cell(grid, cx, cy, increment, cv_max, growth)
        _clear_line(grid, math.floor(sx), math.floor(sy), cx, cy, decrement)
        applied += 1
    return applied


@_kernel
def _polar_histogram(
    grid: np.ndarray, ox: float, oy: float, res: float, x: float, y: float, half_cells: int, a: float, b: float,
    n_sectors: int, max_d_cells: float,
) -> np.ndarray:
    """Raw polar histogram ``(n_sectors,) float64``: h_k = sum of max(0, c^2 (a - b d)) over the active window.

    The window is the (2 half + 1)^2 cells centred on the robot's cell; d is the distance in cells from the
    robot's position (not its cell centre) to the cell centre; sector k = floor(beta / alpha), beta in [0, 2 pi).
    Cells with d > max_d_cells are left out (pass inf to keep the whole window).
    """
    out = np.zeros(n_sectors, dtype=np.float64)
    ny, nx = grid.shape
    cx = math.floor((x - ox) / res)
    cy = math.floor((y - oy) / res)
    alpha = _TWO_PI / n_sectors
    for iy in range(max(0, cy - half_cells), min(ny, cy + half_cells + 1)):
        dy = (oy + (iy + 0.5) * res - y) / res
        for ix in range(max(0, cx - half_cells), min(nx, cx + half_cells + 1)):
            c = float(grid[iy, ix])
            if c == 0.0:
                continue
            dx = (ox + (ix + 0.5) * res - x) / res
            d = math.sqrt(dx * dx + dy * dy)
            m = c * c * (a - b * d)
            if m <= 0.0 or d > max_d_cells:
                continue
            beta = math.atan2(dy, dx)
            if beta < 0.0:
                beta += _TWO_PI
            k = int(beta / alpha)
            if k >= n_sectors:  # beta rounded up to 2 pi
                k -= n_sectors
            out[k] += m
    return out


@_kernel
def _smooth_circular(h: np.ndarray, l_half: int) -> np.ndarray:
    """h'_k = sum_{q=-(l-1)}^{l-1} (l - |q|) h_{k+q} / (2 l - 1), indices modulo n (docs/algorithms.md §6.2)."""
    n = h.shape[0]
    out = np.zeros(n, dtype=np.float64)
    for k in range(n):
        s = 0.0
        for q in range(-l_half + 1, l_half):
            s += (l_half - abs(q)) * h[(k + q) % n]
        out[k] = s / (2 * l_half - 1)
    return out


@_kernel
def _cells_within(
    nx: int, ny: int, ox: float, oy: float, res: float, x: float, y: float, reach_m: float,
) -> tuple[int, int, int, int]:  # fmt: skip
    """(ix0, ix1, iy0, iy1), inclusive and clipped to an (ny, nx) grid: the cells within reach_m of (x, y)."""
    ix0 = max(0, math.floor((x - reach_m - ox) / res))
    ix1 = min(nx - 1, math.floor((x + reach_m - ox) / res))
    iy0 = max(0, math.floor((y - reach_m - oy) / res))
    iy1 = min(ny - 1, math.floor((y + reach_m - oy) / res))
    return ix0, ix1, iy0, iy1


@_kernel
def _blocked_ahead(
    grid: np.ndarray, ox: float, oy: float, res: float, x: float, y: float, yaw: float, length_m: float,
    half_width_m: float, cv_min: int,
) -> bool:
    """True if a cell with C >= cv_min has its centre in the box 0 < along <= length, |across| <= half width."""
    ny, nx = grid.shape
    reach = math.hypot(length_m, half_width_m)
    c, s = math.cos(yaw), math.sin(yaw)
    ix0, ix1, iy0, iy1 = _cells_within(nx, ny, ox, oy, res, x, y, reach)
    for iy in range(iy0, iy1 + 1):
        dy = oy + (iy + 0.5) * res - y
        for ix in range(ix0, ix1 + 1):
            if grid[iy, ix] < cv_min:
                continue
            dx = ox + (ix + 0.5) * res - x
            along = dx * c + dy * s
            across = -dx * s + dy * c
            if 0.0 < along <= length_m and abs(across) <= half_width_m:
                return True
    return False


@_kernel
def _near_mask(
    grid: np.ndarray, ox: float, oy: float, res: float, x: float, y: float, reach_m: float, radius_m: float,
    cv_min: int, n_sectors: int,
) -> np.ndarray:
    """``(n_sectors,) bool``: sectors a robot of ``radius_m`` cannot head into because of a near cell.

    Every cell with C >= cv_min whose centre is within ``reach_m`` masks the sectors whose centre lies within
    gamma + alpha / 2 of its bearing beta, gamma = asin(min(1, (radius + res / 2) / d)): a cell the robot
    overlaps closes the half-plane toward it and leaves the way out; d = 0 closes every sector.
    """
    out = np.zeros(n_sectors, dtype=np.bool_)
    ny, nx = grid.shape
    alpha = _TWO_PI / n_sectors
    ix0, ix1, iy0, iy1 = _cells_within(nx, ny, ox, oy, res, x, y, reach_m)
    for iy in range(iy0, iy1 + 1):
        dy = oy + (iy + 0.5) * res - y
        for ix in range(ix0, ix1 + 1):
            if grid[iy, ix] < cv_min:
                continue
            dx = ox + (ix + 0.5) * res - x
            d = math.sqrt(dx * dx + dy * dy)
            if d > reach_m:
                continue
            gamma = math.pi if d == 0.0 else math.asin(min(1.0, (radius_m + 0.5 * res) / d))
            beta = math.atan2(dy, dx)
            for k in range(n_sectors):
                diff = ((k + 0.5) * alpha - beta) % _TWO_PI
                diff = min(diff, _TWO_PI - diff)
                if diff <= gamma + 0.5 * alpha:
                    out[k] = True
    return out
