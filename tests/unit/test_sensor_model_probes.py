"""Geometric probes of the sensor models at 0.05 and 0.10 m cells (issue 13; docs/sensor_model.md).

One 30 deg sonar, exact poses, 0.01 m range noise, the simulator's ray model (tests/unit/probes.py). "Near
the surface" means within 2 sigma_n (0.03 m at 2 m) of it: the reading's own noise reaches those cells, so
they are left out of the "in front" and "behind" checks.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.mapper.sensor_model import SonarModelParams
from tests.unit.probes import Grid, corner_poses, doorway_segments, fire, wall, wall_hits_x, wall_poses

HALTING_FAMILY = ("halting", "uncertainty", "case4")
RESOLUTIONS = (0.05, 0.10)
WALL_Y = 2.03  # 0.03 m off a cell boundary at both resolutions, as in the probe
NEAR_M = 0.03
BOX = (-2.0, -0.5, 6.0, 3.5)


def _wall_rows(g: Grid, wall_y: float) -> tuple[np.ndarray, np.ndarray]:
    """Masks of the rows wholly in front of / behind the surface by more than NEAR_M (and beyond 0.5 m)."""
    lo = (g.oy + np.arange(g.p.shape[0])) * g.res_m
    hi = lo + g.res_m
    return (hi < wall_y - NEAR_M) & (lo > 0.5), lo > wall_y + NEAR_M


def _stretch(g: Grid, incidence_deg: float, wall_y: float) -> np.ndarray:
    """Columns of the wall the 21 poses' echoes cover, 0.3 m in from each end."""
    x0, x1 = wall_hits_x(incidence_deg, wall_y)
    return (g.cx >= x0 + 0.3) & (g.cx <= x1 - 0.3)


@pytest.mark.parametrize("res", RESOLUTIONS)
@pytest.mark.parametrize("model", HALTING_FAMILY)
@pytest.mark.parametrize("wall_y", [WALL_Y, 1.97])
def test_a_wall_seen_105_times_is_marked_thin(model: str, res: float, wall_y: float) -> None:
    """The issue's probe: 21 poses 0.1 m apart facing a wall 2 m ahead, 1 and 5 passes."""
    one = fire(model, res, wall_poses(1), wall(wall_y), BOX)
    five = fire(model, res, wall_poses(5), wall(wall_y), BOX)
    cols = _stretch(five, 0.0, wall_y)
    iw = five.row_of(wall_y)
    front, behind = _wall_rows(five, wall_y)
    assert one.p[iw, cols].min() >= 0.65
    assert five.p[iw, cols].min() >= 0.8
    assert five.p[front][:, cols].max() <= 0.2
    assert np.abs(five.p[behind][:, cols] - 0.5).max() <= 0.05
    assert np.abs(one.p[behind][:, cols] - 0.5).max() <= 0.05


@pytest.mark.parametrize("res", RESOLUTIONS)
@pytest.mark.parametrize("model", HALTING_FAMILY)
def test_a_wall_at_30_deg_incidence_is_found_within_a_cell(model: str, res: float) -> None:
    """The beam axis 30 deg off the wall's normal: the echo comes from the beam's edge nearest the normal."""
    g = fire(model, res, wall_poses(5, 30.0), wall(WALL_Y), BOX)
    cols = _stretch(g, 30.0, WALL_Y)
    iw = g.row_of(WALL_Y)
    # The wall's cell or the one in front of it (the arc at R meets the wall at the beam's edge).
    assert g.p[iw - 1 : iw + 1, cols].max(axis=0).min() >= 0.8
    _, behind = _wall_rows(g, WALL_Y)
    assert np.abs(g.p[behind][:, cols] - 0.5).max() <= 0.05


