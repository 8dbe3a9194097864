"""What became of a robot's readings, at GET /v1/robots/{id} and /metrics, in both deployments (issue 13).

An odometry-only simulated robot (no pose_covariance) drives 20 s: under the default anchor policy (auto)
``sonarmap serve`` maps it over its whole run and counts its rate-limited readings; the multi-process
topology with ``--anchor-policy hold`` holds most of its evidence and says so, through the api's zenoh
queries to the mapper. Each reason is logged once.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from prometheus_client.parser import text_string_to_metric_families

from tests.integration.procs import RoleProcess, ServeProcess, Topology, run_sim, serving, wait_until

pytestmark = pytest.mark.integration

SCANS = 200  # 20 simulated seconds at 10 Hz, 8 m at 0.4 m/s
READINGS = SCANS * 16  # P3-DX: 16 sonars


def run_odometry_robot(endpoint: str) -> None:
    result = run_sim(endpoint, "--robots", "1", "--odometry-only", "--robot-prefix", "odo", "--duration",
                     str(SCANS / 10), "--speedup", "10")
    assert result.returncode == 0 and " 0 unacked, 0 refused" in result.stdout, result.stdout + result.stderr[-2000:]


def mapped_all(srv: ServeProcess | RoleProcess) -> dict[str, Any] | None:
    """The robot's state once every scan is integrated (None until then)."""
    try:
        health = srv.get_json("/healthz")
        robot = srv.get_json("/v1/robots/odo1")
    except OSError:
        return None
    if health["mapper_lag"] != 0 or robot["counts"]["accepted"] != SCANS:
        return None
    decided = robot["readings_mapped"] + sum(robot["readings_not_mapped"].values()) - robot["readings_held_then_fused"]
    return robot if decided == READINGS else None


def metrics(srv: ServeProcess | RoleProcess) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    status, _, body = srv.get_bytes("/metrics")
    assert status == 200
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for f in text_string_to_metric_families(body.decode()) for s in f.samples}


def assert_metrics_match(srv: ServeProcess | RoleProcess, robot: dict[str, Any]) -> None:
    samples = metrics(srv)
    odo = (("robot", "odo1"),)
    assert samples[("sonarmap_readings_mapped_total", odo)] == robot["readings_mapped"]
    assert samples[("sonarmap_readings_held_then_fused_total", odo)] == robot["readings_held_then_fused"]
    for reason, n in robot["readings_not_mapped"].items():
        assert samples[("sonarmap_readings_not_mapped_total", (("reason", reason), ("robot", "odo1")))] == n


def logged(lines: list[str], text: str) -> int:
    return sum("robot odo1:" in line and text in line for line in lines)


def wait_robot(srv: ServeProcess | RoleProcess) -> dict[str, Any]:
    """Wait (bounded) until every reading of the robot's scans is decided; its state then."""
    found: dict[str, dict[str, Any]] = {}

    def ready() -> bool:
        robot = mapped_all(srv)
        if robot is not None:
            found["robot"] = robot
        return robot is not None

    assert wait_until(ready, 120), srv.get_json("/v1/robots/odo1")
    return found["robot"]


def test_serve_maps_an_odometry_only_robot_and_counts_what_it_skips(tmp_path: Path) -> None:
    # The conventional model, where the anchor policy decides (the uncertainty-aware default spreads each
    # reading over the pose error instead and holds nothing).
    with serving(tmp_path / "data", extra=["--model", "halting"]) as srv:
        run_odometry_robot(srv.zenoh_endpoint)
        robot = wait_robot(srv)
        assert_metrics_match(srv, robot)
        bounds = srv.get_json("/v1/maps/default")["bounds"]
    assert robot["localiser"] is False and robot["pose_covariance"] is not None
    skipped = robot["readings_not_mapped"]
    # 4 cm a scan against 5 cm cells: about half the readings are rate-limited; nothing is held.
    assert skipped["rate_limit"] > 0.3 * READINGS and "held" not in skipped
    assert robot["readings_mapped"] > 0.3 * READINGS and robot["readings_held_then_fused"] == 0
    assert bounds["x_max_m"] - bounds["x_min_m"] > 8.0  # its whole run is on the map
    assert logged(srv.lines, "readings skipped by the rate limit") == 1
    assert logged(srv.lines, "readings fused although its pose is uncertain") == 1


def test_serve_with_the_long_echo_rule_counts_the_echoes_it_skips(tmp_path: Path) -> None:
    """``--multipath-neighbour-deg 45`` (docs/sensor_model.md §3): echoes more than 0.5 m longer than a
    neighbouring sonar's are skipped, counted as multipath at GET /v1/robots/{id} and /metrics, logged once."""
    with serving(tmp_path / "data", extra=["--multipath-neighbour-deg", "45"]) as srv:
        run_odometry_robot(srv.zenoh_endpoint)
        robot = wait_robot(srv)
        assert_metrics_match(srv, robot)
    skipped = robot["readings_not_mapped"]
    assert 0.02 * READINGS < skipped["multipath"] < 0.5 * READINGS, skipped
    assert logged(srv.lines, "echoes skipped as specular or multipath") == 1


def test_topology_with_hold_shows_the_held_readings(tmp_path: Path) -> None:
    # The mappers take the long-echo rule's flag too.
    with Topology(tmp_path / "data", mappers={"m1": "default"}, apis=1,
                  mapper_args=["--model", "halting", "--anchor-policy", "hold", "--multipath-neighbour-deg", "45"],
                  ) as topo:
        run_odometry_robot(topo.endpoint)
        api = topo.apis[0]
        robot = wait_robot(api)
        assert_metrics_match(api, robot)
        mapper_lines = list(topo.mappers["m1"].lines)
    assert robot["localiser"] is False
    skipped = robot["readings_not_mapped"]
    assert skipped["held"] > robot["readings_mapped"] > 0 and skipped["rate_limit"] > 0
    assert skipped["multipath"] > 0
    assert robot["readings_held_then_fused"] == 0  # it never reports a certain pose
    assert logged(mapper_lines, "readings held in its local grid") == 1
    assert logged(mapper_lines, "sends no pose_covariance") == 1
