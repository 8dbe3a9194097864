"""Sonar + IR fusion (docs/algorithms.md §8.2-8.4): Gaussian range fusion, the per-scan planner, and
``integrate_scan``, which applies a plan with the kernels of services/mapper/kernels_ir.py.

Noise models (8.3): sigma_sonar(r) = 0.01 r + 0.005 m, sigma_ir(r) = 0.005 + 0.04 r^2 m. Gate: a sonar and
an IR range agree iff (r_s - r_ir)^2 / (s_s^2 + s_ir^2) <= chi2_1(0.99) = 6.63.

Planner modes (``plan_fusion``), per scan:

- ``independent``: no pairing; every sonar reading takes the halting update, every IR reading the IR ray
  model, and the two sum in log-odds (8.4 a).
- ``gated``: co-located sensors (a sonar and an IR within 5 cm and 5 deg, ``SensorLayout``) are paired.
  Per pair, with both readings' noise from the models above:

  1. the IR reports an echo outside its valid range [min_range_m, max_range_m): sonar only (8.3, "beyond
     it"; the IR reading is dropped);
  2. both echo and pass the gate: one fused update (8.4 b) at (xhat, sigma_hat) of inverse-variance
     fusion (8.2), in place of both readings;
  3. both echo, the gate fails and the IR sees farther (8.3, "IR for the narrow axis, sonar for the wider
     cone"): the IR reading independent, and the sonar's halting update with no occupied weight on the
     cells the IR beam saw clear, up to r_ir - 2.5 sigma_ir (``FusionRules.clear_ir_axis``; off: the sonar
     independent);
  4. the IR has no echo while the sonar sees a surface inside the IR's range: either the IR failed on a
     dark or transparent surface on its axis (8.4 a), or the sonar's echo came from off the IR's axis (a
     door jamb inside the wide cone while the IR looks through the doorway). Unless the map already holds
     the point at r_s on the IR's axis free (log-odds below ``FusionRules.free_logodds``, read before the
     scan: then the echo was off-axis), the IR's free ray stops short of the sonar's band, at
     r_s - 2.5 sigma_s - ``no_echo_margin_m`` (``FusionRules.truncate_ir_no_echo``; off: to its r_max;
     ``trust_free_map`` off: truncated whatever the map says); the sonar independent;
  5. anything else (the gate fails with the IR nearer, one of them has no echo): both independent (an IR
     no-echo is free space to its r_max at half weight).

  With both rules off this is the plain reading of 8.3: a failed gate leaves both readings independent.
- ``ci``: as ``gated``, but the pair's range comes from covariance intersection (unknown correlation).
  For a scalar range CI returns w in {0, 1}: it keeps the more precise of the two readings (by the noise
  models: the sonar beyond about 0.23 m, the IR nearer) with that reading's sigma; the IR still narrows
  the occupied region.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from schemas.models import FUSION_MODES, FusionMode
from schemas.wire import SensorSpec
from services.mapper.kernels_ir import IRModelParams, integrate_cleared, integrate_fused, integrate_ir
from services.mapper.sensor_model import SonarModelParams
from services.mapper.tiles import TileMap
from services.mapper.update import Model, integrate_readings, sensor_world_poses
from services.runtime.errors import BadRequestError

Criterion = Literal["trace", "det"]
CHI2_1_99 = 6.63
SONAR_SIGMA_REL, SONAR_SIGMA_ABS_M = 0.01, 0.005
IR_SIGMA_ABS_M, IR_SIGMA_QUAD = 0.005, 0.04
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
FloatArray = NDArray[np.float64]

# --- Gaussian fusion (8.2, 8.3) ----------------------------------------------------------------------


def sigma_sonar(range_m: ArrayLike) -> FloatArray:
    """Sonar range noise (m) at ``range_m``: 0.01 r + 0.005."""
    return SONAR_SIGMA_REL * np.asarray(range_m, dtype=np.float64) + SONAR_SIGMA_ABS_M


def sigma_ir(range_m: ArrayLike) -> FloatArray:
    """IR range noise (m) at ``range_m``: 0.005 + 0.04 r^2."""
    r = np.asarray(range_m, dtype=np.float64)
    return IR_SIGMA_ABS_M + IR_SIGMA_QUAD * r * r


def _positive(name: str, value: ArrayLike) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if not (np.all(np.isfinite(arr)) and np.all(arr > 0.0)):
        msg = f"{name} must be finite and > 0"
        raise BadRequestError(msg)
    return arr


def inverse_variance(r_s: ArrayLike, s_s: ArrayLike, r_ir: ArrayLike, s_ir: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """(xhat, sigma_hat) of two independent range estimates (8.2); scalars or broadcastable arrays."""
    vs, vi = _positive("s_s", s_s) ** 2, _positive("s_ir", s_ir) ** 2
    rs, ri = np.asarray(r_s, dtype=np.float64), np.asarray(r_ir, dtype=np.float64)
    xhat = (rs / vs + ri / vi) / (1.0 / vs + 1.0 / vi)
    return xhat, np.sqrt(1.0 / (1.0 / vs + 1.0 / vi))


def _spd(name: str, p: FloatArray) -> None:
    if not np.all(np.isfinite(p)) or not np.allclose(p, np.swapaxes(p, -1, -2)):
        msg = f"{name} must be finite and symmetric"
        raise BadRequestError(msg)
    try:
        np.linalg.cholesky(p)
    except np.linalg.LinAlgError as exc:
        msg = f"{name} must be positive definite"
        raise BadRequestError(msg) from exc


def fuse_independent(xs: ArrayLike, ps: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """P = (sum P_i^-1)^-1, x = P sum P_i^-1 x_i of k independent estimates: xs (k, d), Ps (k, d, d)
    (or xs (k,) and variances (k,)); returns x (d,), P (d, d)."""
    x = np.asarray(xs, dtype=np.float64)
    p = np.asarray(ps, dtype=np.float64)
    if x.ndim == 1:
        x, p = x[:, None], p.reshape(-1, 1, 1)
    if x.ndim != 2 or p.shape != (x.shape[0], x.shape[1], x.shape[1]) or x.shape[0] < 1:
        msg = f"need xs (k, d) and Ps (k, d, d) with k >= 1, got {x.shape} and {p.shape}"
        raise BadRequestError(msg)
    _spd("Ps", p)
    info = _inv(p)
    cov = _inv(info.sum(axis=0))
    return cov @ np.einsum("kij,kj->i", info, x), cov


def _inv(m: FloatArray) -> FloatArray:
    return np.asarray(np.linalg.inv(m), dtype=np.float64)


def _ci_cost(w: float, i1: FloatArray, i2: FloatArray, criterion: Criterion) -> float:
    cov = _inv(w * i1 + (1.0 - w) * i2)
    return float(np.trace(cov) if criterion == "trace" else np.linalg.det(cov))


def covariance_intersection(
    x1: ArrayLike, p1: ArrayLike, x2: ArrayLike, p2: ArrayLike, criterion: Criterion = "trace"
) -> tuple[FloatArray, FloatArray, float]:
    """Covariance intersection [O:JU97] of two estimates with unknown correlation: (x (d,), P (d, d), w).

    P^-1 = w P1^-1 + (1 - w) P2^-1, x = P (w P1^-1 x1 + (1 - w) P2^-1 x2), w in [0, 1] minimising tr P
    or det P. Both are convex in w, so a golden-section search finds the minimum; the end points are
    tried first, and win ties, so for scalars (where the cost is monotone in w) w is exactly 0 or 1.
    """
    if criterion not in ("trace", "det"):
        msg = f"criterion must be 'trace' or 'det', got {criterion!r}"
        raise BadRequestError(msg)
    a, b = np.atleast_1d(np.asarray(x1, dtype=np.float64)), np.atleast_1d(np.asarray(x2, dtype=np.float64))
    d = a.shape[0]
    pa = np.asarray(p1, dtype=np.float64).reshape(-1)
    pb = np.asarray(p2, dtype=np.float64).reshape(-1)
    if a.shape != (d,) or b.shape != (d,) or pa.size != d * d or pb.size != d * d:
        msg = f"need x1, x2 (d,) and P1, P2 (d, d), got {a.shape}, {b.shape}, {pa.size}, {pb.size} values"
        raise BadRequestError(msg)
    ma, mb = pa.reshape(d, d), pb.reshape(d, d)
    _spd("P1", ma)
    _spd("P2", mb)
    i1, i2 = _inv(ma), _inv(mb)
    lo, hi = 0.0, 1.0
    c, e = hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo)
    fc, fe = _ci_cost(c, i1, i2, criterion), _ci_cost(e, i1, i2, criterion)
    while hi - lo > 1e-10:
        if fc <= fe:
            hi, e, fe = e, c, fc
            c = hi - _GOLDEN * (hi - lo)
            fc = _ci_cost(c, i1, i2, criterion)
        else:
            lo, c, fc = c, e, fe
            e = lo + _GOLDEN * (hi - lo)
            fe = _ci_cost(e, i1, i2, criterion)
    best_w, best_f = 0.0, _ci_cost(0.0, i1, i2, criterion)
    for w in (1.0, 0.5 * (lo + hi)):
        f = _ci_cost(w, i1, i2, criterion)
        if f < best_f:
            best_w, best_f = w, f
    cov = _inv(best_w * i1 + (1.0 - best_w) * i2)
    return cov @ (best_w * i1 @ a + (1.0 - best_w) * i2 @ b), cov, best_w


def gate(r_s: float, s_s: float, r_ir: float, s_ir: float, chi2: float = CHI2_1_99) -> bool:
    """True iff the two ranges agree: (r_s - r_ir)^2 / (s_s^2 + s_ir^2) <= chi2 (8.3)."""
    var = float(s_s) ** 2 + float(s_ir) ** 2
    if not (var > 0.0 and math.isfinite(var)):
        msg = "gate needs finite sigmas, not both 0"
        raise BadRequestError(msg)
    return (float(r_s) - float(r_ir)) ** 2 <= chi2 * var


# --- sensor layout and planner (8.3, 8.4) ------------------------------------------------------------


@dataclass(frozen=True)
class SensorLayout:
    """A robot's sensors as arrays, in config order, and its co-located (sonar, IR) pairs ``(k, 2)``."""

    kinds: tuple[str, ...]
    mounts: FloatArray
    beam_width_rad: FloatArray
    min_range_m: FloatArray
    max_range_m: FloatArray
    pairs: NDArray[np.int64]

    @classmethod
    def from_sensors(
        cls, sensors: Sequence[SensorSpec], max_offset_m: float = 0.05, max_yaw_deg: float = 5.0
    ) -> SensorLayout:
        """Pairs each IR with the nearest free sonar whose mount is within ``max_offset_m`` and
        ``max_yaw_deg`` (in config order; a sonar takes at most one IR)."""
        if not sensors:
            msg = "a sensor layout needs at least one sensor"
            raise BadRequestError(msg)
        kinds = tuple(s.kind for s in sensors)
        mounts = np.array([[s.mount.x_m, s.mount.y_m, math.radians(s.mount.yaw_deg)] for s in sensors])
        taken: set[int] = set()
        pairs: list[tuple[int, int]] = []
        for i in (j for j, k in enumerate(kinds) if k == "ir"):
            best: tuple[float, float, int] | None = None
            for s in (j for j, k in enumerate(kinds) if k == "sonar" and j not in taken):
                dist = math.hypot(*(mounts[i, :2] - mounts[s, :2]))
                dyaw = abs(math.atan2(math.sin(mounts[i, 2] - mounts[s, 2]), math.cos(mounts[i, 2] - mounts[s, 2])))
                if dist <= max_offset_m + 1e-12 and dyaw <= math.radians(max_yaw_deg) + 1e-12:
                    cand = (dist, dyaw, s)
                    best = cand if best is None or cand < best else best
            if best is not None:
                taken.add(best[2])
                pairs.append((best[2], i))
        return cls(
            kinds,
            mounts,
            np.array([math.radians(s.beam_width_deg) for s in sensors]),
            np.array([s.min_range_m for s in sensors], dtype=np.float64),
            np.array([s.max_range_m for s in sensors], dtype=np.float64),
            np.array(pairs, dtype=np.int64).reshape(-1, 2),
        )

    @property
    def n(self) -> int:
        return len(self.kinds)

    def indices(self, kind: str) -> NDArray[np.int64]:
        return np.array([j for j, k in enumerate(self.kinds) if k == kind], dtype=np.int64)


