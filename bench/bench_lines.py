"""Wall-line extraction (services.features.lines): time per 1000 returns and quality on the office world.

The office fleet run of tests/unit/test_features_lines.py (3 P3-DX robots of clients/fleet.py, N scans each),
fed scan by scan, robots interleaved, on one core after a warm-up compile:

- batch: every scan added, then one ``segments(fresh=True)``;
- streaming: ``segments()`` read after every simulated second (10 scans per robot), as a mapper would serve
  them; cells are re-extracted when their rows grew by a quarter;
- quality: recall / precision of the test module's metric (10 cm, 3 deg; visible ground truth), with the
  true poses and, for information, with the odometry poses (drift is not corrected by anything here).

    .venv/bin/python bench/bench_lines.py [--scans 1000] [--seeds 1 2 3 4]
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.features.lines import LineExtractor
from tests.unit.test_features_lines import OfficeRun, as_array, extract, quality, simulate_office


def _timed(run: OfficeRun, read_every: int | None) -> tuple[float, float, int]:
    """(add seconds, extraction seconds, segments) feeding the run, reading every ``read_every`` scans."""
    ex = LineExtractor()
    t_add = t_ext = 0.0
    for i in range(run.ranges[0].shape[0]):
        t0 = time.perf_counter()
        for k, rid in enumerate(run.robot_ids):
            ex.add_returns(run.true_poses[k][i], run.ranges[k][i], run.beam_rad, rid)
        t1 = time.perf_counter()
        if read_every and i % read_every == read_every - 1:
            ex.segments()
        t_add, t_ext = t_add + t1 - t0, t_ext + time.perf_counter() - t1
    t0 = time.perf_counter()
    n = len(ex.segments(fresh=True))
    return t_add, t_ext + time.perf_counter() - t0, n


def main(argv: list[str] | None = None) -> int:
    """Print extraction cost and quality of the line extractor on the office world."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--scans", type=int, default=1000, help="scans per robot")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4])
    args = ap.parse_args(argv)
    warm = simulate_office(60, 1, 99)
    extract(warm).segments(fresh=True)
    for seed in args.seeds:
        run = simulate_office(args.scans, 3, seed)
        n_ret = sum(r.size for r in run.ranges)
        n_echo = sum(int(np.isfinite(r).sum()) for r in run.ranges)
        for label, every in (("batch", None), ("streaming", 10)):
            t_add, t_ext, n_seg = _timed(run, every)
            print(f"seed {seed} {label:9s}: {n_ret} returns ({n_echo} echoes), add {t_add:.2f} s + extract "
                  f"{t_ext:.2f} s = {1e3 * (t_add + t_ext) / (n_ret / 1e3):.1f} ms per 1000 returns, {n_seg} segments")
        for which in ("true", "odom"):
            segs = extract(run, which).segments(fresh=True)
            recall, precision, vis = quality(run, as_array(segs))
            length = float(np.hypot(*(as_array(segs)[:, 2:] - as_array(segs)[:, :2]).T).sum())
            vis_len = float(np.hypot(*(vis[:, 2:] - vis[:, :2]).T).sum())
            print(f"seed {seed} {which:4s} poses: recall {recall:.3f} of {vis_len:.1f} m visible, precision "
                  f"{precision:.3f} ({(1 - precision) * length:.2f} m spurious of {length:.1f} m)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
