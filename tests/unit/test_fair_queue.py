"""The ingest queue bounded in bytes with a fair share per robot, and refusals summed in the log."""

from __future__ import annotations

import logging

import pytest

from services.ingest.fair_queue import ENTRY_OVERHEAD_BYTES, FairQueue, Queued
from services.ingest.refusal_log import RefusalLog


def item(robot: str, n_bytes: int = 1000, seq: int = 0) -> Queued:
    payload = seq.to_bytes(4, "big") + b"x" * (n_bytes - 4)
    return Queued(robot, "scan", payload, n_bytes)


def test_a_flooding_robot_gets_its_share_and_the_others_still_get_in() -> None:
    cost = 1000 + ENTRY_OVERHEAD_BYTES
    q = FairQueue(capacity_bytes=120 * cost, robot_floor_bytes=10 * cost)
    taken = sum(q.put(item("flood", seq=k)) for k in range(1000))
    assert taken == 60  # alone, it may hold half the queue: the next robot always finds room
    assert all(q.put(item(f"honest{k}")) for k in range(10))
    assert sum(q.put(item("flood")) for _ in range(100)) == 0  # over its share (now a twelfth)
    q.get_batch(70, 10**9, timeout_s=0)  # the worker drains, one of each robot in turn
    assert q.queued == 0 and q.queued_bytes == 0
    assert sum(q.put(item("flood")) for _ in range(1000)) == 60
    assert q.queued_bytes <= 120 * cost


def test_batches_take_robots_in_turn_and_keep_each_robots_order() -> None:
    q = FairQueue(capacity_bytes=10**9, robot_floor_bytes=10**6)
    for k in range(100):
        q.put(item("flood", seq=k))
    for k in range(3):
        q.put(item("a", seq=k))
    q.put(item("b", seq=0))
    batch = q.get_batch(8, 10**9, timeout_s=0)
    assert [i.robot_id for i in batch] == ["flood", "a", "b", "flood", "a", "flood", "a", "flood"]
    seqs = [int.from_bytes(i.payload[:4], "big") for i in batch if i.robot_id == "flood" and i.payload]
    assert seqs == [0, 1, 2, 3]
    assert len(q.get_batch(1000, 4 * 1000, timeout_s=0)) == 4  # stops once past max_bytes (with overheads)
    assert q.get_batch(10, 10, timeout_s=0.01) != []  # what is left
    q.get_batch(1000, 10**9, timeout_s=0)
    assert q.queued == 0 and q.queued_bytes == 0 and q.get_batch(10, 10**9, timeout_s=0.01) == []


def test_a_batch_takes_at_most_max_per_robot_of_one_robot() -> None:
    q = FairQueue(capacity_bytes=10**9, robot_floor_bytes=10**6)
    for k in range(100):
        q.put(item("flood", seq=k))
    q.put(item("a"))
    batch = q.get_batch(1000, 10**9, timeout_s=0, max_per_robot=10)
    assert [i.robot_id for i in batch].count("flood") == 10 and len(batch) == 11
    q.put(item("a"))
    batch = q.get_batch(1000, 10**9, timeout_s=0, max_per_robot=10)
    assert [i.robot_id for i in batch] == ["flood", "a", *["flood"] * 9]  # the flooder's turn came again


def test_oversized_payloads_cost_only_their_entry() -> None:
    q = FairQueue(capacity_bytes=10 * ENTRY_OVERHEAD_BYTES, robot_floor_bytes=ENTRY_OVERHEAD_BYTES)
    assert sum(q.put(Queued("r", "scan", None, 10**7)) for _ in range(20)) == 5  # half of 10 entries


def test_refusals_are_logged_once_then_summed(caplog: pytest.LogCaptureFixture) -> None:
    log = logging.getLogger("test.refusals")
    refusals = RefusalLog(log, every_s=3600.0)
    with caplog.at_level(logging.WARNING, logger="test.refusals"):
        for _ in range(31_000):
            refusals.refused("flood", "invalid_field", "padding: extra inputs are not permitted")
        refusals.refused("r2", "time_backwards", "stamp", count=3)
        refusals.refused("r3", "unknown_robot", "no config", quiet=True)
        assert refusals.flush() is None  # not due yet
        line = refusals.flush(force=True)
    assert len(caplog.records) == 3  # the first of each (robot, reason), then one summary
    assert line is not None and "refused 31004 messages" in line
    assert "flood invalid_field x31000" in line and "r2 time_backwards x3" in line and "r3 unknown_robot x1" in line
    assert refusals.flush(force=True) is None


def test_refusal_log_memory_is_bounded() -> None:
    refusals = RefusalLog(logging.getLogger("test.refusals"), every_s=3600.0, max_pairs=10)
    for k in range(1000):
        refusals.refused(f"r{k}", "invalid_field", "x", quiet=True)
    line = refusals.flush(force=True)
    assert line is not None and "_other invalid_field x990" in line
