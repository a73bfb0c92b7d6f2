"""Raw (not ego-motion compensated) LiDAR sweeps: de-skewing and the Ouster reader.

HiMo's frame model (:mod:`himo_lib.types`) expects sweeps that are already ego-motion compensated
to their reference time, as Argoverse 2 delivers them (reference-method.md §1.4): HiMo then removes
only the motion of *other* objects. A raw sweep straight from a spinning LiDAR is not: every point
is expressed in the sensor frame *at its own firing time*, so the ego's own motion during the
~0.1 s sweep smears the cloud. This module removes that ego part:

    p_ref = inv(world_T_ego(t_ref)) · world_T_ego(t_p) · ego_T_sensor · p_sensor

with ``world_T_ego(t)`` SE(3)-interpolated (slerp + linear translation,
:func:`himo_lib.geometry.interpolate_poses`) from the given poses, extrapolated at the velocity of
the nearest pose interval outside them.

**Reference time convention.** :func:`frame_from_raw_sweep` and :func:`read_ouster` use the
**sweep start** (the earliest point time) as the reference time, as AV2 does: the frame's
``timestamp_ns`` is the first firing time, ``lidar_dt_s`` = time since then (≥ 0), and
``world_T_ego`` is the pose at that instant. HiMo's correction later moves points *forward* to the
last firing time (reference-method.md §2.1); that is a separate, object-motion step.

Only :func:`read_ouster` needs the optional ``ouster-sdk`` package (``pip install 'himo[raw]'``);
it is imported lazily inside the function.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import ConfigError, FormatError, InputError
from ..geometry import interpolate_poses, inv_se3
from ..types import Frame, Scene

__all__ = ["deskew_sweep", "reskew_sweep", "frame_from_raw_sweep", "read_kitti_poses", "read_poses",
           "read_ouster"]

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# De-skewing
# --------------------------------------------------------------------------------------------

def _check_times(name: str, value, n: Optional[int] = None) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != 1:
        raise InputError(name, f"has shape {arr.shape}; expected (N,) integer nanoseconds")
    if n is not None and arr.shape[0] != n:
        raise InputError(name, f"has {arr.shape[0]} entries for {n} points",
                         "give one firing time per point")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)):
            raise InputError(name, "has NaN/Inf values")
        arr = np.round(arr)
    elif arr.dtype.kind not in "iu":
        raise InputError(name, f"has dtype {arr.dtype}; expected int64 nanoseconds")
    return np.ascontiguousarray(arr, dtype=np.int64)


def _check_poses(name: str, value, m: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (m, 4, 4):
        raise InputError(name, f"has shape {arr.shape}; expected ({m}, 4, 4)",
                         "give one 4x4 world_T_ego pose per pose time")
    if not np.all(np.isfinite(arr)):
        raise InputError(name, "has NaN/Inf values")
    return arr


def _relative_transforms(query_ns: np.ndarray, pose_times_ns, world_T_ego_poses,
                         reference_time_ns: int, ego_T_sensor) -> np.ndarray:
    """``ref_T_sensor(t) = inv(world_T_ego(t_ref)) · world_T_ego(t) · ego_T_sensor`` for each
    query time, (K, 4, 4) float64.

    Times are made relative to ``reference_time_ns`` in int64 *before* the conversion to float64:
    epoch nanoseconds (~1.7e18) have only ~256 ns resolution as float64, relative ones are exact.
    """
    ego_T_sensor = np.asarray(ego_T_sensor, dtype=np.float64)
    if ego_T_sensor.shape != (4, 4) or not np.all(np.isfinite(ego_T_sensor)):
        raise InputError("ego_T_sensor", f"has shape {ego_T_sensor.shape}; expected a finite (4, 4)")
    ref = int(reference_time_ns)
    if pose_times_ns is None and world_T_ego_poses is None:
        # No poses: a static sensor; only the mounting transform is applied.
        return np.broadcast_to(ego_T_sensor, (query_ns.size, 4, 4)).copy()
    if pose_times_ns is None or world_T_ego_poses is None:
        raise InputError("pose_times_ns" if pose_times_ns is None else "world_T_ego_poses",
                         "is missing while the other is given", "give both or neither")
    pt = _check_times("pose_times_ns", pose_times_ns)
    poses = _check_poses("world_T_ego_poses", world_T_ego_poses, pt.size)
    if pt.size == 0:
        raise InputError("pose_times_ns", "is empty", "give at least one pose")
    if pt.size == 1:
        # One pose: no motion can be inferred; the ego frame is constant over the sweep.
        return np.broadcast_to(ego_T_sensor, (query_ns.size, 4, 4)).copy()
    if np.any(np.diff(pt) <= 0):
        raise InputError("pose_times_ns", "is not strictly increasing",
                         "sort the poses by time and drop duplicates")
    rel_pose_t = (pt - ref).astype(np.float64)
    rel_q = np.concatenate([[0.0], (query_ns - ref).astype(np.float64)])
    world_T_ego = interpolate_poses(rel_pose_t, poses, rel_q)
    ref_T_world = inv_se3(world_T_ego[0])
    return np.einsum("ij,kjl,lm->kim", ref_T_world, world_T_ego[1:], ego_T_sensor)


def _apply_grouped(transforms: np.ndarray, inverse: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``transforms[inverse[i]]`` to ``points[i]`` (float64 maths, float32 out)."""
    p = np.asarray(points, dtype=np.float64)
    rot = transforms[:, :3, :3][inverse]          # (N, 3, 3) gather: 72 bytes/point, fine at 130k
    trans = transforms[:, :3, 3][inverse]
    out = np.einsum("nij,nj->ni", rot, p) + trans
    return out.astype(np.float32)


