"""Assembly cost per scan as a share of the update cost (docs/algorithms.md §10; issue: local/global maps).

Feeds recorded scans (8 robots in the office world, P3-DX rings, localised poses, interleaved) to
one MapperService per setting and times the jitted sensor-model update into the robots' local grids
and the assembly of their increments into the global map (fixed-point diff, contribution, global
sum, versions, scrolling), per scan, each as the median of several runs on one core. The mapper
integrates and fuses a robot's consecutive scans of a batch together (the sums are exact, so this
equals fusing after every scan).

    .venv/bin/python bench/bench_assembly.py [--scans 4000] [--runs 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    from clients.sim.robot import SimRobot
    from services.mapper.service import MapperService, MapperSettings
    from services.runtime.observation import Observation

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scans", type=int, default=4000)
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {0})

    robots = 8
    per = args.scans // robots
    streams = []
    for k in range(robots):
        sim = SimRobot(f"r{k}", "office", route=k % 3, sensors="p3dx16", map_id="m", seed=k, rate_hz=10.0,
                       start_index=k, localiser_sigma=(0.01, 0.0025))
        cfg = sim.config()
        streams.append([Observation(0, f"r{k}", "m", cfg, sim.next_scan()) for _ in range(per)])
    obs = [o for group in zip(*streams, strict=True) for o in group]

    class Timed(MapperService):
        update_s = 0.0
        fuse_s = 0.0

        def _integrate_sonar(self, *a: Any, **kw: Any) -> None:
            t = time.perf_counter()
            super()._integrate_sonar(*a, **kw)
            self.update_s += time.perf_counter() - t

        def _integrate_scan(self, *a: Any, **kw: Any) -> None:
            t = time.perf_counter()
            super()._integrate_scan(*a, **kw)
            self.update_s += time.perf_counter() - t

        def _fuse(self, *a: Any, **kw: Any) -> None:
            t = time.perf_counter()
            super()._fuse(*a, **kw)
            Timed.fuse_s += time.perf_counter() - t

    print(f"{len(obs)} scans, {robots} robots, office world, median of {args.runs} runs, one core")
    print(f"{'setting':<34} {'update us/scan':>14} {'assembly us/scan':>16} {'share':>6} {'total scans/s':>13}")
    settings = {
        "halting, map = local 0.05 m": MapperSettings(),
        "halting, map 0.10 m from 0.05 m": MapperSettings(resolution_m=0.10, local_resolution_m=0.05),
        "simplified, 0.05 m": MapperSettings(model="simplified"),
        "uncertainty, 0.05 m": MapperSettings(model="uncertainty"),
    }
    for name, cfg in settings.items():
        warm = Timed(cfg)
        warm.apply(obs[:200])
        ups, fus, tot = [], [], []
        for _ in range(args.runs):
            Timed.fuse_s = 0.0
            svc = Timed(cfg)
            t = time.perf_counter()
            svc.apply(obs)
            tot.append(time.perf_counter() - t)
            ups.append(svc.update_s)
            fus.append(Timed.fuse_s)
        up, fu, to = (float(np.median(v)) for v in (ups, fus, tot))
        n = len(obs)
        print(f"{name:<34} {up / n * 1e6:14.1f} {fu / n * 1e6:16.1f} {fu / up:6.2f} {n / to:13.0f}", flush=True)


if __name__ == "__main__":
    main()
