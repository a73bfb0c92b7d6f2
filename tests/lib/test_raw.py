"""Raw-sweep de-skewing (himo_lib.io.raw) and the Ouster reader on ../shared/data."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from himo_lib.errors import ConfigError, InputError
from himo_lib.geometry import inv_se3, se3, transform_points, yaw_matrix
from himo_lib.io.raw import (deskew_sweep, frame_from_raw_sweep, read_kitti_poses, read_ouster,
                             reskew_sweep)


# ----------------------------------------------------------------------------- synthetic motion

def _pose(t_s: float, v=(0.0, 0.0, 0.0), yaw_rate: float = 0.0, p0=(0.0, 0.0, 0.0)) -> np.ndarray:
    """world_T_ego for straight-line translation at velocity v while yawing at a constant rate.

    Both parts are exactly what decoupled SE(3) interpolation reproduces (linear translation,
    constant-axis constant-rate rotation), so two poses define the whole trajectory exactly.
    """
    return se3(yaw_matrix(yaw_rate * t_s), np.asarray(p0) + np.asarray(v) * t_s)


def _wall_sweep(v, yaw_rate, ego_T_sensor=np.eye(4), n_cols=256, rows=16, t0_ns=0,
                wall_x=20.0):
    """Raw sweep of the static wall x = wall_x (world), columns fired at increasing times.

    Returns (raw sensor-frame points, point times ns, pose times ns, poses, world points).
    """
    period_ns = 100_000_000
    col_t = t0_ns + (np.arange(n_cols) * period_ns) // n_cols
    ys = np.linspace(-8.0, 8.0, n_cols)
    zs = np.linspace(-1.0, 3.0, rows)
    world = np.stack(np.broadcast_arrays(wall_x, ys[:, None], zs[None, :]), -1).reshape(-1, 3)
    times = np.repeat(col_t, rows)
    raw = np.empty_like(world)
    for j, t in enumerate(col_t):
        w_T_s = _pose((t - t0_ns) * 1e-9, v, yaw_rate) @ ego_T_sensor
        sl = slice(j * rows, (j + 1) * rows)
        raw[sl] = transform_points(inv_se3(w_T_s), world[sl])
    pose_t = np.array([t0_ns, t0_ns + period_ns], dtype=np.int64)
    poses = np.stack([_pose(0.0, v, yaw_rate), _pose(0.1, v, yaw_rate)])
    return raw.astype(np.float32), times.astype(np.int64), pose_t, poses, world


MOUNT = se3(yaw_matrix(0.3), (1.2, -0.4, 1.8))


@pytest.mark.parametrize("yaw_rate", [0.0, 0.8])
@pytest.mark.parametrize("mount", [np.eye(4), MOUNT], ids=["no-mount", "mount"])
def test_deskew_puts_a_skewed_wall_back_on_the_wall(yaw_rate, mount):
    v = (15.0, 1.0, 0.0)  # 54 km/h: 1.5 m over the sweep
    raw, times, pose_t, poses, world = _wall_sweep(v, yaw_rate, mount)
    ref_T_world = inv_se3(poses[0])
    # In the reference ego frame (t = sweep start) the wall is the plane n·p = d.
    n = ref_T_world[:3, :3] @ np.array([1.0, 0.0, 0.0])
    d = 20.0 + n @ ref_T_world[:3, 3]
    # Raw points read as if taken at t_ref are off the wall by up to ~1.5 m.
    raw_in_ref = transform_points(mount, raw)
    assert np.abs(raw_in_ref @ n - d).max() > 0.5
    out = deskew_sweep(raw, times, pose_t, poses, reference_time_ns=int(times[0]),
                       ego_T_sensor=mount)
    assert out.dtype == np.float32 and out.shape == raw.shape
    assert np.abs(out.astype(np.float64) @ n - d).max() < 1e-5
    np.testing.assert_allclose(out, transform_points(ref_T_world, world), atol=1e-5)


def test_deskew_to_another_reference_time_and_mid_sweep_poses():
    """Poses only at the middle of each sweep (KISS-ICP style) still de-skew exactly by
    extrapolation, and any reference time works (here the sweep end)."""
    v, w = (-8.0, 3.0, 0.5), -0.5
    t0 = 1_700_000_000_000_000_000  # epoch ns: float64 alone would lose ~256 ns
    raw, times, _, _, world = _wall_sweep(v, w, t0_ns=t0)
    pose_t = np.array([t0 + 50_000_000, t0 + 150_000_000], dtype=np.int64)
    poses = np.stack([_pose(0.05, v, w), _pose(0.15, v, w)])
    t_ref = int(times[-1])
    out = deskew_sweep(raw, times, pose_t, poses, reference_time_ns=t_ref)
    expect = transform_points(inv_se3(_pose((t_ref - t0) * 1e-9, v, w)), world)
    np.testing.assert_allclose(out, expect, atol=1e-5)


def test_zero_motion_is_identity():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-50, 50, (1000, 3)).astype(np.float32)
    times = np.sort(rng.integers(0, 100_000_000, 1000))
    pose = _pose(0.0, p0=(100.0, -20.0, 3.0))
    pose[:3, :3] = yaw_matrix(1.0)
    poses = np.stack([pose, pose, pose])
    pt = np.array([0, 50_000_000, 100_000_000])
    out = deskew_sweep(pts, times, pt, poses, reference_time_ns=0)
    np.testing.assert_allclose(out, pts, atol=2e-5)
    # no poses / one pose: static; only the mounting transform applies
    np.testing.assert_array_equal(deskew_sweep(pts, times, None, None, reference_time_ns=0), pts)
    np.testing.assert_allclose(
        deskew_sweep(pts, times, pt[:1], poses[:1], reference_time_ns=0, ego_T_sensor=MOUNT),
        transform_points(MOUNT, pts), atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(vx=st.floats(-30, 30), vy=st.floats(-30, 30), yaw_rate=st.floats(-1.5, 1.5),
       seed=st.integers(0, 2**31 - 1), ref_frac=st.floats(0, 1))
def test_deskew_then_reskew_round_trips(vx, vy, yaw_rate, seed, ref_frac):
    rng = np.random.default_rng(seed)
    n = 200
    pts = rng.uniform(-60, 60, (n, 3)).astype(np.float32)
    times = rng.integers(0, 100_000_000, n)
    pose_t = np.array([0, 40_000_000, 100_000_000])
    poses = np.stack([_pose(t * 1e-9, (vx, vy, 0.2), yaw_rate) for t in pose_t])
    t_ref = int(ref_frac * 100_000_000)
    ego = deskew_sweep(pts, times, pose_t, poses, reference_time_ns=t_ref, ego_T_sensor=MOUNT)
    back = reskew_sweep(ego, times, pose_t, poses, reference_time_ns=t_ref, ego_T_sensor=MOUNT)
    np.testing.assert_allclose(back, pts, atol=1e-4)


def test_frame_from_raw_sweep_uses_the_sweep_start():
    v, w = (10.0, 0.0, 0.0), 0.3
    t0 = 315_966_265_259_836_000
    raw, times, _, _, world = _wall_sweep(v, w, t0_ns=t0)
    perm = np.random.default_rng(1).permutation(times.size)  # order must not matter
    raw, times, world = raw[perm], times[perm], world[perm]
    pose_t = np.array([t0 - 100_000_000, t0 + 100_000_000])
    poses = np.stack([_pose(-0.1, v, w), _pose(0.1, v, w)])
    f = frame_from_raw_sweep(raw, times, pose_t, poses, key="k")
    assert f.timestamp_ns == t0 and f.key == "k"
    np.testing.assert_allclose(f.lidar_dt_s, (times - t0) * 1e-9, atol=1e-7)
    assert f.lidar_dt_s.min() == 0.0
    np.testing.assert_allclose(f.world_T_ego, _pose(0.0, v, w), atol=1e-9)
    np.testing.assert_allclose(f.points, transform_points(inv_se3(_pose(0.0, v, w)), world),
                               atol=1e-5)
    static = frame_from_raw_sweep(raw, times)
    np.testing.assert_array_equal(static.world_T_ego, np.eye(4))
    np.testing.assert_array_equal(static.points, raw)


def test_bad_inputs_raise_input_error():
    pts = np.zeros((3, 3), np.float32)
    with pytest.raises(InputError, match="point_times_ns"):
        deskew_sweep(pts, np.zeros(2, np.int64), None, None, reference_time_ns=0)
    with pytest.raises(InputError, match="world_T_ego_poses"):
        deskew_sweep(pts, np.zeros(3, np.int64), [0, 1], np.zeros((3, 4, 4)), reference_time_ns=0)
    with pytest.raises(InputError, match="strictly increasing"):
        deskew_sweep(pts, np.zeros(3, np.int64), [1, 0], np.stack([np.eye(4)] * 2),
                     reference_time_ns=0)


def test_missing_ouster_sdk_is_a_config_error(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ouster.sdk", None)  # makes `import ouster.sdk` fail
    with pytest.raises(ConfigError, match=r"pip install 'himo\[raw\]'"):
        read_ouster(tmp_path / "x.pcap")


# ----------------------------------------------------------------------------- real Ouster data

def _shared_data() -> Path:
    env = os.environ.get("HIMO_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[3] / "shared" / "data"


OUSTER = _shared_data() / "ouster_os1_128_3scans"
STEM = "OS-1-128_v2.3.0_1024x10"
PCAP, META = OUSTER / f"{STEM}_lb_n3.pcap", OUSTER / f"{STEM}.json"
OSF, POSES = OUSTER / f"{STEM}_lb_n3.osf", OUSTER / f"{STEM}_lb_n3_poses_kitti.txt"
OSF_OS0 = OUSTER / "osf_fw_3.2_10scans.osf"


def _need_ouster():
    if not PCAP.is_file():
        pytest.skip(f"shared Ouster test data not found at {OUSTER} (set HIMO_SHARED_DATA)")
    pytest.importorskip("ouster.sdk", reason="ouster-sdk not installed (pip install 'himo[raw]')")


realdata = pytest.mark.realdata


@realdata
@pytest.mark.parametrize("kind", ["pcap", "osf"])
def test_read_ouster_three_scans(kind):
    _need_ouster()
    kw = dict(source_path=PCAP, meta_path=META) if kind == "pcap" else dict(source_path=OSF)
    t = time.perf_counter()
    scene = read_ouster(**kw, poses_path=POSES)
    per_scan = (time.perf_counter() - t) / 3
    assert per_scan < 2.0
    assert len(scene) == 3 and scene.sensor_period_s == pytest.approx(0.1)
    assert scene.attrs["frame_ids"] == [1795, 1796, 1797]
    for f in scene.frames:
        assert 105_000 < f.num_points < 110_000          # ~107.5k valid returns of 131072
        assert 0.0995 < float(f.lidar_dt_s.max()) < 0.1005
        assert f.lidar_dt_s.min() == 0.0
        assert np.all(f.lidar_id == 1) and f.intensity is not None
        assert np.all(np.diff(f.lidar_dt_s) >= 0)         # column-major = firing order
    # ~0.1 s apart, strictly increasing (Scene checks the order)
    gaps = np.diff([f.timestamp_ns for f in scene.frames])
    assert np.all((gaps > 99_000_000) & (gaps < 101_000_000))
    # The pose at scan k's middle is the file's pose k.
    kitti = read_kitti_poses(POSES)
    np.testing.assert_allclose(scene.frames[0].world_T_ego[:3, 3], [-0.1225, 0.0034, -0.0042],
                               atol=2e-3)  # extrapolated back half a scan from pose 0 = I
    assert kitti[1][0, 3] == pytest.approx(0.2454, abs=1e-3)


@realdata
def test_pcap_and_osf_agree():
    _need_ouster()
    a = read_ouster(PCAP, meta_path=META, poses_path=POSES)
    b = read_ouster(OSF, poses_path=POSES)
    for fa, fb in zip(a.frames, b.frames):
        assert fa.timestamp_ns == fb.timestamp_ns
        np.testing.assert_array_equal(fa.points, fb.points)
        np.testing.assert_array_equal(fa.lidar_dt_s, fb.lidar_dt_s)


@realdata
def test_ouster_deskew_effect_and_column_time_pairing():
    """The sensor moves ~2.5 m/s: de-skewing to the sweep start moves end-of-scan points ~0.25 m.

    Also checks that points are paired with their *staggered* column's time: ouster-sdk's own
    ``core.dewarp`` applies pose j to column j of the staggered xyz image.
    """
    _need_ouster()
    from ouster.sdk import core
    import ouster.sdk as osdk

    raw = read_ouster(OSF)                       # no poses: static assumption, raw sensor points
    desk = read_ouster(OSF, poses_path=POSES)
    assert "static" in raw.attrs["poses"]
    for fr, fd in zip(raw.frames, desk.frames):
        assert fr.num_points == fd.num_points
        np.testing.assert_array_equal(fr.lidar_dt_s, fd.lidar_dt_s)
        disp = np.linalg.norm(fd.points.astype(np.float64) - fr.points, axis=1)
        rng = np.linalg.norm(fr.points, axis=1)
        late = fr.lidar_dt_s > 0.095
        near = rng < 20.0
        # translation ~0.245-0.25 m per scan; near points see only that
        assert 0.23 < float(np.median(disp[late & near])) < 0.27
        assert 0.24 < float(disp[near].max()) < 0.27
        assert float(disp[fr.lidar_dt_s < 0.001].max()) < 0.01
        # far points also see the small rotation (~2-3 mrad per scan): larger, bounded
        assert float(disp.max()) < 0.6

    # Oracle: ouster-sdk's dewarp with the same per-column transforms.
    src = osdk.open_source(str(OSF))
    info = src.sensor_info[0]
    lf = next(iter(src))[0]
    src.close()
    col_t = lf.timestamp.astype(np.int64)
    rng_img = lf.field(core.ChanField.RANGE)
    xyz = core.XYZLut(info)(rng_img)
    kitti = read_kitti_poses(POSES)
    scene_pose_t = []
    for fs in osdk.open_source(str(OSF)):
        ts = fs[0].timestamp.astype(np.int64)
        scene_pose_t.append(ts[0] + (ts[-1] - ts[0]) // 2)
    from himo_lib.geometry import interpolate_poses
    rel = interpolate_poses(np.array(scene_pose_t, float) - col_t[0], kitti,
                            np.concatenate([[0.0], (col_t - col_t[0]).astype(float)]))
    col_T = np.einsum("ij,kjl->kil", inv_se3(rel[0]), rel[1:])
    dewarped = np.asarray(core.dewarp(xyz, col_T))
    valid = rng_img > 0
    expect = dewarped.transpose(1, 0, 2)[valid.T]
    np.testing.assert_allclose(desk.frames[0].points, expect, atol=1e-4)


@realdata
def test_read_ouster_os0_ten_scans_with_extrinsics():
    _need_ouster()
    if not OSF_OS0.is_file():
        pytest.skip(f"{OSF_OS0} not found")
    scene = read_ouster(OSF_OS0)
    assert len(scene) == 10 and scene.sensor_period_s == pytest.approx(0.1)
    for f in scene.frames:
        assert 5_500 < f.num_points < 6_500
        # only columns ~368..~1650 of 2048 return anything: the reference is still the first
        # column's time, so lidar_dt starts ~18 ms in and ends before 0.1 s
        assert 0.015 < float(f.lidar_dt_s.min()) < 0.02
        assert 0.07 < float(f.lidar_dt_s.max()) < 0.1005
    gaps = np.diff([f.timestamp_ns for f in scene.frames]) * 1e-9
    assert np.all(np.abs(gaps - 0.1) < 0.002)
    # sensor_to_body is not identity here: use_extrinsics=False differs by that transform
    sensor = read_ouster(OSF_OS0, use_extrinsics=False)
    import ouster.sdk as osdk
    src = osdk.open_source(str(OSF_OS0))
    body_T_sensor = np.asarray(src.sensor_info[0].sensor_to_body)
    src.close()
    assert np.abs(body_T_sensor - np.eye(4)).max() > 0.1
    np.testing.assert_allclose(scene.frames[0].points,
                               transform_points(body_T_sensor, sensor.frames[0].points),
                               atol=1e-4)


@realdata
def test_read_ouster_errors(tmp_path):
    _need_ouster()
    with pytest.raises(InputError, match="does not exist"):
        read_ouster(tmp_path / "missing.osf")
    bad = tmp_path / "poses.txt"
    bad.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(InputError, match="1 poses for 3 scans"):
        read_ouster(OSF, poses_path=bad)
    with pytest.raises(ConfigError, match="pose_time"):
        read_ouster(OSF, pose_time="middle")
