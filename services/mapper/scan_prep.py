"""The mapper's per-scan bookkeeping in one jitted call each (the Python hot path of MapperService).

At thousands of scans a second the mapper thread spent as long in small numpy operations per scan (sensor
poses, the rate limit of docs/algorithms.md §2.6, the random-walk covariance step of 1.4) as in the sensor-model
kernel itself. These kernels do the same arithmetic as their numpy originals, element by element in the
same order: ``tests/unit/test_scan_prep.py`` checks them against ``update.sensor_world_poses``, the numpy
rate limit and ``PoseTracker``.
"""

from __future__ import annotations

import math

import numba
import numpy as np

# The mapper thread calls these once a scan, for microseconds: they keep the GIL (a release would make it
# wait for a busy ingest thread to hand the GIL back; services/mapper/kernels_common.py).
_scan_kernel = numba.njit(cache=True, nogil=False)


@_scan_kernel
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


@_scan_kernel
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


@_scan_kernel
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


@_scan_kernel
def relative_covariance(
    pose: np.ndarray, cov: np.ndarray, ref_pose: np.ndarray, ref_cov: np.ndarray
) -> tuple[np.ndarray, bool]:
    """(C - J C_a J^T symmetrised, whether it is positive semi-definite) with J the Jacobian of
    x = x_a (+) u in x_a: the pose error accumulated since the reference pose (MapperService._relative_cov).

    Positive semi-definite by the principal minors (all seven >= 0, a small relative tolerance for the
    rounding of a singular matrix); when not, the caller projects it (an eigendecomposition numba would
    need SciPy's LAPACK for).
    """
    j = np.eye(3)
    j[0, 2], j[1, 2] = -(pose[1] - ref_pose[1]), pose[0] - ref_pose[0]
    jc = _sandwich(j, ref_cov)
    rel = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            rel[a, b] = cov[a, b] - jc[a, b]
    for a in range(3):
        for b in range(a + 1, 3):
            m = 0.5 * (rel[a, b] + rel[b, a])
            rel[a, b] = m
            rel[b, a] = m
    scale = 0.0
    for a in range(3):
        for b in range(3):
            scale = max(scale, abs(cov[a, b]), abs(jc[a, b]))
    tol = 1e-12 * scale
    ok = rel[0, 0] >= 0.0 and rel[1, 1] >= 0.0 and rel[2, 2] >= 0.0
    for a, b in ((0, 1), (0, 2), (1, 2)):
        ok = ok and rel[a, a] * rel[b, b] - rel[a, b] * rel[a, b] >= -tol * tol
    det = (rel[0, 0] * (rel[1, 1] * rel[2, 2] - rel[1, 2] * rel[1, 2])
           - rel[0, 1] * (rel[0, 1] * rel[2, 2] - rel[1, 2] * rel[0, 2])
           + rel[0, 2] * (rel[0, 1] * rel[1, 2] - rel[1, 1] * rel[0, 2]))  # fmt: skip
    ok = ok and det >= -tol * tol * tol
    return rel, ok


@_scan_kernel
def major_axis_90(cov: np.ndarray, k2_90: float) -> float:
    """The 90% semi-major axis (m) of the position block of a 3 x 3 covariance (pose.ellipse90's first
    value, for a finite symmetric block)."""
    a, b, d = cov[0, 0], 0.5 * (cov[0, 1] + cov[1, 0]), cov[1, 1]
    mid, rad = 0.5 * (a + d), math.hypot(0.5 * (a - d), b)
    return math.sqrt(k2_90 * max(mid + rad, 0.0))


@_scan_kernel
def sensor_covariances_jit(robot_pose: np.ndarray, cov: np.ndarray, sensor_poses: np.ndarray) -> np.ndarray:
    """(m, 3, 3) J1 C J1^T per sensor pose x_s = x_r (+) mount, J1 = [[1, 0, -(y_s - y_r)], [0, 1, x_s - x_r],
    [0, 0, 1]] (the lever arm of the heading error; pose.sensor_covariance for one, docs/algorithms.md §1.5)."""
    m = sensor_poses.shape[0]
    out = np.empty((m, 3, 3))
    j = np.eye(3)
    for k in range(m):
        j[0, 2] = -(sensor_poses[k, 1] - robot_pose[1])
        j[1, 2] = sensor_poses[k, 0] - robot_pose[0]
        out[k] = _sandwich(j, cov)
    return out


