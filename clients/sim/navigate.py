"""Navigation while mapping (issue #5 item 6): simulated robots that map and drive to a goal using only the server.

Each robot is a disc of ``body_radius_m`` driven by unicycle commands (v, omega) in a simulator world, with
the simulator's sonar ring (clients/sim/sonar.py). Every tick of simulated time it

1. fires its sonars from its true pose and publishes the scan with RobotClient, reporting a localised
   pose (the true pose plus Gaussian noise of ``localiser_sigma``, with the matching pose_covariance);
2. plans on the shared map with ``POST /v1/maps/{map_id}/plan`` every ``replan_every_s`` (and whenever
   local steering finds every direction blocked), from its reported pose to the goal; unexplored space
   costs as ``unknown`` ("penalise" or "allow"), since the map starts empty;
3. picks the point ``lookahead_m`` ahead along the path and asks ``POST /v1/robots/{id}/steer`` (VFH on
   its local grid) for a heading toward it, then turns toward the heading and drives at
   ``max_speed_m_s * speed_factor``, slowed further while the heading error is large.

Collisions are checked against the world's geometry (the ground truth) in steps of at most 2 cm: a step
that would bring the body closer than ``body_radius_m`` to a surface is not taken and the robot stops for
good. The loop runs in lock-step simulated time, paced to ``speedup`` times real time at most: each tick waits
until the map holds every scan sent so far (``sync``, the map summary's ``scans_integrated``) before it
plans or steers, and then for the server's answers. So what a robot sees at each tick does not depend on
how fast the server integrates, a slow server slows the run down instead of changing it, and the same
settings drive the same run (the map is the same for the same scans: the fixed-point fusion is order-free).
"""

from __future__ import annotations

import logging
import math
import time
import urllib.error
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import zenoh

from clients.planner import ApiError, PlannerClient
from clients.robot import RobotClient
from clients.sim.motion import wrap
from clients.sim.sonar import SonarRing
from clients.sim.world import World
from clients.sim.worlds import get_world
from schemas.keys import KeySpace
from schemas.presets import PRESETS
from schemas.wire import Pose2D, RobotConfig, SensorSpec
from schemas.zenoh_conf import zenoh_config_json5

log = logging.getLogger("sonarmap.navigate")

# The Kang & Jin start poses (5.0, 0.8, 120 deg) and (6.0, 1.0, 150 deg) and goal (1.0, 6.0) do not all fit
# the office world: (5.0, 0.8) is 0.013 m from the partition at x = 5.013 and (1.0, 6.0) lies inside the
# corridor's south wall. These are the nearest points with 0.5 m clearance (robot body plus margin).
DEFAULT_STARTS: tuple[tuple[float, float, float], ...] = (
    (4.5, 0.85, math.radians(120.0)),
    (6.0, 1.0, math.radians(150.0)),
)
DEFAULT_GOAL: tuple[float, float] = (1.0, 6.55)
_CHECK_STEP_M = 0.02
_CHECK_STEP_RAD = 0.05
# Plan radii tried in turn when the robot's own cell is blocked at the full radius (a sonar-thickened
# wall next to it): a thinner costmap lets it plan its way out.
_FALLBACK_RADII = (0.18, 0.12)


@dataclass(frozen=True)
class NavSettings:
    connect: tuple[str, ...]
    api_url: str
    api_key: str | None = None
    goal_xy_m: tuple[float, float] = DEFAULT_GOAL
    starts: tuple[tuple[float, float, float], ...] = DEFAULT_STARTS
    world: str = "office"
    map_id: str = "default"
    rate_hz: float = 10.0
    max_speed_m_s: float = 0.4
    max_turn_rad_s: float = 1.2
    speedup: float = 1.0
    duration_s: float = 240.0  # simulated seconds before giving up
    body_radius_m: float = 0.2
    plan_radius_m: float = 0.25
    unknown: Literal["allow", "penalise"] = "penalise"
    replan_every_s: float = 2.0
    lookahead_m: float = 0.6
    goal_tolerance_m: float = 0.3
    bbox_margin_m: float = 4.0
    seed: int = 1
    preset: str = "p3dx16"
    key_prefix: str = "sonarmap"
    robot_prefix: str = "nav"
    localiser_sigma: tuple[float, float] = (0.01, 0.0025)
    http_timeout_s: float = 60.0  # the first plan on a fresh server may compile the planner's kernels
    sync: bool = True  # wait each tick until the map holds every scan sent (module docstring)
    sync_timeout_s: float = 30.0  # longest wait for one tick's scans before going on without them


