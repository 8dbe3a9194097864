"""Bags for the import tests, written with rosbags' own writers from simulated scans.

``write_bag`` records a robot's config and scans as a ROS robot would publish them: the sensor mounts on
/tf_static (base_link -> sonar_NN), one sensor_msgs/Range per sensor and firing (stamped with the scan's
stamp, +inf for no echo) and a nav_msgs/Odometry per scan (the scan's pose and its covariance in the
x, y, yaw block). ``as_recorded`` gives the scans as the bag represents them (float32 ranges, the yaw
through its quaternion): what an import of the bag must send, bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from clients.ros.geometry import quaternion_from_yaw, yaw_from_quaternion
from schemas.wire import Pose2D, RobotConfig, Scan

FORMATS = ("ros1", "sqlite3", "mcap")


@dataclass(frozen=True)
class BagOptions:
    per_sensor_topics: bool = False  # /sonar/sonar_NN each, else one /sonar topic with a frame per sensor
    missing_tf: tuple[int, ...] = ()  # sensors whose mount is left out of /tf_static
    nan_every: int = 0  # every n-th reading is NaN (0: none)
    swap_every: int = 0  # every n-th scan's messages are written before the previous scan's (0: none)
    unknown_type: bool = False  # also record a std_msgs/String topic
    tf_pose: bool = False  # the pose on /tf (map -> odom fixed, odom -> base_link per scan), no odometry


def frame_of(i: int) -> str:
    return f"sonar_{i:02d}"


def file_name(fmt: str) -> str:
    return {"ros1": "run.bag", "sqlite3": "run_db3", "mcap": "run_mcap"}[fmt]


class Msgs:
    """Messages of one bag format (``ros1``, else ROS 2 CDR) built from the simulator's config and scans."""

    def __init__(self, fmt: str) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = fmt == "ros1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.ts.types:  # rosbags' noetic store leaves tf2_msgs out
            from rosbags.typesys import get_types_from_msg

            self.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                                "tf2_msgs/msg/TFMessage"))
        self.t = self.ts.types

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        stamp = self.t["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
        if self.ros1:
            return self.t["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)
        return self.t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def quaternion(self, yaw: float) -> Any:
        qx, qy, qz, qw = quaternion_from_yaw(yaw)
        return self.t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)

    def transform(self, stamp_ns: int, link: tuple[str, str], pose: tuple[float, float, float]) -> Any:
        t = self.t
        x, y, yaw = pose
        return t["geometry_msgs/msg/TransformStamped"](
            header=self.header(stamp_ns, link[0]), child_frame_id=link[1],
            transform=t["geometry_msgs/msg/Transform"](translation=t["geometry_msgs/msg/Vector3"](x=x, y=y, z=0.0),
                                                       rotation=self.quaternion(yaw)))

    def odometry(self, scan: Scan) -> Any:
        t = self.t
        cov = np.zeros(36)
        if scan.pose_covariance is not None:
            for a, i in enumerate((0, 1, 5)):
                for b, j in enumerate((0, 1, 5)):
                    cov[6 * i + j] = scan.pose_covariance[3 * a + b]
        point = t["geometry_msgs/msg/Point"](x=scan.odom.x_m, y=scan.odom.y_m, z=0.0)
        pose = t["geometry_msgs/msg/Pose"](position=point, orientation=self.quaternion(scan.odom.yaw_rad))
        zero = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        twist = t["geometry_msgs/msg/Twist"](linear=zero, angular=zero)
        return t["nav_msgs/msg/Odometry"](
            header=self.header(scan.stamp_ns, "odom"), child_frame_id="base_link",
            pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))

    def range(self, stamp_ns: int, frame_id: str, spec: Any, value: float, kind: str) -> Any:
        return self.t["sensor_msgs/msg/Range"](
            header=self.header(stamp_ns, frame_id), radiation_type=1 if kind == "ir" else 0,
            field_of_view=math.radians(spec.beam_width_deg), min_range=spec.min_range_m, max_range=spec.max_range_m,
            range=value)

    def serialize(self, msg: Any) -> bytes:
        if self.ros1:
            return bytes(self.ts.serialize_ros1(msg, msg.__msgtype__))
        return bytes(self.ts.serialize_cdr(msg, msg.__msgtype__))


