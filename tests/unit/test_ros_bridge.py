"""``sonarmap ros2-bridge``'s parts without a network: key layouts, CDR in and out, live grouping."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh.ext

from clients.ros.bag_reader import RANGE_TYPE, ReadSettings, odometry_sample, range_sensor, read_bags, stamp_ns
from clients.ros.bag_reader import transforms as tf_links
from clients.ros.cdr import DecodeError, Decoder, occupancy_grid_cdr, rmw_zenoh_attachment, type_hash
from clients.ros.firings import plan_firings
from clients.ros.live import LiveFirings, LiveSettings
from clients.ros.map_out import parse_occupancy_grid
from clients.ros.zenoh_keys import KeyLayout, dds_type_name, ros_type_name
from clients.sim.robot import SimRobot
from schemas.wire import RobotConfig, Scan
from services.api import render
from services.api.backend import Region
from tests.rosbag_maker import BagOptions, Msgs, recorded_messages, write_bag

N_SCANS = 40


@pytest.fixture(scope="module")
def run() -> tuple[RobotConfig, list[Scan]]:
    sim = SimRobot("live", "office", route=0, sensors="p3dx16", seed=5, localiser_sigma=(0.01, 0.0025))
    return sim.config(), [sim.next_scan() for _ in range(N_SCANS)]


# -- keys -------------------------------------------------------------------------------------------


def test_ros2dds_keys_are_the_topic_without_its_slash_under_the_bridges_namespace() -> None:
    plain = KeyLayout("ros2dds")
    assert plain.topic_key("/r1/sonar") == "r1/sonar" and plain.topic_key("sonar/**") == "sonar/**"
    assert KeyLayout("ros2dds", namespace="/r1").topic_key("sonar") == "r1/sonar"  # relative: in the namespace
    assert KeyLayout("ros2dds", namespace="/r1").topic_key("/tf_static") == "tf_static"  # absolute stays
    bridged = KeyLayout("ros2dds", bridge_namespace="/bot")
    assert bridged.topic_key("/r1/sonar") == "bot/r1/sonar"
    assert bridged.parse("bot/r1/sonar") == ("/r1/sonar", None)
    assert bridged.parse("other/r1/sonar") is None
    assert plain.late_cache_keys("tf_static") == ("@ros2_pub_cache/*/tf_static",)


def test_rmw_zenoh_keys_are_design_mds() -> None:
    # The example of ros2/rmw_zenoh docs/design.md: `chatter` in namespace /robot1, domain 0.
    keys = KeyLayout("rmw_zenoh", namespace="/robot1")
    key = keys.topic_key("chatter", "std_msgs/msg/String", type_hash("std_msgs/msg/String", "jazzy"))
    assert key == ("0/robot1/chatter/std_msgs::msg::dds_::String_/"
                   "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")
    assert keys.parse(key) == ("/robot1/chatter", "std_msgs/msg/String")
    assert KeyLayout("rmw_zenoh", domain_id=2).topic_key("/sonar") == "2/sonar/*/*"
    assert KeyLayout("rmw_zenoh").topic_key("**", RANGE_TYPE) == "0/**/sensor_msgs::msg::dds_::Range_/*"
    assert KeyLayout("rmw_zenoh").parse("1/sonar/sensor_msgs::msg::dds_::Range_/x") is None  # another domain
    assert KeyLayout("rmw_zenoh").parse("0/sonar/not_a_type/x") == ("/sonar", None)
    assert KeyLayout("rmw_zenoh").late_cache_keys("0/tf_static/*/*") == ()
    assert dds_type_name("sensor_msgs/msg/Range") == "sensor_msgs::msg::dds_::Range_"
    assert ros_type_name("sensor_msgs::msg::dds_::Range_") == "sensor_msgs/msg/Range"
    assert ros_type_name("Range") is None and ros_type_name("a::msg::x::Range_") is None


# -- CDR --------------------------------------------------------------------------------------------


def _range_cdr(distro: str) -> bytes:
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY if distro == "jazzy" else Stores.ROS2_HUMBLE)
    t = store.types
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=3, nanosec=4), frame_id="s0")
    extra = {"variance": 0.01} if distro == "jazzy" else {}
    msg = t[RANGE_TYPE](header=header, radiation_type=0, field_of_view=0.5, min_range=0.1, max_range=4.0,
                        range=1.5, **extra)
    return bytes(store.serialize_cdr(msg, RANGE_TYPE))


@pytest.mark.parametrize("prefer", ["humble", "jazzy"])
def test_a_humble_and_a_jazzy_range_both_decode_and_garbage_does_not(prefer: Any) -> None:
    decoder = Decoder(prefer)
    assert len(_range_cdr("jazzy")) == len(_range_cdr("humble")) + 4  # Jazzy's variance field
    for distro in ("humble", "jazzy", "humble"):
        msg = decoder.decode(_range_cdr(distro), RANGE_TYPE, "/sonar")
        assert (float(msg.range), stamp_ns(msg.header)) == (1.5, 3_000_000_004)
    for garbage in (b"", b"garbage", b"\x00\x01\x00\x00garbage", _range_cdr("humble")[:-2]):
        with pytest.raises(DecodeError):
            decoder.decode(garbage, RANGE_TYPE, "/sonar")


def test_the_attachment_is_rmw_zenohs_zenoh_ext_serialisation() -> None:
    gid = bytes(range(16))
    ours = rmw_zenoh_attachment(7, 1_700_000_000_000_000_000, gid)
    theirs = zenoh.ext.z_serialize((zenoh.ext.Int64(7), zenoh.ext.Int64(1_700_000_000_000_000_000), gid)).to_bytes()
    assert ours == theirs and len(ours) == 33
    with pytest.raises(ValueError, match="16 bytes"):
        rmw_zenoh_attachment(1, 1, b"short")


def test_the_occupancy_grid_cdr_is_the_rest_export() -> None:
    from rosbags.typesys import Stores, get_typestore

    cells = np.zeros((3, 5), np.float32)
    cells[0, :] = -2.0
    cells[2, 1:4] = 4.0
    region = Region("lab", cells, -1.25, 2.5, 0.05, 9)
    grid = render.occupancy_grid(region, stamp_ns=1_700_000_001_250_000_000)
    msg = get_typestore(Stores.ROS2_HUMBLE).deserialize_cdr(occupancy_grid_cdr(grid), "nav_msgs/msg/OccupancyGrid")
    assert (msg.header.frame_id, msg.header.stamp.sec, msg.header.stamp.nanosec) == ("map", 1_700_000_001, 250_000_000)
    assert (msg.info.width, msg.info.height, msg.info.resolution) == (5, 3, pytest.approx(0.05))
    assert (msg.info.origin.position.x, msg.info.origin.position.y, msg.info.origin.orientation.w) == (-1.25, 2.5, 1.0)
    assert msg.info.map_load_time.sec == 1_700_000_001
    assert msg.data.dtype == np.int8 and msg.data.tolist() == grid["data"]


@pytest.mark.parametrize("shape", [(3, 5), (0, 0), (1, 1)])
def test_the_grid_json_parses_the_same_fast_or_slow(shape: tuple[int, int]) -> None:
    cells = np.random.default_rng(1).normal(0.0, 3.0, shape).astype(np.float32)
    cells[cells > 2.0] = 0.0  # some unknown
    region = Region("lab", cells, -1.25, 2.5, 0.05, 9)
    body = render.render_occupancy_grid(region, 5)
    expected = json.loads(body)
    for text in (body, json.dumps(expected, indent=1).encode()):  # the export's bytes, and any other JSON
        parsed = parse_occupancy_grid(text)
        assert parsed["data"].dtype == np.int8 and parsed["data"].tolist() == expected["data"]
        assert {k: v for k, v in parsed.items() if k != "data"} == {k: v for k, v in expected.items() if k != "data"}
    with pytest.raises(ValueError):
        parse_occupancy_grid(b'{"info": {"width": 1, "height": 1}, "data":[1,x]}')


# -- live grouping ----------------------------------------------------------------------------------


_CDR = Msgs("mcap")
_DECODER = Decoder()


def _wire(msg: Any) -> Any:
    """The message as a subscriber gets it: through CDR (float32 ranges, as in a bag)."""
    return _DECODER.decode(_CDR.serialize(msg), msg.__msgtype__)


def _feed(live: LiveFirings, first: list[tuple[str, Any]], batches: list[list[tuple[str, Any]]], now: float = 0.0,
          tf_last: bool = False) -> None:
    def tf() -> None:
        for topic, msg in first:
            if topic == "/tf_static":
                live.add_static_tf(tf_links(_wire(msg)), now)
    if not tf_last:
        tf()
    for batch in batches:
        for topic, sent in batch:
            msg = _wire(sent)
            if topic == "/odom":
                live.add_odometry(odometry_sample(msg), now)
            elif topic.startswith("/sonar"):
                live.add_range(stamp_ns(msg.header), range_sensor(topic, msg), float(msg.range), now)
    if tf_last:
        tf()


@pytest.mark.parametrize(("per_sensor_topics", "tf_last"), [(False, False), (True, False), (False, True)])
def test_live_firings_are_the_imports_firings(tmp_path: Path, run: tuple[RobotConfig, list[Scan]],
                                              per_sensor_topics: bool, tf_last: bool) -> None:
    """The same messages, in order: the bag import's plan and the live grouping agree to the bit; with the
    mounts after the ranges (discovery waits for them), nothing read before is lost."""
    config, scans = run
    options = BagOptions(nan_every=7, per_sensor_topics=per_sensor_topics)
    plan = plan_firings(read_bags([write_bag(tmp_path, "mcap", config, scans, options)], ReadSettings()),
                        ReadSettings())
    first, batches = recorded_messages(Msgs("mcap"), config, scans, options)
    live = LiveFirings()
    _feed(live, first, batches, tf_last=tf_last)
    live.tick(10.0)  # the last firing's pose wait, if any
    assert live.specs == plan.sensors == config.sensors
    assert live.take() == plan.firings and len(plan.firings) == N_SCANS
    assert live.nulls == plan.nulls and not +live.skipped


def test_discovery_ends_after_a_cycle_or_the_timeout_and_later_sensors_are_counted(
        run: tuple[RobotConfig, list[Scan]]) -> None:
    config, scans = run
    first, batches = recorded_messages(Msgs("mcap"), config, scans[:3], BagOptions(missing_tf=(5,)))
    live = LiveFirings(LiveSettings(discover_s=3.0, tf_wait_s=10.0))
    _feed(live, first, batches[:1])  # one cycle, no repeat yet: still discovering
    assert live.specs is None and live.waiting_for(0.0) == "/tf_static for frames sonar_05"
    live.tick(5.0)  # past discover_s, but sonar_05 has no mount: wait for it until tf_wait_s
    assert live.specs is None
    live.tick(11.0)
    assert live.specs is not None and len(live.specs) == 15 and live.waiting_for(11.0) is None
    _feed(live, [], batches[1:], now=11.0)
    m = Msgs("mcap")
    late = m.range(scans[2].stamp_ns + 1, "sonar_99", config.sensors[0], 1.0, "sonar")
    live.add_range(stamp_ns(late.header), range_sensor("/sonar", late), 1.0, 11.0)
    live.tick(30.0)
    assert len(live.take()) == 3
    assert live.skipped == Counter(unknown_frame=3, sensor_not_in_config=1)


def test_an_incomplete_firing_closes_when_no_reading_comes_waits_for_its_pose_and_stragglers_are_counted(
        run: tuple[RobotConfig, list[Scan]]) -> None:
    config, scans = run
    m = Msgs("mcap")
    first, batches = recorded_messages(m, config, scans[:2])
    live = LiveFirings(LiveSettings(pose_wait_s=1.0))
    _feed(live, first, batches[:2])  # discovery ends on the second cycle; two firings out
    assert len(live.take()) == 2
    t = scans[1].stamp_ns + 100_000_000
    spec = config.sensors[0]
    for k in range(3):  # three of sixteen sensors, then silence: the firing closes on the window
        msg = m.range(t + k, f"sonar_{k:02d}", spec, 1.0, "sonar")
        live.add_range(stamp_ns(msg.header), range_sensor("/sonar", msg), 1.0, 20.0)
    live.tick(20.14)
    assert live._open is not None  # no reading for less than idle_close_s: still open
    live.tick(20.16)
    assert live._open is None and live.take() == []  # closed, but newer than the newest pose: waiting for one
    old = m.range(t - 1, "sonar_04", spec, 1.0, "sonar")
    live.add_range(stamp_ns(old.header), range_sensor("/sonar", old), 1.0, 20.17)
    assert live.skipped["out_of_order"] == 1  # stamped before the firing that closed
    live.tick(21.1)
    assert live.skipped["no_pose_after_end"] == 0  # still waiting
    live.tick(21.2)  # no odometry came: given up after pose_wait_s
    assert live.take() == [] and live.skipped == Counter(out_of_order=1, no_pose_after_end=1)


def test_a_stall_between_two_readings_of_a_firing_does_not_split_it(run: tuple[RobotConfig, list[Scan]]) -> None:
    config, scans = run
    first, batches = recorded_messages(Msgs("mcap"), config, scans[:3])
    live = LiveFirings()
    _feed(live, first, batches[:2])
    assert len(live.take()) == 2
    odom, *ranges = batches[2]
    live.add_odometry(odometry_sample(_wire(odom[1])), 5.0)
    for i, (topic, sent) in enumerate(ranges):
        msg = _wire(sent)
        now = 5.0 + (0.12 if i >= 8 else 0.0)  # the process stalled 120 ms after the eighth reading
        live.tick(now)
        live.add_range(stamp_ns(msg.header), range_sensor(topic, msg), float(msg.range), now)
    [firing] = live.take()
    assert sum(r is not None for r in firing.ranges_m) == sum(r is not None for r in scans[2].ranges_m)
