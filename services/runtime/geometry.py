"""The 90 % confidence ellipse of a position covariance: numpy only, shared by the mapper (its pose
uncertainty) and the api (a robot's ellipse in GET /v1/robots/{id}), so the api needs no mapper module."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from services.runtime.errors import BadRequestError

# chi-square quantile, 2 dof, 0.90: the 90% ellipse is d^T C^-1 d <= K2_90 (1.6).
K2_90 = -2.0 * math.log(0.10)


def ellipse90(c2: ArrayLike) -> tuple[float, float, float]:
    """(semi_major_m, semi_minor_m, angle_rad of the major axis) of the 90% region of a 2x2 covariance."""
    c = np.asarray(c2, dtype=np.float64)
    if c.shape != (2, 2) or not np.isfinite(c).all():
        msg = f"ellipse90 needs a finite (2, 2) covariance, got shape {c.shape}"
        raise BadRequestError(msg)
    a, b, d = c[0, 0], 0.5 * (c[0, 1] + c[1, 0]), c[1, 1]
    mid, rad = 0.5 * (a + d), math.hypot(0.5 * (a - d), b)
    l1, l2 = max(mid + rad, 0.0), max(mid - rad, 0.0)
    return math.sqrt(K2_90 * l1), math.sqrt(K2_90 * l2), 0.5 * math.atan2(2.0 * b, a - d)
