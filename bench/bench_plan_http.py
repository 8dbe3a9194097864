"""End-to-end POST /v1/maps/{map_id}/plan on a 2000 x 2000-cell map over real HTTP (uvicorn on loopback).

The map (random rectangular obstacles, as bench_astar.py, 5 cm cells) is served by the api over an
in-memory backend; a client in this process posts corner-to-corner plans. The first request of a
setting builds the costmap (a cache miss); the rest find it cached by map version. Prints p50/p99 of
the whole request (JSON body, costmap lookup, A*, path encoding) next to the bare planner's time on
the same costmap, measured in the same run.

    .venv/bin/python bench/bench_plan_http.py [--n 2000] [--requests 15]
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RES = 0.05


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_map(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo = np.full((n, n), -3.0, dtype=np.float32)
    for _ in range(n * n // 4000):
        r, c = rng.integers(0, n, 2)
        h, w = rng.integers(2, n // 25, 2)
        lo[r : r + h, c : c + w] = 3.0
    lo[:40, :40] = lo[-40:, -40:] = -3.0
    return lo


def post(url: str, body: dict[str, object]) -> tuple[float, dict[str, object]]:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json"})
    t = time.perf_counter()
    with urllib.request.urlopen(req, timeout=120) as resp:
        out = json.loads(resp.read())
    return time.perf_counter() - t, out


def main() -> None:
    import uvicorn

    from services.api.app import ApiSettings, create_app
    from services.api.memory_backend import MemoryBackend
    from services.planning.astar import plan_path
    from services.planning.costmap import build_costmap

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=2000)
    parser.add_argument("--requests", type=int, default=15)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()

    lo = make_map(args.n, args.seed)
    backend = MemoryBackend()
    backend.add_map("big", lo, resolution_m=RES)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(ApiSettings(), backend), host="127.0.0.1", port=port,
                                           log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)
    url = f"http://127.0.0.1:{port}/v1/maps/big/plan"
    extent = args.n * RES
    start, goal = {"x_m": 1.0, "y_m": 1.0}, {"x_m": extent - 1.0, "y_m": extent - 1.0}
    radius = 0.15
    bbox = {"x_min_m": 0.0, "y_min_m": 0.0, "x_max_m": extent, "y_max_m": extent}

    costmap = build_costmap(lo, RES, 0.0, 0.0, radius)
    plan_path(costmap, (1.0, 1.0), (extent - 1.0, extent - 1.0))  # compile
    bare = []
    for _ in range(5):
        t = time.perf_counter()
        res = plan_path(costmap, (1.0, 1.0), (extent - 1.0, extent - 1.0), time_limit_s=30.0)
        bare.append(time.perf_counter() - t)
    print(f"{args.n} x {args.n} cells at {RES} m, corner to corner ({res.expansions} expansions, "
          f"{res.length_m:.1f} m); bare planner median {1000 * statistics.median(bare):.0f} ms")
    print(f"{'setting':<28} {'first (miss) ms':>15} {'p50 ms':>8} {'p99 ms':>8} {'vs bare':>8}")
    try:
        for name, extra in (("octile", {}), ("octile + smoothing", {"smooth": True}),
                            ("uniform diagonal", {"cost_model": "uniform"})):
            body = {"start": start, "goal": goal, "robot_radius_m": radius, "time_limit_s": 30.0, "bbox_m": bbox,
                    **extra}
            first, _ = post(url, body)
            times = [post(url, body)[0] for _ in range(args.requests)]
            p50 = statistics.median(times)
            p99 = float(np.percentile(times, 99))
            print(f"{name:<28} {1000 * first:15.0f} {1000 * p50:8.0f} {1000 * p99:8.0f} "
                  f"{p50 / statistics.median(bare):8.2f}", flush=True)
            # A different radius is a different costmap: another miss.
            radius_body = {**body, "robot_radius_m": radius + 0.05 * (1 + len(extra))}
            post(url, radius_body)
    finally:
        server.should_exit = True
        thread.join(10)


if __name__ == "__main__":
    main()
