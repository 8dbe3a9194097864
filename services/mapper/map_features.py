"""Derived features of one map kept by the mapper: trajectories and the state graph, wall lines.

Trajectories are the robots' poses as the mapper integrated them (one sample per 5 cm or 5 deg,
bounded per robot). The state graph of docs/algorithms.md §9 is built from them on request: each
trajectory is discretised into classified nodes and turning actions on the current map, the counts
are pooled over the fleet, and the result is cached by map version.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from typing import Any

import numpy as np

from services.features.lines import LineExtractor, WallSegment
from services.planning.topology import TopologyGraph, discretise_trajectory, grid_classifier

# Samples kept per robot: 50,000 x 5 cm = 2.5 km of path.
MAX_SAMPLES = 50_000
MIN_STEP_M = 0.05
MIN_TURN_RAD = math.radians(5.0)


class _Picklable:
    """Locks are dropped from a pickle and recreated on load (snapshots)."""

    _LOCKS: tuple[str, ...] = ("_lock",)

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in self._LOCKS}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        for name in self._LOCKS:
            setattr(self, name, threading.Lock())


class Trajectories(_Picklable):
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._poses: dict[str, deque[tuple[float, float, float]]] = {}

    def note(self, robot_id: str, pose: np.ndarray) -> None:
        x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
        with self._lock:
            track = self._poses.get(robot_id)
            if track is None:
                track = self._poses[robot_id] = deque(maxlen=MAX_SAMPLES)
            if track:
                lx, ly, lt = track[-1]
                if math.hypot(x - lx, y - ly) < MIN_STEP_M and abs(math.remainder(th - lt, math.tau)) < MIN_TURN_RAD:
                    return
            track.append((x, y, th))

    def snapshot(self) -> dict[str, np.ndarray]:
        with self._lock:
            return {r: np.array(t, dtype=np.float64) for r, t in sorted(self._poses.items()) if len(t) >= 2}


class GraphCache(_Picklable):
    """The state graph of a map, rebuilt when the map's version changed since the last build."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._built: tuple[int, TopologyGraph] | None = None

    def graph(self, version: int, trajectories: Trajectories, region: tuple[np.ndarray, float, float, float]
              ) -> TopologyGraph:
        with self._lock:
            if self._built is not None and self._built[0] == version:
                return self._built[1]
        log_odds, ox, oy, res = region
        graph = TopologyGraph()
        if log_odds.size:
            classify = grid_classifier(log_odds, ox, oy, res)
            for robot_id, poses in trajectories.snapshot().items():
                graph.add(robot_id, discretise_trajectory(poses, classify))
        with self._lock:
            self._built = (version, graph)
        return graph


# Scans of one robot whose returns are handed to the extractor in one call (a call costs about as much
# as 40 returns, so per-scan calls would cost ten times more); a robot's lines lag it by at most this.
DRAIN_EVERY_SCANS = 64


class WallLines(_Picklable):
    """The map's Hough line extractor (docs/algorithms.md §7), fed from the mapper thread in batches.

    The mapper appends each scan's sonar echoes to its robot's buffer; every DRAIN_EVERY_SCANS scans of
    a robot, that buffer goes to the extractor in one call. The batch points depend only on each
    robot's own stream, so the same input gives the same lines. Readers extract under the extractor's
    lock (incremental: a cell is re-fitted once its returns grew by a quarter) and never touch the
    buffers.
    """

    _LOCKS = ("_lock",)

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._buffers: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
        self._extractor = LineExtractor()

    def add(self, robot_id: str, sensor_poses: np.ndarray, ranges_m: np.ndarray, beam_rad: np.ndarray) -> None:
        """Mapper thread only."""
        parts = self._buffers.setdefault(robot_id, [])
        parts.append((sensor_poses, ranges_m, beam_rad))
        if len(parts) >= DRAIN_EVERY_SCANS:
            self._buffers[robot_id] = []
            poses, ranges, beams = (np.concatenate([p[k] for p in parts]) for k in range(3))
            with self._lock:
                self._extractor.add_returns(poses, ranges, beams, robot_id)

    def segments(self) -> list[WallSegment]:
        with self._lock:
            return self._extractor.segments()
