"""A zenoh router down longer than the session lease, mid-stream: robot and roles reconnect, 0 acked lost."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh

from clients.robot import RobotClient
from clients.sim.robot import SimRobot
from schemas.keys import KeySpace
from schemas.zenoh_conf import zenoh_config_json5
from tests.integration.procs import RoleProcess, Topology, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.slow]

SCANS = 600
LEASE_S = 10.0  # zenoh's default session lease


def test_router_outage_longer_than_the_lease_loses_nothing(tmp_path: Path) -> None:
    sim = SimRobot("out1", "office", route=0, sensors="p3dx16", seed=3, map_id="out", localiser_sigma=(0.01, 0.0025))
    config, items = sim.config(), [sim.next_scan() for _ in range(SCANS)]
    with Topology(tmp_path / "data", mappers={"m1": "*"}, apis=1) as topo:
        conf = zenoh.Config.from_json5(zenoh_config_json5("client", connect=[topo.endpoint]))
        with zenoh.open(conf) as session:
            client = RobotClient(session, config, keys=KeySpace(), epoch=1, resend_after_s=1.0)
            for scan in items[: SCANS // 3]:
                client.send_scan(scan)
            assert client.flush(timeout_s=60.0)
            # The router dies: nothing can be delivered; the robot keeps sending into its outbox.
            topo.router.kill()
            t_down = time.monotonic()
            for scan in items[SCANS // 3 : 2 * SCANS // 3]:
                client.send_scan(scan)
                time.sleep(0.01)
            time.sleep(max(0.0, LEASE_S + 2.0 - (time.monotonic() - t_down)))
            assert client.unacked > 0
            topo.router = RoleProcess("router", ["--listen", topo.endpoint]).start()
            for scan in items[2 * SCANS // 3 :]:
                client.send_scan(scan)
            assert client.flush(timeout_s=120.0), f"{client.unacked} scans never acked after the router came back"
            client.close()
        api = topo.apis[0]
        assert wait_until(lambda: api.get_json("/v1/maps/out")["scans_integrated"] == SCANS, 120)
        robot = api.get_json("/v1/robots/out1")
        assert robot["counts"]["accepted"] == SCANS and robot["acked_seq"] == SCANS - 1
