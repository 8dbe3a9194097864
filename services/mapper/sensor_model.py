"""Parameters of the sonar sensor models (docs/sensor_model.md) and their packing for the kernels.

The kernels take every parameter as one float64 array (``pack_params``): numba then compiles one
specialisation for all parameter values.

The optional outlier floor of docs/algorithms.md §2.6 (eps_M) is not offered: it is not scale invariant, so it would
undo the cancellation of the reach probability S that makes the kernel O(occupied region) instead of
O(footprint). Long echoes are handled by the free-evidence range instead (``free_full_m``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np

from schemas.grid import L_MAX
from services.mapper.beam_model import prior_occupancy
from services.runtime.errors import BadRequestError

NoEcho = Literal["skip", "free"]

# Widest cone the kernels accept (the wire schema's limit): keeps tan(phi/2) <= tan(30 deg) inside the
# range of the rational arctangent the kernels use.
MAX_BEAM_WIDTH_RAD = 2.0 * math.pi / 3.0

# Layout of the packed parameter array.
P_A0 = 0
P_B = 1
P_SIGMA_R_REL = 2
P_SIGMA_R_ABS = 3
P_WINDOW_SIGMAS = 4
P_L_MAX = 5
P_Q_MAX = 6
P_L_FREE = 7
P_L_OCC = 8
P_H_SLOPE = 9
P_NO_ECHO_FREE = 10
P_FREE_RANGE_FRAC = 11
P_FREE_WEIGHT = 12
P_SURFACE_PER_M = 13
P_FREE_FULL_M = 14
P_FREE_ZERO_M = 15
P_SIGMA_PHI_FRAC = 16
P_SIGMA_PHI_BAND_FRAC = 17
P_TABLE_INV_H = 18
P_HEADER = 19
# The packed array ends with a piecewise-cubic table of the empty-region evidence ln((1 - a) / (1 - b)) of
# a cell at x = |phi| / sigma_phi, a = b + (a0 - b) exp(-x^2 / 2), over x in [0, X_MAX] (the aperture's
# edge at the smallest sigma_phi_frac; beyond it the last value): 4 coefficients per interval.
TABLE_INTERVALS = 1024



@dataclass(frozen=True)
class SonarModelParams:
    """Sensor-model constants; docs/sensor_model.md derives them and says which are engineering choices.

    Halting model: P(H | o) = a0 times the beam's sensitivity over the cell (1 on the axis, Gaussian with
    sigma_phi = sigma_phi_frac x beam width, 0 outside the aperture; sigma_phi_frac 0: flat), b = P(H | not
    occupied); the reading's noise sigma_n(R) = sigma_r_rel R + sigma_r_abs_m; the occupied region holds
    the cells whose range extent comes within window_sigmas sigma_n of R; a cell's chance to stop the beam
    uses the sparse prior p0 = surface_per_m x cell size (at most 0.5); empty-region evidence has full
    weight up to free_full_m and falls linearly to 0 at free_zero_m. q is clamped to q_max.
    Simplified model (the textbook inverse model): cells whose range extent ends more than sigma_n before R
    get l_free, the other cells whose extent reaches R get l_occ, both scaled by g(phi) = max(0, 1 - (2 phi /
    beta)^2) and h(r) = 1 - h_slope r / r_max (and the free weight).
    No-echo and max-range readings: ``skip``, or ``free``: only the empty-region evidence, scaled by
    free_weight, for cells up to free_range_frac * r_max.
    """

    a0: float = 0.7
    b: float = 0.005
    sigma_r_rel: float = 0.005
    sigma_r_abs_m: float = 0.005
    window_sigmas: float = 2.5
    l_max: float = L_MAX
    q_max: float = 1.0 - 1e-9
    l_free: float = math.log(0.35 / 0.65)
    l_occ: float = math.log(0.70 / 0.30)
    h_slope: float = 0.5
    no_echo: NoEcho = "skip"
    free_range_frac: float = 0.8
    free_weight: float = 0.5
    surface_per_m: float = 0.5
    free_full_m: float = 1.5
    free_zero_m: float = 3.0
    sigma_phi_frac: float = 0.25
    sigma_phi_band_frac: float = 0.25

    def __post_init__(self) -> None:
        checks = (
            # These bounds keep every lambda within [2^-30, 2^30], the range of the kernels' logarithm.
            (1e-9 <= self.b < self.a0 <= 1.0 - 1e-9, "need 1e-9 <= b < a0 <= 1 - 1e-9"),
            (self.sigma_r_rel >= 0.0 and self.sigma_r_abs_m > 0.0, "need sigma_r_rel >= 0 and sigma_r_abs_m > 0"),
            (0.0 < self.window_sigmas <= 10.0, "window_sigmas must be in (0, 10]"),
            (0.0 < self.l_max <= 50.0, "l_max must be in (0, 50]"),
            (0.5 <= self.q_max < 1.0, "q_max must be in [0.5, 1)"),
            (self.l_free <= 0.0 <= self.l_occ, "need l_free <= 0 <= l_occ"),
            (0.0 <= self.h_slope < 1.0, "h_slope must be in [0, 1)"),
            (self.no_echo in ("skip", "free"), "no_echo must be 'skip' or 'free'"),
            (0.0 < self.free_range_frac <= 1.0, "free_range_frac must be in (0, 1]"),
            (0.0 <= self.free_weight <= 1.0, "free_weight must be in [0, 1]"),
            (0.0 < self.surface_per_m <= 1e3, "surface_per_m must be in (0, 1000]"),
            (0.0 < self.free_full_m < self.free_zero_m <= 1e3, "need 0 < free_full_m < free_zero_m <= 1000"),
            (0.0 <= self.sigma_phi_frac <= 10.0, "sigma_phi_frac must be in [0, 10] (0: flat profile)"),
            (0.0 <= self.sigma_phi_band_frac <= 10.0, "sigma_phi_band_frac must be in [0, 10] (0: flat profile)"),
        )
        if not all(math.isfinite(v) for v in self._floats()):
            msg = "invalid SonarModelParams: every value must be finite"
            raise BadRequestError(msg)
        for ok, what in checks:
            if not ok:
                msg = f"invalid SonarModelParams: {what}"
                raise BadRequestError(msg)

    def _floats(self) -> tuple[float, ...]:
        return (self.a0, self.b, self.sigma_r_rel, self.sigma_r_abs_m, self.window_sigmas, self.l_max,
                self.q_max, self.l_free, self.l_occ, self.h_slope, self.free_range_frac, self.free_weight,
                self.surface_per_m, self.free_full_m, self.free_zero_m, self.sigma_phi_frac,
                self.sigma_phi_band_frac)  # fmt: skip

    def sigma_r_m(self, range_m: float) -> float:
        """The reading's range noise sigma_n at ``range_m`` (the cell's extent is modelled separately)."""
        return self.sigma_r_rel * range_m + self.sigma_r_abs_m

    def inv_sigma_phi2(self, beam_width_rad: float, *, band: bool = False) -> float:
        """1 / sigma_phi^2 of the empty region's (or, ``band``, the occupied region's) beam profile (0: flat)."""
        f = self.sigma_phi_band_frac if band else self.sigma_phi_frac
        return 0.0 if f == 0.0 else 1.0 / (f * beam_width_rad) ** 2

    def prior(self, resolution_m: float) -> float:
        """p0, the prior occupancy the halting models assume for a cell of ``resolution_m``."""
        return prior_occupancy(self.surface_per_m, resolution_m)


def empty_evidence(x: np.ndarray, params: SonarModelParams) -> np.ndarray:
    """ln((1 - a) / (1 - b)) of an empty-region cell at x = |phi| / sigma_phi (exact; float64)."""
    a = params.b + (params.a0 - params.b) * np.exp(-0.5 * x * x)
    return np.asarray(np.log1p(-a) - math.log1p(-params.b), dtype=np.float64)


def table_x_max(params: SonarModelParams) -> float:
    """Largest x the table covers: the aperture's edge, x = (beta / 2) / sigma_phi (1 for a flat profile)."""
    return 0.5 / params.sigma_phi_frac if params.sigma_phi_frac > 0.0 else 1.0


