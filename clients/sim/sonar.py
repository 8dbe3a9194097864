"""Sonar simulator: cone of rays against the world's surfaces (ALGORITHMS.md 5.3).

A beam of full aperture ``beta`` is ``round(beta / ray_spacing) + 1`` rays spread evenly over
``[-beta/2, +beta/2]`` about the acoustic axis (31 rays for 30 deg at 1 deg). Each ray returns the
exact distance to the first surface it meets, or nothing when:

- it meets no surface, or
- specular miss: the first surface is met at an angle of incidence (to the surface normal) above
  ``max_incidence_deg``. The sound is reflected away, so that ray hears no echo at all; it does not
  see through to a surface behind.

Corners and edges (Kuc & Siegel 1987; Leonard & Durrant-Whyte 1992, "Directed sonar sensing": planes,
corners and edges are the three kinds of sonar target). Off by default; ``SonarModel.corner_echo`` and
``edge_range_m`` turn them on:

- a concave corner of the walls (``World.vertices`` kind CORNER) is a retro-reflector: it echoes
  straight back from any direction inside the beam, up to the sensor's range;
- a convex edge (kind EDGE: a door jamb, a leaf's free end) diffracts a weak echo back from any
  direction, heard only up to ``edge_range_m``.

A vertex counts if it lies inside the beam's aperture and in line of sight (no surface nearer along the
line to it). So a beam wider than a doorway hears the nearer jamb rather than the room beyond, which is
why sonar maps narrow doorways.

The beam's range is the minimum over its rays and its audible vertices. Then:

- no echo (NaN) if no ray returned;
- range noise ``N(0, (0.01 r + 0.005)^2)`` is added (one draw per sensor per firing, drawn for every
  sensor whether it echoed or not, so the noise stream does not depend on the geometry);
- no echo if the noisy range exceeds the sensor's maximum range (so no reading sits at exactly
  ``max_range``, which many mappers read as "nothing seen");
- below the minimum range the default ``below_min="clamp"`` reports ``min_range`` (there is
  something at most that close); ``below_min="none"`` reports no echo instead (the Polaroid blanking
  interval swallows it).

The ray casting is a numba kernel over rays x segments; ``tests/unit/test_sim.py`` has its slow twin.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np

from schemas.wire import SensorSpec

_T_MIN = 1e-9  # a ray starting on a surface does not hit that surface at t = 0


@numba.njit(cache=True, nogil=True)
def _nearest(ox: float, oy: float, dx: float, dy: float, seg: np.ndarray) -> tuple[float, float]:
    """(distance along the unit ray to the first surface, |cos| of its angle of incidence); (inf, 1) if none."""
    best = np.inf
    best_cos = 1.0
    for k in range(seg.shape[0]):
        ax = seg[k, 0]
        ay = seg[k, 1]
        ex = seg[k, 2] - ax
        ey = seg[k, 3] - ay
        denom = dx * ey - dy * ex
        if denom == 0.0:
            continue
        wx = ax - ox
        wy = ay - oy
        t = (wx * ey - wy * ex) / denom
        if t <= _T_MIN or t >= best:
            continue
        s = (wx * dy - wy * dx) / denom
        if s < 0.0 or s > 1.0:
            continue
        best = t
        # |cos(incidence)| = |d x e| / |e| for a unit ray direction d.
        best_cos = abs(denom) / math.sqrt(ex * ex + ey * ey)
    return best, best_cos


@numba.njit(cache=True, nogil=True)
def _ray_hit(ox: float, oy: float, dx: float, dy: float, seg: np.ndarray, cos_min: float) -> float:  # noqa: PLR0917
    """Distance along the unit ray to the first surface, inf if none or a specular miss."""
    best, best_cos = _nearest(ox, oy, dx, dy, seg)
    if best_cos < cos_min:
        return np.inf
    return best


@numba.njit(cache=True, nogil=True)
def _vertex_echo(  # noqa: PLR0917
    ox: float, oy: float, axis: float, half_width: float, verts: np.ndarray, seg: np.ndarray,
    edge_range: float, corner_range: float,
) -> float:  # fmt: skip
    """Distance to the nearest audible vertex (module docstring) of a beam at (ox, oy) along ``axis``."""
    best = np.inf
    for k in range(verts.shape[0]):
        limit = edge_range if verts[k, 2] == 1.0 else corner_range  # kind 1: EDGE (clients/sim/world.py)
        vx = verts[k, 0] - ox
        vy = verts[k, 1] - oy
        d = math.sqrt(vx * vx + vy * vy)
        if d > limit or d >= best or d <= _T_MIN:
            continue
        off = math.atan2(vy, vx) - axis
        off = abs(math.atan2(math.sin(off), math.cos(off)))
        if off > half_width:
            continue
        # In line of sight: nothing before the vertex itself (its own surfaces meet the line at d).
        if _nearest(ox, oy, vx / d, vy / d, seg)[0] < d * (1.0 - 1e-7) - 1e-9:
            continue
        best = d
    return best


@numba.njit(cache=True, nogil=True)
def _cast_rays(origins: np.ndarray, angles: np.ndarray, seg: np.ndarray, cos_min: float) -> np.ndarray:
    """``(n, 2)`` origins and ``(n,)`` angles against ``(m, 4)`` segments: ``(n,)`` distances, inf = none."""
    n = angles.shape[0]
    out = np.empty(n, dtype=np.float64)
    for i in range(n):
        out[i] = _ray_hit(
            origins[i, 0], origins[i, 1], math.cos(angles[i]), math.sin(angles[i]), seg, cos_min
        )
    return out


@numba.njit(cache=True, nogil=True)
def _beam_ranges(  # noqa: PLR0917
    poses: np.ndarray, half_width: np.ndarray, n_rays: np.ndarray, seg: np.ndarray, cos_min: float,
    verts: np.ndarray, edge_range: float, corner_range: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """Minimum ray distance per beam: ``(n, 3)`` sensor poses, ``(n,)`` half widths and ray counts; with
    the audible vertices of ``verts`` ``(k, 3)`` (edges to ``edge_range``, corners to ``corner_range[i]``,
    0 rows or negative ranges for none)."""
    n = poses.shape[0]
    out = np.empty(n, dtype=np.float64)
    for i in range(n):
        best = np.inf
        k = n_rays[i]
        for j in range(k):
            off = 0.0 if k == 1 else -half_width[i] + 2.0 * half_width[i] * j / (k - 1)
            a = poses[i, 2] + off
            r = _ray_hit(poses[i, 0], poses[i, 1], math.cos(a), math.sin(a), seg, cos_min)
            best = min(best, r)
        if verts.shape[0] > 0:
            best = min(best, _vertex_echo(poses[i, 0], poses[i, 1], poses[i, 2], half_width[i], verts, seg,
                                          edge_range, corner_range[i]))  # fmt: skip
        out[i] = best
    return out


def _as_segments(segments: np.ndarray) -> np.ndarray:
    seg = np.ascontiguousarray(segments, dtype=np.float64)
    if seg.ndim != 2 or seg.shape[1] != 4:
        msg = f"segments must be (m, 4), got {seg.shape}"
        raise ValueError(msg)
    return seg


def _cos_min(max_incidence_deg: float | None) -> float:
    # -1 accepts every hit; the kernel skips exactly parallel rays anyway.
    return -1.0 if max_incidence_deg is None else math.cos(math.radians(max_incidence_deg))


def cast_rays(
    origins: np.ndarray, angles_rad: np.ndarray, segments: np.ndarray, max_incidence_deg: float | None = None
) -> np.ndarray:
    """Exact distance along each ray to the first surface: ``(n,) float64``, ``inf`` for no return.

    ``origins`` ``(n, 2)``, ``angles_rad`` ``(n,)``, ``segments`` ``(m, 4)`` [x1, y1, x2, y2].
    """
    o = np.ascontiguousarray(origins, dtype=np.float64).reshape(-1, 2)
    a = np.ascontiguousarray(angles_rad, dtype=np.float64).reshape(-1)
    if o.shape[0] != a.shape[0]:
        msg = f"{o.shape[0]} origins but {a.shape[0]} angles"
        raise ValueError(msg)
    return _cast_rays(o, a, _as_segments(segments), _cos_min(max_incidence_deg))


@dataclass(frozen=True)
class SonarModel:
    """How beams become ranges; the defaults are those of the module docstring.

    The paper reproduction (ALGORITHMS.md 5.3) turns specular misses off: ``max_incidence_deg=None``.
    """

    ray_spacing_deg: float = 1.0
    # 75 deg: rays that graze a wall hear nothing (measured with 60 deg, the served room map scored
    # below a blank map because passing walls were cleared by long readings; see the issue note).
    max_incidence_deg: float | None = 75.0
    noise: bool = True
    noise_frac: float = 0.01
    noise_floor_m: float = 0.005
    below_min: Literal["clamp", "none"] = "clamp"
    # Point targets (module docstring): concave corners echo to the sensor's range, convex edges to
    # edge_range_m. Off by default; the fusion scenarios turn them on (clients/sim/fusion_world.py).
    corner_echo: bool = False
    edge_range_m: float | None = None

    def __post_init__(self) -> None:
        if self.edge_range_m is not None and not (math.isfinite(self.edge_range_m) and self.edge_range_m > 0.0):
            msg = f"edge_range_m must be a finite range > 0 or None, got {self.edge_range_m!r}"
            raise ValueError(msg)

    @property
    def hears_vertices(self) -> bool:
        return self.corner_echo or self.edge_range_m is not None

    def n_rays(self, beam_width_deg: float) -> int:
        return max(1, round(beam_width_deg / self.ray_spacing_deg) + 1)


def simulate_ranges(
    sensor_poses: np.ndarray,
    segments: np.ndarray,
    beam_width_rad: np.ndarray,
    min_range_m: np.ndarray,
    max_range_m: np.ndarray,
    *,
    model: SonarModel | None = None,
    rng: np.random.Generator | None = None,
    vertices: np.ndarray | None = None,
) -> np.ndarray:
    """Ranges of ``n`` sonars at world poses ``(n, 3)`` [x, y, yaw]: ``(n,) float64``, NaN = no echo.

    ``beam_width_rad``, ``min_range_m``, ``max_range_m`` broadcast to ``(n,)``. Noise is drawn from
    ``rng`` if ``model.noise`` and an ``rng`` is given, else the ranges are exact. ``vertices``
    (``World.vertices``) are heard as the model says; without them, or with the model's point targets
    off, only the surfaces.
    """
    m = model or SonarModel()
    poses = np.ascontiguousarray(sensor_poses, dtype=np.float64).reshape(-1, 3)
    n = poses.shape[0]
    width = np.broadcast_to(np.asarray(beam_width_rad, dtype=np.float64), (n,))
    r_min = np.broadcast_to(np.asarray(min_range_m, dtype=np.float64), (n,))
    r_max = np.broadcast_to(np.asarray(max_range_m, dtype=np.float64), (n,))
    n_rays = np.array([m.n_rays(math.degrees(w)) for w in width], dtype=np.int64)
    half = np.ascontiguousarray(0.5 * width)
    verts, edge, corner = _point_targets(m, vertices, r_max)
    r = _beam_ranges(poses, half, n_rays, _as_segments(segments), _cos_min(m.max_incidence_deg), verts, edge, corner)
    return finish_ranges(r, r_min, r_max, m, rng)


_NO_VERTICES = np.empty((0, 3), dtype=np.float64)


def _point_targets(
    model: SonarModel, vertices: np.ndarray | None, r_max: np.ndarray
) -> tuple[np.ndarray, float, np.ndarray]:
    """The kernel's vertex arguments: vertices ``(k, 3)``, edge range, per-beam corner ranges."""
    if vertices is None or not model.hears_vertices:
        return _NO_VERTICES, -1.0, np.full(len(r_max), -1.0)
    v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
    edge = -1.0 if model.edge_range_m is None else float(model.edge_range_m)
    # A corner heard just past max_range is cut off by finish_ranges' noisy-range test anyway.
    corner = np.ascontiguousarray(r_max * 1.1 if model.corner_echo else np.full(len(r_max), -1.0))
    return v, edge, corner