@dataclass(frozen=True)
class FusionRules:
    """Switches of the gated and ci planners (module docstring, cases 3 and 4), the gate's threshold, and a
    factor on the IR noise model sigma_ir (calibration, 8.3; the quality test miscalibrates it on purpose)."""

    clear_ir_axis: bool = True
    truncate_ir_no_echo: bool = True
    no_echo_margin_m: float = 0.05
    trust_free_map: bool = True
    # Case 4's "the map holds it free": log-odds below -0.4, p(occupied) < 0.40 (a cell seen free a few
    # times; a cell never seen is 0 and keeps the dark-wall truncation).
    free_logodds: float = -0.4
    chi2: float = CHI2_1_99
    ir_sigma_scale: float = 1.0

    def __post_init__(self) -> None:
        if not (self.ir_sigma_scale > 0.0 and math.isfinite(self.ir_sigma_scale) and self.chi2 > 0.0):
            msg = f"need a finite ir_sigma_scale > 0 and chi2 > 0, got {self.ir_sigma_scale!r}, {self.chi2!r}"
            raise BadRequestError(msg)
        if not (math.isfinite(self.free_logodds) and self.free_logodds < 0.0):
            msg = f"free_logodds must be finite and < 0, got {self.free_logodds!r}"
            raise BadRequestError(msg)


