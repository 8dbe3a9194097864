"""Readings per second of the IR and fused kernels against the conventional sonar kernel, and the quality
table of the fusion scenario (tests/integration/test_fusion_quality.py).

Kernels: 5 cm cells, random poses in a 20 x 20 m area with random headings, one core, medians of several
runs after a warm-up compile. The sonar halting kernel (services.mapper.update.integrate_readings) runs at
typical ranges (0.5-4 m) and at IR ranges (0.15-0.8 m); the IR ray model at 0.1-0.8 m (20% no echo); the
fused and cleared-axis kernels at 0.15-0.8 m with the sigma of inverse-variance fusion. Each kernel is run
as one call for the whole batch and in calls of 8 readings (one scan's IR pairs).

Quality: one simulated run of the fusion office (2 laps, people walking), mapped sonar only and fused.

    .venv/bin/python bench/bench_fusion.py [--runs 5] [--readings 20000] [--no-quality]
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.mapper.fusion import inverse_variance, sigma_ir, sigma_sonar
from services.mapper.kernels_ir import IRModelParams, integrate_cleared, integrate_fused, integrate_ir
from services.mapper.sensor_model import SonarModelParams
from services.mapper.tiles import TileMap
from services.mapper.update import integrate_readings

RES = 0.05
SONAR_BEAM, IR_BEAM = math.radians(30.0), math.radians(4.0)
AREA = 10.0
PARAMS = SonarModelParams()
IR_PARAMS = IRModelParams()

Kernel = Callable[[TileMap, slice], int]


def readings(n: int, lo: float, hi: float, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = np.c_[rng.uniform(-AREA, AREA, n), rng.uniform(-AREA, AREA, n), rng.uniform(-math.pi, math.pi, n)]
    r = rng.uniform(lo, hi, n)
    xhat, sig = inverse_variance(r, sigma_sonar(r), r + rng.normal(0.0, 0.005, n), sigma_ir(r))
    return {"poses": poses, "ranges": r, "echo": rng.random(n) < 0.8, "xhat": xhat, "sig": sig,
            "clear": r + rng.uniform(0.05, 0.3, n)}  # fmt: skip


def kernels(rd: dict[str, np.ndarray]) -> dict[str, Kernel]:
    p, r, ones = rd["poses"], rd["ranges"], np.ones(len(rd["ranges"]), dtype=bool)

    def sonar(tm: TileMap, s: slice) -> int:
        return integrate_readings(tm, "halting", p[s], r[s], ones[s], SONAR_BEAM, 0.15, 5.0, PARAMS)

    def ir(tm: TileMap, s: slice) -> int:
        return integrate_ir(tm, p[s], r[s], rd["echo"][s], 0.8, IR_PARAMS)

    def fused(tm: TileMap, s: slice) -> int:
        return integrate_fused(tm, p[s], rd["xhat"][s], rd["sig"][s], SONAR_BEAM, IR_BEAM, 0.15, 5.0, PARAMS)

    def cleared(tm: TileMap, s: slice) -> int:
        return integrate_cleared(tm, p[s], r[s], SONAR_BEAM, IR_BEAM, rd["clear"][s], 0.15, 5.0, PARAMS)

    return {"sonar halting": sonar, "IR ray model": ir, "fused (8.4 b)": fused, "cleared IR axis": cleared}


def timed(kernel: Kernel, n: int, per_call: int | None) -> tuple[float, int]:
    tm = TileMap(RES)
    kernel(tm, slice(0, n))  # allocate the tiles first: time the update, not first-touch zeroing
    tm = TileMap.from_arrays(RES, {k: np.zeros_like(v) for k, v in tm.to_arrays().items()}, tm.tile_cells)
    step = per_call or n
    t0 = time.perf_counter()
    cells = sum(kernel(tm, slice(lo, lo + step)) for lo in range(0, n, step))
    return time.perf_counter() - t0, cells


def bench_kernels(runs: int, n: int) -> None:
    t0 = time.perf_counter()
    warm = readings(64, 0.15, 0.8, 0)
    for k in kernels(warm).values():
        k(TileMap(RES), slice(0, 64))
    print(f"warm-up (compile or cache load): {time.perf_counter() - t0:.1f} s; "
          f"NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}; medians of {runs} runs, {n} readings\n")  # fmt: skip
    head = f"{'kernel':<17} {'ranges m':<10} {'calls':<9} {'readings/s':>11} {'cells/reading':>14}"
    print(head)
    print("-" * len(head))
    cases = [("sonar halting", (0.5, 4.0)), ("sonar halting", (0.15, 0.8)), ("IR ray model", (0.1, 0.8)),
             ("fused (8.4 b)", (0.15, 0.8)), ("cleared IR axis", (0.15, 0.8))]  # fmt: skip
    for name, (lo, hi) in cases:
        ks = kernels(readings(n, lo, hi, 1))
        for per_call, label in ((None, "1 batch"), (8, "8/call")):
            res = [timed(ks[name], n, per_call) for _ in range(runs)]
            dt = statistics.median(r[0] for r in res)
            print(f"{name:<17} {lo:.2f}-{hi:.2f}  {label:<9} {n / dt:11,.0f} {res[0][1] / n:14.1f}")


def bench_quality() -> None:
    from tests.integration.test_fusion_quality import format_table, quality_table, simulate_run

    t0 = time.perf_counter()
    run = simulate_run(0, laps=2.0)
    t_sim = time.perf_counter() - t0
    _, masks, table = quality_table(run)
    n = len(run.arrays.stamp_ns)
    print(f"\nquality: fusion office, seed 0, 2 laps, {n} scans x 24 sensors, people walking; "
          f"simulated in {t_sim:.1f} s, mapped 6 ways in {time.perf_counter() - t0 - t_sim:.1f} s; "
          f"{int(masks.doorway.sum())} doorway cells, {int(masks.wall_band.sum())} wall-band cells")  # fmt: skip
    print(format_table(table))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--readings", type=int, default=20000)
    ap.add_argument("--no-quality", action="store_true")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    bench_kernels(args.runs, args.readings)
    if not args.no_quality:
        bench_quality()


if __name__ == "__main__":
    main()