@dataclass
class NavResult:
    """One robot's run. time_s: simulated seconds to the goal (None: not reached); trajectory (n, 3) true poses."""

    robot_id: str
    reached: bool = False
    collided: bool = False
    time_s: float | None = None
    distance_m: float = 0.0
    min_clearance_m: float = math.inf
    plans: int = 0
    plan_failures: int = 0
    steers: int = 0
    blocked_steers: int = 0
    trajectory: list[tuple[float, float, float]] = field(default_factory=list)

    def summary(self) -> str:
        outcome = f"reached the goal in {self.time_s:.1f} s" if self.reached else (
            "collided" if self.collided else "did not reach the goal")
        return (f"{self.robot_id}: {outcome} (simulated), {self.distance_m:.1f} m driven, closest approach of its "
                f"centre to a wall {self.min_clearance_m:.3f} m, {self.plans} plans ({self.plan_failures} failed), "
                f"{self.steers} steers ({self.blocked_steers} blocked)")


class DiscRobot:
    """A disc of radius_m moving by unicycle commands in a world, stopping for good on contact."""

    def __init__(self, world: World, pose: tuple[float, float, float], radius_m: float) -> None:
        self.world = world
        self.radius_m = radius_m
        self.pose = np.array(pose, dtype=np.float64)
        self.collided = False
        self.distance_m = 0.0
        self.min_clearance_m = float(world.clearance(pose[0], pose[1]))
        if self.min_clearance_m < radius_m:
            msg = f"start pose {pose} is {self.min_clearance_m:.3f} m from a surface, under the radius {radius_m} m"
            raise ValueError(msg)

    def drive(self, v_m_s: float, omega_rad_s: float, dt_s: float) -> None:
        if self.collided:
            return
        n = max(1, math.ceil(max(abs(v_m_s) * dt_s / _CHECK_STEP_M, abs(omega_rad_s) * dt_s / _CHECK_STEP_RAD)))
        h = dt_s / n
        for _ in range(n):
            x, y, yaw = self.pose
            mid = yaw + 0.5 * omega_rad_s * h
            nx, ny = x + v_m_s * h * math.cos(mid), y + v_m_s * h * math.sin(mid)
            clearance = float(self.world.clearance(nx, ny))
            if clearance < self.radius_m:
                self.collided = True
                return
            self.min_clearance_m = min(self.min_clearance_m, clearance)
            self.distance_m += abs(v_m_s) * h
            self.pose = np.array([nx, ny, wrap(yaw + omega_rad_s * h)])


def lookahead_point(path: np.ndarray, xy: np.ndarray, lookahead_m: float) -> tuple[float, float]:
    """The point lookahead_m along the polyline path (n, 2) past the point of it nearest to xy (its end at most)."""
    if len(path) < 2:
        return float(path[-1, 0]), float(path[-1, 1])
    a, b = path[:-1], path[1:]
    ab = b - a
    length2 = np.maximum((ab * ab).sum(axis=1), 1e-12)
    t = np.clip(((xy - a) * ab).sum(axis=1) / length2, 0.0, 1.0)
    proj = a + t[:, None] * ab
    i = int(np.argmin(np.hypot(*(proj - xy).T)))
    point, left = proj[i], lookahead_m
    for k in range(i, len(b)):
        step = float(np.hypot(*(b[k] - point)))
        if step >= left:
            out = point + (b[k] - point) * (left / step)
            return float(out[0]), float(out[1])
        left -= step
        point = b[k]
    return float(path[-1, 0]), float(path[-1, 1])


