"""Crash safety: ``kill -9`` of the server at random points while a robot streams, each followed by a
restart from the newest snapshot plus the journal after it.

One robot streams 10,000 scans through the robot client (outbox, resends after reconnect). The server
snapshots and compacts its journal every few hundred rows, and is killed with SIGKILL at 50 random
moments. At the end: every scan accepted exactly once (none of the acked lost, duplicates refused),
and the map equals, bit for bit, the map of a server that never crashed and got the same scans.
"""

from __future__ import annotations

import hashlib
import random
import time
from pathlib import Path

import pytest
import zenoh

from clients.robot import RobotClient
from clients.sim.robot import SimRobot
from schemas.keys import KeySpace
from schemas.zenoh_conf import zenoh_config_json5
from tests.integration.procs import ServeProcess, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.slow]

SCANS = 10_000
KILLS = 50
SNAPSHOT_FLAGS = ["--snapshot-every", "0.3", "--snapshot-rows", "300"]


def scans() -> tuple[object, list[object]]:
    sim = SimRobot("crash1", "office", route=0, sensors="p3dx16", seed=7, rate_hz=10.0,
                   localiser_sigma=(0.01, 0.0025))
    return sim.config(), [sim.next_scan() for _ in range(SCANS)]


def stream(server: ServeProcess, config: object, items: list[object], *, kills: int, seed: int) -> int:
    """Send every scan; kill and restart the server ``kills`` times meanwhile. Returns restarts done."""
    rng = random.Random(seed)
    conf = zenoh.Config.from_json5(zenoh_config_json5("client", connect=[server.zenoh_endpoint]))
    done = 0
    with zenoh.open(conf) as session:
        client = RobotClient(session, config, keys=KeySpace(), epoch=1, resend_after_s=0.5)  # type: ignore[arg-type]
        sent = 0
        # Kill points spread over the stream: after a random number of scans sent.
        points = sorted(rng.sample(range(200, SCANS - 200), kills))
        for point in [*points, SCANS]:
            while sent < point:
                client.send_scan(items[sent])  # type: ignore[arg-type]
                sent += 1
                if sent % 50 == 0:
                    time.sleep(0.01)  # about 5,000 scans/s offered, so kills land mid-batch
            if point == SCANS:
                break
            time.sleep(rng.uniform(0.0, 0.3))
            server.kill()
            server.start()
            done += 1
        assert client.flush(timeout_s=120.0), f"{client.unacked} scans never acked"
        client.close()
    return done


def map_digest(server: ServeProcess) -> str:
    status, _, body = server.get_bytes("/v1/maps/default/grid?format=npy")
    assert status == 200, body[:300]
    return hashlib.sha256(body).hexdigest()


def test_kill_9_at_50_points_loses_nothing_and_recovers_the_same_map(tmp_path: Path) -> None:
    config, items = scans()
    crashed = ServeProcess(tmp_path / "crashed", extra=SNAPSHOT_FLAGS).start()
    try:
        restarts = stream(crashed, config, items, kills=KILLS, seed=11)
        assert restarts == KILLS
        assert wait_until(lambda: crashed.get_json("/healthz")["mapper_lag"] == 0, 120)
        robot = crashed.get_json("/v1/robots/crash1")
        assert robot["counts"]["accepted"] == SCANS and robot["acked_seq"] == SCANS - 1
        assert robot["counts"]["refused"] == {}
        summary = crashed.get_json("/v1/maps/default")
        assert summary["scans_integrated"] == SCANS  # each scan applied once: none twice, none lost
        crashed_digest = map_digest(crashed)
        snapshots = sorted((tmp_path / "crashed" / "snapshots").glob("snapshot-*.pkl"))
        assert 1 <= len(snapshots) <= 2
    finally:
        crashed.stop()
    reference = ServeProcess(tmp_path / "reference", extra=["--snapshot-every", "0"]).start()
    try:
        assert stream(reference, config, items, kills=0, seed=0) == 0
        assert wait_until(lambda: reference.get_json("/healthz")["mapper_lag"] == 0, 120)
        assert reference.get_json("/v1/maps/default")["scans_integrated"] == SCANS
        assert map_digest(reference) == crashed_digest
    finally:
        reference.stop()
