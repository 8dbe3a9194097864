"""The mapper's typed queries (schemas/mapper_queries.py): the one table, its handlers on the mapper node,
the clear error replies to bad requests, and the api's RemoteBackend reading through it the same data the
in-process backend reads (over a loopback session that hands each zenoh ``get`` to the node's tables)."""

from __future__ import annotations

import json
from types import SimpleNamespace
from typing import Any, cast

import numpy as np
import pytest
import zenoh
from pydantic import BaseModel

from schemas import mapper_queries as mq
from schemas.keys import KeySpace
from services.api.remote_backend import RemoteBackend
from services.embedded.backend import EmbeddedBackend
from services.mapper.node import HANDLERS, MapperNode
from services.mapper.service import MapperSettings
from services.runtime.errors import BadRequestError, NotFoundError, SonarmapError
from services.runtime.queries import QueryTable, decode_reply, parameters
from services.runtime.transport import error_payload, raise_error, unframe
from tests.unit.test_mapper_service import observations

KEYS = KeySpace()


def test_every_op_has_request_and_reply_models_and_a_mapper_handler() -> None:
    assert set(HANDLERS) == set(mq.MAPPER_QUERIES)
    for op, query in mq.MAPPER_QUERIES.items():
        assert query.op == op
        assert issubclass(query.request, BaseModel) and issubclass(query.reply, BaseModel), op
        assert query.scope in ("map", "robot", "mapper"), op
        assert callable(HANDLERS[op]), op
    assert {q.op for q in mq.MAPPER_QUERIES.values() if q.listable} == {"summary", "health"}


def test_a_table_without_a_handler_for_every_op_of_its_scope_is_refused() -> None:
    with pytest.raises(ValueError, match="without a handler"):
        QueryTable("robot", {"pose": lambda _id, _req: (mq.PoseRequest(), None)}, KEYS.robot_query)


def _node() -> MapperNode:
    node = MapperNode(cast(zenoh.Session, None), KEYS, MapperSettings())
    obs = observations("lab", "r1", 150, 1)
    node.mapper.apply(obs)
    node._expected["lab"] = len(obs)
    return node


@pytest.fixture(scope="module")
def node() -> MapperNode:
    return _node()


def _status(exc: SonarmapError) -> int:
    return int(json.loads(error_payload(exc))["status"])


Case = tuple[mq.Scope, str, str, list[tuple[str, str]], bytes | None, int, str]


@pytest.mark.parametrize("case", [
    ("map", "lab", "no_such_op", [], None, 404, "unknown map query 'no_such_op'"),
    ("map", "lab", "pose", [], None, 404, "unknown map query 'pose'"),  # a robot query asked of a map
    ("robot", "r1", "tile", [], None, 404, "unknown robot query 'tile'"),
    ("map", "lab", "tile", [("tx", "1")], None, 422, "tile query: ty: Field required"),
    ("map", "lab", "tile", [("tx", "one"), ("ty", "0")], None, 422, "tile query: tx: Input should be a valid integer"),
    ("map", "lab", "tile", [("tx", "1"), ("ty", "0"), ("tz", "0")], None, 422, "tz: Extra inputs are not permitted"),
    ("map", "lab", "region", [("bbox", "1,2,3")], None, 422, "bbox must be four comma-separated numbers"),
    ("map", "lab", "render_at", [("resolution_m", "0")], None, 422, "resolution_m must be a positive number"),
    ("map", "lab", "weight", [("robot", "r1")], None, 422, "weight query: weight: Field required"),
    ("map", "lab", "graph_route", [], b"{not json", 422, "graph_route query: request: Invalid JSON"),
    ("map", "lab", "graph_route", [], b'{"start": {"state": "a"}}', 422, "graph_route query: goal: Field required"),
    ("map", "*", "tile", [("tx", "0"), ("ty", "0")], None, 422, "tile cannot be listed"),
    ("map", "nowhere", "summary", [], None, 404, "nowhere"),
    ("robot", "r9", "pose", [], None, 404, "robot 'r9' is not tracked here"),
])  # fmt: skip
def test_bad_requests_get_a_clear_4xx_error(node: MapperNode, case: Case) -> None:
    """(scope, id, op, parameters, body, status, detail): unknown ops are 404, requests that do not fit their
    model 422, and the detail says what is wrong."""
    scope, target, op, params, body, status, detail = case
    table = node.query_tables()[scope]
    with pytest.raises(SonarmapError) as caught:
        table.answer(target, op, params, body)
    assert _status(caught.value) == status
    assert detail in str(caught.value)
    # The api side raises the same class again (services/api/errors.py then answers 404 or 422).
    with pytest.raises(NotFoundError if status == 404 else BadRequestError, match=detail[:20].replace("(", r"\(")):
        raise_error(error_payload(caught.value))


