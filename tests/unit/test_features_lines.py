"""Wall lines from sonar (services.features): kernels against slow twins, synthetic scenes, office quality.

Quality metric (also used by bench/bench_lines.py):

- ground truth: the parts of the world's surfaces the robots could see (``visible_wall_pieces``). A surface
  point counts as seen if it is the foot of the perpendicular from some sensor (true pose), at most
  ``reliable_range_m`` (3 m) away, with the perpendicular inside the sensor's beam, and the noiseless beam's
  first echo at that distance (nothing nearer anywhere in the cone: a specular echo from that point was
  possible). Along each surface the feet are joined where they are at most 0.5 m apart; runs shorter than
  0.3 m are dropped (no extractor can report them);
- recall: the fraction of that length within 10 cm (point to extracted segment) and 3 deg of an extracted
  segment; precision: the fraction of extracted length within 10 cm and 3 deg of some world surface
  (``covered_fraction``, sampled every 2 cm).
"""

# ruff: noqa: PLR0917  (the slow twins and helpers take the kernels' positional arguments)

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass

import numpy as np
import pytest

from clients.fleet import FleetSettings, make_robots
from clients.sim.robot import generate_arrays
from clients.sim.sonar import SonarModel, mount_array, sensor_world_poses, simulate_ranges
from schemas.presets import PRESETS
from schemas.wire import SensorSpec
from services.runtime.errors import BadRequestError
from services.features import kernels_hough as kh
from services.features.lines import (
    LineExtractor,
    LineExtractorConfig,
    WallSegment,
    _fit,
    _merge_all,
    _Seg,
    segments_to_geojson,
)

P3DX = mount_array([SensorSpec.model_validate(d) for d in PRESETS["p3dx16"]])
BEAM = np.full(len(P3DX), math.radians(30.0))


