"""OpenSceneFlow-style HDF5 scenes (reference-method.md §1.1–1.2): the only module that imports h5py.

Layout: one HDF5 file per log; one top-level group per frame, named by its timestamp (AV2: the
sweep timestamp in ns; Scania: the frame number). Per-frame datasets:

=====================  =========  ========  ====================================================
dataset                shape      dtype     meaning
=====================  =========  ========  ====================================================
``lidar``              (N,3|4)    float32   points, metres (4th column = intensity if present)
``pose``               (4,4)      float64   ego → world (float32 accepted)
``lidar_dt``           (N,)       float32   seconds after the sweep start
``lidar_id``           (N,)       uint8     LiDAR index
``ground_mask``        (N,)       bool      True = ground
``ego_motion``         (4,4)      float32   ego(t+1) ← ego(t) (optional)
``flow``               (N,3)      float32   GT full flow to the next frame, incl. ego motion
``flow_is_valid``      (N,)       bool      GT flow validity
``flow_category_indices`` (N,)    uint8     0 = none, 1..30 av2 categories
``flow_instance_id``   (N,)       int16/32  0 = background
``gt_undistorted``     (N,3)      float32   exact undistorted points (himo simulator only)
=====================  =========  ========  ====================================================

HiMo results are added to a copy of the scene, per frame: ``lidar_undistorted`` (N,3) float32,
``comp_dis`` (N,3) float32 (the correction D) and ``flow_est`` (N,3) float32 (estimated residual
flow, ego motion removed), plus ``dynamic_est`` (N,) bool when the estimator gives one. Point order
is the input's and every input point appears.

The sensor period is read from the root attribute ``sensor_period_s`` when present, else from the
median spacing of the frame keys when they are nanosecond timestamps; otherwise the caller must
give it (Scania files key frames by number).
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path
from typing import Iterable, Optional

import numpy as np

from ..errors import FormatError, InputError
from ..types import SENSOR_PERIOD_RANGE_S, Frame, FrameGT, FrameResult, Scene, SceneResult

__all__ = ["read_scene", "check_file", "scene_layout_fileobj", "scene_from_layout", "MAX_EXPANSION", "write_scene", "write_result", "read_result_arrays", "infer_sensor_period",
           "RESULT_DATASETS", "result_estimator", "read_scene_result"]

log = logging.getLogger(__name__)

RESULT_DATASETS = ("lidar_undistorted", "comp_dis", "flow_est", "dynamic_est")


def _h5py():
    import h5py  # the one import of h5py in the project

    return h5py


def infer_sensor_period(timestamps_ns: Iterable[int]) -> Optional[float]:
    """Median frame spacing in seconds, if the keys look like nanosecond times (1 ms .. 10 s apart)."""
    ts = np.asarray(sorted(timestamps_ns), dtype=np.float64)
    if ts.size < 2:
        return None
    med = float(np.median(np.diff(ts)))
    if 1e6 <= med <= 1e10:
        return med * 1e-9
    return None


#: Read budget of one file: the datasets HiMo reads may declare at most this many times the file's
#: size in (decompressed) bytes, with a floor for small files. Real scenes: lidar float32 compresses
#: 1.1-2x with gzip, masks more but they are small; a filter bomb (716 KB -> GBs) or a declared,
#: never-written chunked dataset (5 KB -> 7 GB) is refused before a byte of it is read.
MAX_EXPANSION = 16
MIN_READ_BUDGET = 64 << 20
#: HDF5 filters HiMo decodes: built into libhdf5/h5py, no plugin loading (an unknown filter id
#: would make libhdf5 search HDF5_PLUGIN_PATH for a shared library).
SAFE_FILTERS = {1: "deflate", 2: "shuffle", 3: "fletcher32", 32000: "lzf"}
_MAX_OBJECTS = 200_000
_MAX_ATTR_BYTES = 64 << 10
_READ = ("lidar", "intensity", "pose", "lidar_dt", "lidar_id", "ground_mask", "ego_motion", "flow",
         "flow_is_valid", "flow_category_indices", "flow_instance_id", "gt_undistorted")


def _refuse(where: str, problem: str, fix: str) -> InputError:
    return InputError(where, problem, fix)


def _check_dataset(h5py, ds, where: str) -> int:
    """Refuse what would make libhdf5 open another file or expand without bound; return the bytes."""
    dcpl = ds.id.get_create_plist()
    layout = dcpl.get_layout()
    if layout == h5py.h5d.VIRTUAL:
        raise _refuse(where, "is a virtual dataset (its data lives in other files)",
                      "send the data itself: h5repack the file, or write the dataset plainly")
    if dcpl.get_external_count() > 0:
        raise _refuse(where, "uses external storage (its data lives in another file)",
                      "write the dataset into the file itself (h5repack, or h5py without external=)")
    for i in range(dcpl.get_nfilters()):
        code = dcpl.get_filter(i)[0]
        if code not in SAFE_FILTERS:
            raise _refuse(where, f"uses HDF5 filter {code}, which this server does not decode",
                          f"use one of {sorted(SAFE_FILTERS.values())} (or none)")
    dt = ds.dtype
    if dt.kind not in "biuf" or dt.fields is not None or dt.subdtype is not None or dt.itemsize > 8:
        raise _refuse(where, f"has dtype {dt} (references, strings, compound and object types are refused)",
                      "store plain numeric arrays (float32 points, float64 poses, integer ids, bool masks)")
    shape = ds.shape
    if shape is None:
        raise _refuse(where, "has no dataspace (null dataset)", "store an array")
    n = 1
    for d in shape:
        n *= int(d)
    return n * dt.itemsize


def _check_attrs(h5py, obj, where: str) -> None:
    for name in obj.attrs.keys():
        aid = obj.attrs.get_id(name)
        dt = aid.dtype
        field = f"{where}@{name}" if where else f"@{name}"
        if aid.shape not in ((), None) and aid.shape != (1,):
            raise _refuse(field, f"attribute has shape {aid.shape}; HiMo reads scalar attributes only",
                          "store it as a scalar (or remove it)")
        if h5py.check_dtype(ref=dt) is not None or dt.fields is not None:
            raise _refuse(field, f"attribute has dtype {dt} (references and compound types are refused)",
                          "store a number or a string")
        if dt.kind not in "biufSUO" or (dt.kind == "O" and h5py.check_string_dtype(dt) is None):
            raise _refuse(field, f"attribute has dtype {dt}", "store a number or a string")
        if aid.get_storage_size() > _MAX_ATTR_BYTES:
            raise _refuse(field, f"attribute is over {_MAX_ATTR_BYTES} bytes", "store large data as a dataset")


def check_file(h5file, *, budget: Optional[int]) -> None:
    """Walk every link of ``h5file`` without following any, before a byte of data is read.

    Refused (InputError naming the object): soft, external and user-defined links; virtual
    datasets; external storage; filters other than :data:`SAFE_FILTERS`; non-numeric dtypes of
    the datasets HiMo reads; root attributes that are not scalars; datasets HiMo reads that
    together declare more than ``budget`` bytes (checked on the declared shape, so chunked or
    compressed data cannot expand past it). An upload can never make the server open a file.
    """
    h5py = _h5py()
    _check_attrs(h5py, h5file, "")
    total = 0
    seen = 0
    stack = [(h5file, "")]
    while stack:
        grp, path = stack.pop()
        for name in grp.keys():
            seen += 1
            if seen > _MAX_OBJECTS:
                raise _refuse("file", f"holds over {_MAX_OBJECTS} objects", "split the log into scenes")
            where = f"{path}{name}"
            ltype = grp.id.links.get_info(name.encode()).type
            if ltype == h5py.h5l.TYPE_SOFT:
                raise _refuse(where, "is a soft link", "store the data itself (h5repack dereferences links)")
            if ltype == h5py.h5l.TYPE_EXTERNAL:
                raise _refuse(where, "is an external link to another file",
                              "copy the linked data into the file (h5repack or h5copy)")
            if ltype != h5py.h5l.TYPE_HARD:
                raise _refuse(where, f"is a user-defined link (type {ltype})", "store the data itself")
            otype = h5py.h5o.get_info(grp.id, name.encode()).type
            if otype == h5py.h5o.TYPE_GROUP:  # deeper groups are not read, but still checked
                stack.append((grp[name], where + "/"))
            elif otype == h5py.h5o.TYPE_DATASET:
                size = _check_dataset(h5py, grp[name], where)
                if path and path.count("/") == 1 and name in _READ:
                    total += size
            # named datatypes hold no data: harmless
    if budget is not None and total > budget:
        raise _refuse("file", f"its datasets declare {total:,} bytes, over {budget:,} for a file of this size "
                      f"(at most {MAX_EXPANSION}x the file, min {MIN_READ_BUDGET >> 20} MiB)",
                      "send the scene uncompressed, or split it; a declared but unwritten dataset is refused")


def _frame_keys(h5file) -> list[str]:
    keys = []
    for k in h5file.keys():
        if not isinstance(h5file[k], _h5py().Group):
            continue
        keys.append(k)
    bad = [k for k in keys if not (k.isascii() and k.isdigit() and len(k) <= 20)]
    if bad:
        raise FormatError("frame groups", f"names {bad[:3]}... are not integer timestamps",
                          "name each frame group by its timestamp in ns (or frame number)")
    keys.sort(key=int)
    return keys


def _read(group, name: str, required: bool = False):
    if name not in group:
        if required:
            raise InputError(f"{group.name.lstrip('/')}/{name}", "dataset is missing",
                             "OpenSceneFlow frames need 'lidar', 'pose' and 'lidar_dt'")
        return None
    try:
        return group[name][()]
    except MemoryError:
        raise
    except Exception as exc:
        if "allocation failed" in str(exc):  # libhdf5 out of memory (e.g. the sandbox's limit): not a damaged file
            raise MemoryError(f"{group.name.lstrip('/')}/{name}: {exc}") from exc
        raise FormatError(f"{group.name.lstrip('/')}/{name}", f"cannot be read ({exc})",
                          "the file is damaged or truncated; re-export it") from exc


def _scalar_attrs(h5file) -> dict:
    attrs = {}
    for k in h5file.attrs.keys():
        try:
            v = h5file.attrs[k]
        except Exception as exc:
            raise InputError(f"@{k}", f"attribute cannot be read ({exc})", "store a number or a string") from exc
        if isinstance(v, np.ndarray):
            v = v.reshape(-1)[0] if v.size == 1 else None
            if v is None:
                raise InputError(f"@{k}", "attribute is not a scalar", "store it as a scalar (or remove it)")
        if isinstance(v, bytes):
            try:
                v = v.decode()
            except UnicodeDecodeError as exc:
                raise InputError(f"@{k}", "attribute is not UTF-8 text", "store UTF-8 text") from exc
        elif isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, str) and len(v) > _MAX_ATTR_BYTES:
            raise InputError(f"@{k}", f"attribute is over {_MAX_ATTR_BYTES} bytes", "store large data as a dataset")
        attrs[k] = v
    period = attrs.get("sensor_period_s")
    if period is not None:
        lo, hi = SENSOR_PERIOD_RANGE_S
        if isinstance(period, bool) or not isinstance(period, (int, float)) or not lo <= float(period) <= hi:
            raise InputError("@sensor_period_s", f"attribute must be a number of seconds in [{lo:g}, {hi:g}], "
                             f"got {period!r}", "store the sweep period, e.g. 0.1 for a 10 Hz LiDAR (or pass sensor_hz)")
    return attrs


def read_scene(path: str | os.PathLike, *, sensor_period_s: Optional[float] = None,
               with_gt: bool = True, max_read_bytes: Optional[int] = -1) -> Scene:
    """Read an OpenSceneFlow HDF5 scene.

    Args:
        path: the ``.h5`` file.
        sensor_period_s: T_sensor override; when None it comes from the file (see module doc).
        with_gt: also read ground-truth datasets when present.
        max_read_bytes: budget of declared bytes (see :func:`check_file`); -1 = the default
            (:data:`MAX_EXPANSION` x the file size, at least :data:`MIN_READ_BUDGET`), None = no limit.
    Raises:
        FormatError: not an HDF5 file, truncated, or frames not keyed by integers.
        InputError: a frame violates the frame model (names the group and dataset).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(str(path), "file does not exist")
    return _read_scene(path, str(path), path.stat().st_size, path.stem, sensor_period_s, with_gt, max_read_bytes)


