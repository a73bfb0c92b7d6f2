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
