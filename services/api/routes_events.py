"""One server-sent-events stream per viewer page: tile changes, robot poses and published plans of a map.

``GET /v1/maps/{map_id}/events`` sends, in this order of ids:

- ``snapshot`` (a new stream: every tile with data and its version, the map summary), or ``resync`` (same
  payload) when the client's id is older than the change log reaches;
- ``tiles``: one per change record of the map (the tiles it changed);
- ``poses``: robots on the map whose pose or stale state changed (every robot on a new connection);
- ``plan``: a plan published with ``POST /v1/maps/{map_id}/plans``.

**Event ids** are ``"V.S"``: V is the map version every tile change up to which has been sent, S counts the
events sent since at that V (0 for a snapshot, resync or tiles event). Ids compare as (V, S) pairs and
strictly increase on a stream, also while robots move and the map does not change. The map version is the
one sequence every api replica shares, so a browser that reconnects (to any replica) with
``Last-Event-ID: V.S`` gets every tile change after V replayed from the map's change log, or a ``resync``;
new ids continue after (V, S). Poses and plans are state, not history: a reconnect gets the current
pose of every robot and the latest plan, not the poses it missed (a trail has a gap), and plans are held
by the replica they were published on. A plain ``V`` (the ids of ``/updates``) reads as ``V.0``.
"""

from __future__ import annotations

import asyncio
import re
import threading
import time
import uuid
from collections import deque
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, Query, Request
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool
from starlette.responses import StreamingResponse

from schemas.api import (
    PlanIn,
    PosesEvent,
    Problem,
    PublishedPlan,
    RobotState,
    SnapshotEvent,
    TileRef,
    TilesEvent,
    ViewerRobot,
)
from services.api.backend import MapBackend
from services.api.deps import BackendDep, MapIdPath, lazy_state
from services.api.routes_planning import PlanningDep
from services.api.routes_tiles import tile_versions  # the snapshot of /updates, shared
from services.runtime.errors import BadRequestError

router = APIRouter(prefix="/v1/maps", tags=["events"])

_PROBLEMS: dict[int | str, dict[str, Any]] = {
    404: {"model": Problem, "description": "unknown map"},
    422: {"model": Problem, "description": "bad Last-Event-ID or stream parameter; a plan that cannot succeed"},
    503: {"model": Problem, "description": "backend unavailable; planner out of time"},
}
POLL_S = 0.1
KEEPALIVE_S = 15.0
MAX_STREAM_S = 24 * 3600.0
PLANS_KEPT = 64
_ID = re.compile(r"^(\d{1,18})(?:\.(\d{1,18}))?$")


@dataclass(frozen=True, order=True)
class EventId:
    """(version, sub) of an event; its text form is ``"version.sub"``."""

    version: int
    sub: int = 0

    def __str__(self) -> str:
        return f"{self.version}.{self.sub}"

    def next(self) -> EventId:
        return EventId(self.version, self.sub + 1)

    @classmethod
    def parse(cls, text: str) -> EventId:
        """``"V.S"`` or ``"V"``; raises BadRequestError for anything else."""
        match = _ID.match(text.strip())
        if match is None:
            msg = "Last-Event-ID must be 'VERSION.SUB' or 'VERSION' (non-negative integers)"
            raise BadRequestError(msg)
        return cls(int(match.group(1)), int(match.group(2) or 0))


class PlanBoard:
    """The plans published on this replica, the newest PLANS_KEPT of them, numbered in publishing order."""

    def __init__(self, keep: int = PLANS_KEPT) -> None:
        self._lock = threading.Lock()
        self._plans: deque[tuple[int, PublishedPlan]] = deque(maxlen=keep)
        self._seq = 0

    def publish(self, plan: PublishedPlan) -> None:
        with self._lock:
            self._seq += 1
            self._plans.append((self._seq, plan))

    def after(self, map_id: str, seq: int) -> tuple[int, list[PublishedPlan]]:
        """(the board's current number, the map's plans published after number seq)."""
        with self._lock:
            return self._seq, [p for s, p in self._plans if s > seq and p.map_id == map_id]

    def latest(self, map_id: str) -> tuple[int, list[PublishedPlan]]:
        """(the board's current number, [the map's newest plan] or [])."""
        with self._lock:
            mine = [p for _, p in self._plans if p.map_id == map_id]
            return self._seq, mine[-1:]


