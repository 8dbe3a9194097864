"""The update kernels against slow, obviously correct twins written here in plain Python/numpy.

The twins enumerate every cell of a square box around the sensor, compute each cell's terms with libm
(math.erfc, arctan2), sort the whole occupied region by (r, |phi|, iy, ix) and run the full S/E/U recursion
of docs/sensor_model.md over it (no shortcut), then apply the clamped update to a dense float32 array.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from services.runtime.errors import BadRequestError
from services.mapper import beam_model, kernels_common
from services.mapper.sensor_model import SonarModelParams
from services.mapper.tiles import TileMap
from services.mapper.update import Model, integrate_readings, sensor_world_poses

# --- the twins ------------------------------------------------------------------------------------


def _twin_recursion(q: np.ndarray, a: np.ndarray, b: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, float]:
    """S, E forward, U backward, lambda = num / den (0/0 -> 1). Also returns min S."""
    n = q.shape[0]
    s = np.ones(n + 1)
    e = np.zeros(n + 1)
    for k in range(n):
        s[k + 1] = s[k] * (1.0 - q[k])
        e[k + 1] = e[k] + w[k] * s[k] * q[k]
    u = np.zeros(n)
    for k in range(n - 2, -1, -1):
        u[k] = w[k + 1] * q[k + 1] + (1.0 - q[k + 1]) * u[k + 1]
    num = e[:n] + s[:n] * (a * w + (1.0 - a) * u)
    den = e[:n] + s[:n] * (b * w + (1.0 - b) * u)
    lam = np.ones(n)
    ok = den > 0.0
    lam[ok] = num[ok] / den[ok]
    return lam, float(s[:n].min()) if n else 1.0


def twin_phi_cdf(x: np.ndarray) -> np.ndarray:
    return np.asarray(0.5 * np.vectorize(math.erfc)(-np.asarray(x, dtype=np.float64) / math.sqrt(2.0)))


def twin_cell_terms(  # noqa: PLR0917
    dx: np.ndarray, dy: np.ndarray, res: float, th: float, half: float, tau2: float | np.ndarray = 0.0,
    isp2: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(r, |phi|, e, sd, f) of cells at offsets (dx, dy) from a sensor looking along th (beam_model): f is
    E[g(phi + x)], x ~ N(0, sd^2), g = exp(-y^2 isp2 / 2) on |y| <= half (isp2 default: the defaults')."""
    if isp2 is None:
        isp2 = SonarModelParams().inv_sigma_phi2(2.0 * half)
    r = np.hypot(dx, dy)
    bearing = np.arctan2(dy, dx)
    phi = np.abs(np.arctan2(np.sin(bearing - th), np.cos(bearing - th)))
    e = 0.5 * res * (np.abs(dx) + np.abs(dy)) / np.maximum(r, 1e-300)
    sd = np.maximum(np.sqrt(tau2 + (e / np.maximum(r, 1e-300)) ** 2 / 3.0), 1e-300)
    # The Gaussian product rule: g(y) N(y; phi, sd^2) = sqrt(k) exp(-phi^2 k isp2 / 2) N(y; phi k, k sd^2).
    k = 1.0 / (1.0 + sd * sd * isp2)
    s_post = sd * np.sqrt(k)
    inside = twin_phi_cdf((half - phi * k) / s_post) - twin_phi_cdf((-half - phi * k) / s_post)
    f = np.maximum(np.sqrt(k) * np.exp(-0.5 * phi * phi * k * isp2) * inside, 0.0)
    return r, phi, e, sd, f


def twin_range_weight(r: np.ndarray, e: np.ndarray, rng: float, sig: float | np.ndarray) -> np.ndarray:
    m = twin_phi_cdf((r + e - rng) / sig) - twin_phi_cdf((r - e - rng) / sig)
    return np.asarray(np.maximum(m, 0.0) / (2.0 * e))


def twin_free_weight(r: np.ndarray, p: SonarModelParams) -> np.ndarray:
    return np.asarray(np.clip((p.free_zero_m - r) / (p.free_zero_m - p.free_full_m), 0.0, 1.0))


class DenseMap:
    """float32 cells [ox, ox + W) x [oy, oy + H), indexed [iy - oy, ix - ox]."""

    def __init__(self, values: np.ndarray, ox: int, oy: int) -> None:
        self.L = values.astype(np.float32).copy()
        self.ox, self.oy = ox, oy


