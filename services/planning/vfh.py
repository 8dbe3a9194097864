"""HIMM histogram grid and VFH steering (docs/algorithms.md §6; Borenstein & Koren 1991). Library code, no I/O.

    grid = HistogramGrid(resolution_m=0.1, size_cells=(207, 147))
    grid.add_readings(sensor_poses, ranges_m, max_range_m)      # per sonar firing, at the robot's pose
    result = grid.steer(pose, target_xy, VfhParams())           # heading_rad (None if blocked), speed_factor

Choices where the papers leave one open (docs/algorithms.md §6):

- HIMM (6.1): I+ = 3, then the growth-rate operator with floor (C stays an integer), then I- = 1 along the
  Bresenham line from the sensor cell to the hit cell, hit cell excluded. A no-echo reading (NaN, or a range
  at or past max range) is ignored by default: with specular misses a wall met at grazing incidence gives no
  echo, and clearing its axis would erase that wall. ``HimmParams(no_echo_clears=True)`` clears the axis up
  to max range instead.
- VFH (6.2): a = 1, b = 1 / d_max, so m = c^2 (1 - d / d_max) is 0 at the window's corner; the smoothing
  divisor is 2 l - 1 (a single CV-15 cell at 1 m gives h' = 69.8, the "about 70" of 6.2).
- Steering: free-space rule (no sector reaches tau: head straight at the target), the wide-valley rule
  (k_n +/- s_max / 2 into the valley; target itself if it lies deeper than s_max / 2 inside), the narrow
  valley's centre. No valley at all (every sector >= tau): ``heading_rad`` is None, ``speed_factor`` 0 and
  ``reason`` says why; steering never raises on a blocked robot, it is a normal outcome.
- Speed: factor = 1 - min(h'_c, h_m) / h_m with h'_c the smoothed density in the direction of travel
  (the robot's yaw), h_m = 2 tau; 0 by the stop rule of 6.2 if a cell with C >= 3 lies in the box of
  length radius + 0.2 m ahead and half width radius. ``turn_limited_speed`` adds the (1 - |Omega| /
  Omega_max) + V_min term for a controller that knows its turn rate.
- ``from_occupancy`` builds a grid from a map region (log-odds): p = sigmoid(l), C = round(15 (2 p - 1))
  clipped to [0, 15] (prior and free cells 0, p = 0.7 gives 6, p = 0.9 gives 12), max-pooled k x k when the
  VFH cell is k map cells (0.1 m over the server's 0.05 m: k = 2), so a thin wall is not averaged away.
- Target clipping ([ENG], not in [O:BK91a]): ``steer`` leaves out cells farther than the target distance
  + ``clip_beyond_target_m`` (default 0.3 m; None keeps the whole window). With tau = 150 a wall up to 1.5 m
  away blocks the sectors facing it, so without this a goal less than about 1.6 m in front of a wall can
  never be reached; cells behind the target cannot be in the robot's way to it. ``polar_histogram`` never clips.
- Ties (two valleys, or a valley's two borders, equally close to the target sector) go to the heading nearer
  the robot's yaw, so a robot facing a wall between two ways round does not alternate between them.
- Near mask ([ENG], after VFH+): a cell with C >= 3 within the stop box's reach closes the sectors a robot of
  the given radius would sweep it with (``near_mask``); the valley search treats them as blocked. Without it
  the stop rule deadlocks: HIMM phantom cells (a 30 deg cone's echo drawn on its axis) sit in front of a
  stopped robot, below tau, so VFH keeps pointing the robot at them while the stop rule holds it. With it the
  chosen heading always leaves the stop box, so the robot turns away and drives on.
- No dilation of the histogram by the robot radius (VFH+ adds it); the threshold and the mask keep clearance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.planning import kernels_vfh as kv
from services.planning.errors import PlanningRequestError

CV_MAX = 15


@dataclass(frozen=True)
class HimmParams:
    """Histogram-grid update of docs/algorithms.md §6.1."""

    increment: int = 3
    decrement: int = 1
    growth: bool = True
    no_echo_clears: bool = False


@dataclass(frozen=True)
class VfhParams:
    """VFH of docs/algorithms.md §6.2; ``h_m`` None means 2 tau."""

    window_cells: int = 33
    n_sectors: int = 72
    smoothing_l: int = 5
    threshold: float = 150.0
    s_max_sectors: int = 18
    h_m: float | None = None
    robot_radius_m: float = 0.2
    stop_margin_m: float = 0.2
    stop_cv: int = 3
    clip_beyond_target_m: float | None = 0.3

    def __post_init__(self) -> None:
        if self.window_cells < 3 or self.window_cells % 2 == 0:
            msg = f"window_cells must be odd and >= 3, got {self.window_cells}"
            raise PlanningRequestError(msg)
        if self.n_sectors < 8 or not 1 <= self.smoothing_l <= self.n_sectors // 2:
            msg = f"need n_sectors >= 8 and 1 <= smoothing_l <= n_sectors / 2, got {self.n_sectors}, {self.smoothing_l}"
            raise PlanningRequestError(msg)
        if not (self.threshold > 0 and 1 <= self.s_max_sectors < self.n_sectors):
            msg = f"need threshold > 0 and 1 <= s_max_sectors < n_sectors, got {self.threshold}, {self.s_max_sectors}"
            raise PlanningRequestError(msg)
        if self.clip_beyond_target_m is not None and not self.clip_beyond_target_m >= 0:
            msg = f"clip_beyond_target_m must be >= 0 or None, got {self.clip_beyond_target_m}"
            raise PlanningRequestError(msg)
        if self.h_m is not None and not self.h_m > 0:
            msg = f"h_m must be positive, got {self.h_m}"
            raise PlanningRequestError(msg)

    @property
    def d_max_cells(self) -> float:
        return math.sqrt(2.0) * (self.window_cells - 1) / 2.0

    @property
    def density_max(self) -> float:
        return 2.0 * self.threshold if self.h_m is None else self.h_m

    @property
    def sector_rad(self) -> float:
        return 2.0 * math.pi / self.n_sectors


@dataclass(frozen=True)
class PolarHistogram:
    """Raw ``h`` and smoothed ``h'`` polar obstacle densities, ``(n_sectors,) float64`` each."""

    raw: NDArray[np.float64]
    smoothed: NDArray[np.float64]


