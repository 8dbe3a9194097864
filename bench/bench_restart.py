"""Restart time of the embedded server against journal length, with and without a fresh snapshot.

For each length, a journal of that many scans (20 robots driving the office world, P3-DX rings,
localised poses, recorded once from the simulator and written straight into the journal) is replayed
by a fresh ingest + mapper exactly as ``sonarmap serve`` starts: (a) from the journal alone, (b) from a
snapshot taken at its end (load the snapshot, replay nothing after it). Also prints the snapshot's
size and the time to take it.

    .venv/bin/python bench/bench_restart.py [--lengths 10000,100000] [--robots 20]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def write_journal(path: Path, scans: int, robots: int) -> None:
    from clients.sim.robot import SimRobot
    from schemas.codec import encode
    from services.ingest.journal import Journal, PendingEntry

    sims = [SimRobot(f"r{k}", "office", route=k % 3, sensors="p3dx16", seed=k, start_index=k,
                     localiser_sigma=(0.01, 0.0025)) for k in range(robots)]
    per = scans // robots
    journal = Journal(path)
    journal.append([PendingEntry(s.robot_id, "config", None, None, encode(s.config())) for s in sims])
    pool = [[s.next_scan() for _ in range(min(per, 3000))] for s in sims]
    batch: list[PendingEntry] = []
    for i in range(per):
        for k, s in enumerate(sims):
            base = pool[k][i % len(pool[k])]
            # Past the recorded track the robot keeps its route's scans but a new seq and time.
            scan = base.model_copy(update={"seq": i, "stamp_ns": base.stamp_ns + (i // len(pool[k])) * 10**12})
            batch.append(PendingEntry(s.robot_id, "scan", 0, i, encode(scan)))
        if len(batch) >= 20_000:
            journal.append(batch)
            batch = []
    journal.append(batch)
    journal.close()


def restart(data_dir: Path, *, with_snapshot: bool) -> tuple[float, int]:
    """Seconds from nothing to ready, and journal rows replayed, as ``EmbeddedServer.start_services``."""
    from unittest import mock

    import zenoh

    from schemas.keys import KeySpace
    from services.ingest.journal import Journal
    from services.ingest.service import IngestService
    from services.mapper.service import MapperService
    from services.embedded.snapshot import restore
    from services.runtime.snapshot_store import SnapshotStore, choose

    t0 = time.monotonic()
    journal = Journal(data_dir / "journal.sqlite3")
    mapper = MapperService()
    ingest = IngestService(mock.MagicMock(spec=zenoh.Session), KeySpace(), journal, mapper.submit)
    base = restore(ingest, mapper, choose(SnapshotStore(data_dir / "snapshots"), journal)) if with_snapshot else 0
    mapper.start()
    replayed = ingest.replay(after_jseq=base)
    mapper.wait_idle(timeout_s=7200.0)
    elapsed = time.monotonic() - t0
    if not with_snapshot:
        from services.embedded.snapshot import take

        info = take(ingest, mapper, journal, SnapshotStore(data_dir / "snapshots"), compact=False)
        print(f"    snapshot at {info.jseq}: {info.bytes / 1e6:.1f} MB written in {info.seconds:.2f} s", flush=True)
    mapper.stop()
    journal.close()
    return elapsed, replayed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--lengths", default="10000,100000")
    parser.add_argument("--robots", type=int, default=20)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {0, 1})
    # Warm the kernels outside the measurement.
    from services.mapper.service import MapperService
    from tests.unit.test_local_grids import observations

    MapperService().apply(observations("w", 50, 1))
    print(f"{'scans':>9} {'from the journal s':>18} {'rows':>9} {'from a snapshot s':>18} {'rows':>5}")
    for n in (int(v) for v in args.lengths.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            data = Path(tmp)
            t = time.monotonic()
            write_journal(data / "journal.sqlite3", n, args.robots)
            print(f"  journal of {n} scans written in {time.monotonic() - t:.1f} s", flush=True)
            cold, rows = restart(data, with_snapshot=False)
            warm, rows_after = restart(data, with_snapshot=True)
            print(f"{n:9d} {cold:18.1f} {rows:9d} {warm:18.2f} {rows_after:5d}", flush=True)


if __name__ == "__main__":
    main()
