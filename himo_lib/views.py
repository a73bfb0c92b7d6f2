"""Views of a HiMo result for practitioners: a 3D Rerun recording and PLY point clouds.

Both read what ``himo undistort`` writes (:func:`himo_lib.io.h5.read_scene_result`) and show, per
frame, the cloud *before* (the input: ego-motion compensated only) and *after* HiMo
(``before + comp_dis``), each LiDAR of the rig in its own colour, the estimator's dynamic mask and,
where the file has ground truth, the GT dynamic mask (‖GT residual flow‖ ≥ 0.5 m/s · T, the
threshold of :func:`himo_lib.metrics.three_way_epe`).

Rerun (``rerun-sdk``) and ``plyfile`` are the ``view`` extra (``pip install 'himo[view]'``); they are
imported only by the functions that need them. The helpers :func:`select_frames`,
:func:`lidar_names` and :func:`lidar_colours` are numpy only and shared with :mod:`himo_lib.plots`.

Rerun entity layout (``log_rerun``), all on the ``sweep_time`` timeline (the frame's
``timestamp_ns``) and the ``frame`` sequence (its index in the scene):

* ``world/ego``: Transform3D, the ego pose relative to the first shown frame (so the world
  coordinates stay small); everything below is in the ego frame, metres.
* ``world/ego/before/<lidar>`` and ``world/ego/after/<lidar>``: Points3D per LiDAR.
* ``world/ego/dynamic_est``: Points3D, the after positions of the points the estimator flags
  dynamic (``dynamic_est``; frames without it fall back to ‖flow_est‖ ≥ 0.5 m/s · T).
* ``world/ego/dynamic_gt``: Points3D, the after positions of the GT dynamic points (GT files only).
* ``world/ego/flow_est``: Arrows3D from each dynamic point (before) along its estimated residual
  flow over one sensor period, subsampled to at most ``max_arrows``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Iterable, Optional, Sequence

import numpy as np

from .errors import ConfigError, InputError
from .types import Frame, FrameResult, Scene, SceneResult

__all__ = ["select_frames", "lidar_names", "scene_label", "lidar_colours", "gt_dynamic", "dynamic_est",
           "ply_arrays", "export_ply", "log_rerun", "blueprint", "write_rrd", "can_spawn_viewer",
           "spawn_viewer", "lidar_hex", "DYNAMIC_SPEED_MPS", "WHICH"]

log = logging.getLogger(__name__)

#: A point is dynamic when its residual flow exceeds this speed (metres per second), the
#: threshold of the three-way EPE (reference-method.md §7.1).
DYNAMIC_SPEED_MPS = 0.5

#: The clouds ``export_ply`` can write.
WHICH = ("before", "after", "both")

#: Per-LiDAR colours (RGB, 0..255), indexed by ``lidar_id % len``; matplotlib's tab10 order with
#: the two AV2 LiDARs (ids 1, 2) blue and red.
_RGB = np.array([[148, 103, 189], [31, 119, 180], [214, 39, 40], [44, 160, 44], [255, 127, 14],
                 [140, 86, 75], [227, 119, 194], [23, 190, 207]], np.uint8)

_DYN_RGB = (255, 200, 0)
_GT_RGB = (0, 200, 120)
_FLOW_RGB = (255, 80, 200)


def select_frames(spec: Optional[str], num_frames: int, *, extra: Iterable[int] = (),
                  default: str = "all", field: str = "--frames") -> list[int]:
    """Frame indices chosen by ``spec``, in the order given, without repeats.

    Args:
        spec: ``"all"``, ``"middle"``/``"mid"`` (the middle frame), or comma-separated indices and
            inclusive ranges, e.g. ``"0,2,4"``, ``"1-3"``; negative indices count from the end
            (``"-1"`` = the last frame). None = ``default``.
        num_frames: frames in the scene.
        extra: more indices (the repeatable ``--frame`` option), appended.
        default: the spec used when ``spec`` is None and ``extra`` is empty.
        field: the option named in errors.
    Raises:
        InputError: a malformed spec or an index outside ``0..num_frames-1``.
    """
    extra = [int(i) for i in extra]
    if spec is None:
        spec = None if extra else default
    out: list[int] = []
    tokens = [] if spec is None else [t.strip() for t in str(spec).split(",")]
    fix = f"give 'all', 'middle' or indices 0..{num_frames - 1} like 0,2,4 or 1-3"
    raw: list[int] = []
    for tok in tokens:
        low = tok.lower()
        if low == "all":
            raw.extend(range(num_frames))
        elif low in ("middle", "mid"):
            raw.append(num_frames // 2)
        elif "-" in tok[1:]:  # a range a-b (a leading '-' is a negative index)
            a, b = tok[0] + tok[1:].split("-", 1)[0], tok[1:].split("-", 1)[1]
            try:
                lo, hi = int(a), int(b)
            except ValueError:
                raise InputError(field, f"{tok!r} is not a frame range", fix) from None
            if lo > hi:
                raise InputError(field, f"range {tok!r} is empty", fix)
            raw.extend(range(lo, hi + 1))
        else:
            try:
                raw.append(int(tok))
            except ValueError:
                raise InputError(field, f"{tok!r} is not a frame index", fix) from None
    raw.extend(extra)
    for i in raw:
        j = i + num_frames if i < 0 else i
        if not 0 <= j < num_frames:
            raise InputError(field, f"frame index {i} is out of range: the result has "
                             f"{num_frames} frame(s)", fix)
        if j not in out:
            out.append(j)
    if not out:
        raise InputError(field, "selects no frame", fix)
    return out


def lidar_names(scene: Scene) -> dict[int, str]:
    """Names of the rig's LiDARs by ``lidar_id``, as far as the scene's attributes tell.

    AV2 logs (``source="av2"``, :mod:`himo_lib.io.av2`): 1 = ``up``, 2 = ``down``. Simulated scenes
    (``attrs["rig"]``): the rig preset's LiDAR names (``lidar_id = index + 1``,
    :mod:`himo_lib.sim.rigs`). Ouster recordings (``format="ouster"``): 1 = the sensor's product
    line. Every other id found in the frames is ``"LiDAR k"``.
    """
    names: dict[int, str] = {}
    attrs = scene.attrs or {}
    if str(attrs.get("source", "")) == "av2":
        names = {1: "up", 2: "down"}
    elif attrs.get("rig") is not None:
        from .sim.rigs import RIGS

        rig = RIGS.get(str(attrs["rig"]))
        if rig is not None:
            names = {k + 1: lidar.name for k, lidar in enumerate(rig.lidars)}
    elif str(attrs.get("format", "")) == "ouster":
        names = {1: str(attrs.get("sensor") or "Ouster")}
    ids: set[int] = set()
    for f in scene.frames:
        ids.update(int(i) for i in np.unique(f.lidar_id))
    return {i: names.get(i, f"LiDAR {i}") for i in sorted(ids)}


def scene_label(scene: Scene) -> str:
    """The scene's name for titles: the AV2 ``log_id``, else the id ``himo undistort`` recorded
    (``himo_scene_id``), else the scene id (the file name)."""
    for key in ("log_id", "himo_scene_id"):
        v = (scene.attrs or {}).get(key)
        if isinstance(v, str) and v.strip():
            return v.strip()
    return scene.scene_id


def lidar_colours(lidar_id: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 RGB colour of each point by its LiDAR (same palette as the PNG plots)."""
    return _RGB[np.asarray(lidar_id, np.int64) % len(_RGB)]


