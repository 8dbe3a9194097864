"""Versioned tiles, the change stream, local grids and contributions over real HTTP (``sonarmap serve``)."""

from __future__ import annotations

import gzip
import io
import json
import threading
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.integration.procs import ServeProcess, run_sim, serving, wait_until

pytestmark = pytest.mark.integration


def read_events(url: str, headers: dict[str, str] | None = None, timeout_s: float = 60.0) -> list[dict[str, Any]]:
    """Every server-sent event of a bounded stream (the url sets max_events or max_s)."""
    req = urllib.request.Request(url, headers=headers or {})
    events: list[dict[str, Any]] = []
    current: dict[str, Any] = {}
    with urllib.request.urlopen(req, timeout=timeout_s) as resp:
        assert resp.headers["content-type"].startswith("text/event-stream")
        for raw in resp:
            line = raw.decode().rstrip("\n")
            if not line:
                if "event" in current:
                    events.append(current)
                current = {}
            elif line.startswith("id: "):
                current["id"] = int(line[4:])
            elif line.startswith("event: "):
                current["event"] = line[7:]
            elif line.startswith("data: "):
                current["data"] = json.loads(line[6:])
    return events


def test_tiles_updates_local_grid_and_contributions(tmp_path: Path) -> None:
    with serving(tmp_path / "data") as srv:
        live: list[dict[str, Any]] = []
        follower = threading.Thread(target=lambda: live.extend(read_events(
            srv.base_url + "/v1/maps/default/updates?max_s=25&max_events=40", srv.auth)), daemon=True)
        # The map does not exist before the first scan: 404, then follow it once it does.
        assert srv.get_bytes("/v1/maps/default/updates")[0] == 404
        sim = threading.Thread(target=lambda: run_sim(srv.zenoh_endpoint, "--robots", "2", "--duration", "30",
                                                      "--speedup", "3", "--seed", "5"), daemon=True)
        sim.start()
        assert wait_until(lambda: srv.get_bytes("/v1/maps/default")[0] == 200, 60)
        follower.start()
        sim.join(120)
        follower.join(60)
        assert wait_until(lambda: srv.get_json("/healthz")["mapper_lag"] == 0, 60)

        # The stream: a snapshot, then tile events with strictly increasing ids (map versions).
        assert live and live[0]["event"] == "snapshot"
        ids = [e["id"] for e in live]
        assert ids == sorted(set(ids)) and len(ids) > 3
        assert all(e["event"] == "tiles" and e["data"]["tiles"] for e in live[1:])
        # A reconnect with Last-Event-ID replays exactly what followed that event (nothing lost).
        mid = live[len(live) // 2]["id"]
        resumed = read_events(srv.base_url + "/v1/maps/default/updates?max_s=2",
                              headers={"Last-Event-ID": str(mid), **srv.auth})
        resumed_ids = [e["id"] for e in resumed]
        assert resumed_ids[: len([i for i in ids if i > mid])] == [i for i in ids if i > mid]
        assert all(i > mid for i in resumed_ids)
        assert srv.get_bytes("/v1/maps/default/updates?since=-1")[0] == 422

        # Tiles: the ones the stream named exist, with versions, ETags and 304.
        tx, ty = live[-1]["data"]["tiles"][0]["tx"], live[-1]["data"]["tiles"][0]["ty"]
        status, headers, body = srv.get_bytes(f"/v1/maps/default/tiles/{tx}/{ty}?format=npy")
        assert status == 200 and int(headers["x-tile-version"]) >= live[-1]["id"] - 0
        tile = np.load(io.BytesIO(body))
        assert tile.shape == (256, 256) and ((tile > 0.65).any() and (tile < 0.2).any())
        req = urllib.request.Request(f"{srv.base_url}/v1/maps/default/tiles/{tx}/{ty}?format=npy",
                                     headers={"If-None-Match": headers["etag"], **srv.auth})
        try:
            urllib.request.urlopen(req, timeout=10)
            not_modified = False
        except urllib.error.HTTPError as err:
            not_modified = err.code == 304
        assert not_modified
        # A client that accepts gzip gets the same tile in a fraction of the bytes; PNGs and the event
        # stream are never gzipped (one is compressed already, the other must flush every event).
        status, zh, zbody = srv.get_bytes(f"/v1/maps/default/tiles/{tx}/{ty}?format=npy",
                                          headers={"Accept-Encoding": "gzip"})  # fmt: skip
        assert status == 200 and zh["content-encoding"] == "gzip" and zh["etag"] == headers["etag"]
        assert gzip.decompress(zbody) == body and len(zbody) < len(body) / 4
        status, ph, _ = srv.get_bytes("/v1/maps/default/grid?format=png", headers={"Accept-Encoding": "gzip"})
        assert status == 200 and "content-encoding" not in ph
        req = urllib.request.Request(srv.base_url + "/v1/maps/default/updates?max_events=1",
                                     headers={"Accept-Encoding": "gzip", **srv.auth})  # fmt: skip
        with urllib.request.urlopen(req, timeout=30) as resp:
            assert resp.headers.get("content-encoding") is None and b": " in resp.readline()
        assert srv.get_bytes("/v1/maps/default/tiles/9999/9999")[0] == 404
        assert srv.get_bytes("/v1/maps/default/tiles/0/0?format=tiff")[0] == 422

        # The robot's local grid: 200 x 200 around it, with its anchor.
        status, headers, body = srv.get_bytes("/v1/robots/sim1/local-grid?format=npy")
        assert status == 200 and np.load(io.BytesIO(body)).shape == (200, 200)
        pose = [float(v) for v in headers["x-anchor-pose"].split(",")]
        ox, oy = float(headers["x-origin-x-m"]), float(headers["x-origin-y-m"])
        assert ox < pose[0] < ox + 10.0 and oy < pose[1] < oy + 10.0
        assert srv.get_bytes("/v1/robots/nobody/local-grid")[0] == 404

        # The state graph from the robots' trajectories, and a route query over HTTP.
        graph = srv.get_json("/v1/maps/default/graph?smoothing=0.5")
        assert graph["nodes"] and graph["edges"] and set(graph["robots"]) == {"sim1", "sim2"}
        edge = graph["edges"][0]
        status, route = post(srv, "/v1/maps/default/graph/route",
                             {"start": {"state": edge["source"]}, "goal": {"state": edge["target"]}})
        assert status == 200 and route["steps"][-1]["state"] == edge["target"], route
        assert post(srv, "/v1/maps/default/graph/route", {"start": {"state": "x"}, "goal": {"x_m": 1.0}})[0] == 422

        # Wall lines from the fleet's sonar returns: most of their length lies on the world's walls.
        lines = srv.get_json("/v1/maps/default/lines")["segments"]
        assert len(lines) >= 5 and all(set(seg["robot_ids"]) <= {"sim1", "sim2"} for seg in lines)
        assert on_walls_fraction(lines) >= 0.8
        geo = srv.get_json("/v1/maps/default/lines?format=geojson")
        assert geo["type"] == "FeatureCollection" and len(geo["features"]) == len(lines)
        status, headers, _ = srv.get_bytes("/v1/maps/default/lines?format=png")
        assert status == 200 and headers["content-type"] == "image/png"

        # Another resolution, rebuilt from the contributions.
        status, headers, _ = srv.get_bytes("/v1/maps/default/grid?format=npy&resolution_m=0.1")
        assert status == 200 and float(headers["x-resolution-m"]) == 0.1
        assert srv.get_bytes("/v1/maps/default/grid?resolution_m=0.07")[0] == 422

        # Removing a contribution: the map changes, the weight is listed and survives a restart.
        _, _, before = srv.get_bytes("/v1/maps/default/grid?format=npy")
        assert delete(srv, "/v1/maps/default/contributions/sim2?weight=2")[0] == 422
        assert delete(srv, "/v1/maps/default/contributions/nobody")[0] == 404
        status, body = delete(srv, "/v1/maps/default/contributions/sim2")
        assert status == 200 and body["weight"] == 0.0
        _, _, after = srv.get_bytes("/v1/maps/default/grid?format=npy")
        assert after != before
        assert srv.get_json("/v1/maps/default/contributions")["weights"] == {"sim1": 1.0, "sim2": 0.0}
    again = ServeProcess(tmp_path / "data").start()
    try:
        assert wait_until(lambda: again.get_json("/healthz")["mapper_lag"] == 0, 60)
        assert again.get_json("/v1/maps/default/contributions")["weights"] == {"sim1": 1.0, "sim2": 0.0}
        _, _, replayed = again.get_bytes("/v1/maps/default/grid?format=npy")
        a, b = np.load(io.BytesIO(after)), np.load(io.BytesIO(replayed))
        assert a.shape == b.shape and np.abs(a - b).max() < 1e-4
    finally:
        again.stop()


def delete(srv: ServeProcess, path: str) -> tuple[int, Any]:
    req = urllib.request.Request(srv.base_url + path, method="DELETE", headers=srv.auth)
    try:
        with urllib.request.urlopen(req, timeout=30) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


def post(srv: ServeProcess, path: str, body: object) -> tuple[int, Any]:
    req = urllib.request.Request(srv.base_url + path, data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json", **srv.auth})
    try:
        with urllib.request.urlopen(req, timeout=30) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


def on_walls_fraction(segments: list[dict[str, Any]]) -> float:
    """Share of segment length within 10 cm and 3 degrees of one of the office world's surfaces."""
    from clients.sim.worlds import get_world

    walls = get_world("office").segments
    total = good = 0.0
    for seg in segments:
        p1, p2 = np.array([seg["x1_m"], seg["y1_m"]]), np.array([seg["x2_m"], seg["y2_m"]])
        length = float(np.hypot(*(p2 - p1)))
        total += length
        d = (p2 - p1) / max(length, 1e-9)
        for wx1, wy1, wx2, wy2 in walls:
            a, b = np.array([wx1, wy1]), np.array([wx2, wy2])
            wd = (b - a) / max(float(np.hypot(*(b - a))), 1e-9)
            if abs(d[0] * wd[1] - d[1] * wd[0]) > np.sin(np.radians(3.0)):
                continue
            normal = np.array([-wd[1], wd[0]])
            if max(abs(float((p1 - a) @ normal)), abs(float((p2 - a) @ normal))) <= 0.10:
                good += length
                break
    return good / max(total, 1e-9)
