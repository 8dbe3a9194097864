"""Assembly of local grids into a global map (docs/algorithms.md §10.3-10.5).

- R1, additive evidence: the global map's cells are the (weighted) sum of the increments of every
  robot's local grids, stored unclamped; the clamp to +-L_MAX applies only when a map is read.
- 10.4, the anchor's uncertainty: an increment is fused unblurred at the anchor only while the
  effective pose spread sigma_eff = sqrt(sigma_t^2 + rho^2 sigma_theta^2) at the local window's
  half-width is under half a cell. Otherwise the ``hold`` policy keeps it in the local grid until a later
  anchor is certain enough (a robot whose localiser reports a tighter covariance); ``insert`` fuses it
  anyway (counted); ``auto`` (the default) holds it for a robot with a localiser (it sent a
  pose_covariance lately: it will be certain again) and inserts it for an odometry-only robot, whose
  pose never becomes certain again (held, its evidence would never reach the map). Maps with the
  uncertainty-aware sensor model (Min et al. 1997) already spread each reading over the robot's pose
  error, so their local evidence carries no residual anchor error.
- 10.5, a coarser global map (an integer multiple k of the local cells): a coarse cell takes the
  largest positive fine evidence if any, else the mean; applied to each robot's cumulative
  contribution, and the global map takes differences of the reduced snapshots.
- Each robot's cumulative contribution is kept (at the local resolution) with its robot id, so a map
  can be rebuilt without one robot, with another weight, or at another resolution.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from schemas.grid import L_MAX
from services.mapper.local_grid import Box, LocalGrid, union
from services.mapper.tiles import TileMap, add_to_both
from services.runtime.errors import BadRequestError

AnchorPolicy = Literal["auto", "hold", "insert"]


def resolution_factor(global_m: float, local_m: float) -> int:
    """k with global = k * local; refuses a global grid finer than the local or a non-integer ratio."""
    k = round(global_m / local_m)
    if k < 1 or abs(k * local_m - global_m) > 1e-9 * global_m:
        msg = (f"map resolution {global_m} m must be an integer multiple of the local resolution {local_m} m"
               " (docs/algorithms.md §10.5; partial cells are not supported)")
        raise BadRequestError(msg)
    return k


def sigma_eff_m(cov: np.ndarray, rho_m: float) -> float:
    """Effective position spread at distance rho from the anchor (10.4), with the xy block's major axis."""
    a, b, c = float(cov[0, 0]), float(cov[1, 1]), float(cov[0, 1])
    sxy = 0.5 * (a + b) + math.hypot(0.5 * (a - b), c)  # larger eigenvalue of the 2x2 block
    return math.sqrt(max(sxy, 0.0) + rho_m * rho_m * max(float(cov[2, 2]), 0.0))


