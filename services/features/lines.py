"""Wall line segments from sonar returns by the Hough transform over sonar arcs (docs/algorithms.md §7).

``LineExtractor.add_returns`` takes map-frame sonar returns (sensor poses, ranges, apertures) as scans arrive;
``segments()`` gives the current ``WallSegment`` list. Pipeline:

1. Cells, the windows of 7.2 keyed by place: the map is cut into squares of ``cell_size_m``. A return joins
   each cell whose box grown by ``cell_margin_m`` meets its beam sector (``kh._row_cells``); it votes there if
   its arc meets that box and ``min_range_m < r <= reliable_range_m``. Longer ranges and no-echo beams (NaN)
   serve only as free-space evidence. A cell keeps its newest ``max_cell_returns`` rows.
2. Extraction of a cell: isolation filter (7.2) on the axis end-points of its voters, arc voting (7.4) in the
   cell's base frame (7.3: map axes at the cell centre; the accumulator has signed rho, so any base works) and
   the peak loop of 7.5 (``kh._extract_peaks``). Per peak: aperture check, then each side of the line on its
   own (a solid wall is seen from one side only), split at gaps above ``gap_max_m`` along the peak's line.
3. Per piece: the refinement of 7.5 (theta minimising the variance of ``sigma r + s.n``, 0.05 deg grid and a
   parabolic step; rho the mean; covariance ``sigma^2 (J^T J)^-1``). Both ends are trimmed with an edge model
   (a sensor past a wall end still hears the end point in its beam, at ``sqrt(d^2 + x^2)``: ``kh._edge_end``)
   if that lowers the chi-square by ``edge_min_gain``, then refitted. The piece stays if ``>= min_length_m``
   long, from ``>= min_positions`` sensor positions, with theta known to
   ``max_theta_sigma_piece_rad``. Then the free-space test: a return whose beam held the line at normal
   incidence yet ranged past it by ``free_n_sigma`` sigma saw through it (``kh._free_feet``, over all the
   cell's rows); the piece is cut at those feet and the parts tested again. A cell keeps the pieces whose
   midpoint lies in it; the margin lets it see walls that cross its border whole.
4. ``segments()`` merges all cells' pieces by the 7.5 rule (``|d theta| < merge_theta_rad``, each midpoint
   within ``merge_rho_m`` of the other line, gap ``< gap_max_m``) until none applies. A piece keeps its
   supporters (``sigma r``, sensor x, y, and a return id), so a merge refits the line on the union of the
   returns, each counted once, with the covariance ``sigma^2 (J^T J)^-1`` of 7.5. Segments whose theta sigma
   exceeds ``max_theta_sigma_rad`` are withheld. Endpoints are the extreme tangent points (a return's tangent
   point is the foot of the perpendicular from its sensor) or the trimmed ends.

Cost: ``add_returns`` is O(m) (cell assignment, ring-buffer copies). A cell is re-extracted once its rows grew
by ``reextract_frac`` (``update(force=True)`` or ``segments(fresh=True)``: every changed cell), so the amortised
cost per return is constant: an extraction is O(n beta / dtheta) votes for n voters plus, per peak, one scan of
the accumulator (~250 x 180 cells) and the supporters' votes. Merging all pieces is O(pieces x neighbours in
theta); the result is cached until a cell changes. Measured (bench/bench_lines.py, office, 3 robots): 24 ms
per 1000 returns read once at the end, 90 ms per 1000 returns read every simulated second.

Memory bound: ``max_cell_returns`` rows of 8 float64 per cell touched, so it grows with the area mapped, never
with time (the oldest rows are overwritten): 1.3 MB per 3 x 3 m cell with the defaults. A return sits in 3
cells on average (at most 9 with the defaults); pieces keep copies of their supporters (3 floats and an id).
No accumulator outlives an extraction.

Deterministic: rows keep their arrival order inside a cell, cells go in key order, ties break by index, and
the batching of the calls does not matter (each return is assigned on its own).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from services.features import kernels_hough as kh
from services.runtime.errors import BadRequestError

_TWO_PI = 2.0 * math.pi
_X, _Y, _YAW, _R, _HALF, _ROBOT, _VOTER, _RID = range(8)


def _wrap_pi(a: np.ndarray | float) -> Any:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + math.pi) % _TWO_PI - math.pi


@dataclass(frozen=True)
class LineExtractorConfig:
    """Parameters of docs/algorithms.md §7 (defaults from 7.2-7.5; the wall tests and cells are ours)."""

    min_range_m: float = 0.15
    reliable_range_m: float = 3.0
    isolation_radius_m: float = 0.20
    cell_size_m: float = 3.0
    cell_margin_m: float = 0.5
    max_cell_returns: int = 20000
    rho_step_m: float = 0.03
    n_theta: int = 360
    min_votes: int = 10
    max_peaks: int = 100
    min_positions: int = 3
    position_sep_m: float = 0.05
    refine_half_range_rad: float = math.radians(5.0)
    refine_step_rad: float = math.radians(0.05)
    gap_max_m: float = 0.5
    min_length_m: float = 0.3
    merge_theta_rad: float = math.radians(2.0)
    merge_rho_m: float = 0.06
    max_theta_sigma_piece_rad: float = math.radians(3.0)
    max_theta_sigma_rad: float = math.radians(1.0)
    range_sigma_rel: float = 0.01
    range_sigma_abs_m: float = 0.005
    free_n_sigma: float = 3.0
    edge_min_gain: float = 4.0
    free_margin_m: float = 0.1
    reextract_min_rows: int = 200
    reextract_frac: float = 0.25

    def __post_init__(self) -> None:
        names = ("reliable_range_m", "isolation_radius_m", "cell_size_m", "rho_step_m", "refine_half_range_rad",
                 "refine_step_rad", "gap_max_m", "merge_theta_rad", "merge_rho_m", "max_theta_sigma_piece_rad",
                 "max_theta_sigma_rad", "free_n_sigma")
        bad = [k for k in names if not (math.isfinite(getattr(self, k)) and getattr(self, k) > 0)]
        if not 0 <= self.min_range_m < self.reliable_range_m:
            bad.append("min_range_m")
        if self.n_theta < 8 or self.n_theta % 2:
            bad.append("n_theta (even, >= 8)")
        bad += [k for k in ("max_cell_returns", "min_votes", "max_peaks", "min_positions", "reextract_min_rows")
                if getattr(self, k) < 1]
        bad += [k for k in ("cell_margin_m", "min_length_m", "range_sigma_rel", "range_sigma_abs_m",
                            "free_margin_m", "position_sep_m", "reextract_frac", "edge_min_gain")
                if not getattr(self, k) >= 0]
        if bad:
            msg = f"invalid LineExtractorConfig: {', '.join(bad)}"
            raise BadRequestError(msg)


Cov2 = tuple[tuple[float, float], tuple[float, float]]


@dataclass(frozen=True)
class WallSegment:
    """A wall segment in the map frame: endpoints (m), line ``x cos(theta) + y sin(theta) = rho`` with
    ``rho_m >= 0`` and ``theta_rad`` in [0, 2 pi), ``cov_rho_theta`` of (rho, theta) in (m^2, m rad, rad^2),
    ``support`` (returns fitted) and ``robot_ids`` (sorted) of the robots whose returns it fits."""

    x1_m: float
    y1_m: float
    x2_m: float
    y2_m: float
    rho_m: float
    theta_rad: float
    cov_rho_theta: Cov2
    support: int
    robot_ids: tuple[str, ...]

    @property
    def length_m(self) -> float:
        return math.hypot(self.x2_m - self.x1_m, self.y2_m - self.y1_m)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (plain floats, ints, lists; ``length_m`` added); ``from_dict`` inverts it."""
        return {
            "x1_m": self.x1_m, "y1_m": self.y1_m, "x2_m": self.x2_m, "y2_m": self.y2_m, "rho_m": self.rho_m,
            "theta_rad": self.theta_rad, "cov_rho_theta": [list(self.cov_rho_theta[0]), list(self.cov_rho_theta[1])],
            "support": self.support, "robot_ids": list(self.robot_ids), "length_m": self.length_m,
        }  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> WallSegment:
        (a, b), (c, e) = d["cov_rho_theta"]
        return cls(
            float(d["x1_m"]), float(d["y1_m"]), float(d["x2_m"]), float(d["y2_m"]), float(d["rho_m"]),
            float(d["theta_rad"]), ((float(a), float(b)), (float(c), float(e))), int(d["support"]),
            tuple(str(r) for r in d["robot_ids"]),
        )  # fmt: skip


