"""Routes of /v1/robots: what the server knows of each robot that has streamed to it."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from schemas.api import Problem, RobotList, RobotState
from services.api.deps import BackendDep, RobotIdPath

router = APIRouter(prefix="/v1/robots", tags=["robots"])

_PROBLEMS: dict[int | str, dict[str, Any]] = {
    404: {"model": Problem, "description": "robot never seen"},
    503: {"model": Problem, "description": "backend unavailable"},
}


@router.get("", summary="List robots")
def list_robots(backend: BackendDep) -> RobotList:
    return RobotList(robots=backend.list_robots())


@router.get("/{robot_id}", responses=_PROBLEMS, summary="One robot")
def get_robot(robot_id: RobotIdPath, backend: BackendDep) -> RobotState:
    return backend.robot_state(robot_id)
