"""The IR inverse model and the fused sonar+IR update (docs/algorithms.md §8.4): numba kernels, and the public
wrappers ``integrate_ir``, ``integrate_fused`` and ``integrate_cleared`` that check the input.

The private kernels take arrays in and write the tile pool in place, one reading after the other in the
order given; they never raise, and skip cells without a tile. The wrappers raise BadRequestError on bad
input, before anything is written; the caller holds the map's lock.

Rays are traced cell by cell (Amanatides-Woo DDA in cell units, ``_trace``): each cell a ray passes, with the
interval [t_in, t_out] (m) of the ray inside it.

IR ray model (8.4 a): every cell the axis passes before the one holding the hit point gets l_free, the hit
cell l_occ. A no-echo reading traces to r_max and gives every cell it passes (the last included)
w_ne l_free. Each cell is updated once per reading, then clamped to +-l_max.

Fused update (8.4 b), ``clear_m < 0``: one halting-model reading (2.2-2.4) at R = xhat, sigma_r = sigma_hat.

- Occupied weight only on cells the IR beam meets: the halting point lies at range ~ N(R, sigma_r^2)
  (truncated to R + W_f, W_f = window_sigmas sigma_r) in a direction uniform over the IR aperture. The
  aperture is sampled by K = 1 + 2 ceil(L tan(beta_ir / 2) / (s / 2)) rays traced to L = R + W_f (spacing
  <= s/2 at L, the axis included), and w_c = mean over the rays of the Gaussian mass of [t_in, t_out] in cell
  c: the probability that the surface lies in c. No s^2/12 term here: a narrow beam knows where along its
  axis the surface falls inside a cell (the wide cone's arc does not, 2.3).
- Footprint: the conventional kernel's (kernels.py, docs/sensor_model.md) with W = window_sigmas
  sigma: cone cells whose range extent ends before R - W (and nearer than every weighted cell) are the
  empty region and get (1 - a) / (1 - b) directly. The occupied-region cells and the weighted cells are
  sorted by (r, |phi|) and run through the S/E/U recursion, unweighted ones with w = 0.

Cleared-axis sonar update, ``clear_m >= 0`` (8.3: the gate failed with the IR seeing farther than the
sonar, so "IR for the narrow axis, sonar for the wider cone"): the conventional halting reading at the
sonar's R and sigma_n (the range weights of beam_model on the occupied region, as kernels.py),
except that the cells the IR beam meets before ``clear_m`` carry no occupied weight: the echo came from
elsewhere in the cone.

Either way, a reading with no weighted cell changes nothing (2.4). Clarity before speed: cone cells are
found by enumerating the reading's bounding box, with libm calls.
"""

# ruff: noqa: PLR0917  (numba kernels: arrays and scalars in, positionally, as the callers pass them)

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from schemas.grid import L_MAX
from services.mapper import beam_model as bm
from services.mapper.kernels_common import (
    HALF_MAX,
    halting_lambda_into,
    inv_sigma_phi2,
    inv_sigma_phi2_band,
    kernel,
    release_kernel,
)
from services.mapper.sensor_model import (
    MAX_BEAM_WIDTH_RAD,
    P_A0,
    P_B,
    P_FREE_FULL_M,
    P_FREE_ZERO_M,
    P_L_MAX,
    P_Q_MAX,
    P_SURFACE_PER_M,
    P_WINDOW_SIGMAS,
    SonarModelParams,
    packed_params,
)
from services.mapper.tiles import TileMap
from services.mapper.update import MAX_REACH_CELLS, as_echo_u8, as_float_array, check_positions, run_windows
from services.runtime.errors import BadRequestError

# Layout of the packed IR parameters (services.mapper.sensor_fusion.IRModelParams).
I_L_OCC = 0
I_L_FREE = 1
I_NO_ECHO_WEIGHT = 2
I_L_MAX = 3
I_SIZE = 4