@dataclass(frozen=True)
class Heading:
    """Outcome of the valley search on one smoothed histogram.

    ``mode``: "free" (no sector reaches tau), "target" (target deep inside a wide valley), "wide", "narrow"
    or "blocked" (no valley; ``heading_rad`` None). Valleys are inclusive ``(start, end)`` sector runs taken
    counter-clockwise, so ``start > end`` for the run that wraps past sector 0.
    """

    heading_rad: float | None
    mode: str
    valleys: list[tuple[int, int]]
    target_sector: int
    valley: tuple[int, int] | None = None
    reason: str | None = None


@dataclass(frozen=True)
class SteerResult:
    """``steer`` output: histograms, valley decision, speed factor in [0, 1], stop rule, h'_c (yaw direction)."""

    histogram: PolarHistogram
    heading: Heading
    speed_factor: float
    blocked_ahead: bool
    density_ahead: float
    masked: NDArray[np.bool_]

    @property
    def heading_rad(self) -> float | None:
        return self.heading.heading_rad

    @property
    def valleys(self) -> list[tuple[int, int]]:
        return self.heading.valleys

    @property
    def reason(self) -> str | None:
        return self.heading.reason


def wrap_angle(a_rad: float) -> float:
    """Angle in (-pi, pi]."""
    w = math.remainder(a_rad, 2.0 * math.pi)
    return math.pi if w == -math.pi else w


def sector_of(angle_rad: float, n_sectors: int = 72) -> int:
    """Sector k = floor(beta / alpha) of a direction, beta taken in [0, 2 pi)."""
    beta = angle_rad % (2.0 * math.pi)
    return int(beta / (2.0 * math.pi / n_sectors)) % n_sectors