def segments_to_geojson(segments: list[WallSegment]) -> dict[str, Any]:
    """A GeoJSON FeatureCollection of LineStrings (map-frame metres) with each segment's fields as properties."""
    features = []
    for s in segments:
        props = {k: v for k, v in s.to_dict().items() if k not in ("x1_m", "y1_m", "x2_m", "y2_m")}
        geometry = {"type": "LineString", "coordinates": [[s.x1_m, s.y1_m], [s.x2_m, s.y2_m]]}
        features.append({"type": "Feature", "geometry": geometry, "properties": props})
    return {"type": "FeatureCollection", "features": features}


# -- line statistics -------------------------------------------------------------------------------------
def _fit(pts: np.ndarray, theta0: float, cfg: LineExtractorConfig) -> tuple[float, float, np.ndarray, np.ndarray]:
    """Refinement of 7.5 on ``pts`` ``(n, 3)`` [sigma r, x, y] (sigma relative to the normal theta0): theta
    minimising ``Var(sigma r + s.n(theta))`` on the grid theta0 +- refine_half_range (then a parabolic step),
    ``rho`` the mean, cov ``sigma^2 (J^T J)^-1``. Returns (theta, rho, cov, pts) normalised to rho >= 0 and
    theta in [0, 2 pi) (pts with sigma negated if the normal was reversed); cov is inf for a minimum on the
    grid's edge, which is no estimate."""
    mean = pts.mean(axis=0)
    d = pts - mean
    m = d.T @ d
    k = round(cfg.refine_half_range_rad / cfg.refine_step_rad)
    cd, sd = _grid_trig(k, cfg.refine_step_rad)
    c0, s0 = math.cos(theta0), math.sin(theta0)

    def sse(c: np.ndarray, s: np.ndarray) -> np.ndarray:
        out: np.ndarray = m[0, 0] + 2 * (m[0, 1] * c + m[0, 2] * s) + m[1, 1] * c * c + 2 * m[1, 2] * c * s
        out += m[2, 2] * s * s
        return out

    f = sse(c0 * cd - s0 * sd, s0 * cd + c0 * sd)
    j = int(np.argmin(f))
    theta = theta0 + (j - k) * cfg.refine_step_rad
    if 0 < j < 2 * k and (den := f[j - 1] - 2 * f[j] + f[j + 1]) > 0:
        theta += float(0.5 * (f[j - 1] - f[j + 1]) / den) * cfg.refine_step_rad
    c, s = math.cos(theta), math.sin(theta)
    rho = float(mean @ np.array([1.0, c, s]))
    sse_min = max(float(sse(np.array([c]), np.array([s]))[0]), 0.0)
    if rho < 0:
        pts, theta, rho, c, s = pts * np.array([-1.0, 1.0, 1.0]), theta + math.pi, -rho, -c, -s
    u = np.array([-s, c])
    mu, su, n = float(mean[1:] @ u), float(u @ m[1:, 1:] @ u), pts.shape[0]
    if su > 0 and n > 2 and 0 < j < 2 * k:
        cov = sse_min / (n - 2) / (n * su) * np.array([[su + n * mu * mu, n * mu], [n * mu, n]])
    else:
        cov = np.full((2, 2), np.inf)
    return theta % _TWO_PI, rho, cov, pts


