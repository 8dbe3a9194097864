"""Load on the multi-process topology: how many robots at 10 Hz x 16 sonars, publish to visible over HTTP.

Starts ``sonarmap topology`` (router, ingest, mappers, one api replica) on free loopback ports. For each
fleet size, a publisher process drives that many virtual robots at 10 Hz (P3-DX rings, scans recorded
from the simulator in the office world, localised poses) over zenoh with BLOCK, split over the maps;
this process polls ``GET /v1/maps/{map}`` every 20 ms and records when each map's version (one per
integrated scan) first covers a scan: that is the latency from publish to a tile version visible over
HTTP (including the poll interval). Reports lost scans, p50/p99 latency and CPU seconds per second
of every process of the topology, and of the publisher's send loop (load that stands in for other
machines, but shares this one's cores).

    .venv/bin/python bench/bench_topology.py [--robots 50,100,150] [--seconds 20] [--mappers 1]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ROBOT_HZ = 10.0
POLL_S = 0.02


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ------------------------------------------------------------------------------------------- publisher


def publisher(endpoint: str, robots: int, seconds: float, maps: int, *, out_path: str, epoch: int) -> None:
    """Subprocess: configs, then every robot at 10 Hz; writes (map, index in map, send time) per scan."""
    import zenoh

    from clients.sim.robot import SimRobot
    from schemas.codec import encode
    from schemas.keys import KeySpace
    from schemas.zenoh_conf import zenoh_config_json5

    keys = KeySpace()
    tracks = 6
    pool_len = int(ROBOT_HZ * seconds) + 2
    sims = [SimRobot(f"t{k}", "office", route=k % 3, sensors="p3dx16", seed=k, rate_hz=ROBOT_HZ, start_index=k,
                     localiser_sigma=(0.01, 0.0025)) for k in range(tracks)]
    pools = [[sim.next_scan() for _ in range(pool_len)] for sim in sims]
    names = [f"bench{r}" for r in range(robots)]
    map_of = [f"load{r % maps}" for r in range(robots)]
    conf = zenoh.Config.from_json5(zenoh_config_json5("client", connect=[endpoint]))
    sends: list[tuple[int, int, int]] = []
    with zenoh.open(conf) as session:
        pubs = [session.declare_publisher(keys.robot(n, "scan"), congestion_control=zenoh.CongestionControl.BLOCK)
                for n in names]
        deadline = time.monotonic() + 10
        while not all(p.matching_status.matching for p in pubs) and time.monotonic() < deadline:
            time.sleep(0.05)
        for r, name in enumerate(names):
            cfg = sims[r % tracks].config().model_copy(update={"robot_id": name, "map_id": map_of[r]})
            session.put(keys.robot(name, "config"), encode(cfg), congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(1.5)
        period = 1.0 / (ROBOT_HZ * robots)
        total = int(ROBOT_HZ * seconds) * robots
        in_map = [0] * maps
        start, cpu_start = time.monotonic(), time.process_time()
        for sent in range(total):
            due = start + sent * period
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            r = sent % robots
            base = pools[r % tracks][sent // robots]
            scan = base.model_copy(update={"robot_id": names[r], "epoch": epoch, "seq": sent // robots,
                                           "stamp_ns": time.time_ns()})
            pubs[r].put(encode(scan))
            m = r % maps
            in_map[m] += 1
            sends.append((m, in_map[m], time.time_ns()))
        elapsed = time.monotonic() - start
        send_cpu = time.process_time() - cpu_start
        time.sleep(0.5)
    Path(out_path).write_text(json.dumps({"elapsed_s": elapsed, "send_cpu_s": send_cpu, "sends": sends}))


# ------------------------------------------------------------------------------------------- measurement


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def children_by_role(pid: int) -> dict[str, int]:
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            cmd = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
            role = cmd[3].decode() if len(cmd) > 3 else "?"
            if role == "mapper":
                role = cmd[cmd.index(b"--node-id") + 1].decode()
            out[role] = int(child)
    return out


HEADERS: dict[str, str] = {}


def get_json(url: str) -> dict[str, object]:
    with urllib.request.urlopen(urllib.request.Request(url, headers=HEADERS), timeout=10) as resp:
        return dict(json.loads(resp.read()))


def run_fleet(topo_pid: int, endpoint: str, api: str, robots: int, *, seconds: float, maps: int,
              base_versions: dict[int, int], epoch: int) -> dict[str, object]:
    seen: dict[int, list[tuple[int, int]]] = {m: [] for m in range(maps)}  # (time_ns, version)
    stop = threading.Event()

    def poll() -> None:
        while not stop.is_set():
            for m in range(maps):
                try:
                    v = int(get_json(f"{api}/v1/maps/load{m}")["version"])  # type: ignore[call-overload]
                except OSError:
                    continue
                seen[m].append((time.time_ns(), v - base_versions.get(m, 0)))
            time.sleep(POLL_S)

    poller = threading.Thread(target=poll, daemon=True)
    procs = children_by_role(topo_pid)
    cpu0 = {role: cpu_seconds(pid) for role, pid in procs.items()}
    t0 = time.monotonic()
    out_path = f"/tmp/bench_topology_{os.getpid()}.json"
    poller.start()
    cmd = [sys.executable, __file__, "--publisher", endpoint, "--robots", str(robots), "--seconds", str(seconds),
           "--mappers", str(maps), "--out", out_path, "--epoch", str(epoch)]
    subprocess.run(cmd, check=True, timeout=seconds * 4 + 120, env={**os.environ, "PYTHONPATH": str(ROOT)})
    result = json.loads(Path(out_path).read_text())
    # The publisher stands in for robots that are other machines: the CPU of its send loop is load the server
    # would not share in production.
    publisher_cpu = result["send_cpu_s"] / result["elapsed_s"]
    Path(out_path).unlink()
    per_map = {m: sum(1 for s in result["sends"] if s[0] == m) for m in range(maps)}
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and any(
            (seen[m][-1][1] if seen[m] else 0) < per_map[m] for m in range(maps)):
        time.sleep(0.1)
    stop.set()
    poller.join(5)
    span = time.monotonic() - t0
    cpu = {role: (cpu_seconds(pid) - cpu0[role]) / span for role, pid in procs.items()}
    lat = []
    for m, index, sent_ns in result["sends"]:
        times = seen[m]
        # First poll at which the map's version covers this scan (versions only grow).
        lo, hi = 0, len(times)
        while lo < hi:
            mid = (lo + hi) // 2
            if times[mid][1] >= index:
                hi = mid
            else:
                lo = mid + 1
        if lo < len(times):
            lat.append((times[lo][0] - sent_ns) / 1e6)
    integrated = sum(min(seen[m][-1][1] if seen[m] else 0, per_map[m]) for m in range(maps))
    steady = np.array(lat[int(ROBOT_HZ * robots):] or lat)  # skip the first second
    return {"robots": robots, "sent": len(result["sends"]), "integrated": integrated,
            "lost": len(result["sends"]) - integrated, "rate": len(result["sends"]) / result["elapsed_s"],
            "p50_ms": float(np.percentile(steady, 50)), "p99_ms": float(np.percentile(steady, 99)),
            "cpu": cpu, "publisher_cpu": publisher_cpu,
            "versions": {m: (seen[m][-1][1] if seen[m] else 0) for m in range(maps)}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", default="50,100,150")
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--mappers", type=int, default=1, help="mappers, each owning one map (default 1)")
    parser.add_argument("--publisher", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("--epoch", type=int, default=1, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publisher:
        publisher(args.publisher, int(args.robots), args.seconds, args.mappers, out_path=args.out, epoch=args.epoch)
        return
    import tempfile

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        mapper_flags = [f"--mapper=m{k + 1}=load{k}" for k in range(args.mappers)]
        topo = subprocess.Popen([sys.executable, "-m", "services.commands.cli", "topology", "--router", endpoint,
                                 "--data-dir", tmp, "--apis", "1", "--http-port", str(port), *mapper_flags],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert topo.stdout is not None
        for line in topo.stdout:
            if "admin API key (shown once): " in line:
                HEADERS["Authorization"] = "Bearer " + line.rsplit(": ", 1)[1].strip()
            if "sonarmap topology: ready" in line:
                break
        threading.Thread(target=lambda: [None for _ in topo.stdout or []], daemon=True).start()
        api = f"http://127.0.0.1:{port}"
        print(f"topology: router + ingest + {args.mappers} mapper(s) + 1 api; robots at {ROBOT_HZ:.0f} Hz x 16 "
              f"sonars, {args.seconds:.0f} s per fleet, cores={os.cpu_count()}, poll {POLL_S * 1000:.0f} ms")
        print(f"{'robots':>6} {'scans/s':>8} {'sent':>7} {'lost':>5} {'p50 ms':>7} {'p99 ms':>7}  cpu s/s per process")
        base: dict[int, int] = {}
        try:
            for run, robots in enumerate(int(r) for r in args.robots.split(",")):
                # A new epoch per fleet: the same robot ids start their sequences again.
                r = run_fleet(topo.pid, endpoint, api, robots, seconds=args.seconds, maps=args.mappers,
                              base_versions=base, epoch=run + 1)
                base = {m: base.get(m, 0) + v for m, v in r["versions"].items()}  # type: ignore[attr-defined]
                cpu = " ".join(f"{k}={v:.2f}" for k, v in sorted(r["cpu"].items()))  # type: ignore[attr-defined]
                print(f"{r['robots']:6d} {r['rate']:8.0f} {r['sent']:7d} {r['lost']:5d} {r['p50_ms']:7.1f} "
                      f"{r['p99_ms']:7.1f}  {cpu}  (publisher={r['publisher_cpu']:.2f})", flush=True)
        finally:
            topo.send_signal(signal.SIGINT)
            topo.wait(60)


if __name__ == "__main__":
    main()
