"""Simulator: ray casting against its slow twin, sonar behaviour, worlds, ground truth, motion, robots."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
import shapely
import shapely.affinity
from shapely.geometry import box

from clients.sim import sonar, sonar_kernels
from clients.sim.groundtruth import GroundTruth, ground_truth, rasterize
from clients.sim.motion import CovarianceMotionError, MotionError, RouteFollower, compose, wrap
from clients.sim.robot import SimRobot, SimStoppedError, fleet, generate_arrays
from clients.sim.sonar_kernels import (
    SOURCE_DIRECT,
    SOURCE_MIRROR_VERTEX,
    SOURCE_MULTIPATH,
    SOURCE_NONE,
    SOURCE_SPURIOUS,
    SOURCE_VERTEX,
)
from clients.sim.world import CORNER, EDGE, World, from_rectangles
from clients.sim.worlds import MIN1997_ROUTE, WORLDS, get_world
from schemas.presets import p3dx16
from schemas.wire import RobotConfig, Scan, SensorSpec
from services.mapper.pose import C_MOVE_REAL, C_TURN_REAL

ROOT = Path(__file__).resolve().parents[2]


# -- slow twins of the numba kernels ---------------------------------------------------------------
def slow_ray(ox: float, oy: float, ang: float, seg: np.ndarray, cos_min: float) -> float:
    d = np.array([math.cos(ang), math.sin(ang)])
    best, best_cos = math.inf, 1.0
    for x1, y1, x2, y2 in seg:
        e = np.array([x2 - x1, y2 - y1])
        # Solve o + t d = a + s e for (t, s).
        m = np.array([[d[0], -e[0]], [d[1], -e[1]]])
        if abs(np.linalg.det(m)) < 1e-14:
            continue
        t, s = np.linalg.solve(m, np.array([x1 - ox, y1 - oy]))
        if t > 1e-9 and -1e-12 <= s <= 1 + 1e-12 and t < best:
            n = np.array([-e[1], e[0]]) / np.linalg.norm(e)
            best, best_cos = t, abs(float(d @ n))
    return math.inf if best_cos < cos_min else best


def slow_beam(pose: np.ndarray, width_rad: float, n_rays: int, seg: np.ndarray, cos_min: float) -> float:
    offs = np.linspace(-width_rad / 2, width_rad / 2, n_rays) if n_rays > 1 else np.zeros(1)
    return min(slow_ray(pose[0], pose[1], pose[2] + o, seg, cos_min) for o in offs)


def random_segments(rng: np.random.Generator, m: int) -> np.ndarray:
    a = rng.uniform(-5, 5, (m, 2))
    ang = rng.uniform(0, 2 * math.pi, m)
    length = rng.uniform(0.2, 4, m)
    return np.hstack([a, a + length[:, None] * np.c_[np.cos(ang), np.sin(ang)]])


@pytest.mark.parametrize("max_incidence_deg", [None, 60.0, 30.0])
def test_cast_rays_matches_slow_twin(max_incidence_deg: float | None) -> None:
    rng = np.random.default_rng(7)
    seg = random_segments(rng, 40)
    origins = rng.uniform(-6, 6, (300, 2))
    angles = rng.uniform(-math.pi, math.pi, 300)
    fast = sonar.cast_rays(origins, angles, seg, max_incidence_deg)
    cos_min = -1.0 if max_incidence_deg is None else math.cos(math.radians(max_incidence_deg))
    slow = np.array([slow_ray(o[0], o[1], a, seg, cos_min) for o, a in zip(origins, angles, strict=True)])
    assert np.isfinite(fast).sum() > 30  # the comparison covers hits, not only misses
    np.testing.assert_array_equal(np.isinf(fast), np.isinf(slow))
    hit = np.isfinite(fast)
    np.testing.assert_allclose(fast[hit], slow[hit], rtol=1e-9, atol=1e-9)


def test_beam_kernel_matches_slow_twin() -> None:
    rng = np.random.default_rng(3)
    seg = random_segments(rng, 30)
    poses = np.c_[rng.uniform(-5, 5, (60, 2)), rng.uniform(-math.pi, math.pi, 60)]
    width = rng.choice([math.radians(30), math.radians(10), 0.0], 60)
    r_min, r_max = np.full(60, 0.0), np.full(60, 50.0)
    model = sonar.SonarModel(max_incidence_deg=60.0, noise=False)
    fast = sonar.simulate_ranges(poses, seg, width, r_min, r_max, model=model)
    for p, w, f in zip(poses, width, fast, strict=True):
        s = slow_beam(p, w, model.n_rays(math.degrees(w)), seg, 0.5)
        assert (math.isnan(f) and math.isinf(s)) or f == pytest.approx(s, abs=1e-9)


def slow_vertex_echo(  # noqa: PLR0917
    pose: np.ndarray, width_rad: float, verts: np.ndarray, seg: np.ndarray, edge_m: float, corner_m: float
) -> float:
    best = math.inf
    for vx, vy, kind in verts:
        d = math.hypot(vx - pose[0], vy - pose[1])
        off = abs(wrap(math.atan2(vy - pose[1], vx - pose[0]) - pose[2]))
        if d > (edge_m if kind == EDGE else corner_m) or off > width_rad / 2:
            continue
        ang = math.atan2(vy - pose[1], vx - pose[0])
        if slow_ray(pose[0], pose[1], ang, seg, -1.0) < d - 1e-6:  # something nearer on the line to it
            continue
        best = min(best, d)
    return best


def test_corner_and_edge_echoes_match_slow_twin() -> None:
    solids = [(2, 2, 3, 3), (0.5, 3.5, 1.5, 5.5), (5, 0.5, 5.2, 2.5)]  # a pillar, a cupboard, a fin
    world = from_rectangles("t", (0, 0, 8, 6), (0.5, 0.5, 7.5, 5.5), solids)
    rng = np.random.default_rng(11)
    xy = rng.uniform(0.6, 7.4, (1500, 2))
    xy = xy[world.is_free(xy[:, 0], xy[:, 1])][:600]
    poses = np.c_[xy, rng.uniform(-math.pi, math.pi, len(xy))]
    width, r_max = math.radians(30), 5.0
    model = sonar.SonarModel(max_incidence_deg=45.0, noise=False, corner_echo=True, edge_range_m=2.0)
    fast = sonar.simulate_ranges(poses, world.segments, width, 0.0, r_max, model=model, vertices=world.vertices)
    plain = sonar.simulate_ranges(poses, world.segments, width, 0.0, r_max,
                                  model=sonar.SonarModel(max_incidence_deg=45.0, noise=False))  # fmt: skip
    cos_min = math.cos(math.radians(45.0))
    n_vertex = 0
    for p, f, q in zip(poses, fast, plain, strict=True):
        rays = slow_beam(p, width, model.n_rays(30.0), world.segments, cos_min)
        vert = slow_vertex_echo(p, width, world.vertices, world.segments, 2.0, r_max * 1.1)
        s = min(rays, vert)
        s = math.nan if s > r_max else s
        assert (math.isnan(f) and math.isnan(s)) or f == pytest.approx(s, abs=1e-9)
        n_vertex += int(vert < rays and vert <= r_max)
        assert math.isnan(q) or math.isnan(f) or f <= q + 1e-12  # a point target only ever shortens a beam
    assert n_vertex >= 10  # the comparison covers beams a vertex decides


def test_world_vertices_are_edges_and_corners() -> None:
    world = from_rectangles("t", (0, 0, 10, 10), (1, 1, 9, 9), [(4, 4, 5, 5), (1, 6, 3, 9), (6, 1, 7, 2)])
    kinds = {(round(x, 6), round(y, 6)): int(k) for x, y, k in world.vertices}
    assert kinds[(4.0, 4.0)] == kinds[(5.0, 5.0)] == EDGE  # a pillar's corners jut into the room
    assert kinds[(3.0, 6.0)] == EDGE and kinds[(1.0, 6.0)] == CORNER and kinds[(3.0, 9.0)] == CORNER
    assert kinds[(1.0, 1.0)] == kinds[(9.0, 9.0)] == CORNER  # the room's own corners
    assert kinds[(6.0, 2.0)] == kinds[(7.0, 2.0)] == EDGE and kinds[(6.0, 1.0)] == CORNER
    assert (6.5, 1.0) not in kinds and len(kinds) == len(world.vertices)  # no collinear joins, no repeats


def test_an_edge_echoes_where_its_faces_are_specular_misses() -> None:
    # A wedge whose apex (2, 0) points at a sensor at (0.5, 0): its faces lie 80 deg or more off every ray
    # of the 30 deg cone that meets them, so as planes they are specular misses (75 deg), and the planes
    # answer from the room's far wall at x = 5. The apex is an edge: heard within edge_range_m.
    wedge = shapely.Polygon([(2.0, 0.0), (4.0, 0.35), (4.0, -0.35)])
    world = from_rectangles("wedge", (0, -3, 6, 3), (0.2, -2.8, 5, 2.8), [wedge])
    pose = np.array([[0.5, 0.0, 0.0]])

    def r(model: sonar.SonarModel) -> float:
        return float(sonar.simulate_ranges(pose, world.segments, math.radians(30), 0.15, 5.0, model=model,
                                           vertices=world.vertices)[0])  # fmt: skip

    planes = r(sonar.SonarModel(noise=False))
    assert 4.5 <= planes < 4.7
    assert r(sonar.SonarModel(noise=False, edge_range_m=2.0)) == pytest.approx(1.5, abs=1e-12)
    assert r(sonar.SonarModel(noise=False, edge_range_m=1.0)) == planes  # too far to hear
    # Turned 20 deg away, the apex is outside the cone; the room's corners too.
    turned = sonar.simulate_ranges(np.array([[0.5, 0.0, math.radians(20)]]), world.segments, math.radians(30), 0.15,
                                   5.0, model=sonar.SonarModel(noise=False, corner_echo=True, edge_range_m=2.0),
                                   vertices=world.vertices)  # fmt: skip
    assert float(turned[0]) > 1.6


def test_thirty_degree_beam_has_31_rays() -> None:
    assert sonar.SonarModel().n_rays(30.0) == 31
    assert sonar.SonarModel(ray_spacing_deg=0.5).n_rays(30.0) == 61


WALL = np.array([[2.0, -10.0, 2.0, 10.0]])  # a wall x = 2 facing a sensor at the origin


def _one(pose: tuple[float, float, float], **kw: object) -> float:
    model = sonar.SonarModel(**{"noise": False, **kw})  # type: ignore[arg-type]
    return float(sonar.simulate_ranges(np.array([pose]), WALL, math.radians(30), 0.15, 4.0, model=model)[0])


def test_facing_wall_returns_distance() -> None:
    assert _one((0.0, 0.0, 0.0)) == pytest.approx(2.0, abs=1e-12)
    assert _one((0.7, 0.3, 0.0)) == pytest.approx(1.3, abs=1e-12)
    # Tilted by 20 deg: the nearest ray in the cone is 5 deg off the normal.
    assert _one((0.0, 0.0, math.radians(20))) == pytest.approx(2.0 / math.cos(math.radians(5)), abs=1e-9)


def test_noisy_range_is_near_distance() -> None:
    rng = np.random.default_rng(0)
    poses = np.zeros((2000, 3))
    r = sonar.simulate_ranges(poses, WALL, math.radians(30), 0.15, 4.0, rng=rng)
    sigma = 0.01 * 2.0 + 0.005
    assert abs(r.mean() - 2.0) < 4 * sigma / math.sqrt(2000)
    assert r.std() == pytest.approx(sigma, rel=0.1)


def test_no_echo_beyond_max_range() -> None:
    assert math.isnan(_one((-2.5, 0.0, 0.0)))  # 4.5 m > 4 m
    assert _one((-1.9, 0.0, 0.0)) == pytest.approx(3.9)
    assert math.isnan(_one((0.0, 0.0, math.pi)))  # facing away: nothing at all


def test_below_min_range_clamps_or_drops() -> None:
    assert _one((1.9, 0.0, 0.0)) == pytest.approx(0.15)
    assert math.isnan(_one((1.9, 0.0, 0.0), below_min="none"))


def test_grazing_incidence_is_a_specular_miss() -> None:
    # Axis 80 deg from the wall normal: every ray of the cone meets the wall at 65-95 deg.
    grazing = (1.0, 0.0, math.radians(80))
    assert math.isnan(_one(grazing, max_incidence_deg=60.0))
    assert math.isfinite(_one(grazing, max_incidence_deg=None))
    # Axis 60 deg off: only the rays nearer the normal echo, so the range is that of the 45 deg ray...
    assert _one((0.0, 0.0, math.radians(60)), max_incidence_deg=60.0) == pytest.approx(
        2.0 / math.cos(math.radians(45))
    )
    # ...and with a 40 deg threshold the beam hears only rays at 45..40 deg: none of them.
    assert math.isnan(_one((0.0, 0.0, math.radians(60)), max_incidence_deg=40.0))


def test_specular_ray_does_not_see_through() -> None:
    seg = np.array([[1.0, -5.0, 1.0, 5.0], [3.0, -5.0, 3.0, 5.0]])
    d = sonar.cast_rays(np.zeros((1, 2)), np.array([math.radians(75)]), seg, max_incidence_deg=60.0)
    assert np.isinf(d[0])


def test_bad_segment_shape_is_refused() -> None:
    with pytest.raises(ValueError, match=r"\(m, 4\)"):
        sonar.cast_rays(np.zeros((1, 2)), np.zeros(1), np.zeros((3, 3)))


# -- real-like physics: multipath, spurious echoes, ranger noise (slow twins and exact geometry) -----------
def slow_first_hit(o: np.ndarray, d: np.ndarray, seg: np.ndarray, skip: int = -1) -> tuple[float, float, int]:
    """(t, |cos incidence|, index) of the first surface along the unit ray, other than ``skip``."""
    best, best_cos, best_k = math.inf, 1.0, -1
    for k, (x1, y1, x2, y2) in enumerate(seg):
        if k == skip:
            continue
        e = np.array([x2 - x1, y2 - y1])
        m = np.array([[d[0], -e[0]], [d[1], -e[1]]])
        if abs(np.linalg.det(m)) < 1e-14:
            continue
        t, s = np.linalg.solve(m, np.array([x1 - o[0], y1 - o[1]]))
        if t > 1e-9 and -1e-12 <= s <= 1 + 1e-12 and t < best:
            n = np.array([-e[1], e[0]]) / np.linalg.norm(e)
            best, best_cos, best_k = t, abs(float(d @ n)), k
    return best, best_cos, best_k


def slow_mirror(d: np.ndarray, seg_row: np.ndarray) -> np.ndarray:
    e = seg_row[2:] - seg_row[:2]
    n = np.array([-e[1], e[0]]) / np.linalg.norm(e)
    return d - 2.0 * (d @ n) * n


def slow_ray_echo(o: np.ndarray, ang: float, seg: np.ndarray, cos_min: float, bounces: int) -> tuple[float, int, int]:
    """(range, source, first surface if a specular miss else -1) by the module docstring's rules."""
    d = np.array([math.cos(ang), math.sin(ang)])
    t, c, k = slow_first_hit(o, d, seg)
    if math.isinf(t):
        return math.inf, SOURCE_NONE, -1
    if c >= cos_min:
        return t, SOURCE_DIRECT, -1
    first, path, p = k, t, o + t * d
    d = slow_mirror(d, seg[k])
    for _ in range(bounces):
        t, c, k2 = slow_first_hit(p, d, seg, skip=k)
        if math.isinf(t):
            break
        path += t
        if c >= cos_min:
            return path, SOURCE_MULTIPATH, first
        p, d, k = p + t * d, slow_mirror(d, seg[k2]), k2
    return math.inf, SOURCE_NONE, first


