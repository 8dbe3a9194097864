"""The multi-process topology on loopback: router, ingest, two mappers owning two maps, two api replicas.

Five simulated robots (three on map a, two on map b) stream through the router; the maps served by
the api replicas must equal, bit for bit, the maps ``sonarmap serve`` rebuilds from the same journal;
an api replica killed leaves the other answering; a mapper killed and restarted catches up from the
journal and serves the same bytes again. The ingest and a mapper restarted (SIGKILL and clean stops) load
their snapshots and catch up only what came after.
"""

from __future__ import annotations

import contextlib
import hashlib
import shutil
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import zenoh
from prometheus_client.parser import text_string_to_metric_families

from schemas.keys import KeySpace
from schemas.zenoh_conf import zenoh_config_json5
from services.runtime.transport import get_one
from tests.integration.procs import ROOT, RoleProcess, Topology, serving, wait_until

pytestmark = pytest.mark.integration

FLEETS = {"a": ("a", 3, "11"), "b": ("b", 2, "12")}  # map -> (robot prefix, robots, seed)
SCANS_PER_ROBOT = 150  # 15 simulated seconds at 10 Hz


def run_fleets(endpoint: str) -> None:
    procs = []
    for map_id, (prefix, robots, seed) in FLEETS.items():
        cmd = [sys.executable, "-m", "services.commands.cli", "sim", "--connect", endpoint, "--robots", str(robots),
               "--map-id", map_id, "--robot-prefix", prefix, "--duration", str(SCANS_PER_ROBOT / 10),
               "--speedup", "5", "--seed", seed]
        procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    for p in procs:
        out, _ = p.communicate(timeout=300)
        assert p.returncode == 0 and " 0 unacked, 0 refused" in out, out[-2000:]


def grid_digest(srv: RoleProcess, map_id: str) -> tuple[str, dict[str, str]]:
    status, headers, body = srv.get_bytes(f"/v1/maps/{map_id}/grid?format=npy")
    assert status == 200, body[:300]
    return hashlib.sha256(body).hexdigest(), headers


def settled(api: RoleProcess) -> bool:
    try:
        maps = {m["map_id"]: m for m in api.get_json("/v1/maps")["maps"]}
        health = api.get_json("/healthz")
    except OSError:
        return False
    want = {m: n * SCANS_PER_ROBOT for m, (_, n, _) in FLEETS.items()}
    return health["mapper_lag"] == 0 and {m: maps.get(m, {}).get("scans_integrated") for m in want} == want


def test_topology_matches_embedded_and_survives_replica_and_mapper_loss(tmp_path: Path) -> None:
    data = tmp_path / "data"
    with Topology(data, mappers={"m1": "a", "m2": "b"}) as topo:
        run_fleets(topo.endpoint)
        api1, api2 = topo.apis
        assert wait_until(lambda: settled(api1), 120), api1.get_json("/healthz")
        digests = {m: grid_digest(api1, m)[0] for m in FLEETS}
        # Both replicas serve the same bytes (they hold nothing: both ask the owning mapper).
        assert {m: grid_digest(api2, m)[0] for m in FLEETS} == digests
        robots = {r["robot_id"]: r for r in api2.get_json("/v1/robots")["robots"]}
        assert sorted(robots) == ["a1", "a2", "a3", "b1", "b2"]
        assert all(r["counts"]["accepted"] == SCANS_PER_ROBOT and r["pose_covariance"] for r in robots.values())
        status, headers, _ = api2.get_bytes("/v1/robots/a1/local-grid?format=npy")
        assert status == 200 and headers["x-map-id"] == "a"
        # /metrics through zenoh: the ingest's counters and both mappers' histograms, summed.
        status, _, body = api2.get_bytes("/metrics")
        samples = {(s.name, tuple(sorted(s.labels.items()))): s.value
                   for f in text_string_to_metric_families(body.decode()) for s in f.samples}
        assert samples[("sonarmap_scans_accepted_total", (("robot", "b2"),))] == SCANS_PER_ROBOT
        assert samples[("sonarmap_mapper_scan_seconds_count", ())] == 5 * SCANS_PER_ROBOT

        # One replica dies (SIGKILL): the other keeps answering.
        assert api1.proc is not None
        api1.proc.send_signal(signal.SIGKILL)
        api1.proc.wait(10)
        assert grid_digest(api2, "a")[0] == digests["a"]

        # The mapper of map a crashes and restarts: it catches up from the journal, same bytes.
        topo.restart_mapper("m1", hard=True)
        assert wait_until(lambda: settled(api2), 120)
        assert grid_digest(api2, "a")[0] == digests["a"]
        assert grid_digest(api2, "b")[0] == digests["b"]

    # Embedded mode on a copy of the same journal: the same maps, bit for bit.
    copy = tmp_path / "copy"
    shutil.copytree(data, copy)
    with serving(copy) as srv:
        assert wait_until(lambda: srv.get_json("/healthz")["mapper_lag"] == 0, 120)
        for map_id, digest in digests.items():
            status, _, body = srv.get_bytes(f"/v1/maps/{map_id}/grid?format=npy")
            assert status == 200 and hashlib.sha256(body).hexdigest() == digest, map_id


