"""Versioned tiles and the change stream: how a planner or a browser follows a map without re-downloading it.

- ``GET /v1/maps/{map_id}/tiles/{tx}/{ty}?format=npy|png``: one global tile (T x T cells, the map's
  lattice: tile (tx, ty) holds cells [tx T, (tx + 1) T) x [ty T, (ty + 1) T)), with a strong ETag
  from the tile's version and 304 on If-None-Match.
- ``GET /v1/maps/{map_id}/updates``: server-sent events. Each ``tiles`` event carries the map
  version as its id and the tiles it changed; a client resumes with ``Last-Event-ID`` (or
  ``?since=``) and gets every missed change, or a ``resync`` event when the change log no longer
  reaches back that far. Without either, the stream opens with a ``snapshot`` event listing every
  tile and its version.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import AsyncIterator
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Header, Path, Query, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response, StreamingResponse

from schemas.api import Problem
from services.api import render
from services.api.backend import MapBackend, Region, TileData
from services.api.deps import BackendDep, MapIdPath
from services.api.routes_maps import CACHE_CONTROL, if_none_match
from services.runtime.errors import BadRequestError, NotFoundError

router = APIRouter(prefix="/v1/maps", tags=["tiles"])

_PROBLEMS: dict[int | str, dict[str, Any]] = {
    404: {"model": Problem, "description": "unknown map, or a tile never written"},
    422: {"model": Problem, "description": "bad tile index, format or stream parameter"},
    503: {"model": Problem, "description": "backend unavailable"},
}
TileIndex = Annotated[int, Path(ge=-(1 << 40), le=1 << 40, description="tile index")]
# How often a stream looks for new changes, and sends a keep-alive comment when there are none.
POLL_S = 0.1
KEEPALIVE_S = 15.0
MAX_STREAM_S = 24 * 3600.0


def _tile_region(tile: TileData) -> Region:
    assert tile.log_odds is not None
    t, res = tile.tile_cells, tile.resolution_m
    return Region(tile.map_id, tile.log_odds, tile.tx * t * res, tile.ty * t * res, res, tile.version)


@router.get(
    "/{map_id}/tiles/{tx}/{ty}",
    response_class=Response,
    summary="One versioned tile as npy or png",
    responses={200: {"content": {"image/png": {}, "application/octet-stream": {}}},
               304: {"description": "If-None-Match matched"}, **_PROBLEMS},
)
async def get_tile(
    *,
    request: Request,
    map_id: MapIdPath,
    tx: TileIndex,
    ty: TileIndex,
    backend: BackendDep,
    fmt: Annotated[Literal["npy", "png"], Query(alias="format")] = "npy",
) -> Response:
    """npy: (T, T) float32 probabilities, row 0 at the lowest y; png: greyscale, +y up, as the grid route.
    Headers as the grid route (origin, resolution) plus X-Tile-Version."""
    tile = await run_in_threadpool(backend.read_tile, map_id, tx, ty)
    if tile.log_odds is None:
        msg = f"tile ({tx}, {ty}) of map {map_id!r} holds no data"
        raise NotFoundError(msg)
    etag = f'"t{tile.version}-{fmt}"'
    headers = {
        "ETag": etag, "Cache-Control": CACHE_CONTROL, "X-Tile-Version": str(tile.version),
        "X-Origin-X-M": repr(tile.tx * tile.tile_cells * tile.resolution_m),
        "X-Origin-Y-M": repr(tile.ty * tile.tile_cells * tile.resolution_m),
        "X-Resolution-M": repr(tile.resolution_m),
    }
    if if_none_match(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers=headers)
    region = _tile_region(tile)
    body = render.render_png(region) if fmt == "png" else render.render_npy(region)
    return Response(body, media_type="image/png" if fmt == "png" else "application/octet-stream", headers=headers)


def _event(kind: str, data: dict[str, object], event_id: int | None = None) -> bytes:
    head = f"id: {event_id}\n" if event_id is not None else ""
    return f"{head}event: {kind}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()


def _start_version(since: int | None, last_event_id: str | None) -> int | None:
    if last_event_id is not None:
        try:
            value = int(last_event_id)
        except ValueError:
            msg = "Last-Event-ID must be an integer map version"
            raise BadRequestError(msg) from None
        if value < 0:
            msg = "Last-Event-ID must be >= 0"
            raise BadRequestError(msg)
        return value
    return since


async def _stream(  # noqa: PLR0917 (one call site)
    request: Request, backend: MapBackend, map_id: str, start: int | None, max_events: int | None,
    max_s: float,
) -> AsyncIterator[bytes]:
    sent = 0
    deadline = time.monotonic() + max_s
    yield b"retry: 1000\n\n"
    if start is None:
        summary = await run_in_threadpool(backend.map_summary, map_id)
        batch = await run_in_threadpool(backend.changes_since, map_id, summary.version)
        versions = await run_in_threadpool(tile_versions, backend, map_id)
        start = batch.version
        yield _event("snapshot", {"map_id": map_id, "version": start, "tiles": versions}, start)
        sent += 1
    cursor = start
    last_beat = time.monotonic()
    while (max_events is None or sent < max_events) and time.monotonic() < deadline:
        if await request.is_disconnected():
            return
        batch = await run_in_threadpool(backend.changes_since, map_id, cursor)
        if not batch.complete:
            yield _event("resync", {"map_id": map_id, "version": batch.version,
                                    "reason": "the change log no longer reaches back to the asked version"},
                         batch.version)
            return
        for version, tiles in batch.records:
            yield _event("tiles", {"map_id": map_id, "version": version,
                                   "tiles": [{"tx": tx, "ty": ty} for tx, ty in tiles]}, version)
            cursor = version
            sent += 1
            if max_events is not None and sent >= max_events:
                return
        if time.monotonic() - last_beat > KEEPALIVE_S:
            yield b": keep-alive\n\n"
            last_beat = time.monotonic()
        await asyncio.sleep(POLL_S)


def tile_versions(backend: MapBackend, map_id: str) -> list[dict[str, int]]:
    """Every tile of the map and its version (from the summary's bounds and tile reads' versions)."""
    summary = backend.map_summary(map_id)
    b, t, res = summary.bounds, summary.tile_cells, summary.resolution_m
    if summary.tiles == 0:
        return []
    out = []
    tx0, tx1 = math.floor(b.x_min_m / res) // t, (math.ceil(b.x_max_m / res) - 1) // t
    ty0, ty1 = math.floor(b.y_min_m / res) // t, (math.ceil(b.y_max_m / res) - 1) // t
    for ty in range(ty0, ty1 + 1):
        for tx in range(tx0, tx1 + 1):
            bbox = (tx * t * res, ty * t * res, (tx + 1) * t * res, (ty + 1) * t * res)
            version = backend.region_version(map_id, bbox)
            if version:
                out.append({"tx": tx, "ty": ty, "version": version})
    return out


@router.get(
    "/{map_id}/updates",
    response_class=StreamingResponse,
    summary="Server-sent events of tile changes",
    responses={200: {"content": {"text/event-stream": {}}}, **_PROBLEMS},
)
async def updates(
    *,
    request: Request,
    map_id: MapIdPath,
    backend: BackendDep,
    since: Annotated[int | None, Query(ge=0, description="stream changes after this map version")] = None,
    last_event_id: Annotated[str | None, Header(max_length=32)] = None,
    max_events: Annotated[int | None, Query(ge=1, le=1_000_000, description="close after this many")] = None,
    max_s: Annotated[float, Query(gt=0, le=MAX_STREAM_S, description="close after this long")] = MAX_STREAM_S,
) -> StreamingResponse:
    backend.map_summary(map_id)  # 404 before the stream starts
    start = _start_version(since, last_event_id)
    headers = {"Cache-Control": "no-store", "X-Accel-Buffering": "no"}
    return StreamingResponse(_stream(request, backend, map_id, start, max_events, max_s),
                             media_type="text/event-stream", headers=headers)

