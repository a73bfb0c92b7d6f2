"""Pose files for raw sweeps (KITTI / TUM / CSV), and --meta / --poses on the commands."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from himo_lib.cli import main
from himo_lib.errors import FormatError, InputError
from himo_lib.io import load_scene
from himo_lib.io.h5 import write_scene
from himo_lib.io.raw import read_ouster, read_poses

from tests.conftest import moving_car_scene
from .test_raw import META, OSF, PCAP, POSES, _need_ouster, realdata


def _poses(n: int = 4) -> tuple[np.ndarray, np.ndarray]:
    times = 1_000_000_000 + np.arange(n, dtype=np.int64) * 100_000_000
    rot = Rotation.from_euler("zyx", np.c_[np.linspace(0, 0.3, n), np.linspace(0, 0.02, n), np.zeros(n)])
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = rot.as_matrix()
    poses[:, :3, 3] = np.c_[np.arange(n) * 2.5, np.arange(n) * 0.1, np.zeros(n)]
    return times, poses


def _xyzq(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return poses[:, :3, 3], Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x y z w


def test_kitti_tum_and_csv_give_the_same_poses(tmp_path) -> None:
    times, poses = _poses()
    xyz, q = _xyzq(poses)
    kitti = tmp_path / "p_kitti.txt"
    np.savetxt(kitti, poses[:, :3, :].reshape(len(poses), 12))
    tum = tmp_path / "p.tum"
    tum.write_text("# timestamp tx ty tz qx qy qz qw\n" + "".join(
        f"{t * 1e-9:.9f} {' '.join(f'{v:.12f}' for v in (*p, *qq))}\n" for t, p, qq in zip(times, xyz, q)))
    csv = tmp_path / "p.csv"
    csv.write_text("qw,timestamp_ns,x,y,z,qx,qy,qz,note\n" + "".join(
        f"{float(qq[3])!r},{t},{float(p[0])!r},{float(p[1])!r},{float(p[2])!r},{float(qq[0])!r},"
        f"{float(qq[1])!r},{float(qq[2])!r},x\n"
        for t, p, qq in zip(times, xyz, q)))
    t_k, p_k = read_poses(kitti)
    assert t_k is None
    np.testing.assert_allclose(p_k, poses, atol=1e-12)
    for path in (tum, csv):
        t, p = read_poses(path)
        np.testing.assert_array_equal(t, times)
        np.testing.assert_allclose(p, poses, atol=1e-9)


@pytest.mark.parametrize("text, match", [
    ("1 2 3\n", "3 numbers"),
    ("0.0 0 0 0 0 0 0 2\n", "norm"),
    ("0.1 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n", "strictly increasing"),
    ("timestamp_ns,x,y,z,qx,qy,qw\n1,0,0,0,0,0,1\n", "lacks qz"),
    ("timestamp_ns,x,y,z,qx,qy,qz,qw\n1,0,0,nan,0,0,0,1\n", "NaN"),
    ("timestamp_ns,x,y,z,qx,qy,qz,qw\n", "holds no poses"),
    ("timestamp_ns,x,y,z,qx,qy,qz,qw\n1.5,0,0,0,0,0,0,1\n", "not a number"),
    ("# only a comment\n", "holds no poses"),
])
def test_bad_pose_files_name_the_problem(tmp_path, text: str, match: str) -> None:
    path = tmp_path / "poses.txt"
    path.write_text(text)
    with pytest.raises(FormatError, match=match):
        read_poses(path)


def test_meta_and_poses_are_refused_for_inputs_that_are_not_ouster(tmp_path) -> None:
    scene = write_scene(moving_car_scene(), tmp_path / "s.h5")
    poses = tmp_path / "p.txt"
    np.savetxt(poses, np.eye(4)[:3].reshape(1, 12))
    with pytest.raises(InputError, match="--poses"):
        load_scene(scene, poses=poses)
    r = CliRunner().invoke(main, ["undistort", str(scene), "-o", str(tmp_path / "r.h5"), "--poses", str(poses)])
    assert r.exit_code == 2 and "--poses" in r.output and "raw Ouster" in r.output


@realdata
def test_osf_beside_its_json_reads_and_meta_for_osf_is_refused(tmp_path) -> None:
    _need_ouster()
    scene = load_scene(OSF)  # the sibling JSON is not passed to the OSF reader
    assert len(scene) == 3 and "poses_kitti" in scene.attrs["poses"]
    with pytest.raises(InputError, match="drop --meta"):
        read_ouster(OSF, meta_path=META)


@realdata
def test_timestamped_poses_equal_the_kitti_poses_at_the_same_times(tmp_path) -> None:
    _need_ouster()
    ref = read_ouster(PCAP, meta_path=META, poses_path=POSES)  # KITTI: pose k at scan k's middle
    mids = np.array([f.timestamp_ns + int(round(float(f.lidar_dt_s.max()) * 1e9)) // 2 for f in ref.frames])
    _, kitti = read_poses(POSES)
    xyz, q = _xyzq(kitti)
    tum = tmp_path / "poses.tum"
    tum.write_text("".join(f"{t * 1e-9:.9f} {' '.join(repr(float(v)) for v in (*p, *qq))}\n"
                           for t, p, qq in zip(mids, xyz, q)))
    got = read_ouster(PCAP, meta_path=META, poses_path=tum)
    assert "timestamped" in got.attrs["poses"] and got.attrs.get("himo_warning") is None
    for a, b in zip(ref.frames, got.frames):
        # the mid time of a scan is rounded to ns and the TUM file to 1 ns: sub-mm agreement
        np.testing.assert_allclose(a.points, b.points, atol=2e-3)
        np.testing.assert_allclose(a.world_T_ego, b.world_T_ego, atol=1e-4)
    far = tmp_path / "far.tum"  # another clock (e.g. Unix time): refused, not silently wrong
    far.write_text("".join(f"{1.7e9 + k:.3f} 0 0 0 0 0 0 1\n" for k in range(3)))
    with pytest.raises(InputError, match="do not cover the scans"):
        read_ouster(PCAP, meta_path=META, poses_path=far)


@realdata
def test_no_poses_warns_on_stderr_and_in_the_result(tmp_path) -> None:
    _need_ouster()
    lonely = tmp_path / "scan.pcap"  # no sibling poses here
    lonely.symlink_to(PCAP)
    out = tmp_path / "r.h5"
    r = CliRunner().invoke(main, ["undistort", str(lonely), "--meta", str(META), "-o", str(out), "-e", "none"])
    assert r.exit_code == 0, r.output
    assert "no poses given" in r.output  # CliRunner mixes stderr into output
    with h5py.File(out) as f:
        assert "static sensor" in f.attrs["himo_warning"]
    out2 = tmp_path / "r2.h5"
    r = CliRunner().invoke(main, ["undistort", str(lonely), "--meta", str(META), "--poses", str(POSES),
                                  "-o", str(out2), "-e", "none"])
    assert r.exit_code == 0 and "no poses given" not in r.output, r.output
    with h5py.File(out2) as f:
        assert "himo_warning" not in f.attrs


def _batch(c, doc: dict, timeout_s: float = 600.0) -> dict:
    import time

    r = c.post("/v1/jobs", json=doc)
    assert r.status_code == 202, r.text
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = c.get(f"/v1/jobs/{r.json()['id']}").json()
        if job["state"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.2)
    raise AssertionError(f"job {r.json()['id']} not done in {timeout_s} s: {job}")


@realdata
def test_batch_source_takes_poses_and_meta_like_the_cli(tmp_path) -> None:
    """REST: ``{"source": recording.pcap, "poses": ..., "meta": ...}`` (server-side files under the
    data roots, named unlike the siblings) gives the library's result for the same files; without
    poses the result says the sensor was taken as static."""
    import io
    import shutil

    from fastapi.testclient import TestClient

    from himo_lib.io import wire
    from himo_lib.pipeline import undistort_scene
    from services.api.app import create_app
    from services.config import Settings

    _need_ouster()
    root = tmp_path / "data"
    root.mkdir()
    for src, name in ((PCAP, "run.pcap"), (META, "sensor.json"), (POSES, "trajectory.txt")):
        shutil.copyfile(src, root / name)
    ref = undistort_scene(load_scene(root / "run.pcap", meta=root / "sensor.json", poses=root / "trajectory.txt"),
                          "rigid")
    app = create_app(Settings(estimator="rigid", data_roots=(str(root),)), grpc_port=None)
    with TestClient(app) as c:
        job = _batch(c, {"source": str(root / "run.pcap"), "poses": str(root / "trajectory.txt"),
                         "meta": str(root / "sensor.json"), "response_encoding": wire.ARRAYS})
        assert job["state"] == "succeeded", job
        body = c.get(f"/v1/jobs/{job['id']}/result").content
        arrays, meta = wire.decode_result(body, wire.ARRAYS)
        assert "warning" not in meta
        for f in ref.frames:
            np.testing.assert_array_equal(arrays[f.key]["comp_dis"], f.comp_dis)
        # the same recording without its poses: a result, and the warning in it (both encodings)
        job = _batch(c, {"source": str(root / "run.pcap"), "meta": str(root / "sensor.json"),
                         "estimator": "none", "response_encoding": wire.ARRAYS})
        assert job["state"] == "succeeded", job
        _, meta = wire.decode_result(c.get(f"/v1/jobs/{job['id']}/result").content, wire.ARRAYS)
        assert "static sensor" in meta["warning"]
        job = _batch(c, {"source": str(root / "run.pcap"), "meta": str(root / "sensor.json"), "estimator": "none"})
        with h5py.File(io.BytesIO(c.get(f"/v1/jobs/{job['id']}/result").content)) as f:
            assert "static sensor" in f.attrs["himo_warning"]


def test_batch_poses_and_meta_are_checked_naming_the_field(tmp_path) -> None:
    from fastapi.testclient import TestClient

    from services.api.app import create_app
    from services.config import Settings

    root = tmp_path / "data"
    root.mkdir()
    write_scene(moving_car_scene(n_frames=2), root / "s.h5")
    (root / "run.pcap").write_bytes(b"")  # checked before the recording is read
    (root / "run.osf").write_bytes(b"")
    (root / "bad.txt").write_text("1 2 3\n")
    (root / "ok.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    outside = tmp_path / "outside.txt"
    outside.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    cases = [
        ({"source": str(root / "s.h5"), "poses": str(root / "ok.txt")}, 422, "poses", "h5 input"),
        ({"source": str(root), "poses": str(root / "ok.txt")}, 422, "poses", "a directory"),
        ({"source": str(root / "run.pcap"), "poses": str(outside)}, 403, "poses", "outside"),
        ({"source": str(root / "run.pcap"), "poses": str(root / "bad.txt")}, 422, "poses", "bad.txt"),
        ({"source": str(root / "run.pcap"), "poses": str(root / "nope.txt")}, 422, "poses", "does not exist"),
        ({"source": str(root / "run.pcap"), "poses": 7}, 422, "poses", "path"),
        ({"source": str(root / "run.osf"), "meta": str(root / "ok.txt")}, 422, "meta", "own metadata"),
        ({"source": str(root / "run.pcap"), "meta": "http://x/m.json"}, 422, "meta", "URI scheme"),
    ]
    with TestClient(create_app(Settings(estimator="rigid", data_roots=(str(root),)), grpc_port=None)) as c:
        for doc, status, field, words in cases:
            r = c.post("/v1/jobs", json=doc)
            assert r.status_code == status and r.json()["field"] == field and words in r.json()["detail"], \
                (doc, r.text)
