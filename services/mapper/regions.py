"""Regions of a map read at another resolution than its own (the mapper's read queries; served by the
embedded backend and by the mapper node's queryables)."""

from __future__ import annotations

import math

import numpy as np

from schemas.map_data import MAX_REGION_CELLS, Region
from services.mapper.assembly import clamp_read
from services.mapper.service import MapperService
from services.runtime.errors import RegionTooLargeError


def region_at(mapper: MapperService, map_id: str, resolution_m: float,
              bbox_m: tuple[float, float, float, float] | None) -> Region:
    """A region of the map rebuilt at ``resolution_m`` (the whole touched map when ``bbox_m`` is None);
    RegionTooLargeError past MAX_REGION_CELLS."""
    tiles = mapper.render_at(map_id, resolution_m)
    if bbox_m is None:
        cells = tiles.touched_cell_bounds()
        if cells is None:
            return Region(map_id, np.zeros((0, 0), np.float32), 0.0, 0.0, resolution_m, 0)
        ix0, iy0, ix1, iy1 = cells
    else:
        ix0, iy0 = math.floor(bbox_m[0] / resolution_m), math.floor(bbox_m[1] / resolution_m)
        ix1, iy1 = math.ceil(bbox_m[2] / resolution_m) - 1, math.ceil(bbox_m[3] / resolution_m) - 1
    w, h = ix1 - ix0 + 1, iy1 - iy0 + 1
    if w * h > MAX_REGION_CELLS:
        msg = f"region of {w} x {h} cells exceeds the limit of {MAX_REGION_CELLS} cells"
        raise RegionTooLargeError(msg)
    data = clamp_read(tiles.read_logodds(ix0, iy0, w, h))
    return Region(map_id, data, ix0 * resolution_m, iy0 * resolution_m, resolution_m,
                  mapper.get_map(map_id).summary().version)
