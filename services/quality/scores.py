"""Map quality against a ground-truth grid: [S1]'s weighted match and occupancy scores.

Truth grids are int8 ``[row = y, col = x]`` with 1 = occupied, 0 = free, -1 = excluded (inside a
solid, or not mapped); reconstructions are probability grids ``p(occupied)`` of the same shape, 0.5
where unknown. ``align_to_truth`` brings a reconstructed region onto the truth grid first.

Weighted match (docs/algorithms.md §4, Eq. 21-23), on the cells with truth 0 or 1:

    Match(o) = sum_{i in O} log2 p_i          Match(e) = sum_{j in E} log2 (1 - p_j)
    WM = (Match(e) n(o) + Match(o) n(e)) / (n(o) + n(e))

with ``p`` clamped to ``[eps, 1 - eps]``. WM <= 0; a perfect map scores 0 and a blank map
(all 0.5) scores ``-2 n(o) n(e) / (n(o) + n(e))``.

Occupancy scores, on the same cells: a cell is *predicted occupied* iff ``p > occ_thresh``,
*predicted free* iff ``p < free_thresh``, and unknown otherwise (``p == 0.5`` among them). Unknown
and predicted-free cells are both "not occupied" for the confusion counts:

    TP = truth 1 and predicted occupied      FP = truth 0 and predicted occupied
    FN = truth 1 and not predicted occupied  TN = truth 0 and not predicted occupied
    precision = TP / (TP + FP)   recall = TP / (TP + FN)   f1 = 2 P R / (P + R)
    mcc = (TP TN - FP FN) / sqrt((TP + FP)(TP + FN)(TN + FP)(TN + FN))

Each ratio is 0 where its denominator is 0. ``free_recall`` (truth-free cells predicted free) and
``coverage`` (evaluated cells not unknown) describe the free side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.runtime.errors import BadRequestError

TRUTH_OCCUPIED, TRUTH_FREE, TRUTH_EXCLUDED = 1, 0, -1


@dataclass(frozen=True)
class WeightedMatch:
    """Weighted match ``value`` (bits, <= 0) with its parts; ``eps`` is the clamp it was computed with."""

    value: float
    match_occ: float
    match_empty: float
    n_occ: int
    n_empty: int
    eps: float


@dataclass(frozen=True)
class OccupancyScores:
    precision: float
    recall: float
    f1: float
    mcc: float
    tp: int
    fp: int
    fn: int
    tn: int
    free_recall: float
    coverage: float
    occ_thresh: float
    free_thresh: float


def _pair(p_recon: ArrayLike, truth_grid: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.int8]]:
    p = np.asarray(p_recon, dtype=np.float64)
    t = np.asarray(truth_grid)
    if p.shape != t.shape:
        msg = f"reconstruction shape {p.shape} differs from truth shape {t.shape}; align it first"
        raise BadRequestError(msg)
    if not np.isin(t, (TRUTH_OCCUPIED, TRUTH_FREE, TRUTH_EXCLUDED)).all():
        msg = "truth grid values must be 1 (occupied), 0 (free) or -1 (excluded)"
        raise BadRequestError(msg)
    occ_or_free = t != TRUTH_EXCLUDED
    if np.isnan(p[occ_or_free]).any():
        msg = "reconstruction has NaN on evaluated cells"
        raise BadRequestError(msg)
    return p, t.astype(np.int8)


def _combine(match_occ: float, match_empty: float, n_occ: int, n_empty: int) -> float:
    n = n_occ + n_empty
    return 0.0 if n == 0 else (match_empty * n_occ + match_occ * n_empty) / n


def weighted_match(p_recon: ArrayLike, truth_grid: ArrayLike, eps: float = 1e-3) -> WeightedMatch:
    """[S1]'s weighted match of a probability grid against a truth grid of the same shape."""
    if not 0.0 < eps < 0.5:
        msg = f"eps must lie in (0, 0.5), got {eps}"
        raise BadRequestError(msg)
    p, t = _pair(p_recon, truth_grid)
    pc = np.clip(p, eps, 1.0 - eps)
    occ = t == TRUTH_OCCUPIED
    emp = t == TRUTH_FREE
    # A sum of logs: the product of ~10^3 probabilities underflows.
    match_occ = float(np.log2(pc[occ]).sum())
    match_empty = float(np.log2(1.0 - pc[emp]).sum())
    n_occ, n_empty = int(occ.sum()), int(emp.sum())
    value = _combine(match_occ, match_empty, n_occ, n_empty)
    return WeightedMatch(value, match_occ, match_empty, n_occ, n_empty, eps)


