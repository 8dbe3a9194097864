"""HIMM histogram grid and VFH steering (services/planning/vfh.py): kernels against slow twins, the reference
densities of docs/algorithms.md §6.2, valley and steering rules on hand-built histograms, and an office-world run
steered by VFH alone."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from clients.sim.sonar import SonarRing, sensor_world_poses
from clients.sim.worlds import get_world
from schemas.presets import PRESETS
from schemas.wire import SensorSpec
from services.planning.errors import PlanningRequestError
from services.planning.vfh import (
    HimmParams,
    HistogramGrid,
    VfhParams,
    certainty_from_logodds,
    choose_heading,
    find_valleys,
    from_occupancy,
    sector_of,
    smooth_histogram,
    turn_limited_speed,
    wrap_angle,
)

ALPHA = math.radians(5.0)


# -- slow twins -------------------------------------------------------------------------------------------------
def slow_line(x0: int, y0: int, x1: int, y1: int) -> list[tuple[int, int]]:
    """Textbook all-octant Bresenham, end cell excluded."""
    cells = []
    dx, dy = abs(x1 - x0), -abs(y1 - y0)
    sx, sy = (1 if x0 < x1 else -1), (1 if y0 < y1 else -1)
    err, x, y = dx + dy, x0, y0
    while (x, y) != (x1, y1):
        cells.append((x, y))
        e2 = 2 * err
        if e2 >= dy:
            err, x = err + dy, x + sx
        if e2 <= dx:
            err, y = err + dx, y + sy
    return cells


def slow_himm(grid, origin, res, poses, ranges, rmax, himm: HimmParams) -> np.ndarray:  # noqa: PLR0917
    g = grid.astype(np.int64)
    ny, nx = g.shape
    for (xs, ys, th), r, rm in zip(poses, ranges, rmax, strict=True):
        echo = bool(0 <= r < rm)
        if not echo and not himm.no_echo_clears:
            continue
        reach = r if echo else rm
        hx = math.floor((xs + reach * math.cos(th) - origin[0]) / res)
        hy = math.floor((ys + reach * math.sin(th) - origin[1]) / res)
        if echo and 0 <= hx < nx and 0 <= hy < ny:
            c = min(15, g[hy, hx] + himm.increment)
            if himm.growth:
                total = float(c)
                for q in (-1, 0, 1):
                    for p in (-1, 0, 1):
                        if (p, q) != (0, 0) and 0 <= hx + p < nx and 0 <= hy + q < ny:
                            total += 0.5 * g[hy + q, hx + p]
                c = min(15, math.floor(total))
            g[hy, hx] = c
        sx, sy = math.floor((xs - origin[0]) / res), math.floor((ys - origin[1]) / res)
        for x, y in slow_line(sx, sy, hx, hy):
            if 0 <= x < nx and 0 <= y < ny:
                g[y, x] = max(0, g[y, x] - himm.decrement)
    return g.astype(np.uint8)


def slow_polar(grid, origin, res, x, y, p: VfhParams, max_d_m: float = math.inf) -> np.ndarray:  # noqa: PLR0917
    h = np.zeros(p.n_sectors)
    cx, cy = math.floor((x - origin[0]) / res), math.floor((y - origin[1]) / res)
    half = p.window_cells // 2
    for iy in range(grid.shape[0]):
        for ix in range(grid.shape[1]):
            if abs(ix - cx) > half or abs(iy - cy) > half:
                continue
            xc, yc = origin[0] + (ix + 0.5) * res, origin[1] + (iy + 0.5) * res
            d_cells = math.hypot(xc - x, yc - y) / res
            if d_cells * res > max_d_m:
                continue
            m = max(0.0, float(grid[iy, ix]) ** 2 * (1.0 - d_cells / p.d_max_cells))
            beta = math.atan2(yc - y, xc - x) % (2 * math.pi)
            h[int(beta // (2 * math.pi / p.n_sectors)) % p.n_sectors] += m
    return h


def slow_smooth(h: np.ndarray, l_half: int) -> np.ndarray:
    out = np.zeros_like(h)
    for q in range(-l_half + 1, l_half):
        out += (l_half - abs(q)) * np.roll(h, -q)
    return out / (2 * l_half - 1)


def slow_mask(grid, origin, res, x, y, p: VfhParams) -> np.ndarray:  # noqa: PLR0917
    reach = math.hypot(p.robot_radius_m + p.stop_margin_m, p.robot_radius_m)
    mask = np.zeros(p.n_sectors, dtype=bool)
    for iy, ix in zip(*np.nonzero(grid >= p.stop_cv), strict=True):
        xc, yc = origin[0] + (ix + 0.5) * res, origin[1] + (iy + 0.5) * res
        d = math.hypot(xc - x, yc - y)
        if d > reach:
            continue
        gamma = math.asin(min(1.0, (p.robot_radius_m + 0.5 * res) / d)) if d > 0 else math.pi
        for k in range(p.n_sectors):
            if abs(wrap_angle((k + 0.5) * p.sector_rad - math.atan2(yc - y, xc - x))) <= gamma + 0.5 * p.sector_rad:
                mask[k] = True
    return mask


def slow_blocked(grid, origin, res, pose, p: VfhParams) -> bool:
    x, y, yaw = pose
    for iy, ix in zip(*np.nonzero(grid >= p.stop_cv), strict=True):
        dx, dy = origin[0] + (ix + 0.5) * res - x, origin[1] + (iy + 0.5) * res - y
        along, across = dx * math.cos(yaw) + dy * math.sin(yaw), -dx * math.sin(yaw) + dy * math.cos(yaw)
        if 0 < along <= p.robot_radius_m + p.stop_margin_m and abs(across) <= p.robot_radius_m:
            return True
    return False


# -- kernels against twins -------------------------------------------------------------------------------------
@pytest.mark.parametrize("himm", [HimmParams(), HimmParams(growth=False), HimmParams(no_echo_clears=True)])
def test_himm_update_matches_slow_twin(himm: HimmParams) -> None:
    rng = np.random.default_rng(5)
    origin, res = (-0.37, 0.21), 0.1
    grid = HistogramGrid(res, (40, 30), origin, himm)
    grid.cv[:] = rng.integers(0, 16, grid.cv.shape) * (rng.random(grid.cv.shape) < 0.3)
    start = grid.cv.copy()
    m = 300
    poses = np.column_stack([rng.uniform(-1.0, 4.0, m), rng.uniform(-0.5, 3.5, m), rng.uniform(-4, 4, m)])
    ranges = rng.uniform(0.0, 3.0, m)
    ranges[rng.random(m) < 0.2] = np.nan
    rmax = np.full(m, 2.5)  # ranges above 2.5 are no-echoes too
    grid.add_readings(poses, ranges, rmax)
    np.testing.assert_array_equal(grid.cv, slow_himm(start, origin, res, poses, ranges, rmax, himm))


def test_bresenham_line_is_the_digital_line() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        x0, y0, x1, y1 = (int(v) for v in rng.integers(-30, 30, 4))
        cells = slow_line(x0, y0, x1, y1)
        assert len(cells) == max(abs(x1 - x0), abs(y1 - y0))
        path = [*cells, (x1, y1)]
        assert all(max(abs(a[0] - b[0]), abs(a[1] - b[1])) == 1 for a, b in itertools.pairwise(path))
        for x, y in cells:  # every cell within half a cell of the exact segment, across its major axis
            if abs(x1 - x0) >= abs(y1 - y0):
                assert abs(y - (y0 + (y1 - y0) * (x - x0) / (x1 - x0))) <= 0.5 + 1e-12
            else:
                assert abs(x - (x0 + (x1 - x0) * (y - y0) / (y1 - y0))) <= 0.5 + 1e-12


def test_polar_histogram_smoothing_mask_and_stop_match_slow_twins() -> None:
    rng = np.random.default_rng(7)
    origin, res = (0.13, -0.41), 0.1
    cv = (rng.integers(0, 16, (50, 60)) * (rng.random((50, 60)) < 0.15)).astype(np.uint8)
    grid = HistogramGrid.from_certainty(cv, res, origin)
    p = VfhParams()
    for _ in range(20):
        x, y, yaw = rng.uniform(1.0, 5.0), rng.uniform(0.5, 4.0), rng.uniform(-4, 4)
        hist = grid.polar_histogram((x, y, yaw), p)
        np.testing.assert_allclose(hist.raw, slow_polar(cv, origin, res, x, y, p), rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(hist.smoothed, slow_smooth(hist.raw, 5), rtol=1e-12, atol=1e-9)
        clipped = grid.polar_histogram((x, y, yaw), p, max_distance_m=0.8)
        np.testing.assert_allclose(clipped.raw, slow_polar(cv, origin, res, x, y, p, 0.8), rtol=1e-12, atol=1e-9)
        np.testing.assert_array_equal(grid.near_mask((x, y, yaw), p), slow_mask(cv, origin, res, x, y, p))
        assert grid.blocked_ahead((x, y, yaw), p) == slow_blocked(cv, origin, res, (x, y, yaw), p)
    h = rng.random(72) * 100
    for l_half in (1, 3, 5, 9):
        np.testing.assert_allclose(smooth_histogram(h, l_half), slow_smooth(h, l_half), rtol=1e-12)


# -- HIMM rules ------------------------------------------------------------------------------------------------
def test_himm_increments_only_the_axis_cell_and_decrements_the_line_before_it() -> None:
    grid = HistogramGrid(0.1, (30, 10))
    grid.cv[5, 3:12] = 2
    pose = np.array([[0.35, 0.55, 0.0]])  # sensor in cell (3, 5), hit at x = 1.55: cell (15, 5)
    grid.add_readings(pose, [1.2], [4.0])
    assert grid.cv[5, 15] == 3  # I+ on the axis cell; its neighbours were empty, so GRO adds nothing
    np.testing.assert_array_equal(grid.cv[5, 3:12], 1)  # I- on the line from the sensor cell, hit cell excluded
    assert grid.cv.sum() == 3 + 9


def test_himm_growth_and_saturation() -> None:
    grid = HistogramGrid(0.1, (30, 10))
    pose = np.array([[0.35, 0.55, 0.0]])
    values = []
    for _ in range(6):
        grid.add_readings(pose, [1.2], [4.0])
        values.append(int(grid.cv[5, 15]))
    assert values == [3, 6, 9, 12, 15, 15]
    grid.cv[4, 15] = 8  # a neighbour: GRO adds floor(8 / 2) on the next hit
    grid.cv[5, 15] = 2
    grid.add_readings(pose, [1.2], [4.0])
    assert grid.cv[5, 15] == 2 + 3 + 4


def test_no_echo_is_ignored_unless_asked_to_clear() -> None:
    for clears, expect in ((False, 5), (True, 4)):
        grid = HistogramGrid(0.1, (60, 10), himm=HimmParams(no_echo_clears=clears))
        grid.cv[5, 20] = 5
        n = grid.add_readings([[0.35, 0.55, 0.0]], [np.nan], [4.0])
        assert grid.cv[5, 20] == expect and n == int(clears)


def test_add_readings_validates_shapes() -> None:
    grid = HistogramGrid(0.1, 20)
    with pytest.raises(PlanningRequestError):
        grid.add_readings(np.zeros((3, 2)), np.zeros(3), 4.0)
    with pytest.raises(PlanningRequestError):
        grid.add_readings(np.zeros((3, 3)), np.zeros(2), 4.0)
    with pytest.raises(PlanningRequestError):
        grid.add_readings(np.zeros((3, 3)), np.zeros(3), -1.0)


def test_recentre_keeps_world_content() -> None:
    grid = HistogramGrid(0.1, 21, (0.0, 0.0))
    grid.cv[12, 14] = 9  # world cell centre (1.45, 1.25)
    grid.recentre(1.52, 1.03)  # robot cell (15, 10) -> centre index 10: shift 5, 0
    assert (grid.origin_x_m, grid.origin_y_m) == pytest.approx((0.5, 0.0))
    assert grid.cv[12, 9] == 9 and grid.cv.sum() == 9
    grid.recentre(100.0, 100.0)
    assert grid.cv.sum() == 0


# -- reference densities (docs/algorithms.md §6.2) -------------------------------------------------------------------
def _wall_histogram(distance_cells: int) -> np.ndarray:
    cv = np.zeros((33, 33), dtype=np.uint8)
    cv[:, 16 + distance_cells] = 15  # one cell thick, spanning the window
    grid = HistogramGrid.from_certainty(cv, 0.1)
    return grid.polar_histogram((1.65, 1.65, 0.0)).smoothed  # robot at the centre of cell (16, 16)


@pytest.mark.parametrize(("distance_cells", "low", "high"), [(5, 190, 520), (10, 275, 390), (15, 0, 285.5)])
def test_wall_reference_densities(distance_cells: int, low: float, high: float) -> None:
    h = _wall_histogram(distance_cells)
    span_deg = math.degrees(math.atan2(16, distance_cells))
    facing = [k for k in range(-36, 36) if 5 * k >= -span_deg and 5 * k + 5 <= span_deg]  # sectors wholly on the wall
    vals = h[np.array(facing) % 72]
    assert low <= vals.min() and vals.max() <= high
    if distance_cells == 10:
        assert int(np.array(facing)[np.argmin(vals)]) % 72 in (71, 0)  # minimum beside the wall normal
    if distance_cells == 15:  # the 1.5 m wall exceeds tau = 150 within about +/-40 deg only
        above = [k for k in range(-36, 36) if h[k % 72] > 150]
        assert (min(above), max(above)) == (-8, 7)


def test_single_cell_reference_density() -> None:
    cv = np.zeros((33, 33), dtype=np.uint8)
    cv[16, 26] = 15  # 1 m east of the robot
    h = HistogramGrid.from_certainty(cv, 0.1).polar_histogram((1.65, 1.65, 0.0)).smoothed
    assert h.max() == pytest.approx(5 * 225 * (1 - 10 / (16 * math.sqrt(2))) / 9) and abs(h.max() - 70) < 0.5
    assert np.argmax(h) == 0


# -- valleys and steering on hand-built histograms -------------------------------------------------------------
def _hist(blocked: list[tuple[int, int]]) -> np.ndarray:
    h = np.zeros(72)
    for a, b in blocked:
        for k in range(a, b + 1):
            h[k % 72] = 500.0
    return h


def test_valleys_wrap_around() -> None:
    h = _hist([(10, 20), (40, 50)])
    assert find_valleys(h, 150.0) == [(21, 39), (51, 9)]
    assert find_valleys(np.zeros(72), 150.0) == [(0, 71)]
    assert find_valleys(np.full(72, 200.0), 150.0) == []


def test_target_deep_in_wide_valley_is_steered_at_exactly() -> None:
    h = _hist([(10, 20), (40, 50)])  # valley 21..39, 19 sectors > s_max = 18: wide
    d = choose_heading(h, math.radians(152.0))  # sector 30: 9 from both borders, not more than s_max / 2
    assert d.mode == "wide" and d.valley == (21, 39)
    assert d.heading_rad == pytest.approx(wrap_angle((21 + 9 + 0.5) * ALPHA))
    h = _hist([(10, 20), (45, 50)])  # valley 21..44 (24 sectors); sector 32 is 11 and 12 from the borders
    d = choose_heading(h, math.radians(162.0))
    assert d.mode == "target" and d.heading_rad == pytest.approx(math.radians(162.0))


def test_target_outside_wide_valley_steers_s_max_half_from_the_nearest_border() -> None:
    h = _hist([(60, 75)])  # blocked 60..3 (wraps), valley 4..59
    d = choose_heading(h, 0.0)  # target sector 0 is blocked; nearest border is 4 (distance 4 vs 13)
    assert d.mode == "wide" and d.valley == (4, 59)
    assert d.heading_rad == pytest.approx((4 + 9 + 0.5) * ALPHA)
    d = choose_heading(h, math.radians(-45.0))  # sector 63: border 59 is 4 away
    assert d.heading_rad == pytest.approx(wrap_angle((59 - 9 + 0.5) * ALPHA))


def test_narrow_valley_steers_at_its_centre_also_across_sector_zero() -> None:
    h = _hist([(6, 66)])  # valley 67..5 (11 sectors) wraps past 0
    d = choose_heading(h, math.radians(90.0))
    assert d.mode == "narrow" and d.valley == (67, 5)
    assert d.heading_rad == pytest.approx(math.radians(1 * 2.5))  # centre of 335 deg .. 30 deg
    h = _hist([(0, 29), (35, 71)])  # valley 30..34
    d = choose_heading(h, 0.0)
    assert d.mode == "narrow" and d.heading_rad == pytest.approx(math.radians(162.5))


def test_free_space_blocked_and_ties() -> None:
    d = choose_heading(np.zeros(72), math.radians(123.0))
    assert d.mode == "free" and d.heading_rad == pytest.approx(math.radians(123.0))
    d = choose_heading(np.full(72, 151.0), 0.0)
    assert d.heading_rad is None and d.mode == "blocked" and "no valley" in (d.reason or "")
    h = _hist([(64, 80)])  # target sector 0 mid-blocked: the valley's two borders are equally far
    up, down = choose_heading(h, 0.0, yaw_rad=math.radians(60)), choose_heading(h, 0.0, yaw_rad=math.radians(-60))
    assert up.heading_rad == pytest.approx((9 + 9 + 0.5) * ALPHA)
    assert down.heading_rad == pytest.approx(wrap_angle((63 - 9 + 0.5) * ALPHA))
    assert choose_heading(h, 0.0, masked=np.arange(72) < 36).heading_rad == down.heading_rad


def test_speed_factor_stop_rule_and_turn_law() -> None:
    cv = np.zeros((40, 40), dtype=np.uint8)
    grid = HistogramGrid.from_certainty(cv, 0.1)
    free = grid.steer((2.05, 2.05, 0.0), (3.5, 2.05))
    assert free.speed_factor == 1.0 and free.heading_rad == pytest.approx(0.0) and not free.blocked_ahead
    grid.cv[20, 23] = 3  # 0.3 m straight ahead: stop rule
    stopped = grid.steer((2.05, 2.05, 0.0), (3.5, 2.05))
    assert stopped.blocked_ahead and stopped.speed_factor == 0.0
    assert stopped.heading_rad is not None and stopped.masked[0] and not stopped.masked[36]
    assert abs(wrap_angle(stopped.heading_rad)) > math.radians(15)  # the heading leaves the masked sectors
    grid.cv[:] = 0
    grid.cv[:, 34] = 15  # wall 1.3 m ahead, robot heading at it: density above tau, factor 1 - h'/h_m
    res = grid.steer((2.05, 2.05, 0.0), (2.05, 3.5))
    assert res.density_ahead > 150 and res.speed_factor == pytest.approx(1 - min(res.density_ahead, 300) / 300)
    assert turn_limited_speed(0.8, 0.5, 1.0) == pytest.approx(0.4)
    assert turn_limited_speed(0.8, 2.0, 1.0, v_min_frac=0.1) == pytest.approx(0.1)


def test_target_clipping_ignores_walls_behind_the_target() -> None:
    cv = np.zeros((40, 40), dtype=np.uint8)
    cv[:, 34] = 15  # wall at x = 3.4 m
    grid = HistogramGrid.from_certainty(cv, 0.1)
    target = (2.8, 2.05)  # 0.75 m ahead, 0.6 m before the wall
    assert grid.steer((2.05, 2.05, 0.0), target).heading.mode in ("free", "target")
    unclipped = grid.steer((2.05, 2.05, 0.0), target, VfhParams(clip_beyond_target_m=None))
    assert unclipped.heading.mode != "free" and sector_of(0.0) not in _valley_sectors(unclipped.valleys)


def _valley_sectors(valleys: list[tuple[int, int]]) -> set[int]:
    return {(s + i) % 72 for s, e in valleys for i in range((e - s) % 72 + 1)}


def test_from_occupancy_maps_probability_and_pools() -> None:
    p = np.array([0.5, 0.4, 0.7, 0.9, 0.999])
    np.testing.assert_array_equal(certainty_from_logodds(np.log(p / (1 - p))), [0, 0, 6, 12, 15])
    lo = np.full((5, 7), -2.0)
    lo[1, 2] = 3.0  # one occupied 0.05 m cell
    lo[4, 6] = np.nan
    grid = from_occupancy(lo, 1.0, 2.0, 0.05)
    assert grid.cv.shape == (3, 4) and grid.resolution_m == 0.1
    assert grid.cv[0, 1] == certainty_from_logodds(np.array([3.0]))[0] and grid.cv.sum() == grid.cv[0, 1]
    assert (grid.origin_x_m, grid.origin_y_m) == (1.0, 2.0)
    with pytest.raises(PlanningRequestError):
        from_occupancy(lo, 0.0, 0.0, 0.03)


# -- simulation ------------------------------------------------------------------------------------------------
_OFS = (0.013, 0.017)  # the office world's offset


def _drive(start: tuple[float, float, float], goal: tuple[float, float], seed: int) -> tuple[bool, float, int]:
    """VFH alone in the office world: p3dx16 ring at the true pose, unicycle, collision radius 0.2 m."""
    world = get_world("office")
    ring = SonarRing(world.segments, [SensorSpec.model_validate(d) for d in PRESETS["p3dx16"]])
    rng = np.random.default_rng(seed)
    grid = HistogramGrid(0.1, (round(world.bounds[2] / 0.1) + 1, round(world.bounds[3] / 0.1) + 1))
    pose = np.array([start[0] + _OFS[0], start[1] + _OFS[1], start[2]])
    target = (goal[0] + _OFS[0], goal[1] + _OFS[1])
    v_max, omega_max, dt = 0.4, math.radians(60.0), 0.1
    min_clear = math.inf
    for step in range(1200):
        grid.add_readings(sensor_world_poses(pose, ring.mounts), ring.ranges(pose, rng), ring.max_range_m)
        if math.hypot(target[0] - pose[0], target[1] - pose[1]) < 0.3:
            return True, min_clear, step
        res = grid.steer(pose, target)
        err = 0.0 if res.heading_rad is None else wrap_angle(res.heading_rad - pose[2])
        omega = float(np.clip(2.0 * err, -omega_max, omega_max)) if res.heading_rad is not None else omega_max
        v = v_max * turn_limited_speed(res.speed_factor, omega, omega_max)
        pose[2] = wrap_angle(pose[2] + omega * dt)
        pose[0] += v * math.cos(pose[2]) * dt
        pose[1] += v * math.sin(pose[2]) * dt
        min_clear = min(min_clear, float(world.clearance(pose[0], pose[1])))
        if min_clear < 0.2:
            return False, min_clear, step
    return False, min_clear, 1200


@pytest.mark.parametrize(
    ("start", "goal", "seed"),
    [
        ((1.0, 7.0, 0.0), (16.0, 7.0), 0),  # 15 m along the 2 m main corridor, past eight 1 m doors
        ((3.0, 7.0, 0.0), (9.9, 12.5), 1),  # main corridor into the 1.8 m side corridor (a wide opening)
        ((6.2, 3.0, 0.0), (8.9, 3.0), 2),  # round the 0.6 m pillar straight ahead in south room 2
        ((11.0, 1.2, math.pi / 2), (14.0, 5.0), 3),  # past the cabinet of south room 3 to 0.9 m off the wall
    ],
)
def test_vfh_alone_reaches_goal_in_office_without_collision(start, goal, seed) -> None:
    reached, min_clear, steps = _drive(start, goal, seed)
    assert reached, (min_clear, steps)
    assert min_clear >= 0.3
