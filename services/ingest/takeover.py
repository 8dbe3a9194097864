"""Two sources under one robot id: noticed from the traffic, said loudly once per robot.

Two robots (or a robot and a simulator) started with the same id publish on the same keys; the server
cannot tell their sessions apart (zenoh aggregates their liveliness tokens and the samples carry no
source), but their messages give them away:

- ``alternating_epochs``: new scans (not resends of settled ones) of two epochs interleave. A real reboot
  moves from one epoch to the next once (a few in-flight scans of the old one may arrive after the
  first of the new: ``SWITCHES`` is well above that).
- ``alternating_configs``: the config flips back to the one it replaced, again and again (each source
  re-sends its own on every connect and resend).

``SWITCHES`` flips within ``WINDOW_S`` seconds raise the flag (kept until a restart, with when it was
first seen); the ingest logs one WARNING per robot, the API shows it at ``GET /v1/robots/{id}``
(``id_conflict``) and ``/metrics`` as ``sonarmap_robot_id_conflict{robot,reason}``. Nothing is refused
because of it: the server cannot know which source is the right one.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

SWITCHES = 6
WINDOW_S = 30.0


@dataclass(frozen=True)
class Conflict:
    reason: str  # alternating_epochs | alternating_configs
    since_unix_s: float
    detail: str


@dataclass
class TakeoverWatch:
    """Per robot; ``flips`` are the times of the recent flips (bounded by SWITCHES)."""

    last_epoch: int | None = None
    last_config: int | None = None  # hash of the config payload in force
    previous_config: int | None = None
    epoch_flips: tuple[float, ...] = ()
    config_flips: tuple[float, ...] = ()
    conflict: Conflict | None = None

    def new_scan(self, epoch: int, now_unix_s: float) -> Conflict | None:
        """A scan that settled something new in ``epoch``; returns the conflict when it is first seen."""
        last, self.last_epoch = self.last_epoch, epoch
        if last is None or last == epoch:
            return None
        self.epoch_flips = _recent((*self.epoch_flips, now_unix_s), now_unix_s)
        if len(self.epoch_flips) >= SWITCHES:
            return self._raise("alternating_epochs", now_unix_s,
                               f"new scans of epochs {last} and {epoch} interleave ({len(self.epoch_flips)} switches "
                               f"in {WINDOW_S:.0f} s)")  # fmt: skip
        return None

    def new_config(self, payload: bytes, now_unix_s: float) -> Conflict | None:
        """A config that replaced the one in force; a flip back to the one before counts."""
        digest = int.from_bytes(hashlib.blake2b(payload, digest_size=8).digest(), "big")
        if digest == self.previous_config:
            self.config_flips = _recent((*self.config_flips, now_unix_s), now_unix_s)
        self.previous_config, self.last_config = self.last_config, digest
        if len(self.config_flips) >= SWITCHES:
            return self._raise("alternating_configs", now_unix_s,
                               f"two different configs replace each other ({len(self.config_flips)} flips in "
                               f"{WINDOW_S:.0f} s)")  # fmt: skip
        return None

    def _raise(self, reason: str, now_unix_s: float, detail: str) -> Conflict | None:
        if self.conflict is not None:
            return None
        self.conflict = Conflict(reason, now_unix_s, detail)
        return self.conflict


def _recent(flips: tuple[float, ...], now_unix_s: float) -> tuple[float, ...]:
    return tuple(t for t in flips[-SWITCHES:] if now_unix_s - t <= WINDOW_S)
