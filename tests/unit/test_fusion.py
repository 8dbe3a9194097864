"""Sonar + IR fusion: the Gaussian math, the planner, the IR and fused kernels against slow twins, and the
dynamic layer.

The kernel twins enumerate every cell of a box around the sensor: the cells a ray passes come from clipping
the ray against each cell square (not a DDA), the cone from atan2, and the fused / cleared update sorts the
whole footprint by (r, |phi|, iy, ix) and runs the full S/E/U recursion of docs/algorithms.md §2.4 over all of it
(no empty-region shortcut).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from clients.sim.fusion_world import IR_ON_SONARS, p3dx16_ir8
from schemas.wire import SensorSpec
from services.runtime.errors import BadRequestError
from services.mapper.dynamic import (
    DYNAMIC_L_MAX,
    T_DECAY_S,
    DynamicLayer,
    integrate_scan_layers,
    navigation_probability,
)
from services.mapper.sensor_fusion import (
    CHI2_1_99,
    FusionRules,
    SensorLayout,
    covariance_intersection,
    fuse_independent,
    gate,
    integrate_scan,
    inverse_variance,
    plan_fusion,
    sigma_ir,
    sigma_sonar,
)
from services.mapper.kernels_ir import IRModelParams, integrate_cleared, integrate_fused, integrate_ir
from services.mapper.sensor_model import SonarModelParams
from services.mapper.tiles import TileMap
from services.mapper.update import integrate_readings
from tests.unit.test_kernels import twin_cell_terms, twin_free_weight, twin_range_weight

RES = 0.05
BOX = (-64, -64, 128, 128)  # ox, oy, width, height of the compared region (cells)

# --- Gaussian fusion ---------------------------------------------------------------------------------


def test_noise_models() -> None:
    assert sigma_sonar(2.0) == pytest.approx(0.025)
    assert sigma_ir(0.5) == pytest.approx(0.015)
    np.testing.assert_allclose(sigma_ir([0.1, 0.8]), [0.0054, 0.0306])


def test_inverse_variance_matches_closed_form_and_conditioning() -> None:
    rng = np.random.default_rng(0)
    r_s, r_i = rng.uniform(0.1, 0.8, 200), rng.uniform(0.1, 0.8, 200)
    s_s, s_i = rng.uniform(0.002, 0.05, 200), rng.uniform(0.002, 0.05, 200)
    xhat, sig = inverse_variance(r_s, s_s, r_i, s_i)
    # Closed form: weights inversely proportional to the variances.
    w_s, w_i = 1.0 / s_s**2, 1.0 / s_i**2
    np.testing.assert_allclose(xhat, (w_s * r_s + w_i * r_i) / (w_s + w_i), rtol=1e-12)
    np.testing.assert_allclose(sig, (w_s + w_i) ** -0.5, rtol=1e-12)
    # Eq. 12-13 of 8.1: the sonar estimate as prior x, the IR reading y = x + e; condition x on y.
    for k in range(20):
        sxx, syy, sxy = s_s[k] ** 2, s_s[k] ** 2 + s_i[k] ** 2, s_s[k] ** 2
        m = r_s[k] + sxy / syy * (r_i[k] - r_s[k])
        v = sxx - sxy * sxy / syy
        assert xhat[k] == pytest.approx(m, rel=1e-12)
        assert sig[k] == pytest.approx(math.sqrt(v), rel=1e-9)


def _spd(rng: np.random.Generator, d: int) -> np.ndarray:
    a = rng.normal(size=(d, d))
    return a @ a.T + 0.1 * np.eye(d)


def test_fuse_independent_is_the_joint_conditional_mean() -> None:
    rng = np.random.default_rng(1)
    for d in (1, 2, 3):
        x1, x2 = rng.normal(size=d), rng.normal(size=d)
        p1, p2 = _spd(rng, d), _spd(rng, d)
        x, p = fuse_independent([x1, x2], [p1, p2])
        # Eq. 12 with the joint covariance of (x, y = x + e): [[P1, P1], [P1, P1 + P2]].
        gain = p1 @ np.linalg.inv(p1 + p2)
        np.testing.assert_allclose(x, x1 + gain @ (x2 - x1), atol=1e-12)
        np.testing.assert_allclose(p, p1 - gain @ p1, atol=1e-12)
    xs, sig = inverse_variance(0.5, 0.01, 0.52, 0.02)
    x, p = fuse_independent([0.5, 0.52], [0.01**2, 0.02**2])
    assert x[0] == pytest.approx(float(xs)) and math.sqrt(p[0, 0]) == pytest.approx(float(sig))


@pytest.mark.parametrize("criterion", ["trace", "det"])
def test_covariance_intersection_minimises_over_w_like_a_brute_force_scan(criterion: str) -> None:
    rng = np.random.default_rng(2)
    grid = np.linspace(0.0, 1.0, 20001)
    for d in (2, 3):
        for _ in range(5):
            x1, x2 = rng.normal(size=d), rng.normal(size=d)
            p1, p2 = _spd(rng, d), _spd(rng, d)
            x, p, w = covariance_intersection(x1, p1, x2, p2, criterion)  # type: ignore[arg-type]
            i1, i2 = np.linalg.inv(p1), np.linalg.inv(p2)

            def cost(v: float, i1: np.ndarray = i1, i2: np.ndarray = i2) -> float:
                c = np.linalg.inv(v * i1 + (1 - v) * i2)
                return float(np.trace(c) if criterion == "trace" else np.linalg.det(c))

            scan = np.array([cost(v) for v in grid])
            assert cost(w) <= scan.min() + 1e-9
            assert abs(w - grid[scan.argmin()]) < 2e-3 or cost(w) == pytest.approx(scan.min(), rel=1e-9)
            np.testing.assert_allclose(p, np.linalg.inv(w * i1 + (1 - w) * i2), rtol=1e-9)
            np.testing.assert_allclose(x, p @ (w * i1 @ x1 + (1 - w) * i2 @ x2), atol=1e-9)


def test_scalar_covariance_intersection_keeps_the_more_precise_reading() -> None:
    x, p, w = covariance_intersection(0.50, 0.01**2, 0.53, 0.02**2)
    assert w == 1.0 and x[0] == 0.50 and p[0, 0] == pytest.approx(0.01**2)
    x, p, w = covariance_intersection(0.50, 0.03**2, 0.53, 0.02**2, "det")
    assert w == 0.0 and x[0] == 0.53 and p[0, 0] == pytest.approx(0.02**2)


def test_gate_threshold() -> None:
    s_s, s_i = 0.01, 0.02
    edge = math.sqrt(CHI2_1_99 * (s_s**2 + s_i**2))
    assert gate(0.5, s_s, 0.5 + 0.999 * edge, s_i)
    assert not gate(0.5, s_s, 0.5 + 1.001 * edge, s_i)
    assert gate(0.5, s_s, 0.5 - 0.999 * edge, s_i)
    assert not gate(0.5, s_s, 0.6, s_i, chi2=1.0)


def test_fusion_math_rejects_bad_input() -> None:
    with pytest.raises(BadRequestError):
        inverse_variance(0.5, 0.0, 0.5, 0.01)
    with pytest.raises(BadRequestError):
        fuse_independent([[0.0, 0.0]], [[[1.0, 2.0], [2.0, 1.0]]])  # not positive definite
    with pytest.raises(BadRequestError):
        covariance_intersection([0.0], [[1.0]], [0.0], [[1.0]], "max")  # type: ignore[arg-type]
    with pytest.raises(BadRequestError):
        gate(0.5, 0.0, 0.5, 0.0)


# --- planner -------------------------------------------------------------------------------------------


def _specs(dicts: list[dict[str, object]]) -> list[SensorSpec]:
    return [SensorSpec.model_validate(d) for d in dicts]


def _spec(kind: str, x: float, y: float, yaw: float, beam: float, lo: float, hi: float) -> SensorSpec:  # noqa: PLR0917
    return SensorSpec(kind=kind, mount={"x_m": x, "y_m": y, "yaw_deg": yaw},  # type: ignore[arg-type]
                      beam_width_deg=beam, min_range_m=lo, max_range_m=hi)  # fmt: skip


def test_layout_pairs_co_located_sensors() -> None:
    layout = SensorLayout.from_sensors(_specs(p3dx16_ir8()))
    assert layout.n == 24
    assert [tuple(p) for p in layout.pairs] == [(s, 16 + k) for k, s in enumerate(IR_ON_SONARS)]
    sensors = [
        _spec("sonar", 0.1, 0.0, 0.0, 30, 0.15, 5.0),
        _spec("ir", 0.1, 0.06, 0.0, 4, 0.1, 0.8),  # 6 cm away
        _spec("ir", 0.1, 0.0, 6.0, 4, 0.1, 0.8),  # 6 deg off
        _spec("ir", 0.12, 0.02, -4.0, 4, 0.1, 0.8),  # within 5 cm and 5 deg
        _spec("ir", 0.1, 0.0, 0.0, 4, 0.1, 0.8),  # the sonar is taken
    ]
    assert [tuple(p) for p in SensorLayout.from_sensors(sensors).pairs] == [(0, 3)]


@pytest.fixture
def pair() -> SensorLayout:
    return SensorLayout.from_sensors([
        _spec("sonar", 0.1, 0.0, 0.0, 30, 0.15, 5.0), _spec("ir", 0.1, 0.0, 0.0, 4, 0.1, 0.8),
        _spec("sonar", -0.1, 0.0, 180.0, 30, 0.15, 5.0),
    ])  # fmt: skip


def test_plan_independent_pairs_nothing(pair: SensorLayout) -> None:
    p = plan_fusion(pair, [0.5, 0.5, 2.0], "independent")
    assert list(p.sonar_idx) == [0, 2] and list(p.ir_idx) == [1] and p.pair_ir.size == 0


def test_plan_gated_cases(pair: SensorLayout) -> None:
    # Agreeing readings fuse into one update (inverse variance).
    p = plan_fusion(pair, [0.50, 0.505, 2.0], "gated")
    assert list(p.sonar_idx) == [2] and p.ir_idx.size == 0
    assert list(p.pair_sonar) == [0] and list(p.pair_ir) == [1]
    x, s = inverse_variance(0.5, float(sigma_sonar(0.5)), 0.505, float(sigma_ir(0.505)))
    assert p.xhat_m[0] == pytest.approx(float(x)) and p.sigma_hat_m[0] == pytest.approx(float(s))
    # The gate fails with the IR seeing farther: IR independent, sonar with its IR axis cleared.
    p = plan_fusion(pair, [0.40, 0.70, 2.0], "gated")
    assert list(p.ir_idx) == [1] and list(p.cleared_sonar) == [0] and list(p.cleared_ir) == [1]
    assert p.clear_m[0] == pytest.approx(0.70 - 2.5 * float(sigma_ir(0.70)))
    plain = plan_fusion(pair, [0.40, 0.70, 2.0], "gated", FusionRules(clear_ir_axis=False))
    assert list(plain.sonar_idx) == [0, 2] and plain.cleared_sonar.size == 0
    # ... or nearer: both independent.
    p = plan_fusion(pair, [0.70, 0.40, 2.0], "gated")
    assert list(p.sonar_idx) == [0, 2] and list(p.ir_idx) == [1] and p.cleared_sonar.size == 0
    # IR no echo with a sonar surface inside the IR's range: its free ray stops short of it.
    p = plan_fusion(pair, [0.50, None, 2.0], "gated")
    assert list(p.sonar_idx) == [0, 2] and list(p.ir_idx) == [1]
    assert p.ir_max_m[1] == pytest.approx(0.50 - 2.5 * float(sigma_sonar(0.5)) - 0.05)
    p = plan_fusion(pair, [0.50, None, 2.0], "gated", FusionRules(truncate_ir_no_echo=False))
    assert p.ir_max_m[1] == 0.8
    # ... beyond it: the IR's no-echo ray to its r_max.
    p = plan_fusion(pair, [2.50, np.nan, 2.0], "gated")
    assert list(p.ir_idx) == [1] and p.ir_max_m[1] == 0.8
    # An IR echo outside its valid range: sonar only.
    p = plan_fusion(pair, [0.50, 0.95, 2.0], "gated")
    assert list(p.sonar_idx) == [0, 2] and p.ir_idx.size == 0


def _ir_cells(tm: TileMap, x0: float, x1: float) -> np.ndarray:
    """Log-odds of the cells on the x axis (y in [0, 0.05)) between x0 and x1."""
    res = tm.resolution_m
    ix0, ix1 = math.floor(x0 / res), math.floor(x1 / res)
    return tm.read_logodds(ix0, 0, ix1 - ix0 + 1, 1)[0]


def test_case_4_keeps_the_ir_no_echo_ray_where_the_map_holds_the_sonar_band_free(pair: SensorLayout) -> None:
    # The robot at (0, 0.025) facing +x: the sonar hears something at 0.5 m inside its cone, the IR on the
    # same axis nothing. On a blank map (the band unknown) the IR's free ray stops short of 0.5 m; on a
    # map whose cells at 0.5-0.65 m along the axis are free (the echo came from off the axis: a jamb), it
    # reaches its 0.8 m; where they are occupied (an IR-blind wall), it stops short again.
    pose = np.array([0.0, 0.025, 0.0])
    ranges = [0.50, None, np.nan]
    sensor_x = 0.1  # the pair's mount

    def after(prior: float | None, rules: FusionRules | None = None) -> np.ndarray:
        tm = TileMap(0.05)
        if prior is not None:
            ix0, ix1 = math.floor((sensor_x + 0.45) / 0.05), math.floor((sensor_x + 0.7) / 0.05)
            pool, lut, _, _ = tm.window(ix0, 0, ix1, 0)  # one tile (cells 0-255)
            pool[lut[0, 0], 0, ix0 : ix1 + 1] = prior
        before = _ir_cells(tm, sensor_x + 0.72, sensor_x + 0.78).copy()
        integrate_scan(tm, pair, pose, ranges, "gated", rules=rules)
        return _ir_cells(tm, sensor_x + 0.72, sensor_x + 0.78) - before

    assert (after(None) == 0.0).all()  # truncated: nothing from the IR at 0.72-0.78 m
    assert (after(-2.0) < 0.0).all()  # the band known free: the IR clears to its range
    assert (after(+2.0) == 0.0).all()  # the band known occupied: truncated
    assert (after(-2.0, FusionRules(trust_free_map=False)) == 0.0).all()  # the map-blind rule


def test_plan_rules_scale_the_ir_noise_and_the_gate(pair: SensorLayout) -> None:
    # 0.40 vs 0.70 fails the gate; an IR sigma 10x too large (variance 100x) or an infinite threshold
    # passes it, and the fused range then sits by the sonar's (the miscalibrated IR weighs little).
    ten = plan_fusion(pair, [0.40, 0.70, 2.0], "gated", FusionRules(ir_sigma_scale=10.0))
    x, s = inverse_variance(0.40, float(sigma_sonar(0.40)), 0.70, 10.0 * float(sigma_ir(0.70)))
    assert list(ten.pair_ir) == [1] and ten.xhat_m[0] == pytest.approx(float(x))
    assert ten.sigma_hat_m[0] == pytest.approx(float(s)) and ten.xhat_m[0] < 0.41
    assert list(plan_fusion(pair, [0.40, 0.70, 2.0], "gated", FusionRules(chi2=math.inf)).pair_ir) == [1]
    for bad in ({"ir_sigma_scale": 0.0}, {"ir_sigma_scale": math.nan}, {"chi2": 0.0}):
        with pytest.raises(BadRequestError):
            FusionRules(**bad)  # type: ignore[arg-type]


def test_plan_ci_keeps_the_more_precise_range(pair: SensorLayout) -> None:
    far = plan_fusion(pair, [0.60, 0.61, 2.0], "ci")  # sonar more precise at 0.6 m
    assert far.xhat_m[0] == 0.60 and far.sigma_hat_m[0] == pytest.approx(float(sigma_sonar(0.6)))
    near = plan_fusion(pair, [0.16, 0.165, 2.0], "ci")  # IR more precise at 0.16 m
    assert near.xhat_m[0] == 0.165 and near.sigma_hat_m[0] == pytest.approx(float(sigma_ir(0.165)))


def test_plan_rejects_bad_input(pair: SensorLayout) -> None:
    with pytest.raises(BadRequestError):
        plan_fusion(pair, [0.5, 0.5], "gated")
    with pytest.raises(BadRequestError):
        plan_fusion(pair, [0.5, 0.5, 0.5], "fused")  # type: ignore[arg-type]


# --- kernel twins --------------------------------------------------------------------------------------


def _maps(seed: int, tile_cells: int = 16) -> tuple[TileMap, np.ndarray]:
    """A TileMap and a dense float32 copy (indexed [iy - oy, ix - ox]) of a random, mostly free map."""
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


def _read(tm: TileMap) -> np.ndarray:
    ox, oy, w, h = BOX
    return tm.read_cells(ox, oy, w, h).astype(np.float64)


def _ray_cells(x: float, y: float, ang: float, length: float) -> list[tuple[int, int, float, float]]:
    """(ix, iy, t_in, t_out) of every cell square the segment meets over a positive length, by t_in."""
    dx, dy = math.cos(ang), math.sin(ang)
    ex, ey = x + length * dx, y + length * dy
    out = []
    for iy in range(math.floor(min(y, ey) / RES) - 1, math.floor(max(y, ey) / RES) + 2):
        for ix in range(math.floor(min(x, ex) / RES) - 1, math.floor(max(x, ex) / RES) + 2):
            lo, hi = 0.0, length
            for o, d, c0 in ((x, dx, ix * RES), (y, dy, iy * RES)):
                if d == 0.0:
                    if not c0 <= o < c0 + RES:
                        lo, hi = 1.0, 0.0
                    continue
                t0, t1 = (c0 - o) / d, (c0 + RES - o) / d
                lo, hi = max(lo, min(t0, t1)), min(hi, max(t0, t1))
            if hi - lo > 1e-12:
                out.append((ix, iy, lo, hi))
    return sorted(out, key=lambda c: c[2])


def _twin_ir(  # noqa: PLR0917
    dense: np.ndarray, poses: np.ndarray, ranges: np.ndarray, echo: np.ndarray, rmax: np.ndarray, p: IRModelParams
) -> int:
    ox, oy = BOX[0], BOX[1]
    n = 0
    for k in range(poses.shape[0]):
        hit = bool(echo[k]) and ranges[k] < rmax[k]
        cells = _ray_cells(poses[k, 0], poses[k, 1], poses[k, 2], ranges[k] if hit else rmax[k])
        for j, (ix, iy, _, _) in enumerate(cells):
            last = j == len(cells) - 1
            lv = (p.l_occ if last else p.l_free) if hit else p.no_echo_weight * p.l_free
            v = float(dense[iy - oy, ix - ox]) + lv
            dense[iy - oy, ix - ox] = np.float32(min(max(v, -p.l_max), p.l_max))
            n += 1
    return n


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ir_kernel_matches_twin(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 60
    poses = np.c_[rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-4.0, 4.0, n)]
    ranges = rng.uniform(0.02, 1.0, n)
    echo = rng.random(n) < 0.8
    rmax = rng.choice([0.8, 1.0], n)
    p = IRModelParams(l_max=4.0)
    tm, dense = _maps(seed)
    n_fast = integrate_ir(tm, poses, ranges, echo, rmax, p)
    n_twin = _twin_ir(dense, poses, ranges, echo, rmax, p)
    assert n_fast == n_twin > 0
    np.testing.assert_allclose(_read(tm), dense, atol=1e-5)


def _twin_recursion(q: np.ndarray, a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """docs/algorithms.md §2.4 verbatim over n cells sorted by range: S, E forward, U backward (0/0 -> 1)."""
    n = q.shape[0]
    s, e, u = np.ones(n + 1), np.zeros(n + 1), np.zeros(n)
    for k in range(n):
        s[k + 1] = s[k] * (1.0 - q[k])
        e[k + 1] = e[k] + w[k] * s[k] * q[k]
    for k in range(n - 2, -1, -1):
        u[k] = w[k + 1] * q[k + 1] + (1.0 - q[k + 1]) * u[k + 1]
    num = e[:n] + s[:n] * (a * w + (1.0 - a) * u)
    den = e[:n] + s[:n] * (b * w + (1.0 - b) * u)
    assert s[:n].min() > 1e-280, "twin S underflows: the scenario cannot check the kernel"
    lam = np.ones(n)
    ok = den > 0.0
    lam[ok] = num[ok] / den[ok]
    return lam


def _twin_beam(  # noqa: PLR0917
    x: float, y: float, th: float, length: float, ir_beam: float, rng_m: float, sig: float
) -> dict[tuple[int, int], float]:
    """Cells the K rays across the IR aperture meet up to ``length``, with their weight (kernels_ir.py)."""
    k = 1 + 2 * math.ceil(length * math.tan(0.5 * ir_beam) / (0.5 * RES)) if length > 0 else 0
    out: dict[tuple[int, int], float] = {}
    cdf = lambda v: 0.5 * (1.0 + math.erf(v / math.sqrt(2.0)))  # noqa: E731
    for j in range(k):
        for ix, iy, t0, t1 in _ray_cells(x, y, th - 0.5 * ir_beam + ir_beam * j / (k - 1), length):
            mass = cdf((t1 - rng_m) / sig) - cdf((t0 - rng_m) / sig) if sig > 0 else t1 - t0
            if mass > 0.0:
                out[(ix, iy)] = out.get((ix, iy), 0.0) + mass / k
    return out


def _twin_fused(  # noqa: PLR0917
    dense: np.ndarray, poses: np.ndarray, ranges: np.ndarray, sigmas: np.ndarray, beam: np.ndarray,
    ir_beam: np.ndarray, rmin: np.ndarray, clear: np.ndarray, p: SonarModelParams,
) -> int:  # fmt: skip
    ox, oy = BOX[0], BOX[1]
    count = 0
    e_max = RES / math.sqrt(2.0)
    l0 = math.log(p.prior(RES) / (1.0 - p.prior(RES)))
    for k in range(poses.shape[0]):
        sx, sy, th = poses[k]
        rng_m, sig = float(ranges[k]), float(sigmas[k])
        win = p.window_sigmas * sig
        reach = rng_m + win + e_max
        half = 0.5 * beam[k]
        hw = min(half + 2.0 / math.sqrt(3.0) * e_max / max(rng_m - win - e_max, rmin[k], 0.5 * RES), 1.16)
        if clear[k] >= 0:
            beam_w = _twin_beam(sx, sy, th, min(clear[k], reach), ir_beam[k], 0.0, 0.0)
        else:
            beam_w = _twin_beam(sx, sy, th, rng_m + p.window_sigmas * sig, ir_beam[k], rng_m, sig)
        span = math.ceil(reach / RES) + 3
        c0x, c0y = math.floor(sx / RES), math.floor(sy / RES)
        ix, iy = np.meshgrid(np.arange(c0x - span, c0x + span + 1), np.arange(c0y - span, c0y + span + 1))
        ix, iy = ix.ravel(), iy.ravel()
        dx, dy = (ix + 0.5) * RES - sx, (iy + 0.5) * RES - sy
        # r and phi with the kernel's own float operations: cells mirrored about the axis tie exactly, and
        # the order of tied cells matters to the recursion.
        r = np.sqrt(dx * dx + dy * dy)
        c, s = math.cos(th), math.sin(th)
        phi = np.abs([math.atan2(b * c - a * s, a * c + b * s) for a, b in zip(dx, dy, strict=True)])
        _, _, e, sd, f = twin_cell_terms(dx, dy, RES, th, half, isp2=p.inv_sigma_phi2(beam[k], band=True))
        listed = np.array([(a, b) in beam_w for a, b in zip(ix, iy, strict=True)])
        wl = np.array([beam_w.get((a, b), 0.0) for a, b in zip(ix, iy, strict=True)])
        near = (r > 0) & (r >= rmin[k]) & (r <= reach) & (phi <= hw)
        empty = near & (phi <= half) & (r + e < rng_m - win)
        band = near & (phi <= half + 2.0 * sd) & ~empty & (r + e >= rng_m - win) & (r - e <= rng_m + win)
        if clear[k] >= 0:
            w = np.where(listed | ~band, 0.0, twin_range_weight(r, e, rng_m, sig))
        else:
            r_w = r[wl > 0].min() if (wl > 0).any() else np.inf
            empty &= ~listed & (r < r_w)
            band |= wl > 0
            w = wl
        band &= ~empty
        if w[band].sum() <= 0.0:
            continue
        a = p.b + (p.a0 - p.b) * f
        ce = np.flatnonzero(empty)
        old_e = dense[iy[ce] - oy, ix[ce] - ox].astype(np.float64)
        order = np.lexsort((ix[band], iy[band], phi[band], r[band]))
        cx, cy, af, wf = ix[band][order], iy[band][order], a[band][order], w[band][order]
        old = dense[cy - oy, cx - ox].astype(np.float64)
        occ = 1.0 / (1.0 + np.exp(-(old + l0)))
        q = np.minimum(af * occ + p.b * (1.0 - occ), p.q_max)
        a_centre = p.b + (p.a0 - p.b) * np.exp(-0.5 * phi[ce] ** 2 * p.inv_sigma_phi2(beam[k]))
        ev = twin_free_weight(np.array(rng_m), p) * np.log((1.0 - a_centre) / (1.0 - p.b))
        dense[iy[ce] - oy, ix[ce] - ox] = np.clip(old_e + ev, -p.l_max, p.l_max).astype(np.float32)
        lam = _twin_recursion(q, af, np.full_like(af, p.b), wf / wf.sum())
        dense[cy - oy, cx - ox] = np.clip(old + np.log(lam), -p.l_max, p.l_max).astype(np.float32)
        count += cx.size + ce.size
    return count


def _fused_case(seed: int, n: int = 30) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "poses": np.c_[rng.uniform(-1.0, 1.0, n), rng.uniform(-1.0, 1.0, n), rng.uniform(-4.0, 4.0, n)],
        "ranges": rng.uniform(0.15, 1.2, n),
        "sigmas": np.exp(rng.uniform(math.log(0.003), math.log(0.06), n)),  # sigma_hat up to 1.2 cells
        "beam": np.radians(rng.choice([15.0, 30.0, 30.0, 60.0], n)),
        "ir_beam": np.radians(rng.choice([2.0, 4.0, 8.0], n)),
        "rmin": rng.choice([0.0, 0.15], n),
    }


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_fused_kernel_matches_twin(seed: int) -> None:
    c = _fused_case(seed)
    p = SonarModelParams()
    tm, dense = _maps(seed)
    n_fast = integrate_fused(tm, c["poses"], c["ranges"], c["sigmas"], c["beam"], c["ir_beam"], c["rmin"], 5.0, p)
    n_twin = _twin_fused(dense, c["poses"], c["ranges"], c["sigmas"], c["beam"], c["ir_beam"], c["rmin"],
                         np.full(len(c["ranges"]), -1.0), p)  # fmt: skip
    assert n_fast == n_twin > 0
    np.testing.assert_allclose(_read(tm), dense, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cleared_kernel_matches_twin(seed: int) -> None:
    c = _fused_case(seed)
    clear = np.random.default_rng(50 + seed).uniform(0.0, 1.2, len(c["ranges"]))
    p = SonarModelParams()
    sig = p.sigma_r_rel * c["ranges"] + p.sigma_r_abs_m
    tm, dense = _maps(seed)
    n_fast = integrate_cleared(tm, c["poses"], c["ranges"], c["beam"], c["ir_beam"], clear, c["rmin"], 5.0, p)
    n_twin = _twin_fused(dense, c["poses"], c["ranges"], sig, c["beam"], c["ir_beam"], c["rmin"], clear, p)
    assert n_fast == n_twin > 0
    np.testing.assert_allclose(_read(tm), dense, atol=1e-5)


def test_cleared_update_with_nothing_cleared_is_the_conventional_halting_update() -> None:
    c = _fused_case(7)
    c["ranges"] = np.random.default_rng(7).uniform(0.3, 1.2, len(c["ranges"]))  # no 0/0 band edge cases
    p = SonarModelParams()
    tm_a, _ = _maps(7)
    tm_b, _ = _maps(7)
    n = len(c["ranges"])
    n_a = integrate_cleared(tm_a, c["poses"], c["ranges"], c["beam"], c["ir_beam"], np.zeros(n), c["rmin"], 5.0, p)
    n_b = integrate_readings(tm_b, "halting", c["poses"], c["ranges"], np.ones(n, bool), c["beam"], c["rmin"], 5.0, p)
    assert n_a == n_b
    np.testing.assert_allclose(_read(tm_a), _read(tm_b), atol=1e-4)


def test_fused_update_narrows_the_occupied_region_to_the_ir_beam() -> None:
    pose = np.array([[0.013, 0.017, 0.3]])
    p = SonarModelParams()
    ox, oy, w, h = BOX
    maps = []
    for _ in range(2):  # a map that believes the area free (L = -1), so a return is news
        tm = TileMap(RES, 16)
        pool, _, _, _ = tm.window(ox, oy, ox + w - 1, oy + h - 1)
        pool[:] = -1.0
        maps.append(tm)
    fused, sonar = maps
    integrate_fused(fused, pose, 1.0, 0.006, math.radians(30), math.radians(4), 0.15, 5.0, p)
    integrate_readings(sonar, "halting", pose, [1.0], [True], math.radians(30), 0.15, 5.0, p)
    lf, ls = fused.read_cells(ox, oy, w, h) + 1.0, sonar.read_cells(ox, oy, w, h) + 1.0
    cx, cy = (np.arange(ox, ox + w) + 0.5) * RES - pose[0, 0], (np.arange(oy, oy + h) + 0.5) * RES - pose[0, 1]
    gx, gy = np.meshgrid(cx, cy)
    off_axis_m = np.abs(gy * math.cos(0.3) - gx * math.sin(0.3))  # distance of each cell centre from the axis
    # Occupied evidence: on cells the 4 deg beam meets (<= 3.5 cm from the axis at 1 m, plus a cell's reach),
    # against across the whole 30 deg arc for the sonar alone.
    assert (lf > 1e-3).any() and off_axis_m[lf > 1e-3].max() < 0.035 + RES * math.sqrt(0.5)
    assert off_axis_m[ls > 1e-3].max() > 0.2
    # The empty region covers the whole cone in both.
    assert (lf < -0.1).sum() >= 0.9 * (ls < -0.1).sum()


def test_kernel_wrappers_reject_bad_input() -> None:
    tm = TileMap(RES)
    p, ip = SonarModelParams(), IRModelParams()
    with pytest.raises(BadRequestError):
        integrate_ir(tm, [[0.0, 0.0]], [0.5], [True], 0.8, ip)
    with pytest.raises(BadRequestError):
        integrate_ir(tm, [[0.0, np.nan, 0.0]], [0.5], [True], 0.8, ip)
    with pytest.raises(BadRequestError):
        integrate_ir(tm, [[0.0, 0.0, 0.0]], [-0.5], [True], 0.8, ip)
    with pytest.raises(BadRequestError):
        integrate_ir(tm, [[0.0, 0.0, 0.0]], [0.5], [True], 0.8, p)  # type: ignore[arg-type]
    with pytest.raises(BadRequestError):
        integrate_fused(tm, [[0.0, 0.0, 0.0]], 0.5, 0.01, math.radians(4), math.radians(30), 0.15, 5.0, p)
    with pytest.raises(BadRequestError):
        integrate_fused(tm, [[0.0, 0.0, 0.0]], 0.5, 0.0, math.radians(30), math.radians(4), 0.15, 5.0, p)
    with pytest.raises(BadRequestError):
        integrate_cleared(tm, [[0.0, 0.0, 0.0]], 0.5, math.radians(30), math.radians(4), -1.0, 0.15, 5.0, p)
    with pytest.raises(BadRequestError):
        IRModelParams(l_free=0.5)
    assert tm.n_tiles == 0
    assert integrate_fused(tm, [[0.0, 0.0, 0.0]], 6.0, 0.01, math.radians(30), math.radians(4), 0.15, 5.0, p) == 0


# --- dynamic layer -------------------------------------------------------------------------------------

S = 1_000_000_000  # ns per s


def test_dynamic_decay_is_exact_and_lazy() -> None:
    dyn = DynamicLayer(RES, 16)
    delta = np.array([[2.0, -1.0, 9.0]])
    dyn.add_increments(10 * S, 0, 0, delta, -np.ones((1, 3)))
    stored = dyn.tilemap.read_cells(0, 0, 3, 1)
    np.testing.assert_array_equal(stored, np.float32([[2.0, -1.0, DYNAMIC_L_MAX]]))  # clamped
    for t in (10, 25, 40, 100):
        f = math.exp(-(t - 10) / T_DECAY_S)
        got = dyn.read_cells(0, 0, 3, 1, t * S)
        np.testing.assert_array_equal(got, (stored.astype(np.float64) * f).astype(np.float32))
    assert dyn.read_cells(0, 0, 3, 1, 5 * S)[0, 0] == stored[0, 0]  # no un-decay
    np.testing.assert_array_equal(dyn.tilemap.read_cells(0, 0, 3, 1), stored)  # reads change nothing
    # Touching a tile decays all of it to the stamp, then adds: what a read at that stamp showed.
    before = dyn.read_cells(0, 0, 3, 1, 40 * S)
    dyn.add_increments(40 * S, 5, 0, np.array([[0.5]]), -np.ones((1, 1)))
    np.testing.assert_array_equal(dyn.tilemap.read_cells(0, 0, 3, 1), before)
    # Another tile (16 cells on) keeps its own stamp.
    dyn.add_increments(40 * S, 20, 0, np.array([[1.0]]), -np.ones((1, 1)))
    assert dyn.read_cells(20, 0, 1, 1, 70 * S)[0, 0] == np.float32(math.exp(-1.0))


def test_dynamic_keeps_occupied_evidence_only_where_the_static_map_was_free() -> None:
    dyn = DynamicLayer(RES, 16)
    delta = np.array([[1.0, 1.0, 1.0, -1.0]])
    static = np.array([[-2.0, 0.0, 3.0, 3.0]])
    assert dyn.add_increments(0, 0, 0, delta, static) == 2
    np.testing.assert_array_equal(dyn.read_cells(0, 0, 4, 1, 0), np.float32([[1.0, 0.0, 0.0, -1.0]]))
    with pytest.raises(BadRequestError):
        dyn.add_increments(-1, 0, 0, delta, static)
    with pytest.raises(BadRequestError):
        dyn.add_increments(0, 0, 0, delta, static[:, :2])


def _scans(n: int) -> tuple[SensorLayout, np.ndarray, np.ndarray, np.ndarray]:
    layout = SensorLayout.from_sensors(_specs(p3dx16_ir8()))
    rng = np.random.default_rng(3)
    poses = np.c_[np.linspace(0.0, 2.0, n), np.zeros(n), np.zeros(n)]
    ranges = np.where(layout.max_range_m < 1.0, rng.uniform(0.2, 0.9, (n, 24)), rng.uniform(0.3, 3.0, (n, 24)))
    ranges[rng.random((n, 24)) < 0.2] = np.nan
    return layout, poses, ranges, (np.arange(n) * 0.1 * S).astype(np.int64)


def test_dynamic_layer_replays_bit_identically_and_leaves_the_static_map_alone() -> None:
    layout, poses, ranges, stamps = _scans(40)
    digests = []
    for read_between in (False, True):
        static, dyn = TileMap(RES), DynamicLayer(RES, 32)
        for k in range(len(stamps)):
            integrate_scan_layers(static, dyn, int(stamps[k]), layout, poses[k], ranges[k], "gated")
            if read_between:
                dyn.read_cells(-80, -80, 160, 160, int(stamps[k]) + 7 * S)
        digests.append((static.digest(), dyn.digest()))
    assert digests[0] == digests[1]
    plain = TileMap(RES)
    for k in range(len(stamps)):
        integrate_scan(plain, layout, poses[k], ranges[k], "gated")
    assert plain.digest() == digests[0][0]


def test_navigation_probability_is_the_maximum() -> None:
    p = navigation_probability([[0.0, 2.0, -3.0]], [[1.0, -1.0, -5.0]])
    np.testing.assert_allclose(p, [[1 / (1 + math.exp(-1.0)), 1 / (1 + math.exp(-2.0)), 1 / (1 + math.exp(3.0))]])
    with pytest.raises(BadRequestError):
        navigation_probability([[0.0]], [[0.0, 0.0]])
