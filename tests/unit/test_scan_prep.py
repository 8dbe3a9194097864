"""The mapper's jitted per-scan bookkeeping (services/mapper/scan_prep.py) against its numpy twins."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from services.runtime.errors import BadRequestError
from services.runtime.geometry import K2_90, ellipse90
from services.mapper import kernels_uncertain as ku
from services.mapper.pose import C_MOVE_SIM, C_TURN_SIM, MotionModel, PoseTracker
from services.mapper.scan_prep import (
    major_axis_90,
    prepare_scan,
    random_walk_step,
    relative_covariance,
    sensor_covariances_jit,
    uncertain_scan,
    uncertain_scan_packed,
    unpack_ir,
    unpack_lines,
    unpack_part,
)
from services.mapper.update import sensor_world_poses
from services.mapper.update_uncertain import _covariances


def _numpy_prepare(pose, mounts, last_pose, ranges, is_sonar, min_move, min_turn, no_echo_free):  # noqa: PLR0917
    """The mapper's rate limit as it was written in numpy (docs/algorithms.md §2.6)."""
    poses = sensor_world_poses(pose, mounts)
    echo = ~np.isnan(ranges)
    moved = np.hypot(poses[:, 0] - last_pose[:, 0], poses[:, 1] - last_pose[:, 1])
    turned = np.abs(np.angle(np.exp(1j * (poses[:, 2] - last_pose[:, 2]))))
    fresh = np.isnan(moved) | (moved >= min_move) | (turned >= min_turn)
    use = fresh & is_sonar & (echo | no_echo_free)
    ir = fresh & ~is_sonar
    new_last = last_pose.copy()
    new_last[use | ir] = poses[use | ir]
    return poses, use, ir, echo, new_last


@pytest.mark.parametrize("no_echo_free", [False, True])
def test_prepare_scan_matches_the_numpy_rate_limit(no_echo_free: bool) -> None:
    rng = np.random.default_rng(5)
    m = 24
    mounts = np.c_[rng.uniform(-0.3, 0.3, (m, 2)), rng.uniform(-math.pi, math.pi, m)]
    is_sonar = rng.random(m) < 0.7
    last = np.full((m, 3), np.nan)
    pose = np.array([1.0, 2.0, 0.3])
    decided = 0
    for _ in range(300):
        # Small steps around the thresholds (5 cm, 5 deg), some readings without an echo.
        pose = pose + np.r_[rng.normal(0.0, 0.03, 2), rng.normal(0.0, 0.06)]
        ranges = np.where(rng.random(m) < 0.2, np.nan, rng.uniform(0.2, 5.0, m))
        want = _numpy_prepare(pose, mounts, last, ranges, is_sonar, 0.05, math.radians(5), no_echo_free)
        got_last = last.copy()
        poses, use, ir, echo = prepare_scan(pose, mounts, got_last, ranges, is_sonar, 0.05, math.radians(5),
                                            no_echo_free, True)  # fmt: skip
        np.testing.assert_allclose(poses, want[0], rtol=0, atol=1e-15)
        np.testing.assert_array_equal(use, want[1])
        np.testing.assert_array_equal(ir, want[2])
        np.testing.assert_array_equal(echo, want[3])
        np.testing.assert_allclose(got_last, want[4], rtol=0, atol=1e-15)
        # Without commit the sensor table is left alone.
        untouched = last.copy()
        prepare_scan(pose, mounts, untouched, ranges, is_sonar, 0.05, math.radians(5), no_echo_free, False)
        np.testing.assert_array_equal(untouched, last)
        decided += int((~want[1] & is_sonar).sum())
        last = want[4]
    assert decided > 500  # the rate limit refused readings, not only passed them


