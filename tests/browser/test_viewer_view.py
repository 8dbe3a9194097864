"""The viewer in chromium over a MemoryBackend: fit and refit, follow a robot, the ellipse over the disc,
legends, the goal's orientation by drag, clearing plans, the measure tool's segment count."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from services.api.app import ApiSettings
from services.api.auth import AuthSettings
from services.runtime.api_keys import ensure_store
from tests.browser.conftest import BrowserPage
from tests.browser.helpers import LoggedMemoryBackend, serve_backend
from tests.browser.test_viewer_memory import _SET_VIEW, MAP, T, plan_map, robot

pytestmark = [pytest.mark.browser, pytest.mark.integration]

STATE = "() => window.sonarmapViewer.view.state()"


def free_box(rows: int, cols: int, shape: tuple[int, int]) -> np.ndarray:
    cells = np.zeros(shape, dtype=np.float32)
    cells[:rows, :cols] = -3.0
    return cells


def drag(browser: BrowserPage, dx: float, dy: float) -> None:
    box = browser.map_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    browser.page.mouse.move(x, y)
    browser.page.mouse.down()
    for k in range(1, 11):
        browser.page.mouse.move(x + dx * k / 10, y + dy * k / 10)
    browser.page.mouse.up()


def test_the_view_refits_as_the_map_grows_until_the_user_pans_and_follows_a_robot(browser: BrowserPage) -> None:
    backend = LoggedMemoryBackend()
    backend.put(MAP, free_box(32, 32, (T, T)), 1, None)  # 2 x 2 m
    with serve_backend(backend) as served:
        browser.open_viewer(served.base_url)
        state = browser.js(STATE)
        assert state["autoFit"] and state["fits"] == 1 and state["bounds"][2] == pytest.approx(2.0)
        # The map grows: the view follows it (first growth, and every one while the user has not moved it).
        backend.put(MAP, free_box(64, 400, (T, 2 * T)), 2, [(0, 0), (1, 0)])
        browser.wait("() => { const s = window.sonarmapViewer.view.state(); return s.fits >= 2 && s.bounds[2] > 24; }",
                     30.0)
        zoom_fitted = browser.js("() => window.sonarmapViewer.map.getZoom()")
        assert zoom_fitted < 3  # 25 m wide in a 980 px map
        # The operator pans: no more refits, whatever the map does.
        drag(browser, 120, 40)
        browser.wait("() => !window.sonarmapViewer.view.state().autoFit", 10.0)
        fits = browser.js(STATE)["fits"]
        seen = browser.js("() => window.sonarmapViewer.stats.events.tiles || 0")
        backend.put(MAP, free_box(64, 700, (T, 3 * T)), 3, [(2, 0)])
        browser.wait("(n) => (window.sonarmapViewer.stats.events.tiles || 0) > n", 30.0, seen)
        assert browser.js(STATE)["fits"] == fits
        # "fit map" fits again and turns auto-fit back on.
        browser.page.click("#view-fit")
        browser.wait("(n) => { const s = window.sonarmapViewer.view.state(); return s.fits > n && s.autoFit; }",
                     30.0, fits)
        assert browser.js(STATE)["bounds"][2] > 40
        # Follow a robot: the view keeps it in the middle as it moves; auto-fit is off meanwhile.
        backend.add_robot(robot("r1", 5.0, 2.0, 0.0, cov=None, seen_s_ago=0.0))
        browser.wait("() => [...document.querySelectorAll('#follow option')].some((o) => o.value === 'r1')", 30.0)
        browser.page.select_option("#follow", "r1")
        backend.add_robot(robot("r1", 30.0, 3.0, 0.0, cov=None, seen_s_ago=0.0))
        browser.wait("() => { const v = window.sonarmapViewer; const c = v.frame.fromLatLng(v.map.getCenter());"
                     " return Math.hypot(c.x_m - 30, c.y_m - 3) < 0.2; }", 30.0)
        state = browser.js(STATE)
        assert state["following"] == "r1" and not state["autoFit"]
        drag(browser, -60, 0)  # the operator takes over: following stops
        browser.wait("() => window.sonarmapViewer.view.state().following === null", 10.0)
        assert browser.page.locator("#follow").input_value() == ""
        assert not browser.page_errors, browser.page_errors


def test_a_tiny_ellipse_is_drawn_above_the_disc_enlarged_with_a_note(browser: BrowserPage) -> None:
    sigma = 0.0093  # a localiser's pose: 90 % ellipse of 2 cm
    cov = [sigma**2, 0.0, 0.0, 0.0, sigma**2, 0.0, 0.0, 0.0, 1e-4]
    backend = LoggedMemoryBackend()
    backend.put(MAP, plan_map(), 1, None)
    backend.add_robot(robot("r1", 6.0, 6.0, 0.3, cov=cov, seen_s_ago=0.0))
    with serve_backend(backend) as served:
        browser.open_viewer(served.base_url)
        browser.js(_SET_VIEW, [6.0, 6.0, 0])  # 16 px per metre: the 2 cm ellipse would be a third of a pixel
        browser.wait("() => Boolean(window.sonarmapViewer.robots.describe().r1)", 30.0)
        r1 = browser.js("() => window.sonarmapViewer.robots.describe().r1")
        k = math.sqrt(-2.0 * math.log(0.1))
        assert r1["ellipse"]["semi_major_m"] == pytest.approx(k * sigma, rel=1e-6)
        assert r1["ellipse_scale"] > 10
        drawn = np.array(r1["ellipse_points"]) - (6.0, 6.0)
        assert float(np.hypot(*drawn.T).max()) == pytest.approx(k * sigma * r1["ellipse_scale"], rel=1e-3)
        assert r1["body_radius_m"] == pytest.approx(0.25)  # the footprint the panel plans with
        # Above the disc: later in the same SVG (drawn over it), and the label says it is enlarged.
        above = browser.js("() => { const e = document.querySelector('path.sm-ellipse');"
                           " const b = document.querySelector('path.sm-robot');"
                           " return Boolean(b.compareDocumentPosition(e) & Node.DOCUMENT_POSITION_FOLLOWING); }")
        assert above
        label = browser.page.locator(".sm-robot-label").inner_text()
        assert "90% 2.0 cm" in label and "drawn \u00d7" in label, label
        # Zoomed in far enough, it is drawn as it is.
        browser.js(_SET_VIEW, [6.0, 6.0, 5])
        browser.wait("() => window.sonarmapViewer.robots.describe().r1.ellipse_scale === 1", 10.0)
        assert "drawn" not in browser.page.locator(".sm-robot-label").inner_text()
        # A robot whose config gives its footprint is drawn with it; the others follow the panel's radius.
        backend.add_robot(robot("r2", 8.0, 6.0, 0.0, cov=None, seen_s_ago=0.0).model_copy(
            update={"footprint_radius_m": 0.31}))
        browser.wait("() => Boolean(window.sonarmapViewer.robots.describe().r2)", 30.0)
        assert browser.js("() => window.sonarmapViewer.robots.describe().r2.body_radius_m") == pytest.approx(0.31)
        browser.page.fill("#radius", "0.4")
        browser.page.locator("#radius").dispatch_event("change")
        browser.wait("() => window.sonarmapViewer.robots.describe().r1.body_radius_m === 0.4", 10.0)
        assert browser.js("() => window.sonarmapViewer.robots.describe().r2.body_radius_m") == pytest.approx(0.31)
        assert not browser.page_errors, browser.page_errors


def test_legends_follow_the_scheme_and_the_layers(browser: BrowserPage) -> None:
    backend = LoggedMemoryBackend()
    backend.put(MAP, plan_map(), 1, None)
    with serve_backend(backend) as served:
        browser.open_viewer(served.base_url)
        titles = "() => window.sonarmapViewer.legend.sections().map((s) => s.title)"
        assert browser.js(titles)[0] == "map tiles (map)"
        text = browser.page.locator("#legend").inner_text()
        assert "unknown (never seen)" in text and "wall line" in text
        browser.page.select_option("#scheme", "raw")
        assert browser.js(titles)[0] == "map tiles (raw)"
        assert "costmap" not in browser.js(titles)
        browser.page.locator(".leaflet-control-layers-overlays label", has_text="costmap").locator("input").check()
        browser.wait("() => window.sonarmapViewer.legend.sections().some((s) => s.title === 'costmap')", 10.0)
        assert "inscribed" in browser.page.locator("#legend").inner_text()
        assert not browser.page_errors, browser.page_errors


def test_the_goal_takes_its_heading_by_drag_and_plans_can_be_cleared(browser: BrowserPage) -> None:
    backend = LoggedMemoryBackend()
    backend.put(MAP, plan_map(), 1, None)
    with serve_backend(backend) as served:
        browser.open_viewer(served.base_url)
        browser.js(_SET_VIEW, [16.0, 8.0, 1])
        box = browser.map_box()
        posted = f"/v1/maps/{MAP}/plans"
        start, goal = (box["x"] + 150, box["y"] + 330), (box["x"] + 800, box["y"] + 480)
        browser.page.click("#tool-plan")
        browser.page.mouse.click(*start)
        with browser.page.expect_request(lambda r: r.url.endswith(posted) and r.method == "POST") as req, \
                browser.page.expect_response(lambda r: r.url.endswith(posted)) as resp:
            browser.page.mouse.move(*goal)
            browser.page.mouse.down()
            for k in range(1, 11):  # up and to the right on screen: +x, +y in the map
                browser.page.mouse.move(goal[0] + 8 * k, goal[1] - 8 * k)
            browser.page.mouse.up()
        body = json.loads(req.value.post_data or "{}")
        assert body["goal_yaw_rad"] == pytest.approx(math.pi / 4, abs=0.02), body
        answer = resp.value.json()
        assert resp.value.status == 200 and answer["goal_yaw_rad"] == pytest.approx(body["goal_yaw_rad"])
        # The map did not pan while the goal was dragged; the arrow is drawn at the goal.
        centre = browser.js("() => { const v = window.sonarmapViewer; return v.frame.fromLatLng(v.map.getCenter()); }")
        assert centre["x_m"] == pytest.approx(16.0, abs=1e-6) and centre["y_m"] == pytest.approx(8.0, abs=1e-6)
        browser.wait("() => document.querySelectorAll('path.sm-plan-heading').length === 1", 10.0)
        # A plain click on the goal plans without a heading.
        browser.page.click("#tool-plan")
        browser.page.click("#tool-plan")  # off and on again: a fresh start
        browser.page.mouse.click(*start)
        with browser.page.expect_request(lambda r: r.url.endswith(posted) and r.method == "POST") as req2:
            browser.page.mouse.click(goal[0], goal[1] - 100)
        assert "goal_yaw_rad" not in json.loads(req2.value.post_data or "{}")
        browser.wait("() => document.querySelectorAll('path.sm-plan').length === 2", 10.0)
        browser.page.click("#clear-plans")
        assert browser.page.locator("path.sm-plan").count() == 0
        assert browser.page.locator("path.sm-plan-heading").count() == 0
        assert not browser.page_errors, browser.page_errors


def test_measure_counts_the_segments_drawn(browser: BrowserPage) -> None:
    backend = LoggedMemoryBackend()
    backend.put(MAP, plan_map(), 1, None)
    with serve_backend(backend) as served:
        browser.open_viewer(served.base_url)
        browser.js(_SET_VIEW, [16.0, 8.0, 0])
        box = browser.map_box()
        browser.page.click("#tool-measure")
        points = [(200, 200), (400, 200), (400, 400)]
        for x, y in points[:-1]:
            browser.page.mouse.click(box["x"] + x, box["y"] + y)
        browser.page.mouse.dblclick(box["x"] + points[-1][0], box["y"] + points[-1][1])
        status = browser.page.locator("#tool-status").inner_text()
        metres = 400 * 0.0625  # 400 px at zoom 0 (one pixel per cell)
        assert status == f"measure: {metres:.1f} m over 2 segments", status
        assert not browser.page_errors, browser.page_errors


def test_an_open_read_server_asks_for_a_key_only_to_plan(browser: BrowserPage, tmp_path: Path) -> None:
    store, _ = ensure_store(tmp_path / "api-keys.json")
    backend = LoggedMemoryBackend()
    backend.put(MAP, plan_map(), 1, None)
    settings = ApiSettings(auth=AuthSettings(store, open_read=True))
    with serve_backend(backend, settings) as served:
        browser.open_viewer(served.base_url)
        browser.wait("() => window.sonarmapViewer.tiles.settled()", 30.0)
        assert browser.page.locator("#key-form").is_hidden()  # every read worked without a key
        browser.js(_SET_VIEW, [16.0, 8.0, 1])
        box = browser.map_box()
        browser.page.click("#tool-plan")
        browser.page.mouse.click(box["x"] + 150, box["y"] + 330)
        with browser.page.expect_response(lambda r: r.url.endswith(f"/v1/maps/{MAP}/plans")) as resp:
            browser.page.mouse.click(box["x"] + 800, box["y"] + 480)
        assert resp.value.status == 401
        browser.wait("() => !document.getElementById('key-form').hidden", 10.0)
        assert browser.page.locator("#key-status").inner_text() == "planning needs an API key (plan scope)"