def read_scene_fileobj(fobj, size: int, *, label: str = "upload", sensor_period_s: Optional[float] = None,
                       max_read_bytes: Optional[int] = -1) -> Scene:
    """:func:`read_scene` of an open binary file object of ``size`` bytes (``io.BytesIO`` of an
    upload, or an unbuffered ``FileIO`` of a memory file): libhdf5 reads it through h5py's
    file-object driver, no temporary file; errors name ``label`` where they would name the path."""
    return _read_scene(fobj, label, int(size), label, sensor_period_s, True, max_read_bytes)


def _read_scene(src, label: str, size: int, stem: str, sensor_period_s: Optional[float], with_gt: bool,
                max_read_bytes: Optional[int]) -> Scene:
    h5py = _h5py()
    try:
        f = h5py.File(src, "r")
    except Exception as exc:
        raise FormatError(label, f"is not a readable HDF5 file ({exc})",
                          "send an OpenSceneFlow .h5 scene; check the upload is complete") from exc
    if max_read_bytes == -1:
        max_read_bytes = max(MIN_READ_BUDGET, MAX_EXPANSION * size)
    with f:
        check_file(f, budget=max_read_bytes)
        attrs = _scalar_attrs(f)
        keys = _frame_keys(f)
        if not keys:
            raise FormatError(label, "has no frame groups",
                              "each frame must be a top-level group named by its timestamp")
        frames = [_frame_from_datasets(key, lambda name, required=False, g=f[key]: _read(g, name, required), with_gt)
                  for key in keys]
    return _scene_of(frames, keys, attrs, sensor_period_s, label, stem)


