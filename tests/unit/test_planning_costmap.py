"""The costmap against slow, obviously correct twins: a brute-force distance transform (every cell against
every lethal cell) and a per-cell Python costing of the Nav2 rules, on seeded random grids."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.grid import FREE_THRESH, L_MAX, OCCUPIED_THRESH
from services.runtime.errors import BadRequestError, RegionTooLargeError
from services.planning import kernels_costmap as kc
from services.planning.costmap import (
    COST_INSCRIBED,
    COST_LETHAL,
    COST_NO_INFORMATION,
    MAX_COSTMAP_CELLS,
    PALETTE,
    Costmap,
    build_costmap,
    costmap_to_rgb,
)

# --- the twins ------------------------------------------------------------------------------------


def twin_edt_sq(seed: np.ndarray) -> np.ndarray:
    """Squared distance in cells to the nearest seed cell, by trying every seed cell."""
    h, w = seed.shape
    out = np.full((h, w), np.inf)
    seeds = list(zip(*np.nonzero(seed), strict=True))
    for i in range(h):
        for j in range(w):
            for si, sj in seeds:
                out[i, j] = min(out[i, j], float((i - si) ** 2 + (j - sj) ** 2))
    return out


def twin_class(lv: float) -> str:
    p = 1.0 / (1.0 + math.exp(-min(max(lv, -L_MAX), L_MAX)))
    if p >= OCCUPIED_THRESH:
        return "lethal"
    return "free" if p <= FREE_THRESH else "unknown"


def twin_costmap(  # noqa: PLR0917 (the twin takes build_costmap's inputs positionally)
    log_odds: np.ndarray, res: float, radius: float, inflation: float, scaling: float, unknown: str, u_cost: int
) -> np.ndarray:
    h, w = log_odds.shape
    cls = [[twin_class(float(log_odds[i, j])) for j in range(w)] for i in range(h)]
    lethal = [(i, j) for i in range(h) for j in range(w) if cls[i][j] == "lethal"]
    out = np.zeros((h, w), dtype=np.uint8)
    for i in range(h):
        for j in range(w):
            if cls[i][j] == "lethal":
                out[i, j] = 254
                continue
            if cls[i][j] == "unknown" and unknown == "forbid":
                out[i, j] = 255
                continue
            d2 = min(((i - a) ** 2 + (j - b) ** 2 for a, b in lethal), default=math.inf)
            if d2 * res * res <= radius * radius:
                v = 253
            elif d2 * res * res <= (radius + inflation) ** 2:
                v = math.floor(252.0 * math.exp(-scaling * (math.sqrt(d2) * res - radius)))
            else:
                v = 0
            if cls[i][j] == "unknown" and unknown == "penalise":
                v = max(v, u_cost)
            out[i, j] = v
    return out


def random_log_odds(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Mostly free space, blobs of occupied cells, unknown (0.0) patches and values near the thresholds."""
    lo = rng.normal(-3.0, 1.0, (h, w))
    lo[rng.random((h, w)) < rng.uniform(0.01, 0.08)] = rng.uniform(0.7, 9.0)
    lo[rng.random((h, w)) < 0.1] = 0.0
    lo[rng.random((h, w)) < 0.05] = rng.uniform(-1.6, 0.8)
    return lo.astype(np.float32)


# --- distance transform ---------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(12))
def test_edt_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(1, 30)), int(rng.integers(1, 30))
    mask = (rng.random((h, w)) < rng.choice([0.0, 0.01, 0.05, 0.3, 1.0])).astype(np.uint8)
    np.testing.assert_array_equal(kc._edt_sq(mask), twin_edt_sq(mask))


def test_edt_single_seed_and_wide_block() -> None:
    mask = np.zeros((7, 40), dtype=np.uint8)  # wider than the 16-column block of the column pass
    mask[3, 33] = 1
    rows, cols = np.indices(mask.shape)
    np.testing.assert_array_equal(kc._edt_sq(mask), (rows - 3) ** 2 + (cols - 33) ** 2)