def _box(dm: DenseMap, sx: float, sy: float, reach: float, res: float) -> tuple[np.ndarray, ...]:
    ixs = np.arange(math.floor((sx - reach) / res) - 2, math.ceil((sx + reach) / res) + 2)
    iys = np.arange(math.floor((sy - reach) / res) - 2, math.ceil((sy + reach) / res) + 2)
    ix, iy = np.meshgrid(ixs, iys)
    return ix, iy, (ix + 0.5) * res - sx, (iy + 0.5) * res - sy


def twin_integrate(  # noqa: PLR0917
    dm: DenseMap,
    model: Model,
    res: float,
    poses: np.ndarray,
    ranges: np.ndarray,
    echo: np.ndarray,
    beam: np.ndarray,
    rmin: np.ndarray,
    rmax: np.ndarray,
    p: SonarModelParams,
) -> int:
    count = 0
    e_max = res / math.sqrt(2.0)
    l0 = math.log(p.prior(res) / (1.0 - p.prior(res)))
    for k in range(poses.shape[0]):
        sx, sy, th = poses[k]
        rng, half = float(ranges[k]), 0.5 * float(beam[k])
        has_echo = bool(echo[k]) and rng < rmax[k]
        if not has_echo and p.no_echo == "skip":
            continue
        sig = p.sigma_r_m(rng)
        win = p.window_sigmas * sig
        if not has_echo:
            reach, hw = p.free_range_frac * rmax[k], half
        elif model == "simplified":
            reach, hw = rng + e_max, half
        else:
            reach = rng + win + e_max
            hw = min(half + 2.0 / math.sqrt(3.0) * e_max / max(rng - win - e_max, rmin[k], 0.5 * res), 1.16)
        ix, iy, dx, dy = _box(dm, sx, sy, reach, res)
        r, phi, e, sd, f = twin_cell_terms(dx, dy, res, th, half, isp2=p.inv_sigma_phi2(beam[k], band=True))
        # The footprint: centres within the wedge hw about the axis and the outer radius, beyond r_min.
        near = (r <= reach) & (phi <= hw) & (r >= rmin[k]) & (r > 0.0)
        cone = near & (phi <= half)
        if model == "simplified":
            r_free = rng - sig if has_echo else reach
            free = cone & (r + e < r_free)
            arc = cone & ~free & (r - e <= (rng if has_echo else -np.inf))
            g = np.maximum(0.0, 1.0 - (phi / half) ** 2)
            h = 1.0 - p.h_slope * r / rmax[k]
            l_free = p.l_free * (1.0 if has_echo else p.free_weight)
            l_free *= twin_free_weight(np.array(rng if has_echo else reach), p)
            delta = np.where(free, l_free, np.where(arc, p.l_occ, 0.0)) * g * h
            foot = free | arc
        else:
            r_empty = rng - win if has_echo else reach
            empty = cone & (r + e < r_empty)
            band = near & (phi <= half + 2.0 * sd) & (r + e >= r_empty) & (r - e <= rng + win) & has_echo
            if has_echo and not band.any():
                continue
            weight = 1.0 if has_echo else p.free_weight
            delta = np.zeros_like(r)
            if band.any():
                rows, cols = iy[band] - dm.oy, ix[band] - dm.ox
                old = dm.L[rows, cols].astype(np.float64)
                order = np.lexsort((ix[band], iy[band], phi[band], r[band]))
                a = p.b + (p.a0 - p.b) * f[band][order]
                occ = 1.0 / (1.0 + np.exp(-(old[order] + l0)))
                q = np.minimum(a * occ + p.b * (1.0 - occ), p.q_max)
                w = twin_range_weight(r[band][order], e[band][order], rng, sig)
                lam, s_min = _twin_recursion(q, a, np.full_like(a, p.b), w / w.sum())
                assert s_min > 1e-280, "twin S underflows: the scenario cannot check the kernel"
                band_delta = np.empty_like(lam)
                band_delta[order] = np.log(np.clip(lam, 2.0**-30, 2.0**30))
                delta[band] = band_delta
            # The empty region's P(H | o): the profile at the cell's centre.
            a_centre = p.b + (p.a0 - p.b) * np.exp(-0.5 * phi[empty] ** 2 * p.inv_sigma_phi2(beam[k]))
            ev = np.log((1.0 - a_centre) / (1.0 - p.b))
            delta[empty] = weight * twin_free_weight(np.array(rng if has_echo else reach), p) * ev
            foot = empty | band
        if not foot.any():
            continue
        rows, cols = iy[foot] - dm.oy, ix[foot] - dm.ox
        assert rows.min() >= 0 and cols.min() >= 0, "dense twin map too small"
        assert rows.max() < dm.L.shape[0] and cols.max() < dm.L.shape[1], "dense twin map too small"
        old = dm.L[rows, cols].astype(np.float64)
        dm.L[rows, cols] = np.clip(old + delta[foot], -p.l_max, p.l_max).astype(np.float32)
        count += rows.shape[0]
    return count