def _frame_from_datasets(key: str, read, with_gt: bool = True) -> Frame:
    """Frame ``key`` of a scene file from its datasets: ``read(name, required=False)`` gives a
    dataset's values or None (and raises for a missing required one). One function for the file
    read here and for an upload whose datasets the decoding sandbox located (:func:`scene_from_layout`):
    the same frames and the same errors either way."""
    prefix = f"{key}/"
    lidar = read("lidar", required=True)
    lidar = np.asarray(lidar)
    intensity = None
    if lidar.ndim == 2 and lidar.shape[1] == 4:
        intensity, lidar = lidar[:, 3], lidar[:, :3]
    if intensity is None:
        intensity = read("intensity")
    pose = read("pose")
    if pose is None:
        raise InputError(f"{key}/pose", "dataset is missing",
                         "every frame needs its 4x4 ego-to-world pose")
    gt = None
    if with_gt:
        flow = read("flow")
        cat = read("flow_category_indices")
        inst = read("flow_instance_id")
        if flow is not None or cat is not None:
            n = len(lidar)
            valid = read("flow_is_valid")
            gt = FrameGT(
                flow=flow,
                flow_is_valid=np.ones(n, bool) if valid is None else valid,
                instance_id=np.zeros(n, np.int32) if inst is None else inst,
                category=np.zeros(n, np.uint8) if cat is None else cat,
                undistorted=read("gt_undistorted"),
            )
    dt = read("lidar_dt", required=True)
    return Frame.build(
        prefix=prefix, timestamp_ns=int(key), key=key, points=lidar, lidar_dt_s=dt,
        lidar_id=read("lidar_id"), world_T_ego=pose, intensity=intensity,
        ground_mask=read("ground_mask"), ego_next_T_ego=read("ego_motion"), gt=gt)


