"""Numba kernels of the sonar simulator; clients/sim/sonar.py documents the physics and wraps them.

Private ``@njit`` kernels, arrays in and arrays out, that never raise; the wrappers in sonar.py check
shapes and dtypes. Every kernel has a slow twin in tests/unit/test_sim.py.

Source codes (``(n,) int8`` per beam, what decided its range): ``SOURCE_NONE`` no echo, ``SOURCE_DIRECT``
a ray's first surface, ``SOURCE_VERTEX`` a corner or edge heard as a point target, ``SOURCE_MULTIPATH`` a
surface met after a specular bounce, ``SOURCE_MIRROR_VERTEX`` a corner or edge heard through a specular
reflection, ``SOURCE_SPURIOUS`` a crosstalk or ghost echo (set by the noise stage).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_T_MIN = 1e-9  # a ray starting on a surface does not hit that surface at t = 0

SOURCE_NONE = 0
SOURCE_DIRECT = 1
SOURCE_VERTEX = 2
SOURCE_MULTIPATH = 3
SOURCE_MIRROR_VERTEX = 4
SOURCE_SPURIOUS = 5
SOURCE_NAMES: tuple[str, ...] = ("none", "direct", "vertex", "multipath", "mirror_vertex", "spurious")
_LOS_TOL = 1e-7  # a vertex is in sight if nothing is met before (1 - _LOS_TOL) of its distance


@numba.njit(cache=True, nogil=True)
def _nearest_seg(  # noqa: PLR0917
    ox: float, oy: float, dx: float, dy: float, seg: np.ndarray, skip: int
) -> tuple[float, float, int]:
    """(distance along the unit ray to the first surface other than ``skip``, |cos| of its angle of
    incidence, its index); (inf, 1, -1) if none."""
    best = np.inf
    best_cos = 1.0
    best_k = -1
    for k in range(seg.shape[0]):
        if k == skip:
            continue
        ax = seg[k, 0]
        ay = seg[k, 1]
        ex = seg[k, 2] - ax
        ey = seg[k, 3] - ay
        denom = dx * ey - dy * ex
        if denom == 0.0:
            continue
        wx = ax - ox
        wy = ay - oy
        t = (wx * ey - wy * ex) / denom
        if t <= _T_MIN or t >= best:
            continue
        s = (wx * dy - wy * dx) / denom
        if s < 0.0 or s > 1.0:
            continue
        best = t
        # |cos(incidence)| = |d x e| / |e| for a unit ray direction d.
        best_cos = abs(denom) / math.sqrt(ex * ex + ey * ey)
        best_k = k
    return best, best_cos, best_k


@numba.njit(cache=True, nogil=True)
def _nearest(ox: float, oy: float, dx: float, dy: float, seg: np.ndarray) -> tuple[float, float]:
    """(distance along the unit ray to the first surface, |cos| of its angle of incidence); (inf, 1) if none."""
    t, c, _ = _nearest_seg(ox, oy, dx, dy, seg, -1)
    return t, c


@numba.njit(cache=True, nogil=True)
def _reflect(dx: float, dy: float, seg: np.ndarray, k: int) -> tuple[float, float]:
    """Unit direction (dx, dy) mirrored in the line of surface ``k``: d - 2 (d . n) n."""
    ex = seg[k, 2] - seg[k, 0]
    ey = seg[k, 3] - seg[k, 1]
    norm = math.sqrt(ex * ex + ey * ey)
    nx = -ey / norm
    ny = ex / norm
    dn = dx * nx + dy * ny
    return dx - 2.0 * dn * nx, dy - 2.0 * dn * ny


@numba.njit(cache=True, nogil=True)
def _ray_echo(  # noqa: PLR0917
    ox: float, oy: float, dx: float, dy: float, seg: np.ndarray, cos_min: float, bounces: int
) -> tuple[float, int, float, int]:
    """(range, source, |cos| of incidence at the echoing surface, index of the first surface if it was a
    specular miss else -1) of one ray; range inf and SOURCE_NONE if no echo.

    The first surface echoes if met within the specular limit (``cos >= cos_min``). Otherwise, with
    ``bounces`` > 0, the ray is mirrored there and traced on through up to ``bounces`` reflections: the
    first surface then met within the limit echoes at the total path length.
    """
    t, c, k = _nearest_seg(ox, oy, dx, dy, seg, -1)
    if t == np.inf:
        return np.inf, SOURCE_NONE, 1.0, -1
    if c >= cos_min:
        return t, SOURCE_DIRECT, c, -1
    first = k
    path = t
    px = ox + t * dx
    py = oy + t * dy
    rx, ry = _reflect(dx, dy, seg, k)
    for _ in range(bounces):
        t, c, k2 = _nearest_seg(px, py, rx, ry, seg, k)
        if t == np.inf:
            break
        path += t
        if c >= cos_min:
            return path, SOURCE_MULTIPATH, c, first
        px += t * rx
        py += t * ry
        rx, ry = _reflect(rx, ry, seg, k2)
        k = k2
    return np.inf, SOURCE_NONE, 1.0, first


@numba.njit(cache=True, nogil=True)
def _vertex_echo(  # noqa: PLR0917
    ox: float, oy: float, axis: float, half_width: float, verts: np.ndarray, seg: np.ndarray,
    edge_range: float, corner_range: float,
) -> tuple[float, float]:  # fmt: skip
    """(distance to the nearest audible vertex of a beam at (ox, oy) along ``axis``, its weakness in [0, 1]:
    1 for an edge, the off-axis fraction for a corner); (inf, 1) if none (sonar.py, point targets)."""
    best = np.inf
    weak = 1.0
    for k in range(verts.shape[0]):
        is_edge = verts[k, 2] == 1.0  # kind 1: EDGE (clients/sim/world.py)
        limit = edge_range if is_edge else corner_range
        vx = verts[k, 0] - ox
        vy = verts[k, 1] - oy
        d = math.sqrt(vx * vx + vy * vy)
        if d > limit or d >= best or d <= _T_MIN:
            continue
        off = math.atan2(vy, vx) - axis
        off = abs(math.atan2(math.sin(off), math.cos(off)))
        if off > half_width:
            continue
        # In line of sight: nothing before the vertex itself (its own surfaces meet the line at d).
        if _nearest(ox, oy, vx / d, vy / d, seg)[0] < d * (1.0 - _LOS_TOL) - 1e-9:
            continue
        best = d
        weak = 1.0 if is_edge or half_width <= 0.0 else off / half_width
    return best, weak


@numba.njit(cache=True, nogil=True)
def _mirror_vertex_echo(  # noqa: PLR0917
    ox: float, oy: float, axis: float, half_width: float, verts: np.ndarray, seg: np.ndarray, mirror: int,
    cos_min: float, edge_range: float, corner_range: float, best: float,
) -> float:  # fmt: skip
    """Range below ``best`` of the nearest vertex heard through surface ``mirror`` (its image in the mirror's
    line in the beam's aperture and reach, the path to it meeting the mirror first, beyond the specular
    limit, then the vertex in sight from there); ``best`` if none."""
    ax = seg[mirror, 0]
    ay = seg[mirror, 1]
    ex = seg[mirror, 2] - ax
    ey = seg[mirror, 3] - ay
    norm = math.sqrt(ex * ex + ey * ey)
    nx = -ey / norm
    ny = ex / norm
    h_sensor = (ox - ax) * nx + (oy - ay) * ny
    for k in range(verts.shape[0]):
        limit = edge_range if verts[k, 2] == 1.0 else corner_range
        h = (verts[k, 0] - ax) * nx + (verts[k, 1] - ay) * ny
        if h * h_sensor <= 1e-12:  # on the mirror's line (its own ends: heard directly, if at all) or behind it
            continue
        ix = verts[k, 0] - 2.0 * h * nx - ox  # the image, from the sensor
        iy = verts[k, 1] - 2.0 * h * ny - oy
        d = math.sqrt(ix * ix + iy * iy)
        if d > limit or d >= best or d <= _T_MIN:
            continue
        off = math.atan2(iy, ix) - axis
        off = abs(math.atan2(math.sin(off), math.cos(off)))
        if off > half_width:
            continue
        ux = ix / d
        uy = iy / d
        t, c, hit = _nearest_seg(ox, oy, ux, uy, seg, -1)
        if hit != mirror or t >= d or c >= cos_min:
            continue
        px = ox + t * ux
        py = oy + t * uy
        rest = d - t  # from the mirror to the vertex
        rx, ry = _reflect(ux, uy, seg, mirror)
        if _nearest_seg(px, py, rx, ry, seg, mirror)[0] < rest * (1.0 - _LOS_TOL) - 1e-9:
            continue
        best = d
    return best


@numba.njit(cache=True, nogil=True)
def cast_rays_kernel(
    origins: np.ndarray, angles: np.ndarray, seg: np.ndarray, cos_min: float, bounces: int
) -> np.ndarray:
    """``(n, 2)`` origins and ``(n,)`` angles against ``(m, 4)`` segments: ``(n,)`` ranges, inf = none."""
    n = angles.shape[0]
    out = np.empty(n, dtype=np.float64)
    for i in range(n):
        out[i] = _ray_echo(origins[i, 0], origins[i, 1], math.cos(angles[i]), math.sin(angles[i]), seg, cos_min,
                           bounces)[0]  # fmt: skip
    return out


@numba.njit(cache=True, nogil=True)
def beam_echoes_kernel(  # noqa: PLR0917
    poses: np.ndarray, half_width: np.ndarray, n_rays: np.ndarray, seg: np.ndarray, cos_min: float,
    verts: np.ndarray, edge_range: float, corner_range: np.ndarray, bounces: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Per beam: the minimum range over its rays and audible vertices ``(n,) float64`` (inf = none), what
    decided it ``(n,) int8`` (SOURCE_*), and that echo's weakness ``(n,) float64`` in [0, 1].

    ``poses`` ``(n, 3)`` sensor poses, ``half_width`` and ``n_rays`` ``(n,)``; ``verts`` ``(k, 3)`` with
    edges heard to ``edge_range`` and corners to ``corner_range[i]`` (0 rows or negative ranges for none).
    With ``bounces`` > 0 (multipath) the vertices are also heard through each surface that one of the
    beam's rays met beyond the specular limit. Weakness of a ray's echo: the larger of its off-axis
    fraction and its incidence over the specular limit (90 deg without one); 1 for an echo after a bounce.
    """
    n = poses.shape[0]
    out = np.empty(n, dtype=np.float64)
    source = np.zeros(n, dtype=np.int8)
    weak = np.ones(n, dtype=np.float64)
    limit = math.acos(cos_min) if cos_min > 0.0 else 0.5 * math.pi
    mirrors = np.empty(max(1, int(n_rays.max())) if n > 0 else 1, dtype=np.int64)
    for i in range(n):
        best = np.inf
        k = n_rays[i]
        n_mirrors = 0
        for j in range(k):
            off = 0.0 if k == 1 else -half_width[i] + 2.0 * half_width[i] * j / (k - 1)
            a = poses[i, 2] + off
            r, src, c, first = _ray_echo(poses[i, 0], poses[i, 1], math.cos(a), math.sin(a), seg, cos_min, bounces)
            if first >= 0 and (n_mirrors == 0 or mirrors[n_mirrors - 1] != first):
                mirrors[n_mirrors] = first  # neighbouring rays mostly meet the same surface
                n_mirrors += 1
            if r < best:
                best = r
                source[i] = src
                if src == SOURCE_DIRECT:
                    w_off = abs(off) / half_width[i] if half_width[i] > 0.0 else 0.0
                    weak[i] = min(1.0, max(w_off, math.acos(min(1.0, c)) / limit))
                else:
                    weak[i] = 1.0
        if verts.shape[0] > 0:
            d, w = _vertex_echo(poses[i, 0], poses[i, 1], poses[i, 2], half_width[i], verts, seg, edge_range,
                                corner_range[i])  # fmt: skip
            if d < best:
                best = d
                source[i] = SOURCE_VERTEX
                weak[i] = w
            for q in range(n_mirrors if bounces > 0 else 0):
                dup = False
                for p in range(q):
                    dup = dup or mirrors[p] == mirrors[q]
                if dup:
                    continue
                d = _mirror_vertex_echo(poses[i, 0], poses[i, 1], poses[i, 2], half_width[i], verts, seg,
                                        mirrors[q], cos_min, edge_range, corner_range[i], best)  # fmt: skip
                if d < best:
                    best = d
                    source[i] = SOURCE_MIRROR_VERTEX
                    weak[i] = 1.0
        out[i] = best
    return out, source, weak
