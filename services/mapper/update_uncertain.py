"""Public entry point of the position-uncertainty update (docs/algorithms.md §3): validate, plan tiles, run
mapper.kernels_uncertain. Window planning and input checks are those of mapper.update."""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import ArrayLike

from schemas.models import UNCERTAIN_MODELS, OrderingName, UncertainModel
from services.mapper import kernels_uncertain as ku
from services.mapper.sensor_model import SonarModelParams, packed_params
from services.mapper.tiles import TileMap
from services.mapper.update import MAX_REACH_CELLS, run_windows, validated_readings
from services.runtime.errors import BadRequestError
from services.runtime.geometry import K2_90

Ordering = OrderingName

_ORDERINGS = {"hard": ku.ORDER_HARD, "soft": ku.ORDER_SOFT, "soft_pblk": ku.ORDER_SOFT_PBLK}
# 3.7.1: P_ord is fractional only within 1.5 cell diagonals; 3.3 item 3: the probit Pblk within 1 m.
BAND_DIAGONALS = 1.5
PBLK_NEAR_M = 1.0
# 3.7.1's soft-order steepness and 3.4's footprint scale (option B): the defaults of every caller.
K_ORD = 5.091
KAPPA = 2.146


def _covariances(sensor_covs: ArrayLike, n: int) -> np.ndarray:
    """(n, 3, 3) finite, symmetric, positive semi-definite covariances (symmetrised)."""
    try:
        covs = np.asarray(sensor_covs, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        msg = f"sensor_covs must be numeric: {exc}"
        raise BadRequestError(msg) from exc
    if covs.shape != (n, 3, 3):
        msg = f"sensor_covs must have shape ({n}, 3, 3), got {covs.shape}"
        raise BadRequestError(msg)
    sym = np.empty((n, 3, 3))
    if ku._covariances_plainly_valid(np.ascontiguousarray(covs), sym):  # the common case, cheaply
        return sym
    if not np.isfinite(covs).all():
        msg = "sensor_covs must be finite"
        raise BadRequestError(msg)
    scale = np.abs(covs).max(axis=(1, 2), initial=0.0)
    if (np.abs(covs - covs.transpose(0, 2, 1)).max(axis=(1, 2), initial=0.0) > 1e-9 * scale + 1e-300).any():
        msg = "sensor_covs must be symmetric"
        raise BadRequestError(msg)
    covs = 0.5 * (covs + covs.transpose(0, 2, 1))
    if n and (np.linalg.eigvalsh(covs).min(axis=1) < -1e-9 * scale).any():
        msg = "sensor_covs must be positive semi-definite"
        raise BadRequestError(msg)
    return covs


def _lambda_max(sxx: np.ndarray, sxy: np.ndarray, syy: np.ndarray) -> np.ndarray:
    return np.asarray(0.5 * (sxx + syy) + np.hypot(0.5 * (sxx - syy), sxy))


def uncertainty_terms(model: UncertainModel, covs: np.ndarray, kappa: float) -> np.ndarray:
    """(n, N_UNC) per-reading terms of the kernel (layout: kernels_uncertain.U_*).

    uncertainty: S = kappa^2 Sigma_xy, s_tt = kappa^2 Sigma_tt (3.4). case4: S = 0, s_tt = 0 and the
    range variance widened by a_maj^2 = K2_90 lambda_max(Sigma_xy), the 90% semi-major axis (3.8).
    The update computes them with kernels_uncertain._terms_and_reach; this numpy form is its readable
    twin (tests/unit/test_uncertain_kernels.py checks they agree bit for bit).
    """
    n = covs.shape[0]
    unc = np.zeros((n, ku.N_UNC))
    pxx, pxy, pyy = covs[:, 0, 0], covs[:, 0, 1], covs[:, 1, 1]
    unc[:, ku.U_PXX], unc[:, ku.U_PXY], unc[:, ku.U_PYY] = pxx, pxy, pyy
    if model == "case4":
        unc[:, ku.U_V0] = K2_90 * np.maximum(_lambda_max(pxx, pxy, pyy), 0.0)
    else:
        k2 = kappa * kappa
        unc[:, ku.U_SXX], unc[:, ku.U_SXY], unc[:, ku.U_SYY] = k2 * pxx, k2 * pxy, k2 * pyy
        unc[:, ku.U_STT] = k2 * np.maximum(covs[:, 2, 2], 0.0)
        unc[:, ku.U_LAM] = np.maximum(_lambda_max(k2 * pxx, k2 * pxy, k2 * pyy), 0.0)
    return unc


def integrate_readings_uncertain(  # noqa: PLR0917 (positional like update.integrate_readings)
    tilemap: TileMap,
    model: UncertainModel,
    sensor_poses: ArrayLike,
    sensor_covs: ArrayLike,
    ranges_m: ArrayLike,
    echo: ArrayLike,
    beam_width_rad: ArrayLike,
    min_range_m: ArrayLike,
    max_range_m: ArrayLike,
    params: SonarModelParams,
    *,
    ordering: Ordering = "hard",
    k_ord: float = K_ORD,
    kappa: float = KAPPA,
) -> int:
    """Integrate n readings with uncertain sensor poses, in order, into ``tilemap``; return cell updates.

    As ``update.integrate_readings`` plus sensor_covs (n, 3, 3) float64, the covariance of each sensor
    pose [x_m, y_m, yaw_rad] (docs/algorithms.md §1.5). model "uncertainty": the expanded footprint (option B
    of 3.4, scale ``kappa``) and Eq. 20 with the cell order ``ordering`` (hard: exact O(N log N), soft:
    P_ord with K = ``k_ord``, soft_pblk: the probit Pblk within 1 m of the sensor); "case4": the
    conventional halting model with the occupied region widened by the 90% semi-major axis (3.8), hard
    order only. With zero covariances both reproduce the conventional halting model. Raises
    BadRequestError on bad input, before anything is written. The caller holds the map's lock.
    """
    if model not in UNCERTAIN_MODELS:
        msg = f"model must be 'uncertainty' or 'case4', got {model!r}"
        raise BadRequestError(msg)
    if ordering not in _ORDERINGS:
        msg = f"ordering must be 'hard', 'soft' or 'soft_pblk', got {ordering!r}"
        raise BadRequestError(msg)
    if model == "case4" and ordering != "hard":
        msg = "case4 is the conventional model: it has the hard cell order only"
        raise BadRequestError(msg)
    if not isinstance(params, SonarModelParams):
        msg = f"params must be SonarModelParams, got {type(params).__name__}"
        raise BadRequestError(msg)
    for name, value in (("k_ord", k_ord), ("kappa", kappa)):
        if not (isinstance(value, (int, float)) and 0.0 < value < 1e3):
            msg = f"{name} must be a number in (0, 1000), got {value!r}"
            raise BadRequestError(msg)
    rd = validated_readings(tilemap, sensor_poses, ranges_m, echo, beam_width_rad, min_range_m, max_range_m)
    covs = _covariances(sensor_covs, rd.n)
    if rd.n == 0:
        return 0
    return _integrate(tilemap, model, rd.poses, covs, rd.ranges, rd.echo_u8, rd.beam, rd.rmin, rd.rmax, params,
                      ordering, float(k_ord), float(kappa))


def integrate_mapper_readings(  # noqa: PLR0917 (positional like integrate_readings_uncertain)
    tilemap: TileMap,
    model: UncertainModel,
    sensor_poses: np.ndarray,
    sensor_covs: np.ndarray,
    ranges_m: np.ndarray,
    echo: np.ndarray,
    beam_width_rad: np.ndarray,
    min_range_m: np.ndarray,
    max_range_m: np.ndarray,
    params: SonarModelParams,
    ordering: Ordering = "hard",
) -> int:
    """``integrate_readings_uncertain`` for the mapper's own arrays, without its per-call input checks.

    The mapper builds these from wire messages the ingest validated (finite poses, ranges within the
    sensor's limits, beam widths and limits of a checked config): C-contiguous float64 (n, 3) poses,
    (n,) ranges with 0 where ``echo`` (bool) is False, covariances (n, 3, 3) from ``scan_prep.uncertain_scan_packed``.
    The covariances are still checked (and symmetrised) in one jitted pass, falling back to the public
    checks; the rest of the update is the same code as the public entry point, so the result is the
    same bit for bit (tests/unit/test_uncertain_kernels.py).
    """
    n = sensor_poses.shape[0]
    if n == 0:
        return 0
    covs = np.empty((n, 3, 3))
    if not ku._covariances_plainly_valid(sensor_covs, covs):
        covs = _covariances(sensor_covs, n)
    return _integrate(tilemap, model, sensor_poses, covs, ranges_m, echo.view(np.uint8), beam_width_rad,
                      min_range_m, max_range_m, params, ordering, K_ORD, KAPPA)


def _integrate(  # noqa: PLR0917
    tilemap: TileMap, model: UncertainModel, poses: np.ndarray, covs: np.ndarray, ranges: np.ndarray,
    echo_u8: np.ndarray, beam: np.ndarray, rmin: np.ndarray, rmax: np.ndarray, params: SonarModelParams,
    ordering: Ordering, k_ord: float, kappa: float,
) -> int:
    """The update proper of valid readings (n >= 1): terms, footprints, then the kernel per window."""
    res = tilemap.resolution_m
    unc = np.empty((poses.shape[0], ku.N_UNC))  # zeroed by _terms_and_reach, without letting the GIL go
    # uncertainty_terms and the footprint's reach check, in one jitted pass.
    if not ku._terms_and_reach(model == "case4", covs, kappa, K2_90, ranges, echo_u8, rmax, params.sigma_r_rel,
                               params.sigma_r_abs_m, params.window_sigmas, res, MAX_REACH_CELLS * res, unc):
        msg = f"sensor_covs too large: an expanded footprint reaches more than {MAX_REACH_CELLS} cells"
        raise BadRequestError(msg)
    packed = packed_params(params)
    opts = _opts(ordering, k_ord)
    boxes = ku._footprint_bboxes_unc(res, poses, ranges, echo_u8, beam, rmin, rmax, unc, packed)
    tc = tilemap.tile_cells

    def call(pool: np.ndarray, lut: np.ndarray, tx0: int, ty0: int, lo: int, hi: int) -> int:  # noqa: PLR0917
        sl = slice(lo, hi)
        return int(ku._update_uncertain(pool, lut, tx0, ty0, tc, res, poses[sl], ranges[sl], echo_u8[sl], beam[sl],
                                        rmin[sl], rmax[sl], unc[sl], packed, opts))  # fmt: skip

    return run_windows(tilemap, boxes, call)


@functools.lru_cache(maxsize=64)
def _opts(ordering: Ordering, k_ord: float) -> np.ndarray:
    """The kernel's options array (cached: it depends on two settings only)."""
    opts = np.zeros(ku.N_OPTS)
    opts[ku.O_ORDER], opts[ku.O_K] = _ORDERINGS[ordering], k_ord
    opts[ku.O_BAND], opts[ku.O_NEAR] = BAND_DIAGONALS, PBLK_NEAR_M
    return opts  # writable, as the kernel's compiled signature has it: callers never write to it