# --- scenarios ------------------------------------------------------------------------------------

RES = 0.1
BOX = (-64, -64, 128, 128)  # ox, oy, width, height of the compared region (cells)


def _random_case(seed: int, n: int = 40, res: float = RES) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = np.c_[rng.uniform(-2.0, 2.0, n), rng.uniform(-2.0, 2.0, n), rng.uniform(-4.0, 4.0, n)]
    ranges = rng.uniform(0.05, 3.2, n)
    echo = rng.random(n) < 0.85
    beam = np.radians(rng.choice([15.0, 30.0, 30.0, 30.0, 60.0, 120.0], n))
    rmin = rng.choice([0.0, 0.15], n)
    rmax = np.full(n, 3.0)  # ranges above 3.0 are max-range readings
    return {"poses": poses, "ranges": ranges, "echo": echo, "beam": beam, "rmin": rmin, "rmax": rmax}


def _maps(seed: int, tile_cells: int = 16, res: float = RES) -> tuple[TileMap, DenseMap]:
    rng = np.random.default_rng(1000 + seed)
    ox, oy, w, h = BOX
    # Mostly free space with some occupied cells, like a real map (and no S underflow in the twin).
    values = np.where(
        rng.random((h, w)) < 0.15, rng.uniform(0.0, 3.0, (h, w)), rng.uniform(-4.0, 0.5, (h, w))
    )
    values[rng.random((h, w)) < 0.2] = 0.0
    tm = TileMap(res, tile_cells)
    pool, lut, tx0, ty0 = tm.window(ox, oy, ox + w - 1, oy + h - 1)
    for (ty, tx), slot in np.ndenumerate(lut):
        cx, cy = (tx0 + tx) * tile_cells - ox, (ty0 + ty) * tile_cells - oy
        pool[slot] = values[cy : cy + tile_cells, cx : cx + tile_cells]
    return tm, DenseMap(values, ox, oy)


def _run_both(  # noqa: PLR0917
    model: Model,
    case: dict[str, np.ndarray],
    p: SonarModelParams,
    tm: TileMap,
    dm: DenseMap,
    res: float = RES,
) -> tuple[int, int]:
    args = (case["poses"], case["ranges"], case["echo"], case["beam"], case["rmin"], case["rmax"])
    n_fast = integrate_readings(tm, model, *args, params=p)
    n_twin = twin_integrate(dm, model, res, *args, p=p)
    return n_fast, n_twin


def _compare(tm: TileMap, dm: DenseMap, atol: float = 1e-5) -> None:
    got = tm.read_cells(dm.ox, dm.oy, dm.L.shape[1], dm.L.shape[0])
    err = np.abs(got.astype(np.float64) - dm.L)
    assert err.max() <= atol, (
        f"max |fast - twin| = {err.max():.3g} at {np.unravel_index(err.argmax(), err.shape)}"
    )


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
@pytest.mark.parametrize("model", ["halting", "simplified"])
def test_kernel_matches_twin_on_random_maps(model: Model, seed: int) -> None:
    tm, dm = _maps(seed)
    before = tm.read_cells(dm.ox, dm.oy, dm.L.shape[1], dm.L.shape[0])
    n_fast, n_twin = _run_both(model, _random_case(seed), SonarModelParams(), tm, dm)
    assert n_fast == n_twin > 0
    _compare(tm, dm)
    assert np.abs(tm.read_cells(dm.ox, dm.oy, dm.L.shape[1], dm.L.shape[0]) - before).max() > 0.1


