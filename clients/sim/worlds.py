"""Built-in worlds and their default routes (closed loops of waypoints through free space).

- ``min1997_g1``, ``min1997_g2``: the synthetic stand-ins for [S1] Fig. 5 (docs/algorithms.md §5.3). G1 has
  faces through 0.25 m cell centres, G2 at non-aligned offsets. Route 0 is the 19.5 m loop of 5.3.
- ``room``: the G2 geometry (7 x 11 m, surfaces not aligned to cell boundaries) under its own name.
- ``office``: a 20 x 14 m floor with a 2 m main corridor, a side corridor, eight rooms with 1 m doors,
  0.15 m walls and a few obstacles; every coordinate is offset by (0.013, 0.017) m so that no surface
  lies on a 0.05/0.1/0.25 m cell boundary.

Every route keeps at least 0.35 m from every surface (a test checks it), so a robot of radius 0.3 m
does not touch a wall on its commanded path.
"""

from __future__ import annotations

from collections.abc import Callable

import shapely
from shapely.geometry import Point, box

from clients.sim.world import Route, World, WorldError, from_rectangles

# The 19.5 m loop of docs/algorithms.md §5.3; 2.5 laps = 48.75 m.
MIN1997_ROUTE: Route = ((1.75, 2.25), (5.0, 2.25), (5.0, 8.75), (1.75, 8.75))

# Two more loops in the 7 x 11 m room, both >= 0.6 m from every surface of G1 and G2: clockwise
# round the outside, and clockwise round the central block.
_ROOM_ROUTES: tuple[Route, ...] = (
    MIN1997_ROUTE,
    ((1.0, 1.0), (1.0, 7.9), (1.8, 7.9), (1.8, 10.1), (6.1, 10.1), (6.1, 2.2), (4.9, 2.2), (4.9, 1.0)),
    ((2.0, 3.3), (2.0, 7.8), (5.2, 7.8), (5.2, 3.3)),
)


def min1997_g1() -> World:
    h = 0.125
    return from_rectangles(
        "min1997_g1",
        bounds=(0.0, 0.0, 7.0, 11.0),
        interior=(h, h, 7.0 - h, 11.0 - h),
        solids=[
            (2.875, 4.125, 4.125, 6.875),  # central block
            (5.625, 0.0, 7.0, 1.375),  # corner block
            (0.0, 8.625, 0.875, 9.375),  # side box
        ],
        routes=_ROOM_ROUTES,
    )


def _g2(name: str) -> World:
    return from_rectangles(
        name,
        bounds=(0.0, 0.0, 7.0, 11.0),
        interior=(0.27, 0.24, 6.87, 10.84),
        solids=[
            (2.87, 4.14, 4.27, 6.94),
            (5.67, 0.0, 7.0, 1.44),
            (0.0, 8.64, 1.02, 9.44),
        ],
        routes=_ROOM_ROUTES,
    )


def min1997_g2() -> World:
    return _g2("min1997_g2")


def room() -> World:
    return _g2("room")


# Office offsets: no surface on a multiple of 0.05 m.
_OX, _OY = 0.013, 0.017
_T = 0.15  # wall thickness
_DOOR = 1.0


def _obox(x0: float, y0: float, x1: float, y1: float) -> shapely.Polygon:
    return box(x0 + _OX, y0 + _OY, x1 + _OX, y1 + _OY)


