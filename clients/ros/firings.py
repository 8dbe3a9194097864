"""From bag contents to what the server takes: the robot's sensors (mounts from tf) and its firings.

Grouping (the documented window): readings are sorted by their header stamp; a firing opens at the
earliest reading not yet taken and takes every later reading within ``window_ns`` (50 ms by default)
of it, until a sensor already in the firing reads again. The firing's stamp is its first reading's;
its pose is the robot's pose interpolated at that stamp (exactly the sample when one has that stamp).
A sensor without a reading in a firing gets ``null`` (no echo), like ±inf, NaN and out-of-limit ranges.
"""

from __future__ import annotations

import bisect
import itertools
import math
import re
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

from clients.ros.bag_reader import BagContents, PoseSample, ReadSettings, SensorInfo, SensorKey
from clients.ros.geometry import Pose2, compose, interpolate
from schemas.wire import MAX_COORD_M, MAX_RANGE_M, MountPose, SensorSpec

DEFAULT_WINDOW_NS = 50_000_000
# Two pose samples further apart than this do not bracket a firing: the robot may have done anything.
MAX_POSE_GAP_NS = 1_000_000_000
_DIGITS = re.compile(r"(\d+)")
# Mounts (float64 in tf) are rounded to 1e-6 m and deg, beam widths and range limits (float32 in Range) to
# 1e-4 deg and m, just above float32's resolution: far below a sonar's accuracy, and it gives back the round
# figures of the robot's description (30 deg stored as float32 radians is 30.0000008 deg).
_DECIMALS = 6
_F32_DECIMALS = 4


def natural_key(key: SensorKey) -> tuple[tuple[int | str, ...], tuple[int | str, ...]]:
    """sonar_2 before sonar_10: sensors are ordered by frame id, then topic, numbers by value."""
    def split(text: str) -> tuple[int | str, ...]:
        return tuple(int(p) if p.isdigit() else p for p in _DIGITS.split(text) if p)
    return split(key[1]), split(key[0])


def mount_in_base(frame_id: str, static_tf: dict[str, tuple[str, Pose2]], base_frame: str) -> Pose2 | None:
    """The frame's pose in the base frame, through the chain of static transforms; None if not linked."""
    pose = Pose2(0.0, 0.0, 0.0)
    current = frame_id
    for _ in range(32):  # bounded: a cyclic tf tree must not loop forever
        if current == base_frame:
            return pose
        link = static_tf.get(current)
        if link is None:
            return None
        current, step = link
        pose = compose(step, pose)
    return None


def sensor_spec(info: SensorInfo, mount: Pose2) -> SensorSpec | None:
    """The wire's sensor for a Range sensor, or None when its figures are outside the wire's limits."""
    beam_deg = round(math.degrees(info.field_of_view_rad), _F32_DECIMALS)
    min_m = round(max(info.min_range_m, 0.0), _F32_DECIMALS)
    max_m = round(min(info.max_range_m, MAX_RANGE_M), _F32_DECIMALS)
    values = (mount.x_m, mount.y_m, beam_deg, min_m, max_m)
    if not all(math.isfinite(v) for v in values) or not 0.0 < beam_deg <= 120.0 or max_m <= min_m:
        return None
    if abs(mount.x_m) > 10.0 or abs(mount.y_m) > 10.0:
        return None
    return SensorSpec(kind=info.kind, mount=MountPose(  # type: ignore[arg-type]
        x_m=round(mount.x_m, _DECIMALS), y_m=round(mount.y_m, _DECIMALS),
        yaw_deg=round(math.degrees(mount.yaw_rad), _DECIMALS)),
        beam_width_deg=beam_deg, min_range_m=min_m, max_range_m=max_m)


class PoseTrack:
    """Pose samples sorted by stamp, interpolated at any stamp they bracket."""

    def __init__(self, samples: Sequence[PoseSample]) -> None:
        self.samples = sorted(samples, key=lambda s: s.stamp_ns)
        self.stamps = [s.stamp_ns for s in self.samples]

    def __len__(self) -> int:
        return len(self.samples)

    def at(self, t_ns: int) -> PoseSample | str:
        """The pose at t_ns, or the reason there is none (no_pose_yet, no_pose_after_end, pose_gap)."""
        i = bisect.bisect_left(self.stamps, t_ns)
        if i < len(self.stamps) and self.stamps[i] == t_ns:
            return self.samples[i]
        if i == 0:
            return "no_pose_yet"
        if i == len(self.stamps):
            return "no_pose_after_end"
        a, b = self.samples[i - 1], self.samples[i]
        if b.stamp_ns - a.stamp_ns > MAX_POSE_GAP_NS:
            return "pose_gap"
        f = (t_ns - a.stamp_ns) / (b.stamp_ns - a.stamp_ns)
        cov = None
        if a.covariance is not None and b.covariance is not None:
            # A convex combination of two covariances is symmetric and positive semi-definite again.
            cov = tuple(ca + f * (cb - ca) for ca, cb in zip(a.covariance, b.covariance, strict=True))
        return PoseSample(t_ns, interpolate(a.pose, b.pose, f), cov)


class FixedTrack:
    """A transform that holds at every stamp (map -> odom on /tf_static)."""

    def __init__(self, pose: Pose2) -> None:
        self.pose = pose

    def at(self, t_ns: int) -> PoseSample | str:
        return PoseSample(t_ns, self.pose, None)


class TfPoseTrack:
    """map -> odom -> base from /tf: the localiser's pose when a bag has it."""

    def __init__(self, map_to_odom: PoseTrack | FixedTrack, odom_to_base: PoseTrack) -> None:
        self.map_to_odom = map_to_odom
        self.odom_to_base = odom_to_base

    def at(self, t_ns: int) -> PoseSample | str:
        a, b = self.map_to_odom.at(t_ns), self.odom_to_base.at(t_ns)
        if isinstance(a, str):
            return a
        if isinstance(b, str):
            return b
        return PoseSample(t_ns, compose(a.pose, b.pose), None)


