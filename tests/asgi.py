"""A blocking client over an ASGI app (httpx.ASGITransport, event loop in an anyio portal thread).

fastapi.testclient warns (deprecated transport) and warnings are errors in this suite.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from functools import partial
from typing import Any

import anyio
import httpx


class SyncClient:
    """A blocking facade over httpx.AsyncClient + ASGITransport (the event loop runs in a portal thread)."""

    def __init__(self, portal: Any, client: httpx.AsyncClient) -> None:
        self._portal = portal
        self._client = client

    def get(self, url: str, **kwargs: Any) -> httpx.Response:
        return self.request("GET", url, **kwargs)

    def request(self, method: str, url: str, **kwargs: Any) -> httpx.Response:
        response: httpx.Response = self._portal.call(partial(self._client.request, method, url, **kwargs))
        return response


@contextmanager
def open_client(app: Any, *, raise_app_exceptions: bool = True) -> Iterator[SyncClient]:
    transport = httpx.ASGITransport(app=app, raise_app_exceptions=raise_app_exceptions)
    with anyio.from_thread.start_blocking_portal() as portal:
        client = httpx.AsyncClient(transport=transport, base_url="http://testserver")
        try:
            yield SyncClient(portal, client)
        finally:
            portal.call(client.aclose)


