"""``sonarmap mapper``: the mapper role as its own process, owning maps by configuration.

It subscribes to the released observations of the maps it owns, applies them in release order
(``rseq``) and fetches any gap from the ingest's journal-backed ``released`` queryable: on start (a
mapper keeps its maps in memory and rebuilds them from the journal), when a batch arrives ahead of
the expected number, and every few seconds as a check, so a notice lost with a zenoh link costs
latency, never data. After each batch it announces the tiles that changed; its queryables answer the
api's reads (summaries, regions, tiles, changes, local grids, poses) and the admin re-weighting,
one handler per operation of schemas/mapper_queries.py's table (``HANDLERS``).

Snapshots (``snapshot_dir``): every ``snapshot_every_s`` once ``snapshot_min_obs`` more observations were
applied, and at shutdown, the worker waits for the mapper to apply all it submitted and writes its maps,
local grids, trackers and features with the next rseq expected per map (services/embedded/snapshot.py's store:
atomic, the newest two kept). A restart loads the newest and fetches only the observations after it,
so it serves the same bytes as before the stop without re-mapping the whole journal.
"""

from __future__ import annotations

import functools
import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from schemas import mapper_queries as mq
from schemas.api import RouteResult, StateGraph
from schemas.keys import KeySpace
from schemas.wire import RobotConfig
from services.mapper.regions import region_at
from services.mapper.service import MapperService, MapperSettings
from services.runtime.datadir import atomic_write
from services.runtime.errors import NotFoundError, UnavailableError
from services.runtime.observation import Observation
from services.runtime.progress import Progress
from services.runtime.queries import Answer, QueryHandler, QueryTable
from services.runtime.snapshot_store import SnapshotInfo, SnapshotStore, restore
from services.runtime.transport import Handler, QueryServer, decode_observations, frame, get_one, raise_error

log = logging.getLogger("sonarmap.mapper")

# Largest region a query may read (as the api's limit).
MAX_REGION_CELLS = 4096 * 4096
SYNC_EVERY_S = 5.0
CATCHUP_PAGE = 4096


