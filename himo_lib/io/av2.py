"""Argoverse 2 sensor logs → :class:`~himo_lib.types.Scene` (reference-method.md §1.2, §1.4, §2.5).

A log folder (``<root>/<split>/<log_id>/``) must contain:

* ``sensors/lidar/<timestamp_ns>.feather`` — one file per sweep, columns ``x, y, z`` (float16,
  metres, **ego frame** at the sweep time, already ego-motion compensated by AV2), ``intensity``
  (uint8), ``laser_number`` (uint8; 0–31 = up_lidar, 32–63 = down_lidar) and ``offset_ns`` (int32,
  firing time after the sweep start);
* ``city_SE3_egovehicle.feather`` — ego → city poses at ~200 Hz (``timestamp_ns, qw, qx, qy, qz,
  tx_m, ty_m, tz_m``);
* ``map/<log_id>_ground_height_surface____<CITY>.npy`` and ``map/<log_id>___img_Sim2_city.json`` —
  the ground-height raster and its city → image Sim(2), used for ``ground_mask``;
* optionally ``annotations.feather`` (3-D boxes in the ego frame at 10 Hz) — when present every
  annotated sweep gets ground truth (:class:`~himo_lib.types.FrameGT`);
* optionally ``calibration/egovehicle_SE3_sensor.feather`` (only provenance is taken from it).

Frame conventions. Points stay in the **ego frame**. The reference extractor moves AV2 points into
the up_lidar sensor frame after computing the ground mask, while its poses, ``ego_motion`` and GT
flow are ego-frame quantities; that leaves a small (I − R)·t_sensor inconsistency (§1.4). Our frame
model is ego-frame throughout (points, poses and flow), so we keep AV2's ego-frame points and the
mismatch never arises. (Models trained on the reference's sensor-frame clouds need the up_lidar
transform applied by the caller; ``attrs["ego_T_up_lidar_t"]`` records its translation.)

Ground truth, per annotated sweep at time t with the next annotation frame t1 (see
:func:`derive_gt`): for a track present in both frames the points inside its (expanded) box move
rigidly with the box, ``p1 = ego1_T_box1 · box0_T_ego0 · p``, which equals
``inv(W1) · city_T_box1 · inv(city_T_box0) · W0 · p`` with ``W = world_T_ego`` and
``city_T_box = W · ego_T_box``; ``flow = p1 − p`` is the **full** flow including ego motion.
Background points get the pure pose flow ``inv(W1)·W0·p − p``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ..categories import category_index
from ..errors import ConfigError, FormatError, InputError
from ..geometry import interpolate_poses, inv_se3, quat_to_matrix
from ..types import Frame, FrameGT, Scene

__all__ = ["read_av2_log", "read_sweep", "load_poses", "pose_at", "GroundRaster",
           "load_ground_raster", "load_annotations", "BoxSet", "derive_gt", "points_in_box",
           "BOX_EXPANSIONS", "GROUND_HEIGHT_THRESHOLD_M", "BASE_BOX_EXPANSION_M",
           "MAX_EXTRA_LENGTH_M", "STATIC_HEIGHT_EXPANSION_M", "MOVING_HEIGHT_EXPANSION_M"]

log = logging.getLogger(__name__)

#: AV2's ground test: a point is ground within this height of the map surface (or below it).
GROUND_HEIGHT_THRESHOLD_M = 0.3
#: AV2's fixed box expansion for scene-flow labels: length and width grow by this much (in total,
#: i.e. half of it on each face). AV2 leaves the height as annotated: its ``flow_labels.feather``
#: for the test log is reproduced exactly (0 of 9,397 labelled points missed, 2 extra) with
#: (l + 0.2, w + 0.2, h), while (l, w, h) + 0.2 adds 693 points, nearly all ground under boxes.
BASE_BOX_EXPANSION_M = 0.2
#: Height growth of static boxes (AV2's convention, see above) and of moving ones (reference §2.5).
STATIC_HEIGHT_EXPANSION_M = 0.0
MOVING_HEIGHT_EXPANSION_M = 0.2
#: Cap of HiMo's velocity-based extra length, min(delta / 2, 2).
MAX_EXTRA_LENGTH_M = 2.0
#: Valid values of ``box_expansion``.
BOX_EXPANSIONS = ("velocity", "reference", "fixed")

_LIDAR_COLUMNS = ("x", "y", "z", "intensity", "laser_number", "offset_ns")
_POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
_ANNOTATION_COLUMNS = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m",
                       "height_m", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
_LAYOUT = ("an AV2 sensor log folder must contain sensors/lidar/<timestamp_ns>.feather, "
           "city_SE3_egovehicle.feather and map/<log>_ground_height_surface____<CITY>.npy with "
           "map/<log>___img_Sim2_city.json (annotations.feather for ground truth)")


# --------------------------------------------------------------------------------------------
# file helpers


def _require(path: Path, what: str) -> Path:
    if not path.exists():
        raise InputError(str(path), f"is missing ({what})", _LAYOUT)
    return path


def _read_table(path: Path, columns: tuple[str, ...]):
    """Read a feather file with pyarrow and check that it has ``columns``."""
    import pyarrow.feather as feather

    try:
        table = feather.read_table(str(path))
    except Exception as exc:
        raise FormatError(str(path), f"cannot be read as a Feather/Arrow file ({exc})") from exc
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise FormatError(str(path), f"lacks the columns {missing} (has {table.column_names})",
                          "give an Argoverse 2 sensor-dataset file")
    return table


def _col(table, name: str, dtype=None) -> np.ndarray:
    arr = table.column(name).to_numpy()
    return arr if dtype is None else np.asarray(arr, dtype=dtype)


def _se3_from_columns(table) -> np.ndarray:
    """(M, 4, 4) float64 from the ``qw,qx,qy,qz,tx_m,ty_m,tz_m`` columns."""
    rot = quat_to_matrix(_col(table, "qw", np.float64), _col(table, "qx", np.float64),
                         _col(table, "qy", np.float64), _col(table, "qz", np.float64))
    out = np.zeros((table.num_rows, 4, 4))
    out[:, :3, :3] = rot.reshape(-1, 3, 3)
    out[:, :3, 3] = np.stack([_col(table, c, np.float64) for c in ("tx_m", "ty_m", "tz_m")], 1)
    out[:, 3, 3] = 1.0
    return out


# --------------------------------------------------------------------------------------------
# sweeps and poses


def _sweep_files(log_dir: Path) -> list[tuple[int, Path]]:
    lidar_dir = _require(log_dir / "sensors" / "lidar", "the folder of LiDAR sweeps")
    files = []
    for p in lidar_dir.glob("*.feather"):
        try:
            files.append((int(p.stem), p))
        except ValueError:
            log.warning("skipping %s: its name is not a timestamp in ns", p)
    if not files:
        raise InputError(str(lidar_dir), "holds no <timestamp_ns>.feather sweeps", _LAYOUT)
    return sorted(files)


def read_sweep(path: Union[str, Path]) -> dict:
    """One sweep file as arrays: ``points`` (N,3) float32 ego frame, ``lidar_dt_s`` (N,) float32 s,
    ``lidar_id`` (N,) uint8 (1 = up_lidar, laser_number < 32; 2 = down_lidar), ``intensity`` (N,)
    float32."""
    path = Path(path)
    table = _read_table(_require(path, "a LiDAR sweep"), _LIDAR_COLUMNS)
    points = np.stack([_col(table, c, np.float32) for c in ("x", "y", "z")], axis=1)
    laser = _col(table, "laser_number", np.int64)
    return {
        "points": points,
        "lidar_dt_s": (_col(table, "offset_ns", np.float64) * 1e-9).astype(np.float32),
        "lidar_id": np.where(laser < 32, 1, 2).astype(np.uint8),
        "intensity": _col(table, "intensity", np.float32),
    }


def load_poses(log_dir: Union[str, Path]) -> tuple[np.ndarray, np.ndarray]:
    """Ego → city poses of the log: times (M,) int64 ns (sorted, unique) and (M, 4, 4) float64."""
    path = _require(Path(log_dir) / "city_SE3_egovehicle.feather", "the ego poses")
    table = _read_table(path, _POSE_COLUMNS)
    times = _col(table, "timestamp_ns", np.int64)
    poses = _se3_from_columns(table)
    order = np.argsort(times, kind="stable")
    times, poses = times[order], poses[order]
    keep = np.concatenate([[True], np.diff(times) > 0])
    if times.size == 0:
        raise FormatError(str(path), "has no poses")
    return times[keep], poses[keep]


def pose_at(times: np.ndarray, poses: np.ndarray, t_ns: int) -> np.ndarray:
    """The pose at exactly ``t_ns`` when the table has it, else SE(3)-interpolated (slerp + linear;
    extrapolated at the nearest interval's velocity outside the table, with a warning)."""
    i = int(np.searchsorted(times, t_ns))
    if i < times.size and times[i] == t_ns:
        return poses[i].copy()
    if times.size < 2:
        raise InputError("city_SE3_egovehicle.feather", f"has no pose at {t_ns} and only "
                         f"{times.size} pose(s) to interpolate from")
    if t_ns < times[0] or t_ns > times[-1]:
        log.warning("pose at %d ns is outside the pose table [%d, %d]; extrapolating", t_ns,
                    times[0], times[-1])
    # interpolate relative to the first time to keep float64 resolution on ns timestamps
    rel = (times - times[0]).astype(np.float64)
    return interpolate_poses(rel, poses, np.array([float(t_ns - times[0])]))[0]


# --------------------------------------------------------------------------------------------
# ground


@dataclass(frozen=True)
class GroundRaster:
    """AV2 ground-height raster: ``heights[row, col]`` in metres (city z; NaN = unknown) and the
    Sim(2) ``img = s · (R · xy_city + t)`` (x → column, y → row)."""

    heights: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    scale: float

    def height_at(self, xy_city: np.ndarray) -> np.ndarray:
        """Ground height under each city (x, y); NaN off the raster or on unknown cells.

        Image coordinates are truncated to the containing cell (AV2's convention; rounding to
        the nearest cell centre disagrees with AV2's labels on ~0.2 % of points)."""
        xy = np.asarray(xy_city, dtype=np.float64)
        img = self.scale * (xy @ self.rotation.T + self.translation)
        col = np.floor(img[:, 0]).astype(np.int64)
        row = np.floor(img[:, 1]).astype(np.int64)
        rows, cols = self.heights.shape
        inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
        out = np.full(xy.shape[0], np.nan)
        out[inside] = self.heights[row[inside], col[inside]]
        return out

    def ground_mask(self, points_city: np.ndarray) -> np.ndarray:
        """AV2's ground test: city z within 0.3 m of the surface, or below it; NaN cells and
        points off the raster are not ground."""
        pts = np.asarray(points_city, dtype=np.float64)
        h = self.height_at(pts[:, :2])
        with np.errstate(invalid="ignore"):
            d = pts[:, 2] - h
            return (np.abs(d) <= GROUND_HEIGHT_THRESHOLD_M) | (d < 0)


def load_ground_raster(log_dir: Union[str, Path]) -> GroundRaster:
    """Read ``map/<log>_ground_height_surface____<CITY>.npy`` and ``map/<log>___img_Sim2_city.json``."""
    log_dir = Path(log_dir)
    map_dir = _require(log_dir / "map", "the HD-map folder with the ground-height raster")
    rasters = sorted(map_dir.glob("*_ground_height_surface____*.npy"))
    if not rasters:
        raise InputError(str(map_dir / f"{log_dir.name}_ground_height_surface____<CITY>.npy"),
                         "is missing (the ground-height raster)", _LAYOUT)
    sims = sorted(map_dir.glob("*___img_Sim2_city.json"))
    if not sims:
        raise InputError(str(map_dir / f"{log_dir.name}___img_Sim2_city.json"),
                         "is missing (the raster's city → image Sim(2))", _LAYOUT)
    try:
        heights = np.load(rasters[0]).astype(np.float64)
        sim = json.loads(sims[0].read_text())
        rot = np.asarray(sim["R"], dtype=np.float64).reshape(2, 2)
        trans = np.asarray(sim["t"], dtype=np.float64).reshape(2)
        scale = float(sim["s"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise FormatError(str(sims[0]), f"cannot be read as an AV2 raster + Sim(2) ({exc})",
                          "the json needs keys R (4 numbers), t (2) and s") from exc
    if heights.ndim != 2:
        raise FormatError(str(rasters[0]), f"has shape {heights.shape}; expected a 2-D raster")
    return GroundRaster(heights, rot, trans, scale)


# --------------------------------------------------------------------------------------------
# annotations and boxes


@dataclass(frozen=True)
class BoxSet:
    """The boxes of one annotation frame (ego frame at that time)."""

    track: np.ndarray        # (K,) int32 per-log track index + 1
    category: np.ndarray     # (K,) uint8
    size: np.ndarray         # (K, 3) length, width, height in metres
    ego_T_box: np.ndarray    # (K, 4, 4)


def load_annotations(log_dir: Union[str, Path]) -> Optional[tuple[dict[int, BoxSet], list[str]]]:
    """Boxes per annotation timestamp and the sorted track uuids (instance id = index + 1), or
    None when the log has no ``annotations.feather`` (e.g. the AV2 test split)."""
    path = Path(log_dir) / "annotations.feather"
    if not path.exists():
        return None
    table = _read_table(path, _ANNOTATION_COLUMNS)
    times = _col(table, "timestamp_ns", np.int64)
    uuids = np.asarray(table.column("track_uuid").to_pylist(), dtype=object)
    names = table.column("category").to_pylist()
    tracks = sorted(set(uuids.tolist()))
    track_of = {u: i + 1 for i, u in enumerate(tracks)}
    track = np.array([track_of[u] for u in uuids], dtype=np.int32)
    cat_of = {n: category_index(n) for n in set(names)}
    unknown = sorted(n for n, i in cat_of.items() if i == 0)
    if unknown:
        log.warning("%s: unknown categories %s are labelled 0 (NONE)", path, unknown)
    cat = np.array([cat_of[n] for n in names], dtype=np.uint8)
    size = np.stack([_col(table, c, np.float64) for c in ("length_m", "width_m", "height_m")], 1)
    poses = _se3_from_columns(table)
    frames: dict[int, BoxSet] = {}
    for t in np.unique(times):
        sel = np.nonzero(times == t)[0]
        frames[int(t)] = BoxSet(track[sel], cat[sel], size[sel], poses[sel])
    return frames, tracks


def points_in_box(points: np.ndarray, ego_T_box: np.ndarray, size) -> tuple[np.ndarray, np.ndarray]:
    """Mask of the points inside a box of ``size`` (l, w, h) centred at ``ego_T_box``, and the
    distances of those points to the box centre."""
    p = np.asarray(points, dtype=np.float64)
    half = 0.5 * np.asarray(size, dtype=np.float64)
    centre = ego_T_box[:3, 3]
    # cheap bounding-sphere prefilter, then the exact test in box coordinates
    radius = float(np.linalg.norm(half))
    near = np.nonzero(np.sum((p - centre) ** 2, axis=1) <= radius * radius)[0]
    local = (p[near] - centre) @ ego_T_box[:3, :3]
    inside = np.all(np.abs(local) <= half, axis=1)
    mask = np.zeros(p.shape[0], dtype=bool)
    mask[near[inside]] = True
    return mask, np.linalg.norm(local[inside], axis=1)


def _apply(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ t[:3, :3].T + t[:3, 3]


def _motion_delta(mode: str, residual: np.ndarray, centre_residual: np.ndarray) -> float:
    """How far the object moved relative to the ego over one period (metres), per ``mode``."""
    if mode == "reference":
        # The reference's bug: the norm is taken along the point axis (a per-coordinate norm over
        # all N points, ~sqrt(N) times the per-point value) and then averaged over x, y, z.
        if residual.shape[0] == 0:
            return 0.0
        return float(np.linalg.norm(residual, axis=0).mean())
    # intended: mean per-point residual norm; the box-centre residual when the box is empty
    if residual.shape[0] == 0:
        return float(np.linalg.norm(centre_residual))
    return float(np.linalg.norm(residual, axis=1).mean())


def derive_gt(points: np.ndarray, boxes0: BoxSet, boxes1: Optional[BoxSet],
              world_T_ego0: np.ndarray, world_T_ego1: Optional[np.ndarray], *,
              box_expansion: str = "velocity", min_move_m: float = 0.04) -> tuple[FrameGT, dict]:
    """Ground truth of one sweep from its boxes (``boxes0``) and the next frame's (``boxes1``).

    Box membership (paper appendix "Motion Compensation in Scene Flow Ground Truth",
    reference-method.md §2.5). For every box present in both frames the object's motion relative
    to the ego, ``delta``, is measured on the points inside the annotated (unexpanded) box from the
    residual displacement ``r = ego1_T_box1·box0_T_ego0·p − ego1_T_ego0·p`` (box motion minus pose
    flow):

    * ``"velocity"`` (default, the intended method): ``delta`` = mean over the box's points of
      ‖r‖ (the box-centre residual when the box holds no point). If ``delta > min_move_m`` the
      box length grows by ``0.2 + min(delta / 2, 2)`` m and width and height by 0.2 m.
    * ``"reference"``: reproduces the reference extractor's bug — ``delta`` is the norm of ``r``
      along the *point* axis, averaged over x, y, z. It grows like sqrt(N) with the number of
      points, so dense objects nearly always pass the 0.04 m "moving" test (annotation jitter
      suffices) and their length expansion saturates at +2.2 m.
    * ``"fixed"``: AV2's original labels: length and width grow by 0.2 m, height unchanged.

    Static boxes, and boxes whose track is missing in the next frame, get AV2's fixed expansion
    (length and width + 0.2 m, height as annotated; this reproduces AV2's own
    ``flow_labels.feather``, see :data:`BASE_BOX_EXPANSION_M`). All sizes are total growth, half
    on each face. When expanded boxes overlap, a point belongs to the box whose centre is nearest.

    Flow: points of a box tracked in both frames move rigidly with it (full flow, ego motion
    included); all other points get the pure pose flow. Points in a box whose track is missing in
    the next frame get ``flow_is_valid = False`` and the pose flow as a placeholder. With no next
    frame (``boxes1`` is None) flow is None and nothing is valid.

    Returns the :class:`FrameGT` and stats ``{"moving_tracks", "expanded_points", ...}``.
    """
    if box_expansion not in BOX_EXPANSIONS:
        raise ConfigError(f"box_expansion={box_expansion!r}; choose one of {BOX_EXPANSIONS}")
    p = np.asarray(points, dtype=np.float64)
    n = p.shape[0]
    have_next = boxes1 is not None and world_T_ego1 is not None
    if have_next:
        ego1_T_ego0 = inv_se3(world_T_ego1) @ np.asarray(world_T_ego0, dtype=np.float64)
        flow = _apply(ego1_T_ego0, p) - p
    else:
        ego1_T_ego0 = None
        flow = None
    valid = np.full(n, have_next, dtype=bool)
    instance = np.zeros(n, dtype=np.int32)
    category = np.zeros(n, dtype=np.uint8)
    best = np.full(n, np.inf)
    next_index = {}
    if have_next:
        next_index = {int(k): i for i, k in enumerate(boxes1.track)}
    stats = {"boxes": int(boxes0.track.size), "moving_tracks": [], "deltas": {}}
    for k in range(boxes0.track.size):
        track = int(boxes0.track[k])
        e_box0 = boxes0.ego_T_box[k]
        size = boxes0.size[k].copy()
        j = next_index.get(track)
        motion = None
        if j is not None:
            # city_T_box1 · inv(city_T_box0) expressed ego(t) → ego(t1):
            # inv(W1)·(W1·E_box1)·inv(W0·E_box0)·W0 = E_box1 · inv(E_box0)
            city_T_box0 = world_T_ego0 @ e_box0
            city_T_box1 = world_T_ego1 @ boxes1.ego_T_box[j]
            motion = inv_se3(world_T_ego1) @ city_T_box1 @ inv_se3(city_T_box0) @ world_T_ego0
        grow = np.array([BASE_BOX_EXPANSION_M, BASE_BOX_EXPANSION_M, STATIC_HEIGHT_EXPANSION_M])
        if motion is not None and box_expansion != "fixed":
            raw, _ = points_in_box(p, e_box0, size)
            obj = p[raw]
            residual = _apply(motion, obj) - _apply(ego1_T_ego0, obj)
            c = e_box0[:3, 3][None]
            centre_residual = (_apply(motion, c) - _apply(ego1_T_ego0, c))[0]
            delta = _motion_delta(box_expansion, residual, centre_residual)
            stats["deltas"][track] = delta
            if delta > min_move_m:
                grow[0] += min(delta / 2.0, MAX_EXTRA_LENGTH_M)
                grow[2] = MOVING_HEIGHT_EXPANSION_M
                stats["moving_tracks"].append(track)
        mask, dist = points_in_box(p, e_box0, size + grow)
        idx = np.nonzero(mask)[0]
        take = dist < best[idx]
        idx = idx[take]
        best[idx] = dist[take]
        instance[idx] = track
        category[idx] = boxes0.category[k]
        if flow is not None:
            if motion is not None:
                flow[idx] = _apply(motion, p[idx]) - p[idx]
                valid[idx] = True
            else:
                flow[idx] = _apply(ego1_T_ego0, p[idx]) - p[idx]
                valid[idx] = False
    stats["labelled_points"] = int((instance > 0).sum())
    gt = FrameGT(flow=None if flow is None else flow.astype(np.float32), flow_is_valid=valid,
                 instance_id=instance, category=category)
    return gt, stats


# --------------------------------------------------------------------------------------------
# the log


def _median_period(times: np.ndarray) -> Optional[float]:
    t = np.unique(np.asarray(times, dtype=np.int64))
    if t.size < 2:
        return None
    return float(np.median(np.diff(t))) * 1e-9


def read_av2_log(log_dir: Union[str, Path], *, box_expansion: str = "velocity",
                 min_move_m: float = 0.04, progress: bool = False) -> Scene:
    """Read an Argoverse 2 sensor log folder into a :class:`Scene` (one frame per sweep).

    Per frame: ``points`` (ego frame, float32), ``lidar_dt_s = offset_ns / 1e9``, ``lidar_id``
    (1 = up_lidar, 2 = down_lidar), ``intensity``, ``world_T_ego`` (the pose at the sweep
    timestamp, SE(3)-interpolated if the table lacks it), ``ground_mask`` (map ground test, see
    :class:`GroundRaster`) and ``ego_next_T_ego`` = inv(W(t_next))·W(t), where t_next is the next
    sweep's timestamp, or for the last sweep the next annotation timestamp (else t + period),
    with the pose interpolated from the 200 Hz table.

    Ground truth (when ``annotations.feather`` exists and the sweep is an annotation frame) comes
    from :func:`derive_gt` between the sweep's boxes and those at t_next; ``box_expansion`` and
    ``min_move_m`` are passed on. If t_next is not an annotation frame, the frame gets instance
    and category labels but no flow.

    ``attrs``: ``source="av2"``, ``log_id``, ``eval_preset="av2"``, ``box_expansion``,
    ``track_uuids`` (instance id k is ``track_uuids[k - 1]``) and, when the calibration file has
    it, ``ego_T_up_lidar_t`` (the up_lidar translation in the ego frame, metres) and
    ``lidar_origins_m`` (JSON ``{"1": up_lidar xyz, "2": down_lidar xyz}``, ego frame, metres).

    ``sensor_period_s`` is the median spacing of the annotation timestamps (10 Hz frames), else
    of the sweep timestamps.

    Raises :class:`InputError` naming any missing file, :class:`ConfigError` on a bad
    ``box_expansion``.
    """
    if box_expansion not in BOX_EXPANSIONS:
        raise ConfigError(f"box_expansion={box_expansion!r}; choose one of {BOX_EXPANSIONS}")
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        raise InputError(str(log_dir), "is not a folder", _LAYOUT)
    sweeps = _sweep_files(log_dir)
    pose_times, poses = load_poses(log_dir)
    raster = load_ground_raster(log_dir)
    ann = load_annotations(log_dir)
    boxes, tracks = ann if ann is not None else ({}, [])
    ann_times = np.array(sorted(boxes), dtype=np.int64)
    sweep_times = np.array([t for t, _ in sweeps], dtype=np.int64)

    period = _median_period(ann_times) or _median_period(sweep_times)
    if period is None:
        raise InputError(str(log_dir), "has one sweep and no annotation frames, so the sensor "
                         "period cannot be measured", "add annotations.feather or more sweeps")

    items = list(enumerate(sweeps))
    if progress:
        from tqdm import tqdm

        items = tqdm(items, desc=f"av2 {log_dir.name[:8]}", unit="sweep")
    frames = []
    for i, (ts, path) in items:
        sweep = read_sweep(path)
        world_T_ego = pose_at(pose_times, poses, ts)
        if i + 1 < len(sweeps):
            t_next = int(sweep_times[i + 1])
        else:
            later = ann_times[ann_times > ts]
            t_next = int(later[0]) if later.size else ts + int(round(period * 1e9))
        world_T_next = pose_at(pose_times, poses, t_next)
        ego_next_T_ego = inv_se3(world_T_next) @ world_T_ego
        points_city = _apply(world_T_ego, sweep["points"].astype(np.float64))
        ground = raster.ground_mask(points_city)
        gt = None
        if ts in boxes:
            nxt = boxes.get(t_next)
            gt, stats = derive_gt(sweep["points"], boxes[ts], nxt, world_T_ego,
                                  world_T_next if nxt is not None else None,
                                  box_expansion=box_expansion, min_move_m=min_move_m)
            log.debug("%s sweep %d: %d boxes, %d moving, %d labelled points", log_dir.name, ts,
                      stats["boxes"], len(stats["moving_tracks"]), stats["labelled_points"])
        frames.append(Frame.build(prefix=f"frames[{i}].", timestamp_ns=ts,
                                  points=sweep["points"], lidar_dt_s=sweep["lidar_dt_s"],
                                  lidar_id=sweep["lidar_id"], intensity=sweep["intensity"],
                                  world_T_ego=world_T_ego, ego_next_T_ego=ego_next_T_ego,
                                  ground_mask=ground, gt=gt))

    attrs = {"source": "av2", "log_id": log_dir.name, "eval_preset": "av2",
             "box_expansion": box_expansion, "track_uuids": list(tracks)}
    calib = log_dir / "calibration" / "egovehicle_SE3_sensor.feather"
    if calib.exists():
        table = _read_table(calib, ("sensor_name", "tx_m", "ty_m", "tz_m"))
        names = table.column("sensor_name").to_pylist()
        if "up_lidar" in names:
            r = names.index("up_lidar")
            attrs["ego_T_up_lidar_t"] = [float(_col(table, c, np.float64)[r])
                                         for c in ("tx_m", "ty_m", "tz_m")]
        # each LiDAR's optical centre in the ego frame, keyed by our lidar_id (1 = up, 2 = down):
        # the ray origins of the auto-labeller's DUFOMap (himo_lib.autolabel.dufo)
        origins = {str(lid): [float(_col(table, c, np.float64)[names.index(name)])
                              for c in ("tx_m", "ty_m", "tz_m")]
                   for lid, name in ((1, "up_lidar"), (2, "down_lidar")) if name in names}
        if origins:
            attrs["lidar_origins_m"] = json.dumps(origins)
    return Scene(frames=tuple(frames), sensor_period_s=period, scene_id=log_dir.name, attrs=attrs)
