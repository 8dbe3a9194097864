"""A plan as ROS nav_msgs/Path: what a ROS 2 navigation stack takes from a global planner."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

from schemas.api import NavPath, PlanResponse, RosHeader, RosPoint, RosPose, RosPoseStamped, RosQuaternion, RosTime

FRAME_ID = "map"


def headings(points: Sequence[tuple[float, float]]) -> list[float]:
    """The yaw of each point along the path: towards the next point; the last keeps the last segment's
    (a robot arrives facing the way it came); 0 for a one-point path. Repeated points take the heading
    of the segment before them, so no pose faces atan2(0, 0)."""
    yaws: list[float] = []
    last = 0.0
    for (x0, y0), (x1, y1) in itertools.pairwise(points):
        if (x1, y1) != (x0, y0):
            last = math.atan2(y1 - y0, x1 - x0)
        yaws.append(last)
    if points:
        yaws.append(last)
    return yaws


def nav_path(plan: PlanResponse, stamp_ns: int) -> NavPath:
    """The plan's path (the smoothed one when it was asked for) as nav_msgs/Path, every header stamped
    ``stamp_ns`` in frame map."""
    points = plan.smoothed_path_m if plan.smoothed_path_m is not None else plan.path_m
    header = RosHeader(stamp=RosTime(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000),
                       frame_id=FRAME_ID)
    poses = [
        RosPoseStamped(header=header, pose=RosPose(
            position=RosPoint(x=x, y=y, z=0.0),
            orientation=RosQuaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))))
        for (x, y), yaw in zip(points, headings(points), strict=True)
    ]
    return NavPath(header=header, poses=poses)
