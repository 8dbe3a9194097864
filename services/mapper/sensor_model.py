"""Parameters of the two sonar sensor models (ALGORITHMS.md 2.3, 2.5, 2.6) and their packing for the kernels.

The kernels take every parameter as one float64 array (``pack_params``): numba then compiles one
specialisation for all parameter values. The array ends with a piecewise-cubic table of the empty-region
evidence of the halting model, ln((1 - a(phi)) / (1 - b)), tabulated over x = |phi| / sigma_phi (it is
independent of the beam width because sigma_phi is a fixed fraction of it); its interpolation error is
about 1e-11, far under the float32 resolution of the map.

The optional outlier floor of 2.6 (eps_M) is not offered: it is not scale invariant, so it would undo the
cancellation of the reach probability S that makes the kernel O(occupied region) instead of O(footprint).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np

from schemas.grid import L_MAX
from services.errors import BadRequestError

NoEcho = Literal["skip", "free"]

# Widest cone the kernels accept (the wire schema's limit): keeps tan(phi/2) <= tan(30 deg) inside the
# range of the rational arctangent the kernels use.
MAX_BEAM_WIDTH_RAD = 2.0 * math.pi / 3.0

# Layout of the packed parameter array.
P_A0 = 0
P_B = 1
P_SIGMA_PHI_FRAC = 2
P_SIGMA_R_REL = 3
P_SIGMA_R_ABS = 4
P_WINDOW_SIGMAS = 5
P_L_MAX = 6
P_Q_MAX = 7
P_L_FREE = 8
P_L_OCC = 9
P_H_SLOPE = 10
P_EPS_R_CELLS = 11
P_NO_ECHO_FREE = 12
P_FREE_RANGE_FRAC = 13
P_FREE_WEIGHT = 14
P_TABLE_N = 15
P_TABLE_INV_H = 16
P_HEADER = 17
# Table intervals over x in [0, 0.5 / sigma_phi_frac]: 4 cubic coefficients each.
TABLE_INTERVALS = 1024


@dataclass(frozen=True)
class SonarModelParams:
    """Sensor-model constants; the defaults are the [ENG] values of ALGORITHMS.md 2.3, 2.5 and 2.6.

    Halting model (2.2-2.4): a(phi) = a0 exp(-phi^2 / (2 sigma_phi^2)) with sigma_phi =
    sigma_phi_frac * beam width, b = P(H | not occupied), sigma_r(R)^2 = (sigma_r_rel R + sigma_r_abs_m)^2
    + s^2 / 12, occupied region |r - R| <= window_sigmas * sigma_r, q clamped to q_max.
    Simplified model (2.5): l_free / l_occ scaled by g(phi) = max(0, 1 - (2 phi / beta)^2) and
    h(r) = 1 - h_slope r / r_max, arc half-width eps_r = max(eps_r_cells * s, window_sigmas * sigma_r).
    No-echo and max-range readings (2.6): ``skip``, or ``free``: only the empty-region evidence, scaled by
    free_weight, for cells up to free_range_frac * r_max.
    """

    a0: float = 0.9
    b: float = 0.02
    sigma_phi_frac: float = 0.25
    sigma_r_rel: float = 0.01
    sigma_r_abs_m: float = 0.005
    window_sigmas: float = 2.5
    l_max: float = L_MAX
    q_max: float = 1.0 - 1e-9
    l_free: float = math.log(0.35 / 0.65)
    l_occ: float = math.log(0.70 / 0.30)
    h_slope: float = 0.5
    eps_r_cells: float = 0.5
    no_echo: NoEcho = "skip"
    free_range_frac: float = 0.8
    free_weight: float = 0.5

    def __post_init__(self) -> None:
        checks = (
            # These bounds keep every lambda within [2^-30, 2^30], the range of the kernels' logarithm.
            (1e-9 <= self.b < self.a0 <= 1.0 - 1e-9, "need 1e-9 <= b < a0 <= 1 - 1e-9"),
            (0.05 <= self.sigma_phi_frac <= 10.0, "sigma_phi_frac must be in [0.05, 10]"),
            (self.sigma_r_rel >= 0.0 and self.sigma_r_abs_m >= 0.0, "sigma_r terms must be >= 0"),
            (0.0 < self.window_sigmas <= 10.0, "window_sigmas must be in (0, 10]"),
            (0.0 < self.l_max <= 50.0, "l_max must be in (0, 50]"),
            (0.5 <= self.q_max < 1.0, "q_max must be in [0.5, 1)"),
            (self.l_free <= 0.0 <= self.l_occ, "need l_free <= 0 <= l_occ"),
            (0.0 <= self.h_slope < 1.0, "h_slope must be in [0, 1)"),
            (self.eps_r_cells >= 0.0, "eps_r_cells must be >= 0"),
            (self.no_echo in ("skip", "free"), "no_echo must be 'skip' or 'free'"),
            (0.0 < self.free_range_frac <= 1.0, "free_range_frac must be in (0, 1]"),
            (0.0 <= self.free_weight <= 1.0, "free_weight must be in [0, 1]"),
        )
        if not all(math.isfinite(v) for v in self._floats()):
            msg = "invalid SonarModelParams: every value must be finite"
            raise BadRequestError(msg)
        for ok, what in checks:
            if not ok:
                msg = f"invalid SonarModelParams: {what}"
                raise BadRequestError(msg)

    def _floats(self) -> tuple[float, ...]:
        return (self.a0, self.b, self.sigma_phi_frac, self.sigma_r_rel, self.sigma_r_abs_m,
                self.window_sigmas, self.l_max, self.q_max, self.l_free, self.l_occ, self.h_slope,
                self.eps_r_cells, self.free_range_frac, self.free_weight)  # fmt: skip

    def sigma_r_m(self, range_m: float, resolution_m: float) -> float:
        """Range noise of a reading at ``range_m``, including the s^2/12 spread inside a cell."""
        return math.sqrt((self.sigma_r_rel * range_m + self.sigma_r_abs_m) ** 2 + resolution_m**2 / 12.0)


def empty_evidence(x: np.ndarray, params: SonarModelParams) -> np.ndarray:
    """ln((1 - a) / (1 - b)) of an empty-region cell at x = |phi| / sigma_phi (exact; float64)."""
    a = params.a0 * np.exp(-0.5 * x * x)
    return np.asarray(np.log1p(-a) - math.log1p(-params.b), dtype=np.float64)


def _empty_evidence_table(params: SonarModelParams) -> np.ndarray:
    """Cubic Hermite pieces of ``empty_evidence`` as (TABLE_INTERVALS, 4) coefficients in the local t."""
    x_max = 0.5 / params.sigma_phi_frac
    h = x_max / TABLE_INTERVALS
    x = np.linspace(0.0, x_max, TABLE_INTERVALS + 1)
    f = empty_evidence(x, params)
    a = params.a0 * np.exp(-0.5 * x * x)
    df = h * a * x / (1.0 - a)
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
    head[P_SIGMA_PHI_FRAC] = params.sigma_phi_frac
    head[P_SIGMA_R_REL] = params.sigma_r_rel
    head[P_SIGMA_R_ABS] = params.sigma_r_abs_m
    head[P_WINDOW_SIGMAS] = params.window_sigmas
    head[P_L_MAX] = params.l_max
    head[P_Q_MAX] = params.q_max
    head[P_L_FREE] = params.l_free
    head[P_L_OCC] = params.l_occ
    head[P_H_SLOPE] = params.h_slope
    head[P_EPS_R_CELLS] = params.eps_r_cells
    head[P_NO_ECHO_FREE] = 1.0 if params.no_echo == "free" else 0.0
    head[P_FREE_RANGE_FRAC] = params.free_range_frac
    head[P_FREE_WEIGHT] = params.free_weight
    head[P_TABLE_N] = TABLE_INTERVALS
    head[P_TABLE_INV_H] = TABLE_INTERVALS / (0.5 / params.sigma_phi_frac)
    packed = np.concatenate([head, _empty_evidence_table(params).ravel()])
    packed.setflags(write=False)
    return packed


def packed_params(params: SonarModelParams) -> np.ndarray:
    """The read-only, cached float64 array the kernels read (layout: the P_* indices, then the table)."""
    return _packed(params)


def pack_params(params: SonarModelParams) -> np.ndarray:
    """A writable copy of ``packed_params``."""
    return _packed(params).copy()
