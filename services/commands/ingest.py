"""``sonarmap ingest``: the ingest role's process (its flags: services/commands/roles.py ``add_ingest``)."""

from __future__ import annotations

import argparse
import logging

from schemas.keys import KeySpace
from services.commands.roles import open_session, wait_for_signal
from services.runtime.logs import setup_logging

log = logging.getLogger("sonarmap")


def cmd_ingest(args: argparse.Namespace) -> int:
    from services.ingest.journal import Journal
    from services.ingest.node import IngestNode
    from services.runtime.heap import settle_heap

    setup_logging(args.log_json)
    session = open_session(args)
    journal = Journal(args.data_dir / "journal.sqlite3")
    node = IngestNode(session, KeySpace(args.key_prefix), journal,
                      snapshot_dir=None if args.no_snapshots else args.data_dir / "snapshots-ingest",
                      snapshot_every_s=args.snapshot_every, snapshot_min_rows=args.snapshot_rows,
                      compact=not args.no_compact, forget_mappers=tuple(args.forget_mapper))  # fmt: skip
    replayed = node.start()
    log.info("ingest up: %s%d journal entries replayed, maps %s",
             f"snapshot at journal position {node.restored_jseq} loaded, " if node.restored_jseq else "", replayed,
             node.releases.counts())  # fmt: skip
    settle_heap()
    print("sonarmap ingest: ready", flush=True)
    try:
        wait_for_signal()
    finally:
        node.stop()
        journal.close()
        session.close()  # type: ignore[no-untyped-call]
        log.info("stopped")
    return 0
