"""The decode sandbox: uploads decoded in child processes with time and memory bounds."""

from __future__ import annotations

import os

import numpy as np
import pytest

from himo_lib.io import wire
from himo_lib.errors import InputError
from himo_lib.types import Frame, Scene
from services.decode import DecodeFailure, DecodeSandbox

from tests.conftest import moving_car_scene
from .test_hostile_h5 import _external_storage


@pytest.fixture
def sandbox():
    sb = DecodeSandbox(1, timeout_s=120, memory_bytes=2 << 30)
    yield sb
    sb.close()


def _same(a: Scene, b: Scene) -> None:
    assert len(a) == len(b) and a.sensor_period_s == b.sensor_period_s
    for fa, fb in zip(a.frames, b.frames):
        assert fa.key == fb.key and fa.timestamp_ns == fb.timestamp_ns
        for name in ("points", "lidar_dt_s", "lidar_id", "world_T_ego", "ground_mask"):
            np.testing.assert_array_equal(getattr(fa, name), getattr(fb, name))
        np.testing.assert_array_equal(fa.gt.flow, fb.gt.flow)
        np.testing.assert_array_equal(fa.gt.instance_id, fb.gt.instance_id)


def test_sandbox_gives_the_same_scene_as_in_process(sandbox):
    data = wire.encode_scene(moving_car_scene(), wire.HDF5)
    _same(sandbox.decode(data, wire.HDF5), wire.decode_scene(data, wire.HDF5))
    # the other encodings are decoded in-process, same answer
    arr = wire.encode_scene(moving_car_scene(), wire.ARRAYS)
    _same(sandbox.decode(arr, wire.ARRAYS), wire.decode_scene(arr, wire.ARRAYS))


def test_hostile_file_refused_through_the_sandbox(sandbox, tmp_path):
    data = _external_storage(tmp_path).read_bytes()
    with pytest.raises(InputError) as ei:
        sandbox.decode(data, wire.HDF5, sensor_period_s=0.1)
    assert "lidar" in ei.value.field and "external storage" in ei.value.problem
    assert len(sandbox.decode(wire.encode_scene(moving_car_scene(), wire.HDF5), wire.HDF5)) == 2


def test_overrunning_the_deadline_kills_the_child_and_the_next_upload_works(sandbox):
    data = wire.encode_scene(moving_car_scene(), wire.HDF5)
    sandbox.decode(data, wire.HDF5)
    sandbox.timeout_s = 1e-6
    with pytest.raises(DecodeFailure) as ei:
        sandbox.decode(data, wire.HDF5)
    assert ei.value.reason == "timeout" and ei.value.field == "body"
    sandbox.timeout_s = 120
    for _ in range(5):
        assert len(sandbox.decode(data, wire.HDF5)) == 2


def test_memory_limit_is_a_clean_422_and_the_child_is_replaced():
    # the points and times, stored in chunks (so libhdf5 must decode them in the child: plain contiguous
    # datasets are only located there, and read from the upload by the parent), 3 × 6M points ×
    # 16 bytes ≈ 290 MB, are more than the child has left under its 300 MB address space once
    # Python, NumPy and h5py are loaded (~150 MB)
    import io

    import h5py

    n = 6_000_000
    rng = np.random.default_rng(0)
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        for i in range(3):
            g = f.create_group(str(i * 100_000_000))
            g.create_dataset("lidar", data=rng.uniform(-50, 50, (n, 3)).astype(np.float32), chunks=(1 << 18, 3))
            g.create_dataset("lidar_dt", data=np.zeros(n, np.float32), chunks=(1 << 18,))
            g.create_dataset("pose", data=np.eye(4))
    big = buf.getvalue()
    small = wire.encode_scene(moving_car_scene(), wire.HDF5)
    sb = DecodeSandbox(1, timeout_s=120, memory_bytes=300 << 20)
    try:
        with pytest.raises(DecodeFailure) as ei:
            sb.decode(big, wire.HDF5)
        assert ei.value.reason in ("memory", "crashed", "internal") and ei.value.field == "body"
        for _ in range(5):
            assert len(sb.decode(small, wire.HDF5)) == 2
    finally:
        sb.close()


