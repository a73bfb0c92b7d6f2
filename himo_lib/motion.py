"""Ego motion between sweeps: the step from one frame to the next and the flow it explains.

The estimators, the metrics and the plots need these; the compensation step (D = V·ΔT,
:mod:`himo_lib.compensation`) is a separate concern that re-exports them for old imports.
"""

from __future__ import annotations

import numpy as np

from .geometry import pose_flow, relative_pose
from .types import Frame, Scene

__all__ = ["next_T_cur", "residual_from_full_flow"]


def next_T_cur(scene: Scene, index: int) -> np.ndarray:
    """Ego motion from frame ``index`` to the next sweep, ``ego(t+1) ← ego(t)`` (4×4 float64).

    Uses the frame's ``ego_motion`` when stored (the reference does the same), else
    ``inv(pose[t+1]) @ pose[t]``; on the last frame without ``ego_motion`` the previous step's
    motion is repeated (constant velocity).
    """
    frames = scene.frames
    f = frames[index]
    if f.ego_next_T_ego is not None:
        return f.ego_next_T_ego
    if index + 1 < len(frames):
        return relative_pose(f.world_T_ego, frames[index + 1].world_T_ego)
    if index >= 1:
        # constant velocity: the motion prev→cur, expressed in cur's frame, repeated
        return relative_pose(frames[index - 1].world_T_ego, f.world_T_ego)
    return np.eye(4)


def residual_from_full_flow(frame: Frame, full_flow: np.ndarray, ego_next_T_ego: np.ndarray) -> np.ndarray:
    """Residual flow = full flow (incl. ego motion) − pose flow; (N, 3) float32."""
    return (np.asarray(full_flow, dtype=np.float32) - pose_flow(frame.points, ego_next_T_ego)).astype(np.float32)