def smooth_histogram(raw: ArrayLike, smoothing_l: int = 5) -> NDArray[np.float64]:
    """Circular triangular smoothing of docs/algorithms.md §6.2 (divisor 2 l - 1): ``(n,) float64``."""
    h = np.ascontiguousarray(raw, dtype=np.float64)
    if h.ndim != 1 or not 1 <= smoothing_l <= h.shape[0] // 2:
        msg = f"need a 1-D histogram and 1 <= smoothing_l <= n / 2, got shape {h.shape}, l = {smoothing_l}"
        raise PlanningRequestError(msg)
    result: NDArray[np.float64] = kv._smooth_circular(h, int(smoothing_l))
    return result


def find_valleys(smoothed: ArrayLike, threshold: float) -> list[tuple[int, int]]:
    """Maximal circular runs of sectors with h' < threshold, as inclusive ``(start, end)``, counter-clockwise.

    A histogram below the threshold everywhere is one valley ``(0, n - 1)``; none below gives ``[]``.
    """
    below = np.asarray(smoothed, dtype=np.float64) < threshold
    n = below.shape[0]
    if below.all():
        return [(0, n - 1)]
    if not below.any():
        return []
    first_blocked = int(np.argmin(below))
    out: list[tuple[int, int]] = []
    start: int | None = None
    # Start scanning just after a blocked sector so the wrapping run comes out whole.
    for step in range(1, n + 1):
        k = (first_blocked + step) % n
        if below[k] and start is None:
            start = k
        if not below[k] and start is not None:
            out.append((start, (k - 1) % n))
            start = None
    if start is not None:
        out.append((start, first_blocked - 1 if first_blocked > 0 else n - 1))
    return sorted(out)


def _circular(a: int, b: int, n: int) -> int:
    d = (a - b) % n
    return min(d, n - d)


def choose_heading(
    smoothed: ArrayLike,
    target_bearing_rad: float,
    params: VfhParams | None = None,
    yaw_rad: float | None = None,
    masked: ArrayLike | None = None,
) -> Heading:
    """The valley decision of docs/algorithms.md §6.2 on a smoothed histogram; bearings in the map frame.

    ``yaw_rad`` (the robot's heading) only breaks ties between options equally close to the target sector.
    ``masked`` ``(n,) bool`` sectors count as blocked whatever their density (``HistogramGrid.near_mask``).
    """
    p = params or VfhParams()
    h = np.asarray(smoothed, dtype=np.float64)
    n = p.n_sectors
    if h.shape != (n,):
        msg = f"smoothed histogram must be ({n},), got {h.shape}"
        raise PlanningRequestError(msg)
    if masked is not None:
        mask = np.asarray(masked, dtype=bool)
        if mask.shape != (n,):
            msg = f"masked must be ({n},), got {mask.shape}"
            raise PlanningRequestError(msg)
        h = np.where(mask, np.inf, h)
    kt = sector_of(target_bearing_rad, n)
    valleys = find_valleys(h, p.threshold)
    if not valleys:
        return Heading(None, "blocked", [], kt, reason=f"no valley: every sector has h' >= {p.threshold:g}")
    if len(valleys) == 1 and valleys[0] == (0, n - 1):
        return Heading(wrap_angle(target_bearing_rad), "free", valleys, kt, valleys[0])

    options = [c for v in valleys for c in _valley_headings(v, kt, target_bearing_rad, p)]
    best = min(c[0] for c in options)
    ties = [c for c in options if c[0] == best]
    _, theta, mode, valley = ties[0] if yaw_rad is None else min(ties, key=lambda c: abs(wrap_angle(c[1] - yaw_rad)))
    return Heading(theta, mode, valleys, kt, valley)


