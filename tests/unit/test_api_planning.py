"""Planning routes in-process: costmaps, plans and VFH steering over a MemoryBackend via the ASGI transport."""

from __future__ import annotations

import io
import math
import struct
import zlib
from collections.abc import Iterator

import httpx
import numpy as np
import pytest

from schemas.api import IngestCounts, NavPath, PlanResponse, PoseOut, Problem, RobotState, SteerResponse
from services.api.app import ApiSettings, create_app
from services.api.backend import LocalGridData, Region
from services.api.cache import Bbox
from services.api.memory_backend import MemoryBackend
from services.api.nav_path import headings
from services.runtime.errors import NotFoundError
from services.planning.costmap import COST_INSCRIBED, COST_LETHAL, build_costmap, costmap_to_rgb
from tests.asgi import SyncClient, open_client

RES_M = 0.1
PROBLEM_JSON = "application/problem+json"
EXTENT = {"x_min_m": 0.0, "y_min_m": 0.0, "x_max_m": 8.0, "y_max_m": 6.0}
LAB_STAMP_NS = 1_700_000_000_250_000_000


def walled_cells() -> np.ndarray:
    """8 x 6 m of known free space with a wall x in [3.0, 3.2), y in [0, 4.5): the way round is at the top."""
    cells = np.full((60, 80), -3.0, dtype=np.float32)
    cells[0:45, 30:32] = 6.0
    return cells


def split_cells() -> np.ndarray:
    cells = np.full((60, 80), -3.0, dtype=np.float32)
    cells[:, 30:32] = 6.0
    return cells


def wall_ahead_cells() -> np.ndarray:
    """A wall x in [3.0, 3.2), y in [2.0, 4.0), in front of a robot at (2, 3) facing +x."""
    cells = np.full((60, 80), -3.0, dtype=np.float32)
    cells[20:40, 30:32] = 6.0
    return cells


def boxed_cells() -> np.ndarray:
    """A robot at (2, 3) walled in on every side 0.4 m away."""
    cells = np.full((60, 80), -3.0, dtype=np.float32)
    cells[26:35, 16:25] = 6.0
    cells[27:34, 17:24] = -3.0
    return cells


def robot_state(robot_id: str, pose: tuple[float, float, float] | None) -> RobotState:
    return RobotState(
        robot_id=robot_id, map_id="lab", sensors=16, epoch=1, last_seq=9, acked_seq=9, last_stamp_ns=1,
        last_pose=PoseOut(x_m=pose[0], y_m=pose[1], yaw_rad=pose[2]) if pose else None,
        last_seen_unix_s=1.7e9, counts=IngestCounts(accepted=10),
    )  # fmt: skip


class PlanningBackend(MemoryBackend):
    """MemoryBackend plus what it does not keep: a dynamic layer for some maps, a local grid for r1."""

    def __init__(self) -> None:
        super().__init__()
        self.dynamic: dict[str, np.ndarray] = {}
        self.blurred_asked: list[bool] = []

    def read_dynamic(self, map_id: str, bbox_m: Bbox | None) -> Region:
        layer = self.dynamic.get(map_id)
        if layer is None:
            return super().read_dynamic(map_id, bbox_m)
        region = self.read_region(map_id, None)  # the map's own lattice: (0, 0) origin in these tests
        return Region(map_id, layer, region.origin_x_m, region.origin_y_m, region.resolution_m,
                      self.map_summary(map_id).version)

    def local_grid(self, robot_id: str, *, blurred: bool = False) -> LocalGridData:
        self.blurred_asked.append(blurred)
        if robot_id != "r1":
            msg = f"robot {robot_id!r} has no local grid here"
            raise NotFoundError(msg)
        # A 5 m window of 0.05 m cells at origin (0, 0.5) holding the wall of wall_ahead_cells.
        cells = np.full((100, 100), -2.0, dtype=np.float32)
        cells[30:70, 60:64] = 5.0  # x in [3.0, 3.2), y in [2.0, 4.0)
        return LocalGridData("r1", "lab", cells, 0.0, 0.5, 0.05, (1.5, 2.5, 0.0), (0.0,) * 9)