@pytest.mark.parametrize("model", ["halting", "simplified"])
def test_kernel_matches_twin_at_production_resolution(model: Model) -> None:
    """5 cm cells, 256-cell tiles, 4 m range readings, several from one pose, crossing the origin's tiles."""
    res = 0.05
    rng = np.random.default_rng(7)
    n = 12
    case = {
        "poses": np.c_[rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n), rng.uniform(-4, 4, n)],
        "ranges": rng.uniform(0.5, 3.9, n),
        "echo": np.ones(n, dtype=bool),
        "beam": np.full(n, math.radians(30.0)),
        "rmin": np.full(n, 0.15),
        "rmax": np.full(n, 4.0),
    }
    tm = TileMap(res)
    dm = DenseMap(np.zeros((200, 200)), -100, -100)
    n_fast, n_twin = _run_both(model, case, SonarModelParams(), tm, dm, res=res)
    assert n_fast == n_twin
    _compare(tm, dm)


@pytest.mark.parametrize("model", ["halting", "simplified"])
def test_symmetric_poses_with_range_ties(model: Model) -> None:
    """Sensors on cell corners and centres, axis-aligned: many cells share r (ties by |phi|, then index)."""
    tm, dm = _maps(11)
    poses = np.array(
        [
            [0.0, 0.0, 0.0],
            [0.05, 0.05, math.pi / 2],
            [-1.0, 0.0, math.pi],
            [0.0, -1.0, -math.pi / 2],
            [0.0, 0.0, math.pi / 4],
            [0.3, -0.2, 0.0],
        ]
    )
    n = poses.shape[0]
    case = {
        "poses": poses,
        "ranges": np.array([1.0, 1.5, 2.0, 0.7, 1.2, 2.5]),
        "echo": np.ones(n, dtype=bool),
        "beam": np.full(n, math.radians(30.0)),
        "rmin": np.zeros(n),
        "rmax": np.full(n, 3.0),
    }
    n_fast, n_twin = _run_both(model, case, SonarModelParams(), tm, dm)
    assert n_fast == n_twin
    _compare(tm, dm)


def test_short_readings_with_empty_occupied_regions() -> None:
    """Ranges near r_min and narrow cones: some occupied regions hold no cell (skipped beams), others take
    the deferred path (no cell guaranteed in advance)."""
    tm, dm = _maps(6)
    rng = np.random.default_rng(6)
    n = 60
    case = {
        "poses": np.c_[rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(-4, 4, n)],
        "ranges": rng.uniform(0.02, 0.6, n),
        "echo": np.ones(n, dtype=bool),
        "beam": np.radians(rng.choice([2.0, 5.0, 15.0, 30.0], n)),
        "rmin": np.full(n, 0.15),
        "rmax": np.full(n, 3.0),
    }
    per_reading = [
        integrate_readings(TileMap(RES, 16), "halting", case["poses"][k : k + 1], case["ranges"][k : k + 1],
                           case["echo"][k : k + 1], case["beam"][k], 0.15, 3.0, SonarModelParams())
        for k in range(n)
    ]  # fmt: skip
    assert 0 in per_reading and max(per_reading) > 0
    n_fast, n_twin = _run_both("halting", case, SonarModelParams(), tm, dm)
    assert n_fast == n_twin == sum(per_reading)
    _compare(tm, dm)


@pytest.mark.parametrize("model", ["halting", "simplified"])
def test_free_mode_matches_twin_and_only_lowers(model: Model) -> None:
    p = SonarModelParams(no_echo="free")
    tm, dm = _maps(5)
    case = _random_case(5)
    case["echo"] = np.zeros_like(case["echo"])
    before = tm.read_cells(dm.ox, dm.oy, dm.L.shape[1], dm.L.shape[0])
    n_fast, n_twin = _run_both(model, case, p, tm, dm)
    assert n_fast == n_twin > 0
    _compare(tm, dm)
    after = tm.read_cells(dm.ox, dm.oy, dm.L.shape[1], dm.L.shape[0])
    assert (after <= before).all() and (after < before).any()


@pytest.mark.parametrize("model", ["halting", "simplified"])
def test_no_echo_and_max_range_are_skipped(model: Model) -> None:
    tm, _ = _maps(3)
    digest = tm.digest()
    n = 6
    poses = np.zeros((n, 3))
    ranges = np.array([1.0, 2.0, np.nan, np.inf, 3.0, 5.0])
    echo = np.array([False, False, False, False, True, True])
    count = integrate_readings(
        tm, model, poses, ranges, echo, math.radians(30), 0.15, 3.0, SonarModelParams()
    )
    assert count == 0
    assert tm.digest() == digest
    assert tm.touched_cell_bounds() is None


