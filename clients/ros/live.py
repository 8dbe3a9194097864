"""Firings from a live stream of Range, Odometry and /tf_static messages: the import's grouping, online.

The import sees the whole bag before it groups; a live bridge has to decide as messages come, so:

- Discovery. The robot's config (its sensors, in the import's order) must be sent before any scan, so
  readings are held until the sensors are known: until one sensor has read twice (a full cycle was
  seen) or ``discover_s`` after the first reading, and every seen sensor has a mount on /tf_static (or
  ``tf_wait_s`` passed: the config then has the sensors that do). The held readings are then grouped
  like the rest, so nothing read during discovery is lost. A sensor first seen after that is not in the
  config: its readings are counted ``sensor_not_in_config`` (restart the bridge to take it in).
- Grouping, as firings.py documents it: a firing opens at a reading and takes every later reading within
  ``window_ns`` of it until a sensor already in it reads again. Online it closes at once when every
  configured sensor has read (the usual case: no waiting), when a reading falls outside the window or
  repeats a sensor, or when no reading came for ``idle_close_s`` (150 ms) of wall time since its newest
  reading (longer than the window, so a stall of the process between two readings of one firing does not
  split it). Readings are taken in arrival order;
  one stamped before the open firing is counted ``out_of_order`` (the import sorts; a live stream does
  not wait for stragglers).
- The pose at the firing's stamp, interpolated as in the import; a firing newer than the newest odometry
  waits for the next one (``pose_wait_s`` at most, then ``no_pose_after_end``). Firings leave in stamp
  order.

For messages that arrive in stamp order this gives the import's firings exactly.
"""

from __future__ import annotations

import bisect
from collections import Counter, deque
from dataclasses import dataclass, field

from clients.ros.bag_reader import PoseSample, SensorInfo, SensorKey
from clients.ros.firings import DEFAULT_WINDOW_NS, Firing, PoseTrack, make_firing, range_value, sensor_table
from clients.ros.geometry import Pose2
from schemas.wire import SensorSpec

MAX_HELD_READINGS = 100_000  # readings held during discovery (100 s of a 16-sonar ring at 60 Hz)
POSE_HORIZON_NS = 30_000_000_000  # odometry kept this far behind the newest sample


@dataclass(frozen=True)
class LiveSettings:
    base_frame: str = "base_link"
    window_ns: int = DEFAULT_WINDOW_NS
    # An incomplete firing (a sensor that did not read) closes when no reading came for this long, unless
    # the next firing's first reading closes it first. Longer than the window: a process starved for a
    # while between two readings of one firing (a loaded machine) must not split it.
    idle_close_s: float = 0.15
    discover_s: float = 3.0
    tf_wait_s: float = 10.0
    pose_wait_s: float = 1.0


class LivePoseTrack(PoseTrack):
    """The import's PoseTrack, fed one sample at a time and trimmed to a horizon."""

    def __init__(self) -> None:
        super().__init__([])

    def add(self, sample: PoseSample) -> None:
        i = bisect.bisect_right(self.stamps, sample.stamp_ns)
        self.stamps.insert(i, sample.stamp_ns)
        self.samples.insert(i, sample)
        cut = bisect.bisect_left(self.stamps, self.stamps[-1] - POSE_HORIZON_NS)
        if cut > 1:  # keep one sample before the horizon, so a stamp just after it still interpolates
            del self.stamps[: cut - 1], self.samples[: cut - 1]

    @property
    def newest_ns(self) -> int | None:
        return self.stamps[-1] if self.stamps else None


@dataclass
class _Open:
    t0: int
    last_at: float  # when its newest reading was handled
    ranges: list[float | None]
    seen: set[int] = field(default_factory=set)


