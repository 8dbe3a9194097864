"""Route following with the motion error of [S1] Table 1 (docs/algorithms.md §1.4 and 5.3).

The robot moves like AMROYS-II: it turns in place toward the next waypoint, then drives straight to
it. Each commanded segment draws its error once, at its start:

- straight move of D: true displacement ``(D + e_x, e_y, 0)`` in the robot frame at the segment
  start, ``e_x ~ N(0, (0.03 D / 1.96)^2)``, ``e_y ~ N(0, (0.02 D / 1.96)^2)``; intermediate true poses
  interpolate linearly (fraction f of the segment's time gives f of the true displacement);
- turn of Phi: true rotation ``Phi + e_t``, ``e_t ~ N(0, (0.02 Phi / 1.96)^2)``.

``CovarianceMotionError`` replaces these by full 3 x 3 unit covariances (the correlated errors of the
real robot, [S1] Table 3: a heading error on straight moves, a position error on turns).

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
docs/algorithms.md §5.3 even on a route 0.73 m from every surface; ``min_clearance_m`` records how close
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
    """Head-to-tail ``p (+) d`` of (x, y, theta) poses (docs/algorithms.md §1.2), theta wrapped."""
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


def _unit_cov(sigmas: tuple[float, float, float], corr: tuple[float, float, float]) -> tuple[tuple[float, ...], ...]:
    """3 x 3 covariance from standard deviations (x, y, theta) and corr(x, y), corr(x, t), corr(y, t)."""
    r = np.array([[1.0, corr[0], corr[1]], [corr[0], 1.0, corr[2]], [corr[1], corr[2], 1.0]])
    c = r * np.outer(sigmas, sigmas)
    return tuple(tuple(float(v) for v in row) for row in c)


@dataclass(frozen=True)
class CovarianceMotionError:
    """Full 3 x 3 covariances of one unit motion (1 m straight, 1 rad turn) in the robot frame at its
    start, applied once per commanded segment with the amount squared (docs/algorithms.md §1.4, Eq. 10-12):
    a move of D draws ``(D + e_x, e_y, e_t) ~ N((D, 0, 0), D^2 C_move)``, a turn of Phi draws
    ``(e_x, e_y, Phi + e_t) ~ N((0, 0, Phi), Phi^2 C_turn)``. A clockwise turn is the mirror image of a
    counter-clockwise one (e_y and e_t change sign). Three standard normals per segment.

    ``table3()``: [S1]'s Table 3, measured on AMROYS-II (services/mapper/pose.py's ``table3_measured``
    preset; a test checks they agree). Split long straight runs into short moves where the robot really
    stops (the variance grows with the square of each move).
    """

    move_cov: tuple[tuple[float, ...], ...]
    turn_cov: tuple[tuple[float, ...], ...]

    def __post_init__(self) -> None:
        for name in ("move_cov", "turn_cov"):
            c = np.asarray(getattr(self, name), dtype=np.float64)
            ok = c.shape == (3, 3) and np.allclose(c, c.T) and np.linalg.eigvalsh(c).min() >= -1e-15
            if not ok:
                msg = f"CovarianceMotionError.{name} must be a symmetric positive semi-definite 3 x 3"
                raise ValueError(msg)

    @classmethod
    def table3(cls) -> CovarianceMotionError:
        return cls(
            move_cov=_unit_cov((0.0423, 0.0202, 0.0437), (0.2343, 0.1640, 0.0272)),
            turn_cov=_unit_cov((0.0186, 0.0173, 0.0220), (-0.1427, 0.1569, -0.1719)),
        )

    @staticmethod
    def _draw(cov: tuple[tuple[float, ...], ...], amount: float, z: np.ndarray) -> np.ndarray:
        # Cholesky of a semi-definite matrix may fail; the eigen-decomposition square root never does.
        w, v = np.linalg.eigh(np.asarray(cov, dtype=np.float64))
        e: np.ndarray = abs(amount) * (v * np.sqrt(np.clip(w, 0.0, None))) @ z
        return e

    def move_delta(self, d_m: float, z: np.ndarray) -> np.ndarray:
        """True displacement ``(3,)`` of a commanded move of ``d_m`` from three standard normals ``z``."""
        e = self._draw(self.move_cov, d_m, z)
        return np.array([d_m + e[0], e[1], e[2]])

    def turn_delta(self, phi_rad: float, z: np.ndarray) -> np.ndarray:
        """True displacement ``(3,)`` of a commanded turn of ``phi_rad`` from three standard normals ``z``."""
        e = self._draw(self.turn_cov, phi_rad, z)
        sign = 1.0 if phi_rad >= 0.0 else -1.0
        return np.array([e[0], sign * e[1], phi_rad + sign * e[2]])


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
        error: MotionError | CovarianceMotionError | None = None,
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
        err = self.error
        if abs(phi) > 1e-9:
            if isinstance(err, CovarianceMotionError):
                delta = err.turn_delta(phi, self._normals(3))
            else:
                (z,) = self._normals(1)
                delta = np.array([0.0, 0.0, phi + z * err.turn_frac95 * abs(phi) / _Z95])
            act = _Action("turn", self._steer.copy(), self._drift.copy(), phi, delta, abs(phi) / self.turn_rate_rad_s)
        else:
            if isinstance(err, CovarianceMotionError):
                delta = err.move_delta(d, self._normals(3))
            else:
                zx, zy = self._normals(2)
                delta = np.array([d + zx * err.x_frac95 * d / _Z95, zy * err.y_frac95 * d / _Z95, 0.0])
            act = _Action("move", self._steer.copy(), self._drift.copy(), d, delta, max(d / self.speed_m_s, 1e-12))
        self._action = act
        return act
