"""Zenoh session configuration shared by server roles and clients: explicit endpoints, no scouting.

Multicast scouting and gossip are off and nothing listens unless asked: the server listens on
loopback by default, robots connect as clients (docs/zenoh.md: peers that find each other directly would
bypass a router's access control).
"""

from __future__ import annotations

import json
from typing import Any, Literal

DEFAULT_SERVER_LISTEN = "tcp/127.0.0.1:7447"

Mode = Literal["peer", "client", "router"]


def zenoh_config_dict(mode: Mode, listen: list[str] | None = None, connect: list[str] | None = None) -> dict[str, Any]:
    return {
        "mode": mode,
        "listen": {"endpoints": list(listen or [])},
        "connect": {"endpoints": list(connect or [])},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }


def zenoh_config_json5(mode: Mode, listen: list[str] | None = None, connect: list[str] | None = None) -> str:
    return json.dumps(zenoh_config_dict(mode, listen, connect))