def slow_mirror_vertex(  # noqa: PLR0917
    pose: np.ndarray, width_rad: float, verts: np.ndarray, seg: np.ndarray, mirror: int, cos_min: float,
    edge_m: float, corner_m: float,
) -> float:  # fmt: skip
    """Nearest vertex heard through surface ``mirror``, by reflecting the vertex in the mirror's line."""
    a, e = seg[mirror, :2], seg[mirror, 2:] - seg[mirror, :2]
    n = np.array([-e[1], e[0]]) / np.linalg.norm(e)
    o = pose[:2]
    best = math.inf
    for vx, vy, kind in verts:
        v = np.array([vx, vy])
        h, h_o = (v - a) @ n, (o - a) @ n
        if h * h_o <= 1e-12:
            continue
        img = v - 2 * h * n
        d = float(np.linalg.norm(img - o))
        off = abs(wrap(math.atan2(img[1] - o[1], img[0] - o[0]) - pose[2]))
        if d > (edge_m if kind == EDGE else corner_m) or off > width_rad / 2:
            continue
        u = (img - o) / d
        t, c, k = slow_first_hit(o, u, seg)
        if k != mirror or t >= d or c >= cos_min:
            continue
        if slow_first_hit(o + t * u, slow_mirror(u, seg[mirror]), seg, skip=mirror)[0] < (d - t) * (1 - 1e-7) - 1e-9:
            continue
        best = min(best, d)
    return best


