"""A small thread-safe LRU of built costmaps, so repeated plans on an unchanged map do not rebuild them.

Keyed by ``CostmapKey``: the map, the versions of its static region and of its dynamic layer, the region
asked for and the costmap parameters. The versions come from the backend, so a map that changes gets a
new key and the old entry ages out. Bounded by entry count and by total cells (a costmap is one byte a
cell plus its padded copy). Two threads missing the same key at once may both build it; the second
result simply replaces the first.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

from services.planning.costmap import Costmap, UnknownPolicy
from services.runtime.lru import SizedLRU

Bbox = tuple[float, float, float, float]

DEFAULT_ENTRIES = 16
DEFAULT_CELLS = 64 << 20


@dataclass(frozen=True)
class CostmapParams:
    robot_radius_m: float
    unknown: UnknownPolicy
    inflation_m: float


@dataclass(frozen=True)
class CostmapKey:
    """dynamic_version is -1 for a map without a dynamic layer."""

    map_id: str
    static_version: int
    dynamic_version: int
    bbox_m: Bbox | None
    params: CostmapParams


@dataclass(frozen=True)
class CacheStats:
    entries: int
    cells: int
    hits: int
    misses: int


def _cells(value: Costmap) -> int:
    return int(value.cost.size)


class CostmapCache:
    def __init__(self, max_entries: int = DEFAULT_ENTRIES, max_cells: int = DEFAULT_CELLS) -> None:
        self._lock = threading.Lock()
        self._entries: SizedLRU[CostmapKey, Costmap] = SizedLRU(max_entries, max_cells, _cells, "cells")
        self._hits = 0
        self._misses = 0

    def get(self, key: CostmapKey) -> Costmap | None:
        with self._lock:
            value = self._entries.get(key)
            if value is None:
                self._misses += 1
                return None
            self._hits += 1
            return value

    def put(self, key: CostmapKey, value: Costmap) -> None:
        with self._lock:
            self._entries.put(key, value)

    def get_or_build(
        self, key: CostmapKey, build: Callable[[], tuple[CostmapKey, Costmap]]
    ) -> tuple[CostmapKey, Costmap, bool]:
        """(key, costmap, hit): the cached costmap of key, else build() stored under the key it returns
        (the versions it was actually built from, which may be newer than key's)."""
        cached = self.get(key)
        if cached is not None:
            return key, cached, True
        built_key, costmap = build()
        self.put(built_key, costmap)
        return built_key, costmap, False

    def stats(self) -> CacheStats:
        with self._lock:
            return CacheStats(len(self._entries), self._entries.size, self._hits, self._misses)