@pytest.mark.parametrize("model", ["halting", "simplified"])
def test_clamped_at_l_max(model: Model) -> None:
    tm = TileMap(RES, 16)
    n = 200
    poses = np.tile([0.03, -0.07, 0.4], (n, 1))
    integrate_readings(
        tm, model, poses, np.full(n, 2.0), np.ones(n, bool), math.radians(30), 0.15, 4.0, SonarModelParams()
    )
    cells = tm.read_cells(-40, -40, 80, 80)
    # The same echo 200 times: the occupied region's evidence settles where its cells explain each other
    # (halting) or clamps (simplified); the empty region clamps.
    assert cells.max() == np.float32(7.0) or (model == "halting" and cells.max() > 5.0)
    assert cells.min() == np.float32(-7.0)
    assert np.abs(cells).max() <= 7.0


@pytest.mark.parametrize("model", ["halting", "simplified"])
def test_deterministic_digest(model: Model) -> None:
    case = _random_case(9, n=60)
    digests = []
    for _ in range(2):
        tm = TileMap(RES, 16)
        integrate_readings(
            tm,
            model,
            case["poses"],
            case["ranges"],
            case["echo"],
            case["beam"],
            case["rmin"],
            case["rmax"],
            SonarModelParams(),
        )
        digests.append(tm.digest())
    assert digests[0] == digests[1]


def test_touched_bounds_cover_updates() -> None:
    tm = TileMap(RES, 16)
    case = _random_case(4)
    integrate_readings(
        tm,
        "halting",
        case["poses"],
        case["ranges"],
        case["echo"],
        case["beam"],
        case["rmin"],
        case["rmax"],
        SonarModelParams(),
    )
    bounds = tm.touched_cell_bounds()
    assert bounds is not None
    ix0, iy0, ix1, iy1 = bounds
    ox, oy, w, h = BOX
    cells = tm.read_cells(ox, oy, w, h)
    iy, ix = np.nonzero(cells)
    assert ix.min() + ox >= ix0 and ix.max() + ox <= ix1
    assert iy.min() + oy >= iy0 and iy.max() + oy <= iy1


# --- the recursion and the per-cell helpers ---------------------------------------------------------


