"""Reproduction of [S1] (Min, Cho, Lee, Park 1997), Table 2 / Fig. 6 / Fig. 7, on the synthetic scenario.

The paper's Fig. 5 room is not recoverable, so this runs the stand-in of docs/algorithms.md §5.3: the
7 x 11 m room G1 (surfaces through 0.25 m cell centres) or G2 (surfaces at non-aligned offsets), a
28 x 44 grid of 0.25 m cells at origin (0, 0), 2.5 laps of the 19.5 m loop (48.75 m, 10 turns of
90 deg), 24 sonars on a 0.3 m ring fired every 0.25 m of commanded travel (196 firings), 31 rays
per 30 deg beam, 4 m maximum range, range noise N(0, (0.01 r + 0.005)^2), no specular misses, and
the Table 1 motion error drawn once per commanded segment. The four cases of Table 2 (docs/algorithms.md §3.8):

- Case 1: no motion error; the map is built with the exact pose and the conventional ("old",
  halting-probability, Eq. 5) update.
- Case 2: the true motion carries the Table 1 errors; the map uses the dead-reckoned (commanded)
  pose as if it were exact, old update.
- Case 3: as Case 2, plus the pose covariance of the Table 1 segment model (docs/algorithms.md §1.4) and
  the uncertainty-aware update of 3.4-3.6 (``integrate_readings_uncertain(model="uncertainty")``).
- Case 4: as Case 2, plus the same covariance and the old update with the occupied region widened
  by the 90% ellipse (``model="case4"``).

Common random numbers: for one seed every case uses the same sonar-noise stream, and Cases 2-4
share the same true path and the same ranges (the simulation is run once and cached); Case 1's
true path is the commanded one. Quality is [S1]'s weighted match (docs/algorithms.md §4) with clamp
eps = 1e-3, against the exact ideal map (G1 178 occupied / 983 empty cells, G2 178 / 929).

Entry points: ``run_case`` (one map), ``reproduce`` (seeds x geometries x cases, with the summary
statistics of docs/algorithms.md §5.4) and ``main`` (the ``sonarmap reproduce min1997`` command line).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

import numpy as np

from clients.sim.groundtruth import ground_truth
from clients.sim.robot import SimRobot, SimStoppedError, generate_arrays
from clients.sim.sonar import SonarModel, mount_array
from clients.sim.worlds import get_world
from schemas.models import ORDERINGS, OrderingName
from services.mapper.pose import MotionModel, PoseTracker, sensor_covariance, wrap
from services.mapper.sensor_model import SonarModelParams
from services.mapper.tiles import TileMap
from services.mapper.update import integrate_readings, sensor_world_poses
from services.mapper.update_uncertain import integrate_readings_uncertain
from services.quality.scores import WeightedMatch, blank_weighted_match, weighted_match
from services.runtime.progress import Progress as ProgressBar

Geometry = Literal["G1", "G2"]
Ordering = OrderingName

GEOMETRIES: tuple[Geometry, ...] = ("G1", "G2")
WORLDS: dict[str, str] = {"G1": "min1997_g1", "G2": "min1997_g2"}
CASES: tuple[int, ...] = (1, 2, 3, 4)
CASE_LABELS: dict[int, str] = {
    1: "no motion error, exact pose, old model",
    2: "motion error, dead reckoning taken as exact, old model",
    3: "motion error, pose covariance, new model (Eq. 20)",
    4: "motion error, pose covariance, old model widened by the 90% ellipse",
}
# [S1] Fig. 6 / Table 2 (their room, not this one: compare the ordering and the gap closure only).
PAPER_WM: dict[int, float] = {1: -99.1, 2: -202.6, 3: -117.1, 4: -175.3}
PAPER_GAP_CLOSURE = (PAPER_WM[3] - PAPER_WM[2]) / (PAPER_WM[1] - PAPER_WM[2])  # 0.826

RESOLUTION_M = 0.25
GRID_COLS, GRID_ROWS = 28, 44  # 7 x 11 m, origin (0, 0); arrays are [row = y, col = x]
EPS = 1e-3
LAPS = 2.5
FIRE_EVERY_M = 0.25
SENSORS = "ring24"
SONAR_MODEL = SonarModel(max_incidence_deg=None)  # docs/algorithms.md §5.3: no specular misses
# The simulated sonar of [S1] has neither specular misses nor multipath: every occupied cell in the beam
# echoes (a0 = 0.9, docs/algorithms.md §2.3) and its free evidence holds to the 4 m range. The rest are the defaults.
PARAMS = SonarModelParams(a0=0.9, free_full_m=4.0, free_zero_m=4.5)


# -- simulation (cached: common random numbers across the cases of one seed) ----------------------
@dataclass(frozen=True)
class Trajectory:
    """One simulated run: ``n`` firings of the 24-sonar ring (arrays are read-only).

    ``distance_m`` (n,) commanded distance at each firing; ``odom`` (n, 3) the dead-reckoned
    (commanded) pose; ``true_pose`` (n, 3); ``ranges_m`` (n, 24), NaN = no echo; ``mounts`` (24, 3)
    and the per-sensor beam width, minimum and maximum range. ``collided``: the true path met a
    wall and the run was cut short.
    """

    geometry: str
    seed: int
    motion_error: bool
    distance_m: np.ndarray
    odom: np.ndarray
    true_pose: np.ndarray
    ranges_m: np.ndarray
    mounts: np.ndarray
    beam_width_rad: np.ndarray
    min_range_m: np.ndarray
    max_range_m: np.ndarray
    collided: bool
    route: tuple[tuple[float, float], ...]


def _check_geometry(geometry: str) -> str:
    if geometry not in WORLDS:
        msg = f"geometry must be one of {', '.join(WORLDS)}, got {geometry!r}"
        raise ValueError(msg)
    return WORLDS[geometry]


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@lru_cache(maxsize=128)
def simulate(geometry: str, seed: int, *, motion_error: bool) -> Trajectory:
    """The run of docs/algorithms.md §5.3 for one seed, with (True) or without the Table 1 motion error.

    SimRobot's seed fixes both random streams (motion, sonar noise), so the sonar noise is the same
    with and without motion error, and every case with error sees the same true path and ranges.
    """
    world = _check_geometry(geometry)
    robot = SimRobot(
        "min1997", world, 0, SENSORS, seed=int(seed), fire_every_m=FIRE_EVERY_M, laps=LAPS,
        motion_error=bool(motion_error), sonar_model=SONAR_MODEL,
    )  # fmt: skip
    assert robot.follower.max_distance_m is not None
    n = round(robot.follower.max_distance_m / FIRE_EVERY_M) + 1
    chunks = []
    collided = False
    for _ in range(n):
        try:
            chunks.append(generate_arrays(robot, 1))
        except SimStoppedError:
            collided = True
            break
    odom = np.concatenate([c.odom for c in chunks])
    sensors = robot.sensors
    return Trajectory(
        geometry=geometry,
        seed=int(seed),
        motion_error=bool(motion_error),
        distance_m=_readonly(np.arange(len(chunks)) * FIRE_EVERY_M),
        odom=_readonly(odom),
        true_pose=_readonly(np.concatenate([c.true_pose for c in chunks])),
        ranges_m=_readonly(np.concatenate([c.ranges_m for c in chunks])),
        mounts=_readonly(mount_array(sensors)),
        beam_width_rad=_readonly(np.array([math.radians(s.beam_width_deg) for s in sensors])),
        min_range_m=_readonly(np.array([s.min_range_m for s in sensors])),
        max_range_m=_readonly(np.array([s.max_range_m for s in sensors])),
        collided=collided or robot.collided,
        route=tuple(robot.route),
    )


@lru_cache(maxsize=4)
def truth_grid(geometry: str) -> np.ndarray:
    """The exact ideal map of ``geometry`` on the 28 x 44 grid: (44, 28) int8, 1 / 0 / -1 excluded."""
    gt = ground_truth(get_world(_check_geometry(geometry)), RESOLUTION_M, (0.0, 0.0), (GRID_ROWS, GRID_COLS))
    return _readonly(gt.grid)


def blank_wm(geometry: str) -> float:
    """Weighted match of the all-0.5 map (G1 -301.4, G2 -298.8)."""
    return blank_weighted_match(truth_grid(geometry))


# -- pose covariance ---------------------------------------------------------------------------------
def robot_covariances(traj: Trajectory) -> np.ndarray:
    """Dead-reckoning covariance (n, 3, 3) of the robot at each firing: Table 1, segment model (1.4).

    ``PoseTracker`` finds the segments in the odometry stream. The robot turns in place at a waypoint
    and then drives on, but both happen between two firings; the pose after the turn (waypoint
    position, new heading) is fed to the tracker in between, so that the turn and the following
    straight move are separate segments as commanded, not one mixed arc.
    """
    tracker = PoseTracker(MotionModel("segment", "table1_sim"))
    out = np.empty((traj.odom.shape[0], 3, 3))
    prev: np.ndarray | None = None
    for i, o in enumerate(traj.odom):
        if prev is not None and abs(wrap(float(o[2] - prev[2]))) > 1e-9:
            tracker.update(np.array([prev[0], prev[1], o[2]]))
        _, out[i] = tracker.update(o)
        prev = o
    return out


@lru_cache(maxsize=32)
def sensor_covariances(geometry: str, seed: int) -> np.ndarray:
    """Covariance (n, 24, 3, 3) of every sensor pose of the run with motion error (mounts exact, 1.5).

    Computed from the dead-reckoned poses and ``robot_covariances``; shared by Cases 3 and 4.
    """
    traj = simulate(geometry, seed, motion_error=True)
    c_r = robot_covariances(traj)
    out = np.empty((c_r.shape[0], traj.mounts.shape[0], 3, 3))
    for i in range(c_r.shape[0]):
        for k, m in enumerate(traj.mounts):
            out[i, k] = sensor_covariance(traj.odom[i], c_r[i], m)
    return _readonly(out)


# -- one case --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CaseResult:
    """One reconstructed map and its quality.

    ``wm`` the final weighted match (eps ``eps``) with its parts in ``match``; ``distance_m`` and
    ``wm_curve`` the weighted match after the firings at every ``record_every_m`` of travel (and at
    the end); ``prob`` the final occupancy probabilities (44, 28) [row = y, col = x] of the 0.25 m
    grid at origin (0, 0); ``true_path`` and ``map_path`` the robot poses (n, 3) that the sonars saw
    and that the map used; ``elapsed_s`` the wall time of ``run_case`` (including the simulation and
    the pose covariances unless they were cached by an earlier case of the same seed).
    """

    geometry: str
    case: int
    seed: int
    ordering: str
    wm: float
    match: WeightedMatch
    distance_m: np.ndarray
    wm_curve: np.ndarray
    prob: np.ndarray
    true_path: np.ndarray
    map_path: np.ndarray
    n_updates: int
    elapsed_s: float
    collided: bool
    eps: float = EPS


def _probabilities(tm: TileMap) -> np.ndarray:
    lo = tm.read_cells(0, 0, GRID_COLS, GRID_ROWS).astype(np.float64)
    return np.asarray(1.0 / (1.0 + np.exp(-lo)), dtype=np.float64)


def run_case(
    geometry: Geometry | str,
    case: int,
    seed: int,
    *,
    ordering: Ordering | str = "hard",
    record_every_m: float = 1.0,
) -> CaseResult:
    """Map one run of ``geometry`` under Table 2's ``case`` (1-4) for ``seed``; see the module docstring.

    ``ordering`` selects the cell-ordering variant of the Case 3 update ("hard", "soft",
    "soft_pblk"); Cases 1, 2 and 4 use the conventional hard order. The weighted match is recorded
    after the firings at 0, ``record_every_m``, 2 ``record_every_m``, ... metres and after the last.
    """
    _check_geometry(geometry)
    if case not in CASES:
        msg = f"case must be one of {CASES}, got {case!r}"
        raise ValueError(msg)
    if ordering not in ORDERINGS:
        msg = f"ordering must be one of {', '.join(ORDERINGS)}, got {ordering!r}"
        raise ValueError(msg)
    if not record_every_m > 0:
        msg = f"record_every_m must be positive, got {record_every_m}"
        raise ValueError(msg)
    t0 = time.perf_counter()
    traj = simulate(geometry, int(seed), motion_error=case != 1)
    truth = truth_grid(geometry)
    # Case 1 maps with the exact pose (= the commanded one, as there is no error); 2-4 with dead reckoning.
    map_path = traj.true_pose if case == 1 else traj.odom
    covs = sensor_covariances(geometry, int(seed)) if case in (3, 4) else None
    tm = TileMap(RESOLUTION_M)
    n = traj.odom.shape[0]
    echo_all = np.isfinite(traj.ranges_m)
    dists: list[float] = []
    curve: list[float] = []
    next_mark = 0.0
    total = 0
    for i in range(n):
        poses = sensor_world_poses(map_path[i], traj.mounts)
        common = (traj.ranges_m[i], echo_all[i], traj.beam_width_rad, traj.min_range_m, traj.max_range_m,
                  PARAMS)  # fmt: skip
        if covs is None:
            total += integrate_readings(tm, "halting", poses, *common)
        elif case == 3:
            total += integrate_readings_uncertain(
                tm, "uncertainty", poses, covs[i], *common, ordering=ordering
            )
        else:
            total += integrate_readings_uncertain(tm, "case4", poses, covs[i], *common)
        d = float(traj.distance_m[i])
        if d >= next_mark - 1e-9 or i == n - 1:
            dists.append(d)
            curve.append(weighted_match(_probabilities(tm), truth, EPS).value)
            while next_mark <= d + 1e-9:
                next_mark += record_every_m
    prob = _probabilities(tm)
    match = weighted_match(prob, truth, EPS)
    elapsed = time.perf_counter() - t0
    return CaseResult(
        geometry=geometry,
        case=case,
        seed=int(seed),
        ordering=ordering if case == 3 else "hard",
        wm=match.value,
        match=match,
        distance_m=np.array(dists),
        wm_curve=np.array(curve),
        prob=prob,
        true_path=np.array(traj.true_pose),
        map_path=np.array(map_path),
        n_updates=total,
        elapsed_s=elapsed,
        collided=traj.collided,
    )


# -- many seeds ----------------------------------------------------------------------------------------
def gap_closure(wm1: float, wm2: float, wm3: float) -> float:
    """(WM3 - WM2) / (WM1 - WM2): 1 = Case 3 recovers the whole loss of Case 2; NaN if WM1 <= WM2."""
    den = wm1 - wm2
    return (wm3 - wm2) / den if den > 0 else math.nan


def _median(values: Sequence[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return statistics.median(finite) if finite else math.nan


@dataclass
class GeometrySummary:
    """Results of every case and seed on one geometry (docs/algorithms.md §5.4)."""

    geometry: str
    seeds: list[int]
    ordering: str
    blank: float
    results: dict[int, list[CaseResult]]
    timing_s: float = 0.0
    eps: float = EPS

    def per_seed(self, case: int) -> list[float]:
        return [r.wm for r in self.results.get(case, [])]

    def median(self, case: int) -> float:
        return _median(self.per_seed(case))

    def mean(self, case: int) -> float:
        v = self.per_seed(case)
        return statistics.fmean(v) if v else math.nan

    @property
    def cases(self) -> list[int]:
        return [c for c in CASES if self.results.get(c)]

    def gap_closures(self) -> list[float]:
        if not all(self.results.get(c) for c in (1, 2, 3)):
            return []
        triples = zip(self.per_seed(1), self.per_seed(2), self.per_seed(3), strict=True)
        return [gap_closure(a, b, c) for a, b, c in triples]

    @property
    def median_gap_closure(self) -> float:
        return _median(self.gap_closures())

    def count_greater(self, a: int, b: int) -> int | None:
        """Number of seeds where Case ``a`` scored above Case ``b`` (None if either was not run)."""
        if not (self.results.get(a) and self.results.get(b)):
            return None
        return sum(x > y for x, y in zip(self.per_seed(a), self.per_seed(b), strict=True))

    def counts(self) -> dict[str, int | None]:
        return {
            "case1_gt_case2": self.count_greater(1, 2),
            "case3_gt_case2": self.count_greater(3, 2),
            "case3_gt_case4": self.count_greater(3, 4),
            "case1_gt_case3": self.count_greater(1, 3),
            "case4_gt_case2": self.count_greater(4, 2),
        }

    def mean_case_seconds(self, case: int) -> float:
        v = [r.elapsed_s for r in self.results.get(case, [])]
        return statistics.fmean(v) if v else math.nan

    def to_json(self) -> dict[str, Any]:
        def num(x: float | None) -> float | None:
            return None if x is None or not math.isfinite(x) else round(float(x), 4)

        return {
            "cases": {
                str(c): {
                    "per_seed": [num(v) for v in self.per_seed(c)],
                    "median": num(self.median(c)),
                    "mean": num(self.mean(c)),
                    "paper": PAPER_WM[c],
                    "mean_seconds": num(self.mean_case_seconds(c)),
                    "label": CASE_LABELS[c],
                }
                for c in self.cases
            },
            "seeds": list(self.seeds),
            "gap_closure": [num(g) for g in self.gap_closures()],
            "median_gap_closure": num(self.median_gap_closure),
            "paper_gap_closure": round(PAPER_GAP_CLOSURE, 4),
            "blank": num(self.blank),
            "counts": self.counts(),
            "collided_seeds": sorted({r.seed for rs in self.results.values() for r in rs if r.collided}),
            "ordering": self.ordering,
            "eps": self.eps,
            "timing_s": num(self.timing_s),
        }


@dataclass
class Summary:
    """``reproduce``'s result: one GeometrySummary per geometry, and the total wall time."""

    geometries: dict[str, GeometrySummary] = field(default_factory=dict)
    timing_s: float = 0.0

    def __getitem__(self, geometry: str) -> GeometrySummary:
        return self.geometries[geometry]

    def to_json(self) -> dict[str, Any]:
        """``{geometry: {"cases": {"1": {"per_seed": [...], "median": x, ...}, ...}, "median_gap_closure": g,
        "blank": b, "counts": {...}, ...}}``."""
        return {g: s.to_json() for g, s in self.geometries.items()}


