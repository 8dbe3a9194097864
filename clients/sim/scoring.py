"""Scores of an occupancy map against a world's ground truth, on the cells a sensor could have seen (issue 13).

A probability grid ``p (rows, cols)`` aligned with a ``GroundTruth`` (same origin and resolution; p = 0.5
unknown) is read as: *predicted occupied* iff ``p > occ_thresh`` (0.65), *predicted free* iff
``p < free_thresh`` (0.35), undecided otherwise.

**Observable** (``observable_cells``): a cell is *seen* if an ideal ray of some sensor at some true sensor
pose of the run passes through it: rays fan out over each sensor's full beam aperture (spaced so that they
are half a cell apart at the sensor's maximum range), each from the true sensor pose (the robot's true pose
composed with the sensor's mount in its config) to the first world surface it meets or to the maximum
range, whichever is nearer; every cell the ray passes through, the one holding the surface point it stops
at included, is seen. Only poses at which the robot moved ``min_move_m`` (0.1 m) or turned
``min_turn_deg`` (5 deg) since the last pose used count (the rest add next to nothing). No specular or
range-noise model: what the geometry lets a sensor see, whether or not its echo came back. *Observable
walls*: seen cells whose truth is OCCUPIED; *observable cells*: seen cells whose truth is FREE or
OCCUPIED. Walls behind other walls, out of every beam or beyond every range do not count.

Scores (``score_map``), ``near_m`` = 0.2 m:

- ``precision``: predicted-occupied cells (anywhere on the grid) whose centre lies within ``near_m`` of
  a world surface / predicted-occupied cells;
- ``recall``: observable walls with a predicted-occupied cell whose centre lies within ``near_m`` of
  theirs / observable walls;
- ``f1``: 2 P R / (P + R);
- ``false_free``: observable walls predicted free / observable walls;
- ``coverage``: observable cells predicted occupied or free / observable cells (for information).

Each ratio is 0 where its denominator is 0.

Issue 13's targets for the mapper's default settings, against the naive axis-only baseline of the same
run (clients/sim/naive.py): ``F1_RATIO_TARGET`` (F1 at least 1.5 times the baseline's) and
``FALSE_FREE_TARGET`` (at most 3 % of the observable walls read free), in every scenario.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numba
import numpy as np

from clients.sim.groundtruth import EXCLUDED, OCCUPIED, GroundTruth
from clients.sim.raycells import first_surface, max_cells, segment_cells
from clients.sim.world import World, point_segment_distance
from schemas.wire import RobotConfig

OCC_THRESH = 0.65
FREE_THRESH = 0.35
NEAR_M = 0.2
MIN_MOVE_M = 0.1
MIN_TURN_DEG = 5.0
F1_RATIO_TARGET = 1.5
FALSE_FREE_TARGET = 0.03


def sensor_table(config: RobotConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mounts (m, 3) [x_m, y_m, yaw_rad] in the robot frame, beam widths (m,) rad, max ranges (m,) m)."""
    s = config.sensors
    mounts = np.array([[x.mount.x_m, x.mount.y_m, math.radians(x.mount.yaw_deg)] for x in s], dtype=np.float64)
    beam = np.array([math.radians(x.beam_width_deg) for x in s], dtype=np.float64)
    rmax = np.array([x.max_range_m for x in s], dtype=np.float64)
    return mounts.reshape(-1, 3), beam, rmax


