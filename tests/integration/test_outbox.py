"""A robot's outbox on disk: scans sent while the server is down survive a robot reboot and are acked."""

from __future__ import annotations

from pathlib import Path

import pytest
import zenoh

from clients.outbox import DiskOutbox
from clients.robot import OutboxFullError, RobotClient
from clients.sim.robot import SimRobot
from schemas.keys import KeySpace
from schemas.zenoh_conf import zenoh_config_json5
from tests.integration.procs import ServeProcess, free_port, wait_until

pytestmark = pytest.mark.integration


def test_unacked_scans_survive_a_robot_reboot(tmp_path: Path) -> None:
    sim = SimRobot("boot1", "office", route=0, sensors="p3dx16", seed=5, localiser_sigma=(0.01, 0.0025))
    config, items = sim.config(), [sim.next_scan() for _ in range(140)]
    port = free_port()
    outbox = tmp_path / "robot" / "outbox.sqlite3"
    conf = zenoh.Config.from_json5(zenoh_config_json5("client", connect=[f"tcp/127.0.0.1:{port}"]))
    server = ServeProcess(tmp_path / "data", zenoh_port=port).start()
    try:
        with zenoh.open(conf) as session:
            first = RobotClient(session, config, keys=KeySpace(), outbox_path=outbox, outbox_capacity=60)
            epoch = first.epoch
            for scan in items[:40]:
                first.send_scan(scan)
            assert first.flush(timeout_s=60.0)
            # The server goes down; the robot keeps scanning into its outbox until it is full, then
            # reboots (its process ends: only the disk keeps the unacked scans).
            server.kill()
            for scan in items[40:100]:
                first.send_scan(scan)
            with pytest.raises(OutboxFullError):
                first.send_scan(items[100])
            first.close()
        stored_epoch, next_seq, pending = DiskOutbox(outbox).load()
        assert stored_epoch == epoch and next_seq == 100 and sorted(pending) == list(range(40, 100))
        server.start()
        with zenoh.open(conf) as session:
            again = RobotClient(session, config, keys=KeySpace(), outbox_path=outbox, resend_after_s=0.5)
            assert again.epoch == epoch and again.next_seq == 100
            for scan in items[100:]:
                again.send_scan(scan)
            assert again.flush(timeout_s=60.0)
            again.close()
        robot = server.get_json("/v1/robots/boot1")
        assert robot["epoch"] == epoch and robot["acked_seq"] == 139 and robot["counts"]["accepted"] == 140
        assert wait_until(lambda: server.get_json("/v1/maps/default")["scans_integrated"] == 140, 60)
    finally:
        server.stop()
    assert DiskOutbox(outbox).load()[2] == {}  # everything acked is gone from the disk
