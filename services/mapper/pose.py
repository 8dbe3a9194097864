"""Poses, compounding and the pose-uncertainty chain of docs/algorithms.md §1.2-1.6 (numpy; not hot).

A pose is (x_m, y_m, theta_rad); a covariance is 3x3 in that order. ``PoseTracker`` turns a stream of
absolute odometry poses (one per scan) into a pose and covariance with one of two motion-error models:

- ``segment``: the model of [S1] (Eq. 10-12), variance growing with amount^2, applied once per commanded
  segment. Segments are found in the odometry stream (a maximal run of pure translation, pure rotation or
  mixed motion); within a segment the covariance is built from the segment start, never from compounded
  sub-increments (1.4: N pieces of D/N would give D^2 C_M / N), and it joins the chain at the segment end.
- ``random_walk``: per increment C_u = |ds| Q_move + |dtheta| Q_turn with Q = C_M (1.4, streaming
  alternative); additive over sub-increments by construction.

A robot that reports its own pose covariance is followed with ``set_external``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from services.mapper.scan_prep import random_walk_update, random_walk_update_packed
from services.runtime.errors import BadRequestError

MotionKind = Literal["segment", "random_walk"]
MotionPreset = Literal["table1_sim", "table3_measured"]


def wrap(angle_rad: float) -> float:
    """Angle in (-pi, pi]."""
    return math.atan2(math.sin(angle_rad), math.cos(angle_rad))


def _pose(x: ArrayLike, name: str = "pose") -> np.ndarray:
    if isinstance(x, tuple) and len(x) == 3 and all(type(v) is float and math.isfinite(v) for v in x):
        return np.array(x)  # the mapper's per-scan odometry: three floats from a validated message
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        msg = f"{name} must be a finite (3,) [x_m, y_m, theta_rad], got shape {arr.shape}"
        raise BadRequestError(msg)
    return arr


def _cov(c: ArrayLike, name: str = "covariance") -> np.ndarray:
    arr = np.asarray(c, dtype=np.float64)
    if arr.shape != (3, 3) or not np.isfinite(arr).all():
        msg = f"{name} must be a finite (3, 3) matrix, got shape {arr.shape}"
        raise BadRequestError(msg)
    return arr


def compound(x1: ArrayLike, x2: ArrayLike) -> np.ndarray:
    """x3 = x1 (+) x2 (head-to-tail); broadcasts over leading axes of (..., 3) inputs."""
    a = np.asarray(x1, dtype=np.float64)
    b = np.asarray(x2, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    t = a[..., 2] + b[..., 2]
    return np.stack(
        [a[..., 0] + b[..., 0] * c - b[..., 1] * s, a[..., 1] + b[..., 0] * s + b[..., 1] * c,
         np.arctan2(np.sin(t), np.cos(t))],
        axis=-1,
    )  # fmt: skip


def _step_scalar(o_prev: np.ndarray, o: np.ndarray) -> np.ndarray:
    """((-)o_prev) (+) o with scalar math: the odometry increment, the per-scan hot path."""
    c, s = math.cos(o_prev[2]), math.sin(o_prev[2])
    dx, dy = o[0] - o_prev[0], o[1] - o_prev[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap(o[2] - o_prev[2])])


def _compound_scalar(x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x1 (+) x2, J1, J2) for single poses without validation (inputs are checked by the caller)."""
    c, s = math.cos(x1[2]), math.sin(x1[2])
    ex, ey = x2[0] * c - x2[1] * s, x2[0] * s + x2[1] * c
    x3 = np.array([x1[0] + ex, x1[1] + ey, wrap(x1[2] + x2[2])])
    j1 = np.array([[1.0, 0.0, -ey], [0.0, 1.0, ex], [0.0, 0.0, 1.0]])
    j2 = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return x3, j1, j2