def lidar_hex(lidar_id: int) -> str:
    """The colour of LiDAR ``lidar_id`` as ``#rrggbb`` (for matplotlib)."""
    r, g, b = (int(v) for v in _RGB[int(lidar_id) % len(_RGB)])
    return f"#{r:02x}{g:02x}{b:02x}"


def gt_dynamic(scene: Scene, index: int) -> Optional[np.ndarray]:
    """(N,) bool GT dynamic mask of frame ``index`` (‖GT residual‖ ≥ 0.5 m/s · T, GT flow valid),
    or None when the frame has no GT flow."""
    from .motion import next_T_cur, residual_from_full_flow

    f = scene.frames[index]
    if f.gt is None or f.gt.flow is None:
        return None
    r = residual_from_full_flow(f, f.gt.flow, next_T_cur(scene, index))
    return (np.linalg.norm(r, axis=1) >= DYNAMIC_SPEED_MPS * scene.sensor_period_s) & f.gt.flow_is_valid


def dynamic_est(result: SceneResult, index: int) -> np.ndarray:
    """(N,) bool estimated dynamic mask of frame ``index``: the file's ``dynamic_est`` when stored,
    else ‖flow_est‖ ≥ 0.5 m/s · T (``flow_est`` is the residual flow over one period)."""
    r = result.frames[index]
    if r.dynamic is not None:
        return np.asarray(r.dynamic, bool)
    return np.linalg.norm(r.flow_est, axis=1) >= DYNAMIC_SPEED_MPS * result.sensor_period_s


