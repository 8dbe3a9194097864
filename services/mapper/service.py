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
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from schemas.grid import TILE_CELLS
from services.features.lines import WallSegment
from services.mapper.integration import SCAN_SECONDS_BUCKETS, ScanIntegrator
from services.mapper.map_state import MapState
from services.mapper.maps import Maps
from services.mapper.queries import MapQueries
from services.mapper.settings import MapperSettings
from services.mapper.tiles import TileMap
from services.runtime.datadir import atomic_write
from services.runtime.errors import BadRequestError, NotFoundError
from services.runtime.observation import Observation
from services.runtime.snapshot_store import loads as snapshot_loads

log = logging.getLogger("sonarmap.mapper")

class MapperService:
    """The mapper: a queue and the worker thread that applies it in order (``ScanIntegrator``), the maps
    (``Maps``), their read queries (``MapQueries``), snapshots and the operator's contribution weights."""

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
        self.maps = Maps(self.settings)
        self.integrator = ScanIntegrator(self.settings)
        self.queries = MapQueries(self.maps, self.integrator)
        self._queue: queue.Queue[list[Observation]] = queue.Queue(max(1, self.settings.queue_capacity // 64))
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._submitted = 0
        self._applied = 0
        self._idle = threading.Condition()

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        self._worker = threading.Thread(target=self._run, name="mapper", daemon=True)
        self._worker.start()

    def stop(self) -> None:
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=30.0)
        self.integrator.close()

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
        return self.maps.ids()

    def get_map(self, map_id: str) -> MapState:
        """The map; NotFoundError if it does not exist."""
        return self.maps.get(map_id)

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
            self.integrator.apply_map(self.maps.for_map(map_id), group)
        if observations:
            self.last_jseq = observations[-1].jseq










    # ------------------------------------------------------------------ anchor policy and accounting














    def stats(self) -> dict[str, Any]:
        """Counters for /metrics: per-scan time (histogram), assembly time, tiles changed, skips."""
        maps = list(self.maps.all().values())
        ig = self.integrator
        return {
            "scans_timed": ig.scans_timed,
            "scan_seconds_total": ig.scan_seconds_total,
            "assembly_seconds_total": ig.assembly_seconds_total,
            "scan_seconds_buckets": list(zip(SCAN_SECONDS_BUCKETS, ig.scan_seconds_buckets, strict=True)),
            "tiles_changed_total": sum(m.tiles_changed for m in maps),
            "readings_integrated_total": sum(m.readings_integrated for m in maps),
            "readings_skipped_total": ig.readings_skipped,
            "readings_too_uncertain_total": ig.readings_too_uncertain,
            "held_fusions_total": sum(g.stats.held_fusions for m in maps for g in list(m.locals.values())),
            "lag": self.lag,
            "applied": self.applied,
        }





    # ------------------------------------------------------------------ snapshots (services/embedded/snapshot.py)

    # The integrator's counters a snapshot keeps (the keys predate the split, so old snapshots load).
    _SNAPSHOT_FIELDS = ("readings_skipped", "readings_too_uncertain", "scan_seconds_total",
                        "assembly_seconds_total", "scan_seconds_buckets", "scans_timed")

    def snapshot_bytes(self) -> bytes:
        """Everything later updates depend on, pickled (call when idle: no batch in flight)."""
        maps = self.maps.all()
        held = [m.lock for m in maps.values()]
        for lock in held:
            lock.acquire()
        try:
            ig = self.integrator
            state = {"maps": maps, "tables": ig.tables, "poses": ig.poses(), "last_jseq": self.last_jseq,
                     **{k: getattr(ig, k) for k in self._SNAPSHOT_FIELDS}}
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
        self.maps.replace(state["maps"])
        self.integrator.tables = dict(state["tables"])
        self.integrator.set_poses(state["poses"])
        self.last_jseq = state["last_jseq"]
        for k in self._SNAPSHOT_FIELDS:
            setattr(self.integrator, k, state[k])

    # ------------------------------------------------------------------ local grids, tiles, contributions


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
        maps = self.maps.all()
        stored = {m: {r: w for r, w in sorted(st.weights.items()) if w != 1.0} for m, st in sorted(maps.items())}
        atomic_write(self._weights_path, json.dumps({m: rw for m, rw in stored.items() if rw}, indent=1).encode())

    # ------------------------------------------------------------------ read queries (services/mapper/queries.py)

    def robot_accounts(self, robot_id: str) -> tuple[dict[str, dict[str, Any]], str | None]:
        return self.queries.robot_accounts(robot_id)

    def robot_pose(self, robot_id: str) -> tuple[np.ndarray, np.ndarray] | None:
        return self.integrator.robot_pose(robot_id)

    def read_dynamic(self, map_id: str, bbox_m: tuple[float, float, float, float] | None,
                     max_cells: int) -> tuple[np.ndarray, float, float, int]:
        return self.queries.read_dynamic(map_id, bbox_m, max_cells)

    def local_grid(
        self, robot_id: str, *, blurred: bool = False
    ) -> tuple[str, np.ndarray, float, float, float, np.ndarray, np.ndarray]:
        return self.queries.local_grid(robot_id, blurred=blurred)

    def contributions(self, map_id: str) -> dict[str, float]:
        return self.queries.contributions(map_id)

    def read_tile(self, map_id: str, tx: int, ty: int) -> tuple[np.ndarray | None, int]:
        return self.queries.read_tile(map_id, tx, ty)

    def changes_since(self, map_id: str, version: int) -> tuple[list[tuple[int, tuple[tuple[int, int], ...]]], bool]:
        return self.queries.changes_since(map_id, version)

    def graph(self, map_id: str, smoothing: float = 0.0) -> dict[str, Any]:
        return self.queries.graph(map_id, smoothing)

    def graph_route(self, map_id: str, start: dict[str, Any], goal: dict[str, Any],
                    smoothing: float = 0.0) -> dict[str, Any]:
        return self.queries.graph_route(map_id, start, goal, smoothing)

    def lines(self, map_id: str) -> tuple[list[WallSegment], int]:
        return self.queries.lines(map_id)

    def render_at(self, map_id: str, resolution_m: float) -> TileMap:
        return self.queries.render_at(map_id, resolution_m)


__all__ = ["TILE_CELLS", "MapState", "MapperService", "MapperSettings"]