@pytest.fixture
def backend() -> PlanningBackend:
    memory = PlanningBackend()
    memory.add_map("lab", walled_cells(), (0.0, 0.0), RES_M, version=3, last_stamp_ns=LAB_STAMP_NS)
    memory.add_map("split", split_cells(), (0.0, 0.0), RES_M)
    memory.add_map("wall", wall_ahead_cells(), (0.0, 0.0), RES_M)
    memory.add_map("boxed", boxed_cells(), (0.0, 0.0), RES_M)
    memory.add_map("dyn", np.full((60, 80), -3.0, dtype=np.float32), (0.0, 0.0), RES_M, version=5)
    blob = np.zeros((60, 80), dtype=np.float32)
    blob[20:40, 35:45] = 2.0  # a crowd across the straight line y = 3
    blob[0:5, 0:5] = 0.5  # seen moving once: below the lethal threshold
    memory.dynamic["dyn"] = blob
    memory.add_robot(robot_state("r1", (2.0, 3.0, 0.0)))
    return memory


@pytest.fixture
def client(backend: PlanningBackend) -> Iterator[SyncClient]:
    # raise_app_exceptions=False: an unhandled error must show up as a 500 response the test can see.
    with open_client(create_app(ApiSettings(), backend), raise_app_exceptions=False) as sync_client:
        yield sync_client


def assert_problem(response: httpx.Response, status: int) -> Problem:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == PROBLEM_JSON
    problem = Problem.model_validate_json(response.content)
    assert problem.status == status
    return problem


def plan(client: SyncClient, map_id: str, **body: object) -> httpx.Response:
    return client.request("POST", f"/v1/maps/{map_id}/plan", json=body)


def point(x: float, y: float) -> dict[str, float]:
    return {"x_m": x, "y_m": y}


def png_pixels(png: bytes) -> np.ndarray:
    """(h, w, 3) pixels of an 8-bit RGB PNG with filter 0 on every row (what the server writes)."""
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, size = 8, b"", (0, 0)
    while pos < len(png):
        (length,) = struct.unpack(">I", png[pos : pos + 4])
        kind, data = png[pos + 4 : pos + 8], png[pos + 8 : pos + 8 + length]
        if kind == b"IHDR":
            width, height, depth, colour = struct.unpack(">IIBB", data[:10])
            assert (depth, colour) == (8, 2)
            size = (height, width)
        elif kind == b"IDAT":
            idat += data
        pos += 12 + length
    rows = np.frombuffer(zlib.decompress(idat), dtype=np.uint8).reshape(size[0], 3 * size[1] + 1)
    assert not rows[:, 0].any()
    return rows[:, 1:].reshape(size[0], size[1], 3)


# -- costmaps -------------------------------------------------------------------------------------


def test_costmap_npy_is_the_inflated_costmap(client: SyncClient) -> None:
    response = client.get("/v1/maps/lab/costmap", params={"format": "npy", "bbox": "0,0,8,6", "robot_radius_m": 0.3})
    assert response.status_code == 200, response.text
    cost = np.load(io.BytesIO(response.content), allow_pickle=False)
    expected = build_costmap(walled_cells(), RES_M, 0.0, 0.0, 0.3)
    assert cost.dtype == np.uint8 and cost.shape == (60, 80)
    np.testing.assert_array_equal(cost, expected.cost)
    assert (cost[0:45, 30:32] == COST_LETHAL).all()
    assert cost[10, 28] == COST_INSCRIBED and cost[10, 5] == 0
    headers = response.headers
    assert (float(headers["x-origin-x-m"]), float(headers["x-origin-y-m"])) == (0.0, 0.0)
    assert float(headers["x-resolution-m"]) == RES_M and headers["x-map-version"] == "3"


def test_costmap_png_is_rgb_with_y_up(client: SyncClient) -> None:
    response = client.get("/v1/maps/lab/costmap", params={"bbox": "0,0,8,6", "unknown": "forbid"})
    assert response.status_code == 200 and response.headers["content-type"] == "image/png"
    expected = build_costmap(walled_cells(), RES_M, 0.0, 0.0, 0.25, unknown="forbid")
    pixels = png_pixels(response.content)
    np.testing.assert_array_equal(pixels, costmap_to_rgb(expected.cost)[::-1])
    assert tuple(pixels[-1, 30]) == (0, 0, 0)  # bottom image row = lowest y: the wall, lethal black


