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
from typing import Any

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServeProcess:
    """``sonarmap serve`` in a subprocess; ``start`` waits for the API line, ``stop`` sends SIGINT."""

    def __init__(self, data_dir: Path, zenoh_port: int | None = None, extra: list[str] | None = None) -> None:
        self.data_dir = data_dir
        self.zenoh_port = zenoh_port or free_port()
        self.extra = extra or []
        self.proc: subprocess.Popen[str] | None = None
        self.base_url = ""
        self.lines: list[str] = []
        self.admin_key = read_admin_key(data_dir)

    @property
    def auth(self) -> dict[str, str]:
        """The Authorization header of the admin key (every scope), for raw requests."""
        return {"Authorization": f"Bearer {self.admin_key}"} if self.admin_key else {}

    @property
    def zenoh_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def start(self, timeout_s: float = 180.0) -> ServeProcess:
        cmd = [sys.executable, "-m", "services.cli", "serve", "--http-port", "0", "--zenoh-listen",
               self.zenoh_endpoint, "--data-dir", str(self.data_dir), "--status-every", "2", *self.extra]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        found = threading.Event()

        def reader() -> None:
            assert self.proc is not None and self.proc.stdout is not None
            for line in self.proc.stdout:
                self.lines.append(line.rstrip())
                if "admin API key (shown once): " in line:
                    self.admin_key = line.rsplit(": ", 1)[1].strip()
                    remember_admin_key(self.data_dir, self.admin_key)
                if "API listening on" in line:
                    self.base_url = line.split("API listening on ")[1].split()[0]
                    found.set()

        self._reader = threading.Thread(target=reader, daemon=True)
        self._reader.start()
        deadline = time.monotonic() + timeout_s
        while not found.wait(0.2):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.kill()
                raise RuntimeError("sonarmap serve did not start:\n" + "\n".join(self.lines[-40:]))
        return self

    def stop(self, timeout_s: float = 30.0) -> int:
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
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
        with urllib.request.urlopen(req, timeout=10) as resp:
            return json.loads(resp.read())

    def get_bytes(self, path: str, headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
        req = urllib.request.Request(self.base_url + path, headers={**self.auth, **(headers or {})})
        try:
            with urllib.request.urlopen(req, timeout=30) as resp:
                return resp.status, {k.lower(): v for k, v in resp.headers.items()}, resp.read()
        except urllib.error.HTTPError as err:
            return err.code, {k.lower(): v for k, v in err.headers.items()}, err.read()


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


def run_sim(endpoint: str, *args: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "services.cli", "sim", "--connect", endpoint, *args]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s, check=False)


class RoleProcess:
    """``sonarmap ingest|mapper|api|router`` in a subprocess; ``start`` waits for its ready line."""

    def __init__(self, role: str, args: list[str]) -> None:
        self.role = role
        self.args = args
        self.proc: subprocess.Popen[str] | None = None
        self.lines: list[str] = []
        self.base_url = ""
        self.admin_key: str | None = None

    def start(self, timeout_s: float = 180.0) -> RoleProcess:
        cmd = [sys.executable, "-m", "services.cli", self.role, *self.args]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        ready = threading.Event()

        def reader() -> None:
            assert self.proc is not None and self.proc.stdout is not None
            for line in self.proc.stdout:
                self.lines.append(line.rstrip())
                if "admin API key (shown once): " in line:
                    self.admin_key = line.rsplit(": ", 1)[1].strip()
                if "listening on http" in line:
                    self.base_url = line.split("listening on ")[1].split()[0]
                    ready.set()
                elif f"sonarmap {self.role}: ready" in line:
                    ready.set()

        self._reader = threading.Thread(target=reader, daemon=True)
        self._reader.start()
        deadline = time.monotonic() + timeout_s
        while not ready.wait(0.2):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.kill()
                raise RuntimeError(f"sonarmap {self.role} did not start:\n" + "\n".join(self.lines[-40:]))
        return self

    def stop(self, timeout_s: float = 30.0) -> int:
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._close()
        return self.proc.returncode

    def kill(self) -> None:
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

    def _auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.admin_key}"} if self.admin_key else {}

    def get_json(self, path: str) -> Any:
        with urllib.request.urlopen(urllib.request.Request(self.base_url + path, headers=self._auth()),
                                    timeout=30) as resp:
            return json.loads(resp.read())

    def get_bytes(self, path: str) -> tuple[int, dict[str, str], bytes]:
        try:
            with urllib.request.urlopen(urllib.request.Request(self.base_url + path, headers=self._auth()),
                                        timeout=30) as resp:
                return resp.status, {k.lower(): v for k, v in resp.headers.items()}, resp.read()
        except urllib.error.HTTPError as err:
            return err.code, {k.lower(): v for k, v in err.headers.items()}, err.read()


class Topology:
    """router + ingest + mappers + api replicas on loopback (the deploy/one-host layout, in a temp dir)."""

    def __init__(self, data_dir: Path, mappers: dict[str, str], apis: int = 2, mapper_args: list[str] | None = None):
        self.data_dir = data_dir
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.mapper_maps = mappers
        self.mapper_args = mapper_args or []
        self.router = RoleProcess("router", ["--listen", self.endpoint])
        self.ingest = RoleProcess("ingest", ["--zenoh-connect", self.endpoint, "--data-dir", str(data_dir)])
        self.mappers = {name: self._mapper(name) for name in mappers}
        self.apis = [RoleProcess("api", ["--zenoh-connect", self.endpoint, "--http-port", "0", "--api-keys",
                                         str(data_dir / "api-keys.json")]) for _ in range(apis)]

    def _mapper(self, name: str) -> RoleProcess:
        return RoleProcess("mapper", ["--zenoh-connect", self.endpoint, "--maps", self.mapper_maps[name],
                                      "--node-id", name, *self.mapper_args])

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
