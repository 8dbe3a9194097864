"""Global map as a state graph (docs/algorithms.md §9; [S3] 4.2, Eq. 14). Library code, no I/O.

States are classified local structures, optionally with a coarse zone against perceptual aliasing
(``"corridor@4,3"``: class, then the 2 m cell of the pose). Arcs are the 7 turning actions
(``ACTIONS_DEG``); their counts N(s, a, s') are kept per robot and pooled for estimation.

Classification (9.2, [ENG]): free depths d_m along 12 robot-relative directions 30 deg apart, counter-clockwise
from the heading, to the first cell with p > 0.65, capped at D_open = 2 m; open_m = d_m >= 0.75 D_open.
With the four arms front (0), left (3), back (6), right (9):

- door (checked first): 2 opposite arms open and the other two arms' depths add up to at most 1.2 m;
- open room: at least 9 of the 12 depths at the cap, nothing within D_open (the open_m test would call
  the middle of a 1.8 m crossing an open room: its 30 deg rays meet the corners at 1.8 m);
- crossing: 4 arms open; T-junction: 3;
- 2 opposite arms: corridor;
- 2 adjacent arms: corner_left if the left arm is one of them, else corner_right;
- at most 1 arm: dead end.

Trajectory discretisation (``discretise_trajectory``, [ENG] choices): the poses are sampled every 0.25 m
of path; each sample is classified; class runs shorter than 2 samples are merged into the run before
(debounce). A node starts the trajectory, and a new node is placed (1) where the debounced class changes,
(2) after 3 m without a change, (3) before a turn: at the sample before the heading differs by >= 20 deg
from the segment's departure heading. The action between two nodes is the heading change from the
arrival heading (the previous segment's departure heading) to the departure heading (the heading at the
sample after the node), rounded to 30 deg; a change beyond 105 deg is no action of the set and gives
None (no transition counted).

Estimation: MLE P = N(s, a, s') / N(s, a) (Eq. 14); smoothed (9.2) over the candidate successors only,
P = (N + alpha) / (N(s, a) + alpha K_s), K_s = states seen after any action in s; (s, a) with N(s, a) = 0
is unexplored and has no estimate. ``route`` uses arcs with N > 0 only, cost -ln P with the best action per
arc, Dijkstra (ties: fewer steps, then the states' order).
"""

from __future__ import annotations

import heapq
import math
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.planning import kernels_topology as kt
from services.planning.errors import NoPathError, PlanningRequestError

ACTIONS_DEG: tuple[int, ...] = (-90, -60, -30, 0, 30, 60, 90)
N_DIRECTIONS = 12
DIRECTION_DEG = 30.0
SCHEMA = "sonarmap.topology/1"


class Structure(StrEnum):
    CORRIDOR = "corridor"
    CORNER_LEFT = "corner_left"
    CORNER_RIGHT = "corner_right"
    T_JUNCTION = "t_junction"
    CROSSING = "crossing"
    DEAD_END = "dead_end"
    DOOR = "door"
    OPEN_ROOM = "open_room"


@dataclass(frozen=True)
class ClassifierParams:
    p_occ: float = 0.65
    d_open_m: float = 2.0
    open_frac: float = 0.75
    door_width_m: float = 1.2
    open_room_min: int = 9
    sonar_tolerance_deg: float = 15.0


@dataclass(frozen=True)
class DiscretiseParams:
    sample_m: float = 0.25
    max_segment_m: float = 3.0
    persist_samples: int = 2
    turn_split_deg: float = 20.0
    max_turn_deg: float = 105.0
    zone_m: float | None = 2.0


@dataclass(frozen=True)
class Trajectory:
    """Nodes of one robot's path: states ``(k,)``, positions ``(k, 2)``, actions ``(k - 1,)`` (None: none of the 7)."""

    states: list[str]
    positions: NDArray[np.float64]
    actions_deg: list[int | None]


def _directions_rad(yaw_rad: float) -> NDArray[np.float64]:
    out: NDArray[np.float64] = yaw_rad + np.radians(DIRECTION_DEG * np.arange(N_DIRECTIONS))
    return out


