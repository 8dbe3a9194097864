"""Numba helpers shared by the grid-update kernels (services/mapper/kernels.py, kernels_uncertain.py,
kernels_ir.py): the JIT flags, the libm-free math, the beam's noise terms, the cone's geometry on the grid
(sector box, wedge edges, row spans, tile slices of a row), the window plan, and the halting model's
cell order and S/E/U recursion (docs/algorithms.md §2.4).

Every function here is jitted and takes scalars and arrays only; none raises. A change here changes the
code of every kernel module that calls it, but the numba cache of a module does not track callees in
other modules: clear the caches of all three kernel modules after editing this file (or touch them).
"""

# ruff: noqa: PLR0917  (numba kernels: arrays and scalars in, positionally, as the callers pass them)

from __future__ import annotations

import math

import numpy as np
from numba import njit

from services.mapper.sensor_model import P_SIGMA_PHI_BAND_FRAC, P_SIGMA_PHI_FRAC, P_SIGMA_R_ABS, P_SIGMA_R_REL

# error_model="numpy": IEEE division (no ZeroDivisionError branch), which also lets LLVM vectorise.
# Called from Python, these keep the GIL: most calls take microseconds, and a thread that lets the GIL go
# waits up to the switch interval (1 ms under `sonarmap serve`) to get it back from a busy ingest or mapper
# thread. Entry points whose calls take long (the updates, per-reading footprint passes) are
# ``release_kernel``: they release it, so the kernel threads run beside the Python ones.
kernel = njit(cache=True, nogil=False, error_model="numpy")
# Cell loops also contract to FMA: still one deterministic code path (no reassociation).
vec_kernel = njit(cache=True, nogil=False, error_model="numpy", fastmath={"contract"})
release_kernel = njit(cache=True, nogil=True, error_model="numpy")
# Row segments are padded to multiples of this many cells so the vector loop has no scalar tail.
_PAD = 8
_SQRT2 = math.sqrt(2.0)
# Widest wedge of cell centres: keeps |phi| within the range of the rational arctangent (66.8 deg).
HALF_MAX = 1.16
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


@kernel
def atan_small(t: float) -> float:
    """atan(t) for 0 <= t <= 0.66 to 1 ulp (Cephes' rational form; no libm call, so loops vectorise)."""
    z = t * t
    p = (((_AP0 * z + _AP1) * z + _AP2) * z + _AP3) * z + _AP4
    q = ((((z + _AQ1) * z + _AQ2) * z + _AQ3) * z + _AQ4) * z + _AQ5
    return t + t * z * p / q


@kernel
def log_up(x: float) -> tuple[float, float]:
    """(m, k) with x = m 2^k and m > 1/sqrt2: the upward half of log_pos's range reduction (enough for x <= 1)."""
    m = x
    k = 0.0
    for j, sc, _inv in _LOG_STAGES:
        up = m * sc <= _SQRT2
        m = m * sc if up else m
        k = k - j if up else k
    return m, k


@kernel
def log_reduced(m: float, k: float) -> float:
    """ln(m 2^k) for m in (1/sqrt2, sqrt2]: the atanh series of m, plus k ln 2."""
    w = (m - 1.0) / (m + 1.0)
    w2 = w * w
    p = 1.0 / 19.0
    for c in (17.0, 15.0, 13.0, 11.0, 9.0, 7.0, 5.0, 3.0, 1.0):
        p = p * w2 + 1.0 / c
    return 2.0 * w * p + k * _LN2


@kernel
def log_pos(x: float) -> float:
    """ln x for 2^-31 < x < 2^31 to 1e-15: binary range reduction into (1/sqrt2, sqrt2], then atanh series."""
    m, k = log_up(x)
    for j, _sc, inv in _LOG_STAGES:
        down = m * inv > 0.5 * _SQRT2
        m = m * inv if down else m
        k = k + j if down else k
    return log_reduced(m, k)


@kernel
def sigma_r(range_m: float, params: np.ndarray) -> float:
    """sigma_n(R): the reading's range noise (the cell's own extent is modelled by beam_model)."""
    return float(params[P_SIGMA_R_REL] * range_m + params[P_SIGMA_R_ABS])


@kernel
def inv_sigma_phi2(params: np.ndarray, beam_width_rad: float) -> float:
    """1 / sigma_phi^2 of the empty region's beam profile (0: flat), as SonarModelParams.inv_sigma_phi2."""
    f = params[P_SIGMA_PHI_FRAC]
    return 0.0 if f == 0.0 else 1.0 / (f * beam_width_rad) ** 2


@kernel
def inv_sigma_phi2_band(params: np.ndarray, beam_width_rad: float) -> float:
    """1 / sigma_phi^2 of the occupied region's beam profile (0: flat)."""
    f = params[P_SIGMA_PHI_BAND_FRAC]
    return 0.0 if f == 0.0 else 1.0 / (f * beam_width_rad) ** 2