def recorded_messages(m: Msgs, config: RobotConfig, scans: Sequence[Scan], options: BagOptions = BagOptions()
                      ) -> tuple[list[tuple[str, Any]], list[list[tuple[str, Any]]]]:
    """What the robot publishes, in order: (the latched /tf_static and, with unknown_type, /chatter; one batch
    of (topic, message) per scan), the batches in recording order (swap_every applied)."""
    t0 = scans[0].stamp_ns
    mounts = [m.transform(t0, ("base_link", frame_of(i)), (s.mount.x_m, s.mount.y_m, math.radians(s.mount.yaw_deg)))
              for i, s in enumerate(config.sensors) if i not in options.missing_tf]
    if options.tf_pose:
        mounts.append(m.transform(t0, ("map", "odom"), (0.0, 0.0, 0.0)))
    first: list[tuple[str, Any]] = [("/tf_static", m.t["tf2_msgs/msg/TFMessage"](transforms=mounts))]
    if options.unknown_type:
        first.append(("/chatter", m.t["std_msgs/msg/String"](data="hello")))
    batches: list[list[tuple[str, Any]]] = []
    n = 0
    for scan in scans:
        batch: list[tuple[str, Any]] = []
        if options.tf_pose:
            pose = (scan.odom.x_m, scan.odom.y_m, scan.odom.yaw_rad)
            tf = m.transform(scan.stamp_ns, ("odom", "base_link"), pose)
            batch.append(("/tf", m.t["tf2_msgs/msg/TFMessage"](transforms=[tf])))
        else:
            batch.append(("/odom", m.odometry(scan)))
        for i, (spec, r) in enumerate(zip(config.sensors, scan.ranges_m, strict=True)):
            n += 1
            value = math.nan if options.nan_every and n % options.nan_every == 0 else (math.inf if r is None else r)
            topic = f"/sonar/{frame_of(i)}" if options.per_sensor_topics else "/sonar"
            batch.append((topic, m.range(scan.stamp_ns, frame_of(i), spec, value, spec.kind)))
        batches.append(batch)
    if options.swap_every:
        for k in range(options.swap_every, len(batches), options.swap_every):
            batches[k - 1], batches[k] = batches[k], batches[k - 1]
    return first, batches


def write_bag(directory: Path, fmt: str, config: RobotConfig, scans: Sequence[Scan],
              options: BagOptions = BagOptions()) -> Path:
    """Write the bag in ``fmt`` (ros1, sqlite3, mcap) under ``directory`` (made if need be); return its path."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / file_name(fmt)
    m = Msgs(fmt)
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer as Writer1

        writer: Any = Writer1(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3)
    conns: dict[str, Any] = {}

    def put(topic: str, msg: Any, t_ns: int) -> None:
        if topic not in conns:
            conns[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=m.ts)
        writer.write(conns[topic], t_ns, m.serialize(msg))

    with writer:
        t0 = scans[0].stamp_ns
        first, batches = recorded_messages(m, config, scans, options)
        for topic, msg in first:
            put(topic, msg, t0)
        bag_t = t0
        for batch in batches:
            for topic, msg in batch:
                bag_t += 1000  # the recorder's receive times: increasing, whatever the header stamps say
                put(topic, msg, bag_t)
    return path


def as_recorded(scans: Sequence[Scan]) -> list[Scan]:
    """The scans as the bag holds them: ranges as float32, the yaw through its quaternion."""
    out = []
    for s in scans:
        yaw = yaw_from_quaternion(*quaternion_from_yaw(s.odom.yaw_rad))
        ranges = [None if r is None else float(np.float32(r)) for r in s.ranges_m]
        out.append(s.model_copy(update={"odom": Pose2D(x_m=s.odom.x_m, y_m=s.odom.y_m, yaw_rad=yaw),
                                        "ranges_m": ranges}))
    return out