def blank_weighted_match(truth_grid: ArrayLike) -> float:
    """Weighted match of the all-0.5 map: ``-2 H`` with ``H = n(o) n(e) / (n(o) + n(e))``."""
    t = np.asarray(truth_grid)
    n_occ = int((t == TRUTH_OCCUPIED).sum())
    n_empty = int((t == TRUTH_FREE).sum())
    return _combine(-float(n_occ), -float(n_empty), n_occ, n_empty)


def _ratio(a: float, b: float) -> float:
    return 0.0 if b == 0 else a / b


def occupancy_scores(
    p_recon: ArrayLike, truth_grid: ArrayLike, occ_thresh: float = 0.65, free_thresh: float = 0.35
) -> OccupancyScores:
    """Precision, recall, F1 and MCC of the occupied cells (definitions in the module docstring)."""
    if not 0.0 <= free_thresh <= occ_thresh <= 1.0:
        msg = f"need 0 <= free_thresh <= occ_thresh <= 1, got {free_thresh}, {occ_thresh}"
        raise BadRequestError(msg)
    p, t = _pair(p_recon, truth_grid)
    ev = t != TRUTH_EXCLUDED
    pe, te = p[ev], t[ev]
    pred_occ = pe > occ_thresh
    pred_free = pe < free_thresh
    true_occ = te == TRUTH_OCCUPIED
    tp = int((pred_occ & true_occ).sum())
    fp = int((pred_occ & ~true_occ).sum())
    fn = int((~pred_occ & true_occ).sum())
    tn = int((~pred_occ & ~true_occ).sum())
    precision = _ratio(tp, tp + fp)
    recall = _ratio(tp, tp + fn)
    f1 = _ratio(2 * precision * recall, precision + recall)
    denom = math.sqrt(float(tp + fp) * (tp + fn) * (tn + fp) * (tn + fn))
    mcc = _ratio(float(tp) * tn - float(fp) * fn, denom)
    n_free = int((~true_occ).sum())
    free_recall = _ratio(int((pred_free & ~true_occ).sum()), n_free)
    coverage = _ratio(int((pred_occ | pred_free).sum()), int(ev.sum()))
    return OccupancyScores(
        precision, recall, f1, mcc, tp, fp, fn, tn, free_recall, coverage, occ_thresh, free_thresh
    )


def align_to_truth(
    p_region: ArrayLike,
    origin_x_m: float,
    origin_y_m: float,
    resolution_m: float,
    *,
    truth_shape: tuple[int, int],
    truth_origin_x_m: float,
    truth_origin_y_m: float,
    truth_resolution_m: float,
    fill: float = 0.5,
) -> NDArray[np.float64]:
    """Crop or pad a reconstructed region ``(rows, cols)`` onto the truth grid, ``truth_shape`` float64.

    Both grids must share the resolution, and their origins must differ by a whole number of cells
    (to 1e-6 cell). Truth cells the region does not cover get ``fill`` (unknown).
    """
    p = np.asarray(p_region, dtype=np.float64)
    if p.ndim != 2:
        msg = f"region must be 2-D, got shape {p.shape}"
        raise BadRequestError(msg)
    if not math.isclose(resolution_m, truth_resolution_m, rel_tol=1e-9):
        msg = f"resolution {resolution_m} m differs from the truth's {truth_resolution_m} m"
        raise BadRequestError(msg)
    s = truth_resolution_m
    shift = []
    for a, b in ((origin_x_m, truth_origin_x_m), (origin_y_m, truth_origin_y_m)):
        cells = (a - b) / s
        k = round(cells)
        if abs(cells - k) > 1e-6:
            msg = f"origins differ by {cells:.6f} cells, not a whole number"
            raise BadRequestError(msg)
        shift.append(k)
    dc, dr = shift  # region cell (r, c) is truth cell (r + dr, c + dc)
    rows, cols = truth_shape
    out = np.full((rows, cols), fill, dtype=np.float64)
    r0, r1 = max(0, dr), min(rows, dr + p.shape[0])
    c0, c1 = max(0, dc), min(cols, dc + p.shape[1])
    if r0 < r1 and c0 < c1:
        out[r0:r1, c0:c1] = p[r0 - dr : r1 - dr, c0 - dc : c1 - dc]
    return out
