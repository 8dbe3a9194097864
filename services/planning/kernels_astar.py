"""Numba kernels of the A* planner (services.planning.astar). Private: call astar.plan_path.

Arrays in, arrays out, never raise. The grid is the costmap's padded frame flattened: (h + 2) * (w + 2)
uint8 costs whose border is 255, so every neighbour index of an interior cell is valid and no bounds are
tested. A cell's step multiplier comes from a 256-entry table (``mult``): 1 + cost_weight * cost / 252 for
passable costs, <= 0 for impassable ones. A step into cell b costs its length (1 straight; ``diag_len``
diagonal: sqrt 2 for octile costs, 1 for the uniform model) times mult[cost[b]]. A diagonal step needs both
orthogonal cells it passes between to be passable (no corner cutting), unless ``cut_corners`` (only to
reproduce planners that allow it, such as pyastar2d).

The heuristic is the octile distance with diagonal ``diag_len`` (the Chebyshev distance when it is 1): no
step costs less than its length, so it is consistent, and a closed cell is never reopened. The key is
g + H_WEIGHT h with H_WEIGHT = 1 + 2^-30: among cells of (nearly) equal f, the one nearer the goal is
expanded first. Without it, rounding noise breaks those ties at random and an open room costs the whole
parallelogram of optimal paths (an empty 2000 x 2000 grid, corner to far edge: 743,314 expansions, with it
2,000: one a path cell). The price is the weighted-A* bound: the cost found is at most (1 + 2^-30) times
the optimum (9.3e-10 relative), with no reopening needed for the bound.

The open set is an indexed 4-ary heap of (f, cell) in two parallel arrays (float64 keys, int32 cells),
with pos[cell] its slot, and decrease-key in place. Lazy deletion (push again, skip stale entries on pop)
was measured first: on the 2000 x 2000 bench grid (seed 1) 47% of the pops were stale, and the search
took 290-320 ms against 195-205 ms with decrease-key, for the same path. A 4-ary heap beat a binary one
(1.5x with lazy deletion, 1.2x with decrease-key: half the levels, and the four children share a cache
line or two); an 8-ary one was no faster. The heap never holds more than the open cells.

The search state lives in caller-owned arrays, so ``_astar_search`` can stop after a number of expansions
(``stop_at``) and be resumed: the wrapper reads the clock between such chunks. It also stops before an
expansion that could overflow the heap, so the caller can grow it and resume.
"""

# ruff: noqa: PLR0917  (numba kernels: arrays and scalars in, positionally, as the callers pass them)

from __future__ import annotations

import math

import numpy as np
from numba import njit

STATUS_FOUND = 0
STATUS_NO_PATH = 1
STATUS_PAUSED = 2
STATUS_HEAP_FULL = 3

# Neighbour k of a cell, as (d_row, d_col): south, north, west, east (rows grow with y), then the
# diagonals SW, SE, NW, NE; pdir stores the k of the step into each cell.
NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1))

# Indices into the int64 state array.
ST_HEAP_SIZE = 0
ST_EXPANSIONS = 1

# Weight of the heuristic in the heap key (module docstring): ties towards the goal, cost <= H_WEIGHT x optimum.
H_WEIGHT = 1.0 + 2.0**-30

_kernel = njit(cache=True, nogil=True, error_model="numpy")
_inline = njit(cache=True, nogil=True, error_model="numpy", inline="always")


@_kernel
def _offsets(width: int) -> np.ndarray:
    """(8,) int64 flat offsets of the NEIGHBOURS in a padded grid of ``width`` columns."""
    return np.array([-width, width, -1, 1, -width - 1, -width + 1, width - 1, width + 1], dtype=np.int64)


@_inline
def _heuristic(r: int, c: int, gr: int, gc: int, diag_len: float) -> float:
    dr = abs(r - gr)
    dc = abs(c - gc)
    return (dr + dc) + (diag_len - 2.0) * min(dr, dc)