def _check_points(name: str, points) -> np.ndarray:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3 or p.dtype.kind not in "iuf":
        raise InputError(name, f"has shape {p.shape} / dtype {p.dtype}; expected (N, 3) floats")
    if not np.all(np.isfinite(p)):
        raise InputError(name, "has NaN/Inf rows", "drop invalid returns first")
    return p


def deskew_sweep(points_sensor, point_times_ns, pose_times_ns, world_T_ego_poses, *,
                 reference_time_ns: int, ego_T_sensor=np.eye(4)) -> np.ndarray:
    """Ego-motion compensate a raw sweep into the ego frame at ``reference_time_ns``.

    ``p_ref = inv(world_T_ego(t_ref)) · world_T_ego(t_p) · ego_T_sensor · p``, the pose at each
    point's time SE(3)-interpolated (extrapolated outside the pose times at the nearest interval's
    velocity).

    Args:
        points_sensor: (N, 3) metres, each point in the sensor frame at its own firing time.
        point_times_ns: (N,) int64 firing time of each point (same clock as the poses).
        pose_times_ns: (M,) int64 strictly increasing pose times, or None (static sensor).
        world_T_ego_poses: (M, 4, 4) ego → world poses at ``pose_times_ns``, or None. (These are
            ego poses; with the default ``ego_T_sensor = I`` ego and sensor coincide.) With a
            single pose the sweep is treated as static.
        reference_time_ns: the time whose ego frame the output is expressed in.
        ego_T_sensor: (4, 4) sensor → ego mounting transform.
    Returns:
        (N, 3) float32 points in the ego frame at ``reference_time_ns``.

    The transform is evaluated once per *unique* point time (an Ouster scan has one time per
    column, 1024 of them, for ~130k points) and gathered per point.
    """
    p = _check_points("points_sensor", points_sensor)
    t = _check_times("point_times_ns", point_times_ns, p.shape[0])
    uniq, inverse = np.unique(t, return_inverse=True)
    transforms = _relative_transforms(uniq, pose_times_ns, world_T_ego_poses,
                                      reference_time_ns, ego_T_sensor)
    return _apply_grouped(transforms, inverse.reshape(-1), p)


