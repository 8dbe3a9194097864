"""The IR ranger simulator, moving people and the fusion scenarios (clients/sim/ir.py, people.py, fusion_world.py,
fusion_corridor.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import box

from clients.sim.fusion_corridor import CORRIDOR_Y, corridor_crowd, corridor_office, in_corridor
from clients.sim.fusion_world import (
    IR_ON_SONARS,
    FusionRobot,
    fusion_office,
    p3dx16_ir8,
    scoring_masks,
    simulate_run,
    truth_grid,
)
from clients.sim.ir import IRModel, IRRing, beam_ranges, visible_mask
from clients.sim.people import Crowd, Person, disc_segments
from clients.sim.sonar import simulate_ranges
from clients.sim.world import from_rectangles, point_segment_distance
from schemas.wire import RobotConfig, Scan, SensorSpec

# A 4 x 4 m room (interior [0.5, 3.5]^2) whose east wall is dark, north wall glass, west and south plain.
_ROOM = from_rectangles(
    "ir_room", (0.0, 0.0, 4.0, 4.0), (0.5, 0.5, 3.5, 3.5), [],
    material_regions=[(box(3.5, 0.0, 4.0, 4.0), "dark"), (box(0.0, 3.5, 4.0, 4.0), "glass")],
)  # fmt: skip
_EXACT = IRModel(noise=False)


def _ir(x: float, y: float, yaw_deg: float, model: IRModel = _EXACT) -> float:
    vis = visible_mask(_ROOM.materials)
    return float(beam_ranges(np.array([[x, y, math.radians(yaw_deg)]]), math.radians(4.0), _ROOM.segments, vis,
                             model)[0])  # fmt: skip


def test_ir_sees_plain_walls_and_fails_on_dark_and_glass() -> None:
    assert _ir(1.0, 2.0, 180.0) == pytest.approx(0.5)  # west wall, plain
    assert _ir(2.0, 1.0, -90.0) == pytest.approx(0.5)  # south wall, plain
    assert math.isinf(_ir(3.0, 2.0, 0.0))  # east wall, dark
    assert math.isinf(_ir(2.0, 3.0, 90.0))  # north wall, glass
    # The sonar reflects off both.
    poses = np.array([[3.0, 2.0, 0.0], [2.0, 3.0, math.pi / 2]])
    sonar = simulate_ranges(poses, _ROOM.segments, math.radians(30.0), 0.15, 5.0)
    np.testing.assert_allclose(sonar, [0.5, 0.5], atol=1e-9)


def test_blind_surface_is_opaque_and_a_plain_one_behind_it_is_not_seen() -> None:
    segs = np.vstack([_ROOM.segments, [[2.5, 1.0, 2.5, 3.0]]])  # a dark panel in front of the east wall
    vis = np.concatenate([visible_mask(_ROOM.materials), [False]])
    assert math.isinf(beam_ranges(np.array([[2.0, 2.0, 0.0]]), math.radians(4.0), segs, vis, _EXACT)[0])
    vis[-1] = True
    assert beam_ranges(np.array([[2.0, 2.0, 0.0]]), math.radians(4.0), segs, vis, _EXACT)[0] == pytest.approx(0.5)


def test_ir_noise_range_limits_and_rays() -> None:
    spec = SensorSpec.model_validate(p3dx16_ir8()[16])
    assert spec.kind == "ir" and spec.beam_width_deg == 4.0 and (spec.min_range_m, spec.max_range_m) == (0.1, 0.8)
    ring = IRRing([spec] * 4000)
    yaw = math.pi - math.radians(spec.mount.yaw_deg)  # the sensor at (1, 2) facing the west wall, 0.5 m off
    c, s_ = math.cos(yaw), math.sin(yaw)
    mx, my = spec.mount.x_m, spec.mount.y_m
    pose = np.array([1.0 - c * mx + s_ * my, 2.0 - s_ * mx - c * my, yaw])
    r = ring.ranges(pose, _ROOM.segments, visible_mask(_ROOM.materials), np.random.default_rng(0))
    s = 0.005 + 0.04 * 0.5**2
    assert abs(r.mean() - 0.5) < 3 * s / math.sqrt(r.size) + 1e-4 and r.std() == pytest.approx(s, rel=0.06)
    assert math.isnan(_ir_range(1.5)) and _ir_range(0.75) == pytest.approx(0.75)  # 0.8 m maximum
    assert _ir_range(0.05) == 0.1  # below the minimum: clamped
    model = IRModel()
    assert model.n_rays == 3 and model.sigma_m(np.array([0.8]))[0] == pytest.approx(0.0306)


def _ir_range(dist_m: float) -> float:
    spec = SensorSpec(kind="ir", mount={"x_m": 0.0, "y_m": 0.0, "yaw_deg": 180.0}, beam_width_deg=4.0,  # type: ignore[arg-type]
                      min_range_m=0.1, max_range_m=0.8)  # fmt: skip
    ring = IRRing([spec], IRModel(noise=False))
    return float(ring.ranges(np.array([0.5 + dist_m, 2.0, 0.0]), _ROOM.segments, visible_mask(_ROOM.materials))[0])


def test_people_appear_walk_stand_and_disappear() -> None:
    p = Person(((0.0, 0.0), (2.0, 0.0)), t_start_s=10.0, t_end_s=30.0, speed_m_s=1.0, dwell_s=3.0)
    assert not p.present(9.99) and p.present(10.0) and p.present(29.9) and not p.present(30.0)
    assert p.position(10.0) == (0.0, 0.0)
    assert p.position(11.0) == pytest.approx((1.0, 0.0))
    assert p.position(13.5) == pytest.approx((2.0, 0.0))  # standing at the far end for 3 s
    assert p.position(16.0) == pytest.approx((1.0, 0.0))  # walking back
    crowd = Crowd([p])
    assert crowd.segments_at(5.0).shape == (0, 4) and crowd.positions_at(35.0).shape == (0, 2)
    seg = crowd.segments_at(11.0)
    assert seg.shape == (8, 4)
    # The polygon circumscribes the disc: every side is at least the radius from the centre.
    assert point_segment_distance(np.array([1.0]), np.array([0.0]), seg)[0] == pytest.approx(0.25)
    with pytest.raises(ValueError, match="needs at least 2"):
        Person(((0.0, 0.0),), 0.0, 1.0)


def test_people_are_seen_by_sonar_and_ir() -> None:
    disc = disc_segments(2.0, 2.0, 0.25)
    segs = np.vstack([_ROOM.segments, disc])
    vis = np.concatenate([visible_mask(_ROOM.materials), np.ones(len(disc), bool)])
    # 0.5 m to the disc; the circumscribed octagon's vertex faces the sensor (0.25 / cos 22.5 deg).
    ir = beam_ranges(np.array([[1.25, 2.0, 0.0]]), math.radians(4.0), segs, vis, _EXACT)[0]
    sonar = simulate_ranges(np.array([[1.25, 2.0, 0.0]]), segs, math.radians(30.0), 0.15, 5.0)[0]
    assert 0.47 < ir <= 0.5 and 0.47 < sonar <= 0.5


def test_random_crowds_are_deterministic_per_seed() -> None:
    paths = [((0.0, 0.0), (1.0, 0.0)), ((0.0, 1.0), (1.0, 1.0))]
    a, b, c = Crowd.random(paths, 3), Crowd.random(paths, 3), Crowd.random(paths, 4)
    assert a.people == b.people and a.people != c.people


def test_fusion_office_has_doorways_materials_and_masks() -> None:
    fw = fusion_office()
    widths = [d.rect[2] - d.rect[0] for d in fw.doors]
    assert len(widths) == 6 and all(0.8 - 1e-9 <= w_ <= 1.0 + 1e-9 for w_ in widths)
    mats = set(fw.world.materials)
    assert {"wall", "dark", "glass"} <= mats
    route = fw.world.routes[0]
    assert fw.world.route_clearance(route) >= 0.35
    # The route passes through every doorway: within 0.8 m of both frames (the IR's range).
    pts = np.asarray(route)
    dense = np.concatenate([np.linspace(pts[i], pts[(i + 1) % len(pts)], 50) for i in range(len(pts))])
    for d in fw.doors:
        x0, y0, x1, y1 = d.rect
        inside = (dense[:, 0] > x0) & (dense[:, 0] < x1) & (dense[:, 1] > y0) & (dense[:, 1] < y1)
        assert inside.any()
        assert np.abs(dense[inside, 0] - x0).max() < 0.8 and np.abs(dense[inside, 0] - x1).max() < 0.8
    truth = truth_grid(fw, 0.05)
    masks = scoring_masks(fw, truth)
    assert 250 <= masks.doorway.sum() <= 400 and (truth.grid[masks.doorway] == 0).all()
    assert masks.blind_wall.sum() > 100 and (truth.grid[masks.wall_band] != -1).all()


def test_fusion_robot_scans_24_sensors_in_config_order() -> None:
    fw = fusion_office()
    people = Crowd([Person(((2.0, 4.7), (3.0, 4.7)), 0.0, 100.0)])
    robot = FusionRobot("fusion-00", fw, 0, crowd=people, seed=5, motion_error=False, error_on="odom")
    cfg = robot.config()
    assert isinstance(cfg, RobotConfig) and len(cfg.sensors) == 24 and cfg.preset is None
    assert [s.kind for s in cfg.sensors] == ["sonar"] * 16 + ["ir"] * 8
    for k, s in enumerate(IR_ON_SONARS):
        assert cfg.sensors[16 + k].mount == cfg.sensors[s].mount
    scans = robot.scans(30)
    assert all(isinstance(s, Scan) and len(s.ranges_m) == 24 for s in scans)
    ir = np.array([[np.nan if v is None else v for v in s.ranges_m[16:]] for s in scans])
    assert np.isfinite(ir).any() and np.nanmax(ir) <= 0.8
    again = FusionRobot("fusion-00", fw, 0, crowd=people, seed=5, motion_error=False, error_on="odom").scans(30)
    assert [s.ranges_m for s in again] == [s.ranges_m for s in scans]


def test_people_change_what_the_robot_sees() -> None:
    fw = fusion_office()
    quiet = simulate_run(0, laps=0.05, crowd=Crowd())
    busy = simulate_run(0, laps=0.05, crowd=Crowd([Person(((1.9, 4.4), (1.9, 4.41)), 0.0, 5.0)]))
    a, b = quiet.arrays.ranges_m, busy.arrays.ranges_m
    assert a.shape == b.shape and fw.world.name == "fusion_office"
    t = busy.arrays.stamp_ns * 1e-9
    changed = ~np.isclose(np.nan_to_num(a, nan=-1.0), np.nan_to_num(b, nan=-1.0), atol=0.05)
    assert changed[t < 5.0].any() and not changed[t >= 5.0].any()


def test_fusion_robot_sonar_cycle_fires_one_sonar_per_ring_per_scan() -> None:
    fw = fusion_office()
    kw = {"seed": 3, "motion_error": False, "error_on": "odom", "rate_hz": 25.0}
    every = FusionRobot("fusion-00", fw, 0, **kw).scans(24)  # type: ignore[arg-type]
    cycled = FusionRobot("fusion-00", fw, 0, sonar_cycle=8, **kw).scans(24)  # type: ignore[arg-type]
    for k, (a, b) in enumerate(zip(every, cycled, strict=True)):
        fired = [j for j in range(16) if j % 8 == k % 8]
        assert all(b.ranges_m[j] is None for j in range(16) if j not in fired)
        assert [b.ranges_m[j] for j in fired] == [a.ranges_m[j] for j in fired]  # same streams
        assert b.ranges_m[16:] == a.ranges_m[16:] and b.odom == a.odom  # the IR reads every scan
    with pytest.raises(ValueError, match="sonar_cycle"):
        FusionRobot("fusion-00", fw, 0, sonar_cycle=0)


def test_fusion_corridor_has_doorways_passed_but_never_entered() -> None:
    fw = corridor_office()
    widths = [d.rect[2] - d.rect[0] for d in fw.doors]
    assert len(widths) == 8 and all(0.8 - 1e-9 <= w_ <= 0.9 + 1e-9 for w_ in widths)
    route = np.asarray(fw.world.routes[0])
    assert fw.world.route_clearance(tuple(map(tuple, route))) >= 0.5
    dense = np.concatenate([np.linspace(route[i], route[(i + 1) % len(route)], 400) for i in range(len(route))])
    assert in_corridor(dense[:, 0], dense[:, 1]).all()
    for d in fw.doors:  # passed once at 0.6 m and once at 1.2 m of the wall face, never through
        x0, y0, x1, y1 = d.rect
        beside = dense[(dense[:, 0] > x0) & (dense[:, 0] < x1)]
        face = y1 if y1 < CORRIDOR_Y[1] else y0
        gaps = np.unique(np.round(np.abs(beside[:, 1] - face), 3))
        assert np.allclose(gaps, [0.6, 1.2], atol=1e-6)
    truth = truth_grid(fw, 0.05)
    masks = scoring_masks(fw, truth)
    assert 300 <= masks.doorway.sum() <= 450 and (truth.grid[masks.doorway] == 0).all()
    people = corridor_crowd(0).people
    assert len(people) == 4 and max(p.t_end_s for p in people) < 90.0
    for p in people:  # each walks from an office through its doorway into the corridor
        xy = np.asarray(p.path)
        assert not in_corridor(xy[:1, 0], xy[:1, 1]).any() and in_corridor(xy[1:, 0], xy[1:, 1]).all()
