"""Grid conventions shared by mapper, api and clients.

A map is an unbounded sparse set of square tiles of TILE_CELLS x TILE_CELLS float32 log-odds cells.
Cell (i, j) covers [i*s, (i+1)*s) x [j*s, (j+1)*s) in the map frame (metres, y up); its tile is
(floor(i / TILE_CELLS), floor(j / TILE_CELLS)). Arrays are indexed [row = y, column = x], so row 0 is
the lowest y; images flip rows to put +y at the top. A cell that was never updated holds exactly 0.0
(p = 0.5) and is reported as unknown.
"""

from __future__ import annotations

import math

TILE_CELLS = 256
# Log-odds clamp of the update (docs/algorithms.md §2.1): p = 0.9991.
L_MAX = 7.0
# Nav2 map_server defaults for the trinary export.
OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.196


def cell_index(coord_m: float, resolution_m: float) -> int:
    """Index of the cell containing a map coordinate (floor, so negative coordinates work)."""
    return math.floor(coord_m / resolution_m)


def tile_index(cell: int) -> int:
    return cell // TILE_CELLS
