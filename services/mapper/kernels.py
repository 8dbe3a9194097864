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

from services.mapper import beam_model as bm
from services.mapper.kernels_common import (
    HALF_MAX,
    atan_small,
    halting_lambda_into,
    inv_sigma_phi2_band,
    kernel,
    log_lambda,
    release_kernel,
    row_slices,
    row_span,
    sector_cells,
    sigma_r,
    sort_band,
    vec_kernel,
    wedge,
    window_box,
)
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
    P_SIGMA_PHI_FRAC,
    P_SURFACE_PER_M,
    P_TABLE_INV_H,
    P_WINDOW_SIGMAS,
    TABLE_INTERVALS,
)

MODEL_HALTING = 0
MODEL_SIMPLIFIED = 1

_SQRT1_2 = 1.0 / math.sqrt(2.0)
_INV_SQRT3 = 1.0 / math.sqrt(3.0)


@kernel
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
    win = params[P_WINDOW_SIGMAS] * sigma_r(range_m, params)
    r_near = max(range_m - win - e_max, rmin, 0.5 * res_m)
    return float(range_m + win + e_max), min(half + 2.0 * _INV_SQRT3 * e_max / r_near, HALF_MAX)


@release_kernel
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
            box = sector_cells(poses[k, 0], poses[k, 1], poses[k, 2], hw, reach, res_m)
            out[k, 0], out[k, 1], out[k, 2], out[k, 3] = box
            out[k, 4] = 1
    return out


@kernel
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