@dataclass(frozen=True)
class FusionPlan:
    """Which readings of a scan take which update (indices into the config's sensors).

    ``sonar_idx``, ``ir_idx``: independent readings; ``ir_max_m`` (n,): how far each IR's no-echo ray
    reaches (its max_range_m unless truncated); ``ir_band_m`` (n,): for a truncated one the sonar range
    that truncated it (case 4), NaN otherwise. Fused pairs: ``pair_sonar``, ``pair_ir`` with ``xhat_m``,
    ``sigma_hat_m``. Cleared-axis sonar readings: ``cleared_sonar``, the IR of the pair ``cleared_ir`` and
    how far its beam saw clear, ``clear_m``.
    """

    sonar_idx: NDArray[np.int64]
    ir_idx: NDArray[np.int64]
    ir_max_m: FloatArray
    ir_band_m: FloatArray
    pair_sonar: NDArray[np.int64]
    pair_ir: NDArray[np.int64]
    xhat_m: FloatArray
    sigma_hat_m: FloatArray
    cleared_sonar: NDArray[np.int64]
    cleared_ir: NDArray[np.int64]
    clear_m: FloatArray


def _ranges(ranges: ArrayLike | Sequence[float | None], n: int) -> FloatArray:
    vals = [np.nan if v is None else v for v in ranges] if isinstance(ranges, Sequence) else ranges
    arr = np.asarray(vals, dtype=np.float64)
    if arr.shape != (n,):
        msg = f"ranges must have shape ({n},), got {arr.shape}"
        raise BadRequestError(msg)
    return arr


