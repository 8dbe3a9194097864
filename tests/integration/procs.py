"""Real processes for integration tests: a ``sonarmap serve`` subprocess on free loopback ports."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Self

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _SonarmapProcess:
    """A ``sonarmap`` command in a subprocess: output collected, ``start`` waits for a ready line,
    ``stop`` signals it, ``kill`` SIGKILLs it (crash tests), and HTTP helpers with the admin key."""

    name = "sonarmap"
    stop_signal = signal.SIGTERM

    def __init__(self) -> None:
        self.proc: subprocess.Popen[str] | None = None
        self.lines: list[str] = []
        self.base_url = ""
        self.admin_key: str | None = None

    def _argv(self) -> list[str]:
        raise NotImplementedError

    def _ready(self, line: str) -> bool:
        """Look at one output line; True once the process is ready."""
        if "admin API key (shown once): " in line:
            self.admin_key = line.rsplit(": ", 1)[1].strip()
            self._got_key(self.admin_key)
        if "listening on http" in line:
            self.base_url = line.split("listening on ")[1].split(maxsplit=1)[0]
            return True
        return False

    def _got_key(self, key: str) -> None:
        del key

    @property
    def auth(self) -> dict[str, str]:
        """The Authorization header of the admin key (every scope), for raw requests."""
        return {"Authorization": f"Bearer {self.admin_key}"} if self.admin_key else {}

    def start(self, timeout_s: float = 180.0) -> Self:
        cmd = [sys.executable, "-m", "services.commands.cli", *self._argv()]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        ready = threading.Event()

        def reader() -> None:
            assert self.proc is not None and self.proc.stdout is not None
            for line in self.proc.stdout:
                self.lines.append(line.rstrip())
                if self._ready(line):
                    ready.set()

        self._reader = threading.Thread(target=reader, daemon=True)
        self._reader.start()
        deadline = time.monotonic() + timeout_s
        while not ready.wait(0.2):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.kill()
                raise RuntimeError(f"{self.name} did not start:\n" + "\n".join(self.lines[-40:]))
        return self

    def stop(self, timeout_s: float = 30.0) -> int:
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(self.stop_signal)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._close()
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL: no shutdown code runs (crash tests)."""
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(10)
            self._close()

    def _close(self) -> None:
        assert self.proc is not None
        self._reader.join(timeout=5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()

    def get_json(self, path: str) -> Any:
        req = urllib.request.Request(self.base_url + path, headers=self.auth)
        with urllib.request.urlopen(req, timeout=30) as resp:
            return json.loads(resp.read())

    def get_bytes(self, path: str, headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
        req = urllib.request.Request(self.base_url + path, headers={**self.auth, **(headers or {})})
        try:
            with urllib.request.urlopen(req, timeout=30) as resp:
                return resp.status, {k.lower(): v for k, v in resp.headers.items()}, resp.read()
        except urllib.error.HTTPError as err:
            return err.code, {k.lower(): v for k, v in err.headers.items()}, err.read()


class ServeProcess(_SonarmapProcess):
    """``sonarmap serve`` on free loopback ports; ``stop`` sends SIGINT."""

    name = "sonarmap serve"
    stop_signal = signal.SIGINT

    def __init__(self, data_dir: Path, zenoh_port: int | None = None, extra: list[str] | None = None) -> None:
        super().__init__()
        self.data_dir = data_dir
        self.zenoh_port = zenoh_port or free_port()
        self.extra = extra or []
        self.admin_key = read_admin_key(data_dir)

    @property
    def zenoh_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def _argv(self) -> list[str]:
        return ["serve", "--http-port", "0", "--zenoh-listen", self.zenoh_endpoint, "--data-dir", str(self.data_dir),
                "--status-every", "2", *self.extra]

    def _got_key(self, key: str) -> None:
        remember_admin_key(self.data_dir, key)


def remember_admin_key(data_dir: Path, key: str) -> None:
    """Tests keep the admin secret next to the store (a server prints it only when it creates the store)."""
    (data_dir / "admin-key.txt").write_text(key)


def read_admin_key(data_dir: Path) -> str | None:
    path = data_dir / "admin-key.txt"
    return path.read_text().strip() if path.exists() else None


@contextlib.contextmanager
def serving(data_dir: Path, **kw: Any) -> Iterator[ServeProcess]:
    server = ServeProcess(data_dir, **kw).start()
    try:
        yield server
    finally:
        server.stop()


def wait_until(predicate: Any, timeout_s: float, interval_s: float = 0.2) -> bool:
    """Poll predicate until true or timeout (bounded; tests assert the result)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())


def run_sim(endpoint: str, *args: str, timeout_s: float = 300.0, own_prefix: bool = False
            ) -> subprocess.CompletedProcess[str]:
    """``sonarmap sim``: robots sim1, sim2, ... unless ``args`` name a --robot-prefix, or ``own_prefix`` leaves the
    command its default (a random prefix per run)."""
    prefix = [] if own_prefix or "--robot-prefix" in args else ["--robot-prefix", "sim"]
    cmd = [sys.executable, "-m", "services.commands.cli", "sim", "--connect", endpoint, *prefix, *args]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s, check=False)


class RoleProcess(_SonarmapProcess):
    """``sonarmap ingest|mapper|api|router`` in a subprocess; ``start`` waits for its ready line."""

    def __init__(self, role: str, args: list[str]) -> None:
        super().__init__()
        self.role = role
        self.args = args
        self.name = f"sonarmap {role}"

    def _argv(self) -> list[str]:
        return [self.role, *self.args]

    def _ready(self, line: str) -> bool:
        return super()._ready(line) or f"sonarmap {self.role}: ready" in line


class Topology:
    """router + ingest + mappers + api replicas on loopback (the deploy/one-host layout, in a temp dir)."""

    def __init__(self, data_dir: Path, mappers: dict[str, str], apis: int = 2, mapper_args: list[str] | None = None,
                 ingest_args: list[str] | None = None, *, compact: bool = False):
        self.data_dir = data_dir
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.mapper_maps = mappers
        self.mapper_args = mapper_args or []
        self.router = RoleProcess("router", ["--listen", self.endpoint])
        # Tests compare with `sonarmap serve` on a copy of the journal, which compaction would cut short.
        self.ingest_args = ["--zenoh-connect", self.endpoint, "--data-dir", str(data_dir), *(ingest_args or []),
                            *([] if compact else ["--no-compact"])]
        self.ingest = RoleProcess("ingest", self.ingest_args)
        self.mappers = {name: self._mapper(name) for name in mappers}
        self.apis = [RoleProcess("api", ["--zenoh-connect", self.endpoint, "--http-port", "0", "--api-keys",
                                         str(data_dir / "api-keys.json")]) for _ in range(apis)]

    def _mapper(self, name: str) -> RoleProcess:
        return RoleProcess("mapper", ["--zenoh-connect", self.endpoint, "--maps", self.mapper_maps[name],
                                      "--node-id", name, "--data-dir", str(self.data_dir), *self.mapper_args])

    def restart_ingest(self, *, hard: bool) -> None:
        if hard:
            self.ingest.kill()
        else:
            self.ingest.stop()
        self.ingest = RoleProcess("ingest", self.ingest_args).start()

    def restart_mapper(self, name: str, *, hard: bool) -> None:
        old = self.mappers[name]
        if hard:
            old.kill()
        else:
            old.stop()
        self.mappers[name] = self._mapper(name).start()

    def __enter__(self) -> Topology:
        from services.api.auth import ensure_store

        _, secret = ensure_store(self.data_dir / "api-keys.json")
        if secret is not None:
            remember_admin_key(self.data_dir, secret)
        else:
            secret = read_admin_key(self.data_dir)
        self.router.start()
        self.ingest.start()
        for m in self.mappers.values():
            m.start()
        for a in self.apis:
            a.start()
            a.admin_key = secret
        return self

    def __exit__(self, *exc: object) -> None:
        for p in [*self.apis, *self.mappers.values(), self.ingest, self.router]:
            p.stop()