Progress = Callable[[int, int, CaseResult], None]


def _seed_list(seeds: int | Sequence[int]) -> list[int]:
    if isinstance(seeds, int):
        if seeds < 1:
            msg = f"need at least one seed, got {seeds}"
            raise ValueError(msg)
        return list(range(seeds))
    out = [int(s) for s in seeds]
    if not out:
        msg = "need at least one seed"
        raise ValueError(msg)
    return out


def reproduce(
    seeds: int | Sequence[int] = 8,
    geometries: Sequence[str] = GEOMETRIES,
    ordering: Ordering | str = "hard",
    progress: Progress | None = None,
    *,
    cases: Sequence[int] = CASES,
    record_every_m: float = 1.0,
) -> Summary:
    """Run ``cases`` for every seed (an int N means seeds 0..N-1) on every geometry.

    ``progress(done, total, result)`` is called after each case run. The simulations are cached, so
    the cases of one seed share them (common random numbers).
    """
    seed_list = _seed_list(seeds)
    for g in geometries:
        _check_geometry(g)
    total = len(seed_list) * len(geometries) * len(cases)
    done = 0
    summary = Summary()
    t_all = time.perf_counter()
    for g in geometries:
        t_geo = time.perf_counter()
        results: dict[int, list[CaseResult]] = {c: [] for c in cases}
        for seed in seed_list:
            for c in cases:
                res = run_case(g, c, seed, ordering=ordering, record_every_m=record_every_m)
                results[c].append(res)
                done += 1
                if progress is not None:
                    progress(done, total, res)
        summary.geometries[g] = GeometrySummary(
            geometry=g, seeds=seed_list, ordering=str(ordering), blank=blank_wm(g), results=results,
            timing_s=time.perf_counter() - t_geo,
        )  # fmt: skip
    summary.timing_s = time.perf_counter() - t_all
    return summary


