"""deploy/: the zenoh configs load and say what they should, and the one-host topology runs with one command."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest
import zenoh

from tests.integration.procs import ROOT, free_port, run_sim, wait_until

pytestmark = pytest.mark.integration
DEPLOY = ROOT / "deploy"


@pytest.mark.parametrize("name", ["router", "service", "robot"])
def test_zenoh_configs_load_with_scouting_off_and_loopback_only(name: str) -> None:
    conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / f"{name}.json5"))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    mode = json.loads(conf.get_json("mode"))
    assert mode == ("router" if name == "router" else "client")
    for endpoint in json.loads(conf.get_json("listen/endpoints")) or []:
        assert endpoint.startswith("tcp/127.0.0.1:"), endpoint


def test_systemd_units_run_the_roles() -> None:
    units = {p.name: p.read_text() for p in (DEPLOY / "systemd").glob("*.service")}
    assert set(units) == {"sonarmap-router.service", "sonarmap-ingest.service", "sonarmap-mapper@.service",
                          "sonarmap-api@.service"}
    for name, text in units.items():
        role = name.removeprefix("sonarmap-").split("@")[0].split(".")[0]
        assert re.search(rf"ExecStart=\S+/sonarmap {role} ", text), name


def test_one_host_topology_in_one_command(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "services.commands.cli", "topology", "--router", endpoint, "--data-dir",
           str(tmp_path / "data"), "--mapper", "m1=*", "--apis", "2", "--http-port", "0"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    ready = threading.Event()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if "sonarmap topology: ready" in line:
                ready.set()

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    try:
        assert ready.wait(180), "".join(lines[-30:])
        urls = [line.split("listening on ")[1].split(maxsplit=1)[0] for line in lines if "listening on http" in line]
        key = next(line.rsplit(": ", 1)[1].strip() for line in lines if "admin API key (shown once)" in line)
        assert len(urls) == 2
        result = run_sim(endpoint, "--robots", "2", "--duration", "5", "--speedup", "5")
        assert result.returncode == 0 and " 0 unacked" in result.stdout, result.stdout + result.stderr

        def mapped(url: str) -> bool:
            req = urllib.request.Request(url + "/v1/maps", headers={"Authorization": f"Bearer {key}"})
            with urllib.request.urlopen(req, timeout=10) as resp:
                maps = json.loads(resp.read())["maps"]
            return bool(maps) and maps[0]["scans_integrated"] == 100

        assert all(wait_until(lambda u=u: mapped(u), 60) for u in urls)
    finally:
        proc.send_signal(2)
        proc.wait(60)
        reader.join(10)
        assert proc.stdout is not None
        proc.stdout.close()
    assert proc.returncode == 0
    time.sleep(0.5)
    for url in urls:
        with pytest.raises(OSError):
            urllib.request.urlopen(url + "/healthz", timeout=2)
