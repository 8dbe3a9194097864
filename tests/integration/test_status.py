"""``sonarmap status``: a summary of a running server from its HTTP API."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.integration.procs import ROOT, free_port, run_sim, serving, wait_until

pytestmark = pytest.mark.integration


def test_status_prints_health_maps_and_robots(tmp_path: Path) -> None:
    with serving(tmp_path / "data") as srv:
        result = run_sim(srv.zenoh_endpoint, "--robots", "2", "--duration", "5", "--speedup", "5")
        assert result.returncode == 0, result.stderr[-2000:]
        assert wait_until(lambda: srv.get_json("/healthz")["mapper_lag"] == 0, 60)
        out = subprocess.run([sys.executable, "-m", "services.cli", "status", "--once", "--url", srv.base_url,
                              "--api-key", str(srv.admin_key)],
                             cwd=ROOT, capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "lag 0" in text and "default" in text
    rows = {line.split()[0]: line.split() for line in text.splitlines() if line.startswith("sim")}
    assert set(rows) == {"sim1", "sim2"} and all(r[2] == "50" for r in rows.values())
    down = subprocess.run([sys.executable, "-m", "services.cli", "status", "--once", "--url",
                           f"http://127.0.0.1:{free_port()}"], cwd=ROOT, capture_output=True, text=True, timeout=60,
                          check=False)
    assert down.returncode == 1 and "unreachable" in down.stderr
