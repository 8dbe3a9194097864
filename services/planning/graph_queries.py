"""Queries of a map's state graph (docs/algorithms.md §9): the graph as JSON, and the most probable action
sequence between states. The mapper builds the graph from its map and trajectories
(services/mapper/map_features.py ``GraphCache``); these functions only read it."""

from __future__ import annotations

import math
from typing import Any

from services.planning.topology import TopologyGraph
from services.runtime.errors import BadRequestError


def graph_json(map_id: str, version: int, graph: TopologyGraph, smoothing: float = 0.0) -> dict[str, Any]:
    """The state graph as JSON (nodes, edges with counts and probabilities, per-robot counts)."""
    out = graph.to_dict(check_smoothing(smoothing))
    out.pop("schema", None)
    return {"map_id": map_id, "version": version, **out}


def route_json(map_id: str, version: int, graph: TopologyGraph, start: dict[str, Any], goal: dict[str, Any],
               *, smoothing: float = 0.0) -> dict[str, Any]:  # fmt: skip
    """The most probable action sequence from a start state (or place) to a goal state set or region."""
    smoothing = check_smoothing(smoothing)
    first = resolve_states(graph, start, "start")[0]
    goals = resolve_states(graph, goal, "goal")
    steps = graph.route(first, goals, smoothing)
    probs = graph.probabilities(smoothing)
    nodes = {n["id"]: n for n in graph.to_dict(smoothing)["nodes"]}
    out, here, total = [], first, 1.0
    for action, nxt in steps:
        p = probs[(here, action)][nxt]
        total *= p
        out.append({"action_deg": action, "state": nxt, "position": nodes[nxt]["position"], "probability": p})
        here = nxt
    return {"map_id": map_id, "version": version, "start": first, "goals": goals, "steps": out,
            "probability": total}


def resolve_states(graph: TopologyGraph, spec: dict[str, Any], what: str) -> list[str]:
    """States named by a route request: ``{"state": id}``, ``{"states": [ids]}`` or a region
    ``{"x_m", "y_m", "radius_m"}`` (every node whose mean position lies inside; for a start, the
    nearest node to the point)."""
    nodes = {n["id"]: n for n in graph.to_dict()["nodes"]}
    if "state" in spec or "states" in spec:
        ids = [spec["state"]] if "state" in spec else list(spec["states"])
        unknown = [s for s in ids if s not in nodes]
        if unknown:
            msg = f"{what}: unknown state(s) {unknown[:5]}"
            raise BadRequestError(msg)
        return [str(s) for s in ids]
    x, y = float(spec["x_m"]), float(spec["y_m"])
    placed = [(math.hypot(n["position"][0] - x, n["position"][1] - y), s) for s, n in nodes.items() if n["position"]]
    if not placed:
        msg = "the map's state graph has no nodes yet (no robot has driven far enough)"
        raise BadRequestError(msg)
    radius = spec.get("radius_m")
    if radius is None:
        return [min(placed)[1]]
    inside = sorted(s for d, s in placed if d <= float(radius))
    if not inside:
        msg = f"{what}: no graph node within {float(radius):.2f} m of ({x:.2f}, {y:.2f})"
        raise BadRequestError(msg)
    return inside


def check_smoothing(value: float) -> float:
    """The Laplace smoothing of the graph's transition counts, refused outside [0, 100]."""
    if not (math.isfinite(value) and 0.0 <= value <= 100.0):
        msg = f"smoothing must be within [0, 100], got {value!r}"
        raise BadRequestError(msg)
    return float(value)
