"""The npy of a costmap's costs. Its picture is drawn by services/api/map_pictures.py and encoded by
services/runtime/png.py.
"""

from __future__ import annotations

import io

import numpy as np

from services.planning.costmap import COST_INSCRIBED, COST_NO_INFORMATION, Costmap


def costmap_npy(costmap: Costmap, *, mark_unknown: bool = False) -> bytes:
    """``np.save`` bytes of the (h, w) uint8 costs, row 0 at the lowest y; ``mark_unknown``: the cells the map
    does not know (Costmap.unknown_cells) below inscribed as 255 (no information), so a display can draw them
    neutral instead of in the colour of their penalty cost."""
    cost = costmap.cost
    if mark_unknown and costmap.unknown_cells is not None:
        cost = cost.copy()
        cost[costmap.unknown_cells & (cost < COST_INSCRIBED)] = COST_NO_INFORMATION
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(cost), allow_pickle=False)
    return buffer.getvalue()
