"""API keys and scopes: the authorisation matrix over every route, hashed storage, rate limits, limits."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from fastapi import FastAPI

from schemas.api import IngestCounts, RobotState
from services.api.app import ApiSettings, create_app
from services.api.auth import AuthSettings, KeyStore, RateLimiter, ensure_store, new_key, required_scope
from services.api.memory_backend import MemoryBackend
from tests.asgi import open_client

PARAMS = {"map_id": "m", "robot_id": "r1", "tx": "0", "ty": "0", "asset_path": "viewer.js"}
# Streams are bounded so a request that gets through returns.
EXTRA_QUERY = {"/v1/maps/{map_id}/updates": "?max_events=1&max_s=0.2",
               "/v1/maps/{map_id}/events": "?max_events=1&max_s=0.2"}


def backend() -> MemoryBackend:
    b = MemoryBackend()
    b.add_map("m", np.zeros((300, 300), np.float32) - 1.0)
    b.add_robot(RobotState(robot_id="r1", map_id="m", sensors=16, epoch=0, last_seq=None, acked_seq=None,
                           last_stamp_ns=None, last_pose=None, last_seen_unix_s=None,
                           counts=IngestCounts(accepted=0, duplicates=0, refused={})))
    return b


def keys() -> tuple[KeyStore, dict[str, str]]:
    store = KeyStore()
    secrets = {}
    for name, scopes in {"read": ("read",), "plan": ("plan",), "admin": ("admin",),
                         "all": ("read", "plan", "admin")}.items():
        secret, key = new_key(name, scopes, rate_per_s=1e6, burst=10**6)  # type: ignore[arg-type]
        store.add(key)
        secrets[name] = secret
    return store, secrets


def routes(app: FastAPI) -> list[tuple[str, str]]:
    """Every (method, path template) of the app's OpenAPI document (the routes a client can call)."""
    return [(method.upper(), path) for path, ops in sorted(app.openapi()["paths"].items()) for method in sorted(ops)]


def test_authorisation_matrix_has_no_mismatch() -> None:
    store, secrets = keys()
    app = create_app(ApiSettings(auth=AuthSettings(store, failed_burst=10**6)), backend())
    table = routes(app)
    assert len(table) >= 20
    creds: dict[str, dict[str, str]] = {"none": {}, "bad": {"Authorization": "Bearer smk_not-a-key"},
                                        "basic": {"Authorization": "Basic dXNlcjpwdw=="},
                                        **{k: {"Authorization": f"Bearer {v}"} for k, v in secrets.items()}}
    scopes = {"none": set(), "bad": set(), "basic": set(), "read": {"read"}, "plan": {"plan"}, "admin": {"admin"},
              "all": {"read", "plan", "admin"}}
    mismatches = []
    with open_client(app, raise_app_exceptions=False) as client:
        for method, template in table:
            path = re.sub(r"\{(\w+)\}", lambda m: PARAMS[m.group(1)], template) + EXTRA_QUERY.get(template, "")
            need = required_scope(method, path.split("?")[0])
            for cred, headers in creds.items():
                status = client.request(method, path, headers=headers, json={} if method == "POST" else None,
                                        timeout=10).status_code
                if need is None:
                    expected = "open"
                elif cred in ("none", "bad", "basic"):
                    expected = 401
                elif need not in scopes[cred]:
                    expected = 403
                else:
                    expected = "allowed"
                ok = status not in (401, 403) if expected in ("open", "allowed") else status == expected
                if not ok:
                    mismatches.append((method, template, cred, expected, status))
    assert mismatches == []


def test_scope_table() -> None:
    assert required_scope("GET", "/v1/maps/m/grid") == "read"
    assert required_scope("GET", "/metrics") == "read"
    assert required_scope("POST", "/v1/maps/m/plan") == "plan"
    assert required_scope("POST", "/v1/robots/r/steer") == "plan"
    assert required_scope("POST", "/v1/maps/m/graph/route") == "plan"
    assert required_scope("DELETE", "/v1/maps/m/contributions/r") == "admin"
    assert required_scope("POST", "/v1/maps/m/quality") == "admin"
    assert required_scope("PUT", "/v1/anything") == "admin"
    assert required_scope("GET", "/healthz") is None and required_scope("GET", "/") is None


def test_open_read_lets_anonymous_reads_through_but_not_writes() -> None:
    store, secrets = keys()
    app = create_app(ApiSettings(auth=AuthSettings(store, open_read=True, failed_burst=10**6)), backend())
    with open_client(app, raise_app_exceptions=False) as client:
        assert client.get("/v1/maps").status_code == 200
        assert client.get("/v1/maps", headers={"Authorization": "Bearer wrong"}).status_code == 401
        body = {"start": {"x_m": 1, "y_m": 1}, "goal": {"x_m": 2, "y_m": 2}}
        r = client.request("POST", "/v1/maps/m/plan", json=body)
        assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Bearer")
        assert r.headers["content-type"] == "application/problem+json"
        ok = client.request("DELETE", "/v1/maps/m/contributions/r1",
                            headers={"Authorization": f"Bearer {secrets['admin']}"})
        assert ok.status_code == 404  # authorised; the memory backend keeps no contributions


