"""A simulated ROS 2 robot on zenoh, as zenoh-bridge-ros2dds or rmw_zenoh would carry its topics.

``RosTalker`` publishes CDR messages (tests/rosbag_maker.py's, so a bag of the same run holds the same
bytes) on a layout's keys: per key one publisher (rmw_zenoh's with its attachment), and for
TRANSIENT_LOCAL topics an AdvancedPublisher with a cache, so a subscriber that comes later still gets
them, as from rmw_zenoh.
"""

from __future__ import annotations

import os
import time
from typing import Any

import zenoh
import zenoh.ext

from clients.ros.cdr import rmw_zenoh_attachment, type_hash
from clients.ros.zenoh_keys import KeyLayout
from tests.rosbag_maker import Msgs

LATCHED = ("tf_static",)  # last chunk of the TRANSIENT_LOCAL topics


class RosTalker:
    def __init__(self, session: zenoh.Session, keys: KeyLayout, distro: str = "humble") -> None:
        self.session = session
        self.keys = keys
        self.m = Msgs("mcap")  # ROS 2 Humble definitions, CDR
        self._distro = distro
        self._pubs: dict[str, Any] = {}
        self._gid = os.urandom(16)
        self._seq = 0

    def key(self, topic: str, ros_type: str) -> str:
        if self.keys.layout == "ros2dds":
            return self.keys.topic_key(topic)
        return self.keys.topic_key(topic, ros_type, type_hash(ros_type, "humble"))

    def publisher(self, topic: str, ros_type: str) -> Any:
        key = self.key(topic, ros_type)
        pub = self._pubs.get(key)
        if pub is None:
            if topic.rsplit("/", 1)[-1] in LATCHED:
                pub = zenoh.ext.declare_advanced_publisher(
                    self.session, key, cache=zenoh.ext.CacheConfig(1), publisher_detection=True,
                    sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=0.5))
            else:
                pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            self._pubs[key] = pub
        return pub

    def attachment(self) -> bytes | None:
        """The next sample's rmw_zenoh attachment (None for ros2dds, which has none)."""
        if self.keys.layout != "rmw_zenoh":
            return None
        self._seq += 1
        return rmw_zenoh_attachment(self._seq, time.time_ns(), self._gid)

    def put_raw(self, topic: str, ros_type: str, raw: bytes) -> None:
        self.publisher(topic, ros_type).put(raw, attachment=self.attachment())

    def put(self, topic: str, msg: Any) -> None:
        self.put_raw(topic, msg.__msgtype__, self.m.serialize(msg))

    def wait_matched(self, topic: str, ros_type: str, timeout_s: float = 20.0) -> bool:
        """Until a subscriber (the bridge's) matches the topic's publisher: a put before that is lost."""
        pub = self.publisher(topic, ros_type)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pub.matching_status.matching:
                return True
            time.sleep(0.02)
        return False

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()
