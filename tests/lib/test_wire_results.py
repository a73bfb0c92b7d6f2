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
