"""Tests of the Argoverse 2 reader (himo_lib.io.av2).

Synthetic tests build a tiny AV2-style log in a temp folder and always run. The ``realdata`` tests
read the AV2 test log in ../shared/data (located beside the repository, or via the environment
variable HIMO_SHARED_DATA) and are skipped when it is absent.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from himo_lib.errors import ConfigError, InputError
from himo_lib.geometry import pose_flow, se3, yaw_matrix
from himo_lib.io import av2
from himo_lib.types import Scene

LOG_ID = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
CAR_UUID_PREFIX = "d5bc0f50"


def _shared_data() -> Path | None:
    candidates = [Path(__file__).resolve().parents[3] / "shared" / "data"]
    if os.environ.get("HIMO_SHARED_DATA"):
        candidates.append(Path(os.environ["HIMO_SHARED_DATA"]))
    for c in candidates:
        if (c / "av2_sensor_test_logs").is_dir():
            return c
    return None


DATA = _shared_data()
LOG_DIR = None if DATA is None else DATA / "av2_sensor_test_logs" / "sensor" / "val" / LOG_ID


def _need_data() -> Path:
    if LOG_DIR is None or not LOG_DIR.is_dir():
        pytest.skip("AV2 test log not found: expected ../shared/data/av2_sensor_test_logs beside "
                    "the repository, or set HIMO_SHARED_DATA to the shared/data folder")
    return LOG_DIR


# ----------------------------------------------------------------------------------------------
# synthetic log


def _quat_cols(rot: np.ndarray) -> dict:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rot).as_quat().T
    return {"qw": w, "qx": x, "qy": y, "qz": z}


def _write_feather(path: Path, cols: dict) -> None:
    import pyarrow as pa
    import pyarrow.feather as feather

    path.parent.mkdir(parents=True, exist_ok=True)
    feather.write_feather(pa.table(cols), str(path))


T0 = 1_000_000_000_000
DT = 100_000_000  # 10 Hz


def make_log(root: Path, *, drop: str | None = None) -> Path:
    """A 2-sweep log: ego drives +x at 1 m/s; a car box at (10, 0) drives +x at 10 m/s; a static
    box at (0, 8); a box at (0, -8) whose track ends after the first frame. Ground is z = 0."""
    log = root / "synthetic-log"
    rng = np.random.default_rng(0)
    # points: ground grid, points in each box
    ground = np.stack(np.meshgrid(np.arange(-20, 20, 2.0), np.arange(-20, 20, 2.0)), -1)
    ground = np.concatenate([ground.reshape(-1, 2), np.zeros((ground.size // 2, 1))], 1)

    def cloud(c):
        return c + rng.uniform(-0.5, 0.5, (50, 3)) * [3.0, 1.0, 1.0]
    pts = np.concatenate([ground, cloud([10, 0, 1.0]), cloud([0, 8, 1.0]), cloud([0, -8, 1.0])])
    n = pts.shape[0]
    for k in range(2):
        ts = T0 + k * DT
        _write_feather(log / "sensors" / "lidar" / f"{ts}.feather", {
            "x": pts[:, 0].astype(np.float16), "y": pts[:, 1].astype(np.float16),
            "z": pts[:, 2].astype(np.float16),
            "intensity": np.full(n, 7, np.uint8),
            "laser_number": (np.arange(n) % 64).astype(np.uint8),
            "offset_ns": (np.arange(n) * (90_000_000 // n)).astype(np.int32)})
    # 200 Hz poses over 0.5 s, first sweep timestamp present exactly
    pt = T0 - 50_000_000 + np.arange(0, 600_000_000, 5_000_000)
    eye = np.repeat(np.eye(3)[None], pt.size, 0)
    if drop != "poses":
        _write_feather(log / "city_SE3_egovehicle.feather", {
            "timestamp_ns": pt.astype(np.int64), **_quat_cols(eye),
            "tx_m": 100.0 + (pt - T0) * 1e-9, "ty_m": np.full(pt.size, 50.0),
            "tz_m": np.full(pt.size, 5.0)})
    # ground raster: city z = 5 over x in [50, 150), y in [0, 100), 1 m cells
    if drop != "map":
        (log / "map").mkdir(parents=True, exist_ok=True)
        np.save(log / "map" / "synthetic-log_ground_height_surface____XYZ.npy",
                np.full((100, 100), 5.0, np.float16))
        (log / "map" / "synthetic-log___img_Sim2_city.json").write_text(
            json.dumps({"R": [1.0, 0.0, 0.0, 1.0], "t": [-50.0, 0.0], "s": 1.0}))
    # annotations at 3 times (the last sweep's flow uses the 3rd)
    rows = []
    for k in range(3):
        ts = T0 + k * DT
        # box centres in the ego frame: car moves 1.0 m/frame in the city, ego 0.1 m
        rows.append((ts, "car", "REGULAR_VEHICLE", 4.0, 1.6, 1.5, 10 + k * 0.9, 0.0, 1.0))
        rows.append((ts, "pole", "BOLLARD", 4.0, 1.6, 1.5, 0.0 - k * 0.1, 8.0, 1.0))
        if k == 0:
            rows.append((ts, "gone", "PEDESTRIAN", 4.0, 1.6, 1.5, 0.0, -8.0, 1.0))
    if drop != "annotations":
        q = _quat_cols(np.repeat(np.eye(3)[None], len(rows), 0))
        _write_feather(log / "annotations.feather", {
            "timestamp_ns": np.array([r[0] for r in rows], np.int64),
            "track_uuid": [r[1] for r in rows], "category": [r[2] for r in rows],
            "length_m": [r[3] for r in rows], "width_m": [r[4] for r in rows],
            "height_m": [r[5] for r in rows], **q,
            "tx_m": [r[6] for r in rows], "ty_m": [r[7] for r in rows],
            "tz_m": [r[8] for r in rows], "num_interior_pts": np.zeros(len(rows), np.int64)})
    return log


def test_synthetic_log_reads(tmp_path):
    log = make_log(tmp_path)
    scene = av2.read_av2_log(log)
    assert isinstance(scene, Scene) and len(scene) == 2
    assert scene.sensor_period_s == pytest.approx(0.1)
    assert scene.attrs["source"] == "av2" and scene.attrs["eval_preset"] == "av2"
    assert scene.attrs["track_uuids"] == ["car", "gone", "pole"]
    assert "ego_T_up_lidar_t" not in scene.attrs  # no calibration folder
    f0, f1 = scene.frames
    assert f0.points.dtype == np.float32 and f0.intensity.dtype == np.float32
    assert set(np.unique(f0.lidar_id)) == {1, 2}
    assert np.all((np.arange(f0.num_points) % 64 < 32) == (f0.lidar_id == 1))
    assert 0 <= f0.lidar_dt_s.min() and f0.lidar_dt_s.max() < 0.1
    # ego moves +0.1 m in x per frame, so the next ego frame sees the world shifted by -0.1
    np.testing.assert_allclose(f0.ego_next_T_ego[:3, 3], [-0.1, 0, 0], atol=1e-9)
    # the last sweep's next pose comes from the next annotation time (interpolated)
    np.testing.assert_allclose(f1.ego_next_T_ego[:3, 3], [-0.1, 0, 0], atol=1e-9)
    assert f0.world_T_ego[0, 3] == pytest.approx(100.0)
    # ground = the z = 0 grid (city z = 5 = raster height)
    n_ground = 400
    assert f0.ground_mask[:n_ground].all() and not f0.ground_mask[n_ground:].any()


def test_synthetic_gt(tmp_path):
    scene = av2.read_av2_log(make_log(tmp_path))
    f0 = scene.frames[0]
    gt = f0.gt
    car, gone, pole = 1, 2, 3
    pf = pose_flow(f0.points, f0.ego_next_T_ego)
    # background and the static box: pure pose flow, valid
    bg = gt.instance_id == 0
    np.testing.assert_allclose(gt.flow[bg], pf[bg], atol=1e-6)
    assert gt.flow_is_valid[bg].all()
    in_pole = gt.instance_id == pole
    assert in_pole.sum() == 50 and gt.category[in_pole][0] == 5  # BOLLARD
    np.testing.assert_allclose(gt.flow[in_pole], pf[in_pole], atol=1e-5)
    # the car: full flow = +0.9 m in ego(t1) (1.0 m city motion minus 0.1 m ego motion)
    in_car = gt.instance_id == car
    assert in_car.sum() == 50 and (gt.category[in_car] == 19).all()
    np.testing.assert_allclose(gt.flow[in_car], [[0.9, 0, 0]] * 50, atol=1e-5)
    # track missing in the next frame: labelled but invalid, with the pose flow as placeholder
    in_gone = gt.instance_id == gone
    assert in_gone.sum() == 50 and not gt.flow_is_valid[in_gone].any()
    np.testing.assert_allclose(gt.flow[in_gone], pf[in_gone], atol=1e-6)
    # frame 1 also has GT (next annotation frame exists)
    assert scene.frames[1].gt is not None and scene.frames[1].gt.flow is not None


def _boxes(tracks, centres, sizes):
    k = len(tracks)
    poses = np.repeat(np.eye(4)[None], k, 0)
    poses[:, :3, 3] = centres
    return av2.BoxSet(np.asarray(tracks, np.int32), np.full(k, 19, np.uint8),
                      np.asarray(sizes, np.float64), poses)


def test_expansion_modes_and_reference_bug():
    rng = np.random.default_rng(1)
    # a dense object 4 m long moving 1 m per period, with a smear 1.5 m ahead of its box
    body = rng.uniform([-2, -0.8, -0.7], [2, 0.8, 0.7], (400, 3))
    smear = np.stack([np.linspace(2.05, 2.45, 40), np.zeros(40), np.zeros(40)], 1)
    pts = np.concatenate([body, smear])
    b0 = _boxes([1], [[0, 0, 0]], [[4, 1.6, 1.4]])
    b1 = _boxes([1], [[1, 0, 0]], [[4, 1.6, 1.4]])
    eye = np.eye(4)
    counts, deltas = {}, {}
    for mode in av2.BOX_EXPANSIONS:
        gt, st = av2.derive_gt(pts, b0, b1, eye, eye, box_expansion=mode)
        counts[mode] = int((gt.instance_id == 1).sum())
        deltas[mode] = st["deltas"].get(1)
    assert deltas["velocity"] == pytest.approx(1.0)  # per-point residual
    assert deltas["reference"] == pytest.approx(np.sqrt(400) / 3, rel=1e-6)  # norm over points
    assert deltas["fixed"] is None
    # fixed +0.1 m per face reaches x = 2.1; velocity 0.2 + 0.5 → 2.35; reference 2.2 → 3.1
    assert counts["fixed"] == 400 + int((smear[:, 0] <= 2.1).sum())
    assert counts["velocity"] == 400 + int((smear[:, 0] <= 2.35).sum())
    assert counts["reference"] == 440
    with pytest.raises(ConfigError):
        av2.derive_gt(pts, b0, b1, eye, eye, box_expansion="huge")


def test_static_box_with_jitter_passes_reference_moving_test():
    rng = np.random.default_rng(2)
    pts = rng.uniform([-2, -0.8, -0.7], [2, 0.8, 0.7], (900, 3))
    b0 = _boxes([1], [[0, 0, 0]], [[4, 1.6, 1.4]])
    b1 = _boxes([1], [[0.01, 0, 0]], [[4, 1.6, 1.4]])  # 1 cm annotation jitter
    eye = np.eye(4)
    _, st_v = av2.derive_gt(pts, b0, b1, eye, eye, box_expansion="velocity")
    _, st_r = av2.derive_gt(pts, b0, b1, eye, eye, box_expansion="reference")
    assert st_v["moving_tracks"] == [] and st_r["moving_tracks"] == [1]
    assert st_r["deltas"][1] == pytest.approx(0.01 * 30 / 3)


def test_overlapping_boxes_nearest_centre():
    pts = np.array([[0.9, 0, 0], [1.1, 0, 0], [0.0, 0, 0], [2.0, 0, 0]])
    b0 = _boxes([1, 2], [[0, 0, 0], [2, 0, 0]], [[2.4, 1, 1], [2.4, 1, 1]])
    gt, _ = av2.derive_gt(pts, b0, b0, np.eye(4), np.eye(4), box_expansion="fixed")
    assert gt.instance_id.tolist() == [1, 2, 1, 2]


def test_no_next_frame_gives_no_flow():
    pts = np.zeros((3, 3))
    b0 = _boxes([1], [[0, 0, 0]], [[1, 1, 1]])
    gt, _ = av2.derive_gt(pts, b0, None, np.eye(4), None)
    assert gt.flow is None and not gt.flow_is_valid.any() and (gt.instance_id == 1).all()


@pytest.mark.parametrize("drop, needle", [
    ("poses", "city_SE3_egovehicle.feather"),
    ("map", "map"),
])
def test_missing_files_raise_input_error(tmp_path, drop, needle):
    log = make_log(tmp_path, drop=drop)
    with pytest.raises(InputError) as err:
        av2.read_av2_log(log)
    assert needle in str(err.value) and "must contain" in str(err.value)


def test_missing_lidar_and_folder(tmp_path):
    with pytest.raises(InputError, match="is not a folder"):
        av2.read_av2_log(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="sensors/lidar"):
        av2.read_av2_log(tmp_path / "empty")


def test_no_annotations_no_gt(tmp_path):
    scene = av2.read_av2_log(make_log(tmp_path, drop="annotations"))
    assert all(f.gt is None for f in scene.frames)
    assert scene.sensor_period_s == pytest.approx(0.1)  # from the sweep spacing


def test_pose_interpolation():
    times = np.array([0, 10], np.int64)
    poses = np.stack([se3(yaw_matrix(0.0), [0, 0, 0]), se3(yaw_matrix(0.2), [1, 0, 0])])
    mid = av2.pose_at(times, poses, 5)
    np.testing.assert_allclose(mid[:3, 3], [0.5, 0, 0])
    np.testing.assert_allclose(mid[:3, :3], yaw_matrix(0.1), atol=1e-12)
    assert np.array_equal(av2.pose_at(times, poses, 10), poses[1])


# ----------------------------------------------------------------------------------------------
# the real AV2 log


@pytest.fixture(scope="module")
def real():
    log = _need_data()
    import pyarrow.feather as feather

    scenes = {m: av2.read_av2_log(log, box_expansion=m) for m in av2.BOX_EXPANSIONS}
    t = feather.read_table(str(log / "flow_labels.feather"))
    labels = {
        "flow": np.stack([t.column(c).to_numpy() for c in ("flow_tx_m", "flow_ty_m",
                                                           "flow_tz_m")], 1),
        "classes": t.column("classes").to_numpy(),
        "dynamic": t.column("dynamic").to_numpy(),
        "ground": t.column("is_ground_0").to_numpy(),
    }
    return scenes, labels



@pytest.mark.realdata
def test_real_log_frames(real):
    scene = real[0]["velocity"]
    assert len(scene) == 2
    assert [f.num_points for f in scene.frames] == [99_229, 99_466]
    for f in scene.frames:
        assert f.lidar_dt_s.min() >= 0 and f.lidar_dt_s.max() <= 0.11
        assert f.gt is not None and f.gt.flow is not None
        assert set(np.unique(f.lidar_id)) == {1, 2}
    assert scene.sensor_period_s == pytest.approx(0.1002, abs=2e-4)
    assert scene.attrs["log_id"] == LOG_ID
    np.testing.assert_allclose(scene.attrs["ego_T_up_lidar_t"], [1.35018, 0.0, 1.64042],
                               atol=1e-4)
    # ego_next_T_ego of sweep 0 agrees with the log's ego_motion.npz (float32, ~8e-4)
    em = np.load(LOG_DIR / "ego_motion.npz")["ego_motion"][0]
    np.testing.assert_allclose(scene.frames[0].ego_next_T_ego, em, atol=2e-3)


@pytest.mark.realdata
def test_real_ground_mask(real):
    scenes, labels = real
    g = scenes["velocity"].frames[0].ground_mask
    ref = labels["ground"]
    tp = int((g & ref).sum())
    precision, recall = tp / g.sum(), tp / ref.sum()
    # measured: precision 1.0, recall 0.99994 (1 point of 17,374 at a raster-cell boundary)
    assert precision >= 0.9 and recall >= 0.9
    assert precision > 0.999 and recall > 0.999


@pytest.mark.realdata
def test_real_flow_matches_labels(real):
    scenes, labels = real
    dyn = labels["dynamic"]
    assert dyn.sum() == 2_037
    for mode in ("fixed", "velocity"):
        gt = scenes[mode].frames[0].gt
        d = np.linalg.norm(gt.flow - labels["flow"], axis=1)
        # measured (both modes): dynamic median 0.0 m, static median 0.0008 m
        assert np.median(d[dyn]) < 0.05
        assert np.median(d[~dyn]) < 0.01
        agree = float((gt.category[dyn] == labels["classes"][dyn]).mean())
        assert agree > 0.95  # measured 1.0
    # AV2's own labels use the fixed expansion: almost every point agrees
    gt = scenes["fixed"].frames[0].gt
    assert float((gt.category == labels["classes"]).mean()) > 0.999  # measured 0.9995
    d = np.linalg.norm(gt.flow - labels["flow"], axis=1)
    assert float((d > 0.01).mean()) < 1e-3


def _car(scene):
    uuids = scene.attrs["track_uuids"]
    return 1 + next(i for i, u in enumerate(uuids) if u.startswith(CAR_UUID_PREFIX))


def _best_shift(a: np.ndarray, b: np.ndarray, u: np.ndarray) -> float:
    """The shift s along ``u`` that best aligns cloud ``b`` onto ``a`` (mean NN distance)."""
    from himo_lib.metrics import alignment_shift

    return alignment_shift(a, b, u)


@pytest.mark.realdata
def test_real_fast_car_two_copies(real):
    scene = real[0]["velocity"]
    f = scene.frames[0]
    tid = _car(scene)
    m = f.gt.instance_id == tid
    assert 900 <= m.sum() <= 1100  # 959 in the annotated box, 1,046 after expansion
    assert (f.gt.category[m] == 19).all()
    p = f.points[m].astype(np.float64)
    dt = f.lidar_dt_s[m].astype(np.float64)
    lid = f.lidar_id[m]
    assert 5.0 < np.linalg.norm(p.mean(0)) < 6.5
    down, up = lid == 2, lid == 1
    assert 0.029 <= dt[down].min() and dt[down].max() <= 0.037
    assert 0.079 <= dt[up].min() and dt[up].max() <= 0.089
    residual = (f.gt.flow - pose_flow(f.points, f.ego_next_T_ego))[m].astype(np.float64)
    T = scene.sensor_period_s
    v = residual.mean(0) / T
    assert 7.8 < np.linalg.norm(v) < 8.6
    u = v / np.linalg.norm(v)
    comp = p + residual / T * (f.lidar_dt_s.max() - dt)[:, None]
    # Separation of the two LiDAR copies along the motion. Plain per-LiDAR centroids do not
    # measure it: the down lidar sees only the front ~2.6 m of the car, the up lidar ~4 m, so
    # centroid differences are coverage-biased (measured -0.30 m before, -0.72 m after). We use
    # the shift that best registers the down-lidar copy onto the up-lidar copy (measured 0.46 m
    # before, 0.05 m after) and the front edge, 95th percentile along u (0.42 m → 0.01 m).
    before = _best_shift(p[up], p[down], u)
    after = _best_shift(comp[up], comp[down], u)
    assert 0.3 <= before <= 0.6
    assert abs(after) <= 0.1

    def front(q, sel):
        return float(np.percentile(q[sel] @ u, 95))
    assert 0.3 <= front(p, up) - front(p, down) <= 0.6
    assert abs(front(comp, up) - front(comp, down)) <= 0.1


@pytest.mark.realdata
def test_real_reference_expansion_labels_more(real):
    scenes = real[0]
    gv = scenes["velocity"].frames[0].gt
    gr = scenes["reference"].frames[0].gt
    gf = scenes["fixed"].frames[0].gt
    n_v, n_r, n_f = (int((g.instance_id > 0).sum()) for g in (gv, gr, gf))
    # measured on sweep 0: fixed 9,399, velocity 9,718, reference 10,063 labelled points
    assert n_f <= n_v <= n_r
    tid = _car(scenes["velocity"])
    # the 8.2 m/s car: velocity 1,046 points, reference 1,128 (its delta saturates at +2.2 m)
    assert (gr.instance_id == tid).sum() >= (gv.instance_id == tid).sum()
    # every dense (≥ 100 points) moving object gets at least as many points from the reference
    pf = pose_flow(scenes["velocity"].frames[0].points,
                   scenes["velocity"].frames[0].ego_next_T_ego)
    res = np.linalg.norm(gv.flow - pf, axis=1)
    for k in np.unique(gv.instance_id[gv.instance_id > 0]):
        sel = gv.instance_id == k
        if sel.sum() >= 100 and np.mean(res[sel]) > 0.3:
            assert (gr.instance_id == k).sum() >= sel.sum()


@pytest.mark.realdata
def test_real_single_sweep_log():
    _need_data()
    log = DATA / "av2_sensor_test_logs" / "sensor_dataset_logs" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
    scene = av2.read_av2_log(log)
    assert len(scene) == 1 and scene.frames[0].num_points == 100_660
    assert scene.frames[0].gt is not None and scene.frames[0].gt.flow is not None
    assert "ego_T_up_lidar_t" not in scene.attrs
    assert 0.09 < scene.sensor_period_s < 0.11
