"""The REST API in-process: create_app over a MemoryBackend, driven through httpx's ASGI transport."""

from __future__ import annotations

import ast
import io
import json
import threading
import time
import zipfile
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from schemas.api import Health, IngestCounts, MapList, MapSummary, PoseOut, Problem, RobotList, RobotState
from services.api import render
from services.api.app import ApiSettings, create_app
from services.api.cache import RenderCache, Rendered, RenderKey
from services.api.memory_backend import MemoryBackend

RES_M = 0.25
ORIGIN_M = (-4.0, -2.0)
PROBLEM_JSON = "application/problem+json"
LAB_STAMP_NS = 1_700_000_123_456_789_012  # the newest integrated scan's stamp

from tests.asgi import SyncClient, open_client  # noqa: E402


def robot(robot_id: str, map_id: str | None) -> RobotState:
    return RobotState(
        robot_id=robot_id,
        map_id=map_id,
        sensors=8,
        epoch=1,
        last_seq=41,
        acked_seq=40,
        last_stamp_ns=1_000,
        last_pose=PoseOut(x_m=1.0, y_m=2.0, yaw_rad=0.5),
        last_seen_unix_s=1.7e9,
        counts=IngestCounts(accepted=41, duplicates=1, refused={"stale": 2}),
    )


def lab_cells() -> np.ndarray:
    cells = np.zeros((40, 60), dtype=np.float32)
    cells[5:10, 5:50] = -3.0  # free corridor
    cells[30:32, 10:20] = 5.0  # a wall high up
    return cells


@pytest.fixture
def backend() -> MemoryBackend:
    memory = MemoryBackend()
    memory.add_map("lab", lab_cells(), ORIGIN_M, RES_M, version=7, last_stamp_ns=LAB_STAMP_NS)
    memory.add_map("empty", np.zeros((4, 4)), (0.0, 0.0), RES_M)
    memory.add_robot(robot("r1", "lab"))
    memory.add_robot(robot("r2", None))
    return memory


@pytest.fixture
def client(backend: MemoryBackend) -> Iterator[SyncClient]:
    with open_client(create_app(ApiSettings(max_body_bytes=1024), backend)) as sync_client:
        yield sync_client


def assert_problem(response: httpx.Response, status: int) -> Problem:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == PROBLEM_JSON
    problem = Problem.model_validate_json(response.content)
    assert problem.status == status
    return problem


# -- resources -------------------------------------------------------------------------------


def test_healthz(client: SyncClient) -> None:
    response = client.get("/healthz")
    assert response.status_code == 200
    health = Health.model_validate_json(response.content)
    assert (health.status, health.maps, health.robots) == ("ok", 2, 2)


def test_maps_list_and_summary(client: SyncClient) -> None:
    maps = MapList.model_validate_json(client.get("/v1/maps").content).maps
    assert [m.map_id for m in maps] == ["empty", "lab"]
    summary = MapSummary.model_validate_json(client.get("/v1/maps/lab").content)
    assert summary.version == 7 and summary.robots == ["r1"] and summary.resolution_m == RES_M
    bounds = summary.bounds
    assert (bounds.x_min_m, bounds.y_min_m, bounds.x_max_m, bounds.y_max_m) == (-2.75, -0.75, 8.5, 6.0)


def test_robots(client: SyncClient) -> None:
    robots = RobotList.model_validate_json(client.get("/v1/robots").content).robots
    assert [r.robot_id for r in robots] == ["r1", "r2"]
    state = RobotState.model_validate_json(client.get("/v1/robots/r1").content)
    assert state == robot("r1", "lab")


def test_grid_png_whole_map(client: SyncClient, backend: MemoryBackend) -> None:
    response = client.get("/v1/maps/lab/grid")
    assert response.status_code == 200
    assert response.headers["content-type"] == "image/png"
    assert response.content == render.render_png(backend.read_region("lab", None))


def test_grid_npy_with_bbox(client: SyncClient) -> None:
    response = client.get("/v1/maps/lab/grid", params={"format": "npy", "bbox": "0,0,2,1.5"})
    assert response.status_code == 200
    assert response.headers["content-type"] == "application/octet-stream"
    array = np.load(io.BytesIO(response.content), allow_pickle=False)
    assert array.dtype == np.float32 and array.shape == (6, 8)
    headers = response.headers
    assert float(headers["x-origin-x-m"]) == 0.0 and float(headers["x-origin-y-m"]) == 0.0
    assert float(headers["x-resolution-m"]) == RES_M and headers["x-map-version"] == "7"
    # bbox x 0..2 m is columns 16..24 of the array, y 0..1.5 m rows 8..14.
    expected = render.probabilities(lab_cells()[8:14, 16:24])
    np.testing.assert_array_equal(array, expected)


