"""Snapshot files with the journal position they include: the store each role keeps its state in (the
ingest its validation state, a mapper its maps, the embedded server both: services/embedded/snapshot.py). A
restart loads the newest and replays only the journal rows after its position, and the result equals,
bit for bit, the state of a run that never stopped.

Files ``snapshot-<jseq>.pkl`` in the store's directory (``<data-dir>/snapshots`` for ``serve``), written
atomically (temp file, fsync, rename, fsync of the directory). The newest two are kept; the journal is
compacted up to the older of them, so either snapshot can still be replayed from. A file is a header line
(``FORMAT``), the SHA-256 of the body and the body (a pickle); one that fails its checksum is skipped for
the one before, never loaded. Temp files a crash or a full disk left behind are removed when the store is opened.

At start ``choose`` checks the snapshot against the journal: the same journal (its ``journal_id``), a
journal that reaches the snapshot's position, and rows after it not compacted away. On a mismatch the
server refuses to start (StartupError, saying what to do): starting would hand out journal positions the
snapshot already covers, and the scans acked under them would be lost at the next restart.
"""

from __future__ import annotations

import hashlib
import io
import logging
import pickle
import re
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from services.runtime.datadir import atomic_write, private_dir, private_file
from services.runtime.errors import StartupError


class Journal(Protocol):
    """What ``choose`` reads of the ingest's journal (services/ingest/journal.py): its file, identity,
    last position, how far it was compacted, and whether it was just created."""

    path: Path
    journal_id: int
    created: bool

    @property
    def last_jseq(self) -> int: ...

    @property
    def compacted_to(self) -> int: ...

log = logging.getLogger("sonarmap.snapshot")

FORMAT = "sonarmap.snapshot/2"
LEGACY_FORMAT = "sonarmap.snapshot/1"  # a bare pickle without checksum (loaded, with a warning)
KEEP = 2
_NAME = re.compile(r"^snapshot-(\d{12})\.pkl$")


# Modules renamed since snapshots were first written (old dotted name -> new). A snapshot pickles objects
# by module path, so one written before a rename must have its classes looked up at their new homes.
# (services.commands, services.embedded and services.quality were modules too, and are packages now: no
# class of theirs was ever in a snapshot, so their names keep meaning the package.)
RENAMED_MODULES = {
    "services.cli": "services.commands.cli",
    "services.flags": "services.commands.flags",
    "services.keys_cli": "services.commands.keys",
    "services.status": "services.commands.status",
    "services.topology": "services.commands.launch",
    "services.zenoh_security": "services.commands.secure_config",
    "services.roles": "services.commands.roles",
    "services.warmup": "services.commands.warmup",
    "services.errors": "services.runtime.errors",
    "services.logs": "services.runtime.logs",
    "services.datadir": "services.runtime.datadir",
    "services.transport": "services.runtime.transport",
    "services.observation": "services.runtime.observation",
    "services.snapshot_store": "services.runtime.snapshot_store",
    "services.api_keys": "services.runtime.api_keys",
    "services.progress": "services.runtime.progress",
    "services.geometry": "services.runtime.geometry",
    "services.server": "services.embedded.server",
    "services.snapshot": "services.embedded.snapshot",
    "services.settings": "services.embedded.settings",
    "services.truth_io": "services.quality.truth_io",
    "services.mapper.features": "services.mapper.map_features",
    "services.mapper.fusion": "services.mapper.sensor_fusion",
}


# Classes that moved to another module on their own: (old module, name) -> new module.
MOVED_CLASSES = {
    ("services.mapper.service", "_SensorTable"): "services.mapper.integration",
}


class _Unpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        module = MOVED_CLASSES.get((module, name), RENAMED_MODULES.get(module, module))
        return super().find_class(module, name)


def loads(data: bytes) -> Any:
    """Unpickle part of a snapshot (our own file, never network input), classes of renamed modules found
    where they live now."""
    return _Unpickler(io.BytesIO(data)).load()


def restore(found: tuple[int, dict[str, Any]] | None, parts: Mapping[str, Callable[[bytes], object]]) -> int:
    """Hand each named part of the snapshot ``found`` (``choose``'s or ``SnapshotStore.latest``'s answer) to
    its restorer, in the order given; returns the snapshot's position (0: none found, nothing restored).

    The one restore path of every role (``serve``'s combined snapshot, the ingest node's, a mapper node's):
    each restorer unpickles its part with ``loads`` (directly or through a service's ``restore_bytes``), so
    classes of renamed modules are found wherever the snapshot was written from.
    """
    if found is None:
        return 0
    position, data = found
    for name, restore_part in parts.items():
        restore_part(data[name])
    return position


@dataclass(frozen=True)
class SnapshotInfo:
    jseq: int
    path: Path
    bytes: int
    seconds: float


