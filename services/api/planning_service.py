"""PlanningService: costmaps, A* plans and VFH steering over any MapBackend (embedded or remote).

Only the MapBackend protocol is used, so the same code serves ``sonarmap serve`` and the stateless api
replicas. The dynamic layer (moving obstacles) of a map that keeps one is merged here and nowhere else:
into costmaps (cells of dynamic log-odds above ``DYNAMIC_LETHAL_LOG_ODDS`` become lethal) and into the
VFH input (the larger of static and dynamic log-odds, docs/algorithms.md §8.4).

Costmaps are cached by (map, static region version, dynamic layer version, bbox, parameters); the
dynamic layer decays with every new scan of its map, so its version is the map's version.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from schemas.api import (
    BboxOut,
    MapSteerRequest,
    PlanRequest,
    PlanResponse,
    PoseOut,
    RobotSteerRequest,
    SteerResponse,
    VfhOverrides,
)
from schemas.grid import L_MAX
from services.api.backend import MAX_REGION_CELLS, MapBackend, Region
from services.planning.astar import PlanResult, plan_path
from services.planning.cache import Bbox, CostmapCache, CostmapKey, CostmapParams
from services.planning.costmap import MAX_COSTMAP_CELLS, Costmap, build_costmap
from services.planning.errors import PlannerBusyError
from services.planning.vfh import SteerResult, VfhParams, from_occupancy
from services.runtime.errors import BadRequestError, NotFoundError, RegionTooLargeError

DYNAMIC_LETHAL_LOG_ODDS = 0.85
PLAN_MARGIN_M = 1.0
VFH_RESOLUTION_M = 0.1
_MAX_CELLS = min(MAX_REGION_CELLS, MAX_COSTMAP_CELLS)
# Plans and costmap builds at once: one per core of a small server; each may take ~210 MB (4000^2 cells).
MAX_CONCURRENT_PLANS = 2


@dataclass(frozen=True)
class BuiltCostmap:
    """A costmap with the key of the map content it shows; cached: it came from the cache."""

    key: CostmapKey
    costmap: Costmap
    cached: bool

    @property
    def dynamic(self) -> bool:
        return self.key.dynamic_version >= 0


def check_region_size(bbox: Bbox, resolution_m: float) -> None:
    """RegionTooLargeError for a bbox of more cells than a costmap may hold, before any backend read."""
    if resolution_m <= 0.0:
        return
    cells = ((bbox[2] - bbox[0]) / resolution_m) * ((bbox[3] - bbox[1]) / resolution_m)
    if cells > _MAX_CELLS:
        msg = f"bbox covers more than {_MAX_CELLS} cells; ask for a smaller one"
        raise RegionTooLargeError(msg)


def aligned(src: Region, like: Region) -> np.ndarray | None:
    """src's log-odds on like's cells, (h, w) float32 of like's shape, 0 where src has none; None when the
    two do not share a lattice (other resolution)."""
    if not math.isclose(src.resolution_m, like.resolution_m, rel_tol=1e-9):
        return None
    res = like.resolution_m
    dc = round((src.origin_x_m - like.origin_x_m) / res)
    dr = round((src.origin_y_m - like.origin_y_m) / res)
    h, w = (int(n) for n in like.log_odds.shape)
    sh, sw = (int(n) for n in src.log_odds.shape)
    out = np.zeros((h, w), dtype=np.float32)
    r0, r1 = max(0, dr), min(h, dr + sh)
    c0, c1 = max(0, dc), min(w, dc + sw)
    if r0 < r1 and c0 < c1:
        out[r0:r1, c0:c1] = src.log_odds[r0 - dr : r1 - dr, c0 - dc : c1 - dc]
    return out


def vfh_params(overrides: VfhOverrides | None) -> VfhParams:
    """VfhParams with the request's overrides; PlanningRequestError (422) for a combination VFH refuses."""
    if overrides is None:
        return VfhParams()
    return dataclasses.replace(VfhParams(), **overrides.model_dump(exclude_none=True))