def _scene_of(frames: list[Frame], keys: list[str], attrs: dict, sensor_period_s: Optional[float], label: str,
              stem: str) -> Scene:
    period = sensor_period_s
    if period is None:
        period = attrs.get("sensor_period_s")
    if period is None:
        period = infer_sensor_period(int(k) for k in keys)
    if period is None:
        raise InputError("sensor_period_s", "cannot be inferred: the file has no 'sensor_period_s' "
                         "attribute and its frame keys are not nanosecond timestamps",
                         "pass the sensor rate (e.g. --sensor-hz 10)")
    attrs.setdefault("source", label)
    return Scene(frames=tuple(frames), sensor_period_s=float(period), scene_id=stem, attrs=attrs)


# ------------------------------------------------------------------ located datasets (the decode sandbox)
#: the dtypes whose file bytes are the values (checked against the file's own type as well); bool
#: is h5py's enum {FALSE: 0, TRUE: 1} over int8, read as bytes != 0
_LOCATABLE_KINDS = "biuf"


def _location(h5py, ds, size: int) -> Optional[dict]:
    """Where the values of dataset ``ds`` lie in the file, when they are its bytes as they are:
    contiguous, allocated, unfiltered storage of a little-endian (or one-byte) integer or float
    type that is exactly the native type of its NumPy dtype. None for anything else (chunked,
    compressed, big-endian, other enums, unusual precision, empty or not yet written)."""
    if not isinstance(ds, h5py.Dataset):
        return None
    dt = ds.dtype
    if dt.kind not in _LOCATABLE_KINDS or dt.byteorder == ">" or dt.fields is not None or dt.subdtype is not None:
        return None
    if (dt.kind != "b" and h5py.check_enum_dtype(dt) is not None) or dt.itemsize > 8 or ds.shape is None:
        return None
    try:
        dcpl = ds.id.get_create_plist()
        if dcpl.get_layout() != h5py.h5d.CONTIGUOUS or dcpl.get_nfilters() or dcpl.get_external_count():
            return None
        if not ds.id.get_type().equal(h5py.h5t.py_create(dt)):
            return None  # e.g. a 12-bit integer or a custom float: libhdf5 converts those
        offset = ds.id.get_offset()
        nbytes = int(np.prod(ds.shape, dtype=np.int64)) * dt.itemsize
        if offset is None or nbytes == 0 or ds.id.get_storage_size() != nbytes or offset + nbytes > size:
            return None
    except Exception:  # anything libhdf5 will not say plainly: read it the ordinary way
        return None
    return {"dtype": dt.str, "shape": [int(d) for d in ds.shape], "offset": int(offset), "nbytes": nbytes}


