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

__all__ = ["FrameWindow", "FlowEstimate", "ObjectMotions", "Estimator", "CarriesState", "window",
           "neighbour_stride"]


@dataclass(frozen=True, eq=False)
class FrameWindow:
    """Frame t and its neighbours.

    Attributes:
        cur: frame t.
        prev: frame t−1 or None (first frame); t−s when the estimator asks for neighbours s frames
            apart (:func:`neighbour_stride`; nearer at the scene's start).
        next: frame t+1 (or t+s, nearer at the end) or None (last frame).
        next_T_cur: (4, 4) float64 ego(next) ← ego(t); extrapolated on the last frame.
        cur_T_prev: (4, 4) float64 ego(t) ← ego(prev), or None on the first frame.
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


def window(scene: Scene, index: int, stride: int = 1) -> FrameWindow:
    """The window of frame ``index`` of ``scene``: its neighbours ``stride`` frames away (nearer at
    the scene's ends), so that an estimator can ask for neighbours a minimum time apart at high
    frame rates (:func:`neighbour_stride`). ``stride=1`` is the paper's (t−1, t, t+1)."""
    frames = scene.frames
    stride = max(1, int(stride))
    prev = frames[max(0, index - stride)] if index > 0 else None
    j = min(len(frames) - 1, index + stride)
    nxt = frames[j] if j > index else None
    cur_T_prev = relative_pose(prev.world_T_ego, frames[index].world_T_ego) if prev is not None else None
    fwd = next_T_cur(scene, index)
    for k in range(index + 1, j):  # ego(j) <- ego(t): the steps composed, as next_T_cur takes each
        fwd = next_T_cur(scene, k) @ fwd
    return FrameWindow(cur=frames[index], prev=prev, next=nxt, next_T_cur=fwd,
                       cur_T_prev=cur_T_prev, sensor_period_s=scene.sensor_period_s, index=index)


def neighbour_stride(estimator, sensor_period_s: float) -> int:
    """How many frames apart ``estimator`` wants its neighbours at this sensor period: its
    ``neighbour_stride(period)`` when it has one (``rigid`` with ``min_baseline_s``), else 1."""
    f = getattr(estimator, "neighbour_stride", None)
    return max(1, int(f(sensor_period_s))) if callable(f) else 1