def _wall_x(y: float, x0: float, x1: float, doors: tuple[float, ...] = ()) -> list[shapely.Polygon]:
    """A horizontal wall (bottom face at y) from x0 to x1 with 1 m doors centred at ``doors``."""
    edges = [x0]
    for c in sorted(doors):
        edges += [c - _DOOR / 2, c + _DOOR / 2]
    edges.append(x1)
    return [_obox(a, y, b, y + _T) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _wall_y(x: float, y0: float, y1: float, doors: tuple[float, ...] = ()) -> list[shapely.Polygon]:
    """A vertical wall (left face at x) from y0 to y1 with 1 m doors centred at ``doors``."""
    edges = [y0]
    for c in sorted(doors):
        edges += [c - _DOOR / 2, c + _DOOR / 2]
    edges.append(y1)
    return [_obox(x, a, x + _T, b) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def office() -> World:
    """20 x 14 m floor, interior [0.3, 20.3] x [0.3, 14.3] before the offset.

    Main corridor y in [6.0, 8.0] along the whole floor; side corridor x in [9.0, 10.8] from the main
    corridor to the north wall. South: four rooms (partitions at x = 5, 10, 15), doors at x = 2.5,
    7.5, 12.5, 17.5. North-west: two rooms (partition x = 4.5), doors from the main corridor at
    x = 2.5 and 6.8. North-east: two rooms (partition x = 15.5); the west one opens on the side
    corridor at y = 11.5, the east one on the main corridor at x = 18.0 and into its neighbour at
    y = 12.5.
    """
    x0, y0, x1, y1 = 0.3, 0.3, 20.3, 14.3
    walls: list[shapely.Polygon] = []
    # South rooms: wall along the corridor's south side (top face at y = 6.0) and partitions.
    walls += _wall_x(6.0 - _T, x0, x1, doors=(2.5, 7.5, 12.5, 17.5))
    for x in (5.0, 10.0, 15.0):
        walls += _wall_y(x, y0, 6.0 - _T)
    # North side: wall along the corridor's north side (bottom face at y = 8.0), open at the side
    # corridor x in [9.0, 10.8].
    walls += _wall_x(8.0, x0, 9.0 - _T, doors=(2.5, 6.8))
    walls += _wall_x(8.0, 10.8 + _T, x1, doors=(18.0,))
    walls += _wall_y(9.0 - _T, 8.0, y1)  # side corridor, west wall
    walls += _wall_y(10.8, 8.0, y1, doors=(11.5,))  # side corridor, east wall
    walls += _wall_y(4.5, 8.0 + _T, y1)  # north-west partition
    walls += _wall_y(15.5, 8.0 + _T, y1, doors=(12.5,))  # north-east partition
    obstacles = [
        _obox(1.0, 1.0, 2.5, 1.8),  # desk, south room 1
        Point(7.5 + _OX, 3.0 + _OY).buffer(0.3, quad_segs=4),  # pillar, south room 2
        _obox(13.4, 3.4, 14.5, 4.1),  # cabinet, south room 3
        _obox(19.6, 0.3, 20.3, 1.5),  # shelf against the wall, south room 4
        _obox(12.5, 12.0, 14.0, 13.0),  # table, north-east room 1
        _obox(1.0, 12.8, 3.0, 14.3),  # bookcase, north-west room 1
    ]
    bounds = (0.0, 0.0, 20.6 + _OX, 14.6 + _OY)
    interior = (x0 + _OX, y0 + _OY, x1 + _OX, y1 + _OY)

    def p(x: float, y: float) -> tuple[float, float]:
        return (round(x + _OX, 6), round(y + _OY, 6))

    routes = (
        # Main corridor east, round south room 4, back west, round south room 1.
        tuple(p(*w) for w in [
            (1.0, 7.0), (17.5, 7.0), (17.5, 3.0), (18.8, 3.0), (18.8, 4.8), (17.5, 4.8),
            (17.5, 7.0), (2.5, 7.0), (2.5, 2.8), (4.2, 2.8), (4.2, 4.8), (2.5, 4.8), (2.5, 7.0),
        ]),
        # Up the side corridor into north-east room 1, through to room 2, out on the main corridor.
        tuple(p(*w) for w in [
            (9.9, 7.0), (9.9, 11.5), (12.0, 11.5), (12.0, 10.0), (14.8, 10.0), (14.8, 12.5),
            (17.0, 12.5), (17.0, 9.5), (18.0, 9.5), (18.0, 7.0),
        ]),
        # North-west rooms, then south rooms 2 and 3.
        tuple(p(*w) for w in [
            (2.5, 7.0), (2.5, 9.5), (3.7, 9.5), (3.7, 12.0), (1.0, 12.0), (1.0, 9.5), (2.5, 9.5),
            (2.5, 7.0), (6.8, 7.0), (6.8, 10.0), (8.0, 10.0), (8.0, 13.4), (5.4, 13.4),
            (5.4, 10.0), (6.8, 10.0), (6.8, 7.0), (7.5, 7.0), (7.5, 4.6), (8.9, 4.6), (8.9, 1.2),
            (6.2, 1.2), (6.2, 4.6), (7.5, 4.6), (7.5, 7.0), (12.5, 7.0), (12.5, 2.5),
            (11.0, 2.5), (11.0, 4.8), (12.5, 4.8), (12.5, 7.0),
        ]),
    )  # fmt: skip
    return from_rectangles("office", bounds, interior, [*walls, *obstacles], routes=routes)


_FACTORIES: dict[str, Callable[[], World]] = {
    "room": room,
    "min1997_g1": min1997_g1,
    "min1997_g2": min1997_g2,
    "office": office,
}
WORLDS: tuple[str, ...] = tuple(_FACTORIES)
_CACHE: dict[str, World] = {}


def get_world(name: str) -> World:
    """The built-in world ``name`` (one of ``WORLDS``); built once and shared (worlds are read-only)."""
    factory = _FACTORIES.get(name)
    if factory is None:
        msg = f"unknown world {name!r}; known: {', '.join(WORLDS)}"
        raise WorldError(msg)
    if name not in _CACHE:
        _CACHE[name] = factory()
    return _CACHE[name]