@_scan_kernel
def uncertain_scan(  # noqa: PLR0917 (the arrays of one scan and one sensor table)
    pose: np.ndarray,
    cov: np.ndarray,
    mounts: np.ndarray,
    last_pose: np.ndarray,
    ranges: np.ndarray,
    is_sonar: np.ndarray,
    beam: np.ndarray,
    rmin: np.ndarray,
    rmax: np.ndarray,
    min_move_m: float,
    min_turn_rad: float,
    no_echo_free: bool,
    max_ellipse_m: float,
    max_heading_var: float,
    k2_90: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, float, np.ndarray, np.ndarray, np.ndarray,
           np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One scan of an uncertainty-aware map in one call: ``prepare_scan``, the too-uncertain test of the
    pose error ``cov`` (3, 3), the used readings compacted as the kernel takes them, with their sensor
    covariances, and ``last_pose`` moved on for the readings used (not for those dropped as too uncertain).

    Returns (poses (m, 3), use (m,), ir (m,), echo (m,), the number of fresh sonar readings before the
    test, the 90% semi-major axis of ``cov`` (m; NaN when there was none, so the test did not run), then
    the used readings: poses (n, 3), ranges (0 for no echo), echo, beam, rmin, rmax (n,) and covariances
    (n, 3, 3)). ``use`` is all False when the pose
    is too uncertain (major axis > ``max_ellipse_m`` or heading variance > ``max_heading_var``).
    """
    poses, use, ir, echo = prepare_scan(pose, mounts, last_pose, ranges, is_sonar, min_move_m, min_turn_rad,
                                        no_echo_free, False)
    m = mounts.shape[0]
    n = 0
    for j in range(m):
        if use[j]:
            n += 1
    n_fresh = n
    major = np.nan
    if n:
        major = major_axis_90(cov, k2_90)
        if not (major <= max_ellipse_m and cov[2, 2] <= max_heading_var):
            use[:] = False
            n = 0
    sel = np.empty((n, 3))
    r_out, e_out = np.empty(n), np.empty(n, dtype=np.bool_)
    b_out, lo_out, hi_out = np.empty(n), np.empty(n), np.empty(n)
    k = 0
    for j in range(m):
        if use[j]:
            sel[k] = poses[j]
            r_out[k] = ranges[j] if echo[j] else 0.0
            e_out[k] = echo[j]
            b_out[k], lo_out[k], hi_out[k] = beam[j], rmin[j], rmax[j]
            k += 1
        if use[j] or ir[j]:
            last_pose[j, 0], last_pose[j, 1], last_pose[j, 2] = poses[j, 0], poses[j, 1], poses[j, 2]
    covs = sensor_covariances_jit(pose, cov, sel)
    return poses, use, ir, echo, n_fresh, major, sel, r_out, e_out, b_out, lo_out, hi_out, covs


# Rows of one reading in the blocks of uncertain_scan_packed: a used sonar reading (pose 3, range, echo, beam,
# rmin, rmax, covariance 9), a line return (pose 3, range, beam), an IR reading (pose 3, range, echo, rmax).
PART_ROW, LINE_ROW, IR_ROW = 17, 5, 6


@_scan_kernel
def uncertain_scan_packed(  # noqa: PLR0917 (the arrays of one scan and one sensor table)
    pose: np.ndarray,
    cov: np.ndarray,
    mounts: np.ndarray,
    last_pose: np.ndarray,
    ranges: np.ndarray,
    is_sonar: np.ndarray,
    beam: np.ndarray,
    rmin: np.ndarray,
    rmax: np.ndarray,
    min_move_m: float,
    min_turn_rad: float,
    no_echo_free: bool,
    max_ellipse_m: float,
    max_heading_var: float,
    k2_90: float,
) -> tuple[int, int, int, int, float, np.ndarray]:
    """``uncertain_scan`` with everything the mapper thread takes from a scan in one float64 array:
    (fresh sonar readings, used ones n, IR readings q, line returns k, the 90% semi-major axis, pack).

    Numba boxes every array a call returns, at about a microsecond each (a Python-level unpickle of the
    array type among it), which made the thirteen-value return of ``uncertain_scan`` cost more than its
    arithmetic. ``unpack_part``, ``unpack_lines`` and ``unpack_ir`` cut the pack into views: the used
    readings as ``uncertain_scan`` returns them (echo as 0.0 / 1.0), the line returns as ``echo_rows`` of
    the sonar echoes, and the IR readings as the mapper hands them to the IR model (no echo as range 0).
    """
    poses, _, ir, echo, n_fresh, major, sel, r_out, e_out, b_out, lo_out, hi_out, covs = uncertain_scan(
        pose, cov, mounts, last_pose, ranges, is_sonar, beam, rmin, rmax, min_move_m, min_turn_rad, no_echo_free,
        max_ellipse_m, max_heading_var, k2_90)  # fmt: skip
    m = mounts.shape[0]
    n = sel.shape[0]
    k = q = 0
    for j in range(m):
        if is_sonar[j] and echo[j]:
            k += 1
        if ir[j]:
            q += 1
    pack = np.empty(PART_ROW * n + LINE_ROW * k + IR_ROW * q)
    for i in range(n):
        pack[3 * i], pack[3 * i + 1], pack[3 * i + 2] = sel[i, 0], sel[i, 1], sel[i, 2]
        pack[3 * n + i], pack[4 * n + i], pack[5 * n + i] = r_out[i], 1.0 if e_out[i] else 0.0, b_out[i]
        pack[6 * n + i], pack[7 * n + i] = lo_out[i], hi_out[i]
        for a in range(3):
            for b in range(3):
                pack[8 * n + 9 * i + 3 * a + b] = covs[i, a, b]
    base = PART_ROW * n
    li = qi = 0
    # The line returns as echo_rows selects them, written straight into the pack (no arrays of their own).
    for j in range(m):
        if is_sonar[j] and echo[j]:
            for a in range(3):
                pack[base + 3 * li + a] = poses[j, a]
            pack[base + 3 * k + li], pack[base + 4 * k + li] = ranges[j], beam[j]
            li += 1
    base += LINE_ROW * k
    for j in range(m):
        if ir[j]:
            for a in range(3):
                pack[base + 3 * qi + a] = poses[j, a]
            # Ranges are finite or NaN (no echo: the wire schema's null); no echo reads as 0.
            x = 0.0 if math.isnan(ranges[j]) else ranges[j]
            pack[base + 3 * q + qi], pack[base + 4 * q + qi] = x, 1.0 if echo[j] else 0.0
            pack[base + 5 * q + qi] = rmax[j]
            qi += 1
    return n_fresh, n, q, k, major, pack


def unpack_part(pack: np.ndarray, n: int) -> tuple[np.ndarray, ...]:
    """The used readings of ``uncertain_scan_packed``'s pack, as views: poses (n, 3), ranges, echo as 0.0 / 1.0,
    beam, rmin, rmax (n,), covariances (n, 3, 3). Each view is C-contiguous, so the kernels see the array types
    they were compiled for."""
    return (pack[: 3 * n].reshape(n, 3), pack[3 * n : 4 * n], pack[4 * n : 5 * n], pack[5 * n : 6 * n],
            pack[6 * n : 7 * n], pack[7 * n : 8 * n], pack[8 * n : PART_ROW * n].reshape(n, 3, 3))  # fmt: skip


def unpack_lines(pack: np.ndarray, n: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The line returns of the pack (after n used readings), as views: poses (k, 3), ranges, beam (k,)."""
    o = PART_ROW * n
    return pack[o : o + 3 * k].reshape(k, 3), pack[o + 3 * k : o + 4 * k], pack[o + 4 * k : o + LINE_ROW * k]


def unpack_ir(pack: np.ndarray, n: int, k: int, q: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The IR readings of the pack (after n used readings and k line returns): poses (q, 3), ranges (no echo:
    0), echo (bool), rmax (q,)."""
    o = PART_ROW * n + LINE_ROW * k
    return (pack[o : o + 3 * q].reshape(q, 3), pack[o + 3 * q : o + 4 * q], pack[o + 4 * q : o + 5 * q] != 0.0,
            pack[o + 5 * q : o + IR_ROW * q])  # fmt: skip


@_scan_kernel
def random_walk_update(  # noqa: PLR0917 (the tracker's arrays)
    x: np.ndarray, cov: np.ndarray, o_prev: np.ndarray, o: np.ndarray, c_move: np.ndarray, c_turn: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``PoseTracker.update`` of a random-walk model in one call: the odometry increment u = ((-)o_prev) (+) o
    (pose._step_scalar), its arc length (pose._path_length), then ``random_walk_step``."""
    c, s = math.cos(o_prev[2]), math.sin(o_prev[2])
    dx, dy = o[0] - o_prev[0], o[1] - o_prev[1]
    dth = o[2] - o_prev[2]
    step = np.array([c * dx + s * dy, -s * dx + c * dy, math.atan2(math.sin(dth), math.cos(dth))])
    half = 0.5 * abs(step[2])
    chord = math.hypot(step[0], step[1])
    path = chord if half < 1e-9 else chord * half / math.sin(half)
    return random_walk_step(x, cov, step, c_move, c_turn, path)


@_scan_kernel
def random_walk_update_packed(  # noqa: PLR0917 (the tracker's arrays)
    x: np.ndarray, cov: np.ndarray, o_prev: np.ndarray, o: np.ndarray, c_move: np.ndarray, c_turn: np.ndarray
) -> np.ndarray:
    """``random_walk_update`` as one (4, 3) array: the new pose in row 0, its covariance in rows 1-3 (one
    returned array costs a microsecond less to box than two; ``PoseTracker.advance``)."""
    x3, c3 = random_walk_update(x, cov, o_prev, o, c_move, c_turn)
    out = np.empty((4, 3))
    out[0] = x3
    out[1:] = c3
    return out


def sonar_neighbours(yaw_rad: np.ndarray, is_sonar: np.ndarray, within_rad: float) -> np.ndarray:
    """(m, m) bool: sonars j whose axis lies within ``within_rad`` of sonar k's (k itself excluded), from
    the mounts' yaws in the robot frame: the pairs ``mark_long_echoes`` compares."""
    d = np.abs((yaw_rad[:, None] - yaw_rad[None, :] + math.pi) % (2.0 * math.pi) - math.pi)
    nb = (d <= within_rad) & is_sonar[:, None] & is_sonar[None, :]
    np.fill_diagonal(nb, False)
    return np.ascontiguousarray(nb)


@_scan_kernel
def mark_long_echoes(ranges: np.ndarray, neighbours: np.ndarray, step_m: float) -> int:
    """Set to NaN (no echo) every sonar echo longer by more than ``step_m`` than the echo of one of its
    ``neighbours`` in the same scan; return how many. All are decided on the ranges as they came.

    docs/sensor_model.md §3 ("Long echoes and the ring"): a beam that meets a smooth wall beyond the
    specular angle returns late, from a farther surface after a bounce, or not at all, while the
    neighbouring beam that meets the same wall nearer its normal hears it: the long echo's free cone and
    its arc would both be wrong.
    """
    m = ranges.shape[0]
    drop = np.zeros(m, dtype=np.bool_)
    n = 0
    for k in range(m):
        rk = ranges[k]
        if not math.isfinite(rk):
            continue
        for j in range(m):
            if neighbours[k, j] and ranges[j] < rk - step_m:  # NaN compares False
                drop[k] = True
                n += 1
                break
    for k in range(m):
        if drop[k]:
            ranges[k] = np.nan
    return n


@_scan_kernel
def echo_rows(
    poses: np.ndarray, ranges: np.ndarray, beam: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(poses[mask], ranges[mask], beam[mask]) of one scan, (m, 3) and (m,) arrays with an (m,) bool mask,
    without numpy's indexing of a 2-D array by a mask, which lets the GIL go however small the array."""
    k = 0
    for j in range(mask.shape[0]):
        if mask[j]:
            k += 1
    p, r, b = np.empty((k, 3)), np.empty(k), np.empty(k)
    k = 0
    for j in range(mask.shape[0]):
        if mask[j]:
            p[k, 0], p[k, 1], p[k, 2] = poses[j, 0], poses[j, 1], poses[j, 2]
            r[k], b[k] = ranges[j], beam[j]
            k += 1
    return p, r, b
