"""The viewer in chromium against ``sonarmap serve --simulate 3``: loopback only, live tiles, layers, reconnects."""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.browser.conftest import BrowserPage, dumps
from tests.browser.helpers import id_key, read_events
from tests.integration.procs import ServeProcess, serving, wait_until

pytestmark = [pytest.mark.browser, pytest.mark.integration, pytest.mark.slow]

MAP = "default"
_CANVASES = """() => [...document.querySelectorAll('canvas.sm-tile-canvas')].map((c) => {
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let dark = 0, free = 0;
  for (let i = 0; i < d.length; i += 4) { if (d[i] < 80) dark++; else if (d[i] > 240) free++; }
  return [dark, free]; })"""
_COUNT = f"() => ({_CANVASES})().reduce(([a, b], [d, f]) => [a + d, b + f], [0, 0])"


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServeProcess]:
    with serving(tmp_path_factory.mktemp("fleet"), extra=["--simulate", "3", "--sim-robot-prefix", "sim"]) as srv:
        assert wait_until(lambda: any(m["tiles"] >= 2 for m in srv.get_json("/v1/maps")["maps"]), 90.0), \
            "\n".join(srv.lines[-30:])
        yield srv


def key_of(srv: ServeProcess) -> str | None:
    return getattr(srv, "admin_key", None)  # None: a server without API keys


def auth_of(srv: ServeProcess) -> dict[str, str]:
    key = key_of(srv)
    return {"Authorization": f"Bearer {key}"} if key else {}


# Limits of the waits on the page's states: generous, since each wait returns as soon as its state is reached
# (a loaded machine maps and paints slower; the states still come).
LIMIT_S = 120.0


def open_live(browser: BrowserPage, srv: ServeProcess, **params: object) -> None:
    browser.open_viewer(srv.base_url, key=key_of(srv), **params)
    browser.wait("() => window.sonarmapViewer.stats.firstFullMapMs !== null", LIMIT_S)


def test_the_page_stays_on_loopback_and_the_fleets_tiles_appear(browser: BrowserPage, fleet: ServeProcess) -> None:
    open_live(browser, fleet)
    browser.wait("() => Object.keys(window.sonarmapViewer.robots.describe()).length === 3", LIMIT_S)
    # Live tile updates: tile events arrive and the changed tiles on screen are painted again.
    seen = browser.js("() => [window.sonarmapViewer.stats.events.tiles || 0, window.sonarmapViewer.stats.tilePaints]")
    browser.wait("([e, p]) => { const s = window.sonarmapViewer.stats; return (s.events.tiles || 0) > e + 3"
                 " && s.tilePaints > p + 3; }", LIMIT_S, seen)
    # The fleet maps the office as we watch: walls (dark cells) and free space appear on the canvases.
    browser.wait(f"() => {{ const [dark, free] = ({_COUNT})(); return dark > 100 && free > 1000; }}", LIMIT_S)
    drawn = browser.js(_CANVASES)
    assert len(drawn) >= 2, drawn
    stats = browser.js("() => window.sonarmapViewer.stats")
    assert stats["tileErrors"] == 0 and stats["tileRequests"] >= len(drawn), dumps(stats)
    robots = browser.js("() => window.sonarmapViewer.robots.describe()")
    assert sorted(robots) == ["sim1", "sim2", "sim3"] and not any(r["stale"] for r in robots.values())
    assert all(r["ellipse"] is not None for r in robots.values())
    assert len(browser.requests) > 10
    assert browser.non_loopback() == [], browser.non_loopback()
    assert not browser.page_errors, browser.page_errors
    browser.screenshot("fleet")


def test_unchanged_tiles_are_never_fetched_again_while_the_fleet_maps(browser: BrowserPage,
                                                                     fleet: ServeProcess) -> None:
    """Tiles are fetched when the event stream says they changed since the version held, never otherwise: no
    304s, no 200s of a version already held, over a window of live mapping with the view moved about."""
    open_live(browser, fleet)
    start = browser.js("() => ({ ...window.sonarmapViewer.stats, events: { ...window.sonarmapViewer.stats.events } })")
    # Pan and zoom about, so tiles leave the screen and come back (from the page's cache, not the server).
    for dx, dy, zoom in ((8.0, 0.0, -1), (-8.0, 3.0, 0), (0.0, 0.0, -2)):
        browser.js("([dx, dy, z]) => { const v = window.sonarmapViewer;"
                   " const c = v.frame.fromLatLng(v.map.getCenter());"
                   " v.map.setView(v.frame.toLatLng(c.x_m + dx, c.y_m + dy), z, { animate: false }); }",
                   [dx, dy, zoom])
        browser.wait("(n) => (window.sonarmapViewer.stats.events.tiles || 0) > n + 5", LIMIT_S,
                     browser.js("() => window.sonarmapViewer.stats.events.tiles || 0"))
    stats = browser.js("() => window.sonarmapViewer.stats")
    assert stats["events"]["tiles"] - start["events"].get("tiles", 0) >= 15, dumps(stats)
    assert stats["tileRequests"] > start["tileRequests"], dumps(stats)
    assert stats["tileUnchanged"] == 0 and stats["tile304"] == 0 and stats["tileErrors"] == 0, dumps(stats)


def overlay(browser: BrowserPage, name: str, on: bool) -> None:
    box = browser.page.locator(".leaflet-control-layers-overlays label", has_text=name).locator("input")
    if on:
        box.check()
    else:
        box.uncheck()


