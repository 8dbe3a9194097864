"""MemoryBackend: a MapBackend over dense numpy maps held in memory, for tests and demos.

Each map is one (height, width) float32 log-odds array whose cell [0, 0] has its lower-left corner
at origin_m. Regions outside the array read as unknown (0.0), like a sparse map's missing tiles.
Stored arrays are private read-only copies, so readers need no lock beyond fetching the record.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from schemas.api import Bounds, Health, MapSummary, RobotState
from schemas.grid import TILE_CELLS
from services.api.backend import MAX_REGION_CELLS, ChangeBatch, LocalGridData, Region, TileData
from services.api.cache import Bbox
from services.runtime.errors import BadRequestError, NotFoundError, RegionTooLargeError, UnavailableError

# Cell indices beyond this are not exactly representable in the float arithmetic of a bbox.
_MAX_CELL_INDEX = 2.0**52


@dataclass(frozen=True)
class _StoredMap:
    log_odds: np.ndarray
    origin_x_m: float
    origin_y_m: float
    resolution_m: float
    version: int
    model: str
    # (row_min, row_max_exclusive, col_min, col_max_exclusive) of the cells holding data, or None.
    data_extent: tuple[int, int, int, int] | None
    tiles: int
    scans_integrated: int
    readings_integrated: int
    last_stamp_ns: int = 0


def _data_extent(log_odds: np.ndarray) -> tuple[int, int, int, int] | None:
    rows = np.flatnonzero(log_odds.any(axis=1))
    cols = np.flatnonzero(log_odds.any(axis=0))
    if rows.size == 0:
        return None
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def _tile_count(log_odds: np.ndarray, origin_x_m: float, origin_y_m: float, resolution_m: float) -> int:
    rows, cols = np.nonzero(log_odds)
    if rows.size == 0:
        return 0
    col0 = round(origin_x_m / resolution_m)
    row0 = round(origin_y_m / resolution_m)
    tiles = np.unique(np.stack(((rows + row0) // TILE_CELLS, (cols + col0) // TILE_CELLS)), axis=1)
    return int(tiles.shape[1])


class MemoryBackend:
    """In-memory MapBackend. ``clock`` gives seconds for uptime (monotonic by default)."""

    def __init__(self, *, clock: Callable[[], float] = time.monotonic, zenoh: str = "disabled") -> None:
        self._clock = clock
        self._started_s = clock()
        self._zenoh = zenoh
        self._lock = threading.Lock()
        self._maps: dict[str, _StoredMap] = {}
        self._robots: dict[str, RobotState] = {}
        self._unavailable: str | None = None

    # -- filling it ---------------------------------------------------------------------------

    def add_map(
        self,
        map_id: str,
        log_odds: np.ndarray,
        origin_m: tuple[float, float] = (0.0, 0.0),
        resolution_m: float = 0.05,
        *,
        version: int = 1,
        model: str = "simplified",
        scans_integrated: int = 0,
        readings_integrated: int = 0,
        last_stamp_ns: int = 0,
    ) -> None:
        """Adds or replaces a map. log_odds: (height, width) finite floats, row 0 at the lowest y."""
        cells = np.array(log_odds, dtype=np.float32)
        if cells.ndim != 2:
            msg = f"log_odds must be 2-D (height, width), got shape {cells.shape}"
            raise ValueError(msg)
        if not np.isfinite(cells).all():
            msg = "log_odds must be finite"
            raise ValueError(msg)
        if not (math.isfinite(resolution_m) and resolution_m > 0.0):
            msg = f"resolution_m must be a positive number, got {resolution_m}"
            raise ValueError(msg)
        cells.flags.writeable = False
        origin_x_m, origin_y_m = float(origin_m[0]), float(origin_m[1])
        stored = _StoredMap(
            log_odds=cells,
            origin_x_m=origin_x_m,
            origin_y_m=origin_y_m,
            resolution_m=float(resolution_m),
            version=version,
            model=model,
            data_extent=_data_extent(cells),
            tiles=_tile_count(cells, origin_x_m, origin_y_m, resolution_m),
            scans_integrated=scans_integrated,
            readings_integrated=readings_integrated,
            last_stamp_ns=last_stamp_ns,
        )
        with self._lock:
            self._maps[map_id] = stored

    def set_version(self, map_id: str, version: int) -> None:
        with self._lock:
            self._maps[map_id] = replace(self._stored(map_id), version=version)

    def add_robot(self, state: RobotState) -> None:
        with self._lock:
            self._robots[state.robot_id] = state

    def set_unavailable(self, reason: str | None) -> None:
        """While reason is set, every query raises UnavailableError(reason)."""
        self._unavailable = reason

    # -- MapBackend ---------------------------------------------------------------------------

    def list_maps(self) -> list[MapSummary]:
        self._check_available()
        with self._lock:
            ids = sorted(self._maps)
        return [self.map_summary(map_id) for map_id in ids]

    def map_summary(self, map_id: str) -> MapSummary:
        self._check_available()
        with self._lock:
            stored = self._stored(map_id)
            robots = sorted(r.robot_id for r in self._robots.values() if r.map_id == map_id)
        return MapSummary(
            map_id=map_id,
            resolution_m=stored.resolution_m,
            tile_cells=TILE_CELLS,
            model=stored.model,
            version=stored.version,
            bounds=self._bounds(stored),
            tiles=stored.tiles,
            robots=robots,
            scans_integrated=stored.scans_integrated,
            readings_integrated=stored.readings_integrated,
            last_stamp_ns=stored.last_stamp_ns,
        )

    def read_dynamic(self, map_id: str, bbox_m: Bbox | None) -> Region:
        self._check_available()
        msg = f"map {map_id!r} keeps no dynamic layer"
        raise NotFoundError(msg)

    def region_version(self, map_id: str, bbox_m: Bbox | None) -> int:
        self._check_available()
        with self._lock:
            return self._stored(map_id).version

    def read_region(self, map_id: str, bbox_m: Bbox | None) -> Region:
        self._check_available()
        with self._lock:
            stored = self._stored(map_id)
        if bbox_m is None:
            row0, row1, col0, col1 = stored.data_extent or (0, 0, 0, 0)
        else:
            row0, row1, col0, col1 = self._bbox_extent(stored, bbox_m)
        if (row1 - row0) * (col1 - col0) > MAX_REGION_CELLS:
            msg = f"region of {row1 - row0} x {col1 - col0} cells is over the limit of {MAX_REGION_CELLS}"
            raise RegionTooLargeError(msg)
        height, width = stored.log_odds.shape
        out = np.zeros((row1 - row0, col1 - col0), dtype=np.float32)
        r0, r1 = max(row0, 0), min(row1, height)
        c0, c1 = max(col0, 0), min(col1, width)
        if r0 < r1 and c0 < c1:
            out[r0 - row0 : r1 - row0, c0 - col0 : c1 - col0] = stored.log_odds[r0:r1, c0:c1]
        return Region(
            map_id=map_id,
            log_odds=out,
            origin_x_m=stored.origin_x_m + col0 * stored.resolution_m,
            origin_y_m=stored.origin_y_m + row0 * stored.resolution_m,
            resolution_m=stored.resolution_m,
            version=stored.version,
        )

    def read_tile(self, map_id: str, tx: int, ty: int) -> TileData:
        """Tiles of the map frame's lattice (origin 0); only for maps with a lattice-aligned origin."""
        stored = self._stored_checked(map_id)
        res, t = stored.resolution_m, TILE_CELLS
        bbox = (tx * t * res, ty * t * res, (tx + 1) * t * res, (ty + 1) * t * res)
        region = self.read_region(map_id, bbox)
        data = region.log_odds if region.log_odds.shape == (t, t) and region.log_odds.any() else None
        return TileData(map_id, tx, ty, data, stored.version if data is not None else 0, res, t)

    def changes_since(self, map_id: str, version: int) -> ChangeBatch:
        stored = self._stored_checked(map_id)
        # No change log is kept: a follower behind the current version must reload.
        return ChangeBatch(map_id, [], version >= stored.version, stored.version)

    def local_grid(self, robot_id: str, *, blurred: bool = False) -> LocalGridData:
        self._check_available()
        msg = f"robot {robot_id!r} has no local grid here"
        raise NotFoundError(msg)

    def set_contribution_weight(self, map_id: str, robot_id: str, weight: float) -> int:
        self._stored_checked(map_id)
        msg = f"map {map_id!r} keeps no per-robot contributions"
        raise NotFoundError(msg)

    def contributions(self, map_id: str) -> dict[str, float]:
        self._stored_checked(map_id)
        return {}

    def read_region_at(self, map_id: str, resolution_m: float, bbox_m: Bbox | None) -> Region:
        stored = self._stored_checked(map_id)
        if resolution_m != stored.resolution_m:
            msg = "this backend keeps no contributions to rebuild the map at another resolution"
            raise BadRequestError(msg)
        return self.read_region(map_id, bbox_m)

    def graph(self, map_id: str, smoothing: float) -> dict[str, Any]:
        stored = self._stored_checked(map_id)
        return {"map_id": map_id, "version": stored.version, "smoothing": smoothing,
                "actions_deg": [-90, -60, -30, 0, 30, 60, 90], "nodes": [], "edges": [], "robots": {}}

    def graph_route(self, map_id: str, request: dict[str, Any]) -> dict[str, Any]:
        self._stored_checked(map_id)
        msg = "this backend keeps no trajectories, so its state graph is empty"
        raise BadRequestError(msg)

    def lines(self, map_id: str) -> tuple[list[dict[str, Any]], int]:
        stored = self._stored_checked(map_id)
        return [], stored.version

    def mapper_stats(self) -> dict[str, Any]:
        self._check_available()
        return {}

    def _stored_checked(self, map_id: str) -> _StoredMap:
        self._check_available()
        with self._lock:
            return self._stored(map_id)

    def list_robots(self) -> list[RobotState]:
        self._check_available()
        with self._lock:
            return [self._robots[robot_id] for robot_id in sorted(self._robots)]

    def robot_state(self, robot_id: str) -> RobotState:
        self._check_available()
        with self._lock:
            state = self._robots.get(robot_id)
        if state is None:
            msg = f"no robot {robot_id!r}"
            raise NotFoundError(msg)
        return state

    def health(self) -> Health:
        self._check_available()
        with self._lock:
            maps, robots = len(self._maps), len(self._robots)
        return Health(
            status="ok",
            zenoh=self._zenoh,
            journal_jseq=0,
            mapper_jseq=0,
            mapper_lag=0,
            maps=maps,
            robots=robots,
            uptime_s=self._clock() - self._started_s,
        )

    # -- internals ----------------------------------------------------------------------------

    def _check_available(self) -> None:
        reason = self._unavailable
        if reason is not None:
            raise UnavailableError(reason)

    def _stored(self, map_id: str) -> _StoredMap:
        stored = self._maps.get(map_id)
        if stored is None:
            msg = f"no map {map_id!r}"
            raise NotFoundError(msg)
        return stored

    @staticmethod
    def _bounds(stored: _StoredMap) -> Bounds:
        if stored.data_extent is None:
            return Bounds(x_min_m=0.0, y_min_m=0.0, x_max_m=0.0, y_max_m=0.0)
        row0, row1, col0, col1 = stored.data_extent
        s = stored.resolution_m
        return Bounds(
            x_min_m=stored.origin_x_m + col0 * s,
            y_min_m=stored.origin_y_m + row0 * s,
            x_max_m=stored.origin_x_m + col1 * s,
            y_max_m=stored.origin_y_m + row1 * s,
        )

    @staticmethod
    def _bbox_extent(stored: _StoredMap, bbox_m: Bbox) -> tuple[int, int, int, int]:
        """(row0, row1, col0, col1) of the array cells intersecting bbox, possibly outside the array."""
        x_min, y_min, x_max, y_max = bbox_m
        if not all(math.isfinite(v) for v in bbox_m):
            msg = "bbox must be finite"
            raise BadRequestError(msg)
        if not (x_min < x_max and y_min < y_max):
            msg = "bbox is empty or inverted"
            raise BadRequestError(msg)
        s = stored.resolution_m
        spans = (
            (x_min - stored.origin_x_m) / s,
            (x_max - stored.origin_x_m) / s,
            (y_min - stored.origin_y_m) / s,
            (y_max - stored.origin_y_m) / s,
        )
        if not all(abs(v) < _MAX_CELL_INDEX for v in spans):
            msg = "bbox lies outside the range of cell indices"
            raise BadRequestError(msg)
        if (spans[1] - spans[0]) * (spans[3] - spans[2]) > MAX_REGION_CELLS:
            msg = f"bbox covers more than {MAX_REGION_CELLS} cells"
            raise RegionTooLargeError(msg)
        col0, col1 = math.floor(spans[0]), max(math.ceil(spans[1]), math.floor(spans[0]) + 1)
        row0, row1 = math.floor(spans[2]), max(math.ceil(spans[3]), math.floor(spans[2]) + 1)
        return row0, row1, col0, col1