def finish_ranges(
    r: np.ndarray, r_min: np.ndarray, r_max: np.ndarray, model: SonarModel, rng: np.random.Generator | None
) -> np.ndarray:
    """Exact beam minima ``(n,)`` (inf = none) to reported ranges: noise, cut-off, minimum range."""
    out = np.where(np.isfinite(r), r, np.nan)
    if model.noise and rng is not None:
        z = rng.standard_normal(out.shape[0])
        out = out + z * (model.noise_frac * out + model.noise_floor_m)
    # The cut-off applies to the measured (noisy) range, so no reading piles up at exactly max_range.
    out = np.where(out <= r_max, out, np.nan)
    low = out < r_min
    out = np.where(low, r_min if model.below_min == "clamp" else np.nan, out)
    result: np.ndarray = out
    return result


def mount_array(sensors: Sequence[SensorSpec]) -> np.ndarray:
    """Mount poses ``(n, 3)`` [x_m, y_m, yaw_rad] of the sensors in the robot frame."""
    return np.array(
        [[s.mount.x_m, s.mount.y_m, math.radians(s.mount.yaw_deg)] for s in sensors], dtype=np.float64
    )


def sensor_world_poses(robot_pose: np.ndarray, mounts: np.ndarray) -> np.ndarray:
    """World poses ``(n, 3)`` of sensors mounted at ``mounts`` ``(n, 3)`` on a robot at ``(3,)``."""
    x, y, t = (float(v) for v in robot_pose)
    c, s = math.cos(t), math.sin(t)
    out = np.empty_like(mounts)
    out[:, 0] = x + c * mounts[:, 0] - s * mounts[:, 1]
    out[:, 1] = y + s * mounts[:, 0] + c * mounts[:, 1]
    out[:, 2] = t + mounts[:, 2]
    return out