@kernel
def sector_cells(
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


@kernel
def union_box(boxes: np.ndarray, lo: int, hi: int) -> tuple[int, int, int, int, int]:
    """Union (ix0, iy0, ix1, iy1) and count of the live boxes in rows [lo, hi) of (n, 5) footprint boxes
    (kernels._footprint_bboxes: ix0, iy0, ix1, iy1, live)."""
    ix0 = iy0 = np.iinfo(np.int64).max
    ix1 = iy1 = np.iinfo(np.int64).min
    n = 0
    for k in range(lo, hi):
        if boxes[k, 4] == 1:
            ix0, iy0 = min(ix0, boxes[k, 0]), min(iy0, boxes[k, 1])
            ix1, iy1 = max(ix1, boxes[k, 2]), max(iy1, boxes[k, 3])
            n += 1
    return ix0, iy0, ix1, iy1, n


@kernel
def tiles_needed(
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


@kernel
def edge(nx: float, ny: float) -> tuple[int, float]:
    """Half-plane nx dx + ny dy >= 0 on a row: +1 -> dx >= k dy, -1 -> dx <= k dy, 0 -> no usable bound."""
    if nx > 1e-9:
        return 1, -ny / nx
    if nx < -1e-9:
        return -1, -ny / nx
    return 0, 0.0


@kernel
def wedge(th: float, hw: float) -> tuple[int, float, int, float]:
    """The two edge half-planes of a wedge of half-angle hw about th (none when hw >= pi/2)."""
    if hw >= 0.5 * math.pi:
        return 0, 0.0, 0, 0.0
    e1, k1 = edge(math.sin(th + hw), -math.cos(th + hw))
    e2, k2 = edge(-math.sin(th - hw), math.cos(th - hw))
    return e1, k1, e2, k2


@kernel
def row_span(dy: float, rout: float, e1: int, k1: float, e2: int, k2: float) -> tuple[float, float]:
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


@kernel
def cols(sx: float, lo: float, hi: float, inv_res: float, wx0: int, wx1: int) -> tuple[int, int]:
    """Window columns whose centres can lie in sx + [lo, hi] (floor/ceil absorb rounding of lo and hi)."""
    return (max(math.floor((sx + lo) * inv_res - 0.5), wx0),
            min(math.ceil((sx + hi) * inv_res - 0.5), wx1))  # fmt: skip


@kernel
def padded(a: int, b: int, tc: int) -> tuple[int, int]:
    """Local columns [a, b] of a tile row widened to a multiple of _PAD cells where the row allows."""
    n = (b - a + _PAD) // _PAD * _PAD
    if n >= tc:
        return 0, tc - 1
    if a + n - 1 < tc:
        return a, a + n - 1
    return tc - n, tc - 1


@kernel
def window_box(lut: np.ndarray, tx0: int, ty0: int, tc: int) -> tuple[int, int, int, int]:
    """Inclusive cell box (wx0, wy0, wx1, wy1) of a window whose slot table ``lut`` starts at tile (tx0, ty0)."""
    nty, ntx = lut.shape
    wx0, wy0 = tx0 * tc, ty0 * tc
    return wx0, wy0, wx0 + ntx * tc - 1, wy0 + nty * tc - 1


@kernel
def row_slices(
    iy: int, lo: float, hi: float, sx: float, inv_res: float, lut: np.ndarray, tx0: int, ty0: int, tc: int,
    out: np.ndarray,
) -> int:  # fmt: skip
    """The cone walk on one window row iy: the allocated tiles' column slices whose cell centres can lie in
    sx + [lo, hi] (lo > hi: none), each padded by ``padded``, into out[:n] as rows (slot, first local
    column a, last local column b, global column of a); returns n. ``out`` holds one row per window tile
    column (lut.shape[1]): a row meets each tile column once, left to right."""
    if lo > hi:
        return 0
    wx0, _, wx1, _ = window_box(lut, tx0, ty0, tc)
    ty = iy // tc
    ix, cb = cols(sx, lo, hi, inv_res, wx0, wx1)
    n = 0
    while ix <= cb:
        tx = ix // tc
        end = min(cb, tx * tc + tc - 1)
        slot = lut[ty - ty0, tx - tx0]
        if slot >= 0:
            a, b = padded(ix - tx * tc, end - tx * tc, tc)
            out[n, 0], out[n, 1], out[n, 2], out[n, 3] = slot, a, b, tx * tc + a
            n += 1
        ix = end + 1
    return n


@kernel
def sort_band(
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


@kernel
def halting_lambda_into(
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


@kernel
def halting_lambda(q: np.ndarray, a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Allocating form of ``halting_lambda_into`` (the recursion the tests check against enumeration)."""
    lam = np.empty(q.shape[0], dtype=np.float64)
    halting_lambda_into(q, a, b, w, q.shape[0], lam)
    return lam


@vec_kernel
def empty_evidence_into(a: np.ndarray, out: np.ndarray, log1mb: float, weight: float) -> None:
    """Empty-region evidence weight x ln((1 - a) / (1 - b)) of the cells with P(H | o) = a."""
    for k in range(a.shape[0]):
        out[k] = weight * (log_pos(max(1.0 - a[k], 1e-9)) - log1mb)


@vec_kernel
def log_lambda(lam: np.ndarray) -> None:
    """lam <- ln lam in place (lam within [2^-30, 2^30] for valid params; clamped outside)."""
    for j in range(lam.shape[0]):
        lam[j] = log_pos(min(max(lam[j], _LAM_MIN), _LAM_MAX))
