"""The sonar + IR fusion scenario: an office floor with doorways, dark and glass surfaces, walking people,
and a P3-DX with 16 sonars and 8 co-located IR rangers (docs/algorithms.md §8.4).

World ``fusion_office``: a 12 x 8 m floor, every coordinate offset by (0.013, 0.017) m so that no surface
lies on a 0.05/0.1 m cell boundary (docs/algorithms.md §2.3 pitfall). A 1.6 m corridor (y in [3.6, 5.2]) runs
west-east; three rooms south and three north open on it through doorways of 0.8-1.0 m in 0.15 m walls.
Materials: the corridor's north wall between the first two north doors is glass, the corridor's south wall
between the second and third south doors and the partition between south rooms 2 and 3 are dark, and a
dark cabinet stands in south room 3. Route 0 drives the corridor's centre line and enters every room
through its door (passing each doorway twice, the side sensors 0.25-0.4 m from the frames), follows the
room's walls 0.45 m off (wall following: the walls are within the IR's reach), and at the end returns
west along the corridor.

Sensors ``p3dx16_ir8()``, in config order: indices 0-15 are the P3-DX sonars (schemas.presets.p3dx16, in
its order); indices 16-23 are IR rangers (4 deg, 0.10-0.80 m), IR 16 + k on the mount of sonar
``IR_ON_SONARS[k]``: the sides and the 50 deg diagonals of both rings (sonars 0, 1, 6, 7 at yaw 90, 50,
-50, -90 and 8, 9, 14, 15 at -90, -130, 130, 90), the sensors that see door frames and walls close by.

People (``default_crowd``): five discs of 0.25 m, each walking slowly to and fro (and standing at the
ends) in a room or the corridor while the robot's first lap passes there; all gone by about 265 s.

Scoring masks (``scoring_masks``) on a ground-truth grid, and ``score_map`` (definitions there).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from shapely.geometry import box

from clients.sim.groundtruth import EXCLUDED, FREE, OCCUPIED, GroundTruth, ground_truth
from clients.sim.ir import IRModel, IRRing, visible_mask
from clients.sim.motion import MotionError
from clients.sim.people import PERSON_MATERIAL, Crowd, Person
from clients.sim.robot import ScanArrays, SimRobot
from clients.sim.sonar import SonarModel, mount_array, sensor_world_poses, simulate_ranges
from clients.sim.world import World, from_rectangles, point_segment_distance
from schemas.presets import p3dx16
from schemas.wire import SensorSpec

_OX, _OY = 0.013, 0.017
_T = 0.15  # wall thickness
CORRIDOR_Y = (3.6, 5.2)
ROUTE_Y = 4.4  # the corridor's centre line
# (centre x, width) of the doors in the corridor's south and north walls.
SOUTH_DOORS: tuple[tuple[float, float], ...] = ((2.0, 0.9), (6.2, 0.8), (10.3, 1.0))
NORTH_DOORS: tuple[tuple[float, float], ...] = ((2.4, 0.85), (6.0, 0.95), (9.8, 0.8))
IR_ON_SONARS: tuple[int, ...] = (0, 1, 6, 7, 8, 9, 14, 15)
IR_BEAM_DEG = 4.0
# The fusion scenarios' sonar hears the walls' concave corners and, within 2 m, their convex edges (door
# jambs, casings, leaves): the targets that narrow doorways in real sonar maps (clients/sim/sonar.py).
# 2 m is an engineering choice: edges are the weakest of the three targets (Leonard & Durrant-Whyte 1992).
FUSION_SONAR = SonarModel(corner_echo=True, edge_range_m=2.0)
IR_RANGE_M = (0.10, 0.80)


def _p(x: float, y: float) -> tuple[float, float]:
    return (round(x + _OX, 6), round(y + _OY, 6))


def _obox(x0: float, y0: float, x1: float, y1: float) -> shapely.Polygon:
    return box(x0 + _OX, y0 + _OY, x1 + _OX, y1 + _OY)


def _wall_x(y: float, x0: float, x1: float, doors: Sequence[tuple[float, float]]) -> list[shapely.Polygon]:
    """Horizontal wall (bottom face at y) from x0 to x1 with doors (centre, width)."""
    edges = [x0]
    for c, w in sorted(doors):
        edges += [c - w / 2, c + w / 2]
    edges.append(x1)
    return [_obox(a, y, b, y + _T) for a, b in zip(edges[::2], edges[1::2], strict=True)]


@dataclass(frozen=True)
class Door:
    """The opening of a doorway: the gap through the wall, ``(x0, y0, x1, y1)`` in metres."""

    rect: tuple[float, float, float, float]


# Interior x-extents of the rooms behind each door (the partitions are 0.15 m thick).
_SOUTH_ROOMS = ((0.3, 4.2), (4.35, 8.4), (8.55, 12.3))
_NORTH_ROOMS = ((0.3, 4.4), (4.55, 8.0), (8.15, 12.3))
LOOP_INSET_M = 0.45


def _room_loop(door_x: float, room: tuple[float, float], south: bool, inset: float) -> list[tuple[float, float]]:
    """Corridor -> through the door -> round the room ``inset`` from its walls -> back out."""
    cs, cn = CORRIDOR_Y
    y_near, y_far = (cs - _T - inset, 0.3 + inset) if south else (cn + _T + inset, 8.3 - inset)
    xw, xe = room[0] + inset, room[1] - inset
    return [(door_x, ROUTE_Y), (door_x, y_near), (xe, y_near), (xe, y_far), (xw, y_far), (xw, y_near),
            (door_x, y_near), (door_x, ROUTE_Y)]  # fmt: skip


def _route(inset: float = LOOP_INSET_M) -> tuple[tuple[float, float], ...]:
    doors = sorted([(c, r, True) for (c, _), r in zip(SOUTH_DOORS, _SOUTH_ROOMS, strict=True)]
                   + [(c, r, False) for (c, _), r in zip(NORTH_DOORS, _NORTH_ROOMS, strict=True)])  # fmt: skip
    pts: list[tuple[float, float]] = [(0.9, ROUTE_Y)]
    for c, room, south in doors:
        pts += _room_loop(c, room, south, inset)
    pts.append((11.6, ROUTE_Y))
    return tuple(_p(x, y) for x, y in pts)


@dataclass(frozen=True)
class FusionWorld:
    world: World
    doors: tuple[Door, ...]


def fusion_office() -> FusionWorld:
    x0, y0, x1, y1 = 0.3, 0.3, 12.3, 8.3
    cs, cn = CORRIDOR_Y
    walls: list[shapely.Polygon] = []
    walls += _wall_x(cs - _T, x0, x1, SOUTH_DOORS)
    walls += _wall_x(cn, x0, x1, NORTH_DOORS)
    walls += [_obox(4.2, y0, 4.2 + _T, cs - _T), _obox(8.4, y0, 8.4 + _T, cs - _T)]  # south partitions
    walls += [_obox(4.4, cn + _T, 4.4 + _T, y1), _obox(8.0, cn + _T, 8.0 + _T, y1)]  # north partitions
    cabinet = _obox(10.6, 1.5, 11.2, 2.1)
    pillar = shapely.Point(2.15 + _OX, 1.6 + _OY).buffer(0.2, quad_segs=4)
    glass = _obox(2.4 + 0.425, cn, 6.0 - 0.475, cn + _T)  # north corridor wall, doors 1-2
    dark_wall = _obox(6.2 + 0.4, cs - _T, 10.3 - 0.5, cs)  # south corridor wall, doors 2-3
    dark_partition = _obox(8.4, y0, 8.4 + _T, cs - _T)
    materials = [(glass, "glass"), (dark_wall, "dark"), (dark_partition, "dark"), (cabinet, "dark")]
    doors = tuple(Door((c - w / 2 + _OX, cs - _T + _OY, c + w / 2 + _OX, cs + _OY)) for c, w in SOUTH_DOORS)
    doors += tuple(Door((c - w / 2 + _OX, cn + _OY, c + w / 2 + _OX, cn + _T + _OY)) for c, w in NORTH_DOORS)
    world = from_rectangles(
        "fusion_office",
        bounds=(0.0, 0.0, 12.6 + _OX, 8.6 + _OY),
        interior=(x0 + _OX, y0 + _OY, x1 + _OX, y1 + _OY),
        solids=[*walls, cabinet, pillar],
        routes=(_route(),),
        material_regions=materials,
    )
    return FusionWorld(world, doors)


# (path, presence window s): people where and while route 0's first lap passes (rooms S1, N1, S2, N3, and
# the corridor between doors 2 and 3), all gone before the second lap comes by again at about 325 s.
_PEOPLE: tuple[tuple[tuple[tuple[float, float], ...], tuple[float, float]], ...] = (
    (((1.3, 2.4), (1.3, 1.3)), (5.0, 60.0)),  # south room 1, inside the robot's loop
    (((1.6, 6.8), (3.0, 6.8)), (40.0, 110.0)),  # north room 1
    (((5.6, 1.9), (7.0, 1.9)), (130.0, 200.0)),  # south room 2
    (((7.0, CORRIDOR_Y[0] + 0.32), (9.0, CORRIDOR_Y[0] + 0.32)), (140.0, 210.0)),  # corridor, south side
    (((9.5, 6.8), (10.9, 6.8)), (190.0, 260.0)),  # north room 3
)


def default_crowd(seed: int = 0) -> Crowd:
    """The five people of ``_PEOPLE``: windows jittered by +-5 s, speed 0.3-0.7 m/s and a 3-10 s stand at
    each end of the path drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    people = []
    for path, (t0, t1) in _PEOPLE:
        j0, j1, v, dwell = rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(0.3, 0.7), rng.uniform(3, 10)
        people.append(Person(tuple(_p(x, y) for x, y in path), t0 + j0, t1 + j1, float(v), 0.25, float(dwell)))
    return Crowd(people)


