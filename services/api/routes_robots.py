"""Routes of /v1/robots: what the server knows of each robot that has streamed to it."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from schemas.api import Problem, RobotList, RobotState
from services.api import render
from services.api.backend import Region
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


@router.get(
    "/{robot_id}/local-grid",
    response_class=Response,
    responses={200: {"content": {"image/png": {}, "application/octet-stream": {}}}, **_PROBLEMS},
    summary="The robot's local robot-centred grid",
)
async def get_local_grid(
    robot_id: RobotIdPath,
    backend: BackendDep,
    fmt: Annotated[Literal["png", "npy"], Query(alias="format")] = "npy",
    blurred: Annotated[bool, Query(description="the predictive form under the anchor's pose error")] = False,
) -> Response:
    """The robot's world-aligned, robot-centred window (200 x 200 cells by default) of its own recent
    evidence, for its obstacle avoidance. With **blurred**, the probabilities are blurred by the
    anchor's effective pose spread (docs/algorithms.md §10.4): the form for navigation queries.
    npy: float32 probabilities, row 0 at the lowest y; png as the
    map grid. Headers: origin and resolution as the grid route, X-Map-Id, X-Anchor-Pose (x_m,y_m,yaw_rad)
    and X-Anchor-Covariance (9 row-major values) of the anchor the grid was last fused at."""
    data = await run_in_threadpool(lambda: backend.local_grid(robot_id, blurred=blurred))
    region = Region(data.map_id, data.log_odds, data.origin_x_m, data.origin_y_m, data.resolution_m)
    body = render.render_png(region) if fmt == "png" else render.render_npy(region)
    headers = {
        "Cache-Control": "no-store",
        "X-Map-Id": data.map_id,
        "X-Origin-X-M": repr(data.origin_x_m),
        "X-Origin-Y-M": repr(data.origin_y_m),
        "X-Resolution-M": repr(data.resolution_m),
        "X-Anchor-Pose": ",".join(repr(v) for v in data.anchor_pose),
        "X-Anchor-Covariance": ",".join(repr(v) for v in data.anchor_covariance),
    }
    return Response(body, media_type="image/png" if fmt == "png" else "application/octet-stream", headers=headers)
