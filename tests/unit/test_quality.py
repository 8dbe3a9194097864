"""Map-quality metrics: weighted match (docs/algorithms.md §4), occupancy scores, alignment."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.quality.scores import (
    align_to_truth,
    blank_weighted_match,
    occupancy_scores,
    weighted_match,
)
from services.runtime.errors import BadRequestError

ROOT = Path(__file__).resolve().parents[2]
TRUTH_4X3: dict[str, Any] = {
    "truth_shape": (4, 3), "truth_origin_x_m": 0.0, "truth_origin_y_m": 0.0, "truth_resolution_m": 0.25,
}  # fmt: skip


def synthetic_truth(n_occ: int, n_empty: int, n_excluded: int = 7) -> np.ndarray:
    flat = np.r_[np.ones(n_occ), np.zeros(n_empty), -np.ones(n_excluded)].astype(np.int8)
    return np.random.default_rng(0).permutation(flat).reshape(1, -1)


def test_blank_map_scores_minus_two_h() -> None:
    truth = synthetic_truth(178, 983)
    blank = np.full(truth.shape, 0.5)
    wm = weighted_match(blank, truth)
    assert (wm.n_occ, wm.n_empty, wm.eps) == (178, 983, 1e-3)
    assert (wm.match_occ, wm.match_empty) == (-178.0, -983.0)
    assert wm.value == pytest.approx(-2 * 178 * 983 / (178 + 983))
    assert round(wm.value, 1) == -301.4
    assert blank_weighted_match(truth) == pytest.approx(wm.value)
    assert round(blank_weighted_match(synthetic_truth(178, 929)), 1) == -298.8


def test_perfect_map_scores_zero_up_to_the_clamp() -> None:
    truth = synthetic_truth(178, 983)
    perfect = np.where(truth == 1, 1.0, 0.0)
    h = 178 * 983 / (178 + 983)
    # The clamp caps a perfect cell at 1 - eps: 2 H log2(1 - eps), a tiny loss.
    assert weighted_match(perfect, truth).value == pytest.approx(2 * h * math.log2(1 - 1e-3))
    assert weighted_match(perfect, truth, eps=1e-12).value == pytest.approx(0.0, abs=1e-6)


def test_hand_example() -> None:
    truth = np.array([[1, 0], [0, -1]], dtype=np.int8)
    p = np.array([[0.5, 0.25], [0.5, 0.9]])
    wm = weighted_match(p, truth)
    assert wm.match_occ == pytest.approx(-1.0)
    assert wm.match_empty == pytest.approx(math.log2(0.75) - 1.0)
    # (Match(e) n(o) + Match(o) n(e)) / (n(o) + n(e)) with n(o) = 1, n(e) = 2.
    assert wm.value == pytest.approx(((math.log2(0.75) - 1.0) * 1 + (-1.0) * 2) / 3)


def test_excluded_cells_do_not_count() -> None:
    truth = np.array([[1, 0, -1, -1]], dtype=np.int8)
    a = weighted_match(np.array([[0.8, 0.1, 0.0, 1.0]]), truth)
    b = weighted_match(np.array([[0.8, 0.1, 0.5, np.nan]]), truth)
    assert a == b


def test_clamp_bounds_a_confident_mistake() -> None:
    truth = np.array([[1, 0]], dtype=np.int8)
    wm = weighted_match(np.array([[0.0, 1.0]]), truth, eps=1e-3)
    assert wm.match_occ == pytest.approx(math.log2(1e-3)) and wm.match_empty == pytest.approx(math.log2(1e-3))
    assert wm.value == pytest.approx(math.log2(1e-3))  # cross-weighting of one cell each: mean of the two


def test_cross_weighting_identity() -> None:
    rng = np.random.default_rng(2)
    truth = synthetic_truth(40, 300)
    p = rng.uniform(0, 1, truth.shape)
    wm = weighted_match(p, truth)
    h = wm.n_occ * wm.n_empty / (wm.n_occ + wm.n_empty)
    assert wm.value == pytest.approx(h * (wm.match_occ / wm.n_occ + wm.match_empty / wm.n_empty))
    assert wm.value <= 0


def test_inputs_are_checked() -> None:
    truth = np.array([[1, 0]], dtype=np.int8)
    with pytest.raises(BadRequestError, match="align"):
        weighted_match(np.zeros((2, 2)), truth)
    with pytest.raises(BadRequestError, match="truth grid values"):
        weighted_match(np.zeros((1, 2)), np.array([[2, 0]]))
    with pytest.raises(BadRequestError, match="NaN"):
        weighted_match(np.array([[np.nan, 0.0]]), truth)
    with pytest.raises(BadRequestError, match="eps"):
        weighted_match(np.zeros((1, 2)), truth, eps=0.0)


def test_occupancy_scores_hand_example() -> None:
    # truth:     1    1    1    0    0    0    0   -1
    # p:        .9   .7   .5   .8   .5   .1   .2   .9
    # predicted: occ  occ  unk  occ  unk  free free (excluded)
    truth = np.array([[1, 1, 1, 0, 0, 0, 0, -1]], dtype=np.int8)
    p = np.array([[0.9, 0.7, 0.5, 0.8, 0.5, 0.1, 0.2, 0.9]])
    s = occupancy_scores(p, truth)
    assert (s.tp, s.fp, s.fn, s.tn) == (2, 1, 1, 3)
    assert s.precision == pytest.approx(2 / 3)
    assert s.recall == pytest.approx(2 / 3)
    assert s.f1 == pytest.approx(2 / 3)
    assert s.mcc == pytest.approx((2 * 3 - 1 * 1) / math.sqrt(3 * 3 * 4 * 4))
    assert s.free_recall == pytest.approx(2 / 4)
    assert s.coverage == pytest.approx(5 / 7)


def test_occupancy_scores_edges() -> None:
    truth = np.array([[1, 0, 0]], dtype=np.int8)
    blank = occupancy_scores(np.full((1, 3), 0.5), truth)
    assert (blank.precision, blank.recall, blank.f1, blank.mcc, blank.coverage) == (0.0, 0.0, 0.0, 0.0, 0.0)
    perfect = occupancy_scores(np.array([[1.0, 0.0, 0.0]]), truth)
    assert (perfect.precision, perfect.recall, perfect.f1, perfect.mcc) == (1.0, 1.0, 1.0, 1.0)
    # The threshold is strict: p == occ_thresh is not a prediction of occupied.
    assert occupancy_scores(np.array([[0.65, 0.0, 0.0]]), truth).tp == 0


def test_align_crops_and_pads() -> None:
    region = np.arange(12, dtype=float).reshape(3, 4) / 20  # rows = y
    # Region origin one cell left of and two cells above the truth origin.
    out = align_to_truth(
        region, -0.25, 0.5, 0.25, truth_shape=(4, 3), truth_origin_x_m=0.0, truth_origin_y_m=0.0,
        truth_resolution_m=0.25,
    )  # fmt: skip
    expected = np.full((4, 3), 0.5)
    expected[2:4, 0:3] = region[0:2, 1:4]
    np.testing.assert_array_equal(out, expected)
    # A region entirely outside gives an all-unknown grid.
    far = align_to_truth(region, 100.0, 100.0, 0.25, **TRUTH_4X3)
    assert (far == 0.5).all()


def test_align_refuses_mismatched_grids() -> None:
    with pytest.raises(BadRequestError, match="resolution"):
        align_to_truth(np.zeros((2, 2)), 0.0, 0.0, 0.1, **TRUTH_4X3)
    with pytest.raises(BadRequestError, match="whole number"):
        align_to_truth(np.zeros((2, 2)), 0.1, 0.0, 0.25, **TRUTH_4X3)


def test_quality_imports_no_clients() -> None:
    from tests.import_graph import closure

    local, _ = closure(["services.quality.scores", "services.quality.truth_io"])
    assert not [m for m in local if m.split(".")[0] == "clients"]
