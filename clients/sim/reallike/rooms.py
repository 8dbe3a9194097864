"""Worlds of the real-like scenarios: a small room drawn from a seed, and a hall of smooth walls.

Every coordinate is a multiple of 0.05 m plus the offset (0.013, 0.017) m, as in clients/sim/fusion_world.py,
so no surface lies on a 0.05 or 0.1 m cell boundary (docs/algorithms.md §2.3 pitfall: faces are 13 or 37 mm and
17 or 33 mm off the 0.05 m lines). World bounds start at (0, 0), so ``ground_truth(world, s)`` with its
default origin is aligned with a map whose origin is (0, 0).

``small_room(seed)``: a room of 3.8-4.4 x 4.6-5.4 m (0.15 m walls) with a 0.9 m door onto a 1.2 m corridor
beside it, a cabinet against one wall and a pillar or desk in the middle; the route is a loop of 6-12
stops round the middle obstacle, at least 0.45 m from every surface (a P3-DX is 0.26 m in radius).

``wedge_lobby()``: a lobby shaped like a wedge, two long smooth walls (11.7 m) converging at 40 deg from an
8 m west wall, with two free-standing smooth panels (glass or display walls, 2.4 and 1.6 m, at +-60 deg)
in the middle. The robot loops 0.75 m inside the long walls, so its diagonal sonars meet them at grazing
angles, and the mirrored rays land near-normal on the other wall or a panel (a wedge of 40 deg turns a
ray met 50 deg off the normal onto the other wall's normal): long echoes through walls that the side
sonars see. In a rectangular room a mirrored ray meets the next wall beyond the specular limit too
unless it grazed the first one at 65 deg or more, so multipath is rare there (sparse_room, office_patrol).
"""

from __future__ import annotations

import math

import numpy as np
import shapely
import shapely.affinity
from shapely.geometry import box

from clients.sim.world import Route, World, WorldError, from_rectangles

OFFSET_XY_M = (0.013, 0.017)
_T = 0.15  # wall thickness
ROUTE_CLEARANCE_M = 0.45
_GRID = 0.05


def _o(x0: float, y0: float, x1: float, y1: float) -> shapely.Polygon:
    ox, oy = OFFSET_XY_M
    return box(x0 + ox, y0 + oy, x1 + ox, y1 + oy)


def _p(x: float, y: float) -> tuple[float, float]:
    return (round(x + OFFSET_XY_M[0], 6), round(y + OFFSET_XY_M[1], 6))


def _snap(v: float) -> float:
    """``v`` on the 0.05 m lattice (the offset then keeps it off every cell boundary)."""
    return round(round(v / _GRID) * _GRID, 6)


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return _snap(float(rng.uniform(lo, hi)))


def small_room(seed: int) -> tuple[World, Route]:
    """The room and stop-and-go route of ``seed`` (module docstring); deterministic, retried until clear."""
    rng = np.random.default_rng([seed, 0x5EED])
    for _ in range(200):
        built = _try_room(rng, seed)
        if built is not None:
            return built
    msg = f"no clear small room for seed {seed}"  # pragma: no cover - 200 draws never all fail
    raise WorldError(msg)


def _try_room(rng: np.random.Generator, seed: int) -> tuple[World, Route] | None:
    x0, y0 = 0.3, 0.3
    w, h = _u(rng, 3.8, 4.4), _u(rng, 4.6, 5.4)
    x1, y1 = x0 + w, y0 + h
    cx1 = x1 + _T + 1.2  # the corridor east of the room
    door_c, door_w = _u(rng, y0 + 0.9, y1 - 0.9), 0.9
    walls = [_o(x1, y0, x1 + _T, door_c - door_w / 2), _o(x1, door_c + door_w / 2, x1 + _T, y1)]
    # Cabinet against the west or the south wall, part way along it.
    depth, length = _u(rng, 0.45, 0.6), _u(rng, 0.8, 1.4)
    if rng.random() < 0.5:
        cy = _u(rng, y0 + 0.3, y1 - 0.3 - length)
        cabinet = (x0, cy, x0 + depth, cy + length)
    else:
        cx = _u(rng, x0 + 0.3, x1 - 0.6 - length)
        cabinet = (cx, y0, cx + length, y0 + depth)
    # Middle obstacle: a square pillar or a desk, near the room's centre.
    # (mx, my): its south-west corner, about a quarter of its size off the room's centre.
    mx, my = _u(rng, x0 + w / 2 - 0.5, x0 + w / 2 - 0.2), _u(rng, y0 + h / 2 - 0.8, y0 + h / 2 - 0.3)
    if rng.random() < 0.5:
        a = _u(rng, 0.35, 0.55)
        middle = (mx, my, mx + a, my + a)
    else:
        dw, dh = _u(rng, 0.6, 0.8), _u(rng, 1.0, 1.4)
        middle = (mx, my, mx + dw, my + dh)
    solids = [*walls, _o(*cabinet), _o(*middle)]
    world = from_rectangles(
        f"small_room_{seed}", (0.0, 0.0, cx1 + 0.3 + OFFSET_XY_M[0], y1 + 0.3 + OFFSET_XY_M[1]),
        (x0 + OFFSET_XY_M[0], y0 + OFFSET_XY_M[1], cx1 + OFFSET_XY_M[0], y1 + OFFSET_XY_M[1]), solids,
    )  # fmt: skip
    route = _loop_route(rng, (x0, y0, x1, y1), cabinet, middle)
    if route is None or world.route_clearance(route) < ROUTE_CLEARANCE_M:
        return None
    return World(world.name, world.bounds, world.solid, (route,)), route


