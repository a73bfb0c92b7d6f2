"""HiMo compensation formulas (paper Eqs. 1-2, reference-method.md §2.1) on hand-computed values."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from himo_lib.compensation import (compensate_points, correction_vectors, next_T_cur,
                                   residual_from_full_flow, time_to_last_point)
from himo_lib.geometry import pose_flow, se3, yaw_matrix
from himo_lib.pipeline import undistort_scene

from .conftest import moving_car_scene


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
