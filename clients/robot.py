"""Robot-side client: publishes the config and scans, keeps every scan until an ack covers it,
resends what is unacked, and reports rejects.

Delivery (docs/zenoh.md): zenoh alone can drop data, so the robot keeps a bounded outbox of unacked scans
keyed by seq; the server acks the highest contiguous seq it has durably stored; the client resends
scans that stay unacked longer than ``resend_after_s`` (after a reconnect or a server restart) and
the server drops duplicates. Scans are published with BLOCK congestion control.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from clients.outbox import DiskOutbox
from schemas.codec import decode, encode
from schemas.errors import WireError
from schemas.keys import KeySpace
from schemas.wire import Ack, Pose2D, Reject, RejectReason, RobotConfig, Scan

log = logging.getLogger("sonarmap.robot")


class OutboxFullError(RuntimeError):
    """The outbox holds ``capacity`` unacked scans: the server is unreachable or too slow."""


@dataclass
class _Pending:
    payload: bytes
    sent_at: float


class RobotClient:
    def __init__(
        self,
        session: zenoh.Session,
        config: RobotConfig,
        *,
        keys: KeySpace | None = None,
        epoch: int | None = None,
        outbox_capacity: int = 20_000,
        resend_after_s: float = 2.0,
        on_reject: Callable[[Reject], None] | None = None,
        connect_timeout_s: float = 2.0,
        outbox_path: Path | None = None,
    ) -> None:
        self.config = config
        self.robot_id = config.robot_id
        self.epoch = time.time_ns() // 1_000_000 if epoch is None else epoch
        # With a disk outbox, a rebooted robot resumes its epoch and sequence and resends what is unacked.
        self._disk = DiskOutbox(outbox_path) if outbox_path is not None else None
        resumed: dict[int, bytes] = {}
        resumed_seq = 0
        if self._disk is not None:
            stored_epoch, resumed_seq, resumed = self._disk.load()
            if stored_epoch is not None:
                self.epoch = stored_epoch
            self._disk.start(self.epoch, resumed_seq)
        self._disk_acked = -1
        self._disk_dropped: list[int] = []
        self._keys = keys or KeySpace()
        self._session = session
        self._capacity = outbox_capacity
        self._resend_after_s = resend_after_s
        self._on_reject = on_reject
        self._outbox: OrderedDict[int, _Pending] = OrderedDict(
            (seq, _Pending(payload, 0.0)) for seq, payload in sorted(resumed.items()))  # 0.0: resend at once
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._next_seq = resumed_seq
        self.acked_seq = -1
        self.rejects: list[Reject] = []
        self.resent = 0
        self._config_wanted = threading.Event()
        self._stop = threading.Event()
        self._scan_pub = session.declare_publisher(
            self._keys.robot(self.robot_id, "scan"),
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        self._config_pub = session.declare_publisher(
            self._keys.robot(self.robot_id, "config"),
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        self._subs = [
            session.declare_subscriber(self._keys.robot(self.robot_id, "ack"), self._on_ack_sample),
            session.declare_subscriber(self._keys.robot(self.robot_id, "reject"), self._on_reject_sample),
        ]
        self._token = session.liveliness().declare_token(self._keys.robot(self.robot_id, "alive"))
        # A put made before zenoh has a route to the server's subscriber is dropped: wait (bounded) for
        # one, and let the pump re-send the config until the first ack shows the server knows us.
        deadline = time.monotonic() + connect_timeout_s
        # (zenoh's stub types matching_status as bool; at run time it is a MatchingStatus)
        while not self._config_pub.matching_status.matching and time.monotonic() < deadline:  # type: ignore[attr-defined]
            time.sleep(0.02)
        self._acked_once = threading.Event()
        self._pump = threading.Thread(target=self._run_pump, name=f"robot-{self.robot_id}", daemon=True)
        self._pump.start()
        self.publish_config()

    # ------------------------------------------------------------------ sending

    def publish_config(self) -> None:
        self._config_pub.put(encode(self.config))

    def send(self, odom: Pose2D, ranges_m: Sequence[float | None], stamp_ns: int | None = None,
             pose_covariance: Sequence[float] | None = None) -> int:
        """Publish one scan; return its seq. Raises OutboxFullError when ``capacity`` scans are unacked."""
        with self._lock:
            if len(self._outbox) >= self._capacity:
                msg = f"{len(self._outbox)} scans unacked (capacity {self._capacity})"
                raise OutboxFullError(msg)
            seq = self._next_seq
            self._next_seq += 1
            scan = Scan(
                robot_id=self.robot_id, epoch=self.epoch, seq=seq,
                stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns, odom=odom,
                ranges_m=list(ranges_m), pose_covariance=list(pose_covariance) if pose_covariance else None,
            )
            payload = encode(scan)
            if self._disk is not None:
                self._disk.put(seq, payload)  # on disk before it is on the wire
            self._outbox[seq] = _Pending(payload, time.monotonic())
        self._scan_pub.put(payload)
        return seq

    def send_scan(self, scan: Scan) -> int:
        """Publish a scan built elsewhere (e.g. by the simulator); seq and epoch are replaced by ours."""
        return self.send(scan.odom, scan.ranges_m, scan.stamp_ns, scan.pose_covariance)

    @property
    def unacked(self) -> int:
        with self._lock:
            return len(self._outbox)

    @property
    def next_seq(self) -> int:
        with self._lock:
            return self._next_seq

    def flush(self, timeout_s: float) -> bool:
        """Wait until every sent scan is acked or refused; False on timeout."""
        return self.wait_unacked_below(1, timeout_s)

    def wait_unacked_below(self, limit: int, timeout_s: float) -> bool:
        """Wait until fewer than ``limit`` sent scans are unacked (acked or refused); False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while len(self._outbox) >= limit:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._changed.wait(min(remaining, 0.2))
            return True

    def close(self) -> None:
        self._stop.set()
        self._pump.join(timeout=5.0)
        for sub in self._subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
        self._token.undeclare()  # type: ignore[no-untyped-call]
        self._scan_pub.undeclare()  # type: ignore[no-untyped-call]
        self._config_pub.undeclare()  # type: ignore[no-untyped-call]
        if self._disk is not None:
            self._settle_disk()
            self._disk.close()

    # ------------------------------------------------------------------ zenoh callbacks (no zenoh calls)

    def _on_ack_sample(self, sample: zenoh.Sample) -> None:
        try:
            ack = decode(sample.payload.to_bytes(), Ack)
        except WireError:
            log.warning("robot %s: undecodable ack ignored", self.robot_id)
            return
        if ack.epoch != self.epoch:
            return
        self._acked_once.set()
        with self._changed:
            self.acked_seq = max(self.acked_seq, ack.acked_seq)
            while self._outbox:
                seq = next(iter(self._outbox))
                if seq > self.acked_seq:
                    break
                del self._outbox[seq]
            self._changed.notify_all()

    def _on_reject_sample(self, sample: zenoh.Sample) -> None:
        try:
            reject = decode(sample.payload.to_bytes(), Reject)
        except WireError:
            return
        if reject.epoch is not None and reject.epoch != self.epoch:
            return
        if reject.retry:
            if reject.reason == RejectReason.UNKNOWN_ROBOT:
                self._config_wanted.set()
        else:
            with self._changed:
                self.rejects.append(reject)
                if reject.seq is not None:
                    self._outbox.pop(reject.seq, None)
                    self._disk_dropped.append(reject.seq)
                self._changed.notify_all()
            log.warning("robot %s: server refused seq %s: %s (%s)", self.robot_id, reject.seq,
                        reject.reason.value, reject.detail)
        if self._on_reject is not None:
            self._on_reject(reject)

    # ------------------------------------------------------------------ resend pump

    def _settle_disk(self) -> None:
        """Apply acks and refusals to the disk outbox (here, not in zenoh's callback thread)."""
        assert self._disk is not None
        with self._lock:
            acked, dropped = self.acked_seq, self._disk_dropped
            self._disk_dropped = []
        if acked > self._disk_acked or dropped:
            self._disk.settle(acked, dropped)
            self._disk_acked = acked

    def _run_pump(self) -> None:
        ticks = 0
        while not self._stop.wait(0.1):
            ticks += 1
            if self._disk is not None:
                self._settle_disk()
            if not self._acked_once.is_set() and ticks % 10 == 0:
                self.publish_config()
            if self._config_wanted.is_set():
                self._config_wanted.clear()
                self.publish_config()
            now = time.monotonic()
            due: list[bytes] = []
            with self._lock:
                for pending in self._outbox.values():
                    if now - pending.sent_at >= self._resend_after_s:
                        pending.sent_at = now
                        due.append(pending.payload)
                        if len(due) >= 2000:
                            break
            if due:
                self.publish_config()  # the server may have lost nothing, but a fresh one needs it
                for payload in due:
                    self._scan_pub.put(payload)
                self.resent += len(due)
