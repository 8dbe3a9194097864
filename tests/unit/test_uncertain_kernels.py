"""The position-uncertainty kernels (docs/sensor_model.md) against slow, obviously correct twins written here.

Twins: brute-force enumeration of all 2^N occupancy configurations; Eq. 20 evaluated literally; the
O(|F|M) incremental form of Eq. 20 with a full B matrix; a dense-grid twin of the whole update that
enumerates a square box around the sensor, computes each cell's terms with libm, and evaluates the
occupied region (and, under a soft order, the whole footprint) without any shortcut.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from services.runtime.errors import BadRequestError
from services.runtime.geometry import K2_90
from services.mapper import kernels_common
from services.mapper import kernels_uncertain as ku
from services.mapper.sensor_model import SonarModelParams
from services.mapper.tiles import TileMap
from services.mapper.update import integrate_readings
from services.mapper.update_uncertain import (
    BAND_DIAGONALS,
    KAPPA,
    PBLK_NEAR_M,
    Ordering,
    UncertainModel,
    integrate_mapper_readings,
    integrate_readings_uncertain,
    uncertainty_terms,
)
from tests.unit.test_kernels import twin_cell_terms, twin_free_weight, twin_range_weight

K = 5.091

# --- cell ordering: P_ord and the probit Pblk -----------------------------------------------------------


def test_p_ord_symmetry_and_table() -> None:
    d = np.linspace(-3.0, 3.0, 601)
    p = np.array([ku._p_ord(x, K) for x in d])
    q = np.array([ku._p_ord(-x, K) for x in d])
    np.testing.assert_allclose(p + q, 1.0, atol=2e-16)
    np.testing.assert_allclose(p, 1.0 / (1.0 + np.exp(-K * d)), rtol=1e-13)
    table = {0.0: 0.5, 0.1: 0.625, 0.2: 0.735, 0.3: 0.822, 0.5: 0.927, 0.75: 0.979, 1.0: 0.994, 1.5: 0.9995}
    for x, v in table.items():
        assert ku._p_ord(x, K) == pytest.approx(v, abs=6e-4)
    assert ku._p_ord(0.0, K) == 0.5


def _unit(c: np.ndarray, mu: np.ndarray) -> tuple[float, float, float]:
    v = c - mu
    r = float(np.hypot(*v))
    return r, v[0] / r, v[1] / r


@pytest.mark.parametrize(
    ("mu", "cov", "ca", "cb"),
    [
        ((0.0, 0.0), [[0.01, 0.0], [0.0, 0.01]], (0.5, 0.1), (0.55, -0.25)),
        ((0.1, -0.05), [[0.01, 0.004], [0.004, 0.004]], (0.625, 0.375), (0.875, 0.125)),
        ((0.0, 0.0), [[0.0225, -0.005], [-0.005, 0.01]], (0.25, 0.6), (0.3, 0.35)),
        ((0.0, 0.0), [[0.0025, 0.0], [0.0, 0.0025]], (0.8, 0.0), (0.7, 0.45)),
    ],
)
def test_probit_pblk_matches_monte_carlo_of_eq18(mu: tuple, cov: list, ca: tuple, cb: tuple) -> None:
    """Pblk(A blocks B) = E[P_ord(A, B, x)], x ~ N(mu, Sigma): the kernel's probit against 4e5 samples."""
    s = 0.25
    diag = s * math.sqrt(2.0)
    m, c_a, c_b, sig = np.array(mu), np.array(ca), np.array(cb), np.array(cov)
    rng = np.random.default_rng(5)
    x = rng.multivariate_normal(m, sig, 400_000)
    d = (np.hypot(*(x - c_b).T) - np.hypot(*(x - c_a).T)) / diag
    mc = float(np.mean(1.0 / (1.0 + np.exp(-K * d))))
    ra, uxa, uya = _unit(c_a, m)
    rb, uxb, uyb = _unit(c_b, m)
    probit = ku._blk(ra, rb, uxa, uya, uxb, uyb, K, 1.0 / diag, sig[0, 0], sig[0, 1], sig[1, 1], 10.0)
    nominal = ku._blk(ra, rb, uxa, uya, uxb, uyb, K, 1.0 / diag, sig[0, 0], sig[0, 1], sig[1, 1], -1.0)
    assert abs(probit - mc) <= 0.02
    assert abs(probit - mc) <= abs(nominal - mc) + 1e-3
    assert ku._p_ord((rb - ra) / diag, K) == nominal


