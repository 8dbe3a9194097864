"""Planning against a real ``sonarmap serve``: plans on a map a simulated fleet built, checked against the
simulator's ground truth, and navigation while mapping (robots that start with an empty map and reach a goal
with nothing but the server's /plan and /steer)."""

from __future__ import annotations

import itertools
import logging
import math
import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from clients.planner import ApiError, PlannerClient
from clients.sim.groundtruth import FREE, GroundTruth, ground_truth
from clients.sim.navigate import DEFAULT_GOAL, DEFAULT_STARTS, NavSettings, run_navigation
from clients.sim.worlds import get_world
from tests.integration.procs import ROOT, ServeProcess, run_sim, serving, wait_until

pytestmark = pytest.mark.integration
ROBOT_RADIUS_M = 0.25
BODY_RADIUS_M = 0.2
SPEEDUP = 8.0


# The in-process run's summaries (without the robot ids), for the command's run to be compared with: the same
# settings must drive the same run, whatever the machine's load.
_IN_PROCESS_SUMMARIES: list[str] = []


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServeProcess]:
    with serving(tmp_path_factory.mktemp("nav") / "data") as srv:
        yield srv


@pytest.fixture(scope="module")
def truth() -> GroundTruth:
    return ground_truth(get_world("office"), 0.02)


def truth_clearance(truth: GroundTruth, points: np.ndarray) -> float:
    """Smallest distance (m) from the points (n, 2) to a ground-truth cell that is not free (a surface or
    inside a solid), measured to the cell's nearest edge: an independent check of the world's geometry."""
    res = truth.resolution_m
    blocked_r, blocked_c = np.nonzero(truth.grid != FREE)
    x0 = truth.origin_x_m + blocked_c * res
    y0 = truth.origin_y_m + blocked_r * res
    best = math.inf
    for x, y in points:
        near = (np.abs(x0 - x) < 1.0) & (np.abs(y0 - y) < 1.0)
        dx = np.maximum(np.maximum(x0[near] - x, x - (x0[near] + res)), 0.0)
        dy = np.maximum(np.maximum(y0[near] - y, y - (y0[near] + res)), 0.0)
        if dx.size:
            best = min(best, float(np.hypot(dx, dy).min()))
    return best


def densify(path: np.ndarray, step_m: float = 0.02) -> np.ndarray:
    out = [path[:1]]
    for a, b in itertools.pairwise(path):
        n = max(1, math.ceil(float(np.hypot(*(b - a))) / step_m))
        out.append(a + (b - a) * (np.arange(1, n + 1)[:, None] / n))
    return np.vstack(out)


def nearest_passable(cost: np.ndarray, origin: tuple[float, float], res: float, x: float, y: float) -> tuple[
    float, float
]:
    """The centre of the costmap cell nearest (x, y) that a robot centre may occupy: a known free point."""
    rows, cols = np.nonzero(cost < 253)
    xs, ys = origin[0] + (cols + 0.5) * res, origin[1] + (rows + 0.5) * res
    k = int(np.argmin(np.hypot(xs - x, ys - y)))
    return float(xs[k]), float(ys[k])


