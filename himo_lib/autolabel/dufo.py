"""DUFOMap dynamic-point labels (``dufo``) over a sliding window of frames.

What the reference does (OpenSceneFlow ``process.py``; reference-method.md §3.1 step 3), and we
do the same:

1. normalise all poses to the first frame, ``pose_norm = inv(pose_first) · pose``;
2. integrate every frame with ``run(points, pose)``: only points with range in (2, 50) m, each
   LiDAR separately with its own sensor origin (the reference's ``lidar_center`` branch);
3. ``setCluster(0, 20, 0.2)`` and ``oncePropagateCluster(if_cluster=True, if_propagate=True)``;
4. ``segment()`` every frame — all its points, no range filter — and set ground points to 0.

Conventions and where we deviate:

* **World frame.** We transform the points ourselves, in float64, into the window's first ego
  frame and call DUFOMap with ``cloud_transform=False`` and an identity-rotation pose whose
  translation is the LiDAR's origin in that frame (DUFOMap takes the ray origin from the pose's
  translation in both modes; checked). For a scene that fits one window this is the reference's
  first-frame normalisation.
* **Sensor origins.** ``scene.attrs["lidar_origins_m"]``: a JSON object ``{"<lidar_id>": [x, y,
  z]}`` of each LiDAR's optical centre in the ego frame, metres (written by the simulator, the AV2
  reader from ``egovehicle_SE3_sensor.feather`` and the Ouster reader from ``sensor_to_body``).
  Without it (e.g. an OpenSceneFlow file from elsewhere) every LiDAR's origin is the ego origin
  lifted by the preset's ``fallback_sensor_height_m`` (AV2's up_lidar is at z = 1.64 m, a truck's
  roof units at 2-3.5 m; the origin matters for the free space a ray carves, only little for the
  endpoint, which the voxels of radius d_s protect). LiDAR ids missing from the attribute also
  get the fallback.
* **Range** is measured from the point's own LiDAR origin (the ray length).
* **Rolling shutter.** By default, like the reference, each frame's rays start at the LiDAR's
  position at the sweep's reference time; the points are ego-compensated to that time, so the
  rays are those of a static sensor at the reference pose. ``dufo_origin_slices = S ≥ 1`` cuts
  each LiDAR's sweep into S time slices and starts each slice's rays at the mount's position at
  its mean firing time (the ego motion to the next frame, interpolated: :func:`sweep_ego_motion`,
  :func:`pose_fraction`). Measured no gain, so it is off (see
  :class:`~himo_lib.autolabel.config.AutoLabelConfig`).
* **Probes** (the blind rule, ``blind_nnd_ratio > 0``): after a window's frames are segmented,
  each frame's points moved ``blind_probe_m`` towards their LiDAR are segmented too
  (:meth:`DufoRunner._probe`): ``seen = 1`` where DUFOMap carved free space in front of the
  surface. The frames' own labels are taken first, so ``dufo`` is unchanged by the probes.
* **Threads.** ``dufo_num_threads = 1`` by default: dufomap 1.1.1 with several threads gives
  slightly different labels from run to run (measured), one thread repeats them byte for byte.
* **Sliding window** (the reference maps a whole log at once, ≈157 AV2 frames). With window W
  (``window_frames``), H = W // 4 context frames and C = W − 2H core frames: the scene is cut into
  consecutive blocks of C core frames; each block is segmented with a fresh map that integrated
  the W frames around it, ``[a − H, b + H)`` shifted inwards at the scene's ends so that it still
  holds W frames (when the scene has them). Each frame is integrated about W / C ≈ 2 times.
  A scene of at most W frames is one window: exactly the reference. Poses are normalised to
  each window's first frame, which also keeps coordinates small on long logs (UFOMap's octree has
  a finite extent).

  **Memory bound:** the map holds the evidence of at most W frames: O(W · points per frame)
  voxels, never the whole log. (The input :class:`~himo_lib.types.Scene` and the output labels
  are held in memory by the caller anyway, O(frames · points).)
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import ConfigError, InputError
from ..geometry import inv_se3
from ..types import Scene
from .config import AutoLabelConfig

__all__ = ["sensor_origins", "plan_windows", "Window", "DufoRunner", "MAX_ORIGIN_M"]

log = logging.getLogger(__name__)

#: A LiDAR origin farther than this from the ego origin is refused (the Scania trailer's rear units
#: are ~15 m behind the cab; 100 m is no real rig).
MAX_ORIGIN_M = 100.0


def _dufomap_module():
    """Import ``dufomap`` with its glog INFO chatter silenced (unless the user set the level)."""
    os.environ.setdefault("GLOG_minloglevel", "2")
    try:
        import dufomap
    except ImportError as exc:  # pragma: no cover - a dependency of the package
        raise ConfigError("the auto-labeller needs the 'dufomap' package (pip install dufomap)") from exc
    return dufomap


def sensor_origins(scene: Scene, config: AutoLabelConfig) -> tuple[dict[int, np.ndarray], str]:
    """LiDAR id → (3,) float64 origin in the ego frame, and where the origins came from.

    Every ``lidar_id`` that occurs in the scene gets an origin: from ``lidar_origins_m`` when it
    lists the id, else ``(0, 0, fallback_sensor_height_m)``.

    Raises:
        InputError: ``lidar_origins_m`` is not a JSON object of id → three finite numbers within
            ±:data:`MAX_ORIGIN_M` m.
    """
    ids = sorted({int(i) for f in scene.frames for i in np.unique(f.lidar_id)})
    fallback = np.array([0.0, 0.0, config.fallback_sensor_height_m])
    raw = scene.attrs.get("lidar_origins_m")
    given: dict[int, np.ndarray] = {}
    fix = ('store lidar_origins_m as a JSON object {"<lidar_id>": [x, y, z]} of each LiDAR\'s '
           "position in the ego frame, metres")
    if raw is not None:
        try:
            obj = json.loads(raw) if isinstance(raw, (str, bytes)) else raw
        except ValueError as exc:
            raise InputError("lidar_origins_m", f"is not JSON ({exc})", fix) from exc
        if not isinstance(obj, dict):
            raise InputError("lidar_origins_m", f"is a {type(obj).__name__}, not an object", fix)
        for k, v in obj.items():
            try:
                lid = int(k)
                xyz = np.asarray(v, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise InputError(f"lidar_origins_m[{str(k)[:20]!r}]", f"cannot be read ({exc})", fix) from exc
            if xyz.shape != (3,) or not np.all(np.isfinite(xyz)) or np.abs(xyz).max() > MAX_ORIGIN_M:
                raise InputError(f"lidar_origins_m[{str(k)[:20]!r}]",
                                 f"{v!r} is not three finite numbers within ±{MAX_ORIGIN_M:g} m", fix)
            given[lid] = xyz
    out = {i: given.get(i, fallback) for i in ids}
    missing = [i for i in ids if i not in given]
    if raw is None:
        source = f"fallback: ego origin + {config.fallback_sensor_height_m:g} m up (no lidar_origins_m)"
        log.info("%s: no lidar_origins_m; DUFOMap rays start %.2f m above the ego origin",
                 scene.scene_id, config.fallback_sensor_height_m)
    elif missing:
        source = f"lidar_origins_m; fallback for lidar ids {missing}"
        log.warning("%s: lidar_origins_m lacks lidar ids %s; using the fallback origin",
                    scene.scene_id, missing)
    else:
        source = "lidar_origins_m"
    return out, source


def sweep_ego_motion(scene: Scene, i: int) -> tuple[np.ndarray, float]:
    """``(ego_i_T_ego_next, seconds)``: frame i's ego motion to the next frame and its duration.

    From ``ego_next_T_ego`` when the frame has it, else from the poses of frame i+1; the last
    frame without ``ego_next_T_ego`` repeats the previous frame's motion (constant velocity).
    The duration is the timestamp difference to the next frame, else the sensor period.
    """
    frames, period = scene.frames, scene.sensor_period_s
    f = frames[i]
    span = period
    if i + 1 < len(frames):
        gap = (frames[i + 1].timestamp_ns - f.timestamp_ns) * 1e-9
        span = gap if gap > 0 else period
    if f.ego_next_T_ego is not None:
        rel = inv_se3(np.asarray(f.ego_next_T_ego, dtype=np.float64))
    elif i + 1 < len(frames):
        rel = inv_se3(f.world_T_ego) @ frames[i + 1].world_T_ego
    elif i > 0:
        rel = inv_se3(frames[i - 1].world_T_ego) @ f.world_T_ego
        gap = (f.timestamp_ns - frames[i - 1].timestamp_ns) * 1e-9
        span = gap if gap > 0 else period
    else:
        rel = np.eye(4)
    return rel, float(span)


def pose_fraction(rel: np.ndarray, a: float) -> np.ndarray:
    """The fraction ``a`` of the rigid motion ``rel`` (4, 4): rotation vector and translation
    scaled by ``a`` (the decoupled interpolation of :func:`himo_lib.geometry.interpolate_poses`
    between the identity and ``rel``); ``a`` outside [0, 1] extrapolates."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(a * Rotation.from_matrix(rel[:3, :3]).as_rotvec()).as_matrix()
    out[:3, 3] = a * rel[:3, 3]
    return out


