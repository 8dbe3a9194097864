"""The mapper alone: scans per second of MapperService.apply on one core, and where the time goes.

Recorded scans of ``--robots`` simulated robots (office world, P3-DX rings, 16 Hz, random-walk pose
tracking as the simulator's configs ask; with ``--localised`` each scan carries the robot's pose and its
covariance from a localiser instead, as in bench/bench_topology.py), interleaved robot by robot as a busy
ingest releases them, applied in batches of ``--batch`` (the mapper takes up to MapperSettings.batch_max
queued observations at once). Printed per batch size (medians of ``--runs``): scans/s, the time per scan,
and the part of it spent fusing into the global map (MapperService's assembly counter) with its share; the
rest is the sensor-model kernels and the Python around them (pose tracking, the rate limit, bookkeeping).
Small batches fuse each robot's increment once per scan, large ones once per several scans.

    .venv/bin/python bench/bench_mapper.py [--robots 125] [--scans-per-robot 48] [--batch 64,512] [--runs 3]
                                  [--models uncertainty,halting] [--localised] [--passes]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    from clients.sim.robot import SimRobot
    from services.mapper.service import MapperService, MapperSettings
    from services.runtime.observation import Observation

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", type=int, default=125)
    parser.add_argument("--scans-per-robot", type=int, default=48)
    parser.add_argument("--batch", default="64,512")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--models", default="uncertainty,halting",
                        help="sensor models to compare in the same run (default: %(default)s; the first is the "
                             "default)")
    parser.add_argument("--localised", action="store_true",
                        help="robots report their pose and its covariance with every scan (a localiser, as in "
                             "bench/bench_topology.py) instead of odometry alone")
    parser.add_argument("--passes", action="store_true",
                        help="also print the median time of each of a fusion's two passes (the increment, "
                             "_take_increment_q; the sums, _add_block_pair) and its box in cells")
    args = parser.parse_args()
    passes: dict[str, list[float]] = {"take": [], "add": [], "cells": []}
    if args.passes:
        from services.mapper import kernels_assembly

        def timed(name: str, fn: Any, cells_arg: int | None) -> Any:
            def wrapper(*a: Any) -> Any:
                t = time.perf_counter()
                out = fn(*a)
                passes[name].append(time.perf_counter() - t)
                if cells_arg is not None:
                    passes["cells"].append(a[cells_arg].size)
                return out
            return wrapper

        # The wrappers call them through the module, so wrapping its attributes times every fusion.
        kernels_assembly._take_increment_q = timed("take", kernels_assembly._take_increment_q, 10)
        kernels_assembly._add_block_pair = timed("add", kernels_assembly._add_block_pair, None)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

    streams = []
    for k in range(args.robots):
        sim = SimRobot(f"r{k}", "office", route=k % 3, sensors="p3dx16", seed=k, rate_hz=16.0, start_index=k,
                       localiser_sigma=(0.01, 0.0025) if args.localised else None)
        cfg = sim.config().model_copy(update={"robot_id": f"r{k}", "map_id": "m"})
        streams.append([Observation(0, f"r{k}", "m", cfg, sim.next_scan()) for _ in range(args.scans_per_robot)])
    obs = [streams[k][i] for i in range(args.scans_per_robot) for k in range(args.robots)]
    warm = min(200, len(obs) // 4)

    def run(batch: int, model: str) -> tuple[float, float, float]:
        m = MapperService(MapperSettings(model=model))  # type: ignore[arg-type]
        m.apply(obs[:warm])  # compile or load the kernels, allocate the first tiles
        a0 = m.integrator.assembly_seconds_total
        t0 = time.perf_counter()
        for i in range(warm, len(obs), batch):
            m.apply(obs[i : i + batch])
        wall = time.perf_counter() - t0
        n = len(obs) - warm
        return n / wall, (m.integrator.assembly_seconds_total - a0) / n, wall / n

    kind = "localised (pose_covariance)" if args.localised else "odometry only"
    print(f"{args.robots} robots x {args.scans_per_robot} scans, {kind}, interleaved; one core;"
          f" medians of {args.runs} runs")
    print(f"{'model':>12} {'batch':>6} {'scans/s':>9} {'us/scan':>8} {'assembly us':>12} {'share':>6}")
    for batch in (int(b) for b in args.batch.split(",")):
        for model in args.models.split(","):
            runs = [run(batch, model) for _ in range(args.runs)]
            rate = statistics.median(r[0] for r in runs)
            per = statistics.median(r[2] for r in runs) * 1e6
            asm = statistics.median(r[1] for r in runs) * 1e6
            print(f"{model:>12} {batch:6d} {rate:9,.0f} {per:8.1f} {asm:12.1f} {asm / per:6.2f}", flush=True)
            if args.passes:
                take, add, cells = (statistics.median(passes[k]) for k in ("take", "add", "cells"))
                print(f"{'':>12} fusion passes (medians of {len(passes['take'])}): increment {take * 1e6:.1f} us, "
                      f"sums {add * 1e6:.1f} us, box {cells:,.0f} cells", flush=True)
                for v in passes.values():
                    v.clear()


if __name__ == "__main__":
    main()
