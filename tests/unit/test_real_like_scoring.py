"""Real-like scoring (clients/sim/scoring.py), the naive baseline (clients/sim/naive.py) and the cell walk
(clients/sim/raycells.py): hand-made grids with known answers, and the kernels against slow twins."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clients.sim.groundtruth import EXCLUDED, FREE, OCCUPIED, GroundTruth, ground_truth
from clients.sim.naive import CLAMP, FREE_LOGODDS, OCCUPIED_LOGODDS, naive_logodds, reading_arrays
from clients.sim.raycells import first_surface, max_cells, segment_cells
from clients.sim.scoring import (
    Observable,
    Scorer,
    compose_mounts,
    dilate_disc,
    observable_cells,
    observable_from_sensor_poses,
    sensor_table,
    surface_distance_m,
    thin_poses,
)
from clients.sim.sonar import cast_rays
from clients.sim.world import World, from_rectangles
from schemas.wire import Pose2D, RobotConfig, Scan
from services.mapper.update import sensor_world_poses

RES = 0.05
# A 6 x 5 m room, walls off the cell lattice (a surface on a cell boundary makes no OCCUPIED cell).
INTERIOR = (1.013, 1.017, 7.013, 6.017)


def room(inset_m: float = 0.0, solids: tuple[tuple[float, float, float, float], ...] = ()) -> World:
    x0, y0, x1, y1 = INTERIOR
    return from_rectangles("t", (0.0, 0.0, 8.0, 7.0), (x0 + inset_m, y0 + inset_m, x1 - inset_m, y1 - inset_m),
                           solids)  # fmt: skip


def perfect(truth: GroundTruth) -> np.ndarray:
    """The ideal map of a truth grid: occupied cells 0.99, free 0.01, excluded unknown."""
    return np.select([truth.grid == OCCUPIED, truth.grid == FREE], [0.99, 0.01], 0.5)


def everything(truth: GroundTruth) -> Observable:
    seen = np.ones(truth.grid.shape, dtype=bool)
    return Observable(seen, truth.grid == OCCUPIED, truth.grid != EXCLUDED)


def scorer(world: World) -> Scorer:
    truth = ground_truth(world, RES, origin_xy_m=(0.0, 0.0))
    return Scorer(truth, everything(truth), surface_distance_m(truth, world))


# --- scores on hand-made maps ------------------------------------------------------------------------


def test_perfect_map_scores_one_one_one_zero() -> None:
    sc = scorer(room())
    s = sc.score(perfect(sc.truth))
    assert (s.precision, s.recall, s.f1, s.false_free, s.coverage) == (1.0, 1.0, 1.0, 0.0, 1.0)
    assert s.n_walls == s.n_occupied == sc.truth.n_occupied > 0


def test_map_off_by_0_3_m_scores_zero_and_off_by_0_1_m_scores_one() -> None:
    sc = scorer(room())
    for inset, expect in ((0.3, 0.0), (0.1, 1.0)):
        # The walls of a room shrunk by ``inset`` on every side: every wall cell that far from the truth's.
        shrunk = ground_truth(room(inset), RES, origin_xy_m=(0.0, 0.0))
        p = np.where(shrunk.grid == OCCUPIED, 0.99, 0.5)
        s = sc.score(p)
        assert (s.precision, s.recall, s.f1) == (expect, expect, expect), inset
        assert s.false_free == 0.0


def test_all_free_all_unknown_and_walls_only_maps() -> None:
    sc = scorer(room())
    free = sc.score(np.full(sc.truth.grid.shape, 0.1))
    assert (free.precision, free.recall, free.f1, free.false_free, free.coverage) == (0.0, 0.0, 0.0, 1.0, 1.0)
    unknown = sc.score(np.full(sc.truth.grid.shape, 0.5))
    assert (unknown.precision, unknown.recall, unknown.false_free, unknown.coverage) == (0.0, 0.0, 0.0, 0.0)
    walls = sc.score(np.where(sc.truth.grid == OCCUPIED, 0.99, 0.5))
    assert (walls.precision, walls.recall, walls.false_free) == (1.0, 1.0, 0.0)
    assert walls.coverage == pytest.approx(sc.truth.n_occupied / (sc.truth.n_occupied + sc.truth.n_free))


def test_thresholds_and_half_the_walls_read_free() -> None:
    sc = scorer(room())
    p = perfect(sc.truth)
    rows = np.arange(p.shape[0])[:, None] * np.ones(p.shape[1], dtype=int)
    low = (sc.truth.grid == OCCUPIED) & (rows < p.shape[0] // 2)
    p[low] = 0.2  # the walls of the lower half read free
    s = sc.score(p)
    assert s.false_free == pytest.approx(low.sum() / sc.truth.n_occupied)
    assert s.precision == 1.0 and 0.0 < s.recall < 1.0
    # At p = 0.66 a cell is occupied under the default threshold, not under 0.7.
    p2 = np.where(sc.truth.grid == OCCUPIED, 0.66, 0.5)
    assert sc.score(p2).recall == 1.0
    assert sc.score(p2, occ_thresh=0.7).recall == 0.0


def test_spurious_cells_cost_precision_only_beyond_0_2_m() -> None:
    sc = scorer(room())
    p = perfect(sc.truth)
    gx = np.arange(p.shape[1]) * RES + RES / 2
    gy = np.arange(p.shape[0]) * RES + RES / 2
    near = (abs(gy - 1.175) < RES / 4)[:, None] & ((gx > 3.0) & (gx < 4.0))[None, :]  # 0.158 m off the wall
    far = (abs(gy - 3.525) < RES / 4)[:, None] & ((gx > 3.0) & (gx < 4.0))[None, :]  # the room's middle
    p[near] = 0.99
    assert sc.score(p).precision == 1.0
    p[far] = 0.99
    s = sc.score(p)
    assert s.precision == pytest.approx(1.0 - far.sum() / s.n_occupied)


def test_dilate_disc_is_centre_distance() -> None:
    m = np.zeros((11, 11), dtype=bool)
    m[5, 5] = True
    d = dilate_disc(m, 2.0)
    rr, cc = np.mgrid[0:11, 0:11]
    assert (d == ((rr - 5) ** 2 + (cc - 5) ** 2 <= 4)).all()
    assert d.sum() == 13


def test_shape_mismatch_is_refused() -> None:
    sc = scorer(room())
    with pytest.raises(ValueError, match="align it first"):
        sc.score(np.zeros((3, 3)))


# --- observable cells ----------------------------------------------------------------------------------


def test_observable_walls_need_range_beam_and_line_of_sight() -> None:
    # A partition (x 4.0-4.15, y 2.5-4.5) between the sensor at (2, 3.51) facing +x and the east wall.
    world = room(solids=((4.013, 2.517, 4.163, 4.517),))
    truth = ground_truth(world, RES, origin_xy_m=(0.0, 0.0))
    beam = math.radians(30.0)
    obs = observable_from_sensor_poses(truth, world, np.array([[2.0, 3.51, 0.0]]), np.array([beam]),
                                       np.array([10.0]))  # fmt: skip
    gx = np.arange(truth.grid.shape[1]) * RES + RES / 2
    gy = np.arange(truth.grid.shape[0]) * RES + RES / 2
    rr, cc = np.nonzero(obs.walls)
    # Seen walls: the partition's west face only (its shadow hides the east wall, and the 30 deg beam
    # reaches y 2.5-4.5 only beyond 1.9 m).
    assert len(rr) > 0
    assert (abs(gx[cc] - 4.013) < RES).all()
    assert (abs(gy[rr] - 3.51) <= math.tan(beam / 2) * 2.013 + RES).all()
    assert not obs.walls[:, gx > 4.2].any()
    # The cells between the sensor and the partition on the axis are seen and free.
    axis_row = int(3.51 / RES)
    assert obs.cells[axis_row, int(2.1 / RES) : int(3.95 / RES)].all()
    # Out of range: nothing of the partition 2 m away is seen with a 1.5 m sensor.
    short = observable_from_sensor_poses(truth, world, np.array([[2.0, 3.51, 0.0]]), np.array([beam]),
                                         np.array([1.5]))  # fmt: skip
    assert not short.walls.any() and short.cells.any()
    # Facing away (-x): the west wall at 0.99 m, not the partition.
    back = observable_from_sensor_poses(truth, world, np.array([[2.0, 3.51, math.pi]]), np.array([beam]),
                                        np.array([10.0]))  # fmt: skip
    rr, cc = np.nonzero(back.walls)
    assert len(rr) > 0 and (abs(gx[cc] - 1.013) < RES).all()


def test_observable_cells_compose_mounts_and_thin_poses() -> None:
    world = room()
    truth = ground_truth(world, RES, origin_xy_m=(0.0, 0.0))
    config = RobotConfig(robot_id="r1", map_id="m", preset="p3dx16")
    poses = np.array([[3.0, 3.0, 0.0], [3.01, 3.0, 0.0], [3.2, 3.0, 0.0], [3.2, 3.0, 0.05], [3.2, 3.0, 0.1]])
    assert thin_poses(poses).tolist() == [0, 2, 4]  # 1 cm and 2.9 deg are too little
    obs = observable_cells(truth, world, {"r1": poses}, {"r1": config})
    mounts, beam, rmax = sensor_table(config)
    sensor_poses = compose_mounts(poses[[0, 2, 4]], mounts).reshape(-1, 3)
    direct = observable_from_sensor_poses(truth, world, sensor_poses, np.tile(beam, 3), np.tile(rmax, 3))
    assert (obs.seen == direct.seen).all()
    # A ring of 16 sonars in a 6 x 5 m room with 5 m range sees nearly every wall.
    assert obs.walls.sum() / truth.n_occupied > 0.9
    empty = observable_cells(truth, world, {}, {})
    assert not empty.seen.any()


def test_compose_mounts_matches_the_mapper() -> None:
    config = RobotConfig(robot_id="r1", map_id="m", preset="p3dx16")
    mounts, _, _ = sensor_table(config)
    rng = np.random.default_rng(3)
    for pose in rng.uniform([-5, -5, -math.pi], [5, 5, math.pi], (20, 3)):
        assert np.allclose(compose_mounts(pose[None], mounts)[0], sensor_world_poses(pose, mounts), atol=1e-12)


# --- the cell walk ------------------------------------------------------------------------------------


def cells_by_clipping(u0: float, v0: float, u1: float, v1: float) -> list[tuple[int, int]]:
    """Slow twin of segment_cells: every cell whose box the segment meets along a positive length (plus
    the end cell of a zero-length segment), ordered by where the segment enters it (Liang-Barsky)."""
    du, dv = u1 - u0, v1 - v0
    hits = []
    for r in range(math.floor(min(v0, v1)), math.floor(max(v0, v1)) + 1):
        for c in range(math.floor(min(u0, u1)), math.floor(max(u0, u1)) + 1):
            t0, t1 = 0.0, 1.0
            for p, q in ((-du, u0 - c), (du, c + 1 - u0), (-dv, v0 - r), (dv, r + 1 - v0)):
                if p == 0.0:
                    if q < 0:
                        t0, t1 = 1.0, 0.0
                elif p < 0:
                    t0 = max(t0, q / p)
                else:
                    t1 = min(t1, q / p)
            if t1 - t0 > 1e-12:
                hits.append((t0, (r, c)))
    return [rc for _, rc in sorted(hits)] or [(math.floor(v1), math.floor(u1))]


def test_segment_cells_matches_clipping_twin() -> None:
    rng = np.random.default_rng(7)
    buf = np.empty((max_cells(60.0), 2), dtype=np.int64)
    for _ in range(400):
        u0, v0 = rng.uniform(-10, 10, 2)
        length = rng.choice([0.0, 0.3, 2.0, 25.0])
        a = rng.uniform(-math.pi, math.pi)
        u1, v1 = u0 + length * math.cos(a), v0 + length * math.sin(a)
        n = segment_cells(u0, v0, u1, v1, buf)
        got = [(int(r), int(c)) for r, c in buf[:n]]
        assert got == cells_by_clipping(u0, v0, u1, v1)
        assert got[0] == (math.floor(v0), math.floor(u0)) and got[-1] == (math.floor(v1), math.floor(u1))
    # Axis-aligned segments.
    assert [tuple(x) for x in buf[: segment_cells(0.5, 0.5, 3.5, 0.5, buf)]] == [(0, 0), (0, 1), (0, 2), (0, 3)]
    assert [tuple(x) for x in buf[: segment_cells(0.5, 0.5, 0.5, -1.5, buf)]] == [(0, 0), (-1, 0), (-2, 0)]


def test_first_surface_matches_the_simulators_rays() -> None:
    world = room(solids=((4.013, 2.517, 4.163, 4.517),))
    rng = np.random.default_rng(5)
    origins = rng.uniform([1.1, 1.1], [6.9, 5.9], (300, 2))
    angles = rng.uniform(-math.pi, math.pi, 300)
    expect = cast_rays(origins, angles, world.segments)
    seg = world.segments
    got = [first_surface(x, y, math.cos(a), math.sin(a), seg) for (x, y), a in zip(origins, angles, strict=True)]
    assert np.allclose(got, expect, rtol=0, atol=1e-12)


# --- naive baseline -------------------------------------------------------------------------------------


def scan(seq: int, pose: tuple[float, float, float], ranges: list[float | None]) -> Scan:
    return Scan(robot_id="r1", epoch=0, seq=seq, stamp_ns=seq, odom=Pose2D(x_m=pose[0], y_m=pose[1], yaw_rad=pose[2]),
                ranges_m=ranges)  # fmt: skip


def one_sensor(yaw_deg: float = 0.0, x_m: float = 0.0) -> RobotConfig:
    return RobotConfig(robot_id="r1", map_id="m", sensors=[
        {"kind": "sonar", "mount": {"x_m": x_m, "y_m": 0.0, "yaw_deg": yaw_deg}, "beam_width_deg": 30.0,
         "min_range_m": 0.15, "max_range_m": 5.0}])  # fmt: skip


def test_naive_one_echo_free_axis_and_occupied_end() -> None:
    truth = ground_truth(room(), RES, origin_xy_m=(0.0, 0.0))
    cfg = {"r1": one_sensor(x_m=0.1)}
    grid = naive_logodds(truth, [("r1", scan(0, (2.01, 3.01, 0.0), [1.0]))], cfg)
    row = int(3.01 / RES)
    # Sensor at x 2.11 (mount 0.1 m ahead), echo at 3.11: cells 42..61 free, 62 occupied, nothing else.
    assert grid[row, 42:62].tolist() == [FREE_LOGODDS] * 20
    assert grid[row, 62] == OCCUPIED_LOGODDS
    assert np.count_nonzero(grid) == 21
    # No echo: nothing.
    assert not naive_logodds(truth, [("r1", scan(0, (2.01, 3.01, 0.0), [None]))], cfg).any()
    # The clamp: 20 echoes at the same place saturate at +-7.
    many = [("r1", scan(k, (2.01, 3.01, 0.0), [1.0])) for k in range(20)]
    grid = naive_logodds(truth, many, cfg)
    assert grid[row, 62] == CLAMP and grid[row, 42] == -CLAMP


def test_naive_poses_are_the_mappers() -> None:
    cfg = {"r1": RobotConfig(robot_id="r1", map_id="m", preset="p3dx16")}
    s = scan(0, (2.5, 3.0, 0.7), [1.0] * 16)
    poses, ranges = reading_arrays([("r1", s)], cfg)
    mounts, _, _ = sensor_table(cfg["r1"])
    assert np.allclose(poses, sensor_world_poses(np.array([2.5, 3.0, 0.7]), mounts), atol=1e-12)
    assert ranges.tolist() == [1.0] * 16


def naive_twin(truth: GroundTruth, poses: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    grid = np.zeros(truth.grid.shape)
    s = truth.resolution_m
    for (x, y, yaw), r in zip(poses, ranges, strict=True):
        if math.isnan(r):
            continue
        cells = cells_by_clipping(x / s, y / s, (x + r * math.cos(yaw)) / s, (y + r * math.sin(yaw)) / s)
        for k, (row, col) in enumerate(cells):
            if 0 <= row < grid.shape[0] and 0 <= col < grid.shape[1]:
                if k < len(cells) - 1:
                    grid[row, col] = max(grid[row, col] + FREE_LOGODDS, -CLAMP)
                else:
                    grid[row, col] = min(grid[row, col] + OCCUPIED_LOGODDS, CLAMP)
    return grid


def test_naive_kernel_matches_twin() -> None:
    truth = ground_truth(room(), 0.1, origin_xy_m=(0.0, 0.0))
    cfg = {"r1": RobotConfig(robot_id="r1", map_id="m", preset="p3dx16")}
    rng = np.random.default_rng(11)
    scans = []
    for k in range(60):
        pose = (float(rng.uniform(1.5, 6.5)), float(rng.uniform(1.5, 5.5)), float(rng.uniform(-3, 3)))
        ranges = [None if rng.random() < 0.2 else float(rng.uniform(0.2, 4.9)) for _ in range(16)]
        scans.append(("r1", scan(k, pose, ranges)))
    grid = naive_logodds(truth, scans, cfg)
    poses, ranges = reading_arrays(scans, cfg)
    assert np.allclose(grid, naive_twin(truth, poses, ranges), atol=1e-12)
    assert (grid > 0).any() and (grid < 0).any()