def test_a_killed_child_is_replaced(sandbox):
    data = wire.encode_scene(moving_car_scene(), wire.HDF5)
    sandbox.decode(data, wire.HDF5)
    child = sandbox._idle.get()
    child.proc.kill()
    child.proc.wait(10)
    sandbox._idle.put(child)
    assert len(sandbox.decode(data, wire.HDF5)) == 2


@pytest.mark.parametrize("memfd", [True, False], ids=["memory-file", "pipes"])
def test_both_transports_give_the_same_scene_and_the_same_errors(memfd, tmp_path):
    """The memory-file transport (Linux) and the pipes (elsewhere) answer alike, ok and error."""
    from services import decode

    if memfd and not decode.MEMFD:
        pytest.skip("this platform has no memfd_create / SCM_RIGHTS")
    child = decode._Child(2 << 30, memfd=memfd)
    try:
        data = wire.encode_scene(moving_car_scene(), wire.HDF5)
        for _ in range(2):  # the child serves one request after another on either transport
            status, payload = child.call({"encoding": wire.HDF5, "sensor_period_s": None}, data, 120)
            assert status == 0
            _same(wire.decode_scene(payload, wire.ARRAYS), wire.decode_scene(data, wire.HDF5))
        status, payload = child.call({"encoding": wire.HDF5, "sensor_period_s": 0.1},
                                     _external_storage(tmp_path).read_bytes(), 120)
        assert status == 1 and "external storage" in payload.decode()
        status, payload = child.call({"encoding": wire.HDF5, "sensor_period_s": None}, b"not hdf5 at all", 120)
        assert status == 1 and b"bad signature" in payload
    finally:
        child.kill()


# ------------------------------------------------------------------ located datasets
def _h5(build) -> bytes:
    import io

    import h5py

    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        build(f)
    return buf.getvalue()


def _frames(f, n=500, *, lidar=None, keys=(1_000_000_000, 1_100_000_000), **extra):
    rng = np.random.default_rng(3)
    for k in keys:
        g = f.create_group(str(k))
        pts = rng.uniform(-40, 40, (n, 3)).astype(np.float32)
        if lidar is None:
            g.create_dataset("lidar", data=pts)
        else:
            lidar(g, pts)
        g.create_dataset("lidar_dt", data=np.linspace(0, 0.09, n, dtype=np.float32))
        g.create_dataset("pose", data=np.eye(4))
        for name, make in extra.items():
            make(g, n, rng)


def _inputs():
    """Files that take every path of the located read: plain, big-endian, chunked and compressed,
    (N, 4) points, bool and small-int datasets, a dataset declared but never written, and bad ones."""
    mv = wire.encode_scene(moving_car_scene(), wire.HDF5)
    yield "simulated scene with ground truth", mv
    def big_endian(f):
        _frames(f, lidar=lambda g, p: g.create_dataset("lidar", data=p.astype(">f4")))
        for k in f:
            del f[k]["pose"]
            f[k].create_dataset("pose", data=np.eye(4).astype(">f8"))
    yield "big-endian points and pose", _h5(big_endian)
    yield "gzip-compressed, chunked points", _h5(lambda f: _frames(
        f, lidar=lambda g, p: g.create_dataset("lidar", data=p, chunks=(100, 3), compression="gzip")))
    yield "(N, 4) points with intensity, float64", _h5(lambda f: _frames(
        f, lidar=lambda g, p: g.create_dataset("lidar", data=np.c_[p, np.arange(len(p))].astype(np.float64))))
    yield "masks, ids and flow", _h5(lambda f: _frames(
        f, ground_mask=lambda g, n, r: g.create_dataset("ground_mask", data=r.random(n) < 0.3),
        lidar_id=lambda g, n, r: g.create_dataset("lidar_id", data=r.integers(0, 3, n).astype(np.uint8)),
        flow=lambda g, n, r: g.create_dataset("flow", data=r.normal(size=(n, 3)).astype(np.float32)),
        flow_instance_id=lambda g, n, r: g.create_dataset("flow_instance_id", data=r.integers(0, 9, n).astype(">i2")),
        flow_category_indices=lambda g, n, r: g.create_dataset("flow_category_indices",
                                                               data=r.integers(0, 30, n).astype(np.uint8))))
    yield "integer points", _h5(lambda f: _frames(
        f, lidar=lambda g, p: g.create_dataset("lidar", data=p.astype(np.int32))))
    yield "intensity declared, never written", _h5(lambda f: _frames(
        f, intensity=lambda g, n, r: g.create_dataset("intensity", shape=(n,), dtype=np.float32)))
    yield "a NaN point", _h5(lambda f: _frames(
        f, lidar=lambda g, p: g.create_dataset("lidar", data=np.where(np.arange(len(p))[:, None] == 7, np.nan, p))))
    yield "lidar_dt missing", _h5(lambda f: [f.create_group("1000").create_dataset("lidar", data=np.zeros((3, 3))),
                                            f["1000"].create_dataset("pose", data=np.eye(4))])
    yield "lidar is a group", _h5(lambda f: [f.create_group("1000").create_group("lidar"),
                                            f["1000"].create_dataset("pose", data=np.eye(4))])
    yield "no points", _h5(lambda f: _frames(f, n=0))
    def bad_pose(f):
        _frames(f)
        del f["1000000000"]["pose"]
        f["1000000000"].create_dataset("pose", data=np.eye(3))
    yield "pose of the wrong shape", _h5(bad_pose)
    yield "frame keys not timestamps and no period", _h5(lambda f: _frames(f, keys=(0, 1)))


