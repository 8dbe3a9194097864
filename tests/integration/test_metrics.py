"""GET /metrics: Prometheus text that parses, whose counters move as a simulated fleet maps."""

from __future__ import annotations

from pathlib import Path

import pytest
from prometheus_client.parser import text_string_to_metric_families

from tests.integration.procs import ServeProcess, run_sim, serving, wait_until

pytestmark = pytest.mark.integration


def scrape(srv: ServeProcess) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    status, headers, body = srv.get_bytes("/metrics")
    assert status == 200 and headers["content-type"].startswith("text/plain")
    out = {}
    for family in text_string_to_metric_families(body.decode()):
        for sample in family.samples:
            out[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    return out


def test_metrics_parse_and_move_with_a_fleet(tmp_path: Path) -> None:
    with serving(tmp_path / "data") as srv:
        before = scrape(srv)
        assert before[("sonarmap_backend_up", ())] == 1.0
        assert before[("sonarmap_mapper_scan_seconds_count", ())] == 0.0
        result = run_sim(srv.zenoh_endpoint, "--robots", "2", "--duration", "10", "--speedup", "5")
        assert result.returncode == 0, result.stderr[-2000:]
        assert wait_until(lambda: srv.get_json("/healthz")["mapper_lag"] == 0, 60)
        srv.get_bytes("/v1/maps/default/grid?format=png")
        srv.get_bytes("/v1/maps/nope")
        after = scrape(srv)
    assert after[("sonarmap_scans_accepted_total", (("robot", "sim1"),))] == 100.0
    assert after[("sonarmap_scans_accepted_total", (("robot", "sim2"),))] == 100.0
    assert after[("sonarmap_mapper_scan_seconds_count", ())] == 200.0
    assert after[("sonarmap_mapper_scan_seconds_sum", ())] > 0.0
    assert after[("sonarmap_tiles_changed_total", ())] > 0.0
    assert after[("sonarmap_readings_integrated_total", ())] > 0.0
    assert after[("sonarmap_journal_position", ())] >= 202.0  # 2 configs + 200 scans
    assert after[("sonarmap_zenoh_session", (("state", "open"),))] == 1.0
    grid = (("method", "GET"), ("route", "/v1/maps/{map_id}/grid"), ("status", "2xx"))
    assert after[("sonarmap_http_request_seconds_count", grid)] >= 1.0
    missing = (("method", "GET"), ("route", "/v1/maps/{map_id}"), ("status", "4xx"))
    assert after[("sonarmap_http_request_seconds_count", missing)] >= 1.0
