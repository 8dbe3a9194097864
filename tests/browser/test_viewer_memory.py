"""The viewer in chromium against a real uvicorn server over a MemoryBackend: tiles, planning, ellipses."""

from __future__ import annotations

import base64
import itertools
import json
import math
import re
import time

import numpy as np
import pytest

from schemas.api import IngestCounts, PoseOut, RobotState
from services.api import render
from tests.browser.conftest import BrowserPage
from tests.browser.helpers import RES_M, LoggedMemoryBackend, map_palette, serve_backend

pytestmark = [pytest.mark.browser, pytest.mark.integration]

MAP = "yard"
T = 256

_TILE_RED = """(key) => {
  const e = window.sonarmapViewer.tiles.entries.get(key);
  const d = e.ctx.getImageData(0, 0, e.canvas.width, e.canvas.height).data;
  let s = '';
  for (let i = 0; i < d.length; i += 4) s += String.fromCharCode(d[i]);
  return btoa(s);
}"""
_SET_VIEW = """([x, y, z]) => {
  const v = window.sonarmapViewer;
  v.map.setView(v.frame.toLatLng(x, y), z, { animate: false });
}"""


def tile_red(browser: BrowserPage, key: str) -> np.ndarray:
    raw = base64.b64decode(browser.js(_TILE_RED, key))
    return np.frombuffer(raw, dtype=np.uint8).reshape(T, T)


def expected_tile(cells: np.ndarray, tx: int, ty: int) -> np.ndarray:
    block = cells[ty * T:(ty + 1) * T, tx * T:(tx + 1) * T]
    return map_palette(render.probabilities(block))


def pattern(rows: int, cols: int) -> np.ndarray:
    rng = np.random.default_rng(8)
    cells = rng.uniform(-4.0, 4.0, (rows, cols)).astype(np.float32)
    cells[:40, :90] = 0.0  # never observed
    cells[300:310, :] = 7.0
    return cells


def test_a_changed_tile_is_swapped_in_place_and_nothing_else_changes(browser: BrowserPage) -> None:
    backend = LoggedMemoryBackend()
    cells = pattern(2 * T, 3 * T)
    backend.put(MAP, cells, 1, None)
    with serve_backend(backend) as served:
        browser.open_viewer(served.base_url)
        browser.js(_SET_VIEW, [1.5 * T * RES_M, T * RES_M, 0])
        browser.wait("() => { const t = window.sonarmapViewer.tiles;"
                     " return t.visible().filter((e) => e.data).length === 6 && t.settled(); }", 20.0)
        keys = sorted(browser.js("() => window.sonarmapViewer.tiles.visible().filter((e) => e.data).map((e) => e.key)"))
        assert keys == ["0,0", "0,1", "1,0", "1,1", "2,0", "2,1"]
        before = {k: tile_red(browser, k) for k in keys}
        for k in keys:
            tx, ty = map(int, k.split(","))
            np.testing.assert_array_equal(before[k], expected_tile(cells, tx, ty), err_msg=f"tile {k}")
        box = browser.map_box()
        time.sleep(0.5)  # Leaflet's fade-in of new tiles is over
        shot_before = browser.page.screenshot(clip=box)
        browser.js("() => { window.__before = new Map(window.sonarmapViewer.tiles.visible()"
                   ".map((e) => [e.key, { el: e.el, canvas: e.canvas, paints: e.paints }])); }")

        changed = cells.copy()
        changed[T + 40:T + 120, T + 30:T + 200] = 6.5  # a box inside tile (1, 1) only
        backend.put(MAP, changed, 2, [(1, 1)])
        browser.wait("() => window.sonarmapViewer.tiles.entries.get('1,1').paints"
                     " > window.__before.get('1,1').paints", 20.0)
        same = browser.js("() => [...window.__before].map(([k, b]) => {"
                          " const e = window.sonarmapViewer.tiles.entries.get(k);"
                          " return [k, e.el === b.el && e.canvas === b.canvas && e.el.isConnected,"
                          " e.paints - b.paints];"
                          " })")
        on_screen = [k for k, _, _ in same]  # with data or empty
        assert set(keys) <= set(on_screen)
        assert {k: ok for k, ok, _ in same} == dict.fromkeys(on_screen, True)  # the same DOM nodes, in the page
        assert {k: n for k, _, n in same} == {k: int(k == "1,1") for k in on_screen}  # one tile repainted, once
        for k in keys:
            tx, ty = map(int, k.split(","))
            np.testing.assert_array_equal(tile_red(browser, k), expected_tile(changed, tx, ty), err_msg=f"tile {k}")
        assert not np.array_equal(tile_red(browser, "1,1"), before["1,1"])

        shot_after = browser.page.screenshot(clip=box)
        diff = browser.changed_box(shot_before, shot_after)
        rect = browser.js("() => { const r = window.sonarmapViewer.tiles.entries.get('1,1').el.getBoundingClientRect();"
                          " return [r.left, r.top, r.right, r.bottom]; }")
        assert diff is not None
        x0, y0, x1, y1 = diff
        left, top = rect[0] - box["x"], rect[1] - box["y"]
        right, bottom = rect[2] - box["x"], rect[3] - box["y"]
        assert left - 0.5 <= x0 and x1 <= right + 0.5 and top - 0.5 <= y0 and y1 <= bottom + 0.5, (diff, rect, box)
        # Screen pixels of the changed box: cells (col 30..199, row 40..119 of the tile), +y up.
        assert x0 == pytest.approx(left + 30, abs=1) and x1 == pytest.approx(left + 199, abs=1)
        assert y0 == pytest.approx(top + (T - 120), abs=1) and y1 == pytest.approx(top + (T - 41), abs=1)

        tile_requests = [r for r in browser.requests if "/tiles/1/1" in r.url]
        assert len(tile_requests) == 2
        assert "if-none-match" not in tile_requests[0].headers
        assert tile_requests[1].headers["if-none-match"] == '"t1-npy"'
        assert not browser.page_errors
        browser.screenshot("tile-swapped")
        # Zoomed out, the same tiles are scaled down (Leaflet hides a GridLayer below its own minZoom).
        browser.js(_SET_VIEW, [1.5 * T * RES_M, T * RES_M, -2.5])
        browser.wait("() => window.sonarmapViewer.tiles.visible().filter((e) => e.data && e.canvas).length === 6",
                     10.0)