def test_grid_occupancy_grid(client: SyncClient) -> None:
    response = client.get("/v1/maps/lab/grid", params={"format": "occupancy_grid", "bbox": "-1,5.5,1.5,6"})
    assert response.status_code == 200
    assert response.headers["content-type"] == "application/json"
    grid = response.json()
    assert grid["header"]["frame_id"] == "map"
    assert (grid["info"]["width"], grid["info"]["height"]) == (10, 2)
    assert grid["info"]["origin"]["position"] == {"x": -1.0, "y": 5.5, "z": 0.0}
    expected = render.occupancy_values(lab_cells()[30:32, 12:22]).ravel().tolist()
    assert grid["data"] == expected and -1 in expected and 99 in expected
    # the map's time: its newest scan's stamp, in the header and as the load time
    stamp = {"sec": LAB_STAMP_NS // 10**9, "nanosec": LAB_STAMP_NS % 10**9}
    assert grid["header"]["stamp"] == stamp and grid["info"]["map_load_time"] == stamp
    assert client.get("/v1/maps/lab").json()["last_stamp_ns"] == LAB_STAMP_NS
    empty = client.get("/v1/maps/empty/grid", params={"format": "occupancy_grid"}).json()
    assert empty["header"]["stamp"] == {"sec": 0, "nanosec": 0}  # no scan yet


def test_nav2_export(client: SyncClient) -> None:
    response = client.get("/v1/maps/lab/export/nav2")
    assert response.status_code == 200
    assert response.headers["content-type"] == "application/zip"
    assert 'filename="lab-nav2.zip"' in response.headers["content-disposition"]
    with zipfile.ZipFile(io.BytesIO(response.content)) as archive:
        yaml_text = archive.read("map.yaml").decode()
        pgm = archive.read("map.pgm")
    assert "mode: trinary" in yaml_text and "origin: [-2.75, -0.75, 0.0]" in yaml_text
    assert pgm.startswith(b"P5\n45 27\n255\n")
    yaml_part = client.get("/v1/maps/lab/export/nav2", params={"part": "yaml"})
    assert yaml_part.headers["content-type"] == "application/yaml"
    assert yaml_part.text == yaml_text
    pgm_part = client.get("/v1/maps/lab/export/nav2", params={"part": "pgm"})
    assert pgm_part.headers["content-type"] == "image/x-portable-graymap"
    assert pgm_part.content == pgm


def test_empty_map(client: SyncClient) -> None:
    npy = client.get("/v1/maps/empty/grid", params={"format": "npy"})
    assert npy.status_code == 200
    assert np.load(io.BytesIO(npy.content)).shape == (0, 0)
    assert_problem(client.get("/v1/maps/empty/grid"), 422)
    assert_problem(client.get("/v1/maps/empty/export/nav2"), 422)
    # Outside the data every cell is unknown, which an image shows fine.
    png = client.get("/v1/maps/empty/grid", params={"bbox": "0,0,1,1"})
    assert png.status_code == 200


def test_openapi_and_docs(client: SyncClient) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    for path in (
        "/healthz",
        "/v1/maps",
        "/v1/maps/{map_id}",
        "/v1/maps/{map_id}/grid",
        "/v1/maps/{map_id}/export/nav2",
        "/v1/robots",
        "/v1/robots/{robot_id}",
    ):
        assert path in paths
    assert client.get("/docs").status_code == 200


# -- ETag, 304 and the render cache ----------------------------------------------------------


@pytest.mark.parametrize(
    "url",
    [
        "/v1/maps/lab/grid",
        "/v1/maps/lab/grid?format=npy",
        "/v1/maps/lab/grid?format=occupancy_grid&bbox=0,0,1,1",
        "/v1/maps/lab/export/nav2",
        "/v1/maps/lab/export/nav2?part=pgm",
        "/v1/maps/lab",
        "/v1/maps",
    ],
)
def test_etag_and_304(client: SyncClient, url: str) -> None:
    first = client.get(url)
    etag = first.headers["etag"]
    assert etag.startswith('"') and etag.endswith('"')  # strong
    assert first.headers["cache-control"] == "no-cache"
    for header in (etag, f"W/{etag}", f'"other", {etag}', "*"):
        again = client.get(url, headers={"If-None-Match": header})
        assert again.status_code == 304
        assert again.content == b""
        assert again.headers["etag"] == etag
    assert client.get(url, headers={"If-None-Match": '"other"'}).status_code == 200


def test_etag_differs_by_format_bbox_and_version(client: SyncClient, backend: MemoryBackend) -> None:
    urls = ["/v1/maps/lab/grid", "/v1/maps/lab/grid?format=npy", "/v1/maps/lab/grid?bbox=0,0,1,1"]
    tags = [client.get(url).headers["etag"] for url in urls]
    assert len(set(tags)) == 3
    backend.set_version("lab", 8)
    stale = client.get(urls[0], headers={"If-None-Match": tags[0]})
    assert stale.status_code == 200
    assert stale.headers["etag"] != tags[0] and stale.headers["x-map-version"] == "8"


def test_repeated_requests_hit_the_cache(backend: MemoryBackend) -> None:
    app = create_app(ApiSettings(), backend)
    with open_client(app) as sync_client:
        bodies = {sync_client.get("/v1/maps/lab/grid?bbox=0,0,4,4").content for _ in range(5)}
    stats = app.state.render_cache.stats()
    assert len(bodies) == 1
    assert (stats.misses, stats.hits) == (1, 4)


def rendered(body: bytes, version: int = 1) -> Rendered:
    return Rendered(body, "application/octet-stream", version)


def test_render_cache_lru_bounds() -> None:
    cache = RenderCache(max_entries=2, max_bytes=10)
    keys = [RenderKey("m", 1, "png", None), RenderKey("m", 1, "npy", None), RenderKey("m", 2, "png", None)]
    cache.put(keys[0], rendered(b"aaaa"))
    cache.put(keys[1], rendered(b"bbbb"))
    assert cache.get(keys[0]) is not None  # now most recent
    cache.put(keys[2], rendered(b"cccc"))
    assert cache.get(keys[1]) is None and cache.get(keys[0]) is not None
    cache.put(keys[1], rendered(b"d" * 8))  # byte bound evicts both others
    assert cache.stats().entries == 1 and cache.stats().bytes == 8
    cache.put(keys[0], rendered(b"e" * 11))  # larger than the whole budget: not kept
    assert cache.get(keys[0]) is None


def test_render_cache_renders_once_under_concurrency() -> None:
    cache = RenderCache(max_entries=8, max_bytes=1 << 20)
    key = RenderKey("m", 1, "png", None)
    calls = []

    def slow_render() -> Rendered:
        calls.append(1)
        time.sleep(0.05)
        return rendered(b"png")

    results: list[Rendered] = []
    threads = [
        threading.Thread(target=lambda: results.append(cache.get_or_render(key, slow_render)))
        for _ in range(8)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(calls) == 1 and len(results) == 8 and all(r.body == b"png" for r in results)


def test_render_cache_stores_under_the_version_rendered() -> None:
    cache = RenderCache(max_entries=8, max_bytes=1 << 20)
    cache.get_or_render(RenderKey("m", 1, "png", None), lambda: rendered(b"v2", version=2))
    assert cache.get(RenderKey("m", 2, "png", None)) is not None


# -- client mistakes: always a 4xx problem, never a 500 ----------------------------------------

BAD_BBOXES = [
    "1,2,3",
    "1,2,3,4,5",
    "a,b,c,d",
    "nan,0,1,1",
    "0,0,inf,1",
    "0,0,1,-infinity",
    "2,0,1,1",  # inverted x
    "0,2,1,1",  # inverted y
    "0,0,0,1",  # zero width
    "",
    ",,,",
    "1e400,0,1e401,1",
    "-1e308,-1e308,1e308,1e308",
    "0,0,100000,100000",
    "1" * 300,
]


@pytest.mark.parametrize("bbox", BAD_BBOXES)
@pytest.mark.parametrize("path", ["/v1/maps/lab/grid", "/v1/maps/lab/export/nav2"])
def test_bad_bbox_is_422(client: SyncClient, path: str, bbox: str) -> None:
    problem = assert_problem(client.get(path, params={"bbox": bbox}), 422)
    assert "nan" not in (problem.detail or "").lower()


@pytest.mark.parametrize(
    ("url", "status"),
    [
        ("/v1/maps/lab/grid?format=gif", 422),
        ("/v1/maps/lab/grid?format=", 422),
        ("/v1/maps/lab/export/nav2?part=tiff", 422),
        ("/v1/maps/nope", 404),
        ("/v1/maps/nope/grid", 404),
        ("/v1/maps/nope/grid?format=npy&bbox=0,0,1,1", 404),
        ("/v1/maps/nope/export/nav2", 404),
        ("/v1/robots/nope", 404),
        ("/v1/maps/bad*id", 422),
        ("/v1/robots/.hidden", 422),
        ("/v1/nothing", 404),
    ],
)
def test_client_mistakes(client: SyncClient, url: str, status: int) -> None:
    assert_problem(client.get(url), status)


def test_wrong_method_is_405_problem(client: SyncClient) -> None:
    assert_problem(client.request("POST", "/v1/maps"), 405)


def test_unavailable_is_503(client: SyncClient, backend: MemoryBackend) -> None:
    backend.set_unavailable("mapper not answering")
    for url in ("/healthz", "/v1/maps", "/v1/maps/lab/grid", "/v1/robots"):
        response = client.get(url)
        assert_problem(response, 503)
        assert response.headers["retry-after"] == "1"


class _BrokenBackend(MemoryBackend):
    def list_robots(self) -> list[RobotState]:
        msg = "secret internals"
        raise RuntimeError(msg)


def test_unexpected_error_is_500_without_internals(caplog: pytest.LogCaptureFixture) -> None:
    app = create_app(ApiSettings(), _BrokenBackend())
    with open_client(app, raise_app_exceptions=False) as sync_client:
        response = sync_client.get("/v1/robots")
    problem = assert_problem(response, 500)
    assert "secret" not in response.text and problem.title == "Internal Server Error"
    assert any("unhandled error" in record.message for record in caplog.records)


# -- request bodies ------------------------------------------------------------------------------


def test_body_over_limit_is_413(client: SyncClient) -> None:
    assert_problem(client.request("POST", "/v1/maps", content=b"x" * 2048), 413)
    assert_problem(client.request("GET", "/healthz", content=b"x" * 2048), 413)
    # Declared far over the limit: refused before reading, and the connection is not reused.
    response = client.request("POST", "/v1/maps", content=b"x" * 4096)
    assert_problem(response, 413)
    assert response.headers["connection"] == "close"


def test_chunked_body_over_limit_is_413(client: SyncClient) -> None:
    async def chunks() -> AsyncIterator[bytes]:
        for _ in range(8):
            yield b"y" * 200

    response = client.request("POST", "/v1/maps", content=chunks())
    assert_problem(response, 413)


def test_body_under_limit_reaches_the_app(client: SyncClient) -> None:
    assert client.request("GET", "/healthz", content=b"x" * 512).status_code == 200
    assert_problem(client.request("POST", "/v1/maps", content=b"x" * 512), 405)


# -- CORS --------------------------------------------------------------------------------------


def test_cors_off_by_default(client: SyncClient) -> None:
    response = client.get("/healthz", headers={"Origin": "http://viewer.example"})
    assert "access-control-allow-origin" not in response.headers


def test_cors_when_configured(backend: MemoryBackend) -> None:
    app = create_app(ApiSettings(cors_origins=("http://viewer.example",)), backend)
    with open_client(app) as sync_client:
        response = sync_client.get("/v1/maps/lab/grid", headers={"Origin": "http://viewer.example"})
    assert response.headers["access-control-allow-origin"] == "http://viewer.example"
    assert "etag" in response.headers["access-control-expose-headers"].lower()


# -- layering ----------------------------------------------------------------------------------


def test_planner_client_does_not_import_services() -> None:
    source = Path(__file__).resolve().parents[2] / "clients" / "planner.py"
    tree = ast.parse(source.read_text())
    modules = [alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names]
    modules += [node.module or "" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)]
    assert not [m for m in modules if m == "services" or m.startswith("services.")]


def test_problem_bodies_are_json_even_for_nan_input(client: SyncClient) -> None:
    response = client.get("/v1/maps/lab/grid", params={"bbox": "NaN,NaN,NaN,NaN", "format": "npy"})
    assert_problem(response, 422)
    json.loads(response.content)
