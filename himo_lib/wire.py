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
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
from typing import Any, Mapping, Optional

import numpy as np

from .errors import FormatError, InputError
from .types import Frame, FrameGT, Scene, SceneResult

__all__ = ["HDF5", "ARRAYS", "JSON", "CONTENT_TYPES", "encoding_for", "decode_scene",
           "encode_scene", "encode_result", "decode_result", "pack_arrays", "unpack_arrays",
           "frame_from_arrays", "frame_arrays", "result_frame_arrays", "MAGIC"]

HDF5 = "application/x-hdf5"
ARRAYS = "application/vnd.himo.arrays"
JSON = "application/json"
CONTENT_TYPES = (HDF5, ARRAYS, JSON)
_ALIASES = {"application/x-hdf": HDF5, "application/hdf5": HDF5, "application/octet-stream": ARRAYS,
            "application/vnd.himo.arrays+octet-stream": ARRAYS}
MAGIC = b"HIMOARR1"
_ALLOWED_KINDS = set("biuf")  # bool, int, uint, float: never object / void / str


def encoding_for(content_type: Optional[str]) -> str:
    """Canonical encoding for a Content-Type header value (parameters ignored)."""
    ct = (content_type or "").split(";")[0].strip().lower()
    ct = _ALIASES.get(ct, ct)
    if ct not in CONTENT_TYPES:
        raise InputError("Content-Type", f"'{content_type}' is not a supported scene encoding",
                         f"send one of {', '.join(CONTENT_TYPES)}")
    return ct


# ---------------------------------------------------------------- the binary container

def pack_arrays(header: dict, arrays: list[dict[str, np.ndarray]]) -> bytes:
    """Pack ``header`` (its ``frames`` list gets the array table) and per-frame arrays."""
    frames_meta = header.setdefault("frames", [{} for _ in arrays])
    bufs, offset = [], 0
    for meta, arrs in zip(frames_meta, arrays):
        table = {}
        for name, arr in arrs.items():
            a = np.ascontiguousarray(arr)
            if a.dtype.byteorder == ">":
                a = a.astype(a.dtype.newbyteorder("<"))
            raw = a.tobytes()
            table[name] = {"dtype": a.dtype.str, "shape": list(a.shape), "offset": offset,
                           "nbytes": len(raw)}
            pad = (-len(raw)) % 8
            bufs.append(raw + b"\0" * pad)
            offset += len(raw) + pad
        meta["arrays"] = table
    head = json.dumps(header, separators=(",", ":")).encode()
    head += b" " * ((-(len(MAGIC) + 8 + len(head))) % 8)
    return b"".join([MAGIC, len(head).to_bytes(8, "little"), head, *bufs])


def unpack_arrays(data: bytes | memoryview) -> tuple[dict, list[dict[str, np.ndarray]]]:
    """Inverse of :func:`pack_arrays`; arrays are read-only views into ``data``."""
    mv = memoryview(data)
    if len(mv) < 16 or bytes(mv[:8]) != MAGIC:
        raise FormatError("body", f"is not a {ARRAYS} payload (missing the {MAGIC!r} magic)",
                          "encode with himo_lib.wire.encode_scene(scene, ARRAYS)")
    hlen = int.from_bytes(mv[8:16], "little")
    if hlen > len(mv) - 16 or hlen > 64 << 20:
        raise FormatError("body.header_length", f"{hlen} bytes exceeds the payload",
                          "the payload is truncated or corrupt")
    try:
        header = json.loads(bytes(mv[16:16 + hlen]))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FormatError("body.header", f"is not valid JSON ({exc})") from exc
    if not isinstance(header, dict) or not isinstance(header.get("frames"), list):
        raise FormatError("body.header.frames", "must be a list of frame descriptions")
    base = 16 + hlen
    body = mv[base:]
    out = []
    for i, meta in enumerate(header["frames"]):
        table = meta.get("arrays") if isinstance(meta, dict) else None
        if not isinstance(table, dict):
            raise FormatError(f"frames[{i}].arrays", "is missing", "describe each array of the frame")
        arrs = {}
        for name, d in table.items():
            field = f"frames[{i}].{name}"
            try:
                dt = np.dtype(d["dtype"])
                shape = tuple(int(s) for s in d["shape"])
                off, nb = int(d["offset"]), int(d["nbytes"])
            except (KeyError, TypeError, ValueError) as exc:
                raise FormatError(field, f"has a bad array description ({exc})",
                                  "give dtype, shape, offset and nbytes") from exc
            if dt.kind not in _ALLOWED_KINDS or dt.hasobject:
                raise InputError(field, f"dtype {d['dtype']!r} is not allowed",
                                 "use a numeric little-endian dtype such as <f4")
            if any(s < 0 for s in shape):
                raise InputError(field, f"negative dimension in shape {list(shape)}")
            want = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
            if nb != want:
                raise InputError(field, f"declares {nb} bytes but shape {list(shape)} of {dt.str} "
                                 f"needs {want}", "make nbytes = prod(shape) × itemsize")
            if off < 0 or off + nb > len(body):
                raise FormatError(field, f"bytes [{off}, {off + nb}) lie outside the "
                                  f"{len(body)}-byte payload", "the payload is truncated")
            arrs[name] = np.frombuffer(body, dtype=dt, count=want // max(dt.itemsize, 1),
                                       offset=off).reshape(shape)
        out.append(arrs)
    return header, out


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
    ts = meta.get("timestamp_ns")
    if ts is None or isinstance(ts, bool):
        raise InputError(prefix + "timestamp_ns", "is missing", "give the sweep start time in ns")
    try:
        ts = int(ts)
    except (TypeError, ValueError) as exc:
        raise InputError(prefix + "timestamp_ns", f"{ts!r} is not an integer") from exc
    lidar = np.asarray(arrs["lidar"])
    intensity = arrs.get("intensity")
    if lidar.ndim == 2 and lidar.shape[1] == 4:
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
    return Frame.build(prefix=prefix, timestamp_ns=ts, key=str(key) if key else str(ts),
                       points=lidar, lidar_dt_s=arrs["lidar_dt"], lidar_id=arrs.get("lidar_id"),
                       world_T_ego=arrs["pose"], intensity=intensity,
                       ground_mask=arrs.get("ground_mask"), ego_next_T_ego=arrs.get("ego_motion"),
                       gt=gt)


