"""Sensor presets: the Pioneer P3-DX 16-sonar ring (ARIA p3dx.p) and a uniform 24-sonar ring.

Plain dicts in wire form, so a robot config may name a preset instead of listing its sensors.
"""

from __future__ import annotations

from typing import Any

# (x mm, y mm, yaw deg) of the P3-DX sonar ring, from ARIA's p3dx.p (docs/algorithms.md §7.1).
_P3DX_MOUNTS_MM_DEG: tuple[tuple[int, int, int], ...] = (
    (69, 136, 90), (114, 119, 50), (148, 78, 30), (166, 27, 10),
    (166, -27, -10), (148, -78, -30), (114, -119, -50), (69, -136, -90),
    (-157, -136, -90), (-203, -119, -130), (-237, -78, -150), (-255, -27, -170),
    (-255, 27, 170), (-237, 78, 150), (-203, 119, 130), (-157, 136, 90),
)  # fmt: skip


def _sonar(x_m: float, y_m: float, yaw_deg: float, max_range_m: float) -> dict[str, Any]:
    return {
        "kind": "sonar",
        "mount": {"x_m": x_m, "y_m": y_m, "yaw_deg": yaw_deg},
        "beam_width_deg": 30.0,
        "min_range_m": 0.15,
        "max_range_m": max_range_m,
    }


def p3dx16() -> list[dict[str, Any]]:
    """Pioneer P3-DX front and rear rings: 16 Polaroid sonars, 0.15-5 m (ARIA/Stage maximum)."""
    return [_sonar(x / 1000.0, y / 1000.0, float(yaw), 5.0) for x, y, yaw in _P3DX_MOUNTS_MM_DEG]


def ring24(radius_m: float = 0.3, max_range_m: float = 4.0) -> list[dict[str, Any]]:
    """24 radial sonars at 15 deg spacing on a ring (the AMROYS-II stand-in of docs/algorithms.md §5.2)."""
    import math

    out = []
    for k in range(24):
        yaw = 15.0 * k
        a = math.radians(yaw)
        out.append(_sonar(round(radius_m * math.cos(a), 6), round(radius_m * math.sin(a), 6), yaw, max_range_m))
    return out


PRESETS: dict[str, list[dict[str, Any]]] = {"p3dx16": p3dx16(), "ring24": ring24()}
