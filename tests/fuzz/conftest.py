"""The fuzz tests' API backend: the embedded server's services, rebuilt from a journal of two robots."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from clients.sim.robot import SimRobot
from schemas.codec import encode
from schemas.keys import KeySpace
from schemas.zenoh_conf import zenoh_config_json5
from services.embedded.backend import EmbeddedBackend
from services.ingest.journal import Journal, PendingEntry
from services.ingest.service import IngestService
from services.mapper.service import MapperService

MAP_ID = "lab"
ROBOT_IDS = ("r1", "r2")
SCANS_PER_ROBOT = 60


def _journal_of_two_robots(path: Path) -> Journal:
    journal = Journal(path)
    entries = []
    for k, robot_id in enumerate(ROBOT_IDS):
        sim = SimRobot(robot_id, "room", route=k, sensors="p3dx16", map_id=MAP_ID, seed=k + 1)
        entries.append(PendingEntry(robot_id, "config", None, None, encode(sim.config())))
        for _ in range(SCANS_PER_ROBOT):
            scan = sim.next_scan()
            entries.append(PendingEntry(robot_id, "scan", scan.epoch, scan.seq, encode(scan)))
    journal.append(entries)
    return journal


@pytest.fixture(scope="session")
def embedded_backend(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmbeddedBackend]:
    """MapperService + IngestService as ``sonarmap serve`` has them; the ingest's zenoh peer session
    listens nowhere and scouts nothing (the journal replay is the only input)."""
    journal = _journal_of_two_robots(tmp_path_factory.mktemp("fuzz-api") / "journal.sqlite3")
    mapper = MapperService()
    with zenoh.open(zenoh.Config.from_json5(zenoh_config_json5("peer"))) as session:
        ingest = IngestService(session, KeySpace(), journal, mapper.apply)
        assert ingest.replay() == len(ROBOT_IDS) * (SCANS_PER_ROBOT + 1)
        assert mapper.map_ids() == [MAP_ID]
        assert mapper.get_map(MAP_ID).scans_integrated == len(ROBOT_IDS) * SCANS_PER_ROBOT
        yield EmbeddedBackend(mapper, ingest)
    journal.close()