# -- output ----------------------------------------------------------------------------------------
def format_table(summary: Summary) -> str:
    """Per case and seed final WM, medians, means, gap closures and counts, as plain text."""
    lines: list[str] = []
    for g, s in summary.geometries.items():
        lines.append(
            f"{g} ({WORLDS[g]}): weighted match, eps {s.eps:g}, ordering {s.ordering}, "
            f"blank map {s.blank:.1f}, {len(s.seeds)} seeds, {s.timing_s:.1f} s"
        )
        head = "  case " + "".join(f"{f'seed {k}':>9}" for k in s.seeds)
        head += f"{'median':>9}{'mean':>9}{'paper':>9}"
        lines.append(head)
        for c in s.cases:
            row = f"  {c:>4} " + "".join(f"{v:9.1f}" for v in s.per_seed(c))
            row += f"{s.median(c):9.1f}{s.mean(c):9.1f}{PAPER_WM[c]:9.1f}"
            lines.append(row)
        gaps = s.gap_closures()
        if gaps:
            lines.append("  gap  " + "".join(f"{v:9.2f}" for v in gaps) + f"{s.median_gap_closure:9.2f}"
                         + f"{'':9}{PAPER_GAP_CLOSURE:9.2f}")  # fmt: skip
        n = len(s.seeds)
        counts = ", ".join(
            f"{k.replace('_gt_', ' > ')} {v}/{n}" for k, v in s.counts().items() if v is not None
        )
        lines.append(f"  {counts}")
        collided = s.to_json()["collided_seeds"]
        if collided:
            lines.append(f"  runs cut short by a collision: seeds {collided}")
        lines.append("")
    lines.append(f"total {summary.timing_s:.1f} s")
    return "\n".join(lines)


