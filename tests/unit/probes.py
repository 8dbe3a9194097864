"""Geometric probes of the sensor models (issue 13): one sonar, exact poses, simple surfaces.

Each probe fires a 30 deg, 0.15-5 m sonar at a few surfaces from a list of poses, ranges cast by the
simulator's ray model (clients/sim/sonar.py: the nearest hit over 1 deg rays, specular limit 75 deg) plus
Gaussian range noise of its own (0.01 m, seeded), and integrates them with the real update wrappers. It
returns the map's probabilities on a dense grid and the cells the assertions look at. Surfaces sit 0.03 m
off the 0.05 / 0.10 m cell boundaries (either side), as real walls do.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from clients.sim.sonar import SonarModel, simulate_ranges
from services.mapper.sensor_model import SonarModelParams
from services.mapper.tiles import TileMap
from services.mapper.update import integrate_readings
from services.mapper.update_uncertain import integrate_readings_uncertain

BEAM_RAD = math.radians(30.0)
RMIN_M, RMAX_M = 0.15, 5.0
NOISE_M = 0.01
EXACT = SonarModel(noise=False)
MODELS = ("halting", "simplified", "uncertainty", "case4")
# A localised robot's sensor pose covariance for the uncertainty-aware models (1 cm, 0.3 deg): with zero
# covariance they are the conventional update, which the probes check through "halting" already.
LOCALISED_COV = np.diag([0.01**2, 0.01**2, math.radians(0.3) ** 2])


@dataclass(frozen=True)
class Grid:
    """Dense read-out: p[row, col] with cell (ox + col, oy + row), centres cx (cols), cy (rows)."""

    p: np.ndarray
    ox: int
    oy: int
    res_m: float

    @property
    def cx(self) -> np.ndarray:
        return (self.ox + np.arange(self.p.shape[1]) + 0.5) * self.res_m

    @property
    def cy(self) -> np.ndarray:
        return (self.oy + np.arange(self.p.shape[0]) + 0.5) * self.res_m

    def row_of(self, y_m: float) -> int:
        return math.floor(y_m / self.res_m) - self.oy

    def col_of(self, x_m: float) -> int:
        return math.floor(x_m / self.res_m) - self.ox


def fire(
    model: str, res_m: float, poses: Sequence[tuple[float, float, float]], segments: np.ndarray,
    box_m: tuple[float, float, float, float], *, seed: int = 0, params: SonarModelParams | None = None,
) -> Grid:  # fmt: skip
    """Integrate one reading per pose (in order) with ``model``; read the map over ``box_m``."""
    params = params or SonarModelParams()
    rng = np.random.default_rng(seed)
    tm = TileMap(res_m)
    for pose in poses:
        exact = float(simulate_ranges(np.array([pose]), segments, BEAM_RAD, RMIN_M, RMAX_M, model=EXACT)[0])
        noisy = exact + rng.normal(0.0, NOISE_M)
        echo = bool(np.isfinite(exact)) and noisy < RMAX_M
        args = (np.array([pose]), [noisy if echo else 0.0], [echo], BEAM_RAD, RMIN_M, RMAX_M)
        if model in ("halting", "simplified"):
            integrate_readings(tm, model, *args, params)  # type: ignore[arg-type]
        else:
            integrate_readings_uncertain(tm, model, args[0], LOCALISED_COV[None], *args[1:], params)  # type: ignore[arg-type]
    x0, y0, x1, y1 = box_m
    ox, oy = math.floor(x0 / res_m), math.floor(y0 / res_m)
    w, h = math.ceil(x1 / res_m) - ox, math.ceil(y1 / res_m) - oy
    lv = tm.read_logodds(ox, oy, w, h).astype(np.float64)
    return Grid(1.0 / (1.0 + np.exp(-lv)), ox, oy, res_m)


def wall_poses(passes: int, incidence_deg: float = 0.0) -> list[tuple[float, float, float]]:
    """21 poses 0.1 m apart on y = 0, facing the wall y = WALL_Y at ``incidence_deg`` from its normal."""
    th = math.pi / 2 - math.radians(incidence_deg)
    return [(0.1 * i, 0.0, th) for _ in range(passes) for i in range(21)]


def wall(y_m: float) -> np.ndarray:
    return np.array([[-20.0, y_m, 20.0, y_m]])


def wall_hits_x(incidence_deg: float, wall_y: float) -> tuple[float, float]:
    """x-range of the points where the 21 poses' nearest rays meet the wall (the beam edge nearest the
    normal beyond 15 deg of incidence)."""
    off = math.radians(incidence_deg - max(-15.0, min(15.0, incidence_deg)))
    return wall_y * math.tan(off), 2.0 + wall_y * math.tan(off)


def doorway_segments(wall_y: float, door: tuple[float, float], back_m: float) -> np.ndarray:
    """A 0.15 m thick wall at y = wall_y with an opening door = (x0, x1), and a far wall back_m behind."""
    t = 0.15
    out = []
    for x0, x1 in ((-20.0, door[0]), (door[1], 20.0)):
        out += [[x0, wall_y, x1, wall_y], [x1, wall_y, x1, wall_y + t], [x1, wall_y + t, x0, wall_y + t],
                [x0, wall_y + t, x0, wall_y]]  # fmt: skip
    out.append([-20.0, wall_y + back_m, 20.0, wall_y + back_m])
    return np.array(out)


def corner_poses(passes: int, corner: tuple[float, float]) -> list[tuple[float, float, float]]:
    """Poses inside the concave corner (walls y = cy for x < cx and x = cx for y < cy): 5 positions on its
    bisector 0.7-1.5 m away, each sweeping its heading over the 90 deg the corner spans in 10 deg steps."""
    cx, cy = corner
    out = []
    for _ in range(passes):
        for d in np.linspace(0.7, 1.5, 5):
            sx, sy = cx - d / math.sqrt(2.0), cy - d / math.sqrt(2.0)
            out += [(sx, sy, math.radians(a)) for a in range(0, 91, 10)]
    return out
