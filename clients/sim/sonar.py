"""Sonar simulator: cone of rays against the world's surfaces (docs/algorithms.md §5.3).

A beam of full aperture ``beta`` is ``round(beta / ray_spacing) + 1`` rays spread evenly over
``[-beta/2, +beta/2]`` about the acoustic axis (31 rays for 30 deg at 1 deg). Each ray returns the
exact distance to the first surface it meets, or nothing when:

- it meets no surface, or
- specular miss: the first surface is met at an angle of incidence (to the surface normal) above
  ``max_incidence_deg``. The sound is reflected away, so that ray hears no echo at all; it does not
  see through to a surface behind (unless multipath is on, below).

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

Specular multipath (``multipath=True``; off by default). A ray whose first surface is a specular miss is
mirrored at the hit point and traced on (``multipath_bounces`` reflections, 1 by default, 2 at most). If
it then meets a surface within the specular limit, the sonar hears a long echo from there: the sound
comes back the same way, so the reported range is the route's total length d1 + d2 (+ d3). The point
targets are heard through the mirror too (one reflection): a corner or edge whose image in the line of
a surface that one of the beam's rays met beyond the specular limit lies in the beam's aperture and
reach, the path to the image meeting that surface first and beyond the limit, and the vertex in sight
from the reflection point: the range is the distance to the image, d1 + d2. (A concave corner returns a
ray twice reflected antiparallel but displaced; only the ray aimed at the corner comes back to the
transducer, which is the corner's own echo: a ray-level retro test would hear corners outside the beam.)
One bounce covers the classic errors of real logs (a sonar looking obliquely at a wall hears the wall,
cabinet or corner it mirrors onto, through the wall that other beams see); a second bounce between
parallel walls adds little but path length. The return path is not traced again (nothing blocks it, as
for every echo here).

The beam's range is the minimum over its rays and its audible vertices, so a multipath ray only matters
when no direct ray returned nearer. Then ``finish_echoes``:

- no echo (NaN) if no ray returned;
- range noise ``N(0, (0.01 r + 0.005)^2)`` is added (one draw per sensor per firing, drawn for every
  sensor whether it echoed or not, so the noise stream does not depend on the geometry); or, with
  ``ranger=RangerNoise(...)``, the noise of a real time-of-flight ranger (RangerNoise documents its
  figures): the range scaled by the robot's speed-of-sound error, a late-detection bias for weak
  echoes, Gaussian jitter from the same standard normals, 1 mm quantisation;
- crosstalk and ghost echoes (``spurious_rate`` > 0): with that probability per reading, the reading is
  replaced by a short echo uniform in ``[min_range, r)``, r the reading's range if it has one within the
  maximum range, else the maximum range. It stands for the ping of another transducer of the ring (the
  P3-DX fires its two banks of 8 together, one transducer per 40 ms, so a neighbour's echo can land in the
  listening window) and for the late echo of an earlier ping; both arrive before the true echo, so they
  are short. Two uniforms per sensor per firing, drawn from ``aux_rng`` when given (the robots pass their
  own stream, so switching it on changes no other reading);
- no echo if the noisy range exceeds the sensor's maximum range (so no reading sits at exactly
  ``max_range``, which many mappers read as "nothing seen");
- below the minimum range the default ``below_min="clamp"`` reports ``min_range`` (there is
  something at most that close); ``below_min="none"`` reports no echo instead (the Polaroid blanking
  interval swallows it).

Every option is off by default, so the existing worlds, tests and figures do not change. The ray casting
is a numba kernel over rays x segments (clients/sim/sonar_kernels.py); ``tests/unit/test_sim.py`` has its
slow twins.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from clients.sim.sonar_kernels import (
    SOURCE_NONE,
    SOURCE_SPURIOUS,
    beam_echoes_kernel,
    cast_rays_kernel,
)
from schemas.wire import SensorSpec

_MAX_BOUNCES = 2


@dataclass(frozen=True)
class RangerNoise:
    """Range errors of a real time-of-flight sonar (Polaroid 6500 ranging module, as on the P3-DX).

    - ``jitter_m`` = 3 mm: Gaussian jitter of the threshold crossing, about one cycle of the 49.4 kHz
      carrier (a period of 20 us is 3.5 mm of range at 343 m/s, the round trip halved).
    - ``late_max_m`` = 3 cm: late detection of weak echoes. The receiver fires when the rising echo
      envelope crosses a threshold; a weak echo (off the beam axis, or a surface met near the specular
      limit, or any echo after a bounce or from an edge) crosses it one or more cycles late, up to about
      nine cycles here. The bias is ``late_max_m * w**2``, w the echo's weakness in [0, 1] (the kernel's:
      the larger of the off-axis fraction and the incidence over the specular limit): the beam pattern
      falls like a Gaussian in the off-axis angle, and the delay like the log of the amplitude, so like
      its square. Always >= 0: sonar never hears an echo early.
    - ``sound_speed_sigma`` = 0.5 %: the firmware converts time to range with a fixed speed of sound,
      which changes by 0.17 %/K (c ~ sqrt(T)), so a room 3 K off the assumed temperature scales every
      range of that robot by 0.5 %. Drawn once per robot (``SimRobot``), ``N(0, sigma^2)``.
    - ``quantum_m`` = 1 mm: the P3-DX reports integer millimetres.
    """

    jitter_m: float = 0.003
    late_max_m: float = 0.03
    sound_speed_sigma: float = 0.005
    quantum_m: float = 0.001

    def __post_init__(self) -> None:
        values = (self.jitter_m, self.late_max_m, self.sound_speed_sigma, self.quantum_m)
        if not all(math.isfinite(v) and v >= 0.0 for v in values):
            msg = f"RangerNoise figures must be finite and >= 0, got {values}"
            raise ValueError(msg)


@dataclass(frozen=True)
class SonarModel:
    """How beams become ranges; the defaults are those of the module docstring.

    The paper reproduction (docs/algorithms.md §5.3) turns specular misses off: ``max_incidence_deg=None``.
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
    # Real-like physics (module docstring), all off by default; clients/sim/reallike.py turns them on.
    multipath: bool = False
    multipath_bounces: int = 1
    spurious_rate: float = 0.0
    ranger: RangerNoise | None = None

    def __post_init__(self) -> None:
        if self.edge_range_m is not None and not (math.isfinite(self.edge_range_m) and self.edge_range_m > 0.0):
            msg = f"edge_range_m must be a finite range > 0 or None, got {self.edge_range_m!r}"
            raise ValueError(msg)
        if self.multipath_bounces not in range(1, _MAX_BOUNCES + 1):
            msg = f"multipath_bounces must be 1 or 2, got {self.multipath_bounces!r}"
            raise ValueError(msg)
        if not 0.0 <= self.spurious_rate <= 1.0:
            msg = f"spurious_rate must be a probability, got {self.spurious_rate!r}"
            raise ValueError(msg)

    @property
    def hears_vertices(self) -> bool:
        return self.corner_echo or self.edge_range_m is not None

    @property
    def bounces(self) -> int:
        """Specular reflections a ray is traced through (0 without multipath)."""
        return self.multipath_bounces if self.multipath else 0

    def n_rays(self, beam_width_deg: float) -> int:
        return max(1, round(beam_width_deg / self.ray_spacing_deg) + 1)


