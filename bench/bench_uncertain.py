"""Readings per second of the position-uncertainty update against the conventional halting kernel, same run.

One core (NUMBA_NUM_THREADS=1, pinned), 30 deg cone, r_min 0.15 m, r_max 5 m, ranges 4 m (full) or uniform
in [0.5, 4] m, random poses in a 20 x 20 m area, at 0.25 m and 5 cm cells. Sensor covariances: sigma_xy
uniform in [0.05, 0.2] m (--sigma-xy) per axis with correlation in [-0.5, 0.5], sigma_theta uniform in
[1, 3] deg. Every implementation runs through its public wrapper, one call per batch, on a map with its
tiles allocated; medians of several runs after a warm-up compile. "x slower" is conventional readings/s
over the row's.

    .venv/bin/python bench/bench_uncertain.py [--runs 5] [--readings 4000] [--soft-readings 200]
                                              [--sigma-xy 0.05 0.2]
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.mapper.sensor_model import SonarModelParams
from services.mapper.tiles import TileMap
from services.mapper.update import integrate_readings
from services.mapper.update_uncertain import integrate_readings_uncertain

BEAM = math.radians(30.0)
RMIN, RMAX = 0.15, 5.0
AREA = 10.0
PARAMS = SonarModelParams()
# (label, model, ordering); None = the conventional halting kernel.
IMPLS: tuple[tuple[str, str | None, str], ...] = (
    ("conventional halting", None, "hard"),
    ("uncertainty, hard", "uncertainty", "hard"),
    ("uncertainty, soft", "uncertainty", "soft"),
    ("uncertainty, soft_pblk", "uncertainty", "soft_pblk"),
    ("case4", "case4", "hard"),
)


def make_readings(
    n: int, full_range: bool, seed: int, sigma_xy: tuple[float, float] = (0.05, 0.2)
) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = np.c_[rng.uniform(-AREA, AREA, n), rng.uniform(-AREA, AREA, n), rng.uniform(-math.pi, math.pi, n)]
    lo, hi = sigma_xy
    sig = np.c_[rng.uniform(lo, hi, n), rng.uniform(lo, hi, n), np.radians(rng.uniform(1.0, 3.0, n))]
    covs = np.zeros((n, 3, 3))
    covs[:, [0, 1, 2], [0, 1, 2]] = sig**2
    covs[:, 0, 1] = covs[:, 1, 0] = rng.uniform(-0.5, 0.5, n) * sig[:, 0] * sig[:, 1]
    ranges = np.full(n, 4.0) if full_range else rng.uniform(0.5, 4.0, n)
    return {"poses": poses, "covs": covs, "ranges": ranges}


def fresh_map(res: float) -> TileMap:
    tm = TileMap(res)
    lim = round((AREA + 6.0) / res)
    tm.window(-lim, -lim, lim, lim)  # allocate every tile first: time the update, not first-touch zeroing
    return tm


def run(res: float, model: str | None, ordering: str, rd: dict[str, np.ndarray]) -> tuple[float, int]:
    tm = fresh_map(res)
    n = rd["ranges"].shape[0]
    echo = np.ones(n, dtype=bool)
    t0 = time.perf_counter()
    if model is None:
        cells = integrate_readings(tm, "halting", rd["poses"], rd["ranges"], echo, BEAM, RMIN, RMAX, PARAMS)
    else:
        cells = integrate_readings_uncertain(
            tm, model, rd["poses"], rd["covs"], rd["ranges"], echo, BEAM, RMIN, RMAX, PARAMS,  # type: ignore[arg-type]
            ordering=ordering,  # type: ignore[arg-type]
        )  # fmt: skip
    return time.perf_counter() - t0, cells


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--readings", type=int, default=4000)
    ap.add_argument("--soft-readings", type=int, default=200, help="readings for the soft orders at 5 cm")
    ap.add_argument("--sigma-xy", type=float, nargs=2, default=(0.05, 0.2), metavar=("LO", "HI"),
                    help="range of the position standard deviations (m), drawn per axis")  # fmt: skip
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

    t0 = time.perf_counter()
    warm = make_readings(20, True, 0)
    for res in (0.25, 0.05):
        for _, model, ordering in IMPLS:
            run(res, model, ordering, warm)
    print(
        f"warm-up (compile or cache load): {time.perf_counter() - t0:.1f} s; NUMBA_NUM_THREADS="
        f"{os.environ['NUMBA_NUM_THREADS']}, pinned to CPU {sorted(os.sched_getaffinity(0))}"
    )
    print(
        f"cone {math.degrees(BEAM):.0f} deg, r_min {RMIN} m, r_max {RMAX} m, "
        f"sigma_xy U[{args.sigma_xy[0]}, {args.sigma_xy[1]}] m, "
        f"sigma_theta U[1, 3] deg; medians of {args.runs} runs\n"
    )
    header = (
        f"{'cells':<6} {'ranges':<12} {'implementation':<24} {'readings/s':>11} {'cells/reading':>14} "
        f"{'x slower':>9}"
    )
    print(header)
    print("-" * len(header))
    for res in (0.25, 0.05):
        for full in (True, False):
            label = "4 m (full)" if full else "U[0.5, 4] m"
            base = 0.0
            for name, model, ordering in IMPLS:
                soft = ordering != "hard" and res < 0.1
                rd = make_readings(args.soft_readings if soft else args.readings, full, 1, tuple(args.sigma_xy))
                n = rd["ranges"].shape[0]
                times, cells = [], 0
                for _ in range(args.runs):
                    dt, cells = run(res, model, ordering, rd)
                    times.append(dt)
                rate = n / statistics.median(times)
                base = rate if model is None else base
                print(f"{res * 100:>3.0f} cm {label:<12} {name:<24} {rate:>11,.0f} {cells / n:>14,.0f} "
                      f"{base / rate:>8.1f}x")  # fmt: skip
            print()


if __name__ == "__main__":
    main()
