"""The update kernels against slow, obviously correct twins written here in plain Python/numpy.

The twins enumerate every cell of a square box around the sensor, test the cone with atan2, sort the whole
footprint by (r, |phi|, iy, ix) and run the full S/E/U recursion of ALGORITHMS.md 2.4 over all of it (no
shortcut), then apply the clamped update to a dense float32 array.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from services.errors import BadRequestError
from services.mapper import kernels
from services.mapper.sensor_model import (
    P_HEADER,
    P_TABLE_INV_H,
    TABLE_INTERVALS,
    SonarModelParams,
    empty_evidence,
    pack_params,
)
from services.mapper.tiles import TileMap
from services.mapper.update import Model, integrate_readings, sensor_world_poses

# --- the twins ------------------------------------------------------------------------------------


def _twin_recursion(q: np.ndarray, a: np.ndarray, b: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, float]:
    """2.4 verbatim: S, E forward, U backward, lambda = num / den (0/0 -> 1). Also returns min S."""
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


class DenseMap:
    """float32 cells [ox, ox + W) x [oy, oy + H), indexed [iy - oy, ix - ox]."""

    def __init__(self, values: np.ndarray, ox: int, oy: int) -> None:
        self.L = values.astype(np.float32).copy()
        self.ox, self.oy = ox, oy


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
    for k in range(poses.shape[0]):
        sx, sy, th = poses[k]
        rng, half = float(ranges[k]), 0.5 * float(beam[k])
        has_echo = bool(echo[k]) and rng < rmax[k]
        if not has_echo and p.no_echo == "skip":
            continue
        if has_echo:
            sig_r = p.sigma_r_m(rng, res)
            win = p.window_sigmas * sig_r
            if model == "simplified":
                win = max(p.eps_r_cells * res, win)
            reach = rng + win
        else:
            reach = p.free_range_frac * rmax[k]
        ixs = np.arange(math.floor((sx - reach) / res) - 2, math.ceil((sx + reach) / res) + 2)
        iys = np.arange(math.floor((sy - reach) / res) - 2, math.ceil((sy + reach) / res) + 2)
        ix, iy = np.meshgrid(ixs, iys)
        dx = (ix + 0.5) * res - sx
        dy = (iy + 0.5) * res - sy
        r = np.hypot(dx, dy)
        phi = np.abs(np.arctan2(np.sin(np.arctan2(dy, dx) - th), np.cos(np.arctan2(dy, dx) - th)))
        cone = (phi <= half) & (r >= rmin[k]) & (r > 0.0)
        foot = cone & ((r - rng <= win) if has_echo else (r < reach))
        ix, iy, r, phi = ix[foot], iy[foot], r[foot], phi[foot]
        if ix.size == 0:
            continue
        rows, cols = iy - dm.oy, ix - dm.ox
        assert rows.min() >= 0 and cols.min() >= 0, "dense twin map too small"
        assert rows.max() < dm.L.shape[0] and cols.max() < dm.L.shape[1], "dense twin map too small"
        old = dm.L[rows, cols].astype(np.float64)
        g = np.maximum(0.0, 1.0 - (phi / half) ** 2)
        h = 1.0 - p.h_slope * r / rmax[k]
        if model == "simplified":
            if has_echo:
                d = r - rng
                delta = np.where(d < -win, p.l_free, np.where(np.abs(d) <= win, p.l_occ, 0.0)) * g * h
            else:
                delta = p.free_weight * p.l_free * g * h
        else:
            a = p.a0 * np.exp(-(phi**2) / (2.0 * (p.sigma_phi_frac * beam[k]) ** 2))
            if not has_echo:
                delta = p.free_weight * np.log((1.0 - a) / (1.0 - p.b))
            else:
                order = np.lexsort((ix, iy, phi, r))
                rows, cols, old, r, a = rows[order], cols[order], old[order], r[order], a[order]
                occ = 1.0 / (1.0 + np.exp(-old))
                q = np.minimum(a * occ + p.b * (1.0 - occ), p.q_max)
                d = r - rng
                w = np.where(np.abs(d) <= win, np.exp(-(d**2) / (2.0 * sig_r**2)), 0.0)
                if w.sum() == 0.0:
                    continue
                lam, s_min = _twin_recursion(q, a, np.full_like(a, p.b), w / w.sum())
                assert s_min > 1e-280, "twin S underflows: the scenario cannot check the kernel"
                delta = np.log(lam)
        dm.L[rows, cols] = np.clip(old + delta, -p.l_max, p.l_max).astype(np.float32)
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
    """Ranges near r_min and narrow cones: some occupied regions hold no cell centre (skipped beams)."""
    tm, dm = _maps(6)
    rng = np.random.default_rng(6)
    n = 60
    case = {
        "poses": np.c_[rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(-4, 4, n)],
        "ranges": rng.uniform(0.1, 0.6, n),
        "echo": np.ones(n, dtype=bool),
        "beam": np.radians(rng.choice([5.0, 15.0, 30.0], n)),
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
    assert cells.max() == np.float32(7.0)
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
        lam = kernels._halting_lambda(q, a, b, w)
        np.testing.assert_allclose(lam, _enumerate_lambda(p_occ, a, b, w), rtol=1e-12, atol=0.0)
        np.testing.assert_allclose(lam, _twin_recursion(q, a, b, w)[0], rtol=1e-13, atol=0.0)


def test_recursion_zero_over_zero_is_one() -> None:
    lam = kernels._halting_lambda(np.full(3, 0.5), np.full(3, 0.9), np.full(3, 0.02), np.zeros(3))
    assert (lam == 1.0).all()


def test_math_helpers_are_accurate() -> None:
    @np.vectorize
    def atan(t: float) -> float:
        return float(kernels._atan_small(t))

    t = np.linspace(0.0, 0.66, 2001)
    assert np.abs(atan(t) - np.arctan(t)).max() < 3e-16
    y = -np.linspace(0.0, 60.0, 3001)
    assert np.abs(np.vectorize(kernels._exp_neg)(y) / np.exp(y) - 1.0).max() < 1e-13
    x = np.exp(np.linspace(-20.5, 20.5, 3001))
    assert np.abs(np.vectorize(kernels._log_pos)(x) - np.log(x)).max() < 2e-15


def test_packed_table_matches_empty_evidence() -> None:
    p = SonarModelParams()
    packed = pack_params(p)
    x = np.linspace(0.0, 0.5 / p.sigma_phi_frac, 10007)
    u = np.minimum(x * packed[P_TABLE_INV_H], TABLE_INTERVALS - 1e-9)
    i = u.astype(np.int64)
    f = u - i
    c = packed[P_HEADER:].reshape(-1, 4)[i]
    approx = c[:, 0] + f * (c[:, 1] + f * (c[:, 2] + f * c[:, 3]))
    assert np.abs(approx - empty_evidence(x, p)).max() < 1e-10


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
        SonarModelParams(a0=0.01)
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