_F64 = NDArray[np.float64]
_SQRT1_2 = 1.0 / math.sqrt(2.0)
_INV_SQRT3 = 1.0 / math.sqrt(3.0)


@kernel
def _cell_offset(ix: int, iy: int, lut: np.ndarray, tx0: int, ty0: int, tc: int) -> int:
    """Flat pool offset of cell (ix, iy), -1 if its tile is outside the window or not allocated."""
    tx = ix // tc - tx0
    ty = iy // tc - ty0
    if tx < 0 or ty < 0 or ty >= lut.shape[0] or tx >= lut.shape[1]:
        return -1
    slot = lut[ty, tx]
    if slot < 0:
        return -1
    return int((slot * tc + (iy - (ty + ty0) * tc)) * tc + (ix - (tx + tx0) * tc))


@kernel
def _trace(
    x_m: float, y_m: float, ang: float, length_m: float, res_m: float,
    cix: np.ndarray, ciy: np.ndarray, t_in: np.ndarray, t_out: np.ndarray,
) -> int:  # fmt: skip
    """Cells the ray from (x_m, y_m) at ``ang`` passes up to ``length_m``, in order, into the buffers
    (capacity >= 2 length / s + 4); t_in, t_out in metres (t_out of the last cell clipped to the length)."""
    x0, y0 = x_m / res_m, y_m / res_m
    length = length_m / res_m
    dx, dy = math.cos(ang), math.sin(ang)
    ix, iy = math.floor(x0), math.floor(y0)
    sx = 1 if dx > 0.0 else -1
    sy = 1 if dy > 0.0 else -1
    # Ray parameter (cells) at the next x and y cell boundaries, and between boundaries.
    tmx = ((ix + 1 - x0) / dx if dx > 0.0 else (x0 - ix) / -dx) if dx != 0.0 else np.inf
    tmy = ((iy + 1 - y0) / dy if dy > 0.0 else (y0 - iy) / -dy) if dy != 0.0 else np.inf
    tdx = 1.0 / abs(dx) if dx != 0.0 else np.inf
    tdy = 1.0 / abs(dy) if dy != 0.0 else np.inf
    t = 0.0
    n = 0
    while n < cix.shape[0]:
        t_next = min(tmx, tmy)
        cix[n], ciy[n] = ix, iy
        t_in[n], t_out[n] = t * res_m, min(t_next, length) * res_m
        n += 1
        if t_next >= length:
            break
        t = t_next
        if tmx < tmy:
            ix += sx
            tmx += tdx
        else:
            iy += sy
            tmy += tdy
    return n


@release_kernel
def _update_ir(
    pool: np.ndarray, lut: np.ndarray, tx0: int, ty0: int, tile_cells: int, res_m: float,
    poses: np.ndarray, ranges: np.ndarray, echo: np.ndarray, rmax: np.ndarray, params: np.ndarray,
) -> int:  # fmt: skip
    """IR ray model for every reading in order; returns the number of cell updates."""
    flat = pool.reshape(pool.size)
    lmax = params[I_L_MAX]
    total = 0
    cap = 0
    cix = ciy = np.empty(0, np.int64)
    t_in = t_out = np.empty(0)
    for k in range(poses.shape[0]):
        hit = echo[k] != 0 and ranges[k] < rmax[k]
        length = ranges[k] if hit else rmax[k]
        need = int(2.0 * length / res_m) + 4
        if need > cap:
            cap = max(need, 2 * cap)
            cix, ciy, t_in, t_out = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap), np.empty(cap)
        n = _trace(poses[k, 0], poses[k, 1], poses[k, 2], length, res_m, cix, ciy, t_in, t_out)
        l_last = params[I_L_OCC] if hit else params[I_NO_ECHO_WEIGHT] * params[I_L_FREE]
        l_pass = params[I_L_FREE] if hit else l_last
        for j in range(n):
            off = _cell_offset(cix[j], ciy[j], lut, tx0, ty0, tile_cells)
            if off >= 0:
                flat[off] = min(max(flat[off] + (l_last if j == n - 1 else l_pass), -lmax), lmax)
                total += 1
    return total


