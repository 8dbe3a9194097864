"""``sonarmap ros2-bridge``: a live ROS 2 robot, its topics carried over zenoh, mapped like any robot.

Two zenoh sessions, which are one unless asked otherwise:

- the server's: ``--connect`` (client mode, scouting off, schemas/zenoh_conf.py) or ``--zenoh-config``,
  the robot's own zenoh.json5 from ``sonarmap secure-config`` (its user and password, or certificate),
  under which the router lets it publish its config and scans and read its acks, and nothing else;
- the ROS side's: ``--ros-connect`` / ``--ros-zenoh-config`` when the robot's ROS traffic is on another
  zenoh network than the server (it must be, on a secured deployment: the robot's identity may not
  read ROS topics or publish /map there).

The map comes back over HTTP (``--api-url``, ``--api-key`` with the read scope) and goes out on the ROS
side (clients/ros/map_out.py). A summary line is printed every ``--status-every`` seconds and at the end.
"""

from __future__ import annotations

import contextlib
import re
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import zenoh

from clients.planner import PlannerClient
from clients.ros.bridge import Bridge, BridgeSettings
from clients.ros.map_out import MapOut
from schemas.keys import ID_PATTERN
from schemas.zenoh_conf import zenoh_config_json5

Say = Callable[[str], None]


@dataclass(frozen=True)
class BridgeCliSettings:
    bridge: BridgeSettings
    connect: tuple[str, ...] = ()
    zenoh_config: Path | None = None
    ros_connect: tuple[str, ...] = ()
    ros_zenoh_config: Path | None = None
    publish_map: bool = True
    map_topic: str = "map"
    api_url: str = "http://127.0.0.1:8080"
    api_key: str | None = None
    map_every_s: float = 1.0
    status_every_s: float = 10.0


class BridgeConfigError(ValueError):
    """A bad id, or a zenoh config that cannot be read or opened."""


def _config(connect: tuple[str, ...], path: Path | None) -> zenoh.Config:
    if path is not None:
        try:
            return zenoh.Config.from_file(str(path))
        except (zenoh.ZError, OSError) as error:
            msg = f"cannot read the zenoh config {path}: {error}"
            raise BridgeConfigError(msg) from None
    return zenoh.Config.from_json5(zenoh_config_json5("client", connect=list(connect)))


@contextlib.contextmanager
def sessions(s: BridgeCliSettings) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """(ROS side, server side): the same session unless a ROS side of its own is asked for."""
    with contextlib.ExitStack() as stack:
        try:
            server = stack.enter_context(zenoh.open(_config(s.connect, s.zenoh_config)))
            ros = server
            if s.ros_connect or s.ros_zenoh_config is not None:
                ros = stack.enter_context(zenoh.open(_config(s.ros_connect, s.ros_zenoh_config)))
        except zenoh.ZError as error:
            msg = f"cannot open a zenoh session: {error}"
            raise BridgeConfigError(msg) from None
        yield ros, server


def check_ids(s: BridgeSettings) -> None:
    for name, value in (("--robot-id", s.robot_id), ("--map-id", s.map_id)):
        if not re.fullmatch(ID_PATTERN, value):
            msg = f"{name} {value!r} is not an id ([A-Za-z0-9][A-Za-z0-9_.-]{{0,63}})"
            raise BridgeConfigError(msg)


def run(s: BridgeCliSettings, say: Say, stop: threading.Event) -> int:
    """Bridge until ``stop`` is set; 0, or 2 when the robot's config cannot be made."""
    check_ids(s.bridge)
    with sessions(s) as (ros, server):
        bridge = Bridge(s.bridge, ros, server, say)
        bridge.start()
        map_out = None
        if s.publish_map:
            api = PlannerClient(s.api_url, timeout_s=10.0, api_key=s.api_key)
            map_out = MapOut(ros, s.bridge.keys, map_id=s.bridge.map_id, topic=s.map_topic, api=api,
                             distro=s.bridge.distro, every_s=s.map_every_s, bridge_id=f"sonarmap-{s.bridge.robot_id}")
            map_out.start()
        say(f"ready: robot {s.bridge.robot_id}, map {s.bridge.map_id}, layout {s.bridge.keys.layout}; subscribed to "
            f"{', '.join(bridge.subscribed)}" + (f"; the map on {map_out.key}" if map_out else ""))
        status = 0
        try:
            while not stop.wait(s.status_every_s):
                say(_line(bridge, map_out))
                if bridge.fatal is not None:
                    say(f"error: {bridge.fatal}")
                    status = 2
                    break
        finally:
            bridge.close()
            if map_out is not None:
                map_out.close()
        say(_line(bridge, map_out))
        return status


def _line(bridge: Bridge, map_out: MapOut | None) -> str:
    line = bridge.summary()
    if map_out is not None:
        errors = ", ".join(f"{k} {v}" for k, v in sorted(map_out.errors.items()))
        line += f"; map published {map_out.published}" + (f" (fetch errors: {errors})" if errors else "")
    return line


def main(s: BridgeCliSettings, say: Say, stop: threading.Event) -> int:
    try:
        return run(s, say, stop)
    except BridgeConfigError as error:
        say(f"error: {error}")
        return 2
