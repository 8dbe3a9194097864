"""The ingest queue: bounded in bytes, one FIFO per robot, drained round-robin.

One robot flooding (valid or not) must neither exhaust the server's memory nor delay everyone's acks.
So the queue holds at most ``capacity_bytes`` of payloads (plus a per-entry overhead, so a flood of tiny
messages is bounded too), a robot may hold at most its fair share of it (the capacity divided among
the robots with something queued and one more, never less than ``robot_floor_bytes``: a flooder alone
holds at most half, so a robot arriving next always finds room), and a batch takes one message
of each robot in turn: an honest robot's scan waits for at most one turn of every other robot, not for
a flooder's backlog. ``put`` never blocks (it runs in zenoh's callback); a refused message is answered
``overloaded`` with retry by the worker, and the robot's resend covers it.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

# What a queued message costs beyond its payload (tuple, strings, deque slot): bounds floods of tiny ones.
ENTRY_OVERHEAD_BYTES = 256


@dataclass(frozen=True)
class Queued:
    robot_id: str
    kind: str
    # None: the payload was over the wire limit and is not kept (the worker refuses it as oversized).
    payload: bytes | None
    size_bytes: int

    @property
    def cost_bytes(self) -> int:
        return (len(self.payload) if self.payload is not None else 0) + ENTRY_OVERHEAD_BYTES


class FairQueue:
    def __init__(self, capacity_bytes: int, robot_floor_bytes: int) -> None:
        self.capacity_bytes = capacity_bytes
        self.robot_floor_bytes = min(robot_floor_bytes, capacity_bytes)
        self._lock = threading.Lock()
        self._nonempty = threading.Condition(self._lock)
        self._queues: dict[str, deque[Queued]] = {}
        self._robot_bytes: dict[str, int] = {}
        self._turns: deque[str] = deque()  # robots with something queued, in turn order
        self._bytes = 0
        self._items = 0

    def share_bytes(self, robot_id: str) -> int:
        """What robot_id may hold now: an equal part of the capacity among the robots queued (it included)
        and one more (the next to arrive)."""
        robots = len(self._queues) + (robot_id not in self._queues) + 1
        return max(self.robot_floor_bytes, self.capacity_bytes // robots)

    def put(self, item: Queued) -> bool:
        """Queue one message; False (nothing kept) if the queue or the robot's share is full."""
        cost = item.cost_bytes
        with self._lock:
            held = self._robot_bytes.get(item.robot_id, 0)
            if self._bytes + cost > self.capacity_bytes or held + cost > self.share_bytes(item.robot_id):
                return False
            q = self._queues.get(item.robot_id)
            if q is None:
                q = self._queues[item.robot_id] = deque()
                self._turns.append(item.robot_id)
            q.append(item)
            self._robot_bytes[item.robot_id] = held + cost
            self._bytes += cost
            self._items += 1
            self._nonempty.notify()
            return True

    def get_batch(self, max_items: int, max_bytes: int, timeout_s: float,
                  max_per_robot: int | None = None) -> list[Queued]:
        """Up to max_items messages (and about max_bytes), one per robot in turn, at most max_per_robot of
        any one robot (so a flooder's part of a batch, and the time the others' acks wait for it, is
        bounded); [] after timeout_s idle."""
        out: list[Queued] = []
        taken = 0
        per_robot: dict[str, int] = {}
        capped: list[str] = []
        limit = max_per_robot if max_per_robot is not None else max_items
        with self._lock:
            if not self._turns and not self._nonempty.wait_for(lambda: bool(self._turns), timeout_s):
                return out
            while self._turns and len(out) < max_items and taken < max_bytes:
                robot_id = self._turns.popleft()
                q = self._queues[robot_id]
                item = q.popleft()
                cost = item.cost_bytes
                out.append(item)
                taken += cost
                self._bytes -= cost
                self._items -= 1
                n = per_robot[robot_id] = per_robot.get(robot_id, 0) + 1
                if q:
                    self._robot_bytes[robot_id] -= cost
                    (capped if n >= limit else self._turns).append(robot_id)
                else:
                    del self._queues[robot_id], self._robot_bytes[robot_id]
            self._turns.extend(capped)  # their turn comes again in the next batch
        return out

    @property
    def queued(self) -> int:
        with self._lock:
            return self._items

    @property
    def queued_bytes(self) -> int:
        with self._lock:
            return self._bytes