def test_costmap_etag_304_and_revalidation(client: SyncClient, backend: PlanningBackend) -> None:
    params = {"format": "npy", "bbox": "0,0,8,6"}
    first = client.get("/v1/maps/lab/costmap", params=params)
    etag = first.headers["etag"]
    assert etag.startswith('"c3-') and first.headers["cache-control"] == "no-cache"
    for tag in (etag, f"W/{etag}", f'"other", {etag}'):
        again = client.get("/v1/maps/lab/costmap", params=params, headers={"If-None-Match": tag})
        assert again.status_code == 304 and again.content == b"" and again.headers["etag"] == etag
    other = client.get("/v1/maps/lab/costmap", params={**params, "robot_radius_m": 0.4})
    png = client.get("/v1/maps/lab/costmap", params={**params, "format": "png"})
    assert len({etag, other.headers["etag"], png.headers["etag"]}) == 3
    backend.set_version("lab", 4)
    changed = client.get("/v1/maps/lab/costmap", params=params, headers={"If-None-Match": etag})
    assert changed.status_code == 200 and changed.headers["etag"] != etag and changed.headers["x-map-version"] == "4"


@pytest.mark.parametrize(
    "params",
    [
        {"format": "jpg"},
        {"robot_radius_m": "0"},
        {"robot_radius_m": "nan"},
        {"robot_radius_m": "inf"},
        {"robot_radius_m": "6"},
        {"unknown": "maybe"},
        {"inflation_m": "-1"},
        {"bbox": "1,2,3"},
        {"bbox": "0,0,nan,1"},
        {"bbox": "3,0,1,1"},
    ],
)
def test_costmap_bad_parameters_are_422(client: SyncClient, params: dict[str, str]) -> None:
    assert_problem(client.get("/v1/maps/lab/costmap", params=params), 422)


def test_costmap_unknown_map_and_huge_bbox(client: SyncClient) -> None:
    assert_problem(client.get("/v1/maps/nope/costmap"), 404)
    problem = assert_problem(client.get("/v1/maps/lab/costmap", params={"bbox": "-1e5,-1e5,1e5,1e5"}), 422)
    assert problem.type.endswith("region-too-large")


# -- plans ----------------------------------------------------------------------------------------


def test_plan_goes_round_the_wall_on_passable_cells(client: SyncClient, backend: PlanningBackend) -> None:
    body = {"start": point(1.0, 1.0), "goal": point(6.0, 1.0), "unknown": "forbid", "smooth": True}
    response = plan(client, "lab", **body)
    assert response.status_code == 200, response.text
    result = PlanResponse.model_validate_json(response.content)
    path = np.array(result.path_m)
    costmap = build_costmap(walled_cells(), RES_M, 0.0, 0.0, 0.25, unknown="forbid")
    cells = np.floor(path / RES_M).astype(int)
    assert (costmap.cost[cells[:, 1], cells[:, 0]] < COST_INSCRIBED).all()
    # Round the top of the wall (it ends at y = 4.5), clear of it by the robot radius.
    assert path[:, 1].max() > 4.5 + 0.25
    assert np.abs(path[0] - (1.05, 1.05)).max() < 1e-9 and np.abs(path[-1] - (6.05, 1.05)).max() < 1e-9
    steps = np.hypot(*np.diff(path, axis=0).T)
    assert steps.max() <= math.sqrt(2) * RES_M + 1e-9 and result.length_m == pytest.approx(steps.sum())
    assert result.length_m > 2 * (4.5 + 0.25 - 1.0)  # up and down again
    assert result.smoothed_path_m is not None and result.smoothed_length_m is not None
    assert result.smoothed_length_m <= result.length_m and len(result.smoothed_path_m) < len(result.path_m)
    assert (result.map_version, result.cost_model, result.costmap_cached, result.dynamic_layer) == (3, "octile", False,
                                                                                                     False)
    # The map bounds plus 1 m: the default region.
    box = result.costmap_bbox_m
    assert (box.x_min_m, box.y_min_m, box.x_max_m, box.y_max_m) == pytest.approx((-1.0, -1.0, 9.0, 7.0))
    again = PlanResponse.model_validate_json(plan(client, "lab", **body).content)
    assert again.costmap_cached and again.path_m == result.path_m
    backend.set_version("lab", 9)
    changed = PlanResponse.model_validate_json(plan(client, "lab", **body).content)
    assert not changed.costmap_cached and changed.map_version == 9


