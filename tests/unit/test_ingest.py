"""Ingest bookkeeping and journal: refusals, duplicates, watermark, release order, replay."""

from __future__ import annotations

import json
from pathlib import Path

from schemas.codec import encode
from schemas.wire import Pose2D, RejectReason, RobotConfig, Scan
from services.ingest.journal import Journal
from services.ingest.state import IngestState

CONFIG = RobotConfig(robot_id="r1", preset="p3dx16")


def scan_bytes(seq: int, *, epoch: int = 1, stamp: int | None = None, ranges: list[float | None] | None = None,
               robot_id: str = "r1") -> bytes:
    return encode(Scan(robot_id=robot_id, epoch=epoch, seq=seq, stamp_ns=1000 + seq if stamp is None else stamp,
                       odom=Pose2D(x_m=0.1 * seq, y_m=0.0, yaw_rad=0.0),
                       ranges_m=ranges if ranges is not None else [1.0] * 15 + [None]))


def run(state: IngestState, journal: Journal, messages: list[tuple[str, str, bytes]]):
    outcomes = [state.handle(r, k, p, 0.0) for r, k, p in messages]
    released = state.commit(journal.append(state.pending_entries))
    return outcomes, released


def test_unknown_robot_is_retryable_and_not_settled(tmp_path: Path) -> None:
    state, journal = IngestState(), Journal(tmp_path / "j.sqlite3")
    outcomes, released = run(state, journal, [("r1", "scan", scan_bytes(0))])
    assert outcomes[0].reject is not None and outcomes[0].reject.reason == RejectReason.UNKNOWN_ROBOT
    assert outcomes[0].reject.retry and not released
    outcomes, released = run(state, journal, [("r1", "config", encode(CONFIG)), ("r1", "scan", scan_bytes(0))])
    assert outcomes[1].reject is None and [o.scan.seq for o in released] == [0]


def test_every_bad_message_is_refused_and_good_ones_flow(tmp_path: Path) -> None:
    state, journal = IngestState(), Journal(tmp_path / "j.sqlite3")
    run(state, journal, [("r1", "config", encode(CONFIG))])
    bad = {
        RejectReason.MALFORMED_JSON: b"{oops",
        RejectReason.OVERSIZED: b" " * 70_000,
        RejectReason.WRONG_RANGE_COUNT: scan_bytes(1, ranges=[1.0] * 3),
        RejectReason.RANGE_OUT_OF_LIMITS: scan_bytes(2, ranges=[1.0] * 15 + [7.5]),
        RejectReason.ROBOT_ID_MISMATCH: scan_bytes(3, robot_id="r2"),
        RejectReason.NON_FINITE: json.dumps(json.loads(scan_bytes(4))).replace('"x_m": 0.4', '"x_m": NaN').encode(),
    }
    msgs = [("r1", "scan", scan_bytes(0))] + [("r1", "scan", p) for p in bad.values()] + [("r1", "scan", scan_bytes(5))]
    outcomes, released = run(state, journal, msgs)
    reasons = [o.reject.reason for o in outcomes if o.reject is not None]
    assert reasons == list(bad)
    # Refused-for-good seqs 2 and 4 are settled, so seq 5 is released after 0; 1 and 3 were refused
    # with readable seqs too (1) or not settled at all (3: the key and payload disagree).
    assert [o.scan.seq for o in released] == [0]
    rec = state.robots["r1"]
    assert rec.accepted == 2 and sum(rec.refused.values()) == len(bad)
    # seq 3 (robot id mismatch) was never settled: a correct resend of it releases 3..5 at once.
    _, released = run(state, journal, [("r1", "scan", scan_bytes(3))])
    assert [o.scan.seq for o in released] == [3, 5]
    assert rec.epochs[1].watermark == 5


def test_duplicates_dropped_and_out_of_order_released_in_seq_order(tmp_path: Path) -> None:
    state, journal = IngestState(), Journal(tmp_path / "j.sqlite3")
    msgs = [("r1", "config", encode(CONFIG))] + [("r1", "scan", scan_bytes(s)) for s in (2, 0, 0, 3, 1, 2)]
    _, released = run(state, journal, msgs)
    assert [o.scan.seq for o in released] == [0, 1, 2, 3]
    assert state.robots["r1"].duplicates == 2
    assert journal.count() == 5  # config + 4 scans


