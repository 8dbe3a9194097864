"""GET /healthz: liveness and lag of the server behind the API."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from schemas.api import Health, Problem
from services.api.deps import BackendDep

router = APIRouter(tags=["health"])

_PROBLEMS: dict[int | str, dict[str, Any]] = {503: {"model": Problem, "description": "backend unavailable"}}


@router.get("/healthz", responses=_PROBLEMS, summary="Health of the server")
def healthz(backend: BackendDep) -> Health:
    return backend.health()
