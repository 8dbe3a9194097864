"""Compile the numba kernels once, into their on-disk cache, so the first server start maps at once.

``scripts/setup`` runs it after installing: a fresh clone otherwise spends its first half minute of
``sonarmap serve`` compiling (the cache is per source file; an edited kernel compiles again on first use).
It drives a few scans of a simulated robot through the mapper with every sensor model, which touches the
simulator's ray casting, pose tracking, the scan preparation, the update kernels, the assembly and the
wall-line features.

    python -m services.commands.warmup
"""

from __future__ import annotations

import time

from clients.sim.robot import SimRobot
from schemas.models import SENSOR_MODEL_NAMES
from services.mapper.service import MapperService, MapperSettings
from services.runtime.observation import Observation

# The default first, then the rest (each compiles its own kernels).
MODELS = ("uncertainty", *(m for m in SENSOR_MODEL_NAMES if m != "uncertainty"))


def main() -> int:
    t0 = time.perf_counter()
    sim = SimRobot("warmup", "office", sensors="p3dx16", map_id="warm", seed=0)
    config = sim.config()
    scans = [sim.next_scan() for _ in range(12)]
    for model in MODELS:
        service = MapperService(MapperSettings(model=model))  # type: ignore[arg-type]
        service.apply([Observation(k + 1, "warmup", "warm", config, s) for k, s in enumerate(scans)])
        service.get_map("warm").read_region(None, 1 << 22)
        service.lines("warm")
    print(f"sonarmap: kernels compiled in {time.perf_counter() - t0:.0f} s (numba cache)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
