"""Hostile HDF5: nothing in an uploaded or server-side file makes HiMo open another file, expand a
filter bomb or take a crash path. Every case is refused with an InputError naming the object."""

from __future__ import annotations

import resource
from pathlib import Path

import h5py
import numpy as np
import pytest

from himo_lib.io import wire
from himo_lib.errors import HimoError, InputError
from himo_lib.io.h5 import read_scene, write_scene

from tests.conftest import moving_car_scene


def _good(path: Path, **kw) -> Path:
    write_scene(moving_car_scene(), path)
    return path


def _first_key(f) -> str:
    return sorted(f.keys(), key=int)[0]


def _secret(tmp_path: Path) -> Path:
    p = tmp_path / "secret.txt"
    p.write_bytes(b"root:x:0:0:SECRET-" + b"A" * 4000)
    return p


def _external_storage(tmp_path: Path) -> Path:
    path = _good(tmp_path / "ext.h5")
    secret = _secret(tmp_path)
    with h5py.File(path, "r+") as f:
        k = _first_key(f)
        n = f[k]["lidar"].shape[0]
        del f[k]["lidar"]
        f[k].create_dataset("lidar", shape=(n, 3), dtype="f4", external=[(str(secret), 0, n * 12)])
    return path


def _external_link(tmp_path: Path) -> Path:
    other = _good(tmp_path / "other.h5")
    path = _good(tmp_path / "elink.h5")
    with h5py.File(path, "r+") as f:
        k = _first_key(f)
        del f[k]["lidar"]
        f[k]["lidar"] = h5py.ExternalLink(str(other), f"/{k}/lidar")
    return path


def _external_group_link(tmp_path: Path) -> Path:
    other = _good(tmp_path / "other.h5")
    path = _good(tmp_path / "eglink.h5")
    with h5py.File(path, "r+") as f:
        f["9999999999"] = h5py.ExternalLink(str(other), "/" + _first_key(f))
    return path


def _soft_link(tmp_path: Path) -> Path:
    path = _good(tmp_path / "soft.h5")
    with h5py.File(path, "r+") as f:
        k = _first_key(f)
        f[k].move("lidar", "lidar_orig")
        f[k]["lidar"] = h5py.SoftLink(f"/{k}/lidar_orig")
    return path


def _virtual(tmp_path: Path) -> Path:
    other = _good(tmp_path / "other.h5")
    path = _good(tmp_path / "vds.h5")
    with h5py.File(other, "r") as o:
        k = _first_key(o)
        shape = o[k]["lidar"].shape
    layout = h5py.VirtualLayout(shape=shape, dtype="f4")
    layout[:] = h5py.VirtualSource(str(other), f"/{k}/lidar", shape=shape)
    with h5py.File(path, "r+") as f:
        del f[k]["lidar"]
        f[k].create_virtual_dataset("lidar", layout)
    return path


def _reference(tmp_path: Path) -> Path:
    path = _good(tmp_path / "ref.h5")
    with h5py.File(path, "r+") as f:
        k = _first_key(f)
        n = f[k]["lidar"].shape[0]
        del f[k]["lidar_id"]
        ds = f[k].create_dataset("lidar_id", shape=(n,), dtype=h5py.ref_dtype)
        ds[0] = f[k]["lidar"].ref
    return path


def _string_dataset(tmp_path: Path) -> Path:
    path = _good(tmp_path / "str.h5")
    with h5py.File(path, "r+") as f:
        k = _first_key(f)
        del f[k]["lidar_dt"]
        f[k].create_dataset("lidar_dt", data=np.array([b"x"] * 10))
    return path


def _attr(tmp_path: Path, name: str, value) -> Path:
    path = _good(tmp_path / f"attr-{name}.h5")
    with h5py.File(path, "r+") as f:
        f.attrs[name] = value
    return path


def _declared_unwritten(tmp_path: Path) -> Path:
    """5 KB of file declaring ~8 GB of chunked points (the reported 337 MB -> 7.66 GB case)."""
    path = _good(tmp_path / "declared.h5")
    with h5py.File(path, "r+") as f:
        k = _first_key(f)
        del f[k]["lidar"]
        f[k].create_dataset("lidar", shape=(700_000_000, 3), dtype="f4", chunks=(1 << 16, 3))
    return path


def _gzip_bomb(tmp_path: Path) -> Path:
    path = _good(tmp_path / "bomb.h5")
    with h5py.File(path, "r+") as f:
        k = _first_key(f)
        if "intensity" in f[k]:
            del f[k]["intensity"]
        ds = f[k].create_dataset("intensity", shape=(40_000_000,), dtype="f4", chunks=(1 << 20,),
                                 compression="gzip", compression_opts=9)
        for i in range(0, 40_000_000, 1 << 22):
            ds[i:i + (1 << 22)] = 0.0
    return path


