"""The HiMo pipeline on a whole scene: window → flow estimate → correction vectors (paper Fig. 3)."""

from __future__ import annotations

import time
from typing import Union

from .compensation import compensate_points
from .estimators import Estimator, build_estimator, window
from .types import FrameResult, Scene, SceneResult

__all__ = ["undistort_scene", "undistort_frame", "ROTATION_AWARE"]


#: Rotation-aware compensation (screw interpolation of each object's rigid motion, see
#: :mod:`himo_lib.compensation`) where the estimator reports object motions. Off by default, as
#: measured by benchmarks/estimators.py (docs/RESULTS.md): with the exact motions (``gt``) it
#: removes the linear form's error on turning objects (MPE 3 mm → 0 on the urban scenes), but
#: with ``rigid``'s estimated yaw rates it gains nothing (turning objects: 0.040 vs 0.039 m MPE).
#: False = the paper's linear D = F/T·ΔT everywhere.
ROTATION_AWARE = False


def undistort_frame(scene: Scene, index: int, estimator: Estimator, *,
                    rotation_aware: bool = ROTATION_AWARE) -> FrameResult:
    """Compensate frame ``index`` of ``scene`` with ``estimator``."""
    win = window(scene, index)
    est = estimator.estimate(win)
    f = win.cur
    motion = est.motion if rotation_aware else None
    pts, d = compensate_points(f.points, est.residual_flow, f.lidar_dt_s, scene.sensor_period_s,
                               motion=motion)
    return FrameResult(key=f.key, points_undistorted=pts, comp_dis=d,
                       flow_est=est.residual_flow, dynamic=est.dynamic)


def undistort_scene(scene: Scene, estimator: Union[str, Estimator] = "none", *,
                    progress: bool = False, rotation_aware: bool = ROTATION_AWARE) -> SceneResult:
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
        frames.append(undistort_frame(scene, i, est, rotation_aware=rotation_aware))
        per_frame.append(time.perf_counter() - t0)
    return SceneResult(scene_id=scene.scene_id, estimator=est.name,
                       sensor_period_s=scene.sensor_period_s, frames=tuple(frames),
                       timings_s={"per_frame": per_frame, "total": sum(per_frame)})
