"""A small thread-safe LRU of rendered map responses, keyed by (map_id, version, format, bbox).

Routes run in the threadpool, so several threads may ask for the same missing key at once (many
clients polling a map that just changed version). Only the first renders it; the others wait for
that result instead of encoding the same bytes again.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from services.runtime.lru import SizedLRU

Bbox = tuple[float, float, float, float]


@dataclass(frozen=True)
class RenderKey:
    map_id: str
    version: int
    fmt: str
    bbox_m: Bbox | None


@dataclass(frozen=True)
class Rendered:
    """An encoded response body with what its headers need. version is the map version it shows."""

    body: bytes
    media_type: str
    version: int
    headers: tuple[tuple[str, str], ...] = ()


@dataclass
class _Flight:
    done: threading.Event = field(default_factory=threading.Event)
    value: Rendered | None = None


@dataclass(frozen=True)
class CacheStats:
    entries: int
    bytes: int
    hits: int
    misses: int


def _body_bytes(value: Rendered) -> int:
    return len(value.body)


class RenderCache:
    """LRU bounded by entry count and total body bytes; bodies above max_bytes are never kept."""

    def __init__(self, max_entries: int, max_bytes: int) -> None:
        self._lock = threading.Lock()
        self._entries: SizedLRU[RenderKey, Rendered] = SizedLRU(max_entries, max_bytes, _body_bytes, "bytes")
        self._inflight: dict[RenderKey, _Flight] = {}
        self._hits = 0
        self._misses = 0

    def get(self, key: RenderKey) -> Rendered | None:
        with self._lock:
            value = self._entries.get(key)
            if value is not None:
                self._hits += 1
            return value

    def put(self, key: RenderKey, value: Rendered) -> None:
        with self._lock:
            self._entries.put(key, value)

    def get_or_render(self, key: RenderKey, render: Callable[[], Rendered]) -> Rendered:
        """The cached value of key, else render() once however many threads ask concurrently.

        The result is stored under key with the version it actually shows (the map may have moved
        on between reading its version and reading its cells). Exceptions from render() propagate to
        the rendering thread; waiting threads then try themselves.
        """
        while True:
            with self._lock:
                value = self._entries.get(key)
                if value is not None:
                    self._hits += 1
                    return value
                flight = self._inflight.get(key)
                leader = flight is None
                if flight is None:
                    flight = _Flight()
                    self._inflight[key] = flight
                    self._misses += 1
            if leader:
                return self._lead(key, flight, render)
            flight.done.wait()
            if flight.value is not None:
                return flight.value

    def _lead(self, key: RenderKey, flight: _Flight, render: Callable[[], Rendered]) -> Rendered:
        try:
            value = render()
        except BaseException:
            with self._lock:
                del self._inflight[key]
            flight.done.set()
            raise
        with self._lock:
            del self._inflight[key]
            self._entries.put(replace(key, version=value.version), value)
        flight.value = value
        flight.done.set()
        return value

    def stats(self) -> CacheStats:
        with self._lock:
            return CacheStats(len(self._entries), self._entries.size, self._hits, self._misses)

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
