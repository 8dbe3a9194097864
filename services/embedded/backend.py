"""MapBackend over in-process mapper and ingest services (the embedded ``sonarmap serve``)."""

from __future__ import annotations

import time
from typing import Any

from schemas.api import Ellipse, Health, MapSummary, RobotState
from services.api.accounts import merge_accounts
from services.api.backend import MAX_REGION_CELLS, ChangeBatch, LocalGridData, Region, TileData
from services.ingest.service import IngestService
from services.mapper.regions import region_at
from services.mapper.service import MapperService
from services.runtime.errors import NotFoundError
from services.runtime.geometry import ellipse90


class EmbeddedBackend:
    def __init__(self, mapper: MapperService, ingest: IngestService, zenoh_state: str = "open") -> None:
        self._mapper = mapper
        self._ingest = ingest
        self._started = time.monotonic()
        self.zenoh_state = zenoh_state

    def list_maps(self) -> list[MapSummary]:
        return [self._mapper.get_map(m).summary() for m in self._mapper.map_ids()]

    def map_summary(self, map_id: str) -> MapSummary:
        return self._mapper.get_map(map_id).summary()

    def read_region(self, map_id: str, bbox_m: tuple[float, float, float, float] | None) -> Region:
        state = self._mapper.get_map(map_id)
        data, ox, oy, version = state.read_region(bbox_m, MAX_REGION_CELLS)
        return Region(map_id, data, ox, oy, state.tiles.resolution_m, version)

    def region_version(self, map_id: str, bbox_m: tuple[float, float, float, float] | None) -> int:
        return self._mapper.get_map(map_id).region_version(bbox_m)

    def read_dynamic(self, map_id: str, bbox_m: tuple[float, float, float, float] | None) -> Region:
        data, ox, oy, version = self._mapper.read_dynamic(map_id, bbox_m, MAX_REGION_CELLS)
        return Region(map_id, data, ox, oy, self._mapper.get_map(map_id).tiles.resolution_m, version)

    def read_tile(self, map_id: str, tx: int, ty: int) -> TileData:
        data, version = self._mapper.read_tile(map_id, tx, ty)
        tiles = self._mapper.get_map(map_id).tiles
        return TileData(map_id, tx, ty, data, version, tiles.resolution_m, tiles.tile_cells)

    def changes_since(self, map_id: str, version: int) -> ChangeBatch:
        records, complete = self._mapper.changes_since(map_id, version)
        return ChangeBatch(map_id, records, complete, self._mapper.get_map(map_id).summary().version)

    def local_grid(self, robot_id: str, *, blurred: bool = False) -> LocalGridData:
        map_id, data, ox, oy, res, pose, cov = self._mapper.local_grid(robot_id, blurred=blurred)
        return LocalGridData(robot_id, map_id, data, ox, oy, res, (float(pose[0]), float(pose[1]), float(pose[2])),
                             tuple(float(v) for v in cov.ravel()))

    def set_contribution_weight(self, map_id: str, robot_id: str, weight: float) -> int:
        return self._mapper.set_contribution_weight(map_id, robot_id, weight)

    def contributions(self, map_id: str) -> dict[str, float]:
        return self._mapper.contributions(map_id)

    def read_region_at(self, map_id: str, resolution_m: float,
                       bbox_m: tuple[float, float, float, float] | None) -> Region:
        return region_at(self._mapper, map_id, resolution_m, bbox_m)

    def graph(self, map_id: str, smoothing: float) -> dict[str, Any]:
        return self._mapper.graph(map_id, smoothing)

    def graph_route(self, map_id: str, request: dict[str, Any]) -> dict[str, Any]:
        return self._mapper.graph_route(map_id, request["start"], request["goal"], float(request.get("smoothing", 0)))

    def lines(self, map_id: str) -> tuple[list[dict[str, Any]], int]:
        segments, version = self._mapper.lines(map_id)
        return [s.to_dict() for s in segments], version

    def mapper_stats(self) -> dict[str, Any]:
        return self._mapper.stats()

    def list_robots(self) -> list[RobotState]:
        out = []
        for robot_id in self._ingest.robot_ids():
            state = self._ingest.robot_state(robot_id)
            if state is not None:
                out.append(self._with_pose(state))
        return out

    def robot_state(self, robot_id: str) -> RobotState:
        state = self._ingest.robot_state(robot_id)
        if state is None:
            msg = f"robot {robot_id!r} has never been seen"
            raise NotFoundError(msg)
        return self._with_pose(state)

    def _with_pose(self, state: RobotState) -> RobotState:
        """The ingest's view of the robot plus the mapper's: pose covariance, what became of its readings."""
        update: dict[str, Any] = {}
        tracked = self._mapper.robot_pose(state.robot_id)
        if tracked is not None:
            _, cov = tracked
            major, minor, angle = ellipse90(cov[:2, :2])
            update["pose_covariance"] = [float(v) for v in cov.ravel()]
            update["ellipse_90"] = Ellipse(confidence=0.9, semi_major_m=major, semi_minor_m=minor, angle_rad=angle)
        accounts, current = self._mapper.robot_accounts(state.robot_id)
        if accounts:
            update.update(merge_accounts(accounts.values(), accounts.get(current) if current is not None else None))
        return state.model_copy(update=update) if update else state

    def health(self) -> Health:
        lag = self._mapper.lag
        return Health(
            status="failed" if self._ingest.failed else ("ok" if lag < 10_000 else "degraded"),
            zenoh=self.zenoh_state,
            journal_jseq=self._ingest.journal_jseq,
            mapper_jseq=self._mapper.last_jseq,
            mapper_lag=lag,
            maps=len(self._mapper.map_ids()),
            robots=len(self._ingest.robot_ids()),
            uptime_s=time.monotonic() - self._started,
        )