@_kernel
def _astar_start(
    width: int, start: int, goal: int, diag_len: float, pos: np.ndarray, hkey: np.ndarray, hidx: np.ndarray,
    state: np.ndarray,
) -> None:  # fmt: skip
    """Seed the search at padded cell ``start``: g (n,) float64 all 0, pos (n,) int32 all 0, heap, state.

    g encodes the cell sets without a separate array or an inf-filled one (np.zeros maps lazily zeroed
    pages; filling 8 bytes a cell cost as much as a search): 0 unvisited (every step costs >= 1, so only
    the start has g = 0, and it is expanded first), > 0 open with that g, < 0 closed. pos is 1 + the
    heap slot of an open cell, 0 otherwise.
    """
    sr = start // width
    gr = goal // width
    hkey[0] = H_WEIGHT * _heuristic(sr, start - sr * width, gr, goal - gr * width, diag_len)
    hidx[0] = start
    pos[start] = 1
    state[ST_HEAP_SIZE] = 1
    state[ST_EXPANSIONS] = 0


@_kernel
def _astar_search(
    cost: np.ndarray, width: int, mult: np.ndarray, goal: int, diag_len: float, cut_corners: bool,
    g: np.ndarray, pdir: np.ndarray, pos: np.ndarray, hkey: np.ndarray, hidx: np.ndarray, state: np.ndarray,
    stop_at: int,
) -> int:  # fmt: skip
    """Run A* until the goal is closed (STATUS_FOUND), the heap is empty (STATUS_NO_PATH), ``stop_at``
    expansions are done (STATUS_PAUSED) or the heap might overflow (STATUS_HEAP_FULL).

    cost (n,) uint8 padded flat grid, mult (256,) float64, g (n,) float64 and pos (n,) int32 (see
    _astar_start), pdir (n,) uint8 the neighbour index (0-7, NEIGHBOURS) of the step into each reached
    cell, hkey (cap,) float64 and hidx (cap,) int32 the heap, state (2,) int64.

    One function on purpose: helpers taking arrays, even inlined, left atomic reference-count updates
    of every array argument in the loop (~700 ns an expansion instead of ~150).
    """
    size = state[ST_HEAP_SIZE]
    expansions = state[ST_EXPANSIONS]
    cap = hkey.shape[0]
    w = width
    gr = goal // w
    gcol = goal - gr * w
    offs = _offsets(w)
    drow = np.array([-1, 1, 0, 0, -1, -1, 1, 1], dtype=np.int64)
    dcol = np.array([0, 0, -1, 1, -1, 1, -1, 1], dtype=np.int64)
    step = np.array([1.0, 1.0, 1.0, 1.0, diag_len, diag_len, diag_len, diag_len])
    m8 = np.empty(8)
    status = STATUS_NO_PATH
    while size > 0:
        if expansions >= stop_at:
            status = STATUS_PAUSED
            break
        if size + 8 > cap:
            status = STATUS_HEAP_FULL
            break
        cur = np.int64(hidx[0])
        pos[cur] = 0
        # Pop: move the last entry down from the root.
        size -= 1
        if size > 0:
            key = hkey[size]
            idx = hidx[size]
            i = 0
            while True:
                ch = 4 * i + 1
                if ch >= size:
                    break
                best = ch
                bk = hkey[ch]
                for q in range(ch + 1, min(ch + 4, size)):
                    if hkey[q] < bk:
                        bk = hkey[q]
                        best = q
                if bk >= key:
                    break
                hkey[i] = bk
                moved = hidx[best]
                hidx[i] = moved
                pos[moved] = i + 1
                i = best
            hkey[i] = key
            hidx[i] = idx
            pos[idx] = i + 1
        expansions += 1
        if cur == goal:
            status = STATUS_FOUND
            break
        g0 = g[cur]
        g[cur] = -1.0
        r = cur // w
        c = cur - r * w
        for k in range(4):
            m8[k] = mult[cost[cur + offs[k]]]
        # A diagonal needs both orthogonal cells beside it passable (unless cut_corners).
        m8[4] = mult[cost[cur + offs[4]]] if cut_corners or (m8[0] > 0.0 and m8[2] > 0.0) else -1.0
        m8[5] = mult[cost[cur + offs[5]]] if cut_corners or (m8[0] > 0.0 and m8[3] > 0.0) else -1.0
        m8[6] = mult[cost[cur + offs[6]]] if cut_corners or (m8[1] > 0.0 and m8[2] > 0.0) else -1.0
        m8[7] = mult[cost[cur + offs[7]]] if cut_corners or (m8[1] > 0.0 and m8[3] > 0.0) else -1.0
        for k in range(8):
            m = m8[k]
            if m <= 0.0:
                continue
            nb = cur + offs[k]
            ng = g0 + step[k] * m
            gv = g[nb]
            if ng < gv or gv == 0.0:  # closed cells have gv < 0
                g[nb] = ng
                pdir[nb] = k
                key = ng + H_WEIGHT * _heuristic(r + drow[k], c + dcol[k], gr, gcol, diag_len)
                # Insert, or decrease the key in place: sift up from the cell's slot.
                i = pos[nb] - 1
                if i < 0:
                    i = size
                    size += 1
                while i > 0:
                    up = (i - 1) >> 2
                    if hkey[up] <= key:
                        break
                    hkey[i] = hkey[up]
                    moved = hidx[up]
                    hidx[i] = moved
                    pos[moved] = i + 1
                    i = up
                hkey[i] = key
                hidx[i] = nb
                pos[nb] = i + 1
    state[ST_HEAP_SIZE] = size
    state[ST_EXPANSIONS] = expansions
    return status


