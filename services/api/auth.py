"""HTTP authentication and authorisation: API keys with scopes, rate limits per key, query limits.

Keys are bearer tokens (``Authorization: Bearer smk_...``; ``?access_token=`` for browsers' EventSource,
which cannot set headers). They are random 256-bit secrets, so the store keeps only their SHA-256
(a slow password hash buys nothing for secrets of that entropy) with an id, scopes and a rate limit.

Scopes, from the method and path (one table, ``required_scope``):

    read   GET/HEAD of /v1/** and /metrics
    plan   POST /v1/maps/{id}/plan, .../plans, .../steer, .../graph/route, /v1/robots/{id}/steer
    admin  every other write: DELETE .../contributions/{robot}, POST .../quality, configuration
    open   /healthz, /docs, /openapi.json, and the viewer's page and static files

No key or a bad key: 401 with ``WWW-Authenticate: Bearer``; a key without the scope: 403; over the
key's rate: 429 with Retry-After. With ``open_read``, requests without a key may read (rate-limited
per client address); a bad key is still refused. Refused credentials are rate-limited too, per client
address (``failed_rate_per_s``, ``failed_burst``): past that a client gets 429 instead of 401, so
guessing keys or hammering without one costs the server little. A revoked key stops working within a
second (services/runtime/api_keys.py: the store follows its file).

``document_security`` puts this in the OpenAPI document: a bearer security scheme (and the
``access_token`` query form), the scopes' routes marked with it, and their 401, 403 and 429 responses.
"""

from __future__ import annotations

import math
import re
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from fastapi import FastAPI
from starlette.types import ASGIApp, Receive, Scope, Send

from services.api.errors import PROBLEM_MEDIA_TYPE, problem_response
from services.runtime.api_keys import SCOPES, ApiKey, KeyStore, ScopeName, ensure_store, new_key

# Longest query string accepted (bbox and a few numbers need far less).
MAX_QUERY_BYTES = 2048

_PLAN_ROUTES = re.compile(r"^/v1/(maps/[^/]+/(plan|plans|steer|graph/route)|robots/[^/]+/steer)$")
_OPEN = re.compile(r"^/(healthz|docs|docs/.*|openapi\.json|redoc|favicon\.ico|static/.*|viewer/.*)?$")


def required_scope(method: str, path: str) -> ScopeName | None:
    """The scope a request needs; None for open routes."""
    if _OPEN.match(path):
        return None
    if method in ("GET", "HEAD"):
        return "read"
    if method == "POST" and _PLAN_ROUTES.match(path):
        return "plan"
    return "admin"


@dataclass
class _Bucket:
    tokens: float
    stamp: float


@dataclass
class RateLimiter:
    """Token buckets per identity; ``take`` returns 0 when allowed, else seconds until a token."""

    clock: object = time.monotonic
    _buckets: dict[str, _Bucket] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def take(self, who: str, rate_per_s: float, burst: int) -> float:
        now = self.clock()  # type: ignore[operator]
        with self._lock:
            b = self._buckets.get(who)
            if b is None:
                if len(self._buckets) > 100_000:  # bounded memory: forget everyone idle
                    self._buckets.clear()
                b = self._buckets[who] = _Bucket(float(burst), now)
            b.tokens = min(float(burst), b.tokens + (now - b.stamp) * rate_per_s)
            b.stamp = now
            if b.tokens >= 1.0:
                b.tokens -= 1.0
                return 0.0
            return (1.0 - b.tokens) / rate_per_s


@dataclass(frozen=True)
class AuthSettings:
    store: KeyStore
    open_read: bool = False
    anonymous_rate_per_s: float = 20.0
    anonymous_burst: int = 40
    # Refused credentials (401s) per client address: then 429 until the bucket refills.
    failed_rate_per_s: float = 2.0
    failed_burst: int = 20


def _bearer(scope: Scope) -> str | None:
    for name, value in scope.get("headers", ()):
        if name == b"authorization":
            text = str(value.decode("latin-1"))
            if text[:7].lower() == "bearer ":
                return text[7:].strip()
            return ""  # another scheme: a bad credential, not an absent one
    query = str(scope.get("query_string", b"").decode("latin-1"))
    for part in query.split("&"):
        if part.startswith("access_token="):
            return part[len("access_token="):]
    return None


