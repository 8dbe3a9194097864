"""Local robot-centred grids and their assembly into the global map (docs/algorithms.md §10)."""

from __future__ import annotations

import numpy as np
import pytest

from clients.sim.robot import SimRobot
from services.runtime.errors import BadRequestError
from services.mapper.assembly import reduce_cells, resolution_factor, sigma_eff_m
from services.mapper.local_grid import MAX_LOCAL_TILES
from services.mapper.service import MapperService, MapperSettings
from services.mapper.tiles import FIXED_SCALE
from services.runtime.observation import Observation

LOCALISED = (0.01, 0.0025)


def observations(robot_id: str, n: int, seed: int, *, localised: bool = True, route: int = 0) -> list[Observation]:
    sim = SimRobot(robot_id, "office", route=route, sensors="p3dx16", map_id="m", seed=seed,
                   localiser_sigma=LOCALISED if localised else None)
    config = sim.config()
    return [Observation(k + 1, robot_id, "m", config, sim.next_scan()) for k in range(n)]


def interleave(*streams: list[Observation]) -> list[Observation]:
    out = [o for group in zip(*streams, strict=True) for o in group]
    return [Observation(k + 1, o.robot_id, o.map_id, o.config, o.scan) for k, o in enumerate(out)]


def global_cells(service: MapperService) -> np.ndarray:
    return service.get_map("m").read_region((-5.0, -5.0, 25.0, 25.0), 10**8)[0]


def test_each_reading_enters_once_global_is_the_sum_of_contributions() -> None:
    service = MapperService()
    service.apply(interleave(observations("r1", 300, 1), observations("r2", 300, 2, route=1)))
    state = service.get_map("m")
    assert set(state.contributions) == {"r1", "r2"}
    box = (-100, -100, 500, 500)
    w, h = box[2] - box[0] + 1, box[3] - box[1] + 1
    total = sum(c.read_cells(box[0], box[1], w, h) for c in state.contributions.values())
    stored = state.tiles.read_cells(box[0], box[1], w, h)
    assert stored.dtype == np.int64 and np.abs(total).max() > 5 * FIXED_SCALE  # a real map, in fixed point
    np.testing.assert_array_equal(stored, total)  # integer sums: exact
    # The global map is unclamped in storage (sums past L_MAX) and clamped when read.
    assert np.abs(stored).max() > 7.0 * FIXED_SCALE
    assert np.abs(global_cells(service)).max() <= 7.0


def test_removing_a_robot_equals_a_run_without_it() -> None:
    r1, r2 = observations("r1", 300, 1), observations("r2", 300, 2, route=1)
    both = MapperService()
    both.apply(interleave(r1, r2))
    before = global_cells(both)
    version = both.set_contribution_weight("m", "r2", 0.0)
    assert version > both.get_map("m").scans_integrated - 1
    alone = MapperService()
    alone.apply(r1)
    removed, expected = global_cells(both), global_cells(alone)
    assert np.abs(before - expected).max() > 1.0  # r2 really contributed
    # Fixed-point sums are exact and order-free: the same map, bit for bit.
    np.testing.assert_array_equal(removed, expected)
    assert both.get_map("m").tiles.digest() == alone.get_map("m").tiles.digest()
    assert both.contributions("m") == {"r1": 1.0, "r2": 0.0}
    # Half weight is half of r2's evidence on top of r1's (R3, tempered addition), before the clamp.
    both.set_contribution_weight("m", "r2", 0.5)
    state = both.get_map("m")
    c1, c2 = state.contributions["r1"], state.contributions["r2"]
    cells = state.tiles.read_cells(0, 0, 256, 256)
    half = np.rint(0.5 * c2.read_cells(0, 0, 256, 256).astype(np.float64)).astype(np.int64)
    np.testing.assert_array_equal(cells, c1.read_cells(0, 0, 256, 256) + half)
    with pytest.raises(BadRequestError):
        both.set_contribution_weight("m", "r2", 1.5)


def test_robots_are_independent_so_arrival_order_does_not_matter() -> None:
    r1, r2 = observations("r1", 200, 1), observations("r2", 200, 2, route=1)
    a, b, c = MapperService(), MapperService(), MapperService()
    a.apply(interleave(r1, r2))
    b.apply(r2 + r1)
    for k in range(0, 400, 7):  # another batching of the interleaved stream
        c.apply(interleave(r1, r2)[k : k + 7])
    assert a.get_map("m").tiles.digest() == b.get_map("m").tiles.digest() == c.get_map("m").tiles.digest()
    assert a.get_map("m").locals["r1"].tiles.digest() == b.get_map("m").locals["r1"].tiles.digest()


def test_coarser_global_map_follows_10_5_and_rebuilds_identically() -> None:
    obs = observations("r1", 300, 3)
    coarse = MapperService(MapperSettings(resolution_m=0.1, local_resolution_m=0.05))
    coarse.apply(obs)
    state = coarse.get_map("m")
    assert state.k == 2
    fine = state.contributions["r1"].read_cells(-64, -64, 512, 512)
    np.testing.assert_array_equal(state.tiles.read_cells(-32, -32, 256, 256), reduce_cells(fine, 2))
    # The same map re-rendered from the contribution at 0.1 m, and a fine run re-rendered at 0.1 m.
    again = coarse.render_at("m", 0.1).read_cells(-32, -32, 256, 256)
    np.testing.assert_array_equal(again, state.tiles.read_cells(-32, -32, 256, 256))
    direct = MapperService()
    direct.apply(obs)
    np.testing.assert_array_equal(direct.render_at("m", 0.1).read_cells(-32, -32, 256, 256), again)
    with pytest.raises(BadRequestError):
        direct.render_at("m", 0.125)