@_kernel
def _trace_path(pdir: np.ndarray, width: int, start: int, goal: int) -> np.ndarray:
    """(n, 2) int64 unpadded (row, col) cells from padded cell ``start`` to ``goal`` along pdir."""
    offs = _offsets(width)
    n = 1
    cur = goal
    while cur != start:
        cur -= offs[pdir[cur]]
        n += 1
    out = np.empty((n, 2), dtype=np.int64)
    cur = goal
    for k in range(n - 1, -1, -1):
        r = cur // width
        out[k, 0] = r - 1
        out[k, 1] = cur - r * width - 1
        if k > 0:
            cur -= offs[pdir[cur]]
    return out


@_kernel
def _segment_clear(cost: np.ndarray, width: int, r0: int, c0: int, r1: int, c1: int) -> bool:
    """True if every cell the segment between the centres of padded cells (r0, c0) and (r1, c1) meets
    (supercover: both cells beside a grid corner the segment passes through) has cost < 253."""
    dr = r1 - r0
    dc = c1 - c0
    sr = 1 if dr > 0 else -1
    sc = 1 if dc > 0 else -1
    ar = abs(dr)
    ac = abs(dc)
    r = r0
    c = c0
    if cost[r * width + c] >= 253:
        return False
    ir = 0
    ic = 0
    while ir < ar or ic < ac:
        # Next grid line crossed: a column line at t = (2 ic + 1) / (2 ac), a row line at (2 ir + 1) / (2 ar).
        dec = (2 * ic + 1) * ar - (2 * ir + 1) * ac
        if dec == 0:
            if cost[r * width + c + sc] >= 253 or cost[(r + sr) * width + c] >= 253:
                return False
            r += sr
            c += sc
            ir += 1
            ic += 1
        elif dec < 0:
            c += sc
            ic += 1
        else:
            r += sr
            ir += 1
        if cost[r * width + c] >= 253:
            return False
    return True


@_kernel
def _shortcut_path(cost: np.ndarray, width: int, cells: np.ndarray) -> np.ndarray:
    """Indices into ``cells`` (n, 2) int64 unpadded path of the greedy line-of-sight shortcut: from each
    kept cell, the farthest next cell reached by extending while the segment stays clear."""
    n = cells.shape[0]
    keep = np.empty(n, dtype=np.int64)
    keep[0] = 0
    k = 1
    if n == 1:
        return keep[:1]
    a = 0
    j = 1
    while j < n - 1:
        if _segment_clear(cost, width, cells[a, 0] + 1, cells[a, 1] + 1, cells[j + 1, 0] + 1, cells[j + 1, 1] + 1):
            j += 1
        else:
            keep[k] = j
            k += 1
            a = j
            j = a + 1
    keep[k] = n - 1
    return keep[: k + 1]


@_kernel
def _path_measures(cells: np.ndarray, cost: np.ndarray, width: int, mult: np.ndarray, diag_len: float
                   ) -> tuple[float, float]:  # fmt: skip
    """(Euclidean length, model cost) in cells of an 8-connected (n, 2) unpadded path."""
    length = 0.0
    total = 0.0
    for k in range(1, cells.shape[0]):
        diag = cells[k, 0] != cells[k - 1, 0] and cells[k, 1] != cells[k - 1, 1]
        length += math.sqrt(2.0) if diag else 1.0
        total += (diag_len if diag else 1.0) * mult[cost[(cells[k, 0] + 1) * width + cells[k, 1] + 1]]
    return length, total
