"""The scene-flow estimator interface (paper Sec. III-B: HiMo is agnostic to the estimator).

An estimator receives a :class:`FrameWindow` — frame t with its neighbours t−1 and t+1 where they
exist, and the ego motions between them — and returns a :class:`FlowEstimate`: the **residual**
(non-ego) flow of frame t's points over one sensor period, in frame t's ego frame, plus a per-point
dynamic flag. The pipeline turns it into correction vectors (:mod:`himo_lib.compensation`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol, runtime_checkable

import numpy as np

from ..motion import next_T_cur
from ..geometry import relative_pose
from ..types import Frame, Scene

__all__ = ["FrameWindow", "FlowEstimate", "ObjectMotions", "Estimator", "CarriesState", "window"]


@dataclass(frozen=True, eq=False)
class FrameWindow:
    """Frame t and its neighbours.

    Attributes:
        cur: frame t.
        prev: frame t−1 or None (first frame).
        next: frame t+1 or None (last frame).
        next_T_cur: (4, 4) float64 ego(t+1) ← ego(t); extrapolated on the last frame.
        cur_T_prev: (4, 4) float64 ego(t) ← ego(t−1), or None on the first frame.
        sensor_period_s: T_sensor, seconds.
        index: t within the scene.
    """

    cur: Frame
    prev: Optional[Frame]
    next: Optional[Frame]
    next_T_cur: np.ndarray
    cur_T_prev: Optional[np.ndarray]
    sensor_period_s: float
    index: int = 0


@dataclass(frozen=True, eq=False)
class ObjectMotions:
    """The rigid motion of each moving object an estimator found (optional estimator output).

    Attributes:
        cluster: (N,) int32, the object of each point of frame t (index into ``transforms``),
            −1 = not part of a moving object.
        transforms: (K, 4, 4) float64, object k's rigid motion over one sensor period in frame t's
            ego axes (x ↦ M_k·x); on the last frame, as for the flow, the backward-extrapolated
            forward motion. ``residual_flow = M_k·p − p`` on its points.
    """

    cluster: np.ndarray
    transforms: np.ndarray

    @staticmethod
    def empty(n: int) -> "ObjectMotions":
        return ObjectMotions(np.full(n, -1, np.int32), np.zeros((0, 4, 4)))


@dataclass(frozen=True, eq=False)
class FlowEstimate:
    """Estimator output for frame t.

    Attributes:
        residual_flow: (N, 3) float32 metres over one sensor period, ego motion removed, in frame
            t's ego frame (for the last frame: the backward motion under constant velocity).
        dynamic: (N,) bool, True where the estimator considers the point moving.
        motion: the objects' rigid motions when the estimator models them (``rigid``), else None;
            used by rotation-aware compensation (:mod:`himo_lib.compensation`).
    """

    residual_flow: np.ndarray
    dynamic: np.ndarray
    motion: Optional[ObjectMotions] = None


@runtime_checkable
class Estimator(Protocol):
    """What every estimator implements; ``name`` is its registry key."""

    name: str

    def estimate(self, window: FrameWindow) -> FlowEstimate:  # pragma: no cover - protocol
        ...


@runtime_checkable
class CarriesState(Protocol):
    """An estimator whose estimate of frame t uses what it found on frame t−1 (``rigid``'s
    motion priors). A stream resumed on another server process hands that state over, so that
    its results equal one uninterrupted run (:mod:`services.grpc.session_redis`):

    * ``carry_state(frame)`` — after ``frame`` was estimated: the state the next frame needs, as
      bytes (None when there is none);
    * ``restore_state(frame, data)`` — before the next frame is estimated by a fresh estimator:
      ``frame`` is (a copy of) that frame, ``data`` what ``carry_state`` returned.
    """

    def carry_state(self, frame: Frame) -> Optional[bytes]:  # pragma: no cover - protocol
        ...

    def restore_state(self, frame: Frame, data: bytes) -> None:  # pragma: no cover - protocol
        ...


def window(scene: Scene, index: int) -> FrameWindow:
    """The window of frame ``index`` of ``scene``."""
    frames = scene.frames
    prev = frames[index - 1] if index > 0 else None
    nxt = frames[index + 1] if index + 1 < len(frames) else None
    cur_T_prev = relative_pose(prev.world_T_ego, frames[index].world_T_ego) if prev is not None else None
    return FrameWindow(cur=frames[index], prev=prev, next=nxt, next_T_cur=next_T_cur(scene, index),
                       cur_T_prev=cur_T_prev, sensor_period_s=scene.sensor_period_s, index=index)
