"""Helpers of the viewer tests: a MemoryBackend with a change log, a uvicorn server in a thread, SSE reading."""

from __future__ import annotations

import contextlib
import http.client
import json
import math
import threading
import time
import urllib.parse
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace

import numpy as np
import uvicorn

from schemas.grid import TILE_CELLS
from services.api.app import ApiSettings, create_app
from services.api.backend import ChangeBatch, TileData
from services.api.cache import Bbox
from services.api.memory_backend import MemoryBackend

RES_M = 0.0625  # a power of two: MemoryBackend's tile boxes are exact only for exact cell sizes


class LoggedMemoryBackend(MemoryBackend):
    """MemoryBackend with per-tile versions and a change log, as the mapper keeps them (lattice origin 0)."""

    def __init__(self) -> None:
        super().__init__()
        self.changes: list[tuple[int, tuple[tuple[int, int], ...]]] = []
        self.tile_versions: dict[tuple[int, int], int] = {}
        self.floor = 0
        self.res_m = RES_M

    def put(self, map_id: str, log_odds: np.ndarray, version: int, changed: list[tuple[int, int]] | None,
            resolution_m: float = RES_M) -> None:
        """The whole map at a new version; changed: the tiles that differ (None: every tile)."""
        self.res_m = resolution_m
        self.add_map(map_id, log_odds, (0.0, 0.0), resolution_m, version=version)
        h, w = log_odds.shape
        tiles = changed if changed is not None else [
            (tx, ty) for ty in range(math.ceil(h / TILE_CELLS)) for tx in range(math.ceil(w / TILE_CELLS))]
        for key in tiles:
            self.tile_versions[key] = version
        self.changes.append((version, tuple(sorted(tiles))))

    def _tile_of(self, bbox: Bbox | None) -> tuple[int, int] | None:
        if bbox is None:
            return None
        side = TILE_CELLS * self.res_m
        tx, ty = round(bbox[0] / side), round(bbox[1] / side)
        aligned = math.isclose(bbox[2] - bbox[0], side) and math.isclose(bbox[0], tx * side, abs_tol=1e-9)
        return (tx, ty) if aligned and math.isclose(bbox[1], ty * side, abs_tol=1e-9) else None

    def region_version(self, map_id: str, bbox_m: Bbox | None) -> int:
        key = self._tile_of(bbox_m)
        if key is not None:
            return self.tile_versions.get(key, 0)
        return super().region_version(map_id, bbox_m)

    def read_tile(self, map_id: str, tx: int, ty: int) -> TileData:
        tile = super().read_tile(map_id, tx, ty)
        return replace(tile, version=self.tile_versions.get((tx, ty), 0)) if tile.log_odds is not None else tile

    def changes_since(self, map_id: str, version: int) -> ChangeBatch:
        current = self.map_summary(map_id).version
        return ChangeBatch(map_id, [c for c in self.changes if c[0] > version], version >= self.floor, current)


@dataclass
class Served:
    base_url: str
    backend: MemoryBackend


@contextlib.contextmanager
def serve_backend(backend: MemoryBackend, settings: ApiSettings | None = None) -> Iterator[Served]:
    """create_app(settings or ApiSettings(), backend) on a free loopback port in a thread; stopped by should_exit."""
    app = create_app(settings or ApiSettings(), backend)
    # Open event streams of a browser would hold a graceful shutdown forever: cut them after 2 s.
    config = uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning", lifespan="off", ws="none",
                            timeout_graceful_shutdown=2)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="uvicorn-viewer-test", daemon=True)
    thread.start()
    deadline = time.monotonic() + 15.0
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield Served(f"http://127.0.0.1:{port}", backend)
    finally:
        server.should_exit = True
        thread.join(timeout=15.0)
        assert not thread.is_alive(), "uvicorn did not stop"


@dataclass(frozen=True)
class Event:
    id: str | None
    kind: str
    data: dict[str, object]


def read_events(base_url: str, path: str, *, headers: dict[str, str] | None = None, until: int = 1000,
                timeout_s: float = 20.0, stop: Callable[[Event], bool] | None = None) -> list[Event]:
    """The events of an SSE response, until the server closes it, ``until`` events, ``stop(event)``, or timeout_s."""
    url = urllib.parse.urlsplit(base_url)
    conn = http.client.HTTPConnection(url.hostname or "127.0.0.1", url.port, timeout=timeout_s)
    out: list[Event] = []
    deadline = time.monotonic() + timeout_s
    try:
        conn.request("GET", path, headers={"Accept": "text/event-stream", **(headers or {})})
        resp = conn.getresponse()
        assert resp.status == 200, (resp.status, resp.read()[:300])
        fields: dict[str, str] = {}
        data: list[str] = []
        while len(out) < until and time.monotonic() < deadline:
            raw = resp.readline()
            if not raw:
                break
            line = raw.decode().rstrip("\r\n")
            if line == "":
                if data:
                    out.append(Event(fields.get("id"), fields.get("event", "message"), json.loads("\n".join(data))))
                    if stop is not None and stop(out[-1]):
                        break
                fields, data = {}, []
            elif line.startswith(":"):
                continue
            else:
                name, _, value = line.partition(":")
                value = value.removeprefix(" ")
                if name == "data":
                    data.append(value)
                else:
                    fields[name] = value
    finally:
        conn.close()
    return out


def id_key(event_id: str) -> tuple[int, int]:
    version, _, sub = event_id.partition(".")
    return int(version), int(sub or 0)


def map_palette(prob: np.ndarray) -> np.ndarray:
    """The viewer's 'map' scheme, independently: (h, w) float32 probabilities -> (h, w) uint8 grey, image rows
    (row 0 = highest y); quantised to 254 steps, exactly 0.5 (never observed) is 205."""
    k = np.floor(prob.astype(np.float64) * 254.0 + 0.5)  # JavaScript's Math.round, not numpy's half-to-even
    grey = np.floor(255.0 * (1.0 - k / 254.0) + 0.5).astype(np.uint8)
    grey[prob == np.float32(0.5)] = 205
    return np.ascontiguousarray(grey[::-1])