def plan_map() -> np.ndarray:
    cells = np.full((T, 2 * T), -3.0, dtype=np.float32)  # 32 x 16 m of free cells
    cells[:, 250:262] = 7.0  # a wall across the map at x = 15.6 .. 16.4 m ...
    cells[100:140, 250:262] = -3.0  # ... with a door at y = 6.25 .. 8.75 m
    return cells


def test_a_click_plans_between_the_clicked_points_and_draws_the_path(browser: BrowserPage) -> None:
    res = RES_M
    backend = LoggedMemoryBackend()
    backend.put(MAP, plan_map(), 1, None)
    with serve_backend(backend) as served:
        browser.open_viewer(served.base_url)
        zoom, cx, cy = 1, 16.0, 8.0  # zoom 1: 2 px per cell, the centre on a cell corner (no rounding)
        browser.js(_SET_VIEW, [cx, cy, zoom])
        browser.wait("() => window.sonarmapViewer.tiles.settled()", 20.0)
        box = browser.map_box()
        size = browser.js("() => { const s = window.sonarmapViewer.map.getSize(); return [s.x, s.y]; }")
        px_per_m = 2**zoom / res

        def metres(px: float, py: float) -> tuple[float, float]:
            return cx + (px - size[0] / 2) / px_per_m, cy - (py - size[1] / 2) / px_per_m

        start_px, goal_px = (150.0, 330.0), (800.0, 480.0)
        browser.page.click("#tool-plan")
        browser.page.mouse.click(box["x"] + start_px[0], box["y"] + start_px[1])
        posted = f"/v1/maps/{MAP}/plans"
        with browser.page.expect_request(lambda r: r.url.endswith(posted) and r.method == "POST") as req, \
                browser.page.expect_response(lambda r: r.url.endswith(posted)) as resp:
            browser.page.mouse.click(box["x"] + goal_px[0], box["y"] + goal_px[1])
        body = json.loads(req.value.post_data or "{}")
        for name, (px, py) in (("start", start_px), ("goal", goal_px)):
            x_m, y_m = metres(px, py)
            assert abs(body[name]["x_m"] - x_m) <= res / 2 and abs(body[name]["y_m"] - y_m) <= res / 2, (body, x_m, y_m)
        assert resp.value.status == 200
        answer = resp.value.json()
        path = answer["plan"]["path_m"]
        assert math.dist(path[0], (body["start"]["x_m"], body["start"]["y_m"])) <= res
        assert math.dist(path[-1], (body["goal"]["x_m"], body["goal"]["y_m"])) <= res
        assert any(15.6 <= x <= 16.4 and 6.25 <= y <= 8.75 for x, y in path)  # through the door

        browser.wait("() => document.querySelectorAll('path.sm-plan').length === 1", 10.0)
        drawn = browser.page.locator("path.sm-plan").get_attribute("d") or ""
        points = [tuple(map(float, p)) for p in re.findall(r"(-?[\d.]+)[ ,](-?[\d.]+)", drawn)]
        assert len(points) >= 2
        label = browser.page.locator(".sm-plan-label").inner_text()
        shown = re.search(r"([\d.]+) m", label)
        assert shown is not None and float(shown.group(1)) == pytest.approx(answer["plan"]["length_m"], abs=0.051)
        # The drawn line's pixel length is the path's length in metres at this zoom (within a pixel a vertex).
        drawn_px = sum(math.dist(a, b) for a, b in itertools.pairwise(points))
        assert drawn_px == pytest.approx(answer["plan"]["length_m"] * px_per_m, abs=len(points))
        assert not browser.page_errors
        browser.screenshot("plan")


