"""Numba kernels of the position-uncertainty update (docs/algorithms.md §3). Private: call
services.mapper.update_uncertain.

Same contract as services.mapper.kernels (arrays in, tile pool written in place, never raise, readings in
order), with the same geometry and math helpers (services.mapper.kernels_common). Per reading the wrapper
passes a row of ``unc``: the kappa-scaled position block S and heading variance s_tt of the sensor pose
(option B of 3.4), an extra range variance v0, lambda_max(S) and the unscaled position covariance (for
the probit Pblk of 3.3).
Case 4 (3.8) is the same kernel with S = 0, s_tt = 0 and v0 = a_maj^2.

Per cell of the expanded footprint F' (r, phi at the nominal pose, u the unit vector sensor -> cell, e its
half extent; docs/sensor_model.md section 4):
    var_r = u^T S u + v0,  tau^2 = s_tt + u_perp^T S u_perp / max(r, 0.3)^2,  sigma_k^2 = sigma_n(R)^2 + var_r
    empty:    |phi| <= beta/2 + 2 tau, r >= r_min, r + e < R - W_k (W_k = window_sigmas sigma_k);
              a_k = b + (a0 - b) x the beam profile at phi convolved with N(0, tau^2)
    occupied: |phi| <= beta/2 + 2 sqrt(tau^2 + (e/r)^2 / 3), range extent meeting [R - W_k, R + W_k];
              a_k and w_k of beam_model with tau^2 and sigma_k
Rows are scanned over the hull of rings [r_j, 1.5 r_j): on a ring tau is bounded by its inner radius and
the largest u_perp^T S u_perp over the directions the ring can hold, so the ring lies in a wedge bounded
analytically as in the conventional kernel; the exact per-cell test decides. A cheap vector pass
classifies the cells, a scalar pass compacts F', and the transcendental terms run on the compacted
arrays only. Empty cells take lambda = (1 - a_k) / (1 - b) whatever the map holds; under a soft order only
those nearer than r_coll (bounded over the directions that can hold a w > 0 cell, minus the soft band)
do, which Eq. 20 gives exactly, and the others are evaluated with the band at w = 0. The rest is sorted by
(r, |phi|, row-major index) and evaluated:
- hard order: the S/E/U recursion of 2.4 ("Case 3-hard" of 3.9);
- soft order: Eq. 20 via 3.6 steps 5-6, band-limited as in 3.7.1: B[k, c] = P(k blocks c) is P_ord (or
  the probit Pblk within ``near`` of the sensor) for |r_k - r_c| <= band, else exactly 0 or 1, so cells
  outside the band enter through prefix and suffix sums; all terms are scaled by their maximum (num and
  den are linear in them), which plays the part of the cancelled reach probability S.

The numba cache does not track callees in other modules: after editing kernels_common.py, clear the cache
of this module too (or touch this file).
"""
# ruff: noqa: PLR0917  (numba kernels: arrays and scalars in, positionally)

from __future__ import annotations

import math

import numpy as np
from numba import njit

from services.mapper import beam_model as bm
from services.mapper.kernels_common import (
    HALF_MAX,
    atan_small,
    empty_evidence_into,
    inv_sigma_phi2,
    inv_sigma_phi2_band,
    kernel,
    log_lambda,
    log_reduced,
    log_up,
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
    P_L_MAX,
    P_NO_ECHO_FREE,
    P_Q_MAX,
    P_SURFACE_PER_M,
    P_WINDOW_SIGMAS,
)

ORDER_HARD = 0
ORDER_SOFT = 1
ORDER_SOFT_PBLK = 2
# Columns of the per-reading ``unc`` array.
U_SXX, U_SXY, U_SYY, U_STT, U_V0, U_LAM, U_PXX, U_PXY, U_PYY = range(9)
N_UNC = 9
# Entries of ``opts``: ordering code, K of P_ord, band half-width in cell diagonals, probit radius (m).
O_ORDER, O_K, O_BAND, O_NEAR = range(4)
N_OPTS = 4

# The soft-order sums over band cells: reassociation lets them vectorise (still one fixed code path).
_sum_kernel = njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract", "reassoc"})
_R_FLOOR = 0.3
_MAX_RINGS = 32
_RING_RATIO = 1.5
_MARGIN = 1e-9  # spans and boxes slightly outside the exact test, so rounding never loses a cell
_TAN_3PI_8 = 2.414213562373095
_SQRT1_2 = 1.0 / math.sqrt(2.0)
# Range of the rational arctangent without reduction: |phi| = 2 atan(t) <= 2 atan(0.66) = 66.8 deg.
_ATAN_T_MAX = 0.66
_PHI_NARROW = 2.0 * math.atan(_ATAN_T_MAX) - 1e-6


