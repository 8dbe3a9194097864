"""Numba kernels of the assembly (mapper.assembly): cell-box copies and sums over tile pools.

Each kernel addresses cells of a tiled map through a slot table ``lut[ty - ty0, tx - tx0]`` (-1: no
tile) as TileMap.window returns it, and walks a cell box [ix0, ix0 + w) x [iy0, iy0 + h). Pure: arrays
in, arrays out, no Python objects, never raise (the wrappers in tiles.py and local_grid.py check).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# ruff: noqa: PLR0917  (numba kernels: arrays and scalars in, positionally, as the wrappers pass them)

# The mapper thread fuses under load, where it is the bottleneck: these keep the GIL rather than wait up to
# a switch interval to get it back (services/mapper/kernels_common.py).
_kernel = njit(cache=True, nogil=False, error_model="numpy")


@_kernel
def _nonzero_tiles(block: np.ndarray, ix0: int, iy0: int, tc: int, tx0: int, ty0: int, flags: np.ndarray) -> None:
    """flags[ty - ty0, tx - tx0] = 1 for every tile of tile size tc holding a non-zero of block."""
    h, w = block.shape
    ix1, iy1 = ix0 + w - 1, iy0 + h - 1
    for ty in range(iy0 // tc, iy1 // tc + 1):
        cy0, cy1 = max(iy0, ty * tc), min(iy1, ty * tc + tc - 1)
        for tx in range(ix0 // tc, ix1 // tc + 1):
            cx0, cx1 = max(ix0, tx * tc), min(ix1, tx * tc + tc - 1)
            found = False
            for iy in range(cy0, cy1 + 1):
                for ix in range(cx0, cx1 + 1):
                    if block[iy - iy0, ix - ix0] != 0.0:
                        found = True
                        break
                if found:
                    break
            if found:
                flags[ty - ty0, tx - tx0] = 1


@_kernel
def _take_increment_q(src_pool: np.ndarray, src_lut: np.ndarray, dst_pool: np.ndarray, dst_lut: np.ndarray,
                      tx0: int, ty0: int, tc: int, ix0: int, iy0: int, scale: float, out: np.ndarray,
                      ftc: int, flags: np.ndarray) -> int:
    """out = q(src) - q(dst) over the box, q(x) = rint(x * scale) (int64), then dst = src there (both maps
    share tile size and window; a missing src tile reads as 0, dst holds every tile src does; ``out`` and
    ``flags`` need not be zeroed). Tile by tile, so the inner loops run over contiguous rows. Returns the
    non-zeros of out, and marks in ``flags`` (as _nonzero_tiles would of ``out``, for tiles of ``ftc`` cells
    from the box's first tile) every tile holding one.

    Quantising the cumulative values, not the differences, makes the increments telescope: their sum
    over any sequence of fusions is q(now) - q(start) exactly, so the global map does not depend on
    when (or in which order across robots) the increments were fused.

    The inner loop has no branch: every cell of a src tile is written (an unchanged cell's increment is 0,
    and dst takes the value it holds), and a row's flag is set once per run of cells in one flag tile.
    A dense box is most of a fusion's time, and about 40 % of its cells change: a test per cell
    mispredicted often.
    """
    h, w = out.shape
    flags[:, :] = 0
    ix1, iy1 = ix0 + w - 1, iy0 + h - 1
    fx0, fy0 = ix0 // ftc, iy0 // ftc
    nnz = 0
    for ty in range(iy0 // tc, iy1 // tc + 1):
        cy0, cy1 = max(iy0, ty * tc), min(iy1, ty * tc + tc - 1)
        for tx in range(ix0 // tc, ix1 // tc + 1):
            cx0, cx1 = max(ix0, tx * tc), min(ix1, tx * tc + tc - 1)
            s = src_lut[ty - ty0, tx - tx0]
            if s < 0:
                # Zeroed here, not by np.zeros: numpy lets the GIL go around calloc for more than 1 KiB.
                out[cy0 - iy0 : cy1 - iy0 + 1, cx0 - ix0 : cx1 - ix0 + 1] = 0
                continue
            d = dst_lut[ty - ty0, tx - tx0]
            src, dst = src_pool[s], dst_pool[d]
            for iy in range(cy0, cy1 + 1):
                ry = iy - ty * tc
                row = out[iy - iy0]
                fr = iy // ftc - fy0
                for fc in range(cx0 // ftc, cx1 // ftc + 1):
                    a, b = max(cx0, fc * ftc), min(cx1, fc * ftc + ftc - 1)
                    run = 0
                    for ix in range(a, b + 1):
                        rx = ix - tx * tc
                        v = src[ry, rx]
                        q_old = np.int64(np.rint(np.float64(dst[ry, rx]) * scale))
                        inc = np.int64(np.rint(np.float64(v) * scale)) - q_old
                        dst[ry, rx] = v
                        row[ix - ix0] = inc
                        run += inc != 0
                    if run:
                        nnz += run
                        flags[fr, fc - fx0] = 1
    return nnz


@_kernel
def _add_block_pair(pool_a: np.ndarray, lut_a: np.ndarray, weight_a: float, pool_b: np.ndarray, lut_b: np.ndarray,
                    weight_b: float, tx0: int, ty0: int, tc: int, ix0: int, iy0: int, block: np.ndarray) -> None:
    """``block`` added into two maps of one tile size and window in one pass, each cell += v, or
    += rint(weight * v) for a weight other than 1 (exact either way); a map whose lut is all -1 is not
    written. Only the non-zeros are written: the global map is large and cold in the caches, and a loop
    writing every cell of both maps without a branch was a fifth slower in the mapper (about 40 % of a
    fusion's cells change), though faster on maps that fit in the caches."""
    h, w = block.shape
    ix1, iy1 = ix0 + w - 1, iy0 + h - 1
    for ty in range(iy0 // tc, iy1 // tc + 1):
        cy0, cy1 = max(iy0, ty * tc), min(iy1, ty * tc + tc - 1)
        for tx in range(ix0 // tc, ix1 // tc + 1):
            sa = lut_a[ty - ty0, tx - tx0]
            sb = lut_b[ty - ty0, tx - tx0]
            if sa < 0 and sb < 0:
                continue
            cx0, cx1 = max(ix0, tx * tc), min(ix1, tx * tc + tc - 1)
            for iy in range(cy0, cy1 + 1):
                ry = iy - ty * tc
                for ix in range(cx0, cx1 + 1):
                    v = block[iy - iy0, ix - ix0]
                    if v != 0:
                        if sa >= 0:
                            pool_a[sa, ry, ix - tx * tc] += v if weight_a == 1.0 else np.int64(np.rint(weight_a * v))
                        if sb >= 0:
                            pool_b[sb, ry, ix - tx * tc] += v if weight_b == 1.0 else np.int64(np.rint(weight_b * v))


@_kernel
def _add_block_int(pool: np.ndarray, lut: np.ndarray, tx0: int, ty0: int, tc: int, ix0: int, iy0: int,
                   block: np.ndarray, weight: float) -> None:
    """int64 cells += block, or += rint(weight * block) for a down-weighted robot (exact either way)."""
    _add_block_pair(pool, lut, weight, pool[:0], np.full_like(lut, -1), 1.0, tx0, ty0, tc, ix0, iy0, block)
