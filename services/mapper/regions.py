"""Regions of a map read at another resolution than its own (the mapper's read queries; served by the
embedded backend and by the mapper node's queryables)."""

from __future__ import annotations

import numpy as np

from schemas.map_data import MAX_REGION_CELLS, Region
from services.mapper.assembly import clamp_read
from services.mapper.map_state import region_cells
from services.mapper.service import MapperService


def region_at(mapper: MapperService, map_id: str, resolution_m: float,
              bbox_m: tuple[float, float, float, float] | None) -> Region:
    """A region of the map rebuilt at ``resolution_m`` (the whole touched map when ``bbox_m`` is None);
    RegionTooLargeError past MAX_REGION_CELLS, BadRequestError on a bad bbox."""
    tiles = mapper.render_at(map_id, resolution_m)
    cells = region_cells(bbox_m, resolution_m, tiles.touched_cell_bounds() if bbox_m is None else None,
                         MAX_REGION_CELLS)
    if cells is None:
        return Region(map_id, np.zeros((0, 0), np.float32), 0.0, 0.0, resolution_m, 0)
    ix0, iy0, w, h = cells
    data = clamp_read(tiles.read_logodds(ix0, iy0, w, h))
    return Region(map_id, data, ix0 * resolution_m, iy0 * resolution_m, resolution_m,
                  mapper.get_map(map_id).summary().version)
