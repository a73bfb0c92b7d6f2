"""The HiMo pipeline on a whole scene: window → flow estimate → correction vectors (paper Fig. 3)."""

from __future__ import annotations

import time
from typing import Union

from .compensation import compensate_points
from .estimators import Estimator, build_estimator, window
from .types import FrameResult, Scene, SceneResult

__all__ = ["undistort_scene", "undistort_frame"]


def undistort_frame(scene: Scene, index: int, estimator: Estimator) -> FrameResult:
    """Compensate frame ``index`` of ``scene`` with ``estimator``."""
    win = window(scene, index)
    est = estimator.estimate(win)
    f = win.cur
    pts, d = compensate_points(f.points, est.residual_flow, f.lidar_dt_s, scene.sensor_period_s)
    return FrameResult(key=f.key, points_undistorted=pts, comp_dis=d,
                       flow_est=est.residual_flow, dynamic=est.dynamic)


def undistort_scene(scene: Scene, estimator: Union[str, Estimator] = "none", *,
                    progress: bool = False) -> SceneResult:
    """Compensate every frame of ``scene`` (first and last included).

    Raises InputError for a scene of fewer than two frames: scene flow needs a neighbour.
    """
    scene.require_frames(2, "scene-flow-based undistortion")
    est = build_estimator(estimator) if isinstance(estimator, str) else estimator
    it = range(len(scene))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"undistort ({est.name})", unit="frame")
    frames, per_frame = [], []
    for i in it:
        t0 = time.perf_counter()
        frames.append(undistort_frame(scene, i, est))
        per_frame.append(time.perf_counter() - t0)
    return SceneResult(scene_id=scene.scene_id, estimator=est.name,
                       sensor_period_s=scene.sensor_period_s, frames=tuple(frames),
                       timings_s={"per_frame": per_frame, "total": sum(per_frame)})
