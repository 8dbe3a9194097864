"""Numba kernel of the state classifier's free depths (docs/algorithms.md §9.2). Private: call topology.py.

Arrays in, arrays out; never raises. The region is ``(ny, nx)`` log-odds indexed ``[iy, ix]``, row 0 at the
lowest y, cell (ix, iy) covering ``[ox + ix res, ox + (ix + 1) res)`` in x (likewise in y).
"""

# ruff: noqa: PLR0917  (numba kernels: arrays and scalars in, positionally, as the callers pass them)

from __future__ import annotations

import math

import numpy as np
from numba import njit

_kernel = njit(cache=True, nogil=True)


@_kernel
def _ray_depth(lo: np.ndarray, u: float, v: float, c: float, s: float, thr: float, cap: float) -> float:
    """Ray parameter (cells) where the ray from (u, v) (cell units) enters the first cell with l > thr, or cap.

    Amanatides-Woo traversal of the cells the ray crosses; cells outside the region count as free.
    """
    ny, nx = lo.shape
    # Clip the ray to the region box [0, nx] x [0, ny]; start where it enters.
    t0, t1 = 0.0, cap
    for origin, direction, size in ((u, c, nx), (v, s, ny)):
        if direction == 0.0:
            if origin < 0.0 or origin >= size:
                return cap
        else:
            ta = (0.0 - origin) / direction
            tb = (size - origin) / direction
            t0 = max(t0, min(ta, tb))
            t1 = min(t1, max(ta, tb))
    if t0 > t1:
        return cap
    t = t0
    ix = min(nx - 1, max(0, math.floor(u + t * c)))
    iy = min(ny - 1, max(0, math.floor(v + t * s)))
    step_x = 1 if c > 0.0 else -1
    step_y = 1 if s > 0.0 else -1
    t_max_x = ((ix + (1 if c > 0.0 else 0)) - u) / c if c != 0.0 else math.inf
    t_max_y = ((iy + (1 if s > 0.0 else 0)) - v) / s if s != 0.0 else math.inf
    t_dx = 1.0 / abs(c) if c != 0.0 else math.inf
    t_dy = 1.0 / abs(s) if s != 0.0 else math.inf
    while 0 <= ix < nx and 0 <= iy < ny and t <= cap:
        if lo[iy, ix] > thr:
            return min(t, cap)
        if t_max_x < t_max_y:
            t = t_max_x
            t_max_x += t_dx
            ix += step_x
        else:
            t = t_max_y
            t_max_y += t_dy
            iy += step_y
    return cap


@_kernel
def _free_depths(
    lo: np.ndarray, ox: float, oy: float, res: float, x: float, y: float, angles: np.ndarray, thr: float,
    cap_m: float,
) -> np.ndarray:
    """Distance (m) from (x, y) along each of ``angles`` ``(k,)`` to the first cell with l > thr, capped."""
    out = np.empty(angles.shape[0], dtype=np.float64)
    u = (x - ox) / res
    v = (y - oy) / res
    for i in range(angles.shape[0]):
        out[i] = _ray_depth(lo, u, v, math.cos(angles[i]), math.sin(angles[i]), thr, cap_m / res) * res
    return out
