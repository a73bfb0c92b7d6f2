"""Shared fixtures: tiny hand-built scenes and the location of the real data in ../shared/data."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from himo_lib.geometry import se3
from himo_lib.types import Frame, FrameGT, Scene

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path | None:
    """../shared/data beside the repository (or $HIMO_SHARED_DATA); None when absent."""
    env = os.environ.get("HIMO_SHARED_DATA")
    for cand in ([Path(env)] if env else []) + [REPO.parent / "shared" / "data"]:
        if cand.is_dir():
            return cand
    return None


@pytest.fixture
def shared_data() -> Path:
    d = shared_data_dir()
    if d is None:
        pytest.skip("real LiDAR data not found: expected ../shared/data beside the repo or $HIMO_SHARED_DATA")
    return d


def moving_car_scene(*, speed_mps: float = 20.0, period_s: float = 0.1, n_frames: int = 2,
                     ego_speed_mps: float = 0.0, n_points: int = 40, center=(10.0, 0.0, 1.0)) -> Scene:
    """A car (instance 1, REGULAR_VEHICLE) moving along +x, half its points seen at dt = 0 and half
    at dt = T/2 (two LiDARs), plus static background points. GT flow includes ego motion."""
    rng = np.random.default_rng(0)
    frames = []
    for i in range(n_frames):
        t = i * period_s
        world_T_ego = se3(translation=(ego_speed_mps * t, 0, 0))
        car = rng.uniform(-1, 1, (n_points, 3)) * [2.0, 0.9, 0.7] + center
        dt_car = np.where(np.arange(n_points) < n_points // 2, 0.0, period_s / 2)
        bg = np.c_[rng.uniform(-30, 30, (60, 2)), rng.uniform(0, 3, 60)]
        bg = bg[np.hypot(bg[:, 0], bg[:, 1]) > 5]
        dt_bg = rng.uniform(0, period_s / 2, len(bg))  # the car's second half is the last point
        pts = np.r_[car, bg].astype(np.float32)
        dt = np.r_[dt_car, dt_bg].astype(np.float32)
        n = len(pts)
        ego_step = ego_speed_mps * period_s
        flow = np.zeros((n, 3), np.float32)
        flow[:, 0] = -ego_step  # pose flow of a straight-driving ego
        flow[:n_points, 0] += speed_mps * period_s
        inst = np.r_[np.ones(n_points, np.int32), np.zeros(len(bg), np.int32)]
        cat = np.r_[np.full(n_points, 19, np.uint8), np.zeros(len(bg), np.uint8)]
        frames.append(Frame.build(
            timestamp_ns=int(round(t * 1e9)), points=pts, lidar_dt_s=dt,
            lidar_id=np.r_[np.ones(n_points // 2), 2 * np.ones(n - n_points // 2)],
            world_T_ego=world_T_ego, ground_mask=np.zeros(n, bool),
            ego_next_T_ego=se3(translation=(-ego_step, 0, 0)),
            gt=FrameGT(flow=flow, flow_is_valid=np.ones(n, bool), instance_id=inst, category=cat)))
    return Scene(frames=tuple(frames), sensor_period_s=period_s, scene_id="car")
