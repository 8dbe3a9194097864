"""Poses, Jacobians, the motion-error presets, the pose tracker and the 90% ellipse (docs/algorithms.md §1)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.runtime.errors import BadRequestError
from services.runtime.geometry import K2_90, ellipse90
from services.mapper.pose import (
    C_MOVE_REAL,
    C_MOVE_SIM,
    C_TURN_REAL,
    C_TURN_SIM,
    MotionModel,
    PoseTracker,
    compound,
    compound_jacobians,
    inverse,
    propagate,
    sensor_covariance,
)


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-math.pi, math.pi)])


def _numeric_jacobian(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:  # type: ignore[no-untyped-def]
    cols = []
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        d = f(x + e) - f(x - e)
        d[2] = math.remainder(d[2], 2 * math.pi)
        cols.append(d / (2 * h))
    return np.stack(cols, axis=1)


def test_compound_and_inverse_round_trip() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, y = _random_pose(rng), _random_pose(rng)
        xi, _ = inverse(x)
        np.testing.assert_allclose(compound(x, xi), 0.0, atol=1e-12)
        np.testing.assert_allclose(compound(xi, x), 0.0, atol=1e-12)
        # Tail-to-tail recovers the relative pose.
        np.testing.assert_allclose(compound(inverse(x)[0], compound(x, y)), y, atol=1e-12)
    np.testing.assert_allclose(compound([1.0, 2.0, math.pi / 2], [0.5, 0.1, math.pi]), [0.9, 2.5, -math.pi / 2])
    batch = compound(np.zeros((4, 3)), np.tile([1.0, 0.0, 0.3], (4, 1)))
    assert batch.shape == (4, 3)


def test_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        x1, x2 = _random_pose(rng), _random_pose(rng)
        j1, j2 = compound_jacobians(x1, x2)
        np.testing.assert_allclose(j1, _numeric_jacobian(lambda v, b=x2: compound(v, b), x1), atol=1e-8)
        np.testing.assert_allclose(j2, _numeric_jacobian(lambda v, a=x1: compound(a, v), x2), atol=1e-8)
        _, ji = inverse(x1)
        np.testing.assert_allclose(ji, _numeric_jacobian(lambda v: inverse(v)[0], x1), atol=1e-8)


def test_propagate_matches_monte_carlo_for_small_errors() -> None:
    rng = np.random.default_rng(2)
    x1, x2 = np.array([1.0, -0.5, 0.7]), np.array([2.0, 0.3, -0.4])
    c1, c2 = np.diag([1e-4, 4e-4, 2e-4]), C_MOVE_REAL * 0.1
    j1, j2 = compound_jacobians(x1, x2)
    c3 = propagate(c1, j1, c2, j2)
    n = 200_000
    s1 = x1 + rng.multivariate_normal(np.zeros(3), c1, n)
    s2 = x2 + rng.multivariate_normal(np.zeros(3), c2, n)
    mc = np.cov(compound(s1, s2).T)
    np.testing.assert_allclose(c3, mc, rtol=0.03, atol=2e-6)


def test_table1_presets() -> None:
    np.testing.assert_allclose(np.diag(C_MOVE_SIM), [2.3428e-4, 1.0412e-4, 0.0], rtol=1e-4)
    np.testing.assert_allclose(np.diag(C_TURN_SIM), [0.0, 0.0, 1.0412e-4], rtol=1e-4)
    assert np.count_nonzero(C_MOVE_SIM - np.diag(np.diag(C_MOVE_SIM))) == 0
    assert math.sqrt(C_MOVE_SIM[0, 0]) == pytest.approx(0.0153, abs=1e-4)


def test_table3_presets_as_printed_and_positive_definite() -> None:
    move = [[1.7893e-3, 2.0020e-4, 3.0316e-4], [2.0020e-4, 4.0804e-4, 2.4011e-5], [3.0316e-4, 2.4011e-5, 1.9097e-3]]
    turn = [[3.4596e-4, -4.5918e-5, 6.4203e-5], [-4.5918e-5, 2.9929e-4, -6.5425e-5],
            [6.4203e-5, -6.5425e-5, 4.8400e-4]]  # fmt: skip
    np.testing.assert_allclose(C_MOVE_REAL, move, rtol=2e-4)
    np.testing.assert_allclose(C_TURN_REAL, turn, rtol=2e-4)
    for c in (C_MOVE_REAL, C_TURN_REAL):
        np.testing.assert_array_equal(c, c.T)
        assert np.linalg.eigvalsh(c).min() > 0.0
    assert not C_MOVE_REAL.flags.writeable


def test_ellipse90_example_and_coverage() -> None:
    a, b, ang = ellipse90(C_MOVE_REAL[:2, :2])
    assert (a, b) == pytest.approx((0.0915, 0.0418), abs=1e-4)
    assert math.degrees(ang) == pytest.approx(8.1, abs=0.05)
    rng = np.random.default_rng(3)
    c = np.array([[0.04, 0.018], [0.018, 0.015]])
    a, b, ang = ellipse90(c)
    pts = rng.multivariate_normal(np.zeros(2), c, 100_000)
    u = pts[:, 0] * math.cos(ang) + pts[:, 1] * math.sin(ang)
    v = -pts[:, 0] * math.sin(ang) + pts[:, 1] * math.cos(ang)
    inside = np.mean((u / a) ** 2 + (v / b) ** 2 <= 1.0)
    assert abs(inside - 0.9) <= 0.005
    assert pytest.approx(4.60517, abs=1e-5) == K2_90
    assert ellipse90(np.zeros((2, 2))) == (0.0, 0.0, 0.0)
    with pytest.raises(BadRequestError):
        ellipse90(np.zeros(3))


def _drive(tracker: PoseTracker, odoms: list[np.ndarray]) -> list[np.ndarray]:
    return [tracker.update(o)[1] for o in odoms]


def _straight(d_m: float, steps: int, start: np.ndarray | None = None) -> list[np.ndarray]:
    s = np.zeros(3) if start is None else start
    return [compound(s, [d_m * i / steps, 0.0, 0.0]) for i in range(steps + 1)]


def test_segment_variance_grows_with_d2_random_walk_with_d() -> None:
    seg = _drive(PoseTracker(MotionModel("segment")), _straight(2.0, 20))
    walk = _drive(PoseTracker(MotionModel("random_walk")), _straight(2.0, 20))
    d = np.linspace(0.0, 2.0, 21)
    np.testing.assert_allclose([c[0, 0] for c in seg], d**2 * C_MOVE_SIM[0, 0], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose([c[1, 1] for c in seg], d**2 * C_MOVE_SIM[1, 1], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose([c[0, 0] for c in walk], d * C_MOVE_SIM[0, 0], rtol=1e-9, atol=1e-15)
    # sigma linear in D within a segment, sqrt(D) for the random walk.
    assert seg[20][0, 0] / seg[10][0, 0] == pytest.approx(4.0)
    assert walk[20][0, 0] / walk[10][0, 0] == pytest.approx(2.0)


def _square_path(steps: int) -> list[np.ndarray]:
    """1 m forward, 90 deg left in place, 1 m forward, sampled with ``steps`` scans per segment."""
    path = _straight(1.0, steps)
    end = path[-1]
    path += [compound(end, [0.0, 0.0, 0.5 * math.pi * i / steps]) for i in range(1, steps + 1)]
    path += _straight(1.0, steps, path[-1])[1:]
    return path


@pytest.mark.parametrize("preset", ["table1_sim", "table3_measured"])
def test_segment_chain_is_independent_of_scan_rate(preset: str) -> None:
    model = MotionModel("segment", preset)  # type: ignore[arg-type]
    coarse = _drive(PoseTracker(model), _square_path(1))[-1]
    fine = _drive(PoseTracker(model), _square_path(17))[-1]
    np.testing.assert_allclose(fine, coarse, rtol=1e-9, atol=1e-15)
    # The chain by hand: three segments, each compounded once with amount^2 C_M.
    x, c = np.zeros(3), np.zeros((3, 3))
    for u, cu in (([1.0, 0, 0], model.c_move), ([0, 0, math.pi / 2], (math.pi / 2) ** 2 * model.c_turn),
                  ([1.0, 0, 0], model.c_move)):  # fmt: skip
        j1, j2 = compound_jacobians(x, u)
        x, c = compound(x, u), propagate(c, j1, cu, j2)
    np.testing.assert_allclose(coarse, c, rtol=1e-9, atol=1e-15)


def test_arc_and_backward_segments() -> None:
    model = MotionModel("segment", "table3_measured")
    radius, phi = 2.0, 0.6
    arc = [np.array([radius * math.sin(t), radius * (1 - math.cos(t)), t]) for t in np.linspace(0, phi, 9)]
    c = _drive(PoseTracker(model), arc)[-1]
    # Path length, not chord, as the amount: C_u = D^2 C_move + Phi^2 C_turn, in the start frame.
    np.testing.assert_allclose(c, (radius * phi) ** 2 * model.c_move + phi**2 * model.c_turn, rtol=1e-9)
    back = _drive(PoseTracker(model), [np.zeros(3), np.array([-0.5, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0])])
    flip = np.diag([-1.0, -1.0, 1.0])
    np.testing.assert_allclose(back[-1], flip @ model.c_move @ flip, rtol=1e-9)
    # Forward then back is two segments (the second starts at the first's end).
    fb = _drive(PoseTracker(model), [np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([0.5, 0.0, 0.0])])
    j1, j2 = compound_jacobians([1.0, 0.0, 0.0], [-0.5, 0.0, 0.0])
    np.testing.assert_allclose(fb[-1], propagate(model.c_move, j1, 0.25 * flip @ model.c_move @ flip, j2), rtol=1e-9)


def test_tracker_frame_offset_initial_pose_and_external() -> None:
    model = MotionModel("segment")
    offset = np.array([5.0, -3.0, 1.1])
    t1, t2 = PoseTracker(model, initial_pose=np.zeros(3)), PoseTracker(model, initial_pose=np.zeros(3))
    path = _square_path(4)
    for o in path:
        p1, c1 = t1.update(o)
        p2, c2 = t2.update(compound(offset, o))
    np.testing.assert_allclose(p1, p2, atol=1e-12)
    np.testing.assert_allclose(c1, c2, atol=1e-15)
    ext = np.diag([0.01, 0.02, 0.003])
    t1.set_external([1.0, 1.0, 0.0], ext)
    np.testing.assert_array_equal(t1.covariance, ext)
    p, c = t1.update(compound(path[-1], [0.5, 0.0, 0.0]))
    np.testing.assert_allclose(p, [1.5, 1.0, 0.0], atol=1e-12)
    j1, j2 = compound_jacobians([1.0, 1.0, 0.0], [0.5, 0.0, 0.0])
    np.testing.assert_allclose(c, propagate(ext, j1, 0.25 * C_MOVE_SIM, j2), rtol=1e-12, atol=1e-18)
    with pytest.raises(BadRequestError):
        MotionModel("ekf")  # type: ignore[arg-type]
    with pytest.raises(BadRequestError):
        t1.update([0.0, np.nan, 0.0])


def test_sensor_covariance_lever_arm() -> None:
    c_r = np.diag([1e-4, 4e-4, 0.01])
    c_s = sensor_covariance([0.0, 0.0, 0.0], c_r, [0.2, 0.0, 0.5])
    # A 0.2 m forward mount moves sideways with the heading error: var_y += 0.2^2 var_theta.
    np.testing.assert_allclose(c_s, [[1e-4, 0, 0], [0, 4e-4 + 0.04 * 0.01, 0.2 * 0.01], [0, 0.2 * 0.01, 0.01]])
    rng = np.random.default_rng(4)
    robot, mount = np.array([1.0, 2.0, 0.8]), np.array([0.15, -0.1, -1.2])
    c_r = np.diag([2e-4, 1e-4, 3e-4])
    samples = robot + rng.multivariate_normal(np.zeros(3), c_r, 200_000)
    mc = np.cov(compound(samples, mount).T)
    np.testing.assert_allclose(sensor_covariance(robot, c_r, mount), mc, rtol=0.03, atol=1e-6)


@pytest.mark.parametrize("kind", ["segment", "random_walk"])
def test_set_reported_and_advance_are_set_external_and_update_bit_for_bit(kind: str) -> None:
    """The mapper's lean paths leave the tracker as the checked ones do: set_reported (a localised robot's
    scan) as set_external, with the same covariance (symmetrised from a matrix that is symmetric only within
    the schema's tolerance); advance (an odometry-only scan) as update, with the same poses and
    covariances at every step, whether reports and steps alternate, runs of steps follow a report, or
    the chain starts with steps."""
    rng = np.random.default_rng(11)
    model = MotionModel(kind)  # type: ignore[arg-type]
    slow, fast = PoseTracker(model), PoseTracker(model)
    odom = np.zeros(3)
    for step in range(120):
        odom = compound(odom, [rng.uniform(0.0, 0.08), rng.normal(0.0, 0.005), rng.normal(0.0, 0.05)])
        o = (float(odom[0]), float(odom[1]), float(odom[2]))
        if step % 7 in (3, 5) and step > 20:
            a = rng.normal(size=(3, 3)) * rng.uniform(0.001, 0.3)
            cov = a @ a.T
            cov[0, 1] += 1e-12 * rng.normal()  # symmetric to the schema's tolerance, not exactly
            cov9 = [float(v) for v in cov.ravel()]
            slow.set_external(o, np.reshape(cov9, (3, 3)), o)
            got = fast.set_reported(o, cov9)
            np.testing.assert_array_equal(got, slow.covariance)
            assert (got == got.T).all()
        else:
            p_slow, c_slow = slow.update(o)
            c_fast = fast.advance(o)
            np.testing.assert_array_equal(fast.pose, p_slow)
            np.testing.assert_array_equal(c_fast, c_slow)
            assert c_fast.flags.c_contiguous
        np.testing.assert_array_equal(fast.pose, slow.pose)
        np.testing.assert_array_equal(fast.covariance, slow.covariance)
