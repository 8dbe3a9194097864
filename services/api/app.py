"""The app factory: composes routers, error mapping and middleware around one MapBackend."""

from __future__ import annotations

from dataclasses import dataclass

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from starlette.middleware.gzip import GZipMiddleware

from services.api import (
    routes_events,
    routes_graph,
    routes_health,
    routes_lines,
    routes_maps,
    routes_planning,
    routes_quality,
    routes_robots,
    routes_tiles,
    routes_viewer,
)
from services.api.auth import AuthMiddleware, AuthSettings, document_security
from services.api.backend import MapBackend
from services.api.cache import RenderCache
from services.api.errors import BodyLimitMiddleware, install_error_handlers
from services.api.metrics import HttpMetricsMiddleware, make_registry

_EXPOSED_HEADERS = ("ETag", "X-Origin-X-M", "X-Origin-Y-M", "X-Resolution-M", "X-Map-Version")


@dataclass(frozen=True)
class ApiSettings:
    """What the API needs to know; built once at the edge (cli) and passed in.

    render_cache_entries / render_cache_bytes bound the cache of encoded grids and exports (all
    formats); cors_origins empty means no CORS headers at all.
    """

    title: str = "sonarmap"
    version: str = "0.1.0"
    # Ground-truth uploads (POST .../quality) are the largest bodies.
    max_body_bytes: int = 16 << 20
    render_cache_entries: int = 256
    render_cache_bytes: int = 256 << 20
    cors_origins: tuple[str, ...] = ()
    # Responses of at least this many bytes are gzipped for clients that accept it (0: never).
    gzip_min_bytes: int = 1024
    gzip_level: int = 5
    # API keys and scopes (services/api/auth.py); None: no authentication (library use and unit tests
    # only: the command line always configures it).
    auth: AuthSettings | None = None
    # Plans and costmap builds run at once (services/api/planning_service.py); more get a 503.
    max_concurrent_plans: int = 2


def create_app(settings: ApiSettings, backend: MapBackend) -> FastAPI:
    # /docs is served by routes_viewer from vendored Swagger UI files (FastAPI's own loads them from a CDN).
    app = FastAPI(title=settings.title, version=settings.version, docs_url=None, redoc_url=None)
    app.state.settings = settings
    app.state.backend = backend
    app.state.render_cache = RenderCache(settings.render_cache_entries, settings.render_cache_bytes)
    install_error_handlers(app)
    if settings.auth is not None:
        document_security(app, open_read=settings.auth.open_read)
    registry, http_latency = make_registry(backend)
    app.state.metrics_registry = registry
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    # Outside the body limit (an unauthorised body is never read), inside the metrics (401s are timed).
    app.add_middleware(AuthMiddleware, settings=settings.auth)
    if settings.gzip_min_bytes > 0:
        # Raw tiles and grids (.npy) shrink about 25 times: an operator following a live map downloads
        # far less. PNGs are compressed already and event streams must flush every event: Starlette's
        # default exclusions (1.5+) leave both alone.
        app.add_middleware(GZipMiddleware, minimum_size=settings.gzip_min_bytes, compresslevel=settings.gzip_level)
    app.add_middleware(HttpMetricsMiddleware, histogram=http_latency)
    if settings.cors_origins:
        # Added last so it is outermost: error responses (413 included) carry CORS headers too.
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(settings.cors_origins),
            allow_methods=["GET"],  # browsers read; writes stay same-origin
            allow_headers=["If-None-Match", "Authorization", "Last-Event-ID"],
            expose_headers=list(_EXPOSED_HEADERS),
        )
    app.include_router(routes_health.router)
    app.include_router(routes_maps.router)
    app.include_router(routes_tiles.router)
    app.include_router(routes_graph.router)
    app.include_router(routes_lines.router)
    app.include_router(routes_robots.router)
    app.include_router(routes_quality.router)
    app.include_router(routes_planning.router)
    app.include_router(routes_events.router)
    app.include_router(routes_viewer.router)
    return app
