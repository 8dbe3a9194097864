"""GET /v1/maps/{id}/events and POST /v1/maps/{id}/plans over a real server: ids, resume, resync, poses, plans."""

from __future__ import annotations

import json
import threading
import time
import urllib.request
from collections.abc import Iterator

import numpy as np
import pytest

from schemas.api import (
    IngestCounts,
    MapSummary,
    PlanIn,
    PointIn,
    PoseOut,
    PosesEvent,
    PublishedPlan,
    RobotState,
    SnapshotEvent,
    TileRef,
    TilesEvent,
    ViewerRobot,
)
from services.api.routes_events import EventId
from services.runtime.errors import BadRequestError
from tests.browser.helpers import Event, LoggedMemoryBackend, Served, id_key, read_events, serve_backend

pytestmark = pytest.mark.integration

MAP = "yard"


def robot(robot_id: str, x_m: float, *, seen_s_ago: float = 0.0, cov: list[float] | None = None) -> RobotState:
    return RobotState(robot_id=robot_id, map_id=MAP, sensors=16, epoch=1, last_seq=1, acked_seq=1, last_stamp_ns=1,
                      last_pose=PoseOut(x_m=x_m, y_m=2.0, yaw_rad=0.25), last_seen_unix_s=time.time() - seen_s_ago,
                      counts=IngestCounts(), pose_covariance=cov)


def free_map() -> np.ndarray:
    cells = np.full((256, 512), -3.0, dtype=np.float32)  # two tiles of free cells (32 x 16 m)
    cells[100:110, 50:400] = 6.0
    return cells


@pytest.fixture
def served() -> Iterator[Served]:
    backend = LoggedMemoryBackend()
    backend.put(MAP, free_map(), 1, None)
    with serve_backend(backend) as s:
        yield s


def backend_of(served: Served) -> LoggedMemoryBackend:
    assert isinstance(served.backend, LoggedMemoryBackend)
    return served.backend


def keys(events: list[Event]) -> list[tuple[int, int]]:
    return [id_key(e.id) for e in events if e.id is not None]


def test_a_new_stream_opens_with_a_snapshot(served: Served) -> None:
    events = read_events(served.base_url, f"/v1/maps/{MAP}/events?max_events=1")
    assert [e.kind for e in events] == ["snapshot"]
    snap = SnapshotEvent.model_validate(events[0].data)
    assert events[0].id == "1.0" and snap.version == 1 and snap.reason is None
    assert sorted((t.tx, t.ty, t.version) for t in snap.tiles) == [(0, 0, 1), (1, 0, 1)]
    assert snap.summary.map_id == MAP


def test_ids_increase_while_robots_move_and_the_map_does_not(served: Served) -> None:
    backend = backend_of(served)
    backend.add_robot(robot("r1", 1.0))
    got: list[Event] = []
    path = f"/v1/maps/{MAP}/events?max_events=6&pose_interval_s=0.05"
    reader = threading.Thread(target=lambda: got.extend(read_events(served.base_url, path)))
    reader.start()
    for i in range(40):
        backend.add_robot(robot("r1", 1.0 + 0.1 * i))
        time.sleep(0.05)
        if not reader.is_alive():
            break
    reader.join(timeout=20)
    assert [e.kind for e in got] == ["snapshot"] + ["poses"] * 5
    assert keys(got) == [(1, 0), (1, 1), (1, 2), (1, 3), (1, 4), (1, 5)]
    xs = [PosesEvent.model_validate(e.data).robots[0].x_m for e in got[1:]]
    assert xs == sorted(xs) and len(set(xs)) == 5


def test_resume_replays_the_tile_changes_after_the_id(served: Served) -> None:
    backend = backend_of(served)
    backend.add_robot(robot("r1", 1.0))
    cells = free_map()
    cells[10, 300] = 5.0
    backend.put(MAP, cells, 2, [(1, 0)])
    cells[20, 20] = 5.0
    backend.put(MAP, cells, 3, [(0, 0)])
    events = read_events(served.base_url, f"/v1/maps/{MAP}/events?max_events=3", headers={"Last-Event-ID": "1.7"})
    assert [(e.kind, e.id) for e in events] == [("tiles", "2.0"), ("tiles", "3.0"), ("poses", "3.1")]
    assert TilesEvent.model_validate(events[0].data).tiles == [TileRef(tx=1, ty=0)]
    # A resume at the current version goes on after the client's sub-sequence.
    events = read_events(served.base_url, f"/v1/maps/{MAP}/events?max_events=1", headers={"Last-Event-ID": "3.4"})
    assert [(e.kind, e.id) for e in events] == [("poses", "3.5")]
    # ?since= is the header's stand-in; a plain version (an id of /updates) reads as VERSION.0.
    events = read_events(served.base_url, f"/v1/maps/{MAP}/events?max_events=1&since=2")
    assert [(e.kind, e.id) for e in events] == [("tiles", "3.0")]


def test_too_old_an_id_gets_a_resync_then_the_stream_goes_on(served: Served) -> None:
    backend = backend_of(served)
    backend.add_robot(robot("r1", 1.0))
    backend.put(MAP, free_map(), 4, None)
    backend.floor = 3  # the change log no longer reaches back to version 2
    events = read_events(served.base_url, f"/v1/maps/{MAP}/events?max_events=2", headers={"Last-Event-ID": "2.9"})
    assert [(e.kind, e.id) for e in events] == [("resync", "4.0"), ("poses", "4.1")]
    snap = SnapshotEvent.model_validate(events[0].data)
    assert snap.version == 4 and snap.reason and len(snap.tiles) == 2