@dataclass(frozen=True)
class Window:
    """One DUFOMap map: integrate frames ``[start, stop)``, segment core frames ``[core_start, core_stop)``."""

    start: int
    stop: int
    core_start: int
    core_stop: int


def plan_windows(n_frames: int, window_frames: int) -> list[Window]:
    """The sliding windows for a scene of ``n_frames`` (see the module docstring).

    Every frame is a core frame of exactly one window; windows hold ``min(W, n_frames)`` frames.
    """
    if n_frames < 1:
        return []
    w = int(window_frames)
    if n_frames <= w:
        return [Window(0, n_frames, 0, n_frames)]
    h = w // 4
    c = max(1, w - 2 * h)
    out = []
    for a in range(0, n_frames, c):
        b = min(a + c, n_frames)
        start = max(0, min(a - h, n_frames - w))
        stop = start + w
        # a short last block still lies inside [start, stop) because stop >= n_frames there
        start, stop = min(start, a), max(stop, b)
        out.append(Window(start, stop, a, b))
    return out


class DufoRunner:
    """Runs DUFOMap over the windows of one scene; :meth:`segment_window` gives each core frame's
    ``dufo`` labels (uint8, ground 0) and records the time spent per frame."""

    def __init__(self, scene: Scene, config: AutoLabelConfig,
                 ground: Sequence[np.ndarray]) -> None:
        self.scene = scene
        self.config = config
        self.ground = ground
        self.origins, self.origin_source = sensor_origins(scene, config)
        #: per-frame DUFOMap seconds: integration (every window the frame is in), its share of
        #: the window's propagate/cluster step, and its segmentation
        self.frame_seconds = np.zeros(len(scene), dtype=np.float64)
        self._motions: list = [None] * len(scene)
        #: frame index → ``seen`` probe labels (:meth:`_probe`), only when the blind rule is on
        self.seen: dict[int, np.ndarray] = {}

    def _new_map(self):
        c = self.config
        dufomap = _dufomap_module()
        m = dufomap.dufomap(c.dufo_resolution_m, c.dufo_d_s_m, c.dufo_d_p,
                            num_threads=c.dufo_num_threads, hit_extension=c.dufo_hit_extension,
                            ray_passthrough_hits=c.dufo_ray_passthrough_hits)
        m.setCluster(c.dufo_cluster_depth, c.dufo_cluster_min_points, c.dufo_cluster_max_dist_m)
        return m

    def _world(self, win: Window, i: int) -> np.ndarray:
        """win0_T_ego(i) = inv(world_T_ego(start)) · world_T_ego(i), float64."""
        return inv_se3(self.scene.frames[win.start].world_T_ego) @ self.scene.frames[i].world_T_ego

    def _integrate(self, m, win: Window, i: int) -> None:
        c = self.config
        f = self.scene.frames[i]
        t = self._world(win, i)
        pts = f.points.astype(np.float64)
        for lid in np.unique(f.lidar_id):
            sel = np.flatnonzero(f.lidar_id == lid)
            mount = self.origins[int(lid)]
            for idx, o in self._ray_groups(i, sel, mount):
                p = pts[idx]
                r = np.linalg.norm(p - o, axis=1)
                keep = (r > c.dufo_min_range_m) & (r < c.dufo_max_range_m)
                if not keep.any():
                    continue
                pw = (p[keep] @ t[:3, :3].T + t[:3, 3]).astype(np.float32)
                ow = t[:3, :3] @ o + t[:3, 3]
                m.run(pw, [float(ow[0]), float(ow[1]), float(ow[2]), 1.0, 0.0, 0.0, 0.0],
                      cloud_transform=False)

    def _ray_groups(self, i: int, sel: np.ndarray, mount: np.ndarray):
        """(point indices, ray origin in ego frame i) groups of one LiDAR's points ``sel``.

        ``dufo_origin_slices == 0`` (the reference): one group, the mount at the sweep's reference
        pose. ``S >= 1``: the sweep period is cut into S equal time slices by ``lidar_dt_s``; the
        points of slice k start their rays at the mount's position at the mean firing time of
        that slice (:func:`sweep_ego_motion`), so a rig moving at 25 m/s has its ray origins
        within 25 · T / (2S) m of the truth instead of up to 2.5 m behind it.
        """
        s = self.config.dufo_origin_slices
        if s == 0:
            return [(sel, mount)]
        f = self.scene.frames[i]
        rel, span = self._motion(i)
        dt = f.lidar_dt_s[sel].astype(np.float64)
        k = np.clip(np.floor(dt / self.scene.sensor_period_s * s), 0, s - 1).astype(np.int64)
        out = []
        for j in range(s):
            idx = sel[k == j]
            if idx.size == 0:
                continue
            a = float(np.mean(dt[k == j])) / span
            pose = pose_fraction(rel, a)
            out.append((idx, pose[:3, :3] @ mount + pose[:3, 3]))
        return out

    def _motion(self, i: int) -> tuple[np.ndarray, float]:
        if self._motions[i] is None:
            self._motions[i] = sweep_ego_motion(self.scene, i)
        return self._motions[i]

    def segment_window(self, win: Window, on_frame: Optional[Callable[[int, np.ndarray], None]] = None
                       ) -> dict[int, np.ndarray]:
        """Integrate ``[start, stop)``, propagate/cluster, segment the core frames.

        ``on_frame(i, dufo)`` is called as each core frame's labels are ready.
        """
        c = self.config
        m = self._new_map()
        for i in range(win.start, win.stop):
            t0 = time.perf_counter()
            self._integrate(m, win, i)
            self.frame_seconds[i] += time.perf_counter() - t0
        t0 = time.perf_counter()
        if c.dufo_propagate or c.dufo_cluster:
            m.oncePropagateCluster(if_propagate=c.dufo_propagate, if_cluster=c.dufo_cluster)
        share = (time.perf_counter() - t0) / max(1, win.core_stop - win.core_start)
        out = {}
        for i in range(win.core_start, win.core_stop):
            t0 = time.perf_counter()
            f = self.scene.frames[i]
            t = self._world(win, i)
            pw = (f.points.astype(np.float64) @ t[:3, :3].T + t[:3, 3]).astype(np.float32)
            o = t[:3, 3]
            lab = np.asarray(m.segment(pw, [float(o[0]), float(o[1]), float(o[2]), 1.0, 0.0, 0.0, 0.0],
                                       cloud_transform=False)).astype(np.uint8).reshape(-1)
            if lab.shape[0] != f.num_points:  # pragma: no cover - a dufomap contract violation
                raise RuntimeError(f"dufomap returned {lab.shape[0]} labels for {f.num_points} points")
            lab = (lab > 0).astype(np.uint8)
            lab[self.ground[i]] = 0
            self.frame_seconds[i] += time.perf_counter() - t0 + share
            out[i] = lab
        # the probes are segmented after every core frame: dufomap's segment() is not free of
        # side effects on the map when it runs multi-threaded (measured: probes interleaved with
        # the frames changed a few dufo labels from run to run), so the frames' labels are taken
        # first, exactly as without probes, and the probes run single-threaded (below)
        if c.blind_nnd_ratio > 0 and c.label_fn == "seflowpp_auto":
            for i in range(win.core_start, win.core_stop):
                t0 = time.perf_counter()
                self.seen[i] = self._probe(m, win, i)
                self.frame_seconds[i] += time.perf_counter() - t0
        if on_frame is not None:
            for i in range(win.core_start, win.core_stop):
                on_frame(i, out[i])
        del m
        return out

    def _probe(self, m, win: Window, i: int) -> np.ndarray:
        """``seen`` (N,) uint8 of frame i: 1 where the point moved ``blind_probe_m`` towards its
        LiDAR falls in a void (seen-empty) voxel of the map, i.e. where DUFOMap has carved free
        space in front of the surface; 0 for ground points and points closer than twice the
        probe distance. A cluster without such evidence is *blind* to DUFOMap (its rays were
        too sparse there to carve anything, see :mod:`himo_lib.autolabel.temporal`)."""
        c = self.config
        f = self.scene.frames[i]
        p = f.points.astype(np.float64)
        origin = np.zeros_like(p)
        for lid in np.unique(f.lidar_id):
            origin[f.lidar_id == lid] = self.origins[int(lid)]
        u = origin - p
        dist = np.linalg.norm(u, axis=1)
        ok = (dist > 2.0 * c.blind_probe_m) & ~self.ground[i]
        q = p + c.blind_probe_m * u / np.maximum(dist, 1e-9)[:, None]
        t = self._world(win, i)
        qw = (q @ t[:3, :3].T + t[:3, 3]).astype(np.float32)
        o = t[:3, 3]
        seen = np.asarray(m.segment(qw, [float(o[0]), float(o[1]), float(o[2]), 1.0, 0.0, 0.0, 0.0],
                                    cloud_transform=False)).reshape(-1) > 0
        return (seen & ok).astype(np.uint8)