def pose_track(contents: BagContents, settings: ReadSettings) -> tuple[PoseTrack | TfPoseTrack, str]:
    """map -> odom -> base_link from /tf when both are there, else the odometry topic, else odom -> base_link
    from /tf; and its name."""
    samples = contents.dynamic_tf.get((settings.map_frame, settings.odom_frame), [])
    m2o: PoseTrack | FixedTrack | None = PoseTrack(samples) if samples else None
    link = contents.static_tf.get(settings.odom_frame)
    if m2o is None and link is not None and link[0] == settings.map_frame:
        m2o = FixedTrack(link[1])
    o2b = contents.dynamic_tf.get((settings.odom_frame, settings.base_frame), [])
    if m2o is not None and o2b:
        return TfPoseTrack(m2o, PoseTrack(o2b)), f"tf {settings.map_frame} -> {settings.odom_frame} -> " \
            f"{settings.base_frame}"
    if not contents.odometry and o2b:  # no odometry topic: the odometry frame's pose from /tf, better than none
        return PoseTrack(o2b), f"tf {settings.odom_frame} -> {settings.base_frame}"
    return PoseTrack(contents.odometry), f"odometry {contents.odom_topic or '(none)'}"


@dataclass(frozen=True)
class Firing:
    stamp_ns: int
    pose: Pose2
    ranges_m: tuple[float | None, ...]
    covariance: tuple[float, ...] | None


@dataclass
class Plan:
    """The robot's sensors (index i of every firing's ranges) and its firings, with what was left out."""

    sensors: list[SensorSpec]
    sensor_keys: list[SensorKey]
    firings: list[Firing]
    pose_source: str
    skipped: Counter[str] = field(default_factory=Counter)  # firings and readings left out, by reason
    nulls: Counter[str] = field(default_factory=Counter)  # readings sent as null (no echo), by reason
    reordered: int = 0  # readings whose stamp is earlier than the one before in the bag (sorted, not lost)
    unknown_frames: tuple[str, ...] = ()


def range_value(value: float, spec: SensorSpec, nulls: Counter[str]) -> float | None:
    """The reading as sent: None (no echo, counted in ``nulls`` by reason) for NaN, +-inf and out of limits."""
    if math.isnan(value):
        nulls["nan"] += 1
        return None
    if math.isinf(value):
        nulls["inf"] += 1  # REP 117: +inf nothing detected, -inf too close to measure
        return None
    if not spec.min_range_m <= value <= spec.max_range_m:
        nulls["out_of_limits"] += 1
        return None
    return value


def sensor_table(sensors: dict[SensorKey, SensorInfo], static_tf: dict[str, tuple[str, Pose2]], base_frame: str
                 ) -> tuple[dict[SensorKey, SensorSpec], dict[SensorKey, str]]:
    """The config's sensors in config order (natural_key), and the sensors left out with the reason
    (unknown_frame: no tf to the base frame; invalid_sensor: figures outside the wire's limits)."""
    specs: dict[SensorKey, SensorSpec] = {}
    left_out: dict[SensorKey, str] = {}
    for key in sorted(sensors, key=natural_key):
        mount = mount_in_base(key[1], static_tf, base_frame)
        spec = None if mount is None else sensor_spec(sensors[key], mount)
        if spec is not None:
            specs[key] = spec
        else:
            left_out[key] = "unknown_frame" if mount is None else "invalid_sensor"
    return specs, left_out


def make_firing(track: PoseTrack | TfPoseTrack, t0: int, ranges: Sequence[float | None]) -> Firing | str:
    """The firing with the pose at its stamp, or why it has none (PoseTrack.at's reasons, invalid_pose:
    NaN or beyond the wire's 1000 km, which the server would refuse)."""
    pose = track.at(t0)
    if isinstance(pose, str):
        return pose
    if not all(math.isfinite(v) and abs(v) <= MAX_COORD_M for v in pose.pose):
        return "invalid_pose"
    return Firing(t0, pose.pose, tuple(ranges), pose.covariance)


def plan_firings(contents: BagContents, settings: ReadSettings,
                 window_ns: int = DEFAULT_WINDOW_NS) -> Plan:
    skipped: Counter[str] = Counter()
    specs, left_out = sensor_table(contents.sensors, contents.static_tf, settings.base_frame)
    keys = list(specs)
    index = {k: i for i, k in enumerate(keys)}
    track, source = pose_track(contents, settings)
    plan = Plan([specs[k] for k in keys], keys, [], source, skipped,
                unknown_frames=tuple(k[1] for k, why in left_out.items() if why == "unknown_frame"))
    readings = contents.readings
    plan.reordered = sum(1 for a, b in itertools.pairwise(readings) if b[0] < a[0])
    ordered = sorted(readings, key=lambda r: r[0])  # stable: equal stamps keep bag order
    n = len(ordered)
    i = 0
    while i < n:
        t0 = ordered[i][0]
        ranges: list[float | None] = [None] * len(keys)
        seen: set[int] = set()
        while i < n and ordered[i][0] - t0 < window_ns:
            _, key, value = ordered[i]
            k = index.get(key)
            if k is None:
                skipped[left_out[key]] += 1
            elif k in seen:
                break  # the sensor fires again: a new firing
            else:
                seen.add(k)
                ranges[k] = range_value(value, plan.sensors[k], plan.nulls)
            i += 1
        if not seen:
            continue
        firing = make_firing(track, t0, ranges)
        if isinstance(firing, str):
            skipped[firing] += 1
            continue
        plan.firings.append(firing)
    return plan