@dataclass(frozen=True)
class Echoes:
    """One firing of ``n`` sonars: ``ranges_m`` ``(n,) float64`` (NaN = no echo) and ``source`` ``(n,) int8``,
    what produced each reading (clients.sim.sonar_kernels SOURCE_*; SOURCE_NONE where NaN)."""

    ranges_m: np.ndarray
    source: np.ndarray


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
    origins: np.ndarray, angles_rad: np.ndarray, segments: np.ndarray, max_incidence_deg: float | None = None,
    bounces: int = 0,
) -> np.ndarray:  # fmt: skip
    """Exact range along each ray: ``(n,) float64``, ``inf`` for no return.

    ``origins`` ``(n, 2)``, ``angles_rad`` ``(n,)``, ``segments`` ``(m, 4)`` [x1, y1, x2, y2]. With
    ``bounces`` = 0 the distance to the first surface (inf for a specular miss); with 1 or 2, a specular
    miss is traced on as multipath (module docstring) and the range is that of its echo.
    """
    o = np.ascontiguousarray(origins, dtype=np.float64).reshape(-1, 2)
    a = np.ascontiguousarray(angles_rad, dtype=np.float64).reshape(-1)
    if o.shape[0] != a.shape[0]:
        msg = f"{o.shape[0]} origins but {a.shape[0]} angles"
        raise ValueError(msg)
    if bounces not in range(_MAX_BOUNCES + 1):
        msg = f"bounces must be 0, 1 or 2, got {bounces!r}"
        raise ValueError(msg)
    return cast_rays_kernel(o, a, _as_segments(segments), _cos_min(max_incidence_deg), int(bounces))