def test_reduce_rule_max_positive_else_mean() -> None:
    fine = np.array([[-1.0, 2.0, -1.0, -3.0], [0.5, -4.0, -1.0, -1.0]], dtype=np.float32)
    np.testing.assert_allclose(reduce_cells(fine, 2), [[2.0, -1.5]])
    assert resolution_factor(0.24, 0.02) == 12
    with pytest.raises(BadRequestError):
        resolution_factor(0.25, 0.02)  # 12.5 local cells: partial cells are not supported


def test_anchor_uncertainty_holds_evidence_until_the_pose_is_certain_again() -> None:
    # Dead reckoning: the covariance grows, so after a while increments are held, not fused.
    drifting = observations("r1", 400, 4, localised=False)
    held = MapperService(MapperSettings(model="halting", anchor_policy="hold"))
    held.apply(drifting)
    grid = held.get_map("m").locals["r1"]
    assert grid.stats.held_fusions > 0 and grid.held is not None
    inserted = MapperService(MapperSettings(model="halting", anchor_policy="insert"))
    inserted.apply(drifting)
    assert inserted.get_map("m").fusions_uncertain > 0
    assert np.abs(global_cells(inserted)).sum() > np.abs(global_cells(held)).sum()
    # A localiser fix (a tight pose covariance) lets the held evidence in at the next fusion.
    fix = observations("r1", 401, 4, localised=True)[-1]
    fix = Observation(401, "r1", "m", fix.config, fix.scan)
    held.apply([fix])
    assert grid.held is None
    box = (-100, -100, 500, 500)
    cum = grid.tiles.read_cells(box[0], box[1], 601, 601) - grid.fused.read_cells(box[0], box[1], 601, 601)
    assert not cum.any()  # nothing pending: every increment is in the global map


def test_sigma_eff_grows_with_heading_error_and_distance() -> None:
    cov = np.diag([0.01**2, 0.01**2, 0.0025**2])
    assert sigma_eff_m(cov, 0.0) == pytest.approx(0.01)
    assert sigma_eff_m(cov, 5.0) == pytest.approx(np.hypot(0.01, 5.0 * 0.0025))


def test_local_window_is_robot_centred_and_memory_is_bounded() -> None:
    service = MapperService()
    obs = observations("r1", 600, 5)
    service.apply(obs)
    map_id, window, ox, oy, res, _pose, _ = service.local_grid("r1")
    assert map_id == "m" and window.shape == (200, 200) and res == 0.05
    last = obs[-1].scan.odom
    assert ox <= last.x_m < ox + 200 * res and oy <= last.y_m < oy + 200 * res
    assert abs(ox + 100 * res - last.x_m) <= res and abs(oy + 100 * res - last.y_m) <= res
    assert np.abs(window).max() > 1.0 and np.abs(window).max() <= 7.0
    grid = service.get_map("m").locals["r1"]
    # The window covers at most 5 x 5 tiles of 64 cells; the robot drove much farther than that.
    assert grid.tiles.n_tiles <= 25 < MAX_LOCAL_TILES
    gx0, gy0, gx1, gy1 = service.get_map("m").tiles.touched_cell_bounds() or (0, 0, 0, 0)
    assert max(gx1 - gx0, gy1 - gy0) > 300  # the global map reaches well beyond the local window


def test_tile_versions_and_change_log() -> None:
    service = MapperService()
    obs = observations("r1", 100, 6)
    service.apply(obs[:50])
    v50 = service.get_map("m").version
    service.apply(obs[50:])
    records, complete = service.changes_since("m", v50)
    assert complete and records and all(v > v50 for v, _ in records)
    changed = {t for _, ts in records for t in ts}
    for key in changed:
        _, version = service.read_tile("m", *key)
        assert version > v50
    tile, version = service.read_tile("m", 99, 99)
    assert tile is None and version == 0
    state = service.get_map("m")
    state.changes_floor = v50 + 10  # as if the log had been trimmed
    assert service.changes_since("m", v50)[1] is False


def test_blurred_form_for_navigation_is_a_probability_blur() -> None:
    from services.mapper.assembly import blurred_for_navigation

    grid = np.full((41, 41), -2.2, np.float32)  # free, p = 0.1
    grid[:, 20] = 4.6  # a one-cell wall, p = 0.99
    tight = np.diag([1e-6, 1e-6, 0.0])
    assert blurred_for_navigation(grid, tight, 0.05) is grid  # under half a cell: unchanged
    cov = np.diag([0.05**2, 0.05**2, 0.0])  # sigma_eff = one cell
    out = blurred_for_navigation(grid, cov, 0.05)
    # 10.4: blurring the probabilities all but erases a one-cell wall at sigma = one cell (p about 0.45
    # here), which is why this form is for navigation only; blurring log-odds would keep it confident.
    assert -1.0 < out[20, 20] < 1.0
    assert out[20, 10] == pytest.approx(-2.2, abs=0.05)
    logodds_blur = float(np.convolve(grid[20], np.exp(-0.5 * np.arange(-3, 4) ** 2) /
                                     np.exp(-0.5 * np.arange(-3, 4) ** 2).sum(), "same")[20])
    assert logodds_blur > out[20, 20]