def compound_jacobians(x1: ArrayLike, x2: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Exact J1 = d(x1 (+) x2)/dx1 and J2 = d(x1 (+) x2)/dx2, each (3, 3)."""
    a, b = _pose(x1, "x1"), _pose(x2, "x2")
    c, s = math.cos(a[2]), math.sin(a[2])
    # x3 - x1 and y3 - y1: the displacement x2 rotated into frame 1.
    ex, ey = b[0] * c - b[1] * s, b[0] * s + b[1] * c
    j1 = np.array([[1.0, 0.0, -ey], [0.0, 1.0, ex], [0.0, 0.0, 1.0]])
    j2 = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return j1, j2


def inverse(x: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """(-)x and its Jacobian d((-)x)/dx."""
    p = _pose(x, "x")
    c, s = math.cos(p[2]), math.sin(p[2])
    xi = np.array([-p[0] * c - p[1] * s, p[0] * s - p[1] * c, wrap(-p[2])])
    j = np.array([[-c, -s, xi[1]], [s, -c, -xi[0]], [0.0, 0.0, -1.0]])
    return xi, j


def propagate(c1: ArrayLike, j1: ArrayLike, c2: ArrayLike, j2: ArrayLike) -> np.ndarray:
    """J1 C1 J1^T + J2 C2 J2^T (independent inputs), symmetrised."""
    a, ja = np.asarray(c1, dtype=np.float64), np.asarray(j1, dtype=np.float64)
    b, jb = np.asarray(c2, dtype=np.float64), np.asarray(j2, dtype=np.float64)
    out = ja @ a @ ja.T + jb @ b @ jb.T
    return np.asarray(0.5 * (out + out.T))


def covariance_from_sigmas(sigmas: ArrayLike, corr_xy: float, corr_xt: float, corr_yt: float) -> np.ndarray:
    """3x3 covariance from standard deviations (x, y, theta) and the three correlations."""
    sd = np.asarray(sigmas, dtype=np.float64)
    r = np.array([[1.0, corr_xy, corr_xt], [corr_xy, 1.0, corr_yt], [corr_xt, corr_yt, 1.0]])
    return np.asarray(r * np.outer(sd, sd))


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


# Table 1 of [S1]: 95% half-widths of 3% / 2% per m of straight motion and 2% per rad of turn.
C_MOVE_SIM = _frozen(np.diag([(0.03 / 1.96) ** 2, (0.02 / 1.96) ** 2, 0.0]))
C_TURN_SIM = _frozen(np.diag([0.0, 0.0, (0.02 / 1.96) ** 2]))
# Table 3 of [S1], rebuilt from the printed sigmas and correlations (the printed covariances are rounded).
C_MOVE_REAL = _frozen(covariance_from_sigmas([0.0423, 0.0202, 0.0437], 0.2343, 0.1640, 0.0272))
C_TURN_REAL = _frozen(covariance_from_sigmas([0.0186, 0.0173, 0.0220], -0.1427, 0.1569, -0.1719))
# The direction of a segment not yet moving (shared: the tracker replaces its arrays, never writes them).
_NO_DIRECTION = np.zeros(2)
_NO_DIRECTION.flags.writeable = False

_PRESETS = {"table1_sim": (C_MOVE_SIM, C_TURN_SIM), "table3_measured": (C_MOVE_REAL, C_TURN_REAL)}


@dataclass(frozen=True)
class MotionModel:
    """Motion-error model: ``kind`` of propagation, ``preset`` unit covariances (1 m move, 1 rad turn).

    Segment detection: a step keeps heading within ``heading_tol_rad`` of the segment start (a pure
    translation) or position within ``position_tol_m`` of it (a pure rotation); anything else is mixed.
    """

    kind: MotionKind = "segment"
    preset: MotionPreset = "table1_sim"
    heading_tol_rad: float = 1e-4
    position_tol_m: float = 1e-4

    def __post_init__(self) -> None:
        if self.kind not in ("segment", "random_walk"):
            msg = f"MotionModel.kind must be 'segment' or 'random_walk', got {self.kind!r}"
            raise BadRequestError(msg)
        if self.preset not in _PRESETS:
            msg = f"MotionModel.preset must be one of {sorted(_PRESETS)}, got {self.preset!r}"
            raise BadRequestError(msg)
        if not (self.heading_tol_rad > 0.0 and self.position_tol_m > 0.0):
            msg = "MotionModel tolerances must be > 0"
            raise BadRequestError(msg)

    @property
    def c_move(self) -> np.ndarray:
        return _PRESETS[self.preset][0]

    @property
    def c_turn(self) -> np.ndarray:
        return _PRESETS[self.preset][1]


def _path_length(step: np.ndarray) -> float:
    """Arc length of a step, taken as a circular arc (a differential drive between two scans)."""
    half = 0.5 * abs(step[2])
    chord = math.hypot(step[0], step[1])
    return chord if half < 1e-9 else chord * half / math.sin(half)


def _in_travel_frame(c_m: np.ndarray, backward: bool) -> np.ndarray:
    """C_M is stated for forward travel (x = direction of motion); a backward move turns it by pi."""
    if not backward:
        return c_m
    f = np.diag([-1.0, -1.0, 1.0])
    return np.asarray(f @ c_m @ f)


class PoseTracker:
    """Pose and covariance from absolute odometry poses, one ``update`` per scan (1.3-1.4).

    The first odometry pose anchors the chain at ``initial_pose`` (default: that odometry pose) with
    ``initial_cov`` (default 0). Increments are u = ((-)o_prev) (+) o_t, so odometry frame offsets do not
    matter. Not thread safe.
    """

    def __init__(
        self, model: MotionModel, initial_pose: ArrayLike | None = None, initial_cov: ArrayLike | None = None
    ) -> None:
        self.model = model
        self._x = None if initial_pose is None else _pose(initial_pose, "initial_pose").copy()
        self._c = np.zeros((3, 3)) if initial_cov is None else _cov(initial_cov, "initial_cov").copy()
        self._o_prev: np.ndarray | None = None
        self._start_segment(None)

    @property
    def pose(self) -> np.ndarray:
        """(3,) current pose estimate (zeros before the first update without an initial pose)."""
        return np.zeros(3) if self._x is None else self._x.copy()

    @property
    def covariance(self) -> np.ndarray:
        return self._c.copy()

    def _start_segment(self, odom: np.ndarray | None) -> None:
        self._o0 = odom
        self._x0 = None if self._x is None else self._x.copy()
        self._c0 = self._c.copy()
        self._kind: str | None = None
        self._dir = np.zeros(2)
        self._dist = 0.0
        self._turn = 0.0

    def set_external(self, pose: ArrayLike, cov: ArrayLike, odom_pose: ArrayLike | None = None) -> None:
        """Take a pose and covariance reported by the robot as given; odometry continues from there.

        ``odom_pose`` is the odometry pose at the moment of the report (default: the last one seen).
        """
        self._x = _pose(pose).copy()
        c = _cov(cov)
        self._c = 0.5 * (c + c.T)
        if odom_pose is not None:
            self._o_prev = _pose(odom_pose, "odom_pose").copy()
        self._start_segment(self._o_prev)

    def set_reported(self, odom: tuple[float, float, float], cov9: Sequence[float]) -> np.ndarray:
        """``set_external(odom, cov9 as 3 x 3, odom)`` for a scan the wire schema has validated (three finite
        floats, nine finite ones forming a symmetric PSD matrix, schemas/wire.py), without its checks and
        copies: every scan of a localised robot comes here. The tracker's arrays are never written in
        place, so pose, odometry and segment start can share one. Returns the covariance the tracker holds
        (the caller must not write to it)."""
        c0, c1, c2, c3, c4, c5, c6, c7, c8 = cov9
        # 0.5 (C + C^T) entry by entry: the floats of set_external's numpy expression (a + a = 2a exactly).
        u01, u02, u12 = 0.5 * (c1 + c3), 0.5 * (c2 + c6), 0.5 * (c5 + c7)
        c = np.array(((0.5 * (c0 + c0), u01, u02), (u01, 0.5 * (c4 + c4), u12), (u02, u12, 0.5 * (c8 + c8))))
        x = np.array(odom)
        self._x = self._o_prev = self._o0 = self._x0 = x
        self._c = self._c0 = c
        self._kind = None
        self._dir = _NO_DIRECTION
        self._dist = 0.0
        self._turn = 0.0
        return c

    def update(self, odom_pose: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Consume the next absolute odometry pose; return copies of (pose (3,), covariance (3, 3))."""
        o = _pose(odom_pose, "odom_pose")
        if self._o_prev is None:
            self._o_prev = o.copy()
            if self._x is None:
                self._x = o.copy()
            self._start_segment(self._o_prev)
            return self.pose, self.covariance
        if self.model.kind == "random_walk":
            # Increment, arc length and propagation in one jitted call (the mapper's per-scan hot path).
            m = self.model
            assert self._x is not None
            self._x, self._c = random_walk_update(self._x, self._c, self._o_prev, o, m.c_move, m.c_turn)
        else:
            self._segment(_step_scalar(self._o_prev, o), o)
        self._o_prev = o.copy()
        return self.pose, self.covariance

    def advance(self, odom: tuple[float, float, float]) -> np.ndarray:
        """``update(odom)`` for a scan's validated odometry (three finite floats, schemas/wire.py) that returns
        the covariance the tracker holds instead of copies of both (the caller must not write to it): every
        scan of an odometry-only robot comes here. A random-walk step is one jitted call returning one
        array, of which pose and covariance are views."""
        if self._o_prev is None or self.model.kind != "random_walk":
            self.update(odom)
            return self._c
        m = self.model
        assert self._x is not None
        o = np.array(odom)
        xc = random_walk_update_packed(self._x, self._c, self._o_prev, o, m.c_move, m.c_turn)
        self._x, self._c = xc[0], xc[1:]
        self._o_prev = o
        return self._c

    def _step_kind(self, step: np.ndarray) -> str | None:
        m = self.model
        moved = math.hypot(step[0], step[1]) > m.position_tol_m
        turned = abs(step[2]) > m.heading_tol_rad
        if moved and turned:
            return "arc"
        return "move" if moved else ("turn" if turned else None)

    def _continues(self, kind: str | None, step: np.ndarray, rel: np.ndarray) -> bool:
        """Whether a step extends the open segment (a stationary step extends any segment)."""
        m = self.model
        if self._kind is None or kind is None:
            return True
        if self._kind == "move":
            # Straight on in the same direction, heading still that of the segment start.
            return (kind == "move" and abs(rel[2]) <= m.heading_tol_rad
                    and float(np.dot(step[:2], self._dir)) > 0.0)  # fmt: skip
        if self._kind == "turn":
            return kind == "turn" and math.hypot(rel[0], rel[1]) <= m.position_tol_m and step[2] * self._turn > 0
        return kind == "arc"

    def _segment(self, step: np.ndarray, o: np.ndarray) -> None:
        assert self._o0 is not None and self._o_prev is not None
        kind = self._step_kind(step)
        rel = _step_scalar(self._o0, o)
        if not self._continues(kind, step, rel):
            # Close the segment at the previous scan: its (x, C) already is the chain end.
            self._start_segment(self._o_prev)
            rel = step
        if self._kind is None and kind is not None:
            self._kind = kind
            self._dir = step[:2] / max(math.hypot(step[0], step[1]), 1e-300)
        self._dist += _path_length(step)
        self._turn += step[2]
        m = self.model
        c_u = np.zeros((3, 3))
        if self._kind in ("move", "arc"):
            c_u = c_u + self._dist**2 * _in_travel_frame(m.c_move, rel[0] < 0.0)
        if self._kind in ("turn", "arc"):
            c_u = c_u + self._turn**2 * m.c_turn
        assert self._x0 is not None
        self._x, j1, j2 = _compound_scalar(self._x0, rel)
        out = j1 @ self._c0 @ j1.T + j2 @ c_u @ j2.T
        self._c = 0.5 * (out + out.T)


def sensor_covariance(robot_pose: ArrayLike, c_robot: ArrayLike, mount: ArrayLike) -> np.ndarray:
    """C_s = J1 C_r J1^T of x_s = x_r (+) m (1.5; the mount is exact): includes the heading lever arm."""
    j1, _ = compound_jacobians(robot_pose, mount)
    return propagate(_cov(c_robot, "c_robot"), j1, np.zeros((3, 3)), np.zeros((3, 3)))