def simulate_echoes(
    sensor_poses: np.ndarray,
    segments: np.ndarray,
    beam_width_rad: np.ndarray,
    min_range_m: np.ndarray,
    max_range_m: np.ndarray,
    *,
    model: SonarModel | None = None,
    rng: np.random.Generator | None = None,
    vertices: np.ndarray | None = None,
    aux_rng: np.random.Generator | None = None,
    sound_speed_scale: float = 1.0,
) -> Echoes:
    """Readings of ``n`` sonars at world poses ``(n, 3)`` [x, y, yaw] and what produced them.

    ``beam_width_rad``, ``min_range_m``, ``max_range_m`` broadcast to ``(n,)``. Noise is drawn from
    ``rng`` if ``model.noise`` and an ``rng`` is given, else the ranges are exact; spurious echoes from
    ``aux_rng`` (else ``rng``; none without either). ``vertices`` (``World.vertices``) are heard as the
    model says; without them, or with the model's point targets off, only the surfaces.
    ``sound_speed_scale`` multiplies the ranges of a model with ``ranger`` noise (the robot's
    speed-of-sound error).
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
    r, source, weak = beam_echoes_kernel(poses, half, n_rays, _as_segments(segments),
                                         _cos_min(m.max_incidence_deg), verts, edge, corner, m.bounces)  # fmt: skip
    return finish_echoes(r, source, weak, r_min, r_max, m, rng, aux_rng=aux_rng, sound_speed_scale=sound_speed_scale)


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
    aux_rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Ranges ``(n,) float64`` of ``simulate_echoes`` (NaN = no echo)."""
    return simulate_echoes(sensor_poses, segments, beam_width_rad, min_range_m, max_range_m, model=model, rng=rng,
                           vertices=vertices, aux_rng=aux_rng).ranges_m  # fmt: skip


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


