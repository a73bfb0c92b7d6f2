"""Bad input gets one clear line naming the field and the problem — never a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from himo_lib.errors import ConfigError, InputError
from himo_lib.io.h5 import read_scene, write_scene
from himo_lib.types import Frame, Scene

from tests.conftest import moving_car_scene

HIMO = [sys.executable, "-m", "himo_lib.cli"]


def _good_file(path: Path, n_frames: int = 2) -> Path:
    write_scene(moving_car_scene(n_frames=n_frames), path)
    return path


def _mutate(path: Path, key_idx: int, name: str, value=None, delete: bool = False) -> None:
    with h5py.File(path, "r+") as f:
        key = sorted(f.keys(), key=int)[key_idx]
        if name in f[key]:
            del f[key][name]
        if not delete:
            f[key].create_dataset(name, data=value)


def _run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([*HIMO, *map(str, args)], capture_output=True, text=True, timeout=120)


def _expect_clean_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    assert proc.returncode == 2, proc.stderr + proc.stdout
    assert "Traceback" not in proc.stderr
    for needle in needles:
        assert needle in proc.stderr, proc.stderr


@pytest.mark.parametrize("name,value,needles", [
    ("lidar_dt", np.zeros(5, np.float32), ["lidar_dt", "rows for"]),
    ("lidar_id", np.zeros(3, np.uint8), ["lidar_id", "rows for"]),
    ("lidar_dt", None, ["lidar_dt", "negative"]),
    ("lidar_dt", "long", ["lidar_dt", "longer than the sweep"]),
    ("lidar", "nan", ["lidar", "NaN/Inf"]),
    ("lidar", "inf", ["lidar", "NaN/Inf"]),
    ("pose", "missing", ["pose", "missing"]),
    ("lidar", "strings", ["lidar", "dtype"]),
])
def test_cli_rejects_bad_frames(tmp_path, name, value, needles):
    p = _good_file(tmp_path / "s.h5")
    with h5py.File(p, "r") as f:
        key = sorted(f.keys(), key=int)[1]
        n = f[key]["lidar"].shape[0]
        pts = f[key]["lidar"][()]
    if name == "lidar_dt" and value is None:
        value = np.full(n, -0.01, np.float32)
    elif isinstance(value, np.ndarray):
        pass
    elif value == "long":
        value = np.full(n, 50.0, np.float32)  # ms stored instead of s
    elif value == "nan":
        pts[3, 1] = np.nan
        value = pts
    elif value == "inf":
        pts[0, 0] = np.inf
        value = pts
    elif value == "strings":
        value = np.array([b"x"] * n)
    if isinstance(value, str) and value == "missing":
        _mutate(p, 1, "pose", delete=True)
    else:
        _mutate(p, 1, name, value)
    proc = _run("undistort", p, "-o", tmp_path / "r.h5")
    _expect_clean_error(proc, *needles)
    assert not (tmp_path / "r.h5").exists()


def test_cli_rejects_one_frame_scene(tmp_path):
    p = tmp_path / "one.h5"
    write_scene(Scene(frames=moving_car_scene().frames[:1], sensor_period_s=0.1), p)
    _expect_clean_error(_run("undistort", p, "-o", tmp_path / "r.h5"), "frames", "at least 2")


def test_cli_rejects_unknown_estimator(tmp_path):
    p = _good_file(tmp_path / "s.h5")
    _expect_clean_error(_run("undistort", p, "-o", tmp_path / "r.h5", "--estimator", "magic"),
                        "unknown estimator 'magic'", "none", "gt")


def test_cli_rejects_truncated_and_non_hdf5(tmp_path):
    p = _good_file(tmp_path / "s.h5")
    data = p.read_bytes()
    (tmp_path / "t.h5").write_bytes(data[: len(data) // 3])
    _expect_clean_error(_run("undistort", tmp_path / "t.h5", "-o", tmp_path / "r.h5"), "HDF5")
    (tmp_path / "x.h5").write_text("hello")
    _expect_clean_error(_run("eval", tmp_path / "x.h5"), "HDF5")


def test_cli_needs_sensor_rate_when_keys_are_frame_numbers(tmp_path):
    p = tmp_path / "scania_like.h5"
    frames = tuple(f.with_(timestamp_ns=i, key=str(i)) for i, f in enumerate(moving_car_scene().frames))
    write_scene(Scene(frames=frames, sensor_period_s=0.1), p)
    with h5py.File(p, "r+") as f:
        del f.attrs["sensor_period_s"]
    _expect_clean_error(_run("undistort", p, "-o", tmp_path / "r.h5"), "sensor_period_s", "--sensor-hz")
    ok = _run("undistort", p, "-o", tmp_path / "r.h5", "--sensor-hz", "10")
    assert ok.returncode == 0, ok.stderr


def test_library_errors_name_the_field():
    good = moving_car_scene().frames[0]
    with pytest.raises(InputError, match=r"frames\[1\]\.timestamp_ns"):
        Scene(frames=(good, good), sensor_period_s=0.1)
    with pytest.raises(InputError, match="sensor_period_s"):
        Scene(frames=(good,), sensor_period_s=0.0)
    with pytest.raises(InputError, match="pose.*last row"):
        Frame.build(timestamp_ns=0, points=np.zeros((2, 3)), lidar_dt_s=[0, 0], world_T_ego=np.eye(4) * 2)
    scaled = np.eye(4)
    scaled[:3, :3] *= 2
    with pytest.raises(InputError, match="pose.*rotation"):
        Frame.build(timestamp_ns=0, points=np.zeros((2, 3)), lidar_dt_s=[0, 0], world_T_ego=scaled)
    with pytest.raises(InputError, match="lidar: has shape"):
        Frame.build(timestamp_ns=0, points=np.zeros((2, 2)), lidar_dt_s=[0, 0], world_T_ego=np.eye(4))
    with pytest.raises(InputError, match="has no points"):
        Frame.build(timestamp_ns=0, points=np.zeros((0, 3)), lidar_dt_s=[], world_T_ego=np.eye(4))
    from himo_lib.estimators import build_estimator

    with pytest.raises(ConfigError, match="unknown estimator"):
        build_estimator("nope")


def test_h5_round_trip_keeps_everything(tmp_path):
    s = moving_car_scene(n_frames=3, ego_speed_mps=12.0)
    write_scene(s, tmp_path / "s.h5")
    r = read_scene(tmp_path / "s.h5")
    assert r.sensor_period_s == pytest.approx(0.1) and len(r) == 3
    for a, b in zip(s.frames, r.frames):
        assert a.key == b.key and a.timestamp_ns == b.timestamp_ns
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.lidar_dt_s, b.lidar_dt_s)
        np.testing.assert_array_equal(a.lidar_id, b.lidar_id)
        np.testing.assert_array_equal(a.world_T_ego, b.world_T_ego)
        np.testing.assert_array_equal(a.gt.flow, b.gt.flow)
        np.testing.assert_array_equal(a.gt.instance_id, b.gt.instance_id)
        np.testing.assert_array_equal(a.gt.category, b.gt.category)