class MapperNode:
    def __init__(
        self, session: zenoh.Session, keys: KeySpace, settings: MapperSettings, owned: tuple[str, ...] = ("*",),
        node_id: str = "mapper1", *, weights_path: Path | None = None, snapshot_dir: Path | None = None,
        snapshot_every_s: float = 60.0, snapshot_min_obs: int = 1000, snapshot_on_shutdown: bool = True,
    ) -> None:
        self._session = session
        self._keys = keys
        self.owned = owned
        self.node_id = node_id
        self.mapper = MapperService(settings, on_applied=self._on_applied, weights_path=weights_path)
        self._expected: dict[str, int] = {}  # next rseq to hand to the mapper, per map
        self._inbox: queue.Queue[bytes] = queue.Queue(4096)
        self._configs: dict[bytes, RobotConfig] = {}
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._subs: list[zenoh.Subscriber] = []  # type: ignore[type-arg]
        self._queries: QueryServer | None = None
        self._announced: dict[str, int] = {}
        self._change_pubs: dict[str, zenoh.Publisher] = {}
        self.caught_up = threading.Event()
        self._released_at_sync: dict[str, int] = {}  # the ingest's released counts at the previous sync
        self._store = SnapshotStore(snapshot_dir) if snapshot_dir is not None else None
        self.snapshot_every_s = snapshot_every_s
        self.snapshot_min_obs = snapshot_min_obs
        self.snapshot_on_shutdown = snapshot_on_shutdown
        self._snapshot_at = 0  # observations handed to the mapper when the last snapshot was written
        self.restored_from = 0  # observations the loaded snapshot held (0: started empty)
        self.snapshots: list[SnapshotInfo] = []
        self._positions: list[dict[str, int]] | None = []  # see _read_positions

    def owns(self, map_id: str) -> bool:
        return "*" in self.owned or map_id in self.owned

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        self._positions = self._read_positions()
        self._restore()
        self.mapper.start()
        keys = [self._keys.observations("*")] if "*" in self.owned else [self._keys.observations(m) for m in self.owned]
        for key in keys:
            self._subs.append(self._session.declare_subscriber(key, self._on_observations))
        map_keys = [self._keys.map_query("*", "*")] if "*" in self.owned else [
            self._keys.map_query(m, "*") for m in self.owned]
        tables = self.query_tables()
        routes: dict[str, Handler] = dict.fromkeys(map_keys, tables["map"].route())
        routes[self._keys.robot_query("*", "*")] = tables["robot"].route()
        routes[self._keys.mapper_query(self.node_id, "*")] = tables["mapper"].route()
        self._queries = QueryServer(self._session, routes)
        self._worker = threading.Thread(target=self._run, name="mapper-node", daemon=True)
        self._worker.start()

    def stop(self) -> None:
        self._stop.set()
        for sub in self._subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
        if self._worker is not None:
            self._worker.join(timeout=30.0)
        if self._queries is not None:
            self._queries.close()
        self.mapper.wait_idle(timeout_s=30.0)
        if self.snapshot_on_shutdown:
            try:
                self.maybe_snapshot(force=True)
            except Exception:
                log.exception("snapshot at shutdown failed (the next start catches up from the journal)")
        self.mapper.stop()

    # ------------------------------------------------------------------ snapshots

    def _handed(self) -> int:
        return sum(self._expected.values())

    def _read_positions(self) -> list[dict[str, int]] | None:
        """The release positions of the kept snapshots, from their sidecars (at start and after each
        snapshot, not per query); None if one of them is unreadable (vouch for nothing)."""
        if self._store is None:
            return []
        positions = []
        for _, path in self._store.list():
            try:
                expected = json.loads(path.with_suffix(".json").read_text())["expected"]
                positions.append({str(k): int(v) for k, v in expected.items()})
            except (OSError, ValueError, KeyError, TypeError, AttributeError):
                return None
        return positions

    def snapshot_floor(self) -> dict[str, int]:
        """Per map this mapper holds or owns, the release position every kept snapshot has reached: a
        restart (from the newest snapshot, or the older one if the newest is unreadable) never needs an
        observation before it. 0 for a map without snapshots (all of its history may be needed)."""
        maps = set(self._expected) | set(self.mapper.map_ids()) | {m for m in self.owned if m != "*"}
        positions = self._positions
        if not positions:
            return dict.fromkeys(maps, 0)
        return {m: min(p.get(m, 0) for p in positions) for m in maps}

    def _restore(self) -> None:
        if self._store is None:
            return
        found = self._store.latest()
        if found is None:
            return
        handed, data = found
        if data.get("node_id") != self.node_id:
            log.warning("snapshot %d is of mapper %s, not %s: ignored", handed, data.get("node_id"), self.node_id)
            return
        t0 = time.monotonic()
        restore(found, {"mapper": self.mapper.restore_bytes})
        self._expected = {str(k): int(v) for k, v in dict(data["expected"]).items()}
        self._snapshot_at = self.restored_from = handed
        log.info("mapper %s: snapshot of %d observations loaded in %.2f s (maps %s)", self.node_id, handed,
                 time.monotonic() - t0, self._expected)  # fmt: skip

    def maybe_snapshot(self, *, force: bool = False) -> SnapshotInfo | None:
        """Snapshot if due (or ``force``) and anything changed; call from the thread that submits (the
        worker, or after it stopped), so that nothing is submitted while the mapper drains."""
        if self._store is None:
            return None
        handed = self._handed()
        if handed == self._snapshot_at or (not force and handed - self._snapshot_at < self.snapshot_min_obs):
            return None
        t0 = time.monotonic()
        if not self.mapper.wait_idle(timeout_s=3600.0):
            msg = "the mapper did not drain for the snapshot"
            raise UnavailableError(msg)
        payload = {"node_id": self.node_id, "owned": list(self.owned), "expected": dict(self._expected),
                   "mapper": self.mapper.snapshot_bytes(), "created_unix_s": time.time()}  # fmt: skip
        path = self._store.write(handed, payload)
        # The release positions it holds, readable without loading it (the ingest compacts behind them).
        atomic_write(path.with_suffix(".json"), json.dumps({"expected": dict(self._expected)}).encode())
        kept = {p.with_suffix(".json") for _, p in self._store.list()}
        for side in self._store.directory.glob("snapshot-*.json"):
            if side not in kept:
                side.unlink(missing_ok=True)
        self._positions = self._read_positions()
        info = SnapshotInfo(handed, path, path.stat().st_size, time.monotonic() - t0)
        self._snapshot_at = handed
        self.snapshots.append(info)
        log.info("mapper %s: snapshot of %d observations, %.1f MB in %.2f s", self.node_id, handed,
                 info.bytes / 1e6, info.seconds)  # fmt: skip
        return info

    # ------------------------------------------------------------------ observations in

    def _on_observations(self, sample: zenoh.Sample) -> None:
        # zenoh's thread: hand on only. A full inbox blocks zenoh (BLOCK publisher): backpressure.
        self._inbox.put(sample.payload.to_bytes())

    def _run(self) -> None:
        next_sync = 0.0
        next_snapshot = time.monotonic() + self.snapshot_every_s
        while not self._stop.is_set():
            if self.snapshot_every_s > 0 and time.monotonic() >= next_snapshot:
                try:
                    self.maybe_snapshot()
                except Exception:
                    log.exception("snapshot failed (the journal keeps everything; retrying later)")
                next_snapshot = time.monotonic() + self.snapshot_every_s
            if time.monotonic() >= next_sync:
                try:
                    self._sync()
                    self.caught_up.set()
                except UnavailableError as exc:
                    log.warning("cannot reach the ingest to catch up (%s); retrying", exc)
                except NotFoundError as exc:
                    log.error("cannot catch up: %s", exc)
                next_sync = time.monotonic() + SYNC_EVERY_S
            try:
                payload = self._inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                batch = decode_observations(payload, self._configs)
            except Exception:
                log.exception("undecodable observation batch dropped (the periodic sync refetches it)")
                continue
            if not self.owns(batch.map_id):
                continue
            try:
                self._take(batch.map_id, batch.first_rseq, batch.observations)
            except UnavailableError as exc:
                log.warning("gap in map %s not filled yet (%s)", batch.map_id, exc)
            except NotFoundError as exc:
                log.error("gap in map %s cannot be filled: %s", batch.map_id, exc)

    def _take(self, map_id: str, first: int, observations: list[Observation]) -> None:
        expected = self._expected.get(map_id, 0)
        if first > expected:
            self._catch_up(map_id, first)
            expected = self._expected.get(map_id, 0)
            if first > expected:
                return  # still missing: the next sync fetches it (nothing applied out of order)
        fresh = observations[expected - first :]
        if fresh:
            self.mapper.submit(fresh)
            self._expected[map_id] = first + len(observations)

    def _sync(self) -> None:
        """Fetch from the journal what the live stream did not bring: at the first sync everything released
        so far (start-up); afterwards only what was released by the previous sync, SYNC_EVERY_S ago. Batches
        released since are still on their way: fetching them too made every sync under load redo seconds of
        work that was already in the inbox, which delayed the inbox and grew the backlog further."""
        if self.caught_up.is_set() and not self._inbox.empty():
            return  # batches are flowing: a gap shows in the next batch's first rseq, and _take fills it at once
        header, _ = get_one(self._session, self._keys.ingest_query("health"), what="the ingest")
        released = {str(m): int(c) for m, c in dict(header.get("released", {})).items() if self.owns(str(m))}
        due = released if not self.caught_up.is_set() else self._released_at_sync
        for map_id, count in due.items():
            if count > self._expected.get(map_id, 0):
                self._catch_up(map_id, count)
        self._released_at_sync = released

    def _catch_up(self, map_id: str, until: int) -> None:
        """Fetch and apply released observations expected .. until - 1 from the ingest, in pages."""
        t0 = time.monotonic()
        start = self._expected.get(map_id, 0)
        bar = Progress(f"map {map_id}: catching up from the journal") if until - start >= 5000 else None
        while self._expected.get(map_id, 0) < until and not self._stop.is_set():
            expected = self._expected.get(map_id, 0)
            selector = f"{self._keys.released(map_id)}?from={expected};limit={min(CATCHUP_PAGE, until - expected)}"
            replies = self._session.get(selector, timeout=30.0)
            payload = error = None
            for r in replies:
                if r.ok is not None:
                    payload = r.ok.payload.to_bytes()
                elif r.err is not None:
                    error = r.err.payload.to_bytes()
            if payload is None:
                if error is not None:
                    raise_error(error)  # e.g. those observations were compacted away (NotFoundError)
                msg = "no reply from the ingest's released queryable"
                raise UnavailableError(msg)
            batch = decode_observations(payload, self._configs)
            if not batch.observations:
                break
            fresh = batch.observations[expected - batch.first_rseq :]
            self.mapper.submit(fresh)
            self._expected[map_id] = batch.first_rseq + len(batch.observations)
            if bar is not None:
                bar.update(self._expected[map_id] - start, until - start)
        if bar is not None:
            bar.close()
        done = self._expected.get(map_id, 0) - start
        if done > 1000:
            log.info("map %s: caught up %d observations from the journal in %.1f s", map_id, done,
                     time.monotonic() - t0, extra={"map_id": map_id})

    # ------------------------------------------------------------------ changes out

    def _on_applied(self, batch: list[Observation]) -> None:
        for map_id in sorted({o.map_id for o in batch}):
            state = self.mapper.get_map(map_id)
            version = state.summary().version
            previous = self._announced.get(map_id, 0)
            if previous == version:
                continue
            self._announced[map_id] = version
            records, _ = self.mapper.changes_since(map_id, previous)
            tiles = sorted({t for _, ts in records for t in ts})
            pub = self._change_pubs.get(map_id)
            if pub is None:
                pub = self._change_pubs[map_id] = self._session.declare_publisher(self._keys.map_changes(map_id))
            pub.put(frame({"map_id": map_id, "version": version, "tiles": tiles}))

    # ------------------------------------------------------------------ queryables
    # One handler per entry of schemas/mapper_queries.py's MAPPER_QUERIES (the table HANDLERS below);
    # services/runtime/queries.py parses each request through its model and frames the reply.

    def _held(self) -> list[str]:
        return [m for m in self.mapper.map_ids() if self.owns(m)]

    def _q_summary(self, map_id: str, _: mq.SummaryRequest) -> Answer:
        return self.mapper.get_map(map_id).summary(), None  # NotFoundError -> 404 reply

    def _q_region_version(self, map_id: str, request: mq.RegionVersionRequest) -> Answer:
        return mq.RegionVersionReply(version=self.mapper.get_map(map_id).region_version(request.bbox)), None

    def _q_region(self, map_id: str, request: mq.RegionRequest) -> Answer:
        state = self.mapper.get_map(map_id)
        data, ox, oy, version = state.read_region(request.bbox, MAX_REGION_CELLS)
        return mq.RegionReply(origin=(ox, oy), resolution_m=state.tiles.resolution_m, version=version), data

    def _q_dynamic(self, map_id: str, request: mq.DynamicRequest) -> Answer:
        state = self.mapper.get_map(map_id)
        data, ox, oy, version = self.mapper.read_dynamic(map_id, request.bbox, MAX_REGION_CELLS)
        return mq.DynamicReply(origin=(ox, oy), resolution_m=state.local_res_m, version=version), data

    def _q_tile(self, map_id: str, request: mq.TileRequest) -> Answer:
        state = self.mapper.get_map(map_id)
        tile, version = self.mapper.read_tile(map_id, request.tx, request.ty)
        return mq.TileReply(version=version, resolution_m=state.tiles.resolution_m,
                            tile_cells=state.tiles.tile_cells), tile

    def _q_changes(self, map_id: str, request: mq.ChangesRequest) -> Answer:
        state = self.mapper.get_map(map_id)
        records, complete = self.mapper.changes_since(map_id, request.since)
        return mq.ChangesReply(records=[(v, list(ts)) for v, ts in records], complete=complete,
                               version=state.summary().version), None

    def _q_contributions(self, map_id: str, _: mq.ContributionsRequest) -> Answer:
        self.mapper.get_map(map_id)
        return mq.ContributionsReply(weights=self.mapper.contributions(map_id)), None

    def _q_weight(self, map_id: str, request: mq.WeightRequest) -> Answer:
        self.mapper.get_map(map_id)
        return mq.WeightReply(version=self.mapper.set_contribution_weight(map_id, request.robot, request.weight)), None

    def _q_lines(self, map_id: str, _: mq.LinesRequest) -> Answer:
        self.mapper.get_map(map_id)
        segments, version = self.mapper.lines(map_id)
        return mq.LinesReply.model_validate({"segments": [s.to_dict() for s in segments], "version": version}), None

    def _q_graph(self, map_id: str, request: mq.GraphRequest) -> Answer:
        self.mapper.get_map(map_id)
        return StateGraph.model_validate(self.mapper.graph(map_id, request.smoothing)), None

    def _q_graph_route(self, map_id: str, request: mq.GraphRouteRequest) -> Answer:
        self.mapper.get_map(map_id)
        route = self.mapper.graph_route(map_id, request.start.model_dump(exclude_none=True),
                                        request.goal.model_dump(exclude_none=True), request.smoothing)
        return RouteResult.model_validate(route), None

    def _q_render_at(self, map_id: str, request: mq.RenderAtRequest) -> Answer:
        self.mapper.get_map(map_id)
        region = region_at(self.mapper, map_id, request.resolution_m, request.bbox)
        return mq.RenderAtReply(origin=(region.origin_x_m, region.origin_y_m), resolution_m=request.resolution_m,
                                version=region.version), region.log_odds

    def _q_pose(self, robot_id: str, _: mq.PoseRequest) -> Answer:
        tracked = self.mapper.robot_pose(robot_id)
        if tracked is None:
            msg = f"robot {robot_id!r} is not tracked here"
            raise NotFoundError(msg)
        pose, cov = tracked
        # What became of its readings on the maps held here (the api sums over maps, not replicas).
        accounts, current = self.mapper.robot_accounts(robot_id)
        return mq.PoseReply(pose=(float(pose[0]), float(pose[1]), float(pose[2])),
                            covariance=[float(v) for v in np.ravel(cov)], accounts=accounts, map_id=current), None

    def _q_local_grid(self, robot_id: str, request: mq.LocalGridRequest) -> Answer:
        map_id, data, ox, oy, res, pose, cov = self.mapper.local_grid(robot_id, blurred=request.blurred)
        return mq.LocalGridReply(map_id=map_id, origin=(ox, oy), resolution_m=res,
                                 anchor_pose=(float(pose[0]), float(pose[1]), float(pose[2])),
                                 anchor_covariance=[float(v) for v in np.ravel(cov)]), data

    def _q_health(self, _node_id: str, _: mq.HealthRequest) -> Answer:
        # Histogram edges: infinity as 1e308, so that the header stays plain JSON.
        stats = {k: (v if k != "scan_seconds_buckets" else [[1e308 if e == float("inf") else e, n] for e, n in v])
                 for k, v in self.mapper.stats().items()}
        return mq.HealthReply(
            node_id=self.node_id, owned=list(self.owned), maps=self.mapper.map_ids(), expected=dict(self._expected),
            lag=self.mapper.lag, last_jseq=self.mapper.last_jseq, applied=self.mapper.applied,
            caught_up=self.caught_up.is_set(), snapshot_floor=self.snapshot_floor(), stats=stats,
        ), None

    def query_tables(self) -> dict[mq.Scope, QueryTable]:
        """This node's handlers of HANDLERS, bound, as one QueryTable per scope."""
        bound: dict[mq.Scope, dict[str, QueryHandler]] = {"map": {}, "robot": {}, "mapper": {}}
        for op, handler in HANDLERS.items():
            bound[mq.MAPPER_QUERIES[op].scope][op] = functools.partial(handler, self)
        return {
            "map": QueryTable("map", bound["map"], self._keys.map_query, held=self._held),
            "robot": QueryTable("robot", bound["robot"], self._keys.robot_query),
            "mapper": QueryTable("mapper", bound["mapper"], self._keys.mapper_query, held=lambda: [self.node_id]),
        }


# op -> the MapperNode method answering it: every entry of MAPPER_QUERIES has one (tests/unit/test_mapper_queries.py).
HANDLERS: dict[str, Callable[[MapperNode, str, Any], Answer]] = {
    mq.SUMMARY.op: MapperNode._q_summary,
    mq.REGION_VERSION.op: MapperNode._q_region_version,
    mq.REGION.op: MapperNode._q_region,
    mq.DYNAMIC.op: MapperNode._q_dynamic,
    mq.TILE.op: MapperNode._q_tile,
    mq.CHANGES.op: MapperNode._q_changes,
    mq.CONTRIBUTIONS.op: MapperNode._q_contributions,
    mq.WEIGHT.op: MapperNode._q_weight,
    mq.LINES.op: MapperNode._q_lines,
    mq.GRAPH.op: MapperNode._q_graph,
    mq.GRAPH_ROUTE.op: MapperNode._q_graph_route,
    mq.RENDER_AT.op: MapperNode._q_render_at,
    mq.POSE.op: MapperNode._q_pose,
    mq.LOCAL_GRID.op: MapperNode._q_local_grid,
    mq.HEALTH.op: MapperNode._q_health,
}
