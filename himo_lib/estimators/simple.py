"""The two estimators that need no model: ``none`` (ego-motion only) and ``gt`` (the oracle)."""

from __future__ import annotations

import logging

import numpy as np

from ..compensation import residual_from_full_flow
from .base import FlowEstimate, FrameWindow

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


class GroundTruthEstimator:
    """Oracle: the scene's own ground-truth flow, ego motion removed. For testing and upper bounds.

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
        return FlowEstimate(r, speed >= DYNAMIC_SPEED_MPS)


def build_none(**_cfg) -> NoneEstimator:
    return NoneEstimator()


def build_gt(**_cfg) -> GroundTruthEstimator:
    return GroundTruthEstimator()
