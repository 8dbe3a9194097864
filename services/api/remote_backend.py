"""MapBackend over zenoh queries to mappers and the ingest: the api as a stateless process.

Every read is a zenoh ``get`` answered by the mapper owning the map (or the ingest, for robots'
counters); nothing is kept here but a subscription to the mappers' change notices, so api replicas
can run side by side and any of them can go away. Errors come back as the same exceptions the
in-process backend raises, so the routes answer the same problems.
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import numpy as np
import zenoh

from schemas.api import Ellipse, Health, MapSummary, RobotState
from schemas.keys import KeySpace
from services.api.accounts import merge_accounts
from services.api.backend import ChangeBatch, LocalGridData, Region, TileData
from services.runtime.errors import UnavailableError
from services.runtime.geometry import ellipse90
from services.runtime.transport import array_of, get_all, get_one, raise_error, unframe

Bbox = tuple[float, float, float, float]


def _bbox_param(bbox: Bbox | None) -> str:
    return "" if bbox is None else "bbox=" + ",".join(repr(float(v)) for v in bbox)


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

    def _map(self, map_id: str, op: str, *params: str) -> tuple[dict[str, Any], bytes]:
        return get_one(self._session, _sel(self._keys.map_query(map_id, op), *params), timeout_s=self._timeout,
                       what=f"the mapper of map {map_id!r}")

    # ------------------------------------------------------------------ maps

    def list_maps(self) -> list[MapSummary]:
        best: dict[str, MapSummary] = {}
        for _, ok, _ in get_all(self._session, self._keys.map_query("*", "summary"), timeout_s=self._timeout):
            if ok is None:
                continue
            summary = MapSummary.model_validate(unframe(ok)[0])
            if summary.map_id not in best or summary.version > best[summary.map_id].version:
                best[summary.map_id] = summary
        return [best[m] for m in sorted(best)]

    def map_summary(self, map_id: str) -> MapSummary:
        return MapSummary.model_validate(self._map(map_id, "summary")[0])

    def _region(self, map_id: str, header: dict[str, Any], body: bytes) -> Region:
        data = array_of(header, body)
        if data is None:
            data = np.zeros((0, 0), np.float32)
        ox, oy = header["origin"]
        return Region(map_id, data, float(ox), float(oy), float(header["resolution_m"]), int(header["version"]))

    def read_region(self, map_id: str, bbox_m: Bbox | None) -> Region:
        return self._region(map_id, *self._map(map_id, "region", _bbox_param(bbox_m)))

    def region_version(self, map_id: str, bbox_m: Bbox | None) -> int:
        return int(self._map(map_id, "region_version", _bbox_param(bbox_m))[0]["version"])

    def read_dynamic(self, map_id: str, bbox_m: Bbox | None) -> Region:
        return self._region(map_id, *self._map(map_id, "dynamic", _bbox_param(bbox_m)))

    def read_tile(self, map_id: str, tx: int, ty: int) -> TileData:
        header, body = self._map(map_id, "tile", f"tx={tx}", f"ty={ty}")
        return TileData(map_id, tx, ty, array_of(header, body), int(header["version"]),
                        float(header["resolution_m"]), int(header["tile_cells"]))

    def changes_since(self, map_id: str, version: int) -> ChangeBatch:
        announced = self.announced_version(map_id)
        if announced is not None and announced <= version:
            return ChangeBatch(map_id, [], True, announced)
        header, _ = self._map(map_id, "changes", f"since={version}")
        records = [(int(v), tuple((int(t[0]), int(t[1])) for t in ts)) for v, ts in header["records"]]
        return ChangeBatch(map_id, records, bool(header["complete"]), int(header["version"]))

    def set_contribution_weight(self, map_id: str, robot_id: str, weight: float) -> int:
        return int(self._map(map_id, "weight", f"robot={robot_id}", f"weight={weight!r}")[0]["version"])

    def contributions(self, map_id: str) -> dict[str, float]:
        return {str(k): float(v) for k, v in self._map(map_id, "contributions")[0]["weights"].items()}

    def read_region_at(self, map_id: str, resolution_m: float, bbox_m: Bbox | None) -> Region:
        return self._region(map_id, *self._map(map_id, "render_at", f"resolution_m={resolution_m!r}",
                                                _bbox_param(bbox_m)))

    def graph(self, map_id: str, smoothing: float) -> dict[str, Any]:
        return self._map(map_id, "graph", f"smoothing={smoothing!r}")[0]

    def graph_route(self, map_id: str, request: dict[str, Any]) -> dict[str, Any]:
        return get_one(self._session, self._keys.map_query(map_id, "graph_route"), json.dumps(request).encode(),
                       timeout_s=self._timeout, what=f"the mapper of map {map_id!r}")[0]

    # ------------------------------------------------------------------ robots

    def local_grid(self, robot_id: str, *, blurred: bool = False) -> LocalGridData:
        selector = _sel(self._keys.robot_query(robot_id, "local-grid"), "blurred=1" if blurred else "")
        header, body = get_one(self._session, selector, timeout_s=self._timeout, what="a mapper tracking the robot")
        data = array_of(header, body)
        assert data is not None
        ox, oy = header["origin"]
        pose = header["anchor_pose"]
        return LocalGridData(robot_id, str(header["map_id"]), data, float(ox), float(oy),
                             float(header["resolution_m"]), (float(pose[0]), float(pose[1]), float(pose[2])),
                             tuple(float(v) for v in header["anchor_covariance"]))

    def _ingest(self, op: str, *params: str) -> dict[str, Any]:
        return get_one(self._session, _sel(self._keys.ingest_query(op), *params), timeout_s=self._timeout,
                       what="the ingest")[0]

    def list_robots(self) -> list[RobotState]:
        return [self._with_pose(RobotState.model_validate(r)) for r in self._ingest("robots")["robots"]]

    def robot_state(self, robot_id: str) -> RobotState:
        return self._with_pose(RobotState.model_validate(self._ingest("robot", f"id={robot_id}")))

    def _with_pose(self, state: RobotState) -> RobotState:
        """The ingest's view of the robot plus the mappers': pose covariance, what became of its readings."""
        replies = [unframe(ok)[0] for _, ok, _ in get_all(self._session, self._keys.robot_query(state.robot_id, "pose"),
                                                          timeout_s=self._timeout) if ok is not None]
        if not replies:  # not tracked by any mapper (yet), or none answered: the ingest's view alone
            return state
        header = replies[0]
        cov = np.reshape(np.array(header["covariance"], dtype=np.float64), (3, 3))
        major, minor, angle = ellipse90(cov[:2, :2])
        update: dict[str, Any] = {
            "pose_covariance": [float(v) for v in cov.ravel()],
            "ellipse_90": Ellipse(confidence=0.9, semi_major_m=major, semi_minor_m=minor, angle_rad=angle),
        }
        # Replicas of a map count the same readings: one account per map (the most advanced), summed over maps.
        accounts: dict[str, dict[str, Any]] = {}
        for reply in replies:
            for map_id, acc in dict(reply.get("accounts") or {}).items():
                old = accounts.get(map_id)
                if old is None or _readings(acc) > _readings(old):
                    accounts[map_id] = acc
        if accounts:
            current = next((r["map_id"] for r in replies if r.get("map_id") in accounts), None)
            update.update(merge_accounts(accounts.values(), accounts.get(current) if current is not None else None))
        return state.model_copy(update=update)

    def lines(self, map_id: str) -> tuple[list[dict[str, Any]], int]:
        header = self._map(map_id, "lines")[0]
        return list(header["segments"]), int(header["version"])

    def mapper_stats(self) -> dict[str, Any]:
        """Every mapper's counters, summed (histogram buckets bucket by bucket)."""
        total: dict[str, Any] = {}
        for _, ok, _ in get_all(self._session, self._keys.mapper_query("*", "health"), timeout_s=self._timeout):
            if ok is None:
                continue
            stats = unframe(ok)[0].get("stats", {})
            for key, value in stats.items():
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
        mappers = []
        for _, ok, err in get_all(self._session, self._keys.mapper_query("*", "health"), timeout_s=self._timeout):
            if ok is not None:
                mappers.append(unframe(ok)[0])
            elif err is not None:
                raise_error(err)
        released = dict(ingest["released"]) if ingest else {}
        expected: dict[str, int] = {}
        for m in mappers:
            for map_id, n in m["expected"].items():
                expected[map_id] = max(expected.get(map_id, 0), int(n))
        lag = sum(max(0, int(n) - expected.get(map_id, 0)) for map_id, n in released.items())
        lag += sum(int(m["lag"]) for m in mappers)
        if ingest is None or not mappers:
            status = "degraded"
        elif ingest["failed"]:
            status = "failed"
        else:
            status = "ok" if lag < 10_000 else "degraded"
        return Health(
            status=status, zenoh=self.zenoh_state,
            journal_jseq=int(ingest["journal_jseq"]) if ingest else 0,
            mapper_jseq=min((int(m["last_jseq"]) for m in mappers), default=0),
            mapper_lag=lag, maps=sum(len(m["maps"]) for m in mappers),
            robots=int(ingest["robots"]) if ingest else 0, uptime_s=time.monotonic() - self._started,
        )
