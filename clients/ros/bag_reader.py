"""Read the messages sonarmap maps from ROS bags: Range readings, odometry and tf.

rosbags' AnyReader opens ROS 1 ``.bag``, ROS 2 sqlite3 and mcap bags alike (several files of one
recording are read as one, in time order). Only connections of the three known types are read at all;
the messages of every other type are counted from the bag's index without being deserialised.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from clients.ros.errors import BagError
from clients.ros.geometry import Pose2, yaw_from_quaternion

RANGE_TYPE = "sensor_msgs/msg/Range"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
TF_TYPE = "tf2_msgs/msg/TFMessage"
TF_TOPICS = ("/tf", "/tf_static")
INFRARED = 1  # sensor_msgs/Range.radiation_type (ULTRASOUND is 0)
# The epoch hashes this many messages (topic, bag time, raw bytes) and the bag's message count: the same
# bag gives the same epoch, so a second import is deduplicated by the server scan by scan.
EPOCH_MESSAGES = 1000
MAX_COVARIANCE = 1e6  # the wire's bound on a pose_covariance element
# x, y and yaw rows/columns of ROS's 6x6 (x, y, z, rot x, rot y, rot z) pose covariance.
_XY_YAW = (0, 1, 5)

SensorKey = tuple[str, str]  # (topic, frame_id)


@dataclass(frozen=True)
class SensorInfo:
    """What a sensor's first Range message says about it."""

    topic: str
    frame_id: str
    kind: str  # "sonar" or "ir"
    field_of_view_rad: float
    min_range_m: float
    max_range_m: float


@dataclass(frozen=True)
class PoseSample:
    stamp_ns: int
    pose: Pose2
    covariance: tuple[float, ...] | None  # row-major 3x3 of (x, y, yaw), or None


@dataclass
class BagContents:
    """Everything read from the bags, in bag order (``readings`` are (stamp_ns, sensor, range_m))."""

    readings: list[tuple[int, SensorKey, float]] = field(default_factory=list)
    sensors: dict[SensorKey, SensorInfo] = field(default_factory=dict)
    odometry: list[PoseSample] = field(default_factory=list)
    # child frame -> (parent frame, transform): /tf_static, and the first /tf transform of other frames
    static_tf: dict[str, tuple[str, Pose2]] = field(default_factory=dict)
    # (parent, child) -> samples of the moving transforms (map -> odom, odom -> base)
    dynamic_tf: dict[tuple[str, str], list[PoseSample]] = field(default_factory=dict)
    messages_read: int = 0
    not_read: Counter[str] = field(default_factory=Counter)  # "topic (type)" -> messages left unread
    skipped: Counter[str] = field(default_factory=Counter)
    range_topics: tuple[str, ...] = ()
    odom_topic: str | None = None
    epoch: int = 0


def stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def frame(name: str) -> str:
    """ROS 1 frame ids may start with '/'; tf2 names do not."""
    return name.lstrip("/")


def covariance_block(cov36: Sequence[float]) -> tuple[float, ...] | None:
    """The (x, y, yaw) 3x3 block of a 6x6 covariance, or None when it is no covariance at all: all zeros
    (unknown, the common default), a -1 first element (ROS's "not given"), a non-finite or huge value
    (some drivers write 1e9 for "unknown"), or not symmetric positive semi-definite."""
    block = tuple(float(cov36[6 * i + j]) for i in _XY_YAW for j in _XY_YAW)
    if not all(math.isfinite(v) and abs(v) <= MAX_COVARIANCE for v in block) or all(v == 0.0 for v in block) \
            or block[0] < 0.0:
        return None
    return block if _is_covariance(block) else None


def _is_covariance(c: tuple[float, ...]) -> bool:
    """Symmetric and positive semi-definite (every principal minor >= 0), as the wire requires."""
    tol = 1e-9 * max(1.0, *(abs(v) for v in c))
    if any(abs(c[3 * i + j] - c[3 * j + i]) > tol for i in range(3) for j in range(i)):
        return False
    minors2 = (c[0] * c[4] - c[1] ** 2, c[0] * c[8] - c[2] ** 2, c[4] * c[8] - c[5] ** 2)
    det = (c[0] * (c[4] * c[8] - c[5] * c[7]) - c[1] * (c[3] * c[8] - c[5] * c[6])
           + c[2] * (c[3] * c[7] - c[4] * c[6]))
    return min(c[0], c[4], c[8]) >= -tol and min(minors2) >= -tol and det >= -tol


def _transform_pose(t: Any) -> Pose2:
    q = t.rotation
    return Pose2(float(t.translation.x), float(t.translation.y),
                 yaw_from_quaternion(float(q.x), float(q.y), float(q.z), float(q.w)))


@dataclass(frozen=True)
class ReadSettings:
    range_topics: tuple[str, ...] | None = None  # None: every Range topic
    odom_topic: str | None = None  # None: the Odometry topic with the most messages
    odom_frame: str = "odom"
    map_frame: str = "map"
    base_frame: str = "base_link"


def range_sensor(topic: str, msg: Any) -> SensorInfo:
    """What a sensor_msgs/Range message says about its sensor (a sensor is a (topic, frame_id))."""
    kind = "ir" if int(msg.radiation_type) == INFRARED else "sonar"
    return SensorInfo(topic, frame(msg.header.frame_id), kind, float(msg.field_of_view), float(msg.min_range),
                      float(msg.max_range))