@pytest.mark.parametrize("smooth", [False, True])
def test_plan_as_nav_path_is_the_path_with_headings_and_the_maps_stamp(client: SyncClient, smooth: bool) -> None:
    body = {"start": point(1.0, 1.0), "goal": point(6.0, 1.0), "unknown": "forbid", "smooth": smooth}
    plain = PlanResponse.model_validate_json(plan(client, "lab", **body).content)
    response = client.request("POST", "/v1/maps/lab/plan", params={"format": "nav_path"}, json=body)
    assert response.status_code == 200, response.text
    path = NavPath.model_validate_json(response.content)
    stamp = {"sec": LAB_STAMP_NS // 10**9, "nanosec": LAB_STAMP_NS % 10**9}
    assert response.json()["header"] == {"stamp": stamp, "frame_id": "map"}
    points = plain.smoothed_path_m if smooth else plain.path_m
    assert points is not None and len(path.poses) == len(points)
    for i, (pose, (x, y)) in enumerate(zip(path.poses, points, strict=True)):
        assert pose.header == path.header
        assert (pose.pose.position.x, pose.pose.position.y, pose.pose.position.z) == (x, y, 0.0)
        q = pose.pose.orientation
        assert (q.x, q.y) == (0.0, 0.0) and q.z**2 + q.w**2 == pytest.approx(1.0)
        (ax, ay), (bx, by) = (points[i], points[i + 1]) if i + 1 < len(points) else (points[i - 1], points[i])
        assert 2.0 * math.atan2(q.z, q.w) == pytest.approx(math.atan2(by - ay, bx - ax), abs=1e-12)
    assert_problem(client.request("POST", "/v1/maps/lab/plan", params={"format": "yaml"}, json=body), 422)


def test_path_headings_of_degenerate_paths() -> None:
    assert headings([]) == [] and headings([(1.0, 1.0)]) == [0.0]
    # a repeated point keeps the heading it had; the last point the last segment's
    assert headings([(0.0, 0.0), (0.0, 1.0), (0.0, 1.0), (1.0, 1.0)]) == pytest.approx(
        [math.pi / 2, math.pi / 2, 0.0, 0.0])


def test_plan_through_unknown_margin_under_penalise(client: SyncClient) -> None:
    """Unknown space is traversable under "penalise": with the default margin the shorter way is round the
    bottom end of the wall, through the unobserved strip below the map."""
    result = PlanResponse.model_validate_json(plan(client, "lab", start=point(2.5, 0.5), goal=point(3.7, 0.5)).content)
    assert min(y for _, y in result.path_m) < 0.0


@pytest.mark.parametrize(
    ("map_id", "body", "status", "words"),
    [
        ("lab", {"start": point(100.0, 100.0), "goal": point(6.0, 1.0)}, 422, "start (100, 100) m is outside"),
        ("lab", {"start": point(1.0, 1.0), "goal": point(6.0, 1.0), "bbox_m": {**EXTENT, "x_max_m": 5.0}}, 422,
         "goal (6, 1) m is outside"),
        ("lab", {"start": point(3.05, 1.0), "goal": point(6.0, 1.0)}, 422, "start cell"),
        ("lab", {"start": point(1.0, 1.0), "goal": point(3.3, 1.0)}, 422, "goal cell"),
        ("split", {"start": point(1.0, 1.0), "goal": point(6.0, 1.0), "bbox_m": EXTENT}, 422, "no path"),
        ("split", {"start": point(1.0, 1.0), "goal": point(6.0, 1.0), "unknown": "forbid"}, 422, "no path"),
        ("lab", {"start": point(1.0, 1.0), "goal": point(6.0, 1.0), "max_expansions": 10}, 503, "max_expansions"),
        ("nope", {"start": point(1.0, 1.0), "goal": point(6.0, 1.0)}, 404, "nope"),
    ],
)
def test_plan_problems(client: SyncClient, map_id: str, body: dict[str, object], status: int, words: str) -> None:
    problem = assert_problem(plan(client, map_id, **body), status)
    assert problem.detail is not None and words in problem.detail
    if status == 422:
        assert problem.type == "urn:sonarmap:problem:bad-request"


def test_plan_timeout_is_503_with_retry_after(client: SyncClient) -> None:
    response = plan(client, "lab", start=point(1.0, 1.0), goal=point(6.0, 1.0), max_expansions=1)
    problem = assert_problem(response, 503)
    assert problem.type == "urn:sonarmap:problem:unavailable"
    assert response.headers["retry-after"] == "1"


VALID = '{"start": {"x_m": 1, "y_m": 1}, "goal": {"x_m": 6, "y_m": 1}'


@pytest.mark.parametrize(
    "raw",
    [
        VALID.replace('"x_m": 1,', '"x_m": NaN,', 1) + "}",
        VALID.replace('"x_m": 1,', '"x_m": Infinity,', 1) + "}",
        VALID.replace('"x_m": 1,', '"x_m": -Infinity,', 1) + "}",
        VALID.replace('"x_m": 1,', '"x_m": 1e400,', 1) + "}",
        VALID.replace('"x_m": 1,', '"x_m": 1e300,', 1) + "}",
        VALID + ', "speed": 2}',
        VALID.replace('"y_m": 1}', '"y_m": 1, "z_m": 0}', 1) + "}",
        VALID + ', "max_expansions": 1000000000000000000000000000000}',
        VALID + ', "max_expansions": 0}',
        VALID + ', "max_expansions": 2.5}',
        VALID + ', "time_limit_s": 31}',
        VALID + ', "time_limit_s": 0}',
        VALID + ', "robot_radius_m": 0}',
        VALID + ', "robot_radius_m": 1e308}',
        VALID + ', "inflation_m": -0.1}',
        VALID + ', "smooth": "yes"}',
        VALID + ', "smooth": 1}',
        VALID + ', "unknown": "ignore"}',
        VALID + ', "cost_model": "manhattan"}',
        VALID + ', "bbox_m": {"x_min_m": 2, "y_min_m": 0, "x_max_m": 1, "y_max_m": 1}}',
        VALID.replace('"x_m": 1,', '"x_m": "1",', 1) + "}",
        '{"start": {"x_m": 1, "y_m": 1}}',
        "[1, 2]",
        "{}",
    ],
)
def test_plan_body_validation_is_422(client: SyncClient, raw: str) -> None:
    response = client.request("POST", "/v1/maps/lab/plan", content=raw, headers={"content-type": "application/json"})
    problem = assert_problem(response, 422)
    assert problem.type == "urn:sonarmap:problem:validation"
    assert "Infinity" not in (problem.detail or "") and "NaN" not in (problem.detail or "")


@pytest.mark.parametrize("raw", ['{"start": ', "not json", '{"start": {"x_m": 1' + "1" * 5000 + "}}"])
def test_plan_unparsable_body_is_a_client_error(client: SyncClient, raw: str) -> None:
    response = client.request("POST", "/v1/maps/lab/plan", content=raw, headers={"content-type": "application/json"})
    assert 400 <= response.status_code < 500, response.text
    assert response.headers["content-type"] == PROBLEM_JSON


# -- dynamic layer --------------------------------------------------------------------------------


def test_dynamic_layer_is_lethal_in_costmap_and_plan(client: SyncClient, backend: PlanningBackend) -> None:
    response = client.get("/v1/maps/dyn/costmap", params={"format": "npy", "bbox": "0,0,8,6"})
    cost = np.load(io.BytesIO(response.content), allow_pickle=False)
    assert (cost[20:40, 35:45] == COST_LETHAL).all()
    assert (cost[0:5, 0:5] < COST_INSCRIBED).all()  # 0.5 < 0.85: not an obstacle
    result = PlanResponse.model_validate_json(
        plan(client, "dyn", start=point(1.0, 3.0), goal=point(7.0, 3.0), bbox_m=EXTENT).content
    )
    assert result.dynamic_layer
    path = np.array(result.path_m)
    in_blob = (path[:, 0] > 3.5 - 0.25) & (path[:, 0] < 4.5 + 0.25) & (path[:, 1] > 2.0 - 0.25) & (path[:, 1] < 4.0
                                                                                                     + 0.25)
    assert not in_blob.any()
    # The layer decays with every scan of the map: a new map version is a new costmap.
    backend.dynamic["dyn"] = np.zeros((60, 80), dtype=np.float32)
    backend.set_version("dyn", 6)
    straight = PlanResponse.model_validate_json(
        plan(client, "dyn", start=point(1.0, 3.0), goal=point(7.0, 3.0), bbox_m=EXTENT).content
    )
    assert not straight.costmap_cached
    assert max(abs(y - 3.05) for _, y in straight.path_m) < 1e-9


def test_static_map_keeps_no_dynamic_layer(client: SyncClient) -> None:
    result = PlanResponse.model_validate_json(plan(client, "lab", start=point(1.0, 5.0), goal=point(6.0, 5.0)).content)
    assert not result.dynamic_layer


# -- steering -------------------------------------------------------------------------------------


def clears_wall(heading_rad: float, x: float = 2.0, y: float = 3.0) -> bool:
    """Whether a ray from (x, y) along heading misses the wall x in [3.0, 3.2), y in [2.0, 4.0)."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    if c <= 0.0:
        return True
    y_at_wall = y + s * (3.0 - x) / c
    return not 2.0 - 0.2 <= y_at_wall <= 4.0 + 0.2


def steer_map(client: SyncClient, map_id: str, pose: tuple[float, float, float], target: tuple[float, float],
              **extra: object) -> httpx.Response:
    body = {"pose": {"x_m": pose[0], "y_m": pose[1], "yaw_rad": pose[2]}, "target": point(*target), **extra}
    return client.request("POST", f"/v1/maps/{map_id}/steer", json=body)


def test_map_steer_turns_away_from_a_wall_ahead(client: SyncClient) -> None:
    response = steer_map(client, "wall", (2.0, 3.0, 0.0), (6.0, 3.0))
    assert response.status_code == 200, response.text
    steer = SteerResponse.model_validate_json(response.content)
    assert len(steer.histogram_raw) == 72 and len(steer.histogram_smoothed) == 72
    assert steer.sector_rad == pytest.approx(math.radians(5.0)) and steer.vfh_resolution_m == pytest.approx(0.1)
    assert steer.target_sector == 0 and steer.histogram_smoothed[0] >= steer.threshold
    assert steer.heading_rad is not None and steer.mode in {"wide", "narrow"} and steer.reason is None
    assert clears_wall(steer.heading_rad)
    assert steer.valleys and all(steer.histogram_smoothed[k] < steer.threshold for k in range(*steer.valleys[0]))
    assert 0.0 <= steer.speed_factor <= 1.0
    assert (steer.pose_source, steer.map_id, steer.map_version) == ("request", "wall", 1)


def test_map_steer_heads_for_the_target_in_free_space(client: SyncClient) -> None:
    steer = SteerResponse.model_validate_json(steer_map(client, "wall", (2.0, 1.0, 0.0), (2.0, 0.4)).content)
    assert steer.mode == "free" and steer.heading_rad == pytest.approx(-math.pi / 2)
    assert steer.speed_factor == pytest.approx(1.0)


def test_map_steer_blocked_all_round(client: SyncClient) -> None:
    steer = SteerResponse.model_validate_json(steer_map(client, "boxed", (2.05, 3.05, 0.0), (6.0, 3.0)).content)
    assert steer.heading_rad is None and steer.mode == "blocked"
    assert steer.reason and "no valley" in steer.reason
    assert steer.speed_factor == 0.0 and steer.valleys == []


def test_map_steer_parameters(client: SyncClient) -> None:
    # A smaller robot: the walls 0.4 m away no longer close its sectors; a huge threshold: nothing blocks.
    small = {"threshold": 1e5, "robot_radius_m": 0.1, "stop_margin_m": 0.0}
    loose = SteerResponse.model_validate_json(
        steer_map(client, "boxed", (2.05, 3.05, 0.0), (6.0, 3.0), params=small).content
    )
    assert loose.threshold == 1e5 and loose.mode == "free" and not loose.masked_sectors
    problem = assert_problem(steer_map(client, "wall", (2.0, 3.0, 0.0), (6.0, 3.0), params={"window_cells": 32}),
                             422)
    assert problem.detail is not None and "window_cells must be odd" in problem.detail
    for extra in ({"params": {"n_sectors": 36}}, {"params": {"threshold": -1}}, {"window_m": 0.1}, {"speed": 1}):
        assert_problem(steer_map(client, "wall", (2.0, 3.0, 0.0), (6.0, 3.0), **extra), 422)
    raw = '{"pose": {"x_m": 2, "y_m": 3, "yaw_rad": NaN}, "target": {"x_m": 6, "y_m": 3}}'
    response = client.request("POST", "/v1/maps/wall/steer", content=raw, headers={"content-type": "application/json"})
    assert_problem(response, 422)
    assert_problem(steer_map(client, "nope", (2.0, 3.0, 0.0), (6.0, 3.0)), 404)


def test_robot_steer_uses_its_local_grid_at_its_last_pose(client: SyncClient, backend: PlanningBackend) -> None:
    response = client.request("POST", "/v1/robots/r1/steer", json={"target": point(6.0, 3.0)})
    assert response.status_code == 200, response.text
    steer = SteerResponse.model_validate_json(response.content)
    assert steer.pose_source == "last_pose" and (steer.pose.x_m, steer.pose.y_m) == (2.0, 3.0)
    assert steer.map_id == "lab" and steer.map_version is None
    assert backend.blurred_asked == [True]  # navigation reads the blurred (predictive) form, 10.4
    assert steer.heading_rad is not None and clears_wall(steer.heading_rad)
    # A last pose outside the window: the grid's anchor pose is used.
    backend.add_robot(robot_state("r1", (40.0, 40.0, 0.0)))
    steer = SteerResponse.model_validate_json(
        client.request("POST", "/v1/robots/r1/steer", json={"target": point(6.0, 3.0)}).content
    )
    assert steer.pose_source == "anchor_pose" and (steer.pose.x_m, steer.pose.y_m) == (1.5, 2.5)
    assert_problem(client.request("POST", "/v1/robots/r9/steer", json={"target": point(6.0, 3.0)}), 404)
    assert_problem(client.request("POST", "/v1/robots/r1/steer", json={"target": point(6.0, 3.0), "x": 1}), 422)


def test_map_steer_sees_the_dynamic_layer(client: SyncClient, backend: PlanningBackend) -> None:
    """The crowd of the "dyn" map (x in [3.5, 4.5), y in [2, 4)) is only in its dynamic layer."""
    steer = SteerResponse.model_validate_json(steer_map(client, "dyn", (2.5, 3.0, 0.0), (6.0, 3.0)).content)
    assert steer.heading_rad is not None and steer.mode in {"wide", "narrow"}
    c, s = math.cos(steer.heading_rad), math.sin(steer.heading_rad)
    assert c <= 0.0 or not 2.0 - 0.2 <= 3.0 + s * (3.5 - 2.5) / c <= 4.0 + 0.2
    backend.dynamic["dyn"] = np.zeros((60, 80), dtype=np.float32)
    steer = SteerResponse.model_validate_json(steer_map(client, "dyn", (2.5, 3.0, 0.0), (6.0, 3.0)).content)
    assert steer.mode == "free" and steer.heading_rad == pytest.approx(0.0)


def test_plans_beyond_the_concurrency_limit_are_503_planner_busy(backend: PlanningBackend) -> None:
    import contextlib

    app = create_app(ApiSettings(max_concurrent_plans=2), backend)
    body = {"start": point(1.0, 1.0), "goal": point(6.0, 1.0)}
    with open_client(app, raise_app_exceptions=False) as client:
        assert plan(client, "lab", **body).status_code == 200
        service = app.state.planning
        with contextlib.ExitStack() as held:
            for _ in range(2):  # two plans running (as a 4000 x 4000 search would be, for seconds)
                held.enter_context(service.slot())
            busy = plan(client, "lab", **body)
            problem = assert_problem(busy, 503)
            assert problem.type == "urn:sonarmap:problem:planner-busy" and busy.headers["retry-after"] == "1"
            costmap = client.request("GET", "/v1/maps/split/costmap?format=npy")  # an uncached build too
            assert assert_problem(costmap, 503).type == "urn:sonarmap:problem:planner-busy"
        assert plan(client, "lab", **body).status_code == 200  # slots given back
        assert client.request("GET", "/v1/maps/split/costmap?format=npy").status_code == 200