def _sim(endpoint: str, map_id: str, prefix: str, *, robots: int, scans: int, seed: str) -> None:
    cmd = [sys.executable, "-m", "services.commands.cli", "sim", "--connect", endpoint, "--robots", str(robots), "--map-id",
           map_id, "--robot-prefix", prefix, "--duration", str(scans / 10), "--speedup", "5", "--seed", seed]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0 and " 0 unacked, 0 refused" in out.stdout + out.stderr, (out.stdout + out.stderr)[-2000:]


def _integrated(api: RoleProcess, map_id: str) -> int:
    try:
        maps = {m["map_id"]: m for m in api.get_json("/v1/maps")["maps"]}
        lag = api.get_json("/healthz")["mapper_lag"]
    except OSError:
        return -1
    return int(maps.get(map_id, {}).get("scans_integrated", 0)) if lag == 0 else -1


def test_ingest_and_mapper_restart_from_their_snapshots_and_catch_up_only_the_rest(tmp_path: Path) -> None:
    data = tmp_path / "data"
    args = ["--snapshot-every", "0.5", "--snapshot-rows", "50"]
    # Not compacted (Topology's default): the end compares with a server rebuilding from the whole journal.
    with Topology(data, mappers={"m1": "*"}, apis=1, mapper_args=args, ingest_args=args) as topo:
        (api,) = topo.apis
        _sim(topo.endpoint, "a", "a", robots=2, scans=100, seed="21")
        assert wait_until(lambda: _integrated(api, "a") == 200, 120)
        snaps = data / "snapshots-m1"
        # Periodic snapshots (checked twice a second, once 50 more observations were applied) ...
        assert wait_until(lambda: any(snaps.glob("snapshot-*.pkl")), 60)
        assert 50 <= max(int(p.stem.split("-")[1]) for p in snaps.glob("snapshot-*.pkl")) <= 200
        # ... and one at a clean stop, which the next start loads.
        topo.restart_mapper("m1", hard=False)
        assert any("from a snapshot of 200 observations" in line for line in topo.mappers["m1"].lines), \
            topo.mappers["m1"].lines[-20:]  # fmt: skip
        # 30 more observations stay below --snapshot-rows: no newer snapshot holds them.
        _sim(topo.endpoint, "a", "c", robots=1, scans=30, seed="22")
        assert wait_until(lambda: _integrated(api, "a") == 230, 120)
        digest = grid_digest(api, "a")[0]
        assert max(p.name for p in snaps.glob("snapshot-*.pkl")) == f"snapshot-{200:012d}.pkl"

        # The ingest killed (SIGKILL): it loads its newest snapshot and replays only the journal rows after
        # it; the release numbering it rebuilds is the one the mapper's snapshot counts on.
        isnaps = data / "snapshots-ingest"
        assert wait_until(lambda: any(isnaps.glob("snapshot-*.pkl")), 60)
        topo.restart_ingest(hard=True)
        loaded = [line for line in topo.ingest.lines if "journal entries replayed" in line]
        assert loaded and "snapshot at journal position" in loaded[0], topo.ingest.lines[-20:]
        replayed = int(loaded[0].split(" loaded, ")[1].split()[0])
        assert replayed < 230 + 3  # not the whole journal (230 scans and 3 configs)

        # SIGKILL: the restarted mapper loads the snapshot of 200 and fetches only the last 30.
        topo.restart_mapper("m1", hard=True)
        assert any("from a snapshot of 200 observations" in line for line in topo.mappers["m1"].lines), \
            topo.mappers["m1"].lines[-20:]  # fmt: skip
        assert wait_until(lambda: _integrated(api, "a") == 230, 120)
        assert grid_digest(api, "a")[0] == digest

        # A clean stop snapshots everything; the next start has nothing to catch up.
        topo.restart_mapper("m1", hard=False)
        assert any("from a snapshot of 230 observations" in line for line in topo.mappers["m1"].lines)
        assert wait_until(lambda: _integrated(api, "a") == 230, 120)
        assert grid_digest(api, "a")[0] == digest

    # The same journal served by a server that never stopped: the same map, bit for bit.
    copy = tmp_path / "copy"
    shutil.copytree(data, copy)
    shutil.rmtree(copy / "snapshots-m1")
    with serving(copy) as srv:
        assert wait_until(lambda: srv.get_json("/healthz")["mapper_lag"] == 0, 120)
        status, _, body = srv.get_bytes("/v1/maps/a/grid?format=npy")
        assert status == 200 and hashlib.sha256(body).hexdigest() == digest


