"""Real-like scenarios (clients/sim/reallike): Table 3 odometry, stop-and-go robots, wire validity, determinism,
shares of multipath and spurious readings, worlds fit for ground truth."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from clients.sim.groundtruth import ground_truth
from clients.sim.reallike import SCENARIOS, ScenarioRun, as_logged, reallike_sonar, run_scenario, scenario
from clients.sim.reallike.physics import ODOM_YAW_QUANTUM_RAD
from clients.sim.reallike.rooms import small_room, wedge_lobby
from clients.sim.reallike.scenarios import START_STAMP_NS, densify
from clients.sim.sonar_kernels import SOURCE_MIRROR_VERTEX, SOURCE_MULTIPATH, SOURCE_NAMES, SOURCE_SPURIOUS
from schemas.codec import decode, encode
from schemas.presets import p3dx16
from schemas.wire import RobotConfig, Scan, SensorSpec

# Small patrols keep these tests to seconds; the scenario builders take the same code path at any length.
_SMALL = {"office_patrol": {"n_scans": 150}, "crosstalk": {"n_scans": 150}, "multipath": {"n_scans": 250}}


def _run(name: str, seed: int = 0) -> ScenarioRun:
    return scenario(name, seed, **_SMALL.get(name, {}))


# -- physics presets -------------------------------------------------------------------------------------
def test_reallike_sonar_switches_everything_on() -> None:
    m = reallike_sonar()
    assert m.multipath and m.bounces == 1 and m.ranger is not None and m.spurious_rate == 0.02
    assert m.max_incidence_deg == 25.0 and m.corner_echo and m.edge_range_m == 2.0 and m.below_min == "none"
    assert reallike_sonar(0.1, multipath=False).bounces == 0


def test_as_logged_quantises_like_a_p3dx() -> None:
    scan = Scan(robot_id="r", epoch=0, seq=0, stamp_ns=1, ranges_m=[1.23456, None],
                odom={"x_m": 1.23456, "y_m": -0.0004, "yaw_rad": 3.14159},  # type: ignore[arg-type]
                pose_covariance=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0])  # fmt: skip
    out = as_logged(scan)
    assert (out.odom.x_m, out.odom.y_m, out.ranges_m) == (1.235, -0.0, [1.235, None])
    assert out.odom.yaw_rad / ODOM_YAW_QUANTUM_RAD == pytest.approx(round(out.odom.yaw_rad / ODOM_YAW_QUANTUM_RAD))
    assert -math.pi < out.odom.yaw_rad <= math.pi and out.pose_covariance is None
    assert b'"x_m":1.235' in encode(out)


# -- scenarios -------------------------------------------------------------------------------------------
def test_scenario_names() -> None:
    assert SCENARIOS == ("sparse_room", "office_patrol", "multipath", "crosstalk")
    with pytest.raises(ValueError, match="unknown scenario"):
        scenario("nowhere")


@pytest.mark.parametrize("seed", range(12))
def test_sparse_room_is_sparse_front_sonars_and_odometry_only(seed: int) -> None:
    run = scenario("sparse_room", seed)
    assert len(run.configs) == 1
    ((rid, cfg),) = run.configs.items()
    assert cfg.preset is None and len(cfg.sensors) == 8
    assert [s.model_dump() for s in cfg.sensors] == [SensorSpec.model_validate(d).model_dump() for d in p3dx16()[:8]]
    assert cfg.motion_model.kind == "segment" and cfg.motion_model.preset == "table3_measured"
    assert 6 <= len(run.scans) <= 15
    assert all(s.pose_covariance is None and len(s.ranges_m) == 8 for _, s in run.scans)
    # Stop and go: every firing is at least a second after the previous one.
    stamps = np.array([s.stamp_ns for _, s in run.scans])
    assert (np.diff(stamps) > 10**9).all()
    # The robot drives back to its start; its odometry does not.
    np.testing.assert_allclose(run.true_poses[rid][0, :2], run.true_poses[rid][-1, :2], atol=1e-9)
    last = run.scans[-1][1].odom
    assert math.hypot(last.x_m - run.true_poses[rid][-1, 0], last.y_m - run.true_poses[rid][-1, 1]) > 0.005


def test_sparse_room_layouts_differ_by_seed() -> None:
    worlds = [small_room(seed) for seed in range(6)]
    assert len({w.segments.tobytes() for w, _ in worlds}) == 6
    assert len({route for _, route in worlds}) == 6


@pytest.mark.parametrize("name", SCENARIOS)
def test_scans_are_valid_wire_messages(name: str) -> None:
    run = _run(name, seed=1)
    assert run.name == name and run.scans
    for rid, cfg in run.configs.items():
        assert decode(encode(cfg), RobotConfig) == cfg
        assert cfg.robot_id == rid and cfg.map_id == name
    per_robot: dict[str, list[Scan]] = {}
    for rid, scan in run.scans:
        assert scan.robot_id == rid
        assert decode(encode(scan), Scan) == scan
        per_robot.setdefault(rid, []).append(scan)
    arrival = [s.stamp_ns for _, s in run.scans]
    assert arrival == sorted(arrival) and arrival[0] >= START_STAMP_NS
    for rid, scans in per_robot.items():
        cfg = run.configs[rid]
        assert [s.seq for s in scans] == list(range(len(scans)))
        assert len({s.epoch for s in scans}) == 1
        assert all(b.stamp_ns > a.stamp_ns for a, b in itertools.pairwise(scans))
        assert run.true_poses[rid].shape == (len(scans), 3)
        assert all(s.pose_covariance is None for s in scans)
        for s in scans:
            assert len(s.ranges_m) == len(cfg.sensors)
            for v, spec in zip(s.ranges_m, cfg.sensors, strict=True):
                assert v is None or (spec.min_range_m <= v <= spec.max_range_m and round(v * 1000) / 1000 == v)
            assert round(s.odom.x_m * 1000) / 1000 == s.odom.x_m


@pytest.mark.parametrize("name", SCENARIOS)
def test_same_seed_same_bytes(name: str) -> None:
    def wire(run: ScenarioRun) -> bytes:
        return b"".join(encode(s) for _, s in run.scans) + b"".join(encode(c) for c in run.configs.values())

    a, b, c = _run(name, 3), _run(name, 3), _run(name, 4)
    assert wire(a) == wire(b)
    for rid in a.true_poses:
        np.testing.assert_array_equal(a.true_poses[rid], b.true_poses[rid])
    assert wire(a) != wire(c)


def test_office_patrol_fleet_interleaves() -> None:
    run = scenario("office_patrol", 0, n_scans=40, n_robots=3)
    assert set(run.configs) == {"p3dx-01", "p3dx-02", "p3dx-03"}
    assert all(c.preset == "p3dx16" and c.motion_model.kind == "random_walk" for c in run.configs.values())
    order = [rid for rid, _ in run.scans]
    assert order[:6] == ["p3dx-01", "p3dx-02", "p3dx-03"] * 2  # 10 Hz each, booted 37 ms apart
    assert all(run.true_poses[r].shape == (40, 3) for r in run.configs)


def test_multipath_matters_in_the_multipath_scenario() -> None:
    res = run_scenario("multipath", 0)
    sh = res.shares()
    assert sum(sh.values()) == pytest.approx(1.0) and set(sh) == set(SOURCE_NAMES)
    bounced = sh["multipath"] + sh["mirror_vertex"]
    assert bounced >= 0.12  # about 0.16 of all readings, 0.19 of the echoes (module docstring)
    assert sh["spurious"] == pytest.approx(0.02, abs=0.01)
    # The same run without multipath: readings that were not multipath (nor spurious, whose value depends on
    # the reading it replaced) do not change, and the bounced ones were longer than what replaces them.
    off = run_scenario("multipath", 0, multipath_echoes=False)
    src = res.sources["p3dx-01"]
    on_r = np.array([[math.nan if v is None else v for v in s.ranges_m] for _, s in res.run.scans])
    off_r = np.array([[math.nan if v is None else v for v in s.ranges_m] for _, s in off.run.scans])
    keep = ~np.isin(src, [SOURCE_MULTIPATH, SOURCE_MIRROR_VERTEX, SOURCE_SPURIOUS])
    np.testing.assert_array_equal(on_r[keep], off_r[keep])
    assert not np.isin(off.sources["p3dx-01"], [SOURCE_MULTIPATH, SOURCE_MIRROR_VERTEX]).any()
    np.testing.assert_array_equal(res.run.true_poses["p3dx-01"], off.run.true_poses["p3dx-01"])


@pytest.mark.parametrize(("name", "floor"), [("sparse_room", 0.01), ("office_patrol", 0.005)])
def test_multipath_is_present_but_rarer_in_rectangular_rooms(name: str, floor: float) -> None:
    shares = [run_scenario(name, seed, **_SMALL.get(name, {})).shares() for seed in range(3)]
    bounced = np.mean([s["multipath"] + s["mirror_vertex"] for s in shares])
    assert floor <= bounced < 0.12


def test_crosstalk_has_many_spurious_echoes() -> None:
    sh = run_scenario("crosstalk", 0, n_scans=150).shares()
    assert sh["spurious"] == pytest.approx(0.15, abs=0.02)


@pytest.mark.parametrize("name", SCENARIOS)
def test_worlds_are_fit_for_ground_truth(name: str) -> None:
    world = _run(name).world
    assert world.bounds[:2] == (0.0, 0.0)
    seg = world.segments
    vertical, horizontal = seg[:, 0] == seg[:, 2], seg[:, 1] == seg[:, 3]
    faces = np.r_[seg[vertical, 0], seg[horizontal, 1]]
    for s in (0.05, 0.1):
        assert (np.abs(faces / s - np.round(faces / s)) > 0.1).all(), s  # >= 5 mm off every cell boundary
    gt = ground_truth(world, 0.05)
    assert gt.n_occupied > 100 and gt.n_free > 1000
    for rid, poses in _run(name).true_poses.items():
        assert world.is_free(poses[:, 0], poses[:, 1]).all(), rid
        assert (world.clearance(poses[:, 0], poses[:, 1]) >= 0.25).all()


def test_wedge_lobby_and_densify() -> None:
    w = wedge_lobby()
    assert w.route_clearance(w.routes[0]) >= 0.45
    route = densify(((0.0, 0.0), (2.5, 0.0), (2.5, 1.0)), 1.0)
    assert route[:4] == ((0.0, 0.0), (2.5 / 3, 0.0), (5.0 / 3, 0.0), (2.5, 0.0))
    steps = np.hypot(*(np.roll(np.asarray(route), -1, axis=0) - np.asarray(route)).T)
    assert steps.max() <= 1.0 + 1e-12


def test_sources_line_up_with_scans() -> None:
    res = run_scenario("sparse_room", 2)
    ((_, src),) = res.sources.items()
    scans = [s for _, s in res.run.scans]
    assert src.shape == (len(scans), 8) and src.dtype == np.int8
    for s, row in zip(scans, src, strict=True):
        assert [v is None for v in s.ranges_m] == list(row == 0)
