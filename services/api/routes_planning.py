"""Routes of planning (issue #5): costmaps, A* plans on a map, VFH steering for a robot or at a pose.

Every route is a plain ``def``: the costmap build, the search and the steering run in the threadpool
(the numba kernels release the GIL). Errors are the planning errors of services/planning/errors.py,
mapped in services/api/errors.py: a request that cannot succeed is a 422, a search that ran out of
budget a 503 with Retry-After.
"""

from __future__ import annotations

import hashlib
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Request
from starlette.responses import Response

from schemas.api import (
    MapSteerRequest,
    NavPath,
    PlanRequest,
    PlanResponse,
    Problem,
    RobotSteerRequest,
    SteerResponse,
    UnknownPolicyName,
)
from services.api.costmap_render import costmap_npy
from services.api.deps import BackendDep, BboxDep, MapIdPath, PictureDep, RobotIdPath, lazy_state
from services.api.map_pictures import costmap_png, title_text
from services.api.nav_path import nav_path
from services.api.planning_service import PlanningService
from services.api.routes_maps import CACHE_CONTROL, if_none_match
from services.planning.cache import CostmapKey, CostmapParams

router = APIRouter(prefix="/v1", tags=["planning"])

_PROBLEMS: dict[int | str, dict[str, Any]] = {
    404: {"model": Problem, "description": "unknown map or robot, or a robot without a local grid"},
    422: {"model": Problem, "description": "invalid body or parameter; start or goal outside, blocked, no path"},
    503: {"model": Problem, "description": "planner out of time or expansions, or as many plans running as the "
          "server allows (type urn:sonarmap:problem:planner-busy), or backend unavailable; Retry-After"},
}


async def get_planning_service(request: Request) -> PlanningService:
    """The app's PlanningService, made on first use (on the event loop, so only once)."""
    state = request.app.state
    return lazy_state(request, "planning",
                      lambda: PlanningService(state.backend, max_concurrent=state.settings.max_concurrent_plans))


PlanningDep = Annotated[PlanningService, Depends(get_planning_service)]


def costmap_etag(key: CostmapKey, fmt: str) -> str:
    """Strong ETag of one encoding of one costmap (the static region version is kept readable)."""
    digest = hashlib.blake2b(repr((key, fmt)).encode(), digest_size=12).hexdigest()
    return f'"c{key.static_version}-{digest}"'


@router.get(
    "/maps/{map_id}/costmap",
    response_class=Response,
    summary="The inflated costmap of a map region as png or npy",
    responses={
        200: {"description": "the costmap", "content": {"image/png": {}, "application/octet-stream": {}}},
        304: {"description": "If-None-Match matched"},
        **_PROBLEMS,
    },
)
def get_costmap(
    *,
    request: Request,
    map_id: MapIdPath,
    service: PlanningDep,
    bbox: BboxDep,
    fmt: Annotated[Literal["png", "npy"], Query(alias="format")] = "png",
    robot_radius_m: Annotated[float, Query(gt=0.0, le=5.0)] = 0.25,
    unknown: Annotated[UnknownPolicyName, Query()] = "penalise",
    inflation_m: Annotated[float, Query(ge=0.0, le=10.0)] = 0.5,
    mark_unknown: Annotated[bool, Query(description="npy: unknown cells as 255 (no information)")] = False,
    picture: PictureDep,
) -> Response:
    """Nav2 cost values (services/planning/costmap.py): 0 free, 1-252 graded by distance to the nearest
    obstacle, 253 inscribed (within robot_radius_m), 254 lethal, 255 unknown under unknown=forbid. Cells
    the map's dynamic layer (if it keeps one) holds occupied are lethal.

    - **npy**: (height, width) uint8 costs, row 0 at the lowest y; with **mark_unknown** the cells the map
      does not know (neither free nor occupied) below inscribed are 255 whatever their cost (the viewer draws
      them neutral).
    - **png**: RGB, +y up: white (free) through yellow to red (252), maroon inscribed, black lethal; cells
      the map does not know (neither free nor occupied) neutral grey whatever their cost under the unknown
      policy. The grid route's png options (scale, legend, scalebar, axes, title) apply; one with a title is
      not cached (it shows the time).

    Headers X-Origin-X-M, X-Origin-Y-M, X-Resolution-M, X-Map-Version as the grid route; strong ETag and
    304 on If-None-Match while the region and the parameters are unchanged.
    """
    key = service.costmap_key(map_id, bbox, CostmapParams(robot_radius_m, unknown, inflation_m))
    headers = {"Cache-Control": CACHE_CONTROL}
    # The picture's options are part of the rendering: its own ETag (none with a title: it shows the time).
    variant = f"{fmt}-{picture.key()}" if fmt == "png" and not picture.plain else fmt
    if fmt == "npy" and mark_unknown:
        variant = "npy-u"
    conditional = not (fmt == "png" and picture.title)
    if conditional and if_none_match(request.headers.get("if-none-match"), costmap_etag(key, variant)):
        return Response(status_code=304, headers={"ETag": costmap_etag(key, variant), **headers})
    built = service.costmap(key)
    costmap = built.costmap
    if fmt == "png":
        title = title_text(map_id, built.key.static_version, "costmap")
        body, media = costmap_png(costmap, picture, title), "image/png"
    else:
        body, media = costmap_npy(costmap, mark_unknown=mark_unknown), "application/octet-stream"
    if not conditional:
        headers["Cache-Control"] = "no-store"
    headers.update({
        "ETag": costmap_etag(built.key, variant),
        "X-Origin-X-M": repr(costmap.origin_x_m),
        "X-Origin-Y-M": repr(costmap.origin_y_m),
        "X-Resolution-M": repr(costmap.resolution_m),
        "X-Map-Version": str(built.key.static_version),
    })  # fmt: skip
    if not conditional:
        del headers["ETag"]
    return Response(content=body, media_type=media, headers=headers)


