"""World geometry of the simulator: a solid region inside rectangular bounds, and its surfaces.

The solid region is a shapely geometry that includes everything outside the room walls (inside the
bounds). The surfaces are the boundary segments of the free space, as an ``(n, 4) float64`` array
``[x1, y1, x2, y2]`` in metres; each carries a material tag (``"wall"`` unless a tagged region says
otherwise), kept for later IR work.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon, box
from shapely.geometry.base import BaseGeometry

Waypoint = tuple[float, float]
Route = tuple[Waypoint, ...]

DEFAULT_MATERIAL = "wall"
# Kinds of the world's vertices (``World.vertices``), the point targets of the sonar simulator.
EDGE = 1  # convex corner of the solid, jutting into the free space (a door jamb, a leaf's free end)
CORNER = 2  # concave corner of the solid (where two walls of a room meet)
_COLLINEAR_SIN = 1e-6


class WorldError(ValueError):
    """A world that cannot be built as asked (empty free space, a route through a solid, ...)."""


def _polygons(geom: BaseGeometry) -> list[Polygon]:
    if isinstance(geom, Polygon):
        return [] if geom.is_empty else [geom]
    if isinstance(geom, MultiPolygon):
        return list(geom.geoms)
    if hasattr(geom, "geoms"):
        return [g for part in geom.geoms for g in _polygons(part)]
    return []


def _ring_segments(coords: Any) -> np.ndarray:
    xy = np.asarray(coords, dtype=np.float64)[:, :2]
    return np.hstack([xy[:-1], xy[1:]])


def _ring_vertices(coords: Any) -> np.ndarray:
    """``(k, 3)`` [x, y, kind] of a ring oriented with the free space on its left (shapely.orient
    sign=1: exterior counter-clockwise, holes clockwise); collinear vertices are left out.

    A left turn there is a convex vertex of the free space, so a concave corner of the solid (CORNER);
    a right turn is a reflex vertex of the free space: the solid juts out (EDGE).
    """
    xy = np.asarray(coords, dtype=np.float64)[:-1, :2]  # the closing point repeats the first
    if len(xy) < 3:
        return np.empty((0, 3))
    e_in = xy - np.roll(xy, 1, axis=0)
    e_out = np.roll(xy, -1, axis=0) - xy
    cross = e_in[:, 0] * e_out[:, 1] - e_in[:, 1] * e_out[:, 0]
    norm = np.hypot(e_in[:, 0], e_in[:, 1]) * np.hypot(e_out[:, 0], e_out[:, 1])
    turn = np.divide(cross, norm, out=np.zeros_like(cross), where=norm > 0)
    keep = np.abs(turn) > _COLLINEAR_SIN
    kind = np.where(turn > 0, CORNER, EDGE)
    return np.column_stack([xy[keep], kind[keep].astype(np.float64)])


class World:
    """A 2-D world: ``name``, ``bounds`` (x0, y0, x1, y1) m, ``solid`` region and default ``routes``.

    ``material_regions`` tags surfaces: a surface whose midpoint lies on the boundary of a tagged
    geometry (within 1 mm) gets that tag; later entries win.
    """

    def __init__(
        self,
        name: str,
        bounds: tuple[float, float, float, float],
        solid: BaseGeometry,
        routes: Iterable[Sequence[Waypoint]] = (),
        material_regions: Sequence[tuple[BaseGeometry, str]] = (),
    ) -> None:
        x0, y0, x1, y1 = (float(v) for v in bounds)
        if not (x1 > x0 and y1 > y0):
            msg = f"world {name!r}: empty bounds {bounds}"
            raise WorldError(msg)
        self.name = name
        self.bounds = (x0, y0, x1, y1)
        frame = box(x0, y0, x1, y1)
        self.solid: BaseGeometry = shapely.intersection(solid, frame)
        # simplify(0) drops the collinear vertices that unions leave behind.
        self.free_space: BaseGeometry = shapely.difference(frame, self.solid).simplify(0)
        if self.free_space.is_empty:
            msg = f"world {name!r} has no free space"
            raise WorldError(msg)
        segs = [
            _ring_segments(ring.coords)
            for poly in _polygons(self.free_space)
            for ring in (poly.exterior, *poly.interiors)
        ]
        seg = np.vstack(segs)
        length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
        self._segments = np.ascontiguousarray(seg[length > 1e-12])
        self._segments.setflags(write=False)
        verts = [
            _ring_vertices(ring.coords)
            for poly in _polygons(self.free_space)
            for oriented in (shapely.orient_polygons(poly, exterior_cw=False),)
            for ring in (oriented.exterior, *oriented.interiors)
        ]
        self._vertices = np.ascontiguousarray(np.vstack(verts) if verts else np.empty((0, 3)))
        self._vertices.setflags(write=False)
        self.materials = self._tag_materials(material_regions)
        self.materials.setflags(write=False)  # built-in worlds are shared by get_world
        self.routes: tuple[Route, ...] = tuple(tuple((float(x), float(y)) for x, y in r) for r in routes)
        shapely.prepare(self.free_space)

    def _tag_materials(self, regions: Sequence[tuple[BaseGeometry, str]]) -> np.ndarray:
        n = len(self._segments)
        tags = np.full(n, DEFAULT_MATERIAL, dtype=object)
        if regions:
            mid = 0.5 * (self._segments[:, :2] + self._segments[:, 2:])
            points = shapely.points(mid)
            for geom, tag in regions:
                near = shapely.distance(points, geom.boundary) < 1e-3
                tags[near] = tag
        return tags

    @property
    def segments(self) -> np.ndarray:
        """Surfaces as a read-only ``(n, 4) float64`` array ``[x1, y1, x2, y2]``."""
        return self._segments

    @property
    def vertices(self) -> np.ndarray:
        """The corners of the surfaces as a read-only ``(k, 3) float64`` array ``[x, y, kind]``, kind
        EDGE (the solid juts into the free space) or CORNER (concave); collinear joins left out."""
        return self._vertices

    def is_free(self, x: Any, y: Any) -> Any:
        """True where (x, y) lies strictly inside the free space; scalars or arrays (broadcast)."""
        out = shapely.contains_xy(self.free_space, x, y)
        return bool(out) if np.ndim(out) == 0 else out

    def clearance(self, x: Any, y: Any) -> Any:
        """Distance (m) from each point to the nearest surface, 0 for points not in free space."""
        px = np.atleast_1d(np.asarray(x, dtype=np.float64))
        py = np.atleast_1d(np.asarray(y, dtype=np.float64))
        px, py = np.broadcast_arrays(px, py)
        d = point_segment_distance(px.ravel(), py.ravel(), self._segments).reshape(px.shape)
        d = np.where(self.is_free(px, py), d, 0.0)
        return float(d[0]) if np.ndim(x) == 0 and np.ndim(y) == 0 else d

    def route_clearance(self, route: Sequence[Waypoint], closed: bool = True) -> float:
        """Smallest distance (m) from the route polyline to any surface; 0 if it leaves free space."""
        pts = list(route) + ([route[0]] if closed else [])
        line = shapely.LineString(pts)
        if not shapely.contains(self.free_space, line):
            return 0.0
        return float(shapely.distance(line, self.free_space.boundary))

    def __repr__(self) -> str:
        return f"World({self.name!r}, bounds={self.bounds}, surfaces={len(self._segments)})"


def point_segment_distance(px: np.ndarray, py: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Distance from each point ``(k,)`` to the nearest of the segments ``(n, 4)``: ``(k,) float64``."""
    ax, ay = seg[:, 0], seg[:, 1]
    ex, ey = seg[:, 2] - ax, seg[:, 3] - ay
    len2 = ex * ex + ey * ey
    wx = px[:, None] - ax[None, :]
    wy = py[:, None] - ay[None, :]
    t = np.clip((wx * ex + wy * ey) / len2, 0.0, 1.0)
    dx = wx - t * ex
    dy = wy - t * ey
    result: np.ndarray = np.sqrt((dx * dx + dy * dy).min(axis=1))
    return result


def from_rectangles(
    name: str,
    bounds: tuple[float, float, float, float],
    interior: tuple[float, float, float, float],
    solids: Iterable[BaseGeometry | tuple[float, float, float, float]],
    *,
    routes: Iterable[Sequence[Waypoint]] = (),
    material_regions: Sequence[tuple[BaseGeometry, str]] = (),
) -> World:
    """A world whose free space is the ``interior`` box minus ``solids`` (boxes or geometries)."""
    parts = [box(*s) if isinstance(s, tuple) else s for s in solids]
    outside = shapely.difference(box(*bounds), box(*interior))
    solid = shapely.union_all([outside, *parts])
    return World(name, bounds, solid, routes, material_regions)
