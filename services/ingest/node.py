"""``sonarmap ingest``: the ingest role as its own process, talking to mappers and apis over zenoh.

It runs the same IngestService as the embedded server, with a sink that numbers each map's released
observations (``rseq``, the release order, rebuilt identically by the journal replay at start) and
publishes them per map, so mappers subscribe only to the maps they own. A mapper that starts late,
restarts or sees a gap asks the ``released`` queryable for what it missed; the answer is read back
from the journal, so nothing acked is ever only in memory.
"""

from __future__ import annotations

import json
import logging
import threading
from array import array
from dataclasses import dataclass, field

import zenoh

from schemas.keys import KeySpace
from schemas.wire import RobotConfig
from services.errors import NotFoundError
from services.ingest.journal import Journal
from services.ingest.service import IngestService
from services.observation import Observation
from services.transport import QueryServer, encode_observations, frame, int_param, observation_blobs, param

log = logging.getLogger("sonarmap.ingest")

# Largest catch-up page a mapper may ask for.
MAX_PAGE = 4096


@dataclass
class _MapLog:
    jseqs: array = field(default_factory=lambda: array("q"))  # type: ignore[type-arg]
    configs: array = field(default_factory=lambda: array("i"))  # type: ignore[type-arg]


class ReleaseLog:
    """Per map, the journal position and config of every released observation, in release order."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._maps: dict[str, _MapLog] = {}
        self._config_blobs: list[bytes] = []
        self._config_index: dict[bytes, int] = {}

    def append(self, map_id: str, items: list[tuple[Observation, bytes, bytes]]) -> int:
        """Record observations of one map; returns the rseq of the first."""
        with self._lock:
            mlog = self._maps.setdefault(map_id, _MapLog())
            first = len(mlog.jseqs)
            for obs, config_json, _ in items:
                c = self._config_index.get(config_json)
                if c is None:
                    c = self._config_index[config_json] = len(self._config_blobs)
                    self._config_blobs.append(config_json)
                mlog.jseqs.append(obs.jseq)
                mlog.configs.append(c)
            return first

    def counts(self) -> dict[str, int]:
        with self._lock:
            return {m: len(v.jseqs) for m, v in sorted(self._maps.items())}

    def page(self, map_id: str, first: int, limit: int) -> list[tuple[int, bytes]]:
        """(jseq, config JSON) of observations first .. first + limit - 1."""
        with self._lock:
            mlog = self._maps.get(map_id)
            if mlog is None:
                return []
            end = min(len(mlog.jseqs), first + limit)
            return [(mlog.jseqs[k], self._config_blobs[mlog.configs[k]]) for k in range(first, end)]


class IngestNode:
    """IngestService + release log + per-map publishers + queryables (released, robots, health)."""

    def __init__(self, session: zenoh.Session, keys: KeySpace, journal: Journal) -> None:
        self._session = session
        self._keys = keys
        self._journal = journal
        self.releases = ReleaseLog()
        self._config_cache: dict[int, tuple[RobotConfig, bytes]] = {}
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._live = False
        self.service = IngestService(session, keys, journal, self._sink)
        self._queries: QueryServer | None = None

    def _sink(self, released: list[Observation]) -> None:
        by_map: dict[str, list[tuple[Observation, bytes, bytes]]] = {}
        for obs in released:
            by_map.setdefault(obs.map_id, []).append(observation_blobs(obs, self._config_cache))
        for map_id, items in by_map.items():
            first = self.releases.append(map_id, items)
            if self._live:
                self._publisher(map_id).put(encode_observations(map_id, first, items))

    def _publisher(self, map_id: str) -> zenoh.Publisher:
        pub = self._publishers.get(map_id)
        if pub is None:
            # BLOCK: internal traffic must never be dropped (ZENOH.md); a slow mapper slows the acks.
            pub = self._publishers[map_id] = self._session.declare_publisher(
                self._keys.observations(map_id), congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
        return pub

    def start(self) -> int:
        replayed = self.service.replay()
        self._live = True
        self._queries = QueryServer(self._session, {
            f"{self._keys.root}/ingest/released/*": self._q_released,
            self._keys.ingest_query("*"): self._q_ingest,
        })
        self.service.start()
        return replayed

    def stop(self) -> None:
        self.service.stop()
        if self._queries is not None:
            self._queries.close()
        for pub in self._publishers.values():
            pub.undeclare()  # type: ignore[no-untyped-call]

    # ------------------------------------------------------------------ queryables

    def _q_released(self, query: zenoh.Query) -> list[tuple[str, bytes]]:
        key = str(query.key_expr)
        map_id = key.rsplit("/", 1)[-1]
        first = max(0, int_param(query, "from", 0))
        limit = min(MAX_PAGE, max(1, int_param(query, "limit", MAX_PAGE)))
        page = self.releases.page(map_id, first, limit)
        payloads = self._journal.payloads([j for j, _ in page])
        items = []
        for jseq, config_json in page:
            raw_scan = payloads[jseq]
            # The scan as journaled; robot id from the scan itself (decoded again by the mapper).
            robot_id = json.loads(raw_scan)["robot_id"]
            items.append((_Stub(jseq, robot_id), config_json, raw_scan))
        return [(key, encode_observations(map_id, first, items))]  # type: ignore[arg-type]

    def _q_ingest(self, query: zenoh.Query) -> list[tuple[str, bytes]]:
        key = str(query.key_expr)
        op = key.rsplit("/", 1)[-1]
        svc = self.service
        if op == "health":
            body = {"journal_jseq": svc.journal_jseq, "failed": svc.failed, "robots": len(svc.robot_ids()),
                    "released": self.releases.counts(), "totals": svc.totals()}
            return [(key, frame(body))]
        if op == "robots":
            states = [s for r in svc.robot_ids() if (s := svc.robot_state(r)) is not None]
            return [(key, frame({"robots": [s.model_dump(mode="json") for s in states]}))]
        if op == "robot":
            robot_id = param(query, "id") or ""
            state = svc.robot_state(robot_id)
            if state is None:
                msg = f"robot {robot_id!r} has never been seen"
                raise NotFoundError(msg)
            return [(key, frame(state.model_dump(mode="json")))]
        msg = f"unknown ingest query {op!r}"
        raise NotFoundError(msg)


@dataclass(frozen=True)
class _Stub:
    """What encode_observations reads of an observation: its journal position and robot."""

    jseq: int
    robot_id: str
