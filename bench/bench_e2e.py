"""End to end in one process: zenoh -> ingest -> journal -> mapper, with publishers in another process.

For each offered rate, virtual robots at 16 Hz (P3-DX rings, 16 readings a scan, recorded from the
simulator driving the office world) publish over zenoh with BLOCK for a fixed time. The server side
(ingest + SQLite journal + mapper, the embedded server's code) counts what it journaled and
integrated and measures latency from publish (stamp_ns, same machine clock) to integrated.

    .venv/bin/python bench/bench_e2e.py [--rates 1000,2000,3000] [--seconds 10] [--model uncertainty]
        [--python-gc] [--batch-max 512]  (compare with Python's collector settings, an older batch size)
        [--threads]  (each server thread's CPU per scan: where the time goes with every thread running)

The default model is the server's (MapperSettings.model).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ROBOT_HZ = 16.0
SWITCH_S: list[float] = []  # --switch-interval
PYTHON_GC: list[bool] = []  # --python-gc: keep Python's collector settings instead of the server's
BATCH_MAX: list[int] = []  # --batch-max: the mapper's MapperSettings.batch_max instead of its default
GC_SECONDS = [0.0, 0.0]  # time in collections, start of the current one


def thread_cpu_s() -> dict[int, tuple[str, float]]:
    """CPU seconds (user + system) of each live thread of this process, by native id, with its OS name
    (zenoh's threads name themselves; Python's are named in ``thread_names``), from /proc (Linux)."""
    out: dict[int, tuple[str, float]] = {}
    tick = os.sysconf("SC_CLK_TCK")
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            with open(f"/proc/self/task/{tid}/comm") as f:
                comm = f.read().strip()
        except OSError:
            continue  # ended meanwhile
        out[int(tid)] = (comm, (int(fields[11]) + int(fields[12])) / tick)
    return out


def thread_names() -> dict[int, str]:
    import threading

    return {t.native_id: t.name for t in threading.enumerate() if t.native_id is not None}


def _time_gc(phase: str, _info: dict[str, int]) -> None:
    if phase == "start":
        GC_SECONDS[1] = time.perf_counter()
    else:
        GC_SECONDS[0] += time.perf_counter() - GC_SECONDS[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def publisher(endpoint: str, rate: float, seconds: float, tracks: int) -> None:
    """Runs in a subprocess: publish configs, then scans at `rate` total, print what was sent."""
    import zenoh

    from clients.sim.robot import SimRobot
    from schemas.codec import encode
    from schemas.keys import KeySpace
    from schemas.wire import Scan
    from schemas.zenoh_conf import zenoh_config_json5

    keys = KeySpace()
    n_robots = max(1, round(rate / ROBOT_HZ))
    pool_len = int(ROBOT_HZ * seconds) + 2
    sims = [SimRobot(f"track{k}", "office", route=k % 3, sensors="p3dx16", seed=k, rate_hz=ROBOT_HZ,
                     start_index=k) for k in range(tracks)]
    pools = [[sim.next_scan() for _ in range(pool_len)] for sim in sims]
    conf = zenoh.Config.from_json5(zenoh_config_json5("client", connect=[endpoint]))
    with zenoh.open(conf) as session:
        pubs = [session.declare_publisher(keys.robot(f"bench{r}", "scan"),
                                          congestion_control=zenoh.CongestionControl.BLOCK) for r in range(n_robots)]
        # Configs sent before the route to the server's subscriber exists are dropped by zenoh.
        deadline = time.monotonic() + 10
        while not all(p.matching_status.matching for p in pubs) and time.monotonic() < deadline:
            time.sleep(0.05)
        for r in range(n_robots):
            cfg = sims[r % tracks].config().model_copy(update={"robot_id": f"bench{r}"})
            session.put(keys.robot(f"bench{r}", "config"), encode(cfg),
                        congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(1.0)
        period = 1.0 / rate
        start = time.monotonic()
        sent = 0
        seqs = [0] * n_robots
        while True:
            now = time.monotonic()
            due = min(int((now - start) / period), int(rate * seconds))
            while sent < due:
                r = sent % n_robots
                base: Scan = pools[r % tracks][seqs[r] % pool_len]
                scan = base.model_copy(update={"robot_id": f"bench{r}", "epoch": 1, "seq": seqs[r],
                                               "stamp_ns": time.time_ns()})
                pubs[r].put(encode(scan))
                seqs[r] += 1
                sent += 1
            if sent >= int(rate * seconds):
                break
            time.sleep(max(0.0, start + (sent + 1) * period - time.monotonic()))
        elapsed = time.monotonic() - start
        time.sleep(0.5)
    print(json.dumps({"sent": sent, "robots": n_robots, "elapsed_s": elapsed}), flush=True)


def run_rate(rate: float, seconds: float, model: str, rate_limit: bool) -> dict[str, float]:
    from services.commands.cli import SWITCH_INTERVAL_S

    # As `sonarmap serve` sets it; --switch-interval compares (Python's default is 0.005 s).
    sys.setswitchinterval(SWITCH_S[0] if SWITCH_S else SWITCH_INTERVAL_S)
    import zenoh

    from schemas.keys import KeySpace
    from schemas.zenoh_conf import zenoh_config_json5
    from services.ingest.journal import Journal
    from services.ingest.service import IngestService
    from services.mapper.service import MapperService, MapperSettings

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    latencies_ms: list[float] = []
    first_last = [0.0, 0.0]

    def on_applied(batch: list) -> None:
        now = time.time_ns()
        latencies_ms.extend((now - o.scan.stamp_ns) / 1e6 for o in batch)
        if first_last[0] == 0.0:
            first_last[0] = time.monotonic()
        first_last[1] = time.monotonic()

    extra = {"batch_max": BATCH_MAX[0]} if BATCH_MAX else {}
    settings = MapperSettings(model=model, **extra) if rate_limit else MapperSettings(
        model=model, min_move_cells=0.0, min_turn_deg=0.0, **extra)
    with tempfile.TemporaryDirectory() as tmp:
        session = zenoh.open(zenoh.Config.from_json5(zenoh_config_json5("peer", listen=[endpoint])))
        mapper = MapperService(settings, on_applied=on_applied)
        mapper.start()
        journal = Journal(Path(tmp) / "journal.sqlite3")
        ingest = IngestService(session, KeySpace(), journal, mapper.submit)
        ingest.start()
        if not PYTHON_GC:
            from services.runtime.heap import settle_heap

            settle_heap()  # as `sonarmap serve` does once it has started
        gc0 = GC_SECONDS[0]
        threads0 = thread_cpu_s()
        cpu0 = time.process_time()
        proc = subprocess.run(
            [sys.executable, __file__, "--publisher", endpoint, "--rate", str(rate), "--seconds", str(seconds)],
            capture_output=True, text=True, check=True, timeout=seconds * 4 + 120,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )
        sent = json.loads(proc.stdout.strip().splitlines()[-1])
        deadline = time.monotonic() + 60
        while ingest.totals().get("accepted", 0) < sent["sent"] and time.monotonic() < deadline:
            time.sleep(0.05)
        mapper.wait_idle(60)
        cpu = time.process_time() - cpu0
        gc_s = GC_SECONDS[0] - gc0
        # Before the services stop, while their threads are alive: CPU per thread over the run.
        names = thread_names()
        per_thread = {f"{names.get(tid, comm)}": s - threads0.get(tid, (comm, 0.0))[1]
                      for tid, (comm, s) in thread_cpu_s().items()}
        totals = ingest.totals()
        ingest.stop()
        mapper.stop()
        journal_rows = journal.count()
        journal.close()
        session.close()
    # Skip the first second (publisher start-up, numba already warm) for the latency percentiles.
    lat = np.array(latencies_ms[int(rate):] or latencies_ms)
    integrated = mapper.applied
    span = max(first_last[1] - first_last[0], 1e-9)
    return {
        "offered": rate, "robots": sent["robots"], "sent": sent["sent"], "accepted": totals.get("accepted", 0),
        "journal_scans": journal_rows - sent["robots"], "integrated": integrated,
        "lost": sent["sent"] - integrated, "sustained": integrated / span,
        "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
        "server_cpu_s_per_s": cpu / span, "gc_s_per_s": gc_s / span,
        "readings_skipped": mapper.integrator.readings_skipped,
        "refused": totals.get("refused", 0), "overloaded": totals.get("overloaded", 0),
        "duplicates": totals.get("duplicates", 0), "threads_cpu_s": per_thread,  # type: ignore[dict-item]
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rates", default="1000,2000,3000,4000")
    parser.add_argument("--seconds", type=float, default=10.0)
    from services.mapper.service import MapperSettings

    parser.add_argument("--model", default=MapperSettings().model,
                        choices=["halting", "simplified", "uncertainty", "case4"])
    parser.add_argument("--no-rate-limit", action="store_true", help="integrate every reading (worst case)")
    parser.add_argument("--switch-interval", type=float, help="sys.setswitchinterval of the server side (s)")
    parser.add_argument("--python-gc", action="store_true",
                        help="keep Python's garbage collector settings (compare with services/runtime/heap.py)")
    parser.add_argument("--batch-max", type=int, help="the mapper's batch_max (default: MapperSettings')")
    parser.add_argument("--threads", action="store_true",
                        help="also print each server thread's CPU per integrated scan (Linux /proc)")
    parser.add_argument("--publisher", help=argparse.SUPPRESS)
    parser.add_argument("--rate", type=float, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publisher:
        publisher(args.publisher, args.rate, args.seconds, tracks=4)
        return
    if args.switch_interval is not None:
        SWITCH_S.append(args.switch_interval)
    if args.python_gc:
        PYTHON_GC.append(True)
    if args.batch_max is not None:
        BATCH_MAX.append(args.batch_max)
    import gc

    gc.callbacks.append(_time_gc)
    # Warm the mapper's jitted code (compile or load the cache) outside the measurement: a few scans of two
    # interleaved simulated robots through a throwaway mapper, so its kernel threads run too. (Before, only
    # the kernel was warmed, and the first rate's run loaded the rest of the mapper's code from the cache.)
    from clients.sim.robot import SimRobot
    from services.mapper.service import MapperService
    from services.runtime.observation import Observation

    sims = [SimRobot(f"w{k}", "office", sensors="p3dx16", map_id="warm", seed=k) for k in range(2)]
    warm = [Observation(2 * j + k + 1, sim.robot_id, "warm", sim.config(), sim.next_scan())
            for j in range(12) for k, sim in enumerate(sims)]
    warm_mapper = MapperService(MapperSettings(model=args.model))
    warm_mapper.apply(warm)
    warm_mapper.stop()
    print(f"model={args.model} rate_limit={'off' if args.no_rate_limit else 'on (1 cell / 5 deg)'}"
          f" switch_interval={SWITCH_S[0] if SWITCH_S else 'as sonarmap serve'}"
          f" gc={'python defaults' if PYTHON_GC else 'as sonarmap serve'}"
          f" batch_max={BATCH_MAX[0] if BATCH_MAX else MapperSettings().batch_max}"
          f" robots at {ROBOT_HZ:.0f} Hz x 16 sonars, {args.seconds:.0f} s per rate, cores={os.cpu_count()}")
    header = f"{'offered':>8} {'robots':>6} {'sent':>7} {'integr.':>7} {'lost':>5} {'sustained':>9} " \
             f"{'p50 ms':>7} {'p99 ms':>7} {'cpu/s':>6} {'gc/s':>5} {'skipped':>8} {'refused':>7} {'overl.':>6}"
    print(header)
    for rate in (float(r) for r in args.rates.split(",")):
        r = run_rate(rate, args.seconds, args.model, not args.no_rate_limit)
        print(f"{r['offered']:8.0f} {r['robots']:6d} {r['sent']:7d} {r['integrated']:7d} {r['lost']:5d} "
              f"{r['sustained']:9.0f} {r['p50_ms']:7.1f} {r['p99_ms']:7.1f} {r['server_cpu_s_per_s']:6.2f} "
              f"{r['gc_s_per_s']:5.3f} {r['readings_skipped']:8d} {r['refused']:7d} {r['overloaded']:6d}", flush=True)
        if args.threads:
            threads = r["threads_cpu_s"]
            per_scan = 1e6 / max(r["integrated"], 1)
            print(f"    server threads, CPU us per integrated scan (sum {sum(threads.values()) * per_scan:.0f}):")
            for name, cpu_s in sorted(threads.items(), key=lambda kv: -kv[1]):
                if cpu_s * per_scan >= 1.0:
                    print(f"      {cpu_s * per_scan:7.0f}  {name}")


if __name__ == "__main__":
    main()
