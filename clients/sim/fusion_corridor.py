"""The doorway scenario of sonar + IR fusion: a robot patrols an office corridor past open doors it never
drives through (docs/algorithms.md §8.4; issue 7's "with sonar alone the wide beam narrows or closes doorways").

World ``fusion_corridor``: a 16 x 1.8 m corridor (x in [0.3, 16.3], y in [CORRIDOR_Y]) between two rows of
3.5 m deep offices, 0.15 m walls, every coordinate offset by (0.013, 0.017) m so that no surface lies on a
0.05 or 0.1 m cell boundary (docs/algorithms.md §2.3 pitfall). Eight doorways, four each side and staggered,
of 0.80-0.90 m clear width: each has a casing (architrave) 0.07 m wide and 0.02 m proud of the corridor
face on both jambs, and a door leaf (0.04 m thick) hinged at the room-side corner of one jamb and standing
open into the room at 60-90 deg. Each office has a desk against its back wall and a cabinet against a
partition. Every surface is plain (sonar and IR both see it).

Route 0 keeps to the right: east along the south wall, west along the north wall, ``LANE_M`` (0.6 m) from
the wall on its right, turning at the corridor's ends. So each doorway is passed once per lap at 0.6 m
(the side sensors 0.46 m from the wall face: the IR's 0.8 m reaches through the doorway into the room)
and once at 1.2 m (beyond the IR's reach: sonar only), seen through mostly at an angle.

Sensor timing (``simulate_corridor``): ``"p3dx"`` fires the P3-DX's sonars as its two rings of 8 do, one
transducer per ring per 40 ms (scans at 25 Hz, each sonar every 0.32 s), and the IR rangers (a 38 ms
measurement cycle, Sharp GP2D12 class) every scan; ``"all"`` fires every sensor at every scan (10 Hz).

People (``corridor_crowd``): four, each stepping out of an office through its doorway into the corridor
and back (standing a few seconds at each end, 1.2 m inside the office or in the corridor) while the first
lap passes that door; all gone by about 88 s, before the second lap (from about 82 s) passes their doors.

The robot's sonar hears the walls' corners and, within 2 m, the jambs', casings' and leaves' edges
(clients/sim/fusion_world.FUSION_SONAR).

Measured (tests/integration/test_fusion_quality.py, bench/bench_fusion.py; seeds 0-4, 5 cm): the sonar
alone keeps 0.67-0.68 of the doorway cells free with the conventional cone model and 0.93-0.94 with the
halting model (a cell lost beside each jamb); IR fused into the halting model opens 6-10 of those 378
cells more and improves the walls.
"""

from __future__ import annotations

import itertools
import math
from typing import Literal

import numpy as np
import shapely
from shapely.geometry import box

from clients.sim.fusion_world import Door, FusionRun, FusionWorld, simulate
from clients.sim.people import Crowd, Person
from clients.sim.world import from_rectangles

_OX, _OY = 0.013, 0.017
_T = 0.15  # wall thickness
ROOM_DEPTH_M = 3.5
X_RANGE = (0.3, 16.3)
CORRIDOR_Y = (0.3 + ROOM_DEPTH_M + _T, 0.3 + ROOM_DEPTH_M + _T + 1.8)
LANE_M = 0.6
# (centre x, clear width, hinge side: -1 west jamb / +1 east jamb, leaf open angle deg) of each doorway.
SOUTH_DOORS: tuple[tuple[float, float, int, float], ...] = (
    (2.0, 0.85, -1, 90.0), (5.6, 0.80, 1, 75.0), (9.2, 0.90, -1, 60.0), (12.8, 0.80, 1, 85.0),
)  # fmt: skip
NORTH_DOORS: tuple[tuple[float, float, int, float], ...] = (
    (3.8, 0.80, 1, 80.0), (7.4, 0.90, -1, 90.0), (11.0, 0.85, 1, 65.0), (14.6, 0.80, -1, 75.0),
)  # fmt: skip
CASING_M = (0.07, 0.02)  # width along the wall, depth proud of the corridor face
LEAF_THICKNESS_M = 0.04
SensorTiming = Literal["p3dx", "all"]


def _o(x: float, y: float) -> tuple[float, float]:
    return (round(x + _OX, 6), round(y + _OY, 6))


def _obox(x0: float, y0: float, x1: float, y1: float) -> shapely.Polygon:
    return box(x0 + _OX, y0 + _OY, x1 + _OX, y1 + _OY)


