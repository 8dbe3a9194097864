"""``sonarmap ros2-bridge`` against a real ``sonarmap serve``: CDR samples published with zenoh-python on the
keys of zenoh-bridge-ros2dds and of rmw_zenoh reach the map, which equals the bag import's of the same
run, and the map comes back as a CDR OccupancyGrid equal to the REST export."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
import zenoh.ext

from clients.ros.cdr import type_hash
from clients.ros.map_out import map_key
from clients.ros.zenoh_keys import KeyLayout
from clients.sim.robot import SimRobot
from schemas.wire import RobotConfig, Scan
from schemas.zenoh_conf import zenoh_config_json5
from tests.integration.procs import ROOT, ServeProcess, _SonarmapProcess, wait_until
from tests.ros2_live import RosTalker
from tests.rosbag_maker import BagOptions, recorded_messages, write_bag

pytestmark = pytest.mark.integration

N_SCANS = 60
OPTIONS = BagOptions(nan_every=7)
RANGE = "sensor_msgs/msg/Range"
GRID = "nav_msgs/msg/OccupancyGrid"


class BridgeProcess(_SonarmapProcess):
    """``sonarmap ros2-bridge`` in a subprocess; ready once it has subscribed; SIGINT stops it."""

    name = "sonarmap ros2-bridge"

    def __init__(self, args: list[str]) -> None:
        super().__init__()
        self.args = args

    def _argv(self) -> list[str]:
        return ["ros2-bridge", *self.args]

    def _ready(self, line: str) -> bool:
        return "sonarmap ros2-bridge: ready:" in line


@pytest.fixture(scope="module")
def run() -> tuple[RobotConfig, list[Scan]]:
    sim = SimRobot("live", "office", route=0, sensors="p3dx16", seed=5, localiser_sigma=(0.01, 0.0025))
    return sim.config(), [sim.next_scan() for _ in range(N_SCANS)]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServeProcess]:
    serve = ServeProcess(tmp_path_factory.mktemp("bridge")).start()
    try:
        yield serve
    finally:
        serve.stop()


def client_session(endpoint: str) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_json5(zenoh_config_json5("client", connect=[endpoint])))


def http(server: ServeProcess, path: str, body: dict[str, Any] | None = None) -> Any:
    data = None if body is None else json.dumps(body).encode()
    headers = {**server.auth, **({"Content-Type": "application/json"} if data else {})}
    request = urllib.request.Request(server.base_url + path, data=data, headers=headers)
    with urllib.request.urlopen(request, timeout=30) as response:
        return json.loads(response.read())


def grid_bytes(server: ServeProcess, map_id: str) -> bytes:
    status, _, body = server.get_bytes(f"/v1/maps/{map_id}/grid?format=npy")
    assert status == 200
    return body


def integrated(server: ServeProcess, map_id: str) -> int:
    status, _, body = server.get_bytes(f"/v1/maps/{map_id}")
    return int(json.loads(body)["scans_integrated"]) if status == 200 else 0


def decode_grid(raw: bytes) -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE).deserialize_cdr(raw, GRID)


def same_grid(msg: Any, rest: dict[str, Any]) -> bool:
    info = rest["info"]
    return ((msg.header.stamp.sec, msg.header.stamp.nanosec) == (rest["header"]["stamp"]["sec"],
                                                                 rest["header"]["stamp"]["nanosec"])
            and msg.header.frame_id == rest["header"]["frame_id"]
            and (msg.info.width, msg.info.height) == (info["width"], info["height"])
            and msg.info.resolution == np.float32(info["resolution"])
            and (msg.info.origin.position.x, msg.info.origin.position.y) == (info["origin"]["position"]["x"],
                                                                             info["origin"]["position"]["y"])
            and msg.data.tolist() == rest["data"])


class Received:
    """Samples of a key as they come (payload, attachment)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples: list[tuple[bytes, bytes | None]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
            self.samples.append((sample.payload.to_bytes(), attachment))

    def last(self) -> bytes | None:
        with self.lock:
            return self.samples[-1][0] if self.samples else None


@pytest.mark.parametrize("layout", ["ros2dds", "rmw_zenoh"])
def test_live_samples_map_like_the_bag_import_and_the_map_comes_back_as_the_rest_grid(
        tmp_path: Path, run: tuple[RobotConfig, list[Scan]], server: ServeProcess, layout: str) -> None:
    config, scans = run
    robot, imported = f"live-{layout}", f"imp-{layout}"
    keys = KeyLayout(layout)  # type: ignore[arg-type]
    zenoh_file = tmp_path / "robot-zenoh.json5"
    zenoh_file.write_text(zenoh_config_json5("client", connect=[server.zenoh_endpoint]))
    with client_session(server.zenoh_endpoint) as session:
        talker = RosTalker(session, keys)
        first, batches = recorded_messages(talker.m, config, scans, OPTIONS)
        tf_static = dict(first)["/tf_static"]
        cache: list[Any] = []
        if layout == "rmw_zenoh":
            talker.put("/tf_static", tf_static)  # latched in its AdvancedPublisher, before the bridge is there
        else:  # zenoh-bridge-ros2dds up to 1.0.x: its PublicationCache answers under @ros2_pub_cache
            raw_tf = talker.m.serialize(tf_static)
            cache.append(session.declare_queryable("@ros2_pub_cache/robotbridge/tf_static",
                                                   lambda q: q.reply("@ros2_pub_cache/robotbridge/tf_static", raw_tf)))
        grid_key = map_key(keys, "map", "jazzy" if layout == "rmw_zenoh" else "humble")
        received = Received()
        map_sub = session.declare_subscriber(grid_key, received)
        # rmw_zenoh with a ROS side session of its own (as on a secured deployment); ros2dds with the robot's
        # zenoh config file; both the same zenoh here.
        where = ["--ros-connect", server.zenoh_endpoint, "--connect", server.zenoh_endpoint] if layout == "rmw_zenoh" \
            else ["--zenoh-config", str(zenoh_file)]
        topics = ["--range-topics", "/sonar"] if layout == "rmw_zenoh" else []
        bridge = BridgeProcess([*where, "--robot-id", robot, "--map-id", robot, "--layout", layout, *topics,
                                "--api-url", server.base_url, "--api-key", str(server.admin_key),
                                "--status-every", "1",
                                # Firings close when all sensors read; one that misses some closes after this
                                # idle time, so a stall of a loaded machine must not split one in two.
                                "--idle-close-ms", "3000"]).start()
        try:
            assert talker.wait_matched("/sonar", RANGE) and talker.wait_matched("/odom", "nav_msgs/msg/Odometry")
            # Bad samples among the good: garbage bytes, and a std_msgs/String on the sonar topic.
            talker.put_raw("/sonar", RANGE, b"\x00\x01garbage")
            chatter = talker.m.t["std_msgs/msg/String"](data="hello")
            if layout == "rmw_zenoh":
                talker.put("/sonar", chatter)  # its key names the type: counted unknown_type
            else:
                talker.put_raw("/sonar", RANGE, talker.m.serialize(chatter))  # no type in ros2dds keys: undecodable
            for batch in batches:
                for topic, msg in batch:
                    talker.put(topic, msg)
            assert wait_until(lambda: integrated(server, robot) == N_SCANS, 60), bridge.lines[-5:]
            counts = server.get_json(f"/v1/robots/{robot}")["counts"]
            assert counts["accepted"] == N_SCANS

            # The same run as a bag, imported with the robot's zenoh config and read back over HTTP.
            bag = write_bag(tmp_path, "mcap", config, scans, OPTIONS)
            done = subprocess.run([sys.executable, "-m", "services.commands.cli", "import", str(bag), "--zenoh-config",
                                   str(zenoh_file), "--robot-id", imported, "--map-id", imported, "--api-url",
                                   server.base_url, "--api-key", str(server.admin_key)],
                                  cwd=ROOT, capture_output=True, text=True, timeout=120, check=False)
            assert done.returncode == 0, done.stdout + done.stderr
            assert f"server account of {imported}: accepted {N_SCANS}, duplicates 0" in done.stdout, done.stdout
            assert wait_until(lambda: integrated(server, imported) == N_SCANS, 60)
            assert grid_bytes(server, robot) == grid_bytes(server, imported)  # bit for bit

            # The map back: the REST grid's stamp is the newest scan's; the published grid is the REST grid.
            rest = http(server, f"/v1/maps/{robot}/grid?format=occupancy_grid")
            last = scans[-1].stamp_ns
            assert rest["header"]["stamp"] == {"sec": last // 10**9, "nanosec": last % 10**9}
            assert http(server, f"/v1/maps/{robot}")["last_stamp_ns"] == last

            def published() -> bool:
                raw = received.last()
                return raw is not None and same_grid(decode_grid(raw), rest)
            assert wait_until(published, 15), bridge.lines[-3:]
            replies = list(session.get(grid_key, timeout=10.0))
            assert len(replies) == 1 and replies[0].ok is not None
            assert same_grid(decode_grid(replies[0].ok.payload.to_bytes()), rest)
            if layout == "rmw_zenoh":  # what rmw_zenoh subscribers require: the 33-byte attachment, seq rising
                attachments = [a for _, a in received.samples]
                assert all(a is not None and len(a) == 33 for a in attachments)
                seqs = [int.from_bytes(a[:8], "little") for a in attachments if a is not None]
                assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
                assert grid_key.endswith(type_hash(GRID, "jazzy"))
            # A TRANSIENT_LOCAL subscriber coming late gets the latest map from the publisher's cache.
            late = Received()
            late_sub = zenoh.ext.declare_advanced_subscriber(
                session, grid_key, late, history=zenoh.ext.HistoryConfig(detect_late_publishers=True))
            assert wait_until(lambda: late.last() is not None, 10)
            assert same_grid(decode_grid(late.last() or b""), rest)
            late_sub.undeclare()

            # POST /plan as nav_msgs/Path over HTTP, on the mapped map: from one pose of the run to another.
            body = {"start": {"x_m": scans[3].odom.x_m, "y_m": scans[3].odom.y_m},
                    "goal": {"x_m": scans[40].odom.x_m, "y_m": scans[40].odom.y_m},
                    "robot_radius_m": 0.1, "inflation_m": 0.1, "unknown": "allow"}
            plain = http(server, f"/v1/maps/{robot}/plan", body)
            path = http(server, f"/v1/maps/{robot}/plan?format=nav_path", body)
            assert path["header"] == rest["header"]
            assert [(p["pose"]["position"]["x"], p["pose"]["position"]["y"]) for p in path["poses"]] == \
                [tuple(p) for p in plain["path_m"]]
            assert all(p["header"] == path["header"] for p in path["poses"]) and len(path["poses"]) > 2
        finally:
            bridge.stop()
            map_sub.undeclare()
            for q in cache:
                q.undeclare()
            talker.close()
    out = "\n".join(bridge.lines)
    assert "Traceback" not in out
    final = bridge.lines[-1]
    assert f"firings {N_SCANS}: sent {N_SCANS}, acked {N_SCANS}, unacked 0, refused 0" in final, out
    assert ("skipped: undecodable 1, unknown_type 1" if layout == "rmw_zenoh" else "skipped: undecodable 2") in final
    assert "no echo: inf" in final and "nan " in final and "tf_static 1" in final


def test_a_bad_robot_id_or_zenoh_config_is_a_clear_error(tmp_path: Path) -> None:
    def bridge(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "services.commands.cli", "ros2-bridge", *args], cwd=ROOT,
                              capture_output=True, text=True, timeout=60, check=False)
    bad_id = bridge("--robot-id", "a/b", "--connect", "tcp/127.0.0.1:9")
    assert bad_id.returncode == 2 and "error: --robot-id 'a/b' is not an id" in bad_id.stdout
    missing = tmp_path / "nowhere.json5"
    no_config = bridge("--robot-id", "r1", "--zenoh-config", str(missing))
    assert no_config.returncode == 2 and f"error: cannot read the zenoh config {missing}" in no_config.stdout
    assert "Traceback" not in bad_id.stdout + bad_id.stderr + no_config.stdout + no_config.stderr
    early = bridge("--robot-id", "r1", "--map-every", "0.5")
    assert early.returncode != 0 and "--map-every is 1 s at least" in early.stderr