def test_plans_on_a_fleet_map_are_collision_free_on_the_ground_truth(server: ServeProcess, truth: GroundTruth) -> None:
    # 150 s: long enough for each robot to drive through the rooms the plans start and end in (the sensor model
    # does not trust the 4-5 m echoes that used to map a room from the corridor, docs/sensor_model.md).
    result = run_sim(server.zenoh_endpoint, "--robots", "3", "--world", "office", "--duration", "150",
                     "--speedup", "6", "--seed", "3")
    assert result.returncode == 0, result.stderr[-2000:]
    assert wait_until(lambda: server.get_json("/healthz")["mapper_lag"] == 0, 60)
    planner = PlannerClient(server.base_url, timeout_s=60.0, api_key=server.admin_key)
    costmap = planner.costmap("default", robot_radius_m=ROBOT_RADIUS_M, unknown="forbid")
    assert planner.costmap("default", robot_radius_m=ROBOT_RADIUS_M, unknown="forbid") is costmap  # 304: kept
    origin = (costmap.origin_x_m, costmap.origin_y_m)
    # Waypoints of the fleet's routes, rooms apart, each moved to the nearest cell the map knows to be free:
    # south room 1 to south room 4 (two doors and the corridor), south room 1 to the side corridor, south
    # room 4 to north-west room 1.
    pairs = [((2.513, 2.817), (17.513, 4.817)), ((2.513, 4.817), (9.913, 11.513)), ((18.813, 4.817), (1.013, 9.517))]
    for want_start, want_goal in pairs:
        start = nearest_passable(costmap.cost, origin, costmap.resolution_m, *want_start)
        goal = nearest_passable(costmap.cost, origin, costmap.resolution_m, *want_goal)
        assert math.dist(start, want_start) < 0.5 and math.dist(goal, want_goal) < 0.5
        plan = planner.plan("default", start, goal, robot_radius_m=ROBOT_RADIUS_M, unknown="forbid", smooth=True)
        path = np.array(plan.path_m)
        assert math.dist(path[0], start) < 0.05 and math.dist(path[-1], goal) < 0.05
        straight = math.dist(start, goal)
        assert straight <= plan.length_m < 2.0 * straight + 2.0
        assert plan.smoothed_path_m is not None
        clearance = truth_clearance(truth, densify(path))
        smoothed = truth_clearance(truth, densify(np.array(plan.smoothed_path_m)))
        print(f"plan {start} -> {goal}: {plan.length_m:.2f} m, ground-truth clearance {clearance:.3f} m "
              f"(smoothed {smoothed:.3f} m)")
        # The path keeps its centre out of the 0.25 m inscribed band round what the map holds occupied, and
        # the graded band pushes it further; shortcuts run along the inscribed edge. The sonar map's walls
        # lie within a cell or two of the true ones. Measured: 0.475 m (smoothed 0.23-0.26 m).
        assert clearance > 0.3
        assert smoothed > 0.15
    with pytest.raises(ApiError) as info:
        planner.plan("default", (2.513, 7.017), (500.0, 500.0))
    assert info.value.status == 422 and "outside" in str(info.value.problem["detail"])
    with pytest.raises(ApiError) as info:
        planner.plan("default", (2.513, 2.817), (17.513, 4.817), max_expansions=100)
    assert info.value.status == 503 and info.value.retry_after_s == 1.0
    # Steering at a pose 0.33 m from the corridor's south wall (y = 6.017), facing it, toward a target
    # behind it: the stop rule holds the robot and the heading leaves the wall.
    steer = planner.steer_at("default", (9.0, 6.35, -math.pi / 2), (9.0, 4.0))
    assert steer.blocked_ahead and steer.speed_factor == 0.0 and steer.masked_sectors
    assert steer.heading_rad is not None and math.sin(steer.heading_rad) > 0.0


def test_navigation_while_mapping_reaches_the_goal(server: ServeProcess, truth: GroundTruth) -> None:
    """Plans through unknown space at a penalty (the navigator's default): the sensor model clears free space
    out to 1.5-3 m of echo range (docs/sensor_model.md), so the goal lies in unknown space until the robot
    is near it."""
    status, _, _ = server.get_bytes("/v1/maps/nav")
    assert status == 404  # the robots start with no map at all
    settings = NavSettings(connect=(server.zenoh_endpoint,), api_url=server.base_url, api_key=server.admin_key,
                           map_id="nav",
                           speedup=SPEEDUP, duration_s=150.0, body_radius_m=BODY_RADIUS_M, unknown="penalise")
    results = run_navigation(settings)
    assert len(results) == len(DEFAULT_STARTS)
    for result, start in zip(results, DEFAULT_STARTS, strict=True):
        print(result.summary())
        assert result.reached and not result.collided, result.summary()
        assert result.time_s is not None and result.time_s < 150.0
        # A plan asked for while the robot stands in a band the map has just inflated can fail; the navigator
        # keeps its last plan and asks again (measured: 3 of 18 and 1 of 17; the run is lock-step with the
        # mapper, so these do not depend on the machine's load).
        assert result.plans >= 2 and result.steers > 0 and result.plan_failures <= result.plans // 3
        trajectory = np.array(result.trajectory)
        assert math.dist(trajectory[-1, :2], DEFAULT_GOAL) <= settings.goal_tolerance_m
        assert math.dist(trajectory[0, :2], start[:2]) < 0.1
        # Independent of the simulator's own contact check: the ground-truth grid.
        clearance = truth_clearance(truth, trajectory[:, :2])
        print(f"{result.robot_id}: ground-truth clearance of the centre {clearance:.3f} m")
        assert clearance >= BODY_RADIUS_M
    summary = server.get_json("/v1/maps/nav")
    assert summary["robots"] == ["nav1", "nav2"] and summary["scans_integrated"] > 0
    _IN_PROCESS_SUMMARIES[:] = [result.summary().removeprefix(result.robot_id) for result in results]



