"""HiMo compensation formulas (paper Eqs. 1-2, reference-method.md §2.1) on hand-computed values."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from himo_lib.compensation import (compensate_points, correction_vectors, next_T_cur,
                                   residual_from_full_flow, time_to_last_point)
from himo_lib.geometry import pose_flow, se3, yaw_matrix
from himo_lib.pipeline import undistort_scene

from tests.conftest import moving_car_scene


def test_time_to_last_point_uses_frame_max():
    np.testing.assert_allclose(time_to_last_point(np.array([0.0, 0.02, 0.05])), [0.05, 0.03, 0.0], atol=1e-7)


def test_correction_vectors_hand_computed():
    r = np.tile([1.0, 0.0, 0.0], (3, 1))
    d = correction_vectors(r, np.array([0.0, 0.02, 0.05]), 0.1)
    np.testing.assert_allclose(d[:, 0], [0.5, 0.3, 0.0], atol=1e-6)
    assert d.dtype == np.float32
    # T comes from the scene: at 20 Hz the same flow is twice the velocity
    d20 = correction_vectors(r, np.array([0.0, 0.02, 0.05]), 0.05)
    np.testing.assert_allclose(d20[:, 0], [1.0, 0.6, 0.0], atol=1e-6)


def test_max_is_over_the_whole_frame_not_per_lidar():
    # a later (e.g. ground, other LiDAR) point moves every other point further
    r = np.tile([1.0, 0.0, 0.0], (3, 1))
    d = correction_vectors(r, np.array([0.0, 0.05, 0.09]), 0.1)
    np.testing.assert_allclose(d[:2, 0], [0.9, 0.4], atol=1e-6)


def test_compensate_points_adds_d():
    p = np.array([[1.0, 2.0, 3.0]], np.float32)
    out, d = compensate_points(p, np.array([[0.0, 2.0, 0.0]]), np.array([0.0]), 0.1)
    np.testing.assert_allclose(d, 0.0)  # a lone point is its own last point
    p2, d2 = compensate_points(np.zeros((2, 3)), np.array([[0.0, 2.0, 0.0]] * 2), np.array([0.0, 0.1]), 0.1)
    np.testing.assert_allclose(p2[0], [0.0, 2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(p2, d2)


@settings(max_examples=50, deadline=None)
@given(st.floats(0.01, 0.5), st.lists(st.floats(0.0, 0.1), min_size=2, max_size=20))
def test_equal_times_or_zero_flow_change_nothing(period, dts):
    n = len(dts)
    p = np.random.default_rng(n).normal(size=(n, 3)).astype(np.float32)
    same = np.full(n, dts[0])
    out, d = compensate_points(p, np.ones((n, 3)), same, period)
    np.testing.assert_array_equal(out, p)
    out, d = compensate_points(p, np.zeros((n, 3)), np.array(dts), period)
    np.testing.assert_array_equal(out, p)


def test_residual_removes_pose_flow():
    p = np.array([[10.0, 0.0, 0.0], [0.0, 5.0, 1.0]], np.float32)
    T = se3(yaw_matrix(0.1), (1.0, 0.5, 0.0))
    full = pose_flow(p, T) + np.array([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]], np.float32)
    from himo_lib.types import Frame

    f = Frame.build(timestamp_ns=0, points=p, lidar_dt_s=[0.0, 0.0], world_T_ego=np.eye(4))
    np.testing.assert_allclose(residual_from_full_flow(f, full, T), [[2, 0, 0], [0, 0, 0]], atol=1e-5)


def test_next_T_cur_prefers_stored_ego_motion_and_extrapolates_last():
    s = moving_car_scene(n_frames=3, ego_speed_mps=10.0)
    np.testing.assert_allclose(next_T_cur(s, 0)[0, 3], -1.0)
    frames = tuple(f.with_(ego_next_T_ego=None) for f in s.frames)
    s2 = type(s)(frames=frames, sensor_period_s=0.1)
    np.testing.assert_allclose(next_T_cur(s2, 0)[0, 3], -1.0, atol=1e-9)  # from poses
    np.testing.assert_allclose(next_T_cur(s2, 2)[0, 3], -1.0, atol=1e-9)  # constant velocity


@pytest.mark.parametrize("ego_speed", [0.0, 25.0])
def test_gt_oracle_collapses_two_copies(ego_speed):
    s = moving_car_scene(speed_mps=20.0, ego_speed_mps=ego_speed)
    res = undistort_scene(s, "gt")
    f, r = s.frames[0], res.frames[0]
    # the first LiDAR's half (dt = 0) moves by v * T/2 = 1 m, the second's not at all
    np.testing.assert_allclose(r.comp_dis[:20, 0], 1.0, atol=1e-5)
    np.testing.assert_allclose(r.comp_dis[20:40], 0.0, atol=1e-6)
    np.testing.assert_allclose(r.flow_est[:40, 0], 2.0, atol=1e-5)
    assert r.dynamic[:40].all() and not r.dynamic[40:].any()
    np.testing.assert_allclose(r.points_undistorted, f.points + r.comp_dis)


def test_none_leaves_points_unchanged():
    s = moving_car_scene()
    res = undistort_scene(s, "none")
    for f, r in zip(s.frames, res.frames):
        np.testing.assert_array_equal(r.points_undistorted, f.points)
        assert not r.comp_dis.any()


# ---------------------------------------------------------------- rotation-aware compensation
from himo_lib.compensation import rigid_correction_vectors  # noqa: E402
from himo_lib.estimators.base import ObjectMotions  # noqa: E402
from himo_lib.geometry import screw_points, se3_exp, se3_log, se3_power  # noqa: E402


def _turn(theta: float, centre=(10.0, 5.0)) -> np.ndarray:
    """Rotation by theta about the vertical axis through ``centre``."""
    m = se3(yaw_matrix(theta))
    c = np.array([centre[0], centre[1], 0.0])
    m[:3, 3] = c - m[:3, :3] @ c
    return m


def test_se3_log_exp_round_trip_and_power():
    m = _turn(0.3)
    m[:3, 3] += [0.5, -0.2, 0.1]
    phi, rho = se3_log(m)
    np.testing.assert_allclose(se3_exp(phi, rho), m, atol=1e-12)
    half = se3_power(m, 0.5)
    np.testing.assert_allclose(half @ half, m, atol=1e-12)
    np.testing.assert_allclose(se3_power(m, 0.0), np.eye(4), atol=1e-12)


def test_screw_points_equals_per_point_power():
    rng = np.random.default_rng(0)
    m = se3_exp(np.array([0.02, -0.01, 0.25]), np.array([1.0, 0.3, 0.05]))
    p = rng.uniform(-20, 20, (50, 3))
    s = rng.uniform(0, 1, 50)
    slow = np.array([se3_power(m, si)[:3, :3] @ pi + se3_power(m, si)[:3, 3] for pi, si in zip(p, s)])
    np.testing.assert_allclose(screw_points(p, s, m), slow, atol=1e-9)
    # pure translation takes the V = I branch
    t = se3(None, [1.0, 2.0, 0.0])
    np.testing.assert_allclose(screw_points(p, s, t), p + s[:, None] * [1.0, 2.0, 0.0], atol=1e-12)


def test_rotation_aware_moves_points_along_the_arc():
    """A body turning about (10, 5) by 0.06 rad per 0.1 s: each point must land where the body
    point is at the sweep's last firing time, on the arc — the linear form cuts the chord."""
    T, m = 0.1, _turn(0.06)
    p = np.array([[14.0, 5.0, 0.5], [10.0, 9.0, 0.5], [6.0, 5.0, 0.5]])
    dt = np.array([0.0, 0.05, 0.1])
    flow = p @ m[:3, :3].T + m[:3, 3] - p
    d = rigid_correction_vectors(p, flow, dt, T, np.zeros(3, np.int32), m[None])
    expected = np.array([_turn(0.06 * (0.1 - t) / 0.1)[:3, :3] @ q + _turn(0.06 * (0.1 - t) / 0.1)[:3, 3]
                         for q, t in zip(p, dt)]) - p
    np.testing.assert_allclose(d, expected, atol=1e-6)
    lin = correction_vectors(flow, dt, T)
    np.testing.assert_allclose(lin[0], flow[0], atol=1e-6)  # ΔT = T: both forms agree at s = 1
    np.testing.assert_allclose(d[2], 0.0, atol=1e-7)  # the last point does not move
    # half-way the chord is off the arc by r·(1 − cos(θ/2))·... : measurably different
    assert np.linalg.norm(lin[1] - d[1]) > 1e-3


def test_rotation_aware_leaves_non_object_points_linear():
    T = 0.1
    p = np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    flow = np.array([[1.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
    dt = np.array([0.0, 0.1])
    motion = ObjectMotions(np.array([-1, -1], np.int32), np.zeros((0, 4, 4)))
    _, d = compensate_points(p, flow, dt, T, motion=motion)
    np.testing.assert_allclose(d, correction_vectors(flow, dt, T), atol=0)
    _, d2 = compensate_points(p, flow, dt, T, motion=(np.array([0, -1]), se3(None, [1.0, 0, 0])[None]))
    np.testing.assert_allclose(d2[0], [1.0, 0.0, 0.0], atol=1e-7)
