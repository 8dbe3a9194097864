"""An LRU bounded by entry count and by the total size of its values: the store behind the api's render
cache (services/api/cache.py) and the planner's costmap cache (services/planning/cache.py).

Not locked: its owners hold their own lock around it (the render cache guards its in-flight renders with
the same lock), and count hits and misses as their stats define them.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")


class SizedLRU(Generic[K, V]):
    """At most ``max_entries`` values of at most ``max_size`` total ``size_of``; a value larger than
    ``max_size`` is never kept, and ``max_entries == 0`` keeps nothing."""

    def __init__(self, max_entries: int, max_size: int, size_of: Callable[[V], int], unit: str) -> None:
        if max_entries < 0 or max_size < 0:
            msg = f"cache limits must be >= 0, got {max_entries} entries, {max_size} {unit}"
            raise ValueError(msg)
        self._max_entries = max_entries
        self._max_size = max_size
        self._size_of = size_of
        self._entries: OrderedDict[K, V] = OrderedDict()
        self.size = 0  # total size_of of the values held

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, key: K) -> V | None:
        """The value of key, now the most recently used; None if absent."""
        value = self._entries.get(key)
        if value is not None:
            self._entries.move_to_end(key)
        return value

    def put(self, key: K, value: V) -> None:
        """Store value under key (replacing any), then evict the least recently used beyond the bounds."""
        size = self._size_of(value)
        if self._max_entries == 0 or size > self._max_size:
            return
        old = self._entries.pop(key, None)
        if old is not None:
            self.size -= self._size_of(old)
        self._entries[key] = value
        self.size += size
        while len(self._entries) > self._max_entries or self.size > self._max_size:
            _, evicted = self._entries.popitem(last=False)
            self.size -= self._size_of(evicted)

    def clear(self) -> None:
        self._entries.clear()
        self.size = 0