def test_time_backwards(tmp_path: Path) -> None:
    state, journal = IngestState(), Journal(tmp_path / "j.sqlite3")
    msgs = [("r1", "config", encode(CONFIG)), ("r1", "scan", scan_bytes(0, stamp=100)),
            ("r1", "scan", scan_bytes(2, stamp=300)), ("r1", "scan", scan_bytes(1, stamp=350)),
            ("r1", "scan", scan_bytes(3, stamp=250))]
    outcomes, released = run(state, journal, msgs)
    assert [o.reject.reason for o in outcomes if o.reject] == [RejectReason.TIME_BACKWARDS] * 2
    assert [o.scan.seq for o in released] == [0, 2]


def test_identical_config_not_journaled_twice(tmp_path: Path) -> None:
    state, journal = IngestState(), Journal(tmp_path / "j.sqlite3")
    run(state, journal, [("r1", "config", encode(CONFIG))] * 3)
    assert journal.count() == 1


def test_replay_rebuilds_same_state_and_release_order(tmp_path: Path) -> None:
    path = tmp_path / "j.sqlite3"
    state, journal = IngestState(), Journal(path)
    live: list[tuple[int, str, int]] = []
    batches = [
        [("r1", "config", encode(CONFIG)), ("r1", "scan", scan_bytes(1)), ("r1", "scan", scan_bytes(0))],
        [("r2", "config", encode(RobotConfig(robot_id="r2", preset="p3dx16"))),
         ("r2", "scan", scan_bytes(0, robot_id="r2")), ("r1", "scan", scan_bytes(2, ranges=[9.0] * 16))],
        [("r1", "scan", scan_bytes(3)), ("r2", "scan", scan_bytes(1, robot_id="r2"))],
    ]
    for batch in batches:
        _, released = run(state, journal, batch)
        live += [(o.jseq, o.robot_id, o.scan.seq) for o in released]
    journal.close()
    again = IngestState()
    replayed = []
    for entry in Journal(path).entries():
        replayed += [(o.jseq, o.robot_id, o.scan.seq) for o in again.replay(entry)]
    assert replayed == live
    assert again.robots["r1"].epochs[1].watermark == state.robots["r1"].epochs[1].watermark == 3
    # After the restart a resend is a duplicate.
    outcome = again.handle("r1", "scan", scan_bytes(1), 0.0)
    assert outcome.reject is None and outcome.slot is None and again.robots["r1"].duplicates == 1


def test_any_new_epoch_starts_a_boot_even_a_lower_one(tmp_path: Path) -> None:
    from services.ingest.state import MAX_EPOCHS

    state, journal = IngestState(), Journal(tmp_path / "j.sqlite3")
    run(state, journal, [("r1", "config", encode(CONFIG))])
    _, released = run(state, journal, [("r1", "scan", scan_bytes(k, epoch=1_000)) for k in range(3)])
    assert len(released) == 3
    # The robot's clock went back: a lower epoch is a new boot, not stale, and is the one shown.
    outcomes, released = run(state, journal, [("r1", "scan", scan_bytes(0, epoch=5))])
    assert outcomes[0].reject is None and [o.scan.epoch for o in released] == [5]
    assert state.robots["r1"].newest_epoch == 5 and state.robots["r1"].last_scan.epoch == 5
    # A late resend of the previous boot still settles (as a duplicate) and does not change the current one.
    outcomes, _ = run(state, journal, [("r1", "scan", scan_bytes(2, epoch=1_000))])
    assert outcomes[0].ack_epoch == 1_000 and state.robots["r1"].newest_epoch == 5
    run(state, journal, [("r1", "scan", scan_bytes(0, epoch=10 + k)) for k in range(MAX_EPOCHS)])
    outcomes, _ = run(state, journal, [("r1", "scan", scan_bytes(3, epoch=1_000))])  # retired by 8 newer boots
    assert outcomes[0].reject is not None and outcomes[0].reject.reason == RejectReason.STALE_EPOCH
    assert not outcomes[0].reject.settled
    again = IngestState()  # the journal replays to the same state
    for entry in journal.entries():
        again.replay(entry)
    assert again.robots["r1"].newest_epoch == state.robots["r1"].newest_epoch == 10 + MAX_EPOCHS - 1
    assert again.robots["r1"].retired == state.robots["r1"].retired


