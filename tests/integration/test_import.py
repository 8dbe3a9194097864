"""``sonarmap import`` against a real ``sonarmap serve``: a bag maps like the same scans sent by a robot."""

from __future__ import annotations

import io
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from clients.robot import RobotClient
from clients.sim.robot import SimRobot
from schemas.keys import KeySpace
from schemas.wire import RobotConfig, Scan
from schemas.zenoh_conf import zenoh_config_json5
from tests.integration.procs import ROOT, ServeProcess, wait_until
from tests.rosbag_maker import BagOptions, as_recorded, write_bag

pytestmark = pytest.mark.integration

N_SCANS = 200


@pytest.fixture(scope="module")
def run() -> tuple[RobotConfig, list[Scan]]:
    sim = SimRobot("imp", "office", route=0, sensors="p3dx16", seed=5, localiser_sigma=(0.01, 0.0025))
    return sim.config(), [sim.next_scan() for _ in range(N_SCANS)]


@pytest.fixture(scope="module")
def servers(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ServeProcess, ServeProcess]]:
    """Two fresh servers, started side by side: one gets the bag, the other the same scans from a robot."""
    base = tmp_path_factory.mktemp("import")
    pair = (ServeProcess(base / "imported"), ServeProcess(base / "live"))
    starters = [threading.Thread(target=p.start) for p in pair]
    for t in starters:
        t.start()
    for t in starters:
        t.join()
    try:
        assert all(p.base_url for p in pair), "a server did not start"
        yield pair
    finally:
        for p in pair:
            p.stop()


def sonarmap_import(endpoint: str, *args: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "services.commands.cli", "import", "--connect", endpoint, *args]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120, check=False)


def grid(server: ServeProcess, map_id: str) -> bytes:
    status, _, body = server.get_bytes(f"/v1/maps/{map_id}/grid?format=npy")
    assert status == 200
    return body


def integrated(server: ServeProcess, map_id: str) -> int:
    return int(server.get_json(f"/v1/maps/{map_id}")["scans_integrated"])


def test_an_imported_bag_maps_bit_for_bit_like_the_same_scans_sent_live_and_twice_adds_nothing(
        tmp_path: Path, run: tuple[RobotConfig, list[Scan]], servers: tuple[ServeProcess, ServeProcess]) -> None:
    config, scans = run
    imported, live = servers
    bag = write_bag(tmp_path, "ros1", config, scans)
    done = sonarmap_import(imported.zenoh_endpoint, str(bag), "--robot-id", "imp")
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"firings {N_SCANS}: sent {N_SCANS}, acked {N_SCANS}, unacked 0, refused 0" in done.stdout, done.stdout
    assert wait_until(lambda: integrated(imported, "default") == N_SCANS, 60)

    # The same scans as the bag holds them (float32 ranges, yaw through its quaternion), sent by a robot
    # with the config the import derived (sensors from tf and Range, no preset label).
    with zenoh.open(zenoh.Config.from_json5(zenoh_config_json5("client", connect=[live.zenoh_endpoint]))) as session:
        robot = RobotClient(session, RobotConfig(robot_id="imp", sensors=config.sensors), keys=KeySpace())
        for scan in as_recorded(scans):
            robot.send_scan(scan)
        assert robot.flush(timeout_s=60.0)
        robot.close()
    assert wait_until(lambda: integrated(live, "default") == N_SCANS, 60)
    mapped = grid(imported, "default")
    assert mapped == grid(live, "default")
    probabilities = np.load(io.BytesIO(mapped))
    assert (probabilities > 0.6).sum() > 100 and (probabilities < 0.4).sum() > 100  # walls and free space

    again = sonarmap_import(imported.zenoh_endpoint, str(bag), "--robot-id", "imp")
    assert again.returncode == 0, again.stdout + again.stderr
    counts = imported.get_json("/v1/robots/imp")["counts"]
    assert (counts["accepted"], counts["duplicates"]) == (N_SCANS, N_SCANS)
    assert set(counts["refused"]) <= {"unknown_robot"}  # a scan ahead of the config is resent, not lost
    assert integrated(imported, "default") == N_SCANS


def test_a_damaged_bag_imports_what_it_can_and_reports_the_rest(
        tmp_path: Path, run: tuple[RobotConfig, list[Scan]], servers: tuple[ServeProcess, ServeProcess]) -> None:
    config, scans = run
    imported, _ = servers
    options = BagOptions(missing_tf=(3,), nan_every=7, swap_every=5, unknown_type=True, per_sensor_topics=True)
    bag = write_bag(tmp_path, "mcap", config, scans, options)
    done = sonarmap_import(imported.zenoh_endpoint, str(bag), "--robot-id", "damaged", "--map-id", "damaged")
    assert done.returncode == 0, done.stdout + done.stderr
    out = done.stdout
    assert "Traceback" not in out + done.stderr
    assert "no tf to base_link for frames sonar_03" in out
    assert "not read: /chatter (std_msgs/msg/String) 1" in out
    assert f"firings {N_SCANS}: sent {N_SCANS}, acked {N_SCANS}, unacked 0, refused 0" in out, out
    assert f"skipped: unknown_frame {N_SCANS}, unknown_message_type 1" in out, out
    assert "nan " in out and "readings out of stamp order (sorted): 0" not in out
    assert wait_until(lambda: integrated(imported, "damaged") == N_SCANS, 60)
    counts = imported.get_json("/v1/robots/damaged")["counts"]
    assert counts["accepted"] == N_SCANS
    assert set(counts["refused"]) <= {"unknown_robot"}  # a scan ahead of the config is resent, not lost


def test_an_unreadable_bag_exits_2_with_a_message_and_no_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "broken.bag"
    bad.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 64)
    done = sonarmap_import("tcp/127.0.0.1:9", str(bad))
    assert done.returncode == 2
    assert f"sonarmap import: error: cannot read {bad}" in done.stdout
    assert "Traceback" not in done.stdout + done.stderr
