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
per client address); a bad key is still refused.
"""

from __future__ import annotations

import math
import re
import threading
import time
from dataclasses import dataclass, field

from starlette.types import ASGIApp, Receive, Scope, Send

from services.api.errors import problem_response
from services.api.keys import SCOPES, ApiKey, KeyStore, ScopeName, ensure_store, new_key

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


__all__ = ["SCOPES", "ApiKey", "AuthMiddleware", "AuthSettings", "KeyStore", "RateLimiter", "ScopeName",
           "ensure_store", "new_key", "required_scope"]