async def get_plan_board(request: Request) -> PlanBoard:
    """The app's board of published plans, made on first use."""
    return lazy_state(request, "plan_board", PlanBoard)


PlanBoardDep = Annotated[PlanBoard, Depends(get_plan_board)]


def _sig(value: float) -> float:
    return float(f"{value:.4g}")


def viewer_robot(state: RobotState, now_unix_s: float, stale_after_s: float) -> ViewerRobot | None:
    """The robot as the viewer draws it, or None without a pose."""
    pose = state.last_pose
    if pose is None:
        return None
    seen = state.last_seen_unix_s
    cov = None if state.pose_covariance is None else [_sig(v) for v in state.pose_covariance]
    return ViewerRobot(robot_id=state.robot_id, x_m=round(pose.x_m, 3), y_m=round(pose.y_m, 3),
                       yaw_rad=round(pose.yaw_rad, 4), pose_covariance=cov, last_seen_unix_s=seen,
                       footprint_radius_m=state.footprint_radius_m,
                       stale=seen is None or now_unix_s - seen > stale_after_s)


def snapshot(backend: MapBackend, map_id: str, reason: str | None = None) -> SnapshotEvent:
    """Every tile with data and its version, consistent with the change log at the summary's version:
    the mapper publishes a summary only after its change record, so no change up to it is missed."""
    summary = backend.map_summary(map_id)
    tiles = [TileRef(**t) for t in tile_versions(backend, map_id)]
    return SnapshotEvent(map_id=map_id, version=summary.version, summary=summary, tiles=tiles, reason=reason)


def _sse(kind: str, payload: BaseModel, event_id: EventId) -> bytes:
    return f"id: {event_id}\nevent: {kind}\ndata: {payload.model_dump_json()}\n\n".encode()


@dataclass(frozen=True)
class StreamParams:
    map_id: str
    start: EventId | None
    max_events: int | None
    max_s: float
    pose_interval_s: float
    stale_after_s: float


class _EventStream:
    """The state of one stream: the last id sent, the robots and plans the client has."""

    def __init__(self, backend: MapBackend, board: PlanBoard, params: StreamParams) -> None:
        self.backend = backend
        self.board = board
        self.p = params
        self.cursor = params.start
        self.robots: dict[str, ViewerRobot] = {}
        self.sent = 0

    def _emit(self, kind: str, payload: BaseModel, event_id: EventId) -> bytes:
        self.cursor = event_id
        self.sent += 1
        return _sse(kind, payload, event_id)

    async def _snapshot(self, kind: str, reason: str | None) -> bytes:
        snap = await run_in_threadpool(snapshot, self.backend, self.p.map_id, reason)
        event_id = EventId(snap.version)
        if self.cursor is not None and event_id <= self.cursor:
            event_id = self.cursor.next()
        return self._emit(kind, snap, event_id)

    async def _tiles(self) -> AsyncIterator[bytes]:
        assert self.cursor is not None
        batch = await run_in_threadpool(self.backend.changes_since, self.p.map_id, self.cursor.version)
        if not batch.complete:
            yield await self._snapshot("resync", "the change log no longer reaches back to the asked version")
            return
        for version, tiles in batch.records:
            if version > self.cursor.version:
                refs = [TileRef(tx=tx, ty=ty) for tx, ty in tiles]
                yield self._emit("tiles", TilesEvent(map_id=self.p.map_id, version=version, tiles=refs),
                                 EventId(version))

    async def _poses(self) -> bytes | None:
        assert self.cursor is not None
        states = await run_in_threadpool(self.backend.list_robots)
        now = time.time()
        current = {}
        for state in states:
            robot = viewer_robot(state, now, self.p.stale_after_s) if state.map_id == self.p.map_id else None
            if robot is not None:
                current[robot.robot_id] = robot
        changed = [r for rid, r in sorted(current.items()) if self.robots.get(rid) != r]
        removed = sorted(set(self.robots) - set(current))
        self.robots = current
        if not (changed or removed):
            return None
        event = PosesEvent(map_id=self.p.map_id, version=self.cursor.version, robots=changed, removed=removed)
        return self._emit("poses", event, self.cursor.next())

    def _done(self, deadline: float) -> bool:
        return (self.p.max_events is not None and self.sent >= self.p.max_events) or time.monotonic() >= deadline

    async def run(self, request: Request) -> AsyncIterator[bytes]:
        deadline = time.monotonic() + self.p.max_s
        yield b"retry: 1000\n\n"
        if self.cursor is None:
            yield await self._snapshot("snapshot", None)
        plan_seq, first_plans = self.board.latest(self.p.map_id)
        pending = first_plans
        next_poses = 0.0
        last_beat = time.monotonic()
        while not self._done(deadline):
            if await request.is_disconnected():
                return
            before = self.sent
            async for chunk in self._tiles():
                yield chunk
                if self._done(deadline):
                    return
            if time.monotonic() >= next_poses:
                next_poses = time.monotonic() + self.p.pose_interval_s
                chunk_or_none = await self._poses()
                if chunk_or_none is not None:
                    yield chunk_or_none
            plan_seq, new_plans = self.board.after(self.p.map_id, plan_seq)
            for plan in [*pending, *new_plans]:
                if self._done(deadline) or self.cursor is None:
                    return
                yield self._emit("plan", plan, self.cursor.next())
            pending = []
            if self.sent > before:
                last_beat = time.monotonic()
            elif time.monotonic() - last_beat > KEEPALIVE_S:
                yield b": keep-alive\n\n"
                last_beat = time.monotonic()
            await asyncio.sleep(POLL_S)