def p3dx16_ir8() -> list[dict[str, Any]]:
    """The 24 sensors of the fusion robot in wire form (order in the module docstring)."""
    sonars = p3dx16()
    irs = [
        {"kind": "ir", "mount": dict(sonars[k]["mount"]), "beam_width_deg": IR_BEAM_DEG,
         "min_range_m": IR_RANGE_M[0], "max_range_m": IR_RANGE_M[1]}
        for k in IR_ON_SONARS
    ]  # fmt: skip
    return sonars + irs


class FusionRobot(SimRobot):
    """A SimRobot whose scans carry sonar and IR ranges, with people merged into the ray casting.

    Sonar indices cast against every surface and person with the sonar model; IR indices with
    clients.sim.ir (blind to dark and glass). People are ghosts to the motion (no collisions). The IR
    noise has its own stream (the third child of the robot's SeedSequence), so the motion and sonar
    streams are those of a plain SimRobot with the same seed.

    ``sonar_cycle=k``: the sonars fire in turn, in banks of k in config order (the P3-DX's two rings of 8
    each fire one transducer per 40 ms, so ``rate_hz=25, sonar_cycle=8``): sonar j fires on scans whose
    seq = j (mod k), the others report no echo, which the halting model skips. The IR rangers read every
    scan. Every sonar is still cast and drawn for, so the streams do not depend on the cycle.
    """

    def __init__(
        self,
        robot_id: str,
        world: FusionWorld,
        route: Sequence[tuple[float, float]] | int = 0,
        sensors: Sequence[SensorSpec | dict[str, object]] | None = None,
        *,
        crowd: Crowd | None = None,
        ir_model: IRModel | None = None,
        sonar_model: SonarModel | None = None,
        sonar_cycle: int | None = None,
        **kw: Any,
    ) -> None:
        if sonar_cycle is not None and sonar_cycle < 1:
            msg = f"sonar_cycle must be >= 1, got {sonar_cycle}"
            raise ValueError(msg)
        specs = p3dx16_ir8() if sensors is None else sensors
        model = FUSION_SONAR if sonar_model is None else sonar_model
        super().__init__(robot_id, world.world, route, specs, sonar_model=model, **kw)
        self.fusion_world = world
        self.crowd = crowd or Crowd()
        kinds = np.array([s.kind for s in self.sensors])
        self.sonar_idx = np.flatnonzero(kinds == "sonar")
        self.ir_idx = np.flatnonzero(kinds == "ir")
        sonars = [self.sensors[i] for i in self.sonar_idx]
        self._sonar_mounts = mount_array(sonars)
        self._sonar_width = np.array([math.radians(s.beam_width_deg) for s in sonars])
        self._sonar_rmin = np.array([s.min_range_m for s in sonars])
        self._sonar_rmax = np.array([s.max_range_m for s in sonars])
        self.ir_ring = IRRing([self.sensors[i] for i in self.ir_idx], ir_model) if len(self.ir_idx) else None
        blind = self.ir_ring.model.blind_materials if self.ir_ring is not None else ()
        self._visible = visible_mask(self.world.materials, blind)
        self._person_visible = PERSON_MATERIAL not in blind
        self._ir_rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(self.seed).spawn(3)[2]))
        self.sonar_cycle = sonar_cycle

    def surfaces_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Segments ``(m, 4)`` of the world and the people present at ``t_s``, and their IR visibility."""
        people = self.crowd.segments_at(t_s)
        seg = np.vstack([self.world.segments, people]) if len(people) else self.world.segments
        vis = np.concatenate([self._visible, np.full(len(people), self._person_visible)])
        return seg, vis

    def _fire_raw(self) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        true = self.follower.true_pose
        seg, vis = self.surfaces_at(self.stamp_ns * 1e-9)
        ranges = np.full(len(self.sensors), np.nan)
        if len(self.sonar_idx):
            poses = sensor_world_poses(true, self._sonar_mounts)
            ranges[self.sonar_idx] = simulate_ranges(
                poses, seg, self._sonar_width, self._sonar_rmin, self._sonar_rmax,
                model=self.ring.model, rng=self._sonar_rng, vertices=self.world.vertices,
            )  # fmt: skip
            if self.sonar_cycle is not None:
                idle = np.arange(len(self.sonar_idx)) % self.sonar_cycle != self._seq % self.sonar_cycle
                ranges[self.sonar_idx[idle]] = np.nan
        if self.ir_ring is not None:
            ranges[self.ir_idx] = self.ir_ring.ranges(true, seg, vis, self._ir_rng)
        self.last_scan_true_pose = true
        out = (self.stamp_ns, self.follower.odom, true, ranges)
        self._seq += 1
        return out


@dataclass(frozen=True)
class FusionRun:
    world: FusionWorld
    robot: FusionRobot
    crowd: Crowd
    arrays: ScanArrays


def simulate_run(seed: int = 0, laps: float = 2.0, rate_hz: float = 10.0, crowd: Crowd | None = None) -> FusionRun:
    """The fusion scenario: route 0 of ``fusion_office`` for ``laps`` laps with perfect motion (the test
    is of the sensor models, not of pose error), people of ``default_crowd(seed)``; every firing until
    the robot stops."""
    people = default_crowd(seed) if crowd is None else crowd
    return simulate(fusion_office(), people, seed, laps=laps, rate_hz=rate_hz)


def simulate(
    fw: FusionWorld, crowd: Crowd, seed: int, *, laps: float, rate_hz: float = 10.0, route: int = 0,
    sonar_cycle: int | None = None, sonar_model: SonarModel | None = None,
) -> FusionRun:  # fmt: skip
    """Route ``route`` of ``fw`` for ``laps`` laps with perfect motion and ``crowd`` walking: every firing
    of a FusionRobot (``sonar_cycle``, ``sonar_model`` as there) until the robot stops."""
    robot = FusionRobot("fusion-00", fw, route, crowd=crowd, seed=seed, rate_hz=rate_hz, laps=laps,
                        motion_error=MotionError.none(), error_on="odom", sonar_cycle=sonar_cycle,
                        sonar_model=sonar_model)  # fmt: skip
    stamps, odom, true, ranges = [], [], [], []
    while not robot.stopped:
        robot._to_next_firing()
        s, o, t, r = robot._fire_raw()
        stamps.append(s)
        odom.append(o)
        true.append(t)
        ranges.append(r)
    arrays = ScanArrays(np.asarray(stamps, dtype=np.int64), np.asarray(odom), np.asarray(true),
                        np.asarray(ranges))  # fmt: skip
    return FusionRun(fw, robot, crowd, arrays)


# --- scoring ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FusionMasks:
    """Boolean ``(rows, cols)`` masks on a truth grid.

    ``doorway``: truth-free cells whose centre lies in a door opening. ``wall_band``: evaluated cells
    (truth 0 or 1) whose centre lies within ``band_m`` of a surface. ``blind_wall``: truth-occupied cells
    whose centre lies within s/sqrt(2) of a dark or glass surface.
    """

    doorway: np.ndarray
    wall_band: np.ndarray
    blind_wall: np.ndarray


def cell_centres(truth: GroundTruth) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = truth.grid.shape
    s = truth.resolution_m
    cx = truth.origin_x_m + (np.arange(cols) + 0.5) * s
    cy = truth.origin_y_m + (np.arange(rows) + 0.5) * s
    gx, gy = np.meshgrid(cx, cy)
    return gx, gy


def scoring_masks(fw: FusionWorld, truth: GroundTruth, band_m: float = 0.2) -> FusionMasks:
    gx, gy = cell_centres(truth)
    g = truth.grid
    doorway = np.zeros(g.shape, dtype=bool)
    for d in fw.doors:
        x0, y0, x1, y1 = d.rect
        doorway |= (gx >= x0) & (gx <= x1) & (gy >= y0) & (gy <= y1)
    doorway &= g == FREE
    near = shapely.contains_xy(fw.world.free_space.boundary.buffer(band_m), gx, gy)
    wall_band = (near | (g == OCCUPIED)) & (g != EXCLUDED)
    blind = np.isin(fw.world.materials, ["dark", "glass"])
    blind_wall = np.zeros(g.shape, dtype=bool)
    occ = np.flatnonzero(g == OCCUPIED)
    if blind.any() and occ.size:
        dist = point_segment_distance(gx.flat[occ], gy.flat[occ], fw.world.segments[blind])
        blind_wall.flat[occ[dist <= truth.resolution_m / math.sqrt(2.0)]] = True
    return FusionMasks(doorway, wall_band, blind_wall)


@dataclass(frozen=True)
class FusionScores:
    """State of a cell: predicted occupied iff p > occ_thresh, predicted free iff p < free_thresh.

    ``doorway_free_recall``: doorway cells predicted free / doorway cells. ``wall_precision``: truth-occupied
    among the predicted-occupied cells of the wall band. ``wall_recall``: predicted occupied among the
    truth-occupied cells of the band. ``blind_wall_recall``: the same on dark and glass walls only.
    """

    doorway_free_recall: float
    doorway_occupied: float
    wall_precision: float
    wall_recall: float
    blind_wall_recall: float


def _ratio(a: int, b: int) -> float:
    return 0.0 if b == 0 else a / b


def score_map(
    p: np.ndarray, truth: GroundTruth, masks: FusionMasks, occ_thresh: float = 0.65, free_thresh: float = 0.35
) -> FusionScores:
    """Scores (``FusionScores``) of a probability grid ``p`` aligned with ``truth``."""
    pred_occ = p > occ_thresh
    pred_free = p < free_thresh
    t_occ = truth.grid == OCCUPIED
    band = masks.wall_band
    return FusionScores(
        doorway_free_recall=_ratio(int((pred_free & masks.doorway).sum()), int(masks.doorway.sum())),
        doorway_occupied=_ratio(int((pred_occ & masks.doorway).sum()), int(masks.doorway.sum())),
        wall_precision=_ratio(int((pred_occ & band & t_occ).sum()), int((pred_occ & band).sum())),
        wall_recall=_ratio(int((pred_occ & band & t_occ).sum()), int((band & t_occ).sum())),
        blind_wall_recall=_ratio(int((pred_occ & masks.blind_wall).sum()), int(masks.blind_wall.sum())),
    )


def truth_grid(fw: FusionWorld, resolution_m: float = 0.05) -> GroundTruth:
    """Ground truth over the world's bounds, origin (0, 0) (a whole number of cells from the map origin)."""
    return ground_truth(fw.world, resolution_m, origin_xy_m=(0.0, 0.0))
