"""Results across encodings: the service stores an HDF5 request's result as binary arrays and
writes the HDF5 file (the input with the results added) at download (``wire.transcode_result``).
That file must hold what encoding the result as HDF5 directly holds, array for array."""

from __future__ import annotations

import io

import h5py
import numpy as np

from himo_lib.io import wire
from himo_lib.pipeline import undistort_scene
from himo_lib.sim import simulate


def _datasets(data: bytes) -> dict:
    out = {}
    with h5py.File(io.BytesIO(data), "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, np.asarray(obj[()])) if isinstance(obj, h5py.Dataset)
                     else None)
        out["/attrs"] = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    return out


def test_hdf5_written_from_stored_arrays_equals_the_direct_encoding():
    scene = simulate("av2", frames=3, seed=5, column_scale=0.1)
    src = wire.encode_scene(scene, wire.HDF5)
    res = undistort_scene(scene, "gt")
    report = {"after": {"reference": {"Total": {"cde": 0.1, "mpe": 0.2}}}}
    direct = wire.encode_result(res, wire.HDF5, source=src, report=report)
    stored = wire.encode_result(res, wire.ARRAYS, report=report)
    assert len(stored) < len(direct) - len(src) // 2  # the input is not in the stored blob
    via = wire.transcode_result(stored, wire.ARRAYS, wire.HDF5, source=src)
    a, b = _datasets(direct), _datasets(via)
    assert sorted(a) == sorted(b) and len(a) > 10
    for k in a:
        if k == "/attrs":
            assert a[k] == b[k]
        else:
            assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k
    back, rep = wire.result_from_bytes(via, wire.HDF5)
    assert rep == report and back.estimator == res.estimator
    for fa, fb in zip(res.frames, back.frames):
        assert fa.key == fb.key and np.array_equal(fa.comp_dis, fb.comp_dis)
    assert wire.transcode_result(stored, wire.ARRAYS, wire.ARRAYS) is stored


def test_stored_result_is_small_and_writes_the_same_hdf5():
    """The service's stored form (no ``lidar_undistorted``, LZ4) writes the file the direct
    encoding writes, byte for byte, and is a small fraction of the plain arrays."""
    scene = simulate("av2", frames=3, seed=5, column_scale=0.1)
    src = wire.encode_scene(scene, wire.HDF5)
    res = undistort_scene(scene, "rigid")
    report = {"after": {"reference": {"Total": {"cde": 0.1, "mpe": 0.2}}}}
    stored = wire.encode_stored_result(res, report=report)
    plain = wire.encode_result(res, wire.ARRAYS, report=report)
    assert len(stored) < len(plain) / 3
    direct = wire.encode_result(res, wire.HDF5, source=src, report=report)
    via = wire.transcode_result(stored, wire.STORED_RESULT, wire.HDF5, source=src)
    assert via == direct
    back, rep = wire.result_from_bytes(via, wire.HDF5)
    assert rep == report
    for fa, fb in zip(res.frames, back.frames):
        assert np.array_equal(fa.points_undistorted, fb.points_undistorted)


def _h5_with_lidar(scene, path, dtype, columns: int) -> bytes:
    """``scene`` as HDF5 whose ``lidar`` is ``dtype`` with ``columns`` columns (x, y, z[, intensity])."""
    wire_bytes = wire.encode_scene(scene, wire.HDF5)
    path.write_bytes(wire_bytes)
    with h5py.File(path, "r+") as f:
        for fr in scene.frames:
            g = f[fr.key]
            pts = fr.points.astype(np.float64) + 1e-4 / 3  # not float32-representable: the cast matters
            if columns == 4:
                pts = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)
            del g["lidar"]
            if "intensity" in g and columns == 4:
                del g["intensity"]
            g.create_dataset("lidar", data=pts.astype(dtype))
    return path.read_bytes()


def test_stored_result_recomputes_the_points_the_decoder_made(tmp_path):
    """float64 and (N, 4) ``lidar`` inputs: the recomputed ``lidar_undistorted`` is bit for bit the
    library's, which compensates the decoder's float32 points (a float64 sum would differ)."""
    base = simulate("av2", frames=3, seed=2, column_scale=0.1)
    for dtype, columns in ((np.float64, 3), (np.float64, 4), (np.float32, 4)):
        src = _h5_with_lidar(base, tmp_path / f"in-{columns}.h5", dtype, columns)
        scene = wire.decode_scene(src, wire.HDF5)
        res = undistort_scene(scene, "rigid")
        assert any(np.any(f.comp_dis != 0) for f in res.frames)
        via = wire.transcode_result(wire.encode_stored_result(res), wire.STORED_RESULT, wire.HDF5, source=src)
        back, _ = wire.result_from_bytes(via, wire.HDF5)
        for fa, fb in zip(res.frames, back.frames):
            assert fb.points_undistorted.dtype == np.float32
            assert np.array_equal(fa.points_undistorted, fb.points_undistorted), (dtype, columns)


def test_stored_result_corrupt_or_mismatched_is_a_clear_error():
    from himo_lib.errors import FormatError

    scene = simulate("av2", frames=2, seed=1, column_scale=0.1)
    src = wire.encode_scene(scene, wire.HDF5)
    stored = wire.encode_stored_result(undistort_scene(scene, "gt"))
    for bad in (stored[:-7], b"HIMORSZ1" + stored[8:16] + b"\0" * 40, b"nope" + stored[4:]):
        try:
            wire.transcode_result(bad, wire.STORED_RESULT, wire.HDF5, source=src)
        except FormatError as exc:
            assert exc.field == "result"
        else:
            raise AssertionError("a corrupt stored result was written")
    other = wire.encode_scene(simulate("av2", frames=2, seed=3, column_scale=0.12), wire.HDF5)
    try:
        wire.transcode_result(stored, wire.STORED_RESULT, wire.HDF5, source=other)
    except FormatError as exc:
        assert "does not match its input" in str(exc)
    else:
        raise AssertionError("a stored result was written into another scene's file")


def test_stored_result_writes_the_same_binary_arrays_with_the_warning():
    """Binary arrays in and out: the served bytes equal the direct encoding, warning included."""
    from himo_lib.types import Scene

    sim = simulate("av2", frames=3, seed=6, column_scale=0.1)
    scene = Scene(frames=sim.frames, sensor_period_s=sim.sensor_period_s, scene_id="",
                  attrs={**sim.attrs, "himo_warning": "no poses: ego motion assumed zero"})
    src = wire.encode_scene(scene, wire.ARRAYS)
    res = undistort_scene(wire.decode_scene(src, wire.ARRAYS), "rigid")
    report = {"after": {"reference": {"Total": {"cde": 0.3, "mpe": 0.1}}}}
    direct = wire.encode_result(res, wire.ARRAYS, scene=scene, report=report)
    stored = wire.encode_stored_result(res, report=report, scene=scene)
    assert len(stored) < len(direct) / 3
    assert wire.transcode_result(stored, wire.STORED_RESULT, wire.ARRAYS, source=src) == direct
    back, rep = wire.result_from_bytes(direct, wire.ARRAYS)
    assert rep == report and back.scene_id == res.scene_id
