"""What one zenoh put costs a Python thread while another Python thread is busy, against the same puts alone.

A put releases the GIL and must take it back: with a busy thread it waits for the switch interval. The ingest
acks every robot once per batch, so this is what its acks cost under load (docs/performance.md).

    .venv/bin/python bench/bench_put_gil.py [--puts 2000] [--switch-interval 0.001] [--runs 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--puts", type=int, default=2000)
    parser.add_argument("--switch-interval", type=float, default=0.001, help="as `sonarmap serve` sets it")
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    import zenoh

    from schemas.zenoh_conf import zenoh_config_json5

    sys.setswitchinterval(args.switch_interval)
    session = zenoh.open(zenoh.Config.from_json5(zenoh_config_json5("peer", listen=[])))
    sub = session.declare_subscriber("bench/**", lambda _sample: None)  # a local subscriber: the put is routed
    payload = b"y" * 80  # about an ack's size

    def us_per_put() -> float:
        t0 = time.perf_counter()
        for i in range(args.puts):
            session.put(f"bench/r{i % 100}/ack", payload)
        return (time.perf_counter() - t0) / args.puts * 1e6

    us_per_put()  # warm the routes
    alone = [us_per_put() for _ in range(args.runs)]
    stop = threading.Event()

    def spin() -> None:
        x = 0
        while not stop.is_set():
            x += 1

    busy: list[float] = []
    for _ in range(args.runs):
        spinner = threading.Thread(target=spin)
        spinner.start()
        try:
            busy.append(us_per_put())
        finally:
            stop.set()
            spinner.join()
            stop.clear()
    sub.undeclare()
    session.close()
    a, b = statistics.median(alone), statistics.median(busy)
    print(f"switch interval {args.switch_interval * 1e3:g} ms, {args.puts} puts x {args.runs} runs (medians)")
    print(f"  alone:                     {a:8.1f} us a put")
    print(f"  with a busy Python thread: {b:8.1f} us a put ({b / a:.0f}x)")


if __name__ == "__main__":
    main()