def test_robots_are_stale_after_stale_after_s(served: Served) -> None:
    backend = backend_of(served)
    backend.add_robot(robot("fresh", 1.0))
    backend.add_robot(robot("silent", 2.0, seen_s_ago=30.0))
    events = read_events(served.base_url, f"/v1/maps/{MAP}/events?max_events=2&stale_after_s=10")
    poses = PosesEvent.model_validate(events[1].data)
    assert {r.robot_id: r.stale for r in poses.robots} == {"fresh": False, "silent": True}
    events = read_events(served.base_url, f"/v1/maps/{MAP}/events?max_events=2&stale_after_s=60")
    assert not any(r.stale for r in PosesEvent.model_validate(events[1].data).robots)


def test_bad_ids_and_unknown_maps_are_problems(served: Served) -> None:
    for bad in ("x", "1.2.3", "-1", "1.", ""):
        req = urllib.request.Request(f"{served.base_url}/v1/maps/{MAP}/events", headers={"Last-Event-ID": bad})
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(req, timeout=10)
        err.value.close()
        assert err.value.code == 422, bad
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(f"{served.base_url}/v1/maps/nowhere/events", timeout=10)
    err.value.close()
    assert err.value.code == 404


def post_plan(served: Served, body: dict[str, object]) -> PublishedPlan:
    req = urllib.request.Request(f"{served.base_url}/v1/maps/{MAP}/plans", data=json.dumps(body).encode(),
                                 headers={"Content-Type": "application/json"}, method="POST")
    with urllib.request.urlopen(req, timeout=120) as resp:
        return PublishedPlan.model_validate_json(resp.read())


def test_published_plans_reach_every_stream(served: Served) -> None:
    got: list[Event] = []
    subscribed = threading.Event()
    path = f"/v1/maps/{MAP}/events?max_events=2"

    def first_then_plan(event: Event) -> bool:
        subscribed.set()  # the stream is open: a plan published from now on reaches it as an event
        return event.kind == "plan"

    # Generous limits, never waits: each returns as soon as its event has happened (a loaded machine may take
    # long for the first plan, which loads the planner's kernels).
    reader = threading.Thread(target=lambda: got.extend(read_events(served.base_url, path, timeout_s=120.0,
                                                                    stop=first_then_plan)))
    reader.start()
    assert subscribed.wait(60.0), "the stream sent no snapshot"
    body: dict[str, object] = {"start": {"x_m": 1.0, "y_m": 2.0}, "goal": {"x_m": 24.0, "y_m": 10.0},
                               "label": "to the yard"}
    plan = post_plan(served, body)
    reader.join(timeout=120.0)
    assert not reader.is_alive()
    assert plan.label == "to the yard" and plan.start == (1.0, 2.0) and plan.plan.length_m > 23.0
    assert [e.kind for e in got] == ["snapshot", "plan"] and got[1].id == "1.1"
    assert PublishedPlan.model_validate(got[1].data) == plan
    # A page opened later gets the newest plan too.
    later = read_events(served.base_url, f"/v1/maps/{MAP}/events?max_events=2", timeout_s=120.0)
    assert [e.kind for e in later] == ["snapshot", "plan"]
    assert later[1].data["plan_id"] == plan.plan_id


def test_event_ids_round_trip_and_order() -> None:
    assert EventId.parse("12.3") == EventId(12, 3) and str(EventId(12, 3)) == "12.3"
    assert EventId.parse("12") == EventId(12, 0) and EventId.parse(str(EventId(7, 0))) == EventId(7)
    assert EventId(3, 9) < EventId(4, 0) < EventId(4, 1) and EventId(4, 1).next() == EventId(4, 2)
    for bad in ("", "a", "1.b", "-2", "1e3", "1.2.3", "9" * 19):
        with pytest.raises(BadRequestError):
            EventId.parse(bad)


def test_event_models_round_trip() -> None:
    summary = MapSummary(map_id=MAP, resolution_m=0.05, tile_cells=256, model="halting", version=3,
                         bounds={"x_min_m": 0, "y_min_m": 0, "x_max_m": 1, "y_max_m": 1}, tiles=1, robots=["r1"],
                         scans_integrated=3, readings_integrated=48)
    vr = ViewerRobot(robot_id="r1", x_m=1.0, y_m=2.0, yaw_rad=0.1, pose_covariance=[0.1] * 9, last_seen_unix_s=5.0,
                     stale=False)
    plan_in = PlanIn(start=PointIn(x_m=0.0, y_m=0.0), goal=PointIn(x_m=1.0, y_m=1.0), label="a")
    models = [
        TileRef(tx=-1, ty=2, version=4),
        vr,
        SnapshotEvent(map_id=MAP, version=3, summary=summary, tiles=[TileRef(tx=0, ty=0, version=3)], reason="r"),
        TilesEvent(map_id=MAP, version=3, tiles=[TileRef(tx=0, ty=0)]),
        PosesEvent(map_id=MAP, version=3, robots=[vr], removed=["r2"]),
        plan_in,
    ]
    for model in models:
        assert type(model).model_validate_json(model.model_dump_json()) == model