@kernel
def _covariances_plainly_valid(covs: np.ndarray, out: np.ndarray) -> bool:
    """True if every (3, 3) block of ``covs`` is finite, symmetric to 1e-9 of its largest entry and, once
    symmetrised into ``out``, has all seven principal minors >= 0 (positive semi-definite): the public
    wrapper's checks pass without numpy's per-call reductions. False says nothing (a singular block's
    minors may round below 0); the wrapper then runs its exact checks and their messages."""
    for k in range(covs.shape[0]):
        c = covs[k]
        scale = 0.0
        for a in range(3):
            for b in range(3):
                if not math.isfinite(c[a, b]):
                    return False
                scale = max(scale, abs(c[a, b]))
        o = out[k]
        for a in range(3):
            for b in range(3):
                if abs(c[a, b] - c[b, a]) > 1e-9 * scale + 1e-300:
                    return False
                o[a, b] = 0.5 * (c[a, b] + c[b, a])
        if o[0, 0] < 0.0 or o[1, 1] < 0.0 or o[2, 2] < 0.0:
            return False
        if (o[0, 0] * o[1, 1] - o[0, 1] * o[0, 1] < 0.0 or o[0, 0] * o[2, 2] - o[0, 2] * o[0, 2] < 0.0
                or o[1, 1] * o[2, 2] - o[1, 2] * o[1, 2] < 0.0):
            return False
        det = (o[0, 0] * (o[1, 1] * o[2, 2] - o[1, 2] * o[1, 2]) - o[0, 1] * (o[0, 1] * o[2, 2] - o[1, 2] * o[0, 2])
               + o[0, 2] * (o[0, 1] * o[1, 2] - o[1, 1] * o[0, 2]))  # fmt: skip
        if det < 0.0:
            return False
    return True


@release_kernel
def _terms_and_reach(
    case4: bool, covs: np.ndarray, kappa: float, k2_90: float, ranges: np.ndarray, echo: np.ndarray,
    rmax: np.ndarray, sigma_r_rel: float, sigma_r_abs_m: float, window_sigmas: float, res_m: float,
    max_reach_m: float, unc: np.ndarray,
) -> bool:
    """update_uncertain.uncertainty_terms into ``unc`` (n, N_UNC), element by element in numpy's order;
    False if an echo's expanded footprint reaches beyond ``max_reach_m`` (the public wrapper's check). One
    call instead of some twenty small numpy operations per kernel call. It zeroes ``unc`` first, so the
    caller allocates it with np.empty (np.zeros of more than 1 KiB lets the GIL go)."""
    k2 = kappa * kappa
    unc[:, :] = 0.0
    ok = True
    for k in range(covs.shape[0]):
        pxx, pxy, pyy = covs[k, 0, 0], covs[k, 0, 1], covs[k, 1, 1]
        unc[k, U_PXX], unc[k, U_PXY], unc[k, U_PYY] = pxx, pxy, pyy
        if case4:
            lam = 0.5 * (pxx + pyy) + math.hypot(0.5 * (pxx - pyy), pxy)
            unc[k, U_V0] = k2_90 * max(lam, 0.0)
        else:
            sxx, sxy, syy = k2 * pxx, k2 * pxy, k2 * pyy
            unc[k, U_SXX], unc[k, U_SXY], unc[k, U_SYY] = sxx, sxy, syy
            unc[k, U_STT] = k2 * max(covs[k, 2, 2], 0.0)
            lam = 0.5 * (sxx + syy) + math.hypot(0.5 * (sxx - syy), sxy)
            unc[k, U_LAM] = max(lam, 0.0)
        near = min(ranges[k], rmax[k])
        sig_r = sigma_r_rel * near + sigma_r_abs_m
        reach = near + window_sigmas * math.sqrt(sig_r * sig_r + unc[k, U_V0] + unc[k, U_LAM]) + res_m
        if echo[k] != 0 and ranges[k] < rmax[k] and reach > max_reach_m:
            ok = False
    return ok


@kernel
def _atan_pos(t: float) -> float:
    """atan(t) for t >= 0 (Cephes range reduction onto the rational atan of the conventional kernel)."""
    big = t > _TAN_3PI_8
    mid = t > 0.66
    x = -1.0 / t if big else ((t - 1.0) / (t + 1.0) if mid else t)
    y0 = 0.5 * math.pi if big else (0.25 * math.pi if mid else 0.0)
    return y0 + atan_small(x)


@kernel
def _log_unit(x: float) -> float:
    """ln x for 2^-31 < x <= 1 to 1e-15: kernels_common.log_pos without its downward stages (x never exceeds 1)."""
    m, k = log_up(x)
    return log_reduced(m, k)


@kernel
def _p_ord(d: float, k: float) -> float:
    """Logistic 1 / (1 + exp(-k d)) of 3.2 (d in cell diagonals); exactly 0.5 at d = 0."""
    e = bm.exp_neg(-k * abs(d))
    return 1.0 / (1.0 + e) if d >= 0.0 else e / (1.0 + e)