def write_plots(summary: Summary, out_dir: str | Path, *, map_seed: int | None = None) -> list[Path]:
    """DIR/min1997_wm_vs_distance_{G}.png and DIR/min1997_maps_{G}.png for every geometry run."""
    from services.reproduce import plots

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for g, s in summary.geometries.items():
        curves = {c: [(r.distance_m, r.wm_curve) for r in s.results[c]] for c in s.cases}
        png = plots.plot_wm_vs_distance(
            curves, blank=s.blank, paper=PAPER_WM,
            title=f"{g}: WEIGHTED MATCH VS DISTANCE, {len(s.seeds)} SEEDS, EPS 1E-3, ORDERING {s.ordering}",
        )  # fmt: skip
        p = out / f"min1997_wm_vs_distance_{g}.png"
        p.write_bytes(png)
        written.append(p)
        seed = s.seeds[0] if map_seed is None else map_seed
        k = s.seeds.index(seed)
        chosen = {c: s.results[c][k] for c in s.cases}
        png = plots.plot_maps(
            truth_grid(g),
            {c: r.prob for c, r in chosen.items()},
            {c: r.wm for c, r in chosen.items()},
            true_paths={c: r.true_path for c, r in chosen.items()},
            map_paths={c: r.map_path for c, r in chosen.items()},
            resolution_m=RESOLUTION_M,
            title=f"{g} SEED {seed}: FINAL MAPS, 28 X 44 CELLS OF 0.25 M",
        )
        p = out / f"min1997_maps_{g}.png"
        p.write_bytes(png)
        written.append(p)
    return written


