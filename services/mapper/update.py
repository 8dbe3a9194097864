"""Public entry points of the grid update: validate, find the tiles, run a kernel (mapper.kernels)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from schemas.models import ConventionalModel
from services.mapper import kernels, kernels_common
from services.mapper.sensor_model import MAX_BEAM_WIDTH_RAD, SonarModelParams, packed_params
from services.mapper.tiles import TileMap
from services.runtime.errors import BadRequestError

Model = ConventionalModel

_MODELS = {"halting": kernels.MODEL_HALTING, "simplified": kernels.MODEL_SIMPLIFIED}
# A reading may reach at most this many cells from its sensor (50 m at 5 mm).
MAX_REACH_CELLS = 10_000
# Sensors farther from the origin than this many cells are refused: their cell indices, footprint added,
# must stay exact in float64 and far inside int64 (2^40 cells is 55,000 km at 5 cm).
MAX_COORD_CELLS = 2**40
# Largest slot table of one kernel call; readings spread wider are integrated in consecutive groups.
_MAX_LUT_ENTRIES = 1 << 16
_CHECKS = {
    1: "sensor_poses must be finite",
    2: "ranges_m of readings with an echo must be finite and >= 0",
    3: f"beam_width_rad must be in (0, {MAX_BEAM_WIDTH_RAD:.6f}] (120 deg)",
    4: "need finite 0 <= min_range_m < max_range_m for every reading",
    5: f"max_range_m reaches more than {MAX_REACH_CELLS} cells",
}


def as_float_array(name: str, value: ArrayLike, n: int) -> np.ndarray:
    """(n,) C-contiguous float64 from a scalar or an (n,) array."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        msg = f"{name} must be numeric: {exc}"
        raise BadRequestError(msg) from exc
    if arr.ndim == 0:
        return np.full(n, float(arr))
    if arr.shape != (n,):
        msg = f"{name} must be a scalar or have shape ({n},), got {arr.shape}"
        raise BadRequestError(msg)
    return np.ascontiguousarray(arr)


def as_echo_u8(echo: ArrayLike, n: int) -> np.ndarray:
    arr = np.asarray(echo)
    if arr.shape != (n,):
        msg = f"echo must have shape ({n},), got {arr.shape}"
        raise BadRequestError(msg)
    if arr.dtype == np.bool_:
        return np.ascontiguousarray(arr).view(np.uint8)
    if arr.dtype.kind not in "iu" or (n and (arr.min() < 0 or arr.max() > 1)):
        msg = f"echo must be boolean (or 0/1 integers), got dtype {arr.dtype}"
        raise BadRequestError(msg)
    return arr.astype(np.uint8)


@dataclass(frozen=True)
class Readings:
    """Validated readings as the kernels take them: C-contiguous float64 (n,) arrays, poses (n, 3)."""

    poses: np.ndarray
    ranges: np.ndarray  # the range of each echo, NaN-free (kernels._check_readings fills it)
    echo_u8: np.ndarray
    beam: np.ndarray
    rmin: np.ndarray
    rmax: np.ndarray

    @property
    def n(self) -> int:
        return int(self.poses.shape[0])


def validated_readings(  # noqa: PLR0917 (the wrappers pass their arguments through positionally)
    tilemap: TileMap,
    sensor_poses: ArrayLike,
    ranges_m: ArrayLike,
    echo: ArrayLike,
    beam_width_rad: ArrayLike,
    min_range_m: ArrayLike,
    max_range_m: ArrayLike,
) -> Readings:
    """Shapes, dtypes and limits shared by every sonar update wrapper; raises BadRequestError."""
    try:
        poses = np.ascontiguousarray(np.asarray(sensor_poses, dtype=np.float64))
    except (TypeError, ValueError) as exc:
        msg = f"sensor_poses must be numeric: {exc}"
        raise BadRequestError(msg) from exc
    if poses.ndim != 2 or poses.shape[1] != 3:
        msg = f"sensor_poses must have shape (n, 3) [x_m, y_m, yaw_rad], got {poses.shape}"
        raise BadRequestError(msg)
    n = poses.shape[0]
    echo_u8 = as_echo_u8(echo, n)
    raw_ranges = as_float_array("ranges_m", ranges_m, n)
    beam = as_float_array("beam_width_rad", beam_width_rad, n)
    rmin = as_float_array("min_range_m", min_range_m, n)
    rmax = as_float_array("max_range_m", max_range_m, n)
    ranges = np.empty(n)
    failed = kernels._check_readings(poses, raw_ranges, echo_u8, beam, rmin, rmax, MAX_BEAM_WIDTH_RAD,
                                     MAX_REACH_CELLS * tilemap.resolution_m, ranges)  # fmt: skip
    if failed:
        raise BadRequestError(_CHECKS[failed])
    check_positions(poses, tilemap.resolution_m)
    return Readings(poses, ranges, echo_u8, beam, rmin, rmax)


