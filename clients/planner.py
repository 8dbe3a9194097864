"""PlannerClient: the sonarmap REST API from a planner, on the standard library alone (urllib).

    client = PlannerClient("http://127.0.0.1:8000", timeout_s=5.0)
    grid = client.grid_npy("lab", bbox=(0.0, 0.0, 12.8, 12.8))
    grid.probabilities  # (height, width) float32, row 0 at the lowest y

    path = client.plan("lab", (1.0, 1.0), (6.0, 4.5), smooth=True).smoothed_path_m
    turn = client.steer("robot1", (2.0, 3.0))  # VFH on the robot's local grid: heading_rad, speed_factor

HTTP errors (4xx, 5xx) raise ApiError with the server's problem document; connection failures
and timeouts raise urllib's URLError / TimeoutError unchanged. A plan that ran out of its time or
expansion budget is an ApiError with status 503 and ``retry_after_s``. grid_npy and costmap
revalidate with If-None-Match, so polling an unchanged map downloads nothing.
"""

from __future__ import annotations

import io
import json
import threading
import urllib.error
import urllib.parse
import urllib.request
from typing import Any, Literal, NamedTuple

import numpy as np

from schemas.api import (
    BboxIn,
    Health,
    MapList,
    MapSteerRequest,
    MapSummary,
    PlanRequest,
    PlanResponse,
    PointIn,
    PoseIn,
    RobotList,
    RobotState,
    RobotSteerRequest,
    SteerResponse,
    VfhOverrides,
)

Bbox = tuple[float, float, float, float]


class ApiError(Exception):
    """An HTTP error answer. problem: the RFC 9457 document (or {"title": ...} if the body was not one)."""

    def __init__(self, status: int, problem: dict[str, Any], retry_after_s: float | None = None) -> None:
        self.status = status
        self.problem = problem
        self.retry_after_s = retry_after_s
        detail = problem.get("detail") or problem.get("title") or "error"
        super().__init__(f"HTTP {status}: {detail}")


class GridArray(NamedTuple):
    """A map region as probabilities; origin is the lower-left corner of cell [0, 0]."""

    probabilities: np.ndarray
    origin_x_m: float
    origin_y_m: float
    resolution_m: float
    version: int


class CostmapArray(NamedTuple):
    """A costmap region: (height, width) uint8 Nav2 costs, row 0 at the lowest y; origin as GridArray."""

    cost: np.ndarray
    origin_x_m: float
    origin_y_m: float
    resolution_m: float
    version: int


class _Reply(NamedTuple):
    status: int
    body: bytes
    headers: dict[str, str]


