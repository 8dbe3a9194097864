"""Sparse, unbounded float32 log-odds map made of square tiles (conventions: schemas/grid.py).

Tiles live in one preallocated pool ndarray (capacity, T, T) that grows by doubling, plus a dict
(tx, ty) -> slot. Kernels address cells of several tiles through ``window``'s slot table and write the
pool in place, without copying tiles. A tile is allocated (zero-filled: 0.0 = unknown) the first time a
window covers it; reading never allocates.

Not thread safe: the caller (the mapper) serialises every call with its own lock, and must not keep a
pool from ``window`` across calls (growth replaces it).
"""

from __future__ import annotations

import hashlib
import struct

import numpy as np

from schemas.grid import TILE_CELLS
from services.mapper import kernels_assembly
from services.runtime.errors import BadRequestError

_INITIAL_CAPACITY = 4


# Fixed-point scale of int64 tile maps (the assembled global map and contributions): log-odds units of
# 2^-16. Sums of integers are exact and associative, so the assembled map does not depend on the
# order or grouping of the increments (mapper.kernels_assembly._take_increment_q).
FIXED_SCALE = float(1 << 16)


class TileMap:
    def __init__(self, resolution_m: float, tile_cells: int = TILE_CELLS, dtype: type = np.float32) -> None:
        if not (resolution_m > 0.0 and np.isfinite(resolution_m)):
            msg = f"resolution_m must be a positive finite number, got {resolution_m!r}"
            raise BadRequestError(msg)
        if tile_cells < 1:
            msg = f"tile_cells must be >= 1, got {tile_cells!r}"
            raise BadRequestError(msg)
        self._res = float(resolution_m)
        self._tc = int(tile_cells)
        if dtype not in (np.float32, np.int64):
            msg = f"dtype must be float32 or int64, got {dtype}"
            raise BadRequestError(msg)
        self.dtype = dtype
        self._pool = np.zeros((_INITIAL_CAPACITY, self._tc, self._tc), dtype=dtype)
        self._slots: dict[tuple[int, int], int] = {}
        self._touched: tuple[int, int, int, int] | None = None
        self._dirty: tuple[int, int, int, int] | None = None

    @property
    def resolution_m(self) -> float:
        return self._res

    @property
    def tile_cells(self) -> int:
        return self._tc

    @property
    def n_tiles(self) -> int:
        return len(self._slots)

    def tile_keys(self) -> list[tuple[int, int]]:
        return sorted(self._slots)

    def get_tile(self, tx: int, ty: int) -> np.ndarray | None:
        """(T, T) float32 view of tile (tx, ty), rows = y; None if never allocated."""
        slot = self._slots.get((tx, ty))
        return None if slot is None else self._pool[slot]

    def _allocate(self, key: tuple[int, int]) -> int:
        slot = self._slots.get(key)
        if slot is not None:
            return slot
        slot = len(self._slots)
        if slot == self._pool.shape[0]:
            grown = np.zeros((2 * self._pool.shape[0], self._tc, self._tc), dtype=self._pool.dtype)
            grown[:slot] = self._pool
            self._pool = grown
        self._slots[key] = slot
        return slot

    def ensure_tiles(self, keys: list[tuple[int, int]]) -> None:
        for key in keys:
            self._allocate((int(key[0]), int(key[1])))

    def window(
        self, ix0: int, iy0: int, ix1: int, iy1: int, *, allocate: bool = True
    ) -> tuple[np.ndarray, np.ndarray, int, int]:
        """Pool, slot table lut[ty - ty0, tx - tx0] (int32; -1 = no tile) and (tx0, ty0) of a cell range.

        The range is inclusive. With ``allocate`` (the default) every tile it touches exists afterwards;
        without, missing tiles stay -1 in the table and kernels skip their cells.
        """
        tc = self._tc
        tx0, tx1 = ix0 // tc, ix1 // tc
        ty0, ty1 = iy0 // tc, iy1 // tc
        if ty1 < ty0 or tx1 < tx0:
            return self._pool, np.full((max(ty1 - ty0 + 1, 0), max(tx1 - tx0 + 1, 0)), -1, np.int32), tx0, ty0
        # Rows built as lists and converted once: a numpy item assignment per tile cost more than the lookup.
        if allocate:
            rows = [[self._allocate((tx, ty)) for tx in range(tx0, tx1 + 1)] for ty in range(ty0, ty1 + 1)]
        else:
            get = self._slots.get
            rows = [[get((tx, ty), -1) for tx in range(tx0, tx1 + 1)] for ty in range(ty0, ty1 + 1)]
        return self._pool, np.array(rows, dtype=np.int32), tx0, ty0

    def window_where(self, tx0: int, ty0: int, like: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pool, lut) of the tiles where another map's slot table ``like`` (from its ``window``, same tile
        size and origin) has a tile, allocated here if missing (and only those: -1 elsewhere)."""
        rows = like.tolist()
        alloc = self._allocate
        out = [[alloc((tx0 + c, ty0 + r)) if s >= 0 else -1 for c, s in enumerate(row)] for r, row in enumerate(rows)]
        return self._pool, np.array(out, dtype=np.int32).reshape(like.shape)

    def read_cells(self, ix0: int, iy0: int, width: int, height: int) -> np.ndarray:
        """(height, width) copy (the map's dtype) of cells [ix0, ix0 + width) x [iy0, iy0 + height); 0 where no tile."""
        out = np.zeros((height, width), dtype=self._pool.dtype)
        if width <= 0 or height <= 0:
            return out
        tc = self._tc
        ix1, iy1 = ix0 + width - 1, iy0 + height - 1
        for ty in range(iy0 // tc, iy1 // tc + 1):
            for tx in range(ix0 // tc, ix1 // tc + 1):
                slot = self._slots.get((tx, ty))
                if slot is None:
                    continue
                cx0, cx1 = max(ix0, tx * tc), min(ix1, tx * tc + tc - 1)
                cy0, cy1 = max(iy0, ty * tc), min(iy1, ty * tc + tc - 1)
                out[cy0 - iy0 : cy1 - iy0 + 1, cx0 - ix0 : cx1 - ix0 + 1] = self._pool[
                    slot, cy0 - ty * tc : cy1 - ty * tc + 1, cx0 - tx * tc : cx1 - tx * tc + 1
                ]
        return out

    def read_logodds(self, ix0: int, iy0: int, width: int, height: int) -> np.ndarray:
        """(height, width) float32 log-odds (fixed point converted back for int64 maps)."""
        cells = self.read_cells(ix0, iy0, width, height)
        if self._pool.dtype == np.int64:
            return (cells.astype(np.float64) / FIXED_SCALE).astype(np.float32)
        return cells

    def add_cells(
        self, ix0: int, iy0: int, block: np.ndarray, *, weight: float = 1.0,
        changed: list[tuple[int, int]] | None = None,
    ) -> list[tuple[int, int]]:
        """cells += weight * block (int64 fixed point, exact) over [ix0, ix0 + w) x [iy0, iy0 + h).

        Tiles are allocated only where the block has a non-zero value; returns the keys of the tiles
        that changed (the assembly gives exactly those a new version). ``changed``: those keys, when a
        call on a map of the same tile size already found them.
        """
        if self._pool.dtype != np.int64:
            msg = "add_cells sums fixed-point (int64) maps; the kernels write float32 maps"
            raise BadRequestError(msg)
        height, width = block.shape
        if height == 0 or width == 0:
            return []
        block = np.ascontiguousarray(block, dtype=np.int64)
        tc = self._tc
        tx0, ty0 = ix0 // tc, iy0 // tc
        if changed is None:
            flags = np.zeros(((iy0 + height - 1) // tc - ty0 + 1, (ix0 + width - 1) // tc - tx0 + 1), np.uint8)
            kernels_assembly._nonzero_tiles(block, ix0, iy0, tc, tx0, ty0, flags)
            changed = [(int(tx0 + c), int(ty0 + r)) for r, c in zip(*np.nonzero(flags), strict=True)]
        if not changed:
            return []
        for key in changed:
            self._allocate(key)
        pool, lut, _, _ = self.window(ix0, iy0, ix0 + width - 1, iy0 + height - 1, allocate=False)
        kernels_assembly._add_block_int(pool, lut, tx0, ty0, tc, ix0, iy0, block, float(weight))
        self.mark_touched(ix0, iy0, ix0 + width - 1, iy0 + height - 1)
        return sorted(changed)

    def discard(self, key: tuple[int, int]) -> None:
        """Free a tile (the last slot moves into its place, so the pool stays dense)."""
        slot = self._slots.pop(key, None)
        if slot is None:
            return
        last = len(self._slots)
        if slot != last:
            moved = next(k for k, v in self._slots.items() if v == last)
            self._pool[slot] = self._pool[last]
            self._slots[moved] = slot
        self._pool[last] = 0.0

    def mark_touched(self, ix0: int, iy0: int, ix1: int, iy1: int) -> None:
        """Grow the touched bounds by an inclusive cell box (the update wrappers call this with the
        footprint of what they wrote); the same box grows the dirty box ``take_dirty`` hands out."""
        dirty = self._dirty
        if dirty is None:
            self._dirty = (ix0, iy0, ix1, iy1)
        else:
            self._dirty = (min(dirty[0], ix0), min(dirty[1], iy0), max(dirty[2], ix1), max(dirty[3], iy1))
        if self._touched is None:
            self._touched = (ix0, iy0, ix1, iy1)
        else:
            a, b, c, d = self._touched
            self._touched = (min(a, ix0), min(b, iy0), max(c, ix1), max(d, iy1))

    def take_dirty(self) -> tuple[int, int, int, int] | None:
        """The cells written since the last call (a covering box), and reset."""
        box, self._dirty = self._dirty, None
        return box

    def set_touched(self, bounds: tuple[int, int, int, int] | None) -> None:
        self._touched = bounds

    def touched_cell_bounds(self) -> tuple[int, int, int, int] | None:
        """Inclusive (ix0, iy0, ix1, iy1) covering every updated cell (a superset: footprint boxes)."""
        return self._touched

    def digest(self) -> str:
        """sha256 over the sorted (tx, ty, tile bytes): equal digests mean bit-identical maps."""
        h = hashlib.sha256()
        for tx, ty in self.tile_keys():
            h.update(struct.pack("<qq", tx, ty))
            h.update(np.ascontiguousarray(self._pool[self._slots[(tx, ty)]]).tobytes())
        return h.hexdigest()

    def tile_logodds(self, tx: int, ty: int) -> np.ndarray | None:
        """(T, T) float32 log-odds copy of a tile (converted for int64 maps); None if never written."""
        tile = self.get_tile(tx, ty)
        if tile is None:
            return None
        if tile.dtype == np.int64:
            return (tile.astype(np.float64) / FIXED_SCALE).astype(np.float32)
        return tile.copy()

    def to_arrays(self) -> dict[tuple[int, int], np.ndarray]:
        """Copies of every tile, keyed by (tx, ty)."""
        return {key: self._pool[slot].copy() for key, slot in sorted(self._slots.items())}

    @classmethod
    def from_arrays(
        cls,
        resolution_m: float,
        tiles: dict[tuple[int, int], np.ndarray],
        tile_cells: int = TILE_CELLS,
        touched: tuple[int, int, int, int] | None = None,
    ) -> TileMap:
        """Inverse of ``to_arrays`` (plus the touched bounds, which the snapshot keeps separately)."""
        tm = cls(resolution_m, tile_cells)
        for key in sorted(tiles):
            arr = np.asarray(tiles[key], dtype=np.float32)
            if arr.shape != (tile_cells, tile_cells):
                msg = f"tile {key} has shape {arr.shape}, expected {(tile_cells, tile_cells)}"
                raise BadRequestError(msg)
            slot = tm._allocate((int(key[0]), int(key[1])))  # may replace the pool: index after
            tm._pool[slot] = arr
        if touched is not None:
            tm.mark_touched(*touched)
        return tm


def add_to_both(  # noqa: PLR0917 (one call site: assembly.fuse_box)
    contribution: TileMap, global_tiles: TileMap | None, ix0: int, iy0: int, block: np.ndarray,
    changed: list[tuple[int, int]], weight: float,
) -> list[tuple[int, int]]:
    """``contribution.add_cells(ix0, iy0, block)`` then ``global_tiles.add_cells(..., weight=weight,
    changed=...)`` in one pass over the block: the same tiles allocated in the same order, the same sums.

    ``changed``: the keys of the tiles holding a non-zero of ``block``, row-major (as add_cells finds
    them); both maps have one tile size. ``global_tiles`` None: the robot's weight is 0 (only its
    contribution changes). Returns the global tiles that changed, sorted.
    """
    if not changed:
        return []
    height, width = block.shape
    ix1, iy1 = ix0 + width - 1, iy0 + height - 1
    for key in changed:
        contribution._allocate(key)
    pool_c, lut_c, tx0, ty0 = contribution.window(ix0, iy0, ix1, iy1, allocate=False)
    if global_tiles is None:
        pool_g, lut_g = pool_c[:0], np.full_like(lut_c, -1)
    else:
        if global_tiles.tile_cells != contribution.tile_cells:
            msg = "add_to_both needs maps of one tile size"
            raise BadRequestError(msg)
        changed = sorted(changed)  # the order add_cells(changed=...) allocates in
        for key in changed:
            global_tiles._allocate(key)
        pool_g, lut_g, _, _ = global_tiles.window(ix0, iy0, ix1, iy1, allocate=False)
    kernels_assembly._add_block_pair(pool_c, lut_c, 1.0, pool_g, lut_g, float(weight), tx0, ty0,
                                     contribution.tile_cells, ix0, iy0, np.ascontiguousarray(block, dtype=np.int64))
    contribution.mark_touched(ix0, iy0, ix1, iy1)
    if global_tiles is None:
        return []
    global_tiles.mark_touched(ix0, iy0, ix1, iy1)
    return changed
