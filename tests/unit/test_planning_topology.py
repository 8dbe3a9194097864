"""Topological state graph (services/planning/topology.py): the free-depth kernel against its slow twin,
structure classes on synthetic occupancy, Eq. 14 and the smoothed estimate against hand computation, most
probable routes, and an office route discretised into states and turning actions."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from clients.sim.sonar import SonarRing
from clients.sim.worlds import get_world
from schemas.presets import PRESETS
from schemas.wire import SensorSpec
from services.planning.errors import NoPathError, PlanningRequestError
from services.planning.topology import (
    ACTIONS_DEG,
    ClassifierParams,
    DiscretiseParams,
    Structure,
    TopologyGraph,
    classify_depths,
    discretise_trajectory,
    free_depths,
    free_depths_from_sonar,
    grid_classifier,
    open_directions,
    rotate_open,
    state_id,
)

RES = 0.05
OCC, FREE = 3.0, -2.0


# -- slow twin -------------------------------------------------------------------------------------------------
def slow_depths(lo, origin, res, pose, thr, cap):  # noqa: PLR0917
    """Minimum over occupied cells of the ray's entry distance into the cell box (slab test), capped."""
    x, y, yaw = pose
    out = []
    occupied = list(zip(*np.nonzero(lo > thr), strict=True))
    for k in range(12):
        c, s = math.cos(yaw + math.radians(30 * k)), math.sin(yaw + math.radians(30 * k))
        best = cap
        for iy, ix in occupied:
            t0, t1 = 0.0, math.inf
            for o, d, a in ((x, c, origin[0] + ix * res), (y, s, origin[1] + iy * res)):
                if d == 0.0:
                    t0, t1 = (t0, t1) if a <= o < a + res else (1.0, 0.0)
                else:
                    ta, tb = (a - o) / d, (a + res - o) / d
                    t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
            if t0 <= t1:
                best = min(best, t0)
        out.append(best)
    return np.array(out)


def test_free_depths_match_slow_twin() -> None:
    rng = np.random.default_rng(3)
    origin = (-0.31, 0.17)
    lo = np.where(rng.random((40, 50)) < 0.04, OCC, FREE)
    thr = math.log(0.65 / 0.35)
    for _ in range(40):
        # Poses inside and outside the region (outside cells count as free).
        pose = (rng.uniform(-1.0, 3.5), rng.uniform(-0.5, 2.8), rng.uniform(-4.0, 4.0))
        got = free_depths(lo, *origin, RES, pose)
        np.testing.assert_allclose(got, slow_depths(lo, origin, RES, pose, thr, 2.0), atol=1e-9)