@kernel
def _phi_cdf(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x * _SQRT1_2))


@kernel
def _beam_cells(
    sx: float, sy: float, th: float, length: float, ir_beam: float, res_m: float, rng: float, sig: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Cells (ix, iy) the IR beam meets up to ``length`` (K rays, module docstring) and their weight: the
    mean over the rays of the N(rng, sig^2) mass of [t_in, t_out], or with sig = 0 of its length."""
    half = 0.5 * ir_beam
    n_rays = 1 + 2 * math.ceil(max(length, 0.0) * math.tan(half) / (0.5 * res_m))
    cap = int(2.0 * max(length, 0.0) / res_m) + 4
    cix, ciy, t_in, t_out = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap), np.empty(cap)
    wx, wy, ww = np.empty(n_rays * cap, np.int64), np.empty(n_rays * cap, np.int64), np.empty(n_rays * cap)
    m = 0
    for j in range(n_rays if length > 0.0 else 0):
        n = _trace(sx, sy, th - half + ir_beam * j / (n_rays - 1), length, res_m, cix, ciy, t_in, t_out)
        for i in range(n):
            if sig > 0.0:
                mass = _phi_cdf((t_out[i] - rng) / sig) - _phi_cdf((t_in[i] - rng) / sig)
            else:
                mass = t_out[i] - t_in[i]
            if mass <= 0.0:
                continue
            e = 0
            while e < m and not (wx[e] == cix[i] and wy[e] == ciy[i]):
                e += 1
            if e == m:
                wx[m], wy[m], ww[m] = cix[i], ciy[i], 0.0
                m += 1
            ww[e] += mass / n_rays
    return wx[:m], wy[:m], ww[:m]


@kernel
def _insertion_order(r: np.ndarray, phi: np.ndarray, n: int) -> np.ndarray:
    """Stable order of the first n cells by (r, phi): generation order breaks the remaining ties."""
    perm = np.arange(n)
    for j in range(1, n):
        pj = perm[j]
        m = j - 1
        while m >= 0 and (r[perm[m]] > r[pj] or (r[perm[m]] == r[pj] and phi[perm[m]] > phi[pj])):
            perm[m + 1] = perm[m]
            m -= 1
        perm[m + 1] = pj
    return perm


@release_kernel
def _update_fused(
    pool: np.ndarray, lut: np.ndarray, tx0: int, ty0: int, tile_cells: int, res_m: float,
    poses: np.ndarray, ranges: np.ndarray, sigmas: np.ndarray, sonar_beam: np.ndarray, ir_beam: np.ndarray,
    rmin: np.ndarray, clear_m: np.ndarray, params: np.ndarray,
) -> int:  # fmt: skip
    """Fused (clear_m < 0) or cleared-axis halting updates (module docstring) for every reading in order;
    returns the number of cell updates."""
    flat = pool.reshape(pool.size)
    lmax, a0, b, qmax, ws = params[P_L_MAX], params[P_A0], params[P_B], params[P_Q_MAX], params[P_WINDOW_SIGMAS]
    l0 = bm.prior_logit(params[P_SURFACE_PER_M], res_m)
    free_full, free_zero = params[P_FREE_FULL_M], params[P_FREE_ZERO_M]
    e_max = res_m * _SQRT1_2
    total = 0
    for k in range(poses.shape[0]):
        sx, sy, th = poses[k, 0], poses[k, 1], poses[k, 2]
        c, s = math.cos(th), math.sin(th)
        rng, sig = ranges[k], sigmas[k]
        win = ws * sig
        reach = rng + win + e_max
        half = 0.5 * sonar_beam[k]
        isp2, isp2_band = inv_sigma_phi2(params, sonar_beam[k]), inv_sigma_phi2_band(params, sonar_beam[k])
        hw = min(half + 2.0 * _INV_SQRT3 * e_max / max(rng - win - e_max, rmin[k], 0.5 * res_m), HALF_MAX)
        cleared = clear_m[k] >= 0.0
        if cleared:
            wx, wy, ww = _beam_cells(sx, sy, th, min(clear_m[k], reach), ir_beam[k], res_m, 0.0, 0.0)
        else:
            wx, wy, ww = _beam_cells(sx, sy, th, rng + ws * sig, ir_beam[k], res_m, rng, sig)
        ix0, ix1 = math.floor((sx - reach) / res_m) - 1, math.floor((sx + reach) / res_m) + 1
        iy0, iy1 = math.floor((sy - reach) / res_m) - 1, math.floor((sy + reach) / res_m) + 1
        # Empty region: nearer than every weighted cell too (those may lie outside the cone's box when the
        # cone is tiny, or nearer than R - W when sigma is large: both join in).
        r_w = np.inf
        r_hi = reach  # farthest footprint centre
        for e in range(wx.shape[0] if not cleared else 0):
            ix0, ix1 = min(ix0, wx[e]), max(ix1, wx[e])
            iy0, iy1 = min(iy0, wy[e]), max(iy1, wy[e])
            ex, ey = (wx[e] + 0.5) * res_m - sx, (wy[e] + 0.5) * res_m - sy
            r_w = min(r_w, math.sqrt(ex * ex + ey * ey))
            r_hi = max(r_hi, math.sqrt(ex * ex + ey * ey))
        cap = (ix1 - ix0 + 1) * (iy1 - iy0 + 1)
        e_off, e_a, e_r, e_l = np.empty(cap, np.int64), np.empty(cap), np.empty(cap), np.empty(cap)
        b_off = np.empty(cap, np.int64)
        b_r, b_phi, b_a, b_w = np.empty(cap), np.empty(cap), np.empty(cap), np.empty(cap)
        ne = nb = 0
        w_sum = 0.0
        for iy in range(iy0, iy1 + 1):
            for ix in range(ix0, ix1 + 1):
                dx, dy = (ix + 0.5) * res_m - sx, (iy + 0.5) * res_m - sy
                r = math.sqrt(dx * dx + dy * dy)
                if r > r_hi:
                    continue
                listed = False
                w = 0.0
                for e in range(wx.shape[0]):
                    if wx[e] == ix and wy[e] == iy:
                        listed, w = True, ww[e]
                phi = abs(math.atan2(dy * c - dx * s, dx * c + dy * s))
                ext = bm.cell_extent(dx, dy, r, 0.5 * res_m)
                sd = bm.angular_sd(ext, r, 0.0)
                near = r > 0.0 and r >= rmin[k] and r <= reach and phi <= hw
                in_cone = near and phi <= half
                empty = in_cone and r + ext < rng - win
                band = near and phi <= half + 2.0 * sd and not empty and r + ext >= rng - win and r - ext <= rng + win
                if cleared:  # the sonar's own weights, except on the cells the IR beam saw clear
                    w = 0.0 if (listed or not band) else bm.range_weight(r, ext, rng, 1.0 / sig)
                    if not (empty or band):
                        continue
                else:
                    empty = empty and not listed and r < r_w
                    if not (empty or band or w > 0.0):
                        continue
                off = _cell_offset(ix, iy, lut, tx0, ty0, tile_cells)
                if off < 0:
                    continue
                if empty:  # the empty region's P(H | o): the profile at the centre (kernels._empty_evidence)
                    a = b + (a0 - b) * math.exp(-0.5 * phi * phi * isp2)
                    e_off[ne], e_a[ne], e_r[ne], e_l[ne] = off, a, r, flat[off]
                    ne += 1
                    continue
                a = b + (a0 - b) * bm.angular_factor(phi, half, sd, isp2_band)
                b_off[nb], b_r[nb], b_phi[nb], b_a[nb], b_w[nb] = off, r, phi, a, w
                w_sum += w
                nb += 1
        if w_sum <= 0.0:
            continue
        g_read = bm.free_weight(rng, free_full, free_zero)
        for j in range(ne):
            ev = g_read * (math.log1p(-e_a[j]) - math.log1p(-b))
            flat[e_off[j]] = min(max(e_l[j] + ev, -lmax), lmax)
        perm = _insertion_order(b_r, b_phi, nb)
        q, a_s, w_s, lam, old = np.empty(nb), np.empty(nb), np.empty(nb), np.empty(nb), np.empty(nb)
        b_s = np.full(nb, b)
        for j in range(nb):
            i = perm[j]
            old[j] = flat[b_off[i]]
            a_s[j], w_s[j] = b_a[i], b_w[i]
            q[j] = min(a_s[j] * bm.occupancy(old[j], l0) + b * (1.0 - bm.occupancy(old[j], l0)), qmax)
        halting_lambda_into(q, a_s, b_s, w_s, nb, lam)
        for j in range(nb):
            lv = math.log(min(max(lam[j], 2.0**-30), 2.0**30))
            flat[b_off[perm[j]]] = min(max(old[j] + lv, -lmax), lmax)
        total += ne + nb
    return total


# --- public wrappers: check the input, own the arrays ------------------------------------------------


@dataclass(frozen=True)
class IRModelParams:
    """IR ray model (8.4 a): l_occ at the hit cell, l_free along the axis before it, no-echo readings free
    to r_max at ``no_echo_weight`` l_free; log-odds clamped to +-l_max."""

    l_occ: float = math.log(0.8 / 0.2)
    l_free: float = math.log(0.3 / 0.7)
    no_echo_weight: float = 0.5
    l_max: float = L_MAX

    def __post_init__(self) -> None:
        vals = (self.l_occ, self.l_free, self.no_echo_weight, self.l_max)
        if not all(math.isfinite(v) for v in vals):
            msg = "invalid IRModelParams: every value must be finite"
            raise BadRequestError(msg)
        if not (self.l_free <= 0.0 <= self.l_occ and 0.0 <= self.no_echo_weight <= 1.0 and 0 < self.l_max <= 50):
            msg = "invalid IRModelParams: need l_free <= 0 <= l_occ, no_echo_weight in [0, 1], l_max in (0, 50]"
            raise BadRequestError(msg)

    def packed(self) -> _F64:
        out = np.empty(I_SIZE)
        out[I_L_OCC] = self.l_occ
        out[I_L_FREE] = self.l_free
        out[I_NO_ECHO_WEIGHT] = self.no_echo_weight
        out[I_L_MAX] = self.l_max
        return out


def _poses(sensor_poses: ArrayLike, resolution_m: float) -> _F64:
    try:
        poses = np.ascontiguousarray(np.asarray(sensor_poses, dtype=np.float64))
    except (TypeError, ValueError) as exc:
        msg = f"sensor_poses must be numeric: {exc}"
        raise BadRequestError(msg) from exc
    if poses.ndim != 2 or poses.shape[1] != 3:
        msg = f"sensor_poses must have shape (n, 3) [x_m, y_m, yaw_rad], got {poses.shape}"
        raise BadRequestError(msg)
    if not np.isfinite(poses).all():
        msg = "sensor_poses must be finite"
        raise BadRequestError(msg)
    check_positions(poses, resolution_m)
    return poses


def _boxes(poses: _F64, reach: _F64, res: float) -> NDArray[np.int64]:
    """(n, 5) cell boxes [ix0, iy0, ix1, iy1, live] of the squares sensor +- reach (one cell slack)."""
    out = np.empty((poses.shape[0], 5), dtype=np.int64)
    out[:, 0] = np.floor((poses[:, 0] - reach) / res) - 1
    out[:, 1] = np.floor((poses[:, 1] - reach) / res) - 1
    out[:, 2] = np.floor((poses[:, 0] + reach) / res) + 1
    out[:, 3] = np.floor((poses[:, 1] + reach) / res) + 1
    out[:, 4] = 1
    return out


def integrate_ir(
    tilemap: TileMap,
    sensor_poses: ArrayLike,
    ranges_m: ArrayLike,
    echo: ArrayLike,
    max_range_m: ArrayLike,
    params: IRModelParams,
) -> int:
    """Integrate n IR readings, in order, with the ray model (8.4 a); return the number of cell updates.

    sensor_poses (n, 3) [x_m, y_m, yaw_rad]; ranges_m (n,); echo (n,) bool (False: nothing within
    max_range_m, the range is ignored); max_range_m scalar or (n,). An echo at or beyond max_range_m
    counts as no echo. Raises BadRequestError on bad input, before anything is written.
    """
    if not isinstance(params, IRModelParams):
        msg = f"params must be IRModelParams, got {type(params).__name__}"
        raise BadRequestError(msg)
    poses = _poses(sensor_poses, tilemap.resolution_m)
    n = poses.shape[0]
    echo_u8 = as_echo_u8(echo, n)
    ranges = as_float_array("ranges_m", ranges_m, n)
    rmax = as_float_array("max_range_m", max_range_m, n)
    res = tilemap.resolution_m
    ranges = np.where(echo_u8 != 0, ranges, 0.0)
    if not (np.isfinite(ranges).all() and (ranges >= 0.0).all()):
        msg = "ranges_m of readings with an echo must be finite and >= 0"
        raise BadRequestError(msg)
    if not (np.isfinite(rmax).all() and (rmax > 0.0).all() and (rmax <= MAX_REACH_CELLS * res).all()):
        msg = f"max_range_m must be finite, > 0 and reach at most {MAX_REACH_CELLS} cells"
        raise BadRequestError(msg)
    if n == 0:
        return 0
    packed = params.packed()
    boxes = _boxes(poses, np.minimum(np.where(echo_u8 != 0, ranges, rmax), rmax), res)

    def call(pool: NDArray[np.float32], lut: NDArray[np.int32], tx0: int, ty0: int, lo: int, hi: int) -> int:
        return int(_update_ir(pool, lut, tx0, ty0, tilemap.tile_cells, res, poses[lo:hi], ranges[lo:hi],
                              echo_u8[lo:hi], rmax[lo:hi], packed))  # fmt: skip

    return run_windows(tilemap, boxes, call)


def _halting_readings(
    tilemap: TileMap, poses: _F64, rng: _F64, sig: _F64, beam: _F64, ir_beam: _F64,
    rmin: _F64, rmax: _F64, clear: _F64, params: SonarModelParams,
) -> int:  # fmt: skip
    """Check and run the fused / cleared-axis kernel; readings at or beyond max_range_m are skipped."""
    res = tilemap.resolution_m
    checks = (
        (np.isfinite(rng) & (rng >= 0.0), "ranges must be finite and >= 0"),
        (np.isfinite(sig) & (sig > 0.0), "sigmas must be finite and > 0"),
        ((beam > 0.0) & (beam <= MAX_BEAM_WIDTH_RAD), "sonar_beam_rad must be in (0, 120 deg]"),
        ((ir_beam > 0.0) & (ir_beam <= beam), "ir_beam_rad must be in (0, sonar_beam_rad]"),
        ((rmin >= 0.0) & (rmin < rmax) & np.isfinite(rmax), "need finite 0 <= min_range_m < max_range_m"),
        (rmax <= MAX_REACH_CELLS * res, f"max_range_m reaches more than {MAX_REACH_CELLS} cells"),
        (np.isfinite(clear), "ir_clear_m must be finite"),
    )
    for ok, what in checks:
        if not np.all(ok):
            raise BadRequestError(what)
    keep = np.flatnonzero(rng < rmax)
    if keep.size == 0:
        return 0
    p, r, sg, bm, ib, rn, cl = (np.ascontiguousarray(a[keep]) for a in (poses, rng, sig, beam, ir_beam, rmin, clear))
    packed = packed_params(params)
    boxes = _boxes(p, r + params.window_sigmas * sg + res, res)

    def call(pool: NDArray[np.float32], lut: NDArray[np.int32], tx0: int, ty0: int, lo: int, hi: int) -> int:
        return int(_update_fused(pool, lut, tx0, ty0, tilemap.tile_cells, res, p[lo:hi], r[lo:hi], sg[lo:hi],
                                 bm[lo:hi], ib[lo:hi], rn[lo:hi], cl[lo:hi], packed))  # fmt: skip

    return run_windows(tilemap, boxes, call)


def _check_params(params: SonarModelParams) -> None:
    if not isinstance(params, SonarModelParams):
        msg = f"params must be SonarModelParams, got {type(params).__name__}"
        raise BadRequestError(msg)


def integrate_fused(
    tilemap: TileMap,
    sensor_poses: ArrayLike,
    fused_range_m: ArrayLike,
    fused_sigma_m: ArrayLike,
    sonar_beam_rad: ArrayLike,
    ir_beam_rad: ArrayLike,
    min_range_m: ArrayLike,
    max_range_m: ArrayLike,
    params: SonarModelParams,
) -> int:
    """One halting-model update per fused pair (8.4 b, kernels_ir.py); return the number of cell updates.

    sensor_poses (n, 3) of the pairs (the IR's pose: the narrow beam's axis); fused_range_m, fused_sigma_m
    (n,) from ``inverse_variance`` or ``covariance_intersection``; sonar_beam_rad, ir_beam_rad (full
    apertures, ir <= sonar), min_range_m, max_range_m: scalars or (n,). A fused range at or beyond
    max_range_m is no echo and is skipped. Raises BadRequestError on bad input, before anything is written.
    """
    _check_params(params)
    poses = _poses(sensor_poses, tilemap.resolution_m)
    n = poses.shape[0]
    return _halting_readings(
        tilemap, poses, as_float_array("fused_range_m", fused_range_m, n),
        as_float_array("fused_sigma_m", fused_sigma_m, n), as_float_array("sonar_beam_rad", sonar_beam_rad, n),
        as_float_array("ir_beam_rad", ir_beam_rad, n),
        as_float_array("min_range_m", min_range_m, n), as_float_array("max_range_m", max_range_m, n), np.full(n, -1.0),
        params,
    )  # fmt: skip


def integrate_cleared(
    tilemap: TileMap,
    sensor_poses: ArrayLike,
    ranges_m: ArrayLike,
    sonar_beam_rad: ArrayLike,
    ir_beam_rad: ArrayLike,
    ir_clear_m: ArrayLike,
    min_range_m: ArrayLike,
    max_range_m: ArrayLike,
    params: SonarModelParams,
) -> int:
    """Sonar halting updates whose occupied weight spares the cells the co-located IR beam saw clear up to
    ir_clear_m (>= 0; 0 gives the conventional update); return the number of cell updates.

    sensor_poses (n, 3) of the sonars (the IR is co-located); ranges_m (n,) echoes (one at or beyond
    max_range_m is skipped); the other arguments scalars or (n,). sigma_r is the sonar model's
    (``params.sigma_r_m``). Raises BadRequestError on bad input, before anything is written.
    """
    _check_params(params)
    poses = _poses(sensor_poses, tilemap.resolution_m)
    n = poses.shape[0]
    rng = as_float_array("ranges_m", ranges_m, n)
    clear = as_float_array("ir_clear_m", ir_clear_m, n)
    if not np.all(clear >= 0.0):
        msg = "ir_clear_m must be >= 0"
        raise BadRequestError(msg)
    sig = params.sigma_r_rel * np.abs(rng) + params.sigma_r_abs_m
    return _halting_readings(
        tilemap, poses, rng, np.maximum(sig, 1e-12), as_float_array("sonar_beam_rad", sonar_beam_rad, n),
        as_float_array("ir_beam_rad", ir_beam_rad, n), as_float_array("min_range_m", min_range_m, n),
        as_float_array("max_range_m", max_range_m, n), clear, params,
    )  # fmt: skip