class Navigator:
    """One robot: its body, sonar ring, reported pose and the server-side plan it follows."""

    def __init__(self, robot_id: str, world: World, start: tuple[float, float, float], settings: NavSettings,
                 seed: int) -> None:
        self.robot_id = robot_id
        self.settings = settings
        self.body = DiscRobot(world, start, settings.body_radius_m)
        sensors = [SensorSpec.model_validate(spec) for spec in PRESETS[settings.preset]]
        self.config = RobotConfig(robot_id=robot_id, map_id=settings.map_id, sensors=sensors)
        self.ring = SonarRing(world.segments, sensors)
        sonar_ss, loc_ss = np.random.SeedSequence(seed).spawn(2)
        self._sonar_rng = np.random.Generator(np.random.PCG64(sonar_ss))
        self._loc_rng = np.random.Generator(np.random.PCG64(loc_ss))
        self.reported = self.body.pose.copy()
        self.path: np.ndarray | None = None
        self._planned_at_s = -math.inf
        self.result = NavResult(robot_id)

    def scan_message(self) -> tuple[Pose2D, list[float | None], list[float]]:
        """Fire the ring from the true pose; (reported pose, ranges, pose covariance)."""
        ranges = self.ring.ranges(self.body.pose, self._sonar_rng)
        s_xy, s_yaw = self.settings.localiser_sigma
        noisy = self.body.pose + self._loc_rng.normal(0.0, 1.0, 3) * np.array([s_xy, s_xy, s_yaw])
        noisy[2] = wrap(float(noisy[2]))
        self.reported = noisy
        cov = [s_xy * s_xy, 0.0, 0.0, 0.0, s_xy * s_xy, 0.0, 0.0, 0.0, s_yaw * s_yaw]
        pose = Pose2D(x_m=float(noisy[0]), y_m=float(noisy[1]), yaw_rad=float(noisy[2]))
        return pose, [None if math.isnan(r) else float(r) for r in ranges], cov

    def _plan(self, planner: PlannerClient, now_s: float) -> None:
        s = self.settings
        x, y = float(self.reported[0]), float(self.reported[1])
        gx, gy = s.goal_xy_m
        m = s.bbox_margin_m
        bbox = (min(x, gx) - m, min(y, gy) - m, max(x, gx) + m, max(y, gy) + m)
        self._planned_at_s = now_s
        self.result.plans += 1
        for radius in (s.plan_radius_m, *_FALLBACK_RADII):
            try:
                plan = planner.plan(s.map_id, (x, y), s.goal_xy_m, robot_radius_m=radius, unknown=s.unknown,
                                    bbox=bbox)
            except ApiError as error:
                detail = str(error.problem.get("detail", ""))
                if error.status == 422 and detail.startswith("start cell") and radius != _FALLBACK_RADII[-1]:
                    continue  # too close to a wall for this radius: try a thinner costmap
                if error.status != 404:  # 404: the map does not exist yet (no scan integrated)
                    self.result.plan_failures += 1
                    log.info("%s: plan failed (%s), keeping the previous path", self.robot_id, error)
                return
            self.path = np.asarray(plan.path_m, dtype=np.float64)
            return

    def command(self, planner: PlannerClient, now_s: float) -> tuple[float, float]:
        """(v_m_s, omega_rad_s) for the next tick, from a (re)plan when due and a VFH steer."""
        s = self.settings
        if self.path is None or now_s - self._planned_at_s >= s.replan_every_s:
            self._plan(planner, now_s)
        xy = self.reported[:2]
        target = s.goal_xy_m if self.path is None else lookahead_point(self.path, xy, s.lookahead_m)
        yaw = float(self.reported[2])
        bearing = math.atan2(target[1] - xy[1], target[0] - xy[0])
        try:
            steer = planner.steer(self.robot_id, target)
        except ApiError as error:
            if error.status != 404:  # 404: no local grid yet; turn toward the target in place
                raise
            return 0.0, self._turn(wrap(bearing - yaw))
        self.result.steers += 1
        if steer.heading_rad is None:
            self.result.blocked_steers += 1
            self._planned_at_s = -math.inf  # re-plan next tick
            return 0.0, 0.5 * self._turn(wrap(bearing - yaw))
        error_rad = wrap(steer.heading_rad - yaw)
        alignment = max(0.0, math.cos(error_rad)) ** 2 if abs(error_rad) < math.radians(60.0) else 0.0
        return s.max_speed_m_s * steer.speed_factor * alignment, self._turn(error_rad)

    def _turn(self, error_rad: float) -> float:
        limit = self.settings.max_turn_rad_s
        return max(-limit, min(limit, 2.0 * error_rad))


def parse_floats(text: str, n: int, what: str) -> tuple[float, ...]:
    """n comma-separated finite numbers (a command-line point or pose); ValueError otherwise."""
    parts = text.split(",")
    values = tuple(float(p) for p in parts) if len(parts) == n else ()
    if len(values) != n or not all(math.isfinite(v) for v in values):
        msg = f"{what} wants {n} comma-separated finite numbers, got {text!r}"
        raise ValueError(msg)
    return values


# Simulated seconds between progress lines (run_navigation's ``progress``).
PROGRESS_EVERY_S = 10.0


def progress_line(now_s: float, navigators: list[Navigator], goal_xy_m: tuple[float, float]) -> str:
    """One line of where every robot is: ``t=20 s: nav1 3.2 m to go, nav2 reached``."""
    parts = []
    for nav in navigators:
        if nav.result.reached:
            parts.append(f"{nav.robot_id} reached the goal")
        elif nav.body.collided:
            parts.append(f"{nav.robot_id} collided")
        else:
            to_go = math.hypot(nav.body.pose[0] - goal_xy_m[0], nav.body.pose[1] - goal_xy_m[1])
            parts.append(f"{nav.robot_id} at ({nav.body.pose[0]:.1f}, {nav.body.pose[1]:.1f}) {to_go:.1f} m to go, "
                         f"{nav.result.plans} plans")
    return f"t={now_s:.0f} s: " + ", ".join(parts)