def finish_echoes(  # noqa: PLR0917
    r: np.ndarray, source: np.ndarray, weakness: np.ndarray, r_min: np.ndarray, r_max: np.ndarray,
    model: SonarModel, rng: np.random.Generator | None, *, aux_rng: np.random.Generator | None = None,
    sound_speed_scale: float = 1.0,
) -> Echoes:  # fmt: skip
    """Exact beam minima ``(n,)`` (inf = none), their sources and weaknesses ``(n,)`` to reported readings:
    noise, spurious echoes, cut-off, minimum range (module docstring)."""
    out = np.where(np.isfinite(r), r, np.nan)
    src = np.asarray(source, dtype=np.int8).copy()
    # The standard normals are drawn for every sensor, whatever the noise model, so switching between the
    # plain and the ranger noise, or any other option, leaves the stream where it was.
    z = rng.standard_normal(out.shape[0]) if model.noise and rng is not None else None
    g = model.ranger
    if g is None:
        if z is not None:
            out = out + z * (model.noise_frac * out + model.noise_floor_m)
    else:
        out = out * sound_speed_scale + g.late_max_m * np.square(weakness)
        if z is not None:
            out = out + z * g.jitter_m
    gen = aux_rng if aux_rng is not None else rng
    if model.spurious_rate > 0.0 and gen is not None:  # like the noise: exact readings without a generator
        u = gen.random((2, out.shape[0]))
        upper = np.where(out <= r_max, out, r_max)  # NaN compares False: no echo -> up to max range
        hit = (u[0] < model.spurious_rate) & (upper > r_min)
        out = np.where(hit, r_min + u[1] * (upper - r_min), out)
        src[hit] = SOURCE_SPURIOUS
    if g is not None and g.quantum_m > 0.0:
        steps = 1.0 / g.quantum_m
        # k / 1000 is the double nearest k mm (k * 0.001 may be one ulp off), so a reading prints as 1.234.
        out = np.round(out * steps) / steps if steps == round(steps) else np.round(out / g.quantum_m) * g.quantum_m
    # The cut-off applies to the measured (noisy) range, so no reading piles up at exactly max_range.
    out = np.where(out <= r_max, out, np.nan)
    low = out < r_min
    out = np.where(low, r_min if model.below_min == "clamp" else np.nan, out)
    src[np.isnan(out)] = SOURCE_NONE
    return Echoes(out, src)


def finish_ranges(
    r: np.ndarray, r_min: np.ndarray, r_max: np.ndarray, model: SonarModel, rng: np.random.Generator | None
) -> np.ndarray:
    """Exact beam minima ``(n,)`` (inf = none) to reported ranges: ``finish_echoes`` for direct echoes."""
    n = np.shape(r)[0]
    source = np.ones(n, dtype=np.int8)
    return finish_echoes(r, source, np.zeros(n), r_min, r_max, model, rng).ranges_m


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
    """The sensors of one robot against one world's surfaces; ``ranges(pose, rng)`` per firing.

    ``sound_speed_scale``: this robot's speed-of-sound error, applied with ``ranger`` noise (SimRobot
    draws it once per robot from its seed).
    """

    def __init__(
        self, segments: np.ndarray, sensors: Sequence[SensorSpec], model: SonarModel | None = None,
        vertices: np.ndarray | None = None, sound_speed_scale: float = 1.0,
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
        self.sound_speed_scale = float(sound_speed_scale)
        self._cos_min = _cos_min(self.model.max_incidence_deg)
        self._verts, self._edge_range, self._corner_range = _point_targets(self.model, vertices, self.max_range_m)

    @property
    def rays_per_firing(self) -> int:
        return int(self._n_rays.sum())

    def fire(
        self, robot_pose: np.ndarray, rng: np.random.Generator | None = None,
        aux_rng: np.random.Generator | None = None,
    ) -> Echoes:  # fmt: skip
        """Readings and their sources for a robot at ``robot_pose`` (x, y, yaw); spurious echoes drawn from
        ``aux_rng`` (else ``rng``)."""
        poses = sensor_world_poses(robot_pose, self.mounts)
        r, source, weak = beam_echoes_kernel(poses, self._half, self._n_rays, self.segments, self._cos_min,
                                             self._verts, self._edge_range, self._corner_range,
                                             self.model.bounces)  # fmt: skip
        return finish_echoes(r, source, weak, self.min_range_m, self.max_range_m, self.model, rng, aux_rng=aux_rng,
                             sound_speed_scale=self.sound_speed_scale)  # fmt: skip

    def ranges(self, robot_pose: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """``(n,) float64`` ranges for a robot at ``robot_pose`` (x, y, yaw); NaN = no echo."""
        return self.fire(robot_pose, rng).ranges_m
