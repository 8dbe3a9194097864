"""schemathesis against the app's own OpenAPI, in-process (ASGI), over the embedded server's backend.

The backend (conftest.py) is a MapperService and an IngestService rebuilt from a journal of two simulated
robots, so the routes have a map, tiles, robots, poses, a topology graph and wall lines to work on. Every
operation of the schema is tested, none excluded: the two event streams (``/updates``, ``/events``)
are cut after STREAM_EVENTS events or STREAM_READ_S, whichever comes first, like a client hanging up.

Configuration: every built-in check that ``call_and_validate`` runs (not_a_server_error, status code,
content type, response headers and response schema conformance, negative_data_rejection,
unsupported_method, ...) but positive_data_acceptance (EXCLUDED_CHECKS says why); positive and negative
generation; Hypothesis derandomized (a fixed seed) with a per-example deadline and a request timeout.
Three passes:

- ``test_api_without_auth``: auth off (the handlers), path ids pinned to the backend's map and robot,
  all phases (examples, coverage: boundary values and negative mutations, fuzzing), MAX_EXAMPLES;
- ``test_api_with_any_ids``: the same app with generated path ids, fuzzing only;
- ``test_api_with_auth_and_an_admin_key``: auth on with an admin key (rate limit out of reach), pinned
  ids, fuzzing only, so the auth layer sits in front of every request.
"""

from __future__ import annotations

from collections import Counter
from datetime import timedelta
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.generation import GenerationMode

from services.api.app import ApiSettings, create_app
from services.api.auth import AuthSettings, KeyStore, new_key
from services.api.memory_backend import MemoryBackend
from services.embedded.backend import EmbeddedBackend
from tests.fuzz.conftest import MAP_ID, ROBOT_IDS

MAX_EXAMPLES = 8
MAX_EXAMPLES_ANY_ID = 8
MAX_EXAMPLES_AUTH = 6
# Generated ids are nearly always unknown (a 404 before any work), so the main passes pin them.
KNOWN_IDS = {"path.map_id": MAP_ID, "path.robot_id": ROBOT_IDS[0]}
STREAM_EVENTS = 3
# The streams run for max_s (a day by default) unless the client goes: read this long, then hang up.
STREAM_READ_S = 0.2
REQUEST_TIMEOUT_S = 5.0
HYPOTHESIS: dict[str, Any] = {"deadline": timedelta(seconds=10), "derandomize": True, "database": None,
                              "suppress_health_check": list(HealthCheck)}
ADMIN_SECRET, ADMIN_KEY = new_key("fuzz-admin", ("read", "plan", "admin"), rate_per_s=1e6, burst=10**6)
AUTH = ApiSettings(auth=AuthSettings(KeyStore([ADMIN_KEY])))
# positive_data_acceptance ("a schema-valid request is accepted") is left out: OpenAPI cannot say what the
# API refuses with a 422 on purpose, so the check fails on requests that are valid only in form: a bbox
# query that is not 4 numbers or has x_max <= x_min, a plan whose bbox_m is empty, a route naming neither
# (or both) a state and a position, a quality upload whose octet-stream is not an .npy file, and 69.0 for
# an integer (JSON Schema allows it; the API's strict integers do not).
# ignored_auth (now that the document declares the bearer scheme) resends each request without its key
# over `requests`, which needs a base URL these in-process apps do not have; tests/unit/test_auth.py
# checks every route without a key, with a bad one and with each scope.
EXCLUDED_CHECKS = [schemathesis.checks.positive_data_acceptance, schemathesis.checks.ignored_auth]
CALLS: dict[str, Counter[tuple[str, int]]] = {"open": Counter(), "any_id": Counter(), "auth": Counter()}


def _openapi(api: ApiSettings) -> dict[str, Any]:
    return create_app(api, MemoryBackend()).openapi()