def _outcome(fn):
    try:
        return fn()
    except Exception as exc:  # the same error: type, field and words
        return (type(exc).__name__, getattr(exc, "field", None), getattr(exc, "problem", str(exc)))


@pytest.mark.parametrize("case", [name for name, _ in _inputs()])
def test_located_decode_equals_the_in_process_decode(sandbox, case):
    """The sandbox locates plain datasets and the parent reads them from the upload: the scene,
    or the error, is exactly what decoding the file in this process gives."""
    data = dict(_inputs())[case]
    for period in (None, 0.1):
        got = _outcome(lambda: sandbox.decode(data, wire.HDF5, sensor_period_s=period))
        want = _outcome(lambda: wire.decode_scene(data, wire.HDF5, sensor_period_s=period))
        if isinstance(want, tuple):
            assert got == want
            continue
        assert isinstance(got, Scene), got
        assert (got.sensor_period_s, got.scene_id, got.attrs) == (want.sensor_period_s, want.scene_id, want.attrs)
        assert len(got) == len(want)
        for fa, fb in zip(got.frames, want.frames):
            assert (fa.key, fa.timestamp_ns) == (fb.key, fb.timestamp_ns)
            for name in ("points", "lidar_dt_s", "lidar_id", "world_T_ego", "ground_mask", "intensity",
                         "ego_next_T_ego"):
                a, b = getattr(fa, name), getattr(fb, name)
                assert (a is None) == (b is None), name
                if a is not None:
                    assert a.dtype == b.dtype and a.shape == b.shape, name
                    np.testing.assert_array_equal(a, b, err_msg=name)
            assert (fa.gt is None) == (fb.gt is None)
            if fa.gt is not None:
                for name in ("flow", "flow_is_valid", "instance_id", "category", "undistorted"):
                    a, b = getattr(fa.gt, name), getattr(fb.gt, name)
                    assert (a is None) == (b is None), name
                    if a is not None:
                        assert a.dtype == b.dtype
                        np.testing.assert_array_equal(a, b, err_msg=name)


def test_plain_datasets_are_views_of_the_upload_and_the_rest_is_decoded(tmp_path):
    """What the child sends back: locations of the plain datasets (no values), values of the others."""
    from himo_lib.io import h5

    data = dict(_inputs())["gzip-compressed, chunked points"]
    import io

    layout, inline = h5.scene_layout_fileobj(io.BytesIO(data), len(data))
    for meta, arrs in zip(layout["frames"], inline):
        assert set(meta["file"]) == {"lidar_dt", "pose"} and set(arrs) == {"lidar"}
        loc = meta["file"]["lidar_dt"]
        np.testing.assert_array_equal(np.frombuffer(data, "<f4", loc["shape"][0], loc["offset"]),
                                      np.linspace(0, 0.09, 500, dtype=np.float32))
    scene = wire.decode_hdf5_layout(data, wire.pack_arrays({"kind": "layout", **layout}, inline))
    assert np.shares_memory(np.frombuffer(data, np.uint8), scene.frames[0].lidar_dt_s)
    # bool masks are located too (h5py's enum over one byte); a big-endian dataset is decoded
    data = dict(_inputs())["masks, ids and flow"]
    layout, inline = h5.scene_layout_fileobj(io.BytesIO(data), len(data))
    assert {"ground_mask", "flow", "lidar_id", "lidar"} <= set(layout["frames"][0]["file"])
    assert set(inline[0]) == {"flow_instance_id"}


