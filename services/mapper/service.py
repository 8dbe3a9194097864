"""The mapper service: applies released observations, in order, to the maps they name.

One worker thread owns the updates. Each batch is grouped by map (order kept within a map) and each
map's readings go to the jitted kernel in one call, under the map's lock; the kernel releases the
GIL, so zenoh and uvicorn threads keep serving meanwhile. Readers copy regions under the same lock.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from schemas.api import Bounds, MapSummary
from schemas.grid import TILE_CELLS
from schemas.wire import RobotConfig
from services.errors import BadRequestError, NotFoundError, RegionTooLargeError
from services.mapper.dynamic import DynamicLayer, integrate_scan_layers
from services.mapper.fusion import FusionMode, SensorLayout, integrate_scan
from services.mapper.kernels_ir import IRModelParams, integrate_ir
from services.mapper.pose import MotionModel, PoseTracker, ellipse90
from services.mapper.sensor_model import SonarModelParams
from services.mapper.tiles import TileMap
from services.mapper.update import integrate_readings, sensor_world_poses
from services.mapper.update_uncertain import integrate_readings_uncertain
from services.observation import Observation

log = logging.getLogger("sonarmap.mapper")

SensorModelName = Literal["halting", "simplified", "uncertainty", "case4"]
OrderingName = Literal["hard", "soft", "soft_pblk"]
# Models that need each reading's sensor-pose covariance (ALGORITHMS.md 3).
UNCERTAIN_MODELS = ("uncertainty", "case4")


@dataclass(frozen=True)
class MapperSettings:
    resolution_m: float = 0.05
    model: SensorModelName = "halting"
    params: SonarModelParams = field(default_factory=SonarModelParams)
    # Rate limit of ALGORITHMS.md 2.6: readings of a sensor that has not moved a cell or turned 5 deg
    # since its last integrated reading are not independent evidence; skip them.
    min_move_cells: float = 1.0
    min_turn_deg: float = 5.0
    queue_capacity: int = 100_000
    batch_max: int = 512
    # Per-map model overrides (map_id -> model); other maps use ``model``.
    map_models: tuple[tuple[str, SensorModelName], ...] = ()
    # Cell ordering of the uncertainty-aware update (ALGORITHMS.md 3.9: hard scored best).
    ordering: OrderingName = "hard"
    # A reading whose sensor position is this uncertain (90% semi-major axis) carries too little
    # information for its cost (the expanded footprint grows with it): skip it.
    max_position_ellipse_m: float = 1.0
    # Sonar + IR fusion of ALGORITHMS.md 8.4 (robots with IR sensors): independent evidence summed in
    # log-odds, or co-located pairs passing the gate fused first ("gated"; "ci": covariance intersection).
    fusion: FusionMode = "independent"
    map_fusion: tuple[tuple[str, FusionMode], ...] = ()
    # Keep the short-term dynamic layer of 8.4 (never fused into the static map) for these maps
    # ("*": every map). It costs a second pass over each scan's footprint.
    dynamic_maps: tuple[str, ...] = ()

    def model_for(self, map_id: str) -> SensorModelName:
        return dict(self.map_models).get(map_id, self.model)

    def fusion_for(self, map_id: str) -> FusionMode:
        return dict(self.map_fusion).get(map_id, self.fusion)

    def dynamic_for(self, map_id: str) -> bool:
        return "*" in self.dynamic_maps or map_id in self.dynamic_maps


def sensor_covariances(robot_pose: np.ndarray, cov: np.ndarray, sensor_poses: np.ndarray) -> np.ndarray:
    """(m, 3, 3) covariances of sensor poses x_s = x_r (+) mount: J1 C J1^T (ALGORITHMS.md 1.5), batched.

    J1 = [[1, 0, -(y_s - y_r)], [0, 1, x_s - x_r], [0, 0, 1]]: the lever arm of the heading error.
    """
    m = len(sensor_poses)
    j = np.zeros((m, 3, 3))
    j[:, 0, 0] = j[:, 1, 1] = j[:, 2, 2] = 1.0
    j[:, 0, 2] = -(sensor_poses[:, 1] - robot_pose[1])
    j[:, 1, 2] = sensor_poses[:, 0] - robot_pose[0]
    out: np.ndarray = np.einsum("mij,jk,mlk->mil", j, cov, j)
    return out


@dataclass
class _SensorTable:
    """Per-config arrays: mounts (m, 3) [x_m, y_m, yaw_rad], beam width, range limits, sonar mask."""

    config: RobotConfig
    mounts: np.ndarray
    beam_rad: np.ndarray
    rmin: np.ndarray
    rmax: np.ndarray
    is_sonar: np.ndarray
    last_pose: np.ndarray  # (m, 3) last integrated sensor pose; NaN = never
    tracker: PoseTracker
    layout: SensorLayout
    has_ir: bool
    last_scan_pose: np.ndarray  # (3,) robot pose at the last scan taken by the per-scan path; NaN = never


class MapState:
    def __init__(
        self, map_id: str, resolution_m: float, model: SensorModelName, fusion: FusionMode = "independent",
        dynamic: bool = False,
    ) -> None:
        self.map_id = map_id
        self.model = model
        self.fusion = fusion
        self.dynamic = DynamicLayer(resolution_m) if dynamic else None
        self.last_stamp_ns = 0
        self.tiles = TileMap(resolution_m)
        self.lock = threading.Lock()
        self.version = 0
        self.robots: set[str] = set()
        self.scans_integrated = 0
        self.readings_integrated = 0
        # Map version at which each tile was last (possibly) changed; region versions derive from it.
        self.tile_versions: dict[tuple[int, int], int] = {}
        self.publish()

    def publish(self) -> None:
        """Snapshot what readers need without the lock (caller holds it): summary, tile versions.

        Readers on the api's event loop must never wait for the mapper's kernel (which runs under
        the lock); they read this snapshot, replaced as a whole after every batch.
        """
        res = self.tiles.resolution_m
        cb = self.tiles.touched_cell_bounds()
        bounds = (
            Bounds(x_min_m=cb[0] * res, y_min_m=cb[1] * res, x_max_m=(cb[2] + 1) * res, y_max_m=(cb[3] + 1) * res)
            if cb is not None else Bounds(x_min_m=0.0, y_min_m=0.0, x_max_m=0.0, y_max_m=0.0)
        )
        summary = MapSummary(
            map_id=self.map_id, resolution_m=res, tile_cells=self.tiles.tile_cells, model=self.model,
            version=self.version, bounds=bounds, tiles=self.tiles.n_tiles, robots=sorted(self.robots),
            scans_integrated=self.scans_integrated, readings_integrated=self.readings_integrated,
        )
        self._published = (summary, dict(self.tile_versions), cb)

    def summary(self) -> MapSummary:
        return self._published[0]

    def _cell_range(
        self, bbox_m: tuple[float, float, float, float] | None, touched: tuple[int, int, int, int] | None
    ) -> tuple[int, int, int, int] | None:
        """Inclusive cell range of bbox (None: the touched bounds; None result: the map is empty)."""
        if bbox_m is None:
            return touched
        x0, y0, x1, y1 = bbox_m
        if not all(math.isfinite(v) for v in bbox_m) or x1 <= x0 or y1 <= y0:
            msg = "bbox must be finite with x_max > x_min and y_max > y_min"
            raise BadRequestError(msg)
        res = self.tiles.resolution_m
        return math.floor(x0 / res), math.floor(y0 / res), math.ceil(x1 / res) - 1, math.ceil(y1 / res) - 1

    def _version_of(self, cells: tuple[int, int, int, int] | None, versions: dict[tuple[int, int], int]) -> int:
        if cells is None:
            return 0
        t = self.tiles.tile_cells
        tx0, ty0, tx1, ty1 = cells[0] // t, cells[1] // t, cells[2] // t, cells[3] // t
        if (tx1 - tx0 + 1) * (ty1 - ty0 + 1) > len(versions):
            return max((v for (tx, ty), v in versions.items() if tx0 <= tx <= tx1 and ty0 <= ty <= ty1),
                       default=0)
        return max((versions.get((tx, ty), 0) for tx in range(tx0, tx1 + 1) for ty in range(ty0, ty1 + 1)),
                   default=0)

    def region_version(self, bbox_m: tuple[float, float, float, float] | None) -> int:
        _, versions, touched = self._published
        return self._version_of(self._cell_range(bbox_m, touched), versions)

    def _region_cells(
        self, bbox_m: tuple[float, float, float, float] | None, max_cells: int
    ) -> tuple[int, int, int, int] | None:
        """(ix0, iy0, width, height) of the cells meeting bbox, None for an empty map (lock held)."""
        cells = self._cell_range(bbox_m, self.tiles.touched_cell_bounds())
        if cells is None:
            return None
        ix0, iy0, ix1, iy1 = cells
        width, height = ix1 - ix0 + 1, iy1 - iy0 + 1
        if width * height > max_cells:
            msg = f"region of {width} x {height} cells exceeds the limit of {max_cells} cells"
            raise RegionTooLargeError(msg)
        return ix0, iy0, width, height

    def read_region(self, bbox_m: tuple[float, float, float, float] | None, max_cells: int) -> tuple[
        np.ndarray, float, float, int
    ]:
        """(log_odds (h, w) float32 copy, origin_x_m, origin_y_m, region version) of the cells meeting bbox."""
        res = self.tiles.resolution_m
        with self.lock:
            region = self._region_cells(bbox_m, max_cells)
            if region is None:
                return np.zeros((0, 0), np.float32), 0.0, 0.0, 0
            ix0, iy0, width, height = region
            data = self.tiles.read_cells(ix0, iy0, width, height)
            version = self._version_of((ix0, iy0, ix0 + width - 1, iy0 + height - 1), self.tile_versions)
            return data, ix0 * res, iy0 * res, version

    def mark_changed(self, x0_m: float, y0_m: float, x1_m: float, y1_m: float) -> None:
        """Give every tile meeting the box the current map version (caller holds the lock)."""
        res, t = self.tiles.resolution_m, self.tiles.tile_cells
        for tx in range(math.floor(x0_m / res) // t, math.floor(x1_m / res) // t + 1):
            for ty in range(math.floor(y0_m / res) // t, math.floor(y1_m / res) // t + 1):
                self.tile_versions[(tx, ty)] = self.version


class MapperService:
    def __init__(
        self, settings: MapperSettings | None = None,
        on_applied: Callable[[list[Observation]], None] | None = None,
    ) -> None:
        self.settings = settings or MapperSettings()
        # Called on the mapper thread after each batch is integrated (benchmarks measure latency here).
        self._on_applied = on_applied
        self.last_jseq = 0
        self._maps: dict[str, MapState] = {}
        self._maps_lock = threading.Lock()
        self._queue: queue.Queue[list[Observation]] = queue.Queue(max(1, self.settings.queue_capacity // 64))
        self._tables: dict[str, _SensorTable] = {}
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._submitted = 0
        self._applied = 0
        self._idle = threading.Condition()
        self.readings_skipped = 0
        self.readings_too_uncertain = 0
        self._poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._poses_lock = threading.Lock()

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        self._worker = threading.Thread(target=self._run, name="mapper", daemon=True)
        self._worker.start()

    def stop(self) -> None:
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=30.0)

    def submit(self, observations: list[Observation]) -> None:
        """Queue observations (blocks when the queue is full: backpressure to the ingest worker)."""
        if not observations:
            return
        with self._idle:
            self._submitted += len(observations)
        self._queue.put(observations)

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until every submitted observation is applied (or the timeout passes)."""
        with self._idle:
            return self._idle.wait_for(lambda: self._applied >= self._submitted, timeout=timeout_s)

    @property
    def lag(self) -> int:
        with self._idle:
            return self._submitted - self._applied

    @property
    def applied(self) -> int:
        with self._idle:
            return self._applied

    # ------------------------------------------------------------------ maps

    def map_ids(self) -> list[str]:
        with self._maps_lock:
            return sorted(self._maps)

    def get_map(self, map_id: str) -> MapState:
        with self._maps_lock:
            state = self._maps.get(map_id)
        if state is None:
            msg = f"map {map_id!r} does not exist"
            raise NotFoundError(msg)
        return state

    def _map_for(self, map_id: str) -> MapState:
        with self._maps_lock:
            state = self._maps.get(map_id)
            if state is None:
                model = self.settings.model_for(map_id)
                state = self._maps[map_id] = MapState(
                    map_id, self.settings.resolution_m, model, self.settings.fusion_for(map_id),
                    self.settings.dynamic_for(map_id),
                )
                log.info("map %s created (%.3f m cells, %s model)", map_id, self.settings.resolution_m,
                         model, extra={"map_id": map_id})
            return state

    # ------------------------------------------------------------------ worker

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                batch = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            while len(batch) < self.settings.batch_max:
                try:
                    batch.extend(self._queue.get_nowait())
                except queue.Empty:
                    break
            try:
                self.apply(batch)
                if self._on_applied is not None:
                    self._on_applied(batch)
            except Exception:
                log.exception("mapper failed on a batch of %d observations", len(batch))
            with self._idle:
                self._applied += len(batch)
                self._idle.notify_all()

    def apply(self, observations: list[Observation]) -> None:
        """Integrate observations in order (public for replay tools and tests; not thread-safe)."""
        by_map: dict[str, list[Observation]] = {}
        for obs in observations:
            by_map.setdefault(obs.map_id, []).append(obs)
        for map_id, group in by_map.items():
            self._apply_map(self._map_for(map_id), group)
        if observations:
            self.last_jseq = observations[-1].jseq

    def _table(self, obs: Observation) -> _SensorTable:
        previous = table = self._tables.get(obs.robot_id)
        if table is None or (table.config is not obs.config and table.config != obs.config):
            sensors = obs.config.sensors
            m = len(sensors)
            table = _SensorTable(
                config=obs.config,
                mounts=np.array([[s.mount.x_m, s.mount.y_m, math.radians(s.mount.yaw_deg)] for s in sensors]),
                beam_rad=np.array([math.radians(s.beam_width_deg) for s in sensors]),
                rmin=np.array([s.min_range_m for s in sensors]),
                rmax=np.array([s.max_range_m for s in sensors]),
                is_sonar=np.array([s.kind == "sonar" for s in sensors]),
                last_pose=np.full((m, 3), np.nan),
                tracker=self._tracker_for(obs, previous),
                layout=SensorLayout.from_sensors(sensors),
                has_ir=any(s.kind == "ir" for s in sensors),
                last_scan_pose=np.full(3, np.nan),
            )
            self._tables[obs.robot_id] = table
        return table

    @staticmethod
    def _tracker_for(obs: Observation, previous: _SensorTable | None) -> PoseTracker:
        spec = obs.config.motion_model
        model = MotionModel(kind=spec.kind, preset=spec.preset)
        if previous is not None and previous.tracker.model == model:
            return previous.tracker  # a new sensor layout does not reset the pose chain
        return PoseTracker(model)

    def robot_pose(self, robot_id: str) -> tuple[np.ndarray, np.ndarray] | None:
        """(pose (3,), covariance (3, 3)) of a robot at its last integrated scan, if any."""
        with self._poses_lock:
            return self._poses.get(robot_id)

    def _track(self, table: _SensorTable, obs: Observation) -> np.ndarray:
        scan = obs.scan
        odom = (scan.odom.x_m, scan.odom.y_m, scan.odom.yaw_rad)
        if scan.pose_covariance is not None:
            # The robot's localiser knows better than our odometry model: take it at its word.
            table.tracker.set_external(odom, np.reshape(scan.pose_covariance, (3, 3)), odom)
            cov = table.tracker.covariance
        else:
            _, cov = table.tracker.update(odom)
        with self._poses_lock:
            self._poses[obs.robot_id] = (np.array(odom), cov)
        return cov

    def _apply_map(self, state: MapState, group: list[Observation]) -> None:
        """Integrate one map's observations in order.

        Sonar readings of consecutive scans go to the batched kernels in one call. A scan of a robot
        with IR sensors on a conventional map, or any scan of a map with a dynamic layer, takes the
        per-scan fusion path (ALGORITHMS.md 8.4); pending batched readings are flushed before it, so
        the order of updates is the order of the observations whatever the mix.
        """
        res = state.tiles.resolution_m
        min_move = self.settings.min_move_cells * res
        min_turn = math.radians(self.settings.min_turn_deg)
        uncertain = state.model in UNCERTAIN_MODELS
        steps: list[tuple[str, tuple[Any, ...]]] = []
        parts: list[tuple[np.ndarray, ...]] = []
        for obs in group:
            table = self._table(obs)
            cov = self._track(table, obs)
            scan = obs.scan
            pose = np.array([scan.odom.x_m, scan.odom.y_m, scan.odom.yaw_rad])
            ranges = np.array([np.nan if r is None else r for r in scan.ranges_m])
            if not uncertain and (table.has_ir or state.dynamic is not None):
                if parts:
                    steps.append(("batch", tuple(parts)))
                    parts = []
                if self._scan_is_fresh(table, pose, min_move, min_turn):
                    steps.append(("scan", (table.layout, pose, ranges, scan.stamp_ns)))
                else:
                    self.readings_skipped += len(ranges)
                continue
            poses = sensor_world_poses(pose, table.mounts)
            echo = ~np.isnan(ranges)
            # Rate limit per sensor: moved at least one cell or turned at least min_turn since last use.
            moved = np.hypot(poses[:, 0] - table.last_pose[:, 0], poses[:, 1] - table.last_pose[:, 1])
            turned = np.abs(np.angle(np.exp(1j * (poses[:, 2] - table.last_pose[:, 2]))))
            fresh = np.isnan(moved) | (moved >= min_move) | (turned >= min_turn)
            use = fresh & table.is_sonar & (echo | (self.settings.params.no_echo == "free"))
            ir = fresh & ~table.is_sonar
            covs = None
            if uncertain and use.any():
                if ellipse90(cov[:2, :2])[0] > self.settings.max_position_ellipse_m:
                    self.readings_too_uncertain += int(use.sum())
                    use[:] = False
                else:
                    covs = sensor_covariances(pose, cov, poses[use])
            self.readings_skipped += int(len(ranges) - use.sum() - ir.sum())
            table.last_pose[use | ir] = poses[use | ir]
            if use.any():
                part: tuple[np.ndarray, ...] = (poses[use], np.where(echo[use], ranges[use], 0.0), echo[use],
                                                table.beam_rad[use], table.rmin[use], table.rmax[use])
                parts.append((*part, covs) if covs is not None else part)
            if ir.any():
                # On an uncertainty-aware map IR readings enter independently, with the IR ray model.
                if parts:
                    steps.append(("batch", tuple(parts)))
                    parts = []
                steps.append(("ir", (poses[ir], np.nan_to_num(ranges[ir]), echo[ir], table.rmax[ir])))
        if parts:
            steps.append(("batch", tuple(parts)))
        with state.lock:
            state.version += len(group)
            for kind, args in steps:
                if kind == "batch":
                    self._integrate_batch(state, list(args))
                elif kind == "ir":
                    state.readings_integrated += len(args[1])
                    ir_poses, ir_ranges, ir_echo, ir_max = args
                    integrate_ir(state.tiles, ir_poses, ir_ranges, ir_echo, ir_max, IRModelParams())
                    self._mark_sensors(state, args[0], args[3])
                else:
                    self._integrate_scan(state, *args)
            state.last_stamp_ns = max(state.last_stamp_ns, *(o.scan.stamp_ns for o in group))
            state.scans_integrated += len(group)
            state.robots.update(obs.robot_id for obs in group)
            state.publish()

    @staticmethod
    def _scan_is_fresh(table: _SensorTable, pose: np.ndarray, min_move: float, min_turn: float) -> bool:
        """Scan-level rate limit of the per-scan path (2.6 applied to the robot, not to each sensor)."""
        last = table.last_scan_pose
        fresh = bool(np.isnan(last[0]) or math.hypot(pose[0] - last[0], pose[1] - last[1]) >= min_move
                     or abs(math.remainder(pose[2] - last[2], math.tau)) >= min_turn)
        if fresh:
            table.last_scan_pose = pose.copy()
        return fresh

    def _integrate_batch(self, state: MapState, parts: list[tuple[np.ndarray, ...]]) -> None:
        cat = [np.concatenate([p[k] for p in parts]) for k in range(len(parts[0]))]
        model = state.model
        if model == "uncertainty" or model == "case4":  # noqa: PLR1714 (== narrows the Literal for mypy)
            integrate_readings_uncertain(
                state.tiles, model, cat[0], cat[6], cat[1], cat[2].astype(bool), cat[3], cat[4],
                cat[5], self.settings.params, ordering=self.settings.ordering,
            )
        else:
            integrate_readings(state.tiles, model, cat[0], cat[1], cat[2].astype(bool),
                               cat[3], cat[4], cat[5], self.settings.params)
        state.readings_integrated += len(cat[1])
        for p in parts:
            self._mark_sensors(state, p[0], p[5])

    @staticmethod
    def _mark_sensors(state: MapState, sensor_poses: np.ndarray, max_range_m: np.ndarray) -> None:
        # Every cell a reading touches lies within its max range (plus the range window) of the
        # sensor; marked per scan, so robots far apart do not invalidate everything between them.
        reach = float(max_range_m.max()) + 0.5
        state.mark_changed(float(sensor_poses[:, 0].min()) - reach, float(sensor_poses[:, 1].min()) - reach,
                           float(sensor_poses[:, 0].max()) + reach, float(sensor_poses[:, 1].max()) + reach)

    def _integrate_scan(
        self, state: MapState, layout: SensorLayout, pose: np.ndarray, ranges: np.ndarray, stamp_ns: int
    ) -> None:
        model: Literal["halting", "simplified"] = "simplified" if state.model == "simplified" else "halting"
        if state.dynamic is not None:
            integrate_scan_layers(state.tiles, state.dynamic, stamp_ns, layout, pose, ranges, state.fusion)
        else:
            integrate_scan(state.tiles, layout, pose, ranges, state.fusion, sonar_params=self.settings.params,
                           sonar_model=model)
        state.readings_integrated += int(np.isfinite(ranges).sum())
        self._mark_sensors(state, sensor_world_poses(pose, layout.mounts), layout.max_range_m)

    def read_dynamic(self, map_id: str, bbox_m: tuple[float, float, float, float] | None,
                     max_cells: int) -> tuple[np.ndarray, float, float, int]:
        """The map's dynamic layer over bbox, decayed to the newest scan stamp of the map."""
        state = self.get_map(map_id)
        if state.dynamic is None:
            msg = f"map {map_id!r} keeps no dynamic layer (start the server with --dynamic-map {map_id})"
            raise NotFoundError(msg)
        with state.lock:
            region = state._region_cells(bbox_m, max_cells)
            if region is None:
                return np.zeros((0, 0), np.float32), 0.0, 0.0, 0
            ix0, iy0, width, height = region
            res = state.tiles.resolution_m
            data = state.dynamic.read_cells(ix0, iy0, width, height, state.last_stamp_ns)
            return data, ix0 * res, iy0 * res, state.version

__all__ = ["TILE_CELLS", "MapState", "MapperService", "MapperSettings"]
