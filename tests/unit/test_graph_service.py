"""The state graph kept by the mapper: trajectories of a simulated fleet, pooled counts, routes."""

from __future__ import annotations

from collections import Counter

import pytest

from clients.sim.robot import SimRobot
from services.runtime.errors import BadRequestError, NotFoundError
from services.mapper.service import MapperService
from services.runtime.observation import Observation
from services.planning.errors import NoPathError


@pytest.fixture(scope="module")
def mapped() -> MapperService:
    service = MapperService()
    streams = []
    for k in range(2):
        sim = SimRobot(f"r{k}", "office", route=k, sensors="p3dx16", map_id="m", seed=k, start_index=k,
                       localiser_sigma=(0.01, 0.0025))
        cfg = sim.config()
        streams.append([Observation(0, f"r{k}", "m", cfg, sim.next_scan()) for _ in range(1500)])
    service.apply([o for pair in zip(*streams, strict=True) for o in pair])
    return service


def test_graph_counts_are_pooled_and_probabilities_are_their_mle(mapped: MapperService) -> None:
    graph = mapped.graph("m")
    assert graph["map_id"] == "m" and graph["version"] == 3000
    assert len(graph["nodes"]) >= 5 and len(graph["edges"]) >= 5
    assert set(graph["robots"]) == {"r0", "r1"} and all(n > 0 for n in graph["robots"].values())
    totals: Counter[tuple[str, int]] = Counter()
    for e in graph["edges"]:
        totals[(e["source"], e["action_deg"])] += e["count"]
    for e in graph["edges"]:
        assert e["probability"] == pytest.approx(e["count"] / totals[(e["source"], e["action_deg"])])
    assert sum(graph["robots"].values()) == sum(e["count"] for e in graph["edges"])
    # Cached by version: the same object's content until the map changes.
    assert mapped.graph("m") == graph
    with pytest.raises(BadRequestError):
        mapped.graph("m", smoothing=-1.0)
    with pytest.raises(NotFoundError):
        mapped.graph("nope")


def test_route_follows_observed_transitions(mapped: MapperService) -> None:
    graph = mapped.graph("m")
    edges = {(e["source"], e["action_deg"]): e for e in graph["edges"]}
    # From the first edge's source to another place: a one-step route with that edge's probability or better.
    e = next(e for e in graph["edges"] if e["source"] != e["target"])
    route = mapped.graph_route("m", {"state": e["source"]}, {"state": e["target"]})
    assert route["start"] == e["source"] and route["steps"][-1]["state"] == e["target"]
    here = route["start"]
    prob = 1.0
    for step in route["steps"]:
        edge = edges[(here, step["action_deg"])]
        assert edge["probability"] >= step["probability"] > 0.0
        prob *= step["probability"]
        here = step["state"]
    assert route["probability"] == pytest.approx(prob)
    # A place: the nearest node to a point; a goal region: every node within the radius.
    node = next(n for n in graph["nodes"] if n["position"])
    by_place = mapped.graph_route("m", {"x_m": node["position"][0], "y_m": node["position"][1]},
                                  {"x_m": node["position"][0], "y_m": node["position"][1], "radius_m": 0.01})
    assert by_place["start"] == node["id"] and by_place["steps"] == []
    with pytest.raises(BadRequestError):
        mapped.graph_route("m", {"state": "corridor@999,999"}, {"state": e["target"]})
    unreachable = [n["id"] for n in graph["nodes"] if not any(x["source"] == n["id"] for x in graph["edges"])]
    if unreachable:  # a node nothing leaves: no route from it to elsewhere
        other = next(n["id"] for n in graph["nodes"] if n["id"] != unreachable[0])
        with pytest.raises(NoPathError):
            mapped.graph_route("m", {"state": unreachable[0]}, {"state": other})
