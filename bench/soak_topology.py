"""Soak: the authenticated multi-process topology under a steady fleet for minutes.

``sonarmap secure-config`` makes passwords and an ACL for N robots and the services; ``sonarmap
topology --secure`` runs router, ingest, one mapper and one api with them; a publisher process opens
one authenticated zenoh session per robot and streams scans (P3-DX rings, localised poses) at a fixed
total rate through RobotClient (outbox, acks). Every 10 s this process records the map version over
HTTP (with the admin API key) and the resident memory of every process. At the end: scans sent,
acked, integrated, lost; p50/p99 latency from publish to the map version being visible over HTTP;
resident memory at the start and the end of every process.

    .venv/bin/python bench/soak_topology.py [--minutes 10] [--robots 20] [--rate 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
POLL_S = 0.05


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def publisher(secure: str, robots: int, rate: float, seconds: float, out_path: str) -> None:
    import zenoh

    from clients.robot import RobotClient
    from clients.sim.robot import SimRobot
    from schemas.keys import KeySpace

    per_robot_hz = rate / robots
    sims = [SimRobot(f"soak{k + 1}", "office", route=k % 3, sensors="p3dx16", seed=k, map_id="soak",
                     rate_hz=per_robot_hz, start_index=k, localiser_sigma=(0.01, 0.0025)) for k in range(robots)]
    pools = [[s.next_scan() for _ in range(2000)] for s in sims]
    sessions = [zenoh.open(zenoh.Config.from_file(str(Path(secure) / "robots" / s.robot_id / "zenoh.json5")))
                for s in sims]
    clients = [RobotClient(sess, s.config(), keys=KeySpace(), epoch=1, resend_after_s=2.0, outbox_capacity=50_000)
               for sess, s in zip(sessions, sims, strict=True)]
    time.sleep(1.0)
    total = int(rate * seconds)
    sends = []
    start = time.monotonic()
    for i in range(total):
        due = start + i / rate
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        k = i % robots
        base = pools[k][(i // robots) % 2000]
        clients[k].send_scan(base.model_copy(update={"stamp_ns": time.time_ns()}))
        sends.append(time.time_ns())
    elapsed = time.monotonic() - start
    acked = all(c.flush(timeout_s=120.0) for c in clients)
    unacked = sum(c.unacked for c in clients)
    for c in clients:
        c.close()
    for sess in sessions:
        sess.close()  # type: ignore[no-untyped-call]
    Path(out_path).write_text(json.dumps({"elapsed_s": elapsed, "sends": sends, "acked": acked, "unacked": unacked}))


def rss_kb(pid: int) -> int:
    m = re.search(r"VmRSS:\s+(\d+) kB", Path(f"/proc/{pid}/status").read_text())
    return int(m.group(1)) if m else 0


def children(pid: int) -> dict[str, int]:
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            cmd = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
            out[cmd[3].decode() if len(cmd) > 3 else "?"] = int(child)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--robots", type=int, default=20)
    parser.add_argument("--rate", type=float, default=1000.0, help="scans/s over the whole fleet")
    parser.add_argument("--publisher", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    seconds = args.minutes * 60.0
    if args.publisher:
        publisher(args.publisher, args.robots, args.rate, seconds, args.out)
        return
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        secure, data = Path(tmp) / "secure", Path(tmp) / "data"
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        robots = ",".join(f"soak{k + 1}" for k in range(args.robots))
        subprocess.run([py, "-m", "services.commands.cli", "secure-config", "--out", str(secure), "--robots", robots,
                        "--services", "ingest,mapper,api", "--listen", endpoint], cwd=ROOT, check=True,
                       capture_output=True)
        port = free_port()
        topo = subprocess.Popen([py, "-m", "services.commands.cli", "topology", "--secure", str(secure), "--data-dir",
                                 str(data), "--apis", "1", "--http-port", str(port)], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert topo.stdout is not None
        key = None
        for line in topo.stdout:
            if "admin API key (shown once): " in line:
                key = line.rsplit(": ", 1)[1].strip()
            if "sonarmap topology: ready" in line:
                break
        threading.Thread(target=lambda: [None for _ in topo.stdout or []], daemon=True).start()
        headers = {"Authorization": f"Bearer {key}"}
        url = f"http://127.0.0.1:{port}/v1/maps/soak"
        procs = children(topo.pid)
        rss0 = {r: rss_kb(p) for r, p in procs.items()}
        seen: list[tuple[int, int]] = []
        stop = threading.Event()

        def poll() -> None:
            while not stop.is_set():
                try:
                    with urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=10) as r:
                        seen.append((time.time_ns(), int(json.loads(r.read())["version"])))
                except OSError:
                    pass
                time.sleep(POLL_S)

        poller = threading.Thread(target=poll, daemon=True)
        poller.start()
        out = Path(tmp) / "pub.json"
        print(f"soak: {args.robots} authenticated robots, {args.rate:.0f} scans/s for {args.minutes:g} min "
              f"through router + ingest + mapper + api (usrpwd + ACL, API keys)", flush=True)
        try:
            subprocess.run([py, __file__, "--publisher", str(secure), "--robots", str(args.robots), "--rate",
                            str(args.rate), "--minutes", str(args.minutes), "--out", str(out)], cwd=ROOT, check=True,
                           timeout=seconds * 3 + 300, env={**os.environ, "PYTHONPATH": str(ROOT)})
            result = json.loads(out.read_text())
            sends = result["sends"]
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and (not seen or seen[-1][1] < len(sends)):
                time.sleep(0.2)
            stop.set()
            poller.join(5)
            rss1 = {r: rss_kb(p) for r, p in procs.items()}
        finally:
            topo.send_signal(signal.SIGINT)
            topo.wait(120)
    times = np.array([t for t, _ in seen])
    versions = np.array([v for _, v in seen])
    lat = []
    for i, sent_ns in enumerate(sends):
        j = int(np.searchsorted(versions, i + 1))
        if j < len(times):
            lat.append((times[j] - sent_ns) / 1e6)
    steady = np.array(lat[int(args.rate * 10):] or lat)
    integrated = int(versions[-1]) if len(versions) else 0
    print(f"sent {len(sends)} in {result['elapsed_s']:.0f} s ({len(sends) / result['elapsed_s']:.0f} scans/s), "
          f"all acked: {result['acked']} ({result['unacked']} unacked), integrated {integrated}, "
          f"lost {len(sends) - integrated}")
    print(f"publish -> visible over HTTP (poll {POLL_S * 1000:.0f} ms): p50 {np.percentile(steady, 50):.1f} ms, "
          f"p99 {np.percentile(steady, 99):.1f} ms, max {steady.max():.0f} ms")
    for role in sorted(rss0):
        print(f"  {role:<8} resident {rss0[role] / 1024:7.1f} MB -> {rss1.get(role, 0) / 1024:7.1f} MB "
              f"({(rss1.get(role, 0) - rss0[role]) / 1024:+.1f} MB)")


if __name__ == "__main__":
    main()
