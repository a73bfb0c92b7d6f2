"""CDE / MPE / aggregation / EPE on hand-computed cases (reference-method.md §2.2-2.4, §7.1)."""

import numpy as np
import pytest

from himo_lib.metrics import (PRESETS, EvalConfig, InstanceScore, aggregate_per_object,
                              aggregate_reference, chamfer_distance, eval_mask, evaluate_scene,
                              instance_scores, three_way_epe)
from himo_lib.pipeline import undistort_scene
from himo_lib.types import Frame, FrameGT, Scene

from tests.conftest import moving_car_scene


def test_chamfer_is_half_sum_of_unsquared_means():
    a = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    b = np.array([[0.0, 0, 0]])
    # a->b: [0, 1] mean 0.5; b->a: [0] mean 0  => 0.25 (a squared or summed variant gives 0.5)
    assert chamfer_distance(a, b) == pytest.approx(0.25)
    c = np.array([[0.0, 3.0, 0.0], [0.0, 4.0, 0.0]])
    d = np.array([[0.0, 0.0, 0.0]])
    assert chamfer_distance(c, d) == pytest.approx(0.5 * (3.5 + 3.0))
    assert np.isnan(chamfer_distance(a, np.zeros((0, 3))))


def s(frame, inst, bucket, n, speed, cde, mpe):
    return InstanceScore(frame, inst, bucket, n, speed, 10.0, cde, mpe)


def test_reference_aggregation_hand_computed():
    scores = [
        s("A", 1, "CAR", 10, 5.0, 0.1, 0.2),
        s("A", 2, "CAR", 30, 5.0, 0.3, 0.4),    # bin 0: weighted CDE (1 + 9)/40 = 0.25
        s("A", 3, "CAR", 20, 15.0, 0.5, 1.0),   # bin 1: 0.5  => frame A = mean(0.25, 0.5) = 0.375, w 60
        s("B", 4, "CAR", 40, 25.0, 0.1, 0.3),   # frame B = 0.1, w 40
        s("A", 5, "OTHERS", 50, 35.0, 0.2, 0.6),
    ]
    ref = aggregate_reference(scores)
    assert ref["CAR"]["cde"] == pytest.approx((0.375 * 60 + 0.1 * 40) / 100)
    # MPE bins in A: (0.2*10 + 0.4*30)/40 = 0.35 and 1.0 -> 0.675
    assert ref["CAR"]["mpe"] == pytest.approx((0.675 * 60 + 0.3 * 40) / 100)
    assert ref["CAR"]["entries"] == 2 and ref["CAR"]["objects"] == 4 and ref["CAR"]["points"] == 100
    assert ref["OTHERS"]["cde"] == pytest.approx(0.2)
    assert ref["Total"]["cde"] == pytest.approx((0.375 * 60 + 0.1 * 40 + 0.2 * 50) / 150)
    # the "±": std over entries of the per-entry std across bins: A has bins (0.25, 0.5) -> 0.125
    assert ref["CAR"]["cde_std"] == pytest.approx(np.std([0.125, 0.0]))
    obj = aggregate_per_object(scores)
    assert obj["CAR"]["cde"] == pytest.approx((1 + 9 + 10 + 4) / 100)
    assert obj["Total"]["cde"] == pytest.approx((1 + 9 + 10 + 4 + 10) / 150)
    assert obj["Total"]["objects"] == 5


def test_empty_bucket_is_none():
    ref = aggregate_reference([s("A", 1, "CAR", 10, 5.0, 0.1, 0.2)])
    assert ref["OTHERS"]["cde"] is None and ref["OTHERS"]["objects"] == 0
    assert ref["Total"]["cde"] == pytest.approx(0.1)


def test_raw_baseline_and_gt_on_a_hand_built_car():
    scene = moving_car_scene(speed_mps=20.0)
    # raw: half the points need D = 20 m/s * 0.05 s = 1 m, the other half 0 -> MPE 0.5
    raw = evaluate_scene(scene, cfg=PRESETS["av2"])
    assert raw.per_object["CAR"]["mpe"] == pytest.approx(0.5, abs=1e-5)
    assert raw.per_object["CAR"]["objects"] == 2  # one instance in each of the 2 frames
    assert raw.reference["CAR"]["mpe"] == pytest.approx(0.5, abs=1e-5)
    assert raw.per_object["CAR"]["cde"] > 0.05
    res = undistort_scene(scene, "gt")
    comp = {f.key: f.comp_dis for f in res.frames}
    resid = {f.key: f.flow_est for f in res.frames}
    good = evaluate_scene(scene, comp, resid, cfg=PRESETS["av2"])
    assert good.reference["Total"]["cde"] == pytest.approx(0.0, abs=1e-6)
    assert good.reference["Total"]["mpe"] == pytest.approx(0.0, abs=1e-6)
    assert good.epe["reference"]["FD"] == pytest.approx(0.0, abs=1e-6)
    assert raw.epe["reference"]["FD"] == pytest.approx(2.0, abs=1e-5)  # 20 m/s * 0.1 s missed