def _bad_key(tmp_path: Path, key: str) -> Path:
    path = _good(tmp_path / "key.h5")
    with h5py.File(path, "r+") as f:
        f.copy(_first_key(f), key)
    return path


CASES = {
    "external_storage": (_external_storage, "lidar", "external storage"),
    "external_link": (_external_link, "lidar", "external link"),
    "external_group_link": (_external_group_link, "9999999999", "external link"),
    "soft_link": (_soft_link, "lidar", "soft link"),
    "virtual_dataset": (_virtual, "lidar", "virtual dataset"),
    "reference_dtype": (_reference, "lidar_id", "dtype"),
    "string_dataset": (_string_dataset, "lidar_dt", "dtype"),
    "array_attr": (lambda p: _attr(p, "foo", [1, 2, 3]), "@foo", "shape"),
    "array_period": (lambda p: _attr(p, "sensor_period_s", [0.1, 0.1]), "@sensor_period_s", "shape"),
    "string_period": (lambda p: _attr(p, "sensor_period_s", "fast"), "@sensor_period_s", "number"),
    "negative_period": (lambda p: _attr(p, "sensor_period_s", -0.1), "@sensor_period_s", "number"),
    "huge_attr": (lambda p: _attr(p, "notes", "x" * 100_000), "@notes", "bytes"),
    "declared_unwritten": (_declared_unwritten, "file", "declare"),
    "gzip_bomb": (_gzip_bomb, "file", "declare"),
    "non_ascii_key": (lambda p: _bad_key(p, "\u0663"), "frame groups", "timestamps"),
    "5000_digit_key": (lambda p: _bad_key(p, "9" * 5000), "frame groups", "timestamps"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_hostile_file_refused_naming_the_object(case, tmp_path):
    make, field, words = CASES[case]
    path = make(tmp_path)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(HimoError) as ei:
        read_scene(path, sensor_period_s=0.1)
    exc = ei.value
    assert field in exc.field, (exc.field, exc.problem)
    assert words in exc.problem, exc.problem
    assert exc.fix, "every refusal says how to fix it"
    # and through the upload decoder (the bytes the server receives)
    with pytest.raises(HimoError) as ei2:
        wire.decode_scene(path.read_bytes(), wire.HDF5, sensor_period_s=0.1)
    assert field in ei2.value.field or (type(exc).__name__ == "FormatError" and ei2.value.field == "body")
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 400, f"refusing {case} cost {grown_mb:.0f} MB"


def test_external_storage_never_reads_the_file(tmp_path):
    """The reported leak: `lidar` stored in /etc/passwd came back as points. The refusal happens
    before any read, so the secret's bytes are nowhere in the error either."""
    path = _external_storage(tmp_path)
    with pytest.raises(InputError) as ei:
        wire.decode_scene(path.read_bytes(), wire.HDF5, sensor_period_s=0.1)
    assert "SECRET" not in str(ei.value) and "root:x" not in str(ei.value)


def test_good_files_still_read_plain_and_compressed(tmp_path):
    plain = _good(tmp_path / "plain.h5")
    s1 = read_scene(plain)
    packed = tmp_path / "gz.h5"
    with h5py.File(plain, "r") as src, h5py.File(packed, "w") as dst:
        for k, v in src.attrs.items():
            dst.attrs[k] = v
        for k in src:
            g = dst.create_group(k)
            for name, ds in src[k].items():
                g.create_dataset(name, data=ds[()], compression="gzip", shuffle=True,
                                 chunks=True if ds.ndim else None)
    s2 = read_scene(packed)
    assert len(s1) == len(s2) == 2
    for a, b in zip(s1.frames, s2.frames):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.lidar_dt_s, b.lidar_dt_s)
    # a scalar attribute of any allowed type is kept
    with h5py.File(plain, "r+") as f:
        f.attrs["scene_id"] = "abc"
        f.attrs["one"] = np.array([3])  # a 1-element array reads as its scalar
    s3 = read_scene(plain)
    assert s3.attrs["scene_id"] == "abc" and s3.attrs["one"] == 3


def test_budget_scales_with_the_file(tmp_path):
    """The budget refuses expansion, not size: a large uncompressed file passes."""
    path = _good(tmp_path / "g.h5")
    read_scene(path, max_read_bytes=10_000)  # the datasets of this tiny scene fit
    with pytest.raises(InputError, match="declare"):
        read_scene(path, max_read_bytes=100)
