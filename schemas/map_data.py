"""The map data one role hands another: regions, tiles, tile changes and local grids (numpy arrays with
their frame). The mapper builds them, the api serves them (services/api/backend.py), and in a deployment
of several processes services/runtime/transport.py carries them over zenoh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Largest region one request may read: 16.7 M cells = 64 MiB of float32.
MAX_REGION_CELLS = 4096 * 4096


@dataclass(frozen=True)
class Region:
    """A dense copy of part of a map.

    log_odds: (height, width) float32, row 0 at the lowest y; 0.0 exactly means never observed.
    origin_x_m, origin_y_m: map coordinates of the lower-left corner of cell [0, 0].
    """

    map_id: str
    log_odds: np.ndarray
    origin_x_m: float
    origin_y_m: float
    resolution_m: float
    version: int = 0  # region_version at the time of the copy


@dataclass(frozen=True)
class TileData:
    """One global tile: (T, T) float32 clamped log-odds (rows = y) or None if never written."""

    map_id: str
    tx: int
    ty: int
    log_odds: np.ndarray | None
    version: int
    resolution_m: float
    tile_cells: int


@dataclass(frozen=True)
class ChangeBatch:
    """Tile changes after a version: records (version, ((tx, ty), ...)) in version order.

    ``complete`` is False when the change log no longer reaches back to the asked version (the
    follower must reload); ``version`` is the map's current version.
    """

    map_id: str
    records: list[tuple[int, tuple[tuple[int, int], ...]]]
    complete: bool
    version: int


@dataclass(frozen=True)
class LocalGridData:
    """A robot's local grid window: (size, size) float32 clamped log-odds with its anchor."""

    robot_id: str
    map_id: str
    log_odds: np.ndarray
    origin_x_m: float
    origin_y_m: float
    resolution_m: float
    anchor_pose: tuple[float, float, float]
    anchor_covariance: tuple[float, ...]
