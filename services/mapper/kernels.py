"""Numba kernels of the certainty-grid update (ALGORITHMS.md 2.1-2.6). Private: call services.mapper.update.

Arrays in, arrays out; the kernels never raise (they skip what they cannot address) and write the tile pool
in place. Readings are applied one after the other, in the order given, so the result is deterministic.

Geometry of one reading (both models): cell centres with range r and off-axis angle phi, inside the cone
|phi| <= beta/2 (tested as dot >= r cos(beta/2)) and r >= r_min, r > 0. Each grid row is visited only over the
x-interval that the cone's two edge half-planes and the outer circle leave (computed, not searched), padded
to whole SIMD blocks; the exact per-cell test decides membership. |phi| = 2 atan(|cross| / (r + dot)) with
a rational arctangent (Cephes atan: 1 ulp for arguments <= 0.66, i.e. beams up to 120 deg), so the row
loops make no libm calls and LLVM vectorises them.

Halting model: with d = r - R and W = window_sigmas * sigma_r(R), the footprint is d <= W, the occupied
region |d| <= W, the empty region d < -W. Empty cells precede every occupied cell in range order and have
w = 0, so E = 0 there and lambda = (1 - a) / (1 - b) whatever the map holds (read from the packed table);
the reach probability S at the start of the occupied region is a common factor of num and den of every
occupied cell, and so is the normalisation of w: both cancel. So only the occupied region reads the map;
it is sorted (bucket pass, then a stable insertion sort by (r, |phi|); cells are generated in row-major
(iy, ix) order, which breaks the remaining ties) and run through the S/E/U recursion. This is exact also
where the textbook S/E form underflows to 0/0 on long beams through occupied space.
"""

# ruff: noqa: PLR0917  (numba kernels: arrays and scalars in, positionally, as the callers pass them)

from __future__ import annotations

import math

import numpy as np
from numba import njit

from services.mapper.sensor_model import (
    P_A0,
    P_B,
    P_EPS_R_CELLS,
    P_FREE_RANGE_FRAC,
    P_FREE_WEIGHT,
    P_H_SLOPE,
    P_HEADER,
    P_L_FREE,
    P_L_MAX,
    P_L_OCC,
    P_NO_ECHO_FREE,
    P_Q_MAX,
    P_SIGMA_PHI_FRAC,
    P_SIGMA_R_ABS,
    P_SIGMA_R_REL,
    P_TABLE_INV_H,
    P_TABLE_N,
    P_WINDOW_SIGMAS,
)

MODEL_HALTING = 0
MODEL_SIMPLIFIED = 1

# error_model="numpy": IEEE division (no ZeroDivisionError branch), which also lets LLVM vectorise.
_kernel = njit(cache=True, nogil=True, error_model="numpy")
# Cell loops also contract to FMA: still one deterministic code path (no reassociation).
_vec_kernel = njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
# Row segments are padded to multiples of this many cells so the vector loop has no scalar tail.
_PAD = 8
_SQRT2 = math.sqrt(2.0)
_LN2 = math.log(2.0)
_LOG_STAGES = (
    (16.0, 65536.0, 2.0**-16),
    (8.0, 256.0, 2.0**-8),
    (4.0, 16.0, 0.0625),
    (2.0, 4.0, 0.25),
    (1.0, 2.0, 0.5),
)
_LAM_MIN = 2.0**-30
_LAM_MAX = 2.0**30

# Cephes atan.c, 0 <= t <= 0.66: atan(t) = t + t z P(z) / Q(z), z = t^2.
_AP0, _AP1, _AP2, _AP3, _AP4 = (
    -8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
    -1.228866684490136173410e2, -6.485021904942025371773e1,
)  # fmt: skip
_AQ1, _AQ2, _AQ3, _AQ4, _AQ5 = (
    2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
    4.853903996359136964868e2, 1.945506571482613964425e2,
)  # fmt: skip


@_kernel
def _atan_small(t: float) -> float:
    z = t * t
    p = (((_AP0 * z + _AP1) * z + _AP2) * z + _AP3) * z + _AP4
    q = ((((z + _AQ1) * z + _AQ2) * z + _AQ3) * z + _AQ4) * z + _AQ5
    return t + t * z * p / q


