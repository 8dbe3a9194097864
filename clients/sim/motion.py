"""Route following with the motion error of [S1] Table 1 (ALGORITHMS.md 1.4 and 5.3).

The robot moves like AMROYS-II: it turns in place toward the next waypoint, then drives straight to
it. Each commanded segment draws its error once, at its start:

- straight move of D: true displacement ``(D + e_x, e_y, 0)`` in the robot frame at the segment
  start, ``e_x ~ N(0, (0.03 D / 1.96)^2)``, ``e_y ~ N(0, (0.02 D / 1.96)^2)``; intermediate true poses
  interpolate linearly (fraction f of the segment's time gives f of the true displacement);
- turn of Phi: true rotation ``Phi + e_t``, ``e_t ~ N(0, (0.02 Phi / 1.96)^2)``.

With ``error_on="true"`` (the default, [S1]'s simulation) the odometry is the commanded motion: the
robot believes it follows the route exactly, while the true pose drifts and is never corrected.
``error_on="odom"`` swaps the roles: the robot really follows the route (as if it steered with a
perfect localiser) and its odometry carries the same errors. The odometry-to-truth discrepancy has
the same statistics to first order, but the true path keeps the route's clearance, so long fleet
runs through 1 m doors do not end against a wall. The errors come from their own Generator, so a seed fixes
the true path whatever the sensors do (common random numbers). Standard normals are drawn for every
segment even when the error model is zero, so switching errors off changes nothing else.

Collision: every translation is checked against the world in steps of at most 2 cm. The true
pose must stay strictly inside the free space and, if ``collision_radius_m`` > 0, at least that far
from every surface. A step that would break this is not taken: the robot stops for good (true pose
and odometry freeze) and ``collided`` is set. The default radius is 0 (only the centre is checked),
because with Table 1 errors a 0.3 m body would touch a wall in a few percent of the 48.75 m runs of
ALGORITHMS.md 5.3 even on a route 0.73 m from every surface; ``min_clearance_m`` records how close
the true centre came, so a caller can hold the body to its own radius.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from clients.sim.world import World

_Z95 = 1.96
# Largest translation between two collision checks.
_CHECK_STEP_M = 0.02


def wrap(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    w = math.atan2(math.sin(a), math.cos(a))
    return math.pi if w == -math.pi else w


def compose(p: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Head-to-tail ``p (+) d`` of (x, y, theta) poses (ALGORITHMS.md 1.2), theta wrapped."""
    c, s = math.cos(p[2]), math.sin(p[2])
    return np.array([p[0] + d[0] * c - d[1] * s, p[1] + d[0] * s + d[1] * c, wrap(p[2] + d[2])])


@dataclass(frozen=True)
class MotionError:
    """95% half-widths as fractions of the commanded amount (Table 1 of [S1] by default)."""

    x_frac95: float = 0.03
    y_frac95: float = 0.02
    turn_frac95: float = 0.02

    @classmethod
    def none(cls) -> MotionError:
        return cls(0.0, 0.0, 0.0)

    @property
    def is_zero(self) -> bool:
        return self.x_frac95 == 0.0 and self.y_frac95 == 0.0 and self.turn_frac95 == 0.0


@dataclass
class _Action:
    kind: str  # "turn" or "move"
    steer0: np.ndarray  # start of the pose chain that follows the commands exactly
    drift0: np.ndarray  # start of the pose chain that carries the error
    amount: float  # commanded Phi (rad) or D (m)
    drift_delta: np.ndarray  # (dx, dy, dtheta) with error over the whole action, frame at its start
    duration_s: float
    elapsed_s: float = 0.0