class PlannerClient:
    def __init__(self, base_url: str, timeout_s: float = 10.0, api_key: str | None = None) -> None:
        self.base_url = base_url.rstrip("/")
        self.timeout_s = timeout_s
        # An API key with the scopes the calls need (read; plan for plan and steer).
        self._auth = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._lock = threading.Lock()
        self._npy_cache: dict[tuple[str, Bbox | None], tuple[str, GridArray]] = {}
        self._costmap_cache: dict[tuple[str, Bbox | None, float, str, float], tuple[str, CostmapArray]] = {}

    # -- resources ----------------------------------------------------------------------------

    def health(self) -> Health:
        return Health.model_validate_json(self._get("/healthz").body)

    def maps(self) -> list[MapSummary]:
        return MapList.model_validate_json(self._get("/v1/maps").body).maps

    def map(self, map_id: str) -> MapSummary:
        return MapSummary.model_validate_json(self._get(f"/v1/maps/{_segment(map_id)}").body)

    def robots(self) -> list[RobotState]:
        return RobotList.model_validate_json(self._get("/v1/robots").body).robots

    def robot(self, robot_id: str) -> RobotState:
        return RobotState.model_validate_json(self._get(f"/v1/robots/{_segment(robot_id)}").body)

    def grid_npy(self, map_id: str, bbox: Bbox | None = None) -> GridArray:
        """Probabilities of the cells intersecting bbox (default: the map's bounds).

        The last answer per (map_id, bbox) is kept; while the map version is unchanged the server
        answers 304 and the kept array is returned (treat it as read-only).
        """
        key = (map_id, bbox)
        with self._lock:
            cached = self._npy_cache.get(key)
        headers = {"If-None-Match": cached[0]} if cached else {}
        reply = self._get(self._grid_path(map_id, "npy", bbox), headers)
        if reply.status == 304 and cached is not None:
            return cached[1]
        array = np.load(io.BytesIO(reply.body), allow_pickle=False)
        array.flags.writeable = False
        grid = GridArray(
            probabilities=array,
            origin_x_m=float(reply.headers["x-origin-x-m"]),
            origin_y_m=float(reply.headers["x-origin-y-m"]),
            resolution_m=float(reply.headers["x-resolution-m"]),
            version=int(reply.headers["x-map-version"]),
        )
        etag = reply.headers.get("etag")
        if etag:
            with self._lock:
                self._npy_cache[key] = (etag, grid)
        return grid

    def grid_png(self, map_id: str, bbox: Bbox | None = None) -> bytes:
        """Greyscale PNG, +y up; shade 255 * (1 - p), unknown 205."""
        return self._get(self._grid_path(map_id, "png", bbox)).body

    def occupancy_grid(self, map_id: str, bbox: Bbox | None = None) -> dict[str, Any]:
        """nav_msgs/OccupancyGrid-shaped dict: data row-major from the origin, -1 unknown, else 0..100."""
        grid: dict[str, Any] = json.loads(self._get(self._grid_path(map_id, "occupancy_grid", bbox)).body)
        return grid

    def occupancy_grid_if_changed(self, map_id: str, etag: str | None = None) -> tuple[str | None, bytes | None]:
        """(ETag, OccupancyGrid JSON bytes) of the whole map, or (etag, None) while it still has that ETag
        (304): a poll of an unchanged map downloads and renders nothing."""
        reply = self._get(self._grid_path(map_id, "occupancy_grid", None), {"If-None-Match": etag} if etag else {})
        if reply.status == 304:
            return etag, None
        return reply.headers.get("etag"), reply.body

    def nav2_export(self, map_id: str, bbox: Bbox | None = None) -> bytes:
        """Zip of map.yaml + map.pgm for nav2_map_server."""
        path = f"/v1/maps/{_segment(map_id)}/export/nav2"
        return self._get(path + _query(bbox=bbox)).body

    # -- planning -----------------------------------------------------------------------------

    def costmap(
        self, map_id: str, bbox: Bbox | None = None, *, robot_radius_m: float = 0.25,
        unknown: Literal["allow", "penalise", "forbid"] = "penalise", inflation_m: float = 0.5,
    ) -> CostmapArray:
        """The inflated costmap (0 free .. 252 graded, 253 inscribed, 254 lethal, 255 unknown under forbid),
        revalidated like grid_npy."""
        key = (map_id, bbox, robot_radius_m, unknown, inflation_m)
        with self._lock:
            cached = self._costmap_cache.get(key)
        path = self._costmap_path(map_id, "npy", bbox, robot_radius_m=robot_radius_m, unknown=unknown,
                                 inflation_m=inflation_m)
        reply = self._get(path, {"If-None-Match": cached[0]} if cached else {})
        if reply.status == 304 and cached is not None:
            return cached[1]
        cost = np.load(io.BytesIO(reply.body), allow_pickle=False)
        cost.flags.writeable = False
        result = CostmapArray(cost, float(reply.headers["x-origin-x-m"]), float(reply.headers["x-origin-y-m"]),
                              float(reply.headers["x-resolution-m"]), int(reply.headers["x-map-version"]))
        etag = reply.headers.get("etag")
        if etag:
            with self._lock:
                self._costmap_cache[key] = (etag, result)
        return result

    def costmap_png(
        self, map_id: str, bbox: Bbox | None = None, *, robot_radius_m: float = 0.25,
        unknown: Literal["allow", "penalise", "forbid"] = "penalise", inflation_m: float = 0.5,
    ) -> bytes:
        """RGB PNG of the costmap, +y up."""
        return self._get(self._costmap_path(map_id, "png", bbox, robot_radius_m=robot_radius_m,
                                                 unknown=unknown, inflation_m=inflation_m)).body

    def plan(
        self, map_id: str, start_xy_m: tuple[float, float], goal_xy_m: tuple[float, float], *,
        robot_radius_m: float = 0.25, unknown: Literal["allow", "penalise", "forbid"] = "penalise",
        inflation_m: float = 0.5, cost_model: Literal["octile", "uniform"] = "octile", smooth: bool = False,
        max_expansions: int | None = None, time_limit_s: float = 2.0, bbox: Bbox | None = None,
    ) -> PlanResponse:
        """A* path between two map points. 422 ApiError: outside, blocked or no path; 503: out of budget."""
        body = PlanRequest(
            start=PointIn(x_m=start_xy_m[0], y_m=start_xy_m[1]), goal=PointIn(x_m=goal_xy_m[0], y_m=goal_xy_m[1]),
            robot_radius_m=robot_radius_m, unknown=unknown, inflation_m=inflation_m, cost_model=cost_model,
            smooth=smooth, max_expansions=max_expansions, time_limit_s=time_limit_s,
            bbox_m=None if bbox is None else BboxIn(x_min_m=bbox[0], y_min_m=bbox[1], x_max_m=bbox[2],
                                                    y_max_m=bbox[3]),
        )  # fmt: skip
        reply = self._post(f"/v1/maps/{_segment(map_id)}/plan", body.model_dump_json().encode())
        return PlanResponse.model_validate_json(reply.body)

    def steer(
        self, robot_id: str, target_xy_m: tuple[float, float], params: dict[str, float] | None = None
    ) -> SteerResponse:
        """VFH steering on the robot's local grid at its last reported pose (404 ApiError: no grid yet)."""
        body = RobotSteerRequest(target=PointIn(x_m=target_xy_m[0], y_m=target_xy_m[1]),
                                 params=VfhOverrides.model_validate(params) if params else None)
        reply = self._post(f"/v1/robots/{_segment(robot_id)}/steer", body.model_dump_json().encode())
        return SteerResponse.model_validate_json(reply.body)

    def steer_at(
        self, map_id: str, pose: tuple[float, float, float], target_xy_m: tuple[float, float],
        params: dict[str, float] | None = None, window_m: float = 4.0,
    ) -> SteerResponse:
        """VFH steering on the map around a given pose (x_m, y_m, yaw_rad)."""
        body = MapSteerRequest(
            pose=PoseIn(x_m=pose[0], y_m=pose[1], yaw_rad=pose[2]),
            target=PointIn(x_m=target_xy_m[0], y_m=target_xy_m[1]),
            params=VfhOverrides.model_validate(params) if params else None, window_m=window_m,
        )
        reply = self._post(f"/v1/maps/{_segment(map_id)}/steer", body.model_dump_json().encode())
        return SteerResponse.model_validate_json(reply.body)

    # -- http ---------------------------------------------------------------------------------

    @staticmethod
    def _costmap_path(map_id: str, fmt: str, bbox: Bbox | None, *, robot_radius_m: float, unknown: str,
                      inflation_m: float) -> str:
        query = _query(format=fmt, bbox=bbox, robot_radius_m=repr(float(robot_radius_m)), unknown=unknown,
                       inflation_m=repr(float(inflation_m)))
        return f"/v1/maps/{_segment(map_id)}/costmap" + query

    def _post(self, path: str, body: bytes) -> _Reply:
        headers = {"Content-Type": "application/json", **self._auth}
        request = urllib.request.Request(self.base_url + path, data=body, headers=headers, method="POST")
        return self._send(request)

    @staticmethod
    def _grid_path(map_id: str, fmt: str, bbox: Bbox | None) -> str:
        return f"/v1/maps/{_segment(map_id)}/grid" + _query(format=fmt, bbox=bbox)

    def _get(self, path: str, headers: dict[str, str] | None = None) -> _Reply:
        request = urllib.request.Request(self.base_url + path, headers={**self._auth, **(headers or {})}, method="GET")
        return self._send(request)

    def _send(self, request: urllib.request.Request) -> _Reply:
        try:
            with urllib.request.urlopen(request, timeout=self.timeout_s) as response:
                return _Reply(response.status, response.read(), _lower(response.headers.items()))
        except urllib.error.HTTPError as error:
            with error:
                body = error.read()
                if error.code == 304:
                    return _Reply(304, b"", _lower(error.headers.items()))
                raise ApiError(error.code, _problem(error.code, body), _retry_after(error.headers.get("Retry-After"))) \
                    from None


def _segment(value: str) -> str:
    return urllib.parse.quote(value, safe="")


def _query(**params: object) -> str:
    pairs = []
    for name, value in params.items():
        if value is None:
            continue
        text = ",".join(repr(float(v)) for v in value) if isinstance(value, tuple) else str(value)
        pairs.append((name, text))
    return "?" + urllib.parse.urlencode(pairs, safe=",") if pairs else ""


def _retry_after(value: str | None) -> float | None:
    try:
        return float(value) if value is not None else None
    except ValueError:
        return None


def _lower(items: Any) -> dict[str, str]:
    return {str(name).lower(): str(value) for name, value in items}


def _problem(status: int, body: bytes) -> dict[str, Any]:
    try:
        problem = json.loads(body)
    except ValueError:
        problem = None
    if isinstance(problem, dict):
        return problem
    return {"title": f"HTTP {status}", "status": status, "detail": body[:200].decode(errors="replace")}