def _ints(v: list[int]) -> NDArray[np.int64]:
    return np.array(v, dtype=np.int64)


def plan_fusion(
    sensors: SensorLayout | Sequence[SensorSpec],
    ranges: ArrayLike | Sequence[float | None],
    mode: FusionMode,
    rules: FusionRules | None = None,
) -> FusionPlan:
    """The plan of one scan (module docstring). ``ranges`` (n,) in config order, NaN or None = no echo."""
    if mode not in FUSION_MODES:
        msg = f"mode must be 'independent', 'gated' or 'ci', got {mode!r}"
        raise BadRequestError(msg)
    ru = rules or FusionRules()
    layout = sensors if isinstance(sensors, SensorLayout) else SensorLayout.from_sensors(sensors)
    r = _ranges(ranges, layout.n)
    use = np.ones(layout.n, dtype=bool)
    ir_max = layout.max_range_m.copy()
    band = np.full(layout.n, np.nan)
    ps: list[int] = []
    pi: list[int] = []
    xh: list[float] = []
    sh: list[float] = []
    cs: list[int] = []
    ci: list[int] = []
    cm: list[float] = []
    if mode != "independent":
        lo, hi = layout.min_range_m, layout.max_range_m
        valid = np.isfinite(r) & (r >= lo) & (r < hi)
        for s, i in layout.pairs:
            if np.isfinite(r[i]) and not valid[i]:
                use[i] = False  # case 1
                continue
            if not valid[s]:
                continue  # case 5
            s_s = float(sigma_sonar(r[s]))
            if not valid[i]:
                if ru.truncate_ir_no_echo and r[s] < hi[i]:  # case 4
                    ir_max[i] = r[s] - 2.5 * s_s - ru.no_echo_margin_m
                    band[i] = r[s]
                    use[i] = ir_max[i] > 0.0
                continue
            s_i = ru.ir_sigma_scale * float(sigma_ir(r[i]))
            if gate(r[s], s_s, r[i], s_i, ru.chi2):  # case 2
                if mode == "gated":
                    x, sig = inverse_variance(r[s], s_s, r[i], s_i)
                    xv, sv = float(x), float(sig)
                else:
                    xc, pc, _ = covariance_intersection(r[s], s_s**2, r[i], s_i**2)
                    xv, sv = float(xc[0]), math.sqrt(float(pc[0, 0]))
                use[s] = use[i] = False
                ps.append(int(s))
                pi.append(int(i))
                xh.append(xv)
                sh.append(sv)
            elif ru.clear_ir_axis and r[i] > r[s]:  # case 3
                use[s] = False
                cs.append(int(s))
                ci.append(int(i))
                cm.append(float(r[i] - 2.5 * s_i))
    kinds = np.array(layout.kinds)
    return FusionPlan(
        np.flatnonzero(use & (kinds == "sonar")).astype(np.int64),
        np.flatnonzero(use & (kinds == "ir")).astype(np.int64),
        ir_max,
        band,
        _ints(ps),
        _ints(pi),
        np.array(xh, dtype=np.float64),
        np.array(sh, dtype=np.float64),
        _ints(cs),
        _ints(ci),
        np.array(cm, dtype=np.float64),
    )


