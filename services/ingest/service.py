"""The ingest service: zenoh subscriptions -> validation -> journal commit -> acks, rejects, mapper.

Zenoh callbacks only hand samples to a queue bounded in bytes with a fair share per robot (they
never block and never call zenoh; services/ingest/fair_queue.py). One worker thread drains the queue
in batches, one message of each robot in turn: it validates every message (IngestState), appends the
batch to the journal in one transaction, commits, and only then publishes acks and rejects and hands
the released observations to the mapper sink, in journal order. A message the queue had no room for
is answered ``overloaded`` (retry) by the worker, at most once per robot every ``overload_notice_s``,
and counted; refusals are logged once per (robot, reason), then summed every few seconds.
"""

from __future__ import annotations

import logging
import pickle
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from schemas.api import IdConflict, IngestCounts, PoseOut, RobotState
from schemas.codec import encode
from schemas.keys import KeySpace
from schemas.wire import MAX_PAYLOAD_BYTES, Ack, Reject, RejectReason
from services.ingest.fair_queue import FairQueue, Queued
from services.ingest.journal import Journal
from services.ingest.refusal_log import RefusalLog
from services.ingest.state import IngestState, Outcome
from services.ingest.takeover import TakeoverWatch
from services.runtime.observation import Observation
from services.runtime.snapshot_store import loads as snapshot_loads

log = logging.getLogger("sonarmap.ingest")

ObservationSink = Callable[[list[Observation]], None]
# Samples the receiver takes without waiting, at most, before it waits on its channel again.
RECEIVE_BURST = 256
# After the first sample of a burst, the receiver waits this long (without the GIL) for the rest to arrive: at
# 3,000 scans/s it then takes some six at a time. A sample waits at most this long for the receiver.
RECEIVE_PAUSE_S = 0.002


@dataclass(frozen=True)
class IngestSettings:
    # Payload bytes queued at most (bench/bench_flood.py: a flooding robot cannot grow memory past it).
    queue_capacity_bytes: int = 64 * 1024 * 1024
    # A robot's share of the queue never drops below this, however many robots have something queued.
    robot_floor_bytes: int = 1024 * 1024
    batch_max: int = 4096
    # A batch stops taking messages past this many payload bytes, so one batch of a flooder's large
    # messages does not hold back the next turn of everyone else.
    batch_max_bytes: int = 2 * 1024 * 1024
    # And this many messages of one robot: the others' acks wait for at most this much of a flooder's work.
    batch_max_per_robot: int = 256
    # At most one ``overloaded`` reject per robot this often (the robot resends what is unacked anyway).
    overload_notice_s: float = 0.5
    refusal_summary_s: float = 5.0
    # A robot silent this long is logged as gone (robot clients also hold a liveliness token).
    silent_after_s: float = 15.0
    # Samples zenoh holds for the receiver thread (configs and scans) before its network threads wait (and TCP
    # pushes back on the robots): the receiver drains it every RECEIVE_PAUSE_S, so it fills only while it
    # waits for the GIL. At most 32 MiB of valid payloads (512 x MAX_PAYLOAD_BYTES).
    receive_channel: int = 512


def overloaded_reject(robot_id: str, n: int, share_bytes: int) -> Reject:
    """The one reject for ``n`` messages the queue had no room for (none read, none settled)."""
    return Reject(robot_id=robot_id, reason=RejectReason.OVERLOADED, retry=True, settled=False,
                  detail=f"{n} messages not taken: the ingest queue holds this robot's share ({share_bytes} "
                  "bytes); they are not settled: resend what the ack does not cover, more slowly")