@_kernel
def _exp_neg(y: float) -> float:
    """e^y for -60 <= y <= 0 (clamped below) to 1e-13 relative: Taylor of e^(y/128), squared 7 times."""
    r = max(y, -60.0) * (1.0 / 128.0)
    p = 1.0 / 6227020800.0
    for c in (479001600.0, 39916800.0, 3628800.0, 362880.0, 40320.0, 5040.0, 720.0, 120.0, 24.0, 6.0, 2.0):
        p = p * r + 1.0 / c
    p = (p * r + 1.0) * r + 1.0
    for _ in range(7):
        p = p * p
    return p


@_kernel
def _log_pos(x: float) -> float:
    """ln x for 2^-31 < x < 2^31 to 1e-15: binary range reduction into (1/sqrt2, sqrt2], then atanh series."""
    m = x
    k = 0.0
    for j, sc, _inv in _LOG_STAGES:
        up = m * sc <= _SQRT2
        m = m * sc if up else m
        k = k - j if up else k
    for j, _sc, inv in _LOG_STAGES:
        down = m * inv > 0.5 * _SQRT2
        m = m * inv if down else m
        k = k + j if down else k
    w = (m - 1.0) / (m + 1.0)
    w2 = w * w
    p = 1.0 / 19.0
    for c in (17.0, 15.0, 13.0, 11.0, 9.0, 7.0, 5.0, 3.0, 1.0):
        p = p * w2 + 1.0 / c
    return 2.0 * w * p + k * _LN2


@_kernel
def _sigma_r(range_m: float, res_m: float, params: np.ndarray) -> float:
    e = params[P_SIGMA_R_REL] * range_m + params[P_SIGMA_R_ABS]
    return math.sqrt(e * e + res_m * res_m / 12.0)


@_kernel
def _reading_reach(
    model: int, range_m: float, echo: bool, rmax: float, res_m: float, params: np.ndarray
) -> float:
    """Outer radius of the cells a reading updates; -1 if the reading is skipped."""
    if (not echo) or range_m >= rmax:
        if params[P_NO_ECHO_FREE] != 0.0:
            return float(params[P_FREE_RANGE_FRAC] * rmax)
        return -1.0
    win = params[P_WINDOW_SIGMAS] * _sigma_r(range_m, res_m, params)
    if model == MODEL_SIMPLIFIED:
        win = max(params[P_EPS_R_CELLS] * res_m, win)
    return float(range_m + win)


@_kernel
def _sector_cells(
    sx: float, sy: float, th: float, half: float, reach: float, res_m: float
) -> tuple[int, int, int, int]:
    """Inclusive cell box (ix0, iy0, ix1, iy1) holding every cell centre of the sector (one cell slack)."""
    xmin = xmax = sx
    ymin = ymax = sy
    for k in range(6):
        # The two edge directions, then the four axis directions that lie inside the cone.
        ang = th - half if k == 0 else (th + half if k == 1 else 0.5 * math.pi * (k - 2))
        if k >= 2 and abs(math.atan2(math.sin(ang - th), math.cos(ang - th))) > half:
            continue
        x = sx + reach * math.cos(ang)
        y = sy + reach * math.sin(ang)
        xmin, xmax = min(xmin, x), max(xmax, x)
        ymin, ymax = min(ymin, y), max(ymax, y)
    return (math.floor(xmin / res_m - 0.5) - 1, math.floor(ymin / res_m - 0.5) - 1,
            math.ceil(xmax / res_m - 0.5) + 1, math.ceil(ymax / res_m - 0.5) + 1)  # fmt: skip