def build_parser(prog: str = "sonarmap reproduce min1997") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=prog,
        description="Reproduce Min et al. 1997 (Table 2, Fig. 6/7) on the synthetic room of "
        "docs/algorithms.md §5.3.",
    )
    ap.add_argument("--seeds", type=int, default=8, help="run seeds 0..N-1 (default 8)")
    ap.add_argument("--geometry", choices=("G1", "G2", "both"), default="both")
    ap.add_argument("--ordering", choices=ORDERINGS, default="hard", help="cell ordering of Case 3")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON instead of the table")
    ap.add_argument("--out", type=Path, default=Path("."), help="directory for the PNG plots (default .)")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """``sonarmap reproduce min1997 [--seeds N] [--geometry G1|G2|both] [--ordering O] [--json] [--out DIR]``.

    Progress lines go to stderr, the table (or with ``--json`` the summary as JSON) to stdout, the
    plots to DIR. Returns the exit code.
    """
    args = build_parser().parse_args(None if argv is None else list(argv))
    if args.seeds < 1:
        print("--seeds must be >= 1", file=sys.stderr)
        return 2
    geometries = list(GEOMETRIES) if args.geometry == "both" else [args.geometry]

    bar = ProgressBar("reproduce min1997 (cases x seeds)")

    def progress(done: int, total: int, r: CaseResult) -> None:
        bar.label = f"reproduce min1997: {r.geometry} case {r.case} seed {r.seed} WM {r.wm:.1f}"
        bar.update(done, total)

    summary = reproduce(args.seeds, geometries, args.ordering, progress)
    bar.close()
    paths = write_plots(summary, args.out)
    if args.json:
        print(json.dumps(summary.to_json(), indent=2, allow_nan=False))
    else:
        print(format_table(summary))
        for p in paths:
            print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
