"""The sonar and odometry of the real-like scenarios: what a P3-DX log looks like, as figures.

Sonar (``reallike_sonar``), every option of clients/sim/sonar.py that the default model leaves off:

- specular limit ``REALLIKE_MAX_INCIDENCE_DEG`` = 25 deg for a ray. A Polaroid transducer on a smooth
  painted wall loses the echo once the wall is met at about 20-30 deg by the beam's edge ray; with the
  30 deg cone that is a beam axis 40 deg off the wall's normal. The default model's 75 deg hears walls
  almost to grazing, which real sonars do not;
- specular multipath, one bounce (surfaces and point targets heard through a mirror);
- concave corners (retro-reflectors) to the sensor's range, convex edges to 2 m (as the fusion scenarios);
- ``RangerNoise()``: 3 mm jitter, late detection of weak echoes up to 3 cm, a 0.5 % speed-of-sound error
  per robot, 1 mm quantisation (its docstring says why);
- spurious short echoes (crosstalk, ghosts) at 2 % of readings unless a scenario says otherwise;
- ``below_min="none"``: an echo inside the blanking interval is not reported.

Odometry: [S1] Table 3, measured on a real robot (``CovarianceMotionError.table3()``), about twice the
simulation's Table 1 and with a heading error of 0.044 rad per metre of straight travel. It is applied to
the odometry (``error_on="odom"``): the robot really drives its route, its dead reckoning drifts, so the
true path keeps its clearance and the scenario never ends against a wall. Scans carry the odometry only,
no ``pose_covariance``, quantised as the P3-DX reports it (integer millimetres, 4096ths of a turn).
"""

from __future__ import annotations

import math

from clients.sim.motion import CovarianceMotionError
from clients.sim.sonar import RangerNoise, SonarModel
from schemas.wire import Pose2D, Scan

REALLIKE_MAX_INCIDENCE_DEG = 25.0
REALLIKE_EDGE_RANGE_M = 2.0
REALLIKE_SPURIOUS_RATE = 0.02
# P3-DX server information packets: x and y in mm, heading in 4096ths of a revolution.
ODOM_QUANTUM_M = 0.001
ODOM_YAW_QUANTUM_RAD = 2.0 * math.pi / 4096.0


def reallike_sonar(spurious_rate: float = REALLIKE_SPURIOUS_RATE, **overrides: object) -> SonarModel:
    """The real-like sonar model (module docstring); ``overrides`` are further SonarModel fields."""
    fields: dict[str, object] = {
        "max_incidence_deg": REALLIKE_MAX_INCIDENCE_DEG,
        "corner_echo": True,
        "edge_range_m": REALLIKE_EDGE_RANGE_M,
        "multipath": True,
        "multipath_bounces": 1,
        "spurious_rate": spurious_rate,
        "ranger": RangerNoise(),
        "below_min": "none",
        **overrides,
    }
    return SonarModel(**fields)  # type: ignore[arg-type]


def reallike_motion() -> CovarianceMotionError:
    return CovarianceMotionError.table3()


def _quantise(v: float, q: float) -> float:
    return round(v / q) * q


def as_logged(scan: Scan) -> Scan:
    """``scan`` as a P3-DX reports it: odometry in whole millimetres and 4096ths of a turn, no covariance.

    ``round(k) / 1000`` gives the double nearest k mm, so the JSON reads ``1.234``, as a robot's would.
    """
    o = scan.odom
    yaw = _quantise(o.yaw_rad, ODOM_YAW_QUANTUM_RAD)
    if yaw > math.pi:
        yaw -= 2.0 * math.pi
    elif yaw <= -math.pi:  # the wire's odometry stays in (-pi, pi], as the simulator's
        yaw += 2.0 * math.pi
    odom = Pose2D(x_m=round(o.x_m * 1000.0) / 1000.0, y_m=round(o.y_m * 1000.0) / 1000.0, yaw_rad=yaw)
    ranges = [None if r is None else round(r * 1000.0) / 1000.0 for r in scan.ranges_m]
    return Scan(robot_id=scan.robot_id, epoch=scan.epoch, seq=scan.seq, stamp_ns=scan.stamp_ns, odom=odom,
                ranges_m=ranges, pose_covariance=None)  # fmt: skip