def slow_beam_echo(  # noqa: PLR0917
    pose: np.ndarray, width_rad: float, n_rays: int, seg: np.ndarray, cos_min: float, bounces: int,
    verts: np.ndarray, edge_m: float, corner_m: float,
) -> tuple[float, int]:  # fmt: skip
    offs = np.linspace(-width_rad / 2, width_rad / 2, n_rays)
    echoes = [slow_ray_echo(pose[:2], pose[2] + o, seg, cos_min, bounces) for o in offs]
    r, src = min(((e[0], e[1]) for e in echoes), key=lambda e: e[0])
    vert = slow_vertex_echo(pose, width_rad, verts, seg, edge_m, corner_m)
    if vert < r:
        r, src = vert, SOURCE_VERTEX
    for m in {e[2] for e in echoes if e[2] >= 0}:
        mv = slow_mirror_vertex(pose, width_rad, verts, seg, m, cos_min, edge_m, corner_m)
        if mv < r:
            r, src = mv, SOURCE_MIRROR_VERTEX
    return r, (SOURCE_NONE if math.isinf(r) else src)


@pytest.mark.parametrize(("max_incidence_deg", "bounces"), [(25.0, 1), (40.0, 1), (25.0, 2)])
def test_multipath_rays_match_slow_twin(max_incidence_deg: float, bounces: int) -> None:
    rng = np.random.default_rng(21)
    seg = random_segments(rng, 40)
    origins = rng.uniform(-6, 6, (400, 2))
    angles = rng.uniform(-math.pi, math.pi, 400)
    fast = sonar.cast_rays(origins, angles, seg, max_incidence_deg, bounces=bounces)
    plain = sonar.cast_rays(origins, angles, seg, max_incidence_deg)
    cos_min = math.cos(math.radians(max_incidence_deg))
    slow = np.array([slow_ray_echo(o, a, seg, cos_min, bounces)[0] for o, a in zip(origins, angles, strict=True)])
    np.testing.assert_array_equal(np.isinf(fast), np.isinf(slow))
    hit = np.isfinite(fast)
    np.testing.assert_allclose(fast[hit], slow[hit], rtol=1e-9, atol=1e-9)
    bounced = hit & np.isinf(plain)
    assert bounced.sum() >= 20  # the comparison covers multipath echoes, not only direct ones
    np.testing.assert_array_equal(fast[np.isfinite(plain)], plain[np.isfinite(plain)])  # direct echoes unchanged