def scans_integrated(planner: PlannerClient, map_id: str) -> int:
    """The map summary's count of integrated scans; 0 for a map that does not exist yet."""
    try:
        return planner.map(map_id).scans_integrated
    except ApiError as error:
        if error.status != 404:
            raise
        return 0


def wait_integrated(planner: PlannerClient, map_id: str, scans: int, timeout_s: float) -> bool:
    """Wait (bounded by timeout_s) until the map counts at least ``scans`` integrated scans; False on timeout."""
    deadline = time.monotonic() + timeout_s
    pause_s = 0.001
    while True:
        if scans_integrated(planner, map_id) >= scans:
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(pause_s)
        pause_s = min(2.0 * pause_s, 0.05)


def run_navigation(settings: NavSettings, progress: Callable[[str], None] | None = None) -> list[NavResult]:
    """Drive every start to the goal (module docstring); results per robot, in the order of the starts.

    ``progress`` gets a line (``progress_line``) every PROGRESS_EVERY_S simulated seconds and whenever a robot
    reaches the goal or collides."""
    world = get_world(settings.world)
    planner = PlannerClient(settings.api_url, timeout_s=settings.http_timeout_s, api_key=settings.api_key)
    navigators = [Navigator(f"{settings.robot_prefix}{k + 1}", world, start, settings, settings.seed * 1000 + k)
                  for k, start in enumerate(settings.starts)]
    conf = zenoh.Config.from_json5(zenoh_config_json5("client", connect=list(settings.connect)))
    dt_s = 1.0 / settings.rate_hz
    with zenoh.open(conf) as session:
        clients = [RobotClient(session, nav.config, keys=KeySpace(settings.key_prefix)) for nav in navigators]
        start_wall = time.monotonic()
        tick = 0
        # Scans already in the map (a map id used before) count toward the wait's target from the start.
        sync = settings.sync
        sent = scans_integrated(planner, settings.map_id) if sync else 0
        active = list(range(len(navigators)))
        while active and tick * dt_s < settings.duration_s:
            now_s = tick * dt_s
            for k in active:
                pose, ranges, cov = navigators[k].scan_message()
                clients[k].send(pose, ranges, stamp_ns=round(now_s * 1e9), pose_covariance=cov)
                sent += 1
            if sync and not wait_integrated(planner, settings.map_id, sent, settings.sync_timeout_s):
                # Scans refused or lost on the way (a server that wants credentials for writes, say): waiting
                # again every tick would only stall the run.
                log.warning("the map %s holds fewer than the %d scans sent after %.0f s: going on without waiting "
                            "for the map from now on", settings.map_id, sent, settings.sync_timeout_s)
                sync = False
            for k in active:
                nav = navigators[k]
                try:
                    v, omega = nav.command(planner, now_s)
                except (ApiError, urllib.error.URLError, TimeoutError) as error:
                    log.warning("%s: server request failed (%s); standing still", nav.robot_id, error)
                    v, omega = 0.0, 0.0
                nav.body.drive(v, omega, dt_s)
                nav.result.trajectory.append((float(nav.body.pose[0]), float(nav.body.pose[1]),
                                              float(nav.body.pose[2])))
            tick += 1
            changed = False
            for k in list(active):
                nav = navigators[k]
                gx, gy = settings.goal_xy_m
                if math.hypot(nav.body.pose[0] - gx, nav.body.pose[1] - gy) <= settings.goal_tolerance_m:
                    nav.result.reached, nav.result.time_s = True, tick * dt_s
                    active.remove(k)
                    changed = True
                elif nav.body.collided:
                    active.remove(k)
                    changed = True
            every = max(1, round(PROGRESS_EVERY_S / dt_s))
            if progress is not None and (changed or tick % every == 0):
                progress(progress_line(tick * dt_s, navigators, settings.goal_xy_m))
            delay = start_wall + tick * dt_s / settings.speedup - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        for client in clients:
            client.flush(timeout_s=30.0)
            client.close()
    for nav in navigators:
        nav.result.collided = nav.body.collided
        nav.result.distance_m = nav.body.distance_m
        nav.result.min_clearance_m = nav.body.min_clearance_m
    return [nav.result for nav in navigators]
