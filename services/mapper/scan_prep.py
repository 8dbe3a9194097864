"""The mapper's per-scan bookkeeping in one jitted call each (the Python hot path of MapperService).

At thousands of scans a second the mapper thread spent as long in small numpy operations per scan (sensor
poses, the rate limit of ALGORITHMS.md 2.6, the random-walk covariance step of 1.4) as in the sensor-model
kernel itself. These kernels do the same arithmetic as their numpy originals, element by element in the
same order: ``tests/unit/test_scan_prep.py`` checks them against ``update.sensor_world_poses``, the numpy
rate limit and ``PoseTracker``.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def prepare_scan(  # noqa: PLR0917 (the arrays of one scan and one sensor table)
    pose: np.ndarray,
    mounts: np.ndarray,
    last_pose: np.ndarray,
    ranges: np.ndarray,
    is_sonar: np.ndarray,
    min_move_m: float,
    min_turn_rad: float,
    no_echo_free: bool,
    commit: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(sensor world poses (m, 3), use (m,), ir (m,), echo (m,)) of one scan; with ``commit``, ``last_pose``
    is updated (without, the caller does it once it has decided which readings it uses).

    Sensor poses as ``update.sensor_world_poses``; a sensor is fresh if it never read, or moved at least
    ``min_move_m`` or turned at least ``min_turn_rad`` since its last used reading; ``use``: fresh sonars
    with an echo (or any, with ``no_echo_free``); ``ir``: fresh IR rangers. ``last_pose`` rows of the used
    sensors take their new poses (``commit``).
    """
    m = mounts.shape[0]
    poses = np.empty((m, 3))
    use = np.zeros(m, dtype=np.bool_)
    ir = np.zeros(m, dtype=np.bool_)
    echo = np.zeros(m, dtype=np.bool_)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    for j in range(m):
        poses[j, 0] = pose[0] + mounts[j, 0] * c - mounts[j, 1] * s
        poses[j, 1] = pose[1] + mounts[j, 0] * s + mounts[j, 1] * c
        yaw = pose[2] + mounts[j, 2]
        poses[j, 2] = math.atan2(math.sin(yaw), math.cos(yaw))
        echo[j] = not math.isnan(ranges[j])
        if math.isnan(last_pose[j, 0]):
            fresh = True
        else:
            moved = math.hypot(poses[j, 0] - last_pose[j, 0], poses[j, 1] - last_pose[j, 1])
            d = poses[j, 2] - last_pose[j, 2]
            turned = abs(math.atan2(math.sin(d), math.cos(d)))
            fresh = moved >= min_move_m or turned >= min_turn_rad
        if fresh:
            if is_sonar[j]:
                use[j] = echo[j] or no_echo_free
            else:
                ir[j] = True
        if commit and (use[j] or ir[j]):
            last_pose[j, 0] = poses[j, 0]
            last_pose[j, 1] = poses[j, 1]
            last_pose[j, 2] = poses[j, 2]
    return poses, use, ir, echo


@numba.njit(cache=True, nogil=True)
def random_walk_step(  # noqa: PLR0917
    x: np.ndarray, cov: np.ndarray, step: np.ndarray, c_move: np.ndarray, c_turn: np.ndarray, path_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """(x (+) step, J1 C J1^T + J2 C_u J2^T symmetrised) with C_u = path_m C_M' + |dtheta| C_T (1.4);
    C_M' is ``c_move`` turned by pi for a backward step."""
    back = step[0] < 0.0
    cu = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            flip = -1.0 if back and ((a < 2) != (b < 2)) else 1.0
            cu[a, b] = path_m * (flip * c_move[a, b]) + abs(step[2]) * c_turn[a, b]
    c, s = math.cos(x[2]), math.sin(x[2])
    ex, ey = step[0] * c - step[1] * s, step[0] * s + step[1] * c
    th = x[2] + step[2]
    x3 = np.array([x[0] + ex, x[1] + ey, math.atan2(math.sin(th), math.cos(th))])
    j1 = np.array([[1.0, 0.0, -ey], [0.0, 1.0, ex], [0.0, 0.0, 1.0]])
    j2 = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = _sandwich(j1, cov) + _sandwich(j2, cu)
    return x3, 0.5 * (out + out.T)


@numba.njit(cache=True, nogil=True)
def _sandwich(j: np.ndarray, c: np.ndarray) -> np.ndarray:
    """J C J^T of 3 x 3 matrices (loops: numba's matmul would need SciPy's BLAS)."""
    jc = np.zeros((3, 3))
    for a in range(3):
        for b in range(3):
            for k in range(3):
                jc[a, b] += j[a, k] * c[k, b]
    out = np.zeros((3, 3))
    for a in range(3):
        for b in range(3):
            for k in range(3):
                out[a, b] += jc[a, k] * j[b, k]
    return out