def _empty_evidence_table(params: SonarModelParams) -> np.ndarray:
    """Cubic Hermite pieces of ``empty_evidence`` as (TABLE_INTERVALS, 4) coefficients in the local t."""
    x_max = table_x_max(params)
    h = x_max / TABLE_INTERVALS
    x = np.linspace(0.0, x_max, TABLE_INTERVALS + 1)
    if params.sigma_phi_frac == 0.0:
        x = np.zeros_like(x)  # flat: the same evidence everywhere in the beam
    f = empty_evidence(x, params)
    a = params.b + (params.a0 - params.b) * np.exp(-0.5 * x * x)
    df = h * (a - params.b) * x / (1.0 - a)
    f0, f1, d0, d1 = f[:-1], f[1:], df[:-1], df[1:]
    c0 = f0
    c1 = d0
    c2 = 3.0 * (f1 - f0) - 2.0 * d0 - d1
    c3 = 2.0 * (f0 - f1) + d0 + d1
    return np.stack([c0, c1, c2, c3], axis=1)


@lru_cache(maxsize=16)
def _packed(params: SonarModelParams) -> np.ndarray:
    head = np.zeros(P_HEADER, dtype=np.float64)
    head[P_A0] = params.a0
    head[P_B] = params.b
    head[P_SIGMA_R_REL] = params.sigma_r_rel
    head[P_SIGMA_R_ABS] = params.sigma_r_abs_m
    head[P_WINDOW_SIGMAS] = params.window_sigmas
    head[P_L_MAX] = params.l_max
    head[P_Q_MAX] = params.q_max
    head[P_L_FREE] = params.l_free
    head[P_L_OCC] = params.l_occ
    head[P_H_SLOPE] = params.h_slope
    head[P_NO_ECHO_FREE] = 1.0 if params.no_echo == "free" else 0.0
    head[P_FREE_RANGE_FRAC] = params.free_range_frac
    head[P_FREE_WEIGHT] = params.free_weight
    head[P_SURFACE_PER_M] = params.surface_per_m
    head[P_FREE_FULL_M] = params.free_full_m
    head[P_FREE_ZERO_M] = params.free_zero_m
    head[P_SIGMA_PHI_FRAC] = params.sigma_phi_frac
    head[P_SIGMA_PHI_BAND_FRAC] = params.sigma_phi_band_frac
    head[P_TABLE_INV_H] = TABLE_INTERVALS / table_x_max(params)
    packed = np.concatenate([head, _empty_evidence_table(params).ravel()])
    packed.setflags(write=False)
    return packed


def packed_params(params: SonarModelParams) -> np.ndarray:
    """The read-only, cached float64 array the kernels read (layout: the P_* indices, then the table)."""
    return _packed(params)


def pack_params(params: SonarModelParams) -> np.ndarray:
    """A writable copy of ``packed_params``."""
    return _packed(params).copy()
