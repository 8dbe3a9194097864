"""The sonar beam's cell terms shared by every halting-model kernel (docs/sensor_model.md). Private: numba
helpers for services.mapper.kernels, kernels_uncertain and kernels_ir.

A cell is a square of side s, not a point: a surface inside it may lie anywhere in it. Seen from the sensor,
a cell whose centre is at range r and offset (dx, dy) covers the ranges [r - e, r + e] and the bearings
[phi - e / r, phi + e / r] to first order, with e = (s / 2) (|dx| + |dy|) / r (the square's support in the
direction of the line of sight, which equals its support across it). So:

- ``angular_factor``: the beam's sensitivity g over the cell: E[g(phi + x)] with x ~ N(0, tau^2 + delta^2 /
  3), the cell's angular extent delta = e / r as a uniform of equal variance, and tau^2 the bearing
  uncertainty of the sensor (0 for the conventional update); g is 1 on the axis, Gaussian with
  sigma_phi, and 0 outside the nominal aperture. P(H | o) of the cell is a0 times it.
- ``range_weight``: the density of the reading R if the beam halts at the cell: the surface's range is
  uniform on [r - e, r + e], the reading adds N(0, sigma^2) (sigma^2 the sensor's noise plus the range
  variance of the sensor position): (Phi((r + e - R) / sigma) - Phi((r - e - R) / sigma)) / (2 e).
- ``prior_logit``: the map stores each cell's evidence (its log-likelihood ratio); the chance that a cell
  stops the beam is taken from its posterior under a sparse prior p0 = min(0.5, surface density * s): most
  cells of a band are free (walls are thin), so at fine cells an even prior would let every echo be
  explained by some other cell of its band.

Every function is branch-free arithmetic (no libm call but sqrt) so the row loops that use it vectorise.
"""

from __future__ import annotations

import math

from numba import njit

_inline = njit(inline="always", cache=True, nogil=True, error_model="numpy")
_SQRT1_2 = 1.0 / math.sqrt(2.0)
_INV_SQRT3 = 1.0 / math.sqrt(3.0)
# Below this the sparse prior stops shrinking (a 1 mm grid would otherwise never mark anything).
PRIOR_MIN = 1e-3
PRIOR_MAX = 0.5


@_inline
def exp_neg(y: float) -> float:
    """e^y for -60 <= y <= ~0.01 (clamped below) to 1e-13 relative: Taylor of e^(y/128), squared 7 times."""
    r = max(y, -60.0) * (1.0 / 128.0)
    p = 1.0 / 6227020800.0
    for c in (479001600.0, 39916800.0, 3628800.0, 362880.0, 40320.0, 5040.0, 720.0, 120.0, 24.0, 6.0, 2.0):
        p = p * r + 1.0 / c
    p = (p * r + 1.0) * r + 1.0
    for _ in range(7):
        p = p * p
    return p


@_inline
def erfc_pos(z: float) -> float:
    """erfc(z) for z >= 0 to 1.2e-7 relative (Numerical Recipes' erfcc: a Chebyshev fit of erfc e^(z^2))."""
    t = 1.0 / (1.0 + 0.5 * z)
    p = 0.17087277
    for c in (-0.82215223, 1.48851587, -1.13520398, 0.27886807, -0.18628806, 0.09678418, 0.37409196,
              1.00002368, -1.26551223):  # fmt: skip
        p = p * t + c
    return t * exp_neg(min(-z * z + p, 0.0))


@_inline
def norm_cdf(x: float) -> float:
    """Phi(x), the standard normal distribution function, to 6e-8 absolute."""
    h = 0.5 * erfc_pos(abs(x) * _SQRT1_2)
    return 1.0 - h if x >= 0.0 else h


@_inline
def cell_extent(dx: float, dy: float, r: float, half_cell_m: float) -> float:
    """e: half the range (and cross-range) extent of a cell at offset (dx, dy), range r, from the sensor."""
    return half_cell_m * (abs(dx) + abs(dy)) / max(r, 1e-300)


@_inline
def angular_sd(e: float, r: float, tau2: float) -> float:
    """sqrt(tau^2 + delta^2 / 3), delta = e / r: the spread of a surface's bearing inside the cell."""
    d = e / max(r, 1e-300)
    return math.sqrt(tau2 + d * d * (1.0 / 3.0))


@_inline
def angular_factor(phi: float, half: float, sd: float, isp2: float) -> float:
    """E[g(phi + x)], x ~ N(0, sd^2), phi >= 0, for the beam profile g(y) = exp(-y^2 isp2 / 2) on |y| <= half
    (0 outside; isp2 = 1 / sigma_phi^2, 0 for a flat profile): the cell's surface inside the beam, weighted
    by the beam's sensitivity. The Gaussian product rule gives it in closed form."""
    t = max(sd, 1e-300)
    k = 1.0 / (1.0 + t * t * isp2)
    mu = phi * k
    ist = 1.0 / (t * math.sqrt(k))
    inside = norm_cdf((half - mu) * ist) - norm_cdf((-half - mu) * ist)
    return max(math.sqrt(k) * exp_neg(-0.5 * phi * phi * k * isp2) * inside, 0.0)


@_inline
def range_weight(r: float, e: float, rng: float, isig: float) -> float:
    """Density (1/m) of the reading ``rng`` if the beam halts at a cell covering ranges [r - e, r + e];
    ``isig`` = 1 / sigma of the reading."""
    m = norm_cdf((r + e - rng) * isig) - norm_cdf((r - e - rng) * isig)
    return max(m, 0.0) / (2.0 * max(e, 1e-300))


@_inline
def occupancy(lv: float, l0: float) -> float:
    """The cell's occupancy under the sparse prior: sigmoid(evidence + logit p0), overflow-free."""
    x = lv + l0
    e = exp_neg(-abs(x))
    return 1.0 / (1.0 + e) if x >= 0.0 else e / (1.0 + e)


@_inline
def free_weight(r: float, full_m: float, zero_m: float) -> float:
    """Weight of empty-region evidence at range r: 1 up to ``full_m``, falling linearly to 0 at ``zero_m``
    (long echoes are often multipath: beyond a reliable range the beam may not have been where its range
    says)."""
    return min(max((zero_m - r) / max(zero_m - full_m, 1e-12), 0.0), 1.0)


def prior_occupancy(surface_per_m: float, resolution_m: float) -> float:
    """p0 = surface density x cell size, within [PRIOR_MIN, PRIOR_MAX] (python side, for wrappers and docs)."""
    return min(max(surface_per_m * resolution_m, PRIOR_MIN), PRIOR_MAX)


@njit(cache=True, nogil=True)
def prior_logit(surface_per_m: float, resolution_m: float) -> float:
    """logit(p0) of ``prior_occupancy`` (kernel side)."""
    p = min(max(surface_per_m * resolution_m, PRIOR_MIN), PRIOR_MAX)
    return math.log(p / (1.0 - p))


__all__ = [
    "PRIOR_MAX",
    "PRIOR_MIN",
    "angular_factor",
    "angular_sd",
    "cell_extent",
    "erfc_pos",
    "exp_neg",
    "free_weight",
    "norm_cdf",
    "occupancy",
    "prior_logit",
    "prior_occupancy",
    "range_weight",
]