def _bbox_out(costmap: Costmap) -> BboxOut:
    h, w = costmap.shape
    res = costmap.resolution_m
    return BboxOut(x_min_m=costmap.origin_x_m, y_min_m=costmap.origin_y_m,
                   x_max_m=costmap.origin_x_m + w * res, y_max_m=costmap.origin_y_m + h * res)


def _points(path: np.ndarray) -> list[tuple[float, float]]:
    return [(float(x), float(y)) for x, y in path]


class PlanningService:
    def __init__(self, backend: MapBackend, cache: CostmapCache | None = None,
                 max_concurrent: int = MAX_CONCURRENT_PLANS) -> None:
        self._backend = backend
        self._cache = cache or CostmapCache()
        self.max_concurrent = max_concurrent
        self._slots = threading.BoundedSemaphore(max_concurrent)
        # map_id -> whether it keeps a dynamic layer (a server setting, so learned once per map)
        self._dynamic: dict[str, bool] = {}

    @property
    def cache(self) -> CostmapCache:
        return self._cache

    # -- costmaps -----------------------------------------------------------------------------

    def costmap_key(self, map_id: str, bbox: Bbox | None, params: CostmapParams) -> CostmapKey:
        """The key of the map content a costmap would show now (cheap: versions only, no cells)."""
        summary = self._backend.map_summary(map_id)
        if bbox is not None:
            check_region_size(bbox, summary.resolution_m)
        static = self._backend.region_version(map_id, bbox)
        dynamic = summary.version if self._has_dynamic(map_id, bbox) else -1
        return CostmapKey(map_id, static, dynamic, bbox, params)

    @contextlib.contextmanager
    def slot(self) -> Iterator[None]:
        """Hold one of the ``max_concurrent`` planning slots; PlannerBusyError (503) if none is free."""
        if not self._slots.acquire(blocking=False):
            msg = (f"the server is running {self.max_concurrent} plans or costmap builds already (each may take "
                   "hundreds of MB); retry after Retry-After")
            raise PlannerBusyError(msg)
        try:
            yield
        finally:
            self._slots.release()

    def costmap(self, key: CostmapKey) -> BuiltCostmap:
        """The costmap of key, from the cache or built (then stored under the versions it shows); a
        build takes a planning slot."""
        built_key, costmap, hit = self._cache.get_or_build(key, lambda: self._build_in_slot(key))
        return BuiltCostmap(built_key, costmap, hit)

    def _build_in_slot(self, key: CostmapKey) -> tuple[CostmapKey, Costmap]:
        with self.slot():
            return self._build(key)

    def _has_dynamic(self, map_id: str, bbox: Bbox | None) -> bool:
        known = self._dynamic.get(map_id)
        if known is None:
            try:
                self._backend.read_dynamic(map_id, bbox)
                known = True
            except NotFoundError:
                known = False
            self._dynamic[map_id] = known
        return known

    def _dynamic_region(self, map_id: str, bbox: Bbox | None) -> Region | None:
        if not self._dynamic.get(map_id, False):
            return None
        try:
            return self._backend.read_dynamic(map_id, bbox)
        except NotFoundError:
            return None

    def _build(self, key: CostmapKey) -> tuple[CostmapKey, Costmap]:
        region = self._backend.read_region(key.map_id, key.bbox_m)
        if region.log_odds.size == 0:
            msg = "the region has no cells (the map holds no data yet, or bbox is empty)"
            raise BadRequestError(msg)
        log_odds = region.log_odds
        dynamic_version = -1
        dyn = self._dynamic_region(key.map_id, key.bbox_m) if key.dynamic_version >= 0 else None
        if dyn is not None:
            dynamic_version = dyn.version
            layer = aligned(dyn, region)
            lethal = layer > DYNAMIC_LETHAL_LOG_ODDS if layer is not None else None
            if lethal is not None and lethal.any():
                log_odds = log_odds.copy()
                log_odds[lethal] = L_MAX
        p = key.params
        costmap = build_costmap(log_odds, region.resolution_m, region.origin_x_m, region.origin_y_m,
                                p.robot_radius_m, unknown=p.unknown, inflation_m=p.inflation_m)
        return dataclasses.replace(key, static_version=region.version, dynamic_version=dynamic_version), costmap

    # -- plans --------------------------------------------------------------------------------

    def plan_bbox(self, map_id: str, request: PlanRequest) -> Bbox:
        """The request's bbox, else the map's bounds plus PLAN_MARGIN_M (an empty map: start and goal's)."""
        if request.bbox_m is not None:
            b = request.bbox_m
            return (b.x_min_m, b.y_min_m, b.x_max_m, b.y_max_m)
        summary = self._backend.map_summary(map_id)
        bounds = summary.bounds
        if summary.tiles == 0 or not (bounds.x_min_m < bounds.x_max_m and bounds.y_min_m < bounds.y_max_m):
            xs, ys = (request.start.x_m, request.goal.x_m), (request.start.y_m, request.goal.y_m)
            box = (min(xs), min(ys), max(xs), max(ys))
        else:
            box = (bounds.x_min_m, bounds.y_min_m, bounds.x_max_m, bounds.y_max_m)
        m = PLAN_MARGIN_M
        return (box[0] - m, box[1] - m, box[2] + m, box[3] + m)

    def plan(self, map_id: str, request: PlanRequest) -> PlanResponse:
        """Raises NotFoundError, BadRequestError (services/planning/errors.py: outside, blocked, no path),
        PlanTimeoutError (503)."""
        params = CostmapParams(request.robot_radius_m, request.unknown, request.inflation_m)
        key = self.costmap_key(map_id, self.plan_bbox(map_id, request), params)
        with self.slot():  # the costmap build (if not cached) and the search, in one slot
            built_key, costmap, hit = self._cache.get_or_build(key, lambda: self._build(key))
            built = BuiltCostmap(built_key, costmap, hit)
            result = self._search(built, request)
        smoothed = result.smoothed_m
        return PlanResponse(
            map_id=map_id,
            map_version=built.key.static_version,
            path_m=_points(result.path_m),
            length_m=result.length_m,
            cost=result.cost,
            expansions=result.expansions,
            elapsed_s=result.elapsed_s,
            cost_model=result.cost_model,
            smoothed_path_m=_points(smoothed) if smoothed is not None else None,
            smoothed_length_m=result.smoothed_length_m,
            costmap_bbox_m=_bbox_out(built.costmap),
            costmap_cached=built.cached,
            dynamic_layer=built.dynamic,
        )

    @staticmethod
    def _search(built: BuiltCostmap, request: PlanRequest) -> PlanResult:
        return plan_path(
            built.costmap, (request.start.x_m, request.start.y_m), (request.goal.x_m, request.goal.y_m),
            cost_model=request.cost_model, max_expansions=request.max_expansions,
            time_limit_s=request.time_limit_s, smooth=request.smooth,
        )  # fmt: skip

    # -- steering -----------------------------------------------------------------------------

    def steer_robot(self, robot_id: str, request: RobotSteerRequest) -> SteerResponse:
        """VFH on the robot's local grid at its last reported pose (the grid's anchor if it has none, or if
        that pose lies outside the window). The grid is its blurred form, the one for navigation queries
        (docs/algorithms.md §10.4). Raises NotFoundError for a robot without a local grid."""
        data = self._backend.local_grid(robot_id, blurred=True)
        region = Region(data.map_id, data.log_odds, data.origin_x_m, data.origin_y_m, data.resolution_m)
        pose, source = data.anchor_pose, "anchor_pose"
        last = self._backend.robot_state(robot_id).last_pose
        h, w = data.log_odds.shape
        if last is not None and (0.0 <= last.x_m - data.origin_x_m < w * data.resolution_m
                                 and 0.0 <= last.y_m - data.origin_y_m < h * data.resolution_m):
            pose, source = (last.x_m, last.y_m, last.yaw_rad), "last_pose"
        bbox = (data.origin_x_m, data.origin_y_m, data.origin_x_m + w * data.resolution_m,
                data.origin_y_m + h * data.resolution_m)
        self._has_dynamic(data.map_id, bbox)
        log_odds = self._with_dynamic(region, bbox)
        target = (request.target.x_m, request.target.y_m)
        result, vfh_res, params = self._steer(log_odds, region, pose, target, request.params)
        return _steer_response(data.map_id, None, pose, source, result=result, params=params, vfh_res=vfh_res)

    def steer_map(self, map_id: str, request: MapSteerRequest) -> SteerResponse:
        """VFH on the map region of half-size window_m around the request's pose."""
        p, half = request.pose, request.window_m
        bbox = (p.x_m - half, p.y_m - half, p.x_m + half, p.y_m + half)
        summary = self._backend.map_summary(map_id)
        check_region_size(bbox, summary.resolution_m)
        self._has_dynamic(map_id, bbox)
        region = self._backend.read_region(map_id, bbox)
        if region.log_odds.size == 0:
            msg = "the region has no cells"
            raise BadRequestError(msg)
        log_odds = self._with_dynamic(region, bbox)
        pose = (p.x_m, p.y_m, p.yaw_rad)
        target = (request.target.x_m, request.target.y_m)
        result, vfh_res, params = self._steer(log_odds, region, pose, target, request.params)
        return _steer_response(map_id, region.version, pose, "request", result=result, params=params, vfh_res=vfh_res)

    def _with_dynamic(self, region: Region, bbox: Bbox) -> np.ndarray:
        """The region's log-odds, raised to the map's dynamic layer where that holds occupancy evidence."""
        dyn = self._dynamic_region(region.map_id, bbox)
        layer = aligned(dyn, region) if dyn is not None else None
        if layer is None:
            return region.log_odds
        merged: np.ndarray = np.where(layer > 0.0, np.maximum(region.log_odds, layer), region.log_odds)
        return merged

    @staticmethod
    def _steer(
        log_odds: np.ndarray, region: Region, pose: tuple[float, float, float], target: tuple[float, float],
        overrides: VfhOverrides | None,
    ) -> tuple[SteerResult, float, VfhParams]:
        params = vfh_params(overrides)
        # VFH cells of about 0.1 m (docs/algorithms.md §6), a whole number of map cells.
        vfh_res = max(1, round(VFH_RESOLUTION_M / region.resolution_m)) * region.resolution_m
        grid = from_occupancy(log_odds, region.origin_x_m, region.origin_y_m, region.resolution_m, vfh_res)
        return grid.steer(pose, target, params), vfh_res, params


def _steer_response(
    map_id: str, version: int | None, pose: tuple[float, float, float], source: str, *, result: SteerResult,
    params: VfhParams, vfh_res: float,
) -> SteerResponse:
    heading = result.heading
    return SteerResponse.model_validate({
        "map_id": map_id, "map_version": version,
        "pose": PoseOut(x_m=float(pose[0]), y_m=float(pose[1]), yaw_rad=float(pose[2])),
        "pose_source": source, "heading_rad": heading.heading_rad, "mode": heading.mode, "reason": heading.reason,
        "speed_factor": float(result.speed_factor), "blocked_ahead": bool(result.blocked_ahead),
        "density_ahead": float(result.density_ahead), "sector_rad": params.sector_rad,
        "threshold": params.threshold, "target_sector": heading.target_sector,
        "histogram_raw": [float(v) for v in result.histogram.raw],
        "histogram_smoothed": [float(v) for v in result.histogram.smoothed],
        "valleys": [(int(a), int(b)) for a, b in heading.valleys],
        "masked_sectors": [int(k) for k in np.flatnonzero(result.masked)],
        "vfh_resolution_m": vfh_res,
    })  # fmt: skip