def reskew_sweep(points_ego, point_times_ns, pose_times_ns, world_T_ego_poses, *,
                 reference_time_ns: int, ego_T_sensor=np.eye(4)) -> np.ndarray:
    """The exact inverse of :func:`deskew_sweep`: from the reference ego frame back to each point's
    sensor frame at its firing time (``p = inv(ref_T_sensor(t_p)) · p_ref``).

    Useful to synthesise raw sweeps from compensated ones (simulation, tests). Same arguments as
    :func:`deskew_sweep`; returns (N, 3) float32 sensor-frame points.
    """
    p = _check_points("points_ego", points_ego)
    t = _check_times("point_times_ns", point_times_ns, p.shape[0])
    uniq, inverse = np.unique(t, return_inverse=True)
    transforms = _relative_transforms(uniq, pose_times_ns, world_T_ego_poses,
                                      reference_time_ns, ego_T_sensor)
    inv = np.empty_like(transforms)
    rt = np.transpose(transforms[:, :3, :3], (0, 2, 1))
    inv[:, :3, :3] = rt
    inv[:, :3, 3] = -np.einsum("kij,kj->ki", rt, transforms[:, :3, 3])
    inv[:, 3] = (0.0, 0.0, 0.0, 1.0)
    return _apply_grouped(inv, inverse.reshape(-1), p)


def frame_from_raw_sweep(points_sensor, point_times_ns, pose_times_ns=None,
                         world_T_ego_poses=None, *, ego_T_sensor=np.eye(4), lidar_id=None,
                         intensity=None, key: str = "", prefix: str = "",
                         reference_time_ns: Optional[int] = None) -> Frame:
    """Build a :class:`~himo_lib.types.Frame` from a raw sweep.

    Reference time = the **sweep start**, i.e. the earliest point time (the AV2 convention):
    ``timestamp_ns`` = that time, ``lidar_dt_s`` = (point time − sweep start) in seconds,
    ``points`` = :func:`deskew_sweep` to that time, ``world_T_ego`` = the interpolated pose there
    (identity when no poses are given: a static sensor, nothing is de-skewed).

    ``reference_time_ns`` overrides the sweep start (e.g. the first *column* time of a scan whose
    first columns returned nothing); it must not be after the earliest point.
    ``lidar_id`` defaults to 0 for every point (as :meth:`Frame.build`).
    """
    p = _check_points(f"{prefix}lidar", points_sensor)
    if p.shape[0] == 0:
        raise InputError(f"{prefix}lidar", "has no points", "drop empty sweeps")
    t = _check_times(f"{prefix}point_times_ns", point_times_ns, p.shape[0])
    t0 = int(t.min()) if reference_time_ns is None else int(reference_time_ns)
    if t0 > int(t.min()):
        raise InputError(f"{prefix}reference_time_ns", f"{t0} is after the first point ({int(t.min())})",
                         "the reference is the sweep start; lidar_dt must be >= 0")
    pts = deskew_sweep(p, t, pose_times_ns, world_T_ego_poses, reference_time_ns=t0,
                       ego_T_sensor=ego_T_sensor)
    if world_T_ego_poses is None or np.asarray(world_T_ego_poses).shape[0] == 0:
        pose = np.eye(4)
    else:
        poses = np.asarray(world_T_ego_poses, dtype=np.float64)
        pt = _check_times("pose_times_ns", pose_times_ns)
        if poses.shape[0] == 1:
            pose = poses[0]
        else:
            pose = interpolate_poses((pt - t0).astype(np.float64), poses, np.zeros(1))[0]
    dt = ((t - t0).astype(np.float64) * 1e-9).astype(np.float32)
    return Frame.build(prefix=prefix, timestamp_ns=t0, points=pts, lidar_dt_s=dt,
                       lidar_id=lidar_id, world_T_ego=pose, intensity=intensity, key=key)


# --------------------------------------------------------------------------------------------
# Poses file
# --------------------------------------------------------------------------------------------

