"""SHA-256 digests of the maps the mapper builds from a fixed simulated stream: a bit-for-bit regression check.

For each sensor model ("uncertainty", "halting", "simplified", "case4") a fresh ``MapperService`` takes the
same observations of ``SimRobot("r1", "office", sensors="p3dx16", map_id="m", seed=1)``; a fifth run feeds a
robot with IR sensors (``FusionRobot``, sonar + IR) to a halting map with gated fusion, which drives the IR,
fused and cleared-axis kernels (services/mapper/kernels_ir.py). Per run it prints one SHA-256 over:

- the global map's tiles (``state.tiles.digest()``: keys and fixed-point cells),
- every robot's local grid (its ``tiles`` and ``fused`` tile maps, by ``TileMap.digest()``),
- the wall-line segments (``repr`` of each segment's public fields, in the extractor's order).

A kernel refactor must leave every line unchanged. Run from the repository root:

    PYTHONPATH=. python bench/map_digest.py [--scans N]
"""

from __future__ import annotations

import argparse
import hashlib

from clients.sim.fusion_world import FusionRobot, default_crowd, fusion_office
from clients.sim.robot import SimRobot
from services.mapper.service import MapperService, MapperSettings

try:
    from services.runtime.observation import Observation
except ImportError:  # a checkout from before services/runtime/ (run this file from there to compare)
    from services.observation import Observation  # type: ignore[no-redef]

MODELS = ("uncertainty", "halting", "simplified", "case4")


def _sonar_stream(n_scans: int) -> list[Observation]:
    sim = SimRobot("r1", "office", sensors="p3dx16", map_id="m", seed=1)
    config = sim.config()
    return [Observation(k + 1, "r1", "m", config, sim.next_scan()) for k in range(n_scans)]


def _ir_stream(n_scans: int) -> list[Observation]:
    robot = FusionRobot("ir1", fusion_office(), 0, crowd=default_crowd(0), seed=1, map_id="m")
    config = robot.config()
    return [Observation(k + 1, "ir1", "m", config, robot.next_scan()) for k in range(n_scans)]


def map_digest(service: MapperService, map_id: str = "m") -> str:
    """One SHA-256 over the map's tiles, its robots' local grids and its wall segments."""
    state = service.get_map(map_id)
    h = hashlib.sha256()
    h.update(b"tiles:" + state.tiles.digest().encode())
    for robot_id in sorted(state.locals):
        grid = state.locals[robot_id]
        h.update(f"local:{robot_id}:{grid.tiles.digest()}:{grid.fused.digest()}".encode())
    segments, _ = service.lines(map_id)
    for seg in segments:
        h.update(repr(sorted(seg.to_dict().items())).encode())
    return h.hexdigest()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=150, help="scans per stream")
    args = parser.parse_args()
    sonar = _sonar_stream(args.scans)
    for model in MODELS:
        service = MapperService(MapperSettings(model=model))  # type: ignore[arg-type]
        service.apply(sonar)
        print(f"{model:12s} {map_digest(service)}")
    service = MapperService(MapperSettings(model="halting", fusion="gated"))
    service.apply(_ir_stream(args.scans))
    print(f"{'ir-gated':12s} {map_digest(service)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