class LiveFirings:
    """Feed it messages (with the monotonic time they came), take firings ready to send."""

    def __init__(self, settings: LiveSettings | None = None) -> None:
        self.s = settings or LiveSettings()
        self.sensors: dict[SensorKey, SensorInfo] = {}
        self.static_tf: dict[str, tuple[str, Pose2]] = {}
        self.track = LivePoseTrack()
        self.skipped: Counter[str] = Counter()
        self.nulls: Counter[str] = Counter()
        self.specs: list[SensorSpec] | None = None  # the config's sensors once discovery is over
        self.config_keys: list[SensorKey] = []  # their (topic, frame_id), in config order
        self._index: dict[SensorKey, int] = {}
        self._left_out: dict[SensorKey, str] = {}
        self._held: list[tuple[int, SensorKey, float]] = []
        self._first_reading_at: float | None = None
        self._cycle_seen = False
        self._open: _Open | None = None
        self._last_t0: int | None = None
        self._pending: deque[tuple[int, tuple[float | None, ...], float]] = deque()  # (t0, ranges, closed_at)
        self._ready: list[Firing] = []

    # ------------------------------------------------------------------ input

    def add_static_tf(self, links: list[tuple[str, str, int, Pose2]], now: float) -> None:
        for parent, child, _, pose in links:
            self.static_tf[child] = (parent, pose)
        self._maybe_freeze(now)

    def add_odometry(self, sample: PoseSample, now: float) -> None:
        self.track.add(sample)
        self._release(now)

    def add_range(self, stamp_ns: int, info: SensorInfo, value: float, now: float) -> None:
        key = (info.topic, info.frame_id)
        if self.specs is None:
            if key in self.sensors:
                self._cycle_seen = True
            else:
                self.sensors[key] = info
            if self._first_reading_at is None:
                self._first_reading_at = now
            if len(self._held) >= MAX_HELD_READINGS:
                self.skipped["discovery_overflow"] += 1
            else:
                self._held.append((stamp_ns, key, value))
            self._maybe_freeze(now)
            return
        self._group(stamp_ns, key, value, now)

    def tick(self, now: float) -> None:
        """Time passing: discovery's deadlines, a firing open for longer than the window, poses not coming."""
        if self.specs is None:
            self._maybe_freeze(now)
        if self._open is not None and now - self._open.last_at >= self.s.idle_close_s:
            self._close(now)
        self._release(now)

    def take(self) -> list[Firing]:
        out, self._ready = self._ready, []
        return out

    # ------------------------------------------------------------------ discovery

    def waiting_for(self, now: float) -> str | None:
        """Why discovery is not over yet (None once the config is known)."""
        if self.specs is not None:
            return None
        if not self.sensors:
            return "a Range message"
        unmounted = [k[1] for k in self.sensors if k[1] not in self.static_tf]
        if unmounted:
            return f"/tf_static for frames {', '.join(sorted(unmounted))}"
        return "a full cycle of the sensors"

    def _maybe_freeze(self, now: float) -> None:
        if self.specs is not None or self._first_reading_at is None:
            return
        waited = now - self._first_reading_at
        if not (self._cycle_seen or waited >= self.s.discover_s):
            return
        specs, left_out = sensor_table(self.sensors, self.static_tf, self.s.base_frame)
        unmounted = any(why == "unknown_frame" for why in left_out.values())
        if not specs or (unmounted and waited < self.s.tf_wait_s):
            return
        self.specs = list(specs.values())
        self.config_keys = list(specs)
        self._index = {k: i for i, k in enumerate(specs)}
        self._left_out = left_out
        held, self._held = self._held, []
        held.sort(key=lambda r: r[0])  # the import's order for what came before the config
        for stamp_ns, key, value in held:
            self._group(stamp_ns, key, value, now)

    # ------------------------------------------------------------------ grouping

    def _group(self, t: int, key: SensorKey, value: float, now: float) -> None:
        assert self.specs is not None
        k = self._index.get(key)
        if k is None:
            self.skipped[self._left_out.get(key, "sensor_not_in_config")] += 1
            return
        o = self._open
        if o is not None and t < o.t0:
            self.skipped["out_of_order"] += 1
            return
        if o is not None and (t - o.t0 >= self.s.window_ns or k in o.seen):
            self._close(now)
            o = None
        if o is None:
            if self._last_t0 is not None and t < self._last_t0:
                self.skipped["out_of_order"] += 1
                return
            o = self._open = _Open(t, now, [None] * len(self.specs))
        o.last_at = now
        o.seen.add(k)
        o.ranges[k] = range_value(value, self.specs[k], self.nulls)
        if len(o.seen) == len(self.specs):
            self._close(now)

    def _close(self, now: float) -> None:
        o = self._open
        assert o is not None
        self._open = None
        self._last_t0 = o.t0
        self._pending.append((o.t0, tuple(o.ranges), now))
        self._release(now)

    def _release(self, now: float) -> None:
        while self._pending:
            t0, ranges, closed_at = self._pending[0]
            newest = self.track.newest_ns
            if (newest is None or newest < t0) and now - closed_at < self.s.pose_wait_s:
                return  # the odometry for this stamp may still come
            self._pending.popleft()
            firing = make_firing(self.track, t0, ranges)
            if isinstance(firing, str):
                self.skipped[firing] += 1
            else:
                self._ready.append(firing)