def _loop_route(
    rng: np.random.Generator, room: tuple[float, float, float, float], cabinet: tuple[float, float, float, float],
    middle: tuple[float, float, float, float],
) -> Route | None:  # fmt: skip
    """6-12 stops on a rectangle between the walls (and cabinet) and the middle obstacle, from a random
    corner, either way round."""
    x0, y0, x1, y1 = room
    gap = 0.7  # from the walls: a P3-DX turning in place keeps 0.45 m
    west = max(x0 + gap, cabinet[2] + gap if cabinet[0] == x0 else x0 + gap)
    south = max(y0 + gap, cabinet[3] + gap if cabinet[1] == y0 else y0 + gap)
    east, north = x1 - gap, y1 - gap
    west, south = west + _u(rng, 0.0, 0.15), south + _u(rng, 0.0, 0.15)
    if not (west < middle[0] - 0.5 and east > middle[2] + 0.5 and south < middle[1] - 0.5 and north > middle[3] + 0.5):
        return None
    corners = [(west, south), (east, south), (east, north), (west, north)]
    n_extra = int(rng.integers(2, 9))  # 4 corners + 2..8 stops along the sides: 6..12 stops
    sides = rng.multinomial(n_extra, [0.25] * 4)
    pts: list[tuple[float, float]] = []
    for k in range(4):
        (ax, ay), (bx, by) = corners[k], corners[(k + 1) % 4]
        pts.append((ax, ay))
        for j in range(int(sides[k])):
            f = (j + 1) / (sides[k] + 1)
            # Stops off the straight line by up to 0.1 m: a hand-driven route is never quite straight.
            jx, jy = (0.0, _u(rng, -0.1, 0.1)) if ay == by else (_u(rng, -0.1, 0.1), 0.0)
            pts.append((_snap(ax + f * (bx - ax)) + jx, _snap(ay + f * (by - ay)) + jy))
    start = int(rng.integers(len(pts)))
    pts = pts[start:] + pts[:start]
    if rng.random() < 0.5:
        pts = [pts[0], *pts[:0:-1]]
    return tuple(_p(x, y) for x, y in pts)


def _panel(cx: float, cy: float, length_m: float, angle_deg: float) -> shapely.Polygon:
    """A free-standing smooth panel 0.1 m thick, ``length_m`` long, centred on (cx, cy) (offset applied)."""
    return shapely.affinity.rotate(_o(cx - length_m / 2, cy - 0.05, cx + length_m / 2, cy + 0.05), angle_deg,
                                   origin=_p(cx, cy))  # fmt: skip


def wedge_lobby() -> World:
    """The lobby of the multipath scenario (module docstring); route 0 is a loop 0.75 m inside its long walls."""
    west, apex, south, north = 0.3, 11.3, 0.3, 8.3
    mid = (south + north) / 2
    hall = shapely.Polygon([_p(west, south), _p(apex, mid), _p(west, north)])
    panels = [_panel(3.0, mid, 2.4, 60.0), _panel(5.2, mid, 1.6, -60.0)]
    free = shapely.difference(hall, shapely.union_all(panels))
    frame = box(0.0, 0.0, apex + 0.3 + OFFSET_XY_M[0], north + 0.3 + OFFSET_XY_M[1])
    slope = (mid - south) / (apex - west)
    inset = 0.75 * math.hypot(1.0, slope)  # 0.75 m from a wall of that slope, measured vertically

    def lo(x: float) -> float:
        return round(south + (x - west) * slope + inset, 3)

    route = tuple(_p(x, y) for x, y in [(1.1, lo(1.1)), (7.0, lo(7.0)), (7.0, north + south - lo(7.0)),
                                        (1.1, north + south - lo(1.1))])  # fmt: skip
    return World("wedge_lobby", frame.bounds, shapely.difference(frame, free), (route,))
