"""Hostile scene payloads (binary arrays form, JSON form) and hostile coordinates.

Every case must end in an :class:`InputError` (HTTP 422) naming the field — never another
exception (HTTP 500), never a silent wrong answer, never unbounded memory.
"""

from __future__ import annotations

import json
import tracemalloc

import numpy as np
import pytest

from himo_lib.io import wire
from himo_lib.errors import FormatError, InputError
from himo_lib.estimators import build_estimator, window
from himo_lib.estimators.rigid import voxel_components
from himo_lib.ground import ground_mask_grid
from himo_lib.types import MAX_COORD_M, Frame, Scene

from tests.conftest import moving_car_scene
from tests.lib.test_estimators import rigid_object_scene


def _reject(data, encoding, field, *needles, cls=InputError, **kw) -> InputError:
    with pytest.raises(cls) as ei:
        wire.decode_scene(data, encoding, **kw)
    err = ei.value
    if field.endswith("*"):
        assert err.field.startswith(field[:-1]), (err.field, str(err))
    else:
        assert err.field == field, (err.field, str(err))
    msg = str(err)
    for n in needles:
        assert n in msg, msg
    assert err.fix, f"no fix given: {msg}"
    return err


# ---------------------------------------------------------------- binary arrays form

@pytest.fixture(scope="module")
def good_arrays() -> bytes:
    return wire.encode_scene(moving_car_scene(n_frames=2), wire.ARRAYS)


def _split(data: bytes) -> tuple[dict, bytes]:
    hlen = int.from_bytes(data[8:16], "little")
    return json.loads(data[16:16 + hlen]), data[16 + hlen:]


def _join(header, body: bytes, raw_header: bytes | None = None) -> bytes:
    head = raw_header if raw_header is not None else json.dumps(header).encode()
    head += b" " * ((-(len(wire.MAGIC) + 8 + len(head))) % 8)
    return wire.MAGIC + len(head).to_bytes(8, "little") + head + body


def _with(good: bytes, edit) -> bytes:
    header, body = _split(good)
    edit(header)
    return _join(header, body)


def _arr(name, frame=0):
    return lambda h: h["frames"][frame]["arrays"][name]


def test_good_arrays_round_trip(good_arrays):
    scene = wire.decode_scene(good_arrays, wire.ARRAYS)
    assert len(scene) == 2 and scene.frames[0].num_points > 0


@pytest.mark.parametrize("shape,nbytes,needle", [
    ([2**62, 4], 0, "declares 0 bytes"),          # int64 np.prod wraps to 0
    ([2**32, 2**32], 0, "declares 0 bytes"),      # ditto
    ([-1, 3], 12, "non-negative"),
    ([3.5, 3], 12, "non-negative integers"),
    ([True, 3], 12, "non-negative integers"),
    (["7", 3], 12, "non-negative integers"),
    ([], 4, "number of dimensions"),               # a scalar (0-d) lidar
    ([7], 28, "number of dimensions"),
    ([7, 3, 1], 84, "number of dimensions"),
    ("7,3", 84, "number of dimensions"),
])
def test_arrays_bad_shapes(good_arrays, shape, nbytes, needle):
    def edit(h):
        d = h["frames"][0]["arrays"]["lidar"]
        d["shape"], d["nbytes"] = shape, nbytes
    _reject(_with(good_arrays, edit), wire.ARRAYS, "frames[0].lidar", needle)


