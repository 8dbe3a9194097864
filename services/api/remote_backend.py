"""MapBackend over zenoh queries to mappers and the ingest: the api as a stateless process.

Every read is a zenoh ``get`` answered by the mapper owning the map (or the ingest, for robots'
counters); nothing is kept here but a subscription to the mappers' change notices, so api replicas
can run side by side and any of them can go away. Errors come back as the same exceptions the
in-process backend raises, so the routes answer the same problems.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import zenoh

from schemas import mapper_queries as mq
from schemas.api import Ellipse, Health, MapSummary, RobotState
from schemas.keys import KeySpace
from schemas.mapper_queries import Rep, Req
from services.api.accounts import merge_accounts
from services.api.backend import ChangeBatch, LocalGridData, Region, TileData
from services.runtime.errors import UnavailableError
from services.runtime.geometry import ellipse90
from services.runtime.queries import ask_all, ask_one
from services.runtime.transport import get_one, unframe

Bbox = tuple[float, float, float, float]


def _readings(account: dict[str, Any]) -> int:
    """Readings an account has decided on (to pick the most advanced of a map's replicas)."""
    return int(account["mapped"]) + sum(int(n) for n in account["not_mapped"].values())


def _sel(key: str, *params: str) -> str:
    joined = ";".join(p for p in params if p)
    return f"{key}?{joined}" if joined else key


class RemoteBackend:
    def __init__(self, session: zenoh.Session, keys: KeySpace, timeout_s: float = 10.0) -> None:
        self._session = session
        self._keys = keys
        self._timeout = timeout_s
        self._started = time.monotonic()
        self._lock = threading.Lock()
        # Newest version announced per map: lets idle change streams skip querying the mapper.
        self._announced: dict[str, int] = {}
        self._sub = session.declare_subscriber(self._keys.map_changes("*"), self._on_change)
        self.zenoh_state = "open"

    def close(self) -> None:
        self._sub.undeclare()  # type: ignore[no-untyped-call]

    def _on_change(self, sample: zenoh.Sample) -> None:
        try:
            header, _ = unframe(sample.payload.to_bytes())
            with self._lock:
                self._announced[str(header["map_id"])] = int(header["version"])
        except (UnavailableError, KeyError, ValueError, TypeError):
            return

    def announced_version(self, map_id: str) -> int | None:
        with self._lock:
            return self._announced.get(map_id)

    def _map(self, map_id: str, query: mq.MapperQuery[Req, Rep], request: Req) -> tuple[Rep, np.ndarray | None]:
        return ask_one(self._session, self._keys.map_query(map_id, query.op), query, request,
                       timeout_s=self._timeout, what=f"the mapper of map {map_id!r}")

    # ------------------------------------------------------------------ maps

    def list_maps(self) -> list[MapSummary]:
        best: dict[str, MapSummary] = {}
        for summary, _ in ask_all(self._session, self._keys.map_query("*", mq.SUMMARY.op), mq.SUMMARY,
                                  mq.SummaryRequest(), timeout_s=self._timeout):
            if summary.map_id not in best or summary.version > best[summary.map_id].version:
                best[summary.map_id] = summary
        return [best[m] for m in sorted(best)]

    def map_summary(self, map_id: str) -> MapSummary:
        return self._map(map_id, mq.SUMMARY, mq.SummaryRequest())[0]

    def _region(self, map_id: str, answer: tuple[mq.GridReply, np.ndarray | None]) -> Region:
        header, data = answer
        if data is None:
            data = np.zeros((0, 0), np.float32)
        ox, oy = header.origin
        return Region(map_id, data, ox, oy, header.resolution_m, header.version)

    def read_region(self, map_id: str, bbox_m: Bbox | None) -> Region:
        return self._region(map_id, self._map(map_id, mq.REGION, mq.RegionRequest(bbox=bbox_m)))

    def region_version(self, map_id: str, bbox_m: Bbox | None) -> int:
        return self._map(map_id, mq.REGION_VERSION, mq.RegionVersionRequest(bbox=bbox_m))[0].version

    def read_dynamic(self, map_id: str, bbox_m: Bbox | None) -> Region:
        return self._region(map_id, self._map(map_id, mq.DYNAMIC, mq.DynamicRequest(bbox=bbox_m)))

    def read_tile(self, map_id: str, tx: int, ty: int) -> TileData:
        header, data = self._map(map_id, mq.TILE, mq.TileRequest(tx=tx, ty=ty))
        return TileData(map_id, tx, ty, data, header.version, header.resolution_m, header.tile_cells)

    def changes_since(self, map_id: str, version: int) -> ChangeBatch:
        announced = self.announced_version(map_id)
        if announced is not None and announced <= version:
            return ChangeBatch(map_id, [], True, announced)
        header, _ = self._map(map_id, mq.CHANGES, mq.ChangesRequest(since=version))
        records = [(v, tuple(ts)) for v, ts in header.records]
        return ChangeBatch(map_id, records, header.complete, header.version)

    def set_contribution_weight(self, map_id: str, robot_id: str, weight: float) -> int:
        return self._map(map_id, mq.WEIGHT, mq.WeightRequest(robot=robot_id, weight=weight))[0].version

    def contributions(self, map_id: str) -> dict[str, float]:
        return dict(self._map(map_id, mq.CONTRIBUTIONS, mq.ContributionsRequest())[0].weights)

    def read_region_at(self, map_id: str, resolution_m: float, bbox_m: Bbox | None) -> Region:
        request = mq.RenderAtRequest(resolution_m=resolution_m, bbox=bbox_m)
        return self._region(map_id, self._map(map_id, mq.RENDER_AT, request))

    def graph(self, map_id: str, smoothing: float) -> dict[str, Any]:
        return self._map(map_id, mq.GRAPH, mq.GraphRequest(smoothing=smoothing))[0].model_dump()

    def graph_route(self, map_id: str, request: dict[str, Any]) -> dict[str, Any]:
        return self._map(map_id, mq.GRAPH_ROUTE, mq.GraphRouteRequest.model_validate(request))[0].model_dump()

    # ------------------------------------------------------------------ robots

    def local_grid(self, robot_id: str, *, blurred: bool = False) -> LocalGridData:
        header, data = ask_one(self._session, self._keys.robot_query(robot_id, mq.LOCAL_GRID.op), mq.LOCAL_GRID,
                               mq.LocalGridRequest(blurred=blurred), timeout_s=self._timeout,
                               what="a mapper tracking the robot")
        if data is None:
            msg = f"the local grid of robot {robot_id!r} came without its array"
            raise UnavailableError(msg)
        ox, oy = header.origin
        return LocalGridData(robot_id, header.map_id, data, ox, oy, header.resolution_m, header.anchor_pose,
                             tuple(header.anchor_covariance))

    def _ingest(self, op: str, *params: str) -> dict[str, Any]:
        return get_one(self._session, _sel(self._keys.ingest_query(op), *params), timeout_s=self._timeout,
                       what="the ingest")[0]

    def list_robots(self) -> list[RobotState]:
        return [self._with_pose(RobotState.model_validate(r)) for r in self._ingest("robots")["robots"]]

    def robot_state(self, robot_id: str) -> RobotState:
        return self._with_pose(RobotState.model_validate(self._ingest("robot", f"id={robot_id}")))

    def _with_pose(self, state: RobotState) -> RobotState:
        """The ingest's view of the robot plus the mappers': pose covariance, what became of its readings."""
        replies = [reply for reply, _ in ask_all(self._session, self._keys.robot_query(state.robot_id, mq.POSE.op),
                                                 mq.POSE, mq.PoseRequest(), timeout_s=self._timeout)]
        if not replies:  # not tracked by any mapper (yet), or none answered: the ingest's view alone
            return state
        cov = np.reshape(np.array(replies[0].covariance, dtype=np.float64), (3, 3))
        major, minor, angle = ellipse90(cov[:2, :2])
        update: dict[str, Any] = {
            "pose_covariance": [float(v) for v in cov.ravel()],
            "ellipse_90": Ellipse(confidence=0.9, semi_major_m=major, semi_minor_m=minor, angle_rad=angle),
        }
        # Replicas of a map count the same readings: one account per map (the most advanced), summed over maps.
        accounts: dict[str, dict[str, Any]] = {}
        for reply in replies:
            for map_id, acc in reply.accounts.items():
                old = accounts.get(map_id)
                if old is None or _readings(acc) > _readings(old):
                    accounts[map_id] = acc
        if accounts:
            current = next((r.map_id for r in replies if r.map_id in accounts), None)
            update.update(merge_accounts(accounts.values(), accounts.get(current) if current is not None else None))
        return state.model_copy(update=update)

    def lines(self, map_id: str) -> tuple[list[dict[str, Any]], int]:
        header, _ = self._map(map_id, mq.LINES, mq.LinesRequest())
        return [s.model_dump() for s in header.segments], header.version

    def _mappers(self, *, errors: bool = False) -> list[mq.HealthReply]:
        return [reply for reply, _ in ask_all(self._session, self._keys.mapper_query("*", mq.HEALTH.op), mq.HEALTH,
                                              mq.HealthRequest(), timeout_s=self._timeout, errors=errors)]

    def mapper_stats(self) -> dict[str, Any]:
        """Every mapper's counters, summed (histogram buckets bucket by bucket)."""
        total: dict[str, Any] = {}
        for mapper in self._mappers():
            for key, value in mapper.stats.items():
                if key == "scan_seconds_buckets":
                    old = total.get(key)
                    total[key] = value if old is None else [
                        [e, a + b] for (e, a), (_, b) in zip(old, value, strict=True)]
                elif isinstance(value, int | float):
                    total[key] = total.get(key, 0) + value
        return total

    # ------------------------------------------------------------------ health

    def health(self) -> Health:
        try:
            ingest = self._ingest("health")
        except UnavailableError:
            ingest = None
        mappers = self._mappers(errors=True)
        released = dict(ingest["released"]) if ingest else {}
        expected: dict[str, int] = {}
        for m in mappers:
            for map_id, n in m.expected.items():
                expected[map_id] = max(expected.get(map_id, 0), n)
        lag = sum(max(0, int(n) - expected.get(map_id, 0)) for map_id, n in released.items())
        lag += sum(m.lag for m in mappers)
        if ingest is None or not mappers:
            status = "degraded"
        elif ingest["failed"]:
            status = "failed"
        else:
            status = "ok" if lag < 10_000 else "degraded"
        return Health(
            status=status, zenoh=self.zenoh_state,
            journal_jseq=int(ingest["journal_jseq"]) if ingest else 0,
            mapper_jseq=min((m.last_jseq for m in mappers), default=0),
            mapper_lag=lag, maps=sum(len(m.maps) for m in mappers),
            robots=int(ingest["robots"]) if ingest else 0, uptime_s=time.monotonic() - self._started,
        )