def test_zenoh_reserved_parameters_are_not_part_of_the_request(node: MapperNode) -> None:
    table = node.query_tables()["map"]
    [(key, payload)] = table.answer("lab", "tile", parameters("tx=0;ty=0;_anyke"), None)
    assert key == KEYS.map_query("lab", "tile")
    reply, _ = decode_reply(mq.TILE, unframe(payload))
    assert reply.tile_cells > 0


def test_a_listing_answers_once_per_id_held(node: MapperNode) -> None:
    replies = node.query_tables()["map"].answer("*", "summary", [], None)
    assert [k for k, _ in replies] == [KEYS.map_query("lab", "summary")]
    # The api asks every mapper's health with mappers/*/q/health: each answers under its own id.
    [(key, payload)] = node.query_tables()["mapper"].answer("*", "health", [], None)
    assert key == KEYS.mapper_query(node.node_id, "health")
    health, _ = decode_reply(mq.HEALTH, unframe(payload))
    assert health.node_id == node.node_id and health.expected == {"lab": 150} and health.maps == ["lab"]


# ---------------------------------------------------------------------------------------- loopback


class _Loopback:
    """Just enough of a zenoh session for RemoteBackend: each ``get`` is answered by the node's tables."""

    def __init__(self, node: MapperNode) -> None:
        self._tables = node.query_tables()
        self._scopes: dict[str, mq.Scope] = {"maps": "map", "robots": "robot", "mappers": "mapper"}

    def declare_subscriber(self, _key: str, _callback: Any) -> Any:
        return SimpleNamespace(undeclare=lambda: None)

    def get(self, selector: str, payload: bytes | None = None, **_: Any) -> list[Any]:
        key, _, params = selector.partition("?")
        parts = key.split("/")
        try:
            answers = self._tables[self._scopes[parts[-4]]].answer(parts[-3], parts[-1], parameters(params), payload)
        except SonarmapError as exc:
            return [SimpleNamespace(ok=None, err=SimpleNamespace(payload=_Bytes(error_payload(exc))))]
        return [SimpleNamespace(ok=SimpleNamespace(key_expr=k, payload=_Bytes(p)), err=None) for k, p in answers]


class _Bytes:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


def _same(a: Any, b: Any) -> None:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype
    elif hasattr(a, "__dataclass_fields__"):
        for name in a.__dataclass_fields__:
            _same(getattr(a, name), getattr(b, name))
    elif isinstance(a, tuple | list):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _same(x, y)
    else:
        assert a == b


def _outcome(call: Any) -> Any:
    try:
        return call()
    except SonarmapError as exc:
        return (type(exc), str(exc))


def test_the_remote_backend_reads_what_the_in_process_backend_reads(node: MapperNode) -> None:
    remote = RemoteBackend(cast(zenoh.Session, _Loopback(node)), KEYS)
    local = EmbeddedBackend(node.mapper, cast(Any, None))
    summary = local.map_summary("lab")
    bounds = summary.bounds
    bbox = (bounds.x_min_m, bounds.y_min_m, bounds.x_max_m, bounds.y_max_m)
    calls = {
        "list_maps": lambda b: b.list_maps(),
        "map_summary": lambda b: b.map_summary("lab"),
        "read_region": lambda b: b.read_region("lab", None),
        "read_region bbox": lambda b: b.read_region("lab", bbox),
        "region_version": lambda b: b.region_version("lab", bbox),
        "read_dynamic": lambda b: b.read_dynamic("lab", None),
        "read_tile": lambda b: b.read_tile("lab", 0, 0),
        "read_tile unwritten": lambda b: b.read_tile("lab", 99, -99),
        "changes_since": lambda b: b.changes_since("lab", 3),
        "contributions": lambda b: b.contributions("lab"),
        "read_region_at": lambda b: b.read_region_at("lab", 0.1, bbox),
        "graph": lambda b: b.graph("lab", 0.5),
        "graph bad": lambda b: b.graph("lab", -1.0),
        "lines": lambda b: b.lines("lab"),
        "local_grid": lambda b: b.local_grid("r1"),
        "local_grid blurred": lambda b: b.local_grid("r1", blurred=True),
        "unknown map": lambda b: b.read_tile("nowhere", 0, 0),
        "unknown robot": lambda b: b.local_grid("r9"),
    }
    for name, call in calls.items():
        got, want = _outcome(lambda c=call: c(remote)), _outcome(lambda c=call: c(local))
        try:
            _same(got, want)
        except AssertionError as exc:
            raise AssertionError(f"{name}: {got!r} != {want!r}") from exc
    assert remote.mapper_stats().keys() == local.mapper_stats().keys()