class SonarRing:
    """The sensors of one robot against one world's surfaces; ``ranges(pose, rng)`` per firing."""

    def __init__(
        self, segments: np.ndarray, sensors: Sequence[SensorSpec], model: SonarModel | None = None,
        vertices: np.ndarray | None = None,
    ):  # fmt: skip
        if not sensors:
            msg = "a sonar ring needs at least one sensor"
            raise ValueError(msg)
        self.model = model or SonarModel()
        self.segments = _as_segments(segments)
        self.mounts = mount_array(sensors)
        width = np.array([math.radians(s.beam_width_deg) for s in sensors])
        self._half = np.ascontiguousarray(0.5 * width)
        self._n_rays = np.array([self.model.n_rays(s.beam_width_deg) for s in sensors], dtype=np.int64)
        self.min_range_m = np.array([s.min_range_m for s in sensors], dtype=np.float64)
        self.max_range_m = np.array([s.max_range_m for s in sensors], dtype=np.float64)
        self._cos_min = _cos_min(self.model.max_incidence_deg)
        self._verts, self._edge_range, self._corner_range = _point_targets(self.model, vertices, self.max_range_m)

    @property
    def rays_per_firing(self) -> int:
        return int(self._n_rays.sum())

    def ranges(self, robot_pose: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """``(n,) float64`` ranges for a robot at ``robot_pose`` (x, y, yaw); NaN = no echo."""
        poses = sensor_world_poses(robot_pose, self.mounts)
        r = _beam_ranges(poses, self._half, self._n_rays, self.segments, self._cos_min, self._verts,
                         self._edge_range, self._corner_range)  # fmt: skip
        return finish_ranges(r, self.min_range_m, self.max_range_m, self.model, rng)
