"""The decode sandbox: uploads decoded in child processes with time and memory bounds."""

from __future__ import annotations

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
    # the decoded scene alone (3 × 4M points × ~17 bytes ≈ 200 MB) is more than the child has left
    # under its 300 MB address space once Python, NumPy and h5py are loaded (~150 MB): the body
    # itself no longer counts, it reaches the child as a memory file that h5py reads in place
    n = 4_000_000
    rng = np.random.default_rng(0)
    frames = tuple(Frame.build(timestamp_ns=i * 100_000_000, points=rng.uniform(-50, 50, (n, 3)).astype(np.float32),
                               lidar_dt_s=np.zeros(n, np.float32), world_T_ego=np.eye(4)) for i in range(3))
    big = wire.encode_scene(Scene(frames=frames, sensor_period_s=0.1), wire.HDF5)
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
