"""Numba kernels of the certainty-grid update (docs/sensor_model.md). Private: call services.mapper.update.

Arrays in, arrays out; the kernels never raise (they skip what they cannot address) and write the tile pool
in place. Readings are applied one after the other, in the order given, so the result is deterministic.

Geometry of one reading: cells with range r, off-axis angle phi and half extent e (beam_model). Each grid
row is visited only over the x-interval that the wedge's two edge half-planes and the outer circle leave
(computed, not searched), padded to whole SIMD blocks; the exact per-cell test decides membership.
|phi| = 2 atan(|cross| / (r + dot)) with a rational arctangent (Cephes atan: 1 ulp for arguments <= 0.66,
i.e. up to 66.8 deg), and the beam terms are polynomial, so the row loops make no libm calls and LLVM
vectorises them.

Halting model: with W = window_sigmas sigma_n(R), the empty region holds the cells whose centre lies in the
cone and whose range extent ends before R - W; the occupied region the cells whose extent meets
[R - W, R + W] and whose bearing lies within 2 sd of the cone. Empty cells precede every occupied cell in
range order and have w = 0, so E = 0 there and lambda = (1 - a) / (1 - b) whatever the map holds; the
reach probability S at the start of the occupied region is a common factor of num and den of every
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

from services.mapper import beam_model as bm
from services.mapper.sensor_model import (
    P_A0,
    P_B,
    P_FREE_FULL_M,
    P_FREE_RANGE_FRAC,
    P_FREE_WEIGHT,
    P_FREE_ZERO_M,
    P_H_SLOPE,
    P_HEADER,
    P_L_FREE,
    P_L_MAX,
    P_L_OCC,
    P_NO_ECHO_FREE,
    P_Q_MAX,
    P_SIGMA_PHI_BAND_FRAC,
    P_SIGMA_PHI_FRAC,
    P_SIGMA_R_ABS,
    P_SIGMA_R_REL,
    P_SURFACE_PER_M,
    P_TABLE_INV_H,
    P_WINDOW_SIGMAS,
    TABLE_INTERVALS,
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
_SQRT1_2 = 1.0 / _SQRT2
_INV_SQRT3 = 1.0 / math.sqrt(3.0)
# Widest wedge of cell centres: keeps |phi| within the range of the rational arctangent (66.8 deg).
_HALF_MAX = 1.16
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


# e^y for y <= 0 (the polynomial of beam_model, shared by every kernel).
_exp_neg = bm.exp_neg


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
def _sigma_r(range_m: float, params: np.ndarray) -> float:
    """sigma_n(R): the reading's range noise (the cell's own extent is modelled by beam_model)."""
    return float(params[P_SIGMA_R_REL] * range_m + params[P_SIGMA_R_ABS])


@_kernel
def _inv_sigma_phi2(params: np.ndarray, beam_width_rad: float) -> float:
    """1 / sigma_phi^2 of the empty region's beam profile (0: flat), as SonarModelParams.inv_sigma_phi2."""
    f = params[P_SIGMA_PHI_FRAC]
    return 0.0 if f == 0.0 else 1.0 / (f * beam_width_rad) ** 2


@_kernel
def _inv_sigma_phi2_band(params: np.ndarray, beam_width_rad: float) -> float:
    """1 / sigma_phi^2 of the occupied region's beam profile (0: flat)."""
    f = params[P_SIGMA_PHI_BAND_FRAC]
    return 0.0 if f == 0.0 else 1.0 / (f * beam_width_rad) ** 2


