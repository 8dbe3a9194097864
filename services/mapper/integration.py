"""Scan integration: per-robot sensor tables and pose tracking, the anchor policy and the accounts of what
was mapped, each model's update into the robots' local grids, and the fusion into the global map.

``ScanIntegrator.apply_map`` takes one map's observations in order (MapperService's worker calls it under
no lock; it takes the map's). Each robot's readings of a batch go to the kernels in one call on its local
grid (a few under load: ``_dispatch``), and the grid's increment is fused into the global map right
after: the fusion points depend only on the observation order, so a replay gives the same map bit for
bit. Which update a reading takes comes from the model registry, schemas/models.py
(``needs_covariance``, ``conventional``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any, Literal, cast

import numpy as np

from schemas.models import SENSOR_MODELS, UNCERTAIN_MODELS, UncertainModel
from schemas.wire import RobotConfig
from services.mapper.accounting import RobotAccount
from services.mapper.assembly import sigma_eff_m
from services.mapper.dynamic import integrate_scan_layers
from services.mapper.kernels_ir import IRModelParams, integrate_ir
from services.mapper.local_grid import LocalGrid
from services.mapper.map_state import MapState
from services.mapper.pose import MotionModel, PoseTracker
from services.mapper.scan_prep import (
    echo_rows,
    major_axis_90,
    mark_long_echoes,
    prepare_scan,
    relative_covariance,
    sonar_neighbours,
    uncertain_scan_packed,
    unpack_ir,
    unpack_lines,
    unpack_part,
)
from services.mapper.sensor_fusion import SensorLayout, integrate_scan
from services.mapper.settings import MapperSettings
from services.mapper.update import integrate_readings, sensor_world_poses
from services.mapper.update_uncertain import integrate_mapper_readings
from services.runtime.geometry import K2_90
from services.runtime.observation import Observation

log = logging.getLogger("sonarmap.mapper")

# Kernel tasks per pool thread in a batch (ScanIntegrator._integrate_and_fuse).
_CHUNKS_PER_THREAD = 4
# A robot's scans collected in a batch before its kernels start on a pool thread, while this thread goes on
# with the batch's later scans (ScanIntegrator._dispatch); fewer calls cost more per reading.
DISPATCH_PARTS = 4
# Upper edges (seconds) of the per-scan mapper time histogram exported at /metrics (last: +inf).
SCAN_SECONDS_BUCKETS = (1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 0.1, math.inf)


@dataclass
class _Group:
    """A robot's scans of one batch not yet integrated: sonar reading arrays, and the anchor to fuse at.

    Consecutive scans of a robot are integrated with one kernel call (or a few: ScanIntegrator._dispatch)
    and fused once (the fixed-point
    increments telescope, so this gives the same map as one fusion per scan); a scan whose anchor is
    too uncertain, or that takes the per-scan fusion path, flushes the group first.
    """

    parts: list[tuple[Any, ...]] = field(default_factory=list)
    anchor: np.ndarray | None = None
    residual: np.ndarray | None = None
    pending: bool = False
    certain: bool = True  # the anchor is certain, or the policy fuses this robot's evidence anyway
    hold: bool = False  # the anchor policy's verdict for the last scan (see ScanIntegrator._holds)
    # Kernel tasks running for this group's earlier parts, in order (ScanIntegrator._dispatch): whoever
    # touches the robot's grid next waits for them first.
    inflight: list[Future[int]] = field(default_factory=list)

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
    # (m, m) sonar pairs the long-echo rule compares (scan_prep.sonar_neighbours) within neighbours_deg;
    # None until first needed (and in tables pickled before the rule existed). Made again when a restart
    # changes MapperSettings.multipath_neighbour_deg.
    neighbours: np.ndarray | None = None
    neighbours_deg: float = -1.0


class ScanIntegrator:
    """Integrates observations into maps (one mapper thread calls it; readers take the maps' locks)."""

    def __init__(self, settings: MapperSettings) -> None:
        self.settings = settings
        self.tables: dict[str, _SensorTable] = {}  # robot_id -> its sensors and pose chain (snapshotted)
        self._poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._poses_lock = threading.Lock()
        self.readings_skipped = 0
        self.readings_too_uncertain = 0
        # Timing of the per-scan work (for /metrics): total and assembly seconds, and a histogram.
        self.scan_seconds_total = 0.0
        self.assembly_seconds_total = 0.0
        self.scan_seconds_buckets = [0] * len(SCAN_SECONDS_BUCKETS)
        self.scans_timed = 0
        # (robot, reason) already logged: each is logged once per process, not once per scan.
        self._told: set[tuple[str, str]] = set()
        self._localiser_timeout_ns = round(settings.localiser_timeout_s * 1e9)
        self._multipath_rule = settings.multipath_rule  # read once: _apply_one runs per scan
        self._pool: ThreadPoolExecutor | None = None  # made at the first batch with two robots to integrate

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        with self._poses_lock:
            return dict(self._poses)

    def set_poses(self, poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        with self._poses_lock:
            self._poses = dict(poses)

    def robot_pose(self, robot_id: str) -> tuple[np.ndarray, np.ndarray] | None:
        """(pose (3,), covariance (3, 3)) of a robot at its last integrated scan, if any."""
        with self._poses_lock:
            return self._poses.get(robot_id)


    def _table(self, obs: Observation) -> _SensorTable:
        previous = table = self.tables.get(obs.robot_id)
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
            self.tables[obs.robot_id] = table
        return table

    @staticmethod
    def _tracker_for(obs: Observation, previous: _SensorTable | None) -> PoseTracker:
        spec = obs.config.motion_model
        model = MotionModel(kind=spec.kind, preset=spec.preset)
        if previous is not None and previous.tracker.model == model:
            return previous.tracker  # a new sensor layout does not reset the pose chain
        return PoseTracker(model)

    def _track(self, table: _SensorTable, obs: Observation) -> np.ndarray:
        scan = obs.scan
        odom = (scan.odom.x_m, scan.odom.y_m, scan.odom.yaw_rad)
        if scan.pose_covariance is not None:
            # The robot's localiser knows better than our odometry model: take it at its word.
            cov = table.tracker.set_reported(odom, scan.pose_covariance)
        else:
            cov = table.tracker.advance(odom)
        with self._poses_lock:
            self._poses[obs.robot_id] = (np.array(odom), cov)
        return cov

    def _mark_multipath(self, table: _SensorTable, ranges: np.ndarray) -> int:
        """Apply the long-echo rule (MapperSettings.multipath_neighbour_deg, when it is on) to one scan's ranges
        in place: the echoes it takes as specular or multipath become NaN (no echo); returns how many."""
        cfg = self.settings
        if table.neighbours is None or table.neighbours_deg != cfg.multipath_neighbour_deg:
            table.neighbours = sonar_neighbours(table.mounts[:, 2], table.is_sonar,
                                                math.radians(cfg.multipath_neighbour_deg))  # fmt: skip
            table.neighbours_deg = cfg.multipath_neighbour_deg
        return int(mark_long_echoes(ranges, table.neighbours, cfg.multipath_step_m))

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

    def apply_map(self, state: MapState, group: list[Observation]) -> None:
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
            try:
                for obs in group:
                    state.version += 1
                    t0 = time.perf_counter()
                    self._apply_one(state, obs, groups)
                    self._dispatch(state, obs.robot_id, groups)
                    self._time_scan(time.perf_counter() - t0)
                t0 = time.perf_counter()
                pending = [(state.locals[robot_id], g) for robot_id, g in groups.items()]
                # Each robot's readings go into its own local grid: those kernel calls run side by side (they
                # release the GIL); the fusions into the shared map follow one by one, in first-seen order (the
                # fixed-point sums are order-free anyway), each as soon as its robot's kernels are done.
                self._integrate_and_fuse(state, pending)
            except BaseException:
                # No kernel task may write a grid once the batch has failed and the lock is released.
                wait([f for g in groups.values() for f in g.inflight])
                raise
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
        # After the no-echo count: the echoes the rule skips become NaN and are counted apart.
        n_multipath = self._mark_multipath(table, ranges) if self._multipath_rule else 0
        if not uncertain and (table.has_ir or state.dynamic is not None):
            # The per-scan fusion path: everything before it first, then this scan alone. Its sonar echoes
            # feed the line extractor as on every other path (the features must not depend on map options).
            self._flush_group(state, grid, g)
            sonar_echo = table.is_sonar & np.isfinite(ranges)
            if sonar_echo.any():
                self._feed_lines(state, obs.robot_id, sensor_world_poses(pose, table.mounts), ranges, sonar_echo,
                                 table)
            n_used = 0
            n_absent = n_no_echo + n_multipath
            if self._scan_is_fresh(table, pose, min_move, min_turn):
                self._integrate_scan(state, grid, table.layout, pose, ranges, scan.stamp_ns)
                self.readings_skipped += n_absent
                n_used = len(ranges) - n_absent
            else:
                self.readings_skipped += len(ranges)
                self._skipped(acc, obs.robot_id, stale_reason, len(ranges) - n_absent)
            self._skipped(acc, obs.robot_id, "no_echo", n_no_echo)
            self._skipped(acc, obs.robot_id, "multipath", n_multipath)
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
        part: tuple[np.ndarray | None, ...] = ()  # the used sonar readings, as the kernels take them
        ir_rows: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        if uncertain:
            if scan.pose_covariance is None:
                cov = self._relative_cov(table, pose, cov)
            # Sensor poses, the rate limit per sensor, the too-uncertain test, the used readings compacted with
            # their sensor covariances, the line returns and the IR readings, and last_pose moved on, in one
            # jitted call returning one array (scan_prep.uncertain_scan_packed).
            cfg = self.settings
            n_fresh, n_use, n_ir, n_lines, major_m, pack = uncertain_scan_packed(
                pose, cov, table.mounts, table.last_pose, ranges, table.is_sonar, table.beam_rad, table.rmin,
                table.rmax, min_move, min_turn, no_echo_free, cfg.max_position_ellipse_m,
                cfg.max_heading_sigma_rad**2, K2_90)  # fmt: skip
            n_stale = len(ranges) - n_fresh - n_ir - n_no_echo - n_multipath
            self.readings_skipped += n_stale + n_no_echo + n_multipath
            self._skipped(acc, obs.robot_id, "no_echo", n_no_echo)
            self._skipped(acc, obs.robot_id, "multipath", n_multipath)
            self._skipped(acc, obs.robot_id, stale_reason, n_stale)
            if n_fresh and not n_use:  # too uncertain in position or heading: the footprint would cover everything
                self.readings_too_uncertain += n_fresh
                self._skipped(acc, obs.robot_id, "too_uncertain", n_fresh, major_m, math.sqrt(max(cov[2, 2], 0.0)))
            if n_lines:
                state.lines.add(obs.robot_id, *unpack_lines(pack, n_use, n_lines))
            if n_use:
                part = unpack_part(pack, n_use)
            if n_ir:
                ir_rows = unpack_ir(pack, n_use, n_lines, n_ir)
        else:
            # Sensor poses and the rate limit per sensor (moved at least one cell or turned at least min_turn
            # since its last used reading), last_pose updated, in one jitted call.
            poses, use, ir, echo = prepare_scan(pose, table.mounts, table.last_pose, ranges, table.is_sonar,
                                                min_move, min_turn, no_echo_free, True)  # fmt: skip
            n_use, n_ir = int(np.count_nonzero(use)), int(np.count_nonzero(ir))
            n_stale = len(ranges) - n_use - n_ir - n_no_echo - n_multipath
            self.readings_skipped += n_stale + n_no_echo + n_multipath
            self._skipped(acc, obs.robot_id, "no_echo", n_no_echo)
            self._skipped(acc, obs.robot_id, "multipath", n_multipath)
            self._skipped(acc, obs.robot_id, stale_reason, n_stale)
            if n_use:
                part = (poses[use], np.where(echo[use], ranges[use], 0.0), echo[use], table.beam_rad[use],
                        table.rmin[use], table.rmax[use], None)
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
            g.add(part)
        if n_ir:
            # On an uncertainty-aware map IR readings enter independently, with the IR ray model, in
            # the robot's order: its sonar readings so far go first.
            self._integrate_group(state, grid, g)
            state.readings_integrated += n_ir
            assert ir_rows is not None
            integrate_ir(grid.tiles, *ir_rows, IRModelParams())
        g.anchor, g.residual, g.pending, g.certain, g.hold = pose, residual, True, certain, hold

    @staticmethod
    def _feed_lines(  # noqa: PLR0917 (one scan's arrays)
        state: MapState, robot_id: str, sensor_poses: np.ndarray, ranges: np.ndarray, sonar_echo: np.ndarray,
        table: _SensorTable,
    ) -> None:
        """Every sonar echo of a scan (m,) mask, rate limit or not, to the map's line extractor: the line fit
        wants all returns (docs/algorithms.md §7), whatever the model, fusion mode or dynamic layer."""
        state.lines.add(robot_id, *echo_rows(sensor_poses, ranges, table.beam_rad, sonar_echo))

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
        "rate_limit", "repeated_pose", "no_echo", "multipath", "too_uncertain"], n: int, major_m: float = 0.0,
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
        elif reason == "multipath":
            log.info("robot %s: echoes skipped as specular or multipath: more than %g m longer than the echo of a "
                     "sonar within %g deg of their axis in the same scan (docs/sensor_model.md §3; counted as "
                     "multipath)", robot_id, cfg.multipath_step_m, cfg.multipath_neighbour_deg, extra=extra)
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
        """The group's remaining sonar readings into the robot's local grid, in one kernel call, after its
        running tasks (same result as one call per scan: the kernels apply readings in order)."""
        self._drain(state, g)
        state.readings_integrated += self._integrate_parts(state, grid, g)

    def _integrate_parts(self, state: MapState, grid: LocalGrid, g: _Group) -> int:
        """_integrate_group without the count: touches the robot's own grid and group only (thread safe
        across robots). Returns the number of readings integrated."""
        parts, g.parts = g.parts, []
        return self._integrate_taken(state, grid, parts)

    def _integrate_taken(self, state: MapState, grid: LocalGrid, parts: list[tuple[Any, ...]]) -> int:
        """These parts of a group into the robot's grid; the number of readings."""
        if not parts:
            return 0
        cat = [np.concatenate([p[k] for p in parts]) if len(parts) > 1 else parts[0][k] for k in range(6)]
        covs = None
        if parts[0][6] is not None:
            covs = np.concatenate([p[6] for p in parts]) if len(parts) > 1 else parts[0][6]
        self._integrate_sonar(state, grid, cat[0], cat[1], np.asarray(cat[2], dtype=bool), cat[3], cat[4], cat[5], covs)
        return len(cat[1])

    def _executor(self) -> ThreadPoolExecutor:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.settings.integrate_threads, thread_name_prefix="mapper-kernel")
        return self._pool

    def _dispatch(self, state: MapState, robot_id: str, groups: dict[str, _Group]) -> None:
        """Start the kernels of a robot's collected parts on a pool thread once it has DISPATCH_PARTS of
        them, so they run while this thread takes the batch's later scans, which would otherwise leave
        the pool idle until the batch's end. One task per robot at a time, so tasks never wait for each
        other. The map is the same bit for bit: the robot's readings reach its grid in the same order,
        and nothing else touches that grid before _drain."""
        g = groups.get(robot_id)
        if g is None or len(g.parts) < DISPATCH_PARTS or self.settings.integrate_threads <= 1:
            return
        if g.inflight and (not g.inflight[-1].done() or g.inflight[-1].exception() is not None):
            return  # its task still runs, or failed: the rest of its readings wait for the batch's end
        parts, g.parts = g.parts, []
        g.inflight.append(self._executor().submit(self._integrate_taken, state, state.locals[robot_id], parts))

    @staticmethod
    def _drain(state: MapState, g: _Group) -> None:
        """Wait for the group's running kernel tasks and count their readings (then raises a task's error:
        all have finished, so none writes the grid afterwards)."""
        futures, g.inflight = g.inflight, []
        wait(futures)
        for future in futures:
            state.readings_integrated += future.result()

    def _integrate_and_fuse(self, state: MapState, pending: list[tuple[LocalGrid, _Group]]) -> None:
        """Integrate the robots' groups and fuse each, in the order of ``pending``.

        With more than one group of readings, the kernels run on MapperSettings.integrate_threads pool
        threads (they release the GIL), in chunks of consecutive robots, while this thread fuses each robot
        as soon as its chunk is done: the fusions of the first robots overlap the kernels of the later ones.
        A robot whose kernels already started during the batch (_dispatch) has the rest of its readings
        integrated after those tasks. Every grid sees its readings in the same order as serially, so the
        map is the same bit for bit. A chunk or task that fails leaves its robots unfused; the others are
        fused, and the first error is raised after all have run."""
        work = [k for k, (_, g) in enumerate(pending) if g.parts]
        threads = min(self.settings.integrate_threads, len(work))
        if threads <= 1:
            failed: Exception | None = None
            for grid, g in pending:
                try:
                    self._flush_group(state, grid, g)  # after the robot's tasks, if it has some
                except Exception as exc:  # raised below, once the others are fused
                    failed = failed or exc
            if failed is not None:
                raise failed
            return
        pool = self._executor()

        def run(share: list[int]) -> int:
            n = 0
            for k in share:
                grid, g = pending[k]
                # After the robot's tasks started during the batch (submitted earlier, so never queued
                # behind this one); a failed one leaves the rest of its readings out, as a failed chunk does.
                if all(f.exception() is None for f in g.inflight):
                    n += self._integrate_parts(state, grid, g)
            return n

        # A few chunks per thread: a task costs tens of us, and the first chunks must be done early for their
        # fusions to overlap the rest.
        n_chunks = min(len(work), _CHUNKS_PER_THREAD * threads)
        size = -(-len(work) // n_chunks)
        chunk_of: dict[int, Future[int]] = {}
        futures = []
        for lo in range(0, len(work), size):
            share = work[lo : lo + size]
            future = pool.submit(run, share)
            futures.append(future)
            chunk_of.update(dict.fromkeys(share, future))
        first_error: BaseException | None = None
        for k, (grid, g) in enumerate(pending):
            chunk = chunk_of.get(k)
            if chunk is not None and chunk.exception() is not None:  # waits for the robot's chunk
                continue
            early, g.inflight = g.inflight, []
            errors = [e for e in (f.exception() for f in early) if e is not None]  # waits for its tasks
            if errors:
                first_error = first_error or errors[0]
                continue
            state.readings_integrated += sum(f.result() for f in early)
            self._flush_group(state, grid, g)
        for future in futures:
            error = future.exception()
            if error is None:
                state.readings_integrated += future.result()
            elif first_error is None:
                first_error = error
        if first_error is not None:
            raise first_error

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