def _ingest_health(endpoint: str) -> dict[str, Any]:
    conf = zenoh.Config.from_json5(zenoh_config_json5("client", connect=[endpoint]))
    with zenoh.open(conf) as session:
        header, _ = get_one(session, KeySpace().ingest_query("health"), what="the ingest")
    return header


def _journal_rows(data: Path) -> int:
    with contextlib.closing(sqlite3.connect(f"file:{data / 'journal.sqlite3'}?mode=ro", uri=True)) as db:
        return int(db.execute("SELECT COUNT(*) FROM journal").fetchone()[0])


def test_ingest_compacts_its_journal_behind_the_mappers_snapshots(tmp_path: Path) -> None:
    data = tmp_path / "data"
    args = ["--snapshot-every", "0.5", "--snapshot-rows", "50"]
    with Topology(data, mappers={"m1": "a", "m2": "b"}, apis=1, mapper_args=args, ingest_args=args,
                  compact=True) as topo:
        (api,) = topo.apis
        _sim(topo.endpoint, "a", "a", robots=2, scans=100, seed="31")
        _sim(topo.endpoint, "b", "b", robots=1, scans=100, seed="32")
        assert wait_until(lambda: _integrated(api, "a") == 200 and _integrated(api, "b") == 100, 120)
        # Both mappers snapshot; the ingest hears their floors and drops the rows behind them.
        assert wait_until(lambda: any("journal compacted up to position" in line for line in topo.ingest.lines), 60), \
            topo.ingest.lines[-20:]  # fmt: skip
        assert _journal_rows(data) < 300  # 300 scans and 3 configs were journaled
        # The release log is trimmed with the journal; the release numbers stay where they were.
        health = _ingest_health(topo.endpoint)
        assert health["released"] == {"a": 200, "b": 100} and health["journal_compacted_to"] > 0, health
        assert health["release_entries"] < 300, health
        digests = {m: grid_digest(api, m)[0] for m in ("a", "b")}

        # A mapper killed after compaction restarts from its snapshot: nothing it needs was dropped.
        topo.restart_mapper("m1", hard=True)
        assert wait_until(lambda: _integrated(api, "a") == 200, 120)
        assert grid_digest(api, "a")[0] == digests["a"]
        # So does the ingest (its own snapshot is never compacted past).
        topo.restart_ingest(hard=True)
        _sim(topo.endpoint, "b", "c", robots=1, scans=20, seed="33")
        assert wait_until(lambda: _integrated(api, "b") == 120, 120)

        # A new mapper for map a without any snapshot cannot rebuild it from the compacted journal: it
        # says so (and from then on its floor of 0 holds compaction of map a back).
        fresh = RoleProcess("mapper", ["--zenoh-connect", topo.endpoint, "--maps", "a", "--node-id", "m3",
                                       "--data-dir", str(tmp_path / "m3")]).start()  # fmt: skip
        try:
            assert wait_until(lambda: any("compacted out of the journal" in line for line in fresh.lines), 60), \
                fresh.lines[-20:]  # fmt: skip
        finally:
            fresh.stop()
