"""Inflated costmap (Nav2 convention) from a log-odds grid, and the cell <-> map-coordinate helpers.

Input: (h, w) log-odds, rows = y (row 0 at the lowest y), cells of ``resolution_m``; cell (row, col)
covers [origin_x_m + col * res, origin_x_m + (col + 1) * res) x [origin_y_m + row * res, ... + res) and
its centre is the point a path passes through. Log-odds are clamped to +-L_MAX and read as
p = 1 / (1 + exp(-l)): occupied (lethal) where p >= OCCUPIED_THRESH, free where p <= FREE_THRESH,
unknown between (so a never-updated 0.0 is unknown).

Output: (h, w) uint8, Nav2 values. With d the distance between cell centres to the nearest lethal cell:

    254  lethal                    the occupied cells
    253  inscribed                 0 < d <= robot_radius_m: the robot centre may not be there
    1-252 graded                   floor(252 exp(-cost_scaling_per_m (d - robot_radius_m))) for
                                   d <= robot_radius_m + inflation_m (0 once the floor reaches it)
    0    free                      farther
    255  no information            unknown cells under unknown="forbid"

Unknown cells: "allow" costs them as free cells; "penalise" gives them max(inflation cost, unknown_cost)
(default 128: traversable, but a detour of up to 1.5x through known free space is preferred at
cost_weight 1); "forbid" makes them 255, impassable like lethal but told apart. Unknown cells are never
inflated: only occupied evidence is an obstacle.

Defaults: inflation_m 0.5 beyond the robot radius, cost_scaling_per_m 3.0, so the cost is 252 at the
inscribed edge, 92 at 1/3 m beyond it and 56 at the end of the band: a gradient over the whole band
(Nav2's default 10 /m is down to 252 e^-5 = 1 within 0.5 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from schemas.grid import FREE_THRESH, L_MAX, OCCUPIED_THRESH
from services.planning import kernels_costmap as kc
from services.runtime.errors import BadRequestError, RegionTooLargeError

UnknownPolicy = Literal["allow", "penalise", "forbid"]

COST_FREE = kc.COST_FREE
COST_MAX_GRADED = kc.COST_MAX_GRADED
COST_INSCRIBED = kc.COST_INSCRIBED
COST_LETHAL = kc.COST_LETHAL
COST_NO_INFORMATION = kc.COST_NO_INFORMATION

DEFAULT_INFLATION_M = 0.5
DEFAULT_COST_SCALING_PER_M = 3.0
DEFAULT_UNKNOWN_COST = 128
MAX_ROBOT_RADIUS_M = 5.0
MAX_INFLATION_M = 10.0
# 32 Mi cells (e.g. 5792 x 5792): the transform holds 8 bytes a cell, the planner about 20.
MAX_COSTMAP_CELLS = 1 << 25

_UNKNOWN_MODES: dict[str, int] = {
    "allow": kc.UNKNOWN_ALLOW,
    "penalise": kc.UNKNOWN_PENALISE,
    "forbid": kc.UNKNOWN_FORBID,
}


def _finite(name: str, value: float, lo: float, hi: float, *, lo_open: bool = False) -> float:
    """float(value) if finite and in [lo, hi] (or (lo, hi]), else BadRequestError."""
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        msg = f"{name} must be a number, got {value!r}"
        raise BadRequestError(msg) from exc
    if not math.isfinite(x) or x < lo or x > hi or (lo_open and x == lo):
        interval = f"({lo}, {hi}]" if lo_open else f"[{lo}, {hi}]"
        msg = f"{name} must be finite and in {interval}, got {value!r}"
        raise BadRequestError(msg)
    return x


@dataclass(frozen=True, eq=False)
class Costmap:
    """A costmap and its placement. ``cost`` (h, w) uint8 is read-only, a view into ``padded``
    (h + 2, w + 2) uint8 whose one-cell border is 255, the planner's frame. Cell indices are (row, col)
    = (y index, x index) from the origin; coordinates are metres in the map frame."""

    cost: np.ndarray
    resolution_m: float
    origin_x_m: float = 0.0
    origin_y_m: float = 0.0
    robot_radius_m: float = 0.0
    unknown: UnknownPolicy = "penalise"
    # (h, w) bool: the cells of neither class (free nor lethal) in the grid it was built from, which the cost
    # alone cannot tell from graded ones under "penalise"; pictures draw them neutral. None: not known.
    unknown_cells: np.ndarray | None = field(default=None, repr=False)
    padded: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        cost = self.cost
        if not isinstance(cost, np.ndarray) or cost.dtype != np.uint8 or cost.ndim != 2 or 0 in cost.shape:
            got = f"{cost.dtype} {cost.shape}" if isinstance(cost, np.ndarray) else type(cost).__name__
            msg = f"cost must be a non-empty (h, w) uint8 array, got {got}"
            raise BadRequestError(msg)
        _finite("resolution_m", self.resolution_m, 0.0, math.inf, lo_open=True)
        _finite("origin_x_m", self.origin_x_m, -math.inf, math.inf)
        _finite("origin_y_m", self.origin_y_m, -math.inf, math.inf)
        _finite("robot_radius_m", self.robot_radius_m, 0.0, MAX_ROBOT_RADIUS_M)
        if self.unknown not in _UNKNOWN_MODES:
            msg = f"unknown must be one of {sorted(_UNKNOWN_MODES)}, got {self.unknown!r}"
            raise BadRequestError(msg)
        padded = np.full((cost.shape[0] + 2, cost.shape[1] + 2), COST_NO_INFORMATION, dtype=np.uint8)
        padded[1:-1, 1:-1] = cost
        padded.flags.writeable = False
        object.__setattr__(self, "padded", padded)
        object.__setattr__(self, "cost", padded[1:-1, 1:-1])

    @property
    def shape(self) -> tuple[int, int]:
        """(h, w) = (rows, cols)."""
        return int(self.cost.shape[0]), int(self.cost.shape[1])

    def passable(self) -> np.ndarray:
        """(h, w) bool: cells a robot centre may occupy (cost < 253)."""
        return np.asarray(self.cost < COST_INSCRIBED)

    def contains(self, row: int, col: int) -> bool:
        h, w = self.shape
        return 0 <= row < h and 0 <= col < w

    def world_to_cell(self, x_m: float, y_m: float) -> tuple[int, int]:
        """(row, col) of the cell whose half-open square holds (x_m, y_m); may lie outside the map."""
        res = self.resolution_m
        return math.floor((y_m - self.origin_y_m) / res), math.floor((x_m - self.origin_x_m) / res)

    def cell_to_world(self, row: int, col: int) -> tuple[float, float]:
        """(x_m, y_m) of the centre of cell (row, col)."""
        res = self.resolution_m
        return self.origin_x_m + (col + 0.5) * res, self.origin_y_m + (row + 0.5) * res

    def cells_to_world(self, cells: np.ndarray) -> np.ndarray:
        """(n, 2) float64 (x_m, y_m) cell centres of (n, 2) integer (row, col) cells."""
        rc = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
        res = self.resolution_m
        return np.column_stack((self.origin_x_m + (rc[:, 1] + 0.5) * res, self.origin_y_m + (rc[:, 0] + 0.5) * res))


def cell_classes(log_odds: np.ndarray) -> np.ndarray:
    """(h, w) uint8 classes (kernels_costmap.CLASS_*: free 0, unknown 1, lethal 2) of (h, w) log-odds."""
    return kc._classify(log_odds, L_MAX, OCCUPIED_THRESH, FREE_THRESH)


def build_costmap(
    log_odds: ArrayLike,
    resolution_m: float,
    origin_x_m: float,
    origin_y_m: float,
    robot_radius_m: float,
    *,
    unknown: UnknownPolicy = "penalise",
    inflation_m: float = DEFAULT_INFLATION_M,
    cost_scaling_per_m: float = DEFAULT_COST_SCALING_PER_M,
    unknown_cost: int = DEFAULT_UNKNOWN_COST,
) -> Costmap:
    """The inflated costmap of a (h, w) float log-odds grid (module docstring for the values).

    Raises BadRequestError for a grid that is not a non-empty 2-D float array or holds NaN, and for a
    parameter out of range; RegionTooLargeError above MAX_COSTMAP_CELLS cells.
    """
    grid = np.asarray(log_odds)
    if grid.dtype.kind != "f" or grid.ndim != 2 or 0 in grid.shape:
        msg = f"log_odds must be a non-empty (h, w) float array, got {grid.dtype} {grid.shape}"
        raise BadRequestError(msg)
    if grid.size > MAX_COSTMAP_CELLS:
        msg = f"costmap of {grid.shape[0]} x {grid.shape[1]} cells is above the limit of {MAX_COSTMAP_CELLS}"
        raise RegionTooLargeError(msg)
    if np.isnan(grid).any():
        msg = "log_odds must not hold NaN"
        raise BadRequestError(msg)
    res = _finite("resolution_m", resolution_m, 0.0, math.inf, lo_open=True)
    radius = _finite("robot_radius_m", robot_radius_m, 0.0, MAX_ROBOT_RADIUS_M, lo_open=True)
    inflation = _finite("inflation_m", inflation_m, 0.0, MAX_INFLATION_M)
    scaling = _finite("cost_scaling_per_m", cost_scaling_per_m, 0.0, math.inf)
    if unknown not in _UNKNOWN_MODES:
        msg = f"unknown must be one of {sorted(_UNKNOWN_MODES)}, got {unknown!r}"
        raise BadRequestError(msg)
    if isinstance(unknown_cost, bool) or not isinstance(unknown_cost, int | np.integer):
        msg = f"unknown_cost must be an integer, got {unknown_cost!r}"
        raise BadRequestError(msg)
    if not 0 <= unknown_cost <= COST_MAX_GRADED:
        msg = f"unknown_cost must be in [0, {COST_MAX_GRADED}] (traversable), got {unknown_cost}"
        raise BadRequestError(msg)
    cls = cell_classes(grid if grid.dtype in (np.float32, np.float64) else grid.astype(np.float32))
    d2 = kc._edt_sq(np.ascontiguousarray(cls == kc.CLASS_LETHAL).view(np.uint8))
    cost = kc._inflate(cls, d2, res, radius, inflation, scaling, _UNKNOWN_MODES[unknown], int(unknown_cost))
    return Costmap(cost, res, float(origin_x_m), float(origin_y_m), radius, unknown, cls == kc.CLASS_UNKNOWN)


def _palette() -> np.ndarray:
    lut = np.zeros((256, 3), dtype=np.uint8)
    t = np.arange(COST_MAX_GRADED + 1) / COST_MAX_GRADED
    lut[: COST_MAX_GRADED + 1, 0] = 255
    lut[: COST_MAX_GRADED + 1, 1] = np.rint(255.0 * np.clip(2.0 - 2.0 * t, 0.0, 1.0))
    lut[: COST_MAX_GRADED + 1, 2] = np.rint(255.0 * np.clip(1.0 - 2.0 * t, 0.0, 1.0))
    lut[COST_INSCRIBED] = (128, 0, 0)
    lut[COST_LETHAL] = (0, 0, 0)
    lut[COST_NO_INFORMATION] = (205, 205, 205)  # the grey of unknown in ROS map images
    lut.flags.writeable = False
    return lut


# Costs 0 -> 252: white -> yellow (126) -> red; inscribed maroon, lethal black, no information grey.
PALETTE = _palette()


def costmap_to_rgb(cost: np.ndarray) -> np.ndarray:
    """(h, w, 3) uint8 colours of (h, w) uint8 costs, same row order (row 0 = lowest y: flip for images)."""
    arr = np.asarray(cost)
    if arr.dtype != np.uint8 or arr.ndim != 2:
        msg = f"cost must be an (h, w) uint8 array, got {arr.dtype} {arr.shape}"
        raise BadRequestError(msg)
    return np.asarray(PALETTE[arr], dtype=np.uint8)
