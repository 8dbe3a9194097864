"""A* path planning on a Costmap: validate the request, run the kernel in chunks, build the PlanResult.

Cost model. A step from a cell to one of its 8 neighbours costs its length in metres (resolution_m, or
sqrt 2 resolution_m diagonally) times 1 + cost_weight * cost / 252, with ``cost`` the costmap value of the
cell stepped into. Cells of cost >= 253 (inscribed, lethal, unknown under "forbid") are impassable, and a
diagonal step needs both orthogonal cells beside it passable. cost_model="uniform" prices a diagonal step
like a straight one (as pyastar2d does): for comparison runs, not for robots; so is corner_cutting=True,
which drops the diagonal rule (pyastar2d's graph is cost_model="uniform", corner_cutting=True).

Optimality: ties are broken towards the goal (kernels_astar.H_WEIGHT), so the cost returned is within a
factor 1 + 2^-30 of the least cost; it is exactly the cost of the path returned.

Limits. ``max_expansions`` is enforced exactly inside the kernel. ``time_limit_s`` cannot be: numba
kernels cannot read a clock cheaply, so the kernel runs in chunks of ``chunk_expansions`` expansions and
returns with its whole state in arrays the wrapper owns; the wrapper reads time.perf_counter between
chunks and resumes. The search may so overrun the limit by one chunk (65536 expansions: 7-10 ms at the
100-150 ns an expansion of a 2000 x 2000 search on one core); a search that finishes within its first
chunk always succeeds. elapsed_s counts the whole call (setup, search and path building).

Memory: 13 bytes a cell of the padded grid for the call (g float64, heap slot int32, step direction uint8;
allocated lazily zeroed, so only the pages the search reaches are touched), plus the heap.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from services.planning import kernels_astar as ka
from services.planning.costmap import COST_INSCRIBED, COST_LETHAL, COST_MAX_GRADED, Costmap
from services.planning.errors import (
    GoalBlockedError,
    NoPathError,
    OutsideMapError,
    PlanTimeoutError,
    StartBlockedError,
)
from services.runtime.errors import BadRequestError

CostModel = Literal["octile", "uniform"]

DEFAULT_COST_WEIGHT = 1.0
DEFAULT_TIME_LIMIT_S = 2.0
DEFAULT_CHUNK_EXPANSIONS = 1 << 16
MAX_COST_WEIGHT = 100.0
_DIAG_LEN = {"octile": math.sqrt(2.0), "uniform": 1.0}
_INITIAL_HEAP = 1 << 14


@dataclass(frozen=True, eq=False)
class PlanResult:
    """A planned path. cells (n, 2) int64 (row, col) from start to goal; path_m (n, 2) float64 (x_m, y_m)
    cell centres; length_m its Euclidean length; cost the model cost (metres weighted by cell costs; a
    diagonal counts resolution_m under "uniform"); the smoothed_* fields are set only when smoothing was
    asked for (a subsequence of cells, the corners of the shortcut polyline)."""

    cells: np.ndarray
    path_m: np.ndarray
    length_m: float
    cost: float
    expansions: int
    elapsed_s: float
    cost_model: CostModel
    smoothed_cells: np.ndarray | None = None
    smoothed_m: np.ndarray | None = None
    smoothed_length_m: float | None = None


def step_multipliers(cost_weight: float) -> np.ndarray:
    """(256,) float64: 1 + cost_weight * c / 252 for passable costs c < 253, -1 for impassable ones."""
    c = np.arange(256, dtype=np.float64)
    return np.where(c < COST_INSCRIBED, 1.0 + cost_weight * c / COST_MAX_GRADED, -1.0)


def _blocked_reason(cost: int) -> str:
    if cost == COST_INSCRIBED:
        return "within the robot radius of an obstacle (cost 253)"
    if cost == COST_LETHAL:
        return "an obstacle (cost 254)"
    return "unknown space and unknown='forbid' (cost 255)"


def _check_cell(costmap: Costmap, name: str, cell: tuple[int, int]) -> tuple[int, int]:
    try:
        row, col = (int(v) for v in cell)
    except (TypeError, ValueError) as exc:
        msg = f"{name} must be a (row, col) pair of integers, got {cell!r}"
        raise BadRequestError(msg) from exc
    if not costmap.contains(row, col):
        h, w = costmap.shape
        msg = f"{name} cell (row {row}, col {col}) is outside the {h} x {w} costmap"
        raise OutsideMapError(msg)
    value = int(costmap.cost[row, col])
    if value >= COST_INSCRIBED:
        msg = f"{name} cell (row {row}, col {col}) is blocked: {_blocked_reason(value)}"
        raise (StartBlockedError if name == "start" else GoalBlockedError)(msg)
    return row, col


def _check_limits(cost_weight: float, max_expansions: int | None, time_limit_s: float | None, chunk: int) -> None:
    if not (math.isfinite(cost_weight) and 0.0 <= cost_weight <= MAX_COST_WEIGHT):
        msg = f"cost_weight must be finite and in [0, {MAX_COST_WEIGHT}], got {cost_weight!r}"
        raise BadRequestError(msg)
    if max_expansions is not None and (isinstance(max_expansions, bool) or not 1 <= max_expansions < 1 << 62):
        msg = f"max_expansions must be a positive integer or None, got {max_expansions!r}"
        raise BadRequestError(msg)
    if time_limit_s is not None and not (math.isfinite(time_limit_s) and time_limit_s > 0.0):
        msg = f"time_limit_s must be finite and > 0, or None, got {time_limit_s!r}"
        raise BadRequestError(msg)
    if isinstance(chunk, bool) or not 1 <= chunk < 1 << 62:
        msg = f"chunk_expansions must be a positive integer, got {chunk!r}"
        raise BadRequestError(msg)


def plan_cells(
    costmap: Costmap,
    start_cell: tuple[int, int],
    goal_cell: tuple[int, int],
    *,
    cost_model: CostModel = "octile",
    cost_weight: float = DEFAULT_COST_WEIGHT,
    max_expansions: int | None = None,
    time_limit_s: float | None = DEFAULT_TIME_LIMIT_S,
    smooth: bool = False,
    corner_cutting: bool = False,
    chunk_expansions: int = DEFAULT_CHUNK_EXPANSIONS,
) -> PlanResult:
    """Least-cost 8-connected path between two (row, col) cells (module docstring for costs and limits).

    Raises OutsideMapError, StartBlockedError, GoalBlockedError, NoPathError, PlanTimeoutError (limit
    "expansions" or "time"), and BadRequestError for a malformed argument.
    """
    t0 = time.perf_counter()
    if cost_model not in _DIAG_LEN:
        msg = f"cost_model must be one of {sorted(_DIAG_LEN)}, got {cost_model!r}"
        raise BadRequestError(msg)
    _check_limits(cost_weight, max_expansions, time_limit_s, chunk_expansions)
    corner_cutting = bool(corner_cutting)
    sr, sc = _check_cell(costmap, "start", start_cell)
    gr, gc = _check_cell(costmap, "goal", goal_cell)
    diag_len = _DIAG_LEN[cost_model]
    mult = step_multipliers(cost_weight)
    grid = costmap.padded.reshape(-1)
    width = costmap.padded.shape[1]
    start, goal = (sr + 1) * width + sc + 1, (gr + 1) * width + gc + 1
    n = grid.shape[0]
    g = np.zeros(n)
    pdir = np.empty(n, dtype=np.uint8)
    pos = np.zeros(n, dtype=np.int32)
    cap = min(_INITIAL_HEAP, n + 8)  # decrease-key: never more entries than open cells
    hkey, hidx = np.empty(cap), np.empty(cap, dtype=np.int32)
    state = np.zeros(2, dtype=np.int64)
    ka._astar_start(width, start, goal, diag_len, pos, hkey, hidx, state)
    limit = max_expansions if max_expansions is not None else 1 << 62
    while True:
        stop_at = min(int(state[ka.ST_EXPANSIONS]) + chunk_expansions, limit)
        status = ka._astar_search(
            grid, width, mult, goal, diag_len, corner_cutting, g, pdir, pos, hkey, hidx, state, stop_at
        )
        expansions = int(state[ka.ST_EXPANSIONS])
        if status == ka.STATUS_FOUND:
            break
        if status == ka.STATUS_NO_PATH:
            msg = f"no path from cell {(sr, sc)} to cell {(gr, gc)}: they are not connected ({expansions} expansions)"
            raise NoPathError(msg, expansions)
        if status == ka.STATUS_HEAP_FULL:
            size, cap = int(state[ka.ST_HEAP_SIZE]), min(2 * hkey.shape[0], n + 8)
            hkey = np.concatenate((hkey[:size], np.empty(cap - size)))
            hidx = np.concatenate((hidx[:size], np.empty(cap - size, dtype=np.int32)))
            continue
        elapsed = time.perf_counter() - t0
        if expansions >= limit:
            msg = f"no path found within max_expansions={limit} ({elapsed:.3f} s)"
            raise PlanTimeoutError(msg, "expansions", expansions, elapsed)
        if time_limit_s is not None and elapsed > time_limit_s:
            msg = f"no path found within time_limit_s={time_limit_s} ({expansions} expansions in {elapsed:.3f} s)"
            raise PlanTimeoutError(msg, "time", expansions, elapsed)
    cells = ka._trace_path(pdir, width, start, goal)
    res = costmap.resolution_m
    length_cells, _ = ka._path_measures(cells, grid, width, mult, diag_len)
    smoothed_cells = smoothed_m = smoothed_length = None
    if smooth:
        smoothed_cells = cells[ka._shortcut_path(grid, width, cells)]
        smoothed_length = float(np.hypot(*np.diff(smoothed_cells, axis=0).T).sum()) * res
        smoothed_m = costmap.cells_to_world(smoothed_cells)
    return PlanResult(
        cells=cells,
        path_m=costmap.cells_to_world(cells),
        length_m=length_cells * res,
        cost=float(g[goal]) * res,
        expansions=expansions,
        elapsed_s=time.perf_counter() - t0,
        cost_model=cost_model,
        smoothed_cells=smoothed_cells,
        smoothed_m=smoothed_m,
        smoothed_length_m=smoothed_length,
    )


def plan_path(
    costmap: Costmap,
    start_xy_m: tuple[float, float],
    goal_xy_m: tuple[float, float],
    *,
    cost_model: CostModel = "octile",
    cost_weight: float = DEFAULT_COST_WEIGHT,
    max_expansions: int | None = None,
    time_limit_s: float | None = DEFAULT_TIME_LIMIT_S,
    smooth: bool = False,
    corner_cutting: bool = False,
    chunk_expansions: int = DEFAULT_CHUNK_EXPANSIONS,
) -> PlanResult:
    """``plan_cells`` between the cells holding two map points (x_m, y_m); same errors, and
    BadRequestError for a coordinate that is not a finite number."""
    cells = []
    for name, xy in (("start", start_xy_m), ("goal", goal_xy_m)):
        try:
            x, y = (float(v) for v in xy)
        except (TypeError, ValueError) as exc:
            msg = f"{name}_xy_m must be an (x_m, y_m) pair of numbers, got {xy!r}"
            raise BadRequestError(msg) from exc
        if not (math.isfinite(x) and math.isfinite(y)):
            msg = f"{name}_xy_m must be finite, got {xy!r}"
            raise BadRequestError(msg)
        cell = costmap.world_to_cell(x, y)
        if not costmap.contains(*cell):
            h, w = costmap.shape
            x0, y0 = costmap.origin_x_m, costmap.origin_y_m
            x1, y1 = x0 + w * costmap.resolution_m, y0 + h * costmap.resolution_m
            msg = f"{name} ({x:g}, {y:g}) m is outside the costmap [{x0:g}, {x1:g}) x [{y0:g}, {y1:g}) m"
            raise OutsideMapError(msg)
        cells.append(cell)
    return plan_cells(
        costmap,
        cells[0],
        cells[1],
        cost_model=cost_model,
        cost_weight=cost_weight,
        max_expansions=max_expansions,
        time_limit_s=time_limit_s,
        smooth=smooth,
        corner_cutting=corner_cutting,
        chunk_expansions=chunk_expansions,
    )