def test_sim_navigate_command(server: ServeProcess) -> None:
    cmd = [sys.executable, "-m", "services.commands.cli", "sim", "--connect", server.zenoh_endpoint, "--api-key",
           str(server.admin_key), "--api-url", server.base_url, "--navigate-to", ",".join(str(v) for v in DEFAULT_GOAL),
           "--map-id", "nav-cli", "--robot-prefix", "cli", "--speedup", str(SPEEDUP), "--duration", "150"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)
    lines = [line for line in out.stdout.splitlines() if line.startswith("sonarmap sim: cli")]
    assert out.returncode == 0, out.stdout + out.stderr[-2000:]
    assert len(lines) == 2 and all("reached the goal" in line for line in lines), lines
    if _IN_PROCESS_SUMMARIES:  # the in-process test ran first, in this module's server, on a map of its own
        assert [line.removeprefix(f"sonarmap sim: cli{k + 1}") for k, line in enumerate(lines)] == _IN_PROCESS_SUMMARIES
    # Progress while it runs: where each robot is, every 10 simulated seconds and when one arrives.
    progress = [line for line in out.stdout.splitlines() if line.startswith("sonarmap sim: t=")]
    assert progress and "m to go" in progress[0] and "reached the goal" in progress[-1], out.stdout
    bad_cmd = [sys.executable, "-m", "services.commands.cli", "sim", "--navigate-to", "1,nan"]
    bad = subprocess.run(bad_cmd, cwd=ROOT, capture_output=True, text=True, timeout=60, check=False)
    assert bad.returncode != 0 and "--navigate-to wants 2" in bad.stderr
    # Both runs were recorded by the server as robots of their own maps.
    assert wait_until(lambda: server.get_json("/v1/maps/nav-cli")["robots"] == ["cli1", "cli2"], 30)


def test_start_inside_a_wall_is_refused() -> None:
    """A start pose inside a wall is refused before anything is sent."""
    settings = NavSettings(connect=("tcp/127.0.0.1:1",), api_url="http://127.0.0.1:1", starts=((5.0, 0.8, 2.1),))
    with pytest.raises(ValueError, match="under the radius"):
        run_navigation(settings)


def test_scans_that_never_reach_the_map_stall_the_run_once(server: ServeProcess, caplog: pytest.LogCaptureFixture
                                                           ) -> None:
    """Scans published under another key prefix never reach this server's map: the first tick waits its
    sync_timeout_s, says so once, and the run goes on without waiting."""
    settings = NavSettings(connect=(server.zenoh_endpoint,), api_url=server.base_url, api_key=server.admin_key,
                           map_id="nav-lost", robot_prefix="lost", key_prefix="elsewhere", speedup=50.0,
                           duration_s=2.0, sync_timeout_s=1.0)
    with caplog.at_level(logging.WARNING, logger="sonarmap.navigate"):
        results = run_navigation(settings)
    assert len(results) == 2 and not any(r.reached for r in results)
    assert all(len(r.trajectory) == 20 for r in results)  # every tick of the 2 simulated s ran
    waits = [rec for rec in caplog.records if "going on without waiting" in rec.getMessage()]
    assert len(waits) == 1, [rec.getMessage() for rec in caplog.records]