def _valley_headings(
    valley: tuple[int, int], kt: int, target_bearing_rad: float, p: VfhParams
) -> list[tuple[tuple[int, int], float, str, tuple[int, int]]]:
    """[((distance from k_t, -size), heading, mode, valley)]: one entry, or two if both borders are as near."""
    n = p.n_sectors
    s, e = valley
    size = (e - s) % n + 1
    from_start = (kt - s) % n
    wide = size > p.s_max_sectors
    if from_start < size:  # target inside the valley
        distance, from_end = 0, size - 1 - from_start
        half = p.s_max_sectors / 2.0
        if wide and from_start > half and from_end > half:
            return [((0, -size), wrap_angle(target_bearing_rad), "target", valley)]
        to_start, to_end = from_start, from_end
    else:
        to_start, to_end = _circular(kt, s, n), _circular(kt, e, n)
        distance = min(to_start, to_end)
    out = []
    for k_n, into, to_border in ((s, 1, to_start), (e, -1, to_end)):
        if to_border == min(to_start, to_end):
            d = into * (p.s_max_sectors if wide else size - 1)
            theta = wrap_angle((k_n + d / 2.0 + 0.5) * p.sector_rad)  # + 0.5: a sector's direction is its centre
            out.append(((distance, -size), theta, "wide" if wide else "narrow", valley))
    return out


def density_speed_factor(density_ahead: float, h_m: float) -> float:
    """V' / V_max = 1 - min(h'_c, h_m) / h_m (docs/algorithms.md §6.2)."""
    return 1.0 - min(max(density_ahead, 0.0), h_m) / h_m


def turn_limited_speed(
    speed_factor: float, omega_rad_s: float, omega_max_rad_s: float, v_min_frac: float = 0.0
) -> float:
    """V / V_max = min(1, f (1 - |Omega| / Omega_max) + V_min / V_max), with |Omega| capped at Omega_max."""
    if not omega_max_rad_s > 0:
        msg = f"omega_max_rad_s must be positive, got {omega_max_rad_s}"
        raise PlanningRequestError(msg)
    turn = 1.0 - min(abs(omega_rad_s), omega_max_rad_s) / omega_max_rad_s
    return min(1.0, speed_factor * turn + v_min_frac)