def test_multipath_beams_and_mirrored_vertices_match_slow_twin() -> None:
    # Slanted solids (a rotated box, a wedge) make multipath common; rectangles give corners and edges.
    slanted = [shapely.affinity.rotate(box(2, 2, 3.4, 2.4), 35, origin=(2.7, 2.2)),
               shapely.Polygon([(5.0, 0.5), (7.5, 0.5), (7.5, 1.6)])]  # fmt: skip
    solids = [*slanted, (0.5, 3.5, 1.5, 5.5), (5, 3.5, 5.2, 5.5)]
    world = from_rectangles("t", (0, 0, 8, 6), (0.5, 0.5, 7.5, 5.5), solids)
    rng = np.random.default_rng(12)
    xy = rng.uniform(0.6, 7.4, (2000, 2))
    xy = xy[world.is_free(xy[:, 0], xy[:, 1])][:250]
    poses = np.c_[xy, rng.uniform(-math.pi, math.pi, len(xy))]
    width, r_max, lim = math.radians(30), 5.0, 25.0
    # 3 deg between rays (11 a beam) keeps the slow twin quick.
    model = sonar.SonarModel(ray_spacing_deg=3.0, max_incidence_deg=lim, noise=False, corner_echo=True,
                             edge_range_m=2.0, multipath=True)  # fmt: skip
    fast = sonar.simulate_echoes(poses, world.segments, width, 0.0, r_max, model=model, vertices=world.vertices)
    cos_min = math.cos(math.radians(lim))
    seen = {SOURCE_DIRECT: 0, SOURCE_VERTEX: 0, SOURCE_MULTIPATH: 0, SOURCE_MIRROR_VERTEX: 0}
    for p, f, fs in zip(poses, fast.ranges_m, fast.source, strict=True):
        r, src = slow_beam_echo(p, width, model.n_rays(30.0), world.segments, cos_min, 1, world.vertices, 2.0,
                                r_max * 1.1)  # fmt: skip
        if r > r_max:
            r, src = math.nan, SOURCE_NONE
        assert (math.isnan(f) and math.isnan(r)) or f == pytest.approx(r, abs=1e-9)
        assert fs == src
        if src in seen:
            seen[src] += 1
    assert min(seen[SOURCE_DIRECT], seen[SOURCE_VERTEX], seen[SOURCE_MULTIPATH]) >= 10, seen  # all kinds covered
    assert seen[SOURCE_MIRROR_VERTEX] >= 2, seen  # rarely the nearest: the next test checks them directly
    # Every surface as the mirror, whether a ray met it or not: the mirrored-vertex kernel alone.
    corner = r_max * 1.1
    n_heard = 0
    for p in poses[:150]:
        for m in range(len(world.segments)):
            f = sonar_kernels._mirror_vertex_echo(p[0], p[1], p[2], width / 2, world.vertices, world.segments, m,
                                                  cos_min, 2.0, corner, math.inf)  # fmt: skip
            s = slow_mirror_vertex(p, width, world.vertices, world.segments, m, cos_min, 2.0, corner)
            assert (math.isinf(f) and math.isinf(s)) or f == pytest.approx(s, abs=1e-9)
            n_heard += int(math.isfinite(f))
    assert n_heard >= 12


def test_corner_room_ray_returns_the_bounce_path() -> None:
    # Walls y = 1 and x = 2 meet in a corner at (2, 1). A ray from the origin at 30 deg meets y = 1 at 60 deg
    # incidence, 2 m away at (sqrt 3, 1), is mirrored to -30 deg, and meets x = 2 at 30 deg incidence.
    seg = np.array([[-5.0, 1.0, 2.0, 1.0], [2.0, -5.0, 2.0, 1.0]])
    d1, d2 = 2.0, (2.0 - math.sqrt(3.0)) / math.cos(math.radians(30))

    def cast(lim: float, bounces: int) -> float:
        return float(sonar.cast_rays(np.zeros((1, 2)), np.array([math.radians(30)]), seg, lim, bounces)[0])

    assert math.isinf(cast(40.0, 0))  # a specular miss without multipath
    assert cast(40.0, 1) == pytest.approx(d1 + d2, abs=1e-12)
    assert cast(40.0, 2) == pytest.approx(d1 + d2, abs=1e-12)
    assert math.isinf(cast(25.0, 1))  # x = 2 too is met beyond 25 deg: the ray leaves the corner
    assert cast(75.0, 1) == pytest.approx(d1, abs=1e-12)  # within 75 deg: the direct echo


def test_two_bounces_between_parallel_walls() -> None:
    # Parallel walls y = +-1 and an end wall x = 6. A ray at 20 deg from the x axis meets them at 70 deg
    # incidence, so it zig-zags; one bounce reaches y = -1 again beyond the limit, two reach x = 6.
    seg = np.array([[-1.0, 1.0, 6.0, 1.0], [-1.0, -1.0, 6.0, -1.0], [6.0, -1.0, 6.0, 1.0]])
    a = math.radians(20)
    legs = [1.0 / math.sin(a), 2.0 / math.sin(a)]  # to y = 1 at x = 2.75, then to y = -1 at x = 8.24 > 6
    to_end = (6.0 - 1.0 / math.tan(a)) / math.cos(a)  # from (2.747, 1) straight to x = 6
    r1 = float(sonar.cast_rays(np.zeros((1, 2)), np.array([a]), seg, 25.0, 1)[0])
    r2 = float(sonar.cast_rays(np.zeros((1, 2)), np.array([a]), seg, 25.0, 2)[0])
    assert to_end < legs[1]  # the mirrored ray meets the end wall before the other side wall
    assert r1 == pytest.approx(legs[0] + to_end, abs=1e-12) == r2


def test_a_vertex_is_heard_through_a_mirror() -> None:
    # A long smooth wall y = 1 and an edge V = (3, 0.4) below it. The beam from the origin along 28 deg spans
    # 13-43 deg: every ray meets the wall 47-77 deg off its normal (specular misses), and V, at 7.6 deg, is
    # outside the beam. V's image in the wall, (3, 1.6), is at 28.07 deg: heard through the mirror, at the
    # distance of the image, 3.4 m (2.125 m to the wall, 1.275 m on to V).
    seg = np.array([[-1.0, 1.0, 9.0, 1.0]])
    verts = np.array([[3.0, 0.4, float(EDGE)]])
    pose = np.array([[0.0, 0.0, math.radians(28.0)]])

    def echo(**kw: object) -> sonar.Echoes:
        model = sonar.SonarModel(max_incidence_deg=25.0, noise=False, edge_range_m=4.0, **kw)  # type: ignore[arg-type]
        return sonar.simulate_echoes(pose, seg, math.radians(30), 0.0, 5.0, model=model, vertices=verts)

    heard = echo(multipath=True)
    assert int(heard.source[0]) == SOURCE_MIRROR_VERTEX
    assert float(heard.ranges_m[0]) == pytest.approx(3.4, abs=1e-12)
    assert math.isnan(float(echo().ranges_m[0]))  # without multipath: nothing at all
    far = sonar.simulate_echoes(pose, seg, math.radians(30), 0.0, 5.0, vertices=verts,
                                model=sonar.SonarModel(max_incidence_deg=25.0, noise=False, edge_range_m=3.0,
                                                       multipath=True))  # fmt: skip
    assert math.isnan(float(far.ranges_m[0]))  # the image is beyond the edge's reach


