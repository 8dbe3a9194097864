"""``sonarmap topology``: the one-host deployment in one command (deploy/README.md).

Starts a zenoh router, the ingest, one mapper per ``--mapper NAME=MAPS`` and ``--apis`` api replicas as
child processes, each the same ``sonarmap <role>`` a service unit would run, wires them to the router on
loopback, prints where the api replicas listen, and stops them all (apis first, router last) on
SIGTERM or SIGINT. A child that exits on its own is reported and the rest keep running, so the
topology degrades the way a multi-host one does.
"""

from __future__ import annotations

import argparse
import logging
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from schemas.zenoh_conf import DEFAULT_SERVER_LISTEN
from services.runtime.logs import setup_logging

log = logging.getLogger("sonarmap.topology")


@dataclass
class Child:
    name: str
    argv: list[str]
    ready_marker: str
    proc: subprocess.Popen[str] | None = None
    lines: list[str] = field(default_factory=list)
    ready: threading.Event = field(default_factory=threading.Event)

    def start(self) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "services.commands.cli", *self.argv],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        threading.Thread(target=self._pump, name=f"out-{self.name}", daemon=True).start()

    def _pump(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for raw in self.proc.stdout:
            line = raw.rstrip()
            self.lines.append(line)
            del self.lines[:-200]
            print(f"[{self.name}] {line}", flush=True)
            if self.ready_marker in line:
                self.ready.set()

    def wait_ready(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self.ready.wait(0.1):
            if self.proc is None or self.proc.poll() is not None or time.monotonic() > deadline:
                return False
        return True

    def stop(self, timeout_s: float = 30.0) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)


def add_topology(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("topology", help="start router, ingest, mappers and api replicas on this host (one command)",
                       description="The one-host deployment in one command: a zenoh router, the ingest, one mapper "
                       "per --mapper and --apis api replicas as child processes wired on loopback; it checks that "
                       "its ports are free before starting anything and stops them all on SIGTERM or SIGINT "
                       "(deploy/README.md).")
    p.add_argument("--router", default=DEFAULT_SERVER_LISTEN, help=f"router endpoint (default {DEFAULT_SERVER_LISTEN})")
    p.add_argument("--data-dir", type=Path, default=Path("sonarmap-data"),
                   help="journal and mapper settings (default ./sonarmap-data)")
    p.add_argument("--mapper", action="append", metavar="NAME=MAPS",
                   help="a mapper and the maps it owns (comma-separated, '*' for all), repeatable "
                   "(default: one mapper m1 owning every map)")
    p.add_argument("--apis", type=int, default=2, help="api replicas (default 2)")
    p.add_argument("--http-port", type=int, default=8080,
                   help="port of the first api replica; the others take the next ports (0: free ports; default 8080)")
    p.add_argument("--mapper-arg", action="append", default=[], metavar="ARG",
                   help="extra argument for every mapper, repeatable (e.g. --mapper-arg=--model=uncertainty)")
    p.add_argument("--log-json", action="store_true", help="children log one JSON object per line")
    p.add_argument("--open-read", action="store_true", help="api replicas let requests without a key read")
    p.add_argument("--secure", type=Path, default=None, metavar="DIR",
                   help="the output of 'sonarmap secure-config': the router and every role use their bundles "
                   "(mapper NAME takes services/mapper-NAME, else services/mapper; api k: api<k>, else api)")
    p.set_defaults(func=cmd_topology)


def _secure(args: argparse.Namespace, *names: str) -> list[str]:
    """--zenoh-config of the first bundle of ``sonarmap secure-config`` that exists for these names."""
    for name in names:
        path = args.secure / "services" / name / "zenoh.json5"
        if path.exists():
            return ["--zenoh-config", str(path)]
    msg = f"no service bundle for {' or '.join(names)} under {args.secure}/services (sonarmap secure-config)"
    raise SystemExit(msg)


def children(args: argparse.Namespace) -> list[Child]:
    extra = ["--log-json"] if args.log_json else []
    open_read = ["--open-read"] if args.open_read else []
    if args.secure is not None:
        router = ["router", "--zenoh-config", str(args.secure / "router" / "router.json5"), *extra]
    else:
        router = ["router", "--listen", args.router, *extra]

    def connect(*names: str) -> list[str]:
        return _secure(args, *names) if args.secure is not None else ["--zenoh-connect", args.router]

    out = [
        Child("router", router, "sonarmap router: ready"),
        Child("ingest", ["ingest", *connect("ingest"), "--data-dir", str(args.data_dir), *extra],
              "sonarmap ingest: ready"),
    ]
    for spec in args.mapper or ["m1=*"]:
        name, _, maps = spec.partition("=")
        if not name or not maps:
            msg = f"--mapper wants NAME=MAPS, got {spec!r}"
            raise SystemExit(msg)
        out.append(Child(name, ["mapper", *connect(f"mapper-{name}", name, "mapper"), "--maps", maps, "--node-id",
                                name, "--data-dir", str(args.data_dir), *args.mapper_arg, *extra],
                         "sonarmap mapper: ready"))
    for k in range(args.apis):
        port = 0 if args.http_port == 0 else args.http_port + k
        argv = ["api", *connect(f"api{k + 1}", "api"), "--http-port", str(port), "--api-keys",
                str(args.data_dir / "api-keys.json"), *open_read, *extra]
        out.append(Child(f"api{k + 1}", argv, "listening on http"))
    return out


def _port_in_use(host: str, port: int) -> str | None:
    """Why (host, port) cannot be listened on now, or None. SO_REUSEADDR as the servers set it, so a port
    only in TIME_WAIT counts as free."""
    try:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((host, port))
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


def busy_ports(args: argparse.Namespace) -> list[str]:
    """The ports the topology would listen on that are taken: the router's tcp endpoint and the api replicas'
    HTTP ports (none with --http-port 0, or with --secure: the router's config names its own)."""
    wanted: list[tuple[str, str, int]] = []
    if args.secure is None:
        proto, _, address = args.router.partition("/")
        host, _, port = address.rpartition(":")
        if proto in {"tcp", "tls", "quic", "udp"} and port.isdigit():
            wanted.append(("router", host.strip("[]") or "0.0.0.0", int(port)))
    if args.http_port != 0:
        wanted += [(f"api{k + 1}", "127.0.0.1", args.http_port + k) for k in range(args.apis)]
    out = []
    for name, host, port in wanted:
        why = _port_in_use(host, port)
        if why is not None:
            out.append(f"{name}: {host}:{port} ({why})")
    return out


def cmd_topology(args: argparse.Namespace) -> int:
    from services.runtime.api_keys import ensure_store

    setup_logging(False)
    # Before anything starts: a taken port would otherwise surface as one child failing after the others ran.
    busy = busy_ports(args)
    if busy:
        print("sonarmap topology: ports already in use, nothing started: " + "; ".join(busy)
              + " (--router, --http-port; 0 picks free HTTP ports)", file=sys.stderr, flush=True)
        return 2
    # One key store for every api replica, created before they start (printed once).
    keys_path = args.data_dir / "api-keys.json"
    _, secret = ensure_store(keys_path)
    if secret is not None:
        print(f"sonarmap topology: created {keys_path} with an admin API key (shown once): {secret}", flush=True)
    procs = children(args)
    stop = threading.Event()

    def on_signal(_sig: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        for child in procs:
            child.start()
            if not child.wait_ready(180.0):
                log.error("%s did not start:\n%s", child.name, "\n".join(child.lines[-20:]))
                return 1
        viewers = [line.split("listening on ")[1].split(maxsplit=1)[0] + "/" for c in procs
                   for line in c.lines if c.name.startswith("api") and "listening on http" in line]
        print("sonarmap topology: ready (" + ", ".join(c.name for c in procs) + "); viewer at " + ", ".join(viewers),
              flush=True)
        reported: set[str] = set()
        while not stop.wait(0.5):
            for child in procs:
                if child.proc is not None and child.proc.poll() is not None and child.name not in reported:
                    reported.add(child.name)
                    log.warning("%s exited with status %s; the others keep running", child.name,
                                child.proc.returncode)
    finally:
        for child in reversed(procs):  # apis first, router last
            child.stop()
    return 0