class IngestService:
    def __init__(
        self, session: zenoh.Session, keys: KeySpace, journal: Journal, sink: ObservationSink,
        settings: IngestSettings | None = None,
    ) -> None:
        self._session = session
        self._keys = keys
        self._journal = journal
        self._sink = sink
        self._settings = settings or IngestSettings()
        self._state = IngestState()
        self._lock = threading.Lock()
        cfg = self._settings
        self._queue = FairQueue(cfg.queue_capacity_bytes, cfg.robot_floor_bytes)
        self.refusals = RefusalLog(log, cfg.refusal_summary_s)
        # Filled by the zenoh callbacks (under _overload_lock only): refused for lack of room, per robot.
        self._overload_lock = threading.Lock()
        self._overload_pending: dict[str, int] = {}
        self._overload_noticed: dict[str, float] = {}
        self._dropped_ids = 0
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._receiver: threading.Thread | None = None
        self._subscribers: list[object] = []
        self._overloaded = 0
        # Set when a journal write failed: nothing more is acked until an operator restarts.
        self.failed = False
        self._present: set[str] = set()
        # Held for each batch (journal commit, acks, release): a snapshot holds it to find no batch
        # half done.
        self.batch_lock = threading.Lock()

    # ------------------------------------------------------------------ lifecycle

    def replay(self, progress: Callable[[int, int], None] | None = None, after_jseq: int = 0) -> int:
        """Rebuild ingest state from the journal (rows after ``after_jseq``, on top of a restored
        snapshot) and feed the released scans to the sink, in order."""
        total = self._journal.last_jseq - after_jseq
        done = 0
        chunk: list[Observation] = []
        with self._lock:
            for entry in self._journal.entries(after_jseq):
                chunk.extend(self._state.replay(entry))
                done += 1
                if len(chunk) >= 1024:
                    self._sink(chunk)
                    chunk = []
                if progress is not None and done % 1_000 == 0:
                    progress(done, total)
        if chunk:
            self._sink(chunk)
        if progress is not None:
            progress(done, total)
        return done

    def start(self) -> None:
        # Configs and scans come through one zenoh channel, drained by a thread of our own: a Python callback
        # would take the GIL from zenoh's network threads once per message, and each take makes the ingest
        # and mapper threads hand it over (docs/performance.md, "Receiving"). One subscriber for both kinds,
        # so a robot's config and scans reach the fair queue in the order they arrived (a scan sent after a
        # new config is checked against it). Remote samples only: this session's own acks and rejects match
        # the wildcard too.
        sub = self._session.declare_subscriber(self._keys.all_robot_keys(),
                                               zenoh.handlers.FifoChannel(self._settings.receive_channel),
                                               allowed_origin=zenoh.Locality.REMOTE)
        self._subscribers.append(sub)
        self._receiver = threading.Thread(target=self._receive, args=(sub.handler,), name="ingest-receive",
                                          daemon=True)
        self._receiver.start()
        alive = self._session.liveliness().declare_subscriber(
            self._keys.all_robots("alive"), self._on_alive, history=True
        )
        self._subscribers.append(alive)
        self._worker = threading.Thread(target=self._run, name="ingest", daemon=True)
        self._worker.start()

    def stop(self) -> None:
        for sub in self._subscribers:
            sub.undeclare()  # type: ignore[attr-defined]
        self._subscribers.clear()
        if self._receiver is not None:  # undeclaring closed its channel: it returns
            self._receiver.join(timeout=10.0)
            self._receiver = None
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=10.0)

    # ------------------------------------------------------------------ receiving (no blocking)

    def _receive(self, channel: zenoh.handlers.Handler[zenoh.Sample]) -> None:
        """The subscriber's samples into the fair queue, until its channel closes. Wait for a sample without
        the GIL and queue it; sleep RECEIVE_PAUSE_S (without the GIL) while the burst gathers; then queue what
        has arrived, without waiting (at most RECEIVE_BURST). So the GIL is taken once a burst, not once a
        message. Only the channel's own ZError (closed by undeclaring, at stop) ends the thread."""
        while True:
            try:
                first = channel.recv()
            except zenoh.ZError:
                return  # the channel is empty and closed
            self._queue_sample(first)
            time.sleep(RECEIVE_PAUSE_S)
            for _ in range(RECEIVE_BURST):
                try:
                    sample = channel.try_recv()
                except zenoh.ZError:
                    return
                if sample is None:
                    break
                self._queue_sample(sample)

    def _queue_sample(self, sample: zenoh.Sample) -> None:
        try:
            key = str(sample.key_expr)
            # The wildcard also matches what robots do not publish to us (acks and rejects of another server,
            # odom): not the ingest's business, as when it subscribed to the two kinds apart.
            if key.endswith(("/config", "/scan")):
                self._on_sample(sample, key)
        except Exception:  # one bad sample must not stop the others (it is not acked: the robot resends it)
            log.exception("ingest receiver failed on a sample; it goes on with the next")

    def _on_sample(self, sample: zenoh.Sample, key: str) -> None:
        parsed = self._keys.parse_robot_key(key)
        if parsed is None:
            # A robot id outside the documented pattern: no reply is possible (no valid key to answer on).
            self._dropped_ids += 1
            self.refusals.refused("(invalid id)", "invalid_robot_id", f"key {key[:120]!r} names no valid robot id")
            return
        robot_id, kind = parsed
        size = len(sample.payload)
        # An oversized payload is refused by the worker without its bytes ever being queued.
        payload = sample.payload.to_bytes() if size <= MAX_PAYLOAD_BYTES else None
        if not self._queue.put(Queued(robot_id, kind, payload, size)):
            # Not acked, so the robot sends it again; the worker answers overloaded and counts it.
            with self._overload_lock:
                self._overload_pending[robot_id] = self._overload_pending.get(robot_id, 0) + 1

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parsed = self._keys.parse_robot_key(str(sample.key_expr))
        if parsed is None:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            log.info("robot %s joined", parsed[0], extra={"robot_id": parsed[0]})
            self._present.add(parsed[0])
        else:
            log.info("robot %s left", parsed[0], extra={"robot_id": parsed[0]})
            self._present.discard(parsed[0])

    # ------------------------------------------------------------------ worker

    def _run(self) -> None:
        cfg = self._settings
        while not self._stop.is_set():
            batch = self._queue.get_batch(cfg.batch_max, cfg.batch_max_bytes, timeout_s=0.1,
                                          max_per_robot=cfg.batch_max_per_robot)
            try:
                if batch:
                    self._process(batch)
                self._notify_overloaded()
                self.refusals.flush()
            except Exception:
                # A journal failure (disk full, I/O error) must not be acked; stop taking input so the
                # robots keep their outboxes, and let the operator restart.
                log.exception("ingest batch failed; ingest stops accepting scans")
                self.failed = True
                self._stop.set()
        self.refusals.flush(force=True)

    def _notify_overloaded(self) -> None:
        with self._overload_lock:
            if not self._overload_pending:
                return
            pending, self._overload_pending = self._overload_pending, {}
        now = time.monotonic()
        for robot_id, n in pending.items():
            with self._lock:
                self._state.count_overloaded(robot_id, n)
            self._overloaded += n
            share = self._queue.share_bytes(robot_id)
            self.refusals.refused(robot_id, RejectReason.OVERLOADED.value,
                                  f"the ingest queue holds this robot's share ({share} bytes)", count=n)
            if now - self._overload_noticed.get(robot_id, -1e9) < self._settings.overload_notice_s:
                continue
            if len(self._overload_noticed) > 100_000:  # bounded however many ids flood: forget them all
                self._overload_noticed.clear()
            self._overload_noticed[robot_id] = now
            reject = overloaded_reject(robot_id, n, share)
            self._session.put(self._keys.robot(robot_id, "reject"), encode(reject))

    def _process(self, batch: list[Queued]) -> None:
        with self.batch_lock:
            self._process_batch(batch)

    def _process_batch(self, batch: list[Queued]) -> None:
        now = time.time()
        with self._lock:
            outcomes = [self._state.handle(q.robot_id, q.kind, q.payload, now) if q.payload is not None
                        else self._state.refuse_oversized(q.robot_id, q.size_bytes) for q in batch]
            entries = self._state.pending_entries
        jseqs = self._journal.append(entries)  # commit (fsync) before any ack
        with self._lock:
            released = self._state.commit(jseqs)
            acks = self._acks(outcomes)
        for outcome in outcomes:
            if outcome.conflict is not None:
                c = outcome.conflict
                log.warning("robot id %s is used by two sources: %s. Both are mapped as one robot (their scans mix "
                            "in one map and pose); give each robot its own id (logged once)", outcome.robot_id,
                            c.detail, extra={"robot_id": outcome.robot_id, "id_conflict": c.reason})
            if outcome.reject is not None:
                self._log_reject(outcome)
                self._session.put(self._keys.robot(outcome.robot_id, "reject"), encode(outcome.reject))
        for robot_id, ack in acks:
            self._session.put(self._keys.robot(robot_id, "ack"), encode(ack))
        if released:
            self._sink(released)

    def _acks(self, outcomes: list[Outcome]) -> list[tuple[str, Ack]]:
        wanted: set[tuple[str, int]] = {(o.robot_id, o.ack_epoch) for o in outcomes if o.ack_epoch is not None}
        out = []
        for robot_id, epoch in sorted(wanted):
            progress = self._state.robots[robot_id].epochs.get(epoch)
            if progress is not None:
                out.append((robot_id, Ack(robot_id=robot_id, epoch=epoch, acked_seq=progress.watermark)))
        return out

    def _log_reject(self, outcome: Outcome) -> None:
        reject = outcome.reject
        assert reject is not None
        # unknown_robot is the normal first exchange of a robot that sent scans before its config.
        self.refusals.refused(outcome.robot_id, reject.reason.value, f"seq={reject.seq}: {reject.detail}",
                              quiet=reject.reason == RejectReason.UNKNOWN_ROBOT)

    # ------------------------------------------------------------------ snapshots

    def snapshot_bytes(self) -> bytes:
        """The validation state (watermarks, configs, counts), pickled; hold batch_lock."""
        with self._lock:
            return pickle.dumps(self._state, protocol=5)

    def restore_bytes(self, data: bytes) -> None:
        with self._lock:
            self._state = snapshot_loads(data)  # our own snapshot file, never input from the network

    # ------------------------------------------------------------------ views for the api

    def totals(self) -> dict[str, int]:
        with self._lock:
            out = dict(self._state.totals)
        out["overloaded"] = self._overloaded
        out["queued"] = self._queue.queued
        out["queued_bytes"] = self._queue.queued_bytes
        out["dropped_invalid_id"] = self._dropped_ids
        return out

    @property
    def journal_jseq(self) -> int:
        return self._journal.last_jseq

    def robot_ids(self) -> list[str]:
        with self._lock:
            return sorted(self._state.robots)

    def robot_state(self, robot_id: str) -> RobotState | None:
        with self._lock:
            rec = self._state.robots.get(robot_id)
            if rec is None:
                return None
            epoch = rec.newest_epoch
            progress = rec.epochs.get(epoch) if epoch is not None else None
            last = rec.last_scan
            return RobotState(
                robot_id=rec.robot_id,
                map_id=rec.config.map_id if rec.config else None,
                sensors=len(rec.config.sensors) if rec.config else 0,
                epoch=epoch,
                last_seq=last.seq if last is not None and last.epoch == epoch else None,
                acked_seq=progress.watermark if progress is not None else None,
                last_stamp_ns=last.stamp_ns if last is not None else None,
                last_pose=PoseOut(x_m=last.odom.x_m, y_m=last.odom.y_m, yaw_rad=last.odom.yaw_rad)
                if last is not None else None,
                last_seen_unix_s=rec.last_seen_unix_s,
                counts=IngestCounts(accepted=rec.accepted, duplicates=rec.duplicates, refused=dict(rec.refused),
                                    overloaded=getattr(rec, "overloaded", 0)),  # older snapshots lack it
                id_conflict=_conflict(rec.watch),
                footprint_radius_m=rec.config.footprint_radius_m if rec.config else None,
            )


def _conflict(watch: TakeoverWatch | None) -> IdConflict | None:
    c = watch.conflict if watch is not None else None
    if c is None:
        return None
    return IdConflict.model_validate({"reason": c.reason, "since_unix_s": c.since_unix_s, "detail": c.detail})
