"""One global map's state: tiles assembled from its robots' local grids, versions, the change log.

The mapper's worker thread changes a MapState under its lock; readers take the lock to copy cells, or
read the snapshot ``publish`` replaces after every batch (summary, tile versions) without it.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Iterable
from typing import Any

import numpy as np

from schemas.api import Bounds, MapSummary
from schemas.models import FusionMode, SensorModelName
from services.mapper.accounting import RobotAccount
from services.mapper.assembly import (
    AnchorPolicy,
    clamp_read,
    fuse_box,
    rebuild,
    resolution_factor,
    sigma_eff_m,
)
from services.mapper.dynamic import DynamicLayer
from services.mapper.local_grid import Box, LocalGrid
from services.mapper.local_grid import union as union_box
from services.mapper.map_features import GraphCache, Trajectories, WallLines
from services.mapper.tiles import TileMap
from services.runtime.errors import BadRequestError, RegionTooLargeError

# Change records kept per map for followers that reconnect (beyond it they resync).
CHANGE_LOG = 4096
# Held boxes of a robot kept apart (merged only when a union costs little more than both).
MAX_HELD_BOXES = 64


def cell_range(
    bbox_m: tuple[float, float, float, float] | None, resolution_m: float, touched: tuple[int, int, int, int] | None
) -> tuple[int, int, int, int] | None:
    """Inclusive cell range (ix0, iy0, ix1, iy1) at ``resolution_m`` of the cells meeting bbox; None: the
    ``touched`` bounds (None result: the map is empty). Raises BadRequestError on a bad bbox."""
    if bbox_m is None:
        return touched
    x0, y0, x1, y1 = bbox_m
    if not all(math.isfinite(v) for v in bbox_m) or x1 <= x0 or y1 <= y0:
        msg = "bbox must be finite with x_max > x_min and y_max > y_min"
        raise BadRequestError(msg)
    res = resolution_m
    return math.floor(x0 / res), math.floor(y0 / res), math.ceil(x1 / res) - 1, math.ceil(y1 / res) - 1


def region_cells(
    bbox_m: tuple[float, float, float, float] | None, resolution_m: float, touched: tuple[int, int, int, int] | None,
    max_cells: int,
) -> tuple[int, int, int, int] | None:
    """(ix0, iy0, width, height) of ``cell_range``, None for an empty map; RegionTooLargeError past
    ``max_cells`` cells (checked before anything is read)."""
    cells = cell_range(bbox_m, resolution_m, touched)
    if cells is None:
        return None
    ix0, iy0, ix1, iy1 = cells
    width, height = ix1 - ix0 + 1, iy1 - iy0 + 1
    if width * height > max_cells:
        msg = f"region of {width} x {height} cells exceeds the limit of {max_cells} cells"
        raise RegionTooLargeError(msg)
    return ix0, iy0, width, height


def _area(b: Box) -> int:
    return (b[2] - b[0] + 1) * (b[3] - b[1] + 1)


def hold_box(held: list[Box] | None, box: Box) -> list[Box]:
    """Add a box to a robot's held boxes, merging it into one whose union is at most 1.5 times the
    two areas (deterministic: the first such box); at most MAX_HELD_BOXES (the two last merge)."""
    out = list(held or [])
    for k, other in enumerate(out):
        merged = union_box(other, box)
        assert merged is not None
        if _area(merged) <= 1.5 * (_area(other) + _area(box)):
            out[k] = merged
            return out
    out.append(box)
    if len(out) > MAX_HELD_BOXES:
        last = union_box(out[-2], out[-1])
        assert last is not None
        out[-2:] = [last]
    return out


class MapState:
    """One global map: tiles assembled from its robots' local grids, versions and the change log.

    ``tiles`` holds the unclamped evidence sums at the map's resolution; ``locals`` the robots' local
    grids (where the updates write) and ``contributions`` each robot's fused evidence at the local
    resolution, from which the map can be rebuilt (other weights, another resolution).
    """

    def __init__(
        self, map_id: str, resolution_m: float, model: SensorModelName, fusion: FusionMode = "independent",
        dynamic: bool = False, *, local_resolution_m: float | None = None, local_size_cells: int = 200,
        anchor_policy: AnchorPolicy = "auto", weights: dict[str, float] | None = None,
    ) -> None:
        self.map_id = map_id
        self.model = model
        self.fusion = fusion
        self.local_res_m = local_resolution_m if local_resolution_m is not None else resolution_m
        self.k = resolution_factor(resolution_m, self.local_res_m)
        if dynamic and self.k != 1:
            msg = "a dynamic layer needs the map and local resolutions to be equal"
            raise BadRequestError(msg)
        self.local_size_cells = local_size_cells
        self.anchor_policy: AnchorPolicy = anchor_policy
        self.dynamic = DynamicLayer(self.local_res_m) if dynamic else None
        self.last_stamp_ns = 0
        # Fixed point (tiles.FIXED_SCALE): exact sums, independent of fusion order and grouping.
        self.tiles = TileMap(resolution_m, dtype=np.int64)
        self.locals: dict[str, LocalGrid] = {}
        self.contributions: dict[str, TileMap] = {}
        self.weights: dict[str, float] = dict(weights or {})
        self.lock = threading.Lock()
        self.version = 0
        self.robots: set[str] = set()
        self.scans_integrated = 0
        self.readings_integrated = 0
        self.fusions_uncertain = 0  # fusions made over the 10.4 bound under the "insert" policy
        self.tiles_changed = 0  # tile changes made by fusions (one per tile per scan)
        # Map version at which each tile was last changed; region versions derive from it.
        self.tile_versions: dict[tuple[int, int], int] = {}
        # (version, changed tiles) of recent changes, for followers of the map (updates stream).
        self.changes: deque[tuple[int, tuple[tuple[int, int], ...]]] = deque(maxlen=CHANGE_LOG)
        self._pending_changes: set[tuple[int, int]] = set()
        self.changes_floor = 0  # every change after this version is in the log
        self.trajectories = Trajectories()
        self.graph_cache = GraphCache()
        self.lines = WallLines()
        # What became of each robot's readings (services/mapper/accounting.py), and its published copy.
        self.accounts: dict[str, RobotAccount] = {}
        self._published_accounts: dict[str, dict[str, Any]] = {}
        self.publish()

    # Snapshots pickle a map whole (services/embedded/snapshot.py); the lock is recreated, the readers'
    # snapshot republished.
    def __getstate__(self) -> dict[str, object]:
        state = dict(self.__dict__)
        del state["lock"]
        state.pop("_published", None)
        state.pop("_published_accounts", None)
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self.lock = threading.Lock()
        self.__dict__.setdefault("accounts", {})  # snapshots written before the accounts existed
        self._published_accounts = {}
        self.publish_accounts(self.accounts)
        self.publish()

    def local_for(self, robot_id: str) -> LocalGrid:
        grid = self.locals.get(robot_id)
        if grid is None:
            grid = self.locals[robot_id] = LocalGrid(robot_id, self.local_res_m, self.local_size_cells)
            self.contributions[robot_id] = TileMap(self.local_res_m, dtype=np.int64)
        return grid

    def account(self, robot_id: str) -> RobotAccount:
        acc = self.accounts.get(robot_id)
        if acc is None:
            acc = self.accounts[robot_id] = RobotAccount()
        return acc

    def publish_accounts(self, robot_ids: Iterable[str]) -> None:
        """Copy these robots' accounts for readers without the lock (caller holds it; after a batch)."""
        for robot_id in robot_ids:
            acc = self.accounts.get(robot_id)
            if acc is not None:
                self._published_accounts[robot_id] = acc.to_dict()  # one assignment: readers see old or new

    def published_account(self, robot_id: str) -> dict[str, Any] | None:
        return self._published_accounts.get(robot_id)

    def anchor_is_certain(self, residual_cov: np.ndarray | None) -> bool:
        """10.4: the anchor's effective spread at the window's half-width is under half a cell.

        ``residual_cov`` is the anchor's pose error the local evidence does not already account for
        (None: none, the uncertainty-aware models spread each reading over the pose error). Evaluated
        at the half-width (10.4's cheaper form) so the decision depends on the scan alone, not on
        which scans were integrated together.
        """
        if residual_cov is None:
            return True
        half_m = 0.5 * self.local_size_cells * self.local_res_m
        return sigma_eff_m(residual_cov, half_m) <= 0.5 * self.local_res_m

    def fuse(self, grid: LocalGrid, pose: np.ndarray, residual_cov: np.ndarray | None, *, hold: bool) -> None:
        """Fuse a local grid's increments at its new anchor (10.3, 10.4); caller holds the lock.

        ``hold``: the anchor policy's verdict for this robot (MapperService decides it per robot, as
        ``auto`` holds only for robots with a localiser): keep an uncertain anchor's evidence in the
        local grid instead of fusing it. A fusion that is not held lets the held evidence in, even with
        nothing new of its own: whether a scan releases it must not depend on how scans were batched.
        """
        box = grid.dirty
        grid.set_anchor(pose, residual_cov if residual_cov is not None else np.zeros((3, 3)))
        certain = self.anchor_is_certain(residual_cov)
        if box is None and (grid.held is None or (hold and not certain)):
            return
        if not certain:
            if hold:
                assert box is not None
                grid.held = hold_box(grid.held, box)
                grid.dirty = None
                grid.stats.held_fusions += 1
                return
            self.fusions_uncertain += 1
        # Held boxes far apart stay apart: no dense box spans a jump.
        boxes = list(grid.held or []) if box is None else hold_box(grid.held, box)
        grid.held = None
        grid.dirty = None
        changed: list[tuple[int, int]] = []
        for part in boxes:
            changed += fuse_box(self.tiles, self.contributions[grid.robot_id], grid, part, self.k,
                                self.weights.get(grid.robot_id, 1.0))
        grid.stats.fusions += 1
        self.tiles_changed += len(changed)
        for key in changed:
            self.tile_versions[key] = self.version
        self._pending_changes.update(changed)

    def flush_changes(self) -> None:
        """Close the batch's change record (caller holds the lock)."""
        if self._pending_changes:
            # A batch's changes are published together at its final version: its tiles take that version, so
            # a follower that read a tile after the batch (X-Tile-Version) knows the record at it is no news.
            for key in self._pending_changes:
                self.tile_versions[key] = self.version
            if len(self.changes) == self.changes.maxlen:
                # The oldest record goes: followers behind its version can no longer be served.
                self.changes_floor = self.changes[0][0]
            self.changes.append((self.version, tuple(sorted(self._pending_changes))))
            self._pending_changes = set()

    def set_weight(self, robot_id: str, weight: float) -> None:
        """Re-weight one robot's contribution (0 removes it) and rebuild the map; caller holds the lock."""
        self.weights[robot_id] = weight
        self.rebuild_tiles()

    def rebuild_tiles(self) -> None:
        old_keys = set(self.tiles.tile_keys())
        self.tiles = rebuild(self.tiles.resolution_m, self.tiles.tile_cells, self.contributions, self.weights,
                             self.k)
        self.version += 1
        changed = old_keys | set(self.tiles.tile_keys())
        for key in changed:
            self.tile_versions[key] = self.version
        self._pending_changes.update(changed)
        self.flush_changes()

    def render_at(self, resolution_m: float) -> TileMap:
        """The map rebuilt from the stored contributions at another resolution (10.5); lock held."""
        k = resolution_factor(resolution_m, self.local_res_m)
        return rebuild(resolution_m, self.tiles.tile_cells, self.contributions, self.weights, k)

    def publish(self) -> None:
        """Snapshot what readers need without the lock (caller holds it): summary, tile versions.

        Readers on the api's event loop must never wait for the mapper's kernel (which runs under
        the lock); they read this snapshot, replaced as a whole after every batch.
        """
        res = self.tiles.resolution_m
        cb = self.tiles.touched_cell_bounds()
        bounds = (
            Bounds(x_min_m=cb[0] * res, y_min_m=cb[1] * res, x_max_m=(cb[2] + 1) * res, y_max_m=(cb[3] + 1) * res)
            if cb is not None else Bounds(x_min_m=0.0, y_min_m=0.0, x_max_m=0.0, y_max_m=0.0)
        )
        summary = MapSummary(
            map_id=self.map_id, resolution_m=res, tile_cells=self.tiles.tile_cells, model=self.model,
            version=self.version, bounds=bounds, tiles=self.tiles.n_tiles, robots=sorted(self.robots),
            scans_integrated=self.scans_integrated, readings_integrated=self.readings_integrated,
            last_stamp_ns=self.last_stamp_ns,
        )
        self._published = (summary, dict(self.tile_versions), cb)

    def summary(self) -> MapSummary:
        return self._published[0]

    def _cell_range(
        self, bbox_m: tuple[float, float, float, float] | None, touched: tuple[int, int, int, int] | None
    ) -> tuple[int, int, int, int] | None:
        """Inclusive cell range of bbox (None: the touched bounds; None result: the map is empty)."""
        return cell_range(bbox_m, self.tiles.resolution_m, touched)

    def _version_of(self, cells: tuple[int, int, int, int] | None, versions: dict[tuple[int, int], int]) -> int:
        if cells is None:
            return 0
        t = self.tiles.tile_cells
        tx0, ty0, tx1, ty1 = cells[0] // t, cells[1] // t, cells[2] // t, cells[3] // t
        if (tx1 - tx0 + 1) * (ty1 - ty0 + 1) > len(versions):
            return max((v for (tx, ty), v in versions.items() if tx0 <= tx <= tx1 and ty0 <= ty <= ty1),
                       default=0)
        return max((versions.get((tx, ty), 0) for tx in range(tx0, tx1 + 1) for ty in range(ty0, ty1 + 1)),
                   default=0)

    def region_version(self, bbox_m: tuple[float, float, float, float] | None) -> int:
        _, versions, touched = self._published
        return self._version_of(self._cell_range(bbox_m, touched), versions)

    def _region_cells(
        self, bbox_m: tuple[float, float, float, float] | None, max_cells: int
    ) -> tuple[int, int, int, int] | None:
        """(ix0, iy0, width, height) of the cells meeting bbox, None for an empty map (lock held)."""
        return region_cells(bbox_m, self.tiles.resolution_m, self.tiles.touched_cell_bounds(), max_cells)

    def read_region(self, bbox_m: tuple[float, float, float, float] | None, max_cells: int) -> tuple[
        np.ndarray, float, float, int
    ]:
        """(log_odds (h, w) float32 copy, origin_x_m, origin_y_m, region version) of the cells meeting bbox."""
        res = self.tiles.resolution_m
        with self.lock:
            region = self._region_cells(bbox_m, max_cells)
            if region is None:
                return np.zeros((0, 0), np.float32), 0.0, 0.0, 0
            ix0, iy0, width, height = region
            data = clamp_read(self.tiles.read_logodds(ix0, iy0, width, height))
            version = self._version_of((ix0, iy0, ix0 + width - 1, iy0 + height - 1), self.tile_versions)
            return data, ix0 * res, iy0 * res, version