def scene_layout_fileobj(fobj, size: int, *, label: str = "upload",
                         max_read_bytes: Optional[int] = -1) -> tuple[dict, list[dict[str, np.ndarray]]]:
    """The decoding sandbox's half of an upload: the file checked exactly as :func:`read_scene_fileobj`
    checks it (:func:`check_file`, attributes, frame groups), then, per frame, where each dataset
    HiMo reads lies in the file (:func:`_location`) or, when its bytes are not its values, the values
    read by libhdf5. The values located are not read here: :func:`scene_from_layout` takes them
    from the upload it holds and validates every frame with :meth:`Frame.build`, as the file read
    would. Returns ``({"attrs", "keys", "frames": [{"key", "file": {name: location}}]}, [{name: array}])``.

    Why: returning the decoded arrays cost the sandbox a second copy of the scene (written by the
    child, mapped by the parent; 30 MB for 5 × 117k points); the values are already in the upload."""
    h5py = _h5py()
    try:
        f = h5py.File(fobj, "r")
    except Exception as exc:
        raise FormatError(label, f"is not a readable HDF5 file ({exc})",
                          "send an OpenSceneFlow .h5 scene; check the upload is complete") from exc
    if max_read_bytes == -1:
        max_read_bytes = max(MIN_READ_BUDGET, MAX_EXPANSION * size)
    with f:
        check_file(f, budget=max_read_bytes)
        attrs = _scalar_attrs(f)
        keys = _frame_keys(f)
        if not keys:
            raise FormatError(label, "has no frame groups",
                              "each frame must be a top-level group named by its timestamp")
        metas, inline = [], []
        for key in keys:
            g = f[key]
            table, arrs = {}, {}
            for name in _READ:
                if name not in g:
                    continue
                loc = _location(h5py, g[name], size)
                if loc is not None:
                    table[name] = loc
                else:
                    arrs[name] = np.asarray(_read(g, name))
            metas.append({"key": key, "file": table})
            inline.append(arrs)
    return {"attrs": attrs, "keys": keys, "frames": metas}, inline


