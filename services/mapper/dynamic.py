"""Short-term dynamic layer (docs/algorithms.md §8.4, "dynamic environments"): recent novel evidence that fades.

A ``DynamicLayer`` is its own TileMap of float32 log-odds, clamped to +-3.5 and decaying toward 0 as
L <- L exp(-dt / T_d), T_d = 30 s. Time is the scans' ``stamp_ns``, never the wall clock, so a replay of
the same scans gives a bit-identical layer.

Decay is lazy, per tile: each tile keeps the stamp it was last decayed to. ``add_increments`` first
decays the tiles it touches to its stamp; ``read_cells`` returns values decayed to the stamp asked for
without changing the layer (so reading never changes what a replay computes). A stamp older than a
tile's is applied without decay (time never runs backwards in a tile).

Feed (``integrate_scan_layers``): the log-odds increments that each scan's static update (the fused
pipeline of services.mapper.sensor_fusion) makes, with the positive ones kept only on cells the static map
believed free (L < 0) before the scan; negative ones everywhere. So the layer holds returns the static
map does not explain (a person in a corridor), and forgets them when they are seen through again or in
about T_d. Walls stay out: the halting model's explaining-away gives the cells in front of a known wall
no occupied evidence (a feed of raw readings through the simplified model, tried first, put its arcs
there and closed a third of the doorways in the navigation map).

The layer is never fused into the static map: data flows from static to dynamic only, and
``navigation_probability`` combines the two for a planner.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from schemas.grid import TILE_CELLS
from schemas.models import FusionMode
from services.mapper.kernels_ir import IRModelParams
from services.mapper.sensor_fusion import FusionRules, SensorLayout, integrate_scan
from services.mapper.sensor_model import SonarModelParams
from services.mapper.tiles import TileMap
from services.mapper.update import sensor_world_poses
from services.runtime.errors import BadRequestError

DYNAMIC_L_MAX = 3.5
T_DECAY_S = 30.0
# Reach of an echo's footprint beyond its range: more than the widest halting band (2.5 sigma_r, 5 m).
_ECHO_PAD_M = 0.3
_SCRATCH_TILE_CELLS = 64
_UNCLAMPED_SONAR = SonarModelParams(l_max=50.0)
_UNCLAMPED_IR = IRModelParams(l_max=50.0)


class DynamicLayer:
    """The short-term layer of one map (module docstring)."""

    def __init__(
        self, resolution_m: float, tile_cells: int = TILE_CELLS, *, t_decay_s: float = T_DECAY_S,
        l_max: float = DYNAMIC_L_MAX,
    ) -> None:  # fmt: skip
        if not (t_decay_s > 0.0 and math.isfinite(t_decay_s) and 0.0 < l_max <= 50.0):
            msg = f"need finite t_decay_s > 0 and l_max in (0, 50], got {t_decay_s!r}, {l_max!r}"
            raise BadRequestError(msg)
        self.tilemap = TileMap(resolution_m, tile_cells)
        self.t_decay_s = float(t_decay_s)
        self.l_max = float(l_max)
        self._stamps: dict[tuple[int, int], int] = {}

    def _factor(self, key: tuple[int, int], stamp_ns: int) -> float:
        dt_ns = stamp_ns - self._stamps.get(key, stamp_ns)
        return math.exp(-dt_ns * 1e-9 / self.t_decay_s) if dt_ns > 0 else 1.0

    def add_increments(
        self, stamp_ns: int, ix0: int, iy0: int, delta: ArrayLike, static_before: ArrayLike
    ) -> int:
        """Add log-odds ``delta`` (h, w) over cells [ix0, ix0 + w) x [iy0, iy0 + h) at ``stamp_ns``: positive
        values only where ``static_before`` (h, w) < 0; decay first, clamp after. Returns the cells changed."""
        stamp = _stamp(stamp_ns)
        d = np.asarray(delta, dtype=np.float64)
        sb = np.asarray(static_before, dtype=np.float64)
        if d.ndim != 2 or sb.shape != d.shape or not np.isfinite(d).all():
            msg = f"delta and static_before must be finite (h, w) arrays of one shape, got {d.shape}, {sb.shape}"
            raise BadRequestError(msg)
        d = np.where((d > 0.0) & (sb >= 0.0), 0.0, d)
        rows, cols = np.nonzero(d)
        if rows.size == 0:
            return 0
        # Only the tiles holding a change: bounding box of the non-zero cells.
        bx0, by0 = ix0 + int(cols.min()), iy0 + int(rows.min())
        bx1, by1 = ix0 + int(cols.max()), iy0 + int(rows.max())
        pool, lut, tx0, ty0 = self.tilemap.window(bx0, by0, bx1, by1)
        tc = self.tilemap.tile_cells
        for (jy, jx), slot in np.ndenumerate(lut):
            key = (tx0 + jx, ty0 + jy)
            tile = pool[slot]
            f = self._factor(key, stamp)
            if f != 1.0:
                tile[:] = (tile.astype(np.float64) * f).astype(np.float32)
            self._stamps[key] = max(self._stamps.get(key, stamp), stamp)
            cx0, cy0 = key[0] * tc, key[1] * tc
            sub = d[max(cy0 - iy0, 0) : max(cy0 + tc - iy0, 0), max(cx0 - ix0, 0) : max(cx0 + tc - ix0, 0)]
            if sub.size == 0:
                continue
            ly, lx = max(iy0 - cy0, 0), max(ix0 - cx0, 0)
            block = tile[ly : ly + sub.shape[0], lx : lx + sub.shape[1]]
            block[:] = np.clip(block.astype(np.float64) + sub, -self.l_max, self.l_max).astype(np.float32)
        self.tilemap.mark_touched(bx0, by0, bx1, by1)
        return int(rows.size)

    def read_cells(self, ix0: int, iy0: int, width: int, height: int, stamp_ns: int) -> NDArray[np.float32]:
        """(height, width) float32 log-odds decayed to ``stamp_ns`` (0 where no tile); the layer is unchanged."""
        stamp = _stamp(stamp_ns)
        out = self.tilemap.read_cells(ix0, iy0, width, height)
        if width <= 0 or height <= 0:
            return out
        tc = self.tilemap.tile_cells
        for ty in range(iy0 // tc, (iy0 + height - 1) // tc + 1):
            for tx in range(ix0 // tc, (ix0 + width - 1) // tc + 1):
                if (tx, ty) not in self._stamps:
                    continue
                f = self._factor((tx, ty), stamp)
                rows = slice(max(iy0, ty * tc) - iy0, min(iy0 + height, ty * tc + tc) - iy0)
                cols = slice(max(ix0, tx * tc) - ix0, min(ix0 + width, tx * tc + tc) - ix0)
                out[rows, cols] = (out[rows, cols].astype(np.float64) * f).astype(np.float32)
        return out

    def read_probability(self, ix0: int, iy0: int, width: int, height: int, stamp_ns: int) -> NDArray[np.float64]:
        """``read_cells`` as p(occupied), float64."""
        return _sigmoid(self.read_cells(ix0, iy0, width, height, stamp_ns))

    def digest(self) -> str:
        """Digest of the stored (not decayed) cells; equal for replays of the same scans."""
        return self.tilemap.digest()


def _stamp(stamp_ns: int) -> int:
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)) or stamp_ns < 0:
        msg = f"stamp_ns must be a non-negative integer, got {stamp_ns!r}"
        raise BadRequestError(msg)
    return int(stamp_ns)


def footprint_box(
    layout: SensorLayout, robot_pose: ArrayLike, ranges: NDArray[np.float64], resolution_m: float
) -> tuple[int, int, int, int]:
    """Inclusive cell box (ix0, iy0, ix1, iy1) holding every cell a scan's readings can update."""
    poses = sensor_world_poses(robot_pose, layout.mounts)
    echo = np.isfinite(ranges) & (ranges < layout.max_range_m)
    reach = np.where(echo, np.nan_to_num(ranges) + _ECHO_PAD_M, layout.max_range_m + _ECHO_PAD_M)
    return (math.floor(float((poses[:, 0] - reach).min()) / resolution_m) - 1,
            math.floor(float((poses[:, 1] - reach).min()) / resolution_m) - 1,
            math.floor(float((poses[:, 0] + reach).max()) / resolution_m) + 1,
            math.floor(float((poses[:, 1] + reach).max()) / resolution_m) + 1)  # fmt: skip