def slow_finish(  # noqa: PLR0917
    r: np.ndarray, src: np.ndarray, weak: np.ndarray, r_min: float, r_max: float, model: sonar.SonarModel,
    z: np.ndarray, u: np.ndarray, scale: float,
) -> tuple[list[float], list[int]]:  # fmt: skip
    """finish_echoes reading by reading, with the draws ``z`` (n,) and ``u`` (2, n) given."""
    out, kinds = [], []
    g = model.ranger
    for i in range(len(r)):
        v, s = (float(r[i]) if math.isfinite(r[i]) else math.nan), int(src[i])
        if g is None:
            v += z[i] * (model.noise_frac * v + model.noise_floor_m)
        else:
            v = v * scale + g.late_max_m * weak[i] ** 2 + z[i] * g.jitter_m
        upper = v if v <= r_max else r_max
        if model.spurious_rate > 0 and u[0, i] < model.spurious_rate and upper > r_min:
            v, s = r_min + u[1, i] * (upper - r_min), SOURCE_SPURIOUS
        if g is not None:
            v = round(v * 1000.0) / 1000.0 if math.isfinite(v) else v
        if not v <= r_max:
            v = math.nan
        if v < r_min:
            v = r_min if model.below_min == "clamp" else math.nan
        out.append(v)
        kinds.append(SOURCE_NONE if math.isnan(v) else s)
    return out, kinds


@pytest.mark.parametrize("spurious_rate", [0.0, 0.3])
@pytest.mark.parametrize("ranger", [None, sonar.RangerNoise()])
def test_finish_echoes_matches_slow_twin(spurious_rate: float, ranger: sonar.RangerNoise | None) -> None:
    rng = np.random.default_rng(5)
    n = 2000
    r = rng.uniform(0.05, 5.5, n)
    r[rng.random(n) < 0.2] = math.inf
    src = np.where(np.isinf(r), SOURCE_NONE, rng.choice([SOURCE_DIRECT, SOURCE_VERTEX, SOURCE_MULTIPATH], n))
    weak = rng.random(n)
    model = sonar.SonarModel(spurious_rate=spurious_rate, ranger=ranger, below_min="none")
    fast = sonar.finish_echoes(r, src, weak, np.full(n, 0.15), np.full(n, 5.0), model, np.random.default_rng(1),
                               aux_rng=np.random.default_rng(2), sound_speed_scale=1.004)  # fmt: skip
    z = np.random.default_rng(1).standard_normal(n)
    u = np.random.default_rng(2).random((2, n))
    out, kinds = slow_finish(r, src, weak, 0.15, 5.0, model, z, u, 1.004)
    np.testing.assert_allclose(fast.ranges_m, out, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(fast.source, kinds)
    if spurious_rate:
        spur = fast.source == SOURCE_SPURIOUS
        assert spur.mean() == pytest.approx(spurious_rate, abs=0.04)
        assert (fast.ranges_m[spur] >= 0.15).all()
    if ranger is not None:
        ok = np.isfinite(fast.ranges_m)
        np.testing.assert_allclose(fast.ranges_m[ok] * 1000.0, np.round(fast.ranges_m[ok] * 1000.0), atol=1e-6)


def test_ranger_noise_figures() -> None:
    # A wall straight ahead 2 m away: the axis ray at normal incidence decides it, weakness 0, no late bias.
    g = sonar.RangerNoise()
    exact = sonar.SonarModel(noise=False, ranger=g)
    assert _one((0.0, 0.0, 0.0), ranger=g) == 2.0
    r = sonar.simulate_ranges(np.zeros((4000, 3)), WALL, math.radians(30), 0.15, 4.0,
                              model=sonar.SonarModel(ranger=g), rng=np.random.default_rng(3))  # fmt: skip
    assert r.std() == pytest.approx(g.jitter_m, rel=0.1) and abs(r.mean() - 2.0) < 3e-4
    # Turned 15 deg: the nearest ray is the beam's edge ray at normal incidence, full late bias.
    edge = sonar.simulate_echoes(np.array([[0.0, 0.0, math.radians(15)]]), WALL, math.radians(30), 0.15, 4.0,
                                 model=exact)  # fmt: skip
    assert float(edge.ranges_m[0]) == pytest.approx(2.0 + g.late_max_m, abs=1e-12)
    # The speed-of-sound error scales the range before the late bias is added.
    scaled = sonar.simulate_echoes(np.zeros((1, 3)), WALL, math.radians(30), 0.15, 4.0, model=exact,
                                   sound_speed_scale=1.01)  # fmt: skip
    assert float(scaled.ranges_m[0]) == pytest.approx(2.02, abs=1e-12)


def test_spurious_echoes_use_their_own_stream() -> None:
    # Common random numbers: the same seed with spurious echoes on changes only the readings it replaces,
    # and a higher rate replaces a superset of them.
    def run(rate: float) -> tuple[np.ndarray, np.ndarray]:
        model = sonar.SonarModel(spurious_rate=rate, ranger=sonar.RangerNoise(), max_incidence_deg=25.0)
        robot = SimRobot("s", "room", 0, "p3dx16", seed=4, sonar_model=model)
        ranges, src = [], []
        for _ in range(150):
            ranges.append([math.nan if v is None else v for v in robot.next_scan().ranges_m])
            assert robot.last_sources is not None
            src.append(robot.last_sources.copy())
        return np.asarray(ranges), np.asarray(src)

    r0, s0 = run(0.0)
    r1, s1 = run(0.05)
    r2, s2 = run(0.1)
    spur1, spur2 = s1 == SOURCE_SPURIOUS, s2 == SOURCE_SPURIOUS
    assert not (s0 == SOURCE_SPURIOUS).any() and 0.03 < spur1.mean() < 0.07
    assert (spur2 | ~spur1).all() and spur2.sum() > spur1.sum()
    np.testing.assert_array_equal(r0[~spur1], r1[~spur1])
    np.testing.assert_array_equal(r0[~spur2], r2[~spur2])
    assert (r1[spur1] < np.where(np.isnan(r0[spur1]), 5.0, r0[spur1])).all()  # a spurious echo is short


def test_sonar_model_checks_new_options() -> None:
    with pytest.raises(ValueError, match="multipath_bounces"):
        sonar.SonarModel(multipath=True, multipath_bounces=3)
    with pytest.raises(ValueError, match="spurious_rate"):
        sonar.SonarModel(spurious_rate=1.5)
    with pytest.raises(ValueError, match="RangerNoise"):
        sonar.RangerNoise(jitter_m=-0.001)
    with pytest.raises(ValueError, match="bounces"):
        sonar.cast_rays(np.zeros((1, 2)), np.zeros(1), WALL, 25.0, bounces=3)
    assert sonar.SonarModel(multipath_bounces=2).bounces == 0  # multipath off: no bounce whatever the count


# Aggregates of 40 firings of a SimRobot (route 1, seed 5) per world and sensor preset with the default
# SonarModel, recorded before the multipath, spurious and ranger options existed: (NaN readings, sum of
# the ranges, sum of index-weighted ranges). The defaults must keep every existing world's output.
_BASELINE = {
    ("room", "p3dx16"): (0, 1208.499064457339, 400661.1375529094),
    ("room", "ring24"): (125, 1170.4878800167771, 596612.3813741714),
    ("min1997_g1", "p3dx16"): (0, 1290.4265203956584, 425370.69124839635),
    ("min1997_g1", "ring24"): (129, 1265.4875637069356, 637389.8313413879),
    ("min1997_g2", "p3dx16"): (0, 1208.499064457339, 400661.1375529094),
    ("min1997_g2", "ring24"): (125, 1170.4878800167771, 596612.3813741714),
    ("office", "p3dx16"): (0, 1005.5093252616444, 313630.5540314276),
    ("office", "ring24"): (36, 1386.725873811256, 675049.4986187301),
}


@pytest.mark.parametrize(("world", "sensors"), sorted(_BASELINE))
def test_default_sonar_output_is_unchanged(world: str, sensors: str) -> None:
    r = generate_arrays(SimRobot("b", world, 1, sensors, seed=5), 40).ranges_m
    idx = np.arange(r.size).reshape(r.shape)
    n_nan, total, weighted = _BASELINE[(world, sensors)]
    assert int(np.isnan(r).sum()) == n_nan
    assert float(np.nansum(r)) == pytest.approx(total, rel=1e-12)
    assert float(np.nansum(r * idx)) == pytest.approx(weighted, rel=1e-12)


def test_point_target_output_is_unchanged() -> None:
    # The same check with corners and edges on (the fusion scenarios' kind of model).
    m = sonar.SonarModel(corner_echo=True, edge_range_m=2.0, max_incidence_deg=45.0)
    r = generate_arrays(SimRobot("b", "office", 0, "p3dx16", seed=9, sonar_model=m), 60).ranges_m
    idx = np.arange(r.size).reshape(r.shape)
    assert int(np.isnan(r).sum()) == 185
    assert float(np.nansum(r)) == pytest.approx(1078.6222251235897, rel=1e-12)
    assert float(np.nansum(r * idx)) == pytest.approx(587459.4246601944, rel=1e-12)


# -- worlds ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", WORLDS)
def test_routes_clear_of_surfaces(name: str) -> None:
    world = get_world(name)
    assert len(world.routes) >= 3
    assert len({r for r in world.routes}) == len(world.routes)
    for route in world.routes:
        assert world.route_clearance(route) >= 0.35
        xs, ys = np.array(route).T
        assert world.is_free(xs, ys).all()


@pytest.mark.parametrize("name", WORLDS)
def test_world_surfaces_bound_the_free_space(name: str) -> None:
    world = get_world(name)
    seg = world.segments
    assert seg.shape[1] == 4 and seg.dtype == np.float64
    assert len(world.materials) == len(seg) and set(world.materials) == {"wall"}
    total = float(np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]).sum())
    assert total == pytest.approx(world.free_space.boundary.length)