class AuthMiddleware:
    def __init__(self, app: ASGIApp, settings: AuthSettings | None) -> None:
        self.app = app
        self.settings = settings
        self.limiter = RateLimiter()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path = scope.get("path", "")
        if len(scope.get("query_string", b"")) > MAX_QUERY_BYTES:
            await problem_response(422, f"query string over {MAX_QUERY_BYTES} bytes", kind="query-too-long",
                                   instance=path)(scope, receive, send)
            return
        need = required_scope(scope.get("method", "GET"), path)
        if self.settings is None or need is None:
            await self.app(scope, receive, send)
            return
        token = _bearer(scope)
        key = self.settings.store.verify(token) if token else None
        if key is None and token is None and need == "read" and self.settings.open_read:
            client = scope.get("client") or ("?", 0)
            who, rate, burst = f"ip:{client[0]}", self.settings.anonymous_rate_per_s, self.settings.anonymous_burst
        elif key is None:
            client = scope.get("client") or ("?", 0)
            wait = self.limiter.take(f"failed:{client[0]}", self.settings.failed_rate_per_s,
                                     self.settings.failed_burst)
            if wait > 0.0:
                await problem_response(429, "too many requests with a missing or invalid API key",
                                       kind="rate-limited", instance=path,
                                       headers={"Retry-After": str(max(1, math.ceil(wait)))})(scope, receive, send)
                return
            detail = "an API key is required (Authorization: Bearer <key>)" if token is None else "invalid API key"
            await problem_response(401, detail, kind="unauthorized", instance=path,
                                   headers={"WWW-Authenticate": 'Bearer realm="sonarmap"'})(scope, receive, send)
            return
        elif need not in key.scopes:
            await problem_response(403, f"this key lacks the {need!r} scope", kind="forbidden",
                                   instance=path)(scope, receive, send)
            return
        else:
            who, rate, burst = f"key:{key.key_id}", key.rate_per_s, key.burst
        wait = self.limiter.take(who, rate, burst)
        if wait > 0.0:
            await problem_response(429, "rate limit exceeded", kind="rate-limited", instance=path,
                                   headers={"Retry-After": str(max(1, math.ceil(wait)))})(scope, receive, send)
            return
        await self.app(scope, receive, send)


_SECURITY_RESPONSES = {
    "401": "no API key, or an invalid one (WWW-Authenticate: Bearer)",
    "403": "the key lacks the scope this route needs",
    "429": "over the key's rate, or too many refused credentials from this address (Retry-After)",
}


def document_security(app: FastAPI, *, open_read: bool = False) -> None:
    """Declare the bearer scheme in the OpenAPI document and mark every route that needs a scope."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        components = schema.setdefault("components", {})
        components["securitySchemes"] = {
            "bearer": {"type": "http", "scheme": "bearer", "description": "an API key: Authorization: Bearer smk_..."},
            "access_token": {"type": "apiKey", "in": "query", "name": "access_token",
                             "description": "the same key as a query parameter (for EventSource)"},
        }
        problem = {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}}
        for path, item in schema.get("paths", {}).items():
            for method, operation in item.items():
                need = required_scope(method.upper(), path)
                if need is None:
                    continue
                security: list[dict[str, list[str]]] = [{"bearer": []}, {"access_token": []}]
                if open_read and need == "read":
                    security.append({})  # readable without a key too
                operation["security"] = security
                operation["description"] = (operation.get("description", "") + f"\n\nNeeds an API key with "
                                            f"the `{need}` scope.").strip()
                for status, text in _SECURITY_RESPONSES.items():
                    operation.setdefault("responses", {}).setdefault(status, {"description": text,
                                                                              "content": problem})
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


__all__ = ["SCOPES", "ApiKey", "AuthMiddleware", "AuthSettings", "KeyStore", "RateLimiter", "ScopeName",
           "document_security", "ensure_store", "new_key", "required_scope"]
