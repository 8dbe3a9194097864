"""Numba kernels of the sonar Hough transform (docs/algorithms.md §7.2, 7.4, 7.5). Private: call
services.features.lines.

Arrays in, arrays out; the kernels never raise (votes that fall outside the accumulator are dropped).

Accumulator ``(n_rho, n_theta // 2)`` vote counts with signed rho: cell ``(i, k)`` is the line
``x cos(theta) + y sin(theta) = rho`` with ``rho = (i - n_rho // 2) * rho_step`` (``n_rho`` odd, so the bins
are symmetric about 0) and ``theta = k * 2 pi / n_theta`` in [0, pi). A line with its normal in [pi, 2 pi) is
stored as ``(theta - pi, -rho)``, so every line has one cell whatever the base point (a window base may lie
on a wall), and theta neighbours across the wrap are the mirrored rows: ``(i, -1) == (n_rho - 1 - i, last)``.

Votes are cast at the bin-centre angles: a return of sensor ``(x, y, yaw)``, range ``r`` and half aperture
``h`` votes once in every theta bin ``k`` (of the full circle) with ``|k dtheta - yaw| <= h``, at
``rho = r + x cos(theta) + y sin(theta)``. That is Eq. 5-6 of section 7.4 sampled on the bin centres: each
return votes at most once per cell, and rho carries no half-bin angle error.
"""

# ruff: noqa: PLR0917  (numba kernels: arrays and scalars in, positionally, as the callers pass them)

from __future__ import annotations

import math

import numpy as np
from numba import njit

_kernel = njit(cache=True, nogil=True, error_model="numpy")
# Slack (in theta bins) on the aperture ends, so a bin centre exactly on the beam edge is inside.
_EDGE_EPS = 1e-7


@_kernel
def _vote_range(yaw: float, half: float, dtheta: float) -> tuple[int, int]:
    k0 = math.ceil((yaw - half) / dtheta - _EDGE_EPS)
    k1 = math.floor((yaw + half) / dtheta + _EDGE_EPS)
    return k0, k1


@_kernel
def _vote_cell(
    x: float, y: float, r: float, k: int, dtheta: float, rho_step: float, n_rho: int, n_half: int
) -> tuple[int, int]:
    """(rho row, theta column) of the tangent line at full-circle bin k; the row may be outside [0, n_rho)."""
    th = k * dtheta
    rho = r + x * math.cos(th) + y * math.sin(th)
    kt = k % (2 * n_half)
    if kt >= n_half:
        kt -= n_half
        rho = -rho
    return math.floor(rho / rho_step + 0.5) + n_rho // 2, kt


@_kernel
def _vote_cells(
    sx: np.ndarray, sy: np.ndarray, yaw: np.ndarray, r: np.ndarray, half: np.ndarray,
    rho_step: float, n_rho: int, n_half: int,
) -> np.ndarray:
    """Arc voting (7.4): ``(n, n_votes) int64`` flat cells ``row * n_half + column`` each return votes for, in
    increasing bin order, -1 where a vote falls outside the accumulator or the return has fewer votes."""
    dtheta = math.pi / n_half
    n = sx.shape[0]
    n_votes = 1
    for i in range(n):
        k0, k1 = _vote_range(yaw[i], half[i], dtheta)
        n_votes = max(n_votes, k1 - k0 + 1)
    out = np.full((n, n_votes), -1, dtype=np.int64)
    for i in range(n):
        k0, k1 = _vote_range(yaw[i], half[i], dtheta)
        for j in range(k1 - k0 + 1):
            ir, kt = _vote_cell(sx[i], sy[i], r[i], k0 + j, dtheta, rho_step, n_rho, n_half)
            if 0 <= ir < n_rho:
                out[i, j] = ir * n_half + kt
    return out


@_kernel
def _box_cells(c: int, n_rho: int, n_half: int, out: np.ndarray) -> int:
    """Flat cells of the 3x3 box around flat cell c (theta wraps onto the mirrored rows) into ``out[:9]``;
    returns how many (rows outside the accumulator are left out). The relation is symmetric."""
    i, k = c // n_half, c % n_half
    count = 0
    for dk in (-1, 0, 1):
        kk = k + dk
        mirror = kk < 0 or kk >= n_half
        kk = kk % n_half
        for di in (-1, 0, 1):
            ii = n_rho - 1 - (i + di) if mirror else i + di
            if 0 <= ii < n_rho:
                out[count] = ii * n_half + kk
                count += 1
    return count


@_kernel
def _box_sums(acc: np.ndarray) -> np.ndarray:
    """``(n_rho, n_half) int64`` 3x3 box sums of ``acc`` (theta wraps onto the mirrored rows, rho does not)."""
    n_rho, n_half = acc.shape
    flat = acc.ravel()
    out = np.zeros(n_rho * n_half, dtype=np.int64)
    nb = np.empty(9, dtype=np.int64)
    for c in range(n_rho * n_half):
        for j in range(_box_cells(c, n_rho, n_half, nb)):
            out[c] += flat[nb[j]]
    return out.reshape(n_rho, n_half)


