"""A simulated sonar robot: route following with Table 1 errors, a sonar ring, wire-format scans.

Firing: every ``1 / rate_hz`` s of simulated time (seq 0 at t = 0), or, with ``fire_every_m``, at
every ``fire_every_m`` metres of commanded travel as in [S1] (seq 0 at the start, then only while
translating). ``odom`` is the dead-reckoned (commanded) pose; ``true_pose`` is what the sonars see.

Randomness: ``seed`` spawns independent streams: motion error, sonar noise, localiser noise, spurious
sonar echoes, and the robot's speed-of-sound error (one draw, used by ``RangerNoise``), so the same seed
gives the same true path whatever the sensors or the sonar model, and switching spurious echoes on
changes no other reading.

Stop-and-go (a robot that fires only where it stops): ``drive(distance_m, wait_s)`` then ``fire()``;
do not mix these with ``step``/``next_scan`` on one robot.

A robot that has stopped (collision, or the end of ``laps``) keeps firing from where it stands in
time mode; in distance mode ``next_scan`` raises ``SimStoppedError``.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from clients.sim.motion import CovarianceMotionError, MotionError, RouteFollower
from clients.sim.sonar import SonarModel, SonarRing
from clients.sim.world import Route, World
from clients.sim.worlds import get_world
from schemas.presets import PRESETS
from schemas.wire import Pose2D, RobotConfig, Scan, SensorSpec


class SimStoppedError(RuntimeError):
    """The robot stopped before it reached the next firing distance."""


@dataclass(frozen=True)
class ScanArrays:
    """``n`` firings: stamps ``(n,) int64``, odom and true poses ``(n, 3)``, ranges ``(n, k)``, NaN = none."""

    stamp_ns: np.ndarray
    odom: np.ndarray
    true_pose: np.ndarray
    ranges_m: np.ndarray


def _sensor_list(
    sensors: str | Sequence[SensorSpec | dict[str, object]],
) -> tuple[str | None, list[SensorSpec]]:
    if isinstance(sensors, str):
        if sensors not in PRESETS:
            msg = f"unknown sensor preset {sensors!r}; known: {', '.join(PRESETS)}"
            raise ValueError(msg)
        return sensors, [SensorSpec.model_validate(d) for d in PRESETS[sensors]]
    return None, [s if isinstance(s, SensorSpec) else SensorSpec.model_validate(s) for s in sensors]


def footprint_radius_m(sensors: Sequence[SensorSpec]) -> float:
    """The simulated body: a disc through its outermost sensor mount (the rangers sit on the body's edge),
    rounded up to the centimetre (0.26 m for the P3-DX ring, 0.30 m for ring24)."""
    edge_cm = 100.0 * max(math.hypot(s.mount.x_m, s.mount.y_m) for s in sensors)
    return max(0.05, math.ceil(round(edge_cm, 3)) / 100.0)


class SimRobot:
    """One simulated robot in ``world`` (a World or a built-in name) driving ``route``.

    ``route`` is a list of waypoints or an index into ``world.routes``; ``start_index`` rotates the
    loop so robots sharing a route start apart. ``motion_error`` is True (Table 1), False (perfect
    motion), a MotionError or a CovarianceMotionError; ``error_on`` picks whether it moves the true
    pose ("true", [S1]) or the odometry ("odom"; see clients/sim/motion.py). ``localiser_sigma`` =
    (sigma_xy_m, sigma_yaw_rad) makes the robot report a localised pose instead of its odometry: the
    true pose plus independent Gaussian noise of those sigmas, with the matching ``pose_covariance``
    (a robot with a localiser).
    """

    def __init__(  # noqa: PLR0917 (the documented positional order of the brief)
        self,
        robot_id: str,
        world: World | str,
        route: Sequence[tuple[float, float]] | int = 0,
        sensors: str | Sequence[SensorSpec | dict[str, object]] = "ring24",
        map_id: str = "default",
        seed: int = 0,
        rate_hz: float = 10.0,
        speed_m_s: float = 0.4,
        epoch: int = 0,
        *,
        start_stamp_ns: int = 0,
        turn_rate_deg_s: float = 60.0,
        motion_error: MotionError | CovarianceMotionError | bool = True,
        sonar_model: SonarModel | None = None,
        laps: float | None = None,
        fire_every_m: float | None = None,
        start_index: int = 0,
        collision_radius_m: float = 0.0,
        error_on: Literal["true", "odom"] = "true",
        localiser_sigma: tuple[float, float] | None = None,
    ) -> None:
        self.world = get_world(world) if isinstance(world, str) else world
        waypoints: Route = (
            self.world.routes[route]
            if isinstance(route, int)
            else tuple((float(x), float(y)) for x, y in route)
        )
        k = start_index % len(waypoints)
        self.route: Route = waypoints[k:] + waypoints[:k]
        self.robot_id = robot_id
        self.map_id = map_id
        self.epoch = int(epoch)
        self.seed = int(seed)
        self.preset, self.sensors = _sensor_list(sensors)
        if not rate_hz > 0:
            msg = f"rate_hz must be positive, got {rate_hz}"
            raise ValueError(msg)
        if fire_every_m is not None and not fire_every_m > 0:
            msg = f"fire_every_m must be positive, got {fire_every_m}"
            raise ValueError(msg)
        self.rate_hz = float(rate_hz)
        self.fire_every_m = fire_every_m
        self._period_ns = round(1e9 / self.rate_hz)
        self._start_ns = int(start_stamp_ns)
        err: MotionError | CovarianceMotionError
        if motion_error is True:
            err = MotionError()
        elif motion_error is False:
            err = MotionError.none()
        else:
            err = motion_error
        # spawn(5) keeps the first three children of the former spawn(3), so old seeds give old runs.
        motion_ss, sonar_ss, loc_ss, aux_ss, sound_ss = np.random.SeedSequence(self.seed).spawn(5)
        self._sonar_rng = np.random.Generator(np.random.PCG64(sonar_ss))
        self._loc_rng = np.random.Generator(np.random.PCG64(loc_ss))
        self._aux_rng = np.random.Generator(np.random.PCG64(aux_ss))
        sound_z = float(np.random.Generator(np.random.PCG64(sound_ss)).standard_normal())
        self.localiser_sigma = localiser_sigma
        self.follower = RouteFollower(
            self.route,
            speed_m_s=speed_m_s,
            turn_rate_rad_s=math.radians(turn_rate_deg_s),
            error=err,
            rng=np.random.Generator(np.random.PCG64(motion_ss)),
            world=self.world,
            collision_radius_m=collision_radius_m,
            laps=laps,
            error_on=error_on,
        )
        ranger = (sonar_model or SonarModel()).ranger
        scale = 1.0 if ranger is None else 1.0 + ranger.sound_speed_sigma * sound_z
        self.ring = SonarRing(self.world.segments, self.sensors, sonar_model, self.world.vertices, scale)
        self._seq = 0
        self._t_ns = 0  # simulated time since the start
        self.last_scan_true_pose: np.ndarray | None = None
        # What produced each reading of the last firing ((k,) int8, clients.sim.sonar_kernels SOURCE_*).
        self.last_sources: np.ndarray | None = None

    # -- state -----------------------------------------------------------------------------------
    def config(self) -> RobotConfig:
        return RobotConfig(
            robot_id=self.robot_id, map_id=self.map_id, preset=self.preset,  # type: ignore[arg-type]
            sensors=self.sensors, footprint_radius_m=footprint_radius_m(self.sensors),
        )

    @property
    def seq(self) -> int:
        """The seq the next scan will carry."""
        return self._seq

    @property
    def stamp_ns(self) -> int:
        """Current simulated clock."""
        return self._start_ns + self._t_ns

    @property
    def true_pose(self) -> np.ndarray:
        return self.follower.true_pose

    @property
    def odom(self) -> np.ndarray:
        return self.follower.odom

    @property
    def stopped(self) -> bool:
        return self.follower.stopped

    @property
    def collided(self) -> bool:
        return self.follower.collided

    # -- simulation ------------------------------------------------------------------------------
    def _advance_time_to(self, t_ns: int) -> None:
        if t_ns > self._t_ns:
            self.follower.step((t_ns - self._t_ns) * 1e-9)
            self._t_ns = t_ns

    def _advance_toward_distance(self, max_dt_s: float) -> bool:
        """Drive toward the next firing distance for at most ``max_dt_s``; True once it is reached."""
        assert self.fire_every_m is not None
        need = self._seq * self.fire_every_m - self.follower.distance_m
        if need > 1e-9 and not self.follower.stopped:
            t0 = self.follower.time_s
            self.follower.advance(max_dt_s, need)
            self._t_ns += round((self.follower.time_s - t0) * 1e9)
            need = self._seq * self.fire_every_m - self.follower.distance_m
        return need <= 1e-9

    def _fire_raw(self) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        true = self.follower.true_pose
        echoes = self.ring.fire(true, self._sonar_rng, self._aux_rng)
        ranges = echoes.ranges_m
        self.last_sources = echoes.source
        self.last_scan_true_pose = true
        out = (self.stamp_ns, self.follower.odom, true, ranges)
        self._seq += 1
        return out

    def _fire(self) -> Scan:
        seq = self._seq
        stamp, odom, true, ranges = self._fire_raw()
        cov = None
        if self.localiser_sigma is not None:
            s_xy, s_yaw = self.localiser_sigma
            noise = self._loc_rng.normal(0.0, 1.0, 3) * np.array([s_xy, s_xy, s_yaw])
            odom = true + noise
            odom[2] = math.atan2(math.sin(odom[2]), math.cos(odom[2]))
            cov = [s_xy * s_xy, 0.0, 0.0, 0.0, s_xy * s_xy, 0.0, 0.0, 0.0, s_yaw * s_yaw]
        return Scan(
            robot_id=self.robot_id,
            epoch=self.epoch,
            seq=seq,
            stamp_ns=stamp,
            odom=Pose2D(x_m=float(odom[0]), y_m=float(odom[1]), yaw_rad=float(odom[2])),
            ranges_m=[None if math.isnan(r) else float(r) for r in ranges],
            pose_covariance=cov,
        )

    def _to_next_firing(self) -> None:
        if self.fire_every_m is None:
            self._advance_time_to(self._seq * self._period_ns)
        elif not self._advance_toward_distance(math.inf):
            where = f"{self.follower.distance_m:.3f} m"
            msg = f"robot {self.robot_id} stopped at {where} (collided={self.collided})"
            raise SimStoppedError(msg)

    def fire(self) -> Scan:
        """Fire now, where the robot stands, at the current clock (stop-and-go; module docstring)."""
        return self._fire()

    def drive(self, distance_m: float, wait_s: float = 0.0) -> None:
        """Stop-and-go: drive until ``distance_m`` more metres are commanded (turns on the way take their
        time) or the robot stops, then stand still for ``wait_s``. Fires nothing."""
        if not (distance_m >= 0.0 and wait_s >= 0.0):
            msg = f"distance_m and wait_s must be >= 0, got {distance_m}, {wait_s}"
            raise ValueError(msg)
        t0 = self.follower.time_s
        self.follower.advance(math.inf, float(distance_m))
        self._t_ns += round((self.follower.time_s - t0) * 1e9) + round(wait_s * 1e9)

    def next_scan(self) -> Scan:
        """Advance the simulation to the next firing and return its scan."""
        self._to_next_firing()
        return self._fire()

    def step(self, dt_s: float) -> list[Scan]:
        """Advance the clock by ``dt_s`` and return the scans fired meanwhile (possibly none)."""
        end_ns = self._t_ns + round(dt_s * 1e9)
        scans: list[Scan] = []
        if self.fire_every_m is None:
            while self._seq * self._period_ns <= end_ns:
                self._advance_time_to(self._seq * self._period_ns)
                scans.append(self._fire())
            self._advance_time_to(end_ns)
            return scans
        while True:
            if self._advance_toward_distance((end_ns - self._t_ns) * 1e-9):
                scans.append(self._fire())
                continue
            if self.follower.stopped or self._t_ns >= end_ns:
                break
        self._t_ns = max(self._t_ns, end_ns)  # a stopped robot's clock still runs
        return scans

    def scans(self, n: int) -> list[Scan]:
        return [self.next_scan() for _ in range(n)]


def generate_arrays(robot: SimRobot, n: int) -> ScanArrays:
    """Fire ``n`` scans quickly, without building wire messages (for benchmarks and tests)."""
    stamps = np.empty(n, dtype=np.int64)
    odom = np.empty((n, 3))
    true = np.empty((n, 3))
    ranges = np.empty((n, len(robot.sensors)))
    for i in range(n):
        robot._to_next_firing()
        stamps[i], odom[i], true[i], ranges[i] = robot._fire_raw()
    return ScanArrays(stamps, odom, true, ranges)


def generate_scans(robot: SimRobot, n: int) -> list[Scan]:
    """``n`` wire scans of ``robot`` (seq continues from where the robot is)."""
    return robot.scans(n)


def fleet(
    world: World | str,
    n_robots: int,
    *,
    seed: int = 0,
    sensors: str = "ring24",
    map_id: str = "default",
    error_on: Literal["true", "odom"] = "odom",
    **kw: object,
) -> list[SimRobot]:
    """``n_robots`` robots ``sim-00, sim-01, ...`` spread over the world's routes and start points.

    Robot i drives route ``i % len(routes)`` from a start point further round the loop for each
    robot sharing it, with seed ``1000 seed + i``. The error defaults to the odometry
    (``error_on="odom"``), so that long runs in the office do not end against a door frame; pass
    ``error_on="true"`` for [S1]'s setup.
    """
    w = get_world(world) if isinstance(world, str) else world
    robots = []
    for i in range(n_robots):
        route = i % len(w.routes)
        lap = i // len(w.routes)
        start = lap * max(1, len(w.routes[route]) // 3)
        robots.append(
            SimRobot(
                f"sim-{i:02d}", w, route, sensors, map_id, seed=seed * 1000 + i, start_index=start,
                error_on=error_on, **kw,  # type: ignore[arg-type]
            )
        )  # fmt: skip
    return robots


def main(argv: list[str] | None = None) -> int:
    """Benchmark: simulate a fleet in real-time units and print rays/s and the real-time factor."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--world", default="office")
    ap.add_argument("--robots", type=int, default=10)
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--sensors", default="ring24")
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated seconds")
    args = ap.parse_args(argv)
    robots = fleet(args.world, args.robots, sensors=args.sensors, rate_hz=args.rate_hz)
    for r in robots:  # compile (or load the cache) outside the timing
        r.ring.ranges(r.true_pose)
    n_scans = 0
    t0 = time.perf_counter()
    steps = round(args.seconds * args.rate_hz)
    for _ in range(steps):
        for r in robots:
            n_scans += len(r.step(1.0 / args.rate_hz))
    wall = time.perf_counter() - t0
    rays = n_scans * robots[0].ring.rays_per_firing
    print(
        f"world={args.world} robots={args.robots} sensors={args.sensors} rate={args.rate_hz} Hz "
        f"surfaces={len(robots[0].world.segments)}: {n_scans} scans ({rays} rays) in {wall:.3f} s wall "
        f"for {args.seconds:.0f} s simulated -> {rays / wall:,.0f} rays/s, {n_scans / wall:,.0f} scans/s "
        f"(wire Scan objects included), real-time factor {args.seconds / wall:.1f}x"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
