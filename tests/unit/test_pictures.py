"""The map PNGs as pictures: scale, legend, scale bar, axes, title, wide lines and neutral unknown, decoded
from what the API serves (create_app over an in-memory backend, through httpx's ASGI transport)."""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest

from schemas.api import Problem
from services.api.app import ApiSettings, create_app
from services.api.backend import Region
from services.api.cache import Bbox
from services.api.map_pictures import LINE_RGB
from services.api.memory_backend import MemoryBackend
from services.api.picture import NEUTRAL_RGB, ORIGIN_RGB, PictureOptions, nice_step
from services.runtime.errors import BadRequestError
from services.planning.costmap import PALETTE
from tests.asgi import SyncClient, open_client

RES_M = 0.1
H, W = 60, 80  # cells: 6 x 8 m from the origin (-1, -1)
ORIGIN_M = (-1.0, -1.0)
SEGMENT = {"x1_m": 0.0, "y1_m": 2.0, "x2_m": 5.0, "y2_m": 2.0}


def cells() -> np.ndarray:
    """Free inside a walled box (x in [0, 6), y in [0, 4)); the rest never observed (0.0: unknown)."""
    grid = np.zeros((H, W), dtype=np.float32)
    grid[10:50, 10:70] = -4.0
    grid[10:50, 10] = grid[10:50, 69] = 6.0
    grid[10, 10:70] = grid[49, 10:70] = 6.0
    grid[0, 0] = grid[H - 1, W - 1] = -1.0  # seen once: the map's bounds are the whole array
    return grid


class PictureBackend(MemoryBackend):
    """A MemoryBackend with one wall line and a dynamic layer."""

    def lines(self, map_id: str) -> tuple[list[dict[str, Any]], int]:
        _, version = super().lines(map_id)
        return [dict(SEGMENT)], version

    def read_dynamic(self, map_id: str, bbox_m: Bbox | None) -> Region:
        region = self.read_region(map_id, None)
        layer = np.zeros_like(region.log_odds)
        layer[20:25, 30:35] = 3.0
        return Region(map_id, layer, region.origin_x_m, region.origin_y_m, region.resolution_m, region.version)


@pytest.fixture(scope="module")
def client() -> Iterator[SyncClient]:
    backend = PictureBackend()
    backend.add_map("lab", cells(), ORIGIN_M, RES_M, version=5)
    with open_client(create_app(ApiSettings(), backend)) as sync_client:
        yield sync_client


def decode_png(png: bytes) -> np.ndarray:
    """(h, w) grey or (h, w, 3) RGB uint8 pixels of an 8-bit PNG with filter 0 on every row (the server's)."""
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, height, width, channels = 8, b"", 0, 0, 1
    while pos < len(png):
        (length,) = struct.unpack(">I", png[pos : pos + 4])
        kind, data = png[pos + 4 : pos + 8], png[pos + 8 : pos + 8 + length]
        if kind == b"IHDR":
            width, height, depth, colour = struct.unpack(">IIBB", data[:10])
            assert depth == 8 and colour in {0, 2}
            channels = 3 if colour == 2 else 1
        elif kind == b"IDAT":
            idat += data
        pos += 12 + length
    rows = np.frombuffer(zlib.decompress(idat), dtype=np.uint8).reshape(height, channels * width + 1)
    assert not rows[:, 0].any()
    pixels = rows[:, 1:]
    return pixels.reshape(height, width, 3) if channels == 3 else pixels.reshape(height, width)


def get_png(client: SyncClient, path: str, **params: object) -> tuple[np.ndarray, httpx.Response]:
    response = client.get(path, params=params)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "image/png"
    return decode_png(response.content), response


def has_colour(pixels: np.ndarray, rgb: tuple[int, int, int]) -> bool:
    return bool((pixels == np.array(rgb, dtype=np.uint8)).all(axis=2).any())


ROUTES = ("/v1/maps/lab/grid", "/v1/maps/lab/lines?format=png", "/v1/maps/lab/costmap", "/v1/maps/lab/dynamic")


@pytest.mark.parametrize("route", ROUTES)
def test_scale_multiplies_the_size_and_keeps_the_cells(client: SyncClient, route: str) -> None:
    path, _, query = route.partition("?")
    params = dict(p.split("=") for p in query.split("&")) if query else {}
    plain, _ = get_png(client, path, **params)
    assert plain.shape[:2] == (H, W)
    scaled, _ = get_png(client, path, **params, scale=3)
    assert scaled.shape[:2] == (3 * H, 3 * W)
    if "lines" not in route:  # lines are drawn after scaling, wider than one cell
        np.testing.assert_array_equal(scaled[::3, ::3], plain)


@pytest.mark.parametrize("route", ROUTES)
@pytest.mark.parametrize("scale", ["0", "17", "2.5", "x"])
def test_a_bad_scale_is_a_422_problem(client: SyncClient, route: str, scale: str) -> None:
    path, _, query = route.partition("?")
    response = client.get(path + "?" + "&".join(p for p in (query, f"scale={scale}") if p))
    assert response.status_code == 422 and response.headers["content-type"] == "application/problem+json"
    assert Problem.model_validate_json(response.content).status == 422


def test_a_picture_too_large_is_refused_before_it_is_drawn() -> None:
    from services.api.map_pictures import grid_png

    huge = Region("big", np.zeros((4000, 4000), np.float32), 0.0, 0.0, 0.05, 1)
    with pytest.raises(BadRequestError, match="pixels"):
        grid_png(huge, PictureOptions(scale=2))