@_kernel
def _reading_reach(
    model: int, range_m: float, echo: bool, rmin: float, rmax: float, half: float, res_m: float,
    params: np.ndarray,
) -> tuple[float, float]:  # fmt: skip
    """(outer radius of the cell centres a reading updates, -1 if it is skipped; half-angle of the wedge
    that holds them). An occupied region may hold cells whose centre lies just outside the cone (a
    surface inside them lies inside it): the wedge is widened by 2 sd of their bearing spread."""
    if (not echo) or range_m >= rmax:
        if params[P_NO_ECHO_FREE] != 0.0:
            return float(params[P_FREE_RANGE_FRAC] * rmax), half
        return -1.0, half
    e_max = res_m * _SQRT1_2
    if model == MODEL_SIMPLIFIED:
        return float(range_m + e_max), half
    win = params[P_WINDOW_SIGMAS] * _sigma_r(range_m, params)
    r_near = max(range_m - win - e_max, rmin, 0.5 * res_m)
    return float(range_m + win + e_max), min(half + 2.0 * _INV_SQRT3 * e_max / r_near, _HALF_MAX)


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
    beam_width_rad: np.ndarray, rmin: np.ndarray, rmax: np.ndarray, params: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """(n, 5) int64: ix0, iy0, ix1, iy1 of each reading's cells, and 1 if the reading updates anything."""
    n = poses.shape[0]
    out = np.zeros((n, 5), dtype=np.int64)
    for k in range(n):
        reach, hw = _reading_reach(model, ranges[k], echo[k] != 0, rmin[k], rmax[k], 0.5 * beam_width_rad[k],
                                   res_m, params)  # fmt: skip
        if reach >= 0.0:
            box = _sector_cells(poses[k, 0], poses[k, 1], poses[k, 2], hw, reach, res_m)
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
    n: int, ev: np.ndarray, rr: np.ndarray, pp: np.ndarray, ee: np.ndarray, dx0: float, res_m: float,
    dy: float, c: float, s: float, cosh: float, half: float, hw: float, rin2: float, r_empty: float,
    r_band: float, u_scale: float, umax: float,
) -> None:  # fmt: skip
    """Vector part of a halting-model row segment. Per cell: ev = the table coordinate u of its empty-region
    evidence if it is an empty-region cell (centre in the cone, range extent ending before ``r_empty``), -2
    for an occupied-region cell (bearing within 2 sd of the cone, extent meeting [r_empty, r_band]), -1
    outside (the wedge hw bounds the bearing of every footprint cell); rr = r, pp = |phi|, ee = the cell's
    half extent e."""
    half_cell = 0.5 * res_m
    for k in range(n):
        dx = dx0 + k * res_m
        dot = dx * c + dy * s
        crs = dy * c - dx * s
        r2 = dx * dx + dy * dy
        r = math.sqrt(r2)
        den = r + dot
        t = min(abs(crs) / den if den > 0.0 else 0.0, 1.0)
        phi = 2.0 * _atan_small(t)
        e = bm.cell_extent(dx, dy, r, half_cell)
        sd = bm.angular_sd(e, r, 0.0)
        near = r2 >= rin2
        cone = (dot >= r * cosh) & near
        empty = cone & (r + e < r_empty)
        band = near & (phi <= min(half + 2.0 * sd, hw)) & (r + e >= r_empty) & (r - e <= r_band)
        ev[k] = min(phi * u_scale, umax) if empty else (-2.0 if band else -1.0)
        rr[k] = r
        pp[k] = phi
        ee[k] = e


@_vec_kernel
def _seg_simplified(
    seg: np.ndarray, dx0: float, res_m: float, dy: float, c: float, s: float, cosh: float, rin2: float,
    r_free: float, rng: float, inv_half2: float, h_k: float, l_empty: float, l_arc: float, lmax: float,
) -> int:  # fmt: skip
    """Simplified model on a row slice (cells with their centre in the cone): L += l g(phi) h(r), with
    l = l_empty if the cell's range extent ends before ``r_free``, else l_arc if
    it begins at or before ``rng``, else nothing."""
    cnt = 0
    half_cell = 0.5 * res_m
    for k in range(seg.shape[0]):
        dx = dx0 + k * res_m
        dot = dx * c + dy * s
        crs = dy * c - dx * s
        r2 = dx * dx + dy * dy
        r = math.sqrt(r2)
        den = r + dot
        t = min(abs(crs) / den if den > 0.0 else 0.0, 1.0)
        phi = 2.0 * _atan_small(t)
        e = bm.cell_extent(dx, dy, r, half_cell)
        g = max(1.0 - phi * phi * inv_half2, 0.0)
        free = r + e < r_free
        arc = (not free) & (r - e <= rng)
        lev = l_empty if free else l_arc
        inside = (dot >= r * cosh) & (r2 >= rin2) & (free | arc)
        old = seg[k]
        new = min(max(old + lev * g * (1.0 - h_k * r), -lmax), lmax)
        seg[k] = new if inside else old
        cnt += 1 if inside else 0
    return cnt


