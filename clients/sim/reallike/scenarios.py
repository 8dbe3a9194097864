"""The real-like scenarios: wire messages a real robot would send, with the truth to score them against.

Every scenario is one or more P3-DX robots with the physics of clients/sim/reallike/physics.py (sonar that
loses walls 40 deg off the beam axis, multipath, ranger noise, spurious echoes; [S1] Table 3 odometry, no
``pose_covariance``). Robots are ``p3dx-01``, ``p3dx-02``, ... with seed ``1000 seed + i``, epoch 1, seq
from 0, clocks from ``START_STAMP_NS`` (robot i boots 37 i ms after the first, so fleets interleave); each
scenario has its own ``map_id`` (its name). The odometry starts at the true start pose (as if the user set
the robot's pose when it started), so a map built from it is in world coordinates; ``odometry="table1"`` or
``"none"`` swaps the dead-reckoning error for [S1]'s simulation figures or none.

- ``sparse_room``: a P3-DX with its 8 front sonars in ``small_room(seed)`` (a new layout and route per
  seed), stop and go at 0.3 m/s: it fires once at its start and once at each stop, 1-3 s after stopping,
  7-13 firings in all, and ends where it started. Config ``motion_model``: ``segment``, ``table3_measured``
  (it moves point to point, as [S1]'s robot did).
- ``office_patrol``: a P3-DX (16 sonars) on route ``seed % 3`` of the ``office`` world at 10 Hz for
  ``n_scans`` (900: 90 s, the main corridor and a room) scans, each route cut into moves of at most 1 m
  (each draws its own Table 3 error, so the drift grows like a random walk matched at 1 m: 0.9-1.3 m and
  5-22 deg after 900 scans for seeds 0-2). Config ``motion_model``: ``random_walk``, ``table3_measured``
  (streaming odometry). ``n_robots`` robots share the world, on the three routes in turn.
- ``multipath``: a P3-DX (16 sonars) at 10 Hz round ``wedge_lobby`` (two long smooth walls converging at
  40 deg, two free-standing panels), one lap (558 scans) from a start that turns with the seed; perfect
  odometry by default (the scenario is about the sonar); ``multipath_echoes=False`` gives the same run
  without multipath.
- ``crosstalk``: ``office_patrol`` (400 scans) with spurious echoes at 15 % of the readings.

Shares of the readings by source (``ScenarioResult.shares``; ``python -m clients.sim.reallike`` prints them),
seeds 0-4 with the defaults, in %:

    scenario        none    direct   vertex   multipath   mirrored vertex   spurious
    sparse_room      2-5     66-80     9-22      3-7          0-1.6             0-3
    office_patrol   10-18    64-72    12-15    0.8-3.8       0.1-0.2             2
    multipath       16-17      58        8     15.5-16          0                2
    crosstalk        5-17    55-65    10-14    0.2-4.4        0-0.3             15

In ``multipath`` 19 % of the echoes come after a bounce, and 91 % of those (seed 0) put the echo, on the
beam's axis, behind a wall; in ``office_patrol`` 12 % do, the rest being long echoes down the corridor.
Multipath is rare in rectangular rooms: a ray mirrored by one wall meets the next, square to it, beyond
the specular limit too, unless it grazed the first at 65 deg or more (and then a direct ray of the same
beam is nearer); in the wedge it is common (rooms.py). The tests hold these shares to floors.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from clients.sim.motion import CovarianceMotionError, MotionError
from clients.sim.reallike.physics import as_logged, reallike_motion, reallike_sonar
from clients.sim.reallike.rooms import small_room, wedge_lobby
from clients.sim.robot import SimRobot
from clients.sim.sonar import SonarModel
from clients.sim.sonar_kernels import SOURCE_NAMES
from clients.sim.world import Route, World
from clients.sim.worlds import get_world
from schemas.presets import p3dx16
from schemas.wire import MotionModelSpec, RobotConfig, Scan, SensorSpec

START_STAMP_NS = 1_717_243_200 * 10**9  # 2024-06-01 12:00 UTC: a robot's wall clock
EPOCH = 1
_BOOT_STAGGER_NS = 37_000_000
CROSSTALK_SPURIOUS_RATE = 0.15

# Dead-reckoning error of the robots: "table3" (the real robot's, the default), "table1" (the simulation
# assumption of [S1]) or "none" (perfect odometry, to tell sensor errors from pose errors). The config's
# motion_model preset follows it (table1_sim for "none": the server needs some preset).
Odometry = Literal["table3", "table1", "none"]
_MOTION_PRESET = {"table3": "table3_measured", "table1": "table1_sim", "none": "table1_sim"}


def _motion_error(odometry: Odometry) -> MotionError | CovarianceMotionError:
    if odometry not in _MOTION_PRESET:
        msg = f"odometry must be one of {sorted(_MOTION_PRESET)}, got {odometry!r}"
        raise ValueError(msg)
    return {"table3": reallike_motion(), "table1": MotionError(), "none": MotionError.none()}[odometry]


@dataclass(frozen=True)
class ScenarioRun:
    name: str  # "sparse_room", "office_patrol", "multipath", ...
    world: World  # clients.sim.world.World (ground truth comes from it)
    configs: dict[str, RobotConfig]  # robot_id -> schemas.wire.RobotConfig (what the robot publishes)
    scans: list[tuple[str, Scan]]  # (robot_id, schemas.wire.Scan) in arrival order, robots interleaved
    true_poses: dict[str, np.ndarray]  # robot_id -> (n_scans_of_that_robot, 3) true pose at each of its scans


@dataclass(frozen=True)
class ScenarioResult:
    """A run and what produced each of its readings: ``sources[robot_id]`` ``(n_scans, n_sensors) int8``,
    clients.sim.sonar_kernels SOURCE_* (row i belongs to that robot's i-th scan)."""

    run: ScenarioRun
    sources: dict[str, np.ndarray] = field(default_factory=dict)

    def shares(self) -> dict[str, float]:
        """Share of all readings by source name (``SOURCE_NAMES``); they sum to 1."""
        allsrc = np.concatenate([s.ravel() for s in self.sources.values()])
        counts = np.bincount(allsrc.astype(np.int64), minlength=len(SOURCE_NAMES))
        return {name: float(c) / max(1, allsrc.size) for name, c in zip(SOURCE_NAMES, counts, strict=True)}


def _sensors(n: int) -> list[SensorSpec]:
    return [SensorSpec.model_validate(d) for d in p3dx16()[:n]]


def _config(robot: SimRobot, kind: str, odometry: Odometry) -> RobotConfig:
    """What the robot's owner would publish: the P3-DX preset when all 16 sonars are there, and the motion
    model that matches how the robot moves (``kind``) with the error figures of its odometry."""
    preset = "p3dx16" if len(robot.sensors) == 16 else None
    motion = MotionModelSpec(kind=kind, preset=_MOTION_PRESET[odometry])  # type: ignore[arg-type]
    return RobotConfig(robot_id=robot.robot_id, map_id=robot.map_id, preset=preset, sensors=robot.sensors,  # type: ignore[arg-type]
                       motion_model=motion)  # fmt: skip


def _robot(
    i: int, world: World, route: Route | int, *, n_sensors: int, name: str, seed: int, model: SonarModel,
    **kw: object,
) -> SimRobot:  # fmt: skip
    return SimRobot(
        f"p3dx-{i + 1:02d}", world, route, _sensors(n_sensors), name, seed=1000 * seed + i, epoch=EPOCH,
        start_stamp_ns=START_STAMP_NS + i * _BOOT_STAGGER_NS, sonar_model=model, error_on="odom",
        collision_radius_m=0.25, **kw,  # type: ignore[arg-type]
    )  # fmt: skip


class _Recorder:
    """Collects one robot's scans, true poses and sources as it fires."""

    def __init__(self, robot: SimRobot) -> None:
        self.robot = robot
        self.scans: list[Scan] = []
        self.true: list[np.ndarray] = []
        self.sources: list[np.ndarray] = []

    def fire(self, scan: Scan) -> None:
        assert self.robot.last_scan_true_pose is not None and self.robot.last_sources is not None
        self.scans.append(as_logged(scan))
        self.true.append(self.robot.last_scan_true_pose)
        self.sources.append(self.robot.last_sources.copy())


def _assemble(name: str, world: World, recs: list[_Recorder], motion_kind: str, odometry: Odometry) -> ScenarioResult:
    tagged = [(s.stamp_ns, i, s) for i, r in enumerate(recs) for s in r.scans]
    tagged.sort(key=lambda t: (t[0], t[1]))  # arrival order: by stamp, ties by robot
    run = ScenarioRun(
        name=name, world=world,
        configs={r.robot.robot_id: _config(r.robot, motion_kind, odometry) for r in recs},
        scans=[(s.robot_id, s) for _, _, s in tagged],
        true_poses={r.robot.robot_id: np.asarray(r.true, dtype=np.float64).reshape(-1, 3) for r in recs},
    )  # fmt: skip
    sources = {r.robot.robot_id: np.asarray(r.sources, dtype=np.int8).reshape(len(r.scans), -1) for r in recs}
    return ScenarioResult(run, sources)


def densify(route: Route, max_step_m: float) -> Route:
    """``route`` (a closed loop) with collinear stops so no move is longer than ``max_step_m``."""
    pts: list[tuple[float, float]] = []
    for (ax, ay), (bx, by) in zip(route, route[1:] + route[:1], strict=True):
        n = max(1, math.ceil(math.hypot(bx - ax, by - ay) / max_step_m - 1e-9))
        pts += [(ax + (bx - ax) * k / n, ay + (by - ay) * k / n) for k in range(n)]
    return tuple(pts)


def sparse_room(seed: int = 0, odometry: Odometry = "table3") -> ScenarioResult:
    """Stop and go in ``small_room(seed)`` with 8 front sonars (module docstring)."""
    world, route = small_room(seed)
    robot = _robot(0, world, route, n_sensors=8, name="sparse_room", seed=seed, model=reallike_sonar(),
                   motion_error=_motion_error(odometry), speed_m_s=0.3, turn_rate_deg_s=45.0, laps=1.0)  # fmt: skip
    rec = _Recorder(robot)
    waits = np.random.default_rng([seed, 0xD1]).uniform(1.0, 3.0, len(route))
    legs = np.hypot(*(np.roll(np.asarray(route), -1, axis=0) - np.asarray(route)).T)
    rec.fire(robot.fire())
    for leg_m, wait_s in zip(legs, waits, strict=True):
        robot.drive(float(leg_m), float(wait_s))
        rec.fire(robot.fire())
    return _assemble("sparse_room", world, [rec], "segment", odometry)


def _patrol(
    name: str, world: World, routes: list[Route], *, seed: int, n_scans: int, model: SonarModel, odometry: Odometry,
) -> ScenarioResult:  # fmt: skip
    recs = []
    for i, route in enumerate(routes):
        robot = _robot(i, world, route, n_sensors=16, name=name, seed=seed, model=model,
                       motion_error=_motion_error(odometry), rate_hz=10.0)  # fmt: skip
        recs.append(_Recorder(robot))
    for rec in recs:
        for _ in range(n_scans):
            rec.fire(rec.robot.next_scan())
    # Streaming odometry at 10 Hz: the random-walk model (docs/algorithms.md §1.4), as a user would pick it.
    return _assemble(name, world, recs, "random_walk", odometry)


def office_patrol(
    seed: int = 0, n_scans: int = 900, n_robots: int = 1, odometry: Odometry = "table3",
    spurious_rate: float | None = None,
) -> ScenarioResult:  # fmt: skip
    """P3-DX patrols of the office world at 10 Hz (module docstring)."""
    if n_scans < 1 or n_robots < 1:
        msg = f"n_scans and n_robots must be >= 1, got {n_scans}, {n_robots}"
        raise ValueError(msg)
    world = get_world("office")
    routes = []
    for i in range(n_robots):
        base = world.routes[(seed + i) % len(world.routes)]
        k = (i // len(world.routes)) * max(1, len(base) // 3)  # robots sharing a route start apart
        routes.append(densify(base[k:] + base[:k], 1.0))
    model = reallike_sonar() if spurious_rate is None else reallike_sonar(spurious_rate)
    name = "office_patrol" if spurious_rate is None else "crosstalk"
    return _patrol(name, world, routes, seed=seed, n_scans=n_scans, model=model, odometry=odometry)


def crosstalk(seed: int = 0, n_scans: int = 400, odometry: Odometry = "table3") -> ScenarioResult:
    """``office_patrol`` with spurious echoes at 15 % of the readings."""
    return office_patrol(seed, n_scans, odometry=odometry, spurious_rate=CROSSTALK_SPURIOUS_RATE)


def multipath(seed: int = 0, n_scans: int | None = None, odometry: Odometry = "none",
              multipath_echoes: bool = True) -> ScenarioResult:  # fmt: skip
    """Loops of ``wedge_lobby`` at 10 Hz (module docstring); ``n_scans`` defaults to one lap. Perfect
    odometry by default (the scenario is about the sonar); ``multipath_echoes=False`` is the same run (same
    seed, true path and noise) with multipath off, for comparison."""
    world = wedge_lobby()
    route = world.routes[0]
    xy = np.asarray(route)
    step = np.roll(xy, -1, axis=0) - xy
    heading = np.arctan2(step[:, 1], step[:, 0])
    turns = np.abs(np.angle(np.exp(1j * (np.roll(heading, -1) - heading))))
    lap_s = float(np.hypot(*step.T).sum()) / 0.4 + float(turns.sum()) / math.radians(60.0)  # SimRobot defaults
    n = round(lap_s * 10.0) if n_scans is None else n_scans
    model = reallike_sonar(multipath=multipath_echoes)
    start = seed % len(route)
    return _patrol("multipath", world, [route[start:] + route[:start]], seed=seed, n_scans=n, model=model,
                   odometry=odometry)  # fmt: skip


_BUILDERS: dict[str, Callable[[int], ScenarioResult]] = {
    "sparse_room": sparse_room,
    "office_patrol": office_patrol,
    "multipath": multipath,
    "crosstalk": crosstalk,
}
SCENARIOS: tuple[str, ...] = tuple(_BUILDERS)


def run_scenario(name: str, seed: int = 0, **params: object) -> ScenarioResult:
    """Scenario ``name`` of ``SCENARIOS`` with the sources of its readings; ``params`` go to its builder
    (``odometry`` for all, ``n_scans`` for the patrols, ``n_robots`` for ``office_patrol``)."""
    builder = _BUILDERS.get(name)
    if builder is None:
        msg = f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}"
        raise ValueError(msg)
    return builder(seed, **params)  # type: ignore[call-arg]


def scenario(name: str, seed: int = 0, **params: object) -> ScenarioRun:
    """The run of scenario ``name`` (``run_scenario`` without the sources)."""
    return run_scenario(name, seed, **params).run
