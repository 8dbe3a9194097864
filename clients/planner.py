"""PlannerClient: the sonarmap REST API from a planner, on the standard library alone (urllib).

    client = PlannerClient("http://127.0.0.1:8000", timeout_s=5.0)
    grid = client.grid_npy("lab", bbox=(0.0, 0.0, 12.8, 12.8))
    grid.probabilities  # (height, width) float32, row 0 at the lowest y

HTTP errors (4xx, 5xx) raise ApiError with the server's problem document; connection failures
and timeouts raise urllib's URLError / TimeoutError unchanged. grid_npy revalidates with
If-None-Match, so polling an unchanged map downloads nothing.
"""

from __future__ import annotations

import io
import json
import threading
import urllib.error
import urllib.parse
import urllib.request
from typing import Any, NamedTuple

import numpy as np

from schemas.api import Health, MapList, MapSummary, RobotList, RobotState

Bbox = tuple[float, float, float, float]


class ApiError(Exception):
    """An HTTP error answer. problem: the RFC 9457 document (or {"title": ...} if the body was not one)."""

    def __init__(self, status: int, problem: dict[str, Any]) -> None:
        self.status = status
        self.problem = problem
        detail = problem.get("detail") or problem.get("title") or "error"
        super().__init__(f"HTTP {status}: {detail}")


class GridArray(NamedTuple):
    """A map region as probabilities; origin is the lower-left corner of cell [0, 0]."""

    probabilities: np.ndarray
    origin_x_m: float
    origin_y_m: float
    resolution_m: float
    version: int


class _Reply(NamedTuple):
    status: int
    body: bytes
    headers: dict[str, str]


class PlannerClient:
    def __init__(self, base_url: str, timeout_s: float = 10.0) -> None:
        self.base_url = base_url.rstrip("/")
        self.timeout_s = timeout_s
        self._lock = threading.Lock()
        self._npy_cache: dict[tuple[str, Bbox | None], tuple[str, GridArray]] = {}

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

    def nav2_export(self, map_id: str, bbox: Bbox | None = None) -> bytes:
        """Zip of map.yaml + map.pgm for nav2_map_server."""
        path = f"/v1/maps/{_segment(map_id)}/export/nav2"
        return self._get(path + _query(bbox=bbox)).body

    # -- http ---------------------------------------------------------------------------------

    @staticmethod
    def _grid_path(map_id: str, fmt: str, bbox: Bbox | None) -> str:
        return f"/v1/maps/{_segment(map_id)}/grid" + _query(format=fmt, bbox=bbox)

    def _get(self, path: str, headers: dict[str, str] | None = None) -> _Reply:
        request = urllib.request.Request(self.base_url + path, headers=headers or {}, method="GET")
        try:
            with urllib.request.urlopen(request, timeout=self.timeout_s) as response:
                return _Reply(response.status, response.read(), _lower(response.headers.items()))
        except urllib.error.HTTPError as error:
            with error:
                body = error.read()
                if error.code == 304:
                    return _Reply(304, b"", _lower(error.headers.items()))
                raise ApiError(error.code, _problem(error.code, body)) from None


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