def test_every_layer_toggles_and_the_tools_work(browser: BrowserPage, fleet: ServeProcess) -> None:
    open_live(browser, fleet)
    has = "(name) => { const v = window.sonarmapViewer; return v.map.hasLayer(v[name].layer ?? v[name]); }"
    overlay(browser, "costmap", True)
    browser.wait("() => window.sonarmapViewer.costmap.loads >= 1", 20.0)
    assert browser.js(has, "costmap") and browser.js("() => window.sonarmapViewer.costmap.layer.canvas().width") > 100
    overlay(browser, "dynamic", True)
    browser.wait("() => window.sonarmapViewer.dynamic.note.includes('no dynamic layer')", 10.0)  # a 404: stays empty
    browser.screenshot("layers-costmap")
    for name, attr in (("costmap", "costmap"), ("dynamic", "dynamic"), ("walls", "walls")):
        overlay(browser, name, False)
        assert not browser.js(has, attr), name
    overlay(browser, "map tiles", False)
    assert browser.page.locator("canvas.sm-tile-canvas").count() == 0
    overlay(browser, "map tiles", True)
    browser.wait("() => document.querySelectorAll('canvas.sm-tile-canvas').length >= 2", 15.0)
    overlay(browser, "robots", False)
    assert browser.page.locator("path.sm-robot").count() == 0
    overlay(browser, "robots", True)
    assert browser.page.locator("path.sm-robot").count() == 3
    overlay(browser, "trails", False)
    assert browser.page.locator("path.sm-trail").count() == 0
    overlay(browser, "trails", True)

    # Another palette recolours the tiles from memory, without a fetch.
    requests = browser.js("() => window.sonarmapViewer.stats.tileRequests")
    browser.page.select_option("#scheme", "raw")
    colours = browser.js("""() => { const c = document.querySelector('canvas.sm-tile-canvas');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let coloured = 0;
        for (let i = 0; i < d.length; i += 4) if (d[i + 3] && (d[i] !== d[i + 1] || d[i + 1] !== d[i + 2])) coloured++;
        return coloured; }""")
    assert colours > 0  # viridis is not grey
    assert browser.js("() => window.sonarmapViewer.stats.tileRequests") - requests < 10  # only live updates

    # The measure tool: two clicks 200 px apart at zoom 1 (2 px per cell of 0.05 m) measure 5 m.
    browser.js("() => { const v = window.sonarmapViewer;"
               " v.map.setView(v.frame.toLatLng(10, 7), 1, { animate: false }); }")
    box = browser.map_box()
    browser.page.click("#tool-measure")
    browser.page.mouse.click(box["x"] + 300, box["y"] + 300)
    browser.page.mouse.click(box["x"] + 420, box["y"] + 460)
    measured = browser.js("() => window.sonarmapViewer.tools.measureM")
    assert measured == pytest.approx(math.hypot(120, 160) / 2 * 0.05, abs=0.05 / 2)
    assert "5.00 m" in browser.page.locator("#tool-status").inner_text()
    browser.screenshot("layers-measure")
    assert not browser.page_errors, browser.page_errors


def test_a_cut_stream_resumes_with_last_event_id_and_loses_no_event(browser: BrowserPage, fleet: ServeProcess,
                                                                     tmp_path: Path) -> None:
    open_live(browser, fleet, max_events=8)  # the server closes every stream after 8 events
    browser.wait("() => window.sonarmapViewer.stream.connects.length >= 4", 40.0)
    browser.js("() => window.sonarmapViewer.stream.cut()")  # and once the client drops it
    browser.wait("(n) => window.sonarmapViewer.stream.connects.length >= n", 40.0,
                 browser.js("() => window.sonarmapViewer.stream.connects.length + 2"))
    time.sleep(0.5)
    stream = browser.js("() => { const s = window.sonarmapViewer.stream;"
                        " return { log: s.log, connects: s.connects, violations: s.violations }; }")
    log, connects = stream["log"], stream["connects"]
    assert stream["violations"] == 0
    ids = [id_key(e["id"]) for e in log]
    assert all(a < b for a, b in itertools.pairwise(ids)), ids  # strictly increasing across every connection

    sent = [r for r in browser.requests if f"/v1/maps/{MAP}/events" in r.url]
    assert len(sent) >= len(connects) - 1 >= 5
    assert "last-event-id" not in sent[0].headers
    for i, request in enumerate(sent[1:len(connects)], start=1):
        before = [e["id"] for e in log if e["conn"] < i]
        assert request.headers.get("last-event-id") == connects[i]["lastEventId"] == before[-1], (i, dumps(connects))
    assert log[0]["event"] == "snapshot" and log[0]["conn"] == 0
    assert not [e for e in log if e["conn"] > 0 and e["event"] in ("snapshot", "resync")]  # resumed, not reloaded

    # Every change record between the snapshot and the last tiles event arrived, as a fresh reader sees them.
    start = id_key(log[0]["id"])[0]
    seen = [id_key(e["id"])[0] for e in log if e["event"] == "tiles"]
    assert len(seen) >= 5, dumps(log)
    reference = read_events(fleet.base_url, f"/v1/maps/{MAP}/updates?since={start}", headers=auth_of(fleet),
                            stop=lambda e: int(e.id or 0) >= seen[-1], timeout_s=20.0)
    expected = [int(e.id or 0) for e in reference if e.kind == "tiles" and int(e.id or 0) <= seen[-1]]
    assert seen == expected
    (tmp_path / "stream-log.json").write_text(dumps({"connects": connects, "log": log}))
    assert not browser.page_errors, browser.page_errors
    browser.screenshot("stream-cut")
