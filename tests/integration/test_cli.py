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
    return subprocess.run([sys.executable, "-m", "services.commands.cli", *args], cwd=ROOT, capture_output=True, text=True,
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


def test_every_command_has_a_description_and_every_default_is_shown() -> None:
    """Each subcommand's --help says what it does, and every option with a default names it."""
    import argparse

    from services.commands.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    missing = []
    for name, parser in sub.choices.items():
        if not parser.description:
            missing.append(f"{name}: no description")
        for action in parser._actions:
            if not action.option_strings or action.help == argparse.SUPPRESS:
                continue
            if action.default not in (None, False, [], argparse.SUPPRESS) and "default" not in (action.help or ""):
                missing.append(f"{name} {action.option_strings[0]}: default {action.default!r} not in its help")
    assert not missing, missing
    for name in ("status", "topology"):
        text = sonarmap(name, "--help").stdout
        assert sub.choices[name].description.split()[0] in text


def test_sim_refuses_what_it_cannot_do() -> None:
    secure = sonarmap("sim", "--secure", "/nonexistent")
    assert secure.returncode != 0 and "--secure needs --robot-prefix" in secure.stderr
    nav = sonarmap("sim", "--navigate-to", "1,2", "--dead-reckoning")
    assert nav.returncode != 0 and "--navigate-to drives localised robots" in nav.stderr
    both = sonarmap("sim", "--localised", "--dead-reckoning")
    assert both.returncode == 2 and "not allowed with argument" in both.stderr


def test_topology_checks_its_ports_before_starting_anything(tmp_path: Path) -> None:
    import socket

    from tests.integration.procs import free_port

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        out = sonarmap("topology", "--router", f"tcp/127.0.0.1:{free_port()}", "--apis", "2", "--http-port",
                       str(port - 1), "--data-dir", str(tmp_path / "data"))
        router = sonarmap("topology", "--router", f"tcp/127.0.0.1:{port}", "--http-port", "0", "--data-dir",
                          str(tmp_path / "data"))
    assert out.returncode == 2 and f"api2: 127.0.0.1:{port}" in out.stderr and "nothing started" in out.stderr
    assert router.returncode == 2 and f"router: 127.0.0.1:{port}" in router.stderr
    # Nothing ran: no child's output, not even the key store the api replicas would share.
    assert "[router]" not in out.stdout + router.stdout and not (tmp_path / "data").exists()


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