def _pose3(pose: ArrayLike) -> tuple[float, float, float]:
    v = np.asarray(pose, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.isfinite(v).all():
        msg = f"pose must be 3 finite numbers (x_m, y_m, yaw_rad), got {v!r}"
        raise PlanningRequestError(msg)
    return float(v[0]), float(v[1]), float(v[2])


class HistogramGrid:
    """A world-aligned HIMM certainty grid ``cv`` ``(ny, nx) uint8`` in [0, 15], row 0 at the lowest y.

    ``size_cells`` is n (n x n) or (nx, ny); ``origin_xy_m`` the lower-left corner of cell [0, 0]. A robot-centred
    grid follows its robot with ``recentre``; a map-sized grid does not need to.
    """

    def __init__(
        self,
        resolution_m: float = 0.1,
        size_cells: int | tuple[int, int] = 101,
        origin_xy_m: tuple[float, float] = (0.0, 0.0),
        himm: HimmParams | None = None,
    ) -> None:
        nx, ny = (size_cells, size_cells) if isinstance(size_cells, int) else size_cells
        if not (math.isfinite(resolution_m) and resolution_m > 0 and nx > 0 and ny > 0):
            msg = f"need resolution_m > 0 and positive sizes, got {resolution_m}, {size_cells}"
            raise PlanningRequestError(msg)
        if not all(math.isfinite(v) for v in origin_xy_m):
            msg = f"origin must be finite, got {origin_xy_m}"
            raise PlanningRequestError(msg)
        self.resolution_m = float(resolution_m)
        self.origin_x_m, self.origin_y_m = (float(v) for v in origin_xy_m)
        self.himm = himm or HimmParams()
        self.cv: NDArray[np.uint8] = np.zeros((int(ny), int(nx)), dtype=np.uint8)

    @classmethod
    def from_certainty(
        cls, cv: ArrayLike, resolution_m: float, origin_xy_m: tuple[float, float] = (0.0, 0.0)
    ) -> HistogramGrid:
        """A grid holding a copy of ``cv`` ``(ny, nx)`` (integers, clipped to [0, 15])."""
        a = np.asarray(cv)
        if a.ndim != 2 or a.size == 0 or not np.isfinite(a).all():
            msg = f"certainty values must be a finite non-empty 2-D array, got shape {a.shape}"
            raise PlanningRequestError(msg)
        grid = cls(resolution_m, (a.shape[1], a.shape[0]), origin_xy_m)
        grid.cv[:] = np.clip(np.rint(a), 0, CV_MAX).astype(np.uint8)
        return grid

    def add_readings(self, sensor_poses: ArrayLike, ranges_m: ArrayLike, max_range_m: ArrayLike) -> int:
        """Apply ``m`` readings in order: sensor world poses ``(m, 3)``, ranges ``(m,)`` (NaN = no echo), max
        ranges broadcast to ``(m,)``. Returns how many readings were applied (no-echoes count only if they clear).
        """
        poses = np.ascontiguousarray(sensor_poses, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[1] != 3:
            msg = f"sensor_poses must be (m, 3), got {poses.shape}"
            raise PlanningRequestError(msg)
        m = poses.shape[0]
        r = np.ascontiguousarray(ranges_m, dtype=np.float64).reshape(-1)
        if r.shape != (m,):
            msg = f"ranges_m must be ({m},), got {r.shape}"
            raise PlanningRequestError(msg)
        rmax = np.ascontiguousarray(np.broadcast_to(np.asarray(max_range_m, dtype=np.float64), (m,)))
        if not (np.isfinite(rmax).all() and (rmax > 0).all()):
            msg = "max_range_m must be finite and positive"
            raise PlanningRequestError(msg)
        h = self.himm
        return int(kv._himm_update(
            self.cv, self.origin_x_m, self.origin_y_m, self.resolution_m, poses, r, rmax,
            h.increment, h.decrement, CV_MAX, h.growth, h.no_echo_clears,
        ))  # fmt: skip

    def recentre(self, x_m: float, y_m: float) -> None:
        """Scroll the grid in whole cells so (x, y) falls in its centre cell; cells scrolled in start at 0."""
        ny, nx = self.cv.shape
        res = self.resolution_m
        sx = math.floor((x_m - self.origin_x_m) / res) - nx // 2
        sy = math.floor((y_m - self.origin_y_m) / res) - ny // 2
        if sx == 0 and sy == 0:
            return
        new = np.zeros_like(self.cv)
        if abs(sx) < nx and abs(sy) < ny:
            src = self.cv[max(0, sy) : ny + min(0, sy), max(0, sx) : nx + min(0, sx)]
            new[max(0, -sy) : max(0, -sy) + src.shape[0], max(0, -sx) : max(0, -sx) + src.shape[1]] = src
        self.cv = new
        self.origin_x_m += sx * res
        self.origin_y_m += sy * res

    def polar_histogram(
        self, pose: ArrayLike, params: VfhParams | None = None, max_distance_m: float = math.inf
    ) -> PolarHistogram:
        """Raw and smoothed polar histograms ``(n_sectors,) float64`` of the active window around ``pose``.

        Cells farther than ``max_distance_m`` from the robot are left out (default: none).
        """
        p = params or VfhParams()
        x, y, _ = _pose3(pose)
        if not max_distance_m >= 0:
            msg = f"max_distance_m must be >= 0, got {max_distance_m}"
            raise PlanningRequestError(msg)
        raw = kv._polar_histogram(
            self.cv, self.origin_x_m, self.origin_y_m, self.resolution_m, x, y, p.window_cells // 2,
            1.0, 1.0 / p.d_max_cells, p.n_sectors, max_distance_m / self.resolution_m,
        )  # fmt: skip
        return PolarHistogram(raw, kv._smooth_circular(raw, p.smoothing_l))

    def blocked_ahead(self, pose: ArrayLike, params: VfhParams | None = None) -> bool:
        """The stop rule: a cell with C >= stop_cv in the box of length radius + margin, half width radius."""
        p = params or VfhParams()
        x, y, yaw = _pose3(pose)
        return bool(kv._blocked_ahead(
            self.cv, self.origin_x_m, self.origin_y_m, self.resolution_m, x, y, yaw,
            p.robot_radius_m + p.stop_margin_m, p.robot_radius_m, p.stop_cv,
        ))  # fmt: skip

    def near_mask(self, pose: ArrayLike, params: VfhParams | None = None) -> NDArray[np.bool_]:
        """Sectors ``(n_sectors,) bool`` closed by a cell with C >= stop_cv near the robot (see kernels_vfh).

        The reach is the far corner of the stop box, so the stop rule firing implies the yaw's sector is masked.
        """
        p = params or VfhParams()
        x, y, _ = _pose3(pose)
        reach = math.hypot(p.robot_radius_m + p.stop_margin_m, p.robot_radius_m)
        result: NDArray[np.bool_] = kv._near_mask(
            self.cv, self.origin_x_m, self.origin_y_m, self.resolution_m, x, y, reach, p.robot_radius_m,
            p.stop_cv, p.n_sectors,
        )  # fmt: skip
        return result

    def steer(self, pose: ArrayLike, target_xy: ArrayLike, params: VfhParams | None = None) -> SteerResult:
        """VFH steering from ``pose`` (x_m, y_m, yaw_rad) toward ``target_xy`` (map frame).

        The histogram (also h'_c for the speed) is clipped at the target distance + ``clip_beyond_target_m``.
        """
        p = params or VfhParams()
        x, y, yaw = _pose3(pose)
        t = np.asarray(target_xy, dtype=np.float64).reshape(-1)
        if t.shape != (2,) or not np.isfinite(t).all():
            msg = f"target_xy must be 2 finite numbers, got {t!r}"
            raise PlanningRequestError(msg)
        dist_m = math.hypot(t[0] - x, t[1] - y)
        clip = p.clip_beyond_target_m
        hist = self.polar_histogram((x, y, yaw), p, math.inf if clip is None else dist_m + clip)
        masked = self.near_mask((x, y, yaw), p)
        heading = choose_heading(hist.smoothed, math.atan2(t[1] - y, t[0] - x), p, yaw, masked)
        ahead = float(hist.smoothed[sector_of(yaw, p.n_sectors)])
        blocked = self.blocked_ahead((x, y, yaw), p)
        factor = 0.0 if blocked or heading.heading_rad is None else density_speed_factor(ahead, p.density_max)
        return SteerResult(hist, heading, factor, blocked, ahead, masked)


def certainty_from_logodds(logodds: ArrayLike) -> NDArray[np.uint8]:
    """C = round(15 (2 sigmoid(l) - 1)) clipped to [0, 15]; NaN (unknown) gives 0. ``(h, w) uint8``."""
    lo = np.nan_to_num(np.asarray(logodds, dtype=np.float64), nan=0.0, posinf=50.0, neginf=-50.0)
    p = 1.0 / (1.0 + np.exp(-np.clip(lo, -50.0, 50.0)))
    out: NDArray[np.uint8] = np.clip(np.rint(CV_MAX * (2.0 * p - 1.0)), 0, CV_MAX).astype(np.uint8)
    return out


def from_occupancy(
    logodds: ArrayLike, origin_x_m: float, origin_y_m: float, resolution_m: float, vfh_resolution_m: float = 0.1
) -> HistogramGrid:
    """A HistogramGrid from a map region ``(h, w)`` of log-odds (row 0 at the lowest y), pooled to VFH cells.

    ``vfh_resolution_m`` must be a whole multiple k of ``resolution_m``; each VFH cell takes the maximum
    certainty of its k x k map cells (a partial block at the top or right edge pools what it has).
    """
    cv = certainty_from_logodds(logodds)
    if cv.ndim != 2 or cv.size == 0:
        msg = f"log-odds region must be a non-empty 2-D array, got shape {cv.shape}"
        raise PlanningRequestError(msg)
    ratio = vfh_resolution_m / resolution_m if resolution_m > 0 else math.nan
    k = round(ratio) if math.isfinite(ratio) else 0
    if k < 1 or abs(ratio - k) > 1e-6:
        msg = f"vfh_resolution_m {vfh_resolution_m} is not a whole multiple of the map resolution {resolution_m}"
        raise PlanningRequestError(msg)
    h, w = cv.shape
    hp, wp = -(-h // k) * k, -(-w // k) * k
    padded = np.zeros((hp, wp), dtype=np.uint8)
    padded[:h, :w] = cv
    pooled = padded.reshape(hp // k, k, wp // k, k).max(axis=(1, 3))
    return HistogramGrid.from_certainty(pooled, vfh_resolution_m, (origin_x_m, origin_y_m))
