"""Scenes and results as bytes: the encodings the REST API, the job store and the gRPC stream share.

Three encodings, chosen by content type (:data:`CONTENT_TYPES`):

* ``application/x-hdf5`` — an OpenSceneFlow HDF5 file (:mod:`himo_lib.io.h5`). Results are the
  input file byte for byte with ``lidar_undistorted`` / ``comp_dis`` / ``flow_est`` /
  ``dynamic_est`` added per frame (the CLI's result file), and the CDE/MPE report, when there is
  one, as the JSON root attribute ``himo_report``.
* ``application/vnd.himo.arrays`` — the compact binary form (service-notes §2: raw little-endian
  buffers decode for free; JSON costs 100× more)::

      b"HIMOARR1" | u64 LE header length | header (UTF-8 JSON) | zero padding to 8 | buffers

  The header is ``{"kind": "scene"|"result", "sensor_period_s", "scene_id", "attrs", "report",
  "frames": [{"key", "timestamp_ns", "arrays": {name: {"dtype", "shape", "offset", "nbytes"}}}]}``;
  ``offset`` counts from the start of the buffer section. Array names are the HDF5 dataset names
  (``lidar`` (N,3|4) <f4, ``lidar_dt`` (N,) <f4, ``lidar_id`` (N,) u1, ``pose`` (4,4) <f8, …).
  Only plain numeric dtypes are accepted (no object arrays, no pickle).
* ``application/json`` — for small requests and examples: ``{"sensor_hz" | "sensor_period_s",
  "scene_id", "frames": [{"timestamp_ns", "key", "lidar": [[x,y,z],…], "lidar_dt": […],
  "lidar_id": […], "pose": [[…]×4], …}]}``; results use the same shape with result arrays.

Every decoder validates through :meth:`Frame.build`, so bad input raises :class:`InputError`
naming the field (``frames[2].lidar_dt`` …) and never yields a half-built scene.

Untrusted input is bounded before it is used: the binary header is a JSON object of at most
:data:`MAX_HEADER_BYTES`; JSON nests at most :data:`MAX_JSON_DEPTH` levels (pre-scanned, so a
100,000-deep body is refused without recursion); array descriptions are checked with Python-int
arithmetic (no int64 wrap-around), per-name dtype kinds and dimensions; **big-endian dtypes are
refused** (the format is little-endian; :func:`pack_arrays` converts); periods/rates lie in
:data:`SENSOR_PERIOD_RANGE_S`; timestamps are int64 ≥ 0. Anything unforeseen raised while
decoding the binary or JSON form becomes a :class:`FormatError` on ``body`` naming the encoding.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import tempfile
from typing import Any, Mapping, Optional

import numpy as np

from ..errors import FormatError, HimoError, InputError
from ..types import SENSOR_PERIOD_RANGE_S, Frame, FrameGT, FrameResult, Scene, SceneResult, _key, _timestamp

__all__ = ["HDF5", "ARRAYS", "JSON", "CONTENT_TYPES", "encoding_for", "decode_scene",
           "encode_scene", "encode_result", "decode_result", "result_from_bytes", "transcode_result",
           "pack_arrays", "unpack_arrays", "STORED_RESULT", "encode_stored_result",
           "frame_from_arrays", "frame_arrays", "result_frame_arrays", "MAGIC"]

HDF5 = "application/x-hdf5"
ARRAYS = "application/vnd.himo.arrays"
JSON = "application/json"
CONTENT_TYPES = (HDF5, ARRAYS, JSON)
#: The service's internal form of a result served in its input's encoding, HDF5 or binary arrays
#: (never a request's or a response's Content-Type): the binary container of :func:`encode_result` **without**
#: ``lidar_undistorted`` — it is ``float32(points) + comp_dis`` exactly (what
#: :func:`himo_lib.compensation.compensate_points` returns), so it is recomputed from the input
#: when the file is written — and LZ4-framed (flow and displacement are zero on static points)::
#:
#:     b"HIMORSZ1" | u64 LE length of the container | LZ4 frame of the container
#:
#: 5 frames × 117k points: 21.6 MB of arrays → 0.34 MB stored (measured; docs/RESULTS.md): the
#: durable (fsync'd) write and the read at download shrink by as much.
STORED_RESULT = "application/x-himo-result+lz4"
STORED_MAGIC = b"HIMORSZ1"
_ALIASES = {"application/x-hdf": HDF5, "application/hdf5": HDF5, "application/octet-stream": ARRAYS,
            "application/vnd.himo.arrays+octet-stream": ARRAYS}
MAGIC = b"HIMOARR1"
_ALLOWED_KINDS = set("biuf")  # bool, int, uint, float: never object / void / str

# SENSOR_PERIOD_RANGE_S (himo_lib.types, 0.01..1 s, i.e. 1..100 Hz): real spinning and solid-state
# LiDARs run at 5–20 Hz (AV2 10 Hz, Ouster 10/20 Hz); the REST API caps ``sensor_hz`` at 100.
# Every period/rate this module reads (header ``sensor_period_s`` / ``sensor_hz``, the caller's
# override, the one inferred from the timestamps) must lie in this range.
#: Largest binary header (JSON), bytes. A frame's array table is ~1.5 KB, so 16 MiB describes
#: ~10,000 frames — far more than one request carries.
MAX_HEADER_BYTES = 16 << 20
#: Deepest JSON nesting accepted (bodies and binary headers). A scene needs 5 levels
#: (``{"frames": [{"lidar": [[x, y, z]]}]}``); 32 leaves room for nested ``attrs`` and stays far
#: below the parser's recursion limit (100,000 levels raised RecursionError).
MAX_JSON_DEPTH = 32
#: Longest ``scene_id``, characters.
MAX_SCENE_ID_LENGTH = 256
#: dtype kinds accepted per known array name in the binary form (others: any of "biuf");
#: floats are at most 8 bytes (no float128), multi-byte dtypes little-endian.
_FIELD_KINDS = {"lidar": "f", "points": "f", "lidar_dt": "f", "pose": "f", "ego_motion": "f",
                "flow": "f", "gt_undistorted": "f", "intensity": "fiu", "lidar_id": "iu",
                "ground_mask": "biu", "flow_is_valid": "biu", "flow_instance_id": "iu",
                "flow_category_indices": "iu", "lidar_undistorted": "f", "comp_dis": "f",
                "flow_est": "f", "dynamic_est": "biu"}
#: Dimensions per known array name (others: 1..4).
_FIELD_NDIM = {"lidar": (2,), "points": (2,), "lidar_dt": (1,), "pose": (2,), "ego_motion": (2,),
               "flow": (2,), "gt_undistorted": (2,), "intensity": (1,), "lidar_id": (1,),
               "ground_mask": (1,), "flow_is_valid": (1,), "flow_instance_id": (1,),
               "flow_category_indices": (1,), "lidar_undistorted": (2,), "comp_dis": (2,),
               "flow_est": (2,), "dynamic_est": (1,)}
_DTYPE_RE = re.compile(r"[<>|=]?[biuf][1248]")


def encoding_for(content_type: Optional[str]) -> str:
    """Canonical encoding for a Content-Type header value (parameters ignored)."""
    ct = (content_type or "").split(";")[0].strip().lower()
    ct = _ALIASES.get(ct, ct)
    if ct not in CONTENT_TYPES:
        raise InputError("Content-Type", f"'{content_type}' is not a supported scene encoding",
                         f"send one of {', '.join(CONTENT_TYPES)}")
    return ct


# ---------------------------------------------------------------- bounded JSON

_JSON_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.S)
_DEPTH_CHUNK = 1 << 20


def _json_depth(raw: bytes) -> int:
    """Deepest ``[``/``{`` nesting of UTF-8 JSON text, outside strings (a cheap pre-scan: one regex
    pass and a chunked numpy prefix sum, a few MB of memory whatever the input)."""
    structural = _JSON_STRING.sub(b'""', raw)
    a = np.frombuffer(structural, np.uint8)
    depth, deepest = 0, 0
    for s in range(0, a.size, _DEPTH_CHUNK):
        c = a[s:s + _DEPTH_CHUNK]
        d = ((c == 91) | (c == 123)).astype(np.int32) - ((c == 93) | (c == 125))
        cs = np.cumsum(d)
        deepest = max(deepest, depth + int(cs.max()))
        depth += int(cs[-1])
    return deepest


def _parse_int(text: str):
    # Python refuses to convert integers of more than 4300 digits (ValueError from json.loads);
    # integers this long are out of range for every field, so keep them as ±inf floats and let the
    # field's own check name it (e.g. timestamp_ns "is outside 0..2**63-1")
    return int(text) if len(text) <= 30 else float(text)


def _loads(raw: bytes | memoryview, field: str):
    """Parse UTF-8 JSON with bounded nesting; every failure is a :class:`FormatError` on ``field``."""
    raw = bytes(raw)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FormatError(field, f"is not UTF-8 text ({exc})", "send JSON encoded as UTF-8") from exc
    depth = _json_depth(raw)
    if depth > MAX_JSON_DEPTH:
        raise FormatError(field, f"nests {depth} levels deep (at most {MAX_JSON_DEPTH})",
                          'send the documented shape {"frames": [{"lidar": [[x, y, z], …], …}]}')
    try:
        return json.loads(text, parse_int=_parse_int)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError is a ValueError
        raise FormatError(field, f"is not valid JSON ({str(exc)[:200]})", "send valid JSON") from exc


def _real(v, field: str, lo: float, hi: float, unit: str, fix: str) -> float:
    """A JSON number (not bool, not a string) in [lo, hi]."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise InputError(field, f"{str(v)[:40]!r} ({type(v).__name__}) is not a number", fix)
    try:
        x = float(v)
    except OverflowError:
        x = math.inf
    if not (math.isfinite(x) and lo <= x <= hi):
        raise InputError(field, f"{v!r} is outside {lo:g}..{hi:g} {unit}", fix)
    return x


# ---------------------------------------------------------------- the binary container

def pack_arrays(header: dict, arrays: list[dict[str, np.ndarray]]) -> bytes:
    """Pack ``header`` (its ``frames`` list gets the array table) and per-frame arrays."""
    return b"".join(pack_arrays_parts(header, arrays))


def pack_arrays_parts(header: dict, arrays: list[dict[str, np.ndarray]]) -> list:
    """:func:`pack_arrays` as the list of its buffers (the arrays' own memory, not copies), for
    a writer that sends them on as they are (``os.writev``); ``b"".join`` of it is the payload.
    One copy of the arrays in all (the old ``tobytes`` + pad + join made up to three: ~25 ms of a
    30 MB scene)."""
    frames_meta = header.setdefault("frames", [{} for _ in arrays])
    bufs, offset = [], 0
    for meta, arrs in zip(frames_meta, arrays):
        table = {}
        for name, arr in arrs.items():
            a = np.ascontiguousarray(arr)
            if a.dtype.byteorder == ">":
                a = a.astype(a.dtype.newbyteorder("<"))
            raw = memoryview(a.reshape(-1).view(np.uint8)) if a.size else b""
            table[name] = {"dtype": a.dtype.str, "shape": list(a.shape), "offset": offset,
                           "nbytes": len(raw)}
            pad = (-len(raw)) % 8
            bufs.append(raw)
            if pad:
                bufs.append(b"\0" * pad)
            offset += len(raw) + pad
        meta["arrays"] = table
    head = json.dumps(header, separators=(",", ":")).encode()
    head += b" " * ((-(len(MAGIC) + 8 + len(head))) % 8)
    return [MAGIC, len(head).to_bytes(8, "little"), head, *bufs]


def unpack_arrays(data: bytes | memoryview, *, check_names: bool = True) -> tuple[dict, list[dict[str, np.ndarray]]]:
    """Inverse of :func:`pack_arrays`; arrays are read-only views into ``data``.

    Everything the header says is checked before it is used: the header is a JSON object of at
    most :data:`MAX_HEADER_BYTES`; every array has a little-endian numeric dtype of the kind its
    name needs (big-endian dtypes are refused, not converted: the format is little-endian by
    definition and decodes without a copy), a shape of non-negative ints whose product (Python
    ints, no int64 wrap-around) × itemsize equals ``nbytes``, and bytes inside the payload.
    """
    mv = memoryview(data).cast("B") if not isinstance(data, (bytes, bytearray)) else memoryview(data)
    if len(mv) < 16 or bytes(mv[:8]) != MAGIC:
        raise FormatError("body", f"is not a {ARRAYS} payload (missing the {MAGIC!r} magic)",
                          "encode with himo_lib.io.wire.encode_scene(scene, ARRAYS)")
    hlen = int.from_bytes(mv[8:16], "little")
    if hlen > MAX_HEADER_BYTES:
        raise FormatError("body.header_length", f"{hlen} bytes exceeds the {MAX_HEADER_BYTES}-byte "
                          "header limit", "send fewer frames per request")
    if hlen > len(mv) - 16:
        raise FormatError("body.header_length", f"{hlen} bytes exceeds the payload",
                          "the payload is truncated or corrupt")
    header = _loads(mv[16:16 + hlen], "body.header")
    if not isinstance(header, dict):
        raise FormatError("body.header", f"is a JSON {type(header).__name__}, not an object",
                          "encode with himo_lib.io.wire.encode_scene(scene, ARRAYS)")
    if not isinstance(header.get("frames"), list):
        raise FormatError("body.header.frames", "must be a list of frame descriptions",
                          "encode with himo_lib.io.wire.encode_scene(scene, ARRAYS)")
    base = 16 + hlen
    body = mv[base:]
    out = []
    for i, meta in enumerate(header["frames"]):
        table = meta.get("arrays") if isinstance(meta, dict) else None
        if not isinstance(table, dict):
            raise FormatError(f"frames[{i}].arrays", "is missing", "describe each array of the frame")
        arrs = {}
        for name, d in table.items():
            arrs[name] = _array_view(body, f"frames[{i}].{name}", name, d, check_name=check_names)
        out.append(arrs)
    return header, out


def _array_view(body: memoryview, field: str, name: str, d, check_name: bool = True) -> np.ndarray:
    """The array ``name`` described by ``d`` (dtype, shape, offset, nbytes) as a view of ``body``;
    ``check_name=False``: any numeric kind and any number of dimensions (0–4), whatever the name
    (the decode sandbox's arrays as libhdf5 read them, validated by the frame model after)."""
    fix = "give dtype (e.g. \"<f4\"), shape (list of ints), offset and nbytes (ints)"
    if not isinstance(d, dict) or not {"dtype", "shape", "offset", "nbytes"} <= set(d):
        raise FormatError(field, "has a bad array description (needs dtype, shape, offset, nbytes)", fix)
    spec, shape, off, nb = d["dtype"], d["shape"], d["offset"], d["nbytes"]
    if not isinstance(spec, str) or not _DTYPE_RE.fullmatch(spec):
        raise InputError(field, f"dtype {str(spec)[:40]!r} is not allowed",
                         "use a little-endian numeric dtype such as <f4, <f8, |u1, |b1, <i4")
    dt = np.dtype(spec)
    if dt.byteorder == ">" or (dt.byteorder == "=" and not np.little_endian):
        raise InputError(field, f"dtype {spec!r} is big-endian",
                         f"send little-endian data ({dt.newbyteorder('<').str}); pack_arrays converts")
    kinds = _FIELD_KINDS.get(name, "biuf") if check_name else "biuf"
    if dt.kind not in kinds:
        names = {"b": "bool", "i": "int", "u": "uint", "f": "float"}
        raise InputError(field, f"dtype {spec!r} ({names[dt.kind]}) is not allowed for {name}",
                         f"send {name} as {' or '.join(names[k] for k in kinds)}")
    ndims = _FIELD_NDIM.get(name, (1, 2, 3, 4)) if check_name else (0, 1, 2, 3, 4)
    if not isinstance(shape, list) or len(shape) not in ndims:
        raise InputError(field, f"shape {str(shape)[:60]} has the wrong number of dimensions",
                         f"{name} needs {' or '.join(map(str, ndims))} dimension(s)")
    if not all(isinstance(x, int) and not isinstance(x, bool) and 0 <= x for x in shape):
        raise InputError(field, f"shape {str(shape)[:60]} must be non-negative integers", fix)
    for v, what in ((off, "offset"), (nb, "nbytes")):
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            raise InputError(field, f"{what} {str(v)[:40]} must be a non-negative integer", fix)
    count = math.prod(shape)  # Python ints: cannot wrap
    want = count * dt.itemsize
    if nb != want:
        raise InputError(field, f"declares {nb} bytes but shape {shape} of {dt.str} needs {want}",
                         "make nbytes = prod(shape) × itemsize")
    if off + nb > len(body):
        raise FormatError(field, f"bytes [{off}, {off + nb}) lie outside the {len(body)}-byte payload",
                          "the payload is truncated")
    if count == 0:
        return np.zeros(shape, dt)
    return np.frombuffer(body, dtype=dt, count=count, offset=off).reshape(shape)


# ---------------------------------------------------------------- frames <-> named arrays

def frame_arrays(frame: Frame) -> dict[str, np.ndarray]:
    """A frame as HDF5-named arrays (the inverse of :func:`frame_from_arrays`)."""
    a = {"lidar": frame.points, "lidar_dt": frame.lidar_dt_s, "lidar_id": frame.lidar_id,
         "pose": frame.world_T_ego}
    if frame.intensity is not None:
        a["intensity"] = frame.intensity
    if frame.ground_mask is not None:
        a["ground_mask"] = frame.ground_mask
    if frame.ego_next_T_ego is not None:
        a["ego_motion"] = frame.ego_next_T_ego
    gt = frame.gt
    if gt is not None:
        if gt.flow is not None:
            a["flow"] = gt.flow
        a["flow_is_valid"] = gt.flow_is_valid
        a["flow_instance_id"] = gt.instance_id
        a["flow_category_indices"] = gt.category
        if gt.undistorted is not None:
            a["gt_undistorted"] = gt.undistorted
    return a


def frame_from_arrays(index: int, meta: Mapping[str, Any], arrs: Mapping[str, Any]) -> Frame:
    """Build (and validate) frame ``index`` from its description and HDF5-named arrays."""
    prefix = f"frames[{index}]."
    if "lidar" not in arrs and "points" in arrs:
        arrs = {**arrs, "lidar": arrs["points"]}
    for name in ("lidar", "lidar_dt", "pose"):
        if arrs.get(name) is None:
            raise InputError(prefix + name, "is missing", "every frame needs lidar, lidar_dt and pose")
    ts = _timestamp(prefix + "timestamp_ns", meta.get("timestamp_ns"))
    lidar = np.asarray(arrs["lidar"])
    if lidar.ndim != 2 or lidar.shape[1] not in (3, 4):
        raise InputError(prefix + "lidar", f"has shape {lidar.shape}; expected (N, 3) or (N, 4)",
                         "send one row [x, y, z] or [x, y, z, intensity] per point")
    intensity = arrs.get("intensity")
    if lidar.shape[1] == 4:
        intensity, lidar = lidar[:, 3], lidar[:, :3]
    gt = None
    if arrs.get("flow") is not None or arrs.get("flow_category_indices") is not None:
        n = len(lidar)
        gt = FrameGT(flow=arrs.get("flow"),
                     flow_is_valid=arrs.get("flow_is_valid", np.ones(n, bool)),
                     instance_id=arrs.get("flow_instance_id", np.zeros(n, np.int32)),
                     category=arrs.get("flow_category_indices", np.zeros(n, np.uint8)),
                     undistorted=arrs.get("gt_undistorted"))
    key = meta.get("key")
    key = str(ts) if key is None or key == "" else _key(prefix + "key", key)
    return Frame.build(prefix=prefix, timestamp_ns=ts, key=key,
                       points=lidar, lidar_dt_s=arrs["lidar_dt"], lidar_id=arrs.get("lidar_id"),
                       world_T_ego=arrs["pose"], intensity=intensity,
                       ground_mask=arrs.get("ground_mask"), ego_next_T_ego=arrs.get("ego_motion"),
                       gt=gt)


_PERIOD_FIX = (f"give the LiDAR rotation period in {SENSOR_PERIOD_RANGE_S[0]:g}..{SENSOR_PERIOD_RANGE_S[1]:g} s "
               f"as a number (sensor_period_s: 0.1), or the rate in {1 / SENSOR_PERIOD_RANGE_S[1]:g}.."
               f"{1 / SENSOR_PERIOD_RANGE_S[0]:g} Hz (sensor_hz: 10)")


def _check_period(v, field: str) -> float:
    lo, hi = SENSOR_PERIOD_RANGE_S
    return _real(v, field, lo, hi, "s", _PERIOD_FIX)


def _period(header: Mapping[str, Any], override: Optional[float]) -> Optional[float]:
    """The sensor period: the caller's override, else the header's ``sensor_period_s`` or
    ``sensor_hz`` (they must agree within 1 % when both are given), all in
    :data:`SENSOR_PERIOD_RANGE_S`."""
    period = hz = None  # the body's values are validated even when the caller overrides them
    if header.get("sensor_period_s") is not None:
        period = _check_period(header["sensor_period_s"], "sensor_period_s")
    if header.get("sensor_hz") is not None:
        lo, hi = SENSOR_PERIOD_RANGE_S
        hz = _real(header["sensor_hz"], "sensor_hz", 1.0 / hi, 1.0 / lo, "Hz", _PERIOD_FIX)
    if period is not None and hz is not None and abs(period * hz - 1.0) > 0.01:
        raise InputError("sensor_hz", f"{hz:g} Hz disagrees with sensor_period_s {period:g} s",
                         "give only one of sensor_hz and sensor_period_s")
    if override is not None:
        return _check_period(override, "sensor_period_s")
    if period is not None:
        return period
    return None if hz is None else 1.0 / hz


def _scene(frames: list[Frame], header: Mapping[str, Any], period: Optional[float]) -> Scene:
    if not frames:
        raise InputError("frames", "is empty", "send at least two consecutive sweeps")
    if period is None:
        from .h5 import infer_sensor_period

        period = infer_sensor_period(f.timestamp_ns for f in frames)
        if period is not None:
            lo, hi = SENSOR_PERIOD_RANGE_S
            if not lo <= period <= hi:
                raise InputError("sensor_period_s", f"inferred {period:g} s from the frame timestamps, "
                                 f"outside {lo:g}..{hi:g} s", "give sensor_hz (e.g. ?sensor_hz=10), or "
                                 "check timestamp_ns is in nanoseconds")
    if period is None:
        raise InputError("sensor_period_s", "cannot be inferred from the frame timestamps",
                         "give sensor_hz (e.g. ?sensor_hz=10)")
    attrs = header.get("attrs")
    if attrs is None:
        attrs = {}
    if not isinstance(attrs, dict):
        raise InputError("attrs", f"is a {type(attrs).__name__}, not an object",
                         'send attrs as a JSON object ({"rig": "av2"}) or leave it out')
    return Scene(frames=tuple(frames), sensor_period_s=float(period),
                 scene_id=_scene_id(header.get("scene_id")), attrs=dict(attrs))


def _scene_id(v) -> str:
    if v is None or v == "":
        return "scene"
    fix = f"use 1..{MAX_SCENE_ID_LENGTH} printable characters without '/' or '\\'"
    if isinstance(v, int) and not isinstance(v, bool):
        v = str(v)
    if not isinstance(v, str):
        raise InputError("scene_id", f"is a {type(v).__name__}, not a string", fix)
    if len(v) > MAX_SCENE_ID_LENGTH or not v.isprintable() or "/" in v or "\\" in v \
            or v in (".", ".."):
        raise InputError("scene_id", f"{v[:40]!r} is too long or has '/', '\\' or control characters", fix)
    return v


# ---------------------------------------------------------------- scenes

def decode_scene(data: bytes, encoding: str, *, sensor_period_s: Optional[float] = None,
                 scene_id: Optional[str] = None, layout: Optional[dict] = None) -> Scene:
    """Decode and validate a scene sent in ``encoding`` (one of :data:`CONTENT_TYPES`).

    ``layout``: for an HDF5 file the decode sandbox has already checked, where its datasets lie
    (:func:`unpack_layout`, every dataset located): the frames are views of ``data``, validated
    as usual, and libhdf5 is not called (a worker decoding an upload the API accepted)."""
    encoding = encoding_for(encoding)
    if not data:
        raise InputError("body", "is empty", "send a scene in the request body")
    if encoding == HDF5 and layout is not None:
        scene = located_scene(data, layout, sensor_period_s=sensor_period_s)
    elif encoding == HDF5:
        scene = _decode_hdf5(data, sensor_period_s)
    else:
        try:
            if encoding == ARRAYS:
                scene = _decode_arrays(data, sensor_period_s)
            else:
                scene = _decode_json(data, sensor_period_s)
        except HimoError:
            raise
        except Exception as exc:  # a case no check above foresaw: still the caller's bad input
            raise FormatError("body", f"could not be decoded as {encoding} "
                              f"({type(exc).__name__}: {str(exc)[:200]})",
                              f"send a scene encoded as documented in himo_lib.io.wire for {encoding} "
                              "(himo_lib.io.wire.encode_scene writes one)") from exc
    if scene_id:
        scene = Scene(frames=scene.frames, sensor_period_s=scene.sensor_period_s, scene_id=scene_id,
                      attrs=scene.attrs)
    return scene


def _decode_hdf5(data, sensor_period_s: Optional[float]) -> Scene:
    """An HDF5 upload (bytes or a buffer) read in memory through h5py's file-object driver: no
    temporary file (writing one cost ~15 ms of a 65 ms decode of a 30 MB scene, measured)."""
    return _decode_hdf5_fileobj(io.BytesIO(data), len(data), sensor_period_s)


def decode_hdf5_file(fobj, size: int, *, sensor_period_s: Optional[float] = None) -> Scene:
    """An uploaded HDF5 scene held in an open binary file object of ``size`` bytes (the decode
    sandbox's memory file): decoded and validated exactly as :func:`decode_scene` decodes the
    same bytes, errors naming ``body``."""
    return _decode_hdf5_fileobj(fobj, size, sensor_period_s)


def _decode_hdf5_fileobj(fobj, size: int, sensor_period_s: Optional[float]) -> Scene:
    from .h5 import read_scene_fileobj

    pos = fobj.tell()
    if fobj.read(8) != b"\x89HDF\r\n\x1a\n":
        raise FormatError("body", "is not an HDF5 file (bad signature)",
                          "send an OpenSceneFlow .h5 scene; check the upload is complete")
    fobj.seek(pos)
    try:
        scene = read_scene_fileobj(fobj, size, label="upload", sensor_period_s=sensor_period_s)
    except FormatError as exc:
        raise FormatError("body", exc.problem, exc.fix) from exc
    attrs = dict(scene.attrs)
    attrs.pop("source", None)
    return Scene(frames=scene.frames, sensor_period_s=scene.sensor_period_s,
                 scene_id=str(attrs.get("scene_id") or "upload"), attrs=attrs)


def hdf5_layout_parts(fobj, size: int) -> list:
    """The decode sandbox's answer for an HDF5 upload in the open file ``fobj``: the file checked
    as :func:`decode_hdf5_file` checks it, and the place of each dataset in it
    (:func:`himo_lib.io.h5.scene_layout_fileobj`), as :data:`ARRAYS` buffers (``kind`` "layout";
    the few datasets whose bytes are not their values travel as arrays). The parent builds the
    scene from its own copy of the upload with :func:`decode_hdf5_layout`."""
    from .h5 import scene_layout_fileobj

    pos = fobj.tell()
    if fobj.read(8) != b"\x89HDF\r\n\x1a\n":
        raise FormatError("body", "is not an HDF5 file (bad signature)",
                          "send an OpenSceneFlow .h5 scene; check the upload is complete")
    fobj.seek(pos)
    try:
        layout, inline = scene_layout_fileobj(fobj, size, label="upload")
    except FormatError as exc:
        raise FormatError("body", exc.problem, exc.fix) from exc
    return pack_arrays_parts({"kind": "layout", **layout}, inline)


def decode_hdf5_layout(data, payload, *, sensor_period_s: Optional[float] = None) -> Scene:
    """The scene of HDF5 upload ``data`` from the sandbox's layout ``payload``
    (:func:`hdf5_layout_parts`): equal, frame for frame and error for error, to
    :func:`decode_scene` of ``data`` (tests), its arrays read-only views of ``data`` where the
    file holds them plainly. ``payload`` is checked before use, like any :data:`ARRAYS` payload."""
    return located_scene(data, *unpack_layout(payload), sensor_period_s=sensor_period_s)


def unpack_layout(payload) -> tuple[dict, list[dict[str, np.ndarray]]]:
    """The sandbox's layout payload as ``(layout, inline arrays per frame)``; when no frame has
    inline arrays the layout alone rebuilds the scene (:func:`decode_scene` ``layout=``)."""
    header, inline = unpack_arrays(payload, check_names=False)
    if header.get("kind") != "layout":
        raise FormatError("body", "could not be decoded (the decoder did not describe the file)",
                          "send the file again; report it if it persists")
    for meta in header["frames"]:
        if isinstance(meta, dict):
            meta.pop("arrays", None)  # the inline arrays' table: used, no longer needed
    return header, inline


def located_scene(data, layout: dict, inline: Optional[list] = None, *,
                  sensor_period_s: Optional[float] = None) -> Scene:
    """The scene of HDF5 file ``data`` whose datasets ``layout`` locates (:func:`unpack_layout`),
    ``inline`` the values of those it does not locate (None: there are none)."""
    from .h5 import scene_from_layout

    frames = layout.get("frames") if isinstance(layout, dict) else None
    if inline is None:
        inline = [{} for _ in frames] if isinstance(frames, list) else []
    try:
        scene = scene_from_layout(data, layout, inline, label="upload", sensor_period_s=sensor_period_s)
    except FormatError as exc:
        raise FormatError("body", exc.problem, exc.fix) from exc
    attrs = dict(scene.attrs)
    attrs.pop("source", None)
    return Scene(frames=scene.frames, sensor_period_s=scene.sensor_period_s,
                 scene_id=str(attrs.get("scene_id") or "upload"), attrs=attrs)


def _check_kind(header: Mapping[str, Any]) -> None:
    kind = header.get("kind")
    if kind is not None and kind != "scene":
        raise InputError("kind", f"is {str(kind)[:40]!r}; a scene is expected",
                         'send a scene ("kind": "scene" or no kind), not a result')


def _decode_arrays(data: bytes, sensor_period_s: Optional[float]) -> Scene:
    header, arrays = unpack_arrays(data)
    _check_kind(header)
    period = _period(header, sensor_period_s)
    frames = [frame_from_arrays(i, m, a) for i, (m, a) in enumerate(zip(header["frames"], arrays))]
    return _scene(frames, header, period)


_JSON_FIX = 'send {"sensor_hz": 10, "frames": [{"timestamp_ns": …, "lidar": [[x,y,z],…], …}]}'
_JSON_ARRAYS = ("lidar", "points", "lidar_dt", "lidar_id", "pose", "intensity", "ground_mask",
                "ego_motion", "flow", "flow_is_valid", "flow_instance_id", "flow_category_indices",
                "gt_undistorted")


def _decode_json(data: bytes, sensor_period_s: Optional[float]) -> Scene:
    doc = _loads(data, "body")
    if not isinstance(doc, dict):
        raise InputError("body", f"is a JSON {type(doc).__name__}, not an object", _JSON_FIX)
    if not isinstance(doc.get("frames"), list):
        raise InputError("frames", "must be a list of frames", _JSON_FIX)
    _check_kind(doc)
    period = _period(doc, sensor_period_s)
    frames = []
    for i, fr in enumerate(doc["frames"]):
        if not isinstance(fr, dict):
            raise InputError(f"frames[{i}]", f"is a JSON {type(fr).__name__}, not an object", _JSON_FIX)
        arrs = {}
        for name in _JSON_ARRAYS:
            if fr.get(name) is None:
                continue
            # no target dtype here: numpy would wrap out-of-range integers (300 → uint8 44) or
            # parse strings as numbers; Frame.build converts with range checks instead
            try:
                a = np.asarray(fr[name])
            except (TypeError, ValueError) as exc:
                raise InputError(f"frames[{i}].{name}", f"is not a numeric array ({str(exc)[:200]})",
                                 "send numbers only (no strings or ragged rows)") from exc
            if a.dtype.kind not in _ALLOWED_KINDS:
                raise InputError(f"frames[{i}].{name}", "is not a numeric array (it holds strings, "
                                 "nulls, objects or integers beyond 64 bits)",
                                 "send numbers only (no strings, nulls or ragged rows)")
            arrs[name] = a
        frames.append(frame_from_arrays(i, fr, arrs))
    return _scene(frames, doc, period)


def _scene_header(scene: Scene) -> dict:
    return {"kind": "scene", "sensor_period_s": scene.sensor_period_s, "scene_id": scene.scene_id,
            "attrs": _jsonable_attrs(scene.attrs),
            "frames": [{"key": f.key, "timestamp_ns": f.timestamp_ns} for f in scene.frames]}


def encode_scene_parts(scene: Scene) -> list:
    """``encode_scene(scene, ARRAYS)`` as the list of its buffers (see :func:`pack_arrays_parts`)."""
    return pack_arrays_parts(_scene_header(scene), [frame_arrays(f) for f in scene.frames])


def encode_scene(scene: Scene, encoding: str = ARRAYS) -> bytes:
    """Encode ``scene`` (the client side of :func:`decode_scene`)."""
    encoding = encoding_for(encoding)
    header = _scene_header(scene)
    if encoding in (ARRAYS, JSON):
        return _encode_named(header, [frame_arrays(f) for f in scene.frames], encoding)
    from .h5 import write_scene

    with tempfile.TemporaryDirectory(prefix="himo-enc-") as d:
        path = write_scene(scene, os.path.join(d, "scene.h5"))
        return path.read_bytes()


def _encode_named(header: dict, per_frame: list[dict[str, np.ndarray]], encoding: str) -> bytes:
    """Header + per-frame named arrays as the binary container, or as JSON lists."""
    if encoding == ARRAYS:
        return pack_arrays(header, per_frame)
    for meta, arrs in zip(header["frames"], per_frame):
        meta.update({k: v.tolist() for k, v in arrs.items()})
    return json.dumps(header).encode()


def _jsonable_attrs(attrs: Mapping[str, Any]) -> dict:
    out = {}
    for k, v in attrs.items():
        if isinstance(v, (str, int, float, bool)) or v is None:
            out[k] = v
        elif isinstance(v, (np.integer, np.floating)):
            out[k] = v.item()
        else:
            out[k] = str(v)
    return out


# ---------------------------------------------------------------- results

def result_frame_arrays(fr) -> dict[str, np.ndarray]:
    a = {"lidar_undistorted": fr.points_undistorted, "comp_dis": fr.comp_dis, "flow_est": fr.flow_est}
    if fr.dynamic is not None:
        a["dynamic_est"] = fr.dynamic
    return a


def encode_result(result: SceneResult, encoding: str, *, source: Optional[bytes] = None,
                  scene: Optional[Scene] = None, report: Optional[dict] = None,
                  warning: Optional[str] = None) -> bytes:
    """Encode a result. HDF5 needs the input (``source`` bytes, else ``scene``) to copy into.
    ``warning`` (else the scene's ``himo_warning``): a note for the binary and JSON forms."""
    encoding = encoding_for(encoding)
    meta = {"kind": "result", "scene_id": result.scene_id, "estimator": result.estimator,
            "sensor_period_s": result.sensor_period_s, "timings_s": result.timings_s, "report": report,
            "frames": [{"key": fr.key} for fr in result.frames]}
    if warning is None and scene is not None and scene.attrs.get("himo_warning"):
        warning = str(scene.attrs["himo_warning"])  # e.g. a raw recording without poses
    if warning:
        meta["warning"] = warning
    if encoding in (ARRAYS, JSON):
        return _encode_named(meta, [result_frame_arrays(fr) for fr in result.frames], encoding)
    from .h5 import add_results, write_scene

    attrs = {"himo_report": json.dumps(report)} if report is not None else None
    if source is not None and source[:8] == b"\x89HDF\r\n\x1a\n":
        # the input, byte for byte, once, the results added in place, all in memory (h5py's
        # file-object driver): ~20 % less than through a temporary file (76 → 60 ms for 52 MB)
        buf = io.BytesIO()
        buf.write(source)
        buf.seek(0)
        add_results(buf, result, attrs=attrs)
        return buf.getvalue()
    if scene is None:
        raise ValueError("an HDF5 result needs the input scene or its source file")
    with tempfile.TemporaryDirectory(prefix="himo-res-") as d:
        out = os.path.join(d, "out.h5")
        write_scene(scene, out)
        add_results(out, result, attrs=attrs)
        with open(out, "rb") as f:
            return f.read()


def decode_result(data: bytes, encoding: str) -> tuple[dict[str, dict[str, np.ndarray]], dict]:
    """Per-frame result arrays keyed by frame key, and the metadata (estimator, report, …)."""
    encoding = encoding_for(encoding)
    if encoding in (ARRAYS, JSON):
        try:
            return _decode_named_result(data, encoding)
        except HimoError:
            raise
        except Exception as exc:
            raise FormatError("body", f"is not a {encoding} result ({type(exc).__name__}: "
                              f"{str(exc)[:200]})", "decode what himo_lib.io.wire.encode_result wrote") from exc
    from .h5 import _h5py

    h5py = _h5py()
    out, meta = {}, {}
    with h5py.File(io.BytesIO(data), "r") as f:
        for k, v in f.attrs.items():
            meta[k] = v.decode() if isinstance(v, bytes) else (v.item() if hasattr(v, "item") else v)
        for key in f.keys():
            g = f[key]
            if isinstance(g, h5py.Group) and "comp_dis" in g:
                out[key] = {n: np.asarray(g[n][()]) for n in ("lidar_undistorted", "comp_dis", "flow_est",
                                                              "dynamic_est") if n in g}
    if "himo_report" in meta:
        meta["report"] = json.loads(meta.pop("himo_report"))
    meta["estimator"] = meta.get("himo_estimator")
    return out, meta


def result_from_bytes(data: bytes, encoding: str) -> tuple[SceneResult, Optional[dict]]:
    """An encoded result (any encoding) as a :class:`SceneResult` and its report (or None)."""
    per_frame, meta = decode_result(data, encoding)
    order = [str(m["key"]) for m in meta.get("frames") or []] or sorted(per_frame)
    frames = tuple(FrameResult(key=k, points_undistorted=per_frame[k]["lidar_undistorted"],
                               comp_dis=per_frame[k]["comp_dis"], flow_est=per_frame[k]["flow_est"],
                               dynamic=per_frame[k].get("dynamic_est")) for k in order)
    result = SceneResult(scene_id=str(meta.get("scene_id") or meta.get("himo_scene_id") or "scene"),
                         estimator=str(meta.get("estimator") or ""),
                         sensor_period_s=float(meta.get("sensor_period_s") or 0.0), frames=frames,
                         timings_s=dict(meta.get("timings_s") or {}))
    return result, meta.get("report")


def encode_stored_result(result: SceneResult, *, report: Optional[dict] = None,
                         scene: Optional[Scene] = None) -> bytes:
    """``result`` in the service's stored form (:data:`STORED_RESULT`): what
    :func:`transcode_result` turns into the HDF5 file given the input."""
    import lz4.frame

    meta = {"kind": "result", "scene_id": result.scene_id, "estimator": result.estimator,
            "sensor_period_s": result.sensor_period_s, "timings_s": result.timings_s, "report": report,
            "frames": [{"key": fr.key} for fr in result.frames], "undistorted": "points+comp_dis"}
    if scene is not None and scene.attrs.get("himo_warning"):
        meta["warning"] = str(scene.attrs["himo_warning"])
    per_frame = []
    for fr in result.frames:
        a = {"comp_dis": np.asarray(fr.comp_dis, np.float32), "flow_est": fr.flow_est}
        if fr.dynamic is not None:
            a["dynamic_est"] = fr.dynamic
        per_frame.append(a)
    raw = pack_arrays(meta, per_frame)
    # LZ4's fast mode over the joined buffers: 14 MB → 0.34 MB in ~3 ms, back in ~5 ms (measured;
    # fed buffer by buffer it made many small blocks that took 6× longer to decompress)
    return STORED_MAGIC + len(raw).to_bytes(8, "little") + lz4.frame.compress(raw, compression_level=0)


def _decode_stored_result(data: bytes) -> tuple[dict, list[dict[str, np.ndarray]]]:
    import lz4.frame

    if len(data) < 16 or bytes(data[:8]) != STORED_MAGIC:
        raise FormatError("result", f"is not a stored result (missing the {STORED_MAGIC!r} magic)",
                          "the stored blob is corrupt: submit the scene again")
    raw = int.from_bytes(data[8:16], "little")
    try:
        body = lz4.frame.decompress(memoryview(data)[16:])
    except RuntimeError as exc:  # lz4's error for a corrupt frame or a failed checksum
        raise FormatError("result", f"stored result does not decompress ({exc})",
                          "the stored blob is corrupt: submit the scene again") from exc
    if len(body) != raw:
        raise FormatError("result", f"stored result is {len(body)} bytes, its header says {raw}",
                          "the stored blob is corrupt: submit the scene again")
    return unpack_arrays(body)


def _source_points(source: bytes) -> dict[str, np.ndarray]:
    """Each frame's points of the input as the decoder makes them, keyed by frame key: what
    ``lidar_undistorted`` is recomputed from. Binary arrays are decoded (~9 ms for 5 × 117k
    points, views of ``source``); of an HDF5 file only ``lidar`` is read (x, y, z as float32, as
    the decoder casts them; the full decode takes ~50 ms)."""
    if bytes(source[:8]) == MAGIC:
        return {f.key: f.points for f in _decode_arrays(source, None).frames}
    from .h5 import _h5py

    h5py = _h5py()
    out = {}
    with h5py.File(io.BytesIO(source), "r") as f:
        for key in f.keys():
            g = f[key]
            if isinstance(g, h5py.Group) and "lidar" in g:
                lidar = g["lidar"][()]
                out[key] = np.asarray(lidar[:, :3] if lidar.ndim == 2 and lidar.shape[1] == 4 else lidar,
                                      dtype=np.float32)
    return out


def _stored_to_result(data: bytes, source: Optional[bytes]) -> tuple[SceneResult, Optional[dict], Optional[str]]:
    header, arrays = _decode_stored_result(data)
    if source is None or bytes(source[:8]) not in (b"\x89HDF\r\n\x1a\n", MAGIC):
        raise ValueError("a stored result is written with its input (source: the HDF5 file or binary arrays)")
    points = _source_points(source)
    frames = []
    for m, a in zip(header["frames"], arrays):
        key = str(m["key"])
        if key not in points or points[key].shape != a["comp_dis"].shape:
            raise FormatError("result", f"frame {key} of the stored result does not match its input",
                              "the stored blob or its input is corrupt: submit the scene again")
        # the sum compensate_points forms: float32 + float32, bit for bit the computed points
        frames.append(FrameResult(key=key, points_undistorted=(points[key] + a["comp_dis"]).astype(np.float32),
                                  comp_dis=a["comp_dis"], flow_est=a["flow_est"], dynamic=a.get("dynamic_est")))
    result = SceneResult(scene_id=header["scene_id"], estimator=header["estimator"],
                         sensor_period_s=header["sensor_period_s"], frames=tuple(frames),
                         timings_s=header["timings_s"])
    return result, header.get("report"), header.get("warning")


def transcode_result(data: bytes, stored: str, encoding: str, *, source: Optional[bytes] = None) -> bytes:
    """A result stored in encoding ``stored``, in ``encoding``: the service stores an HDF5
    request's result in :data:`STORED_RESULT` form (~7 % of the arrays' bytes: the input is not
    copied into the store, ``lidar_undistorted`` is recomputed, the rest compressed) and writes the
    HDF5 file — the input ``source`` with the results added — when it is downloaded. The same
    bytes as :func:`encode_result` given the result and the input. (Results stored as binary
    arrays by the previous release transcode the same way.)"""
    encoding = encoding_for(encoding)
    if stored == STORED_RESULT:
        result, report, warning = _stored_to_result(data, source)
        return encode_result(result, encoding, source=source if encoding == HDF5 else None, report=report,
                             warning=warning)
    stored = encoding_for(stored)
    if stored == encoding:
        return data
    result, report = result_from_bytes(data, stored)
    return encode_result(result, encoding, source=source, report=report)


def _decode_named_result(data: bytes, encoding: str):
    if encoding == ARRAYS:
        header, arrays = unpack_arrays(data)
        return {str(m["key"]): a for m, a in zip(header["frames"], arrays)}, header
    doc = _loads(data, "body")
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list):
        raise FormatError("body", "is not a result object with a frames list",
                          "decode what himo_lib.io.wire.encode_result wrote")
    out = {}
    for m in doc["frames"]:
        out[str(m["key"])] = {k: np.asarray(m[k]) for k in ("lidar_undistorted", "comp_dis", "flow_est",
                                                            "dynamic_est") if k in m}
    return out, {k: v for k, v in doc.items() if k != "frames"}
