"""A robot's outbox on disk: unacked scans survive a robot reboot (SQLite, synchronous=FULL).

The file holds the robot's epoch, its next sequence number and every scan not yet acked, written
before the scan is published. A RobotClient given the same file after a reboot resumes that epoch
and sequence and resends what the server never acked.
"""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS pending (seq INTEGER PRIMARY KEY, payload BLOB NOT NULL);
"""


class DiskOutbox:
    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)
        self._lock = threading.Lock()

    def load(self) -> tuple[int | None, int, dict[int, bytes]]:
        """(epoch or None for a new file, next seq, pending seq -> payload)."""
        with self._lock:
            meta = dict(self._db.execute("SELECT key, value FROM meta").fetchall())
            rows = self._db.execute("SELECT seq, payload FROM pending ORDER BY seq").fetchall()
        return meta.get("epoch"), int(meta.get("next_seq", 0)), {int(s): bytes(p) for s, p in rows}

    def start(self, epoch: int, next_seq: int) -> None:
        with self._lock:
            self._db.executemany("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)",
                                 [("epoch", epoch), ("next_seq", next_seq)])

    def put(self, seq: int, payload: bytes) -> None:
        """Record a scan (and the sequence after it) before it is published."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._db.execute("INSERT OR REPLACE INTO pending (seq, payload) VALUES (?, ?)", (seq, payload))
                self._db.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('next_seq', ?)", (seq + 1,))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def settle(self, acked_upto: int, dropped: list[int]) -> None:
        """Forget scans acked (seq <= acked_upto) and scans refused for good."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._db.execute("DELETE FROM pending WHERE seq <= ?", (acked_upto,))
                self._db.executemany("DELETE FROM pending WHERE seq = ?", [(s,) for s in dropped])
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def close(self) -> None:
        with self._lock:
            self._db.close()