def robot(robot_id: str, x: float, y: float, yaw: float, *, cov: list[float] | None, seen_s_ago: float) -> RobotState:
    return RobotState(robot_id=robot_id, map_id=MAP, sensors=16, epoch=1, last_seq=9, acked_seq=9, last_stamp_ns=1,
                      last_pose=PoseOut(x_m=x, y_m=y, yaw_rad=yaw), last_seen_unix_s=time.time() - seen_s_ago,
                      counts=IngestCounts(), pose_covariance=cov)


def test_the_covariance_ellipse_has_numpys_eigenvectors(browser: BrowserPage) -> None:
    res, conf = RES_M, 0.9
    cov = [0.09, 0.05, 0.0, 0.05, 0.04, 0.0, 0.0, 0.0, 0.02]  # correlated x and y
    backend = LoggedMemoryBackend()
    backend.put(MAP, plan_map(), 1, None)
    backend.add_robot(robot("r1", 6.0, 6.0, 0.6, cov=cov, seen_s_ago=0.0))
    backend.add_robot(robot("r2", 18.0, 6.0, 2.0, cov=None, seen_s_ago=600.0))  # silent for 10 minutes
    with serve_backend(backend) as served:
        browser.open_viewer(served.base_url)
        zoom = 2
        browser.js(_SET_VIEW, [6.0, 6.0, zoom])
        browser.wait("() => Object.keys(window.sonarmapViewer.robots.describe()).length === 2", 10.0)
        robots = browser.js("() => window.sonarmapViewer.robots.describe()")

        values, vectors = np.linalg.eigh(np.array(cov).reshape(3, 3)[:2, :2])  # ascending
        k = math.sqrt(-2.0 * math.log(1.0 - conf))  # chi-square(2) quantile at 90 %
        ellipse = robots["r1"]["ellipse"]
        assert ellipse["confidence"] == conf
        assert ellipse["semi_major_m"] == pytest.approx(k * math.sqrt(values[1]), rel=1e-9)
        assert ellipse["semi_minor_m"] == pytest.approx(k * math.sqrt(values[0]), rel=1e-9)
        assert abs(float(np.dot(ellipse["major_axis"], vectors[:, 1]))) == pytest.approx(1.0, abs=1e-9)
        assert abs(float(np.dot(ellipse["minor_axis"], vectors[:, 0]))) == pytest.approx(1.0, abs=1e-9)
        # Every vertex drawn lies on the ellipse x^T (k^2 C)^-1 x = 1 around the robot.
        inv = np.linalg.inv(k * k * np.array(cov).reshape(3, 3)[:2, :2])
        offsets = np.array(robots["r1"]["ellipse_points"]) - (6.0, 6.0)
        np.testing.assert_allclose(np.einsum("ni,ij,nj->n", offsets, inv, offsets), 1.0, rtol=1e-9)

        # On screen: the SVG path's farthest vertex from the robot lies along numpy's major axis (+y up).
        d = browser.page.locator("path.sm-ellipse").first.get_attribute("d") or ""
        pts = np.array([tuple(map(float, p)) for p in re.findall(r"(-?[\d.]+)[ ,](-?[\d.]+)", d)])
        centre = browser.js("() => { const v = window.sonarmapViewer;"
                            " const p = v.map.latLngToLayerPoint(v.frame.toLatLng(6.0, 6.0)); return [p.x, p.y]; }")
        rel = pts - np.array(centre)  # SVG paths are drawn in layer pixels
        rel[:, 1] *= -1.0  # screen y grows downwards
        far = rel[np.argmax(np.hypot(rel[:, 0], rel[:, 1]))]
        edges = np.stack([rel, np.roll(rel, -1, axis=0)], axis=1)  # the closed outline's segments
        seg = edges[:, 1] - edges[:, 0]
        t = np.clip(np.einsum("ni,ni->n", -edges[:, 0], seg) / np.einsum("ni,ni->n", seg, seg), 0.0, 1.0)
        near = float(np.min(np.hypot(*(edges[:, 0] + t[:, None] * seg).T)))  # centre to outline
        px_per_m = 2**zoom / res
        assert abs(float(np.dot(far / np.linalg.norm(far), vectors[:, 1]))) > math.cos(math.radians(3.0))
        assert np.linalg.norm(far) == pytest.approx(k * math.sqrt(values[1]) * px_per_m, abs=1.5)
        assert near == pytest.approx(k * math.sqrt(values[0]) * px_per_m, abs=1.5)

        wedge = robots["r1"]["wedge"]
        assert wedge["half_angle_rad"] == pytest.approx(1.6449 * math.sqrt(0.02), rel=1e-4)
        assert robots["r1"]["stale"] is False and robots["r2"]["stale"] is True
        assert robots["r2"]["ellipse"] is None
        assert browser.page.locator("path.sm-robot.sm-stale").count() == 1
        assert "stale" in browser.page.locator(".sm-stale-label").inner_text()
        assert not browser.page_errors
        browser.screenshot("covariance")


