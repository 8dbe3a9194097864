"""Snapshots of the embedded server (``sonarmap serve``): the ingest's and the mapper's state together.

A snapshot is taken at a quiescent point: the ingest holds no batch half done (its batch lock) and the
mapper has applied every released observation. It holds the ingest's validation state (watermarks,
configs, counters) and the mapper's maps, local grids, pose trackers and features. The files and their
checks against the journal: services/runtime/snapshot_store.py.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from services.ingest.journal import Journal
from services.ingest.service import IngestService
from services.mapper.service import MapperService
from services.runtime import snapshot_store
from services.runtime.snapshot_store import SnapshotInfo, SnapshotStore

log = logging.getLogger("sonarmap.snapshot")


def take(ingest: IngestService, mapper: MapperService, journal: Journal, store: SnapshotStore,
         *, compact: bool = True) -> SnapshotInfo:
    """Snapshot at a quiescent point, then compact the journal behind the older kept snapshot."""
    t0 = time.monotonic()
    with ingest.batch_lock:
        mapper.wait_idle(timeout_s=3600.0)
        jseq = journal.last_jseq
        payload = {"ingest": ingest.snapshot_bytes(), "mapper": mapper.snapshot_bytes(), "created_unix_s": time.time(),
                   "journal_id": journal.journal_id}
    path = store.write(jseq, payload)
    if compact:
        floor = store.oldest_kept()
        if floor is not None:
            journal.compact(floor)
    return SnapshotInfo(jseq, path, path.stat().st_size, time.monotonic() - t0)


def restore(ingest: IngestService, mapper: MapperService, found: tuple[int, dict[str, Any]] | None) -> int:
    """Load the snapshot ``choose`` found into fresh services; returns its journal position (0: none)."""
    return snapshot_store.restore(found, {"ingest": ingest.restore_bytes, "mapper": mapper.restore_bytes})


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
