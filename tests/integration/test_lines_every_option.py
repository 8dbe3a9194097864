"""Wall lines with every map option: each sensor model, with and without a dynamic layer, sonar-only and
sonar + IR robots under each fusion mode. The mapper service is fed simulated scans (the same component
``sonarmap serve`` runs) and its segments must lie on the simulated world's walls.

Once, every path that skipped the line extractor (the per-scan fusion path of IR robots and of maps with a
dynamic layer) left /lines empty; the scans are simulated once per sensor set and replayed per option.
"""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np
import pytest

from clients.sim.fusion_world import FusionRobot, fusion_office, p3dx16_ir8
from clients.sim.people import Crowd
from schemas.models import FusionMode, SensorModelName
from schemas.presets import p3dx16
from services.mapper.service import MapperService, MapperSettings
from services.runtime.observation import Observation

pytestmark = pytest.mark.integration

N_SCANS = 256  # 25.6 s of driving at 10 Hz: four drains of the extractor's per-robot buffer
MODELS: tuple[SensorModelName, ...] = ("halting", "simplified", "uncertainty", "case4")
FUSIONS: tuple[FusionMode, ...] = ("independent", "gated", "ci")


@cache
def scans(with_ir: bool) -> tuple[Observation, ...]:
    fw = fusion_office()
    robot = FusionRobot("r1", fw, 0, p3dx16_ir8() if with_ir else p3dx16(), crowd=Crowd(), seed=7,
                        motion_error=False)
    config = robot.config()
    return tuple(Observation(k + 1, "r1", "default", config, robot.next_scan()) for k in range(N_SCANS))


def on_walls_fraction(segments: list[dict[str, Any]]) -> float:
    """Share of segment length (/lines JSON) within 10 cm and 3 degrees of one of the fusion office's surfaces."""
    walls = np.asarray(fusion_office().world.segments, dtype=np.float64)
    a, b = walls[:, :2], walls[:, 2:]
    wd = (b - a) / np.maximum(np.hypot(*(b - a).T), 1e-9)[:, None]
    normal = np.stack([-wd[:, 1], wd[:, 0]], axis=1)
    total = good = 0.0
    for d in segments:
        p1, p2 = np.array([d["x1_m"], d["y1_m"]]), np.array([d["x2_m"], d["y2_m"]])
        length = float(np.hypot(*(p2 - p1)))
        u = (p2 - p1) / max(length, 1e-9)
        parallel = np.abs(u[0] * wd[:, 1] - u[1] * wd[:, 0]) <= np.sin(np.radians(3.0))
        near = np.maximum(np.abs(((p1 - a) * normal).sum(1)), np.abs(((p2 - a) * normal).sum(1))) <= 0.10
        total += length
        good += length if bool((parallel & near).any()) else 0.0
    return good / max(total, 1e-9)


def options() -> list[tuple[SensorModelName, bool, bool, FusionMode]]:
    out: list[tuple[SensorModelName, bool, bool, FusionMode]] = []
    for model in MODELS:
        for dynamic in (False, True):
            out.append((model, dynamic, False, "independent"))
            out.extend((model, dynamic, True, fusion) for fusion in FUSIONS)
    return out


def wall_lines(model: SensorModelName, dynamic: bool, with_ir: bool, fusion: FusionMode) -> list[dict[str, Any]]:
    settings = MapperSettings(model=model, fusion=fusion, dynamic_maps=("*",) if dynamic else ())
    service = MapperService(settings)
    service.apply(list(scans(with_ir)))
    assert (service.get_map("default").dynamic is not None) == dynamic
    segments, version = service.lines("default")
    assert version == N_SCANS
    return [s.to_dict() for s in segments]


@cache
def baseline(with_ir: bool) -> list[dict[str, Any]]:
    """The lines of the plain option (halting, no dynamic layer, independent fusion)."""
    return wall_lines("halting", False, with_ir, "independent")


@pytest.mark.parametrize(("model", "dynamic", "with_ir", "fusion"), options())
def test_every_option_gives_wall_lines(model: SensorModelName, dynamic: bool, with_ir: bool,
                                       fusion: FusionMode) -> None:
    segments = wall_lines(model, dynamic, with_ir, fusion)
    assert len(segments) >= 5, f"{len(segments)} segments"
    assert on_walls_fraction(segments) >= 0.8
    # The lines come from the sonar returns alone: no map option may change them.
    assert segments == baseline(with_ir)
