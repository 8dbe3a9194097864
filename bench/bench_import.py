"""``sonarmap import``'s reading and grouping: Range messages/s on one core, excluding the server.

Writes a bag per format from a simulated P3-DX run (16 Range messages and one Odometry per firing, the
mounts on /tf_static), then times, best of ``--repeats``:

- baseline: rosbags alone, AnyReader over every message and ``deserialize`` of each (no conversion);
- import: ``read_bags`` + ``plan_firings`` (deserialise, mounts from tf, sort, group into firings,
  interpolate poses, no-echo conversion): everything ``sonarmap import`` does before sending.

    .venv/bin/python bench/bench_import.py [--firings 2000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clients.ros.bag_reader import RANGE_TYPE, ReadSettings, read_bags  # noqa: E402
from clients.ros.firings import plan_firings  # noqa: E402
from clients.sim.robot import SimRobot  # noqa: E402
from tests.rosbag_maker import FORMATS, write_bag  # noqa: E402

TARGET_RANGE_PER_S = 20_000


def baseline_s(path: Path) -> tuple[float, int]:
    """rosbags alone: read and deserialise every message; (seconds, Range messages)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    started = time.perf_counter()
    n_range = 0
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            n_range += conn.msgtype == RANGE_TYPE
    return time.perf_counter() - started, n_range


def import_s(path: Path) -> tuple[float, int]:
    started = time.perf_counter()
    settings = ReadSettings()
    contents = read_bags([path], settings)
    plan = plan_firings(contents, settings)
    elapsed = time.perf_counter() - started
    assert plan.firings, "no firing"
    return elapsed, len(contents.readings)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--firings", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    sim = SimRobot("bench", "office", route=0, sensors="p3dx16", seed=3, localiser_sigma=(0.01, 0.0025))
    config, scans = sim.config(), [sim.next_scan() for _ in range(args.firings)]
    tmp = Path(tempfile.mkdtemp(prefix="bench-import-"))
    ok = True
    try:
        print(f"{args.firings} firings x {len(config.sensors)} Range messages (+1 Odometry each), best of "
              f"{args.repeats}; one process, one thread")
        for fmt in FORMATS:
            (tmp / fmt).mkdir()
            path = write_bag(tmp / fmt, fmt, config, scans)
            base = min(baseline_s(path) for _ in range(args.repeats))
            ours = min(import_s(path) for _ in range(args.repeats))
            base_rate, ours_rate = base[1] / base[0], ours[1] / ours[0]
            ok &= ours_rate >= TARGET_RANGE_PER_S
            verdict = "met" if ours_rate >= TARGET_RANGE_PER_S else "MISSED"
            print(f"{fmt:8s} baseline (rosbags deserialise only) {base_rate:9,.0f} Range msg/s ({base[0]:.2f} s); "
                  f"import read+group {ours_rate:9,.0f} Range msg/s ({ours[0]:.2f} s), {ours_rate / base_rate:.2f}x "
                  f"of the baseline's rate; target {TARGET_RANGE_PER_S:,}/s {verdict}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
