"""The embedded server: ingest, mapper and api in one process on one zenoh session."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import uvicorn
import zenoh

from schemas.keys import KeySpace
from schemas.zenoh_conf import zenoh_config_json5
from services.api.app import ApiSettings, create_app
from services.api.auth import AuthSettings, ensure_store
from services.embedded.backend import EmbeddedBackend
from services.embedded.settings import ServerSettings
from services.embedded.snapshot import Snapshotter, restore
from services.ingest.journal import Journal
from services.ingest.service import IngestService
from services.mapper.service import MapperService
from services.runtime.snapshot_store import SnapshotStore, choose

log = logging.getLogger("sonarmap.server")


class EmbeddedServer:
    """Starts the services in order (journal replay first), serves HTTP, stops them in reverse."""

    def __init__(self, settings: ServerSettings) -> None:
        self.settings = settings
        self.keys = KeySpace(settings.key_prefix)
        self.session: zenoh.Session | None = None
        self.mapper = MapperService(settings.mapper, weights_path=settings.data_dir / "contribution-weights.json")
        self.journal = Journal(settings.journal_path)
        self.ingest: IngestService | None = None
        self.http: uvicorn.Server | None = None
        self.http_port: int | None = None
        self._status_stop = threading.Event()
        self.snapshots: Snapshotter | None = None
        self.restart_s = 0.0

    def start_services(self, progress: Callable[[int, int], None] | None = None) -> None:
        conf = zenoh.Config.from_json5(
            zenoh_config_json5("peer", list(self.settings.zenoh_listen), list(self.settings.zenoh_connect))
        )
        # The newest snapshot first (checked against the journal before anything listens), then only the
        # journal rows after it.
        store = SnapshotStore(self.settings.snapshot_dir)
        t0 = time.monotonic()
        found = choose(store, self.journal)  # StartupError on a mismatch; read and checked once
        self.session = zenoh.open(conf)
        self.ingest = IngestService(self.session, self.keys, self.journal, self.mapper.submit)
        base = restore(self.ingest, self.mapper, found)
        if base:
            log.info("loaded the snapshot at journal position %d in %.1f s", base, time.monotonic() - t0)
        self.mapper.start()
        replayed = self.ingest.replay(progress, after_jseq=base)
        self.mapper.wait_idle(timeout_s=3600.0)
        self.restart_s = time.monotonic() - t0
        if replayed or base:
            log.info("replayed %d journal entries after position %d; ready in %.1f s", replayed, base, self.restart_s)
        self.snapshots = Snapshotter(self.ingest, self.mapper, self.journal, store,
                                     every_s=self.settings.snapshot_every_s, min_rows=self.settings.snapshot_min_rows,
                                     last_jseq=base)
        self.ingest.start()
        if self.settings.snapshot_every_s > 0:
            self.snapshots.start()
        log.info("zenoh listening on %s (key prefix %s)", ", ".join(self.settings.zenoh_listen) or "-",
                 self.keys.root)

    def make_http(self) -> uvicorn.Server:
        assert self.ingest is not None
        backend = EmbeddedBackend(self.mapper, self.ingest)
        store, secret = ensure_store(self.settings.keys_path)
        if secret is not None:
            # Shown once: only its hash is stored.
            print(f"sonarmap: created {self.settings.keys_path} with an admin API key (shown once): {secret}",
                  flush=True)
        app = create_app(ApiSettings(auth=AuthSettings(store, open_read=self.settings.open_read)), backend)
        config = uvicorn.Config(app, host=self.settings.http_host, port=self.settings.http_port,
                                log_config=None, access_log=False, lifespan="on")
        self.http = uvicorn.Server(config)
        return self.http

    def bound_port(self) -> int | None:
        if self.http is None or not self.http.started:
            return None
        for server in self.http.servers:
            for sock in server.sockets:
                return int(sock.getsockname()[1])
        return None

    def status_line(self, window: tuple[float, int]) -> tuple[str, tuple[float, int]]:
        assert self.ingest is not None
        now = time.monotonic()
        totals = self.ingest.totals()
        accepted = totals.get("accepted", 0)
        rate = (accepted - window[1]) / max(1e-9, now - window[0])
        line = (
            f"status: {rate:.1f} scans/s, maps={len(self.mapper.map_ids())}, robots={len(self.ingest.robot_ids())},"
            f" accepted={accepted}, duplicates={totals.get('duplicates', 0)}, refused={totals.get('refused', 0)},"
            f" overloaded={totals.get('overloaded', 0)}, mapper_lag={self.mapper.lag}, queued={totals.get('queued', 0)}"
        )
        return line, (now, accepted)

    def run_status(self) -> None:
        window = (time.monotonic(), 0)
        while not self._status_stop.wait(self.settings.status_every_s):
            line, window = self.status_line(window)
            log.info(line)

    def stop_services(self) -> None:
        self._status_stop.set()
        if self.ingest is not None:
            self.ingest.stop()
        self.mapper.wait_idle(timeout_s=30.0)
        if self.snapshots is not None:
            self.snapshots.stop()
            if self.settings.snapshot_on_shutdown:
                try:
                    # On shutdown too, so the next start replays little.
                    self.snapshots.maybe_take(force=True)
                except Exception:
                    log.exception("snapshot at shutdown failed (the journal keeps everything)")
        self.mapper.stop()
        self.journal.close()
        if self.session is not None:
            self.session.close()  # type: ignore[no-untyped-call]