def _write_region(tilemap: TileMap, ix0: int, iy0: int, values: NDArray[np.float32]) -> None:
    """Cells [ix0, ix0 + w) x [iy0, iy0 + h) of ``tilemap`` <- ``values`` (h, w), allocating tiles."""
    h, w = values.shape
    pool, lut, tx0, ty0 = tilemap.window(ix0, iy0, ix0 + w - 1, iy0 + h - 1)
    tc = tilemap.tile_cells
    for (jy, jx), slot in np.ndenumerate(lut):
        cx0, cy0 = (tx0 + jx) * tc, (ty0 + jy) * tc
        sub = values[max(cy0 - iy0, 0) : max(cy0 + tc - iy0, 0), max(cx0 - ix0, 0) : max(cx0 + tc - ix0, 0)]
        ly, lx = max(iy0 - cy0, 0), max(ix0 - cx0, 0)
        pool[slot, ly : ly + sub.shape[0], lx : lx + sub.shape[1]] = sub


def integrate_scan_layers(  # noqa: PLR0917 (the order of fusion.integrate_scan, the two maps first)
    static: TileMap,
    dynamic: DynamicLayer,
    stamp_ns: int,
    layout: SensorLayout,
    robot_pose: ArrayLike,
    ranges: ArrayLike | Sequence[float | None],
    mode: FusionMode,
    rules: FusionRules | None = None,
    *,
    static_update: bool = True,
) -> int:
    """One scan into the static map (``fusion.integrate_scan``, default models) and its novel evidence into
    ``dynamic``; returns the static map's cell updates. ``static_update=False``: the dynamic layer only (a map
    whose static evidence another model writes, e.g. the uncertainty-aware one); returns 0.

    The increments are those of the same update run on a scratch copy of the static map's footprint with
    the clamp lifted (l_max 50): a clamped map would pass an occupied increment on a saturated free cell but
    swallow the free ones that follow, and the layer would keep every stray arc.
    """
    if static.resolution_m != dynamic.tilemap.resolution_m:
        msg = "the static map and the dynamic layer must share the resolution"
        raise BadRequestError(msg)
    r = np.asarray([np.nan if v is None else v for v in ranges] if isinstance(ranges, Sequence) else ranges,
                   dtype=np.float64)  # fmt: skip
    if r.shape != (layout.n,):
        msg = f"ranges must have shape ({layout.n},), got {r.shape}"
        raise BadRequestError(msg)
    ix0, iy0, ix1, iy1 = footprint_box(layout, robot_pose, r, static.resolution_m)
    w, h = ix1 - ix0 + 1, iy1 - iy0 + 1
    before = static.read_cells(ix0, iy0, w, h)
    scratch = TileMap(static.resolution_m, _SCRATCH_TILE_CELLS)
    _write_region(scratch, ix0, iy0, before)
    integrate_scan(scratch, layout, robot_pose, r, mode, rules=rules, sonar_params=_UNCLAMPED_SONAR,
                   ir_params=_UNCLAMPED_IR)  # fmt: skip
    delta = scratch.read_cells(ix0, iy0, w, h).astype(np.float64) - before
    dynamic.add_increments(stamp_ns, ix0, iy0, delta, before)
    if not static_update:
        return 0
    return integrate_scan(static, layout, robot_pose, r, mode, rules=rules)


def _sigmoid(logodds: ArrayLike) -> NDArray[np.float64]:
    lv = np.asarray(logodds, dtype=np.float64)
    return np.asarray(1.0 / (1.0 + np.exp(-lv)), dtype=np.float64)


def navigation_probability(static_logodds: ArrayLike, dynamic_logodds: ArrayLike) -> NDArray[np.float64]:
    """p(occupied) for navigation: max(p_static, p_dynamic) cell by cell (arrays of the same shape)."""
    s = np.asarray(static_logodds, dtype=np.float64)
    d = np.asarray(dynamic_logodds, dtype=np.float64)
    if s.shape != d.shape:
        msg = f"static and dynamic grids differ in shape: {s.shape} vs {d.shape}"
        raise BadRequestError(msg)
    return np.maximum(_sigmoid(s), _sigmoid(d))
