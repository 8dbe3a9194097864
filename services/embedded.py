"""MapBackend over in-process mapper and ingest services (the embedded ``sonarmap serve``)."""

from __future__ import annotations

import time

from schemas.api import Ellipse, Health, MapSummary, RobotState
from services.api.backend import MAX_REGION_CELLS, Region
from services.errors import NotFoundError
from services.ingest.service import IngestService
from services.mapper.pose import ellipse90
from services.mapper.service import MapperService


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
        tracked = self._mapper.robot_pose(state.robot_id)
        if tracked is None:
            return state
        _, cov = tracked
        major, minor, angle = ellipse90(cov[:2, :2])
        return state.model_copy(update={
            "pose_covariance": [float(v) for v in cov.ravel()],
            "ellipse_90": Ellipse(confidence=0.9, semi_major_m=major, semi_minor_m=minor, angle_rad=angle),
        })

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