@_kernel
def _halting_lambda_into(
    q: np.ndarray, a: np.ndarray, b: np.ndarray, w: np.ndarray, n: int, lam: np.ndarray
) -> None:
    """lambda_i = P(M | o_i) / P(M | not o_i) of docs/algorithms.md §2.4 for n cells already sorted by range.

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


@_vec_kernel
def _empty_evidence_into(a: np.ndarray, out: np.ndarray, log1mb: float, weight: float) -> None:
    """Empty-region evidence weight x ln((1 - a) / (1 - b)) of the cells with P(H | o) = a."""
    for k in range(a.shape[0]):
        out[k] = weight * (_log_pos(max(1.0 - a[k], 1e-9)) - log1mb)


@_kernel
def _empty_evidence(params: np.ndarray, u: float) -> float:
    """ln((1 - a) / (1 - b)) at table coordinate u, by cubic interpolation of the packed table."""
    i = min(int(u), TABLE_INTERVALS - 1)
    f = u - i
    base = P_HEADER + 4 * i
    return float(params[base] + f * (params[base + 1] + f * (params[base + 2] + f * params[base + 3])))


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
    r: np.ndarray, phi: np.ndarray, e: np.ndarray, lv: np.ndarray, q: np.ndarray, a: np.ndarray,
    w: np.ndarray, rng: float, isig: float, half: float, a0: float, b: float, qmax: float, l0: float,
    isp2: float,
) -> None:  # fmt: skip
    """Per occupied-region cell: a = P(H | o), q = P(H | A) from the map's evidence lv under the sparse
    prior (logit l0), w = density of the reading if the beam halts there (beam_model)."""
    for j in range(r.shape[0]):
        aj = b + (a0 - b) * bm.angular_factor(phi[j], half, bm.angular_sd(e[j], r[j], 0.0), isp2)
        a[j] = aj
        q[j] = min(b + (aj - b) * bm.occupancy(lv[j], l0), qmax)
        w[j] = bm.range_weight(r[j], e[j], rng, isig)


@_vec_kernel
def _log_lambda(lam: np.ndarray) -> None:
    """lam <- ln lam in place (lam within [2^-30, 2^30] for valid params; clamped outside)."""
    for j in range(lam.shape[0]):
        lam[j] = _log_pos(min(max(lam[j], _LAM_MIN), _LAM_MAX))


@_kernel
def _wedge(th: float, hw: float) -> tuple[int, float, int, float]:
    """The two edge half-planes of a wedge of half-angle hw about th (none when hw >= pi/2)."""
    if hw >= 0.5 * math.pi:
        return 0, 0.0, 0, 0.0
    e1, k1 = _edge(math.sin(th + hw), -math.cos(th + hw))
    e2, k2 = _edge(-math.sin(th - hw), math.cos(th - hw))
    return e1, k1, e2, k2


@_kernel
def _update_halting(
    pool: np.ndarray, lut: np.ndarray, tx0: int, ty0: int, tile_cells: int, res_m: float,
    poses: np.ndarray, ranges: np.ndarray, echo: np.ndarray, beam_width_rad: np.ndarray,
    rmin: np.ndarray, rmax: np.ndarray, params: np.ndarray,
) -> int:  # fmt: skip
    """Halting-probability model (docs/sensor_model.md) for every reading in order; returns the number
    of cell updates.

    One pass over the footprint's rows classifies each cell once: empty-region cells are updated at once
    (their lambda does not depend on the map), occupied-region cells are collected, then sorted and run
    through the recursion. An echo whose occupied region holds no cell changes nothing; when the geometry
    cannot guarantee a cell there, the empty-region updates wait until one is found.
    """
    tc = tile_cells
    nty, ntx = lut.shape
    wx0, wy0 = tx0 * tc, ty0 * tc
    wx1, wy1 = wx0 + ntx * tc - 1, wy0 + nty * tc - 1
    inv_res = 1.0 / res_m
    flat = pool.reshape(pool.size)
    lmax, a0, b, qmax = params[P_L_MAX], params[P_A0], params[P_B], params[P_Q_MAX]
    l0 = bm.prior_logit(params[P_SURFACE_PER_M], res_m)
    free_full, free_zero = params[P_FREE_FULL_M], params[P_FREE_ZERO_M]
    umax = TABLE_INTERVALS - 1e-9
    e_max = res_m * _SQRT1_2
    sev, srr, spp, see = np.empty(tc), np.empty(tc), np.empty(tc), np.empty(tc)
    cap = 0
    br = bt = be = sr = sp = se = sl = sq = sa = sb = sw = lam = ev = np.empty(0, dtype=np.float64)
    boff = perm = cnt = so = eoff = np.empty(0, dtype=np.int64)
    total = 0
    for k in range(poses.shape[0]):
        sx, sy, th = poses[k, 0], poses[k, 1], poses[k, 2]
        half = 0.5 * beam_width_rad[k]
        rng = ranges[k]
        reach, hw = _reading_reach(MODEL_HALTING, rng, echo[k] != 0, rmin[k], rmax[k], half, res_m, params)
        if reach < 0.0:
            continue
        has_echo = echo[k] != 0 and rng < rmax[k]
        c, s, cosh = math.cos(th), math.sin(th), math.cos(half)
        isp2 = _inv_sigma_phi2_band(params, beam_width_rad[k])
        e1, k1, e2, k2 = _wedge(th, hw)
        rin2 = max(rmin[k] * rmin[k], 1e-300)  # a centre at the transducer has no direction
        _, by0, _, by1 = _sector_cells(sx, sy, th, hw, reach, res_m)
        sig_r = 1.0
        if has_echo:
            sig_r = _sigma_r(rng, params)
            win = params[P_WINDOW_SIGMAS] * sig_r
            r_empty, r_band = rng - win, rng + win
            r_lo = max(r_empty - e_max, 0.0)
            weight = 1.0
            # The cell holding the axis point at R is an occupied-region cell (its extent holds R, its
            # bearing is within its own extent): if it exists, the empty-region updates need not wait.
            rho = 0.75 * res_m
            defer = not (rng * math.sin(half) >= rho and rng - rho >= rmin[k])
        else:
            r_empty, r_band, r_lo = reach, -np.inf, reach
            weight = params[P_FREE_WEIGHT]
            defer = False
        # Long echoes are often multipath: their free evidence falls with the echo's range.
        g_read = weight * bm.free_weight(rng if has_echo else reach, free_full, free_zero)
        sigf = params[P_SIGMA_PHI_FRAC]
        u_scale = params[P_TABLE_INV_H] / (sigf * beam_width_rad[k]) if sigf > 0.0 else 0.0
        # Bound on the cells to collect (area + perimeter of the annular sector they lie in, doubled) for
        # the scratch buffers: the occupied region, or the whole sector when empty cells wait too.
        r_in = 0.0 if defer else min(r_lo, reach)
        need = int(2.0 * (hw * (reach * reach - r_in * r_in) * inv_res * inv_res
                          + (2.0 * (reach - r_in) + 2.0 * hw * (reach + r_in)) * inv_res)) + 64  # fmt: skip
        if need > cap:
            cap = max(need, 2 * cap)
            br, bt, be = np.empty(cap), np.empty(cap), np.empty(cap)
            sr, sp, se = np.empty(cap), np.empty(cap), np.empty(cap)
            sl, sq, sa, sw, lam = np.empty(cap), np.empty(cap), np.empty(cap), np.empty(cap), np.empty(cap)
            sb, ev = np.full(cap, params[P_B]), np.empty(cap)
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
                    a, bb = _padded(ix - tx * tc, end - tx * tc, tc)
                    _seg_classify(bb - a + 1, sev, srr, spp, see, (tx * tc + a + 0.5) * res_m - sx, res_m, dy, c,
                                  s, cosh, half, hw, rin2, r_empty, r_band, u_scale, umax)  # fmt: skip
                    base = (slot * tc + ly) * tc + a
                    for j in range(bb - a + 1):
                        uj = sev[j]
                        if uj >= 0.0:
                            if defer:
                                if ne < cap:
                                    eoff[ne] = base + j
                                    ev[ne] = uj
                                    ne += 1
                            else:
                                off = base + j
                                flat[off] = min(max(flat[off] + g_read * _empty_evidence(params, uj), -lmax), lmax)
                                cells += 1
                        elif uj == -2.0 and nb < cap:
                            br[nb] = srr[j]
                            bt[nb] = spp[j]
                            be[nb] = see[j]
                            boff[nb] = base + j
                            nb += 1
                ix = end + 1
        if has_echo and nb == 0:
            continue
        for j in range(ne):
            flat[eoff[j]] = min(max(flat[eoff[j]] + g_read * _empty_evidence(params, ev[j]), -lmax), lmax)
        total += cells + ne + nb
        if nb == 0:
            continue
        _sort_band(br, bt, nb, r_lo, reach, cnt, perm)
        for j in range(nb):
            i = perm[j]
            sr[j], sp[j], se[j], so[j] = br[i], bt[i], be[i], boff[i]
            sl[j] = flat[boff[i]]
        _band_terms(sr[:nb], sp[:nb], se[:nb], sl[:nb], sq, sa, sw, rng, 1.0 / sig_r, half, a0, b, qmax, l0,
                    isp2)  # fmt: skip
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
    """Simplified log-odds inverse model for every reading in order; returns the cell updates made."""
    tc = tile_cells
    nty, ntx = lut.shape
    wx0, wy0 = tx0 * tc, ty0 * tc
    wx1, wy1 = wx0 + ntx * tc - 1, wy0 + nty * tc - 1
    inv_res = 1.0 / res_m
    lmax = params[P_L_MAX]
    free_full, free_zero = params[P_FREE_FULL_M], params[P_FREE_ZERO_M]
    total = 0
    for k in range(poses.shape[0]):
        sx, sy, th = poses[k, 0], poses[k, 1], poses[k, 2]
        half = 0.5 * beam_width_rad[k]
        rng = ranges[k]
        reach, _ = _reading_reach(MODEL_SIMPLIFIED, rng, echo[k] != 0, rmin[k], rmax[k], half, res_m, params)
        if reach < 0.0:
            continue
        if echo[k] != 0 and rng < rmax[k]:
            r_free = rng - _sigma_r(rng, params)
            # Long echoes are often multipath: their free evidence falls with the echo's range.
            l_empty, l_arc = params[P_L_FREE] * bm.free_weight(rng, free_full, free_zero), params[P_L_OCC]
        else:
            # No echo, free mode: the empty evidence only, scaled, for cells within free_range_frac r_max.
            r_free, rng = reach, -np.inf
            l_empty, l_arc = params[P_FREE_WEIGHT] * params[P_L_FREE] * bm.free_weight(reach, free_full, free_zero), 0.0
        c, s, cosh = math.cos(th), math.sin(th), math.cos(half)
        e1, k1, e2, k2 = _wedge(th, half)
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
                        rin2, r_free, rng, inv_half2, h_k, l_empty,
                        l_arc, lmax,
                    )  # fmt: skip
                ix = end + 1
    return total
