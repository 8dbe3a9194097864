"""Planar geometry of ROS poses and transforms: yaw from quaternions, composition, interpolation.

A bag carries 3D transforms; the server maps in 2D, so each transform is projected onto the floor
(x, y and the rotation about z), which holds for level sensors and a robot on a flat floor.
"""

from __future__ import annotations

import math
from typing import NamedTuple


class Pose2(NamedTuple):
    x_m: float
    y_m: float
    yaw_rad: float


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Rotation about z of a unit quaternion (ZYX Euler yaw), in [-pi, pi]."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_from_yaw(yaw_rad: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by yaw about z."""
    return 0.0, 0.0, math.sin(yaw_rad / 2.0), math.cos(yaw_rad / 2.0)


def wrap_rad(angle_rad: float) -> float:
    """Angle into [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def compose(a: Pose2, b: Pose2) -> Pose2:
    """Pose b given in frame a, expressed in a's parent frame."""
    c, s = math.cos(a.yaw_rad), math.sin(a.yaw_rad)
    return Pose2(a.x_m + c * b.x_m - s * b.y_m, a.y_m + s * b.x_m + c * b.y_m, wrap_rad(a.yaw_rad + b.yaw_rad))


def interpolate(a: Pose2, b: Pose2, fraction: float) -> Pose2:
    """Linear in position, along the shorter arc in yaw (fraction 0 gives a, 1 gives b)."""
    return Pose2(a.x_m + fraction * (b.x_m - a.x_m), a.y_m + fraction * (b.y_m - a.y_m),
                 wrap_rad(a.yaw_rad + fraction * wrap_rad(b.yaw_rad - a.yaw_rad)))
