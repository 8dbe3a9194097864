"""Drive simulated robots against a sonarmap server over zenoh, in real time.

Each robot is a SimRobot (clients/sim) publishing through its own RobotClient, so the server sees
exactly what a real fleet would send: configs, scans with seq and epoch, resends of unacked scans.
"""

from __future__ import annotations

import contextlib
import logging
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from clients.robot import OutboxFullError, RobotClient
from clients.sim.robot import SimRobot
from clients.sim.worlds import get_world
from schemas.keys import KeySpace
from schemas.zenoh_conf import zenoh_config_json5

log = logging.getLogger("sonarmap.fleet")


def run_robot_prefix(kind: str = "sim") -> str:
    """A robot id prefix of its own for one simulator run: ``KIND-xxxxxx-`` (6 random hex digits).

    Two fleets publishing one robot id would write into each other's robots (their scans, acks and
    epochs mixed), so every run names its robots apart unless told otherwise (``--robot-prefix``).
    """
    return f"{kind}-{secrets.token_hex(3)}-"


@dataclass(frozen=True)
class FleetSettings:
    connect: tuple[str, ...]
    robots: int = 3
    world: str = "office"
    map_id: str = "default"
    rate_hz: float = 10.0
    speed_m_s: float = 0.4
    seed: int = 1
    duration_s: float | None = None
    preset: str = "p3dx16"
    key_prefix: str = "sonarmap"
    robot_prefix: str = "sim"
    # Simulated seconds per wall-clock second (scans keep their simulated stamps).
    speedup: float = 1.0
    # Robots report localised poses (truth + noise of these sigmas, with pose_covariance); None: they
    # report raw odometry with the Table 1 drift (dead reckoning).
    localiser_sigma: tuple[float, float] | None = (0.01, 0.0025)
    # A directory written by ``sonarmap secure-config``: each robot opens its own session with
    # ``robots/<id>/zenoh.json5`` (its password or certificate; the router's ACL lets it publish only its
    # own keys), instead of one plain session to ``connect`` for all.
    secure_dir: Path | None = None


def make_robots(settings: FleetSettings) -> list[SimRobot]:
    world = get_world(settings.world)
    routes = world.routes
    return [
        SimRobot(
            robot_id=f"{settings.robot_prefix}{k + 1}", world=world, route=routes[k % len(routes)],
            sensors=settings.preset, map_id=settings.map_id, seed=settings.seed * 1000 + k,
            rate_hz=settings.rate_hz, speed_m_s=settings.speed_m_s,
            # The robots follow their routes exactly and the Table 1 error goes into their odometry:
            # the same drift between odometry and truth, without robots driving into door frames.
            error_on="odom", start_index=k // len(routes), localiser_sigma=settings.localiser_sigma,
        )
        for k in range(settings.robots)
    ]


class Fleet:
    """Runs the robots on one thread: one zenoh client session shared by their RobotClients, or with
    ``secure_dir`` one session per robot under its own identity."""

    def __init__(self, settings: FleetSettings) -> None:
        self.settings = settings
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0
        self.clients: list[RobotClient] = []

    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="fleet", daemon=True)
        self._thread.start()

    def stop(self, flush_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=flush_s + 10.0)

    def _sessions(self, stack: contextlib.ExitStack, robots: list[SimRobot]) -> list[zenoh.Session]:
        s = self.settings
        if s.secure_dir is None:
            conf = zenoh.Config.from_json5(zenoh_config_json5("client", connect=list(s.connect)))
            return [stack.enter_context(zenoh.open(conf))] * len(robots)
        paths = [s.secure_dir / "robots" / r.robot_id / "zenoh.json5" for r in robots]
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            msg = f"no zenoh client config for {len(missing)} robot(s) in {s.secure_dir}: {', '.join(missing)}"
            raise FileNotFoundError(msg)
        return [stack.enter_context(zenoh.open(zenoh.Config.from_file(str(p)))) for p in paths]

    def run(self) -> None:
        s = self.settings
        keys = KeySpace(s.key_prefix)
        with contextlib.ExitStack() as stack:
            robots = make_robots(s)
            sessions = self._sessions(stack, robots)
            self.clients = [RobotClient(session, r.config(), keys=keys) for r, session in zip(robots, sessions,
                                                                                               strict=True)]
            for r in robots:
                log.info("simulated robot %s driving in world %s (map %s)", r.robot_id, s.world, s.map_id)
            period = 1.0 / (s.rate_hz * s.speedup)
            start = time.monotonic()
            tick = 0
            while not self._stop.is_set():
                if s.duration_s is not None and tick / s.rate_hz >= s.duration_s:
                    break
                for robot, client in zip(robots, self.clients, strict=True):
                    scan = robot.next_scan()
                    try:
                        client.send_scan(scan)
                        self.sent += 1
                    except OutboxFullError:
                        log.warning("robot %s: outbox full, scan dropped at the robot", robot.robot_id)
                tick += 1
                delay = start + tick * period - time.monotonic()
                if delay > 0:
                    self._stop.wait(delay)
            for client in self.clients:
                client.flush(timeout_s=30.0)
            for client in self.clients:
                client.close()
