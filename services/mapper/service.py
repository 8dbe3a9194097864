"""The mapper service: applies released observations, in order, to the maps they name.

One worker thread owns the updates. Each batch is grouped by map (order kept within a map) and each
map's readings go to the jitted kernel in one call, under the map's lock; the kernel releases the
GIL, so zenoh and uvicorn threads keep serving meanwhile. Readers copy regions under the same lock.
"""

from __future__ import annotations

import json
import logging
import math
import pickle
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np

from schemas.grid import TILE_CELLS
from schemas.models import SENSOR_MODELS, UNCERTAIN_MODELS, FusionMode, OrderingName, SensorModelName, UncertainModel
from schemas.wire import RobotConfig
from services.features.lines import WallSegment
from services.mapper.accounting import RobotAccount
from services.mapper.assembly import (
    AnchorPolicy,
    blurred_for_navigation,
    clamp_read,
    resolution_factor,
    sigma_eff_m,
)
from services.mapper.dynamic import integrate_scan_layers
from services.mapper.kernels_ir import IRModelParams, integrate_ir
from services.mapper.local_grid import LocalGrid
from services.mapper.map_features import resolve_states
from services.mapper.map_state import MapState
from services.mapper.pose import MotionModel, PoseTracker
from services.mapper.scan_prep import (
    major_axis_90,
    prepare_scan,
    relative_covariance,
    uncertain_scan,
)
from services.mapper.sensor_fusion import SensorLayout, integrate_scan
from services.mapper.sensor_model import SonarModelParams
from services.mapper.tiles import TileMap
from services.mapper.update import integrate_readings, sensor_world_poses
from services.mapper.update_uncertain import integrate_mapper_readings
from services.planning.topology import TopologyGraph
from services.runtime.datadir import atomic_write
from services.runtime.errors import BadRequestError, NotFoundError
from services.runtime.geometry import K2_90
from services.runtime.observation import Observation
from services.runtime.snapshot_store import loads as snapshot_loads

log = logging.getLogger("sonarmap.mapper")

# Upper edges (seconds) of the per-scan mapper time histogram exported at /metrics (last: +inf).
SCAN_SECONDS_BUCKETS = (1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 0.1, math.inf)




@dataclass(frozen=True)
class MapperSettings:
    resolution_m: float = 0.05
    model: SensorModelName = "uncertainty"
    params: SonarModelParams = field(default_factory=SonarModelParams)
    # Rate limit of docs/algorithms.md §2.6: readings of a sensor that has not moved a cell or turned 5 deg
    # since its last integrated reading are not independent evidence; skip them.
    min_move_cells: float = 1.0
    min_turn_deg: float = 5.0
    queue_capacity: int = 100_000
    batch_max: int = 512
    # Robots' kernel calls of one batch run on this many threads (each writes its own local grid; the
    # kernels release the GIL). 1: all on the mapper thread.
    integrate_threads: int = 2
    # Per-map model overrides (map_id -> model); other maps use ``model``.
    map_models: tuple[tuple[str, SensorModelName], ...] = ()
    # Cell ordering of the uncertainty-aware update (docs/algorithms.md §3.9: hard scored best).
    ordering: OrderingName = "hard"
    # A reading whose sensor position is this uncertain (90% semi-major axis) carries too little
    # information for its cost (the expanded footprint grows with it): skip it.
    max_position_ellipse_m: float = 1.0
    max_heading_sigma_rad: float = 0.5
    # Odometry-only robots on uncertainty-aware maps: each reading is spread over the pose error
    # accumulated since the robot's reference pose, which moves on once that error's 90% ellipse passes
    # ref_ellipse_m or its heading sigma ref_heading_sigma_deg (docs/sensor_model.md: the error of the
    # reference itself is common to all the readings taken from it, so it moves them together).
    ref_ellipse_m: float = 0.15
    ref_heading_sigma_deg: float = 3.0
    # Sonar + IR fusion of docs/algorithms.md §8.4 (robots with IR sensors): independent evidence summed in
    # log-odds, or co-located pairs passing the gate fused first ("gated"; "ci": covariance intersection).
    fusion: FusionMode = "independent"
    map_fusion: tuple[tuple[str, FusionMode], ...] = ()
    # Keep the short-term dynamic layer of 8.4 (never fused into the static map) for these maps
    # ("*": every map). It costs a second pass over each scan's footprint.
    dynamic_maps: tuple[str, ...] = ()
    # Local robot-centred grids (docs/algorithms.md §10): window size and cell size (None: the map's).
    local_size_cells: int = 200
    local_resolution_m: float | None = None
    # 10.4: what to do with evidence whose anchor is more uncertain than half a cell: "auto" holds it for
    # robots with a localiser (they will report a certain pose again) and inserts it for odometry-only
    # robots (held, their evidence would never reach the map); "hold" and "insert" do so for every robot.
    anchor_policy: AnchorPolicy = "auto"
    # A robot has a localiser while its last pose_covariance is at most this old on its own clock (same
    # boot epoch): robot time, not the wall clock, so a replay decides the same.
    localiser_timeout_s: float = 30.0
    # Initial per-map weights of robots' contributions (map_id, robot_id, weight); 0 removes one.
    contribution_weights: tuple[tuple[str, str, float], ...] = ()

    @property
    def local_res_m(self) -> float:
        return self.local_resolution_m if self.local_resolution_m is not None else self.resolution_m

    def __post_init__(self) -> None:
        resolution_factor(self.resolution_m, self.local_res_m)  # refuse a bad pair at start, not per map
        if not 1 <= self.integrate_threads <= 64:
            msg = f"integrate_threads must be within [1, 64], got {self.integrate_threads}"
            raise BadRequestError(msg)
        if not 20 <= self.local_size_cells <= 4000:
            msg = f"local_size_cells must be within [20, 4000], got {self.local_size_cells}"
            raise BadRequestError(msg)

    def model_for(self, map_id: str) -> SensorModelName:
        return dict(self.map_models).get(map_id, self.model)

    def fusion_for(self, map_id: str) -> FusionMode:
        return dict(self.map_fusion).get(map_id, self.fusion)

    def dynamic_for(self, map_id: str) -> bool:
        return "*" in self.dynamic_maps or map_id in self.dynamic_maps


