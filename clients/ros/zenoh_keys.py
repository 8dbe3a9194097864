"""How ROS 2 topics appear as zenoh keys, for the two ways a ROS 2 robot's topics reach zenoh.

``ros2dds`` -- ``zenoh-bridge-ros2dds`` (checked against eclipse-zenoh/zenoh-plugin-ros2dds, its
``ros2_name_to_key_expr`` in src/ros2_utils.rs, 0.10/0.11 and 1.x): the topic name without its leading
``/``, prefixed by the bridge's own ``namespace`` setting when it is not ``/``. ``/r1/sonar`` with
bridge namespace ``/`` is ``r1/sonar``; with bridge namespace ``/bot`` it is ``bot/r1/sonar``. The key
carries no type: which topics are Range, Odometry and TFMessage is configuration. The payload is the
DDS sample: CDR with its 4-byte encapsulation header. TRANSIENT_LOCAL topics (``/tf_static``,
``/map``) are cached by the bridge: up to 1.0.x with a PublicationCache whose queryable is under
``@ros2_pub_cache/<bridge id>/<key>`` (src/route_publisher.rs, route_subscriber.rs), in later 1.x
releases with zenoh-ext's AdvancedPublisher cache (route_subscriber.rs declares an advanced subscriber
with ``detect_late_publishers``); the release where it switched is not pinned down here.

``rmw_zenoh`` -- ``rmw_zenoh_cpp`` (checked against ros2/rmw_zenoh docs/design.md, the jazzy and rolling
branches, 0.x): ``<domain_id>/<fully qualified name without the leading />/<DDS type name>/<type hash>``,
e.g. ``0/sonar/sensor_msgs::msg::dds_::Range_/RIHS01_9430...``; a namespace stays in the name
(``0/r1/sonar/...``). The type hash is REP-2016's RIHS01 on Jazzy and later; the humble branch writes
``TypeHashNotSupported``. Subscriptions here put ``*`` in the hash chunk (and, when the type is
not fixed, in the type chunk too, so a wrong type on a known topic is seen and counted). Payloads are
CDR with the encapsulation header; every publication carries an attachment (int64 sequence number,
int64 source timestamp in ns, a 16-byte publisher gid, zenoh-ext serialised: 33 bytes), without which
an rmw_zenoh subscriber drops the sample (rmw_subscription_data.cpp). TRANSIENT_LOCAL publishers are
AdvancedPublishers with a cache and publisher detection; subscribers query their history.

Topic names follow ROS: a name without a leading ``/`` is relative and resolved in ``namespace``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Layout = Literal["ros2dds", "rmw_zenoh"]
LAYOUTS: tuple[Layout, ...] = ("ros2dds", "rmw_zenoh")
ROS2DDS_PUB_CACHE = "@ros2_pub_cache"
HUMBLE_TYPE_HASH = "TypeHashNotSupported"


def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/Range`` -> ``sensor_msgs::msg::dds_::Range_`` (as DDS and rmw_zenoh name it)."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def ros_type_name(dds_type: str) -> str | None:
    """``sensor_msgs::msg::dds_::Range_`` -> ``sensor_msgs/msg/Range``; None for anything else."""
    parts = dds_type.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_") or len(parts[3]) < 2:
        return None
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def resolve(topic: str, namespace: str) -> str:
    """A ROS name made absolute: ``sonar`` in ``/r1`` is ``/r1/sonar``; ``/tf_static`` stays."""
    if topic.startswith("/"):
        return topic
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    return f"{ns}/{topic}"


@dataclass(frozen=True)
class KeyLayout:
    """Builds and parses the zenoh keys of one robot's ROS 2 topics."""

    layout: Layout
    namespace: str = "/"  # the ROS namespace relative names are resolved in
    domain_id: int = 0  # rmw_zenoh: ROS_DOMAIN_ID
    bridge_namespace: str = "/"  # ros2dds: the bridge's own ``namespace`` setting

    def _prefix(self) -> str:
        if self.layout == "rmw_zenoh":
            return str(self.domain_id)
        return self.bridge_namespace.strip("/")

    def topic_key(self, topic: str, ros_type: str | None = None, type_hash: str = "*") -> str:
        """The key (or key expression) of a topic; ``topic`` may hold ``*`` and ``**`` chunks.

        rmw_zenoh: ``ros_type`` None puts ``*`` in the type chunk.
        """
        name = resolve(topic, self.namespace).strip("/")
        prefix = self._prefix()
        key = f"{prefix}/{name}" if prefix else name
        if self.layout == "ros2dds":
            return key
        return f"{key}/{dds_type_name(ros_type) if ros_type else '*'}/{type_hash}"

    def parse(self, key: str) -> tuple[str, str | None] | None:
        """(absolute topic, ROS type or None) of a sample's key; None when the key is not of this layout.

        The type is None for ros2dds (keys carry none) and for an rmw_zenoh type chunk that is no
        DDS type name.
        """
        prefix = self._prefix()
        chunks = key.split("/")
        if prefix:
            head = prefix.split("/")
            if chunks[: len(head)] != head:
                return None
            chunks = chunks[len(head):]
        if self.layout == "ros2dds":
            return ("/" + "/".join(chunks), None) if chunks and all(chunks) else None
        if len(chunks) < 3:
            return None
        return "/" + "/".join(chunks[:-2]), ros_type_name(chunks[-2])

    def late_cache_keys(self, key: str) -> tuple[str, ...]:
        """Keys to query once for a TRANSIENT_LOCAL topic's history besides zenoh-ext's own (ros2dds up to
        1.0.x answers from its PublicationCache there); rmw_zenoh has only the AdvancedPublisher cache."""
        return (f"{ROS2DDS_PUB_CACHE}/*/{key}",) if self.layout == "ros2dds" else ()

    def own_cache_key(self, key: str, bridge_id: str) -> str | None:
        """Where this bridge answers a ros2dds bridge's history query for a topic it publishes."""
        return f"{ROS2DDS_PUB_CACHE}/{bridge_id}/{key}" if self.layout == "ros2dds" else None