def odometry_sample(msg: Any) -> PoseSample:
    """A nav_msgs/Odometry as a planar pose with the x, y, yaw block of its covariance."""
    p = msg.pose.pose
    q = p.orientation
    pose = Pose2(float(p.position.x), float(p.position.y),
                 yaw_from_quaternion(float(q.x), float(q.y), float(q.z), float(q.w)))
    return PoseSample(stamp_ns(msg.header), pose, covariance_block(msg.pose.covariance))


def transforms(msg: Any) -> list[tuple[str, str, int, Pose2]]:
    """(parent, child, stamp_ns, planar transform) of each transform of a tf2_msgs/TFMessage."""
    return [(frame(t.header.frame_id), frame(t.child_frame_id), stamp_ns(t.header), _transform_pose(t.transform))
            for t in msg.transforms]


class _Reader:
    def __init__(self, settings: ReadSettings, contents: BagContents) -> None:
        self.s = settings
        self.c = contents
        self._moving = {(settings.map_frame, settings.odom_frame), (settings.odom_frame, settings.base_frame)}

    def on_range(self, topic: str, msg: Any) -> None:
        key = (topic, frame(msg.header.frame_id))
        if key not in self.c.sensors:
            self.c.sensors[key] = range_sensor(topic, msg)
        self.c.readings.append((stamp_ns(msg.header), key, float(msg.range)))

    def on_odometry(self, msg: Any) -> None:
        self.c.odometry.append(odometry_sample(msg))

    def on_tf(self, topic: str, msg: Any) -> None:
        for parent, child, stamp, pose in transforms(msg):
            if topic == "/tf" and (parent, child) in self._moving:
                self.c.dynamic_tf.setdefault((parent, child), []).append(PoseSample(stamp, pose, None))
            elif topic == "/tf_static" or child not in self.c.static_tf:
                self.c.static_tf[child] = (parent, pose)


def _open_error(paths: Sequence[Path], error: Exception) -> BagError:
    names = ", ".join(str(p) for p in paths)
    return BagError(f"cannot read {names}: {error}")


def read_bags(paths: Sequence[Path], settings: ReadSettings,
              progress: Callable[[int, int], None] | None = None) -> BagContents:
    """Read the bags into memory; ``progress(messages_read, messages_total)`` about once a second.

    Raises BagError when a bag cannot be opened or read.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    contents = BagContents()
    reader_state = _Reader(settings, contents)
    missing = [p for p in paths if not p.exists()]
    if missing:
        raise _open_error(missing, FileNotFoundError("no such file or directory"))
    try:
        with AnyReader(list(paths), default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            conns = list(reader.connections)
            ranges = [c for c in conns if c.msgtype == RANGE_TYPE
                      and (settings.range_topics is None or c.topic in settings.range_topics)]
            odoms = [c for c in conns if c.msgtype == ODOMETRY_TYPE]
            counts: Counter[str] = Counter()
            for c in odoms:
                counts[c.topic] += c.msgcount
            odom_topic = settings.odom_topic or (max(counts, key=lambda t: (counts[t], t)) if counts else None)
            tfs = [c for c in conns if c.msgtype == TF_TYPE and c.topic in TF_TOPICS]
            wanted = [*ranges, *(c for c in odoms if c.topic == odom_topic), *tfs]
            wanted_ids = {id(c) for c in wanted}
            for c in conns:
                if id(c) not in wanted_ids:
                    reason = "unknown_message_type" if c.msgtype not in (RANGE_TYPE, ODOMETRY_TYPE, TF_TYPE) \
                        else "topic_not_selected"
                    contents.skipped[reason] += c.msgcount
                    contents.not_read[f"{c.topic} ({c.msgtype})"] += c.msgcount
            contents.range_topics = tuple(sorted({c.topic for c in ranges}))
            contents.odom_topic = odom_topic
            total = sum(c.msgcount for c in wanted)
            digest = hashlib.sha256(f"{total}".encode())
            next_report = time.monotonic() + 1.0
            for n, (conn, bag_time_ns, raw) in enumerate(reader.messages(connections=wanted)):
                if n < EPOCH_MESSAGES:
                    digest.update(f"{conn.topic}\0{bag_time_ns}\0".encode())
                    digest.update(raw)
                contents.messages_read += 1
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception:  # one damaged message is skipped and counted; it does not end the import
                    contents.skipped["undecodable"] += 1
                    continue
                if conn.msgtype == RANGE_TYPE:
                    reader_state.on_range(conn.topic, msg)
                elif conn.msgtype == ODOMETRY_TYPE:
                    reader_state.on_odometry(msg)
                else:
                    reader_state.on_tf(conn.topic, msg)
                if progress is not None and n % 4096 == 0 and time.monotonic() >= next_report:
                    progress(contents.messages_read, total)
                    next_report = time.monotonic() + 1.0
    except BagError:
        raise
    except Exception as error:  # rosbags raises its own errors, OSError, sqlite3 and struct errors
        raise _open_error(paths, error) from None
    contents.epoch = int.from_bytes(digest.digest()[:8], "big") & (2**63 - 1)
    if progress is not None:
        progress(contents.messages_read, total)
    return contents
