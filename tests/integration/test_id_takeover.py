"""Two robots started with the same id against a real ``sonarmap serve``: the server says so loudly
(one log line, a metric, ``id_conflict`` in GET /v1/robots/{id}) and keeps acking both."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh

from clients.robot import RobotClient
from schemas.wire import Pose2D, RobotConfig
from schemas.zenoh_conf import zenoh_config_json5
from tests.integration.procs import serving, wait_until

pytestmark = pytest.mark.integration


def test_two_sources_under_one_robot_id_are_reported_once(tmp_path: Path) -> None:
    with serving(tmp_path / "data") as server:
        conf = zenoh_config_json5("client", connect=[server.zenoh_endpoint])
        with zenoh.open(zenoh.Config.from_json5(conf)) as one, zenoh.open(zenoh.Config.from_json5(conf)) as two:
            config = RobotConfig(robot_id="twin", preset="p3dx16")
            robots = [RobotClient(one, config, epoch=1_000, resend_after_s=0.5),
                      RobotClient(two, config, epoch=2_000, resend_after_s=0.5)]
            for k in range(40):  # each at its own pose, as two real robots would be
                for n, robot in enumerate(robots):
                    robot.send(Pose2D(x_m=1.0 + 0.02 * k, y_m=1.0 + 3.0 * n, yaw_rad=0.0), [1.5] * 16,
                               stamp_ns=1_000 + k)
                time.sleep(0.01)
            assert all(robot.flush(60) for robot in robots)  # both still acked: nothing is refused for it
            for robot in robots:
                robot.close()
        state = server.get_json("/v1/robots/twin")
        assert state["id_conflict"] is not None and state["id_conflict"]["reason"] == "alternating_epochs", state
        _, _, metrics = server.get_bytes("/metrics")
        assert b'sonarmap_robot_id_conflict{reason="alternating_epochs",robot="twin"} 1.0' in metrics
        assert wait_until(lambda: any("is used by two sources" in line for line in server.lines), 10)
        assert sum("robot id twin is used by two sources" in line for line in server.lines) == 1
