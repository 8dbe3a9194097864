"""Zenoh key space (docs/architecture.md §3). One place builds and parses every key."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

DEFAULT_PREFIX = "sonarmap"
API_VERSION = "v1"

# "alive" is a liveliness token a robot client declares while it is connected.
RobotKeyKind = Literal["config", "scan", "odom", "ack", "reject", "alive"]
ROBOT_KEY_KINDS: tuple[RobotKeyKind, ...] = ("config", "scan", "odom", "ack", "reject", "alive")

# Robot and map ids appear inside key expressions, so they must not contain key-expression syntax.
ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$"
_ID_RE = re.compile(ID_PATTERN)


def is_valid_id(value: str) -> bool:
    """True for ids usable as one chunk of a key expression (no '/', '*', '$', '?', '#')."""
    # fullmatch: "$" alone also matches before a final newline, which zenoh keys may carry.
    return bool(_ID_RE.fullmatch(value))


@dataclass(frozen=True)
class KeySpace:
    """Key expressions under one deployment prefix, e.g. ``sonarmap/v1/robots/r1/scan``."""

    prefix: str = DEFAULT_PREFIX

    @property
    def root(self) -> str:
        return f"{self.prefix}/{API_VERSION}"

    def robot(self, robot_id: str, kind: RobotKeyKind) -> str:
        return f"{self.root}/robots/{robot_id}/{kind}"

    def all_robots(self, kind: RobotKeyKind) -> str:
        """Wildcard over every robot, e.g. the ingest's subscription to all scans."""
        return f"{self.root}/robots/*/{kind}"

    def all_robot_keys(self) -> str:
        """Wildcard over every key of every robot (each kind): the ingest takes configs and scans through one
        subscriber, so that it sees them in the order they arrived."""
        return f"{self.root}/robots/*/*"

    def tile(self, map_id: str, tx: int, ty: int) -> str:
        return f"{self.root}/maps/{map_id}/tiles/{tx}/{ty}"

    # -- between the server's roles (docs/architecture.md §2): ingest -> mapper -> api

    def observations(self, map_id: str) -> str:
        """Released observations of one map, in release order (ingest publishes, its mapper subscribes)."""
        return f"{self.root}/maps/{map_id}/observations"

    def released(self, map_id: str) -> str:
        """Ingest queryable: released observations of a map from a release number on (catch-up)."""
        return f"{self.root}/ingest/released/{map_id}"

    def ingest_query(self, op: str) -> str:
        return f"{self.root}/ingest/q/{op}"

    def map_changes(self, map_id: str) -> str:
        """Tile-change notices of a map (the mapper publishes after each batch)."""
        return f"{self.root}/maps/{map_id}/changes"

    def map_query(self, map_id: str, op: str) -> str:
        """Mapper queryables of one map: summary, region, tile, changes, contributions, ..."""
        return f"{self.root}/maps/{map_id}/q/{op}"

    def robot_query(self, robot_id: str, op: str) -> str:
        """Mapper queryables of one robot: pose, local-grid."""
        return f"{self.root}/robots/{robot_id}/q/{op}"

    def mapper_query(self, node_id: str, op: str) -> str:
        return f"{self.root}/mappers/{node_id}/q/{op}"

    def parse_robot_key(self, key: str) -> tuple[str, RobotKeyKind] | None:
        """(robot_id, kind) of a robot key under this prefix, or None if the key is not one."""
        head = f"{self.root}/robots/"
        if not key.startswith(head):
            return None
        parts = key[len(head) :].split("/")
        if len(parts) != 2:
            return None
        robot_id, kind = parts
        if kind not in ROBOT_KEY_KINDS or not is_valid_id(robot_id):
            return None
        return robot_id, kind
