"""The one frame loop: estimate_flows + compensate_frame compose to undistort_scene, in order, and
a callback can stop the loop between frames."""

from __future__ import annotations

import numpy as np
import pytest

from himo_lib.estimators import build_estimator, window
from himo_lib.pipeline import compensate_frame, compensate_scene, estimate_flows, undistort_scene
from tests.lib.test_estimators import rigid_object_scene


class _Recording:
    """An estimator that records the frames it is asked for (and answers with the GT-free 'none')."""

    name = "recording"

    def __init__(self):
        self.seen = []
        self.inner = build_estimator("none")

    def estimate(self, win):
        self.seen.append(win.cur.key)
        return self.inner.estimate(win)


def test_frames_are_estimated_in_order_and_the_callback_sees_each():
    scene = rigid_object_scene((12.0, 0.0), n_frames=4)
    est, got = _Recording(), []
    flows = estimate_flows(scene, est, on_frame=lambda ff: got.append(ff.index))
    assert got == [0, 1, 2, 3] and [ff.index for ff in flows] == got
    assert est.seen == [f.key for f in scene.frames]
    assert all(ff.seconds >= 0 for ff in flows)


def test_a_callback_that_raises_stops_before_the_next_frame():
    scene = rigid_object_scene((12.0, 0.0), n_frames=4)
    est = _Recording()

    def stop_after_two(ff):
        if ff.index == 1:
            raise KeyboardInterrupt("cancelled")

    with pytest.raises(KeyboardInterrupt):
        estimate_flows(scene, est, on_frame=stop_after_two)
    assert est.seen == [scene.frames[0].key, scene.frames[1].key]


@pytest.mark.parametrize("rotation_aware", [False, True])
def test_the_composition_equals_undistort_scene(rotation_aware):
    scene = rigid_object_scene((20.0, 1.0), n_frames=3)
    ref = undistort_scene(scene, "rigid", rotation_aware=rotation_aware)
    flows = estimate_flows(scene, build_estimator("rigid"))
    got = compensate_scene(scene, flows, rotation_aware=rotation_aware)
    assert [r.key for r in got] == [r.key for r in ref.frames]
    for a, b in zip(got, ref.frames):
        np.testing.assert_array_equal(a.points_undistorted, b.points_undistorted)
        np.testing.assert_array_equal(a.comp_dis, b.comp_dis)
        np.testing.assert_array_equal(a.flow_est, b.flow_est)
    # and a frame compensated alone from its own window's estimate is the same frame
    one = build_estimator("rigid").estimate(window(scene, 0))
    alone = compensate_frame(scene.frames[0], one, scene.sensor_period_s, rotation_aware=rotation_aware)
    np.testing.assert_array_equal(alone.comp_dis, ref.frames[0].comp_dis)
    assert np.abs(ref.frames[0].comp_dis).max() > 0.1  # the object was moved: not a trivial test


# --------------------------------------------------------------------------- neighbour stride
class _Strided(_Recording):
    """Records each window's (prev, cur, next) keys; asks for neighbours ``stride`` frames away."""

    def __init__(self, stride):
        super().__init__()
        self.stride, self.windows = stride, []

    def neighbour_stride(self, period):
        return self.stride

    def estimate(self, win):
        self.windows.append(tuple(None if f is None else f.key for f in (win.prev, win.cur, win.next)))
        return super().estimate(win)


def test_a_strided_estimator_gets_neighbours_that_far_apart_nearer_at_the_ends():
    scene = rigid_object_scene((12.0, 0.0), n_frames=6)
    k = [f.key for f in scene.frames]
    est = _Strided(2)
    estimate_flows(scene, est)
    assert est.windows == [(None, k[0], k[2]), (k[0], k[1], k[3]), (k[0], k[2], k[4]), (k[1], k[3], k[5]),
                           (k[2], k[4], k[5]), (k[3], k[5], None)]
    one = _Strided(1)
    estimate_flows(scene, one)
    assert one.windows == [(k[i - 1] if i else None, k[i], k[i + 1] if i < 5 else None) for i in range(6)]


@pytest.mark.parametrize("with_ego_motion", [True, False])
def test_a_strided_window_composes_the_ego_motion_to_its_neighbour(with_ego_motion):
    from himo_lib.geometry import relative_pose
    from himo_lib.types import Scene

    scene = rigid_object_scene((12.0, 0.0), n_frames=5)
    if not with_ego_motion:
        scene = Scene(frames=tuple(f.with_(ego_next_T_ego=None) for f in scene.frames),
                      sensor_period_s=scene.sensor_period_s)
    w = window(scene, 1, stride=3)
    assert w.next is scene.frames[4] and w.prev is scene.frames[0]
    want = relative_pose(scene.frames[1].world_T_ego, scene.frames[4].world_T_ego)
    np.testing.assert_allclose(w.next_T_cur, want, atol=1e-9)
    np.testing.assert_allclose(w.cur_T_prev, relative_pose(scene.frames[0].world_T_ego,
                                                           scene.frames[1].world_T_ego), atol=1e-9)
    w1 = window(scene, 1)  # stride 1 is the paper's window, unchanged
    assert w1.prev is scene.frames[0] and w1.next is scene.frames[2]


def test_rigid_compares_frames_about_0_1_s_apart_and_adjacent_ones_at_10_hz_and_below():
    est = build_estimator("rigid")
    assert [est.neighbour_stride(1 / hz) for hz in (5, 10, 12.5, 15, 20, 30)] == [1, 1, 1, 2, 2, 3]
    assert build_estimator("rigid", min_baseline_s=0).neighbour_stride(0.05) == 1
    from himo_lib.errors import ConfigError
    with pytest.raises(ConfigError, match="min_baseline_s"):
        build_estimator("rigid", min_baseline_s=2.0)


def test_rigid_at_20_hz_on_strided_windows_equals_its_estimates_of_those_windows():
    """The loop hands rigid the t±2 windows; each frame's flow is what rigid gives that window."""
    from himo_lib.estimators.base import window as win_of

    scene = rigid_object_scene((6.0, 0.0), n_frames=5, period=0.05)
    got = estimate_flows(scene, build_estimator("rigid"))
    ref = build_estimator("rigid")
    for ff in got:
        want = ref.estimate(win_of(scene, ff.index, stride=2))
        np.testing.assert_array_equal(ff.estimate.residual_flow, want.residual_flow)
