"""The A* planner against a plain heapq Dijkstra written here, on seeded random grids, and the errors of
every impossible request. The twin prices steps from the issue's rule directly: length (1 or sqrt 2, 1 for
the uniform model) times 1 + cost_weight * cost / 252 of the cell entered; cost >= 253 is impassable; a
diagonal needs both orthogonal cells beside it passable unless corner cutting is allowed."""

from __future__ import annotations

import heapq
import math
import re
from fractions import Fraction

import numpy as np
import pytest

from services.runtime.errors import BadRequestError, UnavailableError
from services.planning import astar
from services.planning import kernels_astar as ka
from services.planning.astar import PlanResult, plan_cells, plan_path
from services.planning.costmap import Costmap
from services.planning.errors import (
    GoalBlockedError,
    NoPathError,
    OutsideMapError,
    PlanTimeoutError,
    StartBlockedError,
)

RES = 0.05

# --- the twins ------------------------------------------------------------------------------------


def twin_dijkstra(  # noqa: PLR0917 (the twin takes the kernel's inputs positionally)
    cost: np.ndarray, start: tuple[int, int], goal: tuple[int, int], weight: float, diag: float, cut: bool
) -> float | None:
    """Least path cost in cells, or None if the goal cannot be reached."""
    h, w = cost.shape

    def ok(r: int, c: int) -> bool:
        return 0 <= r < h and 0 <= c < w and bool(cost[r, c] < 253)

    best = {start: 0.0}
    done: set[tuple[int, int]] = set()
    todo = [(0.0, start)]
    while todo:
        d, (r, c) = heapq.heappop(todo)
        if (r, c) in done:
            continue
        done.add((r, c))
        if (r, c) == goal:
            return d
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                nr, nc = r + dr, c + dc
                if (dr == dc == 0) or not ok(nr, nc):
                    continue
                if dr and dc and not cut and not (ok(r + dr, c) and ok(r, c + dc)):
                    continue
                nd = d + (diag if dr and dc else 1.0) * (1.0 + weight * int(cost[nr, nc]) / 252.0)
                if nd < best.get((nr, nc), math.inf):
                    best[(nr, nc)] = nd
                    heapq.heappush(todo, (nd, (nr, nc)))
    return None