def _wall(y: float, doors: tuple[tuple[float, float, int, float], ...]) -> list[shapely.Polygon]:
    """A corridor wall (bottom face at y) over X_RANGE with the doorways cut out."""
    edges = [X_RANGE[0]]
    for c, w, _, _ in sorted(doors):
        edges += [c - w / 2, c + w / 2]
    edges.append(X_RANGE[1])
    return [_obox(a, y, b, y + _T) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _leaf(c: float, w: float, side: int, angle_deg: float, *, y_back: float, into: int) -> shapely.Polygon:
    """A door leaf hinged at the room-side corner of the jamb on ``side``, open ``angle_deg`` into the room
    (``into`` = -1: the room is south), its thickness on the hinge side."""
    a = math.radians(angle_deg)
    hx = c + side * w / 2
    ux, uy = -side * math.cos(a), into * math.sin(a)  # along the leaf, from the hinge
    tx, ty = side * math.sin(a), into * math.cos(a)  # across it, away from the opening
    length, th = w - 0.02, LEAF_THICKNESS_M
    pts = [(hx, y_back), (hx + length * ux, y_back + length * uy),
           (hx + length * ux + th * tx, y_back + length * uy + th * ty), (hx + th * tx, y_back + th * ty)]  # fmt: skip
    return shapely.Polygon([_o(x, y) for x, y in pts])


def _route() -> tuple[tuple[float, float], ...]:
    cs, cn = CORRIDOR_Y
    x0, x1 = X_RANGE[0] + LANE_M, X_RANGE[1] - LANE_M
    return tuple(_o(x, y) for x, y in ((x0, cs + LANE_M), (x1, cs + LANE_M), (x1, cn - LANE_M), (x0, cn - LANE_M)))


def corridor_office() -> FusionWorld:
    """The world of the module docstring, with its doorways (the gaps through the walls) for scoring."""
    x0, x1 = X_RANGE
    cs, cn = CORRIDOR_Y
    y0, y1 = 0.3, cn + _T + ROOM_DEPTH_M
    solids: list[shapely.Polygon] = [*_wall(cs - _T, SOUTH_DOORS), *_wall(cn, NORTH_DOORS)]
    for row, (ya, yb) in ((SOUTH_DOORS, (y0, cs - _T)), (NORTH_DOORS, (cn + _T, y1))):
        centres = [d[0] for d in row]
        for a, b in itertools.pairwise(centres):  # partitions midway between doors
            solids.append(_obox(0.5 * (a + b), ya, 0.5 * (a + b) + _T, yb))
    cw, cp = CASING_M
    for c, w, side, ang in SOUTH_DOORS:
        solids += [_obox(c - w / 2 - cw, cs, c - w / 2, cs + cp), _obox(c + w / 2, cs, c + w / 2 + cw, cs + cp)]
        solids.append(_leaf(c, w, side, ang, y_back=cs - _T, into=-1))
        solids.append(_obox(c - 0.1, y0, c + 1.3, y0 + 0.7))  # desk
        solids.append(_obox(c - 1.4, y0 + 1.2, c - 0.95, y0 + 2.2))  # cabinet
    for c, w, side, ang in NORTH_DOORS:
        solids += [_obox(c - w / 2 - cw, cn - cp, c - w / 2, cn), _obox(c + w / 2, cn - cp, c + w / 2 + cw, cn)]
        solids.append(_leaf(c, w, side, ang, y_back=cn + _T, into=1))
        solids.append(_obox(c - 1.3, y1 - 0.7, c + 0.1, y1))
        solids.append(_obox(c + 0.95, y1 - 2.2, c + 1.4, y1 - 1.2))
    doors = tuple(Door((c - w / 2 + _OX, cs - _T + _OY, c + w / 2 + _OX, cs + _OY)) for c, w, _, _ in SOUTH_DOORS)
    doors += tuple(Door((c - w / 2 + _OX, cn + _OY, c + w / 2 + _OX, cn + _T + _OY)) for c, w, _, _ in NORTH_DOORS)
    world = from_rectangles(
        "fusion_corridor",
        bounds=(0.0, 0.0, x1 + 0.3 + _OX, y1 + 0.3 + _OY),
        interior=(x0 + _OX, y0 + _OY, x1 + _OX, y1 + _OY),
        solids=solids,
        routes=(_route(),),
    )
    return FusionWorld(world, doors)


# (door centre x, south side?, presence window s): the first lap passes the south doors east-bound at
# about 3-30 s and the north doors west-bound at about 45-75 s.
_PEOPLE: tuple[tuple[float, bool, tuple[float, float]], ...] = (
    (2.0, True, (0.0, 30.0)),
    (9.2, True, (12.0, 45.0)),
    (11.0, False, (35.0, 70.0)),
    (3.8, False, (55.0, 85.0)),
)


def corridor_crowd(seed: int = 0) -> Crowd:
    """The four people of ``_PEOPLE``: each walks from 1.2 m inside the office through the doorway to the
    corridor's middle and 1.2 m along it, to and fro; windows jittered by +-3 s, speed 0.3-0.7 m/s and a
    3-8 s stand at each end drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    cs, cn = CORRIDOR_Y
    mid = 0.5 * (cs + cn)
    people = []
    for k, (x, south, (t0, t1)) in enumerate(_PEOPLE):
        inside = cs - _T - 1.2 if south else cn + _T + 1.2
        along = x + (1.2 if k % 2 else -1.2)
        path = (_o(x, inside), _o(x, mid), _o(along, mid))
        j0, j1, v, dwell = rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(0.3, 0.7), rng.uniform(3, 8)
        people.append(Person(path, max(t0 + j0, 0.0), t1 + j1, float(v), 0.25, float(dwell)))
    return Crowd(people)


def in_corridor(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``(...) bool``: the points in the corridor or in a doorway's wall gap (not in an office)."""
    cs, cn = CORRIDOR_Y
    out: np.ndarray = (np.asarray(y) >= cs - _T + _OY) & (np.asarray(y) <= cn + _T + _OY)
    return out


def simulate_corridor(
    seed: int = 0, laps: float = 2.0, timing: SensorTiming = "p3dx", crowd: Crowd | None = None
) -> FusionRun:
    """Route 0 of ``corridor_office`` for ``laps`` laps (about 85 s each), people of ``corridor_crowd(seed)``
    unless ``crowd`` is given, sensors fired as ``timing`` (module docstring)."""
    people = corridor_crowd(seed) if crowd is None else crowd
    if timing == "p3dx":
        return simulate(corridor_office(), people, seed, laps=laps, rate_hz=25.0, sonar_cycle=8)
    return simulate(corridor_office(), people, seed, laps=laps, rate_hz=10.0)