def test_random_walk_step_matches_the_numpy_propagation() -> None:
    rng = np.random.default_rng(9)
    for _ in range(200):
        x = np.r_[rng.uniform(-5, 5, 2), rng.uniform(-math.pi, math.pi)]
        a = rng.normal(size=(3, 3))
        cov = a @ a.T * 1e-3
        step = np.r_[rng.normal(0.0, 0.1, 2), rng.normal(0.0, 0.2)]
        ds = float(rng.uniform(0.0, 0.2))
        # docs/algorithms.md §1.4 in numpy: C_u = ds C_M' + |dtheta| C_T, C_M' turned by pi for a backward step.
        f = np.diag([-1.0, -1.0, 1.0]) if step[0] < 0.0 else np.eye(3)
        c_u = ds * (f @ C_MOVE_SIM @ f) + abs(step[2]) * C_TURN_SIM
        c, s = math.cos(x[2]), math.sin(x[2])
        ex, ey = step[0] * c - step[1] * s, step[0] * s + step[1] * c
        j1 = np.array([[1.0, 0.0, -ey], [0.0, 1.0, ex], [0.0, 0.0, 1.0]])
        j2 = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        want_c = j1 @ cov @ j1.T + j2 @ c_u @ j2.T
        want_x = np.array([x[0] + ex, x[1] + ey, math.atan2(math.sin(x[2] + step[2]), math.cos(x[2] + step[2]))])
        got_x, got_c = random_walk_step(x, cov, step, C_MOVE_SIM, C_TURN_SIM, ds)
        np.testing.assert_allclose(got_x, want_x, rtol=0, atol=1e-15)
        np.testing.assert_allclose(got_c, 0.5 * (want_c + want_c.T), rtol=1e-12, atol=1e-18)
        np.testing.assert_array_equal(got_c, got_c.T)


def test_tracker_random_walk_grows_the_covariance_along_a_drive() -> None:
    tracker = PoseTracker(MotionModel(kind="random_walk"))
    traces = []
    for k in range(50):
        _, cov = tracker.update((0.05 * k, 0.0, 0.01 * k))
        traces.append(float(np.trace(cov)))
        assert np.all(np.linalg.eigvalsh(cov) >= -1e-15)
    assert traces[0] == 0.0 and all(b > a for a, b in itertools.pairwise(traces))


def _random_cov(rng: np.random.Generator, rank: int = 3) -> np.ndarray:
    a = rng.normal(0.0, 0.1, (3, rank))
    return a @ a.T


def test_relative_covariance_matches_the_numpy_formula_and_flags_what_needs_projection() -> None:
    rng = np.random.default_rng(11)
    flagged = 0
    for _ in range(400):
        ref_pose, pose = rng.uniform(-5, 5, 3), rng.uniform(-5, 5, 3)
        ref_cov = _random_cov(rng)
        j = np.eye(3)
        j[0, 2], j[1, 2] = -(pose[1] - ref_pose[1]), pose[0] - ref_pose[0]
        # Half the cases grow from the reference (a PSD difference), half are arbitrary (often not PSD).
        grown = j @ ref_cov @ j.T + _random_cov(rng)
        cov = 0.5 * (grown + grown.T) if rng.random() < 0.5 else _random_cov(rng)
        want = cov - j @ ref_cov @ j.T
        want = 0.5 * (want + want.T)
        got, psd = relative_covariance(pose, cov, ref_pose, ref_cov)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
        lowest = np.linalg.eigvalsh(want).min()
        scale = max(np.abs(cov).max(), np.abs(j @ ref_cov @ j.T).max())
        if psd:
            assert lowest >= -1e-9 * scale
        else:
            flagged += 1
            assert lowest < 1e-9 * scale  # flagged ones really sit at or below the PSD boundary
    assert 20 < flagged < 380


def test_major_axis_90_is_ellipse90s_semi_major_axis() -> None:
    rng = np.random.default_rng(12)
    for _ in range(200):
        c = _random_cov(rng, rank=int(rng.integers(1, 4)))
        assert major_axis_90(c, K2_90) == pytest.approx(ellipse90(c[:2, :2])[0], rel=1e-12, abs=1e-15)
    assert major_axis_90(np.zeros((3, 3)), K2_90) == 0.0


def test_sensor_covariances_jit_matches_the_einsum() -> None:
    rng = np.random.default_rng(13)
    robot, cov, sensors = rng.uniform(-3, 3, 3), _random_cov(rng), rng.uniform(-3, 3, (16, 3))
    j = np.zeros((16, 3, 3))
    j[:, 0, 0] = j[:, 1, 1] = j[:, 2, 2] = 1.0
    j[:, 0, 2] = -(sensors[:, 1] - robot[1])
    j[:, 1, 2] = sensors[:, 0] - robot[0]
    np.testing.assert_allclose(sensor_covariances_jit(robot, cov, sensors), np.einsum("mij,jk,mlk->mil", j, cov, j),
                               rtol=1e-12, atol=1e-15)  # fmt: skip
    assert sensor_covariances_jit(robot, cov, np.empty((0, 3))).shape == (0, 3, 3)


