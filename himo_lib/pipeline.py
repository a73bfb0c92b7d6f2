"""The HiMo pipeline on a whole scene: window → flow estimate → correction vectors (paper Fig. 3).

One frame loop for every caller: :func:`estimate_flows` (each frame's window through the estimator,
in order, so that estimators that carry motion priors from frame to frame see them) and
:func:`compensate_frame` / :func:`compensate_scene` (D = V·ΔT, rotation-aware where asked and the
estimator reports object motions). :func:`undistort_scene` is the two composed; the service's job
stages, its gRPC server and the benchmarks call the same two, so their results equal it by
construction.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Mapping, Optional, Sequence, Union

from .compensation import compensate_points
from .estimators import DEFAULT_ESTIMATOR, Estimator, build_estimator, window
from .estimators.base import FlowEstimate, neighbour_stride
from .types import Frame, FrameResult, Scene, SceneResult

__all__ = ["undistort_scene", "undistort_frame", "estimate_flows", "compensate_frame", "compensate_scene",
           "FrameFlow", "ROTATION_AWARE"]


#: Rotation-aware compensation (screw interpolation of each object's rigid motion, see
#: :mod:`himo_lib.compensation`) where the estimator reports object motions. Off by default, as
#: measured by benchmarks/estimators.py (docs/RESULTS.md): with the exact motions (``gt``) it
#: removes the linear form's error on turning objects (MPE 3 mm → 0 on the urban scenes), but
#: with ``rigid``'s estimated yaw rates it gains nothing (turning objects: 0.040 vs 0.039 m MPE).
#: False = the paper's linear D = F/T·ΔT everywhere.
ROTATION_AWARE = False


@dataclass(frozen=True)
class FrameFlow:
    """One frame's flow estimate and the seconds the estimator took for it."""

    index: int
    estimate: FlowEstimate
    seconds: float


def estimate_flows(scene: Scene, estimator: Estimator, *,
                   on_frame: Optional[Callable[[FrameFlow], None]] = None,
                   frames: Optional[Sequence[int]] = None) -> list[FrameFlow]:
    """The estimator on every frame's window (t−1, t, t+1), in order; ``frames`` picks some.

    ``on_frame`` is called after each frame (progress, cost accounting); an exception it raises
    (cancellation, a deadline) stops the loop before the next frame and propagates.
    """
    out = []
    stride = neighbour_stride(estimator, scene.sensor_period_s)
    for i in (range(len(scene)) if frames is None else frames):
        t0 = time.perf_counter()
        est = estimator.estimate(window(scene, i, stride))
        ff = FrameFlow(i, est, time.perf_counter() - t0)
        out.append(ff)
        if on_frame is not None:
            on_frame(ff)
    return out


def compensate_frame(frame: Frame, est: FlowEstimate, sensor_period_s: float, *,
                     rotation_aware: bool = ROTATION_AWARE) -> FrameResult:
    """D = V·ΔT for one frame from its flow estimate (rotation-aware where asked and possible)."""
    motion = est.motion if rotation_aware else None
    pts, d = compensate_points(frame.points, est.residual_flow, frame.lidar_dt_s, sensor_period_s,
                               motion=motion)
    return FrameResult(key=frame.key, points_undistorted=pts, comp_dis=d,
                       flow_est=est.residual_flow, dynamic=est.dynamic)


def compensate_scene(scene: Scene, flows: Sequence[FrameFlow], *,
                     rotation_aware: bool = ROTATION_AWARE) -> list[FrameResult]:
    """:func:`compensate_frame` of every estimated frame (``flows`` from :func:`estimate_flows`)."""
    return [compensate_frame(scene.frames[ff.index], ff.estimate, scene.sensor_period_s,
                             rotation_aware=rotation_aware) for ff in flows]


def undistort_frame(scene: Scene, index: int, estimator: Estimator, *,
                    rotation_aware: bool = ROTATION_AWARE) -> FrameResult:
    """Compensate frame ``index`` of ``scene`` with ``estimator``."""
    (ff,) = estimate_flows(scene, estimator, frames=[index])
    return compensate_frame(scene.frames[index], ff.estimate, scene.sensor_period_s,
                            rotation_aware=rotation_aware)


def undistort_scene(scene: Scene, estimator: Union[str, Estimator] = DEFAULT_ESTIMATOR, *,
                    progress: Union[bool, Mapping] = False,
                    rotation_aware: bool = ROTATION_AWARE) -> SceneResult:
    """Compensate every frame of ``scene`` (first and last included) with ``estimator`` (default:
    the project's default estimator, as ``himo undistort``; ``"none"`` = ego-motion only).

    ``progress``: a tqdm bar on stderr; a mapping gives the bar's options (``position``, ``leave``,
    ``desc``) for callers that stack bars. Raises InputError for a scene of fewer than two
    frames: scene flow needs a neighbour.
    """
    scene.require_frames(2, "scene-flow-based undistortion")
    est = build_estimator(estimator) if isinstance(estimator, str) else estimator
    bar = None
    if progress:
        from tqdm import tqdm

        opts = {"desc": f"undistort ({est.name})", **(progress if isinstance(progress, Mapping) else {})}
        bar = tqdm(total=len(scene), unit="frame", **opts)
    frames, per_frame = [], []

    def on_frame(ff: FrameFlow) -> None:  # compensate each frame as soon as its flow exists
        t0 = time.perf_counter()
        frames.append(compensate_frame(scene.frames[ff.index], ff.estimate, scene.sensor_period_s,
                                       rotation_aware=rotation_aware))
        per_frame.append(ff.seconds + time.perf_counter() - t0)
        if bar is not None:
            bar.update(1)

    try:
        estimate_flows(scene, est, on_frame=on_frame)
    finally:
        if bar is not None:
            bar.close()
    return SceneResult(scene_id=scene.scene_id, estimator=est.name,
                       sensor_period_s=scene.sensor_period_s, frames=tuple(frames),
                       timings_s={"per_frame": per_frame, "total": sum(per_frame)})
