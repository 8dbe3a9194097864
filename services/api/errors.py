"""The one place where errors become HTTP problem responses (RFC 9457, application/problem+json).

    NotFoundError                     -> 404
    BadRequestError (RegionTooLarge)  -> 422
    UnavailableError                  -> 503 (Retry-After); its ``problem_kind`` names the type
                                         (planner-busy: as many plans running as the server allows)
    RequestValidationError            -> 422, without echoing the rejected input
    starlette HTTPException           -> its own status (404 unknown path, 405, ...)
    request body over the limit       -> 413 (BodyLimitMiddleware)
    anything else                     -> 500, logged, no internals in the body

Validation errors never echo input: a NaN or infinity in the echo once made the error handler
itself fail with a 500 (docs/zenoh.md, "HTTP side").
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from schemas.api import Problem
from services.runtime.errors import BadRequestError, NotFoundError, RegionTooLargeError, UnavailableError

logger = logging.getLogger(__name__)

PROBLEM_MEDIA_TYPE = "application/problem+json"
_TYPE_PREFIX = "urn:sonarmap:problem:"
_MAX_DETAIL_CHARS = 500
_MAX_VALIDATION_ITEMS = 5
RETRY_AFTER_S = 1


def problem_response(
    status: int,
    detail: str | None = None,
    *,
    kind: str | None = None,
    instance: str | None = None,
    headers: Mapping[str, str] | None = None,
) -> Response:
    """A problem+json response; kind names the problem type (``urn:sonarmap:problem:<kind>``)."""
    problem = Problem(
        type=f"{_TYPE_PREFIX}{kind}" if kind else "about:blank",
        title=HTTPStatus(status).phrase,
        status=status,
        detail=detail[:_MAX_DETAIL_CHARS] if detail else None,
        instance=instance,
    )
    return Response(
        content=problem.model_dump_json(exclude_none=True),
        status_code=status,
        media_type=PROBLEM_MEDIA_TYPE,
        headers=headers,
    )


async def _not_found(request: Request, exc: Exception) -> Response:
    return problem_response(404, str(exc), kind="not-found", instance=request.url.path)


async def _bad_request(request: Request, exc: Exception) -> Response:
    kind = "region-too-large" if isinstance(exc, RegionTooLargeError) else "bad-request"
    return problem_response(422, str(exc), kind=kind, instance=request.url.path)


async def _unavailable(request: Request, exc: Exception) -> Response:
    return problem_response(
        503,
        str(exc),
        kind=str(getattr(exc, "problem_kind", "unavailable")),
        instance=request.url.path,
        headers={"Retry-After": str(RETRY_AFTER_S)},
    )


def _describe_validation(exc: RequestValidationError) -> str:
    parts = []
    for error in exc.errors()[:_MAX_VALIDATION_ITEMS]:
        location = ".".join(str(item) for item in error.get("loc", ()))
        parts.append(f"{location}: {error.get('msg', 'invalid')}")
    return "; ".join(parts) or "invalid request"


async def _validation(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    return problem_response(422, _describe_validation(exc), kind="validation", instance=request.url.path)


async def _http_exception(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    status = exc.status_code
    if status < 400:
        # No body for 304 and friends; keep whatever headers the raiser set.
        return Response(status_code=status, headers=exc.headers)
    detail: str | None = exc.detail if isinstance(exc.detail, str) else None
    if detail == HTTPStatus(status).phrase:
        detail = None
    return problem_response(status, detail, instance=request.url.path, headers=exc.headers)


async def _internal(request: Request, exc: Exception) -> Response:
    logger.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return problem_response(500, "internal error; see the server log", kind="internal")


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(NotFoundError, _not_found)
    app.add_exception_handler(BadRequestError, _bad_request)
    app.add_exception_handler(UnavailableError, _unavailable)
    app.add_exception_handler(RequestValidationError, _validation)
    app.add_exception_handler(StarletteHTTPException, _http_exception)
    app.add_exception_handler(Exception, _internal)
    _document_problems(app)


def _document_problems(app: FastAPI) -> None:
    """Say in the OpenAPI document what the handlers send: every 4xx and 5xx body is a Problem in
    application/problem+json (FastAPI documents application/json, and its own HTTPValidationError for
    the automatic 422, which is never sent), and a JSON body that does not parse is a 400."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        problem = {"$ref": "#/components/schemas/Problem"}
        schema.setdefault("components", {}).setdefault("schemas", {}).setdefault(
            "Problem", Problem.model_json_schema(ref_template="#/components/schemas/{model}"))
        for path_item in schema.get("paths", {}).values():
            for operation in path_item.values():
                if "application/json" in operation.get("requestBody", {}).get("content", {}):
                    operation["responses"].setdefault("400", {"description": "the body is not JSON",
                                                              "content": {}})
                for status, response in operation.get("responses", {}).items():
                    if status[:1] in ("4", "5") and "content" in response:
                        response["content"] = {PROBLEM_MEDIA_TYPE: {"schema": problem}}
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


class BodyLimitMiddleware:
    """Refuses request bodies over max_bytes with a 413 problem, chunked or not.

    The body is read (at most max_bytes of it) before the app runs, so the limit holds even for
    routes that never read their body. Before answering 413 it reads and discards up to another
    max_bytes, so a client that writes its whole body before reading (http.client, urllib) gets the
    413 rather than a broken pipe; a bigger body is cut off by closing the connection.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if self._declared_length(scope) > 2 * self.max_bytes:
            await self._refuse(scope, receive, send, drained=False)
            return
        chunks: list[bytes] = []
        size = 0
        more_body = True
        while more_body:
            message = await receive()
            if message["type"] != "http.request":
                # Client went away while sending: nothing to answer.
                return
            chunk = message.get("body", b"")
            more_body = message.get("more_body", False)
            size += len(chunk)
            if size > self.max_bytes:
                drained = not more_body or await self._drain(receive, self.max_bytes)
                await self._refuse(scope, receive, send, drained=drained)
                return
            chunks.append(chunk)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": b"".join(chunks), "more_body": False}

        await self.app(scope, replay, send)

    @staticmethod
    def _declared_length(scope: Scope) -> int:
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    return int(value)
                except ValueError:
                    return 0
        return 0

    @staticmethod
    async def _drain(receive: Receive, budget: int) -> bool:
        """Reads the rest of the body, up to budget bytes; True if the body ended within it."""
        drained = 0
        while drained <= budget:
            message = await receive()
            if message["type"] != "http.request":
                return False
            drained += len(message.get("body", b""))
            if not message.get("more_body", False):
                return drained <= budget
        return False

    async def _refuse(self, scope: Scope, receive: Receive, send: Send, *, drained: bool) -> None:
        response = problem_response(
            413,
            f"request body over {self.max_bytes} bytes",
            kind="body-too-large",
            instance=scope.get("path"),
            headers=None if drained else {"Connection": "close"},
        )
        await response(scope, receive, send)
