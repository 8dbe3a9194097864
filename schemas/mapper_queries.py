"""The mapper's queries: one typed request and reply model per operation, and the one table both ends use.

A query goes to ``maps/{map_id}/q/{op}``, ``robots/{robot_id}/q/{op}`` or ``mappers/{node_id}/q/{op}``
(schemas/keys.py; the ``scope`` of its entry says which). ``MAPPER_QUERIES`` maps each ``op`` to its
request and reply models: the mapper node registers one handler per entry (services/mapper/node.py), the
api's ``RemoteBackend`` builds requests and parses replies through the same entries
(services/api/remote_backend.py), and services/runtime/queries.py does the framing for both, so a new
query is one entry here, one handler and one backend method.

Requests travel as selector parameters (``?tx=3;ty=-1``, readable in a ``z_get``), each field as its text
(``Bbox`` as four comma-separated numbers); one with ``body=True`` travels as a JSON payload instead (its
fields are nested). Replies travel as SMF1 frames (services/runtime/transport.py): the reply model is the
JSON header, and an entry with ``array=True`` has a numpy array after it as raw bytes, never as JSON.

This module imports no local package but ``schemas``: both ends, and tests, read it without loading a role.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, field_validator

from schemas.api import MapSummary, RouteResult, StateGraph, StateSpec, WallSegmentOut

# Which key family a query lives under: maps/{id}/q, robots/{id}/q or mappers/{id}/q.
Scope = Literal["map", "robot", "mapper"]


class QueryModel(BaseModel):
    """Base of the requests and replies defined here: closed (a misspelt field is refused, never ignored)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


# ---------------------------------------------------------------------------------------- parameters


def _parse_bbox(value: Any) -> Any:
    # On the wire a bbox is "x_min,y_min,x_max,y_max" (map metres); in Python a 4-tuple.
    if not isinstance(value, str):
        return value
    try:
        x0, y0, x1, y1 = (float(v) for v in value.split(","))
    except ValueError:
        msg = "bbox must be four comma-separated numbers"
        raise ValueError(msg) from None
    return x0, y0, x1, y1


# x_min, y_min, x_max, y_max in map metres; None: the map's bounds.
Bbox = Annotated[tuple[float, float, float, float], BeforeValidator(_parse_bbox)]


def _param_text(value: Any) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return repr(value)  # round-trips exactly, nan and inf included
    if isinstance(value, tuple):
        return ",".join(repr(float(v)) for v in value)
    return str(value)


# ---------------------------------------------------------------------------------------- map queries


class SummaryRequest(QueryModel):
    """The map's summary; listable: ``maps/*/q/summary`` answers one reply per map a mapper holds."""


class RegionVersionRequest(QueryModel):
    bbox: Bbox | None = None


class RegionVersionReply(QueryModel):
    version: int


class RegionRequest(QueryModel):
    bbox: Bbox | None = None


class GridReply(QueryModel):
    """Header of a dense float32 log-odds array (rows = y, row 0 at the lowest y) that follows as raw bytes."""

    origin: tuple[float, float] = Field(description="map metres of the lower-left corner of cell [0, 0]")
    resolution_m: float
    version: int


class RegionReply(GridReply):
    pass


class DynamicRequest(QueryModel):
    bbox: Bbox | None = None


class DynamicReply(GridReply):
    pass


class TileRequest(QueryModel):
    tx: int
    ty: int


class TileReply(QueryModel):
    """Header of one global tile; its (T, T) array follows, or none for a tile never written."""

    version: int
    resolution_m: float
    tile_cells: int


class ChangesRequest(QueryModel):
    since: int = Field(description="map version the asker has seen")


class ChangesReply(QueryModel):
    records: list[tuple[int, list[tuple[int, int]]]] = Field(description="(version, [(tx, ty), ...]) in order")
    complete: bool = Field(description="False when the change log no longer reaches back to ``since``")
    version: int


class ContributionsRequest(QueryModel):
    pass


class ContributionsReply(QueryModel):
    weights: dict[str, float] = Field(description="robot_id -> weight of every robot that contributed")


class WeightRequest(QueryModel):
    """Re-weight (0 removes) one robot's contribution; the mapper rebuilds the map."""

    robot: str
    weight: float


class WeightReply(QueryModel):
    version: int = Field(description="the map's version after the rebuild")


class LinesRequest(QueryModel):
    pass


class LinesReply(QueryModel):
    segments: list[WallSegmentOut]
    version: int


class GraphRequest(QueryModel):
    smoothing: float = 0.0


class GraphRouteRequest(QueryModel):
    start: StateSpec
    goal: StateSpec
    smoothing: float = 0.0


class RenderAtRequest(QueryModel):
    resolution_m: float
    bbox: Bbox | None = None

    @field_validator("resolution_m")
    @classmethod
    def _positive(cls, value: float) -> float:
        if not value > 0:  # nan too
            msg = "resolution_m must be a positive number"
            raise ValueError(msg)
        return value


class RenderAtReply(GridReply):
    pass


# ---------------------------------------------------------------------------------------- robot queries


class PoseRequest(QueryModel):
    pass


class PoseReply(QueryModel):
    pose: tuple[float, float, float] = Field(description="x_m, y_m, yaw_rad at the last integrated scan")
    covariance: list[float] = Field(description="the pose's 3 x 3 covariance, row-major")
    accounts: dict[str, dict[str, Any]] = Field(description="map_id -> what became of its readings on that map "
                                                "(services/mapper/accounting.py RobotAccount.to_dict)")
    map_id: str | None = Field(description="the map it writes into now")