# --- costmap values -------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(10))
def test_costmap_matches_twin(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    h, w = int(rng.integers(5, 28)), int(rng.integers(5, 28))
    lo = random_log_odds(rng, h, w)
    res = float(rng.choice([0.05, 0.1, 0.13]))
    radius = float(rng.uniform(0.01, 0.4))
    inflation = float(rng.choice([0.0, rng.uniform(0.05, 1.0)]))
    scaling = float(rng.uniform(0.0, 12.0))
    for unknown in ("allow", "penalise", "forbid"):
        u_cost = int(rng.integers(0, 253))
        cm = build_costmap(lo, res, 0.0, 0.0, radius, unknown=unknown, inflation_m=inflation,
                           cost_scaling_per_m=scaling, unknown_cost=u_cost)  # fmt: skip
        np.testing.assert_array_equal(cm.cost, twin_costmap(lo, res, radius, inflation, scaling, unknown, u_cost))


def test_thresholds_and_clamp() -> None:
    # p: 0.5 (never updated), 0.622, 0.668, 0.214, 0.182, and +-inf clamped to +-L_MAX.
    lo = np.array([[0.0, 0.5, 0.7, -1.3, -1.5, np.inf, -np.inf]], dtype=np.float32)
    cls = kc._classify(lo, L_MAX, OCCUPIED_THRESH, FREE_THRESH)
    assert cls.tolist() == [[1, 1, 2, 1, 0, 2, 0]]
    cm = build_costmap(lo, 1.0, 0.0, 0.0, 0.5, unknown="forbid", inflation_m=0.0)
    assert cm.cost.tolist() == [[255, 255, 254, 255, 0, 254, 0]]


def test_inflation_profile_of_one_obstacle() -> None:
    lo = np.full((1, 20), -5.0, dtype=np.float32)
    lo[0, 0] = 5.0
    cm = build_costmap(lo, 0.1, 0.0, 0.0, 0.25, inflation_m=0.5, cost_scaling_per_m=3.0)
    expect = [254, 253, 253] + [math.floor(252 * math.exp(-3.0 * (0.1 * d - 0.25))) for d in range(3, 8)]
    assert cm.cost[0, :8].tolist() == expect
    assert expect[3] == 216  # just outside the radius: floor(252 exp(-0.15))
    assert not cm.cost[0, 8:].any()


def test_unknown_policies() -> None:
    lo = np.full((3, 12), -5.0, dtype=np.float32)
    lo[:, 6:] = 0.0  # unknown half
    lo[1, 0] = 5.0
    allow = build_costmap(lo, 0.1, 0.0, 0.0, 0.15, unknown="allow")
    known = build_costmap(np.where(lo == 0.0, np.float32(-5.0), lo), 0.1, 0.0, 0.0, 0.15, unknown="forbid")
    pen = build_costmap(lo, 0.1, 0.0, 0.0, 0.15, unknown="penalise", unknown_cost=100)
    forbid = build_costmap(lo, 0.1, 0.0, 0.0, 0.15, unknown="forbid")
    np.testing.assert_array_equal(allow.cost, known.cost)  # unknown costed as free
    assert allow.cost[:, 6:].any()  # the inflation band reaches into the unknown half
    np.testing.assert_array_equal(pen.cost[:, 6:], np.maximum(allow.cost[:, 6:], 100))
    assert (forbid.cost[:, 6:] == COST_NO_INFORMATION).all()
    np.testing.assert_array_equal(forbid.cost[:, :6], allow.cost[:, :6])
    assert forbid.unknown == "forbid" and not forbid.passable()[:, 6:].any() and pen.passable()[:, 8:].all()


# --- placement ------------------------------------------------------------------------------------


def test_world_cell_round_trip_half_open() -> None:
    cm = Costmap(np.zeros((4, 6), dtype=np.uint8), 0.5, origin_x_m=-1.0, origin_y_m=2.0, robot_radius_m=0.2)
    assert cm.shape == (4, 6)
    assert cm.world_to_cell(-1.0, 2.0) == (0, 0)
    assert cm.world_to_cell(-0.5, 2.5) == (1, 1)  # a cell owns its lower edges
    assert cm.world_to_cell(-1.01, 1.99) == (-1, -1)
    assert cm.cell_to_world(1, 2) == (0.25, 2.75)
    for row in range(4):
        for col in range(6):
            assert cm.world_to_cell(*cm.cell_to_world(row, col)) == (row, col)
    np.testing.assert_allclose(cm.cells_to_world(np.array([[1, 2], [3, 0]])), [[0.25, 2.75], [-0.75, 3.75]])
    assert cm.contains(3, 5) and not cm.contains(4, 0) and not cm.contains(0, -1)


def test_costmap_is_read_only_and_padded() -> None:
    src = np.arange(12, dtype=np.uint8).reshape(3, 4)
    cm = Costmap(src, 0.1)
    src[0, 0] = 99
    assert cm.cost[0, 0] == 0
    with pytest.raises(ValueError, match="read-only"):
        cm.cost[0, 0] = 1
    assert cm.padded.shape == (5, 6)
    assert (cm.padded[0] == 255).all() and (cm.padded[:, -1] == 255).all()


# --- validation -----------------------------------------------------------------------------------

GOOD = np.zeros((4, 4), dtype=np.float32)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"log_odds": np.zeros(4, np.float32)}, "non-empty \\(h, w\\) float"),
        ({"log_odds": np.zeros((0, 3), np.float32)}, "non-empty"),
        ({"log_odds": np.zeros((3, 3), np.int16)}, "float array"),
        ({"log_odds": np.array([[0.0, np.nan]])}, "NaN"),
        ({"resolution_m": 0.0}, "resolution_m"),
        ({"resolution_m": math.inf}, "resolution_m"),
        ({"robot_radius_m": 0.0}, "robot_radius_m"),
        ({"robot_radius_m": -0.1}, "robot_radius_m"),
        ({"robot_radius_m": math.nan}, "robot_radius_m"),
        ({"robot_radius_m": 5.5}, "robot_radius_m"),
        ({"inflation_m": -0.1}, "inflation_m"),
        ({"cost_scaling_per_m": -1.0}, "cost_scaling_per_m"),
        ({"unknown": "ignore"}, "unknown must be one of"),
        ({"unknown_cost": 253}, "unknown_cost"),
        ({"unknown_cost": True}, "unknown_cost"),
        ({"unknown_cost": 1.5}, "unknown_cost"),
    ],
)
def test_build_costmap_rejects(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"log_odds": GOOD, "resolution_m": 0.05, "origin_x_m": 0.0, "origin_y_m": 0.0,
                               "robot_radius_m": 0.2} | kwargs  # fmt: skip
    with pytest.raises(BadRequestError, match=match):
        build_costmap(**args)  # type: ignore[arg-type]


