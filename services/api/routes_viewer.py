"""The operator's live map viewer: ``GET /`` is its page, ``GET /viewer/{path}`` its static files.

The files are package data of services/api/viewer (vendored Leaflet included), read once per app into
memory with a strong ETag each (``Cache-Control: no-cache``: browsers revalidate and get a 304). A
Content-Security-Policy keeps the page on its own origin: scripts, styles, images and fetches from
anywhere else are refused by the browser, so a deployment without Internet access works the same.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path, Request
from starlette.responses import Response

from schemas.api import Problem
from services.api.deps import lazy_state
from services.api.routes_maps import CACHE_CONTROL, if_none_match
from services.api.viewer import asset_root
from services.runtime.errors import NotFoundError

router = APIRouter(tags=["viewer"])

MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".png": "image/png",
    ".txt": "text/plain; charset=utf-8",
    "LICENSE": "text/plain; charset=utf-8",
    "NOTICE": "text/plain; charset=utf-8",
}
# Leaflet positions its panes with inline styles; everything else comes from this origin.
CSP = ("default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; "
       "connect-src 'self'; object-src 'none'; base-uri 'self'; frame-ancestors 'self'")
_MAX_DEPTH = 4
_PROBLEMS: dict[int | str, dict[str, Any]] = {404: {"model": Problem, "description": "no such viewer file"}}


@dataclass(frozen=True)
class Asset:
    body: bytes
    media_type: str
    etag: str


def _media_type(name: str) -> str | None:
    if name in MEDIA_TYPES:
        return MEDIA_TYPES[name]
    dot = name.rfind(".")
    return MEDIA_TYPES.get(name[dot:]) if dot > 0 else None


class ViewerAssets:
    """Every servable file of the viewer package, by its path relative to the package ("vendor/leaflet/leaflet.js")."""

    def __init__(self) -> None:
        self.files: dict[str, Asset] = {}
        stack = [(asset_root(), "")]
        while stack:
            folder, prefix = stack.pop()
            for entry in folder.iterdir():
                name = entry.name
                if name.startswith((".", "_")):
                    continue
                if entry.is_dir():
                    if prefix.count("/") < _MAX_DEPTH:
                        stack.append((entry, f"{prefix}{name}/"))
                    continue
                media = _media_type(name)
                if media is not None:
                    body = entry.read_bytes()
                    etag = f'"{hashlib.blake2b(body, digest_size=12).hexdigest()}"'
                    self.files[prefix + name] = Asset(body, media, etag)

    def get(self, path: str) -> Asset:
        asset = self.files.get(path)
        if asset is None:
            msg = "no such viewer file"
            raise NotFoundError(msg)
        return asset


async def get_viewer_assets(request: Request) -> ViewerAssets:
    """The app's assets, read on first use (on the event loop, so only once)."""
    return lazy_state(request, "viewer_assets", ViewerAssets)


ViewerAssetsDep = Annotated[ViewerAssets, Depends(get_viewer_assets)]
AssetPath = Annotated[str, Path(max_length=200, pattern=r"^[A-Za-z0-9_.\-/]+$", description="file of the viewer")]


def _serve(request: Request, asset: Asset) -> Response:
    headers = {"ETag": asset.etag, "Cache-Control": CACHE_CONTROL, "Content-Security-Policy": CSP,
               "X-Content-Type-Options": "nosniff"}
    if if_none_match(request.headers.get("if-none-match"), asset.etag):
        return Response(status_code=304, headers=headers)
    return Response(asset.body, media_type=asset.media_type, headers=headers)


@router.get("/", response_class=Response, summary="The live map viewer",
            responses={200: {"content": {"text/html": {}}}, 304: {"description": "If-None-Match matched"}})
async def viewer_page(request: Request, assets: ViewerAssetsDep) -> Response:
    """The operator's map viewer (Leaflet, vendored): map tiles, walls, costmap, dynamic layer, robots with
    their covariance ellipses and trails, click-to-plan and a measure tool, live over GET
    /v1/maps/{map_id}/events. ``?map=ID`` picks the map (default: the first)."""
    return _serve(request, assets.get("index.html"))


@router.get("/docs", response_class=Response, summary="The API's interactive documentation (Swagger UI)",
            responses={200: {"content": {"text/html": {}}}, 304: {"description": "If-None-Match matched"}})
async def docs_page(request: Request, assets: ViewerAssetsDep) -> Response:
    """Swagger UI over /openapi.json, from vendored, pinned files (vendor/swagger-ui: swagger-ui-dist 5.36.0),
    so it works offline and under the viewer's Content-Security-Policy: nothing is loaded from elsewhere."""
    return _serve(request, assets.get("docs.html"))


@router.get("/viewer/{asset_path:path}", response_class=Response, summary="A static file of the viewer",
            responses={200: {"content": {"text/javascript": {}, "text/css": {}, "image/png": {}}},
                       304: {"description": "If-None-Match matched"}, **_PROBLEMS})
async def viewer_asset(request: Request, asset_path: AssetPath, assets: ViewerAssetsDep) -> Response:
    return _serve(request, assets.get(asset_path))
