"""GET /v1/maps/{map_id}/lines: wall segments from the Hough transform over the map's sonar returns.

JSON (segments with endpoints in the map frame, (rho, theta) with their covariance, support and the
contributing robots), GeoJSON (a FeatureCollection of LineStrings in map metres), or a PNG of the map
with the segments drawn over it in red (services/api/map_pictures.py, with the grid's png options).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query
from starlette.concurrency import run_in_threadpool
from starlette.responses import JSONResponse, Response

from schemas.api import Problem, WallLines
from services.api.backend import MapBackend
from services.api.deps import BackendDep, MapIdPath, PictureDep
from services.api.map_pictures import lines_png, title_text
from services.api.picture import PictureOptions
from services.runtime.errors import BadRequestError

router = APIRouter(prefix="/v1/maps", tags=["lines"])

_PROBLEMS: dict[int | str, dict[str, Any]] = {
    404: {"model": Problem, "description": "unknown map"},
    422: {"model": Problem, "description": "bad format, or no map data to draw on"},
    503: {"model": Problem, "description": "backend unavailable"},
}


def _draw(backend: MapBackend, map_id: str, segments: list[dict[str, Any]], picture: PictureOptions) -> bytes:
    region = backend.read_region(map_id, None)
    if region.log_odds.size == 0:
        msg = "the map holds no data yet"
        raise BadRequestError(msg)
    return lines_png(region, segments, picture, title_text(map_id, region.version, "wall lines"))


@router.get("/{map_id}/lines", response_model=WallLines, responses={
    200: {"content": {"application/json": {}, "application/geo+json": {}, "image/png": {}}}, **_PROBLEMS,
}, summary="Wall segments found by the Hough transform over sonar returns")
async def get_lines(
    *,
    map_id: MapIdPath,
    backend: BackendDep,
    fmt: Annotated[Literal["json", "geojson", "png"], Query(alias="format")] = "json",
    picture: PictureDep,
) -> Response:
    """Segments are extracted per 3 m cell from every robot's sonar returns (arc voting over each
    beam's width, docs/algorithms.md §7), refitted by least squares, split at gaps and free space, and
    merged across cells; kept up to date as scans arrive. Units: metres and radians in the map frame;
    theta is the normal's direction, rho >= 0 its distance from the origin. The png takes the grid route's
    options (scale, legend, scalebar, axes, title); its lines are at least 3 pixels wide."""
    segments, version = await run_in_threadpool(backend.lines, map_id)
    if fmt == "png":
        body = await run_in_threadpool(_draw, backend, map_id, segments, picture)
        return Response(body, media_type="image/png", headers={"Cache-Control": "no-store"})
    if fmt == "geojson":
        features = [{
            "type": "Feature",
            "geometry": {"type": "LineString", "coordinates": [[s["x1_m"], s["y1_m"]], [s["x2_m"], s["y2_m"]]]},
            "properties": {k: v for k, v in s.items() if not k.endswith(("1_m", "2_m"))},
        } for s in segments]
        return JSONResponse({"type": "FeatureCollection", "features": features, "map_id": map_id, "version": version},
                            media_type="application/geo+json")
    return JSONResponse(WallLines(map_id=map_id, version=version, segments=segments).model_dump(mode="json"))
