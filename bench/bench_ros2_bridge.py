"""``sonarmap ros2-bridge`` latency: from a Range sample's publish to its scan's ack, 10 robots x 10 Hz.

A real ``sonarmap serve`` (free loopback ports), then one bridge per robot: ``sonarmap ros2-bridge``
processes (``--per-process 1``, the default: what a robot runs) or fewer processes each hosting several
robots' bridges on one zenoh session (``--per-process K``). This process plays the robots: simulated P3-DX
runs of the office world, each firing published as one nav_msgs/Odometry then 16 sensor_msgs/Range (one
topic per robot, a frame per sensor; CDR serialised beforehand) on the layout's keys under the robot's
namespace ``/benchN``, the robots staggered over the period. It subscribes to the robots' acks: a firing's
latency is from the put of its last Range (the one that completes it) to the first ack covering its seq,
both on this process's clock. Start-up (discovery, the config, a first scan resent after racing its
config) is reported apart: counted are the firings published ``--warmup`` s after the start and 0.5 s
after every robot's first scan was acked.

    .venv/bin/python bench/bench_ros2_bridge.py [--robots 10] [--rate-hz 10] [--seconds 30]
        [--layout ros2dds|rmw_zenoh] [--per-process 1] [--no-publish-map] [--direct] [--dump FILE]

``--direct`` is the baseline: the same scans sent by RobotClients in this process, no ROS and no bridge.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TARGET_P99_MS = 50.0


def host(args: argparse.Namespace) -> int:
    """``--host ID,ID,...``: several robots' Bridges in this process on one session, until SIGTERM."""
    import zenoh

    from clients.ros.bridge import Bridge, BridgeSettings
    from clients.ros.zenoh_keys import KeyLayout
    from schemas.zenoh_conf import zenoh_config_json5

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(zenoh.Config.from_json5(zenoh_config_json5("client", connect=[args.connect]))) as session:
        bridges = [Bridge(BridgeSettings(robot_id=r, map_id=r, keys=KeyLayout(args.layout, namespace=f"/{r}"),
                                         range_topics=("sonar",), tf_static_topic="tf_static"), session, session)
                   for r in args.host.split(",")]
        for b in bridges:
            b.start()
        outs = []
        if args.api_url:
            from clients.planner import PlannerClient
            from clients.ros.map_out import MapOut

            api = PlannerClient(args.api_url, api_key=args.api_key)
            outs = [MapOut(session, b.s.keys, map_id=b.s.map_id, topic="map", api=api, distro="humble")
                    for b in bridges]
            for out in outs:
                out.start()
        print("hosting: ready", flush=True)
        stop.wait()
        for out in outs:
            out.close()
        for b in bridges:
            b.close(flush_s=2.0)
            print(b.summary(), flush=True)
    return 0


class Robots:
    """The simulated robots' firings as pre-serialised samples, and their publishers."""

    def __init__(self, session: Any, layout: str, robots: int, firings: int, rate_hz: float) -> None:
        from clients.fleet import FleetSettings, make_robots
        from clients.ros.zenoh_keys import KeyLayout
        from tests.ros2_live import RosTalker
        from tests.rosbag_maker import recorded_messages

        sims = make_robots(FleetSettings(connect=(), robots=robots, robot_prefix="bench", rate_hz=rate_hz))
        self.ids = [s.robot_id for s in sims]
        self.talkers = [RosTalker(session, KeyLayout(layout, namespace=f"/{r}")) for r in self.ids]  # type: ignore[arg-type]
        self.first: list[list[tuple[str, Any]]] = []
        self.configs: list[Any] = []
        self.scans: list[list[Any]] = []
        self.firings: list[list[list[tuple[Any, bytes]]]] = []  # robot -> firing -> (publisher, CDR)
        for sim, talker in zip(sims, self.talkers, strict=True):
            config, scans = sim.config(), [sim.next_scan() for _ in range(firings)]
            self.configs.append(config)
            self.scans.append(scans)
            first, batches = recorded_messages(talker.m, config, scans)
            self.first.append(first)
            # topics relative to the robot's namespace: /odom, /sonar of the recording are /benchN/odom, ...
            self.firings.append([[(talker.publisher(t.lstrip("/"), m.__msgtype__), talker.m.serialize(m))
                                  for t, m in batch] for batch in batches])

    def put(self, robot: int, firing: int) -> None:
        talker = self.talkers[robot]
        for pub, raw in self.firings[robot][firing]:
            pub.put(raw, attachment=talker.attachment())