def test_reconnects_back_off_while_the_server_fails_then_resume(browser: BrowserPage) -> None:
    backend = LoggedMemoryBackend()
    backend.put(MAP, plan_map(), 1, None)
    backend.add_robot(robot("r1", 6.0, 6.0, 0.0, cov=None, seen_s_ago=0.0))
    with serve_backend(backend) as served:
        browser.open_viewer(served.base_url)
        browser.wait("() => window.sonarmapViewer.stream.log.length >= 2", 10.0)  # snapshot, poses
        backend.set_unavailable("the mapper is restarting")  # every request now answers 503
        browser.js("() => window.sonarmapViewer.stream.cut()")
        browser.wait("() => window.sonarmapViewer.stream.connects.length >= 4", 20.0)
        at = [c["atMs"] for c in browser.js("() => window.sonarmapViewer.stream.connects")]
        gaps = [b - a for a, b in itertools.pairwise(at[1:])]  # between attempts after the cut
        # retry 1000 ms doubled per failed attempt (the first after the cut is attempt 1), times a jitter in
        # [0.5, 1]: 1-2 s, then 2-4 s.
        for k, gap in enumerate(gaps[:2], start=1):
            assert 0.5 * 1000 * 2**k - 50 <= gap <= 1000 * 2**k + 1500, gaps
        backend.set_unavailable(None)
        backend.add_robot(robot("r1", 7.0, 6.0, 0.0, cov=None, seen_s_ago=0.0))
        browser.wait("() => window.sonarmapViewer.robots.describe().r1.x_m === 7", 30.0)
        sent = [r.headers.get("last-event-id") for r in browser.requests if f"/v1/maps/{MAP}/events" in r.url]
        assert sent[0] is None and all(h is not None for h in sent[1:]), sent
        assert browser.js("() => window.sonarmapViewer.stream.violations") == 0
        browser.screenshot("backoff")
