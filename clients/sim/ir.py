"""Infrared rangers (triangulating, Sharp GP2D12 class; docs/algorithms.md §8.3-8.4): a narrow beam of a few rays.

A beam of full aperture ``beta`` (default 4 deg) is ``n_rays`` rays spread evenly over ``[-beta/2, +beta/2]``.
Each ray returns the distance to the first surface it meets, or nothing when that first surface is of a
*blind* material (default ``"dark"`` and ``"glass"``: dark paint absorbs the emitter's light, glass lets it
through or mirrors it away; either way the detector sees no spot) or when it meets it beyond
``max_incidence_deg`` from the normal. A blind surface is opaque: the ray does not see what lies behind it.
The beam's range is the minimum over its rays. Then, like the sonar (clients/sim/sonar.py):

- range noise ``N(0, s_ir(r)^2)`` with ``s_ir(r) = noise_floor_m + noise_quad r^2`` (0.005 + 0.04 r^2), one
  draw per sensor per firing, drawn whether it echoed or not;
- no echo if the noisy range exceeds ``max_range_m`` (0.80 m);
- below ``min_range_m`` (0.10 m) ``below_min="clamp"`` reports ``min_range_m``, ``"none"`` no echo.

The sonar sees every material (it ignores "dark" and reflects off "glass"), so it casts against all segments.

Materials are matched by casting each ray twice with the sonar's kernel (``clients.sim.sonar.cast_rays``):
once against every segment, without the incidence limit, and once against the visible ones only. The ray
returns iff both meet a surface at the same distance, i.e. the first surface is visible.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from clients.sim.sonar import cast_rays, mount_array, sensor_world_poses
from schemas.wire import SensorSpec

BLIND_MATERIALS: tuple[str, ...] = ("dark", "glass")
# Two casts "meet the same surface" when their distances agree this closely.
_SAME_HIT_M = 1e-9


@dataclass(frozen=True)
class IRModel:
    """How IR beams become ranges; the defaults are those of the module docstring."""

    n_rays: int = 3
    # Triangulating rangers still see a spot at steep incidence; 80 deg only drops grazing rays.
    max_incidence_deg: float | None = 80.0
    noise: bool = True
    noise_floor_m: float = 0.005
    noise_quad: float = 0.04
    below_min: Literal["clamp", "none"] = "clamp"
    blind_materials: tuple[str, ...] = BLIND_MATERIALS

    def __post_init__(self) -> None:
        if self.n_rays < 1:
            msg = f"n_rays must be >= 1, got {self.n_rays}"
            raise ValueError(msg)

    def sigma_m(self, range_m: np.ndarray) -> np.ndarray:
        """Range noise s_ir(r) ``(n,)`` of readings at ``range_m``."""
        r = np.asarray(range_m, dtype=np.float64)
        out: np.ndarray = self.noise_floor_m + self.noise_quad * r * r
        return out


def visible_mask(materials: np.ndarray, blind: Sequence[str] = BLIND_MATERIALS) -> np.ndarray:
    """``(n,) bool``: True for the surfaces an IR ranger sees (material not in ``blind``)."""
    return ~np.isin(np.asarray(materials, dtype=object), list(blind))


def ray_offsets(beam_width_rad: float, n_rays: int) -> np.ndarray:
    """Ray angles about the axis ``(n_rays,)``: evenly over the aperture, 0 for a single ray."""
    if n_rays == 1:
        return np.zeros(1)
    return np.linspace(-0.5 * beam_width_rad, 0.5 * beam_width_rad, n_rays)


def beam_ranges(
    sensor_poses: np.ndarray,
    beam_width_rad: np.ndarray | float,
    segments: np.ndarray,
    visible: np.ndarray,
    model: IRModel,
) -> np.ndarray:
    """Exact beam minima ``(n,) float64`` (inf = nothing seen) of IR rangers at world poses ``(n, 3)``.

    ``segments`` ``(m, 4)`` and ``visible`` ``(m,) bool`` (see ``visible_mask``).
    """
    poses = np.ascontiguousarray(sensor_poses, dtype=np.float64).reshape(-1, 3)
    n = poses.shape[0]
    width = np.broadcast_to(np.asarray(beam_width_rad, dtype=np.float64), (n,))
    k = model.n_rays
    offs = np.stack([ray_offsets(float(w), k) for w in width]) if n else np.zeros((0, k))
    angles = (poses[:, 2:3] + offs).ravel()
    origins = np.repeat(poses[:, :2], k, axis=0)
    seg = np.ascontiguousarray(segments, dtype=np.float64).reshape(-1, 4)
    vis = np.asarray(visible, dtype=bool)
    if vis.shape != (seg.shape[0],):
        msg = f"visible must have shape ({seg.shape[0]},), got {vis.shape}"
        raise ValueError(msg)
    first = cast_rays(origins, angles, seg, None)
    seen = cast_rays(origins, angles, seg[vis], model.max_incidence_deg)
    hit = np.where(np.isfinite(first) & (np.abs(seen - first) <= _SAME_HIT_M), first, np.inf)
    out: np.ndarray = hit.reshape(n, k).min(axis=1) if n else np.zeros(0)
    return out


def finish_ir_ranges(
    r: np.ndarray, r_min: np.ndarray, r_max: np.ndarray, model: IRModel, rng: np.random.Generator | None
) -> np.ndarray:
    """Exact beam minima ``(n,)`` (inf = none) to reported ranges ``(n,)``, NaN = no echo."""
    out = np.where(np.isfinite(r), r, np.nan)
    if model.noise and rng is not None:
        z = rng.standard_normal(out.shape[0])
        out = out + z * model.sigma_m(np.nan_to_num(out))
    out = np.where(out <= r_max, out, np.nan)
    low = out < r_min
    out = np.where(low, r_min if model.below_min == "clamp" else np.nan, out)
    result: np.ndarray = out
    return result


class IRRing:
    """The IR rangers of one robot; ``ranges(pose, segments, visible, rng)`` per firing.

    Segments are passed per firing so moving obstacles (clients/sim/people.py) can be merged in.
    """

    def __init__(self, sensors: Sequence[SensorSpec], model: IRModel | None = None) -> None:
        if not sensors:
            msg = "an IR ring needs at least one sensor"
            raise ValueError(msg)
        self.model = model or IRModel()
        self.mounts = mount_array(sensors)
        self.beam_width_rad = np.array([math.radians(s.beam_width_deg) for s in sensors])
        self.min_range_m = np.array([s.min_range_m for s in sensors], dtype=np.float64)
        self.max_range_m = np.array([s.max_range_m for s in sensors], dtype=np.float64)

    def ranges(
        self,
        robot_pose: np.ndarray,
        segments: np.ndarray,
        visible: np.ndarray,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """``(n,) float64`` ranges for a robot at ``robot_pose`` (x, y, yaw); NaN = no echo."""
        poses = sensor_world_poses(np.asarray(robot_pose, dtype=np.float64), self.mounts)
        r = beam_ranges(poses, self.beam_width_rad, segments, visible, self.model)
        return finish_ir_ranges(r, self.min_range_m, self.max_range_m, self.model, rng)
