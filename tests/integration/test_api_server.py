"""A real uvicorn server on an ephemeral loopback port, queried through clients/planner.py."""

from __future__ import annotations

import http.client
import io
import threading
import time
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import pytest
import uvicorn

from clients.planner import ApiError, PlannerClient
from schemas.api import IngestCounts, RobotState
from services.api.app import ApiSettings, create_app
from services.api.memory_backend import MemoryBackend

pytestmark = pytest.mark.integration

RES_M = 0.5


@dataclass
class Served:
    backend: MemoryBackend
    port: int

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"


@pytest.fixture(scope="module")
def served() -> Iterator[Served]:
    backend = MemoryBackend()
    cells = np.zeros((20, 30), dtype=np.float32)
    cells[15:18, 2:10] = 6.0
    cells[2:5, 2:28] = -4.0
    backend.add_map("yard", cells, (-5.0, -5.0), RES_M, version=3)
    backend.add_robot(
        RobotState(
            robot_id="r1",
            map_id="yard",
            sensors=8,
            epoch=None,
            last_seq=None,
            acked_seq=None,
            last_stamp_ns=None,
            last_pose=None,
            last_seen_unix_s=None,
            counts=IngestCounts(),
        )
    )
    app = create_app(ApiSettings(max_body_bytes=4096), backend)
    config = uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning", lifespan="off", ws="none")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="uvicorn-test", daemon=True)
    thread.start()
    deadline = time.monotonic() + 10.0
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield Served(backend, port)
    finally:
        server.should_exit = True
        thread.join(timeout=10.0)
        assert not thread.is_alive()


@pytest.fixture
def client(served: Served) -> PlannerClient:
    return PlannerClient(served.url, timeout_s=5.0)


def test_resources(client: PlannerClient) -> None:
    assert client.health().status == "ok"
    assert [m.map_id for m in client.maps()] == ["yard"]
    assert client.map("yard").version == 3
    assert [r.robot_id for r in client.robots()] == ["r1"]
    assert client.robot("r1").map_id == "yard"


def test_grid_npy_revalidates(client: PlannerClient, served: Served) -> None:
    grid = client.grid_npy("yard", bbox=(-4.0, -4.0, 0.0, 2.0))
    assert grid.probabilities.shape == (12, 8) and grid.probabilities.dtype == np.float32
    assert (grid.origin_x_m, grid.origin_y_m, grid.resolution_m, grid.version) == (-4.0, -4.0, RES_M, 3)
    again = client.grid_npy("yard", bbox=(-4.0, -4.0, 0.0, 2.0))
    assert again is grid  # 304: the kept array
    whole = client.grid_npy("yard")
    assert whole.probabilities.shape == (16, 26)
    served.backend.set_version("yard", 4)
    try:
        newer = client.grid_npy("yard", bbox=(-4.0, -4.0, 0.0, 2.0))
        assert newer is not grid and newer.version == 4
        np.testing.assert_array_equal(newer.probabilities, grid.probabilities)
    finally:
        served.backend.set_version("yard", 3)


def test_png_occupancy_grid_and_export(client: PlannerClient) -> None:
    assert client.grid_png("yard", (0.0, 0.0, 5.0, 5.0)).startswith(b"\x89PNG\r\n\x1a\n")
    grid = client.occupancy_grid("yard", (-5.0, -5.0, 10.0, 5.0))
    assert (grid["info"]["width"], grid["info"]["height"]) == (30, 20)
    assert grid["data"][0] == -1 and grid["data"][2 * 30 + 2] == round(100 / (1 + np.exp(4.0)))
    with zipfile.ZipFile(io.BytesIO(client.nav2_export("yard"))) as archive:
        assert sorted(archive.namelist()) == ["map.pgm", "map.yaml"]


@pytest.mark.parametrize(
    ("call", "status"),
    [
        (lambda c: c.map("nope"), 404),
        (lambda c: c.robot("nope"), 404),
        (lambda c: c.grid_npy("yard", bbox=(1.0, 0.0, 0.0, 1.0)), 422),
        (lambda c: c.grid_png("yard", (float("nan"), 0.0, 1.0, 1.0)), 422),
        (lambda c: c.occupancy_grid("yard", (0.0, 0.0, float("inf"), 1.0)), 422),
    ],
)
def test_errors_raise_api_error(
    client: PlannerClient, call: Callable[[PlannerClient], object], status: int
) -> None:
    with pytest.raises(ApiError) as caught:
        call(client)
    assert caught.value.status == status
    assert caught.value.problem["status"] == status and caught.value.problem["title"]


def test_chunked_body_over_limit_is_413(served: Served) -> None:
    connection = http.client.HTTPConnection("127.0.0.1", served.port, timeout=5.0)
    try:
        chunks = (b"z" * 1024 for _ in range(8))
        connection.request("POST", "/v1/maps", body=chunks, encode_chunked=True)
        response = connection.getresponse()
        assert response.status == 413
        assert response.getheader("content-type") == "application/problem+json"
        response.read()
    finally:
        connection.close()