@kernel
def _pblk_probit(d0: float, gx: float, gy: float, pxx: float, pxy: float, pyy: float, k: float) -> float:
    """Probit form of Eq. 18 (3.3 item 2): d linearised as d0 + g^T (x - mu), x ~ N(mu, P)."""
    sd2 = max(gx * gx * pxx + 2.0 * gx * gy * pxy + gy * gy * pyy, 0.0)
    return _p_ord(d0, k / math.sqrt(1.0 + math.pi * k * k * sd2 / 8.0))


@kernel
def _blk(rk: float, rc: float, uxk: float, uyk: float, uxc: float, uyc: float, k: float, inv_diag: float,
         pxx: float, pxy: float, pyy: float, near: float) -> float:  # fmt: skip
    """B[k, c] = P(cell k blocks cell c) inside the band: probit Pblk where (r_k + r_c) / 2 <= near, else
    P_ord at the nominal pose. u = unit vectors sensor -> cell; g = (u_k - u_c) / (s sqrt 2)."""
    f = 1.0 if rk + rc <= 2.0 * near else 0.0
    return _pblk_probit((rc - rk) * inv_diag, (uxk - uxc) * inv_diag, (uyk - uyc) * inv_diag,
                        f * pxx, f * pxy, f * pyy, k)  # fmt: skip


@kernel
def _quad_max(m: float, rho: float, delta: float, hw: float) -> float:
    """max of m + rho cos(x) over x in [delta - hw, delta + hw] (rho >= 0)."""
    d = abs(math.atan2(math.sin(delta), math.cos(delta)))
    return m + rho * (1.0 if d <= hw else math.cos(d - hw))


@kernel
def _rings(half: float, reach: float, th: float, sxx: float, sxy: float, syy: float, stt: float,
           ext2: float, cap: float, rad: np.ndarray, hh: np.ndarray) -> int:  # fmt: skip
    """Rings [rad[j-1], rad[j]) covering the expanded cone, each with a bound hh[j] on its half-angle.

    On ring j, tau^2 <= s_tt + lat_j / max(r_j, 0.3)^2 with lat_j the largest u_perp^T S u_perp over the
    directions the ring can hold: lambda_max(S) first, then (twice) over the wedge that bound allows.
    ``ext2`` bounds the bearing variance delta^2 / 3 of a footprint cell's own extent; no ring's
    half-angle exceeds ``cap``.
    """
    m, rho = 0.5 * (sxx + syy), math.hypot(0.5 * (sxx - syy), sxy)
    if m + rho <= 0.0:
        rad[0] = reach
        hh[0] = min(half + 2.0 * math.sqrt(stt + ext2), cap)
        return 1
    # u_perp^T S u_perp = m - rho cos(2 psi - 2 psi0) = m + rho cos(2 psi - 2 psi0 - pi).
    delta = 2.0 * th - math.atan2(sxy, 0.5 * (sxx - syy)) - math.pi
    n = 0
    r_in, r_out = 0.0, _R_FLOOR
    while True:
        f2 = max(r_in, _R_FLOOR) ** 2
        h = min(half + 2.0 * math.sqrt(stt + ext2 + (m + rho) / f2), cap)
        for _ in range(2):
            h = min(half + 2.0 * math.sqrt(stt + ext2 + _quad_max(m, rho, delta, 2.0 * h) / f2), h)
        hh[n] = h
        rad[n] = min(r_out, reach)
        n += 1
        if r_out >= reach or n == rad.shape[0]:
            break
        r_in, r_out = r_out, _RING_RATIO * r_out
    rad[n - 1] = reach
    return n


@kernel
def _reach_unc(rng: float, echo: bool, rmin: float, rmax: float, res_m: float, v0: float, lam: float,
               stt: float, params: np.ndarray) -> tuple[float, float, float]:  # fmt: skip
    """(outer radius of the expanded footprint's cell centres, -1 if the reading is skipped; a bound ext2
    on a footprint cell's bearing variance from its own extent; the cap on the rings' half-angles).

    At zero covariance this is the conventional kernel's footprint (kernels._reading_reach)."""
    if (not echo) or rng >= rmax:
        if params[P_NO_ECHO_FREE] != 0.0:
            return float(params[P_FREE_RANGE_FRAC] * rmax), 0.0, math.pi
        return -1.0, 0.0, math.pi
    e_max = res_m * _SQRT1_2
    sig = sigma_r(rng, params)
    win = params[P_WINDOW_SIGMAS] * math.sqrt(sig * sig + v0 + lam)
    r_near = max(rng - win - e_max, rmin, 0.5 * res_m)
    ext2 = e_max * e_max / (3.0 * r_near * r_near)
    cap = HALF_MAX if (stt <= 0.0 and lam <= 0.0) else math.pi
    return float(rng + win + e_max), ext2, cap


@kernel
def _rings_box(sx: float, sy: float, th: float, rad: np.ndarray, hh: np.ndarray, nr: int,
               res_m: float) -> tuple[int, int, int, int]:  # fmt: skip
    ix0, iy0, ix1, iy1 = sector_cells(sx, sy, th, hh[0] + _MARGIN, rad[0] + _MARGIN, res_m)
    for j in range(1, nr):
        a, b, c, d = sector_cells(sx, sy, th, hh[j] + _MARGIN, rad[j] + _MARGIN, res_m)
        ix0, iy0, ix1, iy1 = min(ix0, a), min(iy0, b), max(ix1, c), max(iy1, d)
    return ix0, iy0, ix1, iy1