@dataclass
class _Group:
    """A robot's scans of one batch not yet integrated: sonar reading arrays, and the anchor to fuse at.

    Consecutive scans of a robot are integrated with one kernel call and fused once (the fixed-point
    increments telescope, so this gives the same map as one fusion per scan); a scan whose anchor is
    too uncertain, or that takes the per-scan fusion path, flushes the group first.
    """

    parts: list[tuple[Any, ...]] = field(default_factory=list)
    anchor: np.ndarray | None = None
    residual: np.ndarray | None = None
    pending: bool = False
    certain: bool = True  # the anchor is certain, or the policy fuses this robot's evidence anyway
    hold: bool = False  # the anchor policy's verdict for the last scan (see MapperService._holds)

    def add(self, part: tuple[Any, ...]) -> None:
        self.parts.append(part)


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
    # Reference pose and its covariance for the relative pose error (MapperSettings.ref_ellipse_m); None
    # until the first odometry-only scan on an uncertainty-aware map.
    ref: tuple[np.ndarray, np.ndarray] | None = None


class MapperService:
    def __init__(
        self, settings: MapperSettings | None = None,
        on_applied: Callable[[list[Observation]], None] | None = None,
        weights_path: Path | None = None,
    ) -> None:
        self.settings = settings or MapperSettings()
        # Contribution weights set by an operator survive restarts in this file (a replay applies the
        # final weights from the start, so the rebuilt map equals the live one within float rounding).
        self._weights_path = weights_path
        if weights_path is not None and weights_path.exists():
            stored = json.loads(weights_path.read_text())
            extra = tuple((m, r, float(w)) for m, rw in sorted(stored.items()) for r, w in sorted(rw.items()))
            self.settings = replace(self.settings, contribution_weights=self.settings.contribution_weights + extra)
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
        # Timing of the per-scan work (for /metrics): total and assembly seconds, and a histogram.
        self.scan_seconds_total = 0.0
        self.assembly_seconds_total = 0.0
        self.scan_seconds_buckets = [0] * len(SCAN_SECONDS_BUCKETS)
        self.scans_timed = 0
        self._poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._poses_lock = threading.Lock()
        # (robot, reason) already logged: each is logged once per process, not once per scan.
        self._told: set[tuple[str, str]] = set()
        self._localiser_timeout_ns = round(self.settings.localiser_timeout_s * 1e9)
        self._pool: ThreadPoolExecutor | None = None  # made at the first batch with two robots to integrate

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        self._worker = threading.Thread(target=self._run, name="mapper", daemon=True)
        self._worker.start()

    def stop(self) -> None:
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=30.0)
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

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
                cfg = self.settings
                weights = {r: w for m, r, w in cfg.contribution_weights if m == map_id}
                state = self._maps[map_id] = MapState(
                    map_id, cfg.resolution_m, model, cfg.fusion_for(map_id), cfg.dynamic_for(map_id),
                    local_resolution_m=cfg.local_res_m, local_size_cells=cfg.local_size_cells,
                    anchor_policy=cfg.anchor_policy, weights=weights,
                )
                log.info("map %s created (%.3f m cells, %s model)", map_id, self.settings.resolution_m,
                         model, extra={"map_id": map_id})
                if model in UNCERTAIN_MODELS and cfg.fusion_for(map_id) != "independent":
                    log.warning("map %s: fusion %s applies to the halting and simplified models; the %s model takes "
                                "IR readings independently (--map-model %s=halting to fuse)", map_id,
                                cfg.fusion_for(map_id), model, map_id, extra={"map_id": map_id})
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

    def robot_accounts(self, robot_id: str) -> tuple[dict[str, dict[str, Any]], str | None]:
        """({map_id: account (accounting.RobotAccount.to_dict)} of the maps the robot wrote into, as of the
        last batch; the map it writes into now, or None)."""
        with self._maps_lock:
            maps = list(self._maps.values())
        accounts = {m.map_id: acc for m in maps if (acc := m.published_account(robot_id)) is not None}
        table = self._tables.get(robot_id)
        return accounts, (table.config.map_id if table is not None else None)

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

    def _relative_cov(self, table: _SensorTable, pose: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """The pose error accumulated since the robot's reference pose x_a: C - J C_a J^T with J the Jacobian
        of x = x_a (+) u in x_a (docs/algorithms.md §1.2), to first order; the reference moves on to this pose (and the
        error restarts at 0) once it passes MapperSettings.ref_ellipse_m or ref_heading_sigma_deg."""
        ref = getattr(table, "ref", None)  # tables from snapshots written before the reference existed
        if ref is not None:
            ref_pose, ref_cov = ref
            rel, psd = relative_covariance(pose, cov, ref_pose, ref_cov)
            if not psd:  # first-order differences can dip below zero: project onto the PSD cone
                w, v = np.linalg.eigh(rel)
                rel = np.asarray((v * np.maximum(w, 0.0)) @ v.T, dtype=np.float64)
            cfg = self.settings
            if (major_axis_90(rel, K2_90) <= cfg.ref_ellipse_m
                    and rel[2, 2] <= math.radians(cfg.ref_heading_sigma_deg) ** 2):
                return rel
        table.ref = (pose.copy(), cov.copy())
        return np.zeros((3, 3))

    def _apply_map(self, state: MapState, group: list[Observation]) -> None:
        """Integrate one map's observations in order, each into its robot's local grid, then fuse it.

        Each scan's readings go to the kernels in one call on the robot's local grid, and the grid's
        increment is fused into the global map right after: the fusion points depend only on the
        observation order (not on how the queue batched it), so a replay gives the same map bit for
        bit, and a scan is visible in the global map as soon as its batch is published. A scan of a
        robot with IR sensors on a conventional map, or any scan of a map with a dynamic layer, takes
        the per-scan fusion path (docs/algorithms.md §8.4).
        """
        with state.lock:
            groups: dict[str, _Group] = {}
            for obs in group:
                state.version += 1
                t0 = time.perf_counter()
                self._apply_one(state, obs, groups)
                self._time_scan(time.perf_counter() - t0)
            t0 = time.perf_counter()
            pending = [(state.locals[robot_id], g) for robot_id, g in groups.items()]
            # Each robot's readings go into its own local grid: those kernel calls run side by side (they
            # release the GIL); the fusions into the shared map follow one by one, in first-seen order (the
            # fixed-point sums are order-free anyway).
            self._integrate_groups(state, pending)
            for grid, g in pending:
                self._flush_group(state, grid, g)
            self.scan_seconds_total += time.perf_counter() - t0
            state.last_stamp_ns = max(state.last_stamp_ns, *(o.scan.stamp_ns for o in group))
            state.scans_integrated += len(group)
            state.robots.update(obs.robot_id for obs in group)
            state.publish_accounts({obs.robot_id for obs in group})
            state.flush_changes()
            state.publish()

    def _apply_one(self, state: MapState, obs: Observation, groups: dict[str, _Group]) -> None:
        """Track one scan and collect its readings into its robot's group (see _apply_map)."""
        res = state.local_res_m
        min_move = self.settings.min_move_cells * res
        min_turn = math.radians(self.settings.min_turn_deg)
        uncertain = state.model in UNCERTAIN_MODELS
        table = self._table(obs)
        cov = self._track(table, obs)
        grid = state.local_for(obs.robot_id)
        acc = state.account(obs.robot_id)
        hold = self._holds(state, acc, obs)
        scan = obs.scan
        odom = (scan.odom.x_m, scan.odom.y_m, scan.odom.yaw_rad)
        stale_reason: Literal["repeated_pose", "rate_limit"] = (
            "repeated_pose" if acc.repeated_pose(odom) else "rate_limit")
        pose = np.array(odom)
        state.trajectories.note(obs.robot_id, pose)
        ranges = np.array(scan.ranges_m, dtype=np.float64)  # None (no echo) becomes NaN
        # The uncertainty-aware models spread each reading over the pose error already (Min et al.).
        residual = None if uncertain else cov
        anchor_certain = state.anchor_is_certain(residual)
        g = groups.get(obs.robot_id)
        if g is None:
            g = groups[obs.robot_id] = _Group()
        if grid.needs_scroll(pose):
            # Scroll points depend on the robot's poses only: fuse what is pending, then scroll.
            self._flush_group(state, grid, g)
            dropped = grid.stats.dropped_cells
            grid.scroll(pose)
            if grid.stats.dropped_cells > dropped and self._once(obs.robot_id, "held_dropped"):
                log.warning("robot %s: %d cells of held evidence dropped unfused: its local grid reached its memory "
                            "bound (the anchor policy held its evidence too long)", obs.robot_id,
                            grid.stats.dropped_cells - dropped, extra={"robot_id": obs.robot_id})
        no_echo_free = self.settings.params.no_echo == "free"
        # Sonar no-echo readings the model skips carry nothing, whatever the rate limit says.
        if no_echo_free:
            n_no_echo = 0
        elif table.has_ir:
            n_no_echo = int((table.is_sonar & np.isnan(ranges)).sum())
        else:
            n_no_echo = scan.ranges_m.count(None)  # all sonars: a list count costs less than numpy here
        if not uncertain and (table.has_ir or state.dynamic is not None):
            # The per-scan fusion path: everything before it first, then this scan alone. Its sonar echoes
            # feed the line extractor as on every other path (the features must not depend on map options).
            self._flush_group(state, grid, g)
            sonar_echo = table.is_sonar & np.isfinite(ranges)
            if sonar_echo.any():
                self._feed_lines(state, obs.robot_id, sensor_world_poses(pose, table.mounts), ranges, sonar_echo,
                                 table)
            n_used = 0
            if self._scan_is_fresh(table, pose, min_move, min_turn):
                self._integrate_scan(state, grid, table.layout, pose, ranges, scan.stamp_ns)
                self.readings_skipped += n_no_echo
                n_used = len(ranges) - n_no_echo
            else:
                self.readings_skipped += len(ranges)
                self._skipped(acc, obs.robot_id, stale_reason, len(ranges) - n_no_echo)
            self._skipped(acc, obs.robot_id, "no_echo", n_no_echo)
            self._decided(state, acc, obs.robot_id, n_used, residual, anchor_certain, hold)
            self._fuse(state, grid, pose, residual, hold)
            return
        if uncertain and state.dynamic is not None:
            # The dynamic layer (8.4; the conventional model on a scratch copy) of an uncertainty-aware map: it
            # sees the static evidence up to this scan, so the group is flushed first (per-scan fusion points,
            # which depend on the observation order only).
            self._flush_group(state, grid, g)
            integrate_scan_layers(grid.tiles, state.dynamic, scan.stamp_ns, table.layout, pose, ranges, state.fusion,
                                  static_update=False)  # fmt: skip
        if uncertain:
            if scan.pose_covariance is None:
                cov = self._relative_cov(table, pose, cov)
            # Sensor poses, the rate limit per sensor, the too-uncertain test, the used readings compacted with
            # their sensor covariances and last_pose moved on, in one jitted call (scan_prep.uncertain_scan).
            cfg = self.settings
            part: list[np.ndarray | None]
            poses, use, ir, echo, n_fresh, major_m, *part = uncertain_scan(
                pose, cov, table.mounts, table.last_pose, ranges, table.is_sonar, table.beam_rad, table.rmin,
                table.rmax, min_move, min_turn, no_echo_free, cfg.max_position_ellipse_m,
                cfg.max_heading_sigma_rad**2, K2_90)  # fmt: skip
            n_use, n_ir = int(np.count_nonzero(use)), int(np.count_nonzero(ir))
            n_stale = len(ranges) - n_fresh - n_ir - n_no_echo
            self.readings_skipped += n_stale + n_no_echo
            self._skipped(acc, obs.robot_id, "no_echo", n_no_echo)
            self._skipped(acc, obs.robot_id, stale_reason, n_stale)
            if n_fresh and not n_use:  # too uncertain in position or heading: the footprint would cover everything
                self.readings_too_uncertain += n_fresh
                self._skipped(acc, obs.robot_id, "too_uncertain", n_fresh, major_m, math.sqrt(max(cov[2, 2], 0.0)))
        else:
            # Sensor poses and the rate limit per sensor (moved at least one cell or turned at least min_turn
            # since its last used reading), last_pose updated, in one jitted call.
            poses, use, ir, echo = prepare_scan(pose, table.mounts, table.last_pose, ranges, table.is_sonar,
                                                min_move, min_turn, no_echo_free, True)  # fmt: skip
            n_use, n_ir = int(np.count_nonzero(use)), int(np.count_nonzero(ir))
            n_stale = len(ranges) - n_use - n_ir - n_no_echo
            self.readings_skipped += n_stale + n_no_echo
            self._skipped(acc, obs.robot_id, "no_echo", n_no_echo)
            self._skipped(acc, obs.robot_id, stale_reason, n_stale)
            if n_use:
                part = [poses[use], np.where(echo[use], ranges[use], 0.0), echo[use], table.beam_rad[use],
                        table.rmin[use], table.rmax[use], None]
        sonar_echo = table.is_sonar & echo
        if sonar_echo.any():
            self._feed_lines(state, obs.robot_id, poses, ranges, sonar_echo, table)
        certain = anchor_certain or not hold
        if not certain and g.pending and g.certain:
            # Per-scan semantics: the certain scans before this one are fused before its evidence,
            # which is then held (10.4); a run of uncertain scans is integrated together and held.
            self._flush_group(state, grid, g)
        self._decided(state, acc, obs.robot_id, n_use + n_ir, residual, anchor_certain, hold)
        if n_use:
            g.add(tuple(part))
        if n_ir:
            # On an uncertainty-aware map IR readings enter independently, with the IR ray model, in
            # the robot's order: its sonar readings so far go first.
            self._integrate_group(state, grid, g)
            state.readings_integrated += n_ir
            integrate_ir(grid.tiles, poses[ir], np.nan_to_num(ranges[ir]), echo[ir], table.rmax[ir], IRModelParams())
        g.anchor, g.residual, g.pending, g.certain, g.hold = pose, residual, True, certain, hold

    @staticmethod
    def _feed_lines(  # noqa: PLR0917 (one scan's arrays)
        state: MapState, robot_id: str, sensor_poses: np.ndarray, ranges: np.ndarray, sonar_echo: np.ndarray,
        table: _SensorTable,
    ) -> None:
        """Every sonar echo of a scan (m,) mask, rate limit or not, to the map's line extractor: the line fit
        wants all returns (docs/algorithms.md §7), whatever the model, fusion mode or dynamic layer."""
        state.lines.add(robot_id, sensor_poses[sonar_echo], ranges[sonar_echo], table.beam_rad[sonar_echo])

    # ------------------------------------------------------------------ anchor policy and accounting

    def _holds(self, state: MapState, acc: RobotAccount, obs: Observation) -> bool:
        """The anchor policy's verdict for this scan: hold the robot's evidence while its anchor is uncertain?

        ``auto`` holds only for a robot with a localiser (a pose_covariance in its last
        localiser_timeout_s of robot time): it will report a certain pose again. An odometry-only robot
        never does, so its evidence is inserted (on uncertainty maps the anchor is certain anyway).
        """
        scan = obs.scan
        had = acc.localiser
        localiser = acc.note_localiser(scan.epoch, scan.stamp_ns, scan.pose_covariance is not None,
                                       self._localiser_timeout_ns)
        if state.anchor_policy == "auto":
            if had and not localiser and acc.held and self._once(obs.robot_id, "localiser_lost"):
                log.info("robot %s: no pose_covariance for %.0f s of its clock (or a new boot epoch): its evidence is "
                         "fused at its odometry pose from now on, with the %d readings held so far (anchor policy "
                         "auto)", obs.robot_id, self.settings.localiser_timeout_s, acc.held,
                         extra={"robot_id": obs.robot_id})  # fmt: skip
            return localiser
        return state.anchor_policy == "hold"

    def _once(self, robot_id: str, reason: str) -> bool:
        """True the first time a robot meets a reason: each is logged once per robot, not once per scan."""
        key = (robot_id, reason)
        if key in self._told:
            return False
        self._told.add(key)
        return True

    def _skipped(self, acc: RobotAccount, robot_id: str, reason: Literal[  # noqa: PLR0917
        "rate_limit", "repeated_pose", "no_echo", "too_uncertain"], n: int, major_m: float = 0.0,
        heading_sigma_rad: float = 0.0,
    ) -> None:
        """Count readings that do not reach the map and say why, once per robot and reason."""
        if not n:
            return
        acc.skip(reason, n)
        if not self._once(robot_id, reason):
            return
        cfg = self.settings
        extra = {"robot_id": robot_id}
        if reason == "rate_limit":
            log.info("robot %s: readings skipped by the rate limit: a sensor that moved less than %g cell(s) and "
                     "turned less than %g deg since its last used reading adds no independent evidence "
                     "(docs/algorithms.md §2.6; counted at GET /v1/robots/%s)", robot_id, cfg.min_move_cells,
                     cfg.min_turn_deg, robot_id, extra=extra)  # fmt: skip
        elif reason == "repeated_pose":
            log.info("robot %s: readings skipped: a scan at exactly the pose of its previous one (standing still) "
                     "adds no independent evidence (rate limit, docs/algorithms.md §2.6)", robot_id, extra=extra)
        elif reason == "no_echo":
            log.info("robot %s: no-echo readings skipped: the sensor model does not use them (counted as no_echo)",
                     robot_id, extra=extra)
        else:
            log.warning("robot %s: readings skipped: its pose is too uncertain for the uncertainty-aware update "
                        "(90%% ellipse %.2f m, limit %.2f m; heading sigma %.3f rad, limit %.3f rad); send a "
                        "pose_covariance from a localiser to have them mapped", robot_id, major_m,
                        cfg.max_position_ellipse_m, heading_sigma_rad, cfg.max_heading_sigma_rad, extra=extra)

    def _decided(  # noqa: PLR0917
        self, state: MapState, acc: RobotAccount, robot_id: str, n: int, residual: np.ndarray | None,
        anchor_certain: bool, hold: bool,
    ) -> None:
        """Count a scan's n integrated readings as its fusion will treat them (held, or mapped with what was
        held before), and say so once per robot."""
        held = hold and not anchor_certain
        if held:
            self._note_held(state, acc, robot_id, residual)
        elif not anchor_certain:
            self._note_uncertain_insert(state, acc, robot_id, residual)
        released = acc.integrated(n, held=held)
        if released and self._once(robot_id, "held_then_fused"):
            log.info("robot %s: %d held readings reached the map (its pose is certain again, or its evidence is "
                     "no longer held; counted as held_then_fused)", robot_id, released, extra={"robot_id": robot_id})

    def _uncertain_by_m(self, state: MapState, residual: np.ndarray) -> float:
        return sigma_eff_m(residual, 0.5 * state.local_size_cells * state.local_res_m)

    def _note_uncertain_insert(
        self, state: MapState, acc: RobotAccount, robot_id: str, residual: np.ndarray | None
    ) -> None:
        """Say once that a robot's evidence is fused although its anchor is uncertain (the policy's choice)."""
        if residual is None or not self._once(robot_id, "fused_uncertain"):
            return
        why = ("it sends no pose_covariance (odometry only: its pose will not be certain again)"
               if not acc.localiser else "its localiser reports it")
        log.info("robot %s: readings fused although its pose is uncertain by %.3g m at the local window's edge "
                 "(more than half a cell, %.3g m): %s; anchor policy %s. The uncertainty model accounts for the "
                 "pose error per reading", robot_id, self._uncertain_by_m(state, residual), 0.5 * state.local_res_m,
                 why, state.anchor_policy, extra={"robot_id": robot_id})  # fmt: skip

    def _note_held(self, state: MapState, acc: RobotAccount, robot_id: str, residual: np.ndarray | None) -> None:
        if not self._once(robot_id, f"held:{acc.localiser}"):
            return
        by_m = 0.0 if residual is None else self._uncertain_by_m(state, residual)
        extra = {"robot_id": robot_id}
        if acc.localiser:
            log.info("robot %s: readings held in its local grid: its pose is uncertain by %.3g m at the local "
                     "window's edge (more than half a cell, %.3g m) and it has a localiser; they are fused when it "
                     "reports a certain pose again (docs/algorithms.md §10.4)", robot_id, by_m, 0.5 * state.local_res_m,
                     extra=extra)  # fmt: skip
        else:
            log.warning("robot %s: readings held in its local grid: its pose is uncertain by %.3g m (more than half "
                        "a cell, %.3g m) and it sends no pose_covariance, so its pose will not be certain again: "
                        "under --anchor-policy hold they do not reach the map (use --anchor-policy auto or insert, "
                        "or send pose_covariance)", robot_id, by_m, 0.5 * state.local_res_m, extra=extra)

    def _integrate_group(self, state: MapState, grid: LocalGrid, g: _Group) -> None:
        """The group's sonar readings into the robot's local grid, in one kernel call (same result as
        one call per scan: the kernels apply readings in order)."""
        state.readings_integrated += self._integrate_parts(state, grid, g)

    def _integrate_parts(self, state: MapState, grid: LocalGrid, g: _Group) -> int:
        """_integrate_group without the count: touches the robot's own grid and group only (thread safe
        across robots). Returns the number of readings integrated."""
        if not g.parts:
            return 0
        cat = [np.concatenate([p[k] for p in g.parts]) if len(g.parts) > 1 else g.parts[0][k] for k in range(6)]
        covs = None
        if g.parts[0][6] is not None:
            covs = np.concatenate([p[6] for p in g.parts]) if len(g.parts) > 1 else g.parts[0][6]
        g.parts = []
        self._integrate_sonar(state, grid, cat[0], cat[1], np.asarray(cat[2], dtype=bool), cat[3], cat[4], cat[5], covs)
        return len(cat[1])

    def _integrate_groups(self, state: MapState, pending: list[tuple[LocalGrid, _Group]]) -> None:
        """Integrate several robots' groups, on MapperSettings.integrate_threads threads when more than one
        has readings (the kernels release the GIL); the first error is raised after all have run."""
        work = [(grid, g) for grid, g in pending if g.parts]
        threads = min(self.settings.integrate_threads, len(work))
        if threads <= 1:
            for grid, g in work:
                self._integrate_group(state, grid, g)
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.settings.integrate_threads, thread_name_prefix="mapper-kernel")

        def run(share: list[tuple[LocalGrid, _Group]]) -> int:
            return sum(self._integrate_parts(state, grid, g) for grid, g in share)

        # One task per thread (robots dealt round-robin), not one per robot: a task costs tens of us.
        futures = [self._pool.submit(run, work[t::threads]) for t in range(threads)]
        errors = [e for f in futures if (e := f.exception()) is not None]  # waits for every task
        if errors:
            raise errors[0]
        state.readings_integrated += sum(f.result() for f in futures)

    def _flush_group(self, state: MapState, grid: LocalGrid, g: _Group) -> None:
        """Integrate the group and fuse it at its last scan's anchor."""
        self._integrate_group(state, grid, g)
        if g.pending:
            assert g.anchor is not None
            self._fuse(state, grid, g.anchor, g.residual, g.hold)
            g.pending = False

    def _fuse(
        self, state: MapState, grid: LocalGrid, pose: np.ndarray, residual: np.ndarray | None, hold: bool
    ) -> None:
        # The update wrappers report the footprint they wrote; only that box is diffed and fused.
        t0 = time.perf_counter()
        box = grid.tiles.take_dirty()
        if box is not None:
            grid.note_changed(box)
        state.fuse(grid, pose, residual, hold=hold)
        self.assembly_seconds_total += time.perf_counter() - t0

    def _time_scan(self, seconds: float) -> None:
        self.scan_seconds_total += seconds
        self.scans_timed += 1
        for k, edge in enumerate(SCAN_SECONDS_BUCKETS):
            if seconds <= edge:
                self.scan_seconds_buckets[k] += 1
                break

    def stats(self) -> dict[str, Any]:
        """Counters for /metrics: per-scan time (histogram), assembly time, tiles changed, skips."""
        with self._maps_lock:
            maps = list(self._maps.values())
        return {
            "scans_timed": self.scans_timed,
            "scan_seconds_total": self.scan_seconds_total,
            "assembly_seconds_total": self.assembly_seconds_total,
            "scan_seconds_buckets": list(zip(SCAN_SECONDS_BUCKETS, self.scan_seconds_buckets, strict=True)),
            "tiles_changed_total": sum(m.tiles_changed for m in maps),
            "readings_integrated_total": sum(m.readings_integrated for m in maps),
            "readings_skipped_total": self.readings_skipped,
            "readings_too_uncertain_total": self.readings_too_uncertain,
            "held_fusions_total": sum(g.stats.held_fusions for m in maps for g in list(m.locals.values())),
            "lag": self.lag,
            "applied": self.applied,
        }

    @staticmethod
    def _scan_is_fresh(table: _SensorTable, pose: np.ndarray, min_move: float, min_turn: float) -> bool:
        """Scan-level rate limit of the per-scan path (2.6 applied to the robot, not to each sensor)."""
        last = table.last_scan_pose
        fresh = bool(np.isnan(last[0]) or math.hypot(pose[0] - last[0], pose[1] - last[1]) >= min_move
                     or abs(math.remainder(pose[2] - last[2], math.tau)) >= min_turn)
        if fresh:
            table.last_scan_pose = pose.copy()
        return fresh

    def _integrate_sonar(  # noqa: PLR0917 (the reading arrays, as the kernels take them)
        self, state: MapState, grid: LocalGrid, poses: np.ndarray, ranges: np.ndarray, echo: np.ndarray,
        beam: np.ndarray, rmin: np.ndarray, rmax: np.ndarray, covs: np.ndarray | None,
    ) -> None:
        model = state.model
        if SENSOR_MODELS[model].needs_covariance:
            assert covs is not None
            integrate_mapper_readings(grid.tiles, cast("UncertainModel", model), poses, covs, ranges, echo, beam,
                                      rmin, rmax, self.settings.params, self.settings.ordering)  # fmt: skip
        else:
            integrate_readings(grid.tiles, SENSOR_MODELS[model].conventional, poses, ranges, echo, beam, rmin, rmax,
                               self.settings.params)  # fmt: skip

    def _integrate_scan(  # noqa: PLR0917 (one call site)
        self, state: MapState, grid: LocalGrid, layout: SensorLayout, pose: np.ndarray, ranges: np.ndarray,
        stamp_ns: int,
    ) -> None:
        model = SENSOR_MODELS[state.model].conventional
        if state.dynamic is not None:
            integrate_scan_layers(grid.tiles, state.dynamic, stamp_ns, layout, pose, ranges, state.fusion)
        else:
            integrate_scan(grid.tiles, layout, pose, ranges, state.fusion, sonar_params=self.settings.params,
                           sonar_model=model)
        state.readings_integrated += int(np.isfinite(ranges).sum())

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

    # ------------------------------------------------------------------ snapshots (services/embedded/snapshot.py)

    _SNAPSHOT_FIELDS = ("last_jseq", "readings_skipped", "readings_too_uncertain", "scan_seconds_total",
                        "assembly_seconds_total", "scan_seconds_buckets", "scans_timed")

    def snapshot_bytes(self) -> bytes:
        """Everything later updates depend on, pickled (call when idle: no batch in flight)."""
        with self._maps_lock:
            maps = dict(self._maps)
        held = [m.lock for m in maps.values()]
        for lock in held:
            lock.acquire()
        try:
            with self._poses_lock:
                state = {"maps": maps, "tables": self._tables, "poses": dict(self._poses),
                         **{k: getattr(self, k) for k in self._SNAPSHOT_FIELDS}}
                return pickle.dumps(state, protocol=5)
        finally:
            for lock in held:
                lock.release()

    def restore_bytes(self, data: bytes) -> None:
        """Load a snapshot's state (before any observation is applied; the file is our own)."""
        state = snapshot_loads(data)  # our own snapshot file, never input from the network
        for m in state["maps"].values():
            # The anchor policy is an operator's choice for the evidence to come, not part of the map's:
            # the current one applies (a snapshot from before "auto" existed says "hold").
            if m.anchor_policy != self.settings.anchor_policy:
                log.info("map %s: anchor policy %s from now on (the snapshot's was %s)", m.map_id,
                         self.settings.anchor_policy, m.anchor_policy, extra={"map_id": m.map_id})
                m.anchor_policy = self.settings.anchor_policy
        with self._maps_lock:
            self._maps = dict(state["maps"])
        self._tables = dict(state["tables"])
        with self._poses_lock:
            self._poses = dict(state["poses"])
        for k in self._SNAPSHOT_FIELDS:
            setattr(self, k, state[k])

    # ------------------------------------------------------------------ local grids, tiles, contributions

    def local_grid(
        self, robot_id: str, *, blurred: bool = False
    ) -> tuple[str, np.ndarray, float, float, float, np.ndarray, np.ndarray]:
        """(map_id, window (size, size) float32 clamped, origin_x_m, origin_y_m, resolution_m, anchor pose,
        anchor covariance) of the robot's local grid on the map it last mapped; ``blurred``: its
        predictive form under the anchor's pose error (navigation only). Raises NotFoundError."""
        table = self._tables.get(robot_id)
        state = self._maps.get(table.config.map_id) if table is not None else None
        if state is None or robot_id not in state.locals:
            msg = f"robot {robot_id!r} has no local grid yet"
            raise NotFoundError(msg)
        with state.lock:
            grid = state.locals[robot_id]
            data, ox, oy = grid.read_window()
            pose, cov = grid.anchor_pose.copy(), grid.anchor_cov.copy()
            # The anchor's full pose error, also on uncertainty maps (their residual is zero by design).
            tracked = self.robot_pose(robot_id)
            if tracked is not None:
                cov = tracked[1].copy()
        data = clamp_read(data)
        if blurred:
            data = blurred_for_navigation(data, cov, grid.resolution_m)
        return state.map_id, data, ox, oy, grid.resolution_m, pose, cov

    def set_contribution_weight(self, map_id: str, robot_id: str, weight: float) -> int:
        """Re-weight (0: remove) one robot's contribution to a map and rebuild it; returns the new version."""
        if not (math.isfinite(weight) and 0.0 <= weight <= 1.0):
            msg = f"weight must be within [0, 1], got {weight!r}"
            raise BadRequestError(msg)
        state = self.get_map(map_id)
        with state.lock:
            if robot_id not in state.contributions:
                msg = f"robot {robot_id!r} has contributed nothing to map {map_id!r}"
                raise NotFoundError(msg)
            state.set_weight(robot_id, weight)
            state.publish()
            self._save_weights()
            log.info("map %s: contribution of %s weighted %.3f (version %d)", map_id, robot_id, weight,
                     state.version, extra={"map_id": map_id, "robot_id": robot_id})
            return state.version

    def _save_weights(self) -> None:
        if self._weights_path is None:
            return
        with self._maps_lock:
            maps = dict(self._maps)
        stored = {m: {r: w for r, w in sorted(st.weights.items()) if w != 1.0} for m, st in sorted(maps.items())}
        atomic_write(self._weights_path, json.dumps({m: rw for m, rw in stored.items() if rw}, indent=1).encode())

    def contributions(self, map_id: str) -> dict[str, float]:
        state = self.get_map(map_id)
        with state.lock:
            return {r: state.weights.get(r, 1.0) for r in sorted(state.contributions)}

    def read_tile(self, map_id: str, tx: int, ty: int) -> tuple[np.ndarray | None, int]:
        """(tile (T, T) float32 clamped copy or None if never written, tile version)."""
        state = self.get_map(map_id)
        with state.lock:
            tile = state.tiles.tile_logodds(tx, ty)
            version = state.tile_versions.get((tx, ty), 0)
            return (None if tile is None else clamp_read(tile)), version

    def changes_since(self, map_id: str, version: int) -> tuple[list[tuple[int, tuple[tuple[int, int], ...]]], bool]:
        """(change records with version > ``version``, complete): not complete when the log no longer
        reaches back that far (the follower must resync)."""
        state = self.get_map(map_id)
        with state.lock:
            records = [c for c in state.changes if c[0] > version]
            return records, version >= state.changes_floor

    # ------------------------------------------------------------------ state graph (docs/algorithms.md §9)

    def _graph(self, map_id: str) -> tuple[TopologyGraph, int]:
        state = self.get_map(map_id)
        version = state.summary().version
        data, ox, oy, _ = state.read_region(None, 4096 * 4096)
        return state.graph_cache.graph(version, state.trajectories, (data, ox, oy, state.tiles.resolution_m)), version

    def graph(self, map_id: str, smoothing: float = 0.0) -> dict[str, Any]:
        """The map's state graph as JSON (nodes, edges with counts and probabilities, per-robot counts)."""
        graph, version = self._graph(map_id)
        out = graph.to_dict(_smoothing(smoothing))
        out.pop("schema", None)
        return {"map_id": map_id, "version": version, **out}

    def graph_route(self, map_id: str, start: dict[str, Any], goal: dict[str, Any],
                    smoothing: float = 0.0) -> dict[str, Any]:
        """The most probable action sequence from a start state (or place) to a goal state set or region."""
        graph, version = self._graph(map_id)
        smoothing = _smoothing(smoothing)
        first = resolve_states(graph, start, "start")[0]
        goals = resolve_states(graph, goal, "goal")
        steps = graph.route(first, goals, smoothing)
        probs = graph.probabilities(smoothing)
        nodes = {n["id"]: n for n in graph.to_dict(smoothing)["nodes"]}
        out, here, total = [], first, 1.0
        for action, nxt in steps:
            p = probs[(here, action)][nxt]
            total *= p
            out.append({"action_deg": action, "state": nxt, "position": nodes[nxt]["position"], "probability": p})
            here = nxt
        return {"map_id": map_id, "version": version, "start": first, "goals": goals, "steps": out,
                "probability": total}

    def lines(self, map_id: str) -> tuple[list[WallSegment], int]:
        """The map's wall segments (Hough transform over its sonar returns) and the map version."""
        state = self.get_map(map_id)
        version = state.summary().version
        return state.lines.segments(), version

    def render_at(self, map_id: str, resolution_m: float) -> TileMap:
        state = self.get_map(map_id)
        with state.lock:
            return state.render_at(resolution_m)


def _smoothing(value: float) -> float:
    if not (math.isfinite(value) and 0.0 <= value <= 100.0):
        msg = f"smoothing must be within [0, 100], got {value!r}"
        raise BadRequestError(msg)
    return float(value)


__all__ = ["TILE_CELLS", "MapState", "MapperService", "MapperSettings"]
