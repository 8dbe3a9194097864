"""Hypothesis on the API's JSON bodies with what schemathesis cannot send: NaN and Infinity literals, numbers
past float and int range, 100,000-deep nesting, wrong types, truncated and corrupted bytes. Every answer
is a 2xx or a 4xx problem (application/problem+json), never a 5xx; planning never changes the map."""

from __future__ import annotations

import copy
from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from schemas.api import Problem
from services.api.app import ApiSettings, create_app
from services.embedded.backend import EmbeddedBackend
from tests.asgi import SyncClient, open_client
from tests.fuzz.conftest import MAP_ID, ROBOT_IDS
from tests.fuzz.hostile import dumps, hostile_values

FUZZ = settings(max_examples=120, deadline=None, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))
START, GOAL = {"x_m": 1.0, "y_m": 1.0}, {"x_m": 1.5, "y_m": 1.2}
PLAN = {"start": START, "goal": GOAL, "robot_radius_m": 0.2, "inflation_m": 0.3, "time_limit_s": 1.0,
        "bbox_m": {"x_min_m": -2.0, "y_min_m": -2.0, "x_max_m": 6.0, "y_max_m": 6.0}}
PARAMS = {"threshold": 5.0, "smoothing_l": 5, "window_cells": 31, "robot_radius_m": 0.2}
# (path, a valid body): every operation with a JSON body.
BODIES: list[tuple[str, dict[str, Any]]] = [
    (f"/v1/maps/{MAP_ID}/plan", PLAN),
    (f"/v1/maps/{MAP_ID}/plans", {**PLAN, "label": "fuzz"}),
    (f"/v1/maps/{MAP_ID}/steer", {"pose": {**START, "yaw_rad": 0.0}, "target": GOAL, "params": PARAMS,
                                  "window_m": 3.0}),
    (f"/v1/robots/{ROBOT_IDS[0]}/steer", {"target": GOAL, "params": PARAMS}),
    # A transition the two robots of the journal took (the state graph holds no other route from START).
    (f"/v1/maps/{MAP_ID}/graph/route", {"start": START, "goal": {"x_m": 1.0, "y_m": 2.0}, "smoothing": 0.5}),
]


@pytest.fixture(scope="module")
def client(embedded_backend: EmbeddedBackend) -> Iterator[SyncClient]:
    with open_client(create_app(ApiSettings(), embedded_backend), raise_app_exceptions=False) as sync_client:
        yield sync_client


def _paths(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, (*prefix, k))
    return out


@st.composite
def hostile_bodies(draw: st.DrawFn, body: dict[str, Any]) -> bytes:
    msg = copy.deepcopy(body)
    for path in draw(st.lists(st.sampled_from(_paths(body)[1:]), min_size=1, max_size=3)):
        node: Any = msg
        for key in path[:-1]:
            node = node.get(key) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node[path[-1]] = draw(hostile_values)
    payload = dumps(msg)
    how = draw(st.sampled_from(["as is", "as is", "as is", "truncated", "flipped"]))
    if how == "truncated":
        payload = payload[: draw(st.integers(0, len(payload) - 1))]
    elif how == "flipped":
        at = draw(st.integers(0, len(payload) - 1))
        payload = payload[:at] + bytes([draw(st.integers(0, 255))]) + payload[at + 1 :]
    return payload


def check_answer(client: SyncClient, path: str, payload: bytes) -> int:
    response = client.request("POST", path, content=payload, headers={"content-type": "application/json"})
    assert response.status_code < 500, (path, payload[:300], response.text[:300])
    if response.status_code >= 400:
        assert response.headers["content-type"] == "application/problem+json"
        assert Problem.model_validate_json(response.content).status == response.status_code
    return response.status_code


@pytest.mark.parametrize(("path", "body"), BODIES, ids=[p for p, _ in BODIES])
def test_valid_bodies_are_answered(client: SyncClient, path: str, body: dict[str, Any]) -> None:
    assert check_answer(client, path, dumps(body)) == 200


@pytest.mark.parametrize(("path", "body"), BODIES, ids=[p for p, _ in BODIES])
def test_hostile_bodies_get_a_problem_never_a_server_error(
    client: SyncClient, embedded_backend: EmbeddedBackend, path: str, body: dict[str, Any]
) -> None:
    before = embedded_backend.read_region(MAP_ID, None).log_odds.tobytes()

    @FUZZ
    @given(payload=hostile_bodies(body))
    def run(payload: bytes) -> None:
        check_answer(client, path, payload)

    run()
    assert embedded_backend.read_region(MAP_ID, None).log_odds.tobytes() == before