@router.get(
    "/{map_id}/events",
    response_class=StreamingResponse,
    summary="The viewer's stream: tile changes, robot poses and published plans (server-sent events)",
    responses={200: {"content": {"text/event-stream": {}}}, **_PROBLEMS},
)
async def events(
    *,
    request: Request,
    map_id: MapIdPath,
    backend: BackendDep,
    board: PlanBoardDep,
    last_event_id: Annotated[str | None, Header(max_length=40)] = None,
    since: Annotated[str | None, Query(max_length=40, description="as Last-Event-ID, for clients that "
                                       "cannot set headers; the header wins")] = None,
    max_events: Annotated[int | None, Query(ge=1, le=1_000_000, description="close after this many")] = None,
    max_s: Annotated[float, Query(gt=0, le=MAX_STREAM_S, description="close after this long")] = MAX_STREAM_S,
    pose_interval_s: Annotated[float, Query(ge=0.05, le=60.0, description="how often poses are read")] = 0.2,
    stale_after_s: Annotated[float, Query(gt=0.0, le=3600.0, description="a robot silent this long is "
                                          "stale")] = 5.0,
) -> StreamingResponse:
    """Ids ``"V.S"`` strictly increase (see the module docstring); resume with ``Last-Event-ID``. Payloads:
    schemas.api SnapshotEvent (snapshot, resync), TilesEvent, PosesEvent, PublishedPlan (plan)."""
    backend.map_summary(map_id)  # 404 before the stream starts
    text = last_event_id if last_event_id is not None else since
    start = None if text is None else EventId.parse(text)
    params = StreamParams(map_id, start, max_events, max_s, pose_interval_s, stale_after_s)
    headers = {"Cache-Control": "no-store", "X-Accel-Buffering": "no"}
    return StreamingResponse(_EventStream(backend, board, params).run(request), media_type="text/event-stream",
                             headers=headers)


@router.post("/{map_id}/plans", responses=_PROBLEMS, summary="Plan a path and publish it to the map's viewers")
def post_plan(map_id: MapIdPath, body: PlanIn, service: PlanningDep, board: PlanBoardDep) -> PublishedPlan:
    """As POST /v1/maps/{map_id}/plan (same body, plus an optional label and the heading wanted at the goal,
    which is published with the plan and not planned for); the answer is also sent as a ``plan`` event to
    every stream of the map on this replica."""
    result = service.plan(map_id, body)
    plan = PublishedPlan(plan_id=uuid.uuid4().hex[:16], map_id=map_id, label=body.label,
                         start=(body.start.x_m, body.start.y_m), goal=(body.goal.x_m, body.goal.y_m),
                         goal_yaw_rad=body.goal_yaw_rad,
                         robot_radius_m=body.robot_radius_m, created_unix_s=time.time(), plan=result)
    board.publish(plan)
    return plan
