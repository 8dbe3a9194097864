"""``sonarmap status``: a live summary of a running server, read from its HTTP API.

Health (journal position, mapper lag), every map (version, tiles, robots, scans) and every robot
(scans accepted, rate since the last refresh, refusals, last seen, pose spread). On a terminal the
screen is redrawn in place; elsewhere each refresh is printed as a block (``--once`` prints one).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import urllib.error
import urllib.request
from typing import Any


def add_status(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("status", help="print a live summary of a running server (health, maps, robots)",
                       description="A live summary of a running server read from its HTTP API: health (journal "
                       "position, mapper lag), every map (version, tiles, scans, robots) and every robot (scans "
                       "accepted, scans/s, refusals, last seen, 90%% pose ellipse, share of readings mapped). "
                       "Redrawn in place on a terminal; --once prints one summary and exits.")
    p.add_argument("--url", default="http://127.0.0.1:8080",
                   help="the server's HTTP API, with or without http:// (default http://127.0.0.1:8080)")
    p.add_argument("--every", type=float, default=2.0,
                   help="seconds between refreshes; with --once, the window scans/s is measured over (default 2)")
    p.add_argument("--once", action="store_true",
                   help="print one summary and exit (it takes --every seconds: scans/s needs two readings)")
    p.add_argument("--api-key", default=None, help="an API key with the read scope (unless the server is open-read)")
    p.set_defaults(func=cmd_status)


_HEADERS: dict[str, str] = {}


def _get(url: str) -> Any:
    with urllib.request.urlopen(urllib.request.Request(url, headers=_HEADERS), timeout=10) as resp:
        return json.loads(resp.read())


def summary(url: str, previous: dict[str, tuple[float, int]] | None = None) -> tuple[str, dict[str, tuple[float, int]]]:
    now = time.monotonic()
    health = _get(f"{url}/healthz")
    maps = _get(f"{url}/v1/maps")["maps"]
    robots = _get(f"{url}/v1/robots")["robots"]
    lines = [
        f"sonarmap at {url}: {health['status']}, zenoh {health['zenoh']}, up {health['uptime_s']:.0f} s",
        f"journal {health['journal_jseq']}, mapper at {health['mapper_jseq']}, lag {health['mapper_lag']}, "
        f"{health['maps']} map(s), {health['robots']} robot(s)",
        "",
        f"{'map':<16} {'version':>8} {'tiles':>6} {'scans':>8} {'cell m':>7}  robots",
    ]
    for m in maps:
        lines.append(f"{m['map_id']:<16} {m['version']:>8} {m['tiles']:>6} {m['scans_integrated']:>8} "
                     f"{m['resolution_m']:>7.3f}  {', '.join(m['robots'])}")
    lines += ["", f"{'robot':<12} {'map':<12} {'accepted':>9} {'scans/s':>8} {'refused':>8} {'dups':>6} "
                  f"{'seen s ago':>10} {'90% m':>6} {'mapped %':>8} {'held':>7}"]
    seen_now: dict[str, tuple[float, int]] = {}
    wall = time.time()
    for r in robots:
        accepted = int(r["counts"]["accepted"])
        seen_now[r["robot_id"]] = (now, accepted)
        rate = ""
        if previous and r["robot_id"] in previous:
            t0, n0 = previous[r["robot_id"]]
            rate = f"{(accepted - n0) / max(now - t0, 1e-9):.1f}"
        ago = f"{wall - r['last_seen_unix_s']:.0f}" if r.get("last_seen_unix_s") else "-"
        ellipse = r.get("ellipse_90")
        spread = f"{ellipse['semi_major_m']:.2f}" if ellipse else "-"
        refused = sum(r["counts"]["refused"].values())
        # Readings that reached the map, of those decided; held ones still waiting in its local grid.
        not_mapped = r.get("readings_not_mapped") or {}
        mapped, fused_late = int(r.get("readings_mapped", 0)), int(r.get("readings_held_then_fused", 0))
        decided = mapped + sum(not_mapped.values()) - fused_late
        share = f"{100.0 * mapped / decided:.0f}" if decided else "-"
        held = int(not_mapped.get("held", 0)) - fused_late
        lines.append(f"{r['robot_id']:<12} {r['map_id'] or '-':<12} {accepted:>9} {rate:>8} {refused:>8} "
                     f"{r['counts']['duplicates']:>6} {ago:>10} {spread:>6} {share:>8} {held:>7}")
    return "\n".join(lines), seen_now


def base_url(url: str) -> str:
    """The API's base URL: ``host:port`` (the form the help shows) gets http://; no trailing slash."""
    url = url.strip().rstrip("/")
    return url if "://" in url else f"http://{url}"


def cmd_status(args: argparse.Namespace) -> int:
    url = base_url(args.url)
    if not (args.every > 0 and args.every < 3600):
        msg = f"sonarmap status: --every must be within (0, 3600) s, got {args.every}"
        raise SystemExit(msg)
    if args.api_key:
        _HEADERS["Authorization"] = f"Bearer {args.api_key}"
    tty = sys.stdout.isatty()
    previous = None
    try:
        if args.once:
            # scans/s is the change between two readings: take the first one a window before the summary.
            try:
                _, previous = summary(url)
            except (urllib.error.URLError, OSError) as exc:
                print(f"sonarmap at {url}: unreachable ({exc})", file=sys.stderr)
                return 1
            time.sleep(args.every)
        while True:
            try:
                text, previous = summary(url, previous)
            except (urllib.error.URLError, OSError) as exc:
                text = f"sonarmap at {url}: unreachable ({exc})"
                if args.once:
                    print(text, file=sys.stderr)
                    return 1
            if tty and not args.once:
                sys.stdout.write("\x1b[H\x1b[2J")
            print(text, flush=True)
            if args.once:
                return 0
            if not tty:
                print(flush=True)
            time.sleep(args.every)
    except KeyboardInterrupt:
        return 0
