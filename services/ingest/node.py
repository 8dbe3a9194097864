"""``sonarmap ingest``: the ingest role as its own process, talking to mappers and apis over zenoh.

It runs the same IngestService as the embedded server, with a sink that numbers each map's released
observations (``rseq``, the release order, rebuilt identically by the journal replay at start) and
publishes them per map, so mappers subscribe only to the maps they own. A mapper that starts late,
restarts or sees a gap asks the ``released`` queryable for what it missed; the answer is read back
from the journal, so nothing acked is ever only in memory.

Snapshots (``snapshot_dir``): every ``snapshot_every_s`` once the journal grew by ``snapshot_min_rows``,
and at a clean stop, the validation state and the release log are written with the journal position they
include, at a quiescent point (no batch half done: the service's batch lock). A restart loads the newest
and replays only the journal rows after it; the release numbering goes on where it was.

Compaction (``compact``, after each periodic snapshot): mappers catch up from the journal, so a row may go
only once no mapper can need it. Each mapper reports, per map it holds or owns, the release position all
its kept snapshots have reached (``snapshot_floor`` in its health). The ingest remembers the last report
of every mapper it has heard from (kept in its own snapshot, so a mapper that is down still counts at its
last floor; ``forget_mappers`` drops decommissioned ones) and drops the rows before the lowest floor of
every map, and never past its own older kept snapshot. A map that no known mapper owns keeps its whole
history (a future owner will need it), and so does the journal.
"""

from __future__ import annotations

import bisect
import json
import logging
import pickle
import threading
import time
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from schemas.keys import KeySpace
from schemas.wire import RobotConfig
from services.ingest.journal import Journal
from services.ingest.service import IngestService
from services.runtime.errors import NotFoundError
from services.runtime.observation import Observation
from services.runtime.snapshot_store import SnapshotInfo, SnapshotStore, choose, restore
from services.runtime.snapshot_store import loads as snapshot_loads
from services.runtime.transport import (
    QueryServer,
    encode_observations,
    frame,
    get_all,
    int_param,
    observation_blobs,
    param,
    unframe,
)

log = logging.getLogger("sonarmap.ingest")

# Largest catch-up page a mapper may ask for.
MAX_PAGE = 4096


@dataclass
class _MapLog:
    jseqs: array = field(default_factory=lambda: array("q"))  # type: ignore[type-arg]
    configs: array = field(default_factory=lambda: array("i"))  # type: ignore[type-arg]
    base: int = 0  # rseq of jseqs[0]: the entries before it were trimmed with the journal rows they named


class ReleaseLog:
    """Per map, the journal position and config of every released observation, in release order; the
    entries behind a journal compaction are trimmed (``trim``), their numbers stay taken."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._maps: dict[str, _MapLog] = {}
        self._config_blobs: list[bytes] = []
        self._config_index: dict[bytes, int] = {}

    def append(self, map_id: str, items: list[tuple[Observation, bytes, bytes]]) -> int:
        """Record observations of one map; returns the rseq of the first."""
        with self._lock:
            mlog = self._maps.setdefault(map_id, _MapLog())
            first = mlog.base + len(mlog.jseqs)
            for obs, config_json, _ in items:
                c = self._config_index.get(config_json)
                if c is None:
                    c = self._config_index[config_json] = len(self._config_blobs)
                    self._config_blobs.append(config_json)
                mlog.jseqs.append(obs.jseq)
                mlog.configs.append(c)
            return first

    def __getstate__(self) -> dict[str, object]:
        with self._lock:
            return {"maps": self._maps, "config_blobs": self._config_blobs}

    def __setstate__(self, state: dict[str, object]) -> None:
        self._lock = threading.Lock()
        self._maps = state["maps"]  # type: ignore[assignment]
        self._config_blobs = state["config_blobs"]  # type: ignore[assignment]
        self._config_index = {blob: k for k, blob in enumerate(self._config_blobs)}

    def counts(self) -> dict[str, int]:
        with self._lock:
            return {m: v.base + len(v.jseqs) for m, v in sorted(self._maps.items())}

    def retained(self) -> int:
        """Entries held (not trimmed), over all maps."""
        with self._lock:
            return sum(len(v.jseqs) for v in self._maps.values())

    def jseq_at(self, map_id: str, rseq: int) -> int | None:
        """Journal position of the map's observation number ``rseq``; None if it was trimmed."""
        with self._lock:
            mlog = self._maps[map_id]
            return None if rseq < mlog.base else int(mlog.jseqs[rseq - mlog.base])

    def trim(self, upto_jseq: int) -> int:
        """Drop the entries naming journal rows at or below ``upto_jseq`` (compacted); returns how many."""
        dropped = 0
        with self._lock:
            for mlog in self._maps.values():
                k = bisect.bisect_right(mlog.jseqs, upto_jseq)  # a map's jseqs increase with its rseq
                if k:
                    del mlog.jseqs[:k]
                    del mlog.configs[:k]
                    mlog.base += k
                    dropped += k
        return dropped

    def page(self, map_id: str, first: int, limit: int) -> list[tuple[int, bytes]] | None:
        """(jseq, config JSON) of observations first .. first + limit - 1; None if ``first`` was trimmed."""
        with self._lock:
            mlog = self._maps.get(map_id)
            if mlog is None:
                return []
            if first < mlog.base:
                return None
            end = min(mlog.base + len(mlog.jseqs), first + limit)
            return [(mlog.jseqs[k - mlog.base], self._config_blobs[mlog.configs[k - mlog.base]])
                    for k in range(first, end)]  # fmt: skip


