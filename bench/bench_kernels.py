"""Readings per second of the update kernels on one core, against numpy implementations of the same models.

5 cm cells, 30 deg cone, r_min 0.15 m, r_max 5 m, readings from random poses in a 20 x 20 m area with
random headings, either all at full range (4 m) or with ranges uniform in [0.5, 4] m. The kernels run
through the public wrapper (one call for the whole batch, plus a row with 16-reading calls, one sonar ring
per call as the mapper does); the numpy baselines update a dense float32 grid one reading at a time,
vectorised over the reading's cells, with the same model (docs/sensor_model.md: cell extents, sparse
prior, empty-region lambda, band-only recursion via cumulative products and sums). Medians of several
runs after a warm-up compile.

    .venv/bin/python bench/bench_kernels.py [--runs 7] [--readings 20000] [--numpy-readings 300]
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

from services.mapper.sensor_model import SonarModelParams
from services.mapper.tiles import TileMap
from services.mapper.update import Model, integrate_readings

RES = 0.05
BEAM = math.radians(30.0)
RMIN, RMAX = 0.15, 5.0
AREA = 10.0  # poses in [-AREA, AREA]^2
PARAMS = SonarModelParams()
MODELS: tuple[Model, ...] = ("halting", "simplified")


def make_readings(n: int, full_range: bool, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = np.c_[rng.uniform(-AREA, AREA, n), rng.uniform(-AREA, AREA, n), rng.uniform(-math.pi, math.pi, n)]
    ranges = np.full(n, 4.0) if full_range else rng.uniform(0.5, 4.0, n)
    return {"poses": poses, "ranges": ranges}


def run_kernel(
    model: Model, rd: dict[str, np.ndarray], per_call: int | None = None
) -> tuple[float, int, TileMap]:
    tm = TileMap(RES)
    # Allocate the tiles first so the timing is of the update, not of first-touch zeroing.
    integrate_readings(
        tm,
        model,
        rd["poses"],
        rd["ranges"],
        np.zeros(len(rd["ranges"]), bool),
        BEAM,
        RMIN,
        RMAX,
        SonarModelParams(no_echo="free"),
    )
    tm = TileMap.from_arrays(RES, {k: np.zeros_like(v) for k, v in tm.to_arrays().items()}, tm.tile_cells)
    n = len(rd["ranges"])
    step = per_call or n
    echo = np.ones(n, dtype=bool)
    t0 = time.perf_counter()
    cells = 0
    for lo in range(0, n, step):
        cells += integrate_readings(
            tm,
            model,
            rd["poses"][lo : lo + step],
            rd["ranges"][lo : lo + step],
            echo[lo : lo + step],
            BEAM,
            RMIN,
            RMAX,
            PARAMS,
        )
    return time.perf_counter() - t0, cells, tm


# --- numpy baselines (dense grid; cell (ix, iy) at grid[iy - OY, ix - OX]) ------------------------------

OX = OY = -round((AREA + 5.0) / RES)
SIDE = -2 * OX


_E_MAX = RES / math.sqrt(2.0)


def _erfc_pos(z: np.ndarray) -> np.ndarray:
    """erfc(z), z >= 0 (Numerical Recipes' erfcc, as services/mapper/beam_model.py)."""
    t = 1.0 / (1.0 + 0.5 * z)
    p = np.full_like(z, 0.17087277)
    for c in (-0.82215223, 1.48851587, -1.13520398, 0.27886807, -0.18628806, 0.09678418, 0.37409196,
              1.00002368, -1.26551223):  # fmt: skip
        p = p * t + c
    return np.asarray(t * np.exp(np.minimum(-z * z + p, 0.0)))


def _phi(x: np.ndarray) -> np.ndarray:
    h = 0.5 * _erfc_pos(np.abs(x) / math.sqrt(2.0))
    return np.where(x >= 0.0, 1.0 - h, h)


def _cells(sx: float, sy: float, th: float, reach: float, hw: float) -> tuple[np.ndarray, ...]:
    """Footprint cells of one reading (centres within hw of the axis): rows, cols into the dense grid, r,
    |phi|, half extent e."""
    angs = [th - hw, th + hw] + [
        a
        for a in (0.0, 0.5 * math.pi, math.pi, -0.5 * math.pi, -math.pi)
        if abs(math.remainder(a - th, 2 * math.pi)) <= hw
    ]
    xs = [sx] + [sx + reach * math.cos(a) for a in angs]
    ys = [sy] + [sy + reach * math.sin(a) for a in angs]
    ix = np.arange(math.floor(min(xs) / RES) - 1, math.ceil(max(xs) / RES) + 1)
    iy = np.arange(math.floor(min(ys) / RES) - 1, math.ceil(max(ys) / RES) + 1)
    dx = (ix + 0.5) * RES - sx
    dy = ((iy + 0.5) * RES - sy)[:, None]
    c, s = math.cos(th), math.sin(th)
    dot = dx * c + dy * s
    crs = dy * c - dx * s
    r = np.sqrt(dx * dx + dy * dy)
    inside = (dot >= r * math.cos(hw)) & (r >= RMIN) & (r > 0.0) & (r <= reach)
    rows, cols = np.nonzero(inside)
    rr = r[rows, cols]
    e = 0.5 * RES * (np.abs(dx[cols]) + np.abs(dy[rows, 0])) / rr
    return rows + (iy[0] - OY), cols + (ix[0] - OX), rr, np.abs(np.arctan2(crs[rows, cols], dot[rows, cols])), e


def _free_weight(r: np.ndarray) -> np.ndarray:
    return np.asarray(np.clip((PARAMS.free_zero_m - r) / (PARAMS.free_zero_m - PARAMS.free_full_m), 0.0, 1.0))


def numpy_simplified(grid: np.ndarray, poses: np.ndarray, ranges: np.ndarray) -> int:
    p, total = PARAMS, 0
    half = 0.5 * BEAM
    for (sx, sy, th), rng in zip(poses, ranges, strict=True):
        rows, cols, r, phi, e = _cells(sx, sy, th, rng + _E_MAX, half)
        free = r + e < rng - p.sigma_r_m(rng)
        keep = free | (r - e <= rng)
        rows, cols, r, phi, free = rows[keep], cols[keep], r[keep], phi[keep], free[keep]
        g = np.maximum(0.0, 1.0 - (2.0 * phi / BEAM) ** 2)
        h = 1.0 - p.h_slope * r / RMAX
        delta = np.where(free, p.l_free * _free_weight(np.array(rng)), p.l_occ) * g * h
        grid[rows, cols] = np.clip(grid[rows, cols] + delta, -p.l_max, p.l_max)
        total += rows.size
    return total


def numpy_halting(grid: np.ndarray, poses: np.ndarray, ranges: np.ndarray) -> int:
    p, total = PARAMS, 0
    half = 0.5 * BEAM
    l0 = math.log(p.prior(RES) / (1.0 - p.prior(RES)))
    for (sx, sy, th), rng in zip(poses, ranges, strict=True):
        sig = p.sigma_r_m(rng)
        win = p.window_sigmas * sig
        hw = min(half + 2.0 / math.sqrt(3.0) * _E_MAX / max(rng - win - _E_MAX, RMIN, 0.5 * RES), 1.16)
        rows, cols, r, phi, e = _cells(sx, sy, th, rng + win + _E_MAX, hw)
        sd = e / r / math.sqrt(3.0)
        f = np.maximum(_phi((half - phi) / sd) - _phi((-half - phi) / sd), 0.0)
        a = p.b + (p.a0 - p.b) * f
        empty = (phi <= half) & (r + e < rng - win)
        band = ~empty & (phi <= np.minimum(half + 2.0 * sd, hw)) & (r + e >= rng - win) & (r - e <= rng + win)
        if not band.any():
            continue
        a_centre = p.b + (p.a0 - p.b) * np.exp(-0.5 * phi**2 * p.inv_sigma_phi2(BEAM))
        delta = np.where(empty, _free_weight(np.array(rng)) * np.log((1.0 - a_centre) / (1.0 - p.b)), 0.0)
        bi = np.nonzero(band)[0]
        bi = bi[np.lexsort((cols[bi], rows[bi], phi[bi], r[bi]))]
        ab = a[bi]
        occ = 1.0 / (1.0 + np.exp(-(grid[rows[bi], cols[bi]].astype(np.float64) + l0)))
        q = np.minimum(ab * occ + p.b * (1.0 - occ), p.q_max)
        w = (_phi((r[bi] + e[bi] - rng) / sig) - _phi((r[bi] - e[bi] - rng) / sig)) / (2.0 * e[bi])
        s = np.concatenate([[1.0], np.cumprod(1.0 - q)])
        t = w * q * s[:-1]
        ecum = np.concatenate([[0.0], np.cumsum(t)[:-1]])
        u = (t.sum() - np.cumsum(t)) / s[1:]
        num = ecum + s[:-1] * (ab * w + (1.0 - ab) * u)
        den = ecum + s[:-1] * (p.b * w + (1.0 - p.b) * u)
        delta[bi] = np.log(num / den)
        keep = empty | band
        grid[rows[keep], cols[keep]] = np.clip(grid[rows[keep], cols[keep]] + delta[keep], -p.l_max, p.l_max)
        total += int(keep.sum())
    return total


def timed_numpy(
    fn: Callable[[np.ndarray, np.ndarray, np.ndarray], int], rd: dict[str, np.ndarray]
) -> tuple[float, int, np.ndarray]:
    grid = np.zeros((SIDE, SIDE), dtype=np.float32)
    t0 = time.perf_counter()
    cells = fn(grid, rd["poses"], rd["ranges"])
    return time.perf_counter() - t0, cells, grid


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--readings", type=int, default=20000)
    ap.add_argument("--numpy-readings", type=int, default=300)
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

    t0 = time.perf_counter()
    warm = make_readings(50, True, 0)
    for model in MODELS:
        run_kernel(model, warm)
    print(
        f"warm-up (compile or cache load): {time.perf_counter() - t0:.1f} s; NUMBA_NUM_THREADS="
        f"{os.environ['NUMBA_NUM_THREADS']}, pinned to CPU {sorted(os.sched_getaffinity(0))}"
    )
    print(
        f"cells {RES * 100:.0f} cm, cone {math.degrees(BEAM):.0f} deg, r_min {RMIN} m, r_max {RMAX} m, "
        f"poses uniform in [-{AREA:.0f}, {AREA:.0f}]^2 m, headings uniform; medians of {args.runs} runs\n"
    )

    header = (
        f"{'model':<11} {'ranges':<12} {'implementation':<24} {'readings/s':>11} {'cells/reading':>14} "
        f"{'speed-up':>9}"
    )
    print(header)
    print("-" * len(header))
    fns = {"halting": numpy_halting, "simplified": numpy_simplified}
    impls = (("numba, 1 call", args.runs), ("numba, 16 per call", 3), ("numpy", 5))
    notes = []
    for full in (True, False):
        label = "4 m (full)" if full else "U[0.5, 4] m"
        rd = make_readings(args.readings, full, 1)
        rd_np = {k: v[: args.numpy_readings] for k, v in rd.items()}
        for model in MODELS:
            # Agreement of the two implementations on the numpy batch (tiles vs dense grid).
            _, _, tm = run_kernel(model, rd_np)
            _, _, dense = timed_numpy(fns[model], rd_np)
            diff = float(np.abs(tm.read_cells(OX, OY, SIDE, SIDE) - dense).max())
            notes.append(
                f"{model}, {label}: max |numba - numpy| after {args.numpy_readings} readings = {diff:.2g}"
            )
            rows = []
            for impl, reps in impls:
                n = args.numpy_readings if impl == "numpy" else args.readings
                times, cells = [], 0
                for _ in range(reps):
                    if impl == "numpy":
                        dt, cells, _ = timed_numpy(fns[model], rd_np)
                    else:
                        dt, cells, _ = run_kernel(model, rd, 16 if "16" in impl else None)
                    times.append(dt)
                rows.append((impl, n / statistics.median(times), cells / n))
            base = rows[-1][1]
            for impl, rate, cpr in rows:
                print(f"{model:<11} {label:<12} {impl:<24} {rate:>11,.0f} {cpr:>14,.0f} {rate / base:>8.1f}x")
        print()
    print("\n".join(notes))


if __name__ == "__main__":
    main()