@release_kernel
def _footprint_bboxes_unc(
    res_m: float, poses: np.ndarray, ranges: np.ndarray, echo: np.ndarray, beam_width_rad: np.ndarray,
    rmin: np.ndarray, rmax: np.ndarray, unc: np.ndarray, params: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """(n, 5) int64 boxes of the expanded footprints, in the layout of kernels._footprint_bboxes."""
    n = poses.shape[0]
    out = np.zeros((n, 5), dtype=np.int64)
    rad, hh = np.empty(_MAX_RINGS), np.empty(_MAX_RINGS)
    for k in range(n):
        reach, ext2, cap = _reach_unc(ranges[k], echo[k] != 0, rmin[k], rmax[k], res_m, unc[k, U_V0],
                                      unc[k, U_LAM], unc[k, U_STT], params)  # fmt: skip
        if reach >= 0.0:
            nr = _rings(0.5 * beam_width_rad[k], reach, poses[k, 2], unc[k, U_SXX], unc[k, U_SXY], unc[k, U_SYY],
                        unc[k, U_STT], ext2, cap, rad, hh)  # fmt: skip
            box = _rings_box(poses[k, 0], poses[k, 1], poses[k, 2], rad, hh, nr, res_m)
            out[k, 0], out[k, 1], out[k, 2], out[k, 3] = box
            out[k, 4] = 1
    return out


@njit(inline="always")
def _cell_class(
    dx: float, dy: float, r2: float, r: float, phi: float, half: float, rin2: float, rng: float,
    rcoll2: float, free2: float, has_echo: bool, sxx: float, sxy: float, syy: float, stt: float, v0: float,
    sig_r2: float, ws2: float, half_cell: float, cap: float,
) -> tuple[float, float, float, float]:  # fmt: skip
    """(class, tau^2, sigma_k^2, e) of one cell; see ``_seg_expanded``."""
    ir2 = 1.0 / max(r2, 1e-300)
    xx, xy, yy = dx * dx, dx * dy, dy * dy
    var_r = max((sxx * xx + 2.0 * sxy * xy + syy * yy) * ir2, 0.0) + v0
    lat = max((sxx * yy - 2.0 * sxy * xy + syy * xx) * ir2, 0.0)
    tau2 = stt + lat * min(ir2, 1.0 / (_R_FLOOR * _R_FLOOR))
    sig2 = sig_r2 + var_r
    e = bm.cell_extent(dx, dy, r, half_cell)
    near = r2 >= rin2
    dphi = phi - half
    cone = ((dphi <= 0.0) | (dphi * dphi <= 4.0 * tau2)) & near
    if not has_echo:
        return (1.0 if (cone & (r + e < free2)) else 0.0), tau2, sig2, e
    wk2 = ws2 * sig2
    lo, hi = r - e - rng, r + e - rng  # the cell's range extent relative to R
    empty = cone & (hi < 0.0) & (hi * hi > wk2)
    sd2 = tau2 + e * e * ir2 * (1.0 / 3.0)
    meets = ((lo <= 0.0) | (lo * lo <= wk2)) & ((hi >= 0.0) | (hi * hi <= wk2))
    band = near & (phi <= cap) & ((dphi <= 0.0) | (dphi * dphi <= 4.0 * sd2)) & meets & (not empty)
    # Empty cells nearer than r_coll precede every w > 0 cell by more than the soft band: shortcut. The
    # others are evaluated with the band and carry no weight (marked by a negative sigma^2).
    cls = 1.0 if (empty & (r2 < rcoll2)) else (2.0 if (band | empty) else 0.0)
    return cls, tau2, (sig2 if band else -1.0), e


@vec_kernel
def _seg_expanded(
    n: int, cls: np.ndarray, rr: np.ndarray, pp: np.ndarray, tt: np.ndarray, vv: np.ndarray, ee: np.ndarray,
    dx0: float, res_m: float, dy: float, c: float, s: float, wide: bool, half: float, rin2: float, rng: float,
    rcoll2: float, free2: float, has_echo: bool, sxx: float, sxy: float, syy: float, stt: float, v0: float,
    sig_r2: float, ws2: float, cap: float,
) -> None:  # fmt: skip
    """Membership of option B on a row slice: cls 0 outside F', 1 shortcut cell, 2 cell to evaluate;
    rr = r, pp = |phi|, tt = tau^2, vv = sigma_k^2 (negative: no weight), ee = the cell's half extent.
    Unless ``wide`` (a cell of the slice may lie in F' beyond |phi| = 66.8 deg) phi is clamped there,
    which saves the arctangent's range reduction. ``free2`` is the no-echo free radius (extent-based)."""
    half_cell = 0.5 * res_m
    if wide:
        for k in range(n):
            dx = dx0 + k * res_m
            dot = dx * c + dy * s
            crs = dy * c - dx * s
            r2 = dx * dx + dy * dy
            r = math.sqrt(r2)
            den = r + dot
            phi = 2.0 * _atan_pos(abs(crs) / den if den > 0.0 else 1e300)
            cls[k], tt[k], vv[k], ee[k] = _cell_class(dx, dy, r2, r, phi, half, rin2, rng, rcoll2, free2,
                                                      has_echo, sxx, sxy, syy, stt, v0, sig_r2, ws2, half_cell,
                                                      cap)  # fmt: skip
            rr[k] = r
            pp[k] = phi
    else:
        for k in range(n):
            dx = dx0 + k * res_m
            dot = dx * c + dy * s
            crs = dy * c - dx * s
            r2 = dx * dx + dy * dy
            r = math.sqrt(r2)
            den = r + dot
            phi = 2.0 * atan_small(min(abs(crs) / den if den > 0.0 else 1.0, _ATAN_T_MAX))
            cls[k], tt[k], vv[k], ee[k] = _cell_class(dx, dy, r2, r, phi, half, rin2, rng, rcoll2, free2,
                                                      has_echo, sxx, sxy, syy, stt, v0, sig_r2, ws2, half_cell,
                                                      cap)  # fmt: skip
            rr[k] = r
            pp[k] = phi


@njit(inline="always")
def _a_of(phi: float, half: float, tau2: float, e: float, r: float, a0: float, b: float, isp2: float) -> float:
    """P(H | o) = b + (a0 - b) x the beam's sensitivity over the cell, its bearing spread by tau^2 (3.4) and
    by its own extent (beam_model)."""
    return b + (a0 - b) * bm.angular_factor(phi, half, bm.angular_sd(e, r, tau2), isp2)


@vec_kernel
def _empty_a(phi: np.ndarray, tau2: np.ndarray, a: np.ndarray, a0: float, b: float, isp2: float) -> None:
    """a = P(H | o) of empty-region cells: the beam profile at the cell's centre bearing, convolved with
    N(0, tau^2) (3.4; the profile's Gaussian, uncut, so the closed form needs no Phi). At tau = 0 this is
    the conventional kernel's tabulated evidence."""
    for j in range(phi.shape[0]):
        k = 1.0 / (1.0 + tau2[j] * isp2)
        a[j] = b + (a0 - b) * math.sqrt(k) * bm.exp_neg(-0.5 * phi[j] * phi[j] * k * isp2)


@vec_kernel
def _band_terms_unc(
    r: np.ndarray, phi: np.ndarray, tau2: np.ndarray, v: np.ndarray, e: np.ndarray, lv: np.ndarray,
    a: np.ndarray, q: np.ndarray, w: np.ndarray, rng: float, half: float, a0: float, b: float, qmax: float,
    l0: float, isp2: float, isp2_band: float,
) -> None:  # fmt: skip
    """a, q = P(H | A) from the map's evidence lv under the sparse prior, and w = the reading's density
    for a halt at the cell with sigma^2 = v (0 where v < 0: an empty cell evaluated with the band)."""
    for j in range(r.shape[0]):
        vj = v[j]
        k = 1.0 / (1.0 + tau2[j] * isp2)
        a_centre = b + (a0 - b) * math.sqrt(k) * bm.exp_neg(-0.5 * phi[j] * phi[j] * k * isp2)
        # An empty cell evaluated with the band (soft orders) keeps its empty-region P(H | o) (_empty_a).
        aj = _a_of(phi[j], half, tau2[j], e[j], r[j], a0, b, isp2_band) if vj > 0.0 else a_centre
        a[j] = aj
        q[j] = min(b + (aj - b) * bm.occupancy(lv[j], l0), qmax)
        wj = bm.range_weight(r[j], e[j], rng, 1.0 / math.sqrt(max(vj, 1e-300)))
        w[j] = wj if vj > 0.0 else 0.0


@kernel
def _halting_lambda_perm(
    q: np.ndarray, a: np.ndarray, w: np.ndarray, b: float, perm: np.ndarray, n: int, lam: np.ndarray
) -> None:
    """kernels_common.halting_lambda_into (2.4) on cells taken in the order perm[:n]; lam[j] belongs to cell
    perm[j]. The passes are sequential, so reading through perm costs less than gathering first."""
    u = 0.0
    for j in range(n - 1, -1, -1):
        lam[j] = u
        i = perm[j]
        u = w[i] * q[i] + (1.0 - q[i]) * u
    s_k = 1.0
    e_k = 0.0
    for j in range(n):
        i = perm[j]
        u_k = lam[j]
        num = e_k + s_k * (a[i] * w[i] + (1.0 - a[i]) * u_k)
        den = e_k + s_k * (b * w[i] + (1.0 - b) * u_k)
        if den > 0.0:
            lam[j] = num / den
        else:
            lam[j] = np.inf if num > 0.0 else 1.0
        e_k += w[i] * s_k * q[i]
        s_k *= 1.0 - q[i]


@_sum_kernel
def _soft_lambda_into(
    r: np.ndarray, q: np.ndarray, a: np.ndarray, w: np.ndarray, ux: np.ndarray, uy: np.ndarray, n: int,
    b: float, k: float, inv_diag: float, band: float, pxx: float, pxy: float, pyy: float, near: float,
    lam: np.ndarray, work: np.ndarray,
) -> None:  # fmt: skip
    """lambda_i of Eq. 20 (3.6 steps 5-6, band-limited as in 3.7.1) for n cells sorted by r.

    B[k, c] = _blk(...) for |r_k - r_c| <= band, 1 for r_k < r_c - band, 0 for r_k > r_c + band.
    work: (4, >= n + 1) float64 scratch. 0/0 gives lambda = 1.
    """
    acc, wg, base, suf = work[0], work[1], work[2], work[3]
    acc[0] = 0.0
    for j in range(n):
        acc[j + 1] = acc[j] + _log_unit(1.0 - q[j])
    # Step 5 for c with w_c > 0: log G_c = (cells before the band) + (band cells, c excluded).
    lo = hi = 0
    top = -np.inf
    for c in range(n):
        if w[c] <= 0.0:
            continue
        while r[lo] < r[c] - band:
            lo += 1
        while hi < n and r[hi] <= r[c] + band:
            hi += 1
        rc, uxc, uyc = r[c], ux[c], uy[c]
        g = acc[lo]
        for j in range(lo, c):
            g += _log_unit(1.0 - q[j] * _blk(r[j], rc, ux[j], uy[j], uxc, uyc, k, inv_diag, pxx, pxy, pyy, near))
        for j in range(c + 1, hi):
            g += _log_unit(1.0 - q[j] * _blk(r[j], rc, ux[j], uy[j], uxc, uyc, k, inv_diag, pxx, pxy, pyy, near))
        wg[c] = math.log(w[c]) + g
        top = max(top, wg[c] + math.log(q[c]))
    if top == -np.inf:
        lam[:n] = 1.0
        return
    for c in range(n):
        wg[c] = math.exp(wg[c] - top) if w[c] > 0.0 else 0.0
        base[c] = q[c] * wg[c]
    acc[0] = 0.0
    for j in range(n):
        acc[j + 1] = acc[j] + base[j]
    suf[n] = 0.0
    for j in range(n - 1, -1, -1):
        suf[j] = suf[j + 1] + base[j]
    # Step 6: c before i's band do not see i (B = 0), c after it see i for sure (B = 1).
    lo = hi = 0
    for i in range(n):
        ri, uxi, uyi, ai, qi = r[i], ux[i], uy[i], a[i], q[i]
        while r[lo] < ri - band:
            lo += 1
        while hi < n and r[hi] <= ri + band:
            hi += 1
        num = acc[lo] + suf[hi] * (1.0 - ai) / (1.0 - qi)
        den = acc[lo] + suf[hi] * (1.0 - b) / (1.0 - qi)
        for c in range(lo, i):
            bic = _blk(ri, r[c], uxi, uyi, ux[c], uy[c], k, inv_diag, pxx, pxy, pyy, near)
            f = base[c] / (1.0 - qi * bic)
            num += f * (1.0 - ai * bic)
            den += f * (1.0 - b * bic)
        for c in range(i + 1, hi):
            bic = _blk(ri, r[c], uxi, uyi, ux[c], uy[c], k, inv_diag, pxx, pxy, pyy, near)
            f = base[c] / (1.0 - qi * bic)
            num += f * (1.0 - ai * bic)
            den += f * (1.0 - b * bic)
        num += wg[i] * ai
        den += wg[i] * b
        lam[i] = num / den if den > 0.0 else (np.inf if num > 0.0 else 1.0)


@release_kernel
def _update_uncertain(
    pool: np.ndarray, lut: np.ndarray, tx0: int, ty0: int, tile_cells: int, res_m: float,
    poses: np.ndarray, ranges: np.ndarray, echo: np.ndarray, beam_width_rad: np.ndarray,
    rmin: np.ndarray, rmax: np.ndarray, unc: np.ndarray, params: np.ndarray, opts: np.ndarray,
) -> int:  # fmt: skip
    """Expanded-footprint update (3.4-3.7) for every reading in order; returns the number of cell updates.

    One pass over the rows classifies each cell (cheap vector loop) and compacts F' into shortcut cells
    and cells to evaluate; the transcendental terms then run over the compacted arrays only. An echo
    without a w > 0 cell changes nothing; otherwise every lambda comes from the map as it was before the
    reading, and all updates are applied together.
    """
    tc = tile_cells
    _, wy0, _, wy1 = window_box(lut, tx0, ty0, tc)
    slices = np.empty((lut.shape[1], 4), dtype=np.int64)
    inv_res = 1.0 / res_m
    flat = pool.reshape(pool.size)
    lmax, a0, b, qmax = params[P_L_MAX], params[P_A0], params[P_B], params[P_Q_MAX]
    ws = params[P_WINDOW_SIGMAS]
    ws2 = ws * ws
    log1mb = math.log1p(-b)
    l0 = bm.prior_logit(params[P_SURFACE_PER_M], res_m)
    free_full, free_zero = params[P_FREE_FULL_M], params[P_FREE_ZERO_M]
    e_max = res_m * _SQRT1_2
    order = int(opts[O_ORDER])
    k_ord = opts[O_K]
    inv_diag = 1.0 / (res_m * math.sqrt(2.0))
    band = opts[O_BAND] * res_m * math.sqrt(2.0) if order != ORDER_HARD else 0.0
    near = opts[O_NEAR] if order == ORDER_SOFT_PBLK else -1.0
    cls, rr, pp, tt, vv, ee_ = np.empty(tc), np.empty(tc), np.empty(tc), np.empty(tc), np.empty(tc), np.empty(tc)
    rad, hh = np.empty(_MAX_RINGS), np.empty(_MAX_RINGS)
    ee = np.zeros((_MAX_RINGS, 2), dtype=np.int64)
    kk = np.zeros((_MAX_RINGS, 2))
    cap = 0
    br = bp = bt = bv = be = bl = ba = bq = bw = bx = by = ep = et = ev = np.empty(0)
    ea = np.empty(0)
    sr = sa = sq = sw = sx_ = sy_ = lam = np.empty(0)
    work = np.empty((4, 1))
    boff = eoff = perm = cnt = np.empty(0, dtype=np.int64)
    total = 0
    for k in range(poses.shape[0]):
        sx, sy, th = poses[k, 0], poses[k, 1], poses[k, 2]
        half = 0.5 * beam_width_rad[k]
        rng = ranges[k]
        v0, lam_s, stt = unc[k, U_V0], unc[k, U_LAM], unc[k, U_STT]
        sxx, sxy, syy = unc[k, U_SXX], unc[k, U_SXY], unc[k, U_SYY]
        reach, ext2, hcap = _reach_unc(rng, echo[k] != 0, rmin[k], rmax[k], res_m, v0, lam_s, stt, params)
        if reach < 0.0:
            continue
        has_echo = echo[k] != 0 and rng < rmax[k]
        c, s = math.cos(th), math.sin(th)
        nr = _rings(half, reach, th, sxx, sxy, syy, stt, ext2, hcap, rad, hh)
        for j in range(nr):
            ee[j, 0], kk[j, 0], ee[j, 1], kk[j, 1] = wedge(th, hh[j] + _MARGIN)
        rin2 = max(rmin[k] * rmin[k], 1e-300)  # a centre at the transducer has no direction
        _, by0, _, by1 = _rings_box(sx, sy, th, rad, hh, nr, res_m)
        sig_r2 = 0.0
        r_coll = 0.0
        if has_echo:
            sig = sigma_r(rng, params)
            sig_r2 = sig * sig
            r_coll = rng - ws * math.sqrt(sig_r2 + v0 + lam_s) - e_max
            # Every w > 0 cell lies at r >= r_coll, on a ring no wider than r_coll's: bound its u^T S u
            # over that ring's directions, not over all of them.
            j = 0
            while j < nr - 1 and rad[j] <= r_coll:
                j += 1
            hw = hh[j]
            for i in range(j + 1, nr):
                hw = max(hw, hh[i])
            var_max = _quad_max(0.5 * (sxx + syy), math.hypot(0.5 * (sxx - syy), sxy),
                                2.0 * th - math.atan2(sxy, 0.5 * (sxx - syy)), 2.0 * hw)  # fmt: skip
            r_coll = rng - ws * math.sqrt(sig_r2 + v0 + min(var_max, lam_s)) - e_max - band
            # Hard order: every empty cell takes (1 - a) / (1 - b), as in the conventional kernel.
            rcoll2 = np.inf if order == ORDER_HARD else (r_coll * r_coll if r_coll > 0.0 else -1.0)
            free2 = -1.0
            weight = 1.0
        else:
            rcoll2 = np.inf
            free2 = reach  # no echo: cells whose extent ends within the free range
            weight = params[P_FREE_WEIGHT]
        # Scratch bound: area + perimeter of the rings' sectors, doubled (the whole footprint).
        area = 0.0
        r_in = 0.0
        for j in range(nr):
            area += (hh[j] * (rad[j] ** 2 - r_in**2) * inv_res * inv_res
                     + (2.0 * (rad[j] - r_in) + 2.0 * hh[j] * (rad[j] + r_in)) * inv_res)  # fmt: skip
            r_in = rad[j]
        need = int(2.0 * area) + 64
        if need > cap:
            cap = max(need, 2 * cap)
            br, bp, bt, bv, bl = np.empty(cap), np.empty(cap), np.empty(cap), np.empty(cap), np.empty(cap)
            be = np.empty(cap)
            ea = np.empty(cap)
            ba, bq, bw, bx, by = np.empty(cap), np.empty(cap), np.empty(cap), np.zeros(cap), np.zeros(cap)
            ep, et, ev = np.empty(cap), np.empty(cap), np.empty(cap)
            sr, sa, sq, sw = np.empty(cap), np.empty(cap), np.empty(cap), np.empty(cap)
            sx_, sy_, lam = np.empty(cap), np.empty(cap), np.empty(cap)
            work = np.empty((4, cap + 1))
            boff, eoff, perm = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.int64)
            cnt = np.empty(cap + 1, np.int64)
        nb = ne = nw = 0
        for iy in range(max(by0, wy0), min(by1, wy1) + 1):
            dy = (iy + 0.5) * res_m - sy
            lo, hi = np.inf, -np.inf
            for j in range(nr):
                xa, xb = row_span(dy, rad[j] + _MARGIN, ee[j, 0], kk[j, 0], ee[j, 1], kk[j, 1])
                if xa <= xb:
                    lo, hi = min(lo, xa), max(hi, xb)
            ly = iy - iy // tc * tc
            for q in range(row_slices(iy, lo, hi, sx, inv_res, lut, tx0, ty0, tc, slices)):
                slot, pa, pb, ixa = slices[q, 0], slices[q, 1], slices[q, 2], slices[q, 3]
                dx0 = (ixa + 0.5) * res_m - sx
                # The slice's nearest cell to the sensor bounds its tau, hence its half-angle.
                xn = min(max(0.0, dx0), dx0 + (pb - pa) * res_m)
                r_n2 = max(xn * xn + dy * dy, _R_FLOOR**2)
                wide = half + 2.0 * math.sqrt(stt + ext2 + lam_s / r_n2) > _PHI_NARROW
                _seg_expanded(pb - pa + 1, cls, rr, pp, tt, vv, ee_, dx0, res_m, dy, c, s, wide, half, rin2,
                              rng, rcoll2, free2, has_echo, sxx, sxy, syy, stt, v0, sig_r2, ws2,
                              hcap)  # fmt: skip
                base = (slot * tc + ly) * tc + pa
                for j in range(pb - pa + 1):
                    cl = cls[j]
                    if cl == 1.0:
                        if ne < cap:
                            eoff[ne], ep[ne], et[ne] = base + j, pp[j], tt[j]
                            ne += 1
                    elif cl == 2.0 and nb < cap:
                        br[nb], bp[nb], bt[nb], bv[nb], be[nb] = rr[j], pp[j], tt[j], vv[j], ee_[j]
                        bl[nb] = flat[base + j]
                        if near > 0.0:  # unit vectors only for the probit Pblk (else bx, by stay 0)
                            inv_r = 1.0 / rr[j]
                            bx[nb], by[nb] = (dx0 + j * res_m) * inv_r, dy * inv_r
                        boff[nb] = base + j
                        nw += 1 if vv[j] > 0.0 else 0
                        nb += 1
        if has_echo and nw == 0:
            continue
        total += ne + nb
        isp2 = inv_sigma_phi2(params, beam_width_rad[k])
        _empty_a(ep[:ne], et[:ne], ea, a0, b, isp2)
        # Long echoes are often multipath: their free evidence falls with the echo's range.
        g_read = weight * bm.free_weight(rng if has_echo else reach, free_full, free_zero)
        empty_evidence_into(ea[:ne], ev, log1mb, g_read)
        for j in range(ne):
            flat[eoff[j]] = min(max(flat[eoff[j]] + ev[j], -lmax), lmax)
        if nb == 0:
            continue
        _band_terms_unc(br[:nb], bp[:nb], bt[:nb], bv[:nb], be[:nb], bl[:nb], ba, bq, bw, rng, half, a0, b, qmax, l0,
                        isp2, inv_sigma_phi2_band(params, beam_width_rad[k]))  # fmt: skip
        sort_band(br, bp, nb, max(r_coll, 0.0), reach, cnt, perm)
        if order == ORDER_HARD:
            _halting_lambda_perm(bq, ba, bw, b, perm, nb, lam)
        else:
            for j in range(nb):
                i = perm[j]
                sr[j], sa[j], sq[j], sw[j], sx_[j], sy_[j] = br[i], ba[i], bq[i], bw[i], bx[i], by[i]
            _soft_lambda_into(sr, sq, sa, sw, sx_, sy_, nb, b, k_ord, inv_diag, band, unc[k, U_PXX],
                              unc[k, U_PXY], unc[k, U_PYY], near, lam, work)  # fmt: skip
        log_lambda(lam[:nb])
        for j in range(nb):
            i = perm[j]
            # Empty cells evaluated with the band (soft orders) carry the reading's free weight too.
            lv = lam[j] * g_read if bv[i] < 0.0 else lam[j]
            flat[boff[i]] = min(max(bl[i] + lv, -lmax), lmax)
    return total
