"""The ego vehicle's motion: constant speed and constant (default zero) yaw rate on the plane z = 0.

Times are seconds since the first sweep's start (simulation time). The ego origin sits on the
ground (z = 0), as in AV2 where the ego frame's origin is at the rear axle on the road.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["EgoTrajectory"]


@dataclass(frozen=True)
class EgoTrajectory:
    """Planar constant-velocity, constant-yaw-rate ego motion.

    Attributes:
        x0_m, y0_m: world position at t = 0, metres.
        speed_mps: forward speed, m/s.
        yaw_rate_rps: yaw rate, rad/s (0 = straight along world +x).
    """

    x0_m: float
    y0_m: float
    speed_mps: float
    yaw_rate_rps: float = 0.0

    def yaw_xy(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Yaw (K,) rad and world position (K, 3) metres at times ``t_s`` (K,)."""
        t = np.asarray(t_s, dtype=np.float64)
        w, v = self.yaw_rate_rps, self.speed_mps
        yaw = w * t
        pos = np.zeros(t.shape + (3,))
        if abs(w) < 1e-12:
            pos[..., 0] = self.x0_m + v * t
            pos[..., 1] = self.y0_m
        else:
            pos[..., 0] = self.x0_m + v / w * np.sin(yaw)
            pos[..., 1] = self.y0_m + v / w * (1.0 - np.cos(yaw))
        return yaw, pos

    def world_T_ego(self, t_s: float) -> np.ndarray:
        """(4, 4) float64 ego → world pose at time ``t_s``."""
        yaw, pos = self.yaw_xy(np.array([t_s]))
        c, s = np.cos(yaw[0]), np.sin(yaw[0])
        out = np.eye(4)
        out[:2, :2] = [[c, -s], [s, c]]
        out[:3, 3] = pos[0]
        return out

    def x_at(self, t_s: float) -> float:
        return float(self.yaw_xy(np.array([t_s]))[1][0, 0])