class RouteFollower:
    """Drives a closed loop of waypoints; ``step(dt_s)`` advances the simulated time.

    Starts at ``route[0]`` facing ``route[1]`` (or ``start_yaw_rad``). Stops when the commanded
    distance reaches ``max_distance_m`` (``laps`` sets it to whole or fractional laps), or on a
    collision; otherwise loops for ever.
    """

    def __init__(
        self,
        route: Sequence[tuple[float, float]],
        *,
        speed_m_s: float = 0.4,
        turn_rate_rad_s: float = math.radians(60.0),
        error: MotionError | None = None,
        rng: np.random.Generator | None = None,
        world: World | None = None,
        collision_radius_m: float = 0.0,
        laps: float | None = None,
        max_distance_m: float | None = None,
        start_yaw_rad: float | None = None,
        error_on: Literal["true", "odom"] = "true",
    ) -> None:
        wp = np.asarray(route, dtype=np.float64)
        if wp.ndim != 2 or wp.shape[1] != 2 or wp.shape[0] < 2:
            msg = f"a route needs at least 2 waypoints (k, 2), got shape {wp.shape}"
            raise ValueError(msg)
        if not (speed_m_s > 0 and turn_rate_rad_s > 0):
            msg = "speed_m_s and turn_rate_rad_s must be positive"
            raise ValueError(msg)
        if error_on not in ("true", "odom"):
            msg = f"error_on must be 'true' or 'odom', got {error_on!r}"
            raise ValueError(msg)
        self.error_on = error_on
        self.waypoints = wp
        self.speed_m_s = float(speed_m_s)
        self.turn_rate_rad_s = float(turn_rate_rad_s)
        self.error = MotionError() if error is None else error
        self._rng = rng
        self._world = world
        self.collision_radius_m = float(collision_radius_m)
        self.lap_length_m = float(np.hypot(*(np.roll(wp, -1, axis=0) - wp).T).sum())
        if laps is not None:
            max_distance_m = laps * self.lap_length_m
        self.max_distance_m = max_distance_m
        yaw = math.atan2(wp[1, 1] - wp[0, 1], wp[1, 0] - wp[0, 0]) if start_yaw_rad is None else start_yaw_rad
        self._steer = np.array([wp[0, 0], wp[0, 1], wrap(yaw)])
        self._drift = self._steer.copy()
        self._target = 1
        self._action: _Action | None = None
        self.distance_m = 0.0  # commanded distance travelled
        self.time_s = 0.0
        self.segments_started = 0
        self.collided = False
        self.finished = False
        self.min_clearance_m = math.inf if world is None else float(world.clearance(wp[0, 0], wp[0, 1]))

    # -- state -----------------------------------------------------------------------------------
    @property
    def odom(self) -> np.ndarray:
        """Dead-reckoned pose ``(3,)`` [x_m, y_m, yaw_rad] that the robot reports."""
        return (self._steer if self.error_on == "true" else self._drift).copy()

    @property
    def true_pose(self) -> np.ndarray:
        """True pose ``(3,)`` [x_m, y_m, yaw_rad]."""
        return (self._drift if self.error_on == "true" else self._steer).copy()

    @property
    def stopped(self) -> bool:
        return self.collided or self.finished

    @property
    def translating(self) -> bool:
        return self._action is not None and self._action.kind == "move"

    # -- stepping --------------------------------------------------------------------------------
    def step(self, dt_s: float) -> None:
        """Advance by ``dt_s`` seconds of simulated time."""
        if dt_s < 0:
            msg = f"dt_s must be >= 0, got {dt_s}"
            raise ValueError(msg)
        self.advance(float(dt_s), math.inf)

    def advance_distance(self, ds_m: float) -> None:
        """Advance until ``ds_m`` more metres have been commanded (turns on the way take their time)."""
        self.advance(math.inf, float(ds_m))

    def advance(self, dt_s: float, ds_m: float) -> None:
        """Advance until ``dt_s`` seconds have passed or ``ds_m`` metres were commanded, or a stop."""
        while not self.stopped and dt_s > 1e-12 and ds_m > 1e-12:
            act = self._action or self._next_action()
            remaining = act.duration_s - act.elapsed_s
            take = min(dt_s, remaining)
            if act.kind == "move":
                take = min(take, ds_m / self.speed_m_s)
                if self.max_distance_m is not None:
                    take = min(take, (self.max_distance_m - self.distance_m) / self.speed_m_s)
            take = max(take, 0.0)
            took = self._progress(act, take)
            self.time_s += took
            dt_s -= took
            if act.kind == "move":
                ds_m -= took * self.speed_m_s
                self.distance_m += took * self.speed_m_s
            if self.collided:
                return
            if act.elapsed_s >= act.duration_s - 1e-12:
                self._finish(act)
            if self.max_distance_m is not None and self.distance_m >= self.max_distance_m - 1e-9:
                self.finished = True

    def _progress(self, act: _Action, take_s: float) -> float:
        """Move the action on by up to ``take_s``; the time taken, short of it (collided) at a wall."""
        if act.kind == "move" and self._world is not None and take_s > 0:
            n_sub = max(1, math.ceil(take_s * self.speed_m_s / _CHECK_STEP_M))
            for k in range(1, n_sub + 1):
                f = (act.elapsed_s + take_s * k / n_sub) / act.duration_s
                p = self._pose_at(act, f)[1 if self.error_on == "true" else 0]
                c = float(self._world.clearance(p[0], p[1]))
                if c <= 0.0 or c < self.collision_radius_m:
                    self.collided = True
                    take_s = take_s * (k - 1) / n_sub  # stop at the last pose that was clear
                    break
                self.min_clearance_m = min(self.min_clearance_m, c)
        act.elapsed_s += take_s
        self._steer, self._drift = self._pose_at(act, min(1.0, act.elapsed_s / act.duration_s))
        return take_s

    @staticmethod
    def _pose_at(act: _Action, f: float) -> tuple[np.ndarray, np.ndarray]:
        """(steer, drift) poses at fraction ``f`` of the action."""
        cmd = np.array([f * act.amount, 0.0, 0.0] if act.kind == "move" else [0.0, 0.0, f * act.amount])
        return compose(act.steer0, cmd), compose(act.drift0, f * act.drift_delta)

    def _finish(self, act: _Action) -> None:
        if act.kind == "move":
            # Snap the commanded pose onto the waypoint so round-off does not accumulate over laps.
            w = self.waypoints[self._target]
            self._steer = np.array([w[0], w[1], act.steer0[2]])
            self._target = (self._target + 1) % len(self.waypoints)
        self._action = None

    def _normals(self, k: int) -> np.ndarray:
        return np.zeros(k) if self._rng is None else self._rng.standard_normal(k)

    def _next_action(self) -> _Action:
        w = self.waypoints[self._target]
        dx, dy = w[0] - self._steer[0], w[1] - self._steer[1]
        d = math.hypot(dx, dy)
        # A repeated waypoint is a zero-length move, not a turn toward an undefined bearing.
        phi = wrap(math.atan2(dy, dx) - self._steer[2]) if d > 1e-9 else 0.0
        self.segments_started += 1
        if abs(phi) > 1e-9:
            (z,) = self._normals(1)
            e_t = z * self.error.turn_frac95 * abs(phi) / _Z95
            act = _Action(
                "turn", self._steer.copy(), self._drift.copy(), phi,
                np.array([0.0, 0.0, phi + e_t]), abs(phi) / self.turn_rate_rad_s,
            )  # fmt: skip
        else:
            zx, zy = self._normals(2)
            e_x = zx * self.error.x_frac95 * d / _Z95
            e_y = zy * self.error.y_frac95 * d / _Z95
            act = _Action(
                "move", self._steer.copy(), self._drift.copy(), d,
                np.array([d + e_x, e_y, 0.0]), max(d / self.speed_m_s, 1e-12),
            )  # fmt: skip
        self._action = act
        return act
