"""The ``sonarmap`` console script as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.integration.procs import ROOT

pytestmark = pytest.mark.integration


def sonarmap(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=120, check=False)


def test_help_documents_every_command() -> None:
    out = sonarmap("--help")
    assert out.returncode == 0
    for command in ("serve", "sim", "schema", "groundtruth"):
        assert command in out.stdout
        sub = sonarmap(command, "--help")
        assert sub.returncode == 0 and "usage: sonarmap " + command in sub.stdout
    serve_help = sonarmap("serve", "--help").stdout
    for flag in ("--http-port", "--zenoh-listen", "--data-dir", "--simulate", "--world"):
        assert flag in serve_help


def test_schema_prints_json_schemas() -> None:
    out = sonarmap("schema")
    assert out.returncode == 0
    schemas = json.loads(out.stdout)
    assert set(schemas) == {"config", "scan", "ack", "reject"}
    assert "ranges_m" in schemas["scan"]["properties"]
    one = json.loads(sonarmap("schema", "ack").stdout)
    assert one["properties"]["acked_seq"]["minimum"] == -1


def test_groundtruth_export(tmp_path: Path) -> None:
    out = sonarmap("groundtruth", "--world", "min1997_g1", "--resolution", "0.25", "--out", str(tmp_path / "g1"))
    assert out.returncode == 0, out.stderr
    grid = np.load(tmp_path / "g1.npy")
    assert int((grid == 1).sum()) == 178 and int((grid == 0).sum()) == 983
    assert (tmp_path / "g1.pgm").read_bytes().startswith(b"P5")


def test_serve_stops_cleanly_on_sigterm(tmp_path: Path) -> None:
    import signal

    from tests.integration.procs import ServeProcess

    server = ServeProcess(tmp_path / "data").start()
    assert server.proc is not None
    server.proc.send_signal(signal.SIGTERM)
    server.proc.wait(30)
    server.stop()
    assert any("sonarmap: stopped" in line for line in server.lines), server.lines[-10:]
    assert (tmp_path / "data" / "journal.sqlite3").exists()