def test_build_costmap_region_too_large() -> None:
    side = math.isqrt(MAX_COSTMAP_CELLS) + 1
    with pytest.raises(RegionTooLargeError, match="above the limit"):
        build_costmap(np.broadcast_to(np.float32(0.0), (side, side)), 0.05, 0.0, 0.0, 0.2)


def test_costmap_rejects_bad_cost_array() -> None:
    with pytest.raises(BadRequestError, match="uint8"):
        Costmap(np.zeros((3, 3), dtype=np.int32), 0.1)
    with pytest.raises(BadRequestError, match="resolution_m"):
        Costmap(np.zeros((3, 3), dtype=np.uint8), -1.0)


def test_float64_and_float16_log_odds_agree() -> None:
    lo = random_log_odds(np.random.default_rng(7), 12, 15)
    a = build_costmap(lo, 0.1, 0.0, 0.0, 0.2)
    b = build_costmap(lo.astype(np.float64), 0.1, 0.0, 0.0, 0.2)
    np.testing.assert_array_equal(a.cost, b.cost)
    assert build_costmap(lo.astype(np.float16), 0.1, 0.0, 0.0, 0.2).cost.shape == (12, 15)


# --- rendering ------------------------------------------------------------------------------------


def test_palette() -> None:
    cost = np.array([[0, 126, 252, COST_INSCRIBED, COST_LETHAL, COST_NO_INFORMATION]], dtype=np.uint8)
    rgb = costmap_to_rgb(cost)
    assert rgb.shape == (1, 6, 3) and rgb.dtype == np.uint8
    assert rgb[0].tolist() == [[255, 255, 255], [255, 255, 0], [255, 0, 0], [128, 0, 0], [0, 0, 0], [205, 205, 205]]
    assert (np.diff(PALETTE[:253].astype(int), axis=0) <= 0).all()  # fades monotonically towards red
    with pytest.raises(BadRequestError, match="uint8"):
        costmap_to_rgb(np.zeros((2, 2), dtype=np.float32))
