"""Routes of the state graph (docs/algorithms.md §9): the map as classified places joined by turning actions,
with transition probabilities estimated from the fleet's trajectories."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query
from starlette.concurrency import run_in_threadpool

from schemas.api import Problem, RouteRequest, RouteResult, StateGraph
from services.api.deps import BackendDep, MapIdPath

router = APIRouter(prefix="/v1/maps", tags=["graph"])

_PROBLEMS: dict[int | str, dict[str, Any]] = {
    404: {"model": Problem, "description": "unknown map"},
    422: {"model": Problem, "description": "bad parameter, unknown state, or no observed route"},
    503: {"model": Problem, "description": "backend unavailable"},
}
Smoothing = Annotated[float, Query(ge=0.0, le=100.0, description="Dirichlet pseudo-count alpha (0: the MLE)")]


@router.get("/{map_id}/graph", response_model=StateGraph, responses=_PROBLEMS, summary="The map's state graph")
async def get_graph(map_id: MapIdPath, backend: BackendDep, smoothing: Smoothing = 0.0) -> StateGraph:
    """Nodes are places classified by their local structure (corridor, corners, junctions, door, open room,
    dead end) within a 2 m zone; edges are the 7 turning actions with pooled counts and
    P(target | source, action) = N(s, a, s') / N(s, a), or (N + alpha) / (N(s, a) + alpha K_s) smoothed.
    Built from every robot's integrated trajectory on the current map, cached by map version."""
    data = await run_in_threadpool(backend.graph, map_id, smoothing)
    return StateGraph.model_validate(data)


@router.post("/{map_id}/graph/route", response_model=RouteResult, responses=_PROBLEMS,
             summary="Most probable action sequence to a goal state or region")
async def post_route(map_id: MapIdPath, body: RouteRequest, backend: BackendDep) -> RouteResult:
    """Dijkstra on -ln P over observed transitions (the best action per arc). Start and goal: a state id,
    a list of states, or a place {x_m, y_m} (nearest node; with radius_m: every node within it, for a goal)."""
    data = await run_in_threadpool(backend.graph_route, map_id, body.model_dump(exclude_none=True))
    return RouteResult.model_validate(data)
