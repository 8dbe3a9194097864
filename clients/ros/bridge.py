"""``sonarmap ros2-bridge``'s core: ROS 2 topics over zenoh in, a robot's config and scans out.

One Bridge is one robot. zenoh's callbacks only queue the raw samples; one worker thread decodes them
(clients/ros/cdr.py), groups the readings into firings (clients/ros/live.py, the import's grouping
online) and sends them through a RobotClient (config with the mounts from /tf_static, scans with
epoch and seq, acks and resends), the path of every robot. A sample that does not decode, of a type the
topic should not carry, or whose key is of no known shape is counted, never raised: the bridge keeps
going. Several Bridges may share a process and sessions (bench/bench_ros2_bridge.py runs ten).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh
import zenoh.ext
from pydantic import ValidationError

from clients.robot import OutboxFullError, RobotClient
from clients.ros.bag_reader import ODOMETRY_TYPE, RANGE_TYPE, TF_TYPE, odometry_sample, range_sensor, stamp_ns
from clients.ros.bag_reader import transforms as tf_links
from clients.ros.cdr import DecodeError, Decoder, Distro
from clients.ros.firings import Firing
from clients.ros.live import LiveFirings, LiveSettings
from clients.ros.zenoh_keys import KeyLayout, resolve
from schemas.keys import KeySpace
from schemas.wire import Pose2D, RobotConfig

log = logging.getLogger("sonarmap.ros2_bridge")
Say = Callable[[str], None]
_TICK_S = 0.01  # the worker's wake-up when idle: a firing's window and pose waits are checked this often
_TICK_MAX_S = 0.05
FIRST_SCAN_AFTER_S = 0.2
_ROLES = {"range": RANGE_TYPE, "odom": ODOMETRY_TYPE, "tf_static": TF_TYPE}


@dataclass(frozen=True)
class BridgeSettings:
    robot_id: str
    keys: KeyLayout
    map_id: str = "default"
    # Range topics (ROS names, relative ones in the namespace; ``*``/``**`` chunks allowed). None: every
    # Range topic for rmw_zenoh (its keys name the type); ``sonar/**`` for ros2dds (its keys do not).
    range_topics: tuple[str, ...] | None = None
    odom_topic: str = "odom"
    tf_static_topic: str = "/tf_static"
    live: LiveSettings = field(default_factory=LiveSettings)
    distro: Distro = "humble"  # tried first when decoding (clients/ros/cdr.py)
    key_prefix: str = "sonarmap"
    outbox: int = 20_000
    resend_after_s: float = 2.0


@dataclass
class BridgeStats:
    received: Counter[str] = field(default_factory=Counter)  # samples by role
    skipped: Counter[str] = field(default_factory=Counter)  # samples and firings left out, by reason
    firings: int = 0
    sent: int = 0

    def merged_skips(self, live: LiveFirings) -> Counter[str]:
        return self.skipped + live.skipped


class Bridge:
    def __init__(self, settings: BridgeSettings, ros: zenoh.Session, server: zenoh.Session,
                 say: Say | None = None) -> None:
        self.s = settings
        self._ros = ros
        self._server = server
        self._say = say or (lambda line: log.info("%s", line))
        self._decoder = Decoder(settings.distro)
        self.live = LiveFirings(settings.live)
        self.stats = BridgeStats()
        self.client: RobotClient | None = None
        self.fatal: str | None = None  # why the bridge cannot go on (a config the wire refuses)
        self._queue: queue.SimpleQueue[tuple[str, str, bytes]] = queue.SimpleQueue()
        self._held: deque[Firing] = deque()  # firings waiting for the first scan's answer
        self._client_at = 0.0
        self._stop = threading.Event()
        self._subs: list[zenoh.Subscriber[None] | zenoh.ext.AdvancedSubscriber[None]] = []
        self.subscribed: list[str] = []
        self._worker = threading.Thread(target=self._run, name=f"bridge-{settings.robot_id}", daemon=True)

    # ------------------------------------------------------------------ subscriptions

    def range_keys(self) -> list[str]:
        k = self.s.keys
        if self.s.range_topics is None:
            if k.layout == "rmw_zenoh":
                return [k.topic_key("**", RANGE_TYPE)]
            return [k.topic_key("sonar/**")]
        # rmw_zenoh: any type on a named topic, so a wrong type there is counted
        return [k.topic_key(t) for t in self.s.range_topics]

    def start(self) -> None:
        k = self.s.keys
        for key in self.range_keys():
            self._subscribe("range", key)
        self._subscribe("odom", k.topic_key(self.s.odom_topic))
        tf_key = k.topic_key(self.s.tf_static_topic)
        # /tf_static is TRANSIENT_LOCAL: ask the publishers' caches for what was sent before we came.
        history = zenoh.ext.HistoryConfig(detect_late_publishers=True)
        self._subs.append(zenoh.ext.declare_advanced_subscriber(self._ros, tf_key, self._callback("tf_static"),
                                                                history=history))
        self.subscribed.append(tf_key)
        for cache_key in k.late_cache_keys(tf_key):
            self._ros.get(cache_key, self._on_cache_reply, target=zenoh.QueryTarget.ALL,
                          consolidation=zenoh.ConsolidationMode.NONE)
        self._worker.start()

    def _subscribe(self, role: str, key: str) -> None:
        self._subs.append(self._ros.declare_subscriber(key, self._callback(role)))
        self.subscribed.append(key)

    def _callback(self, role: str) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            # zenoh's thread: queue and return (decoding is the worker's)
            self._queue.put((role, str(sample.key_expr), sample.payload.to_bytes()))
        return on_sample

    def _on_cache_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            # a ros2dds PublicationCache answers under @ros2_pub_cache/<id>/<key>: the topic is the tail
            self._queue.put(("tf_static", "", reply.ok.payload.to_bytes()))

    # ------------------------------------------------------------------ worker

    def _run(self) -> None:
        # Times given to the grouping are when a sample is handled, not when it came: after a burst, a
        # backlog of queued readings must not look like a firing whose window ran out between two of them.
        last_tick = time.monotonic()
        while not self._stop.is_set():
            try:
                item: tuple[str, str, bytes] | None = self._queue.get(timeout=_TICK_S)
            except queue.Empty:
                item = None
            try:
                if item is not None:
                    self._handle(*item, time.monotonic())
                now = time.monotonic()
                # Time passing (windows, pose waits) is looked at when the queue is drained, and every
                # _TICK_MAX_S under a steady stream; a complete firing does not wait for either.
                if item is None or now - last_tick >= _TICK_MAX_S:
                    self.live.tick(now)
                    last_tick = now
                self._send_ready()
            except Exception:  # a sample must never end the bridge: count it and go on
                log.exception("robot %s: a sample could not be handled", self.s.robot_id)
                self.stats.skipped["error"] += 1

    def _handle(self, role: str, key: str, raw: bytes, now: float) -> None:
        self.stats.received[role] += 1
        expected = _ROLES[role]
        topic = resolve(self.s.tf_static_topic, self.s.keys.namespace)  # a cache reply names no topic of ours
        if key:
            parsed = self.s.keys.parse(key)
            if parsed is None:
                self.stats.skipped["unknown_key"] += 1
                return
            topic, ros_type = parsed
            if ros_type is not None and ros_type != expected:
                self.stats.skipped["unknown_type"] += 1
                return
        try:
            msg = self._decoder.decode(raw, expected, topic)
        except DecodeError:
            self.stats.skipped["undecodable"] += 1
            return
        if role == "range":
            self.live.add_range(stamp_ns(msg.header), range_sensor(topic, msg), float(msg.range), now)
        elif role == "odom":
            self.live.add_odometry(odometry_sample(msg), now)
        else:
            self.live.add_static_tf(tf_links(msg), now)

    def _send_ready(self) -> None:
        if self.client is None:
            if self.live.specs is None or self.fatal is not None:
                return
            try:
                config = RobotConfig(robot_id=self.s.robot_id, map_id=self.s.map_id, sensors=self.live.specs)
            except ValidationError as error:
                self.fatal = f"no robot config from {len(self.live.specs)} sensors: {error.errors()[0]['msg']}"
                return
            self.client = RobotClient(self._server, config, keys=KeySpace(self.s.key_prefix),
                                      outbox_capacity=self.s.outbox, resend_after_s=self.s.resend_after_s)
            self._client_at = time.monotonic()
            self._say(f"robot {self.s.robot_id}: config sent, {len(config.sensors)} sensors "
                      f"({', '.join(f[1] for f in self.live.config_keys)})")
        taken = self.live.take()
        self.stats.firings += len(taken)
        self._held.extend(taken)
        while len(self._held) > self.s.outbox:  # a server that never answers: keep the newest
            self._held.popleft()
            self.stats.skipped["outbox_full"] += 1
        # The config and the first scan may race to the server (the ingest takes them through two
        # subscriptions), and a scan ahead of its config is refused and resent 2 s later: the first scan
        # goes FIRST_SCAN_AFTER_S after the config, the rest (in order, without blocking the worker) once
        # the first is answered.
        if not self.stats.sent and time.monotonic() - self._client_at < FIRST_SCAN_AFTER_S:
            return
        if self.stats.sent and self.client.acked_seq < 0 and self.client.unacked:
            return
        while self._held:
            firing = self._held.popleft()
            try:
                self.client.send(Pose2D(x_m=firing.pose.x_m, y_m=firing.pose.y_m, yaw_rad=firing.pose.yaw_rad),
                                 firing.ranges_m, firing.stamp_ns, firing.covariance)
            except OutboxFullError:
                self.stats.skipped["outbox_full"] += 1
                continue
            self.stats.sent += 1
            if self.stats.sent == 1:
                return

    # ------------------------------------------------------------------ reporting, stopping

    def counts(self) -> tuple[int, int, Counter[str]]:
        """(acked, unacked, refused by reason) of the scans sent."""
        if self.client is None:
            return 0, 0, Counter()
        refused = Counter(r.reason.value for r in self.client.rejects)
        unacked = self.client.unacked
        return self.stats.sent - unacked - sum(refused.values()), unacked, refused

    def summary(self) -> str:
        def text(c: Counter[str]) -> str:
            return ", ".join(f"{k} {v}" for k, v in sorted(c.items()) if v) or "none"
        acked, unacked, refused = self.counts()
        received = self.stats.received
        waiting = self.live.waiting_for(time.monotonic())
        head = f"robot {self.s.robot_id}: in {sum(received.values())} ({text(received)})"
        if waiting is not None:
            head += f"; waiting for {waiting}"
        skipped = self.stats.merged_skips(self.live)
        return (f"{head}; firings {self.stats.firings}: sent {self.stats.sent}, acked {acked}, unacked {unacked}, "
                f"refused {sum(refused.values())} ({text(refused)}); skipped: {text(skipped)}"
                f"; no echo: {text(self.live.nulls)}")

    def close(self, flush_s: float = 5.0) -> None:
        """Stop taking samples, wait (bounded) for the acks of what was sent, undeclare everything."""
        for sub in self._subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
        self._stop.set()
        if self._worker.is_alive():
            self._worker.join(timeout=5.0)
        self.stats.skipped["unsent_at_stop"] += len(self._held)
        if self.client is not None:
            self.client.flush(flush_s)
            self.client.close()