def _enumerate_lambda(p_occ: np.ndarray, a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """P(M | o_i) / P(M | not o_i) by summing over all 2^N occupancy configurations."""
    n = p_occ.shape[0]
    num = np.zeros(n)
    den = np.zeros(n)
    for config in itertools.product((False, True), repeat=n):
        occ = np.array(config)
        prior = np.prod(np.where(occ, p_occ, 1.0 - p_occ))
        h = np.where(occ, a, b)
        reach = np.concatenate([[1.0], np.cumprod(1.0 - h)[:-1]])
        likelihood = float(np.sum(w * h * reach))
        for i in range(n):
            # Condition on cell i: divide its own prior factor out.
            if occ[i]:
                num[i] += prior / p_occ[i] * likelihood
            else:
                den[i] += prior / (1.0 - p_occ[i]) * likelihood
    return num / den


@pytest.mark.parametrize("n", [1, 2, 3, 5, 7, 10])
def test_recursion_matches_enumeration(n: int) -> None:
    rng = np.random.default_rng(n)
    for _ in range(3):
        p_occ = rng.uniform(0.02, 0.98, n)
        a = rng.uniform(0.3, 0.95, n)
        b = rng.uniform(0.01, 0.1, n)
        w = rng.uniform(0.0, 1.0, n)
        w[rng.random(n) < 0.3] = 0.0
        w[-1] = 0.5
        q = a * p_occ + b * (1.0 - p_occ)
        lam = kernels_common.halting_lambda(q, a, b, w)
        np.testing.assert_allclose(lam, _enumerate_lambda(p_occ, a, b, w), rtol=1e-12, atol=0.0)
        np.testing.assert_allclose(lam, _twin_recursion(q, a, b, w)[0], rtol=1e-13, atol=0.0)


def test_recursion_zero_over_zero_is_one() -> None:
    lam = kernels_common.halting_lambda(np.full(3, 0.5), np.full(3, 0.9), np.full(3, 0.02), np.zeros(3))
    assert (lam == 1.0).all()


def test_math_helpers_are_accurate() -> None:
    @np.vectorize
    def atan(t: float) -> float:
        return float(kernels_common.atan_small(t))

    t = np.linspace(0.0, 0.66, 2001)
    assert np.abs(atan(t) - np.arctan(t)).max() < 3e-16
    y = -np.linspace(0.0, 60.0, 3001)
    assert np.abs(np.vectorize(beam_model.exp_neg)(y) / np.exp(y) - 1.0).max() < 1e-13
    x = np.exp(np.linspace(-20.5, 20.5, 3001))
    assert np.abs(np.vectorize(kernels_common.log_pos)(x) - np.log(x)).max() < 2e-15


def test_beam_terms_are_accurate() -> None:
    """beam_model's polynomial Phi, the angular factor and the range weight against libm and quadrature."""
    x = np.linspace(-9.0, 9.0, 4001)
    got = np.vectorize(beam_model.norm_cdf)(x)
    assert np.abs(got - twin_phi_cdf(x)).max() < 1e-7
    # The range weight is the density of R for a surface uniform over [r - e, r + e] plus N(0, sig^2) noise.
    for r, e, rng, sig in ((2.0, 0.03, 2.01, 0.015), (1.0, 0.05, 1.08, 0.01), (3.0, 0.07, 2.9, 0.02)):
        u = np.linspace(r - e, r + e, 20001)
        dens = np.exp(-0.5 * ((rng - u) / sig) ** 2) / (sig * math.sqrt(2.0 * math.pi))
        quad = float(np.trapezoid(dens, u)) / (2.0 * e)
        assert beam_model.range_weight(r, e, rng, 1.0 / sig) == pytest.approx(quad, rel=1e-5)
    # The angular factor is E[g(phi + x)], x ~ N(0, sd^2), for flat and Gaussian profiles g cut at the aperture.
    cases = ((0.0, 0.26, 0.01, 0.0), (0.25, 0.26, 0.02, 0.0), (0.3, 0.26, 0.03, 0.26), (0.1, 0.01, 0.05, 0.0),
             (0.1, 0.26, 0.05, 0.13), (0.2, 0.26, 0.01, 0.5))  # fmt: skip
    for phi, half, sd, sig_phi in cases:
        isp2 = 0.0 if sig_phi == 0.0 else 1.0 / sig_phi**2
        xs = np.linspace(-10 * sd, 10 * sd, 40001)
        dens = np.exp(-0.5 * (xs / sd) ** 2) / (sd * math.sqrt(2.0 * math.pi))
        g = np.exp(-0.5 * (phi + xs) ** 2 * isp2) * (np.abs(phi + xs) <= half)
        quad = float(np.trapezoid(dens * g, xs))
        assert beam_model.angular_factor(phi, half, sd, isp2) == pytest.approx(quad, abs=2e-4)


def test_cell_extent_is_the_squares_range_extent() -> None:
    """e = (s/2)(|dx| + |dy|) / r bounds the ranges of a far cell's points (brute force over the square)."""
    rng = np.random.default_rng(3)
    res = 0.05
    for _ in range(50):
        dx, dy = rng.uniform(-3.0, 3.0, 2)
        r = math.hypot(dx, dy)
        if r < 1.0:
            continue
        u = rng.uniform(-0.5 * res, 0.5 * res, (20000, 2))
        ranges = np.hypot(dx + u[:, 0], dy + u[:, 1])
        e = beam_model.cell_extent(dx, dy, r, 0.5 * res)
        assert ranges.max() - r == pytest.approx(e, abs=res * res / r)
        assert r - ranges.min() == pytest.approx(e, abs=res * res / r)


def test_sparse_prior_scales_with_cell_size() -> None:
    p = SonarModelParams()  # surface_per_m 0.5 m^-1 (docs/sensor_model.md section 5)
    assert p.prior(0.05) == pytest.approx(0.025)
    assert p.prior(0.10) == pytest.approx(0.05)
    assert p.prior(0.25) == pytest.approx(0.125)
    assert p.prior(2.0) == beam_model.PRIOR_MAX
    assert SonarModelParams(surface_per_m=2.0).prior(0.1) == pytest.approx(0.2)
    assert beam_model.prior_logit(1.0, 0.05) == pytest.approx(math.log(0.05 / 0.95))


# --- the public wrapper ---------------------------------------------------------------------------


def _ok_args(n: int = 2) -> dict[str, object]:
    return {
        "sensor_poses": np.zeros((n, 3)),
        "ranges_m": np.ones(n),
        "echo": np.ones(n, dtype=bool),
        "beam_width_rad": math.radians(30),
        "min_range_m": 0.15,
        "max_range_m": 4.0,
    }


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"sensor_poses": np.zeros((2, 2))}, "sensor_poses must have shape"),
        ({"sensor_poses": np.array([[0.0, np.nan, 0.0], [0.0, 0.0, 0.0]])}, "finite"),
        ({"sensor_poses": [["a", "b", "c"], ["d", "e", "f"]]}, "numeric"),
        ({"ranges_m": np.ones(3)}, "ranges_m must be"),
        ({"ranges_m": np.array([1.0, np.nan])}, "echo must be finite"),
        ({"ranges_m": np.array([1.0, -1.0])}, "echo must be finite"),
        ({"echo": np.ones(3, dtype=bool)}, "echo must have shape"),
        ({"echo": np.array([0.5, 1.0])}, "echo must be boolean"),
        ({"echo": np.array([2, 1])}, "echo must be boolean"),
        ({"beam_width_rad": 0.0}, "beam_width_rad"),
        ({"beam_width_rad": math.radians(121.0)}, "beam_width_rad"),
        ({"min_range_m": 4.0}, "min_range_m < max_range_m"),
        ({"max_range_m": np.array([4.0, np.inf])}, "min_range_m < max_range_m"),
        ({"max_range_m": 1e6}, "reaches more than"),
    ],
)
def test_wrapper_rejects_bad_input(change: dict[str, object], match: str) -> None:
    args = {**_ok_args(), **change}
    with pytest.raises(BadRequestError, match=match):
        integrate_readings(TileMap(RES), "halting", params=SonarModelParams(), **args)  # type: ignore[arg-type]


