"""A* planning time on large costmaps against pyastar2d and scikit-image, same grids, same run.

Grids: 1000 x 1000 and 2000 x 2000 cells of 5 cm, random rectangles of occupied cells (seeded, 1 per 4000
cells, sides 2 to n/25 cells) on free space, inflated by services.planning.costmap.build_costmap (robot
radius 0.15 m, defaults otherwise); start and goal at opposite corners, the worst case for a heuristic
search. Every planner gets the same cost field, the step multiplier m = 1 + cost / 252 of the cell
entered (cost_weight 1), impassable where cost >= 253:

  ours octile       services.planning.astar.plan_cells, diagonals sqrt 2 m, no corner cutting (the planner)
  ours uniform      diagonals cost like straight steps, no corner cutting
  ours uniform cc   the same with corner cutting: pyastar2d's graph, so the costs must agree
  pyastar2d         astar_path(weights, start, goal, allow_diagonal=True); float32 weights m, inf blocked
  skimage           route_through_array(m, start, end, fully_connected=True, geometric=True): Dijkstra,
                    a step costs its length times the mean m of its two cells

One row per grid size, obstacle layout (--seeds) and planner. Times are medians (and minima: the machine
is shared) of --runs calls (skimage: --slow-runs) through each library's public function, after
a warm-up call (numba compile or cache load excluded), one core. "cost" is each path priced by the
planner's own model, in metres; "octile cost" prices every path by ours octile for comparison, "cuts"
counts its diagonal steps between two blocked cells. A missing baseline is reported and skipped.

    .venv/bin/python bench/bench_astar.py [--runs 5] [--slow-runs 3] [--sizes 1000 2000] [--seeds 0 1 2] [--cpu N]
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

from services.planning.astar import plan_cells, step_multipliers
from services.planning.costmap import Costmap, build_costmap
from services.planning.errors import NoPathError

RES = 0.05
RADIUS_M = 0.15
OCTILE_TARGET_MS = 250.0

# A planner: (costmap, start, goal) -> (path (n, 2) (row, col), cost in its own model in metres, expansions).
Planner = Callable[[Costmap, tuple[int, int], tuple[int, int]], tuple[np.ndarray, float, int | None]]


def make_costmap(n: int, seed: int) -> Costmap:
    rng = np.random.default_rng(seed)
    lo = np.full((n, n), -3.0, dtype=np.float32)
    for _ in range(n * n // 4000):
        r, c = rng.integers(0, n, 2)
        h, w = rng.integers(2, n // 25, 2)
        lo[r : r + h, c : c + w] = 3.0
    lo[:40, :40] = lo[-40:, -40:] = -3.0
    return build_costmap(lo, RES, 0.0, 0.0, RADIUS_M)


def ours(model: str, cut: bool) -> Planner:
    def run(cm: Costmap, s: tuple[int, int], g: tuple[int, int]) -> tuple[np.ndarray, float, int | None]:
        res = plan_cells(cm, s, g, cost_model=model, corner_cutting=cut, time_limit_s=None)  # type: ignore[arg-type]
        return res.cells, res.cost, res.expansions

    return run


def pyastar2d_planner() -> Planner | None:
    try:
        import pyastar2d
    except ImportError:
        print("pyastar2d not importable: skipped (.venv/bin/pip install pyastar2d)")
        return None
    cache: list[tuple[Costmap, np.ndarray]] = []

    def run(cm: Costmap, s: tuple[int, int], g: tuple[int, int]) -> tuple[np.ndarray, float, int | None]:
        if not cache or cache[0][0] is not cm:  # the weights are an input, like our costmap: built untimed
            w = step_multipliers(1.0).astype(np.float32)[cm.cost]
            w[w < 0.0] = np.inf
            cache[:] = [(cm, w)]
        path = pyastar2d.astar_path(cache[0][1], s, g, allow_diagonal=True)
        return np.asarray(path, dtype=np.int64), path_cost(cm, path, 1.0), None

    return run


def skimage_planner() -> Planner | None:
    try:
        from skimage.graph import route_through_array
    except ImportError:
        print("scikit-image not importable: skipped (.venv/bin/pip install scikit-image)")
        return None
    cache: list[tuple[Costmap, np.ndarray]] = []

    def run(cm: Costmap, s: tuple[int, int], g: tuple[int, int]) -> tuple[np.ndarray, float, int | None]:
        if not cache or cache[0][0] is not cm:
            m = step_multipliers(1.0)[cm.cost]
            m[m < 0.0] = np.inf
            cache[:] = [(cm, m)]
        path, cost = route_through_array(cache[0][1], s, g, fully_connected=True, geometric=True)
        return np.asarray(path, dtype=np.int64), float(cost) * RES, None

    return run


def path_cost(cm: Costmap, path: np.ndarray, diag_len: float) -> float:
    """A path priced by our model (diagonal length diag_len), in float64, metres."""
    p = np.asarray(path, dtype=np.int64)
    step = np.diff(p, axis=0)
    diag = (step[:, 0] != 0) & (step[:, 1] != 0)
    m = step_multipliers(1.0)[cm.cost[p[1:, 0], p[1:, 1]]]
    return float((np.where(diag, diag_len, 1.0) * m).sum()) * RES


def corner_cuts(cm: Costmap, path: np.ndarray) -> int:
    p = np.asarray(path, dtype=np.int64)
    step = np.diff(p, axis=0)
    diag = (step[:, 0] != 0) & (step[:, 1] != 0)
    a, b = p[:-1][diag], p[1:][diag]
    ok = cm.passable()
    return int((~(ok[a[:, 0], b[:, 1]] & ok[b[:, 0], a[:, 1]])).sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--slow-runs", type=int, default=3, help="runs of scikit-image (a Dijkstra, seconds a call)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 2000])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="obstacle layouts")
    ap.add_argument("--cpu", type=int, default=None, help="CPU to pin to (default: the lowest allowed)")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0)) if args.cpu is None else args.cpu})

    planners: list[tuple[str, Planner, int]] = [
        ("ours octile", ours("octile", False), args.runs),
        ("ours uniform", ours("uniform", False), args.runs),
        ("ours uniform cc", ours("uniform", True), args.runs),
    ]
    if (p := pyastar2d_planner()) is not None:
        planners.append(("pyastar2d", p, args.runs))
    if (p := skimage_planner()) is not None:
        planners.append(("skimage", p, args.slow_runs))
    t0 = time.perf_counter()
    small = make_costmap(100, 0)
    for _, plan, _ in planners:
        plan(small, (5, 5), (94, 94))
    print(f"warm-up (compile or cache load): {time.perf_counter() - t0:.1f} s; NUMBA_NUM_THREADS="
          f"{os.environ['NUMBA_NUM_THREADS']}, pinned to CPU {sorted(os.sched_getaffinity(0))}\n")  # fmt: skip

    head = (f"{'grid':<9} {'seed':>4} {'planner':<16} {'ms med':>8} {'ms min':>8} {'x pyastar2d':>11} "
            f"{'expansions':>11} {'cost m':>11} {'octile cost m':>13} {'cuts':>5}")  # fmt: skip
    print(head)
    print("-" * len(head))
    verdicts = []
    for n in args.sizes:
        worst_octile = 0.0
        for seed in args.seeds:
            t0 = time.perf_counter()
            cm = make_costmap(n, seed)
            t_cm = time.perf_counter() - t0
            s, g = (5, 5), (n - 6, n - 6)
            rows = {}
            for name, plan, runs in planners:
                times, out = [], None
                try:
                    for _ in range(runs):
                        t0 = time.perf_counter()
                        out = plan(cm, s, g)
                        times.append(time.perf_counter() - t0)
                except NoPathError as exc:
                    print(f"{n:<9} {seed:>4} {name:<16} no path ({exc.expansions:,} expansions)")
                    continue
                assert out is not None
                rows[name] = (statistics.median(times) * 1e3, min(times) * 1e3, *out)
            base = rows.get("pyastar2d", (math.nan,))[0]
            for name, (ms, ms_min, path, cost, exp) in rows.items():
                exp_s = f"{exp:,}" if exp is not None else "-"
                octile = path_cost(cm, path, math.sqrt(2.0))
                print(f"{n:<9} {seed:>4} {name:<16} {ms:8.1f} {ms_min:8.1f} {ms / base:11.2f} {exp_s:>11} "
                      f"{cost:11.4f} {octile:13.4f} {corner_cuts(cm, path):5d}")  # fmt: skip
            print(f"{'':<14} (costmap build {t_cm * 1e3:.0f} ms, {cm.passable().mean():.0%} of cells passable)")
            if "pyastar2d" in rows and "ours uniform cc" in rows:
                ms_u, _, _, c_u, _ = rows["ours uniform cc"]
                ms_p, _, _, c_p, _ = rows["pyastar2d"]
                verdicts.append(f"{n}x{n} seed {seed}: uniform cc {ms_u:.0f} ms vs pyastar2d {ms_p:.0f} ms "
                                f"({'ok' if ms_u <= ms_p else 'SLOWER'}), cost {c_u:.6f} vs {c_p:.6f} m "
                                f"(rel diff {abs(c_u - c_p) / c_p:.1e})")  # fmt: skip
            if "ours octile" in rows:
                worst_octile = max(worst_octile, rows["ours octile"][0])
        ok = "ok" if worst_octile < OCTILE_TARGET_MS else "MISSED"
        verdicts.append(f"{n}x{n}: octile worst median over seeds {worst_octile:.0f} ms, "
                        f"target < {OCTILE_TARGET_MS:.0f} ms ({ok})")  # fmt: skip
    print()
    print("\n".join(verdicts))


if __name__ == "__main__":
    main()