def test_arrays_nbytes_offset_and_truncation(good_arrays):
    def nb(h):
        h["frames"][0]["arrays"]["lidar"]["nbytes"] += 4
    _reject(_with(good_arrays, nb), wire.ARRAYS, "frames[0].lidar", "needs")

    def far(h):
        h["frames"][0]["arrays"]["lidar"]["offset"] = 10**12
    _reject(_with(good_arrays, far), wire.ARRAYS, "frames[0].lidar", "outside", cls=FormatError)
    for bad in (-8, 1.5, "0", None):
        def off(h, bad=bad):
            h["frames"][0]["arrays"]["lidar"]["offset"] = bad
        _reject(_with(good_arrays, off), wire.ARRAYS, "frames[0].lidar", "offset")
    header, body = _split(good_arrays)
    _reject(_join(header, body[: len(body) // 2]), wire.ARRAYS, "frames[*", "truncated",
            cls=FormatError)
    # offset = 1e400 in the JSON text (inf once parsed) must not overflow int()
    raw = json.dumps(header).replace('"offset": 0,', '"offset": 1e400,', 1).encode()
    _reject(_join(None, body, raw), wire.ARRAYS, "frames[0].lidar", "offset")


@pytest.mark.parametrize("name,dtype,needle", [
    ("lidar", ">f4", "big-endian"),
    ("lidar_dt", ">f4", "big-endian"),
    ("lidar", "<i4", "not allowed for lidar"),
    ("lidar_id", "<f4", "not allowed for lidar_id"),
    ("pose", "<i8", "not allowed for pose"),
    ("lidar", "|O", "not allowed"),
    ("lidar", "<U4", "not allowed"),
    ("lidar", "<c8", "not allowed"),
    ("lidar", "<f16", "not allowed"),
    ("lidar", "V12", "not allowed"),
    ("lidar", [["x", "<f4"]], "not allowed"),
    ("lidar", 7, "not allowed"),
])
def test_arrays_bad_dtypes(good_arrays, name, dtype, needle):
    def edit(h):
        h["frames"][0]["arrays"][name]["dtype"] = dtype
    _reject(_with(good_arrays, edit), wire.ARRAYS, f"frames[0].{name}", needle)


def _scene_with(frames_kw, n_frames=2):
    """The moving-car scene re-encoded with some frame fields replaced (raw arrays, no checks)."""
    scene = moving_car_scene(n_frames=n_frames)
    header = {"kind": "scene", "sensor_period_s": 0.1, "scene_id": "x", "attrs": {},
              "frames": [{"key": f.key, "timestamp_ns": f.timestamp_ns} for f in scene.frames]}
    per_frame = [wire.frame_arrays(f) for f in scene.frames]
    for i, kw in frames_kw.items():
        meta = {k: v for k, v in kw.items() if k in ("key", "timestamp_ns")}
        header["frames"][i].update(meta)
        per_frame[i].update({k: v for k, v in kw.items() if k not in meta})
    return header, per_frame


def _packed(frames_kw, **header_kw):
    header, per_frame = _scene_with(frames_kw)
    header.update(header_kw)
    return wire.pack_arrays(header, per_frame)


def test_arrays_frame_keys():
    _reject(_packed({1: {"key": "0"}}), wire.ARRAYS, "frames[1].key", "also the key of frames[0]")
    for bad in ("a/b", "a\x00b", "k" * 200, ".", "..", ["x"], {"k": 1}, 1.5):
        _reject(_packed({0: {"key": bad}}), wire.ARRAYS, "frames[0].key")


def test_arrays_lidar_id_bounds():
    n = moving_car_scene().frames[0].num_points
    for arr in (np.full(n, 300, np.uint16), np.full(n, 2**40, np.int64),
                np.full(n, 2**64 - 1, np.uint64), np.full(n, -1, np.int8)):
        _reject(_packed({0: {"lidar_id": arr}}), wire.ARRAYS, "frames[0].lidar_id", "0..255")
    ok = wire.decode_scene(_packed({0: {"lidar_id": np.full(n, 255, np.uint16)}}), wire.ARRAYS)
    assert ok.frames[0].lidar_id.dtype == np.uint8 and ok.frames[0].lidar_id.max() == 255


def test_arrays_per_field_shapes():
    n = moving_car_scene().frames[0].num_points
    _reject(_packed({0: {"lidar": np.zeros((n, 5), np.float32)}}), wire.ARRAYS, "frames[0].lidar", "(N, 3)")
    _reject(_packed({0: {"lidar_dt": np.zeros((n, 1), np.float32)}}), wire.ARRAYS, "frames[0].lidar_dt",
            "dimension")
    _reject(_packed({0: {"pose": np.eye(3)}}), wire.ARRAYS, "frames[0].pose", "(4, 4)")
    _reject(_packed({0: {"pose": np.eye(4).reshape(16)}}), wire.ARRAYS, "frames[0].pose", "dimension")
    _reject(_packed({0: {"flow_category_indices": np.full(n, 300, np.uint16)}}), wire.ARRAYS,
            "frames[0].flow_category_indices", "0..255")
    _reject(_packed({0: {"ground_mask": np.full(n, 2, np.uint8)}}), wire.ARRAYS, "frames[0].ground_mask", "0..1")


def test_arrays_header_bounds(good_arrays):
    header, body = _split(good_arrays)
    too_big = wire.MAGIC + (wire.MAX_HEADER_BYTES + 8).to_bytes(8, "little") + b" " * 64
    _reject(too_big, wire.ARRAYS, "body.header_length", "limit", cls=FormatError)
    huge_len = wire.MAGIC + (2**64 - 1).to_bytes(8, "little") + b" " * 64
    _reject(huge_len, wire.ARRAYS, "body.header_length", cls=FormatError)
    for raw in (b"[1, 2]", b'"x"', b"null", b"\xff\xfe{}", b"{" * 5 + b"}" * 5 + b"x",
                b"[" * 100_000 + b"]" * 100_000):
        _reject(_join(None, body, raw), wire.ARRAYS, "body.header", cls=FormatError)
    _reject(_join({"frames": {"a": 1}}, body), wire.ARRAYS, "body.header.frames", cls=FormatError)
    _reject(_join({"frames": [5]}, body), wire.ARRAYS, "frames[0].arrays", cls=FormatError)
    _reject(_packed({}, kind="result"), wire.ARRAYS, "kind", "result")
    _reject(_packed({}, attrs=[1, 2]), wire.ARRAYS, "attrs", "object")
    _reject(_packed({}, scene_id={"a": 1}), wire.ARRAYS, "scene_id")
    _reject(_packed({}, scene_id="../../etc"), wire.ARRAYS, "scene_id")


@pytest.mark.parametrize("raw,needle", [
    (b"1" * 5000, "0..9223372036854775807"),  # beyond Python's int-parsing limit
    (b"1e400", "0..9223372036854775807"),
    (b"9223372036854775808", "0..9223372036854775807"),
    (b"-1", "0..9223372036854775807"),
    (b"true", "boolean"),
    (b'"abc"', "not an integer"),
    (b"[1]", "expected an integer"),
    (b"150000000000000000.5", "exact integer"),
    (b"1.5e17", "exact integer"),  # beyond 2**53: the float has lost nanoseconds
])
def test_arrays_timestamp(raw, needle):
    header, per_frame = _scene_with({})
    hdr, body = _split(wire.pack_arrays(header, per_frame))
    text = json.dumps(hdr).encode()
    old = b'"timestamp_ns": 0'
    assert old in text
    _reject(_join(None, body, text.replace(old, b'"timestamp_ns": ' + raw, 1)), wire.ARRAYS,
            "frames[0].timestamp_ns", needle)


def test_arrays_unexpected_error_names_the_encoding(good_arrays, monkeypatch):
    def boom(*_a, **_k):
        raise IndexError("index -9223372036854775807 is out of bounds")
    monkeypatch.setattr(wire, "frame_from_arrays", boom)
    err = _reject(good_arrays, wire.ARRAYS, "body", wire.ARRAYS, "IndexError", cls=FormatError)
    assert isinstance(err.__cause__, IndexError)
    monkeypatch.setattr(wire, "_period", lambda *a: (_ for _ in ()).throw(MemoryError()))
    _reject(good_arrays, wire.ARRAYS, "body", "MemoryError", cls=FormatError)


# ---------------------------------------------------------------- JSON form

def _doc(**top):
    scene = moving_car_scene(n_frames=2)
    doc = json.loads(wire.encode_scene(scene, wire.JSON))
    doc.update(top)
    return doc


def _j(doc) -> bytes:
    return json.dumps(doc).encode()


def test_json_good_round_trip():
    scene = wire.decode_scene(_j(_doc()), wire.JSON)
    assert len(scene) == 2


def test_json_deep_nesting():
    for depth in (100_000, wire.MAX_JSON_DEPTH + 1):
        _reject(b"[" * depth + b"]" * depth, wire.JSON, "body", "nests", cls=FormatError)
        _reject(b'{"frames": ' + b"[" * depth + b"]" * depth + b"}", wire.JSON, "body", "nests",
                cls=FormatError)
    # brackets inside strings neither hide nor fake nesting
    hide = b'{"scene_id": "' + b"]" * 1000 + b'", "frames": ' + b"[" * 50_000 + b"]" * 50_000 + b"}"
    _reject(hide, wire.JSON, "body", "nests", cls=FormatError)
    doc = _doc(scene_id="[[[[" * 50 + '"')
    assert wire.decode_scene(_j(doc), wire.JSON).scene_id.startswith("[[[[")


@pytest.mark.parametrize("raw,needle", [
    (b"1e400", "0..9223372036854775807"),
    (b"-1e400", "0..9223372036854775807"),
    (b"1" * 5000, "0..9223372036854775807"),
    (b"9223372036854775808", "0..9223372036854775807"),
    (b"-5", "0..9223372036854775807"),
    (b"NaN", "0..9223372036854775807"),
    (b"true", "boolean"),
    (b'"12a"', "not an integer"),
    (b"{}", "expected an integer"),
    (b"1.5", "exact integer"),
])
def test_json_timestamp(raw, needle):
    text = _j(_doc())
    old = b'"timestamp_ns": 0'
    assert old in text
    _reject(text.replace(old, b'"timestamp_ns": ' + raw, 1), wire.JSON, "frames[0].timestamp_ns", needle)


@pytest.mark.parametrize("raw", [b'"0.1"', b"true", b"[0.1]", b"NaN", b"Infinity", b"-0.1", b"0",
                                 b"1e-300", b"1e300", b"1e400", b"1" * 5000, b"null_", b"{}"])
def test_json_sensor_period(raw):
    text = _j(_doc(sensor_period_s=12345.0)).replace(b"12345.0", raw, 1)
    if raw == b"null_":  # not JSON at all
        _reject(text, wire.JSON, "body", cls=FormatError)
        return
    _reject(text, wire.JSON, "sensor_period_s", "0.01", "1 s")


@pytest.mark.parametrize("hz", ["10", True, 0.5, 1000, -10, float("nan")])
def test_json_sensor_hz(hz):
    doc = _doc()
    doc.pop("sensor_period_s")
    doc["sensor_hz"] = hz
    _reject(_j(doc), wire.JSON, "sensor_hz", "1..100 Hz")


def test_period_bounds_everywhere():
    doc = _doc()
    good = _j(doc)
    for bad in (5.0, 1e-300, float("nan"), -1.0, "0.1", True):
        _reject(good, wire.JSON, "sensor_period_s", "0.01..1 s", sensor_period_s=bad)
    # header period and rate disagreeing
    doc["sensor_hz"] = 20
    _reject(_j(doc), wire.JSON, "sensor_hz", "disagrees")
    doc.pop("sensor_period_s")
    assert wire.decode_scene(_j(doc), wire.JSON).sensor_period_s == pytest.approx(0.05)
    # a period inferred from timestamps in the wrong unit (ms instead of ns)
    doc = _doc()
    doc.pop("sensor_period_s")
    for i, fr in enumerate(doc["frames"]):
        fr["timestamp_ns"] = i * 100
        fr["key"] = str(i)
    with pytest.raises(InputError, match="sensor_period_s"):
        wire.decode_scene(_j(doc), wire.JSON)
    # the binary form applies the same bound
    _reject(_packed({}, sensor_period_s=2.0), wire.ARRAYS, "sensor_period_s", "0.01..1 s")
    _reject(_packed({}, sensor_period_s=None, sensor_hz=0.2), wire.ARRAYS, "sensor_hz", "1..100 Hz")


@pytest.mark.parametrize("raw", [b"[]", b"5", b'"x"', b"null", b"true", b"[{}]"])
def test_json_top_level_not_an_object(raw):
    _reject(raw, wire.JSON, "body", "not an object")


def test_json_not_utf8_or_not_json():
    _reject(b"\xff\xfe\x00{", wire.JSON, "body", "UTF-8", cls=FormatError)
    _reject(b'{"frames": [', wire.JSON, "body", "not valid JSON", cls=FormatError)
    _reject('{"frames": []}'.encode("utf-16"), wire.JSON, "body", cls=FormatError)


def test_json_wrong_typed_fields():
    n = len(_doc()["frames"][0]["lidar"])

    def frame0(**kw):
        doc = _doc()
        doc["frames"][0].update(kw)
        return _j(doc)

    _reject(_j(_doc(frames={"a": 1})), wire.JSON, "frames", "list")
    _reject(_j(_doc(frames=[1, 2])), wire.JSON, "frames[0]", "not an object")
    _reject(frame0(lidar="abc"), wire.JSON, "frames[0].lidar")
    _reject(frame0(lidar=5), wire.JSON, "frames[0].lidar", "(N, 3)")
    _reject(frame0(lidar={"x": 1}), wire.JSON, "frames[0].lidar")
    _reject(frame0(lidar=[[1, 2, None]] * n), wire.JSON, "frames[0].lidar", "numeric")
    _reject(frame0(lidar=[["1", "2", "3"]] * n), wire.JSON, "frames[0].lidar", "numeric")
    _reject(frame0(lidar=[[1, 2]] + [[1, 2, 3]] * (n - 1)), wire.JSON, "frames[0].lidar")
    _reject(frame0(lidar=[[2**70, 0, 0]] * n), wire.JSON, "frames[0].lidar")
    # out-of-range integers: rejected, not wrapped (uint8 300 would silently become 44)
    _reject(frame0(lidar_id=[300] * n), wire.JSON, "frames[0].lidar_id", "0..255")
    _reject(frame0(lidar_id=[1.5] * n), wire.JSON, "frames[0].lidar_id", "non-integer")
    _reject(frame0(lidar_id=[1e30] * n), wire.JSON, "frames[0].lidar_id", "0..255")
    _reject(frame0(flow_category_indices=[300] * n), wire.JSON, "frames[0].flow_category_indices", "0..255")
    _reject(frame0(flow_instance_id=[2**40] * n), wire.JSON, "frames[0].flow_instance_id", "2147483647")
    _reject(frame0(ground_mask=[7] * n), wire.JSON, "frames[0].ground_mask", "0..1")
    _reject(frame0(pose="eye"), wire.JSON, "frames[0].pose")
    _reject(frame0(pose=[[1, 0, 0, 1e300], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), wire.JSON,
            "frames[0].pose", "translation")
    _reject(frame0(key={"a": 1}), wire.JSON, "frames[0].key")
    _reject(_j(_doc(scene_id=["a"])), wire.JSON, "scene_id")
    _reject(_j(_doc(attrs="x")), wire.JSON, "attrs")
    _reject(_j(_doc(kind="result")), wire.JSON, "kind")


def test_json_unexpected_error_names_the_encoding(monkeypatch):
    monkeypatch.setattr(wire, "frame_from_arrays", lambda *a, **k: [][1])
    _reject(_j(_doc()), wire.JSON, "body", wire.JSON, "IndexError", cls=FormatError)
    monkeypatch.setattr(wire, "_loads", lambda *a: (_ for _ in ()).throw(RecursionError("deep")))
    _reject(_j(_doc()), wire.JSON, "body", "RecursionError", cls=FormatError)


def test_decode_result_bad_input_is_format_error():
    for data, enc in ((b"[1]", wire.JSON), (b'{"frames": [{}]}', wire.JSON), (b"[" * 10**5, wire.JSON),
                      (wire.MAGIC + (8).to_bytes(8, "little") + b"{}      ", wire.ARRAYS)):
        with pytest.raises(FormatError):
            wire.decode_result(data, enc)


# ---------------------------------------------------------------- coordinates

@pytest.mark.parametrize("value,needle", [
    (1e30, "beyond ±2000 m"), (3000.0, "beyond ±2000 m"), (-2000.5, "beyond ±2000 m"),
    (np.inf, "NaN/Inf"), (np.nan, "NaN/Inf"),
])
def test_frame_build_bounds_coordinates(value, needle):
    pts = np.zeros((4, 3))
    pts[2, 2] = value
    with pytest.raises(InputError, match=r"f\[0\]\.lidar") as ei:
        Frame.build(prefix="f[0].", timestamp_ns=0, points=pts, lidar_dt_s=np.zeros(4), world_T_ego=np.eye(4))
    assert needle in str(ei.value) and "row 2" in str(ei.value) and ei.value.fix
    Frame.build(timestamp_ns=0, points=np.full((4, 3), MAX_COORD_M), lidar_dt_s=np.zeros(4),
                world_T_ego=np.eye(4))


def test_frame_build_other_fields():
    base = dict(timestamp_ns=0, points=np.zeros((3, 3)), lidar_dt_s=np.zeros(3), world_T_ego=np.eye(4))
    from himo_lib.types import FrameGT

    gt = FrameGT(flow=np.zeros((3, 3)), flow_is_valid=np.ones(3, bool), instance_id=np.zeros(3),
                 category=np.zeros(3), undistorted=np.full((3, 3), np.nan))
    with pytest.raises(InputError, match="undistorted.*NaN"):
        Frame.build(**base, gt=gt)
    with pytest.raises(InputError, match="lidar_id.*0..255"):
        Frame.build(**{**base, "lidar_id": np.full(3, 1e30)})
    with pytest.raises(InputError, match="intensity.*NaN"):
        Frame.build(**{**base, "intensity": np.full(3, np.nan)})
    with pytest.raises(InputError, match="timestamp_ns"):
        Frame.build(**{**base, "timestamp_ns": float("inf")})
    with pytest.raises(InputError, match="key"):
        Frame.build(**{**base, "key": "a/b"})
    with pytest.raises(InputError, match="sensor_period_s"):
        Scene(frames=(Frame.build(**base),), sensor_period_s="0.1")


def _peak_mb(fn) -> tuple[float, object]:
    tracemalloc.start()
    try:
        out = fn()
        return tracemalloc.get_traced_memory()[1] / 1e6, out
    finally:
        tracemalloc.stop()


def _rigid_all(scene: Scene, n_normal: list[int]):
    est = build_estimator("rigid")
    res = [est.estimate(window(scene, i)) for i in range(len(scene))]
    return [(r.residual_flow[:n], r.dynamic[:n]) for r, n in zip(res, n_normal)]


def _with_outliers(scene: Scene, extra: list[np.ndarray]) -> Scene:
    """Append outlier points (bypassing Frame.build: estimators must bound their own memory)."""
    frames = []
    for f, e in zip(scene.frames, extra):
        m = len(e)
        frames.append(f.with_(points=np.r_[f.points, e].astype(np.float32),
                              lidar_dt_s=np.r_[f.lidar_dt_s, np.zeros(m, np.float32)],
                              lidar_id=np.r_[f.lidar_id, np.ones(m, np.uint8)],
                              ground_mask=np.r_[f.ground_mask, np.zeros(m, bool)], gt=None))
    return Scene(frames=tuple(frames), sensor_period_s=scene.sensor_period_s)


@pytest.mark.parametrize("case", ["z3000", "spread1900", "z1e30"])
def test_rigid_memory_bounded_and_result_unchanged(case):
    scene = rigid_object_scene()
    n = [f.num_points for f in scene.frames]
    rng = np.random.default_rng(0)
    if case == "z3000":  # one point 3 km up (1.86 GB in the dense voxel grid)
        extra = [np.array([[5.0, 5.0, 3000.0]])] * 3
    elif case == "z1e30":  # IndexError: index -9223372036854775807 in the dense grid
        extra = [np.array([[5.0, 5.0, 1e30], [1e30, 0.0, 0.0]])] * 3
    else:  # 2,000 far returns spread over ±1,900 m (all > 200 m away in xy)
        extra = []
        for _ in range(3):
            e = rng.uniform(-1900, 1900, (4000, 3))
            extra.append(e[np.hypot(e[:, 0], e[:, 1]) > 200][:2000])
    baseline = _rigid_all(scene, n)
    assert any(d.any() for _, d in baseline), "the box must be found moving"
    peak, got = _peak_mb(lambda: _rigid_all(_with_outliers(scene, extra), n))
    assert peak < 300, f"rigid peaked at {peak:.0f} MB"
    for (fa, da), (fb, db) in zip(baseline, got):
        np.testing.assert_array_equal(fa, fb)
        np.testing.assert_array_equal(da, db)


def test_voxel_components_sparse_matches_dense_and_is_bounded():
    from scipy import ndimage

    rng = np.random.default_rng(1)
    for _ in range(30):
        pts = rng.uniform(-3, 3, (rng.integers(1, 300), 3)) * rng.uniform(0.5, 3, 3)
        ijk = np.floor(pts / 0.6).astype(np.int64)
        ijk -= ijk.min(axis=0)
        grid = np.zeros(tuple(ijk.max(axis=0) + 1), bool)
        grid[tuple(ijk.T)] = True
        dense, _ = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
        np.testing.assert_array_equal(voxel_components(pts, 0.6), dense[tuple(ijk.T)])
    # the voxel extent no longer matters: ±1,900 m in all axes, 3 km up, 1e30
    pts = np.r_[rng.uniform(-1900, 1900, (5000, 3)), [[0, 0, 3000.0], [1e30, -1e30, 1e30]]]
    peak, labels = _peak_mb(lambda: voxel_components(pts, 0.6))
    assert peak < 50 and labels.shape == (5002,) and labels.min() == 1


def test_ground_grid_bounded_memory():
    scene = moving_car_scene()
    f = scene.frames[0]
    base = ground_mask_grid(f.points)
    rng = np.random.default_rng(2)
    far = rng.uniform(-1900, 1900, (3000, 3))
    far = far[np.hypot(far[:, 0], far[:, 1]) > 200]
    pts = np.r_[f.points, far, [[1e30, 0, 0], [0, 0, 3000.0 + 1e30]]]
    peak, got = _peak_mb(lambda: ground_mask_grid(pts))
    assert peak < 300
    np.testing.assert_array_equal(got[: f.num_points], base)
    assert not got[f.num_points:f.num_points + len(far)].any()  # beyond max_range_m: never ground
