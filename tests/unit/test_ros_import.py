"""``sonarmap import``'s reading and grouping, on bags written with rosbags from a simulated run."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import pytest

from clients.ros.bag_reader import BagContents, PoseSample, ReadSettings, SensorInfo, covariance_block, read_bags
from clients.ros.firings import Plan, PoseTrack, mount_in_base, plan_firings
from clients.ros.geometry import Pose2, quaternion_from_yaw, yaw_from_quaternion
from clients.ros.import_cli import ImportSettings, default_robot_id, main
from clients.sim.robot import SimRobot
from schemas.wire import RobotConfig, Scan
from tests.rosbag_maker import FORMATS, BagOptions, as_recorded, write_bag

N_SCANS = 60


@pytest.fixture(scope="module")
def run() -> tuple[RobotConfig, list[Scan]]:
    sim = SimRobot("imp", "office", route=0, sensors="p3dx16", seed=5, localiser_sigma=(0.01, 0.0025))
    return sim.config(), [sim.next_scan() for _ in range(N_SCANS)]


def _plan(path: Path, settings: ReadSettings | None = None) -> tuple[BagContents, Plan]:
    settings = settings or ReadSettings()
    contents = read_bags([path], settings)
    return contents, plan_firings(contents, settings)


def _assert_firings_are(plan: Plan, scans: list[Scan]) -> None:
    assert len(plan.firings) == len(scans)
    for f, s in zip(plan.firings, scans, strict=True):
        assert (f.stamp_ns, f.pose.x_m, f.pose.y_m, f.pose.yaw_rad) == (s.stamp_ns, s.odom.x_m, s.odom.y_m,
                                                                        s.odom.yaw_rad)
        assert list(f.ranges_m) == s.ranges_m
        assert (None if f.covariance is None else list(f.covariance)) == s.pose_covariance


@pytest.mark.parametrize(("fmt", "per_sensor_topics"), [(f, False) for f in FORMATS] + [("mcap", True)])
def test_every_bag_format_gives_back_the_recorded_scans_exactly(
        tmp_path: Path, run: tuple[RobotConfig, list[Scan]], fmt: str, per_sensor_topics: bool) -> None:
    config, scans = run
    contents, plan = _plan(write_bag(tmp_path, fmt, config, scans, BagOptions(per_sensor_topics=per_sensor_topics)))
    # 1 /tf_static + per scan one odometry and 16 ranges
    assert contents.messages_read == 1 + N_SCANS * 17
    assert plan.sensors == config.sensors  # mounts from tf, beam and limits from Range, rounded back
    assert plan.pose_source == "odometry /odom"
    _assert_firings_are(plan, as_recorded(scans))
    assert not +plan.skipped and plan.reordered == 0
    assert plan.nulls == Counter(inf=sum(r is None for s in scans for r in s.ranges_m))


def test_a_recording_split_over_two_bags_reads_as_one(tmp_path: Path, run: tuple[RobotConfig, list[Scan]]) -> None:
    config, scans = run
    half = N_SCANS // 2
    first = write_bag(tmp_path / "a", "ros1", config, scans[:half])
    second = write_bag(tmp_path / "b", "ros1", config, scans[half:])
    settings = ReadSettings()
    plan = plan_firings(read_bags([first, second], settings), settings)
    _assert_firings_are(plan, as_recorded(scans))


def test_the_epoch_is_the_bags_content(tmp_path: Path, run: tuple[RobotConfig, list[Scan]]) -> None:
    config, scans = run
    a = read_bags([write_bag(tmp_path / "a", "mcap", config, scans)], ReadSettings()).epoch
    again = read_bags([tmp_path / "a" / "run_mcap"], ReadSettings()).epoch
    sqlite = read_bags([write_bag(tmp_path / "b", "sqlite3", config, scans)], ReadSettings()).epoch
    other = read_bags([write_bag(tmp_path / "c", "mcap", config, scans[1:])], ReadSettings()).epoch
    assert a == again == sqlite  # the same CDR messages in either ROS 2 storage
    assert other != a and 0 <= a < 2**63


def test_covariance_block_takes_x_y_yaw_of_the_6x6_and_only_a_real_covariance() -> None:
    cov = [0.0] * 36
    for (i, j), v in {(0, 0): 0.04, (1, 1): 0.09, (0, 1): 0.01, (1, 0): 0.01, (5, 5): 0.0025, (0, 5): 0.001,
                      (5, 0): 0.001, (2, 2): 99.0, (3, 3): 99.0}.items():
        cov[6 * i + j] = v
    assert covariance_block(cov) == (0.04, 0.01, 0.001, 0.01, 0.09, 0.0, 0.001, 0.0, 0.0025)
    assert covariance_block([0.0] * 36) is None  # unknown
    assert covariance_block([-1.0] + [0.0] * 35) is None  # "not given"
    bad = list(cov)
    bad[6 * 0 + 1] = bad[6 * 1 + 0] = 1.0  # |cov_xy| > sqrt(var_x var_y): not positive semi-definite
    assert covariance_block(bad) is None
    assert covariance_block([math.nan] * 36) is None


def test_mounts_come_through_the_static_tf_chain() -> None:
    static = {"ring": ("base_link", Pose2(0.1, 0.0, math.pi / 2)), "sonar_0": ("ring", Pose2(0.2, 0.0, 0.0)),
              "loop_a": ("loop_b", Pose2(0, 0, 0)), "loop_b": ("loop_a", Pose2(0, 0, 0))}
    mount = mount_in_base("sonar_0", static, "base_link")
    assert mount is not None
    assert mount.x_m == pytest.approx(0.1) and mount.y_m == pytest.approx(0.2)
    assert mount.yaw_rad == pytest.approx(math.pi / 2)
    assert mount_in_base("nowhere", static, "base_link") is None
    assert mount_in_base("loop_a", static, "base_link") is None  # a cycle ends, unlinked


def test_quaternion_yaw_round_trip() -> None:
    for yaw in (-3.0, -1.0, 0.0, 0.5, 3.1):
        assert yaw_from_quaternion(*quaternion_from_yaw(yaw)) == pytest.approx(yaw, abs=1e-12)


def test_pose_is_interpolated_at_the_stamp_and_exact_on_a_sample() -> None:
    cov_a, cov_b = (1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0), (3.0, 0, 0, 0, 3.0, 0, 0, 0, 3.0)
    track = PoseTrack([PoseSample(200, Pose2(2.0, 0.0, -3.0), cov_b), PoseSample(100, Pose2(0.0, 1.0, 3.0), cov_a),
                       PoseSample(3_000_000_000, Pose2(9.0, 9.0, 0.0), None)])
    exact = track.at(100)
    assert isinstance(exact, PoseSample) and exact.pose == Pose2(0.0, 1.0, 3.0)
    mid = track.at(150)
    assert isinstance(mid, PoseSample)
    assert (mid.pose.x_m, mid.pose.y_m) == (1.0, 0.5)
    # 3.0 and -3.0 rad are 0.28 rad apart across pi: halfway is pi, not 0
    assert abs(abs(mid.pose.yaw_rad) - math.pi) < 1e-9
    assert mid.covariance == pytest.approx((2.0, 0, 0, 0, 2.0, 0, 0, 0, 2.0))
    assert track.at(99) == "no_pose_yet"
    assert track.at(3_000_000_001) == "no_pose_after_end"
    assert track.at(1_000_000_000) == "pose_gap"  # samples 3 s apart bracket nothing


def _contents(readings: list[tuple[int, int, float]], infos: int = 3) -> BagContents:
    c = BagContents()
    for k in range(infos):
        key = ("/sonar", f"s{k}")
        c.sensors[key] = SensorInfo("/sonar", f"s{k}", "sonar", math.radians(30.0), 0.1, 4.0)
        c.static_tf[f"s{k}"] = ("base_link", Pose2(0.1 * k, 0.0, 0.0))
    c.readings = [(t, ("/sonar", f"s{k}"), r) for t, k, r in readings]
    c.odometry = [PoseSample(0, Pose2(0, 0, 0), None), PoseSample(10**9, Pose2(1, 0, 0), None)]
    return c


def test_readings_within_the_window_are_one_firing() -> None:
    ms = 1_000_000
    readings = [(10 * ms, 0, 1.0), (12 * ms, 1, 2.0), (59 * ms, 2, 3.0),  # one firing (within 50 ms of 10 ms)
                (60 * ms, 0, 1.5),  # 50 ms after the first: the next firing
                (61 * ms, 0, 1.6),  # sensor 0 again: another
                (200 * ms, 1, math.inf), (201 * ms, 2, 9.0), (202 * ms, 0, math.nan)]
    plan = plan_firings(_contents(readings), ReadSettings())
    assert [f.ranges_m for f in plan.firings] == [(1.0, 2.0, 3.0), (1.5, None, None), (1.6, None, None),
                                                  (None, None, None)]
    assert [f.stamp_ns for f in plan.firings] == [10 * ms, 60 * ms, 61 * ms, 200 * ms]
    assert plan.firings[1].pose.x_m == pytest.approx(0.06)
    assert plan.nulls == Counter(inf=1, out_of_limits=1, nan=1)


def test_a_damaged_bag_gives_what_it_can_and_counts_the_rest(tmp_path: Path,
                                                            run: tuple[RobotConfig, list[Scan]]) -> None:
    config, scans = run
    options = BagOptions(missing_tf=(3,), nan_every=7, swap_every=5, unknown_type=True)
    contents, plan = _plan(write_bag(tmp_path, "ros1", config, scans, options))
    assert contents.skipped == Counter(unknown_message_type=1)
    assert plan.unknown_frames == ("sonar_03",)
    assert plan.skipped == Counter(unknown_frame=N_SCANS)
    assert len(plan.sensors) == 15 and plan.sensors == [s for i, s in enumerate(config.sensors) if i != 3]
    assert plan.reordered > 0  # swapped scans were sorted back by header stamp
    assert [f.stamp_ns for f in plan.firings] == [s.stamp_ns for s in scans]
    assert plan.nulls["nan"] > 0


def test_the_pose_from_tf_when_the_bag_has_map_odom_base_link(tmp_path: Path,
                                                              run: tuple[RobotConfig, list[Scan]]) -> None:
    config, scans = run
    _, plan = _plan(write_bag(tmp_path, "sqlite3", config, scans, BagOptions(tf_pose=True)))
    assert plan.pose_source == "tf map -> odom -> base_link"
    assert len(plan.firings) == N_SCANS
    for f, s in zip(plan.firings, scans, strict=True):
        assert (f.pose.x_m, f.pose.y_m) == pytest.approx((s.odom.x_m, s.odom.y_m), abs=1e-12)
        assert math.cos(f.pose.yaw_rad - s.odom.yaw_rad) == pytest.approx(1.0, abs=1e-12)
        assert f.covariance is None


def test_without_map_odom_or_odometry_the_pose_is_odom_base_link_from_tf(
        tmp_path: Path, run: tuple[RobotConfig, list[Scan]]) -> None:
    config, scans = run
    contents = read_bags([write_bag(tmp_path, "mcap", config, scans, BagOptions(tf_pose=True))], ReadSettings())
    del contents.static_tf["odom"]  # no map -> odom
    plan = plan_firings(contents, ReadSettings())
    assert plan.pose_source == "tf odom -> base_link" and len(plan.firings) == N_SCANS


def test_an_unreadable_bag_is_a_clear_error_with_status_2(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(b"not a bag at all")
    for path in (garbage, tmp_path / "missing.mcap"):
        said: list[str] = []
        assert main(ImportSettings(bags=(path,), connect=("tcp/127.0.0.1:9",)), said.append) == 2
        assert len(said) == 1 and said[0].startswith(f"error: cannot read {path}"), said


def test_a_pose_the_wire_refuses_is_skipped_not_sent() -> None:
    contents = _contents([(10, 0, 1.0), (500_000_000, 0, 1.0)])
    contents.odometry = [PoseSample(0, Pose2(math.nan, 0, 0), None), PoseSample(500_000_000, Pose2(2e6, 0, 0), None)]
    plan = plan_firings(contents, ReadSettings())
    assert plan.firings == [] and plan.skipped == Counter(invalid_pose=2)


def test_a_bad_robot_id_is_a_clear_error_with_status_2(tmp_path: Path) -> None:
    said: list[str] = []
    settings = ImportSettings(bags=(tmp_path / "x.bag",), connect=("tcp/127.0.0.1:9",), robot_id="a/b")
    assert main(settings, said.append) == 2
    assert said == ["error: --robot-id 'a/b' is not an id ([A-Za-z0-9][A-Za-z0-9_.-]{0,63})"]


def test_no_server_is_a_clear_error_with_status_1(tmp_path: Path, run: tuple[RobotConfig, list[Scan]]) -> None:
    from tests.integration.procs import free_port

    config, scans = run
    bag = write_bag(tmp_path, "mcap", config, scans[:5])
    said: list[str] = []
    settings = ImportSettings(bags=(bag,), connect=(f"tcp/127.0.0.1:{free_port()}",), stall_timeout_s=0.5)
    assert main(settings, said.append) == 1
    assert any(line.startswith(f"error: cannot connect to {settings.connect[0]}") for line in said), said


def test_default_robot_id_is_a_valid_key_chunk() -> None:
    assert default_robot_id(Path("/x/run 1.bag")) == "bag-run_1"
    assert default_robot_id(Path("/x/rosbag2_2024_05_01-10_00_00")) == "bag-rosbag2_2024_05_01-10_00_00"