# -- classification --------------------------------------------------------------------------------------------
def _region(free_boxes: list[tuple[float, float, float, float]], half_m: float = 4.0) -> np.ndarray:
    """Log-odds region of [-half, half]^2 at 0.05 m: occupied except inside the free boxes (x0, y0, x1, y1)."""
    n = round(2 * half_m / RES)
    c = -half_m + (np.arange(n) + 0.5) * RES
    x, y = np.meshgrid(c, c)
    free = np.zeros_like(x, dtype=bool)
    for x0, y0, x1, y1 in free_boxes:
        free |= (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    return np.where(free, FREE, OCC)


def _classify(free_boxes, pose) -> Structure:
    return grid_classifier(_region(free_boxes), -4.0, -4.0, RES)(pose)


EW = (-4.0, -0.9, 4.0, 0.9)  # an east-west corridor 1.8 m wide
NS = (-0.9, -4.0, 0.9, 4.0)


@pytest.mark.parametrize(
    ("boxes", "pose", "expected"),
    [
        ([EW], (0.0, 0.0, 0.0), Structure.CORRIDOR),
        ([EW], (0.0, 0.0, math.pi / 2), Structure.CORRIDOR),  # across it: left and right open
        ([(-4.0, -0.9, 0.9, 0.9), (-0.9, -0.9, 0.9, 4.0)], (0.0, 0.0, 0.0), Structure.CORNER_LEFT),
        ([(-4.0, -0.9, 0.9, 0.9), (-0.9, -4.0, 0.9, 0.9)], (0.0, 0.0, 0.0), Structure.CORNER_RIGHT),
        ([EW, (-0.9, -0.9, 0.9, 4.0)], (0.0, 0.0, 0.0), Structure.T_JUNCTION),
        ([EW, NS], (0.0, 0.0, 0.3), Structure.CROSSING),
        ([(-4.0, -0.9, 0.9, 0.9)], (0.0, 0.0, 0.0), Structure.DEAD_END),
        ([(-4.0, -4.0, -0.075, 4.0), (0.075, -4.0, 4.0, 4.0), (-0.2, -0.5, 0.2, 0.5)], (0.0, 0.0, 0.0),
         Structure.DOOR),  # a 1 m gap in a 0.15 m wall
        ([(-3.5, -3.5, 3.5, 3.5)], (0.2, -0.3, 1.0), Structure.OPEN_ROOM),
    ],
)  # fmt: skip
def test_classification_of_synthetic_structures(boxes, pose, expected) -> None:
    assert _classify(boxes, pose) == expected


def test_rotation_of_the_open_pattern_matches_turning_on_the_grid() -> None:
    lo = _region([(-4.0, -0.9, 0.9, 0.9), (-0.9, -0.9, 0.9, 4.0)])
    base = open_directions(free_depths(lo, -4.0, -4.0, RES, (0.0, 0.0, 0.0)))
    for a in ACTIONS_DEG:
        turned = open_directions(free_depths(lo, -4.0, -4.0, RES, (0.0, 0.0, math.radians(a))))
        np.testing.assert_array_equal(rotate_open(base, a), turned)
    with pytest.raises(PlanningRequestError):
        rotate_open(base, 45)


def test_classification_from_the_sonar_ring_in_the_office_corridor() -> None:
    world = get_world("office")
    sensors = [SensorSpec.model_validate(d) for d in PRESETS["p3dx16"]]
    ring = SonarRing(world.segments, sensors)
    pose = np.array([15.013, 7.017, 0.0])  # main corridor, no door within 1.5 m
    depths = free_depths_from_sonar(ring.mounts, ring.ranges(pose), ring.max_range_m)
    assert classify_depths(depths) == Structure.CORRIDOR
    assert depths[3] == pytest.approx(0.983, abs=0.05) and depths[0] == 2.0  # wall 1 m to the left, open ahead
    turned = pose + np.array([0.0, 0.0, math.pi / 2])
    assert classify_depths(free_depths_from_sonar(ring.mounts, ring.ranges(turned), 5.0)) == Structure.CORRIDOR


def test_door_rule_uses_the_closed_arms_width() -> None:
    depths = np.full(12, 0.4)
    depths[[0, 6]] = 2.0
    assert classify_depths(depths) == Structure.DOOR
    depths[[3, 9]] = 0.7
    assert classify_depths(depths) == Structure.CORRIDOR
    assert classify_depths(depths, ClassifierParams(door_width_m=1.5)) == Structure.DOOR


# -- estimation ------------------------------------------------------------------------------------------------
def test_probabilities_are_the_pooled_mle_exactly() -> None:
    g = TopologyGraph()
    g.add_transition("r1", "A", 0, "B", count=2)
    g.add_transition("r2", "A", 0, "B")
    g.add_transition("r2", "A", 0, "C")
    g.add_transition("r1", "A", 30, "D", count=2)
    g.add_transition("r1", "B", -90, "A", count=5)
    assert g.counts("r1")[("A", 0, "B")] == 2 and g.counts()[("A", 0, "B")] == 3
    p = g.probabilities()
    assert p[("A", 0)] == {"B": 3 / 4, "C": 1 / 4}
    assert p[("A", 30)] == {"D": 1.0} and p[("B", -90)] == {"A": 1.0}
    assert ("A", 60) not in p  # unexplored: no estimate


def test_smoothed_estimate_over_candidate_successors() -> None:
    g = TopologyGraph()
    g.add_trajectory("r1", ["A", "B", "A", "B", "A", "B"], [0, -90, 0, -90, 0])
    g.add_transition("r2", "A", 0, "C")
    g.add_transition("r2", "A", 30, "D", count=2)
    p = g.probabilities(smoothing=0.5)
    # K_A = |{B, C, D}| = 3; N(A, 0) = 4 (B 3, C 1), N(A, 30) = 2 (D 2).
    assert p[("A", 0)] == pytest.approx({"B": 3.5 / 5.5, "C": 1.5 / 5.5, "D": 0.5 / 5.5}, rel=1e-15)
    assert p[("A", 30)] == pytest.approx({"B": 0.5 / 3.5, "C": 0.5 / 3.5, "D": 2.5 / 3.5}, rel=1e-15)
    assert p[("B", -90)] == {"A": 1.0}  # K_B = 1
    assert all(sum(row.values()) == pytest.approx(1.0) for row in p.values())
    with pytest.raises(PlanningRequestError):
        g.probabilities(smoothing=-1.0)


def _hand_graph() -> TopologyGraph:
    g = TopologyGraph()
    g.add_transition("r1", "S", 0, "A", count=10)  # P = 1
    g.add_transition("r1", "A", 30, "G", count=3)  # P = 0.3
    g.add_transition("r1", "A", 30, "S", count=7)
    g.add_transition("r2", "S", 90, "B", count=9)  # P = 0.9
    g.add_transition("r2", "S", 90, "S", count=1)
    g.add_transition("r2", "S", 60, "B", count=1)  # P = 0.5: a worse action for the same arc
    g.add_transition("r2", "S", 60, "A", count=1)
    g.add_transition("r1", "B", -90, "G", count=4)  # P = 1
    g.add_transition("r1", "G", 0, "H", count=1)
    return g


def test_route_is_the_most_probable_action_sequence() -> None:
    g = _hand_graph()
    assert g.route("S", ["G"]) == [(90, "B"), (-90, "G")]  # 0.9 beats 1 * 0.3
    assert g.route("S", {"A", "H"}) == [(0, "A")]
    assert g.route("G", ["G"]) == []
    assert g.route("S", ["G"], smoothing=0.5) == [(90, "B"), (-90, "G")]


def test_route_uses_observed_arcs_only_and_reports_unreachable_goals() -> None:
    g = _hand_graph()
    assert g.probabilities(0.5)[("B", -90)] == {"G": 1.0}
    assert g.probabilities(0.5)[("S", 0)]["B"] > 0  # smoothed mass on an unobserved arc ...
    assert g.route("S", ["B"], smoothing=0.5) == [(90, "B")]  # ... that route never takes
    with pytest.raises(NoPathError):
        g.route("H", ["S"])
    with pytest.raises(NoPathError):
        g.route("S", ["nowhere"])
    with pytest.raises(PlanningRequestError):
        g.route("nowhere", ["S"])
    with pytest.raises(PlanningRequestError):
        g.add_transition("r1", "S", 45, "A")


def test_to_dict_is_json_ready() -> None:
    g = TopologyGraph()
    g.add_trajectory("r1", ["corridor@1,2", "t_junction@2,2"], [0], positions=[[2.5, 4.5], [4.1, 4.9]])
    g.add_trajectory("r2", ["corridor@1,2", "t_junction@2,2"], [0], positions=[[3.5, 5.5], [4.3, 5.1]])
    d = json.loads(json.dumps(g.to_dict()))
    assert d["robots"] == {"r1": 1, "r2": 1} and d["actions_deg"] == list(ACTIONS_DEG)
    node = next(n for n in d["nodes"] if n["id"] == "corridor@1,2")
    assert node == {"id": "corridor@1,2", "structure": "corridor", "zone": [1, 2], "position": [3.0, 5.0],
                    "visits": 2}  # fmt: skip
    assert d["edges"] == [
        {"source": "corridor@1,2", "action_deg": 0, "target": "t_junction@2,2", "count": 2, "probability": 1.0}
    ]


# -- trajectories ----------------------------------------------------------------------------------------------
def _poses(waypoints, step_m=0.05, turn_deg=10.0) -> np.ndarray:
    """Straight segments at step_m, turning in place by turn_deg at each waypoint."""
    out = []
    yaw = math.atan2(waypoints[1][1] - waypoints[0][1], waypoints[1][0] - waypoints[0][0])
    for (x0, y0), (x1, y1) in itertools.pairwise(waypoints):
        head = math.atan2(y1 - y0, x1 - x0)
        turn = (head - yaw + math.pi) % (2 * math.pi) - math.pi
        out += [(x0, y0, yaw + math.copysign(math.radians(turn_deg) * k, turn))
                for k in range(1, int(abs(math.degrees(turn)) / turn_deg) + 1)]  # fmt: skip
        yaw = head
        n = max(1, round(math.hypot(x1 - x0, y1 - y0) / step_m))
        out += [(x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n, yaw) for k in range(n)]
    return np.array(out)


def test_discretise_places_nodes_at_class_changes_turns_and_max_distance() -> None:
    def classify(pose: np.ndarray) -> str:
        return "junction" if 2.9 <= pose[0] <= 3.6 and pose[1] < 0.5 else "corridor"

    poses = _poses([(0.0, 0.0), (3.2, 0.0), (3.2, 4.5)])  # east 3.2 m, left turn, north 4.5 m
    t = discretise_trajectory(poses, classify, DiscretiseParams(zone_m=None))
    # The turn comes one sample after the junction node, so it is that node's action.
    assert t.states == ["corridor", "junction", "corridor", "corridor"]
    assert t.actions_deg == [0, 90, 0]
    np.testing.assert_allclose(t.positions[1], (3.0, 0.0), atol=1e-9)  # the class change, on the 0.25 m samples
    np.testing.assert_allclose(t.positions[2], (3.2, 0.55), atol=1e-9)  # leaving the junction
    np.testing.assert_allclose(t.positions[3], (3.2, 3.55), atol=1e-9)  # 3 m without a change
    turn = discretise_trajectory(_poses([(0.0, 0.0), (2.0, 0.0), (2.0, 3.5)]), lambda q: "c")
    assert turn.states == ["c@0,0", "c@1,0", "c@1,1"] and turn.actions_deg == [0, 90]
    np.testing.assert_allclose(turn.positions[1], (2.0, 0.0), atol=1e-9)  # a node before the turn
    right = discretise_trajectory(_poses([(0.0, 0.0), (2.0, 0.0), (2.0 + 3.5 * 0.5, -3.5 * 0.866)]), lambda q: "c")
    assert right.actions_deg == [0, -60]
    flicker = discretise_trajectory(poses, lambda q: "x" if 1.0 <= q[0] < 1.2 else classify(q))
    assert [s.split("@")[0] for s in flicker.states] == [s for s in t.states]  # a 1-sample run is debounced
    uturn = discretise_trajectory(_poses([(0.0, 0.0), (2.0, 0.0), (-1.5, 0.0)]), lambda q: "c")
    assert uturn.actions_deg == [0, None]  # a 180 deg turn is no action of the set


def test_office_laps_build_a_graph_that_routes_back_along_observed_arcs() -> None:
    world = get_world("office")
    n = (round(world.bounds[2] / RES) + 1, round(world.bounds[3] / RES) + 1)
    cx, cy = (np.arange(n[0]) + 0.5) * RES, (np.arange(n[1]) + 0.5) * RES
    x, y = np.meshgrid(cx, cy)
    lo = np.where(world.is_free(x, y), FREE, OCC)  # the true map, as a well-converged certainty grid would hold
    classify = grid_classifier(lo, 0.0, 0.0, RES)
    loop = list(world.routes[1])
    g = TopologyGraph()
    for robot, laps in (("r1", 2), ("r2", 1)):
        traj = discretise_trajectory(_poses(loop * laps + loop[:1]), classify)
        assert g.add(robot, traj) == sum(a is not None for a in traj.actions_deg)
    first = discretise_trajectory(_poses([*loop, loop[0]]), classify)
    start, goal = first.states[0], first.states[len(first.states) // 2]
    assert {s.split("@")[0] for s in g.states} <= {str(s) for s in Structure}
    route = g.route(start, [goal])
    seen = g.counts()
    here = start
    for a, nxt in route:
        assert seen[(here, a, nxt)] > 0
        here = nxt
    assert here == goal
    assert state_id("corridor", (4.1, 7.2)) == "corridor@2,3"
