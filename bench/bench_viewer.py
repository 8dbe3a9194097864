"""The live viewer's figures, measured in Debian's chromium (playwright), as an operator's browser sees them.

1. Page load to the first full map of a 2000 x 2000-cell map (64 tiles of 256 x 256, all on screen): from
   navigation start to every tile on screen drawn, in a fresh browser profile each run; against
   downloading the same map once as one npy grid (what a page without tiles would have to fetch).
2. Frames per second of the page while a fleet of N simulated robots (``sonarmap sim``, its own process)
   maps the office world: requestAnimationFrame callbacks counted over a window, and long tasks (> 50 ms).
3. Bytes per minute of live following (the event stream plus the changed tiles, refetched with
   If-None-Match at most every tile_interval_ms) against re-downloading the map's npy grid once a second.

    .venv/bin/python bench/bench_viewer.py [--robots 10] [--follow-s 60] [--fps-s 10] [--runs 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
import zlib
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.api.memory_backend import MemoryBackend  # noqa: E402
from tests.browser.conftest import CHROMIUM, CHROMIUM_ARGS, VIEWPORT  # noqa: E402
from tests.browser.helpers import serve_backend  # noqa: E402
from tests.integration.procs import ServeProcess, wait_until  # noqa: E402

_FPS = """(seconds) => new Promise((resolve) => {
  let frames = 0, long = 0;
  const obs = new PerformanceObserver((list) => { long += list.getEntries().length; });
  try { obs.observe({ type: 'longtask', buffered: false }); } catch (e) { /* no longtask API */ }
  const t0 = performance.now();
  const tick = (t) => { frames++; if (t - t0 < seconds * 1000) requestAnimationFrame(tick);
    else { obs.disconnect(); resolve({ frames, seconds: (t - t0) / 1000, long_tasks: long }); } };
  requestAnimationFrame(tick);
})"""
_COUNTERS = """() => { const v = window.sonarmapViewer;
  const tiles = performance.getEntriesByType('resource').filter((e) => e.name.includes('/tiles/'));
  return { stream: v.stream.bytes, tile_bodies: v.stats.tileBytes, overlays: v.stats.overlayBytes,
    tile_transfer: tiles.reduce((a, e) => a + e.transferSize, 0), tile_requests: v.stats.tileRequests,
    tile_304: v.stats.tile304, events: { ...v.stats.events } }; }"""


def _launch(driver: Any, profile: str) -> Any:
    return driver.chromium.launch_persistent_context(profile, executable_path=str(CHROMIUM), headless=True,
                                                     args=CHROMIUM_ARGS, viewport=VIEWPORT)


def load_time(driver: Any, runs: int) -> dict[str, Any]:
    rng = np.random.default_rng(3)
    cells = rng.uniform(-4.0, 4.0, (2000, 2000)).astype(np.float32)
    cells[rng.random(cells.shape) < 0.3] = 0.0
    backend = MemoryBackend()
    backend.add_map("big", cells, (0.0, 0.0), 0.0625)  # a power of two: MemoryBackend's tile boxes are exact
    out: dict[str, Any] = {"cells": "2000 x 2000", "tiles": 64}
    with serve_backend(backend) as served:
        t0 = time.perf_counter()
        with urllib.request.urlopen(f"{served.base_url}/v1/maps/big/grid?format=npy", timeout=60) as resp:
            grid = resp.read()
        out["grid_npy_download_ms"] = (time.perf_counter() - t0) * 1000.0
        out["grid_npy_bytes"] = len(grid)
        loads, snapshots, tile_bytes = [], [], []
        for _ in range(runs):
            with tempfile.TemporaryDirectory() as profile:
                context = _launch(driver, profile)
                page = context.pages[0] if context.pages else context.new_page()
                page.goto(f"{served.base_url}/?map=big")
                page.wait_for_function("() => window.sonarmapViewer && window.sonarmapViewer.stats.firstFullMapMs"
                                       " !== null && window.sonarmapViewer.tiles.visible().filter((e) => e.data)"
                                       ".length === 64", timeout=120_000, polling=50)
                stats = page.evaluate("() => window.sonarmapViewer.stats")
                loads.append(stats["firstFullMapMs"])
                snapshots.append(stats["firstSnapshotMs"])
                tile_bytes.append(stats["tileBytes"])
                context.close()
    out["first_full_map_ms"] = loads
    out["first_full_map_ms_median"] = statistics.median(loads)
    out["snapshot_ms_median"] = statistics.median(snapshots)
    out["tile_bytes"] = tile_bytes[0]
    return out


def _follow(driver: Any, srv: ServeProcess, fps_s: float, follow_s: float, tile_interval_ms: int) -> dict[str, Any]:
    key = getattr(srv, "admin_key", None)
    with tempfile.TemporaryDirectory() as profile:
        context = _launch(driver, profile)
        page = context.pages[0] if context.pages else context.new_page()
        page.goto(f"{srv.base_url}/?tile_interval_ms={tile_interval_ms}" + (f"#key={key}" if key else ""))
        page.wait_for_function("() => window.sonarmapViewer && window.sonarmapViewer.stats.firstFullMapMs !== null",
                               timeout=60_000)
        page.evaluate("() => { performance.setResourceTimingBufferSize(1000000); performance.clearResourceTimings(); }")
        fps = page.evaluate(_FPS, fps_s)
        before = page.evaluate(_COUNTERS)
        v0 = srv.get_json("/v1/maps/default")["version"]
        time.sleep(follow_s)
        after = page.evaluate(_COUNTERS)
        v1 = srv.get_json("/v1/maps/default")["version"]
        context.close()
    per_min = 60.0 / follow_s
    names = ("stream", "overlays", "tile_transfer", "tile_requests", "tile_304")
    d = {k: (after[k] - before[k]) * per_min for k in names}
    return {"tile_interval_ms": tile_interval_ms, "fps": fps["frames"] / fps["seconds"],
            "long_tasks": fps["long_tasks"], "fps_window_s": fps["seconds"],
            "map_versions_per_min": (v1 - v0) * per_min,
            "following_bytes_per_min": d["stream"] + d["tile_transfer"] + d["overlays"],
            "stream_bytes_per_min": d["stream"], "tile_transfer_bytes_per_min": d["tile_transfer"],
            "tile_requests_per_min": d["tile_requests"], "tile_304_per_min": d["tile_304"]}


def _gzip_ratio(srv: ServeProcess) -> float:
    """Compressed / raw size of the map's current npy tiles at zlib level 1 (what gzip on the route would save)."""
    summary = srv.get_json("/v1/maps/default")
    raw = packed = 0
    b, side = summary["bounds"], summary["tile_cells"] * summary["resolution_m"]
    for tx in range(int(b["x_min_m"] // side), int(b["x_max_m"] // side) + 1):
        for ty in range(int(b["y_min_m"] // side), int(b["y_max_m"] // side) + 1):
            status, _, body = srv.get_bytes(f"/v1/maps/default/tiles/{tx}/{ty}?format=npy")
            if status == 200:
                raw += len(body)
                packed += len(zlib.compress(body, 1))
    return packed / raw if raw else 1.0


def fleet(driver: Any, robots: int, fps_s: float, follow_s: float, intervals: list[int]) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        srv = ServeProcess(Path(tmp) / "data").start()
        sim = subprocess.Popen([sys.executable, "-m", "services.commands.cli", "sim", "--connect", srv.zenoh_endpoint,
                                "--robots", str(robots), "--world", "office"], cwd=ROOT,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            assert wait_until(lambda: srv.get_json("/v1/maps").get("maps"), 120)
            time.sleep(5.0)
            runs = [_follow(driver, srv, fps_s, follow_s, ms) for ms in intervals]
            status, _, grid = srv.get_bytes("/v1/maps/default/grid?format=npy")
            assert status == 200
            _, zh, zgrid = srv.get_bytes("/v1/maps/default/grid?format=npy", headers={"Accept-Encoding": "gzip"})
            wire = len(zgrid) if zh.get("content-encoding") == "gzip" else len(grid)
            return {"robots": robots, "runs": runs, "grid_npy_bytes": len(grid), "grid_npy_wire_bytes": wire,
                    "redownload_1hz_bytes_per_min": 60 * wire, "tile_gzip_ratio": _gzip_ratio(srv)}
        finally:
            sim.terminate()
            sim.wait(30)
            srv.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", type=int, default=10)
    parser.add_argument("--follow-s", type=float, default=60.0)
    parser.add_argument("--fps-s", type=float, default=10.0)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--tile-intervals-ms", default="500,1000,2000",
                        help="the viewer's tile_interval_ms values to follow with (comma-separated)")
    args = parser.parse_args()
    if not CHROMIUM.exists():
        sys.exit(f"{CHROMIUM} is missing: apt-get install -y chromium")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as driver:
        load = load_time(driver, args.runs)
        print(f"load: 2000 x 2000 cells (64 tiles): first full map {load['first_full_map_ms_median']:.0f} ms median"
              f" of {load['first_full_map_ms']} (snapshot at {load['snapshot_ms_median']:.0f} ms),"
              f" {load['tile_bytes'] / 1e6:.1f} MB of tiles; the one npy grid: {load['grid_npy_bytes'] / 1e6:.1f} MB"
              f" in {load['grid_npy_download_ms']:.0f} ms (download only)", flush=True)
        intervals = [int(v) for v in args.tile_intervals_ms.split(",")]
        live = fleet(driver, args.robots, args.fps_s, args.follow_s, intervals)
        grid = live["grid_npy_bytes"]
        print(f"fleet of {live['robots']} robots; re-downloading the {grid / 1e6:.2f} MB npy grid"
              f" ({live['grid_npy_wire_bytes'] / 1e6:.3f} MB on the wire, gzipped) at 1 Hz:"
              f" {live['redownload_1hz_bytes_per_min'] / 1e6:.1f} MB/min; zlib level 1 shrinks tiles to"
              f" {100 * live['tile_gzip_ratio']:.0f} %", flush=True)
        for r in live["runs"]:
            print(f"  tile_interval_ms {r['tile_interval_ms']:5d}: {r['fps']:.1f} frames/s"
                  f" over {r['fps_window_s']:.0f} s"
                  f" ({r['long_tasks']} long tasks), {r['map_versions_per_min']:.0f} map versions/min; following"
                  f" {r['following_bytes_per_min'] / 1e6:.2f} MB/min (stream {r['stream_bytes_per_min'] / 1e6:.2f},"
                  f" tiles {r['tile_transfer_bytes_per_min'] / 1e6:.2f}: {r['tile_requests_per_min']:.0f} requests/min,"
                  f" {r['tile_304_per_min']:.0f} of them 304)", flush=True)
        print(json.dumps({"load": load, "live": live}))


if __name__ == "__main__":
    main()