class SnapshotStore:
    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.remove_temp_files()

    def remove_temp_files(self) -> int:
        """Delete the ``*.tmp`` files of writes a crash or a full disk cut short; returns how many."""
        if not self.directory.exists():
            return 0
        stale = [p for p in self.directory.iterdir() if p.name.startswith("snapshot-") and p.suffix == ".tmp"]
        for path in stale:
            path.unlink(missing_ok=True)
        if stale:
            log.info("removed %d unfinished snapshot file(s) in %s: %s", len(stale), self.directory,
                     ", ".join(p.name for p in stale))  # fmt: skip
        return len(stale)

    def list(self) -> list[tuple[int, Path]]:
        if not self.directory.exists():
            return []
        found = [(int(m.group(1)), p) for p in self.directory.iterdir() if (m := _NAME.match(p.name))]
        return sorted(found)

    def readable(self) -> Iterator[tuple[int, dict[str, Any]]]:
        """The snapshots that pass their checksum, newest first (damaged ones logged and skipped)."""
        for jseq, path in reversed(self.list()):
            private_file(path)
            try:
                data = _decode(path.read_bytes())
            except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ValueError) as exc:
                log.warning("snapshot %s unreadable (%s); trying an older one", path.name, exc)
                continue
            if isinstance(data, dict) and data.get("format") in (FORMAT, LEGACY_FORMAT) and data.get("jseq") == jseq:
                if data["format"] == LEGACY_FORMAT:
                    log.warning("snapshot %s has no checksum (an older sonarmap wrote it)", path.name)
                yield jseq, data
                continue
            log.warning("snapshot %s has an unknown format; trying an older one", path.name)

    def latest(self) -> tuple[int, dict[str, Any]] | None:
        """The newest readable snapshot (a damaged newest one falls back to the one before)."""
        return next(iter(self.readable()), None)

    def write(self, jseq: int, payload: dict[str, Any]) -> Path:
        private_dir(self.directory)
        path = self.directory / f"snapshot-{jseq:012d}.pkl"
        atomic_write(path, _encode({"format": FORMAT, "jseq": jseq, **payload}))
        for _, old in self.list()[:-KEEP]:
            old.unlink(missing_ok=True)
        return path

    def oldest_kept(self) -> int | None:
        kept = self.list()[-KEEP:]
        return kept[0][0] if kept else None


def _encode(data: dict[str, Any]) -> bytes:
    body = pickle.dumps(data, protocol=5)
    return f"{FORMAT}\n{hashlib.sha256(body).hexdigest()}\n".encode() + body


def _decode(raw: bytes) -> Any:
    header = f"{FORMAT}\n".encode()
    if not raw.startswith(header):
        return loads(raw)  # a legacy snapshot: our own file, never network input
    digest, body = raw[len(header) : len(header) + 64], raw[len(header) + 65 :]
    if hashlib.sha256(body).hexdigest().encode() != digest:
        msg = "checksum mismatch (the file was damaged after it was written)"
        raise ValueError(msg)
    return loads(body)  # checked: our own file, as written


def choose(store: SnapshotStore, journal: Journal) -> tuple[int, dict[str, Any]] | None:
    """The newest snapshot that passes its checksum and fits the journal; None to replay the whole journal.
    Raises StartupError when the journal is not the one the snapshots were taken of, or ends before them."""
    found = store.latest()
    where = f"journal {journal.path} (id {journal.journal_id}, last position {journal.last_jseq})"
    if found is None:
        if journal.compacted_to:
            msg = (f"the {where} was compacted up to position {journal.compacted_to} but no snapshot in "
                   f"{store.directory} is readable: refusing to start with a partial history. Put back the "
                   f"snapshots directory (or a backup of it) taken with this journal.")
            raise StartupError(msg)
        return None
    jseq, data = found
    snap_id = data.get("journal_id")
    aside = (f"Put back the journal these snapshots were taken with (a good backup ending at position {jseq} or "
             f"later); or, to give up what is missing, move {store.directory} and {journal.path} (with its -wal and "
             "-shm files) aside and start empty (robots then need a new epoch: their acked seqs are gone).")
    if snap_id is not None and snap_id != journal.journal_id:
        new = " (it did not exist: a new empty one was made)" if journal.created else ""
        msg = (f"snapshot {jseq} was taken with journal id {snap_id}, but the {where} is another journal{new}: it "
               f"was replaced, deleted or restored from elsewhere, and new scans would be acked under positions the "
               f"snapshot already covers (lost at the next restart). {aside}")
        raise StartupError(msg)
    if jseq > journal.last_jseq:
        msg = (f"the {where} ends before the snapshot at position {jseq}: {jseq - journal.last_jseq} acked rows are "
               f"missing (a truncated journal or an older backup), and new scans would be acked under positions the "
               f"snapshot already covers (lost at the next restart). {aside}")
        raise StartupError(msg)
    if jseq < journal.compacted_to:
        msg = (f"the {where} was compacted up to position {journal.compacted_to}, past the newest readable snapshot "
               f"({jseq}; newer ones are damaged): the rows in between are gone. Put back an undamaged snapshot.")
        raise StartupError(msg)
    return jseq, data
