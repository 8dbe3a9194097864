"""Numba kernels of the costmap (services.planning.costmap). Private: call costmap.build_costmap.

Arrays in, arrays out, never raise. Distances are in cells between cell centres; the transform is exact
(Felzenszwalb and Huttenlocher, "Distance Transforms of Sampled Functions", 2012): the squared distance
to the nearest seed is the lower envelope of parabolas, computed in 1-D along every row, then along every
column of the row result. Squared distances are integers (exact in float64); no seed at all gives inf.
"""

# ruff: noqa: PLR0917  (numba kernels: arrays and scalars in, positionally, as the callers pass them)

from __future__ import annotations

import math

import numpy as np
from numba import njit

CLASS_FREE = 0
CLASS_UNKNOWN = 1
CLASS_LETHAL = 2

UNKNOWN_ALLOW = 0
UNKNOWN_PENALISE = 1
UNKNOWN_FORBID = 2

COST_FREE = 0
COST_MAX_GRADED = 252
COST_INSCRIBED = 253
COST_LETHAL = 254
COST_NO_INFORMATION = 255

_kernel = njit(cache=True, nogil=True)
_COL_BLOCK = 16


@_kernel
def _envelope_1d(f: np.ndarray, n: int, out: np.ndarray, v: np.ndarray, z: np.ndarray) -> None:
    """out[q] = min_p (q - p)^2 + f[p] over the n samples of f; points with f = inf take no part.

    v (n,) int64 and z (n + 1,) float64 are scratch: the parabolas of the envelope and their borders.
    """
    k = -1
    s = 0.0
    for q in range(n):
        fq = f[q]
        if fq == np.inf:
            continue
        if k < 0:
            k = 0
            v[0] = q
            z[0] = -np.inf
            z[1] = np.inf
            continue
        while True:
            p = v[k]
            s = ((fq + q * q) - (f[p] + p * p)) / (2.0 * (q - p))
            if s <= z[k]:
                k -= 1  # z[0] = -inf, so k never drops below 0 here
            else:
                break
        k += 1
        v[k] = q
        z[k] = s
        z[k + 1] = np.inf
    if k < 0:
        for q in range(n):
            out[q] = np.inf
        return
    k = 0
    for q in range(n):
        while z[k + 1] < q:
            k += 1
        p = v[k]
        out[q] = (q - p) * (q - p) + f[p]


@_kernel
def _classify(log_odds: np.ndarray, l_max: float, p_occ: float, p_free: float) -> np.ndarray:
    """(h, w) uint8 CLASS_* of (h, w) float log-odds: p = 1 / (1 + exp(-l)) of l clamped to +-l_max,
    lethal where p >= p_occ, free where p <= p_free, unknown otherwise (and for NaN)."""
    h, w = log_odds.shape
    out = np.empty((h, w), dtype=np.uint8)
    for i in range(h):
        for j in range(w):
            lv = min(max(float(log_odds[i, j]), -l_max), l_max)
            p = 1.0 / (1.0 + math.exp(-lv))
            out[i, j] = CLASS_LETHAL if p >= p_occ else (CLASS_FREE if p <= p_free else CLASS_UNKNOWN)
    return out


@_kernel
def _edt_sq(seed: np.ndarray) -> np.ndarray:
    """(h, w) float64 squared distance in cells from each cell centre to the nearest nonzero cell of
    ``seed`` (h, w) uint8; inf everywhere if there is none."""
    h, w = seed.shape
    n = max(h, w)
    f = np.empty(n)
    v = np.empty(n, dtype=np.int64)
    z = np.empty(n + 1)
    d2 = np.empty((h, w))
    for i in range(h):
        for j in range(w):
            f[j] = 0.0 if seed[i, j] != 0 else np.inf
        _envelope_1d(f, w, d2[i], v, z)
    # Columns in blocks of _COL_BLOCK, gathered row by row: whole cache lines, each page once a block.
    blk = np.empty((_COL_BLOCK, h))
    buf = np.empty(h)
    for j0 in range(0, w, _COL_BLOCK):
        nb = min(_COL_BLOCK, w - j0)
        for i in range(h):
            for b in range(nb):
                blk[b, i] = d2[i, j0 + b]
        for b in range(nb):
            _envelope_1d(blk[b], h, buf, v, z)
            blk[b, :] = buf
        for i in range(h):
            for b in range(nb):
                d2[i, j0 + b] = blk[b, i]
    return d2


@_kernel
def _inflate(
    cls: np.ndarray, d2: np.ndarray, res_m: float, radius_m: float, inflation_m: float, scaling_per_m: float,
    unknown_mode: int, unknown_cost: int,
) -> np.ndarray:  # fmt: skip
    """(h, w) uint8 Nav2 costs from cell classes (h, w) uint8 and squared lethal distances d2 (cells^2).

    Lethal 254; a centre within radius_m of a lethal centre 253; out to radius_m + inflation_m
    floor(252 exp(-scaling_per_m (d - radius_m))); 0 beyond. Unknown cells: as free ("allow"), the
    larger of that and unknown_cost ("penalise"), 255 ("forbid").
    """
    h, w = cls.shape
    out = np.empty((h, w), dtype=np.uint8)
    res2 = res_m * res_m
    r2 = radius_m * radius_m
    reach = radius_m + inflation_m
    reach2 = reach * reach
    for i in range(h):
        for j in range(w):
            c = cls[i, j]
            if c == CLASS_LETHAL:
                out[i, j] = COST_LETHAL
                continue
            if c == CLASS_UNKNOWN and unknown_mode == UNKNOWN_FORBID:
                out[i, j] = COST_NO_INFORMATION
                continue
            dd = d2[i, j] * res2
            if dd <= r2:
                v = COST_INSCRIBED
            elif dd <= reach2:
                v = int(COST_MAX_GRADED * math.exp(-scaling_per_m * (math.sqrt(d2[i, j]) * res_m - radius_m)))
            else:
                v = COST_FREE
            if c == CLASS_UNKNOWN and unknown_mode == UNKNOWN_PENALISE:
                v = max(v, unknown_cost)
            out[i, j] = v
    return out