@_kernel
def _footprint_bboxes(
    model: int, res_m: float, poses: np.ndarray, ranges: np.ndarray, echo: np.ndarray,
    beam_width_rad: np.ndarray, rmax: np.ndarray, params: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """(n, 5) int64: ix0, iy0, ix1, iy1 of each reading's cells, and 1 if the reading updates anything."""
    n = poses.shape[0]
    out = np.zeros((n, 5), dtype=np.int64)
    for k in range(n):
        reach = _reading_reach(model, ranges[k], echo[k] != 0, rmax[k], res_m, params)
        if reach >= 0.0:
            box = _sector_cells(poses[k, 0], poses[k, 1], poses[k, 2], 0.5 * beam_width_rad[k], reach, res_m)
            out[k, 0], out[k, 1], out[k, 2], out[k, 3] = box
            out[k, 4] = 1
    return out


@_kernel
def _check_readings(
    poses: np.ndarray, ranges: np.ndarray, echo: np.ndarray, beam_width_rad: np.ndarray, rmin: np.ndarray,
    rmax: np.ndarray, max_beam_rad: float, max_reach_m: float, clean_ranges: np.ndarray,
) -> int:  # fmt: skip
    """0 if every reading is valid, else the first failing check: 1 pose not finite, 2 echo range not
    finite or < 0, 3 beam width outside (0, max_beam_rad], 4 not 0 <= r_min < r_max finite, 5 r_max beyond
    max_reach_m. Writes clean_ranges (0 for no-echo readings, whose range is never read)."""
    for k in range(poses.shape[0]):
        if not (math.isfinite(poses[k, 0]) and math.isfinite(poses[k, 1]) and math.isfinite(poses[k, 2])):
            return 1
        r = ranges[k]
        if echo[k] != 0 and not (0.0 <= r < np.inf):
            return 2
        clean_ranges[k] = r if echo[k] != 0 else 0.0
        if not (0.0 < beam_width_rad[k] <= max_beam_rad):
            return 3
        if not (0.0 <= rmin[k] < rmax[k] < np.inf):
            return 4
        if rmax[k] > max_reach_m:
            return 5
    return 0


@_kernel
def _union_box(boxes: np.ndarray, lo: int, hi: int) -> tuple[int, int, int, int, int]:
    """Union (ix0, iy0, ix1, iy1) and count of the live boxes in rows [lo, hi) of ``_footprint_bboxes``."""
    ix0 = iy0 = np.iinfo(np.int64).max
    ix1 = iy1 = np.iinfo(np.int64).min
    n = 0
    for k in range(lo, hi):
        if boxes[k, 4] == 1:
            ix0, iy0 = min(ix0, boxes[k, 0]), min(iy0, boxes[k, 1])
            ix1, iy1 = max(ix1, boxes[k, 2]), max(iy1, boxes[k, 3])
            n += 1
    return ix0, iy0, ix1, iy1, n


@_kernel
def _tiles_needed(
    boxes: np.ndarray, lo: int, hi: int, tc: int, tx0: int, ty0: int, nty: int, ntx: int
) -> np.ndarray:
    """(nty, ntx) uint8: 1 where a live box among rows [lo, hi) meets tile (tx0 + i, ty0 + j)."""
    need = np.zeros((nty, ntx), dtype=np.uint8)
    for k in range(lo, hi):
        if boxes[k, 4] == 1:
            for ty in range(boxes[k, 1] // tc - ty0, boxes[k, 3] // tc - ty0 + 1):
                for tx in range(boxes[k, 0] // tc - tx0, boxes[k, 2] // tc - tx0 + 1):
                    need[ty, tx] = 1
    return need


@_kernel
def _edge(nx: float, ny: float) -> tuple[int, float]:
    """Half-plane nx dx + ny dy >= 0 on a row: +1 -> dx >= k dy, -1 -> dx <= k dy, 0 -> no usable bound."""
    if nx > 1e-9:
        return 1, -ny / nx
    if nx < -1e-9:
        return -1, -ny / nx
    return 0, 0.0


@_kernel
def _row_span(dy: float, rout: float, e1: int, k1: float, e2: int, k2: float) -> tuple[float, float]:
    """dx-interval of a row inside the wedge and the circle of radius rout (lo > hi: empty)."""
    rr = rout * rout - dy * dy
    if rr < 0.0:
        return 1.0, -1.0
    hi = math.sqrt(rr)
    lo = -hi
    if e1 > 0:
        lo = max(lo, k1 * dy)
    elif e1 < 0:
        hi = min(hi, k1 * dy)
    if e2 > 0:
        lo = max(lo, k2 * dy)
    elif e2 < 0:
        hi = min(hi, k2 * dy)
    return lo, hi


@_kernel
def _cols(sx: float, lo: float, hi: float, inv_res: float, wx0: int, wx1: int) -> tuple[int, int]:
    """Window columns whose centres can lie in sx + [lo, hi] (floor/ceil absorb rounding of lo and hi)."""
    return (max(math.floor((sx + lo) * inv_res - 0.5), wx0),
            min(math.ceil((sx + hi) * inv_res - 0.5), wx1))  # fmt: skip


@_kernel
def _padded(a: int, b: int, tc: int) -> tuple[int, int]:
    """Local columns [a, b] of a tile row widened to a multiple of _PAD cells where the row allows."""
    n = (b - a + _PAD) // _PAD * _PAD
    if n >= tc:
        return 0, tc - 1
    if a + n - 1 < tc:
        return a, a + n - 1
    return tc - n, tc - 1


@_vec_kernel
def _seg_classify(
    n: int, u: np.ndarray, rr: np.ndarray, pp: np.ndarray, dx0: float, res_m: float, dy: float, c: float,
    s: float, cosh: float, rin2: float, rlo2: float, rhi2: float, u_scale: float, umax: float,
) -> None:  # fmt: skip
    """Vector part of a halting-model row segment: per cell, u = table coordinate of an empty-region
    cell (r2 < rlo2), -2 for an occupied-region cell (rlo2 <= r2 <= rhi2), -1 outside; rr = r, pp = |phi|."""
    for k in range(n):
        dx = dx0 + k * res_m
        dot = dx * c + dy * s
        crs = dy * c - dx * s
        r2 = dx * dx + dy * dy
        r = math.sqrt(r2)
        den = r + dot
        t = min(abs(crs) / den if den > 0.0 else 0.0, 1.0)
        phi = 2.0 * _atan_small(t)
        cone = (dot >= r * cosh) & (r2 >= rin2)
        empty = cone & (r2 < rlo2)
        band = cone & (r2 >= rlo2) & (r2 <= rhi2)
        u[k] = min(phi * u_scale, umax) if empty else (-2.0 if band else -1.0)
        rr[k] = r
        pp[k] = phi


@_kernel
def _empty_evidence(params: np.ndarray, u: float) -> float:
    """ln((1 - a) / (1 - b)) at table coordinate u, by cubic interpolation of the packed table."""
    i = int(u)
    f = u - i
    b = P_HEADER + 4 * i
    return float(params[b] + f * (params[b + 1] + f * (params[b + 2] + f * params[b + 3])))


@_vec_kernel
def _seg_simplified(
    seg: np.ndarray, dx0: float, res_m: float, dy: float, c: float, s: float, cosh: float, rin2: float,
    rlo2: float, rout2: float, inv_half2: float, h_k: float, l_empty: float, l_arc: float, lmax: float,
) -> int:  # fmt: skip
    """Simplified model on a row slice: L += l g(phi) h(r), l = l_empty if r2 < rlo2 else l_arc."""
    cnt = 0
    for k in range(seg.shape[0]):
        dx = dx0 + k * res_m
        dot = dx * c + dy * s
        crs = dy * c - dx * s
        r2 = dx * dx + dy * dy
        r = math.sqrt(r2)
        den = r + dot
        t = min(abs(crs) / den if den > 0.0 else 0.0, 1.0)
        phi = 2.0 * _atan_small(t)
        g = max(1.0 - phi * phi * inv_half2, 0.0)
        lev = l_empty if r2 < rlo2 else l_arc
        inside = (dot >= r * cosh) & (r2 >= rin2) & (r2 <= rout2)
        old = seg[k]
        new = min(max(old + lev * g * (1.0 - h_k * r), -lmax), lmax)
        seg[k] = new if inside else old
        cnt += 1 if inside else 0
    return cnt


@_kernel
def _halting_lambda_into(
    q: np.ndarray, a: np.ndarray, b: np.ndarray, w: np.ndarray, n: int, lam: np.ndarray
) -> None:
    """lambda_i = P(M | o_i) / P(M | not o_i) of ALGORITHMS.md 2.4 for n cells already sorted by range.

    q = P(H | A) (clamped by the caller), a = P(H | o), b = P(H | not o), w = weight of a first halt at
    each cell (any positive scale). Forward S, E and backward U, in float64; 0/0 gives lambda = 1.
    """
    u = 0.0
    # Backward pass first, into lam, so the forward pass needs no second buffer.
    for k in range(n - 1, -1, -1):
        lam[k] = u
        u = w[k] * q[k] + (1.0 - q[k]) * u
    s_k = 1.0
    e_k = 0.0
    for k in range(n):
        u_k = lam[k]
        num = e_k + s_k * (a[k] * w[k] + (1.0 - a[k]) * u_k)
        den = e_k + s_k * (b[k] * w[k] + (1.0 - b[k]) * u_k)
        if den > 0.0:
            lam[k] = num / den
        else:
            lam[k] = np.inf if num > 0.0 else 1.0
        e_k += w[k] * s_k * q[k]
        s_k *= 1.0 - q[k]


@_kernel
def _halting_lambda(q: np.ndarray, a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Allocating form of ``_halting_lambda_into`` (the recursion the tests check against enumeration)."""
    lam = np.empty(q.shape[0], dtype=np.float64)
    _halting_lambda_into(q, a, b, w, q.shape[0], lam)
    return lam


@_kernel
def _sort_band(
    br: np.ndarray, bphi: np.ndarray, n: int, r_lo: float, r_hi: float, cnt: np.ndarray, perm: np.ndarray
) -> None:
    """perm[:n] = stable order of the band cells by (r, |phi|): bucket pass by r, then insertion sort."""
    scale = n / max(r_hi - r_lo, 1e-300)
    cnt[: n + 1] = 0
    for i in range(n):
        cnt[min(max(int((br[i] - r_lo) * scale), 0), n - 1) + 1] += 1
    for j in range(n):
        cnt[j + 1] += cnt[j]
    for i in range(n):
        bk = min(max(int((br[i] - r_lo) * scale), 0), n - 1)
        perm[cnt[bk]] = i
        cnt[bk] += 1
    for j in range(1, n):
        pj = perm[j]
        rj = br[pj]
        fj = bphi[pj]
        m = j - 1
        while m >= 0 and (br[perm[m]] > rj or (br[perm[m]] == rj and bphi[perm[m]] > fj)):
            perm[m + 1] = perm[m]
            m -= 1
        perm[m + 1] = pj


@_vec_kernel
def _band_terms(
    r: np.ndarray, phi: np.ndarray, lv: np.ndarray, q: np.ndarray, a: np.ndarray, w: np.ndarray,
    rng: float, inv_2sr2: float, inv_sig_phi: float, a0: float, b: float, qmax: float,
) -> None:  # fmt: skip
    """Per occupied-region cell: a = P(H | o), q = P(H | A) from the map's log-odds lv, w (unnormalised)."""
    for j in range(r.shape[0]):
        x = phi[j] * inv_sig_phi
        aj = a0 * _exp_neg(-0.5 * x * x)
        e = _exp_neg(-abs(lv[j]))
        p = 1.0 / (1.0 + e) if lv[j] >= 0.0 else e / (1.0 + e)
        a[j] = aj
        q[j] = min(b + (aj - b) * p, qmax)
        d = r[j] - rng
        w[j] = _exp_neg(-d * d * inv_2sr2)


@_vec_kernel
def _log_lambda(lam: np.ndarray) -> None:
    """lam <- ln lam in place (lam within [2^-30, 2^30] for valid params; clamped outside)."""
    for j in range(lam.shape[0]):
        lam[j] = _log_pos(min(max(lam[j], _LAM_MIN), _LAM_MAX))


@_kernel
def _update_halting(
    pool: np.ndarray, lut: np.ndarray, tx0: int, ty0: int, tile_cells: int, res_m: float,
    poses: np.ndarray, ranges: np.ndarray, echo: np.ndarray, beam_width_rad: np.ndarray,
    rmin: np.ndarray, rmax: np.ndarray, params: np.ndarray,
) -> int:  # fmt: skip
    """Halting-probability model (2.2-2.4) for every reading in order; returns the number of cell updates.

    One pass over the footprint's rows classifies each cell once: empty-region cells are updated at once
    (their lambda does not depend on the map), occupied-region cells are collected, then sorted and run
    through the recursion. An echo whose occupied region holds no cell centre changes nothing (2.4); when
    the geometry cannot guarantee a centre there, the empty-region updates wait until one is found.
    """
    tc = tile_cells
    nty, ntx = lut.shape
    wx0, wy0 = tx0 * tc, ty0 * tc
    wx1, wy1 = wx0 + ntx * tc - 1, wy0 + nty * tc - 1
    inv_res = 1.0 / res_m
    flat = pool.reshape(pool.size)
    lmax = params[P_L_MAX]
    umax = params[P_TABLE_N] - 1e-9
    su, srr, spp = np.empty(tc), np.empty(tc), np.empty(tc)
    cap = 0
    br = bt = sr = sp = sl = sq = sa = sb = sw = lam = eu = np.empty(0, dtype=np.float64)
    boff = perm = cnt = so = eoff = np.empty(0, dtype=np.int64)
    total = 0
    for k in range(poses.shape[0]):
        sx, sy, th = poses[k, 0], poses[k, 1], poses[k, 2]
        half = 0.5 * beam_width_rad[k]
        rng = ranges[k]
        reach = _reading_reach(MODEL_HALTING, rng, echo[k] != 0, rmax[k], res_m, params)
        if reach < 0.0:
            continue
        has_echo = echo[k] != 0 and rng < rmax[k]
        c, s, cosh = math.cos(th), math.sin(th), math.cos(half)
        e1, k1 = _edge(math.sin(th + half), -math.cos(th + half))
        e2, k2 = _edge(-math.sin(th - half), math.cos(th - half))
        rin2 = max(rmin[k] * rmin[k], 1e-300)  # a centre at the transducer has no direction
        u_scale = params[P_TABLE_INV_H] / (params[P_SIGMA_PHI_FRAC] * beam_width_rad[k])
        _, by0, _, by1 = _sector_cells(sx, sy, th, half, reach, res_m)
        if has_echo:
            sig_r = _sigma_r(rng, res_m, params)
            win = params[P_WINDOW_SIGMAS] * sig_r
            r_lo = rng - win
            rlo2 = r_lo * r_lo if r_lo > 0.0 else -1.0
            rhi2 = reach * reach
            weight = 1.0
            # Any disk of radius s/sqrt(2) holds a cell centre: if one fits in the occupied region, the
            # region is not empty and the empty-region updates need not wait.
            rho = 0.75 * res_m
            defer = not (win >= rho and rng * math.sin(half) >= rho and rng - rho >= rmin[k])
        else:
            rlo2, rhi2 = reach * reach, -1.0
            weight = params[P_FREE_WEIGHT]
            defer = False
        # Bound on the cells to collect (area + perimeter of the annular sector they lie in, doubled) for
        # the scratch buffers: the occupied region, or the whole sector when empty cells wait too.
        r_in = 0.0 if defer or not has_echo else min(max(r_lo, rmin[k], 0.0), reach)
        r_in = reach if not has_echo else r_in
        need = int(2.0 * (half * (reach * reach - r_in * r_in) * inv_res * inv_res
                          + (2.0 * (reach - r_in) + 2.0 * half * (reach + r_in)) * inv_res)) + 64  # fmt: skip
        if need > cap:
            cap = max(need, 2 * cap)
            br, bt, sr, sp = np.empty(cap), np.empty(cap), np.empty(cap), np.empty(cap)
            sl, sq, sa, sw, lam = np.empty(cap), np.empty(cap), np.empty(cap), np.empty(cap), np.empty(cap)
            sb, eu = np.full(cap, params[P_B]), np.empty(cap)
            boff, perm, so, eoff = (
                np.empty(cap, np.int64),
                np.empty(cap, np.int64),
                np.empty(cap, np.int64),
                np.empty(cap, np.int64),
            )
            cnt = np.empty(cap + 1, np.int64)
        nb = 0
        ne = 0
        cells = 0
        for iy in range(max(by0, wy0), min(by1, wy1) + 1):
            dy = (iy + 0.5) * res_m - sy
            lo, hi = _row_span(dy, reach, e1, k1, e2, k2)
            if lo > hi:
                continue
            ty = iy // tc
            ly = iy - ty * tc
            ix, cb = _cols(sx, lo, hi, inv_res, wx0, wx1)
            while ix <= cb:
                tx = ix // tc
                end = min(cb, tx * tc + tc - 1)
                slot = lut[ty - ty0, tx - tx0]
                if slot >= 0:
                    a, b = _padded(ix - tx * tc, end - tx * tc, tc)
                    _seg_classify(b - a + 1, su, srr, spp, (tx * tc + a + 0.5) * res_m - sx, res_m, dy, c, s,
                                  cosh, rin2, rlo2, rhi2, u_scale, umax)  # fmt: skip
                    base = (slot * tc + ly) * tc + a
                    for j in range(b - a + 1):
                        uj = su[j]
                        if uj >= 0.0:
                            if defer:
                                if ne < cap:
                                    eoff[ne] = base + j
                                    eu[ne] = uj
                                    ne += 1
                            else:
                                off = base + j
                                flat[off] = min(
                                    max(flat[off] + weight * _empty_evidence(params, uj), -lmax), lmax
                                )
                                cells += 1
                        elif uj == -2.0 and nb < cap:
                            br[nb] = srr[j]
                            bt[nb] = spp[j]
                            boff[nb] = base + j
                            nb += 1
                ix = end + 1
        if has_echo and nb == 0:
            continue
        for j in range(ne):
            flat[eoff[j]] = min(max(flat[eoff[j]] + _empty_evidence(params, eu[j]), -lmax), lmax)
        total += cells + ne + nb
        if nb == 0:
            continue
        _sort_band(br, bt, nb, max(r_lo, 0.0), reach, cnt, perm)
        for j in range(nb):
            i = perm[j]
            sr[j], sp[j], so[j] = br[i], bt[i], boff[i]
            sl[j] = flat[boff[i]]
        _band_terms(sr[:nb], sp[:nb], sl[:nb], sq, sa, sw, rng, 0.5 / (sig_r * sig_r),
                    1.0 / (params[P_SIGMA_PHI_FRAC] * beam_width_rad[k]), params[P_A0], params[P_B],
                    params[P_Q_MAX])  # fmt: skip
        _halting_lambda_into(sq, sa, sb, sw, nb, lam)
        _log_lambda(lam[:nb])
        for j in range(nb):
            flat[so[j]] = min(max(sl[j] + lam[j], -lmax), lmax)
    return total


@_kernel
def _update_simplified(
    pool: np.ndarray, lut: np.ndarray, tx0: int, ty0: int, tile_cells: int, res_m: float,
    poses: np.ndarray, ranges: np.ndarray, echo: np.ndarray, beam_width_rad: np.ndarray,
    rmin: np.ndarray, rmax: np.ndarray, params: np.ndarray,
) -> int:  # fmt: skip
    """Simplified log-odds inverse model (2.5) for every reading in order; returns the cell updates made."""
    tc = tile_cells
    nty, ntx = lut.shape
    wx0, wy0 = tx0 * tc, ty0 * tc
    wx1, wy1 = wx0 + ntx * tc - 1, wy0 + nty * tc - 1
    inv_res = 1.0 / res_m
    lmax = params[P_L_MAX]
    total = 0
    for k in range(poses.shape[0]):
        sx, sy, th = poses[k, 0], poses[k, 1], poses[k, 2]
        half = 0.5 * beam_width_rad[k]
        rng = ranges[k]
        reach = _reading_reach(MODEL_SIMPLIFIED, rng, echo[k] != 0, rmax[k], res_m, params)
        if reach < 0.0:
            continue
        rout2 = reach * reach
        if echo[k] != 0 and rng < rmax[k]:
            r_lo = rng - (reach - rng)
            rlo2 = r_lo * r_lo if r_lo > 0.0 else -1.0
            l_empty, l_arc = params[P_L_FREE], params[P_L_OCC]
        else:
            # No echo, free mode: the empty evidence only, scaled, for r < free_range_frac * r_max.
            rlo2 = rout2
            rout2 = np.nextafter(rout2, 0.0)
            l_empty, l_arc = params[P_FREE_WEIGHT] * params[P_L_FREE], 0.0
        c, s, cosh = math.cos(th), math.sin(th), math.cos(half)
        e1, k1 = _edge(math.sin(th + half), -math.cos(th + half))
        e2, k2 = _edge(-math.sin(th - half), math.cos(th - half))
        inv_half2 = 1.0 / (half * half)
        h_k = params[P_H_SLOPE] / rmax[k]
        rin2 = max(rmin[k] * rmin[k], 1e-300)  # a centre at the transducer has no direction
        _, by0, _, by1 = _sector_cells(sx, sy, th, half, reach, res_m)
        for iy in range(max(by0, wy0), min(by1, wy1) + 1):
            dy = (iy + 0.5) * res_m - sy
            lo, hi = _row_span(dy, reach, e1, k1, e2, k2)
            if lo > hi:
                continue
            ty = iy // tc
            ly = iy - ty * tc
            ix, cb = _cols(sx, lo, hi, inv_res, wx0, wx1)
            while ix <= cb:
                tx = ix // tc
                end = min(cb, tx * tc + tc - 1)
                slot = lut[ty - ty0, tx - tx0]
                if slot >= 0:
                    a, b = _padded(ix - tx * tc, end - tx * tc, tc)
                    total += _seg_simplified(
                        pool[slot, ly, a : b + 1], (tx * tc + a + 0.5) * res_m - sx, res_m, dy, c, s, cosh,
                        rin2, rlo2, rout2, inv_half2, h_k, l_empty, l_arc, lmax,
                    )  # fmt: skip
                ix = end + 1
    return total