def compose_mounts(poses: np.ndarray, mounts: np.ndarray) -> np.ndarray:
    """Sensor world poses ``(n, m, 3)`` of robot poses ``(n, 3)`` and mounts ``(m, 3)``: pose (+) mount, the
    heading wrapped to (-pi, pi] (the mapper's composition)."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 1, 3)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    mx, my, myaw = mounts[None, :, 0], mounts[None, :, 1], mounts[None, :, 2]
    yaw = p[..., 2] + myaw
    return np.stack([p[..., 0] + mx * c - my * s, p[..., 1] + mx * s + my * c, np.arctan2(np.sin(yaw), np.cos(yaw))],
                    axis=-1)  # fmt: skip


def thin_poses(poses: np.ndarray, min_move_m: float = MIN_MOVE_M, min_turn_deg: float = MIN_TURN_DEG) -> np.ndarray:
    """Indices of the poses ``(n, 3)`` kept: the first, then each that moved ``min_move_m`` or turned
    ``min_turn_deg`` since the last kept one."""
    keep: list[int] = []
    turn = math.radians(min_turn_deg)
    last = None
    for k, (x, y, yaw) in enumerate(np.asarray(poses, dtype=np.float64)):
        if (last is None or math.hypot(x - last[0], y - last[1]) >= min_move_m
                or abs(math.remainder(yaw - last[2], math.tau)) >= turn):
            keep.append(k)
            last = (x, y, yaw)
    return np.asarray(keep, dtype=np.int64)


@numba.njit(cache=True, nogil=True)
def _seen(  # noqa: PLR0917 (the arrays of the ray fan)
    poses: np.ndarray, beam: np.ndarray, rmax: np.ndarray, seg: np.ndarray, ox: float, oy: float, s: float,
    spacing_m: float, seen: np.ndarray, buf: np.ndarray,
) -> None:  # fmt: skip
    """Mark in ``seen (rows, cols)`` every cell an ideal ray of the beams passes through (module docstring):
    sensor poses ``(n, 3)``, full apertures and max ranges ``(n,)``; ``buf`` a ``(k, 2)`` int64 scratch."""
    rows, cols = seen.shape
    for i in range(poses.shape[0]):
        x, y, yaw, r_max = poses[i, 0], poses[i, 1], poses[i, 2], rmax[i]
        n_rays = math.ceil(beam[i] * r_max / spacing_m) + 1
        for k in range(n_rays):
            a = yaw + beam[i] * (k / (n_rays - 1) - 0.5)
            dx, dy = math.cos(a), math.sin(a)
            t = min(first_surface(x, y, dx, dy, seg), r_max)
            n = segment_cells((x - ox) / s, (y - oy) / s, (x + t * dx - ox) / s, (y + t * dy - oy) / s, buf)
            for q in range(n):
                r, c = buf[q, 0], buf[q, 1]
                if 0 <= r < rows and 0 <= c < cols:
                    seen[r, c] = True


@dataclass(frozen=True)
class Observable:
    """Boolean ``(rows, cols)`` masks on a truth grid (module docstring): ``seen`` by an ideal ray, and of
    those the ``walls`` (truth OCCUPIED) and ``cells`` (truth FREE or OCCUPIED)."""

    seen: np.ndarray
    walls: np.ndarray
    cells: np.ndarray


def observable_from_sensor_poses(
    truth: GroundTruth, world: World, sensor_poses: np.ndarray, beam_rad: np.ndarray, max_range_m: np.ndarray
) -> Observable:
    """The cells seen from sensor poses ``(n, 3)`` with full apertures and max ranges ``(n,)``."""
    poses = np.ascontiguousarray(sensor_poses, dtype=np.float64).reshape(-1, 3)
    beam = np.ascontiguousarray(beam_rad, dtype=np.float64).reshape(-1)
    rmax = np.ascontiguousarray(max_range_m, dtype=np.float64).reshape(-1)
    s = truth.resolution_m
    seen = np.zeros(truth.grid.shape, dtype=np.bool_)
    if len(poses):
        buf = np.empty((max_cells(float(rmax.max()) / s), 2), dtype=np.int64)
        _seen(poses, beam, rmax, np.ascontiguousarray(world.segments), truth.origin_x_m, truth.origin_y_m, s,
              0.5 * s, seen, buf)  # fmt: skip
    return Observable(seen, seen & (truth.grid == OCCUPIED), seen & (truth.grid != EXCLUDED))


def observable_cells(
    truth: GroundTruth, world: World, true_poses: Mapping[str, np.ndarray], configs: Mapping[str, RobotConfig],
    *, min_move_m: float = MIN_MOVE_M, min_turn_deg: float = MIN_TURN_DEG,
) -> Observable:  # fmt: skip
    """The cells seen by the robots' sensors (``configs[robot_id]`` mounts) from their true robot poses
    ``true_poses[robot_id] (n, 3)``, thinned by ``thin_poses``."""
    poses, beams, ranges = [], [], []
    for robot_id, robot_poses in true_poses.items():
        mounts, beam, rmax = sensor_table(configs[robot_id])
        kept = np.asarray(robot_poses, dtype=np.float64).reshape(-1, 3)
        kept = kept[thin_poses(kept, min_move_m, min_turn_deg)]
        poses.append(compose_mounts(kept, mounts).reshape(-1, 3))
        beams.append(np.tile(beam, len(kept)))
        ranges.append(np.tile(rmax, len(kept)))
    if not poses:
        return observable_from_sensor_poses(truth, world, np.empty((0, 3)), np.empty(0), np.empty(0))
    return observable_from_sensor_poses(truth, world, np.vstack(poses), np.concatenate(beams),
                                        np.concatenate(ranges))  # fmt: skip


def cell_centres(truth: GroundTruth) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) ``(rows, cols)`` of the truth grid's cell centres, metres."""
    rows, cols = truth.grid.shape
    s = truth.resolution_m
    gx, gy = np.meshgrid(truth.origin_x_m + (np.arange(cols) + 0.5) * s, truth.origin_y_m + (np.arange(rows) + 0.5) * s)
    return gx, gy


