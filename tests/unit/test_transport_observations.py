"""Observation batches between the ingest and mapper roles (services/runtime/transport.py): what goes in comes out."""

from __future__ import annotations

from clients.sim.robot import SimRobot
from schemas.codec import encode
from services.runtime.observation import Observation
from services.runtime.transport import decode_observations, encode_observations, observation_blobs


def test_a_batch_round_trips_and_forwards_the_journaled_scan_json_unchanged() -> None:
    sim = SimRobot("r1", "room", sensors="p3dx16", map_id="m", seed=3)
    config = sim.config()
    scans = [sim.next_scan() for _ in range(5)]
    # As the ingest releases them: with the wire bytes the robot sent (here with extra whitespace, which a
    # re-encode would not keep), and one without (an observation built in-process).
    wire = [b" " + encode(s) for s in scans]
    obs = [Observation(k + 1, "r1", "m", config, s, wire[k] if k < 4 else None) for k, s in enumerate(scans)]
    cache: dict = {}
    items = [observation_blobs(o, cache) for o in obs]
    assert [blob for _, _, blob in items[:4]] == wire[:4]
    assert items[4][2] == encode(scans[4])
    batch = decode_observations(encode_observations("m", 7, items), {})
    assert batch.map_id == "m" and batch.first_rseq == 7
    assert [o.scan for o in batch.observations] == scans
    assert [o.jseq for o in batch.observations] == [1, 2, 3, 4, 5]
    assert all(o.config == config for o in batch.observations)
