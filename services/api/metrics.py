"""Prometheus metrics of the server behind an api (``GET /metrics``), with the prometheus-client library.

Counters of the ingest and the mapper are read from the backend at scrape time (a custom collector),
so the same code reports an embedded server and a multi-process deployment (where the api asks the
ingest and the mappers over zenoh). HTTP latency is measured here, per route template, by a
middleware. Each app has its own registry: nothing is process-global.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from services.api.backend import MapBackend
from services.runtime.errors import SonarmapError

HTTP_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0)


class BackendCollector(Collector):
    def __init__(self, backend: MapBackend) -> None:
        self._backend = backend

    def collect(self) -> Iterator[Metric]:
        try:
            health = self._backend.health()
            robots = self._backend.list_robots()
            stats = self._backend.mapper_stats()
        except SonarmapError:
            up = GaugeMetricFamily("sonarmap_backend_up", "1 when the ingest and mappers answered the scrape")
            up.add_metric([], 0.0)
            yield up
            return
        up = GaugeMetricFamily("sonarmap_backend_up", "1 when the ingest and mappers answered the scrape")
        up.add_metric([], 1.0)
        yield up
        yield from _robot_metrics(robots)
        for name, doc, value in (
            ("sonarmap_journal_position", "last journal position written", health.journal_jseq),
            ("sonarmap_mapper_position", "journal position of the last observation integrated", health.mapper_jseq),
            ("sonarmap_mapper_lag", "observations released to mappers and not yet integrated", health.mapper_lag),
            ("sonarmap_maps", "maps held by the mappers", health.maps),
            ("sonarmap_robots", "robots known to the ingest", health.robots),
        ):
            g = GaugeMetricFamily(name, doc)
            g.add_metric([], float(value))
            yield g
        z = GaugeMetricFamily("sonarmap_zenoh_session", "zenoh session state of the api (1 for the current state)",
                              labels=["state"])
        z.add_metric([health.zenoh], 1.0)
        yield z
        yield from _mapper_metrics(stats)


def _robot_metrics(robots: list[Any]) -> Iterator[Metric]:
    accepted = CounterMetricFamily("sonarmap_scans_accepted", "scans journaled and acked", labels=["robot"])
    dups = CounterMetricFamily("sonarmap_scans_duplicate", "duplicate scans dropped (and re-acked)", labels=["robot"])
    refused = CounterMetricFamily("sonarmap_messages_refused", "messages refused, by reason",
                                  labels=["robot", "reason"])
    # What became of the readings of accepted scans (the mapper's per-robot accounts).
    mapped = CounterMetricFamily("sonarmap_readings_mapped", "readings whose evidence reached the global map",
                                 labels=["robot"])
    not_mapped = CounterMetricFamily(
        "sonarmap_readings_not_mapped", "readings that did not reach the map when they arrived, by reason "
        "(rate_limit, repeated_pose, no_echo, multipath, too_uncertain, held)", labels=["robot", "reason"])
    held_fused = CounterMetricFamily("sonarmap_readings_held_then_fused", "held readings that reached the map later",
                                     labels=["robot"])
    conflict = GaugeMetricFamily("sonarmap_robot_id_conflict", "1 for a robot id two sources seem to use "
                                 "(their epochs or configs alternate)", labels=["robot", "reason"])
    for r in robots:
        if r.id_conflict is not None:
            conflict.add_metric([r.robot_id, r.id_conflict.reason], 1.0)
        accepted.add_metric([r.robot_id], float(r.counts.accepted))
        dups.add_metric([r.robot_id], float(r.counts.duplicates))
        for reason, n in sorted(r.counts.refused.items()):
            refused.add_metric([r.robot_id, reason], float(n))
        mapped.add_metric([r.robot_id], float(r.readings_mapped))
        held_fused.add_metric([r.robot_id], float(r.readings_held_then_fused))
        for reason, n in sorted(r.readings_not_mapped.items()):
            not_mapped.add_metric([r.robot_id, reason], float(n))
    yield accepted
    yield dups
    yield refused
    yield mapped
    yield not_mapped
    yield held_fused
    yield conflict


def _mapper_metrics(stats: dict[str, Any]) -> Iterator[Metric]:
    if not stats:
        return
    buckets = stats.get("scan_seconds_buckets") or []
    if buckets:
        cumulative, running = [], 0
        for edge, n in buckets:
            running += int(n)
            cumulative.append(("+Inf" if edge == float("inf") else repr(float(edge)), running))
        h = HistogramMetricFamily("sonarmap_mapper_scan_seconds",
                                  "mapper time per scan: pose tracking, jitted update into the local grid, assembly")
        h.add_metric([], cumulative, sum_value=float(stats.get("scan_seconds_total", 0.0)))
        yield h
    for key, name, doc in (
        ("assembly_seconds_total", "sonarmap_mapper_assembly_seconds", "time fusing local-grid increments"),
        ("tiles_changed_total", "sonarmap_tiles_changed", "global tile changes (one per tile per scan)"),
        ("readings_integrated_total", "sonarmap_readings_integrated", "sonar and IR readings integrated"),
        ("readings_skipped_total", "sonarmap_readings_skipped", "readings skipped (rate limit, no echo; per robot: "
         "sonarmap_readings_not_mapped)"),
        ("readings_too_uncertain_total", "sonarmap_readings_too_uncertain", "readings skipped: pose too uncertain"),
        ("held_fusions_total", "sonarmap_fusions_held", "fusions held back by the anchor policy"),
    ):
        if key in stats:
            c = CounterMetricFamily(name, doc)
            c.add_metric([], float(stats[key]))
            yield c


def make_registry(backend: MapBackend) -> tuple[CollectorRegistry, Histogram]:
    registry = CollectorRegistry(auto_describe=False)
    registry.register(BackendCollector(backend))
    http = Histogram("sonarmap_http_request_seconds", "HTTP request latency by route template",
                     ["method", "route", "status"], registry=registry, buckets=HTTP_BUCKETS)
    return registry, http


class HttpMetricsMiddleware:
    """Times every HTTP request, labelled by the matched route's template (not the raw path: bounded)."""

    def __init__(self, app: ASGIApp, histogram: Histogram) -> None:
        self.app = app
        self.histogram = histogram

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = [500]

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                status[0] = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            self.histogram.labels(scope.get("method", "?"), template, f"{status[0] // 100}xx").observe(
                time.perf_counter() - t0)