@_kernel
def _extract_peaks(
    sx: np.ndarray, sy: np.ndarray, yaw: np.ndarray, r: np.ndarray, half: np.ndarray,
    rho_step: float, n_rho: int, n_half: int, min_votes: int, max_peaks: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The peak loop of 7.5: vote every return; repeat: the cell of the largest 3x3 box sum (ties: the larger
    count, then the lower flat index), its supporters (the active returns voting inside that box), remove
    their votes.

    Returns ``labels`` ``(n,) int32`` (peak index of each return, -1 none) and ``peaks`` ``(p, 3) int64``
    [rho row, theta column, box sum], in the order found. Stops when the best box sum is below ``min_votes``
    (>= 1) or after ``max_peaks``; each round removes at least one return, so it ends. The box sums are
    updated with the removals and the supporters found through a cell -> returns index, so a round costs a
    scan of the accumulator plus the supporters' votes, not a pass over all returns.
    """
    n = sx.shape[0]
    cells = _vote_cells(sx, sy, yaw, r, half, rho_step, n_rho, n_half)
    n_cells = n_rho * n_half
    acc = np.zeros(n_cells, dtype=np.int64)
    for i in range(n):
        for j in range(cells.shape[1]):
            if cells[i, j] >= 0:
                acc[cells[i, j]] += 1
    start = np.zeros(n_cells + 1, dtype=np.int64)
    for c in range(n_cells):
        start[c + 1] = start[c] + acc[c]
    fill = start[:-1].copy()
    ids = np.empty(start[n_cells], dtype=np.int64)
    for i in range(n):
        for j in range(cells.shape[1]):
            c = cells[i, j]
            if c >= 0:
                ids[fill[c]] = i
                fill[c] += 1
    box = _box_sums(acc.reshape(n_rho, n_half)).ravel()
    active = np.ones(n, dtype=np.bool_)
    labels = np.full(n, -1, dtype=np.int32)
    peaks = np.zeros((max(max_peaks, 0), 3), dtype=np.int64)
    nb = np.empty(9, dtype=np.int64)
    nb2 = np.empty(9, dtype=np.int64)
    sup = np.empty(n, dtype=np.int64)
    n_found = 0
    for p in range(max_peaks):
        best = 0
        for c in range(1, n_cells):
            if box[c] > box[best] or (box[c] == box[best] and acc[c] > acc[best]):
                best = c
        if box[best] < max(min_votes, 1):
            break
        n_sup = 0
        for j in range(_box_cells(best, n_rho, n_half, nb)):
            for q in range(start[nb[j]], start[nb[j] + 1]):
                i = ids[q]
                if active[i]:
                    active[i] = False
                    labels[i] = p
                    sup[n_sup] = i
                    n_sup += 1
        peaks[p, 0], peaks[p, 1], peaks[p, 2] = best // n_half, best % n_half, box[best]
        for a in range(n_sup):
            for j in range(cells.shape[1]):
                c = cells[sup[a], j]
                if c >= 0:
                    acc[c] -= 1
                    for b in range(_box_cells(c, n_rho, n_half, nb2)):
                        box[nb2[b]] -= 1
        n_found = p + 1
    return labels, peaks[:n_found].copy()


@_kernel
def _isolation_keep(px: np.ndarray, py: np.ndarray, radius_m: float) -> np.ndarray:
    """``(n,) bool``: points with another point within ``radius_m`` (docs/algorithms.md §7.2 isolation filter)."""
    n = px.shape[0]
    keep = np.zeros(n, dtype=np.bool_)
    order = np.argsort(px, kind="mergesort")
    r2 = radius_m * radius_m
    for a in range(n):
        i = order[a]
        for b in range(a + 1, n):
            j = order[b]
            if px[j] - px[i] > radius_m:
                break
            dx = px[j] - px[i]
            dy = py[j] - py[i]
            if dx * dx + dy * dy <= r2:
                keep[i] = True
                keep[j] = True
    return keep


@_kernel
def _edge_end(
    tau: np.ndarray, d: np.ndarray, r: np.ndarray, sigma: np.ndarray, search_m: float, step_m: float,
    min_gain: float,
) -> float:
    """Upper end tau_e of a wall seen by returns at foot positions ``tau`` with perpendicular distances ``d``,
    ranges ``r`` and range noise ``sigma``. Edge model: range d inside the wall, ``sqrt(d^2 + (tau - tau_e)^2)``
    for sensors past its end whose beam still holds the end point. tau_e runs over a ``step_m`` grid down
    from the last foot to ``search_m`` before it, scored by the chi-square of the returns in that stretch;
    the last foot is kept unless some tau_e lowers the chi-square by more than ``min_gain`` (one more
    parameter must pay for itself: sparse noisy returns alone do not shorten a wall)."""
    t_max = float(tau.max())
    base = np.inf
    best_chi2 = np.inf
    best = t_max
    for j in range(int(search_m / step_m) + 1):
        te = t_max - j * step_m
        chi2 = 0.0
        for i in range(tau.shape[0]):
            if tau[i] < t_max - search_m:
                continue
            x = max(tau[i] - te, 0.0)
            e = (r[i] - math.sqrt(d[i] * d[i] + x * x)) / sigma[i]
            chi2 += e * e
        if j == 0:
            base = chi2
        if chi2 < best_chi2:
            best_chi2 = chi2
            best = te
    return best if best_chi2 < base - min_gain else t_max


@_kernel
def _free_feet(
    sx: np.ndarray, sy: np.ndarray, yaw: np.ndarray, r: np.ndarray, half: np.ndarray,
    rho: float, theta: float, tau0: float, tau1: float, min_d: float, max_d: float, sigma_rel: float,
    sigma_abs: float, n_sigma: float,
) -> np.ndarray:
    """Feet (tau along the line, ascending) of the returns that saw through the segment: the perpendicular
    from the sensor to the line lies inside the beam, its foot inside [tau0, tau1], its length d in
    [min_d, max_d], and the range (inf = no echo) exceeds ``d + n_sigma (sigma_rel d + sigma_abs)``. A wall
    at normal incidence inside the beam always echoes, so each such return contradicts the wall at its foot."""
    c, s = math.cos(theta), math.sin(theta)
    out = np.empty(sx.shape[0], dtype=np.float64)
    count = 0
    for i in range(sx.shape[0]):
        dist = rho - (sx[i] * c + sy[i] * s)
        d = abs(dist)
        if d < min_d or d > max_d:
            continue
        t = -sx[i] * s + sy[i] * c
        if t < tau0 or t > tau1:
            continue
        look = theta if dist > 0 else theta + math.pi
        off = (look - yaw[i] + math.pi) % (2.0 * math.pi) - math.pi
        if abs(off) > half[i]:
            continue
        if r[i] > d + n_sigma * (sigma_rel * d + sigma_abs):
            out[count] = t
            count += 1
    return np.sort(out[:count])


@_kernel
def _n_positions(x: np.ndarray, y: np.ndarray, sep_m: float, need: int) -> int:
    """Distinct positions among ``(x, y)``: greedily in order, a point counts if it is at least ``sep_m`` from
    every point counted before; counting stops at ``need``."""
    kx = np.empty(max(need, 0), dtype=np.float64)
    ky = np.empty(max(need, 0), dtype=np.float64)
    count = 0
    for i in range(x.shape[0]):
        if count >= need:
            break
        far = True
        for j in range(count):
            if (x[i] - kx[j]) ** 2 + (y[i] - ky[j]) ** 2 < sep_m * sep_m:
                far = False
                break
        if far:
            kx[count] = x[i]
            ky[count] = y[i]
            count += 1
    return count


@_kernel
def _row_cells(
    x: np.ndarray, y: np.ndarray, yaw: np.ndarray, r: np.ndarray, half: np.ndarray, reliable_m: float,
    cell_m: float, margin_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cells each return joins: ``(k, 2) int64`` cell keys, ``(k,) int64`` return index and ``(k,) bool``
    voter flag, by return. A return joins every cell whose box grown by ``margin_m`` meets the bounding box of
    its beam sector (the sensor and the arc at ``min(r, reliable_m)``, from its two edges and its axis); it
    votes there if its range is at most ``reliable_m`` and the bounding box of that arc meets the grown box."""
    n = x.shape[0]
    keys = []
    rows = []
    votes = []
    for i in range(n):
        reach = min(r[i], reliable_m)
        ax0 = ax1 = x[i] + reach * math.cos(yaw[i])
        ay0 = ay1 = y[i] + reach * math.sin(yaw[i])
        for a in (yaw[i] - half[i], yaw[i] + half[i]):
            ex, ey = x[i] + reach * math.cos(a), y[i] + reach * math.sin(a)
            ax0, ax1, ay0, ay1 = min(ax0, ex), max(ax1, ex), min(ay0, ey), max(ay1, ey)
        i0 = math.floor((min(ax0, x[i]) - margin_m) / cell_m)
        i1 = math.floor((max(ax1, x[i]) + margin_m) / cell_m)
        j0 = math.floor((min(ay0, y[i]) - margin_m) / cell_m)
        j1 = math.floor((max(ay1, y[i]) + margin_m) / cell_m)
        for ci in range(i0, i1 + 1):
            for cj in range(j0, j1 + 1):
                keys.append((ci, cj))
                rows.append(i)
                meets = (ax0 <= (ci + 1) * cell_m + margin_m and ax1 >= ci * cell_m - margin_m
                         and ay0 <= (cj + 1) * cell_m + margin_m and ay1 >= cj * cell_m - margin_m)
                votes.append(meets and r[i] <= reliable_m)
    k = len(rows)
    out_keys = np.empty((k, 2), dtype=np.int64)
    out_rows = np.empty(k, dtype=np.int64)
    out_votes = np.empty(k, dtype=np.bool_)
    for j in range(k):
        out_keys[j, 0], out_keys[j, 1] = keys[j]
        out_rows[j] = rows[j]
        out_votes[j] = votes[j]
    return out_keys, out_rows, out_votes