def test_unknown_is_neutral_in_the_grid_and_in_the_costmap(client: SyncClient) -> None:
    grid, _ = get_png(client, "/v1/maps/lab/grid")
    assert grid[0, 0] == NEUTRAL_RGB[0] and grid[H - 5, 40] == NEUTRAL_RGB[0]  # image row 0 = highest y
    cost, _ = get_png(client, "/v1/maps/lab/costmap", unknown="penalise")
    # The unknown cells far from any wall: neutral grey, not the palette's colour of their penalty cost.
    far = cost[:3, :3].reshape(-1, 3)
    assert (far == np.array(NEUTRAL_RGB)).all()
    assert not has_colour(cost[:3, :], tuple(int(v) for v in PALETTE[128]))  # type: ignore[arg-type]
    assert tuple(cost[H - 30, 40]) == (255, 255, 255)  # free inside the box: free colour


def test_the_costmap_npy_can_mark_unknown_cells_for_displays(client: SyncClient) -> None:
    import io

    def costs(**params: object) -> np.ndarray:
        response = client.get("/v1/maps/lab/costmap", params={"format": "npy", "unknown": "penalise", **params})
        assert response.status_code == 200, response.text
        return np.load(io.BytesIO(response.content))

    plain, marked = costs(), costs(mark_unknown="true")
    assert plain[H - 1, 1] == 128 and marked[H - 1, 1] == 255  # the penalty cost; no information
    assert plain[30, 40] == marked[30, 40] == 0  # free stays free
    assert (marked[plain >= 253] == plain[plain >= 253]).all()  # inscribed and lethal as they are


@pytest.mark.parametrize("route", ROUTES)
def test_legend_scalebar_axes_and_title_are_drawn_on_margins(client: SyncClient, route: str) -> None:
    path, _, query = route.partition("?")
    params = dict(p.split("=") for p in query.split("&")) if query else {}
    plain, _ = get_png(client, path, **params, scale=2)
    legend, resp = get_png(client, path, **params, scale=2, legend="true")
    assert legend.ndim == 3 and legend.shape[1] > plain.shape[1] + 60
    # Grid and costmap pictures without a title are cached and revalidated; lines and dynamic never are.
    assert bool(resp.headers.get("etag")) == (route.endswith(("grid", "costmap")))
    # The legend column right of the map holds swatches framed in ink.
    right = legend[:, 2 * W + 8 :]
    assert (right < 40).all(axis=2).sum() > 40 and (right != 255).any()
    full, resp = get_png(client, path, **params, scale=2, legend="true", scalebar="true", title="true")
    assert full.shape[0] > plain.shape[0] + 30 and resp.headers["cache-control"] == "no-store"
    assert "etag" not in resp.headers  # the title shows the time: not cacheable
    # The map's own pixels are inside, unchanged (lines excepted: drawn on top).
    if "lines" not in route:
        colour = plain if plain.ndim == 3 else np.repeat(plain[:, :, None], 3, axis=2)
        spots = [(r, c) for r in range(full.shape[0] - 2 * H + 1) for c in range(0, 40)
                 if np.array_equal(full[r : r + 2 * H, c : c + 2 * W], colour)]
        assert len(spots) == 1
    # The title band (top) and the scale bar (bottom) carry ink.
    assert (full[:12] < 60).any() and (full[-30:] < 60).any()
    # Axes: labels left and below, and the origin's axes (x = 0 and y = 0, 1 m in from the lower-left
    # corner) dotted across the map.
    axes, _ = get_png(client, path, **params, scale=2, axes="true")
    assert (axes[:, :10] < 60).any() and (axes[-12:] < 60).any()
    blue = (axes == np.array(ORIGIN_RGB, dtype=np.uint8)).all(axis=2)
    cols, rows = np.flatnonzero(blue.sum(axis=0) > H // 2), np.flatnonzero(blue.sum(axis=1) > W // 2)
    assert len(cols) == 1 and len(rows) == 1
    left, top = cols[0] - 2 * 10, rows[0] - 2 * (H - 10) + 1  # map corner from x = 0 (10 cells in) and y = 0
    assert 0 < left < 40 and 0 < top < 20


def test_lines_are_thick_and_in_the_legend(client: SyncClient) -> None:
    for scale in (1, 4):
        pixels, _ = get_png(client, "/v1/maps/lab/lines", format="png", scale=scale)
        red = (pixels == np.array(LINE_RGB, dtype=np.uint8)).all(axis=2)
        column = red[:, pixels.shape[1] // 2]  # across the horizontal segment at y = 2 m
        assert column.sum() >= max(3, 2 * scale + 1), column.sum()
        row = scale * (H - 1 - 30)  # image row of y = 2 m (cell row 30 from the bottom)
        assert abs(int(np.flatnonzero(column).mean()) - row) <= scale + 2
    legend, _ = get_png(client, "/v1/maps/lab/lines", format="png", legend="true")
    assert has_colour(legend[:, W:], LINE_RGB)


def test_decorated_grid_revalidates_and_differs_from_plain(client: SyncClient) -> None:
    first = client.get("/v1/maps/lab/grid", params={"scale": 2, "axes": "true"})
    plain = client.get("/v1/maps/lab/grid")
    assert first.headers["etag"] != plain.headers["etag"]
    again = client.get("/v1/maps/lab/grid", params={"scale": 2, "axes": "true"},
                       headers={"If-None-Match": first.headers["etag"]})
    assert again.status_code == 304


def test_nice_steps() -> None:
    assert [nice_step(v) for v in (0.07, 0.3, 1.0, 1.2, 3.0, 7.0, 40.0)] == [0.1, 0.5, 1.0, 2.0, 5.0, 10.0, 50.0]
