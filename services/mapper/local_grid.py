"""Robot-centred local grids (docs/algorithms.md §10.2): where the jitted updates write.

A local grid is a world-aligned window of ``size_cells`` x ``size_cells`` cells on the map's cell
lattice at the local resolution, centred on its robot and scrolling in whole cells as the robot moves,
so no interpolation is ever needed. It keeps its cumulative evidence (``tiles``, the grid the robot's
own queries read) and a snapshot of what has been fused into the global map (``fused``); the
difference is the increment the assembly adds next (10.3: fuse increments, never the cumulative grid,
or readings would be counted twice).

The anchor is the robot's pose and covariance at the last fusion. Cells that scroll out of the window
are fused first (their increment is zero afterwards) and then freed; cells whose evidence is held
(10.4: anchor too uncertain) stay until fused or until the memory bound drops them (counted).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.mapper import kernels_assembly
from services.mapper.tiles import FIXED_SCALE, TileMap

# Local tiles are small so the window (200 cells) spans few of them and freeing is fine-grained.
LOCAL_TILE_CELLS = 64
# A robot's local grid may keep at most this many tiles (window plus held evidence): 16 KiB each.
MAX_LOCAL_TILES = 512

Box = tuple[int, int, int, int]  # inclusive (ix0, iy0, ix1, iy1) cells


def union(a: Box | None, b: Box | None) -> Box | None:
    if a is None:
        return b
    if b is None:
        return a
    return min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])


@dataclass
class LocalGridStats:
    fusions: int = 0
    held_fusions: int = 0  # fusions postponed because the anchor was too uncertain (10.4)
    dropped_cells: int = 0  # held evidence freed unfused by the memory bound


@dataclass
class LocalGrid:
    robot_id: str
    resolution_m: float
    size_cells: int = 200
    tiles: TileMap = field(init=False)
    fused: TileMap = field(init=False)
    dirty: Box | None = None  # cells changed since the last fusion
    held: list[Box] | None = None  # boxes of cells with increments held back by the anchor policy
    anchor_pose: np.ndarray = field(default_factory=lambda: np.zeros(3))
    anchor_cov: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    centre_cell: tuple[int, int] = (0, 0)
    stats: LocalGridStats = field(default_factory=LocalGridStats)
    _scrolled_at: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        self.tiles = TileMap(self.resolution_m, LOCAL_TILE_CELLS)
        self.fused = TileMap(self.resolution_m, LOCAL_TILE_CELLS)

    def note_changed(self, box: Box) -> None:
        self.dirty = union(self.dirty, box)

    def set_anchor(self, pose: np.ndarray, cov: np.ndarray) -> None:
        self.anchor_pose = pose
        self.anchor_cov = cov
        res = self.resolution_m
        self.centre_cell = (math.floor(pose[0] / res), math.floor(pose[1] / res))

    def take_increment(self, box: Box, flag_tile_cells: int = 256) -> tuple[int, int, np.ndarray | None,
                                                                          list[tuple[int, int]]]:
        """(ix0, iy0, q(cumulative) - q(fused)) over the box as int64 fixed point (None: no change), and
        the snapshot moves to the cumulative (tiles.FIXED_SCALE); last, the keys of the tiles of
        ``flag_tile_cells`` cells that hold a non-zero of the increment, in row-major order (found in the
        same pass: the contribution and global maps allocate exactly those)."""
        ix0, iy0, ix1, iy1 = box
        # np.empty: the kernel writes every cell and flag (np.zeros of more than 1 KiB would let the GIL go, and
        # the mapper thread wait to get it back).
        inc = np.empty((iy1 - iy0 + 1, ix1 - ix0 + 1), np.int64)
        src_pool, src_lut, tx0, ty0 = self.tiles.window(ix0, iy0, ix1, iy1, allocate=False)
        # The snapshot needs a tile wherever the grid has one (and only there).
        dst_pool, dst_lut = self.fused.window_where(tx0, ty0, src_lut)
        ftc = flag_tile_cells
        fx0, fy0 = ix0 // ftc, iy0 // ftc
        flags = np.empty((iy1 // ftc - fy0 + 1, ix1 // ftc - fx0 + 1), np.uint8)
        nnz = kernels_assembly._take_increment_q(src_pool, src_lut, dst_pool, dst_lut, tx0, ty0,
                                                 self.tiles.tile_cells, ix0, iy0, FIXED_SCALE, inc, ftc, flags)
        if not nnz:
            return ix0, iy0, None, []
        return ix0, iy0, inc, [(int(fx0 + c), int(fy0 + r)) for r, c in zip(*np.nonzero(flags), strict=True)]

    def window_box(self) -> Box:
        half = self.size_cells // 2
        cx, cy = self.centre_cell
        return cx - half, cy - half, cx - half + self.size_cells - 1, cy - half + self.size_cells - 1

    def read_window(self) -> tuple[np.ndarray, float, float]:
        """((size, size) float32 cumulative evidence, origin_x_m, origin_y_m) centred on the robot."""
        ix0, iy0, _, _ = self.window_box()
        res = self.resolution_m
        return self.tiles.read_cells(ix0, iy0, self.size_cells, self.size_cells), ix0 * res, iy0 * res

    def needs_scroll(self, pose: np.ndarray) -> bool:
        """True once the robot has moved a quarter tile since the window was last looked at (the
        decision depends on the robot's own poses only, so scrolling happens at the same scans
        however the observations were batched)."""
        res, tc = self.resolution_m, self.tiles.tile_cells
        cell = (math.floor(pose[0] / res), math.floor(pose[1] / res))
        last = self._scrolled_at
        return last is None or max(abs(last[0] - cell[0]), abs(last[1] - cell[1])) >= tc // 4

    def scroll(self, pose: np.ndarray) -> None:
        """Free tiles wholly outside the window around pose whose evidence is fused (held ones stay,
        bounded). The caller fuses first: everything not held is then in the global map."""
        tc = self.tiles.tile_cells
        res = self.resolution_m
        self._scrolled_at = (math.floor(pose[0] / res), math.floor(pose[1] / res))
        self.centre_cell = self._scrolled_at
        wx0, wy0, wx1, wy1 = self.window_box()
        outside = [(tx, ty) for tx, ty in self.tiles.tile_keys()
                   if tx * tc > wx1 or (tx + 1) * tc - 1 < wx0 or ty * tc > wy1 or (ty + 1) * tc - 1 < wy0]
        keep_pending = []
        for key in outside:
            cur, snap = self.tiles.get_tile(*key), self.fused.get_tile(*key)
            pending = cur is not None and (snap is None or not np.array_equal(cur, snap))
            if pending:
                keep_pending.append(key)
                continue
            self.tiles.discard(key)
            self.fused.discard(key)
        excess = self.tiles.n_tiles - MAX_LOCAL_TILES
        # Farthest held tiles go first; sorted keys keep the choice deterministic among equals.
        cx, cy = self.centre_cell
        keep_pending.sort(key=lambda k: (-abs(k[0] * tc - cx) - abs(k[1] * tc - cy), k))
        for key in keep_pending[: max(0, excess)]:
            cur, snap = self.tiles.get_tile(*key), self.fused.get_tile(*key)
            assert cur is not None
            diff = cur if snap is None else cur - snap
            self.stats.dropped_cells += int(np.count_nonzero(diff))
            self.tiles.discard(key)
            self.fused.discard(key)
