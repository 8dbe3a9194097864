"""A robot's first scan that overtakes its config (zenoh runs the two subscriptions' callbacks on separate
threads) against the real ingest (IngestService, SQLite journal, zenoh on loopback): it waits for the
config instead of being refused, and a scan whose config never comes is refused unknown_robot as before."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh

from schemas.codec import decode, encode
from schemas.keys import KeySpace
from schemas.wire import Ack, Pose2D, Reject, RejectReason, RobotConfig, Scan
from schemas.zenoh_conf import zenoh_config_json5
from services.ingest.journal import Journal
from services.ingest.service import IngestService, IngestSettings
from services.observation import Observation
from tests.integration.procs import free_port, wait_until

pytestmark = pytest.mark.integration
KEYS = KeySpace()


def scan(robot: str, seq: int) -> bytes:
    return encode(Scan(robot_id=robot, epoch=1, seq=seq, stamp_ns=1_000 + seq,
                       odom=Pose2D(x_m=1.0 + 0.1 * seq, y_m=1.0, yaw_rad=0.0), ranges_m=[1.5] * 16))


class Robots:
    """A client session with the robots' side of the protocol: what came back on ack and reject."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.acks: dict[str, int] = {}
        self.rejects: list[Reject] = []
        self._lock = threading.Lock()
        self._subs = [session.declare_subscriber(KEYS.all_robots("ack"), self._on_ack),
                      session.declare_subscriber(KEYS.all_robots("reject"), self._on_reject)]

    def _on_ack(self, sample: zenoh.Sample) -> None:
        ack = decode(sample.payload.to_bytes(), Ack)
        with self._lock:
            self.acks[ack.robot_id] = max(self.acks.get(ack.robot_id, -1), ack.acked_seq)

    def _on_reject(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.rejects.append(decode(sample.payload.to_bytes(), Reject))

    def put(self, robot: str, kind: str, payload: bytes) -> None:
        """Once the ingest's subscription has reached this session (a put before that is dropped)."""
        pub = self.session.declare_publisher(KEYS.robot(robot, kind), congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_until(lambda: pub.matching_status.matching, 30, 0.02)
        pub.put(payload)
        pub.undeclare()


@contextmanager
def ingest_and_robots(tmp_path: Path, settings: IngestSettings) -> Iterator[tuple[IngestService, Robots,
                                                                                   list[Observation]]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = zenoh.open(zenoh.Config.from_json5(zenoh_config_json5("peer", listen=[endpoint])))
    client = zenoh.open(zenoh.Config.from_json5(zenoh_config_json5("client", connect=[endpoint])))
    journal = Journal(tmp_path / "journal.sqlite3")
    released: list[Observation] = []
    ingest = IngestService(server, KEYS, journal, released.extend, settings)
    robots = Robots(client)
    try:
        ingest.start()
        yield ingest, robots, released
    finally:
        ingest.stop()
        client.close()
        server.close()
        journal.close()


def test_scans_ahead_of_their_config_wait_for_it_and_are_acked(tmp_path: Path) -> None:
    # A long wait, so the test does not depend on how fast this machine is.
    with ingest_and_robots(tmp_path, IngestSettings(config_wait_s=60.0)) as (ingest, robots, released):
        for seq in range(3):
            robots.put("r1", "scan", scan("r1", seq))
        assert wait_until(lambda: ingest.waited_for_config == 3, 30, 0.02)
        assert robots.acks == {} and robots.rejects == []  # held: neither acked nor refused yet
        robots.put("r1", "config", encode(RobotConfig(robot_id="r1", preset="p3dx16")))
        assert wait_until(lambda: robots.acks.get("r1") == 2, 30, 0.02)
        assert robots.rejects == []
        assert [o.scan.seq for o in released] == [0, 1, 2]
        assert ingest.totals()["accepted"] == 3 and "refused" not in ingest.totals()


def test_a_scan_whose_config_never_comes_is_refused_unknown_robot_after_the_wait(tmp_path: Path) -> None:
    with ingest_and_robots(tmp_path, IngestSettings(config_wait_s=0.2)) as (ingest, robots, released):
        robots.put("r2", "scan", scan("r2", 0))
        assert wait_until(lambda: len(robots.rejects) == 1, 30, 0.02)
        reject = robots.rejects[0]
        assert reject.reason == RejectReason.UNKNOWN_ROBOT and reject.retry and not reject.settled
        assert ingest.waited_for_config == 1 and ingest.totals()["refused.unknown_robot"] == 1
        assert released == [] and robots.acks == {}
        # Its resend, after the config, is mapped like any scan.
        robots.put("r2", "config", encode(RobotConfig(robot_id="r2", preset="p3dx16")))
        robots.put("r2", "scan", scan("r2", 0))
        assert wait_until(lambda: robots.acks.get("r2") == 0, 30, 0.02)
        assert [o.scan.seq for o in released] == [0]