def surface_distance_m(truth: GroundTruth, world: World, chunk: int = 8192) -> np.ndarray:
    """Distance ``(rows, cols)`` m from each cell centre to the nearest world surface."""
    gx, gy = cell_centres(truth)
    px, py = gx.ravel(), gy.ravel()
    out = np.empty(px.size)
    for k in range(0, px.size, chunk):  # in chunks: the point x segment matrix of a whole map is large
        out[k : k + chunk] = point_segment_distance(px[k : k + chunk], py[k : k + chunk], world.segments)
    return out.reshape(gx.shape)


def dilate_disc(mask: np.ndarray, radius_cells: float) -> np.ndarray:
    """Cells whose centre lies within ``radius_cells`` (centre to centre) of a True cell of ``mask``."""
    n = math.floor(radius_cells + 1e-9)
    out = mask.copy()
    rows, cols = mask.shape
    for dr in range(-n, n + 1):
        for dc in range(-n, n + 1):
            if (dr or dc) and dr * dr + dc * dc <= radius_cells * radius_cells + 1e-9:
                dst = out[max(0, dr) : rows + min(0, dr), max(0, dc) : cols + min(0, dc)]
                dst |= mask[max(0, -dr) : rows + min(0, -dr), max(0, -dc) : cols + min(0, -dc)]
    return out


@dataclass(frozen=True)
class MapScores:
    """The module docstring's scores, and their counts: predicted-occupied cells, observable walls and
    observable cells."""

    precision: float
    recall: float
    f1: float
    false_free: float
    coverage: float
    n_occupied: int
    n_walls: int
    n_cells: int


def _ratio(a: float, b: float) -> float:
    return 0.0 if b == 0 else a / b


def score_map(  # noqa: PLR0917
    p: np.ndarray, truth: GroundTruth, observable: Observable, surface_m: np.ndarray,
    near_m: float = NEAR_M, occ_thresh: float = OCC_THRESH, free_thresh: float = FREE_THRESH,
) -> MapScores:  # fmt: skip
    """Scores of a probability grid ``p (rows, cols)`` aligned with ``truth``; ``surface_m`` is
    ``surface_distance_m(truth, world)``."""
    p = np.asarray(p, dtype=np.float64)
    if p.shape != truth.grid.shape:
        msg = f"map shape {p.shape} differs from the truth's {truth.grid.shape}; align it first"
        raise ValueError(msg)
    pred_occ = p > occ_thresh
    pred_free = p < free_thresh
    n_occ = int(pred_occ.sum())
    precision = _ratio(int((pred_occ & (surface_m <= near_m)).sum()), n_occ)
    walls = observable.walls
    n_walls = int(walls.sum())
    near_occ = dilate_disc(pred_occ, near_m / truth.resolution_m)
    recall = _ratio(int((near_occ & walls).sum()), n_walls)
    cells = observable.cells
    return MapScores(
        precision=precision,
        recall=recall,
        f1=_ratio(2.0 * precision * recall, precision + recall),
        false_free=_ratio(int((pred_free & walls).sum()), n_walls),
        coverage=_ratio(int(((pred_occ | pred_free) & cells).sum()), int(cells.sum())),
        n_occupied=n_occ,
        n_walls=n_walls,
        n_cells=int(cells.sum()),
    )


@dataclass(frozen=True)
class Scorer:
    """What scoring maps of one run at one resolution needs, computed once: truth, observable masks and
    surface distances."""

    truth: GroundTruth
    observable: Observable
    surface_m: np.ndarray

    @classmethod
    def for_run(
        cls, truth: GroundTruth, world: World, true_poses: Mapping[str, np.ndarray],
        configs: Mapping[str, RobotConfig],
    ) -> Scorer:  # fmt: skip
        return cls(truth, observable_cells(truth, world, true_poses, configs), surface_distance_m(truth, world))

    def score(self, p: np.ndarray, **kw: float) -> MapScores:
        return score_map(p, self.truth, self.observable, self.surface_m, **kw)