# --- Eq. 20 against enumeration, and the incremental forms -------------------------------------------


def _blocks_hard(n: int) -> np.ndarray:
    """B[k, c] = P(k blocks c) for the order 0 < 1 < ... < n-1."""
    return np.triu(np.ones((n, n)), 1)


def _blocks_soft(r: np.ndarray, diag: float, band: float | None = None) -> np.ndarray:
    d = (r[None, :] - r[:, None]) / diag
    b = 1.0 / (1.0 + np.exp(-K * d))
    if band is not None:
        dr = r[None, :] - r[:, None]
        b = np.where(np.abs(dr) <= band, b, np.where(dr > 0.0, 1.0, 0.0))
    np.fill_diagonal(b, 0.0)
    return b


def _likelihood(h: np.ndarray, w: np.ndarray, blk: np.ndarray) -> float:
    """Eq. 20 literally for halting probabilities h: sum_c w_c h_c prod_{k != c} of
    (P(not H_k) (1 - Pblk(c, k)) + Pblk(c, k)), Pblk(c, k) = 1 - B[k, c]."""
    total = 0.0
    for c in range(h.shape[0]):
        f = 1.0
        for k in range(h.shape[0]):
            if k != c:
                pc = 1.0 - blk[k, c]
                f *= (1.0 - h[k]) * (1.0 - pc) + pc
        total += w[c] * h[c] * f
    return total


def _eq20_direct(q: np.ndarray, a: np.ndarray, b: np.ndarray, w: np.ndarray, blk: np.ndarray) -> np.ndarray:
    lam = np.empty(q.shape[0])
    for i in range(q.shape[0]):
        hn, hd = q.copy(), q.copy()
        hn[i], hd[i] = a[i], b[i]
        lam[i] = _likelihood(hn, w, blk) / _likelihood(hd, w, blk)
    return lam


def _enumerate(p_occ: np.ndarray, a: np.ndarray, b: np.ndarray, w: np.ndarray, blk: np.ndarray) -> np.ndarray:
    """P(M | o_i) / P(M | not o_i) summed over all 2^N occupancy configurations."""
    n = p_occ.shape[0]
    num, den = np.zeros(n), np.zeros(n)
    for config in itertools.product((False, True), repeat=n):
        occ = np.array(config)
        prior = np.prod(np.where(occ, p_occ, 1.0 - p_occ))
        like = _likelihood(np.where(occ, a, b), w, blk)
        for i in range(n):
            if occ[i]:
                num[i] += prior / p_occ[i] * like
            else:
                den[i] += prior / (1.0 - p_occ[i]) * like
    return num / den


def _incremental(q: np.ndarray, a: np.ndarray, b: np.ndarray, w: np.ndarray, blk: np.ndarray) -> np.ndarray:
    """3.6 steps 5-6 with the full B matrix, O(|F| M); terms scaled by their largest (a common factor)."""
    o = np.nonzero(w > 0.0)[0]
    log_g = np.log1p(-q[:, None] * blk[:, o]).sum(axis=0)
    log_wg = np.log(w[o]) + log_g
    top = np.max(log_wg + np.log(q[o]))
    wg = np.exp(log_wg - top)
    base = q[o] * wg
    bi = blk[:, o]
    fa = (1.0 - a[:, None] * bi) / (1.0 - q[:, None] * bi)
    fb = (1.0 - b[:, None] * bi) / (1.0 - q[:, None] * bi)
    own = np.zeros((q.shape[0], o.shape[0]), dtype=bool)
    own[o, np.arange(o.shape[0])] = True
    num = np.where(own, 0.0, fa) @ base
    den = np.where(own, 0.0, fb) @ base
    num[o] += wg * a[o]
    den[o] += wg * b[o]
    return num / den