def reduce_cells(fine: np.ndarray, k: int) -> np.ndarray:
    """(h/k, w/k) coarse evidence of 10.5: max positive fine evidence if any is positive, else the mean
    (rounded to an integer for fixed-point input, so the result stays exact and deterministic)."""
    if k == 1:
        return fine
    h, w = fine.shape
    blocks = fine.reshape(h // k, k, w // k, k).astype(np.float64)
    mx = blocks.max(axis=(1, 3))
    coarse = np.where(mx > 0.0, mx, blocks.mean(axis=(1, 3)))
    out: np.ndarray = np.rint(coarse).astype(np.int64) if fine.dtype == np.int64 else coarse.astype(np.float32)
    return out


def _aligned(box: Box, k: int) -> Box:
    ix0, iy0, ix1, iy1 = box
    return (ix0 // k) * k, (iy0 // k) * k, (ix1 // k) * k + k - 1, (iy1 // k) * k + k - 1


def fuse_box(  # noqa: PLR0917 (one call site)
    global_tiles: TileMap, contribution: TileMap, local: LocalGrid, box: Box, k: int, weight: float
) -> list[tuple[int, int]]:
    """Fuse the local grid's increment over ``box`` into the robot's contribution and the global map.

    Returns the global tiles that changed.
    """
    if k == 1:
        # One pass takes the increment and finds its tiles, one adds it to both maps.
        ix0, iy0, inc, changed = local.take_increment(box, contribution.tile_cells)
        if inc is None:
            return []
        return add_to_both(contribution, global_tiles if weight != 0.0 else None, ix0, iy0, inc, changed, weight)
    abox = _aligned(box, k)
    ax0, ay0, ax1, ay1 = abox
    w, h = ax1 - ax0 + 1, ay1 - ay0 + 1
    ix0, iy0, inc, _ = local.take_increment(abox, contribution.tile_cells)
    if inc is None:
        return []
    before = reduce_cells(contribution.read_cells(ax0, ay0, w, h), k)
    contribution.add_cells(ix0, iy0, inc)
    after = reduce_cells(contribution.read_cells(ax0, ay0, w, h), k)
    if weight == 0.0:
        return []
    return global_tiles.add_cells(ax0 // k, ay0 // k, after - before, weight=weight)


def rebuild(
    resolution_m: float, tile_cells: int, contributions: dict[str, TileMap], weights: dict[str, float], k: int
) -> TileMap:
    """The global map as the weighted sum of the robots' contributions (sorted by robot id: deterministic)."""
    out = TileMap(resolution_m, tile_cells, dtype=np.int64)
    touched = None
    for robot_id in sorted(contributions):
        weight = weights.get(robot_id, 1.0)
        contrib = contributions[robot_id]
        bounds = contrib.touched_cell_bounds()
        if weight == 0.0 or bounds is None:
            continue
        touched = union(touched, (bounds[0] // k, bounds[1] // k, bounds[2] // k, bounds[3] // k))
        ct = contrib.tile_cells
        for tx, ty in contrib.tile_keys():
            fine = contrib.get_tile(tx, ty)
            assert fine is not None
            if k == 1:
                out.add_cells(tx * ct, ty * ct, fine, weight=weight)
            else:
                # Local contribution tiles are 256 cells, a multiple of any k that divides 256; other k go
                # through an aligned read.
                box = _aligned((tx * ct, ty * ct, tx * ct + ct - 1, ty * ct + ct - 1), k)
                cells = contrib.read_cells(box[0], box[1], box[2] - box[0] + 1, box[3] - box[1] + 1)
                coarse = reduce_cells(cells, k)
                # Overlapping aligned boxes of neighbouring tiles would count twice: take each coarse
                # cell from the tile holding its lower-left fine cell only.
                mask = np.zeros_like(coarse, dtype=bool)
                cx0, cy0 = box[0] // k, box[1] // k
                gx = np.arange(coarse.shape[1]) + cx0
                gy = np.arange(coarse.shape[0]) + cy0
                own_x = (gx * k >= tx * ct) & (gx * k < (tx + 1) * ct)
                own_y = (gy * k >= ty * ct) & (gy * k < (ty + 1) * ct)
                mask[np.ix_(own_y, own_x)] = True
                out.add_cells(cx0, cy0, np.where(mask, coarse, 0).astype(np.int64), weight=weight)
    # Bounds as a live map's: the robots' footprints, not whole tiles.
    out.set_touched(touched)
    return out


def blurred_for_navigation(log_odds: np.ndarray, cov: np.ndarray, res_m: float) -> np.ndarray:
    """The predictive form of a local grid under its anchor's pose error (10.4), for navigation only.

    An isotropic Gaussian blur of the probabilities with sigma_eff at the grid's half-width (the
    cheaper approximation of 10.4), converted back to log-odds; blurring log-odds would be
    over-confident. Never fused into a map: it erodes thin walls.
    """
    h, w = log_odds.shape
    sigma_cells = sigma_eff_m(cov, 0.5 * max(h, w) * res_m) / res_m
    if sigma_cells < 0.5 or log_odds.size == 0:
        return log_odds
    radius = min(math.ceil(3.0 * sigma_cells), max(h, w))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    kernel = np.exp(-0.5 * (x / sigma_cells) ** 2)
    kernel /= kernel.sum()
    p = 1.0 / (1.0 + np.exp(-np.clip(log_odds.astype(np.float64), -L_MAX, L_MAX)))
    # Edges: the grid's surroundings are unknown (p = 0.5), so pad with it.
    padded = np.pad(p, radius, constant_values=0.5)
    rows = np.apply_along_axis(lambda r: np.convolve(r, kernel, mode="valid"), 1, padded)
    both = np.apply_along_axis(lambda c: np.convolve(c, kernel, mode="valid"), 0, rows)
    q = np.clip(both, 1e-6, 1.0 - 1e-6)
    out: np.ndarray = np.log(q / (1.0 - q)).astype(np.float32)
    return out


def clamp_read(cells: np.ndarray) -> np.ndarray:
    """Stored sums are unclamped (10.3); every read-out applies +-L_MAX."""
    out: np.ndarray = np.clip(cells, -L_MAX, L_MAX, out=cells)
    return out
