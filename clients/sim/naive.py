"""The naive axis-only baseline map (issue 13): what a beginner writes, the yardstick of the real-like bench.

For every echo of every scan (no rate limit, every sensor kind alike), in arrival order: the sensor's
world pose is the scan's odometry pose composed with the sensor's mount (exactly the poses the mapper
uses); the beam is taken to be its axis alone, a ray from the sensor to the echo point at the reported
range. Every cell that ray passes through (clients/sim/raycells.py) before the echo's cell gets
``FREE_LOGODDS`` (-0.4), the echo's cell ``OCCUPIED_LOGODDS`` (+0.85), each clamped to +-``CLAMP`` (7)
right after its update. A reading without an echo changes nothing. The grid is dense, ``(rows, cols)``,
aligned with a ground-truth grid (its origin and resolution); cells outside it are dropped.

One echo makes its cell occupied (p = 0.70 > 0.65); one pass makes a cell only undecided (p = 0.40), two
make it free (0.31 < 0.35). ``tests/unit/test_real_like_scoring.py`` checks the kernel against a slow twin.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numba
import numpy as np

from clients.sim.groundtruth import GroundTruth
from clients.sim.raycells import max_cells, segment_cells
from clients.sim.scoring import compose_mounts, sensor_table
from schemas.wire import RobotConfig, Scan

FREE_LOGODDS = -0.4
OCCUPIED_LOGODDS = 0.85
CLAMP = 7.0


@numba.njit(cache=True, nogil=True)
def _integrate(  # noqa: PLR0917 (the arrays of the readings)
    sensor_poses: np.ndarray, ranges: np.ndarray, grid: np.ndarray, ox: float, oy: float, s: float,
    l_free: float, l_occ: float, clamp: float, buf: np.ndarray,
) -> None:  # fmt: skip
    """Add the readings (sensor poses ``(n, 3)``, ranges ``(n,)`` m, NaN no echo) to ``grid (rows, cols)``
    in order; ``buf`` a ``(k, 2)`` int64 scratch."""
    rows, cols = grid.shape
    for i in range(sensor_poses.shape[0]):
        rng = ranges[i]
        if math.isnan(rng):
            continue
        x, y, yaw = sensor_poses[i, 0], sensor_poses[i, 1], sensor_poses[i, 2]
        ex, ey = x + rng * math.cos(yaw), y + rng * math.sin(yaw)
        n = segment_cells((x - ox) / s, (y - oy) / s, (ex - ox) / s, (ey - oy) / s, buf)
        for q in range(n):
            r, c = buf[q, 0], buf[q, 1]
            if 0 <= r < rows and 0 <= c < cols:
                if q < n - 1:
                    grid[r, c] = max(grid[r, c] + l_free, -clamp)
                else:
                    grid[r, c] = min(grid[r, c] + l_occ, clamp)


def reading_arrays(
    scans: Iterable[tuple[str, Scan]], configs: dict[str, RobotConfig]
) -> tuple[np.ndarray, np.ndarray]:
    """(sensor world poses ``(n, 3)``, ranges ``(n,)`` with NaN for no echo) of every reading of the scans
    ``(robot_id, scan)``, in arrival order and config order within a scan."""
    tables = {rid: sensor_table(cfg)[0] for rid, cfg in configs.items()}
    poses, ranges = [], []
    for robot_id, scan in scans:
        odom = np.array([[scan.odom.x_m, scan.odom.y_m, scan.odom.yaw_rad]])
        poses.append(compose_mounts(odom, tables[robot_id])[0])
        ranges.append(np.array([np.nan if r is None else r for r in scan.ranges_m], dtype=np.float64))
    if not poses:
        return np.empty((0, 3)), np.empty(0)
    return np.vstack(poses), np.concatenate(ranges)


def naive_logodds(
    truth: GroundTruth, scans: Iterable[tuple[str, Scan]], configs: dict[str, RobotConfig]
) -> np.ndarray:
    """The naive map of the scans ``(robot_id, scan)`` as log-odds ``(rows, cols) float64`` on the truth grid."""
    poses, ranges = reading_arrays(scans, configs)
    grid = np.zeros(truth.grid.shape, dtype=np.float64)
    if len(ranges) and np.isfinite(ranges).any():
        s = truth.resolution_m
        buf = np.empty((max_cells(float(np.nanmax(ranges)) / s), 2), dtype=np.int64)
        _integrate(np.ascontiguousarray(poses), np.ascontiguousarray(ranges), grid, truth.origin_x_m,
                   truth.origin_y_m, s, FREE_LOGODDS, OCCUPIED_LOGODDS, CLAMP, buf)  # fmt: skip
    return grid


def probabilities(logodds: np.ndarray) -> np.ndarray:
    """p = 1 / (1 + exp(-L)), same shape."""
    out: np.ndarray = 1.0 / (1.0 + np.exp(-np.asarray(logodds, dtype=np.float64)))
    return out


def naive_map(truth: GroundTruth, scans: Iterable[tuple[str, Scan]], configs: dict[str, RobotConfig]) -> np.ndarray:
    """The naive map as probabilities ``(rows, cols)`` aligned with ``truth`` (0.5 where nothing was seen)."""
    return probabilities(naive_logodds(truth, scans, configs))