def twin_segment_clear(cost: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    """True if no impassable cell's closed square meets the segment between the centres of a and b
    (Liang-Barsky clipping in exact rationals; centres at integer coordinates)."""
    (r0, c0), (r1, c1) = a, b
    for r in range(min(r0, r1), max(r0, r1) + 1):
        for c in range(min(c0, c1), max(c0, c1) + 1):
            if cost[r, c] < 253:
                continue
            lo, hi = Fraction(0), Fraction(1)
            for p0, d, cell in ((r0, r1 - r0, r), (c0, c1 - c0, c)):
                e0, e1 = Fraction(2 * cell - 1, 2), Fraction(2 * cell + 1, 2)
                if d == 0:
                    if not e0 <= p0 <= e1:
                        lo, hi = Fraction(1), Fraction(0)
                    continue
                t0, t1 = (e0 - p0) / d, (e1 - p0) / d
                lo, hi = max(lo, min(t0, t1)), min(hi, max(t0, t1))
            if lo <= hi:
                return False
    return True


def random_costs(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Free cells, graded costs, and impassable cells alone and in random walls."""
    cost = np.where(rng.random((h, w)) < 0.5, 0, rng.integers(0, 253, (h, w))).astype(np.uint8)
    cost[rng.random((h, w)) < rng.uniform(0.05, 0.3)] = rng.choice([253, 254, 255])
    for _ in range(int(rng.integers(0, 6))):
        r, c = int(rng.integers(0, h)), int(rng.integers(0, w))
        if rng.random() < 0.5:
            cost[r, c : c + int(rng.integers(3, w))] = 254
        else:
            cost[r : r + int(rng.integers(3, h)), c] = 254
    return cost


def check_path(cost: np.ndarray, res: PlanResult, start: tuple[int, int], goal: tuple[int, int], cut: bool) -> None:
    cells = res.cells
    assert cells.dtype == np.int64 and cells.ndim == 2 and cells.shape[1] == 2
    assert tuple(cells[0]) == start and tuple(cells[-1]) == goal
    assert (cost[cells[:, 0], cells[:, 1]] < 253).all()
    step = np.diff(cells, axis=0)
    assert (np.abs(step).max(axis=1) == 1).all()  # 8-neighbours, no repeats
    if not cut:
        diag = (step[:, 0] != 0) & (step[:, 1] != 0)
        a, b = cells[:-1][diag], cells[1:][diag]
        assert (cost[a[:, 0], b[:, 1]] < 253).all() and (cost[b[:, 0], a[:, 1]] < 253).all()
    n_diag = int(((step[:, 0] != 0) & (step[:, 1] != 0)).sum())
    assert res.length_m == pytest.approx(RES * (len(step) - n_diag + math.sqrt(2.0) * n_diag), rel=1e-12)


def passable_cell(rng: np.random.Generator, cost: np.ndarray) -> tuple[int, int]:
    free = np.argwhere(cost < 253)
    r, c = free[int(rng.integers(0, len(free)))]
    return int(r), int(c)


# --- optimality against Dijkstra ------------------------------------------------------------------


@pytest.mark.parametrize("model", ["octile", "uniform"])
@pytest.mark.parametrize("seed", range(14))
def test_cost_matches_dijkstra(model: astar.CostModel, seed: int) -> None:
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(30, 81)), int(rng.integers(30, 81))
    cost = random_costs(rng, h, w)
    cm = Costmap(cost, RES)
    weight = float(rng.choice([0.0, 1.0, rng.uniform(0.0, 20.0)]))
    cut = seed % 4 == 3
    diag = math.sqrt(2.0) if model == "octile" else 1.0
    for _ in range(2):
        start, goal = passable_cell(rng, cost), passable_cell(rng, cost)
        want = twin_dijkstra(cost, start, goal, weight, diag, cut)
        if want is None:
            with pytest.raises(NoPathError, match="not connected"):
                plan_cells(cm, start, goal, cost_model=model, cost_weight=weight, corner_cutting=cut)
            continue
        res = plan_cells(cm, start, goal, cost_model=model, cost_weight=weight, corner_cutting=cut)
        # Optimal up to the tie-breaking weight of the heuristic (and float rounding).
        assert want * RES * (1 - 1e-12) - 1e-12 <= res.cost <= want * RES * ka.H_WEIGHT + 1e-12
        check_path(cost, res, start, goal, cut)
        # The path it returns costs what it reports.
        _, total = ka._path_measures(res.cells, cm.padded.reshape(-1), w + 2, astar.step_multipliers(weight), diag)
        assert total * RES == pytest.approx(res.cost, rel=1e-12, abs=1e-12)
        assert 1 <= res.expansions <= int((cost < 253).sum())
        assert res.cost_model == model and res.elapsed_s > 0.0 and res.smoothed_cells is None


def test_open_grid_octile_and_uniform_costs() -> None:
    cm = Costmap(np.zeros((40, 60), dtype=np.uint8), RES)
    octile = plan_cells(cm, (0, 0), (30, 50))
    assert octile.cost == pytest.approx(RES * (20 + 30 * math.sqrt(2.0)))
    assert octile.length_m == pytest.approx(octile.cost)
    uniform = plan_cells(cm, (0, 0), (30, 50), cost_model="uniform")
    assert uniform.cost == pytest.approx(RES * 50)
    # Ties go towards the goal: on an empty grid only the path's own cells are expanded.
    assert octile.expansions == len(octile.cells) == 51
    assert uniform.expansions == len(uniform.cells) == 51


def test_chunked_and_grown_heap_give_the_same_path(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(5)
    cost = random_costs(rng, 60, 70)
    cost[0, 0] = cost[59, 69] = 0
    cm = Costmap(cost, RES)
    try:
        ref = plan_cells(cm, (0, 0), (59, 69))
    except NoPathError:
        pytest.skip("seed gives disconnected corners")
    monkeypatch.setattr(astar, "_INITIAL_HEAP", 8)
    small = plan_cells(cm, (0, 0), (59, 69), chunk_expansions=7)
    np.testing.assert_array_equal(small.cells, ref.cells)
    assert small.cost == ref.cost and small.expansions == ref.expansions


def test_start_equals_goal() -> None:
    cm = Costmap(np.zeros((5, 5), dtype=np.uint8), RES)
    res = plan_cells(cm, (2, 3), (2, 3), smooth=True)
    assert res.cells.tolist() == [[2, 3]] and res.cost == 0.0 and res.length_m == 0.0
    assert res.smoothed_length_m == 0.0 and res.smoothed_cells is not None and len(res.smoothed_cells) == 1


def test_plan_path_in_map_coordinates() -> None:
    cm = Costmap(np.zeros((20, 30), dtype=np.uint8), 0.1, origin_x_m=-1.0, origin_y_m=-2.0)
    res = plan_path(cm, (-0.95, -1.95), (1.04, -0.01))
    assert tuple(res.cells[0]) == (0, 0) and tuple(res.cells[-1]) == (19, 20)
    np.testing.assert_allclose(res.path_m[0], (-0.95, -1.95))
    np.testing.assert_allclose(res.path_m[-1], (1.05, -0.05))
    np.testing.assert_allclose(res.path_m, cm.cells_to_world(res.cells))


# --- impossible requests --------------------------------------------------------------------------


@pytest.mark.parametrize("blocked", [253, 254, 255])
def test_blocked_start_and_goal(blocked: int) -> None:
    cost = np.zeros((10, 10), dtype=np.uint8)
    cost[2, 2] = cost[7, 7] = blocked
    cm = Costmap(cost, RES)
    with pytest.raises(StartBlockedError, match=f"start cell \\(row 2, col 2\\) is blocked.*cost {blocked}"):
        plan_cells(cm, (2, 2), (5, 5))
    with pytest.raises(GoalBlockedError, match=f"goal cell \\(row 7, col 7\\) is blocked.*cost {blocked}"):
        plan_cells(cm, (5, 5), (7, 7))


def test_outside_the_map() -> None:
    cm = Costmap(np.zeros((10, 12), dtype=np.uint8), 0.5, origin_x_m=1.0, origin_y_m=1.0)
    for start, goal in [((-1, 0), (5, 5)), ((0, 12), (5, 5)), ((5, 5), (10, 0))]:
        with pytest.raises(OutsideMapError, match="outside the 10 x 12 costmap"):
            plan_cells(cm, start, goal)
    with pytest.raises(OutsideMapError, match=re.escape("start (0.99, 2) m is outside the costmap [1, 7) x [1, 6)")):
        plan_path(cm, (0.99, 2.0), (2.0, 2.0))
    with pytest.raises(OutsideMapError, match="goal"):
        plan_path(cm, (2.0, 2.0), (2.0, 6.0))  # the upper edge belongs to the next cell


def test_no_path_behind_a_wall() -> None:
    cost = np.zeros((30, 30), dtype=np.uint8)
    cost[:, 15] = 254
    cost[10, 14] = 253
    cm = Costmap(cost, RES)
    with pytest.raises(NoPathError, match="not connected") as err:
        plan_cells(cm, (3, 3), (20, 25))
    assert err.value.expansions == 30 * 15 - 1  # every cell on the start's side
    # A diagonal gap between two blocked cells does not let the path through either.
    cost = np.zeros((10, 10), dtype=np.uint8)
    cost[:5, 5] = 254
    cost[5:, 4] = 254
    with pytest.raises(NoPathError):
        plan_cells(Costmap(cost, RES), (0, 0), (0, 9))
    assert plan_cells(Costmap(cost, RES), (0, 0), (0, 9), corner_cutting=True).cells.shape[0] > 0


def test_limits_raise_plan_timeout() -> None:
    cm = Costmap(np.zeros((50, 50), dtype=np.uint8), RES)
    with pytest.raises(PlanTimeoutError, match="max_expansions=3") as err:
        plan_cells(cm, (0, 0), (49, 49), max_expansions=3)
    assert err.value.limit == "expansions" and err.value.expansions == 3
    with pytest.raises(PlanTimeoutError, match="time_limit_s") as err:
        plan_cells(cm, (0, 0), (49, 49), time_limit_s=1e-9, chunk_expansions=1)
    assert err.value.limit == "time" and err.value.expansions == 1 and err.value.elapsed_s > 1e-9
    # Enough budget: the same request succeeds, and exactly at the limit too.
    ok = plan_cells(cm, (0, 0), (49, 49))
    assert plan_cells(cm, (0, 0), (49, 49), max_expansions=ok.expansions).cost == ok.cost


def test_error_classes_map_to_statuses() -> None:
    for cls in (OutsideMapError, StartBlockedError, GoalBlockedError, NoPathError):
        assert issubclass(cls, BadRequestError)
    assert issubclass(PlanTimeoutError, UnavailableError) and not issubclass(PlanTimeoutError, BadRequestError)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"cost_model": "euclid"}, "cost_model"),
        ({"cost_weight": -1.0}, "cost_weight"),
        ({"cost_weight": math.nan}, "cost_weight"),
        ({"max_expansions": 0}, "max_expansions"),
        ({"max_expansions": True}, "max_expansions"),
        ({"time_limit_s": 0.0}, "time_limit_s"),
        ({"time_limit_s": math.inf}, "time_limit_s"),
        ({"chunk_expansions": 0}, "chunk_expansions"),
    ],
)
def test_bad_arguments(kwargs: dict[str, object], match: str) -> None:
    cm = Costmap(np.zeros((5, 5), dtype=np.uint8), RES)
    with pytest.raises(BadRequestError, match=match):
        plan_cells(cm, (0, 0), (4, 4), **kwargs)  # type: ignore[arg-type]


def test_bad_points() -> None:
    cm = Costmap(np.zeros((5, 5), dtype=np.uint8), RES)
    with pytest.raises(BadRequestError, match="finite"):
        plan_path(cm, (math.nan, 0.0), (0.1, 0.1))
    with pytest.raises(BadRequestError, match="pair of numbers"):
        plan_path(cm, (0.0,), (0.1, 0.1))  # type: ignore[arg-type]
    with pytest.raises(BadRequestError, match="pair of integers"):
        plan_cells(cm, ("a", 0), (1, 1))  # type: ignore[arg-type]


# --- smoothing ------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(60))
def test_segment_clear_matches_twin(seed: int) -> None:
    rng = np.random.default_rng(1000 + seed)
    cost = np.where(rng.random((12, 12)) < rng.uniform(0.0, 0.3), 254, 0).astype(np.uint8)
    cm = Costmap(cost, RES)
    for _ in range(20):
        (r0, c0), (r1, c1) = rng.integers(0, 12, (2, 2)).tolist()
        a, b = (r0, c0), (r1, c1)
        got = ka._segment_clear(cm.padded.reshape(-1), 14, a[0] + 1, a[1] + 1, b[0] + 1, b[1] + 1)
        assert got == twin_segment_clear(cost, a, b), (a, b)


def test_segment_through_a_grid_corner_checks_both_sides() -> None:
    cost = np.zeros((3, 3), dtype=np.uint8)
    cost[0, 1] = 254  # touched only at the corner (0.5, 0.5) by the diagonal (0, 0) -> (1, 1)
    flat = Costmap(cost, RES).padded.reshape(-1)
    assert not ka._segment_clear(flat, 5, 1, 1, 2, 2)
    assert ka._segment_clear(flat, 5, 2, 1, 3, 2)


@pytest.mark.parametrize("seed", range(10))
def test_smoothing_stays_clear_and_is_not_longer(seed: int) -> None:
    rng = np.random.default_rng(200 + seed)
    cost = random_costs(rng, 50, 50)
    cm = Costmap(cost, RES)
    start, goal = passable_cell(rng, cost), passable_cell(rng, cost)
    try:
        res = plan_cells(cm, start, goal, smooth=True)
    except NoPathError:
        return
    sm = res.smoothed_cells
    assert sm is not None and res.smoothed_m is not None and res.smoothed_length_m is not None
    assert tuple(sm[0]) == start and tuple(sm[-1]) == goal
    rows = [tuple(c) for c in res.cells.tolist()]
    picks = [rows.index(tuple(c)) for c in sm.tolist()]
    assert picks == sorted(picks)  # a subsequence of the grid path
    for (r0, c0), (r1, c1) in zip(sm[:-1].tolist(), sm[1:].tolist(), strict=True):
        assert twin_segment_clear(cost, (r0, c0), (r1, c1))
    assert res.smoothed_length_m <= res.length_m + 1e-12
    assert res.smoothed_length_m == pytest.approx(RES * np.hypot(*np.diff(sm, axis=0).T).sum())
    np.testing.assert_allclose(res.smoothed_m, cm.cells_to_world(sm))


def test_smoothing_an_open_grid_is_one_segment() -> None:
    cm = Costmap(np.zeros((40, 40), dtype=np.uint8), RES)
    res = plan_cells(cm, (0, 0), (10, 37), smooth=True)
    assert res.smoothed_cells is not None and res.smoothed_cells.tolist() == [[0, 0], [10, 37]]
    assert res.smoothed_length_m == pytest.approx(RES * math.hypot(10, 37))