def free_depths(
    logodds: ArrayLike, origin_x_m: float, origin_y_m: float, resolution_m: float, pose: ArrayLike, *,
    params: ClassifierParams | None = None,
) -> NDArray[np.float64]:
    """Depths ``(12,) float64`` (m) from the pose to the first cell with p > p_occ; cells outside count as free."""
    p = params or ClassifierParams()
    lo = np.ascontiguousarray(logodds, dtype=np.float64)
    pv = np.asarray(pose, dtype=np.float64).reshape(-1)
    if lo.ndim != 2 or pv.shape != (3,) or not np.isfinite(pv).all() or not resolution_m > 0:
        msg = f"need a 2-D region, a finite (x, y, yaw) pose and resolution > 0; got {lo.shape}, {pv!r}"
        raise PlanningRequestError(msg)
    lo = np.nan_to_num(lo, nan=0.0)  # unknown is the prior
    thr = math.log(p.p_occ / (1.0 - p.p_occ))
    result: NDArray[np.float64] = kt._free_depths(
        lo, float(origin_x_m), float(origin_y_m), float(resolution_m), pv[0], pv[1], _directions_rad(pv[2]), thr,
        p.d_open_m,
    )  # fmt: skip
    return result


def free_depths_from_sonar(
    mounts: ArrayLike, ranges_m: ArrayLike, max_range_m: ArrayLike, params: ClassifierParams | None = None
) -> NDArray[np.float64]:
    """Depths ``(12,)`` straight from one ring firing: mounts ``(k, 3)`` robot frame, ranges ``(k,)`` NaN = none.

    A reading's depth from the robot centre is r + (mount position projected on its axis); a no-echo gives
    D_open. Direction m takes the minimum over sensors whose axis lies within the tolerance (15 deg), or the
    nearest sensor if none does. All depths are capped at D_open.
    """
    p = params or ClassifierParams()
    mt = np.asarray(mounts, dtype=np.float64)
    r = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
    if mt.ndim != 2 or mt.shape[1] != 3 or mt.shape[0] == 0 or r.shape != (mt.shape[0],):
        msg = f"need mounts (k, 3) and ranges (k,), got {mt.shape}, {r.shape}"
        raise PlanningRequestError(msg)
    rmax = np.broadcast_to(np.asarray(max_range_m, dtype=np.float64), r.shape)
    echo = np.isfinite(r) & (r < rmax)
    axis = r + mt[:, 0] * np.cos(mt[:, 2]) + mt[:, 1] * np.sin(mt[:, 2])
    depth = np.where(echo, np.minimum(axis, p.d_open_m), p.d_open_m)
    out = np.empty(N_DIRECTIONS)
    for m in range(N_DIRECTIONS):
        off = np.abs(np.remainder(mt[:, 2] - math.radians(DIRECTION_DEG * m) + math.pi, 2 * math.pi) - math.pi)
        near = off <= math.radians(p.sonar_tolerance_deg)
        out[m] = depth[near].min() if near.any() else depth[int(np.argmin(off))]
    return out


def open_directions(depths: ArrayLike, params: ClassifierParams | None = None) -> NDArray[np.bool_]:
    p = params or ClassifierParams()
    d = np.asarray(depths, dtype=np.float64)
    if d.shape != (N_DIRECTIONS,):
        msg = f"depths must be ({N_DIRECTIONS},), got {d.shape}"
        raise PlanningRequestError(msg)
    result: NDArray[np.bool_] = d >= p.open_frac * p.d_open_m
    return result


def rotate_open(open_dirs: ArrayLike, action_deg: int) -> NDArray[np.bool_]:
    """The open pattern seen after turning ``action_deg`` (+ = counter-clockwise): open'_k = open_(k + m) mod 12."""
    m = _check_action(action_deg) // round(DIRECTION_DEG)
    result: NDArray[np.bool_] = np.roll(np.asarray(open_dirs, dtype=bool), -m)
    return result