def _period(header: Mapping[str, Any], override: Optional[float]) -> Optional[float]:
    if override is not None:
        return float(override)
    if header.get("sensor_period_s") is not None:
        return _positive(header["sensor_period_s"], "sensor_period_s")
    if header.get("sensor_hz") is not None:
        return 1.0 / _positive(header["sensor_hz"], "sensor_hz")
    return None


def _positive(v, field: str) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError) as exc:
        raise InputError(field, f"{v!r} is not a number") from exc
    if not (math.isfinite(x) and x > 0):
        raise InputError(field, f"must be a positive finite number, got {v!r}")
    return x


def _scene(frames: list[Frame], header: Mapping[str, Any], period: Optional[float]) -> Scene:
    if not frames:
        raise InputError("frames", "is empty", "send at least two consecutive sweeps")
    if period is None:
        from .io.h5 import infer_sensor_period

        period = infer_sensor_period(f.timestamp_ns for f in frames)
    if period is None:
        raise InputError("sensor_period_s", "cannot be inferred from the frame timestamps",
                         "give sensor_hz (e.g. ?sensor_hz=10)")
    attrs = header.get("attrs") if isinstance(header.get("attrs"), dict) else {}
    return Scene(frames=tuple(frames), sensor_period_s=float(period),
                 scene_id=str(header.get("scene_id") or "scene"), attrs=dict(attrs))


# ---------------------------------------------------------------- scenes

def decode_scene(data: bytes, encoding: str, *, sensor_period_s: Optional[float] = None,
                 scene_id: Optional[str] = None) -> Scene:
    """Decode and validate a scene sent in ``encoding`` (one of :data:`CONTENT_TYPES`)."""
    encoding = encoding_for(encoding)
    if not data:
        raise InputError("body", "is empty", "send a scene in the request body")
    if encoding == HDF5:
        scene = _decode_hdf5(data, sensor_period_s)
    elif encoding == ARRAYS:
        header, arrays = unpack_arrays(data)
        frames = [frame_from_arrays(i, m, a) for i, (m, a) in enumerate(zip(header["frames"], arrays))]
        scene = _scene(frames, header, _period(header, sensor_period_s))
    else:
        scene = _decode_json(data, sensor_period_s)
    if scene_id:
        scene = Scene(frames=scene.frames, sensor_period_s=scene.sensor_period_s, scene_id=scene_id,
                      attrs=scene.attrs)
    return scene


