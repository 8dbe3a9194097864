"""Start time and resident memory of the ``sonarmap ingest`` and ``sonarmap api`` roles (issue 17).

For each checkout given (this one, and optionally ``--base DIR``: a checkout of an older commit, e.g.
``git worktree add --detach /tmp/base <commit>``), ``--runs`` times: a zenoh router on a free loopback
port, then each role connected to it with a fresh data directory; the time from spawning the process to
its ready line ("sonarmap ingest: ready", "sonarmap api: listening"), its VmRSS 0.5 s later, and whether
numba's shared library is mapped into it. Medians are printed, with the ratio to the base when given.
Every process is stopped before the next starts; the data directories are temporary.

    .venv/bin/python bench/bench_startup.py [--runs 5] [--base DIR]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
READY = {"ingest": "sonarmap ingest: ready", "api": "sonarmap api: listening"}
READY_TIMEOUT_S = 120.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    msg = f"process {pid} has no VmRSS (it exited)"
    raise RuntimeError(msg)


def _numba_mapped(pid: int) -> bool:
    with open(f"/proc/{pid}/maps") as f:
        return "numba" in f.read()


def _wait_line(proc: subprocess.Popen[str], needle: str) -> None:
    deadline = time.monotonic() + READY_TIMEOUT_S
    assert proc.stdout is not None
    for _ in range(10_000):
        line = proc.stdout.readline()
        if needle in line:
            return
        if not line or time.monotonic() > deadline:
            msg = f"no {needle!r} from {proc.args} (exit {proc.poll()})"
            raise RuntimeError(msg)
    msg = f"no {needle!r} in 10,000 lines"
    raise RuntimeError(msg)


def _stop(proc: subprocess.Popen[str]) -> None:
    proc.terminate()
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(30)


def measure(repo: Path, runs: int) -> dict[str, list[tuple[float, float, bool]]]:
    env = dict(os.environ, PYTHONPATH=str(repo), PYTHONDONTWRITEBYTECODE="1")
    cmd = [sys.executable, "-m", "services.commands.cli"]
    out: dict[str, list[tuple[float, float, bool]]] = {role: [] for role in READY}
    for _ in range(runs):
        with tempfile.TemporaryDirectory() as tmp:
            port = _free_port()
            router = subprocess.Popen([*cmd, "router", "--listen", f"tcp/127.0.0.1:{port}"], cwd=repo, env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)  # fmt: skip
            try:
                _wait_line(router, "sonarmap router: ready")
                for role, ready_line in READY.items():
                    extra = ["--data-dir", f"{tmp}/{role}"] + (["--http-port", "0"] if role == "api" else [])
                    t0 = time.monotonic()
                    proc = subprocess.Popen([*cmd, role, "--zenoh-connect", f"tcp/127.0.0.1:{port}", *extra],
                                            cwd=repo, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                            text=True)  # fmt: skip
                    try:
                        _wait_line(proc, ready_line)
                        ready_s = time.monotonic() - t0
                        time.sleep(0.5)
                        out[role].append((ready_s, _rss_mib(proc.pid), _numba_mapped(proc.pid)))
                    finally:
                        _stop(proc)
            finally:
                _stop(router)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5, help="starts of each role per checkout (default 5)")
    ap.add_argument("--base", type=Path, default=None, help="a checkout of an older commit to compare with")
    args = ap.parse_args()
    results = {"this": measure(HERE, args.runs)}
    if args.base is not None:
        results["base"] = measure(args.base.resolve(), args.runs)
    for role in READY:
        for name, res in results.items():
            rows = res[role]
            start, rss = statistics.median(r[0] for r in rows), statistics.median(r[1] for r in rows)
            line = (f"{role:<7} {name:<5} ready {start:5.2f} s (runs {', '.join(f'{r[0]:.2f}' for r in rows)}), "
                    f"RSS {rss:4.0f} MiB, numba mapped: {any(r[2] for r in rows)}")  # fmt: skip
            if name == "this" and "base" in results:
                base = results["base"][role]
                line += (f"; x{start / statistics.median(r[0] for r in base):.2f} time, "
                         f"x{rss / statistics.median(r[1] for r in base):.2f} memory of base")  # fmt: skip
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
