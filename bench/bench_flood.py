"""One robot floods the ingest while 10 honest robots send at 10 Hz (issue 15's targets).

Three phases, each on a fresh ``sonarmap serve`` subprocess (temp data dir, loopback zenoh, the real
ingest, journal and mapper): a baseline without the flood, a flood of invalid 55 KB scans (30,000 in
10 s: a readable seq and a padding field the schema refuses), and a flood of valid scans (as fast as
one publisher goes, up to 60,000). The flooder is its own process; the honest robots run here, resend
what is unacked after 1 s (as clients/robot.py does) and time each scan from its first publish to the
ack that covers it. Printed per phase: the server's RSS growth (peak during the phase minus before it),
the honest robots' ack latency p50/p99/max, their scans lost (sent, never acked), what the server
refused, and its log lines.

    .venv/bin/python bench/bench_flood.py [--seconds 10] [--phases baseline,invalid,valid]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.integration.procs import ServeProcess  # noqa: E402

HONEST = 10
HONEST_HZ = 10.0


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def flooder(endpoint: str, kind: str, count: int, seconds: float) -> None:
    """Runs in a subprocess: publish ``count`` scans of robot "flood" paced over ``seconds`` (BLOCK)."""
    import zenoh

    from schemas.codec import encode
    from schemas.keys import KeySpace
    from schemas.wire import Pose2D, RobotConfig, Scan
    from schemas.zenoh_conf import zenoh_config_json5

    keys = KeySpace()
    conf = zenoh.Config.from_json5(zenoh_config_json5("client", connect=[endpoint]))
    with zenoh.open(conf) as session:
        pub = session.declare_publisher(keys.robot("flood", "scan"), congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        session.put(keys.robot("flood", "config"), encode(RobotConfig(robot_id="flood", preset="p3dx16")))
        time.sleep(0.5)
        t0 = time.monotonic()
        for seq in range(count):
            scan = Scan(robot_id="flood", epoch=1, seq=seq, stamp_ns=1_000 + seq,
                        odom=Pose2D(x_m=1.0 + 1e-4 * seq, y_m=1.0, yaw_rad=0.0), ranges_m=[1.5] * 16)
            body = encode(scan)
            if kind == "invalid":  # 55 KB, refused invalid_field (an unknown field), its seq readable
                body = body[:-1] + b', "padding": "' + b"x" * 55_000 + b'"}'
            pub.put(body)
            if kind == "invalid" and seq % 100 == 0:  # paced: count in `seconds`
                ahead = t0 + seconds * seq / count - time.monotonic()
                if ahead > 0:
                    time.sleep(ahead)
        print(json.dumps({"sent": count, "seconds": time.monotonic() - t0}), flush=True)


class Honest:
    """10 robots at 10 Hz on one session: first-publish time per seq, latency when an ack covers it."""

    def __init__(self, session, keys) -> None:  # type: ignore[no-untyped-def]
        from schemas.codec import decode
        from schemas.wire import Ack

        self._session, self._keys = session, keys
        self.sent: dict[str, dict[int, tuple[float, bytes]]] = {f"honest{k}": {} for k in range(HONEST)}
        self.first: dict[tuple[str, int], float] = {}
        self.acked: dict[str, int] = dict.fromkeys(self.sent, -1)
        self.latency_s: list[float] = []
        self._lock = threading.Lock()

        def on_ack(sample) -> None:  # type: ignore[no-untyped-def]
            ack = decode(sample.payload.to_bytes(), Ack)
            now = time.monotonic()
            with self._lock:
                robot = ack.robot_id
                for seq in range(self.acked[robot] + 1, ack.acked_seq + 1):
                    first = self.first.pop((robot, seq), None)
                    if first is not None:
                        self.latency_s.append(now - first)
                    self.sent[robot].pop(seq, None)
                self.acked[robot] = max(self.acked[robot], ack.acked_seq)

        self._subs = [session.declare_subscriber(keys.robot(r, "ack"), on_ack) for r in self.sent]

    def configs(self) -> None:
        from schemas.codec import encode
        from schemas.wire import RobotConfig

        for robot in self.sent:
            self._session.put(self._keys.robot(robot, "config"), encode(RobotConfig(robot_id=robot, preset="p3dx16")))

    def tick(self, seq: int) -> None:
        from schemas.codec import encode
        from schemas.wire import Pose2D, Scan

        now = time.monotonic()
        for k, robot in enumerate(self.sent):
            body = encode(Scan(robot_id=robot, epoch=1, seq=seq, stamp_ns=1_000 + seq,
                               odom=Pose2D(x_m=1.0 + 0.04 * seq, y_m=1.0 + 0.5 * k, yaw_rad=0.0),
                               ranges_m=[1.5] * 15 + [None]))
            with self._lock:
                self.sent[robot][seq] = (now, body)
                self.first[(robot, seq)] = now
            self._session.put(self._keys.robot(robot, "scan"), body)

    def resend(self, older_than_s: float = 2.0) -> None:
        """Resend what is unacked after older_than_s (as clients/robot.py does: resend_after_s 2 s)."""
        now = time.monotonic()
        with self._lock:
            due = []
            for robot, items in self.sent.items():
                for seq, (t, body) in list(items.items()):
                    if now - t > older_than_s:
                        items[seq] = (now, body)
                        due.append((robot, body))
        for robot, body in due:
            self._session.put(self._keys.robot(robot, "scan"), body)

    def unacked(self) -> int:
        with self._lock:
            return sum(len(v) for v in self.sent.values())


def phase(name: str, seconds: float) -> dict[str, object]:
    import zenoh

    from schemas.keys import KeySpace
    from schemas.zenoh_conf import zenoh_config_json5

    with tempfile.TemporaryDirectory(prefix="sonarmap-flood-") as tmp:
        server = ServeProcess(Path(tmp) / "data", extra=["--snapshot-every", "0"]).start()
        try:
            assert server.proc is not None
            pid = server.proc.pid
            time.sleep(1.0)
            before = rss_mb(pid)
            peak = [before]
            done = threading.Event()

            def sample_rss() -> None:
                while not done.wait(0.1):
                    peak[0] = max(peak[0], rss_mb(pid))

            threading.Thread(target=sample_rss, daemon=True).start()
            conf = zenoh.Config.from_json5(zenoh_config_json5("client", connect=[server.zenoh_endpoint]))
            with zenoh.open(conf) as session:
                honest = Honest(session, KeySpace())
                honest.configs()
                time.sleep(0.5)
                flood = None
                if name != "baseline":
                    count = 30_000 if name == "invalid" else 60_000
                    flood = subprocess.Popen([sys.executable, __file__, "--flooder", server.zenoh_endpoint, name,
                                              str(count), str(seconds)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
                t0 = time.monotonic()
                ticks = int(seconds * HONEST_HZ)
                for seq in range(ticks):
                    wait = t0 + seq / HONEST_HZ - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                    honest.tick(seq)
                    if seq % 5 == 0:
                        honest.resend()
                flood_out = None
                if flood is not None:
                    out, _ = flood.communicate(timeout=300)
                    flood_out = json.loads(out.strip().splitlines()[-1]) if out.strip() else None
                drain_until = time.monotonic() + 60
                while honest.unacked() and time.monotonic() < drain_until:
                    honest.resend()
                    time.sleep(0.5)
                lost = honest.unacked()
            done.set()
            totals = server.get_json("/v1/robots")["robots"]
            lat = np.array(honest.latency_s) if honest.latency_s else np.array([np.nan])
            refused = {r["robot_id"]: {**r["counts"]["refused"], "overloaded": r["counts"].get("overloaded", 0)}
                       for r in totals if r["counts"]["refused"] or r["counts"].get("overloaded")}
            accepted = sum(r["counts"]["accepted"] for r in totals if r["robot_id"].startswith("honest"))
        finally:
            server.stop()
        log_lines = len(server.lines)
        if os.environ.get("BENCH_FLOOD_LOG"):
            print("\n".join(server.lines), file=sys.stderr)
    return {"phase": name, "rss_before_mb": round(before, 1), "rss_growth_mb": round(peak[0] - before, 1),
            "honest_sent": ticks * HONEST, "honest_accepted": accepted, "honest_lost": lost,
            "ack_p50_ms": round(float(np.percentile(lat, 50)) * 1e3, 1),
            "ack_p99_ms": round(float(np.percentile(lat, 99)) * 1e3, 1),
            "ack_max_ms": round(float(lat.max()) * 1e3, 1), "flooder": flood_out, "refused": refused,
            "server_log_lines": log_lines}


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--flooder":
        flooder(sys.argv[2], sys.argv[3], int(sys.argv[4]), float(sys.argv[5]))
        return 0
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--phases", default="baseline,invalid,valid")
    args = parser.parse_args()
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    results = [phase(name, args.seconds) for name in args.phases.split(",")]
    for r in results:
        print(json.dumps(r))
    print(f"\n{'phase':<9} {'RSS growth MB':>13} {'ack p50 ms':>10} {'ack p99 ms':>10} {'ack max ms':>10} {'lost':>5}")
    for r in results:
        print(f"{r['phase']:<9} {r['rss_growth_mb']:>13} {r['ack_p50_ms']:>10} {r['ack_p99_ms']:>10} "
              f"{r['ack_max_ms']:>10} {r['honest_lost']:>5}")
    print("targets: RSS growth < 200 MB, ack p99 < 1000 ms, lost 0 (issue 15)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
