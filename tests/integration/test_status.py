"""``sonarmap status`` against a running server, and the robot ids ``sonarmap sim`` picks by default."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.integration.procs import ROOT, free_port, run_sim, serving, wait_until

pytestmark = pytest.mark.integration


def status(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.commands.cli", "status", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=60, check=False)


def test_status_prints_health_maps_and_robots_and_sims_never_share_ids(tmp_path: Path) -> None:
    with serving(tmp_path / "data") as srv:
        # The startup line names the viewer's address.
        assert any(f"viewer at {srv.base_url}/" in line for line in srv.lines), srv.lines[-10:]
        # Two runs with the default prefix: robot ids of their own, never the other run's.
        runs = [run_sim(srv.zenoh_endpoint, "--robots", "2", "--duration", "5", "--speedup", "5", own_prefix=True)
                for _ in range(2)]
        assert all(r.returncode == 0 for r in runs), runs[0].stderr[-2000:]
        prefixes = [re.search(r"robots (sim-[0-9a-f]{6}-)1\.\.", r.stdout) for r in runs]
        assert all(prefixes), runs[0].stdout
        ids = {f"{m.group(1)}{k}" for m in prefixes if m for k in (1, 2)}
        assert len(ids) == 4
        assert wait_until(lambda: {r["robot_id"] for r in srv.get_json("/v1/robots")["robots"]} == ids, 60)
        # One robot still driving while status measures scans/s.
        live = subprocess.Popen([sys.executable, "-m", "services.commands.cli", "sim", "--connect", srv.zenoh_endpoint,
                                 "--robots", "1", "--robot-prefix", "live", "--duration", "600"],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            assert wait_until(lambda: any(r["robot_id"] == "live1" and r["counts"]["accepted"] > 0
                                          for r in srv.get_json("/v1/robots")["robots"]), 60)
            # host:port, as the help shows it (no scheme).
            out = status("--once", "--every", "1", "--url", srv.base_url.removeprefix("http://"),
                         "--api-key", str(srv.admin_key))
        finally:
            live.send_signal(signal.SIGINT)
            live.communicate(timeout=60)
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "default" in text and "sonarmap at http://127.0.0.1:" in text
    rows = {line.split()[0]: line.split() for line in text.splitlines() if line.startswith(("sim-", "live"))}
    assert set(rows) == ids | {"live1"}
    assert all(rows[r][2] == "50" and float(rows[r][3]) == 0.0 for r in ids), rows
    assert float(rows["live1"][3]) > 0.0, rows
    down = status("--once", "--url", f"http://127.0.0.1:{free_port()}")
    assert down.returncode == 1 and "unreachable" in down.stderr