def scene_from_layout(data, layout: dict, inline: list, *, label: str = "upload",
                      sensor_period_s: Optional[float] = None) -> Scene:
    """The parent's half (:func:`scene_layout_fileobj`): the scene of upload ``data`` (bytes or a
    buffer), its located datasets read-only views of ``data``, every frame validated by
    :func:`_frame_from_datasets` as :func:`read_scene_fileobj` would. ``layout`` comes from another
    process and is checked before use: dtypes plain numeric, shapes non-negative ints whose size
    matches ``nbytes``, bytes inside ``data``."""
    import re

    buf = memoryview(data).cast("B")
    keys, frames_meta = layout.get("keys"), layout.get("frames")
    if (not isinstance(keys, list) or not isinstance(frames_meta, list) or len(keys) != len(frames_meta)
            or len(inline) != len(keys) or not all(isinstance(k, str) and k.isdigit() for k in keys)):
        raise FormatError(label, "could not be decoded (the decoder's layout is inconsistent)",
                          "send the file again; report it if it persists")
    attrs = layout.get("attrs") if isinstance(layout.get("attrs"), dict) else {}
    dtype_re = re.compile(r"[<|][iuf][1248]|\|b1")

    def located(key: str, name: str, d) -> np.ndarray:
        where = f"{key}/{name}"
        ok = (isinstance(d, dict) and isinstance(d.get("dtype"), str) and dtype_re.fullmatch(d["dtype"])
              and isinstance(d.get("shape"), list) and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0
                                                         for x in d["shape"])
              and all(isinstance(d.get(k), int) and not isinstance(d.get(k), bool) and d[k] >= 0
                      for k in ("offset", "nbytes")))
        if not ok:
            raise FormatError(where, "could not be decoded (bad location)", "send the file again")
        dt = np.dtype(d["dtype"])
        count = 1
        for x in d["shape"]:
            count *= x  # Python ints: no wrap-around
        if count * dt.itemsize != d["nbytes"] or d["offset"] + d["nbytes"] > len(buf):
            raise FormatError(where, f"bytes [{d['offset']}, {d['offset'] + d['nbytes']}) do not match its "
                              f"shape or lie outside the {len(buf)}-byte file", "the file is truncated; re-export it")
        if dt.kind == "b":  # h5py's bool enum: a byte, 0 or 1 in any file h5py wrote; any other byte is True
            return (np.frombuffer(buf, dtype=np.uint8, count=count, offset=d["offset"]) != 0).reshape(d["shape"])
        return np.frombuffer(buf, dtype=dt, count=count, offset=d["offset"]).reshape(d["shape"])

    frames = []
    for key, meta, arrs in zip(keys, frames_meta, inline):
        table = meta.get("file") if isinstance(meta, dict) else None
        if not isinstance(table, dict) or meta.get("key") != key or not isinstance(arrs, dict):
            raise FormatError(label, "could not be decoded (the decoder's layout is inconsistent)",
                              "send the file again; report it if it persists")

        def read(name, required=False, key=key, table=table, arrs=arrs):
            if name in table:
                return located(key, name, table[name])
            if name in arrs:
                return arrs[name]
            if required:
                raise InputError(f"{key}/{name}", "dataset is missing",
                                 "OpenSceneFlow frames need 'lidar', 'pose' and 'lidar_dt'")
            return None

        frames.append(_frame_from_datasets(key, read))
    return _scene_of(frames, keys, dict(attrs), sensor_period_s, label, label)


