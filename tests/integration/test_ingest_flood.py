"""A flooding robot against the real ingest (IngestService, SQLite journal, zenoh on loopback): its
excess is answered ``overloaded`` with retry and counted, the queue stays bounded in bytes, another
robot's scans are still acked, and the log has one line per (robot, reason) plus summaries."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import pytest
import zenoh

from schemas.codec import decode, encode
from schemas.keys import KeySpace
from schemas.wire import Ack, Pose2D, Reject, RejectReason, RobotConfig, Scan
from schemas.zenoh_conf import zenoh_config_json5
from services.ingest.journal import Journal
from services.ingest.service import IngestService, IngestSettings
from services.runtime.observation import Observation
from tests.integration.procs import free_port, wait_until

pytestmark = pytest.mark.integration
KEYS = KeySpace()


def scan(robot: str, seq: int, *, padding: int = 0) -> bytes:
    body = encode(Scan(robot_id=robot, epoch=1, seq=seq, stamp_ns=1_000 + seq, odom=Pose2D(x_m=1.0, y_m=1.0,
                       yaw_rad=0.0), ranges_m=[1.5] * 16))  # fmt: skip
    return body[:-1] + b', "padding": "' + b"x" * padding + b'"}' if padding else body


def test_flood_is_refused_overloaded_and_counted_while_others_are_acked(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = zenoh.open(zenoh.Config.from_json5(zenoh_config_json5("peer", listen=[endpoint])))
    robots = zenoh.open(zenoh.Config.from_json5(zenoh_config_json5("client", connect=[endpoint])))
    journal = Journal(tmp_path / "journal.sqlite3")
    released: list[Observation] = []
    settings = IngestSettings(queue_capacity_bytes=1_000_000, robot_floor_bytes=50_000, batch_max_bytes=200_000)
    ingest = IngestService(server, KEYS, journal, released.extend, settings)
    rejects: list[Reject] = []
    acks: dict[str, int] = {}
    got = threading.Condition()

    def on_reject(sample: zenoh.Sample) -> None:
        with got:
            rejects.append(decode(sample.payload.to_bytes(), Reject))

    def on_ack(sample: zenoh.Sample) -> None:
        ack = decode(sample.payload.to_bytes(), Ack)
        with got:
            acks[ack.robot_id] = max(acks.get(ack.robot_id, -1), ack.acked_seq)

    subs = [robots.declare_subscriber(KEYS.all_robots("reject"), on_reject),
            robots.declare_subscriber(KEYS.all_robots("ack"), on_ack)]
    try:
        with caplog.at_level(logging.INFO, logger="sonarmap.ingest"):
            ingest.start()
            pub = robots.declare_publisher(KEYS.robot("flood", "scan"),
                                           congestion_control=zenoh.CongestionControl.BLOCK)
            assert wait_until(lambda: pub.matching_status.matching, 10, 0.05)
            for robot in ("flood", "honest"):
                robots.put(KEYS.robot(robot, "config"), encode(RobotConfig(robot_id=robot, preset="p3dx16")))
            assert wait_until(lambda: ingest.totals().get("configs", 0) == 2, 10, 0.05)
            with ingest.batch_lock:  # the worker stalls at its next batch: the queue must hold the flood
                for seq in range(100):  # 5.5 MB of invalid 55 KB scans into a 1 MB queue
                    pub.put(scan("flood", seq, padding=55_000))
                # Its share (half the queue, alone) is full: the rest of the flood finds no room.
                assert wait_until(lambda: ingest.totals()["queued_bytes"] >= 400_000, 10, 0.05)
                assert ingest.totals()["queued_bytes"] <= settings.queue_capacity_bytes // 2
                for seq in range(5):
                    robots.put(KEYS.robot("honest", "scan"), scan("honest", seq))
                assert wait_until(lambda: ingest.totals()["queued_bytes"] > 0, 10, 0.05)
            assert wait_until(lambda: acks.get("honest") == 4, 20, 0.05)  # every honest scan acked
            for bad_id in ("-starts-with-a-dash", "x" * 65):  # ids outside the pattern: counted, logged
                robots.put(f"{KEYS.root}/robots/{bad_id}/scan", scan("honest", 99))
            assert wait_until(lambda: ingest.totals()["dropped_invalid_id"] == 2, 10, 0.05)
            overloaded = [r for r in rejects if r.reason == RejectReason.OVERLOADED]
            assert overloaded and all(r.retry and r.robot_id == "flood" and r.seq is None for r in overloaded)
            assert wait_until(lambda: ingest.robot_state("flood") is not None
                              and ingest.robot_state("flood").counts.overloaded > 0, 10, 0.05)

            def answered() -> int:
                state = ingest.robot_state("flood")
                return sum(state.counts.refused.values()) + state.counts.overloaded if state is not None else 0

            assert wait_until(lambda: answered() == 100, 20, 0.05)  # every message answered, none lost
            state = ingest.robot_state("flood")
            assert state is not None
            taken = state.counts.refused.get("invalid_field", 0)
            assert set(state.counts.refused) == {"invalid_field"}  # overloaded is not a refusal for good
            assert ingest.totals()["overloaded"] == state.counts.overloaded
            assert 0 < taken < 100 and len(overloaded) <= state.counts.overloaded
            ingest.stop()
            # Undeclaring the subscriber closed the receiver's channel: no receiver thread is left.
            assert not [t.name for t in threading.enumerate() if t.name.startswith("ingest-receive")]
        lines = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
        # The first of each (robot, reason) at once, then the sums: not a line per refused message.
        assert len(lines) <= 6, lines
        assert any("flood overloaded x" in line for line in lines)
        assert sum("(invalid id) invalid_robot_id" in line or "from (invalid id)" in line for line in lines) == 2
    finally:
        for sub in subs:
            sub.undeclare()
        ingest.stop()
        journal.close()
        robots.close()
        server.close()