def read_kitti_poses(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI odometry pose file: one 3×4 row-major pose per line → (K, 4, 4) float64."""
    path = Path(path)
    if not path.is_file():
        raise InputError(str(path), "pose file does not exist")
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise FormatError(str(path), f"is not a KITTI pose file ({exc})",
                          "one pose per line: 12 numbers, the 3x4 matrix row by row") from exc
    if rows.shape[1] != 12 or rows.shape[0] == 0:
        raise FormatError(str(path), f"has {rows.shape[1]} numbers per line; expected 12",
                          "one pose per line: 12 numbers, the 3x4 matrix row by row")
    poses = np.zeros((rows.shape[0], 4, 4))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    return poses


_POSE_FORMATS = ("kitti", "tum", "csv")
_CSV_COLUMNS = ("timestamp_ns", "x", "y", "z", "qx", "qy", "qz", "qw")


def _pose_format(path: Path) -> str:
    """``kitti`` (12 numbers per line), ``tum`` (8 numbers: time in s, xyz, qx qy qz qw) or ``csv``
    (a header naming the columns), from the first non-comment line."""
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for line in f:
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            if "," in line:
                return "csv"
            n = len(line.split())
            if n == 12:
                return "kitti"
            if n == 8:
                return "tum"
            raise FormatError(str(path), f"first pose line has {n} numbers",
                              "use KITTI (12 numbers: the 3x4 matrix row by row), TUM (8: t[s] x y z "
                              "qx qy qz qw) or a CSV with header " + ",".join(_CSV_COLUMNS))
    raise FormatError(str(path), "holds no poses", "one pose per line (KITTI, TUM or CSV)")


def read_poses(path: str | os.PathLike, fmt: str = "auto") -> tuple[Optional[np.ndarray], np.ndarray]:
    """Read a pose file: KITTI, TUM or CSV → (times_ns or None, (K, 4, 4) float64 world_T_ego).

    * KITTI odometry: one 3×4 row-major pose per line, **one per scan**, no times (→ None).
    * TUM RGB-D: ``t x y z qx qy qz qw`` per line, t in seconds (``#`` comments allowed).
    * CSV: a header with ``timestamp_ns`` (or ``timestamp_s``), ``x, y, z, qx, qy, qz, qw``
      (any order, other columns ignored).

    Timestamped poses are interpolated at each point's time, so they must be on the recording's
    clock (for Ouster: the sensor's column timestamps, ns).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(str(path), "pose file does not exist", "check the --poses path")
    if fmt == "auto":
        fmt = _pose_format(path)
    if fmt not in _POSE_FORMATS:
        raise ConfigError(f"pose format {fmt!r}; expected one of auto, {', '.join(_POSE_FORMATS)}")
    if fmt == "kitti":
        return None, read_kitti_poses(path)
    if fmt == "tum":
        try:
            rows = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
        except ValueError as exc:
            raise FormatError(str(path), f"is not a TUM pose file ({exc})",
                              "one pose per line: t[s] x y z qx qy qz qw") from exc
        if rows.shape[1] != 8:
            raise FormatError(str(path), f"has {rows.shape[1]} numbers per line; expected 8",
                              "one pose per line: t[s] x y z qx qy qz qw")
        times = np.round(rows[:, 0] * 1e9).astype(np.int64)
        xyz, q = rows[:, 1:4], rows[:, 4:8]
    else:
        import csv

        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            cols = [c.strip() for c in (reader.fieldnames or [])]
            tcol = "timestamp_ns" if "timestamp_ns" in cols else ("timestamp_s" if "timestamp_s" in cols else None)
            missing = [c for c in _CSV_COLUMNS[1:] if c not in cols] + ([] if tcol else ["timestamp_ns"])
            if missing:
                raise FormatError(str(path), f"CSV header lacks {', '.join(missing)}",
                                  "header: " + ",".join(_CSV_COLUMNS) + " (or timestamp_s)")
            tlist, rows = [], []
            try:
                for row in reader:
                    r = {k.strip(): v for k, v in row.items() if k is not None}
                    # ns since an epoch exceed float64's 53 bits: parse them as integers
                    tlist.append(int(r[tcol]) if tcol == "timestamp_ns" else round(float(r[tcol]) * 1e9))
                    rows.append([float(r[c]) for c in _CSV_COLUMNS[1:]])
            except (TypeError, ValueError, AttributeError) as exc:
                raise FormatError(str(path), f"row {len(rows) + 2} has a value that is not a number ({exc})",
                                  "every row: numbers in every column of the header "
                                  "(timestamp_ns an integer)") from exc
        if not rows:
            raise FormatError(str(path), "holds no poses", "one pose per row after the header")
        a = np.asarray(rows, dtype=np.float64)
        times = np.asarray(tlist, dtype=np.int64)
        xyz, q = a[:, 0:3], a[:, 3:7]
    if not (np.isfinite(xyz).all() and np.isfinite(q).all()):
        raise FormatError(str(path), "has a NaN or infinite pose value", "drop or fix that pose")
    norm = np.linalg.norm(q, axis=1)
    if (np.abs(norm - 1.0) > 1e-3).any():
        raise FormatError(str(path), f"pose {int(np.argmax(np.abs(norm - 1)))} has a quaternion of norm "
                          f"{norm[np.argmax(np.abs(norm - 1))]:.4f}", "quaternions must be unit (qx qy qz qw)")
    if (np.diff(times) <= 0).any():
        raise FormatError(str(path), "pose times are not strictly increasing",
                          "sort the poses by time and drop duplicates")
    from scipy.spatial.transform import Rotation

    poses = np.tile(np.eye(4), (len(times), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(q / norm[:, None]).as_matrix()  # scalar-last (x, y, z, w)
    poses[:, :3, 3] = xyz
    return times, poses


# --------------------------------------------------------------------------------------------
# Ouster (ouster-sdk 1.0.x)
# --------------------------------------------------------------------------------------------

_POSE_TIMES = ("mid", "start", "end")


def _ouster():
    try:
        import ouster.sdk as osdk
        from ouster.sdk import core
    except ImportError as exc:
        raise ConfigError("reading Ouster pcap/OSF recordings needs the optional ouster-sdk "
                          "package: pip install 'himo[raw]'") from exc
    return osdk, core


def _period_from_info(info) -> Optional[float]:
    fps = getattr(getattr(info, "format", None), "fps", None)
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        fps = None
    if fps and fps > 0:
        return 1.0 / fps
    mode = str(getattr(getattr(info, "config", None), "lidar_mode", "") or "")
    if "x" in mode:  # "1024x10" = 1024 columns at 10 Hz
        try:
            return 1.0 / float(mode.split("x")[-1])
        except ValueError:
            return None
    return None


def _lidar_origin(info, ego_T_sensor: np.ndarray) -> list[float]:
    """The LiDAR's optical centre in the ego frame, metres (the ray origin the auto-labeller's
    DUFOMap needs): ``ego_T_sensor`` applied to the translation of ouster-sdk's
    ``lidar_to_sensor_transform`` (millimetres; 36 mm up for the OS-1). The beams start a further
    ~16 mm off that axis (``lidar_origin_to_beam_origin_mm``), far below a map voxel; ignored."""
    try:
        lts = np.asarray(info.lidar_to_sensor_transform, dtype=np.float64)[:3, 3] * 1e-3
        if not np.all(np.isfinite(lts)):
            raise ValueError
    except (AttributeError, TypeError, ValueError, IndexError):
        lts = np.zeros(3)
    o = ego_T_sensor[:3, :3] @ lts + ego_T_sensor[:3, 3]
    return [float(v) for v in o]


def read_ouster(source_path: str | os.PathLike, *, meta_path: str | os.PathLike | None = None,
                poses_path: str | os.PathLike | None = None, pose_time: str = "mid",
                sensor_period_s: Optional[float] = None, use_extrinsics: bool = True) -> Scene:
    """Read an Ouster recording (pcap + JSON metadata, or OSF) into a de-skewed :class:`Scene`.

    One frame per scan (LidarFrame), one point per non-zero-range pixel, ``lidar_id`` = 1.

    Args:
        source_path: ``.pcap`` or ``.osf`` file (anything ``ouster.sdk.open_source`` opens).
        meta_path: sensor metadata JSON (needed for pcap unless it sits next to it under the
            name ouster-sdk looks for).
        poses_path: a pose file (:func:`read_poses`): KITTI with one ``world_T_ego`` pose per
            scan (e.g. KISS-ICP output), or TUM/CSV poses timestamped on the sensor's clock.
            Without it the sensor is assumed **static**: identity poses, no de-skew; a warning is
            logged and stored in ``scene.attrs["himo_warning"]`` (``attrs["poses"]`` says so too).
        pose_time: where in scan k pose k sits: ``"mid"`` (default; KISS-ICP and ouster-sdk's
            tests: (first + last valid column time) / 2), ``"start"`` or ``"end"``. Poses are
            interpolated between and extrapolated beyond these times.
        sensor_period_s: T_sensor; default from the metadata (``1024x10`` → 0.1 s), else the
            median scan spacing.
        use_extrinsics: use the metadata's ``sensor_to_body`` as ``ego_T_sensor`` (the ego frame
            is Ouster's "body" frame). Identity for the OS-1-128 test file.

    Frame conventions: ``timestamp_ns`` = the first valid column's time (the sweep start, sensor
    clock), ``lidar_dt_s`` from there, points de-skewed to that instant (see module doc).
    Point order: column-major over the *staggered* scan (by measurement column, i.e. firing
    order; beams 0..H-1 within a column). ``intensity`` = SIGNAL, or REFLECTIVITY when the
    profile has no SIGNAL field.

    Raises:
        ConfigError: ouster-sdk is not installed, or ``pose_time`` is unknown.
        InputError / FormatError: missing or unreadable files, pose count ≠ scan count.
    """
    if pose_time not in _POSE_TIMES:
        raise ConfigError(f"pose_time={pose_time!r}; expected one of {', '.join(_POSE_TIMES)}")
    osdk, core = _ouster()
    source_path = Path(source_path)
    if not source_path.is_file():
        raise InputError(str(source_path), "file does not exist")
    kwargs = {}
    is_osf = source_path.suffix.lower() == ".osf"
    if meta_path is not None:
        meta_path = Path(meta_path)
        if not meta_path.is_file():
            raise InputError(str(meta_path), "metadata file does not exist", "check the --meta path")
        if is_osf:  # ouster-sdk's OSF source takes no 'meta': the file embeds the sensor info
            raise InputError(str(meta_path), "an OSF recording carries its own sensor metadata",
                             "drop --meta for .osf files (it is for .pcap)")
        kwargs["meta"] = [str(meta_path)]
    try:
        source = osdk.open_source(str(source_path), **kwargs)
    except Exception as exc:
        fix = ("pass the sensor metadata with --meta FILE.json (library: meta_path=)" if not is_osf
               else "check the file is a complete Ouster OSF recording")
        raise FormatError(str(source_path), f"cannot be opened by ouster-sdk ({exc})", fix) from exc

    try:
        infos = list(source.sensor_info)
        if len(infos) != 1:
            raise InputError(str(source_path), f"holds {len(infos)} sensors",
                             "read_ouster reads single-sensor recordings")
        info = infos[0]
        xyz_lut = core.XYZLut(info, use_extrinsics=False)
        ego_T_sensor = np.asarray(info.sensor_to_body, dtype=np.float64) if use_extrinsics \
            else np.eye(4)
        scans = []  # (col_times_ns (W,), valid-pixel mask (H,W), xyz (H,W,3), intensity, id)
        for frame_set in source:
            lf = frame_set[0] if len(frame_set) else None
            if lf is None:
                continue
            # Pixel (row, col) of a LidarFrame field is *staggered*: column j holds the returns
            # of measurement block j (``measurement_id[j]``), fired together at
            # ``timestamp[j]`` across all beams. XYZLut takes exactly this staggered range image
            # (its per-pixel direction tables include each beam's azimuth offset), so xyz[:, j]
            # and timestamp[j] refer to the same firing. ``core.destagger`` only shifts rows
            # (pixel_shift_by_row, e.g. 24/16/8/0 px) to make a picture; destaggered column j
            # mixes several firing times, so it must NOT be paired with timestamp[j]. We never
            # destagger.
            col_t = np.asarray(lf.timestamp, dtype=np.uint64).astype(np.int64)
            col_valid = (np.asarray(lf.status) & 0x1).astype(bool) & (col_t > 0)
            rng = np.asarray(lf.field(core.ChanField.RANGE))
            valid = (rng > 0) & col_valid[None, :]
            if not valid.any():
                log.warning("%s: scan %s has no valid returns; skipped", source_path,
                            lf.frame_id)
                continue
            xyz = np.asarray(xyz_lut(rng), dtype=np.float64)
            inten = None
            for fld in ("SIGNAL", "REFLECTIVITY"):
                if lf.has_field(fld):
                    inten = np.asarray(lf.field(fld), dtype=np.float32)
                    break
            scans.append((col_t, col_valid, valid, xyz, inten, int(lf.frame_id)))
    finally:
        try:
            source.close()
        except Exception:  # pragma: no cover - closing is best effort
            pass
    if not scans:
        raise FormatError(str(source_path), "holds no scans with valid returns")

    # Pose time of each scan, from its valid column times.
    starts = np.array([int(c[v].min()) for c, v, *_ in scans], dtype=np.int64)
    ends = np.array([int(c[v].max()) for c, v, *_ in scans], dtype=np.int64)
    if pose_time == "mid":
        scan_pose_t = starts + (ends - starts) // 2
    elif pose_time == "start":
        scan_pose_t = starts
    else:
        scan_pose_t = ends

    pose_note = "none: static sensor assumed, scans are not de-skewed"
    warning = None
    pose_t = poses = None
    if poses_path is not None:
        pose_times, poses = read_poses(poses_path)
        if pose_times is None:  # KITTI: one pose per scan, placed at pose_time within the scan
            if poses.shape[0] != len(scans):
                raise InputError(str(poses_path), f"has {poses.shape[0]} poses for {len(scans)} scans",
                                 "give one pose per scan, in scan order")
            pose_t = scan_pose_t
            pose_note = f"{Path(poses_path).name} (one per scan, at the scan {pose_time})"
        else:  # timestamped: must be on the recording's clock and cover its scans
            lo, hi = int(pose_times[0]), int(pose_times[-1])
            slack = 1_000_000_000  # 1 s of extrapolation at most
            if starts.min() < lo - slack or ends.max() > hi + slack:
                raise InputError(str(poses_path),
                                 f"pose times {lo}..{hi} ns do not cover the scans' times "
                                 f"{int(starts.min())}..{int(ends.max())} ns",
                                 "give poses on the sensor's clock (its column timestamps, ns) "
                                 "spanning the recording")
            pose_t = pose_times
            pose_note = f"{Path(poses_path).name} ({len(pose_times)} timestamped poses, interpolated)"
        if poses.shape[0] == 1:
            pose_note += "; a single pose gives no motion: not de-skewed"
    else:
        warning = ("no poses given: a static sensor is assumed, scans are not de-skewed and the "
                   "ego's own motion will look like object motion; pass --poses FILE (KITTI, TUM or CSV)")
        log.info("%s: %s", source_path, warning)  # the command line prints attrs["himo_warning"]

    frames = []
    for i, (col_t, col_valid, valid, xyz, inten, fid) in enumerate(scans):
        # Column-major (transposed) so points come in firing order.
        v_t = valid.T
        pts = xyz.transpose(1, 0, 2)[v_t]
        times = np.broadcast_to(col_t[:, None], v_t.shape)[v_t]
        it = inten.T[v_t] if inten is not None else None
        frames.append(frame_from_raw_sweep(
            pts, times, pose_t, poses, ego_T_sensor=ego_T_sensor,
            lidar_id=np.ones(pts.shape[0], np.uint8), intensity=it, prefix=f"scans[{i}].",
            reference_time_ns=int(col_t[col_valid].min())))

    period = sensor_period_s
    period_src = "argument"
    if period is None:
        period = _period_from_info(info)
        period_src = "metadata lidar mode"
    if period is None:
        if len(frames) < 2:
            raise InputError("sensor_period_s", "cannot be inferred from one scan without metadata",
                             "pass sensor_period_s")
        period = float(np.median(np.diff([f.timestamp_ns for f in frames]))) * 1e-9
        period_src = "median scan spacing"
    attrs = {
        "source": str(source_path),
        "format": "ouster",
        "sensor": str(getattr(info, "prod_line", "")),
        "serial": str(getattr(info, "sn", "")),
        "lidar_mode": str(getattr(getattr(info, "config", None), "lidar_mode", "")),
        "frame_ids": [int(s[-1]) for s in scans],
        "poses": pose_note,
        "himo_warning": warning,
        "sensor_period_source": period_src,
        "reference_time": "sweep start (first valid column time, sensor clock)",
        "ego_frame": "ouster body frame (sensor_to_body)" if use_extrinsics else "ouster sensor frame",
        "lidar_origins_m": json.dumps({"1": _lidar_origin(info, ego_T_sensor)}),
    }
    return Scene(frames=tuple(frames), sensor_period_s=float(period),
                 scene_id=source_path.stem, attrs=attrs)