@pytest.mark.parametrize("bad", ["offset past the end", "size not the shape's", "object dtype", "negative shape"])
def test_a_layout_that_does_not_fit_the_upload_is_refused(bad):
    """The parent checks what the child says before it reads a byte: a corrupt or hostile layout
    gives a FormatError naming the body, never a read outside the upload."""
    import io

    from himo_lib.errors import FormatError
    from himo_lib.io import h5

    data = dict(_inputs())["masks, ids and flow"]
    layout, inline = h5.scene_layout_fileobj(io.BytesIO(data), len(data))
    loc = layout["frames"][0]["file"]["lidar_dt"]
    if bad == "offset past the end":
        loc["offset"] = len(data) - 8
    elif bad == "size not the shape's":
        loc["nbytes"] += 4
    elif bad == "object dtype":
        loc["dtype"] = "|O"
    else:
        loc["shape"] = [-1]
    with pytest.raises(FormatError) as ei:
        wire.decode_hdf5_layout(data, wire.pack_arrays({"kind": "layout", **layout}, inline))
    assert ei.value.field == "body"


def test_the_kept_upload_file_serves_larger_then_smaller_uploads_and_big_ones_get_their_own(monkeypatch):
    """Each child keeps one upload memory file: after a larger upload its tail holds stale bytes,
    which the child never reads (it reads ``size`` bytes); uploads over KEEP_MAX_BYTES get a file of
    their own, and the kept one still serves the next small upload."""
    from services import decode

    if not decode.MEMFD:
        pytest.skip("this platform has no memfd_create / SCM_RIGHTS")
    rng = np.random.default_rng(5)

    def scene_bytes(n: int, frames: int = 2) -> bytes:
        fr = tuple(Frame.build(timestamp_ns=(i + 1) * 100_000_000, points=rng.uniform(-50, 50, (n, 3)).astype(np.float32),
                               lidar_dt_s=np.linspace(0, 0.09, n, dtype=np.float32), world_T_ego=np.eye(4))
                   for i in range(frames))
        return wire.encode_scene(Scene(frames=fr, sensor_period_s=0.1), wire.HDF5)

    mid, small, big = scene_bytes(40_000), scene_bytes(5_000), scene_bytes(120_000)
    monkeypatch.setattr(decode, "KEEP_MAX_BYTES", len(mid) + 1)
    sb = DecodeSandbox(1, timeout_s=120)
    try:
        for data in (mid, small, big, small, mid, small):
            _same_frames(sb.decode(data, wire.HDF5), wire.decode_scene(data, wire.HDF5))
        child = sb._idle.get()
        sb._idle.put(child)
        assert child._kept >= 0 and os.fstat(child._kept).st_size == len(mid)  # kept, never grown past the cap
        # a truncated copy of the last upload: the kept file's tail still holds the rest of it, and
        # the child must see the truncated file, as the in-process decode does
        sb.decode(mid, wire.HDF5)
        cut = mid[: len(mid) * 2 // 3]
        assert _outcome(lambda: sb.decode(cut, wire.HDF5)) == _outcome(lambda: wire.decode_scene(cut, wire.HDF5))
    finally:
        sb.close()


def _same_frames(a: Scene, b: Scene) -> None:
    assert len(a) == len(b) and a.sensor_period_s == b.sensor_period_s
    for fa, fb in zip(a.frames, b.frames):
        np.testing.assert_array_equal(fa.points, fb.points)
        np.testing.assert_array_equal(fa.lidar_dt_s, fb.lidar_dt_s)