def test_two_sources_under_one_id_are_noticed_once_and_a_reboot_is_not(tmp_path: Path) -> None:
    state, journal = IngestState(), Journal(tmp_path / "j.sqlite3")
    run(state, journal, [("r1", "config", encode(CONFIG))])
    # A reboot: epoch 1 ends, epoch 2 begins, two in-flight scans of epoch 1 arrive late.
    reboot = [("r1", "scan", scan_bytes(k, epoch=1)) for k in range(20)]
    reboot += [("r1", "scan", scan_bytes(k, epoch=2)) for k in range(3)] + [("r1", "scan", scan_bytes(20, epoch=1))]
    reboot += [("r1", "scan", scan_bytes(k, epoch=2)) for k in range(3, 20)]
    outcomes, _ = run(state, journal, reboot)
    assert not any(o.conflict for o in outcomes) and state.robots["r1"].watch.conflict is None
    # Two robots started with the same id: their epochs interleave.
    twins = [("r1", "scan", scan_bytes(k, epoch=e)) for k in range(20, 40) for e in (2, 3)]
    outcomes, _ = run(state, journal, twins)
    raised = [o.conflict for o in outcomes if o.conflict is not None]
    assert len(raised) == 1 and raised[0].reason == "alternating_epochs"  # once, not per message
    assert "epochs" in raised[0].detail


def test_two_configs_replacing_each_other_are_noticed(tmp_path: Path) -> None:
    state, journal = IngestState(), Journal(tmp_path / "j.sqlite3")
    a, b = encode(CONFIG), encode(RobotConfig(robot_id="r1", preset="ring24"))
    outcomes, _ = run(state, journal, [("r1", "config", a), ("r1", "config", b)])  # a real reconfiguration
    assert not any(o.conflict for o in outcomes)
    outcomes, _ = run(state, journal, [("r1", "config", c) for _ in range(10) for c in (a, b)])
    raised = [o.conflict for o in outcomes if o.conflict is not None]
    assert len(raised) == 1 and raised[0].reason == "alternating_configs"


def test_a_refused_scan_starts_no_epoch_so_replay_keeps_the_same_epochs(tmp_path: Path) -> None:
    from services.ingest.state import MAX_EPOCHS, MAX_SEQ_AHEAD

    state, journal = IngestState(), Journal(tmp_path / "j.sqlite3")
    run(state, journal, [("r1", "config", encode(CONFIG)), ("r1", "scan", scan_bytes(0, epoch=1))])
    far = [("r1", "scan", scan_bytes(MAX_SEQ_AHEAD + 5, epoch=100 + k)) for k in range(MAX_EPOCHS)]
    far += [("r1", "scan", scan_bytes(MAX_SEQ_AHEAD + 5, epoch=200, ranges=[1.0] * 3))]  # refused twice over
    outcomes, _ = run(state, journal, far)
    assert all(o.reject is not None and o.slot is None for o in outcomes)
    assert list(state.robots["r1"].epochs) == [1] and state.robots["r1"].retired == ()
    again = IngestState()
    for entry in journal.entries():
        again.replay(entry)
    assert list(again.robots["r1"].epochs) == list(state.robots["r1"].epochs)


def test_journal_batches_of_every_size_keep_their_rows_and_order(tmp_path: Path) -> None:
    """Journal.append writes a batch in groups of rows per statement (powers of two): batches of 1 to 200
    entries (configs without epoch and seq among them), each read back in order with its jseq, robot, kind,
    epoch, seq and payload, after reopening the file."""
    from services.ingest.journal import Journal, PendingEntry

    journal = Journal(tmp_path / "j.sqlite3")
    expected = []
    for size in (1, 2, 3, 7, 64, 65, 127, 200):
        entries = [PendingEntry(f"r{k % 5}", "scan" if k % 3 else "refused", 1 + k % 2, len(expected) + k,
                                bytes([size % 256, k % 256]) * (k + 1)) if k % 7
                   else PendingEntry(f"r{k % 5}", "config", None, None, b"{}") for k in range(size)]
        jseqs = journal.append(entries)
        assert jseqs == list(range(len(expected) + 1, len(expected) + size + 1))
        expected += [(j, e.robot_id, e.kind, e.epoch, e.seq, e.payload) for j, e in zip(jseqs, entries, strict=True)]
    journal.close()
    again = Journal(tmp_path / "j.sqlite3")
    got = [(e.jseq, e.robot_id, e.kind, e.epoch, e.seq, e.payload) for e in again.entries()]
    assert got == expected and again.last_jseq == len(expected)
    again.close()