@vec_kernel
def _seg_classify(
    n: int, ev: np.ndarray, rr: np.ndarray, pp: np.ndarray, ee: np.ndarray, dx0: float, res_m: float,
    dy: float, c: float, s: float, half: float, hw: float, rin2: float, r_empty: float,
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
        t = min(abs(crs) / den if den > 0.0 else 1.0, 1.0)
        phi = 2.0 * atan_small(t)
        e = bm.cell_extent(dx, dy, r, half_cell)
        sd = bm.angular_sd(e, r, 0.0)
        near = r2 >= rin2
        # The cone test on phi itself, not on dot >= r cos(half): a centre on the cone's edge must fall on
        # the same side as in the uncertainty-aware kernel, which reduces to this one at zero covariance.
        cone = (phi <= half) & near
        empty = cone & (r + e < r_empty)
        band = near & (phi <= min(half + 2.0 * sd, hw)) & (r + e >= r_empty) & (r - e <= r_band)
        ev[k] = min(phi * u_scale, umax) if empty else (-2.0 if band else -1.0)
        rr[k] = r
        pp[k] = phi
        ee[k] = e


@vec_kernel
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
        phi = 2.0 * atan_small(t)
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


@kernel
def _empty_evidence(params: np.ndarray, u: float) -> float:
    """ln((1 - a) / (1 - b)) at table coordinate u, by cubic interpolation of the packed table."""
    i = min(int(u), TABLE_INTERVALS - 1)
    f = u - i
    base = P_HEADER + 4 * i
    return float(params[base] + f * (params[base + 1] + f * (params[base + 2] + f * params[base + 3])))


@vec_kernel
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


@release_kernel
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
    _, wy0, _, wy1 = window_box(lut, tx0, ty0, tc)
    slices = np.empty((lut.shape[1], 4), dtype=np.int64)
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
        c, s = math.cos(th), math.sin(th)
        isp2 = inv_sigma_phi2_band(params, beam_width_rad[k])
        e1, k1, e2, k2 = wedge(th, hw)
        rin2 = max(rmin[k] * rmin[k], 1e-300)  # a centre at the transducer has no direction
        _, by0, _, by1 = sector_cells(sx, sy, th, hw, reach, res_m)
        sig_r = 1.0
        if has_echo:
            sig_r = sigma_r(rng, params)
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
            lo, hi = row_span(dy, reach, e1, k1, e2, k2)
            ly = iy - iy // tc * tc
            for q in range(row_slices(iy, lo, hi, sx, inv_res, lut, tx0, ty0, tc, slices)):
                slot, a, bb, ixa = slices[q, 0], slices[q, 1], slices[q, 2], slices[q, 3]
                _seg_classify(bb - a + 1, sev, srr, spp, see, (ixa + 0.5) * res_m - sx, res_m, dy, c, s,
                              half, hw, rin2, r_empty, r_band, u_scale, umax)  # fmt: skip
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
        if has_echo and nb == 0:
            continue
        for j in range(ne):
            flat[eoff[j]] = min(max(flat[eoff[j]] + g_read * _empty_evidence(params, ev[j]), -lmax), lmax)
        total += cells + ne + nb
        if nb == 0:
            continue
        sort_band(br, bt, nb, r_lo, reach, cnt, perm)
        for j in range(nb):
            i = perm[j]
            sr[j], sp[j], se[j], so[j] = br[i], bt[i], be[i], boff[i]
            sl[j] = flat[boff[i]]
        _band_terms(sr[:nb], sp[:nb], se[:nb], sl[:nb], sq, sa, sw, rng, 1.0 / sig_r, half, a0, b, qmax, l0,
                    isp2)  # fmt: skip
        halting_lambda_into(sq, sa, sb, sw, nb, lam)
        log_lambda(lam[:nb])
        for j in range(nb):
            flat[so[j]] = min(max(sl[j] + lam[j], -lmax), lmax)
    return total


@release_kernel
def _update_simplified(
    pool: np.ndarray, lut: np.ndarray, tx0: int, ty0: int, tile_cells: int, res_m: float,
    poses: np.ndarray, ranges: np.ndarray, echo: np.ndarray, beam_width_rad: np.ndarray,
    rmin: np.ndarray, rmax: np.ndarray, params: np.ndarray,
) -> int:  # fmt: skip
    """Simplified log-odds inverse model for every reading in order; returns the cell updates made."""
    tc = tile_cells
    _, wy0, _, wy1 = window_box(lut, tx0, ty0, tc)
    slices = np.empty((lut.shape[1], 4), dtype=np.int64)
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
            r_free = rng - sigma_r(rng, params)
            # Long echoes are often multipath: their free evidence falls with the echo's range.
            l_empty, l_arc = params[P_L_FREE] * bm.free_weight(rng, free_full, free_zero), params[P_L_OCC]
        else:
            # No echo, free mode: the empty evidence only, scaled, for cells within free_range_frac r_max.
            r_free, rng = reach, -np.inf
            l_empty, l_arc = params[P_FREE_WEIGHT] * params[P_L_FREE] * bm.free_weight(reach, free_full, free_zero), 0.0
        c, s, cosh = math.cos(th), math.sin(th), math.cos(half)
        e1, k1, e2, k2 = wedge(th, half)
        inv_half2 = 1.0 / (half * half)
        h_k = params[P_H_SLOPE] / rmax[k]
        rin2 = max(rmin[k] * rmin[k], 1e-300)  # a centre at the transducer has no direction
        _, by0, _, by1 = sector_cells(sx, sy, th, half, reach, res_m)
        for iy in range(max(by0, wy0), min(by1, wy1) + 1):
            dy = (iy + 0.5) * res_m - sy
            lo, hi = row_span(dy, reach, e1, k1, e2, k2)
            ly = iy - iy // tc * tc
            for q in range(row_slices(iy, lo, hi, sx, inv_res, lut, tx0, ty0, tc, slices)):
                slot, a, b, ixa = slices[q, 0], slices[q, 1], slices[q, 2], slices[q, 3]
                total += _seg_simplified(pool[slot, ly, a : b + 1], (ixa + 0.5) * res_m - sx, res_m, dy, c, s, cosh,
                                         rin2, r_free, rng, inv_half2, h_k, l_empty, l_arc, lmax)  # fmt: skip
    return total
