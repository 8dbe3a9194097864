"""The real ingest (IngestService, SQLite journal, zenoh on loopback) takes a robot's configs and scans in the
order they were sent: a scan sent right after a new sensor layout is checked against that layout. And the
server's own acks, which match its subscription's wildcard, never come back to it as input."""

from __future__ import annotations

from pathlib import Path

import pytest
import zenoh

from schemas.codec import encode
from schemas.keys import KeySpace
from schemas.wire import Pose2D, RobotConfig, Scan
from schemas.zenoh_conf import zenoh_config_json5
from services.ingest.journal import Journal
from services.ingest.service import IngestService
from services.runtime.observation import Observation
from tests.integration.procs import free_port, wait_until

pytestmark = pytest.mark.integration
KEYS = KeySpace()
LAYOUTS = (("p3dx16", 16), ("ring24", 24))
ROUNDS, SCANS_PER_ROUND = 20, 5


def test_configs_and_scans_are_taken_in_the_order_sent(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = zenoh.open(zenoh.Config.from_json5(zenoh_config_json5("peer", listen=[endpoint])))
    robot = zenoh.open(zenoh.Config.from_json5(zenoh_config_json5("client", connect=[endpoint])))
    journal = Journal(tmp_path / "journal.sqlite3")
    released: list[Observation] = []
    ingest = IngestService(server, KEYS, journal, released.extend)
    try:
        ingest.start()
        block = zenoh.CongestionControl.BLOCK
        configs = robot.declare_publisher(KEYS.robot("r1", "config"), congestion_control=block)
        scans = robot.declare_publisher(KEYS.robot("r1", "scan"), congestion_control=block)
        assert wait_until(lambda: configs.matching_status.matching and scans.matching_status.matching, 10, 0.05)
        seq = 0
        for k in range(ROUNDS):
            # A new layout, then at once scans of that layout (ranges of the other one would be refused for good).
            preset, n = LAYOUTS[k % 2]
            configs.put(encode(RobotConfig(robot_id="r1", preset=preset)))  # type: ignore[arg-type]
            for _ in range(SCANS_PER_ROUND):
                scans.put(encode(Scan(robot_id="r1", epoch=1, seq=seq, stamp_ns=1_000 + seq,
                                      odom=Pose2D(x_m=0.01 * seq, y_m=0.0, yaw_rad=0.0), ranges_m=[1.5] * n)))
                seq += 1
        assert wait_until(lambda: ingest.totals().get("accepted", 0) + ingest.totals().get("refused", 0) >= seq,
                          30, 0.05)
        state = ingest.robot_state("r1")
        assert state is not None
        assert state.counts.refused == {}, state.counts.refused
        assert state.counts.accepted == seq
        assert state.acked_seq == seq - 1
        assert ingest.totals()["configs"] == ROUNDS
        # Every scan was released with the layout it was sent under.
        assert [len(o.config.sensors) for o in released] == [LAYOUTS[(s // SCANS_PER_ROUND) % 2][1]
                                                            for s in range(seq)]
        # The acks the ingest published match robots/*/* but are its own: none came back as a refusal.
        assert ingest.totals().get("refused", 0) == 0
    finally:
        ingest.stop()
        journal.close()
        robot.close()
        server.close()
