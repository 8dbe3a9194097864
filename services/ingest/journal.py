"""The durable journal: every accepted config and scan, and every scan refused for good, in order.

One SQLite file in WAL mode with ``synchronous=FULL``: a row is on disk when ``commit`` returns, so
the ingest may ack it. ``jseq`` (the row id) is the journal order, which is the replay order: a
restart reads the rows back in ``jseq`` order and rebuilds exactly the same state and maps.

Each journal has an identity (``journal_id``, random, made with the file) that snapshots record with
their position, so a start can tell a replaced, deleted or foreign journal from the one a snapshot
was taken of (services/embedded/snapshot.py ``choose``). An unreadable file (truncated, damaged, not SQLite)
raises JournalError with what to do, never a raw sqlite3 traceback.
"""

from __future__ import annotations

import os
import secrets
import sqlite3
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from services.runtime.datadir import create_private, private_dir, private_file
from services.runtime.errors import JournalError

EntryKind = Literal["config", "scan", "refused"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS journal (
    jseq     INTEGER PRIMARY KEY,
    robot_id TEXT    NOT NULL,
    kind     TEXT    NOT NULL CHECK (kind IN ('config', 'scan', 'refused')),
    epoch    INTEGER,
    seq      INTEGER,
    payload  BLOB    NOT NULL
);
CREATE TABLE IF NOT EXISTS journal_meta (key TEXT PRIMARY KEY, value INTEGER NOT NULL);
-- At most one settled entry per (robot, epoch, seq): duplicates are impossible even across restarts.
CREATE UNIQUE INDEX IF NOT EXISTS journal_robot_epoch_seq
    ON journal (robot_id, epoch, seq) WHERE kind != 'config';
"""


@dataclass(frozen=True)
class JournalEntry:
    """One row. ``payload`` is the message JSON as received (config, scan) or the reason (refused)."""

    jseq: int
    robot_id: str
    kind: EntryKind
    epoch: int | None
    seq: int | None
    payload: bytes


@dataclass(frozen=True)
class PendingEntry:
    robot_id: str
    kind: EntryKind
    epoch: int | None
    seq: int | None
    payload: bytes


# Largest group of rows per INSERT statement: 2^6 rows of 6 parameters, within SQLite's parameter limit.
_INSERT_GROUP_LOG2 = 6
_INSERTS = {
    1 << j: "INSERT INTO journal (jseq, robot_id, kind, epoch, seq, payload) VALUES "
    + ", ".join(["(?, ?, ?, ?, ?, ?)"] * (1 << j))
    for j in range(_INSERT_GROUP_LOG2 + 1)
}


class Journal:
    """Append-only journal. Not shared between threads except ``last_jseq`` (read under a lock)."""

    def __init__(self, path: Path) -> None:
        private_dir(path.parent)
        self.path = path
        # Made 0600 before SQLite opens it: its -wal and -shm files take the database file's mode.
        self.created = not path.exists()
        if self.created:
            os.close(create_private(path))
        for suffix in ("", "-wal", "-shm"):
            private_file(path.with_name(path.name + suffix))
        self._lock = threading.Lock()
        try:
            self._db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)
            row = self._db.execute("SELECT COALESCE(MAX(jseq), 0) FROM journal").fetchone()
            # Rows up to a snapshot may have been compacted away; positions never go back.
            self._compacted_to = self._meta("compacted_to")
            self.journal_id = self._identity()
        except sqlite3.DatabaseError as exc:
            raise JournalError(unreadable_message(path, exc)) from exc
        self._last_jseq: int = max(int(row[0]), self._compacted_to)

    def _identity(self) -> int:
        self._db.execute("INSERT OR IGNORE INTO journal_meta (key, value) VALUES ('journal_id', ?)",
                         (secrets.randbits(62),))
        return self._meta("journal_id")

    def _meta(self, key: str) -> int:
        row = self._db.execute("SELECT value FROM journal_meta WHERE key = ?", (key,)).fetchone()
        return int(row[0]) if row else 0

    @property
    def compacted_to(self) -> int:
        """Rows at or below this position were dropped behind a snapshot (0: none)."""
        with self._lock:
            return self._compacted_to

    def compact(self, upto_jseq: int) -> int:
        """Drop rows with jseq <= upto_jseq (a snapshot includes them); returns the rows dropped."""
        with self._lock:
            if upto_jseq <= self._compacted_to:
                return 0
            self._db.execute("BEGIN IMMEDIATE")
            try:
                n = self._db.execute("DELETE FROM journal WHERE jseq <= ?", (upto_jseq,)).rowcount
                self._db.execute("INSERT OR REPLACE INTO journal_meta (key, value) VALUES ('compacted_to', ?)",
                                 (upto_jseq,))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._compacted_to = upto_jseq
            return int(n)

    @property
    def last_jseq(self) -> int:
        with self._lock:
            return self._last_jseq

    def append(self, entries: list[PendingEntry]) -> list[int]:
        """Append entries in one transaction and commit (fsync); return their jseqs in order."""
        if not entries:
            return []
        with self._lock:
            first = self._last_jseq + 1
            rows = [
                (first + k, e.robot_id, e.kind, e.epoch, e.seq, e.payload) for k, e in enumerate(entries)
            ]
            self._db.execute("BEGIN IMMEDIATE")
            try:
                # Rows in power-of-two groups, one statement each: sqlite3 lets the GIL go around every
                # statement step, and in `sonarmap serve` each of those made the ingest wait for the mapper
                # thread to hand it back (executemany steps once a row). Fixed group sizes keep the
                # statement cache small.
                done = 0
                while done < len(rows):
                    k = 1 << min(_INSERT_GROUP_LOG2, (len(rows) - done).bit_length() - 1)
                    self._db.execute(_INSERTS[k], [v for row in rows[done : done + k] for v in row])
                    done += k
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._last_jseq = first + len(entries) - 1
            return list(range(first, first + len(entries)))

    def entries(self, after_jseq: int = 0, batch: int = 4096) -> Iterator[JournalEntry]:
        """Rows with jseq > after_jseq in journal order, read in batches (bounded memory)."""
        cursor = after_jseq
        while True:
            with self._lock:
                try:
                    rows = self._db.execute(
                        "SELECT jseq, robot_id, kind, epoch, seq, payload FROM journal"
                        " WHERE jseq > ? ORDER BY jseq LIMIT ?",
                        (cursor, batch),
                    ).fetchall()
                except sqlite3.DatabaseError as exc:
                    raise JournalError(unreadable_message(self.path, exc)) from exc
            if not rows:
                return
            for jseq, robot_id, kind, epoch, seq, payload in rows:
                yield JournalEntry(int(jseq), str(robot_id), kind, epoch, seq, bytes(payload))
            cursor = int(rows[-1][0])

    def payloads(self, jseqs: list[int]) -> dict[int, bytes]:
        """jseq -> payload of the given rows (read by range, for a mapper catching up)."""
        out: dict[int, bytes] = {}
        for k in range(0, len(jseqs), 900):  # under SQLite's bound on query parameters
            chunk = jseqs[k : k + 900]
            marks = ",".join("?" * len(chunk))
            with self._lock:
                rows = self._db.execute(f"SELECT jseq, payload FROM journal WHERE jseq IN ({marks})",
                                        chunk).fetchall()
            out.update((int(j), bytes(p)) for j, p in rows)
        return out

    def count(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM journal").fetchone()[0])

    def close(self) -> None:
        with self._lock:
            self._db.close()


def unreadable_message(path: Path, exc: Exception) -> str:
    return (f"the journal {path} is unreadable ({exc}): it is damaged or truncated (a full disk, a copy cut short, "
            f"a bad restore). Put back a good copy of it; or, to keep what is readable, run "
            f"`sqlite3 {path} .recover > recovered.sql`, rebuild it with `sqlite3 new.sqlite3 < recovered.sql` and put "
            f"new.sqlite3 in its place (the start then checks it against the snapshots). sonarmap does not start on "
            f"a damaged journal, so that no acked scan is silently dropped.")
