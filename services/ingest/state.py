"""Ingest bookkeeping without I/O: validation against the robot's config, de-duplication, the seq
watermark per (robot, epoch), and the release of scans to the mapper in seq order.

The live path (``handle`` for each message, then ``commit`` with the journal positions) and the
replay path (``replay`` for each journal row) share the same settlement code, so a restart rebuilds
the same watermarks and releases the same observations in the same order.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

from schemas.codec import decode
from schemas.errors import WireError
from schemas.wire import MAX_PAYLOAD_BYTES, Reject, RejectReason, RobotConfig, Scan
from services.ingest.journal import JournalEntry, PendingEntry
from services.ingest.takeover import Conflict, TakeoverWatch
from services.runtime.observation import Observation

# A robot may run this far ahead of its watermark; beyond, scans are refused with retry (memory bound).
MAX_SEQ_AHEAD = 100_000
# Epochs remembered per robot (the most recently started); a scan of an epoch dropped from them is
# refused as stale (up to MAX_RETIRED dropped epochs are remembered; any other epoch starts a new boot).
MAX_EPOCHS = 8
MAX_RETIRED = 1024
# Robots whose refusals are counted individually; more unknown ids are pooled under OVERFLOW_ID.
MAX_ROBOTS = 100_000
OVERFLOW_ID = "_other"


@dataclass
class _Slot:
    """A journal entry of the current batch; its jseq is known once the batch is committed."""

    entry: PendingEntry
    jseq: int = 0


@dataclass
class _Held:
    slot: _Slot
    config: RobotConfig
    scan: Scan


@dataclass
class EpochProgress:
    watermark: int = -1
    watermark_stamp_ns: int | None = None
    # seq > watermark that are settled -> stamp (None for a refused scan)
    settled: dict[int, int | None] = field(default_factory=dict)
    held: dict[int, _Held] = field(default_factory=dict)

    def is_settled(self, seq: int) -> bool:
        return seq <= self.watermark or seq in self.settled

    def stamp_bounds(self, seq: int) -> tuple[int | None, int | None]:
        """Stamps of the nearest accepted scans below and above an unsettled seq (None: no such scan)."""
        lower_seq, lower = self.watermark, self.watermark_stamp_ns
        upper_seq, upper = None, None
        for s, stamp in self.settled.items():
            if stamp is None:
                continue
            if lower_seq < s < seq:
                lower_seq, lower = s, stamp
            elif s > seq and (upper_seq is None or s < upper_seq):
                upper_seq, upper = s, stamp
        return lower, upper


@dataclass
class RobotRecord:
    robot_id: str
    config: RobotConfig | None = None
    config_payload: bytes | None = None
    epochs: dict[int, EpochProgress] = field(default_factory=dict)  # in the order they started
    retired: tuple[int, ...] = ()  # epochs dropped from ``epochs``, the latest last
    accepted: int = 0
    duplicates: int = 0
    refused: Counter[str] = field(default_factory=Counter)
    overloaded: int = 0
    last_scan: Scan | None = None
    last_seen_unix_s: float | None = None
    watch: TakeoverWatch | None = None  # made at the first scan or config change (older snapshots lack it)

    def takeover(self) -> TakeoverWatch:
        if self.watch is None:
            self.watch = TakeoverWatch()
        return self.watch

    @property
    def newest_epoch(self) -> int | None:
        """The epoch started last (the robot's current boot), whatever its number."""
        return next(reversed(self.epochs)) if self.epochs else None


@dataclass
class Outcome:
    """What the service must do for one message once the batch is committed."""

    robot_id: str
    reject: Reject | None = None
    ack_epoch: int | None = None  # publish the watermark of this epoch
    slot: _Slot | None = None
    conflict: Conflict | None = None  # two sources under this robot id, first seen now: log it


class IngestState:
    def __init__(self) -> None:
        self.robots: dict[str, RobotRecord] = {}
        self.totals: Counter[str] = Counter()
        self._slots: list[_Slot] = []
        self._released: list[_Held] = []

    # ------------------------------------------------------------------ records and counting

    def record(self, robot_id: str) -> RobotRecord:
        rec = self.robots.get(robot_id)
        if rec is None:
            if len(self.robots) >= MAX_ROBOTS:
                robot_id = OVERFLOW_ID
                rec = self.robots.get(robot_id)
            if rec is None:
                rec = self.robots[robot_id] = RobotRecord(robot_id)
        return rec

    def _refuse(
        self, robot_id: str, reason: RejectReason, detail: str, *, epoch: int | None, seq: int | None,
        retry: bool = False,
    ) -> Outcome:
        rec = self.record(robot_id)
        rec.refused[reason.value] += 1
        self.totals[f"refused.{reason.value}"] += 1
        self.totals["refused"] += 1
        reject = Reject(robot_id=rec.robot_id, epoch=epoch, seq=seq, reason=reason, detail=detail, retry=retry)
        return Outcome(robot_id, reject=reject)

    def count_overloaded(self, robot_id: str, n: int) -> None:
        """Messages the queue had no room for (nothing decoded, nothing settled: they come again)."""
        self.record(robot_id).overloaded += n

    def refuse_oversized(self, robot_id: str, size_bytes: int) -> Outcome:
        """A payload over the wire limit, refused from its size alone (its bytes were never queued)."""
        return self._refuse(robot_id, RejectReason.OVERSIZED,
                            f"payload of {size_bytes} bytes exceeds {MAX_PAYLOAD_BYTES}", epoch=None, seq=None)

    # ------------------------------------------------------------------ live path

    def handle(self, robot_id: str, kind: str, payload: bytes, now_unix_s: float | None = None) -> Outcome:
        """Validate one message received on robot_id's key of the given kind; update the state."""
        now = time.time() if now_unix_s is None else now_unix_s
        if kind == "config":
            return self._handle_config(robot_id, payload, now)
        if kind == "scan":
            return self._handle_scan(robot_id, payload, now)
        return self._refuse(robot_id, RejectReason.UNKNOWN_SCHEMA, f"robots do not publish on '{kind}'",
                            epoch=None, seq=None)

    def _handle_config(self, robot_id: str, payload: bytes, now: float) -> Outcome:
        try:
            config = decode(payload, RobotConfig)
        except WireError as exc:
            return self._refuse(robot_id, exc.reason, exc.detail, epoch=None, seq=None)
        if config.robot_id != robot_id:
            return self._refuse(robot_id, RejectReason.ROBOT_ID_MISMATCH,
                                f"config names robot {config.robot_id!r} on the key of {robot_id!r}",
                                epoch=None, seq=None)
        rec = self.record(robot_id)
        rec.last_seen_unix_s = now
        if rec.config == config:
            return Outcome(robot_id)  # a robot re-sends its config on every connect
        slot = self._new_slot(PendingEntry(robot_id, "config", None, None, payload))
        self._apply_config(rec, config, payload)
        self.totals["configs"] += 1
        return Outcome(robot_id, slot=slot, conflict=rec.takeover().new_config(payload, now))

    def _handle_scan(self, robot_id: str, payload: bytes, now: float) -> Outcome:
        try:
            scan = decode(payload, Scan)
        except WireError as exc:
            return self._refuse_settling(robot_id, exc.reason, exc.detail, exc.epoch, exc.seq)
        if scan.robot_id != robot_id:
            return self._refuse(robot_id, RejectReason.ROBOT_ID_MISMATCH,
                                f"scan names robot {scan.robot_id!r} on the key of {robot_id!r}",
                                epoch=scan.epoch, seq=scan.seq)
        rec = self.record(robot_id)
        rec.last_seen_unix_s = now
        if rec.config is None:
            return self._refuse(robot_id, RejectReason.UNKNOWN_ROBOT,
                                "no config received for this robot: publish its config first",
                                epoch=scan.epoch, seq=scan.seq, retry=True)
        watermark = self._watermark(rec, scan.epoch)
        if watermark is not None and scan.seq > watermark + MAX_SEQ_AHEAD:
            # Checked before the epoch is made: a scan that is not journaled must not start (or retire) an
            # epoch, or the journal's replay would rebuild other epochs than the live path kept.
            return self._refuse(robot_id, RejectReason.SEQ_TOO_FAR_AHEAD,
                                f"seq {scan.seq} is more than {MAX_SEQ_AHEAD} ahead of the watermark"
                                f" {watermark}; send the earlier scans first",
                                epoch=scan.epoch, seq=scan.seq, retry=True)
        progress = self._progress(rec, scan.epoch)
        if progress is None:
            return self._refuse(robot_id, RejectReason.STALE_EPOCH,
                                f"epoch {scan.epoch} was retired: {MAX_EPOCHS} newer epochs started since",
                                epoch=scan.epoch, seq=scan.seq)
        if progress.is_settled(scan.seq):
            rec.duplicates += 1
            self.totals["duplicates"] += 1
            return Outcome(robot_id, ack_epoch=scan.epoch)
        problem = _check_against_config(scan, rec.config)
        if problem is None:
            lower, upper = progress.stamp_bounds(scan.seq)
            if (lower is not None and scan.stamp_ns < lower) or (upper is not None and scan.stamp_ns > upper):
                problem = (RejectReason.TIME_BACKWARDS,
                           f"stamp_ns {scan.stamp_ns} is not between the stamps of the neighbouring seqs"
                           f" ({lower}, {upper})")
        if problem is not None:
            return self._refuse_settling(robot_id, problem[0], problem[1], scan.epoch, scan.seq)
        slot = self._new_slot(PendingEntry(robot_id, "scan", scan.epoch, scan.seq, payload))
        self._settle_scan(rec, progress, slot, rec.config, scan)
        rec.accepted += 1
        self.totals["accepted"] += 1
        return Outcome(robot_id, ack_epoch=scan.epoch, slot=slot, conflict=rec.takeover().new_scan(scan.epoch, now))

    def _refuse_settling(
        self, robot_id: str, reason: RejectReason, detail: str, epoch: int | None, seq: int | None
    ) -> Outcome:
        """Refuse for good; journal the refusal so the seq counts as settled and the watermark moves."""
        out = self._refuse(robot_id, reason, detail, epoch=epoch, seq=seq)
        rec = self.robots.get(robot_id)
        if rec is None or rec.config is None or epoch is None or seq is None:
            return out
        watermark = self._watermark(rec, epoch)
        if watermark is None or seq > watermark + MAX_SEQ_AHEAD:
            return out  # a retired epoch, or too far ahead to remember: nothing settled, no epoch made
        progress = self._progress(rec, epoch)
        if progress is None or progress.is_settled(seq):
            return out
        out.slot = self._new_slot(PendingEntry(robot_id, "refused", epoch, seq, reason.value.encode()))
        self._settle_refused(progress, seq)
        out.ack_epoch = epoch
        if out.reject is not None:
            out.reject = out.reject.model_copy(update={"settled": True})
        return out

    def commit(self, jseqs: list[int]) -> list[Observation]:
        """The batch's entries got these journal positions: return the scans released, in order."""
        for slot, jseq in zip(self._slots, jseqs, strict=True):
            slot.jseq = jseq
        released = [_observation(h) for h in self._released]
        self._slots.clear()
        self._released.clear()
        return released

    @property
    def pending_entries(self) -> list[PendingEntry]:
        return [s.entry for s in self._slots]

    # ------------------------------------------------------------------ replay path

    def replay(self, entry: JournalEntry) -> list[Observation]:
        """Rebuild state from one journal row (trusted: it was validated when it was written)."""
        rec = self.record(entry.robot_id)
        slot = _Slot(PendingEntry(entry.robot_id, entry.kind, entry.epoch, entry.seq, entry.payload), entry.jseq)
        if entry.kind == "config":
            self._apply_config(rec, decode(entry.payload, RobotConfig), entry.payload)
        elif entry.epoch is not None and entry.seq is not None:
            progress = self._progress(rec, entry.epoch)
            if progress is not None and not progress.is_settled(entry.seq):
                if entry.kind == "scan" and rec.config is not None:
                    self._settle_scan(rec, progress, slot, rec.config, decode(entry.payload, Scan))
                    rec.accepted += 1
                else:
                    self._settle_refused(progress, entry.seq)
        released = [_observation(h) for h in self._released]
        self._released.clear()
        return released

    # ------------------------------------------------------------------ shared settlement

    def _new_slot(self, entry: PendingEntry) -> _Slot:
        slot = _Slot(entry)
        self._slots.append(slot)
        return slot

    @staticmethod
    def _apply_config(rec: RobotRecord, config: RobotConfig, payload: bytes) -> None:
        rec.config = config
        rec.config_payload = payload

    @staticmethod
    def _watermark(rec: RobotRecord, epoch: int) -> int | None:
        """The epoch's watermark (-1 for one not started yet) without starting it; None if it is retired."""
        progress = rec.epochs.get(epoch)
        if progress is not None:
            return progress.watermark
        return None if epoch in rec.retired else -1

    @staticmethod
    def _progress(rec: RobotRecord, epoch: int) -> EpochProgress | None:
        progress = rec.epochs.get(epoch)
        if progress is not None:
            return progress
        if epoch in rec.retired:
            return None
        if len(rec.epochs) >= MAX_EPOCHS:
            first = next(iter(rec.epochs))  # the least recently started, whatever its number
            del rec.epochs[first]
            rec.retired = (*rec.retired, first)[-MAX_RETIRED:]
        progress = rec.epochs[epoch] = EpochProgress()
        return progress

    def _settle_scan(self, rec: RobotRecord, progress: EpochProgress, slot: _Slot, config: RobotConfig,
                     scan: Scan) -> None:
        progress.settled[scan.seq] = scan.stamp_ns
        progress.held[scan.seq] = _Held(slot, config, scan)
        newest = rec.last_scan
        if scan.epoch == rec.newest_epoch and (newest is None or newest.epoch != scan.epoch or scan.seq > newest.seq):
            rec.last_scan = scan
        self._advance(progress)

    def _settle_refused(self, progress: EpochProgress, seq: int) -> None:
        progress.settled[seq] = None
        self._advance(progress)

    def _advance(self, progress: EpochProgress) -> None:
        while progress.watermark + 1 in progress.settled:
            seq = progress.watermark + 1
            stamp = progress.settled.pop(seq)
            progress.watermark = seq
            if stamp is not None:
                progress.watermark_stamp_ns = stamp
            held = progress.held.pop(seq, None)
            if held is not None:
                self._released.append(held)


def _observation(h: _Held) -> Observation:
    return Observation(h.slot.jseq, h.config.robot_id, h.config.map_id, h.config, h.scan, h.slot.entry.payload)


# (config, its sensors' min ranges, max ranges) by id(config): the per-scan check reads two tuples instead of
# sixteen pydantic models (the config object is kept, so its id cannot be reused while cached).
_LIMITS: dict[int, tuple[RobotConfig, tuple[float, ...], tuple[float, ...]]] = {}


def _limits(config: RobotConfig) -> tuple[tuple[float, ...], tuple[float, ...]]:
    cached = _LIMITS.get(id(config))
    if cached is None or cached[0] is not config:
        if len(_LIMITS) > 10_000:  # configs replaced over a long run: start again
            _LIMITS.clear()
        cached = _LIMITS[id(config)] = (config, tuple(s.min_range_m for s in config.sensors),
                                        tuple(s.max_range_m for s in config.sensors))
    return cached[1], cached[2]


def _check_against_config(scan: Scan, config: RobotConfig) -> tuple[RejectReason, str] | None:
    lows, highs = _limits(config)
    ranges = scan.ranges_m
    if len(ranges) == len(lows):
        # The common case, as a plain loop (a generator in all() cost 1 us a reading); the loop below names
        # the first problem.
        for r, lo, hi in zip(ranges, lows, highs, strict=True):
            if r is not None and not lo <= r <= hi:
                break
        else:
            return None
    sensors = config.sensors
    if len(scan.ranges_m) != len(sensors):
        return RejectReason.WRONG_RANGE_COUNT, f"{len(scan.ranges_m)} ranges for {len(sensors)} sensors"
    for i, (r, sensor) in enumerate(zip(scan.ranges_m, sensors, strict=True)):
        if r is not None and not (sensor.min_range_m <= r <= sensor.max_range_m):
            return (RejectReason.RANGE_OUT_OF_LIMITS,
                    f"ranges_m[{i}] = {r:.3f} outside [{sensor.min_range_m}, {sensor.max_range_m}] m"
                    " (use null for no echo)")
    return None