def classify_depths(depths: ArrayLike, params: ClassifierParams | None = None) -> Structure:
    """The structure class of 12 free depths (rules in the module docstring)."""
    p = params or ClassifierParams()
    d = np.asarray(depths, dtype=np.float64)
    o = open_directions(d, p)
    front, left, back, right = (bool(o[k]) for k in (0, 3, 6, 9))
    arms = front + left + back + right
    # A door first: in a thin wall the diagonals see through the gap, which would make it an open room.
    if arms == 2 and ((front and back and d[3] + d[9] <= p.door_width_m)
                      or (left and right and d[0] + d[6] <= p.door_width_m)):  # fmt: skip
        return Structure.DOOR
    if int((d >= p.d_open_m).sum()) >= p.open_room_min:
        return Structure.OPEN_ROOM
    if arms == 4:
        return Structure.CROSSING
    if arms == 3:
        return Structure.T_JUNCTION
    if arms == 2:
        if (front and back) or (left and right):
            return Structure.CORRIDOR
        return Structure.CORNER_LEFT if left else Structure.CORNER_RIGHT
    return Structure.DEAD_END


def grid_classifier(
    logodds: ArrayLike, origin_x_m: float, origin_y_m: float, resolution_m: float,
    params: ClassifierParams | None = None,
) -> Callable[[ArrayLike], Structure]:
    """``classify(pose)`` on a fixed map region (for ``discretise_trajectory``)."""
    lo = np.ascontiguousarray(logodds, dtype=np.float64)

    def classify(pose: ArrayLike) -> Structure:
        return classify_depths(free_depths(lo, origin_x_m, origin_y_m, resolution_m, pose, params=params), params)

    return classify


def state_id(structure: str, xy: ArrayLike | None = None, zone_m: float | None = 2.0) -> str:
    """``"class"`` or, with a position and a zone size, ``"class@zx,zy"`` (zone = floor(xy / zone_m))."""
    if xy is None or zone_m is None:
        return str(structure)
    x, y = (float(v) for v in np.asarray(xy, dtype=np.float64).reshape(2))
    return f"{structure}@{math.floor(x / zone_m)},{math.floor(y / zone_m)}"


def _check_action(action_deg: int) -> int:
    if action_deg not in ACTIONS_DEG:
        msg = f"action {action_deg!r} is not one of the turning actions {ACTIONS_DEG}"
        raise PlanningRequestError(msg)
    return int(action_deg)


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _debounced(classes: list[str], persist: int) -> list[str]:
    out = list(classes)
    i = 0
    while i < len(out):
        j = i
        while j < len(classes) and classes[j] == classes[i]:
            j += 1
        if i > 0 and j - i < persist:
            out[i:j] = [out[i - 1]] * (j - i)
        i = j
    return out


def discretise_trajectory(
    poses: ArrayLike, classify: Callable[[NDArray[np.float64]], str], params: DiscretiseParams | None = None
) -> Trajectory:
    """Nodes and turning actions of a pose sequence ``(n, 3)`` (rules in the module docstring)."""
    p = params or DiscretiseParams()
    pv = np.asarray(poses, dtype=np.float64)
    if pv.ndim != 2 or pv.shape[1] != 3 or pv.shape[0] == 0 or not np.isfinite(pv).all():
        msg = f"poses must be a finite non-empty (n, 3) array, got {pv.shape}"
        raise PlanningRequestError(msg)
    path = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(pv[:, 0]), np.diff(pv[:, 1])))])
    eps = 1e-9  # path lengths are sums of steps: 5 x 0.05 m must count as 0.25 m
    picks = [0]
    for i in range(1, len(pv)):
        if path[i] - path[picks[-1]] >= p.sample_m - eps:
            picks.append(i)
    sp = pv[picks]
    along = path[picks]
    cls = _debounced([str(classify(q)) for q in sp], p.persist_samples)
    yaw = np.degrees(sp[:, 2])
    nodes = [0]
    for i in range(1, len(sp)):
        last = nodes[-1]
        if i >= last + 2 and abs(_wrap_deg(yaw[i] - yaw[last + 1])) >= p.turn_split_deg:
            nodes.append(i - 1)
        if cls[i] != cls[nodes[-1]] or along[i] - along[nodes[-1]] >= p.max_segment_m - eps:
            nodes.append(i)
    actions: list[int | None] = []
    arrival = yaw[0]
    for a in nodes[:-1]:
        turn = _wrap_deg(yaw[a + 1] - arrival)
        actions.append(None if abs(turn) > p.max_turn_deg else int(DIRECTION_DEG * round(turn / DIRECTION_DEG)))
        arrival = yaw[a + 1]
    states = [state_id(cls[k], sp[k, :2], p.zone_m) for k in nodes]
    return Trajectory(states, np.ascontiguousarray(sp[nodes, :2]), actions)


