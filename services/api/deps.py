"""Named dependencies of the routes: the backend, the render cache, app services made on first use
(``lazy_state``), and parsed query parameters.

create_app stores the backend and cache on ``app.state``; nothing here is a module-level singleton.
The dependencies are ``async def`` because they never block: FastAPI would run a plain ``def``
dependency in the threadpool, one thread hop each per request.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Annotated, TypeVar, cast

from fastapi import Depends, Path, Query, Request

from schemas.keys import ID_PATTERN
from services.api.backend import MapBackend
from services.api.cache import Bbox, RenderCache
from services.api.picture import MAX_SCALE, PictureOptions
from services.runtime.errors import BadRequestError

_BBOX_MAX_CHARS = 200
_BBOX_HELP = (
    "x_min,y_min,x_max,y_max in map metres (four finite numbers, min < max); default: the map's bounds"
)


async def get_backend(request: Request) -> MapBackend:
    backend: MapBackend = request.app.state.backend
    return backend


async def get_render_cache(request: Request) -> RenderCache:
    cache: RenderCache = request.app.state.render_cache
    return cache


T = TypeVar("T")


def lazy_state(request: Request, name: str, make: Callable[[], T]) -> T:
    """``app.state.<name>``, made by ``make()`` on first use. For ``async def`` dependencies: they run on the
    event loop, so no other request can make a second one in between."""
    value = getattr(request.app.state, name, None)
    if value is None:
        value = make()
        setattr(request.app.state, name, value)
    return cast(T, value)


def parse_bbox(text: str | None) -> Bbox | None:
    """The bbox of a query string, None when absent. Raises BadRequestError, never echoing input."""
    if text is None:
        return None
    parts = text.split(",")
    if len(parts) != 4:
        msg = f"bbox must have 4 comma-separated numbers, got {len(parts)} fields"
        raise BadRequestError(msg)
    try:
        x_min, y_min, x_max, y_max = (float(part) for part in parts)
    except ValueError:
        msg = "bbox fields must be numbers"
        raise BadRequestError(msg) from None
    if not all(math.isfinite(v) for v in (x_min, y_min, x_max, y_max)):
        msg = "bbox fields must be finite"
        raise BadRequestError(msg)
    if not (x_min < x_max and y_min < y_max):
        msg = "bbox must have x_min < x_max and y_min < y_max"
        raise BadRequestError(msg)
    return (x_min, y_min, x_max, y_max)


async def get_bbox(
    bbox: Annotated[str | None, Query(max_length=_BBOX_MAX_CHARS, description=_BBOX_HELP)] = None,
) -> Bbox | None:
    return parse_bbox(bbox)


async def get_picture_options(
    scale: Annotated[int, Query(ge=1, le=MAX_SCALE, description="png: pixels per map cell (nearest neighbour)")] = 1,
    legend: Annotated[bool, Query(description="png: a legend of the palette beside the map")] = False,
    scalebar: Annotated[bool, Query(description="png: a metric scale bar below the map")] = False,
    axes: Annotated[bool, Query(description="png: axes in metres round the map, the origin's axes dotted")] = False,
    title: Annotated[bool, Query(description="png: a title line (map id, version, picture, UTC time)")] = False,
) -> PictureOptions:
    return PictureOptions(scale, legend, scalebar, axes, title)


BackendDep = Annotated[MapBackend, Depends(get_backend)]
PictureDep = Annotated[PictureOptions, Depends(get_picture_options)]
RenderCacheDep = Annotated[RenderCache, Depends(get_render_cache)]
BboxDep = Annotated[Bbox | None, Depends(get_bbox)]
MapIdPath = Annotated[str, Path(pattern=ID_PATTERN, description="map id")]
RobotIdPath = Annotated[str, Path(pattern=ID_PATTERN, description="robot id")]