def _random_beam(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    p_occ = rng.uniform(0.02, 0.98, n)
    a = rng.uniform(0.05, 0.9, n)
    b = np.full(n, 0.02)
    w = rng.uniform(0.0, 1.0, n)
    w[rng.random(n) < 0.3] = 0.0
    w[n // 2] = 0.7
    return p_occ, a, b, w, a * p_occ + b * (1.0 - p_occ)


@pytest.mark.parametrize("ordering", ["hard", "soft"])
@pytest.mark.parametrize("n", [1, 3, 6, 8])
def test_eq20_matches_enumeration(ordering: str, n: int) -> None:
    rng = np.random.default_rng(n)
    for _ in range(2):
        p_occ, a, b, w, q = _random_beam(rng, n)
        r = np.sort(rng.uniform(1.0, 1.6, n))
        blk = _blocks_hard(n) if ordering == "hard" else _blocks_soft(r, 0.25 * math.sqrt(2.0))
        direct = _eq20_direct(q, a, b, w, blk)
        np.testing.assert_allclose(direct, _enumerate(p_occ, a, b, w, blk), rtol=1e-12)
        np.testing.assert_allclose(_incremental(q, a, b, w, blk), direct, rtol=1e-12)
        if ordering == "hard":  # Eq. 20 with a hard order is Eq. 5: the S/E/U recursion of 2.4
            np.testing.assert_allclose(kernels_common.halting_lambda(q, a, b, w), direct, rtol=1e-12)


def test_permuted_recursion_matches_sorted_recursion() -> None:
    rng = np.random.default_rng(17)
    for n in (1, 5, 200):
        _, a, b, w, q = _random_beam(rng, n)
        perm = rng.permutation(n)
        # Cells stored in any order and visited through perm: the conventional recursion on perm order.
        qs, as_, ws = np.empty(n), np.empty(n), np.empty(n)
        qs[perm], as_[perm], ws[perm] = q, a, w
        lam = np.empty(n)
        ku._halting_lambda_perm(qs, as_, ws, 0.02, perm, n, lam)
        np.testing.assert_allclose(lam, kernels_common.halting_lambda(q, a, b, w), rtol=1e-13)


def test_math_helpers_are_accurate() -> None:
    t = np.concatenate([np.linspace(0.0, 5.0, 4001), [10.0, 1e3, 1e300]])
    assert max(abs(ku._atan_pos(x) - math.atan(x)) for x in t) < 5e-16
    x = np.exp(np.linspace(-21.4, 0.0, 4001))
    assert max(abs(ku._log_unit(v) - math.log(v)) for v in x) < 2e-15
    assert ku._quad_max(1.0, 0.5, 0.2, 0.3) == 1.5
    assert ku._quad_max(1.0, 0.5, 1.0, 0.3) == pytest.approx(1.0 + 0.5 * math.cos(0.7))


def test_incremental_form_matches_direct_eq20_on_larger_beams() -> None:
    rng = np.random.default_rng(21)
    for n in (20, 40):
        _, a, b, w, q = _random_beam(rng, n)
        r = np.sort(rng.uniform(1.0, 3.0, n))
        blk = _blocks_soft(r, 0.1 * math.sqrt(2.0))
        np.testing.assert_allclose(_incremental(q, a, b, w, blk), _eq20_direct(q, a, b, w, blk), rtol=1e-11)


def _probit_blocks(  # noqa: PLR0917
    r: np.ndarray, ux: np.ndarray, uy: np.ndarray, diag: float, band: float, cov: np.ndarray, near: float
) -> np.ndarray:
    """Band-limited B with the probit Pblk of 3.3 item 2 where (r_k + r_c) / 2 <= near."""
    gx = (ux[:, None] - ux[None, :]) / diag
    gy = (uy[:, None] - uy[None, :]) / diag
    sd2 = gx * gx * cov[0, 0] + 2 * gx * gy * cov[0, 1] + gy * gy * cov[1, 1]
    sd2 = np.where(r[:, None] + r[None, :] <= 2.0 * near, sd2, 0.0)
    keff = K / np.sqrt(1.0 + math.pi * K * K * sd2 / 8.0)
    dr = r[None, :] - r[:, None]
    b = np.where(np.abs(dr) <= band, 1.0 / (1.0 + np.exp(-keff * dr / diag)), np.where(dr > 0.0, 1.0, 0.0))
    np.fill_diagonal(b, 0.0)
    return b


@pytest.mark.parametrize("pblk", [False, True])
def test_band_limited_kernel_matches_full_incremental_twin(pblk: bool) -> None:
    rng = np.random.default_rng(31 + pblk)
    res = 0.1
    diag, band = res * math.sqrt(2.0), BAND_DIAGONALS * res * math.sqrt(2.0)
    cov = np.array([[0.02, 0.006], [0.006, 0.01]])
    for n in (1, 2, 50, 300):
        _, a, b, w, q = _random_beam(rng, n)
        r = np.sort(np.round(rng.uniform(0.3, 2.5, n), 2))  # rounded: ties in r
        ang = rng.uniform(-0.6, 0.6, n)
        ux, uy = np.cos(ang), np.sin(ang)
        near = PBLK_NEAR_M if pblk else -1.0
        blk = _probit_blocks(r, ux, uy, diag, band, cov, near)
        lam, work = np.empty(n), np.empty((4, n + 1))
        ku._soft_lambda_into(r, q, a, w, ux, uy, n, 0.02, K, 1.0 / diag, band, cov[0, 0], cov[0, 1], cov[1, 1],
                             near, lam, work)  # fmt: skip
        np.testing.assert_allclose(lam, _incremental(q, a, b, w, blk), rtol=1e-11)


# --- the whole update against a dense-grid twin ----------------------------------------------------------


def _twin_recursion(q: np.ndarray, a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """2.4 verbatim over the whole footprint: S, E forward, U backward; 0/0 -> 1."""
    n = q.shape[0]
    s, e = np.ones(n + 1), np.zeros(n + 1)
    for k in range(n):
        s[k + 1] = s[k] * (1.0 - q[k])
        e[k + 1] = e[k] + w[k] * s[k] * q[k]
    assert s[:n].min() > 1e-280, "twin S underflows: the scenario cannot check the kernel"
    u = np.zeros(n)
    for k in range(n - 2, -1, -1):
        u[k] = w[k + 1] * q[k + 1] + (1.0 - q[k + 1]) * u[k + 1]
    num = e[:n] + s[:n] * (a * w + (1.0 - a) * u)
    den = e[:n] + s[:n] * (b * w + (1.0 - b) * u)
    return np.where(den > 0.0, num / np.where(den > 0.0, den, 1.0), 1.0)


def twin_uncertain(  # noqa: PLR0917
    dense: np.ndarray, origin: tuple[int, int], model: UncertainModel, ordering: Ordering, res: float,
    case: dict[str, np.ndarray], p: SonarModelParams, kappa: float = 2.146,
) -> int:  # fmt: skip
    """The expanded-footprint update as docs/sensor_model.md defines it, cell by cell over a square box.

    Empty cells (centre within half + 2 tau of the axis, range extent ending before R - W_k) take
    (1 - a) / (1 - b) under the hard order, and the occupied region (extent meeting [R - W_k, R + W_k],
    bearing within 2 sd) runs through the S/E/U recursion. Under a soft order every footprint cell runs
    through Eq. 20 (empty ones with w = 0), with the full B matrix.
    """
    ox, oy = origin
    count = 0
    e_max = res / math.sqrt(2.0)
    l0 = math.log(p.prior(res) / (1.0 - p.prior(res)))
    for k in range(case["poses"].shape[0]):
        sx, sy, th = case["poses"][k]
        cov = case["covs"][k]
        rng, half, rmin, rmax = (float(case[f][k]) for f in ("ranges", "beam", "rmin", "rmax"))
        half *= 0.5
        has_echo = bool(case["echo"][k]) and rng < rmax
        if not has_echo and p.no_echo == "skip":
            continue
        if model == "case4":
            s_xy, s_tt = np.zeros((2, 2)), 0.0
            v0 = K2_90 * np.linalg.eigvalsh(cov[:2, :2]).max()
        else:
            s_xy, s_tt, v0 = kappa**2 * cov[:2, :2], kappa**2 * cov[2, 2], 0.0
        sig_r2 = p.sigma_r_m(rng) ** 2
        lam_max = max(np.linalg.eigvalsh(s_xy).max(), 0.0)
        win_max = p.window_sigmas * math.sqrt(sig_r2 + v0 + lam_max)
        reach = rng + win_max + e_max if has_echo else p.free_range_frac * rmax
        cap = 1.16 if (s_tt <= 0.0 and lam_max <= 0.0) else math.pi
        ix, iy = np.meshgrid(np.arange(math.floor((sx - reach) / res) - 2, math.ceil((sx + reach) / res) + 2),
                             np.arange(math.floor((sy - reach) / res) - 2, math.ceil((sy + reach) / res) + 2))
        dx, dy = (ix + 0.5) * res - sx, (iy + 0.5) * res - sy
        r = np.hypot(dx, dy)
        with np.errstate(invalid="ignore", divide="ignore"):
            ux, uy = dx / r, dy / r
        var_r = s_xy[0, 0] * ux**2 + 2 * s_xy[0, 1] * ux * uy + s_xy[1, 1] * uy**2 + v0
        tau2 = s_tt + (s_xy[0, 0] * uy**2 - 2 * s_xy[0, 1] * ux * uy + s_xy[1, 1] * ux**2) / np.maximum(r, 0.3) ** 2
        tau2 = np.nan_to_num(tau2)
        r, phi, e, sd, f = twin_cell_terms(dx, dy, res, th, half, tau2, isp2=p.inv_sigma_phi2(2.0 * half, band=True))
        sig2 = sig_r2 + var_r
        wk = p.window_sigmas * np.sqrt(np.nan_to_num(sig2))
        near = (r >= rmin) & (r > 0.0) & (r <= reach)
        cone = near & (phi <= half + 2.0 * np.sqrt(tau2))
        if has_echo:
            empty = cone & (r + e < rng - wk)
            band = near & (phi <= cap) & (phi <= half + 2.0 * sd) & ~empty & (r + e >= rng - wk) & (r - e <= rng + wk)
        else:
            empty, band = cone & (r + e < reach), np.zeros_like(cone)
        if has_echo and not band.any():
            continue
        foot = empty | band
        if not foot.any():
            continue
        a = p.b + (p.a0 - p.b) * f
        # Empty cells: the profile at the centre bearing, convolved with N(0, tau^2), uncut.
        isp2 = p.inv_sigma_phi2(2.0 * half)
        kk = 1.0 / (1.0 + tau2 * isp2)
        a_centre = p.b + (p.a0 - p.b) * np.sqrt(kk) * np.exp(-0.5 * phi**2 * kk * isp2)
        delta = np.zeros_like(r)
        weight = 1.0 if has_echo else p.free_weight
        free_w = weight * twin_free_weight(np.full_like(r, rng if has_echo else reach), p)
        evaluate = band | (empty & (ordering != "hard"))
        shortcut = empty & ~evaluate
        delta[shortcut] = (free_w * np.log((1.0 - a_centre) / (1.0 - p.b)))[shortcut]
        sel = np.flatnonzero(evaluate.ravel())
        sel = sel[np.lexsort((ix.flat[sel], iy.flat[sel], phi.flat[sel], r.flat[sel]))]
        if sel.size:
            old = dense[iy.flat[sel] - oy, ix.flat[sel] - ox].astype(np.float64)
            occ = 1.0 / (1.0 + np.exp(-(old + l0)))
            in_band = band.flat[sel]
            aa = np.where(in_band, a.flat[sel], a_centre.flat[sel])
            q = np.minimum(aa * occ + p.b * (1.0 - occ), p.q_max)
            w = np.where(in_band, twin_range_weight(r.flat[sel], e.flat[sel], rng, np.sqrt(sig2.flat[sel])), 0.0)
            b = np.full_like(aa, p.b)
            if ordering == "hard":
                lam = _twin_recursion(q, aa, b, w / w.sum())
            else:
                near_m = PBLK_NEAR_M if ordering == "soft_pblk" else -1.0
                diag = res * math.sqrt(2.0)
                blk = _probit_blocks(r.flat[sel], ux.flat[sel], uy.flat[sel], diag, BAND_DIAGONALS * diag,
                                     cov[:2, :2], near_m)  # fmt: skip
                lam = _incremental(q, aa, b, w, blk)
            # Empty cells evaluated with the band (soft orders) carry the reading's free weight too.
            delta.flat[sel] = np.log(np.clip(lam, 2.0**-30, 2.0**30)) * np.where(in_band, 1.0, free_w.flat[sel])
        rows, cols = iy[foot] - oy, ix[foot] - ox
        assert rows.min() >= 0 and cols.min() >= 0 and rows.max() < dense.shape[0] and cols.max() < dense.shape[1]
        old = dense[rows, cols].astype(np.float64)
        dense[rows, cols] = np.clip(old + delta[foot], -p.l_max, p.l_max).astype(np.float32)
        count += rows.shape[0]
    return count


RES = 0.1
BOX = (-64, -64, 128, 128)


def _random_covs(rng: np.random.Generator, n: int, zero_frac: float = 0.1) -> np.ndarray:
    """Sensor covariances: sigma_xy 0.02-0.2 m with random correlation, sigma_theta 0.5-4 deg."""
    sig = np.c_[rng.uniform(0.02, 0.2, n), rng.uniform(0.02, 0.2, n), np.radians(rng.uniform(0.5, 4.0, n))]
    corr = np.zeros((n, 3, 3)) + np.eye(3)
    corr[:, 0, 1] = corr[:, 1, 0] = rng.uniform(-0.6, 0.6, n)
    corr[:, 0, 2] = corr[:, 2, 0] = rng.uniform(-0.3, 0.3, n)
    covs = corr * sig[:, :, None] * sig[:, None, :]
    covs[rng.random(n) < zero_frac] = 0.0
    return covs


def _random_case(seed: int, n: int, res: float = RES) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "poses": np.c_[rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-4.0, 4.0, n)],
        "covs": _random_covs(rng, n),
        "ranges": rng.uniform(0.1, 2.9, n),
        "echo": rng.random(n) < 0.9,
        "beam": np.radians(rng.choice([15.0, 30.0, 30.0, 60.0, 120.0], n)),
        "rmin": rng.choice([0.0, 0.15], n),
        "rmax": np.full(n, 3.0),
    }


def _maps(seed: int, tile_cells: int = 16) -> tuple[TileMap, np.ndarray]:
    rng = np.random.default_rng(1000 + seed)
    ox, oy, w, h = BOX
    values = np.where(rng.random((h, w)) < 0.15, rng.uniform(0.0, 3.0, (h, w)), rng.uniform(-4.0, 0.5, (h, w)))
    values[rng.random((h, w)) < 0.2] = 0.0
    tm = TileMap(RES, tile_cells)
    pool, lut, tx0, ty0 = tm.window(ox, oy, ox + w - 1, oy + h - 1)
    for (ty, tx), slot in np.ndenumerate(lut):
        cx, cy = (tx0 + tx) * tile_cells - ox, (ty0 + ty) * tile_cells - oy
        pool[slot] = values[cy : cy + tile_cells, cx : cx + tile_cells]
    return tm, values.astype(np.float32)


def _args(case: dict[str, np.ndarray]) -> tuple[np.ndarray, ...]:
    return case["poses"], case["covs"], case["ranges"], case["echo"], case["beam"], case["rmin"], case["rmax"]


def _eccentric(case: dict[str, np.ndarray], seed: int) -> None:
    """Needle-like position covariances at random orientations: the directional bounds of the kernel."""
    rng = np.random.default_rng(seed)
    n = case["poses"].shape[0]
    ang = rng.uniform(-math.pi, math.pi, n)
    rot = np.stack([np.c_[np.cos(ang), -np.sin(ang)], np.c_[np.sin(ang), np.cos(ang)]], axis=1)
    diag = np.zeros((n, 2, 2))
    diag[:, 0, 0], diag[:, 1, 1] = rng.uniform(0.1, 0.3, n) ** 2, rng.uniform(0.0, 0.02, n) ** 2
    case["covs"][:, :2, :2] = rot @ diag @ rot.transpose(0, 2, 1)
    case["covs"][:, :2, 2] = case["covs"][:, 2, :2] = 0.0


@pytest.mark.parametrize(
    ("model", "ordering", "seed"),
    [("uncertainty", "hard", 0), ("uncertainty", "hard", 1), ("case4", "hard", 2),
     ("uncertainty", "soft", 3), ("uncertainty", "soft_pblk", 4), ("uncertainty", "hard", 5)],
)  # fmt: skip
def test_kernel_matches_dense_twin(model: UncertainModel, ordering: Ordering, seed: int) -> None:
    tm, dense = _maps(seed)
    case = _random_case(seed, 40 if ordering == "hard" else 20)
    if seed == 5:
        _eccentric(case, seed)
    before = dense.copy()
    p = SonarModelParams()
    n_fast = integrate_readings_uncertain(tm, model, *_args(case), p, ordering=ordering)
    n_twin = twin_uncertain(dense, BOX[:2], model, ordering, RES, case, p)
    assert n_fast == n_twin > 0
    got = tm.read_cells(BOX[0], BOX[1], BOX[2], BOX[3])
    assert np.abs(got.astype(np.float64) - dense).max() <= 1e-5
    assert np.abs(got - before).max() > 0.1


def test_free_mode_matches_dense_twin() -> None:
    p = SonarModelParams(no_echo="free")
    tm, dense = _maps(7)
    case = _random_case(7, 30)
    case["echo"][:] = False
    n_fast = integrate_readings_uncertain(tm, "uncertainty", *_args(case), p)
    assert n_fast == twin_uncertain(dense, BOX[:2], "uncertainty", "hard", RES, case, p) > 0
    np.testing.assert_allclose(tm.read_cells(*BOX), dense, atol=1e-5)


@pytest.mark.parametrize("no_echo", ["skip", "free"])
@pytest.mark.parametrize("model", ["uncertainty", "case4"])
def test_zero_covariance_reproduces_conventional_halting(model: UncertainModel, no_echo: str) -> None:
    p = SonarModelParams(no_echo=no_echo)  # type: ignore[arg-type]
    for seed, res, tile in ((8, RES, 16), (9, 0.05, 256)):
        case = _random_case(seed, 60, res)
        case["covs"][:] = 0.0
        tm_c, _ = _maps(seed, tile) if res == RES else (TileMap(res, tile), None)
        tm_u, _ = _maps(seed, tile) if res == RES else (TileMap(res, tile), None)
        pos, covs, ranges, echo, beam, rmin, rmax = _args(case)
        n_c = integrate_readings(tm_c, "halting", pos, ranges, echo, beam, rmin, rmax, p)
        n_u = integrate_readings_uncertain(tm_u, model, pos, covs, ranges, echo, beam, rmin, rmax, p)
        assert n_u == n_c > 0
        box = (-80, -80, 160, 160)
        np.testing.assert_allclose(tm_u.read_cells(*box), tm_c.read_cells(*box), atol=1e-5, rtol=0)


def test_uncertainty_widens_the_update_and_is_deterministic() -> None:
    case = _random_case(12, 30)
    counts, digests = {}, []
    for label, scale in (("zero", 0.0), ("small", 0.2), ("large", 1.0)):
        c = dict(case, covs=case["covs"] * scale)
        tm = TileMap(RES, 16)
        counts[label] = integrate_readings_uncertain(tm, "uncertainty", *_args(c), SonarModelParams())
        if label == "large":
            tm2 = TileMap(RES, 16)
            integrate_readings_uncertain(tm2, "uncertainty", *_args(c), SonarModelParams())
            digests = [tm.digest(), tm2.digest()]
    assert counts["zero"] < counts["small"] < counts["large"]
    assert digests[0] == digests[1]


# --- the public wrapper ----------------------------------------------------------------------------------


def _ok(n: int = 2) -> dict[str, object]:
    return {
        "sensor_poses": np.zeros((n, 3)),
        "sensor_covs": np.tile(np.diag([0.01, 0.01, 0.001]), (n, 1, 1)),
        "ranges_m": np.ones(n),
        "echo": np.ones(n, dtype=bool),
        "beam_width_rad": math.radians(30),
        "min_range_m": 0.15,
        "max_range_m": 4.0,
    }


def _bad_cov(kind: str) -> np.ndarray:
    c = np.tile(np.diag([0.01, 0.01, 0.001]), (2, 1, 1))
    if kind == "asym":
        c[1, 0, 1] = 0.005
    elif kind == "neg":
        c[1, 0, 0] = -0.01
    elif kind == "nan":
        c[0, 2, 2] = np.nan
    elif kind == "huge":
        c[0, 0, 0] = 1e6
    return c


@pytest.mark.parametrize(
    ("change", "kw", "match"),
    [
        ({"sensor_covs": np.zeros((2, 2, 2))}, {}, "sensor_covs must have shape"),
        ({"sensor_covs": _bad_cov("asym")}, {}, "symmetric"),
        ({"sensor_covs": _bad_cov("neg")}, {}, "positive semi-definite"),
        ({"sensor_covs": _bad_cov("nan")}, {}, "finite"),
        ({"sensor_covs": _bad_cov("huge")}, {}, "too large"),
        ({"sensor_poses": np.zeros((2, 2))}, {}, "sensor_poses must have shape"),
        ({"ranges_m": np.array([1.0, -1.0])}, {}, "echo must be finite"),
        ({"beam_width_rad": 0.0}, {}, "beam_width_rad"),
        ({}, {"ordering": "fuzzy"}, "ordering must be"),
        ({}, {"k_ord": 0.0}, "k_ord"),
        ({}, {"kappa": float("nan")}, "kappa"),
    ],
)
def test_wrapper_rejects_bad_input(change: dict[str, object], kw: dict[str, object], match: str) -> None:
    tm = TileMap(RES)
    with pytest.raises(BadRequestError, match=match):
        integrate_readings_uncertain(tm, "uncertainty", params=SonarModelParams(), **{**_ok(), **change}, **kw)  # type: ignore[arg-type]
    assert tm.n_tiles == 0


def test_wrapper_rejects_bad_model_and_accepts_empty_batches() -> None:
    with pytest.raises(BadRequestError, match="model must be"):
        integrate_readings_uncertain(TileMap(RES), "halting", params=SonarModelParams(), **_ok())  # type: ignore[arg-type]
    with pytest.raises(BadRequestError, match="hard cell order only"):
        integrate_readings_uncertain(TileMap(RES), "case4", params=SonarModelParams(), ordering="soft", **_ok())  # type: ignore[arg-type]
    empty = {**_ok(0), "beam_width_rad": np.zeros(0), "min_range_m": np.zeros(0), "max_range_m": np.ones(0)}
    assert integrate_readings_uncertain(TileMap(RES), "case4", params=SonarModelParams(), **empty) == 0  # type: ignore[arg-type]


@pytest.mark.parametrize("model", ["uncertainty", "case4"])
def test_jitted_terms_match_the_numpy_uncertainty_terms(model: UncertainModel) -> None:
    case = _random_case(21, 50)
    _eccentric(case, 21)
    covs = case["covs"]
    want = uncertainty_terms(model, covs, KAPPA)
    got = np.zeros((len(covs), ku.N_UNC))
    p = SonarModelParams()
    echo_u8 = case["echo"].view(np.uint8)
    assert ku._terms_and_reach(model == "case4", covs, KAPPA, K2_90, case["ranges"], echo_u8, case["rmax"],
                               p.sigma_r_rel, p.sigma_r_abs_m, p.window_sigmas, RES, 1e9, got)
    np.testing.assert_array_equal(got, want)
    # The footprint's reach check: the same limit the public wrapper states.
    assert not ku._terms_and_reach(model == "case4", covs, KAPPA, K2_90, case["ranges"], echo_u8, case["rmax"],
                                   p.sigma_r_rel, p.sigma_r_abs_m, p.window_sigmas, RES, 1.0, got)


@pytest.mark.parametrize("model", ["uncertainty", "case4"])
def test_the_mappers_entry_point_equals_the_public_one_bit_for_bit(model: UncertainModel) -> None:
    for seed in (30, 31):
        case = _random_case(seed, 40)
        case["ranges"] = np.where(case["echo"], case["ranges"], 0.0)  # as the mapper passes no-echo readings
        tm_public, _ = _maps(seed)
        tm_mapper, _ = _maps(seed)
        p = SonarModelParams()
        n_public = integrate_readings_uncertain(tm_public, model, *_args(case), p)
        n_mapper = integrate_mapper_readings(tm_mapper, model, *_args(case), p)
        assert n_mapper == n_public > 0
        np.testing.assert_array_equal(tm_mapper.read_cells(*BOX), tm_public.read_cells(*BOX))