class Acks:
    """First time each (robot, seq) was covered by an ack, on this process's clock."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.acked: dict[str, int] = {}
        self.at: dict[tuple[str, int], float] = {}

    def __call__(self, sample: Any) -> None:
        from schemas.codec import decode
        from schemas.wire import Ack

        now = time.perf_counter()
        ack = decode(sample.payload.to_bytes(), Ack)
        robot = str(sample.key_expr).split("/")[-2]
        with self.lock:
            done = self.acked.get(robot, -1)
            for seq in range(done + 1, ack.acked_seq + 1):
                self.at[(robot, seq)] = now
            self.acked[robot] = max(done, ack.acked_seq)


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (Linux /proc), 0 where there is none."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def machine_jiffies() -> tuple[int, int, int]:
    """(busy, steal, total) jiffies of the machine so far (/proc/stat): steal is a VM's CPU taken by its
    host, which no process shows; busy minus this run's processes is what others on the machine used."""
    try:
        v = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError):
        return 0, 0, 0
    idle = v[3] + (v[4] if len(v) > 4 else 0)
    steal = v[7] if len(v) > 7 else 0
    return sum(v) - idle - steal, steal, sum(v)


def start_bridges(args: argparse.Namespace, server: Any, ids: list[str]) -> list[subprocess.Popen[str]]:
    procs = []
    groups = [ids[i:i + args.per_process] for i in range(0, len(ids), args.per_process)]
    for group in groups:
        if args.per_process == 1:
            cmd = [sys.executable, "-m", "services.commands.cli", "ros2-bridge", "--connect", server.zenoh_endpoint,
                   "--robot-id", group[0], "--map-id", group[0], "--layout", args.layout, "--namespace",
                   f"/{group[0]}", "--range-topics", "sonar", "--tf-static-topic", "tf_static", "--api-url",
                   server.base_url, "--api-key", str(server.admin_key), "--status-every", "3600",
                   *([] if args.publish_map else ["--no-publish-map"])]
        else:
            cmd = [sys.executable, str(Path(__file__).resolve()), "--host", ",".join(group), "--connect",
                   server.zenoh_endpoint, "--layout", args.layout]
            if args.publish_map:
                cmd += ["--api-url", server.base_url, "--api-key", str(server.admin_key)]
        procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                      env={**os.environ, "PYTHONUNBUFFERED": "1"}))
    for p in procs:
        assert p.stdout is not None
        for line in p.stdout:
            if "ready" in line:
                break
        else:
            raise RuntimeError("a bridge did not start")
        # keep reading what it prints, so a full pipe never blocks it
        threading.Thread(target=lambda out=p.stdout: [print(line, end="") for line in out if "firings" in line],
                         daemon=True).start()
    return procs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=10)
    parser.add_argument("--rate-hz", type=float, default=10.0)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--warmup", type=float, default=3.0)
    parser.add_argument("--layout", choices=["ros2dds", "rmw_zenoh"], default="ros2dds")
    parser.add_argument("--per-process", type=int, default=1, help="bridges per process (default 1)")
    parser.add_argument("--no-publish-map", dest="publish_map", action="store_false",
                        help="bridges without the map publisher (default: with it, polling the map once a second)")
    parser.add_argument("--direct", action="store_true",
                        help="baseline: send the same firings as scans from RobotClients here (no ROS, no bridge); "
                        "latency from send to ack")
    parser.add_argument("--dump", type=Path, default=None, metavar="FILE",
                        help="write each firing's latency (robot, firing, ms) to FILE")
    parser.add_argument("--host", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--api-url", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--api-key", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--connect", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.host is not None:
        return host(args)

    import zenoh

    from schemas.zenoh_conf import zenoh_config_json5
    from tests.integration.procs import ServeProcess

    period = 1.0 / args.rate_hz
    firings = int((args.seconds + args.warmup) * args.rate_hz)
    data = Path(tempfile.mkdtemp(prefix="bench-ros2-bridge-"))
    server = ServeProcess(data).start()
    procs: list[subprocess.Popen[str]] = []
    try:
        conf = zenoh.Config.from_json5(zenoh_config_json5("client", connect=[server.zenoh_endpoint]))
        with zenoh.open(conf) as session:
            robots = Robots(session, args.layout, args.robots, firings, args.rate_hz)
            acks = Acks()
            sub = session.declare_subscriber("sonarmap/v1/robots/*/ack", acks)
            for talker, first in zip(robots.talkers, robots.first, strict=True):
                talker.put("tf_static", dict(first)["/tf_static"])  # latched: the bridges fetch it
            clients: list[Any] = []
            if args.direct:  # the baseline: the same scans from RobotClients here, no ROS, no bridge
                from clients.robot import RobotClient

                clients = [RobotClient(session, c) for c in robots.configs]
            else:
                procs = start_bridges(args, server, robots.ids)
                for talker in robots.talkers:
                    assert talker.wait_matched("sonar", "sensor_msgs/msg/Range")
                    assert talker.wait_matched("odom", "nav_msgs/msg/Odometry")
            published: dict[tuple[str, int], float] = {}
            start = time.perf_counter() + 0.2
            n = len(robots.ids)
            cpu0 = time.process_time()
            bridges_cpu0 = sum(proc_cpu_s(p.pid) for p in procs)
            server_cpu0 = proc_cpu_s(server.proc.pid) if server.proc else 0.0
            jiffies0 = machine_jiffies()
            wall0 = time.perf_counter()
            for k in range(firings):
                for r in range(n):
                    due = start + (k + r / n) * period
                    delay = due - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                    if clients:
                        clients[r].send_scan(robots.scans[r][k])
                    else:
                        robots.put(r, k)
                    published[(robots.ids[r], k)] = time.perf_counter()
            bench_cpu = time.process_time() - cpu0
            wall = time.perf_counter() - wall0
            bridges_cpu = sum(proc_cpu_s(p.pid) for p in procs) - bridges_cpu0
            server_cpu = (proc_cpu_s(server.proc.pid) if server.proc else 0.0) - server_cpu0
            jiffies1 = machine_jiffies()
            tick = os.sysconf("SC_CLK_TCK")
            busy_s = (jiffies1[0] - jiffies0[0]) / tick
            steal = (jiffies1[1] - jiffies0[1]) / max(1, jiffies1[2] - jiffies0[2])
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline and any(acks.acked.get(r, -1) < firings - 1 for r in robots.ids):
                time.sleep(0.1)
            sub.undeclare()  # type: ignore[no-untyped-call]
            for c in clients:
                c.close()
        # Start-up is not steady state: discovery, the config, and a first scan that raced its config is
        # refused and resent 2 s later (the rest wait for it). Counted: firings published at least
        # --warmup s after the start and 0.5 s after every robot's first scan was acked.
        first_ack = {r: acks.at[(r, 0)] - published[(r, 0)] for r in robots.ids if (r, 0) in acks.at}
        ready = max((acks.at[(r, 0)] for r in first_ack), default=float("inf"))
        since = max(start + args.warmup, ready + 0.5)
        counted_keys = [key for key, t in published.items() if t >= since]
        lat = [acks.at[key] - published[key] for key in counted_keys if key in acks.at]
        if args.dump is not None:  # robot, firing, latency in ms: where the slow ones are in the run
            args.dump.write_text("\n".join(
                f"{key[0]} {key[1]} {1e3 * (acks.at[key] - t):.1f}" for key, t in published.items() if key in acks.at))
        counted = len(counted_keys)
        lost = counted - len(lat)
        ms = np.array(lat) * 1e3
        p50, p90, p99 = (float(np.percentile(ms, q)) for q in (50, 90, 99))
        verdict = "met" if p99 < TARGET_P99_MS and lost == 0 else "MISSED"
        how = "one sonarmap ros2-bridge process per robot" if args.per_process == 1 else \
            f"{args.per_process} robots' bridges per process"
        how += ", each publishing its map back (polled once a second)" if args.publish_map else ", no map publisher"
        if args.direct:
            how = "BASELINE: the same scans sent by RobotClients in the publishing process, no bridge"
        print(f"{n} robots x {args.rate_hz:g} Hz, {args.layout} keys, {how}; {counted} firings counted "
              f"(from {since - start:.1f} s on) of 1 Odometry + 16 Range each")
        raced = sum(1 for v in first_ack.values() if v > 1.5)
        print(f"start-up: first scan acked {min(first_ack.values(), default=0):.2f}-"
              f"{max(first_ack.values(), default=0):.2f} s after the robot's first firing ({raced} of {n} robots "
              f"had it refused ahead of their config and resent 2 s later)")
        what = 'scan sent' if args.direct else 'Range publish'
        print(f"{what} -> scan acked: p50 {p50:.1f} ms, p90 {p90:.1f} ms, p99 {p99:.1f} ms, "
              f"max {ms.max():.1f} ms; unacked {lost}; target p99 < {TARGET_P99_MS:g} ms {verdict}")
        per_robot = 100 * bridges_cpu / wall / n
        print(f"CPU over the {wall:.0f} s run (of 2 cores): bridges {bridges_cpu:.1f} s ({per_robot:.1f}% "
              f"of a core per robot), server {server_cpu:.1f} s, this publishing process {bench_cpu:.1f} s; other "
              f"processes on the machine {max(0.0, busy_s - bridges_cpu - server_cpu - bench_cpu):.1f} s; steal "
              f"time (CPU the VM's host took) {100 * steal:.0f}%")
        return 0 if verdict == "met" else 1
    finally:
        for p in procs:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
        server.stop()
        shutil.rmtree(data, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