@pytest.mark.parametrize("res", RESOLUTIONS)
@pytest.mark.parametrize("model", HALTING_FAMILY)
def test_a_concave_corner_keeps_both_walls_and_its_free_inside(model: str, res: float) -> None:
    """Poses inside a corner, headings sweeping its 90 deg: both walls are marked from 0.3 m of the corner
    out, and the inside farther than 0.3 m from both walls reads free. (Nearer the corner the walls' edge
    echoes cut it: the arc at R chamfers it, docs/sensor_model.md.)"""
    c = 2.03
    g = fire(model, res, corner_poses(3, (c, c)), np.array([[-5.0, c, c, c], [c, c, c, -5.0]]), (0.0, 0.0, 3.0, 3.0))
    ic, jc = g.col_of(c), g.row_of(c)
    n0, n1 = round(0.3 / res), round(0.6 / res)
    assert g.p[jc, ic - n1 : ic - n0 + 1].min() >= 0.7
    assert g.p[jc - n1 : jc - n0 + 1, ic].min() >= 0.7
    x, y = np.meshgrid(g.cx, g.cy)
    inside = (x < c - 0.3) & (y < c - 0.3) & (np.hypot(x - c, y - c) < 1.2) & (g.p != 0.5)
    assert inside.sum() * res * res > 0.4 and g.p[inside].max() <= 0.3  # at least 0.4 m^2 of it seen


@pytest.mark.parametrize("res", RESOLUTIONS)
@pytest.mark.parametrize("model", HALTING_FAMILY)
def test_a_doorway_stays_open_where_long_echoes_are_trusted(model: str, res: float) -> None:
    """A 0.8 m doorway passed 1 m off, a room 2 m deep behind it, 5 passes. The beams through the doorway
    echo from 3 m: with free evidence trusted to that range (and the beam's full a0 of a surface that always
    echoes, as in a world without specular misses) the doorway stays free. With the defaults, which trust
    free evidence only to 1.5-3 m (long echoes are mostly multipath), the same doorway closes: the check of
    the defaults below pins that trade-off (docs/sensor_model.md, "What the defaults give up")."""
    clean = SonarModelParams(a0=0.9, sigma_phi_frac=0.0, sigma_phi_band_frac=0.0, free_full_m=4.0, free_zero_m=5.0)
    poses = [(float(x), 1.03, math.pi / 2) for _ in range(5) for x in np.arange(-0.5, 3.3, 0.1)]
    segments = doorway_segments(WALL_Y, (1.013, 1.813), 2.0)
    door_walls = []
    for params in (clean, SonarModelParams()):
        g = fire(model, res, poses, segments, (-2.0, 0.0, 5.0, 5.0), params=params)
        iw = g.row_of(WALL_Y)
        door = (g.cx > 1.013 + res) & (g.cx < 1.813 - res)
        beside = ((g.cx > 0.0) & (g.cx < 0.7)) | ((g.cx > 2.1) & (g.cx < 2.8))
        door_walls.append((g.p[iw, door].max(), g.p[iw, beside].min()))
    (door_clean, wall_clean), (door_default, wall_default) = door_walls
    assert door_clean <= 0.35 and wall_clean >= 0.8
    assert wall_default >= 0.8 and door_default > 0.65  # the trade-off the defaults make


@pytest.mark.parametrize("res", RESOLUTIONS)
def test_the_simplified_model_marks_the_wall_but_paints_its_arc(res: float) -> None:
    """The textbook inverse model has no explaining-away: it marks the wall and leaves the cells behind alone,
    but the arc at R stays occupied in front of the wall where the arc leaves it (off the axis), which the
    halting models clear (docs/sensor_model.md)."""
    one = fire("simplified", res, wall_poses(1), wall(WALL_Y), BOX)
    five = fire("simplified", res, wall_poses(5), wall(WALL_Y), BOX)
    cols = _stretch(five, 0.0, WALL_Y)
    iw = five.row_of(WALL_Y)
    front, behind = _wall_rows(five, WALL_Y)
    assert one.p[iw, cols].min() >= 0.65 and five.p[iw, cols].min() >= 0.8
    assert np.abs(five.p[behind][:, cols] - 0.5).max() <= 0.05
    halting = fire("halting", res, wall_poses(5), wall(WALL_Y), BOX)
    assert five.p[iw - 1, cols].max() > 0.9
    assert halting.p[front][:, cols].max() <= 0.2
