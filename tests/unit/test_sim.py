"""Simulator: ray casting against its slow twin, sonar behaviour, worlds, ground truth, motion, robots."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import box

from clients.sim import sonar
from clients.sim.groundtruth import GroundTruth, ground_truth, rasterize
from clients.sim.motion import MotionError, RouteFollower, compose, wrap
from clients.sim.robot import SimRobot, SimStoppedError, fleet, generate_arrays
from clients.sim.world import CORNER, EDGE, World, from_rectangles
from clients.sim.worlds import MIN1997_ROUTE, WORLDS, get_world
from schemas.wire import RobotConfig, Scan, SensorSpec

ROOT = Path(__file__).resolve().parents[2]


# -- slow twins of the numba kernels ---------------------------------------------------------------
def slow_ray(ox: float, oy: float, ang: float, seg: np.ndarray, cos_min: float) -> float:
    d = np.array([math.cos(ang), math.sin(ang)])
    best, best_cos = math.inf, 1.0
    for x1, y1, x2, y2 in seg:
        e = np.array([x2 - x1, y2 - y1])
        # Solve o + t d = a + s e for (t, s).
        m = np.array([[d[0], -e[0]], [d[1], -e[1]]])
        if abs(np.linalg.det(m)) < 1e-14:
            continue
        t, s = np.linalg.solve(m, np.array([x1 - ox, y1 - oy]))
        if t > 1e-9 and -1e-12 <= s <= 1 + 1e-12 and t < best:
            n = np.array([-e[1], e[0]]) / np.linalg.norm(e)
            best, best_cos = t, abs(float(d @ n))
    return math.inf if best_cos < cos_min else best


def slow_beam(pose: np.ndarray, width_rad: float, n_rays: int, seg: np.ndarray, cos_min: float) -> float:
    offs = np.linspace(-width_rad / 2, width_rad / 2, n_rays) if n_rays > 1 else np.zeros(1)
    return min(slow_ray(pose[0], pose[1], pose[2] + o, seg, cos_min) for o in offs)


def random_segments(rng: np.random.Generator, m: int) -> np.ndarray:
    a = rng.uniform(-5, 5, (m, 2))
    ang = rng.uniform(0, 2 * math.pi, m)
    length = rng.uniform(0.2, 4, m)
    return np.hstack([a, a + length[:, None] * np.c_[np.cos(ang), np.sin(ang)]])


@pytest.mark.parametrize("max_incidence_deg", [None, 60.0, 30.0])
def test_cast_rays_matches_slow_twin(max_incidence_deg: float | None) -> None:
    rng = np.random.default_rng(7)
    seg = random_segments(rng, 40)
    origins = rng.uniform(-6, 6, (300, 2))
    angles = rng.uniform(-math.pi, math.pi, 300)
    fast = sonar.cast_rays(origins, angles, seg, max_incidence_deg)
    cos_min = -1.0 if max_incidence_deg is None else math.cos(math.radians(max_incidence_deg))
    slow = np.array([slow_ray(o[0], o[1], a, seg, cos_min) for o, a in zip(origins, angles, strict=True)])
    assert np.isfinite(fast).sum() > 30  # the comparison covers hits, not only misses
    np.testing.assert_array_equal(np.isinf(fast), np.isinf(slow))
    hit = np.isfinite(fast)
    np.testing.assert_allclose(fast[hit], slow[hit], rtol=1e-9, atol=1e-9)


def test_beam_kernel_matches_slow_twin() -> None:
    rng = np.random.default_rng(3)
    seg = random_segments(rng, 30)
    poses = np.c_[rng.uniform(-5, 5, (60, 2)), rng.uniform(-math.pi, math.pi, 60)]
    width = rng.choice([math.radians(30), math.radians(10), 0.0], 60)
    r_min, r_max = np.full(60, 0.0), np.full(60, 50.0)
    model = sonar.SonarModel(max_incidence_deg=60.0, noise=False)
    fast = sonar.simulate_ranges(poses, seg, width, r_min, r_max, model=model)
    for p, w, f in zip(poses, width, fast, strict=True):
        s = slow_beam(p, w, model.n_rays(math.degrees(w)), seg, 0.5)
        assert (math.isnan(f) and math.isinf(s)) or f == pytest.approx(s, abs=1e-9)


def slow_vertex_echo(  # noqa: PLR0917
    pose: np.ndarray, width_rad: float, verts: np.ndarray, seg: np.ndarray, edge_m: float, corner_m: float
) -> float:
    best = math.inf
    for vx, vy, kind in verts:
        d = math.hypot(vx - pose[0], vy - pose[1])
        off = abs(wrap(math.atan2(vy - pose[1], vx - pose[0]) - pose[2]))
        if d > (edge_m if kind == EDGE else corner_m) or off > width_rad / 2:
            continue
        ang = math.atan2(vy - pose[1], vx - pose[0])
        if slow_ray(pose[0], pose[1], ang, seg, -1.0) < d - 1e-6:  # something nearer on the line to it
            continue
        best = min(best, d)
    return best


def test_corner_and_edge_echoes_match_slow_twin() -> None:
    solids = [(2, 2, 3, 3), (0.5, 3.5, 1.5, 5.5), (5, 0.5, 5.2, 2.5)]  # a pillar, a cupboard, a fin
    world = from_rectangles("t", (0, 0, 8, 6), (0.5, 0.5, 7.5, 5.5), solids)
    rng = np.random.default_rng(11)
    xy = rng.uniform(0.6, 7.4, (1500, 2))
    xy = xy[world.is_free(xy[:, 0], xy[:, 1])][:600]
    poses = np.c_[xy, rng.uniform(-math.pi, math.pi, len(xy))]
    width, r_max = math.radians(30), 5.0
    model = sonar.SonarModel(max_incidence_deg=45.0, noise=False, corner_echo=True, edge_range_m=2.0)
    fast = sonar.simulate_ranges(poses, world.segments, width, 0.0, r_max, model=model, vertices=world.vertices)
    plain = sonar.simulate_ranges(poses, world.segments, width, 0.0, r_max,
                                  model=sonar.SonarModel(max_incidence_deg=45.0, noise=False))  # fmt: skip
    cos_min = math.cos(math.radians(45.0))
    n_vertex = 0
    for p, f, q in zip(poses, fast, plain, strict=True):
        rays = slow_beam(p, width, model.n_rays(30.0), world.segments, cos_min)
        vert = slow_vertex_echo(p, width, world.vertices, world.segments, 2.0, r_max * 1.1)
        s = min(rays, vert)
        s = math.nan if s > r_max else s
        assert (math.isnan(f) and math.isnan(s)) or f == pytest.approx(s, abs=1e-9)
        n_vertex += int(vert < rays and vert <= r_max)
        assert math.isnan(q) or math.isnan(f) or f <= q + 1e-12  # a point target only ever shortens a beam
    assert n_vertex >= 10  # the comparison covers beams a vertex decides


def test_world_vertices_are_edges_and_corners() -> None:
    world = from_rectangles("t", (0, 0, 10, 10), (1, 1, 9, 9), [(4, 4, 5, 5), (1, 6, 3, 9), (6, 1, 7, 2)])
    kinds = {(round(x, 6), round(y, 6)): int(k) for x, y, k in world.vertices}
    assert kinds[(4.0, 4.0)] == kinds[(5.0, 5.0)] == EDGE  # a pillar's corners jut into the room
    assert kinds[(3.0, 6.0)] == EDGE and kinds[(1.0, 6.0)] == CORNER and kinds[(3.0, 9.0)] == CORNER
    assert kinds[(1.0, 1.0)] == kinds[(9.0, 9.0)] == CORNER  # the room's own corners
    assert kinds[(6.0, 2.0)] == kinds[(7.0, 2.0)] == EDGE and kinds[(6.0, 1.0)] == CORNER
    assert (6.5, 1.0) not in kinds and len(kinds) == len(world.vertices)  # no collinear joins, no repeats


def test_an_edge_echoes_where_its_faces_are_specular_misses() -> None:
    # A wedge whose apex (2, 0) points at a sensor at (0.5, 0): its faces lie 80 deg or more off every ray
    # of the 30 deg cone that meets them, so as planes they are specular misses (75 deg), and the planes
    # answer from the room's far wall at x = 5. The apex is an edge: heard within edge_range_m.
    wedge = shapely.Polygon([(2.0, 0.0), (4.0, 0.35), (4.0, -0.35)])
    world = from_rectangles("wedge", (0, -3, 6, 3), (0.2, -2.8, 5, 2.8), [wedge])
    pose = np.array([[0.5, 0.0, 0.0]])

    def r(model: sonar.SonarModel) -> float:
        return float(sonar.simulate_ranges(pose, world.segments, math.radians(30), 0.15, 5.0, model=model,
                                           vertices=world.vertices)[0])  # fmt: skip

    planes = r(sonar.SonarModel(noise=False))
    assert 4.5 <= planes < 4.7
    assert r(sonar.SonarModel(noise=False, edge_range_m=2.0)) == pytest.approx(1.5, abs=1e-12)
    assert r(sonar.SonarModel(noise=False, edge_range_m=1.0)) == planes  # too far to hear
    # Turned 20 deg away, the apex is outside the cone; the room's corners too.
    turned = sonar.simulate_ranges(np.array([[0.5, 0.0, math.radians(20)]]), world.segments, math.radians(30), 0.15,
                                   5.0, model=sonar.SonarModel(noise=False, corner_echo=True, edge_range_m=2.0),
                                   vertices=world.vertices)  # fmt: skip
    assert float(turned[0]) > 1.6


def test_thirty_degree_beam_has_31_rays() -> None:
    assert sonar.SonarModel().n_rays(30.0) == 31
    assert sonar.SonarModel(ray_spacing_deg=0.5).n_rays(30.0) == 61


WALL = np.array([[2.0, -10.0, 2.0, 10.0]])  # a wall x = 2 facing a sensor at the origin


def _one(pose: tuple[float, float, float], **kw: object) -> float:
    model = sonar.SonarModel(**{"noise": False, **kw})  # type: ignore[arg-type]
    return float(sonar.simulate_ranges(np.array([pose]), WALL, math.radians(30), 0.15, 4.0, model=model)[0])


def test_facing_wall_returns_distance() -> None:
    assert _one((0.0, 0.0, 0.0)) == pytest.approx(2.0, abs=1e-12)
    assert _one((0.7, 0.3, 0.0)) == pytest.approx(1.3, abs=1e-12)
    # Tilted by 20 deg: the nearest ray in the cone is 5 deg off the normal.
    assert _one((0.0, 0.0, math.radians(20))) == pytest.approx(2.0 / math.cos(math.radians(5)), abs=1e-9)


def test_noisy_range_is_near_distance() -> None:
    rng = np.random.default_rng(0)
    poses = np.zeros((2000, 3))
    r = sonar.simulate_ranges(poses, WALL, math.radians(30), 0.15, 4.0, rng=rng)
    sigma = 0.01 * 2.0 + 0.005
    assert abs(r.mean() - 2.0) < 4 * sigma / math.sqrt(2000)
    assert r.std() == pytest.approx(sigma, rel=0.1)


def test_no_echo_beyond_max_range() -> None:
    assert math.isnan(_one((-2.5, 0.0, 0.0)))  # 4.5 m > 4 m
    assert _one((-1.9, 0.0, 0.0)) == pytest.approx(3.9)
    assert math.isnan(_one((0.0, 0.0, math.pi)))  # facing away: nothing at all


def test_below_min_range_clamps_or_drops() -> None:
    assert _one((1.9, 0.0, 0.0)) == pytest.approx(0.15)
    assert math.isnan(_one((1.9, 0.0, 0.0), below_min="none"))


def test_grazing_incidence_is_a_specular_miss() -> None:
    # Axis 80 deg from the wall normal: every ray of the cone meets the wall at 65-95 deg.
    grazing = (1.0, 0.0, math.radians(80))
    assert math.isnan(_one(grazing, max_incidence_deg=60.0))
    assert math.isfinite(_one(grazing, max_incidence_deg=None))
    # Axis 60 deg off: only the rays nearer the normal echo, so the range is that of the 45 deg ray...
    assert _one((0.0, 0.0, math.radians(60)), max_incidence_deg=60.0) == pytest.approx(
        2.0 / math.cos(math.radians(45))
    )
    # ...and with a 40 deg threshold the beam hears only rays at 45..40 deg: none of them.
    assert math.isnan(_one((0.0, 0.0, math.radians(60)), max_incidence_deg=40.0))


def test_specular_ray_does_not_see_through() -> None:
    seg = np.array([[1.0, -5.0, 1.0, 5.0], [3.0, -5.0, 3.0, 5.0]])
    d = sonar.cast_rays(np.zeros((1, 2)), np.array([math.radians(75)]), seg, max_incidence_deg=60.0)
    assert np.isinf(d[0])


def test_bad_segment_shape_is_refused() -> None:
    with pytest.raises(ValueError, match=r"\(m, 4\)"):
        sonar.cast_rays(np.zeros((1, 2)), np.zeros(1), np.zeros((3, 3)))


# -- worlds ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", WORLDS)
def test_routes_clear_of_surfaces(name: str) -> None:
    world = get_world(name)
    assert len(world.routes) >= 3
    assert len({r for r in world.routes}) == len(world.routes)
    for route in world.routes:
        assert world.route_clearance(route) >= 0.35
        xs, ys = np.array(route).T
        assert world.is_free(xs, ys).all()


@pytest.mark.parametrize("name", WORLDS)
def test_world_surfaces_bound_the_free_space(name: str) -> None:
    world = get_world(name)
    seg = world.segments
    assert seg.shape[1] == 4 and seg.dtype == np.float64
    assert len(world.materials) == len(seg) and set(world.materials) == {"wall"}
    total = float(np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]).sum())
    assert total == pytest.approx(world.free_space.boundary.length)


def test_room_is_g2_and_not_grid_aligned() -> None:
    room, g2 = get_world("room"), get_world("min1997_g2")
    np.testing.assert_array_equal(np.sort(room.segments, axis=0), np.sort(g2.segments, axis=0))
    for name, s in (("room", 0.25), ("office", 0.25), ("office", 0.1), ("office", 0.05)):
        seg = get_world(name).segments
        vertical, horizontal = seg[:, 0] == seg[:, 2], seg[:, 1] == seg[:, 3]
        faces = np.r_[seg[vertical, 0], seg[horizontal, 1]]
        assert faces.size > 10
        assert (np.abs(faces / s - np.round(faces / s)) > 1e-3).all(), (name, s)


def test_office_layout() -> None:
    w = get_world("office")
    x0, y0, x1, y1 = w.free_space.bounds
    assert 19.5 < x1 - x0 < 21 and 13.5 < y1 - y0 < 15
    assert w.is_free(5.0, 7.0) and w.is_free(9.9, 12.0)  # main and side corridor
    assert not w.is_free(5.0, 5.93)  # inside the wall south of the corridor
    assert w.is_free(2.513, 5.93)  # through a door


def test_world_is_free_and_clearance() -> None:
    w = get_world("min1997_g1")
    assert w.is_free(1.0, 1.0) and not w.is_free(3.5, 5.5) and not w.is_free(0.05, 5.0)
    assert w.clearance(1.0, 5.0) == pytest.approx(0.875)
    assert w.clearance(3.5, 5.5) == 0.0


def test_material_regions_tag_surfaces() -> None:
    glass = box(2.0, 2.0, 3.0, 3.0)
    w = from_rectangles("t", (0, 0, 5, 5), (0.1, 0.1, 4.9, 4.9), [glass], material_regions=[(glass, "glass")])
    assert list(w.materials).count("glass") == 4 and list(w.materials).count("wall") == 4


# -- ground truth ----------------------------------------------------------------------------------
@pytest.mark.parametrize(("name", "n_occ", "n_free"), [("min1997_g1", 178, 983), ("min1997_g2", 178, 929)])
def test_ground_truth_counts(name: str, n_occ: int, n_free: int) -> None:
    gt = rasterize(get_world(name), 0.25, (0.0, 0.0), (44, 28))
    assert gt.grid.shape == (44, 28) and gt.grid.dtype == np.int8
    assert (gt.n_occupied, gt.n_free, gt.n_excluded) == (n_occ, n_free, 28 * 44 - n_occ - n_free)


def test_ground_truth_default_extent_and_orientation() -> None:
    gt = rasterize(get_world("min1997_g1"), 0.25)
    assert gt.grid.shape == (44, 28)
    # Row = y: the corner block (x >= 5.625, y <= 1.375) is in the low rows, high columns.
    assert gt.grid[1, 26] == -1 and gt.grid[42, 26] == 0


def test_ground_truth_round_trips(tmp_path: Path) -> None:
    gt = ground_truth(get_world("office"), 0.1)
    back = GroundTruth.load_npy(gt.save_npy(tmp_path / "office")[0])
    np.testing.assert_array_equal(back.grid, gt.grid)
    assert (back.origin_x_m, back.origin_y_m, back.resolution_m, back.world) == (0.0, 0.0, 0.1, "office")
    pgm, yml = gt.save_pgm(tmp_path / "office_nav2")
    assert pgm.read_bytes().startswith(b"P5\n") and "mode: trinary" in yml.read_text()
    back2 = GroundTruth.load_pgm(yml)
    np.testing.assert_array_equal(back2.grid, gt.grid)
    assert back2.resolution_m == 0.1


def test_pgm_top_row_is_high_y(tmp_path: Path) -> None:
    grid = np.array([[1, 0], [-1, 0]], dtype=np.int8)
    pgm, _ = GroundTruth(grid, 0.0, 0.0, 1.0).save_pgm(tmp_path / "g")
    assert pgm.read_bytes()[-4:] == bytes([205, 254, 0, 254])


# -- motion ----------------------------------------------------------------------------------------
def test_compose_and_wrap() -> None:
    p = compose(np.array([1.0, 2.0, math.pi / 2]), np.array([1.0, 0.5, math.pi]))
    np.testing.assert_allclose(p, [0.5, 3.0, -math.pi / 2], atol=1e-12)
    assert wrap(math.pi) == math.pi and wrap(-math.pi) == math.pi
    assert wrap(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


def test_perfect_motion_follows_route_exactly() -> None:
    w = get_world("min1997_g1")
    rng = np.random.default_rng(1)
    f = RouteFollower(MIN1997_ROUTE, error=MotionError.none(), rng=rng, world=w, laps=2.5)
    poses = []
    while not f.finished:
        f.step(0.1)
        poses.append(f.true_pose)
        np.testing.assert_allclose(f.true_pose, f.odom, atol=1e-9)
    assert f.distance_m == pytest.approx(48.75)
    np.testing.assert_allclose(f.odom[:2], (5.0, 8.75), atol=1e-9)  # 2 laps + 3.25 + 6.5 m
    assert not f.collided


def test_error_makes_true_pose_drift_from_odometry() -> None:
    f = RouteFollower(MIN1997_ROUTE, rng=np.random.default_rng(1), laps=1.0)
    f.step(1e6)
    assert f.finished
    np.testing.assert_allclose(f.odom[:2], MIN1997_ROUTE[0], atol=1e-9)  # odometry: commanded loop
    assert np.hypot(*(f.true_pose - f.odom)[:2]) > 0.01


def test_error_on_odom_keeps_true_pose_on_route() -> None:
    f = RouteFollower(MIN1997_ROUTE, rng=np.random.default_rng(1), laps=1.0, error_on="odom")
    g = RouteFollower(MIN1997_ROUTE, rng=np.random.default_rng(1), laps=1.0)
    f.step(1e6)
    g.step(1e6)
    np.testing.assert_allclose(f.true_pose[:2], MIN1997_ROUTE[0], atol=1e-9)
    np.testing.assert_allclose(f.odom, g.true_pose, atol=1e-12)  # the same errors, on the other chain


def test_move_error_statistics() -> None:
    n, d = 400, 10.0
    ends = np.empty((n, 3))
    for i in range(n):
        f = RouteFollower([(0.0, 0.0), (d, 0.0)], rng=np.random.default_rng(i), max_distance_m=d)
        f.step(1e6)
        ends[i] = f.true_pose
    assert ends[:, 0].std() == pytest.approx(0.03 * d / 1.96, rel=0.15)
    assert ends[:, 1].std() == pytest.approx(0.02 * d / 1.96, rel=0.15)
    assert np.abs(ends[:, 2]).max() == 0.0


def test_turn_error_statistics() -> None:
    n = 400
    yaws = np.empty(n)
    for i in range(n):
        f = RouteFollower([(0.0, 0.0), (0.0, 5.0)], start_yaw_rad=0.0, rng=np.random.default_rng(i))
        f.step(math.pi / 2 / math.radians(60.0))  # exactly the turn's duration
        yaws[i] = f.true_pose[2]
        assert f.odom[2] == pytest.approx(math.pi / 2)
    assert yaws.std() == pytest.approx(0.02 * (math.pi / 2) / 1.96, rel=0.15)


def test_intermediate_true_poses_interpolate() -> None:
    f = RouteFollower([(0.0, 0.0), (4.0, 0.0)], rng=np.random.default_rng(5), speed_m_s=1.0)
    f.step(1.0)
    quarter = f.true_pose
    f.step(3.0)
    end = f.true_pose
    np.testing.assert_allclose(quarter[:2], end[:2] / 4, atol=1e-12)
    assert f.odom[0] == pytest.approx(4.0)


def test_robot_stops_instead_of_entering_a_wall() -> None:
    w = get_world("min1997_g1")
    f = RouteFollower([(1.0, 1.0), (1.0, 12.0)], error=MotionError.none(), world=w)
    f.step(100.0)
    assert f.collided and f.stopped
    assert w.is_free(*f.true_pose[:2])
    assert f.true_pose[1] > 10.8
    before = f.true_pose
    f.step(10.0)
    np.testing.assert_array_equal(f.true_pose, before)
    # With a body radius the side box (x <= 0.875 from y = 8.625) already stops it.
    g = RouteFollower([(1.0, 1.0), (1.0, 12.0)], error=MotionError.none(), world=w, collision_radius_m=0.3)
    g.step(100.0)
    assert g.collided and g.true_pose[1] == pytest.approx(8.625 - math.sqrt(0.3**2 - 0.125**2), abs=0.021)
    assert g.min_clearance_m >= 0.3


# -- robots ----------------------------------------------------------------------------------------
def test_config_and_scans_are_wire_messages() -> None:
    r = SimRobot("r1", "room", 0, "ring24", "lab", seed=3, start_stamp_ns=10**18)
    cfg = r.config()
    assert isinstance(cfg, RobotConfig) and len(cfg.sensors) == 24 and cfg.map_id == "lab"
    RobotConfig.model_validate_json(cfg.model_dump_json(by_alias=True))
    scans = r.scans(5)
    assert [s.seq for s in scans] == [0, 1, 2, 3, 4]
    assert [s.stamp_ns - 10**18 for s in scans] == [0, 10**8, 2 * 10**8, 3 * 10**8, 4 * 10**8]
    assert all(len(s.ranges_m) == 24 for s in scans)
    assert any(v is None for s in scans for v in s.ranges_m)  # 4 m range in a 6.6 x 10.6 m room
    assert all(v is None or 0.15 <= v <= 4.0 for s in scans for v in s.ranges_m)
    Scan.model_validate_json(scans[-1].model_dump_json(by_alias=True))
    assert scans[0].odom.x_m == 1.75 and scans[0].odom.y_m == 2.25


def test_explicit_sensor_list_and_p3dx() -> None:
    spec = SensorSpec.model_validate(
        {"kind": "sonar", "mount": {"x_m": 0.2, "y_m": 0.0, "yaw_deg": 0.0},
         "beam_width_deg": 30.0, "min_range_m": 0.15, "max_range_m": 5.0}
    )  # fmt: skip
    r = SimRobot("r2", "office", 1, [spec], seed=1)
    assert r.config().preset is None and len(r.next_scan().ranges_m) == 1
    assert len(SimRobot("r3", "office", 2, "p3dx16").next_scan().ranges_m) == 16


def test_step_emits_scans_at_rate() -> None:
    r = SimRobot("r1", "room", 1, seed=2, rate_hz=10)
    scans = r.step(1.0) + r.step(0.55) + r.step(0.05)
    assert [s.seq for s in scans] == list(range(17))  # t = 0.0 .. 1.6 s
    assert r.stamp_ns == 1_600_000_000


def test_same_seed_same_scans_and_crn() -> None:
    a = generate_arrays(SimRobot("a", "room", 0, seed=11), 200)
    b = generate_arrays(SimRobot("b", "room", 0, seed=11), 200)
    np.testing.assert_array_equal(a.ranges_m, b.ranges_m)
    np.testing.assert_array_equal(a.true_pose, b.true_pose)
    c = generate_arrays(SimRobot("c", "room", 0, seed=12), 200)
    assert not np.array_equal(a.true_pose, c.true_pose)
    # Common random numbers: other sensors and sonar model, same true path.
    quiet = sonar.SonarModel(noise=False)
    d = generate_arrays(SimRobot("d", "room", 0, "p3dx16", seed=11, sonar_model=quiet), 200)
    np.testing.assert_array_equal(a.true_pose, d.true_pose)
    # Error off changes the path but not the sonar noise stream.
    e = SimRobot("e", "room", 0, seed=11, motion_error=False)
    e_arr = generate_arrays(e, 200)
    np.testing.assert_allclose(e_arr.true_pose, e_arr.odom, atol=1e-9)
    np.testing.assert_allclose(e_arr.odom, a.odom, atol=1e-9)
    assert np.abs(a.true_pose - a.odom).max() > 1e-3


def test_distance_firing_reproduces_the_paper_run() -> None:
    paper = sonar.SonarModel(max_incidence_deg=None)
    r = SimRobot("p", "min1997_g2", 0, seed=0, fire_every_m=0.25, laps=2.5, sonar_model=paper)
    arr = generate_arrays(r, 196)  # 48.75 m / 0.25 m + the firing at the start
    steps = np.diff(arr.odom[:, :2], axis=0)
    np.testing.assert_allclose(np.hypot(*steps.T), 0.25, atol=1e-9)
    assert r.follower.finished and not r.collided
    assert np.isfinite(arr.ranges_m).mean() > 0.5
    with pytest.raises(SimStoppedError):
        r.next_scan()


def test_fleet_robots_drive_distinct_paths() -> None:
    robots = fleet("office", 6, seed=4)
    assert len({r.robot_id for r in robots}) == 6
    for _ in range(50):
        for r in robots:
            r.step(0.1)
    starts = {tuple(np.round(r.true_pose[:2], 3)) for r in robots}
    assert len(starts) == 6
    assert not any(r.collided for r in robots)


def test_clients_never_import_services() -> None:
    pattern = re.compile(r"^\s*(import\s+services|from\s+services)\b", re.MULTILINE)
    files = list((ROOT / "clients").rglob("*.py"))
    assert files
    offenders = [str(p) for p in files if pattern.search(p.read_text())]
    assert offenders == []


def test_world_type_is_exported() -> None:
    assert isinstance(get_world("office"), World)
    with pytest.raises(ValueError, match="unknown world"):
        get_world("nowhere")