def test_wrapper_rejects_bad_model_and_params() -> None:
    with pytest.raises(BadRequestError, match="model must be"):
        integrate_readings(TileMap(RES), "elfes", params=SonarModelParams(), **_ok_args())  # type: ignore[arg-type]
    with pytest.raises(BadRequestError, match="params must be"):
        integrate_readings(TileMap(RES), "halting", params={"a0": 0.9}, **_ok_args())  # type: ignore[arg-type]
    with pytest.raises(BadRequestError, match="b < a0"):
        SonarModelParams(a0=0.001)
    with pytest.raises(BadRequestError, match="finite"):
        SonarModelParams(b=math.nan)


def test_wrapper_accepts_integer_echo_and_empty_batches() -> None:
    tm = TileMap(RES)
    args = {**_ok_args(), "echo": np.array([1, 0], dtype=np.int8)}
    assert integrate_readings(tm, "simplified", params=SonarModelParams(), **args) > 0  # type: ignore[arg-type]
    empty = {
        **_ok_args(0),
        "beam_width_rad": np.zeros(0),
        "min_range_m": np.zeros(0),
        "max_range_m": np.ones(0),
    }
    assert integrate_readings(tm, "halting", params=SonarModelParams(), **empty) == 0  # type: ignore[arg-type]


def test_widely_spread_batch_is_split_and_allocates_only_touched_tiles() -> None:
    tm = TileMap(0.05, 16)
    poses = np.array([[0.0, 0.0, 0.0], [2000.0, 1500.0, 1.0], [-900.0, 40.0, 2.0]])
    count = integrate_readings(
        tm,
        "halting",
        poses,
        np.full(3, 0.5),
        np.ones(3, bool),
        math.radians(30),
        0.1,
        4.0,
        SonarModelParams(),
    )
    assert count > 0
    assert 3 <= tm.n_tiles <= 3 * 4


def test_sensor_world_poses_compounds() -> None:
    robot = np.array([1.0, 2.0, math.pi / 2])
    mounts = np.array([[0.2, 0.0, 0.0], [0.0, 0.1, math.pi], [-0.1, -0.1, -math.pi / 2]])
    out = sensor_world_poses(robot, mounts)
    np.testing.assert_allclose(out[0], [1.0, 2.2, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(out[1], [0.9, 2.0, -math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(out[2], [1.1, 1.9, 0.0], atol=1e-12)
    with pytest.raises(BadRequestError, match="robot_pose"):
        sensor_world_poses(np.zeros(2), mounts)