def test_speed_and_point_thresholds():
    slow = moving_car_scene(speed_mps=2.0)
    assert evaluate_scene(slow, cfg=PRESETS["av2"]).per_object["CAR"]["objects"] == 0  # < 3.0 m/s
    assert evaluate_scene(slow, cfg=PRESETS["scania"]).per_object["CAR"]["objects"] == 2  # >= 1.5 m/s
    few = moving_car_scene(n_points=8)
    assert evaluate_scene(few, cfg=PRESETS["av2"]).per_object["CAR"]["objects"] == 0  # < 10 points
    far = moving_car_scene(center=(40.0, 0.0, 1.0))
    assert evaluate_scene(far, cfg=PRESETS["av2"]).per_object["CAR"]["objects"] == 0  # > 35 m


def test_eval_mask_ground_range_and_ego_box():
    p = np.array([[0.0, 0.0, 0.0], [10.0, 0, 0], [34.9, 0, 0], [30.0, 20.0, 0], [5.0, 0, 0], [1.49, 1.49, 1.99]])
    ground = np.array([False, False, False, False, True, False])
    m = eval_mask(p, ground, None, PRESETS["av2"])
    assert m.tolist() == [False, True, True, False, False, False]
    m = eval_mask(np.array([[1.5, 0.0, 0.0]]), None, None, PRESETS["av2"])
    assert m.tolist() == [True]  # strict inequality: the box boundary is kept


def test_flow_is_valid_used_only_by_scania_like_presets():
    scene = moving_car_scene()
    f0 = scene.frames[0]
    valid = f0.gt.flow_is_valid.copy()
    valid[:40] = False
    frames = (f0.with_(gt=FrameGT(f0.gt.flow, valid, f0.gt.instance_id, f0.gt.category)), scene.frames[1])
    sc = Scene(frames=frames, sensor_period_s=0.1)
    assert evaluate_scene(sc, cfg=PRESETS["av2"]).per_object["CAR"]["objects"] == 2
    assert evaluate_scene(sc, cfg=PRESETS["scania"]).per_object["CAR"]["objects"] == 1


def test_three_way_epe_hand_computed():
    pts = np.array([[5.0, 0, 0], [6.0, 0, 0], [7.0, 0, 0], [8.0, 0, 0]], np.float32)
    flow = np.array([[1.0, 0, 0], [0.0, 0, 0], [0.0, 0, 0], [0.0, 0, 0]], np.float32)
    cat = np.array([19, 19, 0, 0], np.uint8)
    f = Frame.build(timestamp_ns=0, points=pts, lidar_dt_s=np.zeros(4), world_T_ego=np.eye(4),
                    ego_next_T_ego=np.eye(4),
                    gt=FrameGT(flow, np.ones(4, bool), np.array([1, 2, 0, 0]), cat))
    g = f.with_(timestamp_ns=100_000_000, key="100000000")
    scene = Scene(frames=(f, g), sensor_period_s=0.1)
    est = np.array([[0.5, 0, 0], [0.1, 0, 0], [0.0, 0, 0], [0.0, 0.3, 0]], np.float32)
    out = three_way_epe(scene, {f.key: est, g.key: est}, EvalConfig())
    assert out["reference"]["FD"] == pytest.approx(0.5)
    assert out["reference"]["FS"] == pytest.approx(0.1)
    assert out["reference"]["BS"] == pytest.approx(0.15)
    assert out["reference"]["three_way"] == pytest.approx(0.25)
    # dynamic IoU: GT dynamic {0}; est dynamic (>= 0.05 m) {0, 1, 3} -> 1 / 3
    assert out["dynamic_iou"] == pytest.approx(1 / 3)


def test_instance_scores_reject_wrong_shape():
    scene = moving_car_scene()
    from himo_lib.errors import InputError

    with pytest.raises(InputError, match="comp_dis"):
        instance_scores(scene, {scene.frames[0].key: np.zeros((3, 3))}, PRESETS["av2"])