def _write_frame(g, frame: Frame) -> None:
    g.create_dataset("lidar", data=frame.points.astype(np.float32))
    g.create_dataset("pose", data=frame.world_T_ego.astype(np.float64))
    g.create_dataset("lidar_dt", data=frame.lidar_dt_s.astype(np.float32))
    g.create_dataset("lidar_id", data=frame.lidar_id.astype(np.uint8))
    if frame.ground_mask is not None:
        g.create_dataset("ground_mask", data=frame.ground_mask.astype(bool))
    if frame.intensity is not None:
        g.create_dataset("intensity", data=frame.intensity.astype(np.float32))
    if frame.ego_next_T_ego is not None:
        g.create_dataset("ego_motion", data=frame.ego_next_T_ego.astype(np.float32))
    gt = frame.gt
    if gt is not None:
        if gt.flow is not None:
            g.create_dataset("flow", data=gt.flow.astype(np.float32))
        g.create_dataset("flow_is_valid", data=gt.flow_is_valid.astype(bool))
        g.create_dataset("flow_category_indices", data=gt.category.astype(np.uint8))
        g.create_dataset("flow_instance_id", data=gt.instance_id.astype(np.int32))
        if gt.undistorted is not None:
            g.create_dataset("gt_undistorted", data=gt.undistorted.astype(np.float32))


def _set_attrs(f, attrs: dict) -> None:
    for k, v in attrs.items():
        if v is None:
            continue
        if isinstance(v, (str, int, float, bool, np.integer, np.floating)):
            f.attrs[k] = v
        else:
            f.attrs[k] = str(v)


def write_scene(scene: Scene, path: str | os.PathLike) -> Path:
    """Write ``scene`` as an OpenSceneFlow HDF5 file (atomically: temp file, then rename)."""
    h5py = _h5py()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        _set_attrs(f, {**scene.attrs, "sensor_period_s": scene.sensor_period_s})
        for frame in scene.frames:
            _write_frame(f.create_group(frame.key), frame)
    os.replace(tmp, path)
    return path


def write_result(result: SceneResult, path: str | os.PathLike, *, scene: Optional[Scene] = None,
                 source: Optional[str | os.PathLike] = None) -> Path:
    """Write HiMo results into a copy of the input scene.

    The copy is of ``source`` (the input file, byte for byte, so every dataset users had is kept)
    when given, else ``scene`` is written first. Per frame, ``lidar_undistorted``, ``comp_dis``,
    ``flow_est`` (and ``dynamic_est``) are added, replacing earlier results of the same names.
    """
    h5py = _h5py()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    if source is not None:
        shutil.copyfile(source, tmp)
    elif scene is not None:
        write_scene(scene, tmp)
    else:
        raise ValueError("write_result needs the input scene or its source file")
    add_results(tmp, result)
    os.replace(tmp, path)
    return path


