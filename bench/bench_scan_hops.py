"""The path of one scan from the robot's bytes to ``GET /grid``, counted in module hops (issue 17).

In one process, with the real parts: an ``IngestService`` on a real zenoh session (peer, loopback,
scouting off; its acks go out on it), a ``MapperService`` as its sink, and the FastAPI app over the
embedded backend, asked through httpx's in-process ASGI transport. A robot's config and 20 scans are
sent first (untraced: maps and caches exist, numba has compiled); then one more scan goes through the
ingest's batch step (decode, validate, journal, ack, release) and the mapper, and ``GET
/v1/maps/{id}/grid?format=npy`` reads it, all under a profiler that sees every Python call of the
project (``services/``, ``schemas/``, ``clients/``) on every Python thread.

A hop is a call from a function of one project module into a function of another (third-party frames
in between are skipped: the caller is the nearest project frame). Printed: hops, project calls, the
modules visited, and the busiest module pairs. Run it on an older checkout too (``--repo DIR``, a git
worktree of another commit: the script finds the classes at their old homes) to compare layouts.

    .venv/bin/python bench/bench_scan_hops.py [--repo DIR] [--pairs 12]
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import socket
import sys
import tempfile
import threading
from collections import Counter
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parents[1]


def _first(*paths: str) -> Any:
    """The first ``module:attr`` that imports (the same class at its home in this or an older layout)."""
    for path in paths:
        module, _, attr = path.partition(":")
        try:
            return getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError):
            continue
    msg = f"none of {paths} found"
    raise ImportError(msg)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run(repo: Path, n_pairs: int) -> None:
    sys.path.insert(0, str(repo))
    import zenoh

    from tests.asgi import open_client

    sim_robot = _first("clients.sim.robot:SimRobot")
    ingest_cls = _first("services.ingest.service:IngestService")
    queued = _first("services.ingest.fair_queue:Queued")
    journal_cls = _first("services.ingest.journal:Journal")
    mapper_cls = _first("services.mapper.service:MapperService")
    backend_cls = _first("services.embedded.backend:EmbeddedBackend", "services.embedded:EmbeddedBackend")
    create_app = _first("services.api.app:create_app")
    api_settings = _first("services.api.app:ApiSettings")
    auth_settings = _first("services.api.auth:AuthSettings")
    key_store = _first("services.runtime.api_keys:KeyStore", "services.api_keys:KeyStore", "services.api.keys:KeyStore")
    key_space = _first("schemas.keys:KeySpace")
    encode = _first("schemas.codec:encode")

    roots = tuple(str(repo / p) + os.sep for p in ("services", "schemas", "clients"))

    def module_of(filename: str) -> str | None:
        if not filename.startswith(roots):
            return None
        return str(Path(filename).relative_to(repo).with_suffix("")).replace(os.sep, ".")

    hops: Counter[tuple[str, str]] = Counter()
    calls = 0
    visited: set[str] = set()
    lock = threading.Lock()

    def profile(frame: Any, event: str, _arg: Any) -> None:
        nonlocal calls
        if event != "call":
            return
        callee = module_of(frame.f_code.co_filename)
        if callee is None:
            return
        caller = None
        up = frame.f_back
        for _ in range(200):
            if up is None:
                break
            caller = module_of(up.f_code.co_filename)
            if caller is not None:
                break
            up = up.f_back
        with lock:
            calls += 1
            visited.add(callee)
            if caller is not None and caller != callee:
                hops[(caller, callee)] += 1

    port = _free_port()
    conf = zenoh.Config.from_json5(json.dumps({
        "mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }))  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        session = zenoh.open(conf)
        journal = journal_cls(Path(tmp) / "journal.sqlite3")
        mapper = mapper_cls()
        ingest = ingest_cls(session, key_space(), journal, mapper.apply)
        backend = backend_cls(mapper, ingest)
        app = create_app(api_settings(auth=auth_settings(key_store(), open_read=True)), backend)
        robot = sim_robot("hops-1", "office", sensors="p3dx16", map_id="hops", seed=3)
        try:

            def send(kind: str, message: Any) -> None:
                payload = encode(message)
                ingest._process([queued(robot.robot_id, kind, payload, len(payload))])

            send("config", robot.config())
            for _ in range(20):
                send("scan", robot.next_scan())
            scan = robot.next_scan()
            with open_client(app) as client:
                assert client.get("/v1/maps/hops/grid?format=npy").status_code == 200  # warm the route
            # Threads started from here on are profiled too: the client's event loop and its worker threads.
            threading.setprofile(profile)
            sys.setprofile(profile)
            try:
                send("scan", scan)
                with open_client(app) as client:
                    response = client.get("/v1/maps/hops/grid?format=npy")
            finally:
                sys.setprofile(None)
                threading.setprofile(None)  # type: ignore[arg-type]
            assert response.status_code == 200, response.text
            assert mapper.get_map("hops").summary().scans_integrated == 21
        finally:
            journal.close()
            session.close()

    print(f"{repo}: one scan, robot bytes to GET /grid: {sum(hops.values())} module hops, {calls} project calls, "
          f"{len(visited)} modules")  # fmt: skip
    print("  modules: " + ", ".join(sorted(visited)))
    for (a, b), n in hops.most_common(n_pairs):
        print(f"  {n:5d}  {a} -> {b}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repo", type=Path, default=HERE, help="the checkout to trace (default: this one)")
    ap.add_argument("--pairs", type=int, default=12, help="module pairs to list (default 12)")
    args = ap.parse_args()
    run(args.repo.resolve(), args.pairs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