def test_room_is_g2_and_not_grid_aligned() -> None:
    room, g2 = get_world("room"), get_world("min1997_g2")
    np.testing.assert_array_equal(np.sort(room.segments, axis=0), np.sort(g2.segments, axis=0))
    for name, s in (("room", 0.25), ("office", 0.25), ("office", 0.1), ("office", 0.05)):
        seg = get_world(name).segments
        vertical, horizontal = seg[:, 0] == seg[:, 2], seg[:, 1] == seg[:, 3]
        faces = np.r_[seg[vertical, 0], seg[horizontal, 1]]
        assert faces.size > 10
        assert (np.abs(faces / s - np.round(faces / s)) > 1e-3).all(), (name, s)


def test_office_layout() -> None:
    w = get_world("office")
    x0, y0, x1, y1 = w.free_space.bounds
    assert 19.5 < x1 - x0 < 21 and 13.5 < y1 - y0 < 15
    assert w.is_free(5.0, 7.0) and w.is_free(9.9, 12.0)  # main and side corridor
    assert not w.is_free(5.0, 5.93)  # inside the wall south of the corridor
    assert w.is_free(2.513, 5.93)  # through a door


def test_world_is_free_and_clearance() -> None:
    w = get_world("min1997_g1")
    assert w.is_free(1.0, 1.0) and not w.is_free(3.5, 5.5) and not w.is_free(0.05, 5.0)
    assert w.clearance(1.0, 5.0) == pytest.approx(0.875)
    assert w.clearance(3.5, 5.5) == 0.0


def test_material_regions_tag_surfaces() -> None:
    glass = box(2.0, 2.0, 3.0, 3.0)
    w = from_rectangles("t", (0, 0, 5, 5), (0.1, 0.1, 4.9, 4.9), [glass], material_regions=[(glass, "glass")])
    assert list(w.materials).count("glass") == 4 and list(w.materials).count("wall") == 4


# -- ground truth ----------------------------------------------------------------------------------
@pytest.mark.parametrize(("name", "n_occ", "n_free"), [("min1997_g1", 178, 983), ("min1997_g2", 178, 929)])
def test_ground_truth_counts(name: str, n_occ: int, n_free: int) -> None:
    gt = rasterize(get_world(name), 0.25, (0.0, 0.0), (44, 28))
    assert gt.grid.shape == (44, 28) and gt.grid.dtype == np.int8
    assert (gt.n_occupied, gt.n_free, gt.n_excluded) == (n_occ, n_free, 28 * 44 - n_occ - n_free)


def test_ground_truth_default_extent_and_orientation() -> None:
    gt = rasterize(get_world("min1997_g1"), 0.25)
    assert gt.grid.shape == (44, 28)
    # Row = y: the corner block (x >= 5.625, y <= 1.375) is in the low rows, high columns.
    assert gt.grid[1, 26] == -1 and gt.grid[42, 26] == 0


def test_ground_truth_round_trips(tmp_path: Path) -> None:
    gt = ground_truth(get_world("office"), 0.1)
    back = GroundTruth.load_npy(gt.save_npy(tmp_path / "office")[0])
    np.testing.assert_array_equal(back.grid, gt.grid)
    assert (back.origin_x_m, back.origin_y_m, back.resolution_m, back.world) == (0.0, 0.0, 0.1, "office")
    pgm, yml = gt.save_pgm(tmp_path / "office_nav2")
    assert pgm.read_bytes().startswith(b"P5\n") and "mode: trinary" in yml.read_text()
    back2 = GroundTruth.load_pgm(yml)
    np.testing.assert_array_equal(back2.grid, gt.grid)
    assert back2.resolution_m == 0.1