PlanFormat = Literal["json", "nav_path"]


@router.post("/maps/{map_id}/plan", responses=_PROBLEMS, summary="A least-cost path between two map points")
def post_plan(
    map_id: MapIdPath,
    body: PlanRequest,
    service: PlanningDep,
    backend: BackendDep,
    fmt: Annotated[PlanFormat, Query(alias="format", description="json (PlanResponse) or nav_path (ROS "
                                     "nav_msgs/Path)")] = "json",
) -> PlanResponse | NavPath:
    """8-connected A* on the inflated costmap of bbox_m (default: the map's bounds plus 1 m). Steps cost
    their length times 1 + cost / 252; cells of cost >= 253 are impassable and diagonals never cut a
    corner. With smooth, smoothed_path_m is the line-of-sight shortcut of the path.

    With **format=nav_path** the answer is the path (the smoothed one with smooth) as ROS nav_msgs/Path
    JSON: header {stamp {sec, nanosec}, frame_id "map"}, stamped with the map's time (the stamp of its
    newest integrated scan, as its OccupancyGrid export), and one geometry_msgs/PoseStamped per point with
    the heading along the path as a quaternion about z (the last point keeps the last segment's heading).

    Problems: start or goal outside the costmap, on an impassable cell, or not connected (422); the
    search ran out of max_expansions or time_limit_s (503, Retry-After).
    """
    result = service.plan(map_id, body)
    if fmt == "nav_path":
        return nav_path(result, backend.map_summary(map_id).last_stamp_ns)
    return result


@router.post("/robots/{robot_id}/steer", responses=_PROBLEMS, summary="VFH steering of a robot toward a target")
def post_robot_steer(robot_id: RobotIdPath, body: RobotSteerRequest, service: PlanningDep) -> SteerResponse:
    """Vector field histogram (docs/algorithms.md §6.2) on the robot's local grid (pooled to 0.1 m certainty
    cells) at its last reported pose: the polar histogram (72 sectors, raw and smoothed), the valleys, the
    chosen heading (null with a reason when every direction is blocked) and the speed factor."""
    return service.steer_robot(robot_id, body)


@router.post("/maps/{map_id}/steer", responses=_PROBLEMS, summary="VFH steering at a pose on a map")
def post_map_steer(map_id: MapIdPath, body: MapSteerRequest, service: PlanningDep) -> SteerResponse:
    """As the robot route, on the map region of half-size window_m around the given pose."""
    return service.steer_map(map_id, body)
