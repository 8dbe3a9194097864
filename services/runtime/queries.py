"""Both ends of the mapper's typed queries (schemas/mapper_queries.py) over zenoh.

``QueryTable`` is the serving end: one handler per entry of ``MAPPER_QUERIES`` of a scope, keyed by op (no
chain of op strings), turned into a transport ``Handler`` for a ``QueryServer``. It parses the request
through the entry's model and frames the reply model (and its array) as the entry says; an unknown op is a
404 and a request that does not fit its model a 422, as error replies, never an internal error.

``ask_one`` and ``ask_all`` are the asking end: they build the selector and payload from a request model
and parse the reply frames through the same entry, so a reply that does not fit is reported as an
unavailable mapper (a 503), never handed on half parsed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh
from pydantic import BaseModel, ValidationError

from schemas.mapper_queries import MAPPER_QUERIES, MapperQuery, QueryRequestError, Rep, Req, Scope, describe
from services.runtime.errors import BadRequestError, NotFoundError, UnavailableError
from services.runtime.transport import (
    QUERY_TIMEOUT_S,
    Handler,
    array_frame,
    array_of,
    frame,
    get_all,
    get_one,
    raise_error,
    unframe,
)

# What a handler returns: the reply model, and the array that follows it for an entry with array=True.
Answer = tuple[BaseModel, np.ndarray | None]
# A handler gets the id the key names (map, robot or node id) and the parsed request.
QueryHandler = Callable[[str, Any], Answer]


def encode_reply(query: MapperQuery[Any, Any], answer: Answer) -> bytes:
    reply, array = answer
    # Python-mode dump then json.dumps (in frame): nan and infinity stay JSON constants, as they always were.
    header = reply.model_dump()
    return array_frame(header, array) if query.array else frame(header)


def decode_reply(query: MapperQuery[Req, Rep], payload: tuple[dict[str, Any], bytes]) -> tuple[Rep, np.ndarray | None]:
    header, body = payload
    try:
        reply = query.parse_reply(header)
    except ValidationError as exc:
        msg = f"malformed {query.op} reply from a mapper: {describe(exc)}"
        raise UnavailableError(msg) from None
    return reply, array_of(header, body) if query.array else None


class QueryTable:
    """The handlers of one scope's queries; ``route`` serves a key expression ``.../{id}/q/*`` with them.

    ``key_of(id, op)`` builds a reply's key (a listing answers under each id's own key); ``held()`` lists
    the ids a listing answers for.
    """

    def __init__(self, scope: Scope, handlers: dict[str, QueryHandler], key_of: Callable[[str, str], str],
                 held: Callable[[], list[str]] | None = None) -> None:
        expected = {op for op, q in MAPPER_QUERIES.items() if q.scope == scope}
        if set(handlers) != expected:
            msg = f"{scope} queries without a handler: {sorted(expected - set(handlers))}, " \
                  f"handlers of no {scope} query: {sorted(set(handlers) - expected)}"
            raise ValueError(msg)
        self.scope = scope
        self.handlers = handlers
        self._key_of = key_of
        self._held = held

    def lookup(self, op: str) -> MapperQuery[Any, Any]:
        query = MAPPER_QUERIES.get(op)
        if query is None or query.scope != self.scope:
            msg = f"unknown {self.scope} query {op!r}"
            raise NotFoundError(msg)
        return query

    def answer(self, target: str, op: str, params: list[tuple[str, str]],
               payload: bytes | None) -> list[tuple[str, bytes]]:
        """The (key, frame) replies to one query; raises SonarmapError for the error reply."""
        query = self.lookup(op)
        try:
            request = query.parse_request(params, payload)
        except QueryRequestError as exc:
            raise BadRequestError(str(exc)) from None
        handler = self.handlers[op]
        if target == "*":  # a listing: one reply per id held here
            if not query.listable or self._held is None:
                msg = f"{op} cannot be listed (only {[q.op for q in MAPPER_QUERIES.values() if q.listable]})"
                raise BadRequestError(msg)
            return [(self._key_of(t, op), encode_reply(query, handler(t, request))) for t in self._held()]
        return [(self._key_of(target, op), encode_reply(query, handler(target, request)))]

    def route(self) -> Handler:
        """A transport Handler: the id and op are the key's third-last and last chunks (``.../{id}/q/{op}``)."""

        def serve(zq: zenoh.Query) -> list[tuple[str, bytes]]:
            parts = str(zq.key_expr).split("/")
            payload = zq.payload.to_bytes() if zq.payload is not None else None
            return self.answer(parts[-3], parts[-1], parameters(str(zq.parameters)), payload)

        return serve


def parameters(text: str) -> list[tuple[str, str]]:
    """A selector's parameters ``a=1;b=2`` as (name, value) pairs (zenoh's own syntax: ';' then '=')."""
    return [(name, value) for name, _, value in (p.partition("=") for p in text.split(";") if p)]


def selector(key: str, query: MapperQuery[Req, Rep], request: Req) -> str:
    params = query.params(request)
    return f"{key}?{params}" if params else key


def ask_one(session: zenoh.Session, key: str, query: MapperQuery[Req, Rep], request: Req, *,
            timeout_s: float = QUERY_TIMEOUT_S, what: str = "the mapper") -> tuple[Rep, np.ndarray | None]:
    """The first ok reply, parsed; an error reply raised as the exception the mapper raised (get_one)."""
    got = get_one(session, selector(key, query, request), query.payload(request), timeout_s=timeout_s, what=what)
    return decode_reply(query, got)


def ask_all(session: zenoh.Session, key: str, query: MapperQuery[Req, Rep], request: Req, *,
            timeout_s: float = QUERY_TIMEOUT_S, errors: bool = False) -> list[tuple[Rep, np.ndarray | None]]:
    """Every ok reply from every matching mapper, parsed; error replies skipped, or raised if ``errors``."""
    out = []
    for _, ok, err in get_all(session, selector(key, query, request), query.payload(request), timeout_s):
        if ok is not None:
            out.append(decode_reply(query, unframe(ok)))
        elif err is not None and errors:
            raise_error(err)
    return out