def check_positions(poses: np.ndarray, resolution_m: float) -> None:
    """Refuse finite sensor poses (n, 3) farther than MAX_COORD_CELLS cells from the origin."""
    if poses.shape[0] and float(np.abs(poses[:, :2]).max()) > MAX_COORD_CELLS * resolution_m:
        msg = f"sensor_poses must be within {MAX_COORD_CELLS * resolution_m:.6g} m of the origin"
        raise BadRequestError(msg)


def integrate_readings(  # noqa: PLR0917 (the mapper calls it positionally)
    tilemap: TileMap,
    model: Model,
    sensor_poses: ArrayLike,
    ranges_m: ArrayLike,
    echo: ArrayLike,
    beam_width_rad: ArrayLike,
    min_range_m: ArrayLike,
    max_range_m: ArrayLike,
    params: SonarModelParams,
) -> int:
    """Integrate n sonar readings, in order, into ``tilemap``; return the number of cell updates.

    sensor_poses (n, 3) [x_m, y_m, yaw_rad] of the transducers in the map frame; ranges_m (n,); echo (n,)
    bool (False: no echo, the range is ignored and may be NaN); beam_width_rad, min_range_m, max_range_m:
    scalars or (n,). An echo at or beyond max_range_m counts as no echo. Raises BadRequestError on bad
    input, before anything is written. The caller holds the map's lock.
    """
    if model not in _MODELS:
        msg = f"model must be 'halting' or 'simplified', got {model!r}"
        raise BadRequestError(msg)
    if not isinstance(params, SonarModelParams):
        msg = f"params must be SonarModelParams, got {type(params).__name__}"
        raise BadRequestError(msg)
    rd = validated_readings(tilemap, sensor_poses, ranges_m, echo, beam_width_rad, min_range_m, max_range_m)
    if rd.n == 0:
        return 0
    res = tilemap.resolution_m
    poses, ranges, echo_u8, beam, rmin, rmax = rd.poses, rd.ranges, rd.echo_u8, rd.beam, rd.rmin, rd.rmax
    packed = packed_params(params)
    code = _MODELS[model]
    boxes = kernels._footprint_bboxes(code, res, poses, ranges, echo_u8, beam, rmin, rmax, packed)
    kernel = kernels._update_halting if code == kernels.MODEL_HALTING else kernels._update_simplified
    tc = tilemap.tile_cells

    def call(pool: np.ndarray, lut: np.ndarray, tx0: int, ty0: int, lo: int, hi: int) -> int:  # noqa: PLR0917
        return int(kernel(pool, lut, tx0, ty0, tc, res, poses[lo:hi], ranges[lo:hi], echo_u8[lo:hi], beam[lo:hi],
                          rmin[lo:hi], rmax[lo:hi], packed))  # fmt: skip

    return run_windows(tilemap, boxes, call)


# A kernel over readings [lo, hi) in one window: (pool, lut, tx0, ty0, lo, hi) -> cell updates.
WindowCall = Callable[[np.ndarray, np.ndarray, int, int, int, int], int]