Key = tuple[str, int]


class TopologyGraph:
    """Transition counts per robot, pooled into the fleet's estimate of P(s' | s, a)."""

    def __init__(self) -> None:
        self._counts: dict[str, Counter[tuple[str, int, str]]] = defaultdict(Counter)
        self._pos: dict[str, list[float]] = {}

    def add_transition(self, robot_id: str, s: str, a: int, s2: str, count: int = 1) -> None:
        _check_action(a)
        if not (isinstance(count, int) and count >= 1):
            msg = f"count must be a positive integer, got {count!r}"
            raise PlanningRequestError(msg)
        self._counts[robot_id][(str(s), int(a), str(s2))] += count

    def note_position(self, s: str, xy: ArrayLike) -> None:
        """Add one observed position of state ``s``; ``to_dict`` reports the mean."""
        x, y = (float(v) for v in np.asarray(xy, dtype=np.float64).reshape(2))
        acc = self._pos.setdefault(s, [0.0, 0.0, 0.0])
        acc[0] += x
        acc[1] += y
        acc[2] += 1.0

    def add_trajectory(
        self, robot_id: str, states: Sequence[str], actions: Sequence[int | None], positions: ArrayLike | None = None
    ) -> int:
        """Count (states[i], actions[i], states[i + 1]); None actions are skipped. Returns the transitions added."""
        if len(actions) != max(0, len(states) - 1):
            msg = f"{len(states)} states need {max(0, len(states) - 1)} actions, got {len(actions)}"
            raise PlanningRequestError(msg)
        for a in actions:
            if a is not None:
                _check_action(a)
        if positions is not None:
            xy = np.asarray(positions, dtype=np.float64)
            if xy.shape != (len(states), 2):
                msg = f"positions must be ({len(states)}, 2), got {xy.shape}"
                raise PlanningRequestError(msg)
            for s, q in zip(states, xy, strict=True):
                self.note_position(s, q)
        added = 0
        for s, a, s2 in zip(states[:-1], actions, states[1:], strict=True):
            if a is not None:
                self.add_transition(robot_id, s, a, s2)
                added += 1
        return added

    def add(self, robot_id: str, trajectory: Trajectory) -> int:
        return self.add_trajectory(robot_id, trajectory.states, trajectory.actions_deg, trajectory.positions)

    @property
    def robots(self) -> list[str]:
        return sorted(self._counts)

    def counts(self, robot_id: str | None = None) -> Counter[tuple[str, int, str]]:
        """N(s, a, s') of one robot, or pooled over all robots (counts are additive)."""
        if robot_id is not None:
            return Counter(self._counts.get(robot_id, {}))
        pooled: Counter[tuple[str, int, str]] = Counter()
        for c in self._counts.values():
            pooled.update(c)
        return pooled

    @property
    def states(self) -> list[str]:
        seen = {s for (s, _, s2) in self.counts() for s in (s, s2)} | set(self._pos)
        return sorted(seen)

    def probabilities(self, smoothing: float = 0.0) -> dict[Key, dict[str, float]]:
        """P(s' | s, a) for every explored (s, a): MLE, or smoothed over s's candidate successors."""
        if not (math.isfinite(smoothing) and smoothing >= 0):
            msg = f"smoothing must be finite and >= 0, got {smoothing}"
            raise PlanningRequestError(msg)
        n_sa: dict[Key, Counter[str]] = defaultdict(Counter)
        succ: dict[str, set[str]] = defaultdict(set)
        for (s, a, s2), n in self.counts().items():
            n_sa[(s, a)][s2] += n
            succ[s].add(s2)
        out: dict[Key, dict[str, float]] = {}
        for (s, a), row in sorted(n_sa.items()):
            total = sum(row.values())
            cands = sorted(succ[s]) if smoothing > 0 else sorted(row)
            denom = total + smoothing * len(cands)
            out[(s, a)] = {s2: (row.get(s2, 0) + smoothing) / denom for s2 in cands}
        return out

    def _arcs(self, smoothing: float) -> dict[str, list[tuple[float, int, str]]]:
        """Per state: (cost -ln P, best action, successor) over arcs with N > 0."""
        probs = self.probabilities(smoothing)
        seen = self.counts()
        best: dict[tuple[str, str], tuple[float, int]] = {}
        for (s, a), row in probs.items():
            for s2, pr in row.items():
                if seen.get((s, a, s2), 0) > 0:
                    cur = best.get((s, s2))
                    if cur is None or (-pr, abs(a), a) < (-cur[0], abs(cur[1]), cur[1]):
                        best[(s, s2)] = (pr, a)
        arcs: dict[str, list[tuple[float, int, str]]] = defaultdict(list)
        for (s, s2), (pr, a) in sorted(best.items()):
            arcs[s].append((max(0.0, -math.log(pr)), a, s2))
        return arcs

    def route(self, start_state: str, goal_states: Iterable[str], smoothing: float = 0.0) -> list[tuple[int, str]]:
        """Most probable action sequence [(action_deg, next_state), ...] from start to any goal ([] if there)."""
        goals = set(goal_states)
        if not goals:
            msg = "route needs at least one goal state"
            raise PlanningRequestError(msg)
        if start_state not in self.states:
            msg = f"unknown start state {start_state!r}"
            raise PlanningRequestError(msg)
        arcs = self._arcs(smoothing)
        best: dict[str, tuple[float, int]] = {start_state: (0.0, 0)}
        back: dict[str, tuple[str, int]] = {}
        heap: list[tuple[float, int, str]] = [(0.0, 0, start_state)]
        done: set[str] = set()
        while heap:
            cost, hops, s = heapq.heappop(heap)
            if s in done:
                continue
            done.add(s)
            if s in goals:
                path: list[tuple[int, str]] = []
                while s != start_state:
                    prev, a = back[s]
                    path.append((a, s))
                    s = prev
                return path[::-1]
            for c, a, s2 in arcs.get(s, []):
                cand = (cost + c, hops + 1)
                if s2 not in done and cand < best.get(s2, (math.inf, 0)):
                    best[s2] = cand
                    back[s2] = (s, a)
                    heapq.heappush(heap, (*cand, s2))
        msg = f"no observed route from {start_state!r} to any of {sorted(goals)}"
        raise NoPathError(msg, expansions=len(done))

    def to_dict(self, smoothing: float = 0.0) -> dict[str, Any]:
        """JSON-ready graph: nodes (structure, zone, mean position, visits), edges (action, count, probability).

        Edges are the observed arcs (N > 0) with the pooled count and the (smoothed) probability;
        ``robots`` gives each robot's number of counted transitions.
        """
        probs = self.probabilities(smoothing)
        nodes = []
        for s in self.states:
            structure, _, zone = s.partition("@")
            acc = self._pos.get(s)
            zx, _, zy = zone.partition(",")
            nodes.append({
                "id": s,
                "structure": structure,
                "zone": [int(zx), int(zy)] if zone and _is_int(zx) and _is_int(zy) else None,
                "position": [acc[0] / acc[2], acc[1] / acc[2]] if acc else None,
                "visits": int(acc[2]) if acc else 0,
            })  # fmt: skip
        edges = [
            {"source": s, "action_deg": a, "target": s2, "count": n, "probability": probs[(s, a)][s2]}
            for (s, a, s2), n in sorted(self.counts().items())
        ]
        return {
            "schema": SCHEMA,
            "actions_deg": list(ACTIONS_DEG),
            "smoothing": smoothing,
            "nodes": nodes,
            "edges": edges,
            "robots": {r: sum(self._counts[r].values()) for r in self.robots},
        }


def _is_int(text: str) -> bool:
    return text.lstrip("-").isdigit()
