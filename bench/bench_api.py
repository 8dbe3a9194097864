"""API latency while a simulated fleet maps: p50/p99 of a 256 x 256-cell PNG and of a 1000 x 1000
region at 16 concurrent clients, cached by map version against re-encoding every request.

Starts ``sonarmap serve`` and a ``sonarmap sim --robots N`` fleet as subprocesses (robots are other
machines in production, so the fleet does not share the server's GIL; it keeps mapping, so map
versions move and caches are invalidated as in production), then 16 client threads spread over 4
processes (so the load generator's GIL is not the bottleneck) request over keep-alive connections.

    .venv/bin/python bench/bench_api.py [--seconds 10] [--robots 10]
"""

from __future__ import annotations

import argparse
import http.client
import json
import multiprocessing as mp
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.integration.procs import ServeProcess, wait_until  # noqa: E402


# Sent with every request (the admin key, set once the server is up; copied into the client processes).
HEADERS: dict[str, str] = {}


def _client_proc(host: str, port: int, paths: list[str], seconds: float, threads: int, out: mp.Queue,  # noqa: PLR0917
                 headers: dict[str, str]) -> None:
    lat: list[float] = []
    errors = [0]
    lock = threading.Lock()
    stop_at = time.monotonic() + seconds

    def worker(k: int) -> None:
        conn = http.client.HTTPConnection(host, port, timeout=30)
        mine: list[float] = []
        i = k
        while time.monotonic() < stop_at:
            path = paths[i % len(paths)]
            i += threads
            t0 = time.perf_counter()
            conn.request("GET", path, headers=headers)
            resp = conn.getresponse()
            resp.read()
            mine.append((time.perf_counter() - t0) * 1e3)
            if resp.status not in (200, 304):
                with lock:
                    if not errors[0]:
                        print(f"first error: {resp.status} {path[:80]}", file=sys.stderr, flush=True)
                    errors[0] += 1
        conn.close()
        with lock:
            lat.extend(mine)

    ts = [threading.Thread(target=worker, args=(k,)) for k in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    out.put((lat, errors[0]))


def load(host: str, port: int, paths: list[str], seconds: float, clients: int = 16, procs: int = 4) -> dict[str, float]:
    q: mp.Queue = mp.Queue()
    ps = [mp.Process(target=_client_proc,
                     args=(host, port, paths[k::procs] or paths, seconds, clients // procs, q, dict(HEADERS)))
          for k in range(procs)]
    for p in ps:
        p.start()
    lat: list[float] = []
    errors = 0
    for _ in ps:
        part, err = q.get(timeout=seconds + 120)
        lat += part
        errors += err
    for p in ps:
        p.join()
    a = np.array(lat)
    return {"n": len(a), "rps": len(a) / seconds, "p50": float(np.percentile(a, 50)),
            "p99": float(np.percentile(a, 99)), "errors": errors}


_WRK_LUA = """
wrk.headers["Authorization"] = "%s"
paths = {}
for line in io.lines("%s") do paths[#paths + 1] = line end
counter = 0
request = function()
  counter = counter + 1
  return wrk.format("GET", paths[(counter %% #paths) + 1])
end
done = function(summary, latency, requests)
  io.write(string.format("WRK %%d %%f %%f %%f %%d\\n", summary.requests, latency:percentile(50) / 1000,
    latency:percentile(99) / 1000, summary.duration / 1e6, summary.errors.status + summary.errors.connect))
end
"""


def load_wrk(host: str, port: int, paths: list[str], seconds: float, clients: int = 16) -> dict[str, float]:
    """The same load from wrk (C, 2 threads): far less client overhead than Python on 2 cores."""
    with tempfile.TemporaryDirectory() as tmp:
        plist = Path(tmp) / "paths.txt"
        plist.write_text("\n".join(paths) + "\n")
        script = Path(tmp) / "paths.lua"
        script.write_text(_WRK_LUA % (HEADERS.get("Authorization", ""), plist))
        out = subprocess.run(["wrk", "-t2", f"-c{clients}", f"-d{seconds:.0f}s", "-s", str(script),
                              f"http://{host}:{port}/"], capture_output=True, text=True, check=True,
                             timeout=seconds + 60).stdout
    n, p50, p99, dur, errors = next(line for line in out.splitlines() if line.startswith("WRK")).split()[1:]
    return {"n": int(n), "rps": int(n) / float(dur), "p50": float(p50), "p99": float(p99), "errors": int(errors)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--robots", type=int, default=10)
    parser.add_argument("--client", choices=["auto", "wrk", "python"], default="auto",
                        help="load generator: wrk if installed (apt-get install wrk), else Python threads")
    args = parser.parse_args()
    use_wrk = args.client == "wrk" or (args.client == "auto" and shutil.which("wrk") is not None)
    with tempfile.TemporaryDirectory() as tmp:
        srv = ServeProcess(Path(tmp) / "data").start()
        # The clients read with the admin key (anonymous reads, --open-read, are rate-limited to 20/s).
        HEADERS["Authorization"] = f"Bearer {srv.admin_key}"
        fleet = subprocess.Popen([sys.executable, "-m", "services.commands.cli", "sim", "--connect", srv.zenoh_endpoint,
                                  "--robots", str(args.robots), "--world", "office"], cwd=ROOT,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            host, port = srv.base_url.split("//")[1].split(":")
            assert wait_until(lambda: srv.get_json("/v1/maps").get("maps"), 120)
            time.sleep(5.0)
            m = srv.get_json("/v1/maps/default")
            b = m["bounds"]
            res = m["resolution_m"]
            cx, cy = (b["x_min_m"] + b["x_max_m"]) / 2, (b["y_min_m"] + b["y_max_m"]) / 2
            tile = 256 * res
            big = 1000 * res

            def bbox(x: float, y: float, size: float) -> str:
                return f"{x:.4f},{y:.4f},{x + size:.4f},{y + size:.4f}"

            cached_tiles = [f"/v1/maps/default/grid?format=png&bbox={bbox(cx - tile + dx * tile, cy - tile + dy * tile, tile)}"
                            for dx in range(2) for dy in range(2)]
            # Baseline: a distinct bbox per request (shifted by a cell), so every request encodes.
            uncached_tiles = [f"/v1/maps/default/grid?format=png&bbox={bbox(cx - tile + k * res, cy - tile, tile)}"
                              for k in range(4000)]
            cached_big = [f"/v1/maps/default/grid?format=png&bbox={bbox(cx - big / 2, cy - big / 2, big)}"]
            uncached_big = [f"/v1/maps/default/grid?format=png&bbox={bbox(cx - big / 2 + k * res, cy - big / 2, big)}"
                            for k in range(4000)]
            print(f"fleet of {args.robots} robots mapping the office world; map {m['map_id']} at {res} m,"
                  f" version {m['version']}; 16 clients ({'wrk' if use_wrk else 'python'}) for"
                  f" {args.seconds:.0f} s each")
            print(f"{'request':<42} {'req/s':>8} {'p50 ms':>8} {'p99 ms':>8} {'errors':>6}")
            results = {}
            for name, paths in [("256x256 PNG, cached by version", cached_tiles),
                                ("256x256 PNG, re-encoded (baseline)", uncached_tiles),
                                ("1000x1000 PNG, cached by version", cached_big),
                                ("1000x1000 PNG, re-encoded (baseline)", uncached_big)]:
                r = (load_wrk if use_wrk else load)(host, int(port), paths, args.seconds)
                results[name] = r
                print(f"{name:<42} {r['rps']:8.0f} {r['p50']:8.2f} {r['p99']:8.2f} {r['errors']:6d}", flush=True)
            m2 = srv.get_json("/v1/maps/default")
            print(f"map version moved {m['version']} -> {m2['version']} during the run (fleet kept mapping)")
            print(json.dumps(results))
        finally:
            fleet.terminate()
            fleet.wait(30)
            srv.stop()


if __name__ == "__main__":
    main()