def test_pgm_top_row_is_high_y(tmp_path: Path) -> None:
    grid = np.array([[1, 0], [-1, 0]], dtype=np.int8)
    pgm, _ = GroundTruth(grid, 0.0, 0.0, 1.0).save_pgm(tmp_path / "g")
    assert pgm.read_bytes()[-4:] == bytes([205, 254, 0, 254])


# -- motion ----------------------------------------------------------------------------------------
def test_compose_and_wrap() -> None:
    p = compose(np.array([1.0, 2.0, math.pi / 2]), np.array([1.0, 0.5, math.pi]))
    np.testing.assert_allclose(p, [0.5, 3.0, -math.pi / 2], atol=1e-12)
    assert wrap(math.pi) == math.pi and wrap(-math.pi) == math.pi
    assert wrap(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


def test_perfect_motion_follows_route_exactly() -> None:
    w = get_world("min1997_g1")
    rng = np.random.default_rng(1)
    f = RouteFollower(MIN1997_ROUTE, error=MotionError.none(), rng=rng, world=w, laps=2.5)
    poses = []
    while not f.finished:
        f.step(0.1)
        poses.append(f.true_pose)
        np.testing.assert_allclose(f.true_pose, f.odom, atol=1e-9)
    assert f.distance_m == pytest.approx(48.75)
    np.testing.assert_allclose(f.odom[:2], (5.0, 8.75), atol=1e-9)  # 2 laps + 3.25 + 6.5 m
    assert not f.collided


def test_error_makes_true_pose_drift_from_odometry() -> None:
    f = RouteFollower(MIN1997_ROUTE, rng=np.random.default_rng(1), laps=1.0)
    f.step(1e6)
    assert f.finished
    np.testing.assert_allclose(f.odom[:2], MIN1997_ROUTE[0], atol=1e-9)  # odometry: commanded loop
    assert np.hypot(*(f.true_pose - f.odom)[:2]) > 0.01


def test_error_on_odom_keeps_true_pose_on_route() -> None:
    f = RouteFollower(MIN1997_ROUTE, rng=np.random.default_rng(1), laps=1.0, error_on="odom")
    g = RouteFollower(MIN1997_ROUTE, rng=np.random.default_rng(1), laps=1.0)
    f.step(1e6)
    g.step(1e6)
    np.testing.assert_allclose(f.true_pose[:2], MIN1997_ROUTE[0], atol=1e-9)
    np.testing.assert_allclose(f.odom, g.true_pose, atol=1e-12)  # the same errors, on the other chain


def test_move_error_statistics() -> None:
    n, d = 400, 10.0
    ends = np.empty((n, 3))
    for i in range(n):
        f = RouteFollower([(0.0, 0.0), (d, 0.0)], rng=np.random.default_rng(i), max_distance_m=d)
        f.step(1e6)
        ends[i] = f.true_pose
    assert ends[:, 0].std() == pytest.approx(0.03 * d / 1.96, rel=0.15)
    assert ends[:, 1].std() == pytest.approx(0.02 * d / 1.96, rel=0.15)
    assert np.abs(ends[:, 2]).max() == 0.0


def test_turn_error_statistics() -> None:
    n = 400
    yaws = np.empty(n)
    for i in range(n):
        f = RouteFollower([(0.0, 0.0), (0.0, 5.0)], start_yaw_rad=0.0, rng=np.random.default_rng(i))
        f.step(math.pi / 2 / math.radians(60.0))  # exactly the turn's duration
        yaws[i] = f.true_pose[2]
        assert f.odom[2] == pytest.approx(math.pi / 2)
    assert yaws.std() == pytest.approx(0.02 * (math.pi / 2) / 1.96, rel=0.15)


def test_intermediate_true_poses_interpolate() -> None:
    f = RouteFollower([(0.0, 0.0), (4.0, 0.0)], rng=np.random.default_rng(5), speed_m_s=1.0)
    f.step(1.0)
    quarter = f.true_pose
    f.step(3.0)
    end = f.true_pose
    np.testing.assert_allclose(quarter[:2], end[:2] / 4, atol=1e-12)
    assert f.odom[0] == pytest.approx(4.0)


def test_robot_stops_instead_of_entering_a_wall() -> None:
    w = get_world("min1997_g1")
    f = RouteFollower([(1.0, 1.0), (1.0, 12.0)], error=MotionError.none(), world=w)
    f.step(100.0)
    assert f.collided and f.stopped
    assert w.is_free(*f.true_pose[:2])
    assert f.true_pose[1] > 10.8
    before = f.true_pose
    f.step(10.0)
    np.testing.assert_array_equal(f.true_pose, before)
    # With a body radius the side box (x <= 0.875 from y = 8.625) already stops it.
    g = RouteFollower([(1.0, 1.0), (1.0, 12.0)], error=MotionError.none(), world=w, collision_radius_m=0.3)
    g.step(100.0)
    assert g.collided and g.true_pose[1] == pytest.approx(8.625 - math.sqrt(0.3**2 - 0.125**2), abs=0.021)
    assert g.min_clearance_m >= 0.3


# -- robots ----------------------------------------------------------------------------------------
def test_config_and_scans_are_wire_messages() -> None:
    r = SimRobot("r1", "room", 0, "ring24", "lab", seed=3, start_stamp_ns=10**18)
    cfg = r.config()
    assert isinstance(cfg, RobotConfig) and len(cfg.sensors) == 24 and cfg.map_id == "lab"
    RobotConfig.model_validate_json(cfg.model_dump_json(by_alias=True))
    scans = r.scans(5)
    assert [s.seq for s in scans] == [0, 1, 2, 3, 4]
    assert [s.stamp_ns - 10**18 for s in scans] == [0, 10**8, 2 * 10**8, 3 * 10**8, 4 * 10**8]
    assert all(len(s.ranges_m) == 24 for s in scans)
    assert any(v is None for s in scans for v in s.ranges_m)  # 4 m range in a 6.6 x 10.6 m room
    assert all(v is None or 0.15 <= v <= 4.0 for s in scans for v in s.ranges_m)
    Scan.model_validate_json(scans[-1].model_dump_json(by_alias=True))
    assert scans[0].odom.x_m == 1.75 and scans[0].odom.y_m == 2.25


def test_explicit_sensor_list_and_p3dx() -> None:
    spec = SensorSpec.model_validate(
        {"kind": "sonar", "mount": {"x_m": 0.2, "y_m": 0.0, "yaw_deg": 0.0},
         "beam_width_deg": 30.0, "min_range_m": 0.15, "max_range_m": 5.0}
    )  # fmt: skip
    r = SimRobot("r2", "office", 1, [spec], seed=1)
    assert r.config().preset is None and len(r.next_scan().ranges_m) == 1
    assert len(SimRobot("r3", "office", 2, "p3dx16").next_scan().ranges_m) == 16


def test_step_emits_scans_at_rate() -> None:
    r = SimRobot("r1", "room", 1, seed=2, rate_hz=10)
    scans = r.step(1.0) + r.step(0.55) + r.step(0.05)
    assert [s.seq for s in scans] == list(range(17))  # t = 0.0 .. 1.6 s
    assert r.stamp_ns == 1_600_000_000


def test_same_seed_same_scans_and_crn() -> None:
    a = generate_arrays(SimRobot("a", "room", 0, seed=11), 200)
    b = generate_arrays(SimRobot("b", "room", 0, seed=11), 200)
    np.testing.assert_array_equal(a.ranges_m, b.ranges_m)
    np.testing.assert_array_equal(a.true_pose, b.true_pose)
    c = generate_arrays(SimRobot("c", "room", 0, seed=12), 200)
    assert not np.array_equal(a.true_pose, c.true_pose)
    # Common random numbers: other sensors and sonar model, same true path.
    quiet = sonar.SonarModel(noise=False)
    d = generate_arrays(SimRobot("d", "room", 0, "p3dx16", seed=11, sonar_model=quiet), 200)
    np.testing.assert_array_equal(a.true_pose, d.true_pose)
    # Error off changes the path but not the sonar noise stream.
    e = SimRobot("e", "room", 0, seed=11, motion_error=False)
    e_arr = generate_arrays(e, 200)
    np.testing.assert_allclose(e_arr.true_pose, e_arr.odom, atol=1e-9)
    np.testing.assert_allclose(e_arr.odom, a.odom, atol=1e-9)
    assert np.abs(a.true_pose - a.odom).max() > 1e-3


def test_distance_firing_reproduces_the_paper_run() -> None:
    paper = sonar.SonarModel(max_incidence_deg=None)
    r = SimRobot("p", "min1997_g2", 0, seed=0, fire_every_m=0.25, laps=2.5, sonar_model=paper)
    arr = generate_arrays(r, 196)  # 48.75 m / 0.25 m + the firing at the start
    steps = np.diff(arr.odom[:, :2], axis=0)
    np.testing.assert_allclose(np.hypot(*steps.T), 0.25, atol=1e-9)
    assert r.follower.finished and not r.collided
    assert np.isfinite(arr.ranges_m).mean() > 0.5
    with pytest.raises(SimStoppedError):
        r.next_scan()


def test_fleet_robots_drive_distinct_paths() -> None:
    robots = fleet("office", 6, seed=4)
    assert len({r.robot_id for r in robots}) == 6
    for _ in range(50):
        for r in robots:
            r.step(0.1)
    starts = {tuple(np.round(r.true_pose[:2], 3)) for r in robots}
    assert len(starts) == 6
    assert not any(r.collided for r in robots)


# -- Table 3 odometry and stop-and-go robots ---------------------------------------------------------
def test_table3_is_the_mappers_preset() -> None:
    err = CovarianceMotionError.table3()
    np.testing.assert_allclose(np.asarray(err.move_cov), C_MOVE_REAL, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(err.turn_cov), C_TURN_REAL, rtol=1e-12)


def test_covariance_motion_error_statistics() -> None:
    # A straight move of D draws N((D, 0, 0), D^2 C_move); a clockwise turn mirrors the turn error.
    err = CovarianceMotionError.table3()
    d, phi, n = 2.0, -math.pi / 2, 3000
    z = np.random.default_rng(0).standard_normal((n, 3))
    moves = np.array([err.move_delta(d, zi) for zi in z])
    turns = np.array([err.turn_delta(phi, zi) for zi in z])
    np.testing.assert_allclose(moves.mean(axis=0), [d, 0.0, 0.0], atol=0.01)
    mirror = np.diag([1.0, -1.0, -1.0])
    for sample, cov in ((moves, d * d * C_MOVE_REAL), (turns, phi * phi * mirror @ C_TURN_REAL @ mirror)):
        # Whitened by the expected covariance, the sample's covariance is the identity up to ~1/sqrt(n).
        w = np.linalg.inv(np.linalg.cholesky(cov))
        np.testing.assert_allclose(w @ np.cov(sample.T) @ w.T, np.eye(3), atol=0.08)
    assert turns[:, 2].mean() == pytest.approx(phi, abs=0.005)
    with pytest.raises(ValueError, match="semi-definite"):
        CovarianceMotionError(((1.0, 2.0, 0.0), (2.0, 1.0, 0.0), (0.0, 0.0, 1.0)), err.turn_cov)


def test_route_follower_with_table3_drifts_in_heading_on_straight_moves() -> None:
    f = RouteFollower([(0.0, 0.0), (3.0, 0.0)], error=CovarianceMotionError.table3(), rng=np.random.default_rng(2),
                      max_distance_m=3.0, error_on="odom")  # fmt: skip
    f.step(100.0)
    np.testing.assert_allclose(f.true_pose, [3.0, 0.0, 0.0], atol=1e-9)  # the robot drives its route
    assert abs(f.odom[2]) > 1e-3  # Table 1 has no heading error on a move; Table 3 does


def test_stop_and_go_robot_fires_where_it_stops() -> None:
    route = [(1.75, 2.25), (3.75, 2.25), (3.75, 4.0)]
    r = SimRobot("sg", "room", route, [SensorSpec.model_validate(p3dx16()[3])], seed=1, motion_error=False,
                 speed_m_s=0.5, laps=1.0)  # fmt: skip
    first = r.fire()
    r.drive(2.0, wait_s=1.5)
    second = r.fire()
    assert (first.seq, second.seq) == (0, 1)
    assert second.stamp_ns - first.stamp_ns == 4_000_000_000 + 1_500_000_000  # 2 m at 0.5 m/s, then 1.5 s
    np.testing.assert_allclose(r.true_pose[:2], (3.75, 2.25), atol=1e-9)
    with pytest.raises(ValueError, match=">= 0"):
        r.drive(-1.0)


def test_clients_never_import_services() -> None:
    pattern = re.compile(r"^\s*(import\s+services|from\s+services)\b", re.MULTILINE)
    files = list((ROOT / "clients").rglob("*.py"))
    assert files
    offenders = [str(p) for p in files if pattern.search(p.read_text())]
    assert offenders == []


def test_world_type_is_exported() -> None:
    assert isinstance(get_world("office"), World)
    with pytest.raises(ValueError, match="unknown world"):
        get_world("nowhere")


def test_each_simulator_run_names_its_robots_apart() -> None:
    import re

    from clients.fleet import run_robot_prefix

    prefixes = {run_robot_prefix() for _ in range(20)}
    assert len(prefixes) == 20 and all(re.fullmatch(r"sim-[0-9a-f]{6}-", p) for p in prefixes)
    assert run_robot_prefix("nav").startswith("nav-")
