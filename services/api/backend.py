"""What the api needs from the rest of the server: a read-only backend over maps and robots.

The embedded server (``sonarmap serve``) implements it in-process over the mapper and ingest
services; a multi-process deployment implements it with zenoh queries to mappers. Routes only ever
see this protocol.
"""

from __future__ import annotations

from typing import Any, Protocol

from schemas.api import Health, MapSummary, RobotState
from schemas.map_data import MAX_REGION_CELLS, ChangeBatch, LocalGridData, Region, TileData

__all__ = ["MAX_REGION_CELLS", "ChangeBatch", "LocalGridData", "MapBackend", "Region", "TileData"]



class MapBackend(Protocol):
    def list_maps(self) -> list[MapSummary]: ...

    def map_summary(self, map_id: str) -> MapSummary:
        """Raises NotFoundError for an unknown map."""
        ...

    def read_region(self, map_id: str, bbox_m: tuple[float, float, float, float] | None) -> Region:
        """Cells intersecting bbox (x_min, y_min, x_max, y_max in map metres), or the map's bounds if None.

        Raises NotFoundError (unknown map), BadRequestError (empty or inverted bbox),
        RegionTooLargeError (more than MAX_REGION_CELLS cells).
        """
        ...

    def region_version(self, map_id: str, bbox_m: tuple[float, float, float, float] | None) -> int:
        """Version of the region's content: it changes whenever a cell of the region may have changed.

        Cheap (no copy); the api keys its render cache and ETags on it, so a region nobody maps
        keeps its cached encodings while the rest of the map changes. Raises NotFoundError.
        """
        ...

    def read_dynamic(self, map_id: str, bbox_m: tuple[float, float, float, float] | None) -> Region:
        """The map's short-term dynamic layer (moving obstacles; never part of the static map), as
        log-odds decayed to the map's newest scan. Raises NotFoundError if the map keeps none."""
        ...

    def read_tile(self, map_id: str, tx: int, ty: int) -> TileData:
        """Raises NotFoundError for an unknown map."""
        ...

    def changes_since(self, map_id: str, version: int) -> ChangeBatch:
        """Raises NotFoundError for an unknown map."""
        ...

    def local_grid(self, robot_id: str, *, blurred: bool = False) -> LocalGridData:
        """Raises NotFoundError for a robot without a local grid. ``blurred``: the predictive form under
        the anchor's pose error (docs/algorithms.md §10.4), for navigation queries only."""
        ...

    def set_contribution_weight(self, map_id: str, robot_id: str, weight: float) -> int:
        """Re-weight (0 removes) a robot's contribution and rebuild the map; returns the new version."""
        ...

    def contributions(self, map_id: str) -> dict[str, float]:
        """robot_id -> weight of every robot that contributed to the map."""
        ...

    def read_region_at(self, map_id: str, resolution_m: float,
                       bbox_m: tuple[float, float, float, float] | None) -> Region:
        """The map rebuilt from its contributions at another resolution (an integer multiple of the
        local cells; docs/algorithms.md §10.5). Raises BadRequestError for another ratio."""
        ...

    def graph(self, map_id: str, smoothing: float) -> dict[str, Any]:
        """The map's state graph (schemas.api.StateGraph fields). Raises NotFoundError, BadRequestError."""
        ...

    def graph_route(self, map_id: str, request: dict[str, Any]) -> dict[str, Any]:
        """Most probable action sequence (schemas.api.RouteRequest in, RouteResult fields out); raises
        NotFoundError, BadRequestError (unknown states), planning.errors.NoPathError (unreachable)."""
        ...

    def lines(self, map_id: str) -> tuple[list[dict[str, Any]], int]:
        """(wall segments as WallSegment.to_dict, map version). Raises NotFoundError."""
        ...

    def mapper_stats(self) -> dict[str, Any]:
        """Counters of the mapper(s) for /metrics (MapperService.stats, summed over mappers)."""
        ...

    def list_robots(self) -> list[RobotState]: ...

    def robot_state(self, robot_id: str) -> RobotState:
        """Raises NotFoundError for a robot never seen."""
        ...

    def health(self) -> Health: ...