def add_results(path: str | os.PathLike, result: SceneResult, *, attrs: Optional[dict] = None) -> None:
    """Add (or replace) the result datasets of every frame of ``result`` in the scene file at
    ``path``, in place (``write_result`` does it on a copy); ``attrs``: more root attributes."""
    h5py = _h5py()
    with h5py.File(path, "r+") as f:
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
        f.attrs["himo_estimator"] = result.estimator
        f.attrs["sensor_period_s"] = result.sensor_period_s
        if result.scene_id:  # the scene's own id (an AV2 log's log_id): the leaderboard zip's folder
            f.attrs["himo_scene_id"] = str(result.scene_id)
        for fr in result.frames:
            if fr.key not in f:
                raise InputError(fr.key, "frame of the result is not in the scene file")
            g = f[fr.key]
            n = g["lidar"].shape[0]
            if fr.comp_dis.shape != (n, 3):
                raise ValueError(f"result for frame {fr.key} has {fr.comp_dis.shape[0]} rows for {n} points")
            arrays = (fr.points_undistorted, fr.comp_dis, fr.flow_est, fr.dynamic)
            for name, arr in zip(RESULT_DATASETS, arrays):
                if name in g:
                    del g[name]
                if arr is not None:
                    g.create_dataset(name, data=arr.astype(bool if name == "dynamic_est" else np.float32))


def result_scene_id(path: str | os.PathLike) -> str:
    """The scene id of a result (or scene) file: the AV2 ``log_id`` it was made from, else the id
    ``himo undistort`` recorded (the input scene's), else the file's name without its suffix."""
    h5py = _h5py()
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            attrs = dict(f.attrs)
    except Exception as exc:
        raise FormatError(str(path), f"is not a readable HDF5 file ({exc})") from exc
    for key in ("log_id", "himo_scene_id"):
        v = attrs.get(key)
        if isinstance(v, bytes):
            v = v.decode("utf-8", "replace")
        if isinstance(v, str) and v.strip():
            return v.strip()
    return path.stem


def read_result_arrays(path: str | os.PathLike, name: str = "comp_dis") -> dict[str, np.ndarray]:
    """Per-frame result dataset ``name`` of a result file, keyed by frame key (frames lacking it are skipped)."""
    h5py = _h5py()
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except Exception as exc:
        raise FormatError(str(path), f"is not a readable HDF5 file ({exc})") from exc
    out = {}
    with f:
        check_file(f, budget=None)
        for key in _frame_keys(f):
            if name in f[key]:
                out[key] = np.asarray(f[key][name][()])
    if not out:
        raise InputError(f"{path}:{name}", "no frame has this dataset",
                         "pass a file written by 'himo undistort'")
    return out


def result_estimator(path: str | os.PathLike) -> str:
    """The estimator named in a result file (its ``himo_estimator`` attribute), ``"?"`` if none."""
    h5py = _h5py()
    with h5py.File(path, "r") as f:
        v = f.attrs.get("himo_estimator", "?")
    return v.decode() if isinstance(v, bytes) else str(v)


def read_scene_result(path: str | os.PathLike) -> tuple[Scene, SceneResult]:
    """The scene stored in a result file (of ``himo undistort``/the service) and its SceneResult."""
    from ..errors import HimoError

    scene = read_scene(path)
    arrays = {n: read_result_arrays(path, n) for n in ("lidar_undistorted", "comp_dis", "flow_est")}
    try:
        dyn = read_result_arrays(path, "dynamic_est")
    except HimoError:
        dyn = {}
    for name, per_frame in arrays.items():
        missing = [f.key for f in scene.frames if f.key not in per_frame]
        if missing:
            raise InputError(str(path), f"frame {missing[0]} has no {name!r} ({len(missing)} of "
                             f"{len(scene)} frames lack it)",
                             "pass a complete result file of `himo undistort` (or the service)")
    frames = tuple(FrameResult(key=f.key, points_undistorted=arrays["lidar_undistorted"][f.key],
                               comp_dis=arrays["comp_dis"][f.key], flow_est=arrays["flow_est"][f.key],
                               dynamic=dyn.get(f.key)) for f in scene.frames)
    return scene, SceneResult(scene.scene_id, result_estimator(path), scene.sensor_period_s, frames)
