"""The two estimators that need no model: ``none`` (ego-motion only) and ``gt`` (the oracle)."""

from __future__ import annotations

import logging

import numpy as np

from ..motion import residual_from_full_flow
from ..geometry import inv_se3
from .base import FlowEstimate, FrameWindow, ObjectMotions

log = logging.getLogger(__name__)

#: A point is dynamic when its residual speed reaches 0.5 m/s (the scene-flow v1 threshold,
#: reference-method.md §7.1: 0.05 m per 0.1 s).
DYNAMIC_SPEED_MPS = 0.5


class NoneEstimator:
    """Zero residual flow: the input as the dataset delivers it (ego-motion compensation only)."""

    name = "none"

    def estimate(self, window: FrameWindow) -> FlowEstimate:
        n = window.cur.num_points
        return FlowEstimate(np.zeros((n, 3), np.float32), np.zeros(n, bool))


def fit_rigid(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Least-squares rigid transform M with ``M·p ≈ q`` (Kabsch; (4, 4) float64, no reflection)."""
    p = np.asarray(p, np.float64)
    q = np.asarray(q, np.float64)
    cp, cq = p.mean(axis=0), q.mean(axis=0)
    u, _, vt = np.linalg.svd((p - cp).T @ (q - cq))
    sign = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag([1.0, 1.0, sign]) @ u.T
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = cq - rot @ cp
    return out


class GroundTruthEstimator:
    """Oracle: the scene's own ground-truth flow, ego motion removed. For testing and upper bounds.

    With GT instance ids it also reports each moving instance's rigid motion over one period in
    frame t's axes (a Kabsch fit of p ↦ its GT position at t+1 brought back by the ego motion), so
    rotation-aware compensation can be run on the oracle too.
    Frames without GT flow (the last frame of a recorded log) get zero residual and a warning.
    """

    name = "gt"

    def estimate(self, window: FrameWindow) -> FlowEstimate:
        f = window.cur
        n = f.num_points
        if f.gt is None or f.gt.flow is None:
            log.warning("frame %s has no ground-truth flow; the gt oracle leaves it uncorrected", f.key)
            return FlowEstimate(np.zeros((n, 3), np.float32), np.zeros(n, bool))
        r = residual_from_full_flow(f, f.gt.flow, window.next_T_cur)
        r[~f.gt.flow_is_valid] = 0.0
        speed = np.linalg.norm(r, axis=1) / window.sensor_period_s
        dynamic = speed >= DYNAMIC_SPEED_MPS
        cluster = np.full(n, -1, np.int32)
        transforms = []
        inst = f.gt.instance_id
        # the body's motion in frame t's own axes: where the point is at t+1, brought back from
        # ego(t+1) by the ego motion (r itself is in ego(t+1)'s axes, as the reference defines it)
        cur_T_next = inv_se3(window.next_T_cur)
        for k in np.unique(inst[dynamic & (inst > 0)]):
            rows = np.nonzero((inst == k) & f.gt.flow_is_valid)[0]
            if rows.size < 3:
                continue
            p = f.points[rows].astype(np.float64)
            q = (p + f.gt.flow[rows]) @ cur_T_next[:3, :3].T + cur_T_next[:3, 3]
            cluster[rows] = len(transforms)
            transforms.append(fit_rigid(p, q))
        return FlowEstimate(r, dynamic, ObjectMotions(cluster, np.asarray(transforms).reshape(-1, 4, 4)))


def build_none(**_cfg) -> NoneEstimator:
    return NoneEstimator()


def build_gt(**_cfg) -> GroundTruthEstimator:
    return GroundTruthEstimator()
