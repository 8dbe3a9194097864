"""CDR in and out with rosbags' typestores: the messages the bridge reads, the OccupancyGrid it writes.

Two message definitions are in use at once: Jazzy added ``float32 variance`` to sensor_msgs/Range, so a
Jazzy Range is 4 bytes longer than a Humble one and neither decodes with the other's definition
(rosbags checks the size). The decoder tries the distro it was told first, then the other, and sticks
to what worked per topic, so a Humble robot through zenoh-bridge-ros2dds and a Jazzy robot on
rmw_zenoh both decode without a flag. Odometry, TFMessage and OccupancyGrid are the same in both.
"""

from __future__ import annotations

import functools
import struct
from typing import Any, Literal

import numpy as np

Distro = Literal["humble", "jazzy"]
DISTROS: tuple[Distro, ...] = ("humble", "jazzy")
OCCUPANCY_GRID_TYPE = "nav_msgs/msg/OccupancyGrid"
# CDR little-endian encapsulation (what ROS 2 writes on x86 and ARM).
_CDR_LE = b"\x00\x01\x00\x00"


@functools.cache
def _store(distro: Distro) -> Any:
    """One typestore per distro: rosbags generates each type's (de)serialiser once per store instance, and
    get_typestore makes a new instance at every call (tens of ms of code generation per message)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY if distro == "jazzy" else Stores.ROS2_HUMBLE)


class DecodeError(ValueError):
    """A payload no known definition of its type decodes."""


class Decoder:
    def __init__(self, prefer: Distro = "humble") -> None:
        other: Distro = "jazzy" if prefer == "humble" else "humble"
        self._stores = {prefer: _store(prefer), other: _store(other)}
        self._order: tuple[Distro, Distro] = (prefer, other)
        self._sticky: dict[tuple[str, str], Distro] = {}  # (topic, type) -> the distro that decoded it

    def decode(self, raw: bytes, ros_type: str, topic: str = "") -> Any:
        """The message, or DecodeError. Raw bytes must start with a CDR encapsulation header."""
        if len(raw) < 4 or raw[0] != 0 or raw[1] not in (0, 1):
            msg = "no CDR encapsulation header"
            raise DecodeError(msg)
        first = self._sticky.get((topic, ros_type))
        order = self._order if first is None else (first, *(d for d in self._order if d != first))
        for distro in order:
            try:
                msg = self._stores[distro].deserialize_cdr(raw, ros_type)
            except Exception:  # rosbags raises SerdeError, struct and index errors on a bad buffer
                continue
            self._sticky[(topic, ros_type)] = distro
            return msg
        msg = f"{len(raw)} bytes that decode as no known {ros_type}"
        raise DecodeError(msg)


def type_hash(ros_type: str, distro: Distro) -> str:
    """REP-2016's ``RIHS01_<sha256>`` of a type as that distro defines it (Humble's rmw_zenoh writes
    ``TypeHashNotSupported`` instead: see zenoh_keys.HUMBLE_TYPE_HASH)."""
    return str(_store(distro).hash_rihs01(ros_type))


def occupancy_grid_cdr(grid: dict[str, Any], distro: Distro = "jazzy") -> bytes:
    """CDR of nav_msgs/OccupancyGrid from the REST export's JSON (services/api/render.py occupancy_grid):
    the same header, info and cell values, so the ROS grid is the REST grid."""
    store = _store(distro)
    t = store.types
    header, info = grid["header"], grid["info"]
    origin = info["origin"]

    def time(stamp: dict[str, int]) -> Any:
        return t["builtin_interfaces/msg/Time"](sec=int(stamp["sec"]), nanosec=int(stamp["nanosec"]))

    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](**{k: float(origin["position"][k]) for k in "xyz"}),
        orientation=t["geometry_msgs/msg/Quaternion"](**{k: float(origin["orientation"][k]) for k in "xyzw"}))
    meta = t["nav_msgs/msg/MapMetaData"](
        map_load_time=time(info["map_load_time"]), resolution=float(info["resolution"]),
        width=int(info["width"]), height=int(info["height"]), origin=pose)
    msg = t[OCCUPANCY_GRID_TYPE](
        header=t["std_msgs/msg/Header"](stamp=time(header["stamp"]), frame_id=str(header["frame_id"])),
        info=meta, data=np.asarray(grid["data"], dtype=np.int8))
    raw = bytes(store.serialize_cdr(msg, OCCUPANCY_GRID_TYPE))
    assert raw[:4] == _CDR_LE
    return raw


def rmw_zenoh_attachment(seq: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """What rmw_zenoh subscribers require on a sample (rmw_zenoh AttachmentData, zenoh-ext serialisation):
    int64 LE sequence number, int64 LE timestamp, the gid's length (one LEB128 byte) and its 16 bytes."""
    if len(gid) != 16:
        msg = "an rmw_zenoh gid is 16 bytes"
        raise ValueError(msg)
    return struct.pack("<qqB", seq, source_timestamp_ns, 16) + gid
