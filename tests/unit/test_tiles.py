"""TileMap: allocation on demand, pool growth, windows, reads across tiles and negative indices, digest."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.grid import TILE_CELLS
from services.runtime.errors import BadRequestError
from services.mapper import kernels_assembly
from services.mapper.tiles import TileMap, add_to_both


def _fill(tm: TileMap, ix0: int, iy0: int, values: np.ndarray) -> None:
    """Write a (h, w) block at cell (ix0, iy0) through a window, the way kernels do."""
    h, w = values.shape
    pool, lut, tx0, ty0 = tm.window(ix0, iy0, ix0 + w - 1, iy0 + h - 1)
    t = tm.tile_cells
    for j in range(h):
        for i in range(w):
            ix, iy = ix0 + i, iy0 + j
            slot = lut[iy // t - ty0, ix // t - tx0]
            pool[slot, iy % t, ix % t] = values[j, i]


def test_defaults_and_empty_map() -> None:
    tm = TileMap(0.05)
    assert tm.resolution_m == 0.05
    assert tm.tile_cells == TILE_CELLS
    assert tm.n_tiles == 0
    assert tm.tile_keys() == []
    assert tm.get_tile(0, 0) is None
    assert tm.touched_cell_bounds() is None
    assert (tm.read_cells(-10, -10, 20, 20) == 0.0).all()
    assert tm.n_tiles == 0, "reading must not allocate"


def test_window_allocates_zeroed_tiles_and_lut() -> None:
    tm = TileMap(0.1, 8)
    pool, lut, tx0, ty0 = tm.window(-9, -1, 8, 0)
    assert (tx0, ty0) == (-2, -1)
    assert lut.shape == (2, 4) and lut.dtype == np.int32
    assert tm.n_tiles == 8
    assert sorted(lut.ravel().tolist()) == list(range(8))
    assert tm.tile_keys() == sorted((tx, ty) for tx in range(-2, 2) for ty in range(-1, 1))
    assert pool.dtype == np.float32 and (pool[lut.ravel()] == 0.0).all()
    tile = tm.get_tile(-2, -1)
    assert tile is not None and tile.shape == (8, 8)
    # Same window again: no new tiles, same slots.
    _, lut2, _, _ = tm.window(-9, -1, 8, 0)
    assert (lut2 == lut).all() and tm.n_tiles == 8


def test_window_without_allocation_marks_missing_tiles() -> None:
    tm = TileMap(0.1, 8)
    tm.ensure_tiles([(0, 0)])
    _, lut, tx0, ty0 = tm.window(0, 0, 15, 7, allocate=False)
    assert (tx0, ty0) == (0, 0)
    assert lut.tolist() == [[0, -1]]
    assert tm.n_tiles == 1


def test_pool_grows_by_doubling_and_keeps_data() -> None:
    tm = TileMap(0.1, 4)
    rng = np.random.default_rng(0)
    block = rng.normal(size=(4 * 5, 4 * 7)).astype(np.float32)
    _fill(tm, -8, -12, block)
    assert tm.n_tiles == 35
    pool, _, _, _ = tm.window(-8, -12, -8, -12)
    assert pool.shape[0] >= 35 and pool.shape[0] & (pool.shape[0] - 1) == 0
    np.testing.assert_array_equal(tm.read_cells(-8, -12, 28, 20), block)


def test_read_cells_across_tiles_negative_indices_and_holes() -> None:
    tm = TileMap(0.1, 8)
    values = np.arange(12 * 10, dtype=np.float32).reshape(10, 12) + 1.0
    _fill(tm, -5, -3, values)
    out = tm.read_cells(-7, -4, 16, 13)
    assert out.shape == (13, 16) and out.dtype == np.float32
    np.testing.assert_array_equal(out[1:11, 2:14], values)
    # Cells of allocated tiles outside the block, and cells of tiles that do not exist, read as 0.
    assert (out[0, :] == 0).all() and (out[:, :2] == 0).all() and (out[11:, :] == 0).all()
    n = tm.n_tiles
    far = tm.read_cells(1000, -1000, 5, 5)
    assert (far == 0).all() and tm.n_tiles == n
    # A read is a copy.
    out[1, 2] = -99.0
    assert tm.read_cells(-5, -3, 1, 1)[0, 0] == 1.0
    assert tm.read_cells(0, 0, 0, 3).shape == (3, 0)


def test_digest_tracks_content_not_allocation_order() -> None:
    a = TileMap(0.1, 8)
    b = TileMap(0.1, 8)
    assert a.digest() == b.digest()
    vals = np.full((3, 3), 0.5, dtype=np.float32)
    _fill(a, 0, 0, vals)
    _fill(a, -20, 5, vals)
    _fill(b, -20, 5, vals)
    _fill(b, 0, 0, vals)
    assert a.digest() == b.digest()
    _fill(b, 1, 1, np.full((1, 1), np.nextafter(np.float32(0.5), np.float32(1.0))))
    assert a.digest() != b.digest()


def test_arrays_round_trip() -> None:
    tm = TileMap(0.05, 8)
    # 3 x 3 tiles: more than the initial pool, so from_arrays has to grow it.
    _fill(tm, -3, -3, np.random.default_rng(1).normal(size=(17, 17)).astype(np.float32))
    tm.mark_touched(-3, -3, 5, 5)
    arrays = tm.to_arrays()
    assert sorted(arrays) == tm.tile_keys()
    back = TileMap.from_arrays(0.05, arrays, 8, touched=tm.touched_cell_bounds())
    assert back.digest() == tm.digest()
    assert back.touched_cell_bounds() == (-3, -3, 5, 5)
    # Snapshots are copies.
    arrays[(0, 0)][:] = 3.0
    assert tm.digest() == back.digest()
    with pytest.raises(BadRequestError, match="shape"):
        TileMap.from_arrays(0.05, {(0, 0): np.zeros((4, 4))}, 8)


def test_touched_bounds_union() -> None:
    tm = TileMap(0.05)
    tm.mark_touched(0, 0, 3, 3)
    tm.mark_touched(-5, 2, 1, 9)
    assert tm.touched_cell_bounds() == (-5, 0, 3, 9)


@pytest.mark.parametrize(("res", "tc"), [(0.0, 8), (-1.0, 8), (float("nan"), 8), (0.1, 0)])
def test_rejects_bad_geometry(res: float, tc: int) -> None:
    with pytest.raises(BadRequestError):
        TileMap(res, tc)


@pytest.mark.parametrize("weight", [1.0, 0.37, 0.0])
def test_add_to_both_equals_two_add_cells(weight: float) -> None:
    """The assembly's one-pass add (tiles.add_to_both) against add_cells into each map, tiles and order."""
    rng = np.random.default_rng(int(weight * 100))
    block = np.where(rng.random((300, 520)) < 0.02, rng.integers(-10**9, 10**9, (300, 520)), 0).astype(np.int64)
    block[:, 256:300] = 0  # a tile column with nothing: not allocated
    ix0, iy0 = -137, 411
    want_c, want_g = TileMap(0.05, dtype=np.int64), TileMap(0.05, dtype=np.int64)
    got_c, got_g = TileMap(0.05, dtype=np.int64), TileMap(0.05, dtype=np.int64)
    changed = want_c.add_cells(ix0, iy0, block)
    want = want_g.add_cells(ix0, iy0, block, weight=weight, changed=changed) if weight != 0.0 else []
    flags = np.zeros(((iy0 + 299) // 256 - iy0 // 256 + 1, (ix0 + 519) // 256 - ix0 // 256 + 1), np.uint8)
    kernels_assembly._nonzero_tiles(block, ix0, iy0, 256, ix0 // 256, iy0 // 256, flags)
    keys = [(ix0 // 256 + int(c), iy0 // 256 + int(r)) for r, c in zip(*np.nonzero(flags), strict=True)]
    got = add_to_both(got_c, got_g if weight != 0.0 else None, ix0, iy0, block, keys, weight)
    assert got == want
    for a, b in ((want_c, got_c), (want_g, got_g)):
        assert a.tile_keys() == b.tile_keys() and a._slots == b._slots
        for key in a.tile_keys():
            np.testing.assert_array_equal(a.get_tile(*key), b.get_tile(*key))
        assert a.touched_cell_bounds() == b.touched_cell_bounds()


def test_window_where_allocates_exactly_where_the_other_map_has_tiles() -> None:
    src, dst = TileMap(0.05, 16), TileMap(0.05, 16)
    src.window(0, 0, 15, 15)
    src.window(40, 20, 50, 30)  # tiles (2, 1), (3, 1): a hole at (1, 1)
    _, lut, tx0, ty0 = src.window(0, 0, 63, 31, allocate=False)
    dst.window(48, 0, 63, 15)  # one tile dst has that src lacks: it stays, not in the table
    _, got = dst.window_where(tx0, ty0, lut)
    assert sorted(dst.tile_keys()) == [(0, 0), (2, 1), (3, 0), (3, 1)]
    assert ((got >= 0) == (lut >= 0)).all()
    _, want, _, _ = dst.window(0, 0, 63, 31, allocate=False)
    np.testing.assert_array_equal(np.where(lut >= 0, want, -1), got)


@pytest.mark.parametrize(("tc", "ftc"), [(64, 256), (8, 16), (16, 8), (4, 6)])
def test_take_increment_q_is_the_quantised_difference(tc: int, ftc: int) -> None:
    """kernels_assembly._take_increment_q against plain numpy: out = rint(s src) - rint(s dst) cell by cell
    over the box (0 where src has no tile), dst = src afterwards, the non-zeros counted, and the flag tiles
    of ftc cells that hold one marked, whatever out and flags held before; boxes off the tile grid, tiles
    missing from src, cells equal in both, tile sizes that do and do not divide the flag tiles."""
    rng = np.random.default_rng(3)
    scale = 1e4
    for _ in range(25):
        src, dst = TileMap(0.05, tc), TileMap(0.05, tc)
        ix0, iy0 = int(rng.integers(-3 * tc, 3 * tc)), int(rng.integers(-3 * tc, 3 * tc))
        w, h = int(rng.integers(1, 4 * tc)), int(rng.integers(1, 4 * tc))
        a = rng.normal(size=(h, w)).astype(np.float32)
        b = np.where(rng.random((h, w)) < 0.3, a, rng.normal(size=(h, w)).astype(np.float32))
        _fill(src, ix0, iy0, a)
        _fill(dst, ix0, iy0, b)
        pool_s, lut_s, tx0, ty0 = src.window(ix0, iy0, ix0 + w - 1, iy0 + h - 1, allocate=False)
        # Drop some src tiles: they read as 0, and their part of out must be zero however out started.
        drop = rng.random(lut_s.shape) < 0.25
        lut_s = np.where(drop, -1, lut_s).astype(lut_s.dtype)
        pool_d, lut_d = dst.window_where(tx0, ty0, lut_s)
        before = dst.read_cells(ix0, iy0, w, h)
        seen = np.zeros((h, w), bool)  # the cells of the src tiles kept
        for r in range(lut_s.shape[0]):
            for c in range(lut_s.shape[1]):
                if lut_s[r, c] >= 0:
                    y0, x0 = (ty0 + r) * tc - iy0, (tx0 + c) * tc - ix0
                    seen[max(y0, 0) : max(y0 + tc, 0), max(x0, 0) : max(x0 + tc, 0)] = True
        want = np.where(seen, np.rint(a.astype(np.float64) * scale).astype(np.int64)
                        - np.rint(before.astype(np.float64) * scale).astype(np.int64), 0)
        fx0, fy0 = ix0 // ftc, iy0 // ftc
        out = np.full((h, w), 77, np.int64)
        flags = np.full(((iy0 + h - 1) // ftc - fy0 + 1, (ix0 + w - 1) // ftc - fx0 + 1), 9, np.uint8)
        nnz = kernels_assembly._take_increment_q(pool_s, lut_s, pool_d, lut_d, tx0, ty0, tc, ix0, iy0, scale, out,
                                                 ftc, flags)
        np.testing.assert_array_equal(out, want)
        assert nnz == int(np.count_nonzero(want))
        want_flags = np.zeros_like(flags)
        ys, xs = np.nonzero(want)
        want_flags[(ys + iy0) // ftc - fy0, (xs + ix0) // ftc - fx0] = 1
        np.testing.assert_array_equal(flags, want_flags)
        np.testing.assert_array_equal(dst.read_cells(ix0, iy0, w, h), np.where(seen, a, before))


@pytest.mark.parametrize(("weight_a", "weight_b"), [(1.0, 1.0), (1.0, 0.37), (0.5, 1.0), (2.5, 0.0)])
def test_add_block_pair_is_numpy_addition(weight_a: float, weight_b: float) -> None:
    """kernels_assembly._add_block_pair against numpy: each map's cells += block (or += rint(weight block))
    over the box where it has a tile, untouched elsewhere; boxes off the tile grid, tiles missing from one
    map or both, zeros in the block."""
    rng = np.random.default_rng(8)
    tc = 16
    for _ in range(20):
        maps = [TileMap(0.05, tc, dtype=np.int64), TileMap(0.05, tc, dtype=np.int64)]
        ix0, iy0 = int(rng.integers(-3 * tc, 3 * tc)), int(rng.integers(-3 * tc, 3 * tc))
        w, h = int(rng.integers(1, 4 * tc)), int(rng.integers(1, 4 * tc))
        block = np.where(rng.random((h, w)) < 0.3, 0, rng.integers(-10**9, 10**9, (h, w))).astype(np.int64)
        luts, pools = [], []
        for tm in maps:
            _fill(tm, ix0, iy0, rng.integers(-10**6, 10**6, (h, w)).astype(np.int64))
            pool, lut, tx0, ty0 = tm.window(ix0, iy0, ix0 + w - 1, iy0 + h - 1, allocate=False)
            luts.append(np.where(rng.random(lut.shape) < 0.3, -1, lut).astype(lut.dtype))
            pools.append(pool)
        before = [tm.read_cells(ix0, iy0, w, h) for tm in maps]
        kernels_assembly._add_block_pair(pools[0], luts[0], weight_a, pools[1], luts[1], weight_b, tx0, ty0, tc,
                                         ix0, iy0, block)
        for tm, lut, weight, old in zip(maps, luts, (weight_a, weight_b), before, strict=True):
            kept = np.zeros((h, w), bool)
            for r in range(lut.shape[0]):
                for c in range(lut.shape[1]):
                    if lut[r, c] >= 0:
                        y0, x0 = (ty0 + r) * tc - iy0, (tx0 + c) * tc - ix0
                        kept[max(y0, 0) : max(y0 + tc, 0), max(x0, 0) : max(x0 + tc, 0)] = True
            add = block if weight == 1.0 else np.rint(weight * block).astype(np.int64)
            np.testing.assert_array_equal(tm.read_cells(ix0, iy0, w, h), np.where(kept, old + add, old))