# -- metric ----------------------------------------------------------------------------------------------
def covered_fraction(
    sample: np.ndarray, reference: np.ndarray, max_dist_m: float = 0.10, max_angle_rad: float = math.radians(3.0),
    step_m: float = 0.02,
) -> float:
    """Fraction of the length of ``sample`` segments ``(a, 4)`` lying within ``max_dist_m`` (point to finite
    segment) of a ``reference`` segment ``(b, 4)`` at most ``max_angle_rad`` off its direction."""
    a = np.asarray(sample, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(reference, dtype=np.float64).reshape(-1, 4)
    la = np.hypot(a[:, 2] - a[:, 0], a[:, 3] - a[:, 1])
    if la.sum() <= 0:
        return 1.0
    ang_b = np.arctan2(b[:, 3] - b[:, 1], b[:, 2] - b[:, 0])
    ex, ey = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
    len2 = np.maximum(ex * ex + ey * ey, 1e-300)
    covered = 0.0
    for i in range(a.shape[0]):
        ang = math.atan2(a[i, 3] - a[i, 1], a[i, 2] - a[i, 0])
        cand = np.abs((2.0 * (ang_b - ang) + math.pi) % (2 * math.pi) - math.pi) * 0.5 <= max_angle_rad
        if not cand.any():
            continue
        f = (np.arange(max(1, math.ceil(la[i] / step_m))) + 0.5) / max(1, math.ceil(la[i] / step_m))
        wx = (a[i, 0] + f * (a[i, 2] - a[i, 0]))[:, None] - b[cand, 0]
        wy = (a[i, 1] + f * (a[i, 3] - a[i, 1]))[:, None] - b[cand, 1]
        t = np.clip((wx * ex[cand] + wy * ey[cand]) / len2[cand], 0.0, 1.0)
        d = np.hypot(wx - t * ex[cand], wy - t * ey[cand]).min(axis=1)
        covered += la[i] * float((d <= max_dist_m).mean())
    return covered / float(la.sum())


def visible_wall_pieces(
    sensor_poses: np.ndarray, beam_width_rad: np.ndarray, surfaces: np.ndarray, reliable_range_m: float = 3.0,
    gap_m: float = 0.5, min_length_m: float = 0.3,
) -> np.ndarray:
    """The seen parts ``(k, 4)`` of ``surfaces`` (module docstring) for sensors at ``sensor_poses`` ``(n, 3)``."""
    ax, ay = surfaces[:, 0], surfaces[:, 1]
    ex, ey = surfaces[:, 2] - ax, surfaces[:, 3] - ay
    length = np.hypot(ex, ey)
    feet: list[list[float]] = [[] for _ in range(len(surfaces))]
    half = 0.5 * beam_width_rad
    for c in range(0, len(sensor_poses), 4096):
        p, h = sensor_poses[c : c + 4096], half[c : c + 4096]
        t = ((p[:, :1] - ax) * ex + (p[:, 1:2] - ay) * ey) / length**2
        dx, dy = ax + t * ex - p[:, :1], ay + t * ey - p[:, 1:2]
        d = np.hypot(dx, dy)
        off = (np.arctan2(dy, dx) - p[:, 2:3] + math.pi) % (2 * math.pi) - math.pi
        i, k = np.nonzero((t >= 0) & (t <= 1) & (d <= reliable_range_m) & (d > 0.15) & (np.abs(off) <= h[:, None]))
        first = simulate_ranges(p[i], surfaces, 2 * h[i], 0.0, 10.0, model=SonarModel(noise=False))
        for ii, kk in zip(i[first >= d[i, k] - 0.01], k[first >= d[i, k] - 0.01], strict=True):
            feet[kk].append(t[ii, kk] * length[kk])
    out = []
    for k, f in enumerate(feet):
        f_sorted = np.sort(np.array(f))
        for run in np.split(f_sorted, np.flatnonzero(np.diff(f_sorted) > gap_m) + 1):
            if run.size and run[-1] - run[0] >= min_length_m:
                a, b = run[0] / length[k], run[-1] / length[k]
                out.append([ax[k] + a * ex[k], ay[k] + a * ey[k], ax[k] + b * ex[k], ay[k] + b * ey[k]])
    return np.array(out, dtype=np.float64).reshape(-1, 4)


def as_array(segments: list[WallSegment]) -> np.ndarray:
    return np.array([[s.x1_m, s.y1_m, s.x2_m, s.y2_m] for s in segments], dtype=np.float64).reshape(-1, 4)


@dataclass(frozen=True)
class OfficeRun:
    """The office fleet run: per robot, per scan, sensor poses (true and odometry) and ranges."""

    robot_ids: list[str]
    true_poses: list[np.ndarray]  # per robot (n, 16, 3)
    odom_poses: list[np.ndarray]
    ranges: list[np.ndarray]  # per robot (n, 16)
    beam_rad: np.ndarray
    surfaces: np.ndarray


def simulate_office(n_scans: int = 1000, n_robots: int = 3, seed: int = 1) -> OfficeRun:
    """``n_robots`` robots of clients/fleet.py (P3-DX ring, error on the odometry) in the office world."""
    robots = make_robots(FleetSettings(connect=(), robots=n_robots, seed=seed))
    runs = [generate_arrays(r, n_scans) for r in robots]
    mounts = robots[0].ring.mounts
    beam = np.array([math.radians(s.beam_width_deg) for s in robots[0].sensors])
    true = [np.stack([sensor_world_poses(p, mounts) for p in run.true_pose]) for run in runs]
    odom = [np.stack([sensor_world_poses(p, mounts) for p in run.odom]) for run in runs]
    return OfficeRun([r.robot_id for r in robots], true, odom, [run.ranges_m for run in runs], beam,
                     np.array(robots[0].world.segments))


def extract(run: OfficeRun, which: str = "true", config: LineExtractorConfig | None = None) -> LineExtractor:
    """Feed the run scan by scan, robots interleaved, as the mapper would."""
    ex = LineExtractor(config)
    poses = run.true_poses if which == "true" else run.odom_poses
    for i in range(run.ranges[0].shape[0]):
        for k, rid in enumerate(run.robot_ids):
            ex.add_returns(poses[k][i], run.ranges[k][i], run.beam_rad, rid)
    return ex


def quality(run: OfficeRun, segments: np.ndarray) -> tuple[float, float, np.ndarray]:
    """(recall, precision, visible pieces) of ``segments`` ``(k, 4)`` on the run (true poses for visibility)."""
    poses = np.concatenate([p.reshape(-1, 3) for p in run.true_poses])
    vis = visible_wall_pieces(poses, np.tile(run.beam_rad, len(poses) // len(run.beam_rad)), run.surfaces)
    return covered_fraction(vis, segments), covered_fraction(segments, run.surfaces), vis


# -- slow twins of the kernels ---------------------------------------------------------------------------
def slow_vote_cells(sx, sy, yaw, r, half, rho_step, n_rho, n_half) -> np.ndarray:
    dth = math.pi / n_half
    rows = []
    for i in range(len(sx)):
        cells = []
        for k in range(math.floor((yaw[i] - half[i]) / dth) - 1, math.ceil((yaw[i] + half[i]) / dth) + 2):
            if abs(k * dth - yaw[i]) > half[i]:
                continue
            th = k * dth
            rho = r[i] + sx[i] * math.cos(th) + sy[i] * math.sin(th)
            col = k % (2 * n_half)
            if col >= n_half:
                col, rho = col - n_half, -rho
            row = math.floor(rho / rho_step + 0.5) + n_rho // 2
            cells.append(row * n_half + col if 0 <= row < n_rho else -1)
        rows.append(cells)
    out = np.full((len(sx), max([1, *map(len, rows)])), -1, dtype=np.int64)
    for i, cells in enumerate(rows):
        out[i, : len(cells)] = cells
    return out


def slow_box_sums(acc: np.ndarray) -> np.ndarray:
    n_rho, n_half = acc.shape
    ext = np.zeros((n_rho + 2, n_half + 2), dtype=np.int64)  # zero rows beyond rho, mirrored theta columns
    ext[1:-1, 1:-1] = acc
    ext[1:-1, 0] = acc[::-1, -1]
    ext[1:-1, -1] = acc[::-1, 0]
    return np.array([[ext[i : i + 3, k : k + 3].sum() for k in range(n_half)] for i in range(n_rho)])


def slow_box_set(c: int, n_rho: int, n_half: int) -> set[int]:
    i, k = divmod(c, n_half)
    out = set()
    for dk in (-1, 0, 1):
        for di in (-1, 0, 1):
            kk, ii = k + dk, i + di
            if not 0 <= kk < n_half:
                kk, ii = kk % n_half, n_rho - 1 - ii
            if 0 <= ii < n_rho:
                out.add(ii * n_half + kk)
    return out


def slow_extract_peaks(sx, sy, yaw, r, half, rho_step, n_rho, n_half, min_votes, max_peaks):
    """7.5 literally: each round re-votes the active returns and searches the whole box-sum array."""
    cells = slow_vote_cells(sx, sy, yaw, r, half, rho_step, n_rho, n_half)
    active = np.ones(len(sx), dtype=bool)
    labels = np.full(len(sx), -1)
    peaks = []
    for p in range(max_peaks):
        acc = np.zeros(n_rho * n_half, dtype=np.int64)
        for i in np.flatnonzero(active):
            for c in cells[i][cells[i] >= 0]:
                acc[c] += 1
        box = slow_box_sums(acc.reshape(n_rho, n_half)).ravel()
        best = min(range(n_rho * n_half), key=lambda c: (-box[c], -acc[c], c))
        if box[best] < max(min_votes, 1):
            break
        near = slow_box_set(best, n_rho, n_half)
        sup = [i for i in np.flatnonzero(active) if near & set(cells[i][cells[i] >= 0].tolist())]
        labels[sup], active[sup] = p, False
        peaks.append((best // n_half, best % n_half, box[best]))
    return labels, np.array(peaks, dtype=np.int64).reshape(-1, 3)


def slow_isolation_keep(px: np.ndarray, py: np.ndarray, radius_m: float) -> np.ndarray:
    d = np.hypot(px[:, None] - px[None, :], py[:, None] - py[None, :])
    np.fill_diagonal(d, np.inf)
    return (d <= radius_m).any(axis=1)


def slow_edge_end(tau, d, r, sigma, search_m, step_m, min_gain) -> float:
    t_max = max(tau)
    near = [i for i in range(len(tau)) if tau[i] >= t_max - search_m]

    def chi2(te: float) -> float:
        return sum(((r[i] - math.hypot(d[i], max(tau[i] - te, 0.0))) / sigma[i]) ** 2 for i in near)

    grid = [t_max - j * step_m for j in range(int(search_m / step_m) + 1)]
    best = min(grid, key=lambda te: (chi2(te), grid.index(te)))
    return best if chi2(best) < chi2(t_max) - min_gain else t_max


def slow_free_feet(x, y, yaw, r, half, rho, theta, tau0, tau1, min_d, max_d, s_rel, s_abs, n_sig):
    n = np.array([math.cos(theta), math.sin(theta)])
    u = np.array([-n[1], n[0]])
    feet = []
    for i in range(len(x)):
        s = np.array([x[i], y[i]])
        dist = rho - s @ n
        look = math.atan2(*(n[::-1] * np.sign(dist)))  # direction from the sensor to the line
        off = abs((look - yaw[i] + math.pi) % (2 * math.pi) - math.pi)
        seen_past = r[i] > abs(dist) + n_sig * (s_rel * abs(dist) + s_abs)
        if min_d <= abs(dist) <= max_d and tau0 <= s @ u <= tau1 and off <= half[i] and seen_past:
            feet.append(s @ u)
    return np.sort(np.array(feet, dtype=np.float64))


def slow_n_positions(x: np.ndarray, y: np.ndarray, sep_m: float, need: int) -> int:
    kept: list[tuple[float, float]] = []
    for a, b in zip(x, y, strict=True):
        if len(kept) < need and all(math.hypot(a - p, b - q) >= sep_m for p, q in kept):
            kept.append((a, b))
    return len(kept)


def slow_row_cells(x, y, yaw, r, half, reliable_m, cell_m, margin_m):
    keys, rows, votes = [], [], []
    for i in range(len(x)):
        reach = min(r[i], reliable_m)
        arc = np.array([[x[i] + reach * math.cos(a), y[i] + reach * math.sin(a)]
                        for a in (yaw[i], yaw[i] - half[i], yaw[i] + half[i])])
        sector = np.vstack([arc, [[x[i], y[i]]]])
        lo = np.floor((sector.min(axis=0) - margin_m) / cell_m).astype(int)
        hi = np.floor((sector.max(axis=0) + margin_m) / cell_m).astype(int)
        for ci in range(lo[0], hi[0] + 1):
            for cj in range(lo[1], hi[1] + 1):
                box_lo = np.array([ci, cj]) * cell_m - margin_m
                box_hi = np.array([ci + 1, cj + 1]) * cell_m + margin_m
                meets = bool((arc.min(axis=0) <= box_hi).all() and (arc.max(axis=0) >= box_lo).all())
                keys.append((ci, cj))
                rows.append(i)
                votes.append(meets and r[i] <= reliable_m)
    return np.array(keys, dtype=np.int64).reshape(-1, 2), np.array(rows, dtype=np.int64), np.array(votes)


def random_returns(rng: np.random.Generator, n: int, spread_m: float = 3.0) -> tuple[np.ndarray, ...]:
    sx = rng.uniform(-spread_m, spread_m, n)
    sy = rng.uniform(-spread_m, spread_m, n)
    yaw = rng.uniform(-2 * math.pi, 2 * math.pi, n)
    r = rng.uniform(0.2, 3.0, n)
    half = rng.choice([0.1, math.radians(15.0), 0.3], n)
    return sx, sy, yaw, r, half


# -- kernels against their twins -------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_arc_voting_matches_slow_twin(seed: int) -> None:
    rng = np.random.default_rng(seed)
    args = random_returns(rng, 400)
    fast = kh._vote_cells(*args, 0.03, 301, 180)
    slow = slow_vote_cells(*args, 0.03, 301, 180)
    assert fast.shape == slow.shape
    np.testing.assert_array_equal(fast, slow)
    assert (fast >= 0).sum() > 0.5 * fast.size  # most votes land inside, some do not


def test_box_sums_match_slow_twin() -> None:
    rng = np.random.default_rng(3)
    acc = rng.integers(0, 5, (9, 8))
    np.testing.assert_array_equal(kh._box_sums(acc), slow_box_sums(acc))
    assert kh._box_sums(acc).sum() == 9 * acc.sum() - 3 * (acc[0].sum() + acc[-1].sum())  # rows do not wrap


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_extract_peaks_matches_slow_twin(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # Returns off a few random lines (plus clutter), so that real peaks compete and ties occur.
    sx, sy, yaw, r, half = random_returns(rng, 120, spread_m=1.0)
    for j in range(60):
        th = rng.choice([0.3, 1.9, 4.0])
        sx[j], sy[j] = rng.uniform(-1, 1, 2)
        yaw[j] = th + rng.uniform(-0.2, 0.2)
        r[j] = 2.0 - (sx[j] * math.cos(th) + sy[j] * math.sin(th)) + rng.normal(0, 0.02)
    fast = kh._extract_peaks(sx, sy, yaw, r, half, 0.05, 121, 36, 4, 30)
    slow = slow_extract_peaks(sx, sy, yaw, r, half, 0.05, 121, 36, 4, 30)
    np.testing.assert_array_equal(fast[1], slow[1])
    np.testing.assert_array_equal(fast[0], slow[0])
    assert len(fast[1]) >= 3


def test_small_kernels_match_slow_twins() -> None:
    rng = np.random.default_rng(5)
    px, py = rng.uniform(0, 4, 300), rng.uniform(0, 4, 300)
    np.testing.assert_array_equal(kh._isolation_keep(px, py, 0.2), slow_isolation_keep(px, py, 0.2))
    for need in (1, 3, 50):
        assert kh._n_positions(px, py, 0.3, need) == slow_n_positions(px, py, 0.3, need)
    for k in range(20):
        n = 40
        tau = np.sort(rng.uniform(0, 2, n))
        d = rng.uniform(0.5, 2.5, n)
        te = rng.uniform(1.2, 2.0)
        r = np.hypot(d, np.maximum(tau - te, 0)) + rng.normal(0, 0.01, n)
        sig = 0.01 * d + 0.005
        got = kh._edge_end(tau, d, r, sig, 0.7, 0.01, 4.0)
        assert got == pytest.approx(slow_edge_end(tau, d, r, sig, 0.7, 0.01, 4.0), abs=1e-12), k
    x, y, yaw, r, half = random_returns(rng, 500)
    r[::7] = np.inf
    args = (x, y, yaw, r, half, 1.0, 0.7, -2.0, 2.0, 0.15, 3.0, 0.01, 0.005, 3.0)
    np.testing.assert_allclose(kh._free_feet(*args), slow_free_feet(*args), atol=1e-12)
    r[::5] = 3.5
    for fast, slow in zip(kh._row_cells(x, y, yaw, r, half, 3.0, 3.0, 0.5),
                          slow_row_cells(x, y, yaw, r, half, 3.0, 3.0, 0.5), strict=True):
        np.testing.assert_array_equal(fast, slow)


def test_edge_end_finds_a_wall_end_and_leaves_plain_noise() -> None:
    rng = np.random.default_rng(2)
    tau = np.arange(0, 2.0, 0.04)
    d = np.full(tau.shape, 1.0)
    sig = np.full(tau.shape, 0.015)
    r = np.hypot(d, np.maximum(tau - 1.6, 0)) + rng.normal(0, 0.015, tau.shape)
    assert kh._edge_end(tau, d, r, sig, 0.5, 0.01, 4.0) == pytest.approx(1.6, abs=0.08)
    flat = d + rng.normal(0, 0.015, tau.shape)
    assert kh._edge_end(tau, d, flat, sig, 0.5, 0.01, 4.0) == tau.max()


# -- synthetic scenes ------------------------------------------------------------------------------------
def drive(walls: np.ndarray, waypoints: list[tuple[float, float]], seed: int = 0, step_m: float = 0.04):
    """Scans of a P3-DX ring along the polyline (turning in place at the corners), simulated against ``walls``."""
    rng = np.random.default_rng(seed)
    poses = []
    heading = math.atan2(waypoints[1][1] - waypoints[0][1], waypoints[1][0] - waypoints[0][0])
    for (x0, y0), (x1, y1) in itertools.pairwise(waypoints):
        new = math.atan2(y1 - y0, x1 - x0)
        turn = (new - heading + math.pi) % (2 * math.pi) - math.pi
        poses += [(x0, y0, heading + turn * f) for f in np.linspace(0, 1, max(2, int(abs(turn) / 0.1)))[1:-1]]
        heading = new
        n = max(1, round(math.hypot(x1 - x0, y1 - y0) / step_m))
        poses += [(x0 + (x1 - x0) * f, y0 + (y1 - y0) * f, heading) for f in np.arange(n + 1) / n]
    scans = []
    for pose in poses:
        s = sensor_world_poses(np.array(pose), P3DX)
        scans.append((s, simulate_ranges(s, walls, BEAM, 0.15, 5.0, rng=rng)))
    return scans


def feed(scans, config: LineExtractorConfig | None = None, robot: str = "r1") -> LineExtractor:
    ex = LineExtractor(config)
    for s, r in scans:
        ex.add_returns(s, r, BEAM, robot)
    return ex


def test_single_wall_gives_one_segment_with_its_line_and_extent() -> None:
    walls = np.array([[-1.0, 2.0, 6.0, 2.0]])
    segs = feed(drive(walls, [(0.5, 0.8), (4.5, 0.8)])).segments(fresh=True)
    assert len(segs) == 1
    s = segs[0]
    assert math.degrees(s.theta_rad) == pytest.approx(90.0, abs=0.3)
    assert s.rho_m == pytest.approx(2.0, abs=0.01)
    # The tangent points are the feet of the side sensors: x from 0.5 - 0.157 to 4.5 + 0.069.
    assert sorted((s.x1_m, s.x2_m)) == pytest.approx([0.343, 4.569], abs=0.1)
    assert s.y1_m == pytest.approx(2.0, abs=0.02) and s.y2_m == pytest.approx(2.0, abs=0.02)
    assert s.robot_ids == ("r1",) and s.support > 100
    sd_rho, sd_theta = math.sqrt(s.cov_rho_theta[0][0]), math.sqrt(s.cov_rho_theta[1][1])
    assert 0 < sd_theta < math.radians(0.2) and 0 < sd_rho < 0.05


def test_alg_7_5_check_ideal_ring() -> None:
    """docs/algorithms.md §7.5: normal 100 deg, rho 2 m, ideal 16-ring (L = 0.2 m) along x, a scan every 0.2 m
    over 2 m, a specular return iff the normal lies within the beam, 1% noise: |d theta| < 1.5 deg, |d rho| <
    0.03 m. The isolation radius is widened to 0.3 m: these returns are 0.2 m apart by construction."""
    normal = math.radians(100.0)
    n = np.array([math.cos(normal), math.sin(normal)])
    cfg = LineExtractorConfig(isolation_radius_m=0.3)
    for seed in range(30):
        rng = np.random.default_rng(seed)
        poses, ranges = [], []
        for k in range(11):
            for j in range(16):
                a = -math.radians(22.5) * j
                s = np.array([0.2 * k + 0.2 * math.cos(a), 0.2 * math.sin(a)])
                if abs((normal - a + math.pi) % (2 * math.pi) - math.pi) <= math.radians(15.0):
                    poses.append([s[0], s[1], a])
                    ranges.append((2.0 - s @ n) * (1 + 0.01 * rng.standard_normal()))
        ex = LineExtractor(cfg)
        ex.add_returns(np.array(poses), np.array(ranges), math.radians(30.0), "ver")
        segs = ex.segments(fresh=True)
        assert len(segs) == 1, seed
        assert abs(math.degrees(segs[0].theta_rad) - 100.0) < 1.5, seed
        assert abs(segs[0].rho_m - 2.0) < 0.03, seed
        assert segs[0].support >= 20  # the edge model may drop an end return whose noise looks like an edge


def test_corner_gives_two_segments() -> None:
    walls = np.array([[-1.0, 2.0, 3.0, 2.0], [3.0, 2.0, 3.0, -3.0]])
    segs = feed(drive(walls, [(0.0, 0.8), (1.9, 0.8), (1.9, -2.0)])).segments(fresh=True)
    assert len(segs) == 2
    by_theta = sorted(segs, key=lambda s: s.theta_rad)
    assert math.degrees(by_theta[0].theta_rad) == pytest.approx(0.0, abs=0.5) or math.degrees(
        by_theta[0].theta_rad
    ) == pytest.approx(360.0, abs=0.5)
    assert by_theta[0].rho_m == pytest.approx(3.0, abs=0.02)
    assert math.degrees(by_theta[1].theta_rad) == pytest.approx(90.0, abs=0.5)
    assert by_theta[1].rho_m == pytest.approx(2.0, abs=0.02)
    assert covered_fraction(as_array(segs), walls) > 0.97


def test_long_wall_merges_across_cells_into_one() -> None:
    walls = np.array([[-1.0, 2.0, 13.0, 2.0]])
    scans = drive(walls, [(0.0, 0.8), (12.0, 0.8)])
    segs = feed(scans).segments(fresh=True)
    assert len(segs) == 1
    assert abs(segs[0].x2_m - segs[0].x1_m) > 11.5
    # The specular returns: the two left side sensors (yaw 90 deg) of every scan. Each is counted once, though
    # the returns near a cell border sit (and are fitted) in two cells.
    normal = sum(int((np.isfinite(r) & (np.abs(s[:, 2] - math.pi / 2) < 0.2)).sum()) for s, r in scans)
    assert 0.97 * normal <= segs[0].support <= normal
    unmerged = feed(scans, LineExtractorConfig(merge_rho_m=1e-9)).segments(fresh=True)
    assert len(unmerged) >= 4  # one piece per 3 m cell


def piece(theta: float, rho: float, tau0: float, tau1: float, ids: np.ndarray, robot: str) -> _Seg:
    """A piece fitted on exact returns from sensors 1 m off the line, one per id along [tau0, tau1]."""
    n, u = np.array([math.cos(theta), math.sin(theta)]), np.array([-math.sin(theta), math.cos(theta)])
    tau = np.linspace(tau0, tau1, len(ids))
    s = (rho - 1.0) * n + tau[:, None] * u
    t, r, cov, pts = _fit(np.column_stack([np.ones(len(ids)), s]), theta, LineExtractorConfig())
    return _Seg(pts, ids, t, r, cov, tau0, tau1, frozenset((robot,)))


def test_merge_joins_collinear_overlapping_pieces_only() -> None:
    cfg = LineExtractorConfig()
    a = piece(1.0, 5.0, 0.0, 2.0, np.arange(0, 50), "a")
    b = piece(1.0, 5.0, 1.5, 4.0, np.arange(40, 100), "b")  # overlaps a, shares ten returns
    merged = _merge_all([a, b], cfg)
    assert len(merged) == 1
    m = merged[0].public()
    assert m.support == 100 and m.robot_ids == ("a", "b")
    assert merged[0].tau0 == pytest.approx(0.0, abs=1e-9) and merged[0].tau1 == pytest.approx(4.0, abs=1e-9)
    assert m.rho_m == pytest.approx(5.0, abs=1e-9) and m.theta_rad == pytest.approx(1.0, abs=1e-6)
    # Normal reversed (same line written as theta + pi, -rho) still merges.
    flipped = _Seg(b.pts * np.array([-1.0, 1.0, 1.0]), b.ids, b.theta + math.pi, -b.rho, b.cov, -b.tau1, -b.tau0,
                   b.robots)
    assert len(_merge_all([a, flipped], cfg)) == 1
    for other in (
        piece(1.0, 5.1, 1.5, 4.0, np.arange(100, 160), "b"),  # 10 cm off
        piece(1.0 + math.radians(3.0), 5.0, 1.5, 4.0, np.arange(100, 160), "b"),  # 3 deg off
        piece(1.0, 5.0, 2.6, 4.0, np.arange(100, 160), "b"),  # 0.6 m gap
    ):
        assert len(_merge_all([a, other], cfg)) == 2


def test_batching_and_early_reads_do_not_matter_and_runs_repeat() -> None:
    walls = np.array([[-1.0, 2.0, 3.0, 2.0], [3.0, 2.0, 3.0, -3.0]])
    scans = drive(walls, [(0.0, 0.8), (1.9, 0.8), (1.9, -2.0)], seed=4)
    one_by_one = LineExtractor()
    for k, (s, r) in enumerate(scans):
        one_by_one.add_returns(s, r, BEAM, "r1")
        if k == len(scans) // 2:
            early = one_by_one.segments()
            assert one_by_one.segments() == early  # cached: nothing changed in between
    batched = LineExtractor()
    batched.add_returns(np.vstack([s for s, _ in scans]), np.concatenate([r for _, r in scans]), math.radians(30.0),
                        "r1")
    final = one_by_one.segments(fresh=True)
    assert len(final) == 2
    assert final == batched.segments(fresh=True) == feed(scans).segments(fresh=True)


def test_incremental_reads_and_bounded_memory() -> None:
    walls = np.array([[-1.0, 2.0, 13.0, 2.0]])
    scans = drive(walls, [(0.0, 0.8), (12.0, 0.8)])
    cfg = LineExtractorConfig(max_cell_returns=500)
    ex = LineExtractor(cfg)
    counts = []
    for k, (s, r) in enumerate(scans):
        ex.add_returns(s, r, BEAM, "r1")
        if k % 20 == 0:
            counts.append(len(ex.segments()))
    assert max(counts) >= 1 and ex.n_extractions > ex.n_cells  # cells were re-extracted as data came
    assert ex.n_buffered_rows <= cfg.max_cell_returns * ex.n_cells
    assert len(ex.segments(fresh=True)) == 1  # the newest 500 rows of each cell still give the wall


def test_ring_buffer_keeps_the_newest_rows_in_order() -> None:
    ex = LineExtractor(LineExtractorConfig(max_cell_returns=300))
    poses = np.column_stack([np.full(1000, 0.5), np.full(1000, 0.5), np.zeros(1000)])
    for chunk in np.array_split(np.arange(1000), 7):
        ex.add_returns(poses[chunk], np.full(len(chunk), 1.0), 0.2, "r1")
    cell = ex._cells[(0, 0)]
    np.testing.assert_array_equal(cell.rows()[:, 7], np.arange(700, 1000))


def test_ring_buffer_matches_a_plain_list_for_any_chunking() -> None:
    """_Cell's ring writes in two slices; against a plain list of every row kept, for chunks smaller
    than, equal to and larger than its capacity, wrapping at every offset."""
    from services.features.lines import _Cell

    rng = np.random.default_rng(3)
    for cap in (1, 7, 64):
        cell, kept, row = _Cell(cap), [], 0
        for k in [*rng.integers(1, 2 * cap + 2, 40), cap, 1, cap + 1]:
            rows = np.column_stack([np.arange(row, row + k, dtype=np.float64)] * 8)
            row += k
            cell.append(rows)
            kept = (kept + list(rows[:, 0]))[-cap:]
            np.testing.assert_array_equal(cell.rows()[:, 0], kept)
            assert cell.n == len(kept)


def test_no_echo_and_short_ranges_vote_for_nothing() -> None:
    ex = LineExtractor()
    poses = np.column_stack([np.linspace(0, 2, 50), np.zeros(50), np.full(50, math.pi / 2)])
    ex.add_returns(poses, np.full(50, np.nan), 0.5, "r1")
    ex.add_returns(poses, np.full(50, 0.15), 0.5, "r1")  # the sensor's minimum: a clamp, not a range
    ex.add_returns(poses, np.full(50, 4.0), 0.5, "r1")  # beyond the reliable range
    assert ex.segments(fresh=True) == []
    assert ex.n_buffered_rows > 0  # kept as free-space evidence (no-echo and long rows)


@pytest.mark.parametrize(
    ("poses", "ranges", "beam", "robot"),
    [
        (np.zeros((3, 2)), np.ones(3), 0.5, "r"),
        (np.zeros((3, 3)), np.ones(4), 0.5, "r"),
        (np.zeros((3, 3)), np.ones(3), np.ones(2), "r"),
        (np.full((3, 3), np.nan), np.ones(3), 0.5, "r"),
        (np.zeros((3, 3)), -np.ones(3), 0.5, "r"),
        (np.zeros((3, 3)), np.full(3, np.inf), 0.5, "r"),
        (np.zeros((3, 3)), np.ones(3), 0.0, "r"),
        (np.zeros((3, 3)), np.ones(3), 4.0, "r"),
        (np.zeros((3, 3)), np.ones(3), 0.5, ""),
        (np.zeros((3, 3)), ["a", "b", "c"], 0.5, "r"),
    ],
)
def test_add_returns_rejects_bad_input(poses, ranges, beam, robot) -> None:
    with pytest.raises(BadRequestError):
        LineExtractor().add_returns(poses, ranges, beam, robot)


def test_config_is_validated() -> None:
    for bad in (dict(n_theta=361), dict(rho_step_m=0.0), dict(min_range_m=5.0), dict(max_peaks=0),
                dict(free_margin_m=-1.0), dict(cell_size_m=math.nan)):
        with pytest.raises(BadRequestError):
            LineExtractorConfig(**bad)  # type: ignore[arg-type]


def test_dict_and_geojson_forms() -> None:
    walls = np.array([[-1.0, 2.0, 6.0, 2.0]])
    segs = feed(drive(walls, [(0.5, 0.8), (4.5, 0.8)])).segments(fresh=True)
    d = json.loads(json.dumps(segs[0].to_dict()))
    assert WallSegment.from_dict(d) == segs[0]
    assert d["length_m"] == pytest.approx(segs[0].length_m)
    gj = json.loads(json.dumps(segments_to_geojson(segs)))
    assert gj["type"] == "FeatureCollection" and len(gj["features"]) == 1
    f = gj["features"][0]
    assert f["geometry"] == {"type": "LineString", "coordinates": [[segs[0].x1_m, segs[0].y1_m],
                                                                   [segs[0].x2_m, segs[0].y2_m]]}
    assert f["properties"]["robot_ids"] == ["r1"] and "x1_m" not in f["properties"]


# -- quality on the office world -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def office() -> tuple[OfficeRun, list[WallSegment], tuple[float, float, np.ndarray]]:
    run = simulate_office()
    segs = extract(run).segments(fresh=True)
    return run, segs, quality(run, as_array(segs))


# Measured (seed 1, 3 robots x 1000 scans, true poses): recall 0.974, precision 0.968; over seeds 1-4 recall
# 0.974-0.980, precision 0.953-0.985 (bench/bench_lines.py prints them, and the odometry-pose numbers).
MIN_RECALL, MIN_PRECISION = 0.93, 0.92


def test_office_walls_recovered(office) -> None:
    run, segs, (recall, precision, vis) = office
    length = float(np.hypot(vis[:, 2] - vis[:, 0], vis[:, 3] - vis[:, 1]).sum())
    assert 60.0 < length < 200.0  # the visible ground truth is a real share of the office's 227 m of surface
    assert recall >= MIN_RECALL, f"recall {recall:.3f}"
    assert precision >= MIN_PRECISION, f"precision {precision:.3f}"
    assert {r for s in segs for r in s.robot_ids} == set(run.robot_ids)


def transformed(segs: np.ndarray, rotate_rad: float = 0.0, shift_m: float = 0.0) -> np.ndarray:
    """Segments rotated about their midpoints and shifted along their normals."""
    mid = 0.5 * (segs[:, :2] + segs[:, 2:])
    half = 0.5 * (segs[:, 2:] - segs[:, :2])
    c, s = math.cos(rotate_rad), math.sin(rotate_rad)
    half = np.column_stack([c * half[:, 0] - s * half[:, 1], s * half[:, 0] + c * half[:, 1]])
    normal = np.column_stack([-half[:, 1], half[:, 0]]) / np.linalg.norm(half, axis=1, keepdims=True)
    mid = mid + shift_m * normal
    return np.hstack([mid - half, mid + half])


@pytest.mark.parametrize(("rotate_deg", "shift_m"), [(5.0, 0.0), (0.0, 0.2)])
def test_quality_metric_fails_a_broken_extractor(office, rotate_deg: float, shift_m: float) -> None:
    run, segs, (_, _, vis) = office
    broken = transformed(as_array(segs), math.radians(rotate_deg), shift_m)
    recall, precision = covered_fraction(vis, broken), covered_fraction(broken, run.surfaces)
    # Measured: 0.00 / 0.00 rotated; 0.20 / 0.41 shifted (a face moved 20 cm often lands near the other face of
    # a 15 cm wall, which is a surface too).
    assert recall < 0.5 and precision < 0.5, (recall, precision)
    assert recall < MIN_RECALL and precision < MIN_PRECISION
