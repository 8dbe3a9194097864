"""A damaged data dir is never served as a map: real ``sonarmap serve`` processes on a temp data dir."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from clients.robot import RobotClient
from schemas.wire import Pose2D, RobotConfig
from schemas.zenoh_conf import zenoh_config_json5
from tests.integration.procs import ROOT, serving

pytestmark = pytest.mark.integration


def serve_exit(data: Path) -> subprocess.CompletedProcess[str]:
    """``sonarmap serve`` expected to refuse at start: its exit code and output."""
    cmd = [sys.executable, "-m", "services.commands.cli", "serve", "--http-port", "0", "--zenoh-listen", "tcp/127.0.0.1:0",
           "--data-dir", str(data)]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60, check=False)


def send_scans(data: Path, epoch: int, count: int) -> None:
    with serving(data) as server:
        conf = zenoh.Config.from_json5(zenoh_config_json5("client", connect=[server.zenoh_endpoint]))
        with zenoh.open(conf) as session:
            robot = RobotClient(session, RobotConfig(robot_id="r1", preset="p3dx16"), epoch=epoch, resend_after_s=0.5)
            for k in range(count):
                robot.send(Pose2D(x_m=1.0 + 0.02 * k, y_m=1.0, yaw_rad=0.0), [1.5] * 16, stamp_ns=1_000 + k)
            assert robot.flush(60)
            robot.close()


def test_older_journal_backup_or_truncated_journal_refuses_to_start_with_what_to_do(tmp_path: Path) -> None:
    data = tmp_path / "data"
    journal = data / "journal.sqlite3"
    send_scans(data, 1, 30)  # a clean stop snapshots (and compacts) at the journal's end
    backup = journal.read_bytes()
    send_scans(data, 2, 30)
    assert data.stat().st_mode & 0o777 == 0o700 and journal.stat().st_mode & 0o777 == 0o600
    journal.write_bytes(backup)  # the operator restores yesterday's journal: 30 acked scans older
    refused = serve_exit(data)
    assert refused.returncode == 2, refused.stdout + refused.stderr
    assert "refusing to start" in refused.stderr and "ends before the snapshot" in refused.stderr
    assert "Put back the journal" in refused.stderr and "Traceback" not in refused.stderr
    raw = journal.read_bytes()
    journal.write_bytes(raw[: len(raw) // 2])
    (data / "journal.sqlite3-wal").unlink(missing_ok=True)
    refused = serve_exit(data)
    assert refused.returncode == 2 and "is unreadable" in refused.stderr, refused.stderr
    assert "Traceback" not in refused.stderr and "sqlite3.DatabaseError" not in refused.stderr
