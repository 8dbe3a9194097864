"""Start-up checks of the data dir: journal identity and end against the snapshots, snapshot checksums,
leftover temp files, a damaged journal file, file modes. Real SQLite files in a temp dir."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from services.ingest.journal import Journal, PendingEntry
from services.runtime.errors import JournalError, StartupError
from services.runtime.snapshot_store import SnapshotStore, choose


def journal_with(path: Path, rows: int) -> Journal:
    journal = Journal(path)
    journal.append([PendingEntry("r1", "scan", 1, k, b"{}") for k in range(rows)])
    return journal


def snapshot(store: SnapshotStore, journal: Journal, *, marker: str = "m") -> Path:
    return store.write(journal.last_jseq, {"journal_id": journal.journal_id, "marker": marker})


def test_matching_journal_and_snapshot_are_chosen(tmp_path: Path) -> None:
    journal = journal_with(tmp_path / "j.sqlite3", 10)
    store = SnapshotStore(tmp_path / "snapshots")
    snapshot(store, journal)
    found = choose(store, journal)
    assert found is not None and found[0] == 10 and found[1]["marker"] == "m"


def test_journal_ending_before_the_snapshot_refuses_to_start(tmp_path: Path) -> None:
    path = tmp_path / "j.sqlite3"
    journal = journal_with(path, 300)
    store = SnapshotStore(tmp_path / "snapshots")
    snapshot(store, journal)
    journal.close()
    with sqlite3.connect(path) as db:  # the last 200 rows lost (or an older backup restored)
        db.execute("DELETE FROM journal WHERE jseq > 100")
    journal = Journal(path)
    with pytest.raises(StartupError, match=r"ends before the snapshot at position 300: 200 acked rows"):
        choose(store, journal)
    assert journal.last_jseq == 100  # nothing renumbered: the start stops before any append


def test_deleted_or_foreign_journal_refuses_to_start(tmp_path: Path) -> None:
    path = tmp_path / "j.sqlite3"
    store = SnapshotStore(tmp_path / "snapshots")
    snapshot(store, journal_with(path, 5))
    for suffix in ("", "-wal", "-shm"):
        Path(str(path) + suffix).unlink(missing_ok=True)
    fresh = Journal(path)
    with pytest.raises(StartupError, match=r"another journal \(it did not exist"):
        choose(store, fresh)
    foreign = journal_with(tmp_path / "other.sqlite3", 50)  # long enough, but not the same journal
    with pytest.raises(StartupError, match="replaced, deleted or restored from elsewhere"):
        choose(store, foreign)


def test_flipped_bit_falls_back_to_the_older_snapshot(tmp_path: Path) -> None:
    journal = journal_with(tmp_path / "j.sqlite3", 5)
    store = SnapshotStore(tmp_path / "snapshots")
    snapshot(store, journal, marker="older")
    journal.append([PendingEntry("r1", "scan", 1, 99, b"{}")])
    newest = snapshot(store, journal, marker="x" * 1000)
    raw = bytearray(newest.read_bytes())
    raw[-500] ^= 0x01  # one bit of the body, as a map cell would be
    newest.write_bytes(bytes(raw))
    found = choose(store, journal)
    assert found is not None and found[0] == 5 and found[1]["marker"] == "older"


def test_damaged_snapshots_and_a_compacted_journal_refuse_to_start(tmp_path: Path) -> None:
    journal = journal_with(tmp_path / "j.sqlite3", 5)
    store = SnapshotStore(tmp_path / "snapshots")
    path = snapshot(store, journal)
    journal.compact(5)
    path.write_bytes(path.read_bytes()[:-1] + b"?")
    with pytest.raises(StartupError, match="compacted up to position 5 but no snapshot"):
        choose(store, journal)


def test_leftover_temp_files_are_removed_when_the_store_opens(tmp_path: Path) -> None:
    directory = tmp_path / "snapshots"
    directory.mkdir()
    (directory / "snapshot-000000000007.pkl.tmp").write_bytes(b"half")
    (directory / "snapshot-000000000007.json.tmp").write_bytes(b"half")
    keep = directory / "notes.txt"
    keep.write_text("not ours")
    store = SnapshotStore(directory)
    assert sorted(p.name for p in directory.iterdir()) == ["notes.txt"]
    assert store.list() == []


def test_truncated_journal_is_a_clear_error_not_a_sqlite_traceback(tmp_path: Path) -> None:
    path = tmp_path / "j.sqlite3"
    journal_with(path, 2000).close()
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 3])
    with pytest.raises(JournalError, match=r"is unreadable .*Put back a good copy") as caught:
        journal = Journal(path)
        list(journal.entries())
    assert isinstance(caught.value.__cause__, sqlite3.DatabaseError)
    path.write_bytes(b"not a database at all, just text" * 100)
    with pytest.raises(JournalError, match="is unreadable"):
        Journal(path)


def test_data_dir_and_files_are_private(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir(mode=0o755)
    data.chmod(0o755)
    old = data / "j.sqlite3"
    journal_with(old, 1).close()
    old.chmod(0o644)  # as an older sonarmap left it
    journal = Journal(old)
    journal.append([PendingEntry("r1", "scan", 1, 7, b"{}")])
    store = SnapshotStore(data / "snapshots")
    snap = snapshot(store, journal)
    assert data.stat().st_mode & 0o777 == 0o700
    assert (data / "snapshots").stat().st_mode & 0o777 == 0o700
    for path in [old, Path(str(old) + "-wal"), snap]:
        assert path.stat().st_mode & 0o777 == 0o600, path
    fresh = Journal(data / "new.sqlite3")
    fresh.append([PendingEntry("r1", "scan", 1, 0, b"{}")])
    for suffix in ("", "-wal", "-shm"):
        assert Path(str(fresh.path) + suffix).stat().st_mode & 0o777 == 0o600, suffix


def test_a_snapshot_pickled_before_a_module_moved_still_loads(monkeypatch: pytest.MonkeyPatch) -> None:
    """Snapshots pickle classes by module path: one written when Trajectories lived in
    services/mapper/features.py (renamed map_features.py) loads, through RENAMED_MODULES."""
    import pickle
    import sys

    from services.mapper import map_features
    from services.runtime.snapshot_store import RENAMED_MODULES, loads

    assert RENAMED_MODULES["services.mapper.features"] == "services.mapper.map_features"
    traj = map_features.Trajectories()
    traj.note("r1", np.array([1.0, 2.0, 0.5]))
    # Pickle it as the old layout did: the class found under its old module name.
    monkeypatch.setitem(sys.modules, "services.mapper.features", map_features)
    monkeypatch.setattr(map_features.Trajectories, "__module__", "services.mapper.features")
    old = pickle.dumps({"trajectories": traj}, protocol=5)
    monkeypatch.undo()
    assert b"services.mapper.features" in old and "services.mapper.features" not in sys.modules
    with pytest.raises(ModuleNotFoundError):
        pickle.loads(old)
    back = loads(old)["trajectories"]
    assert isinstance(back, map_features.Trajectories)
    assert pickle.dumps(back, protocol=5) == pickle.dumps(traj, protocol=5)


def test_a_sensor_table_pickled_when_it_lived_in_the_service_module_still_loads(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The mapper's per-robot tables moved from services/mapper/service.py to integration.py."""
    import pickle

    from services.mapper import integration, service
    from services.runtime.snapshot_store import loads

    monkeypatch.setattr(service, "_SensorTable", integration._SensorTable, raising=False)
    monkeypatch.setattr(integration._SensorTable, "__module__", "services.mapper.service")
    old = pickle.dumps(integration._SensorTable, protocol=5)
    monkeypatch.undo()
    assert b"services.mapper.service" in old and not hasattr(service, "_SensorTable")
    assert loads(old) is integration._SensorTable