class LocalGridRequest(QueryModel):
    blurred: bool = Field(False, description="the predictive form under the anchor's pose error")


class LocalGridReply(QueryModel):
    map_id: str
    origin: tuple[float, float]
    resolution_m: float
    anchor_pose: tuple[float, float, float]
    anchor_covariance: list[float]


# ---------------------------------------------------------------------------------------- node queries


class HealthRequest(QueryModel):
    """A node's health; listable: ``mappers/*/q/health`` answers once per mapper, under its own node id."""


class HealthReply(QueryModel):
    node_id: str
    owned: list[str]
    maps: list[str]
    expected: dict[str, int] = Field(description="next rseq the mapper expects, per map")
    lag: int
    last_jseq: int
    applied: int
    caught_up: bool
    snapshot_floor: dict[str, int] = Field(description="release position every kept snapshot reached, per map")
    stats: dict[str, Any] = Field(description="MapperService.stats (histogram edges: 1e308 for infinity)")


# ---------------------------------------------------------------------------------------- the table

Req = TypeVar("Req", bound=BaseModel)
Rep = TypeVar("Rep", bound=BaseModel)


@dataclass(frozen=True)
class MapperQuery(Generic[Req, Rep]):
    """One operation: its name (the last chunk of the key), key family, request and reply models.

    ``array``: the reply frame carries an array after its header. ``body``: the request travels as a JSON
    payload, not as selector parameters. ``listable``: asked with ``*`` for the id, every mapper answers
    once per id it holds.
    """

    op: str
    scope: Scope
    request: type[Req]
    reply: type[Rep]
    array: bool = False
    body: bool = False
    listable: bool = False

    def params(self, request: Req) -> str:
        """The request as selector parameters (``a=1;b=2``; unset optional fields left out)."""
        if self.body:
            return ""
        values = request.model_dump(exclude_defaults=True)
        return ";".join(f"{name}={_param_text(value)}" for name, value in values.items() if value is not None)

    def payload(self, request: Req) -> bytes | None:
        return json.dumps(request.model_dump(exclude_none=True)).encode() if self.body else None

    def parse_request(self, params: Iterable[tuple[str, str]], payload: bytes | None) -> Req:
        """The request from a query's parameters (or body); raises QueryRequestError saying what is wrong."""
        try:
            if self.body:
                return self.request.model_validate_json(payload or b"{}")
            # Zenoh reserves parameters starting with "_" (e.g. _anyke): they are not the request's.
            return self.request.model_validate({k: v for k, v in params if not k.startswith("_")})
        except ValidationError as exc:
            raise QueryRequestError(f"{self.op} query: {describe(exc)}") from None

    def parse_reply(self, header: dict[str, Any]) -> Rep:
        """The reply model from a frame header (without the frame's own ``array`` entry)."""
        return self.reply.model_validate({k: v for k, v in header.items() if k != "array"} if self.array else header)


class QueryRequestError(ValueError):
    """A request that does not fit its model (services turn it into a 422 problem)."""


def describe(exc: ValidationError) -> str:
    """The first problem of a validation error, without echoing the input (it may be huge or non-finite)."""
    first = exc.errors(include_url=False)[0]
    where = ".".join(str(p) for p in first.get("loc", ())) or "request"
    if first.get("type") == "value_error" and "error" in first.get("ctx", {}):
        return str(first["ctx"]["error"])  # our own validators' messages, as written
    return f"{where}: {first.get('msg', 'invalid')}"


SUMMARY = MapperQuery("summary", "map", SummaryRequest, MapSummary, listable=True)
REGION_VERSION = MapperQuery("region_version", "map", RegionVersionRequest, RegionVersionReply)
REGION = MapperQuery("region", "map", RegionRequest, RegionReply, array=True)
DYNAMIC = MapperQuery("dynamic", "map", DynamicRequest, DynamicReply, array=True)
TILE = MapperQuery("tile", "map", TileRequest, TileReply, array=True)
CHANGES = MapperQuery("changes", "map", ChangesRequest, ChangesReply)
CONTRIBUTIONS = MapperQuery("contributions", "map", ContributionsRequest, ContributionsReply)
WEIGHT = MapperQuery("weight", "map", WeightRequest, WeightReply)
LINES = MapperQuery("lines", "map", LinesRequest, LinesReply)
GRAPH = MapperQuery("graph", "map", GraphRequest, StateGraph)
GRAPH_ROUTE = MapperQuery("graph_route", "map", GraphRouteRequest, RouteResult, body=True)
RENDER_AT = MapperQuery("render_at", "map", RenderAtRequest, RenderAtReply, array=True)
POSE = MapperQuery("pose", "robot", PoseRequest, PoseReply)
LOCAL_GRID = MapperQuery("local-grid", "robot", LocalGridRequest, LocalGridReply, array=True)
HEALTH = MapperQuery("health", "mapper", HealthRequest, HealthReply, listable=True)

MAPPER_QUERIES: dict[str, MapperQuery[Any, Any]] = {q.op: q for q in (
    SUMMARY, REGION_VERSION, REGION, DYNAMIC, TILE, CHANGES, CONTRIBUTIONS, WEIGHT, LINES, GRAPH, GRAPH_ROUTE,
    RENDER_AT, POSE, LOCAL_GRID, HEALTH,
)}  # fmt: skip

