"""The map back to ROS 2: the server's map as a CDR nav_msgs/OccupancyGrid on the layout's ``/map`` key.

The grid comes from the REST API (``GET /v1/maps/{id}/grid?format=occupancy_grid``, revalidated with
If-None-Match), so its header (stamp = the newest integrated scan's stamp, frame ``map``), info and cell
values are exactly the REST export's. It is polled once per ``every_s`` (1 s): the embedded server
publishes no change notices over zenoh, and on a split deployment they are on keys a robot's zenoh
identity may not read; the revalidation makes a poll of an unchanged map cost a 304.

A new grid is put on an AdvancedPublisher with a one-sample cache and publisher detection -- what
rmw_zenoh (and later zenoh-bridge-ros2dds releases) make of a TRANSIENT_LOCAL publisher -- so a
late-joining TRANSIENT_LOCAL ROS subscriber gets the latest map as from a latched topic. A plain
queryable on the same key answers ``get`` with the latest grid too; with the ros2dds layout another
one answers the PublicationCache queries of zenoh-bridge-ros2dds up to 1.0.x. rmw_zenoh samples carry
the attachment its subscribers require (clients/ros/cdr.py).
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
import urllib.error
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh
import zenoh.ext

from clients.planner import ApiError, PlannerClient
from clients.ros.cdr import OCCUPANCY_GRID_TYPE, Distro, occupancy_grid_cdr, rmw_zenoh_attachment, type_hash
from clients.ros.zenoh_keys import HUMBLE_TYPE_HASH, KeyLayout

log = logging.getLogger("sonarmap.ros2_bridge")
# rmw_zenoh's own heartbeat period for RELIABLE + TRANSIENT_LOCAL publishers (rmw_publisher_data.cpp).
HEARTBEAT_S = 0.5
MIN_EVERY_S = 1.0


_DATA = b',"data":['


def parse_occupancy_grid(body: bytes) -> dict[str, Any]:
    """The REST OccupancyGrid JSON, its ``data`` as an int8 array.

    The export writes ``data`` last (services/api/render.py): its numbers are read by numpy's text parser
    (about 2 ms for 120,000 cells, against 17 for json.loads and an array of the list, all of it holding
    the GIL the bridge's worker needs); anything else, or numbers that do not fit, take the slow way.
    """
    i = body.rfind(_DATA)
    if i > 0 and body.endswith(b"]}"):
        try:
            head = json.loads(body[:i] + b"}")
            cells = np.fromstring(body[i + len(_DATA):-2].decode(), dtype=np.int16, sep=",")
        except ValueError:
            pass
        else:
            info = head.get("info", {}) if isinstance(head, dict) else {}
            if "data" not in head and cells.size == int(info.get("width", -1)) * int(info.get("height", -1)) \
                    and (cells.size == 0 or (cells.min() >= -1 and cells.max() <= 100)):
                head["data"] = cells.astype(np.int8)
                return dict(head)
    grid: dict[str, Any] = json.loads(body)
    grid["data"] = np.asarray(grid["data"], dtype=np.int8)
    return grid


def map_key(keys: KeyLayout, topic: str, distro: Distro) -> str:
    """The layout's key of the map topic: rmw_zenoh's with the OccupancyGrid type and its hash."""
    if keys.layout == "ros2dds":
        return keys.topic_key(topic)
    digest = HUMBLE_TYPE_HASH if distro == "humble" else type_hash(OCCUPANCY_GRID_TYPE, distro)
    return keys.topic_key(topic, OCCUPANCY_GRID_TYPE, digest)


class MapOut:
    """Polls the map over HTTP and publishes it; ``latest`` is the last grid published (CDR)."""

    def __init__(self, session: zenoh.Session, keys: KeyLayout, *, map_id: str, topic: str, api: PlannerClient,
                 distro: Distro = "jazzy", every_s: float = MIN_EVERY_S, bridge_id: str = "sonarmap") -> None:
        self.key = map_key(keys, topic, distro)
        self._keys = keys
        self._session = session
        self._map_id = map_id
        self._api = api
        self._distro = distro
        self._every_s = max(every_s, MIN_EVERY_S)
        self._gid = os.urandom(16)
        self._seq = 0
        self._etag: str | None = None
        self._lock = threading.Lock()
        self.latest: bytes | None = None
        self.latest_stamp: tuple[int, int] | None = None
        self.published = 0
        self.errors: Counter[str] = Counter()
        self._stop = threading.Event()
        self._pub = zenoh.ext.declare_advanced_publisher(
            session, self.key, cache=zenoh.ext.CacheConfig(1), publisher_detection=True,
            sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=HEARTBEAT_S))
        answered = [self.key]
        cache_key = keys.own_cache_key(self.key, bridge_id)
        if cache_key is not None:
            answered.append(cache_key)
        self._queryables = [session.declare_queryable(k, self._answer_on(k)) for k in answered]
        self._thread = threading.Thread(target=self._run, name="map-out", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=10.0)
        for q in self._queryables:
            q.undeclare()  # type: ignore[no-untyped-call]
        self._pub.undeclare()  # type: ignore[no-untyped-call]

    # ------------------------------------------------------------------ out

    def _attachment(self) -> bytes | None:
        if self._keys.layout != "rmw_zenoh":
            return None
        self._seq += 1
        return rmw_zenoh_attachment(self._seq, time.time_ns(), self._gid)

    def poll(self) -> bool:
        """Fetch the grid if it changed and publish it; True when a new grid went out."""
        try:
            etag, body = self._api.occupancy_grid_if_changed(self._map_id, self._etag)
        except ApiError as error:  # 404 until the robot's first scan makes the map; 401/403: a bad key
            self.errors[f"http_{error.status}"] += 1
            return False
        except (urllib.error.URLError, TimeoutError, OSError, ValueError):
            self.errors["api_unreachable"] += 1
            return False
        if body is None:
            return False
        try:
            grid = parse_occupancy_grid(body)
            raw = occupancy_grid_cdr(grid, self._distro)
        except (ValueError, KeyError, TypeError):
            self.errors["bad_grid"] += 1
            return False
        stamp = grid["header"]["stamp"]
        with self._lock:
            self.latest = raw
            self.latest_stamp = (int(stamp["sec"]), int(stamp["nanosec"]))
            attachment = self._attachment()
        self._pub.put(raw, attachment=attachment)
        self._etag = etag
        self.published += 1
        return True

    def _run(self) -> None:
        while not self._stop.is_set():
            started = time.monotonic()
            self.poll()
            self._stop.wait(max(0.0, self._every_s - (time.monotonic() - started)))

    def _answer_on(self, key: str) -> Callable[[zenoh.Query], None]:
        def answer(query: zenoh.Query) -> None:
            # zenoh's callback thread: only the reply, no waiting on anything.
            with self._lock:
                raw = self.latest
                attachment = self._attachment() if raw is not None else None
            if raw is None:
                return  # no map yet: no reply, as from a latched topic nobody published on
            try:
                query.reply(key, raw, attachment=attachment)
            except zenoh.ZError as error:
                log.warning("map query %s not answered: %s", query.key_expr, error)
        return answer