def test_the_covariance_fast_check_accepts_only_what_the_exact_checks_accept() -> None:
    rng = np.random.default_rng(14)
    accepted = 0
    for _ in range(300):
        covs = np.stack([_random_cov(rng) for _ in range(4)])
        kind = rng.integers(0, 4)
        if kind == 1:
            covs[0, 0, 0] = -1e-3  # not PSD
        elif kind == 2:
            covs[1, 0, 1] += 1e-3  # not symmetric
        elif kind == 3:
            covs[2, 2, 2] = np.nan
        out = np.empty_like(covs)
        fast = ku._covariances_plainly_valid(covs, out)
        accepted += fast
        if fast:
            # What the wrapper's exact checks demand: symmetric to 1e-9, eigenvalues >= -1e-9 of the scale.
            scale = np.abs(covs).max(axis=(1, 2))
            assert (np.abs(covs - covs.transpose(0, 2, 1)).max(axis=(1, 2)) <= 1e-9 * scale).all()
            assert (np.linalg.eigvalsh(out).min(axis=1) >= -1e-9 * scale).all()
            np.testing.assert_array_equal(_covariances(covs, 4), out)
            np.testing.assert_allclose(out, 0.5 * (covs + covs.transpose(0, 2, 1)), rtol=0, atol=0)
        if kind:
            assert not fast
            with pytest.raises(BadRequestError):
                _covariances(covs, 4)
    assert accepted > 50


def _numpy_uncertain_scan(pose, cov, mounts, last_pose, ranges, is_sonar, beam, rmin, rmax):  # noqa: PLR0917
    """MapperService's uncertainty-aware per-scan steps as they were written in numpy (before scan_prep
    did them in one call): rate limit, too-uncertain test, compaction, sensor covariances, last_pose."""
    poses, use, ir, echo, _ = _numpy_prepare(pose, mounts, last_pose, ranges, is_sonar, 0.05, math.radians(5.0),
                                             False)  # fmt: skip
    n_fresh = int(use.sum())
    major = math.nan
    if n_fresh:
        major = float(ellipse90(cov[:2, :2])[0])
        if not (major <= 1.0 and cov[2, 2] <= 0.5**2):
            use[:] = False
    new_last = last_pose.copy()
    new_last[use | ir] = poses[use | ir]
    sel = poses[use]
    covs = sensor_covariances_jit(pose, cov, sel)
    return (poses, use, ir, echo, n_fresh, major, sel, np.where(echo[use], ranges[use], 0.0), echo[use], beam[use],
            rmin[use], rmax[use], covs, new_last)  # fmt: skip


@pytest.mark.parametrize("sigma_m", [0.0, 0.05, 0.3, 2.0])
def test_uncertain_scan_matches_the_numpy_steps(sigma_m: float) -> None:
    rng = np.random.default_rng(7)
    m = 16
    mounts = np.column_stack([rng.uniform(-0.2, 0.2, m), rng.uniform(-0.2, 0.2, m), rng.uniform(-np.pi, np.pi, m)])
    is_sonar = rng.random(m) < 0.8
    beam, rmin, rmax = np.full(m, 0.5), np.full(m, 0.15), np.full(m, 5.0)
    last = np.full((m, 3), np.nan)
    for _ in range(30):
        pose = rng.uniform(-3, 3, 3)
        ranges = np.where(rng.random(m) < 0.3, np.nan, rng.uniform(0.2, 4.9, m))
        a = rng.normal(size=(3, 3)) * sigma_m
        cov = a @ a.T
        want = _numpy_uncertain_scan(pose, cov, mounts, last, ranges, is_sonar, beam, rmin, rmax)
        got_last = last.copy()
        got = uncertain_scan(pose, cov, mounts, got_last, ranges, is_sonar, beam, rmin, rmax, 0.05,
                             math.radians(5.0), False, 1.0, 0.5**2, K2_90)  # fmt: skip
        assert got[4] == want[4]
        np.testing.assert_allclose(got[5], want[5], rtol=1e-12)  # ellipse90 takes the eigenvalues otherwise
        for k in (0, 1, 2, 3, 6, 7, 8, 9, 10, 11, 12):
            np.testing.assert_array_equal(got[k], want[k])
        np.testing.assert_array_equal(got_last, want[13])
        last = got_last