def test_rate_limit_answers_429_with_retry_after() -> None:
    store = KeyStore()
    secret, key = new_key("slow", ("read",), rate_per_s=0.5, burst=3)
    store.add(key)
    app = create_app(ApiSettings(auth=AuthSettings(store)), backend())
    with open_client(app) as client:
        headers = {"Authorization": f"Bearer {secret}"}
        codes = [client.get("/v1/maps", headers=headers).status_code for _ in range(5)]
        assert codes[:3] == [200, 200, 200] and codes[3:] == [429, 429]
        r = client.get("/v1/maps", headers=headers)
        assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1


def test_token_bucket_refills_with_time() -> None:
    now = [0.0]
    limiter = RateLimiter(clock=lambda: now[0])
    assert [limiter.take("k", 2.0, 2) for _ in range(3)] == [0.0, 0.0, pytest.approx(0.5)]
    now[0] = 0.5
    assert limiter.take("k", 2.0, 2) == 0.0


def test_store_keeps_only_hashes_and_the_first_start_creates_an_admin_key(tmp_path: Path) -> None:
    path = tmp_path / "keys.json"
    _, secret = ensure_store(path)
    assert secret is not None and secret.startswith("smk_")
    text = path.read_text()
    assert secret not in text and (path.stat().st_mode & 0o777) == 0o600
    assert json.loads(text)["keys"][0]["scopes"] == ["read", "plan", "admin"]
    again, none = ensure_store(path)
    assert none is None and again.verify(secret) is not None and again.verify(secret + "x") is None


def test_long_query_strings_are_refused() -> None:
    store, secrets = keys()
    app = create_app(ApiSettings(auth=AuthSettings(store)), backend())
    with open_client(app) as client:
        r = client.get("/v1/maps?" + "x=" + "1" * 5000, headers={"Authorization": f"Bearer {secrets['read']}"})
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"


def test_refused_credentials_are_rate_limited_per_address() -> None:
    store, secrets = keys()
    app = create_app(ApiSettings(auth=AuthSettings(store, failed_rate_per_s=0.01, failed_burst=5)), backend())
    with open_client(app) as client:
        bad = {"Authorization": "Bearer smk_guess"}
        codes = [client.get("/v1/maps", headers=bad).status_code for _ in range(5)]
        assert codes == [401] * 5
        for headers in (bad, {}):  # a guess or no key at all: the same budget
            r = client.get("/v1/maps", headers=headers)
            assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
            assert r.headers["content-type"] == "application/problem+json"
        good = client.get("/v1/maps", headers={"Authorization": f"Bearer {secrets['read']}"})
        assert good.status_code == 200  # a valid key is checked first: never locked out by the guesses


def test_a_revoked_key_stops_working_without_a_restart(tmp_path: Path) -> None:
    from services.commands.cli import main

    path = tmp_path / "keys.json"
    store, _ = ensure_store(path)
    app = create_app(ApiSettings(auth=AuthSettings(store)), backend())
    secret, key = new_key("robot7", ("read",))
    on_disk = KeyStore.load(path)
    on_disk.add(key)
    on_disk.save(path)
    headers = {"Authorization": f"Bearer {secret}"}
    with open_client(app) as client:
        assert wait_for(lambda: client.get("/v1/maps", headers=headers).status_code == 200)  # created: picked up
        assert main(["keys", "--file", str(path), "revoke", "robot7"]) == 0
        assert wait_for(lambda: client.get("/v1/maps", headers=headers).status_code == 401)
        path.write_text("{half written")  # a broken file keeps the keys loaded before
        store.refresh(force=True)
        assert client.get("/v1/maps", headers=headers).status_code == 401


def wait_for(predicate, timeout_s: float = 10.0) -> bool:  # type: ignore[no-untyped-def]
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.1)
    return bool(predicate())


def test_openapi_declares_the_bearer_scheme_and_the_auth_responses() -> None:
    store, _ = keys()
    doc = create_app(ApiSettings(auth=AuthSettings(store)), backend()).openapi()
    schemes = doc["components"]["securitySchemes"]
    assert schemes["bearer"] == {"type": "http", "scheme": "bearer", "description": schemes["bearer"]["description"]}
    checked = 0
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            if required_scope(method.upper(), path) is None:
                assert "security" not in op, (method, path)
                continue
            checked += 1
            assert {"bearer": []} in op["security"], (method, path)
            for status in ("401", "403", "429"):
                assert "application/problem+json" in op["responses"][status]["content"], (method, path, status)
    assert checked >= 20
    assert "security" not in doc["paths"]["/healthz"]["get"]