# --- one scan ----------------------------------------------------------------------------------------


def integrate_scan(
    tilemap: TileMap,
    layout: SensorLayout,
    robot_pose: ArrayLike,
    ranges: ArrayLike | Sequence[float | None],
    mode: FusionMode,
    *,
    rules: FusionRules | None = None,
    sonar_params: SonarModelParams | None = None,
    ir_params: IRModelParams | None = None,
    sonar_model: Model = "halting",
) -> int:
    """Plan one scan and apply it: independent sonars, cleared-axis sonars, fused pairs, then IR readings.

    ``robot_pose`` (3,) [x_m, y_m, yaw_rad] in the map frame, ``ranges`` (n,) in config order (NaN or None:
    no echo). A fused pair is applied at the IR's pose (the narrow beam's axis), a cleared-axis reading at
    the sonar's (co-location keeps the two within 5 cm and 5 deg). Returns the number of cell updates.
    """
    sp = sonar_params or SonarModelParams()
    ip = ir_params or IRModelParams()
    ru = rules or FusionRules()
    r = _ranges(ranges, layout.n)
    plan = plan_fusion(layout, r, mode, ru)
    poses = sensor_world_poses(robot_pose, layout.mounts)
    bw, rmin, rmax = layout.beam_width_rad, layout.min_range_m, layout.max_range_m
    total = 0
    s, i = plan.sonar_idx, plan.ir_idx
    ir_max = plan.ir_max_m
    truncated = np.flatnonzero(np.isfinite(plan.ir_band_m))
    if ru.trust_free_map and truncated.size:  # case 4: read the map before this scan changes it
        lv = _logodds_on_axis(tilemap, poses[truncated], plan.ir_band_m[truncated])
        back = truncated[lv < ru.free_logodds]
        if back.size:
            ir_max = ir_max.copy()
            ir_max[back] = rmax[back]
            i = np.union1d(i, back)
    if s.size:
        total += integrate_readings(tilemap, sonar_model, poses[s], np.nan_to_num(r[s]), np.isfinite(r[s]),
                                    bw[s], rmin[s], rmax[s], sp)  # fmt: skip
    if plan.cleared_sonar.size:
        c, ci = plan.cleared_sonar, plan.cleared_ir
        total += integrate_cleared(tilemap, poses[c], r[c], bw[c], bw[ci], plan.clear_m, rmin[c], rmax[c], sp)
    if plan.pair_ir.size:
        ps, pi = plan.pair_sonar, plan.pair_ir
        total += integrate_fused(tilemap, poses[pi], plan.xhat_m, plan.sigma_hat_m, bw[ps], bw[pi], rmin[ps],
                                 rmax[ps], sp)  # fmt: skip
    if i.size:
        total += integrate_ir(tilemap, poses[i], np.nan_to_num(r[i]), np.isfinite(r[i]), ir_max[i], ip)
    return total


def _logodds_on_axis(tilemap: TileMap, poses: FloatArray, dist_m: FloatArray) -> FloatArray:
    """Per sensor at ``poses`` (k, 3), the highest log-odds along its axis over [d - res/2, d + res] around
    ``dist_m`` (k,): a surface at d lies in one of those cells even when d falls in the free cell in front."""
    res = tilemap.resolution_m
    out = np.full(len(dist_m), -np.inf)
    for off in (-0.5 * res, 0.0, 0.5 * res, res):
        d = dist_m + off
        x = poses[:, 0] + d * np.cos(poses[:, 2])
        y = poses[:, 1] + d * np.sin(poses[:, 2])
        for k in range(len(dist_m)):
            lv = float(tilemap.read_logodds(math.floor(x[k] / res), math.floor(y[k] / res), 1, 1)[0, 0])
            out[k] = max(out[k], lv)
    return out