class IngestNode:
    """IngestService + release log + per-map publishers + queryables (released, robots, health)."""

    def __init__(
        self, session: zenoh.Session, keys: KeySpace, journal: Journal, *, snapshot_dir: Path | None = None,
        snapshot_every_s: float = 60.0, snapshot_min_rows: int = 1000, snapshot_on_shutdown: bool = True,
        compact: bool = True, forget_mappers: tuple[str, ...] = (),
    ) -> None:
        self._session = session
        self._keys = keys
        self._journal = journal
        self.releases = ReleaseLog()
        self._config_cache: dict[int, tuple[RobotConfig, bytes]] = {}
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._live = False
        self.service = IngestService(session, keys, journal, self._sink)
        self._queries: QueryServer | None = None
        self._store = SnapshotStore(snapshot_dir) if snapshot_dir is not None else None
        self.snapshot_every_s = snapshot_every_s
        self.snapshot_min_rows = snapshot_min_rows
        self.snapshot_on_shutdown = snapshot_on_shutdown
        self.restored_jseq = 0  # journal position of the snapshot loaded at start (0: none)
        self._snapshot_jseq = 0
        self._stop = threading.Event()
        self._snapshotter: threading.Thread | None = None
        self.snapshots: list[SnapshotInfo] = []
        self.compact_enabled = compact and snapshot_dir is not None
        self._forget = set(forget_mappers)
        # node id -> {"owned": [...], "floor": {map: rseq}}: the last report of every mapper heard from.
        self._mapper_floors: dict[str, dict[str, Any]] = {}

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
            # BLOCK: internal traffic must never be dropped (docs/zenoh.md); a slow mapper slows the acks.
            pub = self._publishers[map_id] = self._session.declare_publisher(
                self._keys.observations(map_id), congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
        return pub

    def start(self) -> int:
        """Load the newest snapshot, replay the journal after it, then serve; returns the rows replayed."""
        self._restore()
        replayed = self.service.replay(after_jseq=self.restored_jseq)
        self._snapshot_jseq = self.restored_jseq
        self._live = True
        self._queries = QueryServer(self._session, {
            f"{self._keys.root}/ingest/released/*": self._q_released,
            self._keys.ingest_query("*"): self._q_ingest,
        })
        self.service.start()
        if self._store is not None and self.snapshot_every_s > 0:
            self._snapshotter = threading.Thread(target=self._snapshot_loop, name="ingest-snapshots", daemon=True)
            self._snapshotter.start()
        return replayed

    def stop(self) -> None:
        self._stop.set()
        if self._snapshotter is not None:
            self._snapshotter.join(timeout=120.0)
        self.service.stop()
        if self._queries is not None:
            self._queries.close()
        if self.snapshot_on_shutdown and not self.service.failed:
            try:
                self.maybe_snapshot(force=True)
            except Exception:
                log.exception("snapshot at shutdown failed (the next start replays the journal)")
        for pub in self._publishers.values():
            pub.undeclare()  # type: ignore[no-untyped-call]

    # ------------------------------------------------------------------ snapshots

    def _restore(self) -> None:
        if self._store is None:
            return
        found = choose(self._store, self._journal)  # StartupError when they do not fit
        self.restored_jseq = restore(found, {"ingest": self.service.restore_bytes, "releases": self._restore_releases})
        if found is not None:
            data = found[1]
            self._mapper_floors = {k: v for k, v in dict(data.get("mappers", {})).items() if k not in self._forget}

    def _restore_releases(self, data: bytes) -> None:
        self.releases = snapshot_loads(data)  # our own snapshot file, never network input

    def maybe_snapshot(self, *, force: bool = False) -> SnapshotInfo | None:
        """Snapshot if the journal moved (by ``snapshot_min_rows`` unless ``force``)."""
        if self._store is None:
            return None
        last = self._journal.last_jseq
        if last == self._snapshot_jseq or (not force and last - self._snapshot_jseq < self.snapshot_min_rows):
            return None
        t0 = time.monotonic()
        with self.service.batch_lock:  # no batch half journaled, acked or released
            jseq = self._journal.last_jseq
            payload = {"ingest": self.service.snapshot_bytes(), "releases": pickle.dumps(self.releases, protocol=5),
                       "mappers": dict(self._mapper_floors), "created_unix_s": time.time(),
                       "journal_id": self._journal.journal_id}  # fmt: skip
        path = self._store.write(jseq, payload)
        info = SnapshotInfo(jseq, path, path.stat().st_size, time.monotonic() - t0)
        self._snapshot_jseq = jseq
        self.snapshots.append(info)
        log.info("ingest snapshot at journal position %d: %.1f MB in %.2f s", jseq, info.bytes / 1e6, info.seconds)
        return info

    def _snapshot_loop(self) -> None:
        while not self._stop.wait(self.snapshot_every_s):
            try:
                if self.maybe_snapshot() is not None and self.compact_enabled:
                    self.compact()
            except Exception:
                log.exception("ingest snapshot or compaction failed (the journal keeps everything; retrying later)")

    def _refresh_mapper_floors(self) -> None:
        for _, ok, _ in get_all(self._session, self._keys.mapper_query("*", "health"), timeout_s=5.0):
            if ok is None:
                continue
            header, _ = unframe(ok)
            node = str(header.get("node_id", ""))
            if node and node not in self._forget and isinstance(header.get("snapshot_floor"), dict):
                self._mapper_floors[node] = {"owned": [str(m) for m in header.get("owned", [])],
                                             "floor": {str(m): int(r) for m, r in header["snapshot_floor"].items()}}

    def compaction_floor(self) -> int:
        """The journal position up to which no known mapper, nor this ingest's restart, needs a row."""
        self._refresh_mapper_floors()
        upto = self._store.oldest_kept() if self._store is not None else None
        if upto is None:
            return 0
        for map_id, count in self.releases.counts().items():
            owners = [rec for rec in self._mapper_floors.values() if "*" in rec["owned"] or map_id in rec["owned"]]
            if not owners:
                return 0  # nobody known owns it: a future owner needs its whole history
            needed = min(int(rec["floor"].get(map_id, 0)) for rec in owners)
            if needed < count:
                at = self.releases.jseq_at(map_id, needed)
                # Trimmed already (a mapper new since then needs history that is gone): no further.
                upto = min(upto, self._journal.compacted_to if at is None else at - 1)
        return max(upto, 0)

    def compact(self) -> int:
        """Drop the journal rows no one can need (module docstring); returns the rows dropped."""
        upto = self.compaction_floor()
        if upto <= self._journal.compacted_to:
            return 0
        dropped = self._journal.compact(upto)
        trimmed = self.releases.trim(upto)
        log.info("journal compacted up to position %d: %d rows dropped, %d release entries trimmed (mappers' "
                 "floors %s)", upto, dropped, trimmed, {n: r["floor"] for n, r in sorted(self._mapper_floors.items())})
        return dropped

    # ------------------------------------------------------------------ queryables

    def _q_released(self, query: zenoh.Query) -> list[tuple[str, bytes]]:
        key = str(query.key_expr)
        map_id = key.rsplit("/", 1)[-1]
        first = max(0, int_param(query, "from", 0))
        limit = min(MAX_PAGE, max(1, int_param(query, "limit", MAX_PAGE)))
        page = self.releases.page(map_id, first, limit)
        payloads = self._journal.payloads([j for j, _ in page or ()])
        if page is None or len(payloads) < len(page):
            msg = (f"observations {first}.. of map {map_id!r} were compacted out of the journal behind the mappers' "
                   "snapshots: start this mapper from a snapshot (copy another owner's snapshots-<node-id>)")
            raise NotFoundError(msg)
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
                    "released": self.releases.counts(), "totals": svc.totals(),
                    "journal_compacted_to": self._journal.compacted_to, "release_entries": self.releases.retained()}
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
