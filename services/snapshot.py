"""Snapshots of the embedded server's state with the journal position they include.

A snapshot is taken at a quiescent point: the ingest holds no batch half done (its batch lock) and
the mapper has applied every released observation. It holds the ingest's validation state
(watermarks, configs, counters) and the mapper's maps, local grids, pose trackers and features, so a
restart loads it and replays only the journal rows after its position, and the result equals, bit for
bit, the state of a run that never stopped.

Files ``snapshot-<jseq>.pkl`` under ``<data-dir>/snapshots``, written atomically (temp file, fsync,
rename, fsync of the directory). The newest two are kept; the journal is compacted up to the older
of them, so either snapshot can still be replayed from.
"""

from __future__ import annotations

import logging
import pickle
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.ingest.journal import Journal
from services.ingest.service import IngestService
from services.mapper.map_state import atomic_write
from services.mapper.service import MapperService

log = logging.getLogger("sonarmap.snapshot")

FORMAT = "sonarmap.snapshot/1"
KEEP = 2
_NAME = re.compile(r"^snapshot-(\d{12})\.pkl$")


@dataclass(frozen=True)
class SnapshotInfo:
    jseq: int
    path: Path
    bytes: int
    seconds: float


class SnapshotStore:
    def __init__(self, directory: Path) -> None:
        self.directory = directory

    def list(self) -> list[tuple[int, Path]]:
        if not self.directory.exists():
            return []
        found = [(int(m.group(1)), p) for p in self.directory.iterdir() if (m := _NAME.match(p.name))]
        return sorted(found)

    def latest(self) -> tuple[int, dict[str, Any]] | None:
        """The newest readable snapshot (a damaged newest one falls back to the one before)."""
        for jseq, path in reversed(self.list()):
            try:
                data = pickle.loads(path.read_bytes())  # our own file, never network input
            except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ValueError) as exc:
                log.warning("snapshot %s unreadable (%s); trying an older one", path.name, exc)
                continue
            if isinstance(data, dict) and data.get("format") == FORMAT and data.get("jseq") == jseq:
                return jseq, data
            log.warning("snapshot %s has an unknown format; trying an older one", path.name)
        return None

    def write(self, jseq: int, payload: dict[str, Any]) -> Path:
        path = self.directory / f"snapshot-{jseq:012d}.pkl"
        atomic_write(path, pickle.dumps({"format": FORMAT, "jseq": jseq, **payload}, protocol=5))
        for _, old in self.list()[:-KEEP]:
            old.unlink(missing_ok=True)
        return path

    def oldest_kept(self) -> int | None:
        kept = self.list()[-KEEP:]
        return kept[0][0] if kept else None


def take(ingest: IngestService, mapper: MapperService, journal: Journal, store: SnapshotStore,
         *, compact: bool = True) -> SnapshotInfo:
    """Snapshot at a quiescent point, then compact the journal behind the older kept snapshot."""
    t0 = time.monotonic()
    with ingest.batch_lock:
        mapper.wait_idle(timeout_s=3600.0)
        jseq = journal.last_jseq
        payload = {"ingest": ingest.snapshot_bytes(), "mapper": mapper.snapshot_bytes(), "created_unix_s": time.time()}
    path = store.write(jseq, payload)
    if compact:
        floor = store.oldest_kept()
        if floor is not None:
            journal.compact(floor)
    return SnapshotInfo(jseq, path, path.stat().st_size, time.monotonic() - t0)


def restore(ingest: IngestService, mapper: MapperService, store: SnapshotStore) -> int:
    """Load the newest snapshot into fresh services; returns its journal position (0: none)."""
    found = store.latest()
    if found is None:
        return 0
    jseq, data = found
    ingest.restore_bytes(data["ingest"])
    mapper.restore_bytes(data["mapper"])
    return jseq


class Snapshotter:
    """Takes a snapshot every ``every_s`` seconds once the journal grew by ``min_rows`` rows."""

    def __init__(self, ingest: IngestService, mapper: MapperService, journal: Journal, store: SnapshotStore,
                 *, every_s: float, min_rows: int, last_jseq: int) -> None:
        self._args = (ingest, mapper, journal, store)
        self.every_s = every_s
        self.min_rows = min_rows
        self.last_jseq = last_jseq
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.taken: list[SnapshotInfo] = []

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="snapshots", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=120.0)

    def maybe_take(self, *, force: bool = False) -> SnapshotInfo | None:
        journal = self._args[2]
        if not force and journal.last_jseq - self.last_jseq < self.min_rows:
            return None
        if journal.last_jseq == self.last_jseq:
            return None
        info = take(*self._args)
        self.last_jseq = info.jseq
        self.taken.append(info)
        log.info("snapshot at journal position %d: %.1f MB in %.2f s", info.jseq, info.bytes / 1e6, info.seconds)
        return info

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            try:
                self.maybe_take()
            except Exception:
                log.exception("snapshot failed (the journal keeps everything; retrying later)")
