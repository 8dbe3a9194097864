"""The mapper's read queries: what the api backends ask of its maps (regions are read by MapState itself;
services/mapper/regions.py reads them at another resolution). Each takes the map's lock for its copy."""

from __future__ import annotations

from typing import Any

import numpy as np

from services.features.lines import WallSegment
from services.mapper.assembly import blurred_for_navigation, clamp_read
from services.mapper.integration import ScanIntegrator
from services.mapper.maps import Maps
from services.mapper.tiles import TileMap
from services.planning.graph_queries import graph_json, route_json
from services.planning.topology import TopologyGraph
from services.runtime.errors import NotFoundError


class MapQueries:
    def __init__(self, maps: Maps, integrator: ScanIntegrator) -> None:
        self._maps = maps
        self._integrator = integrator

    def robot_accounts(self, robot_id: str) -> tuple[dict[str, dict[str, Any]], str | None]:
        """({map_id: account (accounting.RobotAccount.to_dict)} of the maps the robot wrote into, as of the
        last batch; the map it writes into now, or None)."""
        maps = list(self._maps.all().values())
        accounts = {m.map_id: acc for m in maps if (acc := m.published_account(robot_id)) is not None}
        table = self._integrator.tables.get(robot_id)
        return accounts, (table.config.map_id if table is not None else None)

    def read_dynamic(self, map_id: str, bbox_m: tuple[float, float, float, float] | None,
                     max_cells: int) -> tuple[np.ndarray, float, float, int]:
        """The map's dynamic layer over bbox, decayed to the newest scan stamp of the map."""
        state = self._maps.get(map_id)
        if state.dynamic is None:
            msg = f"map {map_id!r} keeps no dynamic layer (start the server with --dynamic-map {map_id})"
            raise NotFoundError(msg)
        with state.lock:
            region = state._region_cells(bbox_m, max_cells)
            if region is None:
                return np.zeros((0, 0), np.float32), 0.0, 0.0, 0
            ix0, iy0, width, height = region
            res = state.tiles.resolution_m
            data = state.dynamic.read_cells(ix0, iy0, width, height, state.last_stamp_ns)
            return data, ix0 * res, iy0 * res, state.version

    def local_grid(
        self, robot_id: str, *, blurred: bool = False
    ) -> tuple[str, np.ndarray, float, float, float, np.ndarray, np.ndarray]:
        """(map_id, window (size, size) float32 clamped, origin_x_m, origin_y_m, resolution_m, anchor pose,
        anchor covariance) of the robot's local grid on the map it last mapped; ``blurred``: its
        predictive form under the anchor's pose error (navigation only). Raises NotFoundError."""
        table = self._integrator.tables.get(robot_id)
        state = self._maps.find(table.config.map_id) if table is not None else None
        if state is None or robot_id not in state.locals:
            msg = f"robot {robot_id!r} has no local grid yet"
            raise NotFoundError(msg)
        with state.lock:
            grid = state.locals[robot_id]
            data, ox, oy = grid.read_window()
            pose, cov = grid.anchor_pose.copy(), grid.anchor_cov.copy()
            # The anchor's full pose error, also on uncertainty maps (their residual is zero by design).
            tracked = self._integrator.robot_pose(robot_id)
            if tracked is not None:
                cov = tracked[1].copy()
        data = clamp_read(data)
        if blurred:
            data = blurred_for_navigation(data, cov, grid.resolution_m)
        return state.map_id, data, ox, oy, grid.resolution_m, pose, cov

    def contributions(self, map_id: str) -> dict[str, float]:
        state = self._maps.get(map_id)
        with state.lock:
            return {r: state.weights.get(r, 1.0) for r in sorted(state.contributions)}

    def read_tile(self, map_id: str, tx: int, ty: int) -> tuple[np.ndarray | None, int]:
        """(tile (T, T) float32 clamped copy or None if never written, tile version)."""
        state = self._maps.get(map_id)
        with state.lock:
            tile = state.tiles.tile_logodds(tx, ty)
            version = state.tile_versions.get((tx, ty), 0)
            return (None if tile is None else clamp_read(tile)), version

    def changes_since(self, map_id: str, version: int) -> tuple[list[tuple[int, tuple[tuple[int, int], ...]]], bool]:
        """(change records with version > ``version``, complete): not complete when the log no longer
        reaches back that far (the follower must resync)."""
        state = self._maps.get(map_id)
        with state.lock:
            records = [c for c in state.changes if c[0] > version]
            return records, version >= state.changes_floor

    def lines(self, map_id: str) -> tuple[list[WallSegment], int]:
        """The map's wall segments (Hough transform over its sonar returns) and the map version."""
        state = self._maps.get(map_id)
        version = state.summary().version
        return state.lines.segments(), version

    def render_at(self, map_id: str, resolution_m: float) -> TileMap:
        state = self._maps.get(map_id)
        with state.lock:
            return state.render_at(resolution_m)

    # ---------------------------------------------------------- state graph (services/planning/graph_queries.py)

    def _graph(self, map_id: str) -> tuple[TopologyGraph, int]:
        state = self._maps.get(map_id)
        version = state.summary().version
        data, ox, oy, _ = state.read_region(None, 4096 * 4096)
        return state.graph_cache.graph(version, state.trajectories, (data, ox, oy, state.tiles.resolution_m)), version

    def graph(self, map_id: str, smoothing: float = 0.0) -> dict[str, Any]:
        """The map's state graph as JSON (nodes, edges with counts and probabilities, per-robot counts)."""
        graph, version = self._graph(map_id)
        return graph_json(map_id, version, graph, smoothing)

    def graph_route(self, map_id: str, start: dict[str, Any], goal: dict[str, Any],
                    smoothing: float = 0.0) -> dict[str, Any]:
        """The most probable action sequence from a start state (or place) to a goal state set or region."""
        graph, version = self._graph(map_id)
        return route_json(map_id, version, graph, start, goal, smoothing=smoothing)