def _check_pair(scene: Scene, result: SceneResult) -> None:
    if len(result.frames) != len(scene.frames):
        raise InputError("result", f"has {len(result.frames)} frames for a scene of {len(scene.frames)}",
                         "pass a file written by 'himo undistort'")


# ----------------------------------------------------------------------------------------- PLY

def ply_arrays(scene: Scene, result: SceneResult, index: int, which: str) -> np.ndarray:
    """The vertex table of one PLY file, a numpy structured array of N rows.

    Fields: ``x, y, z`` float32 metres (ego frame at the sweep reference time; ``before`` = the
    input points, ``after`` = ``before + comp_dis``, the file's ``lidar_undistorted``),
    ``lidar_id`` uint8, ``dynamic`` uint8 (estimated, 0/1), ``gt_dynamic`` uint8 (GT files only),
    ``comp_dx, comp_dy, comp_dz`` float32 metres (the correction D), ``intensity`` float32 (when
    the scene has it), ``red, green, blue`` uint8 (the LiDAR's colour).
    """
    if which not in ("before", "after"):
        raise ConfigError(f"which={which!r}: choose 'before' or 'after'")
    f, r = scene.frames[index], result.frames[index]
    pts = f.points if which == "before" else r.points_undistorted
    gt = gt_dynamic(scene, index)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("lidar_id", "u1"), ("dynamic", "u1")]
    if gt is not None:
        fields.append(("gt_dynamic", "u1"))
    fields += [("comp_dx", "<f4"), ("comp_dy", "<f4"), ("comp_dz", "<f4")]
    if f.intensity is not None:
        fields.append(("intensity", "<f4"))
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    v = np.empty(f.num_points, dtype=fields)
    v["x"], v["y"], v["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    v["lidar_id"] = f.lidar_id
    v["dynamic"] = dynamic_est(result, index)
    if gt is not None:
        v["gt_dynamic"] = gt
    v["comp_dx"], v["comp_dy"], v["comp_dz"] = r.comp_dis[:, 0], r.comp_dis[:, 1], r.comp_dis[:, 2]
    if f.intensity is not None:
        v["intensity"] = f.intensity
    rgb = lidar_colours(f.lidar_id)
    v["red"], v["green"], v["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    return v


def export_ply(scene: Scene, result: SceneResult, out_dir: str | os.PathLike, *,
               frames: Optional[Sequence[int]] = None, which: str = "both") -> list[Path]:
    """Write ``<frame key>_before.ply`` and/or ``<frame key>_after.ply`` (binary little endian) per
    chosen frame into ``out_dir`` (created); returns the paths in write order.

    Args:
        frames: frame indices (default: every frame); see :func:`select_frames`.
        which: ``"before"``, ``"after"`` or ``"both"``.
    Raises:
        ConfigError: ``which`` is not one of :data:`WHICH`, or plyfile is not installed.
        InputError: a frame index out of range.
    """
    if which not in WHICH:
        raise ConfigError(f"--which {which!r}: choose one of {', '.join(WHICH)}")
    try:
        from plyfile import PlyData, PlyElement
    except ImportError as exc:
        raise ConfigError("PLY export needs plyfile: pip install 'himo[view]'") from exc
    _check_pair(scene, result)
    idxs = list(range(len(scene))) if frames is None else \
        select_frames(",".join(map(str, frames)), len(scene))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = lidar_names(scene)
    written: list[Path] = []
    for i in idxs:
        f = scene.frames[i]
        for w in (("before", "after") if which == "both" else (which,)):
            el = PlyElement.describe(ply_arrays(scene, result, i, w), "vertex")
            comments = [f"himo {w} HiMo: scene {scene_label(scene)} frame {f.key} "
                        f"timestamp_ns {f.timestamp_ns} estimator {result.estimator}",
                        "units metres, ego frame at the sweep reference time; after = before + comp_d*",
                        "lidar_id names " + json.dumps({str(k): v for k, v in names.items()})]
            p = out / f"{f.key}_{w}.ply"
            PlyData([el], text=False, byte_order="<", comments=comments).write(str(p))
            written.append(p)
    return written


# --------------------------------------------------------------------------------------- Rerun

def _rerun():
    try:
        import rerun as rr
    except ImportError as exc:
        raise ConfigError("the 3D view needs rerun-sdk: pip install 'himo[view]'") from exc
    return rr


def _subsample(idx: np.ndarray, k: int) -> np.ndarray:
    if idx.size <= k:
        return idx
    return idx[np.linspace(0, idx.size - 1, k).astype(np.int64)]


def log_rerun(scene: Scene, result: SceneResult, rec, *, frames: Optional[Sequence[int]] = None,
              max_arrows: int = 500, radius_m: float = 0.04) -> list[int]:
    """Log the chosen frames of a result to the Rerun recording stream ``rec`` (see the module
    docstring for the entity paths); returns the frame indices logged.

    Args:
        rec: a ``rerun.RecordingStream`` (its sink — a file, a spawned viewer — is the caller's).
        frames: frame indices (default: every frame).
        max_arrows: at most this many flow arrows per frame (evenly subsampled).
        radius_m: point radius in the viewer, metres.
    """
    rr = _rerun()
    _check_pair(scene, result)
    idxs = list(range(len(scene))) if frames is None else list(frames)
    names = lidar_names(scene)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    origin_inv = np.linalg.inv(scene.frames[idxs[0]].world_T_ego)
    for i in idxs:
        f, r = scene.frames[i], result.frames[i]
        rec.set_time("sweep_time", timestamp=np.datetime64(int(f.timestamp_ns), "ns"))
        rec.set_time("frame", sequence=int(i))
        pose = origin_inv @ f.world_T_ego
        rec.log("world/ego", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        for lid, name in names.items():
            m = f.lidar_id == lid
            if not m.any():
                continue
            ent = name.replace(" ", "_")
            col = tuple(int(c) for c in lidar_colours(np.array([lid]))[0])
            for stage, pts in (("before", f.points), ("after", r.points_undistorted)):
                rec.log(f"world/ego/{stage}/{ent}",
                        rr.Points3D(pts[m], colors=col, radii=radius_m))
        dyn = dynamic_est(result, i)
        rec.log("world/ego/dynamic_est",
                rr.Points3D(r.points_undistorted[dyn], colors=_DYN_RGB, radii=radius_m * 1.5))
        gt = gt_dynamic(scene, i)
        if gt is not None:
            rec.log("world/ego/dynamic_gt",
                    rr.Points3D(r.points_undistorted[gt], colors=_GT_RGB, radii=radius_m * 1.5))
        sel = _subsample(np.nonzero(dyn)[0], max_arrows)
        rec.log("world/ego/flow_est", rr.Arrows3D(origins=f.points[sel], vectors=r.flow_est[sel],
                                                  colors=_FLOW_RGB, radii=radius_m / 2))
    return idxs


def blueprint(*, has_gt: bool = True, eye_m: Optional[Sequence[float]] = None,
              look_at_m: Optional[Sequence[float]] = None, collapse_panels: bool = False):
    """The default layout sent with a recording: 3D views side by side — *before* (with the
    estimated flow arrows), *after HiMo*, and the *dynamic* points over the after cloud: the
    estimate (yellow) and, with ``has_gt``, the GT below it (green; separate views because the two
    masks mark the same points).

    Args:
        has_gt: the recording has ``world/ego/dynamic_gt``.
        eye_m / look_at_m: camera position and target in the first shown frame's ego frame, metres
            (default: behind and above the ego, looking ahead).
        collapse_panels: hide the side and time panels (for screenshots).
    """
    _rerun()
    import rerun.blueprint as rrb

    eye = rrb.EyeControls3D(position=list(eye_m or (-30.0, -18.0, 26.0)),
                            look_target=list(look_at_m or (8.0, 0.0, 0.0)), eye_up=[0.0, 0.0, 1.0])

    def view3d(name: str, *entities: str):
        return rrb.Spatial3DView(name=name, origin="/world", eye_controls=eye,
                                 contents=["+ /world/ego", *(f"+ /world/ego/{e}" for e in entities)])

    dyn = view3d("dynamic: estimate (yellow)", "after/**", "dynamic_est")
    if has_gt:
        dyn = rrb.Vertical(dyn, view3d("dynamic: GT (green)", "after/**", "dynamic_gt"))
    panels = [rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
              rrb.TimePanel(state="collapsed")] if collapse_panels else []
    return rrb.Blueprint(rrb.Horizontal(view3d("before (input) + estimated flow", "before/**", "flow_est"),
                                        view3d("after HiMo", "after/**"), dyn),
                         *panels, collapse_panels=collapse_panels)


def write_rrd(scene: Scene, result: SceneResult, path: str | os.PathLike, *,
              frames: Optional[Sequence[int]] = None, max_arrows: int = 500,
              layout=None) -> Path:
    """Write the Rerun recording of a result to the ``.rrd`` file ``path`` (open it with
    ``rerun path``), with :func:`blueprint`'s layout (or ``layout``, a ``rerun.blueprint.Blueprint``);
    returns the path."""
    rr = _rerun()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("himo", recording_id=f"{scene.scene_id}:{result.estimator}")
    has_gt = any(f.gt is not None and f.gt.flow is not None for f in scene.frames)
    rec.save(str(path), default_blueprint=layout if layout is not None else blueprint(has_gt=has_gt))
    try:
        log_rerun(scene, result, rec, frames=frames, max_arrows=max_arrows)
    finally:
        rec.flush()
        rec.disconnect()
    return path


def can_spawn_viewer() -> bool:
    """True when a native Rerun viewer could open a window here: the ``rerun`` executable is on the
    PATH (or beside this Python) and a display is set (DISPLAY/WAYLAND_DISPLAY; always on macOS and
    Windows)."""
    import sys

    exe = shutil.which("rerun") or (Path(sys.executable).with_name("rerun").is_file() or None)
    if not exe:
        return False
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def spawn_viewer(scene: Scene, result: SceneResult, *, frames: Optional[Sequence[int]] = None,
                 max_arrows: int = 500) -> None:
    """Open a native Rerun viewer and stream the recording to it."""
    rr = _rerun()
    rec = rr.RecordingStream("himo", recording_id=f"{scene.scene_id}:{result.estimator}")
    has_gt = any(f.gt is not None and f.gt.flow is not None for f in scene.frames)
    rec.spawn(default_blueprint=blueprint(has_gt=has_gt))
    try:
        log_rerun(scene, result, rec, frames=frames, max_arrows=max_arrows)
    finally:
        rec.flush()