@functools.cache
def _grid_trig(k: int, step_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of the refinement offsets ``step_rad * (-k .. k)``."""
    off = step_rad * np.arange(-k, k + 1)
    return np.cos(off), np.sin(off)


def _enough_positions(v: np.ndarray, cfg: LineExtractorConfig) -> bool:
    """At least ``min_positions`` sensor positions ``position_sep_m`` apart among the rows: one sensor standing
    still votes for a whole family of lines."""
    x, y = np.ascontiguousarray(v[:, _X]), np.ascontiguousarray(v[:, _Y])
    return bool(kh._n_positions(x, y, cfg.position_sep_m, cfg.min_positions) >= cfg.min_positions)


@dataclass(frozen=True)
class _Seg:
    """A segment with its supporters: ``pts`` ``(n, 3)`` [sigma r, x, y] and their return ids ``(n,)``, sorted."""

    pts: np.ndarray
    ids: np.ndarray
    theta: float
    rho: float
    cov: np.ndarray
    tau0: float
    tau1: float
    robots: frozenset[str]

    def point(self, tau: float) -> np.ndarray:
        c, s = math.cos(self.theta), math.sin(self.theta)
        return np.array([self.rho * c - tau * s, self.rho * s + tau * c])

    def public(self) -> WallSegment:
        (x1, y1), (x2, y2) = self.point(self.tau0), self.point(self.tau1)
        c = self.cov
        cov: Cov2 = ((float(c[0, 0]), float(c[0, 1])), (float(c[1, 0]), float(c[1, 1])))
        return WallSegment(float(x1), float(y1), float(x2), float(y2), self.rho, self.theta, cov, len(self.ids),
                           tuple(sorted(self.robots)))


def _piece(v: np.ndarray, sigma: np.ndarray, theta0: float, cfg: LineExtractorConfig) -> _Seg | None:
    """One split piece ``v`` (rows) of a peak's support, sigma relative to the normal theta0: fit, trim the
    edge returns at both ends (``kh._edge_end``), refit; None unless >= min_length_m long with >=
    min_positions sensor positions and theta known to ``max_theta_sigma_piece_rad``."""
    keep = np.ones(v.shape[0], dtype=bool)
    ends: list[np.ndarray] = []
    while True:
        w = v[keep]
        if not _enough_positions(w, cfg):
            return None
        theta, rho, cov, pts = _fit(np.column_stack([sigma[keep] * w[:, _R], w[:, _X], w[:, _Y]]), theta0, cfg)
        u = np.array([-math.sin(theta), math.cos(theta)])
        if ends:  # refitted without the edge returns: the ends found before, on the new line
            lo, hi = sorted(float(e @ u) for e in ends)
            break
        tau = v[:, _X] * u[0] + v[:, _Y] * u[1]
        d = np.abs(rho - (v[:, _X] * u[1] - v[:, _Y] * u[0]))
        search = min(float(d.max() * np.tan(v[:, _HALF].max())) + 0.05, 1.0)
        sig = cfg.range_sigma_rel * d + cfg.range_sigma_abs_m
        hi = kh._edge_end(tau, d, v[:, _R], sig, search, 0.01, cfg.edge_min_gain)
        lo = -kh._edge_end(-tau, d, v[:, _R], sig, search, 0.01, cfg.edge_min_gain)
        keep = (tau >= lo - 1e-9) & (tau <= hi + 1e-9)
        if keep.all():
            break
        ends = [rho * np.array([u[1], -u[0]]) + t * u for t in (lo, hi)]
    if hi - lo < cfg.min_length_m or not cov[1, 1] <= cfg.max_theta_sigma_piece_rad**2:
        return None
    ids = v[keep, _RID].astype(np.int64)
    order = np.argsort(ids)
    return _Seg(pts[order], ids[order], theta, rho, cov, lo, hi, frozenset())


def _cell_pieces(rows: np.ndarray, key: tuple[int, int], names: list[str], cfg: LineExtractorConfig) -> list[_Seg]:
    """Pieces of one cell whose midpoint lies in it, from ``rows`` ``(n, 8)`` (columns ``_X`` ... ``_RID``)."""
    cs = cfg.cell_size_m
    v = rows[(rows[:, _VOTER] > 0) & (rows[:, _R] <= cfg.reliable_range_m)]
    v = v[kh._isolation_keep(np.ascontiguousarray(v[:, _X] + v[:, _R] * np.cos(v[:, _YAW])),
                             np.ascontiguousarray(v[:, _Y] + v[:, _R] * np.sin(v[:, _YAW])), cfg.isolation_radius_m)]
    if v.shape[0] < cfg.min_votes:
        return []
    cx, cy = (key[0] + 0.5) * cs, (key[1] + 0.5) * cs
    reach = (0.5 * cs + cfg.cell_margin_m) * math.sqrt(2.0) + cfg.reliable_range_m * math.sin(v[:, _HALF].max())
    n_rho = 2 * math.ceil(reach / cfg.rho_step_m + 2) + 1
    xb, yb = np.ascontiguousarray(v[:, _X] - cx), np.ascontiguousarray(v[:, _Y] - cy)
    yaw, r, half = (np.ascontiguousarray(v[:, j]) for j in (_YAW, _R, _HALF))
    labels, peaks = kh._extract_peaks(xb, yb, yaw, r, half, cfg.rho_step_m, n_rho, cfg.n_theta // 2, cfg.min_votes,
                                      cfg.max_peaks)
    dth = _TWO_PI / cfg.n_theta
    free = [np.ascontiguousarray(rows[:, j]) for j in (_X, _Y, _YAW, _R, _HALF)]
    out: list[_Seg] = []
    for p in range(peaks.shape[0]):
        idx = np.flatnonzero(labels == p)
        th, rho_b = float(peaks[p, 1]) * dth, float(peaks[p, 0] - n_rho // 2) * cfg.rho_step_m
        sigma = np.where(xb[idx] * math.cos(th) + yb[idx] * math.sin(th) < rho_b, 1.0, -1.0)
        look = th + np.where(sigma < 0, math.pi, 0.0)
        ok = np.abs(_wrap_pi(look - yaw[idx])) <= half[idx] + dth  # the peak's bins are +-1 dtheta wide
        for side in (1.0, -1.0):  # a solid wall is seen from one side: each side is its own hypothesis
            sel = idx[ok & (sigma == side)]
            if _enough_positions(v[sel], cfg):
                out += [s for s in _side_pieces(v[sel], side, th, free, names=names, cfg=cfg) if _cell_of(s, cs) == key]
    return out


def _cell_of(seg: _Seg, cell_size_m: float) -> tuple[int, int]:
    mx, my = seg.point(0.5 * (seg.tau0 + seg.tau1))
    return math.floor(mx / cell_size_m), math.floor(my / cell_size_m)


def _side_pieces(
    v: np.ndarray, side: float, th: float, free: list[np.ndarray], *, names: list[str], cfg: LineExtractorConfig
) -> list[_Seg]:
    """Pieces from the supporters ``v`` of one peak on one side of it: split at gaps, fitted and trimmed by
    ``_piece``, cut at the feet of returns that saw through them (``kh._free_feet``)."""
    sigma = np.full(v.shape[0], side)
    tau = v[:, _X] * -math.sin(th) + v[:, _Y] * math.cos(th)  # the peak's direction is good enough to split
    order = np.argsort(tau, kind="stable")
    work = np.split(order, np.flatnonzero(np.diff(tau[order]) > cfg.gap_max_m) + 1)
    out = []
    while work:  # row positions in v
        part = work.pop(0)
        if tau[part].max() - tau[part].min() < cfg.min_length_m:
            continue
        seg = _piece(v[part], sigma[part], th, cfg)
        if seg is None:
            continue
        m = cfg.free_margin_m
        fx, fy, fyaw, fr, fhalf = free
        feet = kh._free_feet(fx, fy, fyaw, fr, fhalf, seg.rho, seg.theta, seg.tau0 + m, seg.tau1 - m, cfg.min_range_m,
                             cfg.reliable_range_m, cfg.range_sigma_rel, cfg.range_sigma_abs_m, cfg.free_n_sigma)
        part = part[np.isin(v[part, _RID], seg.ids)]
        t_part = v[part, _X] * -math.sin(seg.theta) + v[part, _Y] * math.cos(seg.theta)
        part, t_part = part[np.argsort(t_part, kind="stable")], np.sort(t_part, kind="stable")
        at = np.searchsorted(t_part, feet)
        inner = np.unique(at[(at > 0) & (at < len(part))])
        if inner.size:
            work.extend(np.split(part, inner))
            continue
        lo, hi = max([seg.tau0, *feet[at == 0]]), min([seg.tau1, *feet[at == len(part)]])
        if hi - lo >= cfg.min_length_m:  # not too short once cut back
            robots = frozenset(names[int(k)] for k in np.unique(v[part, _ROBOT]))
            out.append(_Seg(seg.pts, seg.ids, seg.theta, seg.rho, seg.cov, lo, hi, robots))
    return out


# -- merging ---------------------------------------------------------------------------------------------
def _merged(a: _Seg, b: _Seg, cfg: LineExtractorConfig) -> _Seg | None:
    """a and b merged (the line refitted on the union of their returns) if the 7.5 rule allows it, else None."""
    flip = abs(float(_wrap_pi(b.theta - a.theta))) > 0.5 * math.pi
    tb, rb = (b.theta + math.pi, -b.rho) if flip else (b.theta, b.rho)
    if abs(float(_wrap_pi(tb - a.theta))) >= cfg.merge_theta_rad:
        return None
    na = np.array([math.cos(a.theta), math.sin(a.theta)])
    nb = np.array([math.cos(tb), math.sin(tb)])
    mid_a, mid_b = a.point(0.5 * (a.tau0 + a.tau1)), b.point(0.5 * (b.tau0 + b.tau1))
    if abs(mid_a @ nb - rb) >= cfg.merge_rho_m or abs(mid_b @ na - a.rho) >= cfg.merge_rho_m:
        return None
    ua = np.array([-na[1], na[0]])
    tb0, tb1 = sorted((float(b.point(b.tau0) @ ua), float(b.point(b.tau1) @ ua)))
    if max(tb0 - a.tau1, a.tau0 - tb1) >= cfg.gap_max_m:
        return None
    ids, first = np.unique(np.concatenate([a.ids, b.ids]), return_index=True)
    pts = np.concatenate([a.pts, b.pts * np.array([-1.0, 1.0, 1.0]) if flip else b.pts])[first]
    theta, rho, cov, pts = _fit(pts, a.theta, cfg)
    u = np.array([-math.sin(theta), math.cos(theta)])
    taus = [float(e.point(t) @ u) for e in (a, b) for t in (e.tau0, e.tau1)]
    return _Seg(pts, ids, theta, rho, cov, min(taus), max(taus), a.robots | b.robots)


def _merge_all(pieces: list[_Seg], cfg: LineExtractorConfig) -> list[_Seg]:
    """Greedy merging in the given order: each piece absorbs the lowest-index match, repeatedly."""
    half = cfg.n_theta // 2
    step = _TWO_PI / cfg.n_theta
    reach = math.ceil(cfg.merge_theta_rad / step) + 1
    segs: dict[int, _Seg] = {}
    by_theta: dict[int, set[int]] = {}  # theta bin mod pi -> ids

    def key(theta: float) -> int:
        return round((theta % math.pi) / step) % half

    for index, piece in enumerate(pieces):
        seg, sid = piece, index
        while True:
            k = key(seg.theta)
            for i in sorted({i for j in range(k - reach, k + reach + 1) for i in by_theta.get(j % half, ())}):
                m = _merged(segs[i], seg, cfg)
                if m is not None:
                    by_theta[key(segs.pop(i).theta)].discard(i)
                    seg, sid = m, min(sid, i)
                    break
            else:
                break
        segs[sid] = seg
        by_theta.setdefault(key(seg.theta), set()).add(sid)
    return [segs[i] for i in sorted(segs)]


# -- the extractor ---------------------------------------------------------------------------------------
@dataclass
class _Cell:
    """Ring buffer of the newest ``cap`` rows of one cell (grown on demand up to ``cap``), its pieces, and the
    number of rows added since they were extracted."""

    cap: int
    buf: np.ndarray = field(default_factory=lambda: np.empty((0, 8)))
    n: int = 0
    head: int = 0
    pieces: list[_Seg] = field(default_factory=list)
    new: int = 0
    extracted: bool = False

    def append(self, rows: np.ndarray) -> None:
        rows = rows[-self.cap :]
        k = rows.shape[0]
        if self.buf.shape[0] < self.cap and self.n + k > self.buf.shape[0]:  # still filling: head == 0
            grown = np.empty((min(self.cap, max(2 * self.buf.shape[0], self.n + k, 256)), 8))
            grown[: self.n] = self.buf[: self.n]
            self.buf = grown
        size = self.buf.shape[0]
        # The ring's next k slots (k <= size: they wrap at most once), as two slice copies: numpy's write
        # through an index array lets the GIL go however few the rows.
        start = (self.head + self.n) % size
        first = min(k, size - start)
        self.buf[start : start + first] = rows[:first]
        self.buf[: k - first] = rows[first:]
        over = max(0, self.n + k - size)  # the oldest rows overwritten
        self.n = min(size, self.n + k)
        self.head = (self.head + over) % size
        self.new += k

    def rows(self) -> np.ndarray:
        """The rows, oldest first."""
        if self.n < self.buf.shape[0]:
            return self.buf[: self.n]
        return np.concatenate([self.buf[self.head :], self.buf[: self.head]])


class LineExtractor:
    """Incremental wall-line extraction for a fleet (see the module docstring for cells, cost and memory).
    Not thread-safe: one thread adds and reads (the kernels release the GIL)."""

    def __init__(self, config: LineExtractorConfig | None = None) -> None:
        self.config = config or LineExtractorConfig()
        self._cells: dict[tuple[int, int], _Cell] = {}
        self._robots: dict[str, int] = {}
        self._names: list[str] = []
        self._merged: list[WallSegment] | None = []
        self._n_returns = 0  # ids of the returns kept, so merges across cells count each return once
        self.n_extractions = 0

    def add_returns(
        self, sensor_poses: ArrayLike, ranges_m: ArrayLike, beam_width_rad: ArrayLike, robot_id: str
    ) -> None:
        """Add ``m`` returns of ``robot_id``: map-frame sensor poses ``(m, 3)`` [x_m, y_m, yaw_rad], ranges
        ``(m,)`` (NaN = no echo) and full apertures ``(m,)`` or a scalar, in firing order."""
        if not isinstance(robot_id, str) or not robot_id:
            msg = f"robot_id must be a non-empty string, got {robot_id!r}"
            raise BadRequestError(msg)
        try:
            poses = np.asarray(sensor_poses, dtype=np.float64)
            r = np.asarray(ranges_m, dtype=np.float64)
            beam = np.asarray(beam_width_rad, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            msg = f"sensor_poses, ranges_m and beam_width_rad must be numeric: {exc}"
            raise BadRequestError(msg) from exc
        if poses.ndim != 2 or poses.shape[1] != 3 or r.shape != (poses.shape[0],):
            msg = f"need sensor_poses (m, 3) and ranges_m (m,), got {poses.shape} and {r.shape}"
            raise BadRequestError(msg)
        beam = np.broadcast_to(beam, r.shape) if beam.ndim == 0 else beam
        if beam.shape != r.shape:
            msg = f"beam_width_rad must be a scalar or ({r.shape[0]},), got {beam.shape}"
            raise BadRequestError(msg)
        if not (np.isfinite(poses).all() and ((beam > 0) & (beam < math.pi)).all()):
            msg = "sensor_poses must be finite and beam_width_rad in (0, pi)"
            raise BadRequestError(msg)
        if np.isinf(r).any() or (r[np.isfinite(r)] < 0).any():
            msg = "ranges_m must be finite and >= 0, or NaN for no echo"
            raise BadRequestError(msg)
        cfg = self.config
        r = np.where(np.isnan(r), np.inf, r)
        ok = r > cfg.min_range_m  # at the minimum is the sensor's clamp, not a measurement
        if not ok.any():
            return
        code = self._robots.setdefault(robot_id, len(self._robots))
        if code == len(self._names):
            self._names.append(robot_id)
        p, r, half = poses[ok], r[ok], 0.5 * beam[ok]
        rid = self._n_returns + np.arange(r.shape[0], dtype=np.float64)
        self._n_returns += r.shape[0]
        rows = np.column_stack([p, r, half, np.full(r.shape, float(code)), np.full(r.shape, 0.0), rid])
        c = np.ascontiguousarray
        k_all, i_all, v_all = kh._row_cells(c(p[:, 0]), c(p[:, 1]), c(p[:, 2]), c(r), c(half), cfg.reliable_range_m,
                                            cfg.cell_size_m, cfg.cell_margin_m)
        srt = np.lexsort((i_all, k_all[:, 1], k_all[:, 0]))
        k_all, i_all, v_all = k_all[srt], i_all[srt], v_all[srt]
        bounds = np.flatnonzero(np.any(np.diff(k_all, axis=0) != 0, axis=1)) + 1
        # Every vote's row in cell order, gathered once: numpy's 2-D indexing by an index array lets the
        # GIL go, and a gather per cell made the mapper thread wait for it once per cell.
        voted = rows[i_all]
        voted[:, _VOTER] = v_all
        for a, b in zip(np.r_[0, bounds], np.r_[bounds, len(i_all)], strict=True):
            block = voted[a:b]
            key = (int(k_all[a, 0]), int(k_all[a, 1]))
            cell = self._cells.get(key)
            if cell is None:  # (setdefault would build a _Cell, and its buffer, for every block)
                cell = self._cells[key] = _Cell(cfg.max_cell_returns)
            cell.append(block)

    def update(self, force: bool = False) -> int:
        """Re-extract the cells whose rows grew by ``reextract_frac`` (at least ``reextract_min_rows``) since
        their last extraction, or that were never extracted; with ``force`` every changed cell. Returns how many.
        So a cell of n rows is re-extracted after O(n) new rows: the amortised cost per return is constant."""
        cfg = self.config
        due = sorted(
            k for k, c in self._cells.items()
            if c.new > 0
            and (force or not c.extracted or c.new >= max(cfg.reextract_min_rows, cfg.reextract_frac * c.n))
        )  # fmt: skip
        for key in due:
            cell = self._cells[key]
            cell.pieces = _cell_pieces(cell.rows(), key, self._names, cfg)
            cell.new, cell.extracted = 0, True
        if due:
            self._merged = None
        self.n_extractions += len(due)
        return len(due)

    def segments(self, fresh: bool = False) -> list[WallSegment]:
        """Current segments after ``update(fresh)``, merged across cells, ordered by the first cell they came from.
        ``fresh=True`` re-extracts every changed cell first (e.g. at the end of a run)."""
        self.update(force=fresh)
        if self._merged is None:
            pieces = [p for k in sorted(self._cells) for p in self._cells[k].pieces]
            lim = self.config.max_theta_sigma_rad**2
            self._merged = [s.public() for s in _merge_all(pieces, self.config) if s.cov[1, 1] <= lim]
        return list(self._merged)

    @property
    def n_cells(self) -> int:
        return len(self._cells)

    @property
    def n_buffered_rows(self) -> int:
        """Rows held over all cells (at most ``max_cell_returns`` per cell)."""
        return sum(c.n for c in self._cells.values())
