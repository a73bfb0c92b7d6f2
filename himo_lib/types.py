"""The frame model: one LiDAR sweep (:class:`Frame`), its optional ground truth (:class:`FrameGT`)
and a time-ordered sequence of sweeps (:class:`Scene`).

Conventions (reference-method.md §1.2, §1.4; paper Sec. III):

* Points are float32 metres in the **ego frame at the sweep's reference time** (``timestamp_ns``),
  i.e. already ego-motion compensated as Argoverse 2 delivers them. Only *other* objects' motion is
  left in them, which is what HiMo removes.
* ``lidar_dt_s`` is the per-point firing time in **seconds** after the sweep start (the reference
  stores seconds although its comments say nanoseconds).
* Poses are float64 4×4 homogeneous matrices named by their frames: ``world_T_ego`` maps ego
  coordinates to world coordinates.
* Ground-truth flow is the **full** flow to the next frame, *including* ego motion, exactly as the
  reference's ``flow`` dataset: ``p + flow`` is the point's position at the next sweep, in the next
  sweep's ego frame.

All arrays are validated and converted to their canonical dtype when a frame is built; invalid
input raises :class:`~himo_lib.errors.InputError` naming the field and the fix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np

from .errors import InputError

__all__ = ["Frame", "FrameGT", "Scene", "FrameResult", "SceneResult", "SWEEP_TOLERANCE",
           "MAX_COORD_M", "MAX_POSE_TRANSLATION_M", "MAX_LIDAR_ID", "TIMESTAMP_NS_RANGE",
           "MAX_KEY_LENGTH"]

#: ``lidar_dt`` may exceed the sensor period by this factor before it is rejected. Real sweeps
#: overrun a little: the AV2 sweeps in ../shared/data span 2.65–106.1 ms at a 100.2 ms period.
SWEEP_TOLERANCE = 1.25

#: Largest accepted |x|, |y|, |z| of a point (and of a GT flow / GT undistorted point), metres, in
#: the ego frame. Automotive LiDARs reach at most ~500 m; the real AV2 sweeps in ../shared/data
#: span ±214 m, the simulator ±120 m. 2 km leaves a wide margin for any real sensor, and rejects
#: the garbage coordinates (1e30, a lone point at 3 km) that otherwise only waste memory and time.
MAX_COORD_M = 2000.0

#: Accepted sensor period in seconds (rate 1..100 Hz) for every encoding that carries one (see
#: :mod:`himo_lib.io.wire`; the HDF5 attribute ``sensor_period_s`` too).
SENSOR_PERIOD_RANGE_S = (0.01, 1.0)

#: Largest accepted |translation| of a pose, metres. Poses are in a world/map frame whose origin
#: may be far away (UTM northings reach 1e7 m, ECEF 6.4e6 m), so this bound is much looser than
#: :data:`MAX_COORD_M`; it only keeps products of poses far from float64 overflow.
MAX_POSE_TRANSLATION_M = 1e8

#: ``lidar_id`` is stored as uint8 in the OpenSceneFlow format (reference-method.md §1.2); real
#: rigs have a handful of LiDARs (AV2 2, the Scania truck 6), so 0..255 is the storage bound.
MAX_LIDAR_ID = 255

#: Accepted ``timestamp_ns`` values: a non-negative int64 (ns since the epoch, or a frame number).
TIMESTAMP_NS_RANGE = (0, 2**63 - 1)

#: Frame keys become HDF5 group names and result keys: at most this many characters.
MAX_KEY_LENGTH = 128


def _as_array(name: str, value, dtype, shape_tail: tuple[int, ...], n: Optional[int], *,
              limit: Optional[float] = None, value_range: Optional[tuple[int, int]] = None,
              finite: bool = False) -> np.ndarray:
    """Convert ``value`` to ``dtype`` and check shape ``(n, *shape_tail)``.

    Values are checked *before* the conversion, so nothing wraps or overflows silently: integer
    targets must fit ``value_range`` (default: the target dtype's range; bool targets 0/1), float
    targets with ``finite`` must be finite and, with ``limit``, have ``|v| <= limit``.
    """
    try:
        arr = np.asarray(value)
    except Exception as exc:  # ragged lists, objects numpy cannot read
        raise InputError(name, f"cannot be read as an array ({exc})",
                         "send a rectangular array of numbers") from exc
    target = np.dtype(dtype)
    if arr.dtype.kind not in "biuf" or arr.dtype.itemsize > 8:
        raise InputError(name, f"has dtype {arr.dtype}; expected a numeric array",
                         f"store {name} as {target.name}")
    want_ndim = 1 + len(shape_tail)
    if arr.ndim != want_ndim or tuple(arr.shape[1:]) != shape_tail:
        want = "(" + ", ".join(["N", *map(str, shape_tail)]) + ")"
        raise InputError(name, f"has shape {arr.shape}; expected {want}",
                         f"send {name} as a {want_ndim}-D array of shape {want}")
    if n is not None and arr.shape[0] != n:
        raise InputError(name, f"has {arr.shape[0]} rows for {n} points",
                         "every per-point array must have one row per point")
    if target.kind in "biu" and arr.dtype.kind != "b" and arr.size:
        if arr.dtype.kind == "f":
            if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
                raise InputError(name, "has non-integer values", f"store {name} as integers")
        if value_range is None:
            value_range = (0, 1) if target.kind == "b" else \
                (int(np.iinfo(target).min), int(np.iinfo(target).max))
        lo, hi = value_range
        # compare as Python numbers: no int64/uint64 wrap-around, no float → int overflow
        vmin, vmax = arr.min().item(), arr.max().item()
        if vmin < lo or vmax > hi:
            raise InputError(name, f"has values outside {lo}..{hi} (min {vmin:.6g}, max {vmax:.6g})",
                             f"store {name} as integers in {lo}..{hi}")
    if target.kind == "f" and (finite or limit is not None) and arr.size:
        if arr.dtype.kind == "f":
            _check_finite(name, arr)
        if limit is not None:
            big = np.abs(arr) > limit
            if big.any():
                rows = np.unique(np.nonzero(big)[0])
                raise InputError(name, f"has {rows.size} rows with a coordinate beyond ±{limit:g} m "
                                 f"(first at row {int(rows[0])}, max |value| {float(np.abs(arr).max()):.6g})",
                                 f"values must lie within ±{limit:g} m of the ego vehicle; drop "
                                 "invalid or far returns and check the units are metres")
    return np.ascontiguousarray(arr, dtype=dtype)


def _check_finite(name: str, arr: np.ndarray) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        rows = np.unique(np.nonzero(bad)[0])
        raise InputError(name, f"has {rows.size} rows with NaN/Inf (first at row {int(rows[0])})",
                         "drop invalid returns before sending the sweep")


def _check_pose(name: str, value) -> np.ndarray:
    if value is None:
        raise InputError(name, "is missing", "every frame needs its 4x4 ego-to-world pose")
    try:
        arr = np.asarray(value)
    except Exception as exc:  # ragged lists
        raise InputError(name, f"cannot be read as an array ({exc})", "send a 4x4 matrix") from exc
    if arr.dtype.kind not in "biuf" or arr.dtype.itemsize > 8:
        raise InputError(name, f"has dtype {arr.dtype}; expected numbers", "send a 4x4 float64 matrix")
    if arr.shape != (4, 4):
        raise InputError(name, f"has shape {arr.shape}; expected (4, 4)", "send a 4x4 matrix")
    arr = arr.astype(np.float64)
    _check_finite(name, arr)
    if np.abs(arr[:3, 3]).max() > MAX_POSE_TRANSLATION_M:
        raise InputError(name, f"translation {arr[:3, 3].tolist()} is beyond ±{MAX_POSE_TRANSLATION_M:g} m",
                         "give the translation in metres")
    rot = arr[:3, :3]
    if not np.allclose(arr[3], [0, 0, 0, 1], atol=1e-6):
        raise InputError(name, f"last row is {arr[3].tolist()}; expected [0, 0, 0, 1]")
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-3) or np.linalg.det(rot) < 0:
        raise InputError(name, "rotation block is not a proper rotation matrix",
                         "re-orthonormalise the pose (float32 poses lose precision)")
    return np.ascontiguousarray(arr)


def _timestamp(name: str, value) -> int:
    """``value`` as an int in :data:`TIMESTAMP_NS_RANGE`: ints, integral floats up to 2**53 (exact)
    and decimal strings; never bool, never a float that has lost precision."""
    lo, hi = TIMESTAMP_NS_RANGE
    rng = f"an integer in {lo}..{hi} (int64 nanoseconds)"
    if value is None:
        raise InputError(name, "is missing", "give the sweep start time in ns")
    if isinstance(value, (bool, np.bool_)):
        raise InputError(name, f"{value!r} is a boolean", f"give {rng}")
    if isinstance(value, (int, np.integer)):
        ts = int(value)
    elif isinstance(value, (float, np.floating)):
        v = float(value)
        if not (math.isfinite(v) and v.is_integer() and abs(v) <= 2.0**53):
            raise InputError(name, f"{value!r} is not an exact integer",
                             f"give {rng}, written as an integer (floats above 2**53 lose nanoseconds)")
        ts = int(v)
    elif isinstance(value, (str, bytes)):
        txt = value.decode("ascii", "replace") if isinstance(value, bytes) else value
        txt = txt.strip()
        if not (0 < len(txt) <= 20 and txt.lstrip("-").isdigit() and txt.lstrip("-").isascii()):
            raise InputError(name, f"{value[:40]!r} is not an integer", f"give {rng}")
        ts = int(txt)
    else:
        raise InputError(name, f"has type {type(value).__name__}; expected an integer", f"give {rng}")
    if not lo <= ts <= hi:
        raise InputError(name, f"{ts} is outside {lo}..{hi}", f"give {rng}")
    return ts


def _key(name: str, value) -> str:
    """A frame key usable as an HDF5 group name: 1..MAX_KEY_LENGTH printable characters, no '/'."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        value = str(int(value))
    fix = (f"use 1..{MAX_KEY_LENGTH} printable characters without '/' (e.g. the timestamp), "
           "unique per frame")
    if not isinstance(value, str):
        raise InputError(name, f"has type {type(value).__name__}; expected a string", fix)
    if not 0 < len(value) <= MAX_KEY_LENGTH:
        raise InputError(name, f"has {len(value)} characters (at most {MAX_KEY_LENGTH})", fix)
    if "/" in value or not value.isprintable() or value in (".", ".."):
        raise InputError(name, f"{value[:40]!r} contains '/', a control character or is '.'/'..'", fix)
    return value


@dataclass(frozen=True, eq=False)
class FrameGT:
    """Ground truth of one frame, in the reference's conventions (reference-method.md §1.2).

    Attributes:
        flow: (N, 3) float32 metres, or None (the last frame of a recorded log). **Full** flow
            over one sensor period to the next frame, including ego motion: ``p + flow`` is the
            point's position at the next sweep in the next sweep's ego frame.
        flow_is_valid: (N,) bool. False where the flow is unknown (track missing in the next frame).
        instance_id: (N,) int32. 0 = background, otherwise a per-scene track index.
        category: (N,) uint8. 0 = none, 1..30 = av2 ``AnnotationCategories`` in alphabetical
            order (see :mod:`himo_lib.categories`).
        undistorted: (N, 3) float32 metres or None. Exact undistorted position of every point
            (simulator only): where the surface point is at the sweep's last firing time, in the
            ego frame of the sweep's reference time.
    """

    flow: Optional[np.ndarray]
    flow_is_valid: np.ndarray
    instance_id: np.ndarray
    category: np.ndarray
    undistorted: Optional[np.ndarray] = None

    def validated(self, n: int, prefix: str) -> "FrameGT":
        flow = None
        if self.flow is not None:
            flow = _as_array(f"{prefix}flow", self.flow, np.float32, (3,), n, finite=True,
                             limit=MAX_COORD_M)
        undist = None
        if self.undistorted is not None:
            undist = _as_array(f"{prefix}undistorted", self.undistorted, np.float32, (3,), n,
                               finite=True, limit=MAX_COORD_M)
        return FrameGT(
            flow=flow,
            flow_is_valid=_as_array(f"{prefix}flow_is_valid", self.flow_is_valid, bool, (), n),
            instance_id=_as_array(f"{prefix}flow_instance_id", self.instance_id, np.int32, (), n),
            category=_as_array(f"{prefix}flow_category_indices", self.category, np.uint8, (), n),
            undistorted=undist,
        )


@dataclass(frozen=True, eq=False)
class Frame:
    """One LiDAR sweep (all LiDARs of the rig merged), ego-motion compensated to its reference time.

    Attributes:
        timestamp_ns: sweep reference time (its start), integer nanoseconds. For files whose
            frame keys are not times (Scania frame numbers) this is the key as an integer.
        points: (N, 3) float32 metres, ego frame at ``timestamp_ns``.
        lidar_dt_s: (N,) float32 seconds, firing time of each point after the sweep start, ≥ 0.
        lidar_id: (N,) uint8, which LiDAR of the rig measured the point.
        world_T_ego: (4, 4) float64, ego → world at ``timestamp_ns``.
        intensity: (N,) float32 or None, return intensity (sensor units).
        ground_mask: (N,) bool or None, True = ground.
        ego_next_T_ego: (4, 4) float64 or None, ego motion to the next frame,
            ``inv(world_T_ego[t+1]) @ world_T_ego[t]`` (the reference's ``ego_motion``). Only needed
            on the last frame of a scene, where there is no next pose to compute it from.
        gt: ground truth or None.
        key: the frame's group name in an OpenSceneFlow file (defaults to ``str(timestamp_ns)``).
    """

    timestamp_ns: int
    points: np.ndarray
    lidar_dt_s: np.ndarray
    lidar_id: np.ndarray
    world_T_ego: np.ndarray
    intensity: Optional[np.ndarray] = None
    ground_mask: Optional[np.ndarray] = None
    ego_next_T_ego: Optional[np.ndarray] = None
    gt: Optional[FrameGT] = None
    key: str = ""

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @classmethod
    def build(cls, *, prefix: str = "", **kwargs) -> "Frame":
        """Validate and canonicalise every field; raise :class:`InputError` on bad input.

        ``prefix`` is prepended to field names in error messages (e.g. ``"frames[3]."``).
        """
        p = prefix
        if kwargs.get("points") is None:
            raise InputError(f"{p}lidar", "is missing", "every frame needs its (N, 3) points")
        points = _as_array(f"{p}lidar", kwargs["points"], np.float32, (3,), None, finite=True,
                           limit=MAX_COORD_M)
        n = points.shape[0]
        if n == 0:
            raise InputError(f"{p}lidar", "has no points", "drop empty sweeps before sending")
        if kwargs.get("lidar_dt_s") is None:
            raise InputError(f"{p}lidar_dt", "is missing",
                             "HiMo needs each point's firing time in seconds after the sweep start")
        dt = _as_array(f"{p}lidar_dt", kwargs["lidar_dt_s"], np.float32, (), n, finite=True)
        if (dt < 0).any():
            raise InputError(f"{p}lidar_dt", f"has {int((dt < 0).sum())} negative values "
                             f"(min {float(dt.min()):.6g} s)",
                             "measure times from the sweep start (subtract the earliest time)")
        lidar_id = kwargs.get("lidar_id")
        if lidar_id is None:
            lidar_id = np.zeros(n, np.uint8)
        lid = _as_array(f"{p}lidar_id", lidar_id, np.uint8, (), n, value_range=(0, MAX_LIDAR_ID))
        pose = _check_pose(f"{p}pose", kwargs.get("world_T_ego"))
        intensity = kwargs.get("intensity")
        if intensity is not None:
            intensity = _as_array(f"{p}intensity", intensity, np.float32, (), n, finite=True)
        ground = kwargs.get("ground_mask")
        if ground is not None:
            ground = _as_array(f"{p}ground_mask", ground, bool, (), n)
        ego_next = kwargs.get("ego_next_T_ego")
        if ego_next is not None:
            ego_next = _check_pose(f"{p}ego_motion", ego_next)
        gt = kwargs.get("gt")
        if gt is not None:
            gt = gt.validated(n, p)
        ts = _timestamp(f"{p}timestamp_ns", kwargs.get("timestamp_ns"))
        key = _key(f"{p}key", kwargs.get("key") or str(ts))
        unknown = set(kwargs) - {"points", "lidar_dt_s", "lidar_id", "world_T_ego", "intensity",
                                 "ground_mask", "ego_next_T_ego", "gt", "timestamp_ns", "key"}
        if unknown:
            raise TypeError(f"Frame.build got unknown fields {sorted(unknown)}")
        return cls(timestamp_ns=ts, points=points, lidar_dt_s=dt, lidar_id=lid,
                   world_T_ego=pose, intensity=intensity, ground_mask=ground,
                   ego_next_T_ego=ego_next, gt=gt, key=key)

    def with_(self, **changes) -> "Frame":
        """A copy with some fields replaced (no re-validation; use :meth:`build` for untrusted data)."""
        return replace(self, **changes)


@dataclass(frozen=True, eq=False)
class Scene:
    """A time-ordered sequence of frames from one rig, and the sensor period.

    Attributes:
        frames: frames in strictly increasing ``timestamp_ns``.
        sensor_period_s: T_sensor, seconds per full sweep (1 / rotation rate). HiMo turns flow
            into velocity with it (paper Eq. 2). It is taken from the data, never hard-coded.
        scene_id: the log / file name.
        attrs: free-form provenance (simulator seed, rig, source file), JSON-serialisable values.
    """

    frames: tuple[Frame, ...]
    sensor_period_s: float
    scene_id: str = "scene"
    attrs: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "frames", tuple(self.frames))
        if not self.frames:
            raise InputError("frames", "scene has no frames")
        try:
            if isinstance(self.sensor_period_s, (bool, np.bool_, str, bytes)):
                raise TypeError
            period = float(self.sensor_period_s)
        except (TypeError, ValueError, OverflowError):
            raise InputError("sensor_period_s", f"{self.sensor_period_s!r} is not a number") from None
        if not np.isfinite(period) or not (1e-3 <= period <= 10.0):
            raise InputError("sensor_period_s", f"{period!r} s is outside 0.001..10 s",
                             "give the LiDAR rotation period, e.g. 0.1 for 10 Hz")
        object.__setattr__(self, "sensor_period_s", period)
        ts = [f.timestamp_ns for f in self.frames]
        for i in range(1, len(ts)):
            if ts[i] <= ts[i - 1]:
                raise InputError(f"frames[{i}].timestamp_ns",
                                 f"{ts[i]} is not after the previous frame's {ts[i - 1]}",
                                 "frames must be in strictly increasing time order")
        seen: dict[str, int] = {}
        for i, f in enumerate(self.frames):
            if f.key and f.key in seen:
                raise InputError(f"frames[{i}].key", f"{f.key[:40]!r} is also the key of frames[{seen[f.key]}]",
                                 "give every frame a unique key (default: its timestamp)")
            seen[f.key] = i
        limit = SWEEP_TOLERANCE * period
        for i, f in enumerate(self.frames):
            mx = float(f.lidar_dt_s.max())
            if mx > limit:
                raise InputError(f"frames[{i}].lidar_dt",
                                 f"max {mx:.6g} s is longer than the sweep ({period:g} s period)",
                                 "lidar_dt must be seconds after the sweep start (convert ns to s), "
                                 "or the sensor rate is wrong")

    def __len__(self) -> int:
        return len(self.frames)

    def require_frames(self, n: int, what: str) -> None:
        """Raise if the scene has fewer than ``n`` frames (e.g. scene flow needs two)."""
        if len(self.frames) < n:
            raise InputError("frames", f"scene has {len(self.frames)} frame(s); {what} needs at least {n}",
                             "send consecutive sweeps of the same log together")


@dataclass(frozen=True, eq=False)
class FrameResult:
    """HiMo output for one frame; arrays are in the input's point order, one row per input point.

    Attributes:
        key: the frame's key (group name) in the scene.
        points_undistorted: (N, 3) float32 metres, ego frame at the reference time: ``p + comp_dis``
            (written as ``lidar_undistorted``).
        comp_dis: (N, 3) float32 metres, the correction vector D (paper Eq. 1).
        flow_est: (N, 3) float32 metres, estimated **residual** flow (ego motion removed) over one
            sensor period.
        dynamic: (N,) bool or None, the estimator's per-point dynamic flag.
    """

    key: str
    points_undistorted: np.ndarray
    comp_dis: np.ndarray
    flow_est: np.ndarray
    dynamic: Optional[np.ndarray] = None


@dataclass(frozen=True, eq=False)
class SceneResult:
    """HiMo output for a scene: one :class:`FrameResult` per input frame, in order."""

    scene_id: str
    estimator: str
    sensor_period_s: float
    frames: tuple[FrameResult, ...]
    timings_s: dict = field(default_factory=dict)