def run_windows(tilemap: TileMap, boxes: np.ndarray, call: WindowCall) -> int:
    """The window driver of every update: ``call`` once per group of consecutive readings (``_groups``) whose
    footprint boxes (n, 5) [ix0, iy0, ix1, iy1, live] share one window, over the union of the group's live
    boxes (only the tiles some box meets are allocated); the union is marked touched. Returns the calls'
    total. Groups without a live box are skipped."""
    tc = tilemap.tile_cells
    total = 0
    for lo, hi in _groups(boxes, tc):
        ix0, iy0, ix1, iy1, live = kernels_common.union_box(boxes, lo, hi)
        if live == 0:
            continue
        pool, lut, tx0, ty0 = _window(tilemap, boxes, lo, hi, (ix0, iy0, ix1, iy1))
        total += call(pool, lut, tx0, ty0, lo, hi)
        tilemap.mark_touched(ix0, iy0, ix1, iy1)
    return total


def _lut_entries(box: tuple[int, int, int, int], tc: int) -> int:
    return (box[2] // tc - box[0] // tc + 1) * (box[3] // tc - box[1] // tc + 1)


def _groups(boxes: np.ndarray, tc: int) -> list[tuple[int, int]]:
    """Consecutive reading ranges [lo, hi) whose union box needs at most _MAX_LUT_ENTRIES table slots."""
    n = boxes.shape[0]
    *box, live = kernels_common.union_box(boxes, 0, n)
    if live == 0 or _lut_entries((box[0], box[1], box[2], box[3]), tc) <= _MAX_LUT_ENTRIES:
        return [(0, n)]
    out: list[tuple[int, int]] = []
    start = 0
    acc: tuple[int, int, int, int] | None = None
    for k in range(n):
        if boxes[k, 4] != 1:
            continue
        b = (int(boxes[k, 0]), int(boxes[k, 1]), int(boxes[k, 2]), int(boxes[k, 3]))
        cand = (
            b if acc is None else (min(acc[0], b[0]), min(acc[1], b[1]), max(acc[2], b[2]), max(acc[3], b[3]))
        )
        if acc is not None and _lut_entries(cand, tc) > _MAX_LUT_ENTRIES:
            out.append((start, k))
            start, acc = k, b
        else:
            acc = cand
    out.append((start, n))
    return out


def _window(
    tilemap: TileMap, boxes: np.ndarray, lo: int, hi: int, union: tuple[int, int, int, int]
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """One window over the union box; only the tiles some reading's box meets are allocated."""
    tc = tilemap.tile_cells
    ix0, iy0, ix1, iy1 = union
    tx0, ty0 = ix0 // tc, iy0 // tc
    need = kernels_common.tiles_needed(boxes, lo, hi, tc, tx0, ty0, iy1 // tc - ty0 + 1, ix1 // tc - tx0 + 1)
    if need.all():
        return tilemap.window(ix0, iy0, ix1, iy1)
    ty, tx = np.nonzero(need)
    tilemap.ensure_tiles([(int(a) + tx0, int(b) + ty0) for a, b in zip(tx, ty, strict=True)])
    return tilemap.window(ix0, iy0, ix1, iy1, allocate=False)


def sensor_world_poses(robot_pose: ArrayLike, mounts: ArrayLike) -> np.ndarray:
    """World poses x_s = x_r (+) m_j (docs/algorithms.md §1.2), (m, 3), of mounts (m, 3) [x_m, y_m, yaw_rad]."""
    try:
        xr = np.asarray(robot_pose, dtype=np.float64)
        m = np.asarray(mounts, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        msg = f"robot_pose and mounts must be numeric: {exc}"
        raise BadRequestError(msg) from exc
    if xr.shape != (3,) or m.ndim != 2 or m.shape[1] != 3:
        msg = f"need robot_pose (3,) and mounts (m, 3), got {xr.shape} and {m.shape}"
        raise BadRequestError(msg)
    c, s = math.cos(xr[2]), math.sin(xr[2])
    out = np.empty_like(m)
    out[:, 0] = xr[0] + m[:, 0] * c - m[:, 1] * s
    out[:, 1] = xr[1] + m[:, 0] * s + m[:, 1] * c
    yaw = xr[2] + m[:, 2]
    out[:, 2] = np.arctan2(np.sin(yaw), np.cos(yaw))
    return out
