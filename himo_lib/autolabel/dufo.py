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
* **Rolling shutter.** Like the reference, each frame's rays start at the LiDAR's position at the
  sweep's reference time; the points are ego-compensated to that time, so the rays are those of a
  static sensor at the reference pose.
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
            sel = f.lidar_id == lid
            o = self.origins[int(lid)]
            p = pts[sel]
            r = np.linalg.norm(p - o, axis=1)
            keep = (r > c.dufo_min_range_m) & (r < c.dufo_max_range_m)
            if not keep.any():
                continue
            pw = (p[keep] @ t[:3, :3].T + t[:3, 3]).astype(np.float32)
            ow = t[:3, :3] @ o + t[:3, 3]
            m.run(pw, [float(ow[0]), float(ow[1]), float(ow[2]), 1.0, 0.0, 0.0, 0.0],
                  cloud_transform=False)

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
            if on_frame is not None:
                on_frame(i, lab)
        del m
        return out

