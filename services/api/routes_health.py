"""GET /healthz: liveness and lag of the server behind the API."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from schemas.api import Health, Problem
from services.api.deps import BackendDep

router = APIRouter(tags=["health"])

_PROBLEMS: dict[int | str, dict[str, Any]] = {503: {"model": Problem, "description": "backend unavailable"}}


@router.get("/healthz", responses=_PROBLEMS, summary="Health of the server")
def healthz(backend: BackendDep) -> Health:
    return backend.health()


@router.get("/metrics", response_class=Response, summary="Prometheus metrics",
            responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}})
async def metrics(request: Request) -> Response:
    """Ingest counters per robot (accepted, duplicates, refusals by reason), journal position and mapper
    lag, mapper time per scan (histogram) and assembly time, tiles changed, HTTP latency by route, the
    zenoh session state. Prometheus text format."""
    body = await run_in_threadpool(generate_latest, request.app.state.metrics_registry)
    return Response(body, media_type=CONTENT_TYPE_LATEST)