def _schema(max_examples: int, *, pin_ids: bool = True, coverage: bool = True, api: ApiSettings | None = None) -> Any:
    # Loaded at import from the same create_app (schemathesis.pytest.from_fixture needs Function._nodeid,
    # gone in pytest 9); the app over the fixture's backend is handed to every call, and
    # test_schema_is_the_app_s_own checks both apps publish this schema.
    # The authed app's document adds the bearer scheme and each scoped route's 401, 403 and 429.
    schema = schemathesis.openapi.from_dict(_openapi(api or ApiSettings()))
    schema.config.generation.update(modes=[GenerationMode.POSITIVE, GenerationMode.NEGATIVE],
                                    max_examples=max_examples, deterministic=True)
    schema.config.update(request_timeout=REQUEST_TIMEOUT_S, parameters=KNOWN_IDS if pin_ids else None)
    schema.config.max_stream_events = STREAM_EVENTS  # no update() keyword for it in 4.32
    # The coverage phase sends ~70 requests an operation whatever max_examples says: the main pass only.
    schema.config.phases.coverage.enabled = coverage
    return schema


open_schema = _schema(MAX_EXAMPLES)
any_id_schema = _schema(MAX_EXAMPLES_ANY_ID, pin_ids=False, coverage=False)
authed_schema = _schema(MAX_EXAMPLES_AUTH, coverage=False, api=AUTH)


@pytest.fixture(scope="module")
def open_app(embedded_backend: EmbeddedBackend) -> Any:
    return create_app(ApiSettings(), embedded_backend)


@pytest.fixture(scope="module")
def authed_app(embedded_backend: EmbeddedBackend) -> Any:
    return create_app(AUTH, embedded_backend)


def test_schema_is_the_app_s_own(open_app: Any, authed_app: Any) -> None:
    assert open_app.openapi() == open_schema.raw_schema
    assert authed_app.openapi() == authed_schema.raw_schema


def call(case: Any, run: str, **kwargs: Any) -> None:
    stream = case.operation.path.endswith(("/updates", "/events"))
    response = case.call_and_validate(timeout=STREAM_READ_S if stream else REQUEST_TIMEOUT_S,
                                      excluded_checks=EXCLUDED_CHECKS, **kwargs)
    CALLS[run][case.operation.label, response.status_code] += 1


@open_schema.parametrize()
@settings(max_examples=MAX_EXAMPLES, **HYPOTHESIS)
def test_api_without_auth(case: Any, open_app: Any) -> None:
    call(case, "open", app=open_app)


@any_id_schema.parametrize()
@settings(max_examples=MAX_EXAMPLES_ANY_ID, **HYPOTHESIS)
def test_api_with_any_ids(case: Any, open_app: Any) -> None:
    call(case, "any_id", app=open_app)


@authed_schema.parametrize()
@settings(max_examples=MAX_EXAMPLES_AUTH, **HYPOTHESIS)
def test_api_with_auth_and_an_admin_key(case: Any, authed_app: Any) -> None:
    call(case, "auth", app=authed_app, headers={"Authorization": f"Bearer {ADMIN_SECRET}"})


def test_zz_every_operation_was_called() -> None:
    """After the passes above (file order): each pass that ran called every operation, none gave a 5xx,
    and the pinned passes got real answers (2xx) from the event streams and the planners."""
    ran = {run: calls for run, calls in CALLS.items() if calls}
    if not ran:
        pytest.skip("no schemathesis pass ran in this session")
    everything = {result.ok().label for result in open_schema.get_all_operations()}
    for run, calls in ran.items():
        assert {label for label, _ in calls} == everything, run
        assert all(status < 500 for _, status in calls), run
    for run in ("open", "auth"):
        if run in ran:
            ok = {label for label, status in ran[run] if 200 <= status < 300}
            assert {"GET /v1/maps/{map_id}/updates", "GET /v1/maps/{map_id}/events", "POST /v1/maps/{map_id}/plan",
                    "POST /v1/robots/{robot_id}/steer", "GET /v1/maps/{map_id}/costmap"} <= ok, run


def test_regression_error_responses_are_documented_as_sent(open_app: Any) -> None:
    # Found by schemathesis (content_type_conformance): every error body is application/problem+json, but
    # the schema said application/json (and FastAPI's HTTPValidationError for the automatic 422); a body
    # that is not JSON got an undocumented 400.
    schema = open_app.openapi()
    for path_item in schema["paths"].values():
        for operation in path_item.values():
            responses = operation["responses"]
            if "application/json" in operation.get("requestBody", {}).get("content", {}):
                assert "400" in responses
            for status, response in responses.items():
                if status[0] in "45":
                    assert response["content"] == {
                        "application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}}
    assert "Problem" in schema["components"]["schemas"]