@pytest.mark.parametrize("sigma_m", [0.0, 0.05, 2.0])
def test_uncertain_scan_packed_unpacks_to_the_separate_arrays(sigma_m: float) -> None:
    """The mapper's one-array form of a scan gives, through its unpackers, exactly what uncertain_scan, the
    line returns' masks and the IR selection give: the used readings (echo as 0.0 / 1.0), the sonar echoes,
    and the IR readings with no echo as range 0 (np.nan_to_num); last_pose moves on alike. Mounts with IR
    rangers among the sonars, ranges without echoes, repeated poses, too-uncertain poses (sigma 2 m)."""
    rng = np.random.default_rng(23)
    m = 16
    mounts = np.column_stack([rng.uniform(-0.2, 0.2, m), rng.uniform(-0.2, 0.2, m), rng.uniform(-np.pi, np.pi, m)])
    is_sonar = rng.random(m) < 0.75
    beam, rmin, rmax = rng.uniform(0.1, 0.6, m), np.full(m, 0.15), np.where(is_sonar, 5.0, 0.8)
    last_a, last_b = np.full((m, 3), np.nan), np.full((m, 3), np.nan)
    seen = {"part": 0, "lines": 0, "ir": 0, "empty": 0}
    pose = np.zeros(3)
    for step in range(40):
        if step % 4 or not step:  # every fourth scan repeats the last: the rate limit leaves nothing to use
            pose = rng.uniform(-3, 3, 3)
            ranges = np.where(rng.random(m) < 0.3, np.nan, rng.uniform(0.2, 4.9, m))
        a = rng.normal(size=(3, 3)) * sigma_m
        cov = a @ a.T
        args = (pose, cov, mounts)
        rest = (ranges, is_sonar, beam, rmin, rmax, 0.05, math.radians(5.0), False, 1.0, 0.5**2, K2_90)
        want = uncertain_scan(*args, last_a, *rest)
        poses, _, ir, echo, n_fresh, major, *part = want
        n_fresh_p, n, q, k, major_p, pack = uncertain_scan_packed(*args, last_b, *rest)
        np.testing.assert_array_equal(last_b, last_a)
        assert (n_fresh_p, n, q) == (n_fresh, len(part[1]), int(ir.sum()))
        assert major_p == major or (math.isnan(major_p) and math.isnan(major))
        got = unpack_part(pack, n)
        for g, w in zip(got, part, strict=True):
            np.testing.assert_array_equal(g, w)
            assert g.flags.c_contiguous
        mask = is_sonar & echo
        assert k == int(mask.sum())
        for g, w in zip(unpack_lines(pack, n, k), (poses[mask], ranges[mask], beam[mask]), strict=True):
            np.testing.assert_array_equal(g, w)
            assert g.flags.c_contiguous
        ir_want = (poses[ir], np.nan_to_num(ranges[ir]), echo[ir], rmax[ir])
        for g, w in zip(unpack_ir(pack, n, k, q), ir_want, strict=True):
            np.testing.assert_array_equal(g, w)
            assert g.dtype == w.dtype
        assert len(pack) == 17 * n + 5 * k + 6 * q
        seen["part"] += n > 0
        seen["lines"] += k > 0
        seen["ir"] += q > 0
        seen["empty"] += n == 0
    assert seen["lines"] and seen["ir"] and seen["empty"]
    assert seen["part"] or sigma_m > 1.0


def test_echo_rows_is_numpy_masking() -> None:
    """scan_prep.echo_rows (the line returns' selection, without numpy's GIL-releasing 2-D indexing)
    gives what numpy's masks give, for empty, partial and full masks."""
    from services.mapper.scan_prep import echo_rows

    rng = np.random.default_rng(5)
    for m in (0, 1, 16, 24):
        poses, ranges, beam = rng.normal(size=(m, 3)), rng.uniform(0.2, 5.0, m), rng.uniform(0.1, 0.6, m)
        for mask in (np.zeros(m, bool), np.ones(m, bool), rng.random(m) < 0.5):
            p, r, b = echo_rows(poses, ranges, beam, mask)
            np.testing.assert_array_equal(p, poses[mask])
            np.testing.assert_array_equal(r, ranges[mask])
            np.testing.assert_array_equal(b, beam[mask])
            assert p.shape == (int(mask.sum()), 3)
