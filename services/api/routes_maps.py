"""Routes of /v1/maps: summaries, grids (png | npy | occupancy_grid) and the Nav2 export.

Map responses carry a strong ETag and ``Cache-Control: no-cache``: clients revalidate with
If-None-Match and get a 304 while the map version is unchanged. Grid bodies are rendered in the
threadpool (plain ``def`` routes) and cached by (map_id, version, format, bbox), so repeated
requests for an unchanged map cost no encoding.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import replace
from functools import partial
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from schemas.api import ContributionChange, Contributions, MapList, MapSummary, Problem
from services.api import render
from services.api.backend import MAX_REGION_CELLS, MapBackend, Region
from services.api.cache import Bbox, RenderCache, Rendered, RenderKey
from services.api.deps import BackendDep, BboxDep, MapIdPath, PictureDep, RenderCacheDep, RobotIdPath
from services.api.map_pictures import dynamic_png, grid_png, title_text
from services.api.picture import PictureOptions
from services.runtime.errors import BadRequestError, RegionTooLargeError

router = APIRouter(prefix="/v1/maps", tags=["maps"])

GridFormat = Literal["png", "npy", "occupancy_grid"]
Nav2Part = Literal["zip", "yaml", "pgm"]

CACHE_CONTROL = "no-cache"
_RES_HELP = "rebuild the map at this cell size in metres (default: the map's own)"
_JSON = "application/json"
_PROBLEMS: dict[int | str, dict[str, Any]] = {
    404: {"model": Problem, "description": "unknown map"},
    422: {"model": Problem, "description": "bad bbox, format or part; region too large or empty"},
    503: {"model": Problem, "description": "backend unavailable"},
}
_NOT_MODIFIED: dict[int | str, dict[str, Any]] = {304: {"description": "If-None-Match matched"}}


def etag_of(key: RenderKey) -> str:
    """Strong ETag of one rendering of one map version (the version is kept readable)."""
    digest = hashlib.blake2b(repr(key).encode(), digest_size=12).hexdigest()
    return f'"v{key.version}-{digest}"'


def _content_etag(body: bytes) -> str:
    return f'"{hashlib.blake2b(body, digest_size=12).hexdigest()}"'


def if_none_match(header: str | None, etag: str) -> bool:
    """RFC 9110 If-None-Match, which compares weakly: W/"x" matches "x"."""
    if not header:
        return False
    for candidate in header.split(","):
        tag = candidate.strip()
        if tag == "*" or tag.removeprefix("W/") == etag:
            return True
    return False


def _conditional(
    request: Request, body: bytes, media_type: str, etag: str, extra: dict[str, str]
) -> Response:
    headers = {"ETag": etag, "Cache-Control": CACHE_CONTROL, **extra}
    if if_none_match(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers=headers)
    return Response(content=body, media_type=media_type, headers=headers)


def _check_region_size(bbox: Bbox, resolution_m: float) -> None:
    # A bbox of w x h metres covers at least (w / s) * (h / s) cells; refusing above the limit here
    # means absurd boxes (1e300 m) never reach the backend's integer cell arithmetic.
    if resolution_m <= 0.0:
        return
    cells = ((bbox[2] - bbox[0]) / resolution_m) * ((bbox[3] - bbox[1]) / resolution_m)
    if cells > MAX_REGION_CELLS:
        msg = f"bbox covers more than {MAX_REGION_CELLS} cells; ask for a smaller one"
        raise RegionTooLargeError(msg)


def _region_headers(region: Region) -> tuple[tuple[str, str], ...]:
    return (
        ("X-Origin-X-M", repr(float(region.origin_x_m))),
        ("X-Origin-Y-M", repr(float(region.origin_y_m))),
        ("X-Resolution-M", repr(float(region.resolution_m))),
        ("X-Map-Version", str(region.version)),
    )


def _nonempty(region: Region) -> Region:
    if region.log_odds.size == 0:
        msg = "the region has no cells (the map holds no data yet, or bbox is empty)"
        raise BadRequestError(msg)
    return region


# format key -> (encoder, media type, Content-Disposition filename or None)
_ENCODERS: dict[str, tuple[Callable[[Region], bytes], str, str | None]] = {
    "png": (lambda r: render.render_png(_nonempty(r)), "image/png", None),
    "npy": (render.render_npy, "application/octet-stream", None),
    "occupancy_grid": (render.render_occupancy_grid, _JSON, None),
    "nav2-zip": (lambda r: render.render_nav2_zip(_nonempty(r)), "application/zip", "{map_id}-nav2.zip"),
    "nav2-yaml": (render.render_nav2_yaml, "application/yaml", "map.yaml"),
    "nav2-pgm": (lambda r: render.render_pgm(_nonempty(r)), "image/x-portable-graymap", "map.pgm"),
}


def _encode(backend: MapBackend, fmt: str, encode: Callable[[Region], bytes], region: Region) -> bytes:
    """The region's bytes; an OccupancyGrid is stamped with the map's time, read just after the region (so
    it covers every scan in it), and cached with it: the same region version keeps the same bytes."""
    if fmt == "occupancy_grid":
        return render.render_occupancy_grid(region, backend.map_summary(region.map_id).last_stamp_ns)
    return encode(region)


async def _serve(
    request: Request,
    *,
    backend: MapBackend,
    cache: RenderCache,
    map_id: str,
    fmt: str,
    bbox: Bbox | None,
    picture: PictureOptions | None = None,
) -> Response:
    """Answer from the cache on the event loop; only a miss goes to the threadpool to render.

    The backend's summary and region_version are lock-protected reads of a few fields, cheap enough
    for the loop; reading and encoding a region is not. A png ``picture`` (scale, decorations) is cached
    under its own format key; one with a title (it shows the time) is rendered per request.
    """
    summary = backend.map_summary(map_id)
    if bbox is not None:
        _check_region_size(bbox, summary.resolution_m)
    encode, media_type, filename = _ENCODERS[fmt]
    if picture is not None and not picture.plain:
        if picture.title:
            region = await run_in_threadpool(backend.read_region, map_id, bbox)
            title = title_text(map_id, region.version, "grid")
            body = await run_in_threadpool(grid_png, region, picture, title)
            return Response(body, media_type=media_type, headers={"Cache-Control": "no-store",
                                                                  **dict(_region_headers(region))})
        fmt = f"{fmt}-{picture.key()}"
        encode = partial(grid_png, options=picture)
    key = RenderKey(map_id, backend.region_version(map_id, bbox), fmt, bbox)
    if if_none_match(request.headers.get("if-none-match"), etag_of(key)):
        return Response(status_code=304, headers={"ETag": etag_of(key), "Cache-Control": CACHE_CONTROL})

    def produce() -> Rendered:
        region = backend.read_region(map_id, bbox)
        headers = _region_headers(region)
        if filename is not None:
            disposition = f'attachment; filename="{filename.format(map_id=map_id)}"'
            headers = (*headers, ("Content-Disposition", disposition))
        return Rendered(_encode(backend, fmt, encode, region), media_type, region.version, headers)

    rendered = cache.get(key)
    if rendered is None:
        rendered = await run_in_threadpool(cache.get_or_render, key, produce)
    etag = etag_of(replace(key, version=rendered.version))
    return _conditional(request, rendered.body, rendered.media_type, etag, dict(rendered.headers))


@router.get("", response_model=MapList, summary="List maps")
def list_maps(request: Request, backend: BackendDep) -> Response:
    body = MapList(maps=backend.list_maps()).model_dump_json().encode()
    return _conditional(request, body, _JSON, _content_etag(body), {})


@router.get(
    "/{map_id}", response_model=MapSummary, responses={**_NOT_MODIFIED, **_PROBLEMS}, summary="One map"
)
def get_map(request: Request, map_id: MapIdPath, backend: BackendDep) -> Response:
    body = backend.map_summary(map_id).model_dump_json().encode()
    return _conditional(request, body, _JSON, _content_etag(body), {})


@router.get(
    "/{map_id}/grid",
    response_class=Response,
    summary="A map region as png, npy or occupancy_grid",
    responses={
        200: {
            "description": "the region in the asked format",
            "content": {"image/png": {}, "application/octet-stream": {}, _JSON: {}},
        },
        **_NOT_MODIFIED,
        **_PROBLEMS,
    },
)
async def get_grid(
    *,
    request: Request,
    map_id: MapIdPath,
    backend: BackendDep,
    cache: RenderCacheDep,
    bbox: BboxDep,
    fmt: Annotated[GridFormat, Query(alias="format")] = "png",
    resolution_m: Annotated[float | None, Query(gt=0, le=100, description=_RES_HELP)] = None,
    picture: PictureDep,
) -> Response:
    """Cells intersecting bbox (default: the map's bounds).

    With **resolution_m** other than the map's, the map is rebuilt from the robots' stored contributions
    at that resolution (an integer multiple of the local cells; docs/algorithms.md §10.5) and served uncached.

    - **png**: 8-bit greyscale, +y up (top row = highest y), shade round(255 * (1 - p)), so
      occupied is dark; cells never observed (log-odds exactly 0) are 205. **scale** (1-16) draws each
      cell as scale x scale pixels; **legend**, **scalebar**, **axes** (metres, the origin's axes dotted
      blue) and **title** (map id, version, UTC time) add them on white margins round the map (RGB then).
      A picture with a title is not cached (it shows the time).
    - **npy**: `np.save` of (height, width) float32 probabilities p = 1 / (1 + exp(-L)), row 0 at the
      lowest y. Headers X-Origin-X-M, X-Origin-Y-M (lower-left corner of cell [0, 0]),
      X-Resolution-M, X-Map-Version.
    - **occupancy_grid**: JSON shaped like ROS nav_msgs/OccupancyGrid; data row-major from the
      origin cell, -1 unknown, else round(100 p). header.stamp (and info.map_load_time) is the map's time:
      the stamp of the newest scan integrated (the summary's last_stamp_ns; 0 before the first scan), as
      `sonarmap ros2-bridge` publishes it on /map.
    """
    if resolution_m is not None and resolution_m != backend.map_summary(map_id).resolution_m:
        if bbox is not None:
            _check_region_size(bbox, resolution_m)
        region = await run_in_threadpool(backend.read_region_at, map_id, resolution_m, bbox)
        encode, media_type, _ = _ENCODERS[fmt]
        if fmt == "png":
            title = title_text(map_id, region.version, f"grid at {resolution_m:g} m")
            body = await run_in_threadpool(grid_png, region, picture, title)
        else:
            body = await run_in_threadpool(_encode, backend, fmt, encode, region)
        return Response(body, media_type=media_type, headers={"Cache-Control": "no-store",
                                                              **dict(_region_headers(region))})
    return await _serve(request, backend=backend, cache=cache, map_id=map_id, fmt=fmt, bbox=bbox,
                        picture=picture if fmt == "png" else None)


@router.get(
    "/{map_id}/export/nav2",
    response_class=Response,
    summary="Nav2 map_server export (zip of map.yaml + map.pgm, or one part)",
    responses={
        200: {
            "description": "the export",
            "content": {"application/zip": {}, "application/yaml": {}, "image/x-portable-graymap": {}},
        },
        **_NOT_MODIFIED,
        **_PROBLEMS,
    },
)
async def export_nav2(
    *,
    request: Request,
    map_id: MapIdPath,
    backend: BackendDep,
    cache: RenderCacheDep,
    bbox: BboxDep,
    part: Annotated[Nav2Part, Query(description="zip (both files), yaml or pgm")] = "zip",
) -> Response:
    """Trinary map for nav2_map_server: map.pgm (P5, +y up, occupied 0, free 254, unknown 205) and
    map.yaml (mode trinary, occupied_thresh 0.65, free_thresh 0.196, origin at the lower-left pixel).
    """
    return await _serve(request, backend=backend, cache=cache, map_id=map_id, fmt=f"nav2-{part}", bbox=bbox)


@router.get(
    "/{map_id}/dynamic",
    response_class=Response,
    summary="The short-term dynamic layer (moving obstacles) as png or npy",
    responses={
        200: {"description": "the layer", "content": {"image/png": {}, "application/octet-stream": {}}},
        **_PROBLEMS,
    },
)
def get_dynamic(
    *,
    map_id: MapIdPath,
    backend: BackendDep,
    bbox: BboxDep,
    fmt: Annotated[Literal["png", "npy"], Query(alias="format")] = "png",
    picture: PictureDep,
) -> Response:
    """Moving obstacles seen recently (log-odds clamped to +-3.5, decaying with T_d = 30 s of scan time);
    never fused into the static map. Same encodings and png options as the grid route; served uncached (it
    decays)."""
    summary = backend.map_summary(map_id)
    if bbox is not None:
        _check_region_size(bbox, summary.resolution_m)
    region = backend.read_dynamic(map_id, bbox)
    if fmt == "png":
        body = dynamic_png(_nonempty(region), picture, title_text(map_id, region.version, "dynamic layer"))
    else:
        body = render.render_npy(region)
    media = "image/png" if fmt == "png" else "application/octet-stream"
    headers = {"Cache-Control": "no-store", **dict(_region_headers(region))}
    return Response(content=body, media_type=media, headers=headers)


@router.get("/{map_id}/contributions", response_model=Contributions, responses=_PROBLEMS,
            summary="The robots that contributed to a map, with their weights")
def get_contributions(map_id: MapIdPath, backend: BackendDep) -> Contributions:
    return Contributions(map_id=map_id, weights=backend.contributions(map_id))


@router.delete(
    "/{map_id}/contributions/{robot_id}", response_model=ContributionChange, responses=_PROBLEMS,
    summary="Remove (or down-weight) one robot's contribution to a map (admin)",
)
def delete_contribution(
    map_id: MapIdPath,
    robot_id: RobotIdPath,
    backend: BackendDep,
    weight: Annotated[float, Query(ge=0.0, le=1.0, description="0 removes; in (0, 1) down-weights")] = 0.0,
) -> ContributionChange:
    """The map is rebuilt as the weighted sum of the robots' stored local-grid contributions; later
    evidence of the robot enters with the same weight."""
    version = backend.set_contribution_weight(map_id, robot_id, weight)
    return ContributionChange(map_id=map_id, robot_id=robot_id, weight=weight, version=version)
