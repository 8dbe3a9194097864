"""Readings per second of the IR and fused kernels against the conventional sonar kernel, and the quality
tables of the fusion scenarios (tests/integration/test_fusion_quality.py, fusion_experiment.py).

Kernels: 5 cm cells, random poses in a 20 x 20 m area with random headings, one core, medians of several
runs after a warm-up compile. The sonar halting kernel (services.mapper.update.integrate_readings) runs at
typical ranges (0.5-4 m) and at IR ranges (0.15-0.8 m); the IR ray model at 0.1-0.8 m (20% no echo); the
fused and cleared-axis kernels at 0.15-0.8 m with the sigma of inverse-variance fusion. Each kernel is run
as one call for the whole batch and in calls of 8 readings (one scan's IR pairs).

Quality, sonar only vs fused from the same scans, 5 and 10 cm cells, per seed and the median over seeds;
every fusion on the halting model, and sonar only, independent and gated on the conventional cone model
(docs/algorithms.md §2.5) for comparison; the broken fusions last. The simulated sonar hears corners and edges
(clients/sim/sonar.py), which is how the wide beam narrows doorways:

- the corridor patrol (clients/sim/fusion_corridor.py: doorways passed, never entered; people stepping out
  of the offices), every sensor at every scan (10 Hz, as the test), every reading integrated;
- the same with the P3-DX's own timing (sonars one per ring per 40 ms, IR every 40 ms): every reading,
  and only those the rate limit of docs/algorithms.md §2.6 counts (one per sensor per cell of travel);
- the office (fusion_world.py: drives through every doorway, dark and glass walls), seed 0, 5 cm.

    .venv/bin/python bench/bench_fusion.py [--runs 5] [--readings 20000] [--seeds 0,1,2] [--no-kernels]
                                           [--no-quality]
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
from typing import TYPE_CHECKING

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.mapper.sensor_fusion import inverse_variance, sigma_ir, sigma_sonar
from services.mapper.kernels_ir import IRModelParams, integrate_cleared, integrate_fused, integrate_ir
from services.mapper.sensor_model import SonarModelParams
from services.mapper.tiles import TileMap
from services.mapper.update import integrate_readings

if TYPE_CHECKING:
    from clients.sim.fusion_corridor import SensorTiming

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


def _corridor_tables(seeds: list[int], timing: SensorTiming, rate_limit: bool, per_seed: bool) -> None:
    from clients.sim.fusion_corridor import simulate_corridor
    from tests.integration.fusion_experiment import format_table, median_table, quality_table

    runs = {seed: simulate_corridor(seed, laps=2.0, timing=timing) for seed in seeds}
    for res in (0.05, 0.1):
        tables = []
        for seed, run in runs.items():
            t0 = time.perf_counter()
            _, masks, table = quality_table(run, res, rate_limit=rate_limit)
            tables.append(table)
            if per_seed:
                print(f"\n{timing} timing, seed {seed}, {res * 100:.0f} cm: {len(run.arrays.stamp_ns)} scans, "
                      f"{int(masks.doorway.sum())} doorway cells, {int(masks.wall_band.sum())} wall-band cells; "
                      f"mapped {len(table)} ways in {time.perf_counter() - t0:.1f} s")  # fmt: skip
                print(format_table(table))
        limit = ", rate limit of 2.6" if rate_limit else ", every reading"
        print(f"\n== median over seeds {seeds}: corridor, {timing} timing{limit}, {res * 100:.0f} cm")
        print(format_table(median_table(tables)))


def bench_quality(seeds: list[int]) -> None:
    from clients.sim.fusion_world import simulate_run
    from tests.integration.fusion_experiment import format_table, quality_table

    print("\nquality: corridor patrol past doorways (fusion_corridor), 2 laps, people stepping out of offices")
    _corridor_tables(seeds, "all", rate_limit=False, per_seed=True)
    print("\nquality: the same corridor with the P3-DX's timing (sonars in turn, IR every scan at 25 Hz)")
    _corridor_tables(seeds, "p3dx", rate_limit=False, per_seed=False)
    _corridor_tables(seeds, "p3dx", rate_limit=True, per_seed=False)
    t0 = time.perf_counter()
    run = simulate_run(0, laps=2.0)
    t_sim = time.perf_counter() - t0
    _, masks, table = quality_table(run, 0.05)
    n = len(run.arrays.stamp_ns)
    print(f"\nquality: fusion office, seed 0, 2 laps, {n} scans x 24 sensors, people walking; "
          f"simulated in {t_sim:.1f} s, mapped {len(table)} ways in {time.perf_counter() - t0 - t_sim:.1f} s; "
          f"{int(masks.doorway.sum())} doorway cells, {int(masks.wall_band.sum())} wall-band cells")  # fmt: skip
    print(format_table(table))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--readings", type=int, default=20000)
    ap.add_argument("--seeds", default="0,1,2", help="seeds of the corridor runs (comma-separated)")
    ap.add_argument("--no-kernels", action="store_true")
    ap.add_argument("--no-quality", action="store_true")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    if not args.no_kernels:
        bench_kernels(args.runs, args.readings)
    if not args.no_quality:
        bench_quality([int(v) for v in args.seeds.split(",")])


if __name__ == "__main__":
    main()