def _decode_hdf5(data: bytes, sensor_period_s: Optional[float]) -> Scene:
    from .io.h5 import read_scene

    if data[:8] != b"\x89HDF\r\n\x1a\n":
        raise FormatError("body", "is not an HDF5 file (bad signature)",
                          "send an OpenSceneFlow .h5 scene; check the upload is complete")
    fd, tmp = tempfile.mkstemp(suffix=".h5", prefix="himo-in-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        try:
            scene = read_scene(tmp, sensor_period_s=sensor_period_s)
        except FormatError as exc:
            raise FormatError("body", exc.problem.replace(tmp, "upload"), exc.fix) from exc
    finally:
        os.unlink(tmp)
    attrs = dict(scene.attrs)
    attrs.pop("source", None)
    return Scene(frames=scene.frames, sensor_period_s=scene.sensor_period_s,
                 scene_id=str(attrs.get("scene_id") or "upload"), attrs=attrs)


def _decode_json(data: bytes, sensor_period_s: Optional[float]) -> Scene:
    try:
        doc = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FormatError("body", f"is not valid JSON ({exc})") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list):
        raise InputError("frames", "must be a list of frames",
                         'send {"sensor_hz": 10, "frames": [{"timestamp_ns": …, "lidar": [[x,y,z],…], …}]}')
    dtypes = {"lidar": np.float32, "points": np.float32, "lidar_dt": np.float32, "lidar_id": np.uint8,
              "pose": np.float64, "intensity": np.float32, "ground_mask": bool, "ego_motion": np.float64,
              "flow": np.float32, "flow_is_valid": bool, "flow_instance_id": np.int32,
              "flow_category_indices": np.uint8, "gt_undistorted": np.float32}
    frames = []
    for i, fr in enumerate(doc["frames"]):
        if not isinstance(fr, dict):
            raise InputError(f"frames[{i}]", "must be an object")
        arrs = {}
        for name, dt in dtypes.items():
            if fr.get(name) is None:
                continue
            try:
                arrs[name] = np.asarray(fr[name], dtype=dt)
            except (TypeError, ValueError) as exc:
                raise InputError(f"frames[{i}].{name}", f"is not a numeric array ({exc})",
                                 "send numbers only (no strings or ragged rows)") from exc
        frames.append(frame_from_arrays(i, fr, arrs))
    return _scene(frames, doc, _period(doc, sensor_period_s))


def encode_scene(scene: Scene, encoding: str = ARRAYS) -> bytes:
    """Encode ``scene`` (the client side of :func:`decode_scene`)."""
    encoding = encoding_for(encoding)
    header = {"kind": "scene", "sensor_period_s": scene.sensor_period_s, "scene_id": scene.scene_id,
              "attrs": _jsonable_attrs(scene.attrs),
              "frames": [{"key": f.key, "timestamp_ns": f.timestamp_ns} for f in scene.frames]}
    if encoding in (ARRAYS, JSON):
        return _encode_named(header, [frame_arrays(f) for f in scene.frames], encoding)
    from .io.h5 import write_scene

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
                  scene: Optional[Scene] = None, report: Optional[dict] = None) -> bytes:
    """Encode a result. HDF5 needs the input (``source`` bytes, else ``scene``) to copy into."""
    encoding = encoding_for(encoding)
    meta = {"kind": "result", "scene_id": result.scene_id, "estimator": result.estimator,
            "sensor_period_s": result.sensor_period_s, "timings_s": result.timings_s, "report": report,
            "frames": [{"key": fr.key} for fr in result.frames]}
    if encoding in (ARRAYS, JSON):
        return _encode_named(meta, [result_frame_arrays(fr) for fr in result.frames], encoding)
    from .io.h5 import _h5py, write_result

    with tempfile.TemporaryDirectory(prefix="himo-res-") as d:
        src = None
        if source is not None and source[:8] == b"\x89HDF\r\n\x1a\n":
            src = os.path.join(d, "in.h5")
            with open(src, "wb") as f:
                f.write(source)
        out = write_result(result, os.path.join(d, "out.h5"), scene=scene, source=src)
        if report is not None:
            with _h5py().File(out, "r+") as f:
                f.attrs["himo_report"] = json.dumps(report)
        return out.read_bytes()


def decode_result(data: bytes, encoding: str) -> tuple[dict[str, dict[str, np.ndarray]], dict]:
    """Per-frame result arrays keyed by frame key, and the metadata (estimator, report, …)."""
    encoding = encoding_for(encoding)
    if encoding == ARRAYS:
        header, arrays = unpack_arrays(data)
        return {m["key"]: a for m, a in zip(header["frames"], arrays)}, header
    if encoding == JSON:
        doc = json.loads(data)
        out = {}
        for m in doc["frames"]:
            out[m["key"]] = {k: np.asarray(m[k]) for k in ("lidar_undistorted", "comp_dis", "flow_est",
                                                           "dynamic_est") if k in m}
        return out, {k: v for k, v in doc.items() if k != "frames"}
    from .io.h5 import _h5py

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
