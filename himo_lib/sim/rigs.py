"""Multi-LiDAR rig presets for the simulator: spinning LiDARs, their mounts, beams and phases.

A spinning LiDAR fires ``B`` beams at fixed elevations, ``C`` columns per revolution, one
revolution per sensor period ``T``. Column ``j`` of LiDAR ``k`` fires at
``t = ((phase_k + j / C) mod 1) · T`` after the sweep start, so every point's ``lidar_dt`` is in
``[0, T)``. Two LiDARs whose phases differ by 0.5 see the same azimuth ``T / 2`` apart, which is
what makes a moving object appear twice in a merged multi-LiDAR sweep (paper Sec. III, Fig. 2b).

``lidar_id`` of a point is the LiDAR's index in :attr:`RigSpec.lidars` **plus one** (1-based, like
AV2's 1 = up lidar, 2 = down lidar).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import se3, yaw_matrix

__all__ = ["LidarSpec", "RigSpec", "RIGS", "VLP32C_ELEVATIONS_DEG", "uniform_elevations"]

#: Beam elevations of a VLP-32C-like unit, degrees (dense around the horizon).
VLP32C_ELEVATIONS_DEG: tuple[float, ...] = (
    -25.0, -15.64, -11.31, -8.84, -7.25, -6.15, -5.33, -4.67, -4.0, -3.67, -3.33, -3.0,
    -2.67, -2.33, -2.0, -1.67, -1.33, -1.0, -0.67, -0.33, 0.0, 0.33, 0.67, 1.0,
    1.33, 1.67, 2.33, 3.33, 4.67, 7.0, 10.33, 15.0,
)


def uniform_elevations(n: int, low_deg: float, high_deg: float) -> tuple[float, ...]:
    """``n`` evenly spaced beam elevations from ``low_deg`` to ``high_deg`` (Ouster-style)."""
    return tuple(float(e) for e in np.linspace(low_deg, high_deg, n))


@dataclass(frozen=True)
class LidarSpec:
    """One spinning LiDAR of a rig.

    Attributes:
        name: label (e.g. ``"up"``).
        position_m: (x, y, z) of the optical centre in the ego frame, metres.
        yaw_deg: mount yaw about the ego z axis, degrees (0 = facing the ego's +x).
        elevations_deg: beam elevations in the LiDAR frame, degrees (B beams).
        columns: firings per revolution (C).
        phase: fraction of the period after the sweep start at which column 0 fires, in [0, 1).
        azimuth0_deg: LiDAR-frame azimuth of column 0, degrees.
        clockwise: spin direction seen from above (Velodyne units spin clockwise).
    """

    name: str
    position_m: tuple[float, float, float]
    yaw_deg: float
    elevations_deg: tuple[float, ...]
    columns: int
    phase: float = 0.0
    azimuth0_deg: float = 180.0
    clockwise: bool = True

    @property
    def ego_T_lidar(self) -> np.ndarray:
        """(4, 4) float64 mount pose, LiDAR → ego."""
        return se3(yaw_matrix(np.deg2rad(self.yaw_deg)), self.position_m)

    @property
    def num_beams(self) -> int:
        return len(self.elevations_deg)

    def firing_schedule(self, columns: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Firing order of one revolution.

        Returns ``(frac, azimuth_rad)``, both (C,) float64: the ``s``-th firing after the sweep start
        happens at ``frac[s] · T`` (``frac = s / C``) and points at LiDAR-frame azimuth
        ``azimuth_rad[s]``, continuous (unwrapped) in ``s``. The column fired is
        ``j = (s − round(phase · C)) mod C``, which is the module docstring's schedule.
        """
        c = int(columns or self.columns)
        s = np.arange(c, dtype=np.float64)
        j0 = int(round(self.phase * c)) % c
        sign = -1.0 if self.clockwise else 1.0
        az = np.deg2rad(self.azimuth0_deg) + sign * 2.0 * np.pi * (s - j0) / c
        return s / c, az


@dataclass(frozen=True)
class RigSpec:
    """A vehicle with several LiDARs.

    Attributes:
        name: preset name.
        lidars: the LiDARs; ``lidar_id = index + 1``.
        ego_front_m / ego_rear_m: ego body extent along its x axis from the ego origin (rear is
            negative), used to keep same-lane traffic clear of the ego.
        ego_half_width_m: half the ego body width.
        default_speed_mps: ego speed when the caller gives none.
    """

    name: str
    lidars: tuple[LidarSpec, ...]
    ego_front_m: float
    ego_rear_m: float
    ego_half_width_m: float
    default_speed_mps: float = 25.0

    @property
    def num_rays(self) -> int:
        return sum(l.num_beams * l.columns for l in self.lidars)


_OUSTER32 = uniform_elevations(32, -22.5, 22.5)
_CORNER32 = uniform_elevations(32, -40.0, 5.0)

RIGS: dict[str, RigSpec] = {
    # Argoverse 2 style: two stacked VLP-32C-like roof units spinning in opposite phase.
    "av2": RigSpec(
        name="av2",
        lidars=(
            LidarSpec("up", (1.35, 0.0, 2.0), 0.0, VLP32C_ELEVATIONS_DEG, 1800, phase=0.0),
            LidarSpec("down", (1.35, 0.0, 1.8), 0.0, VLP32C_ELEVATIONS_DEG, 1800, phase=0.5),
        ),
        ego_front_m=3.9, ego_rear_m=-1.0, ego_half_width_m=1.0, default_speed_mps=25.0,
    ),
    # Tractor-trailer (~18 m) with six units at different mounts and phases (Scania-like).
    "truck": RigSpec(
        name="truck",
        lidars=(
            LidarSpec("roof_front_left", (2.8, 1.0, 3.4), 30.0, _OUSTER32, 880, phase=0.0),
            LidarSpec("roof_front_right", (2.8, -1.0, 3.4), -30.0, _OUSTER32, 880, phase=0.5),
            LidarSpec("cab_corner_left", (3.3, 1.3, 2.2), 90.0, _CORNER32, 880, phase=0.25),
            LidarSpec("cab_corner_right", (3.3, -1.3, 2.2), -90.0, _CORNER32, 880, phase=0.75),
            LidarSpec("trailer_rear_left", (-14.3, 1.25, 3.0), 150.0, _OUSTER32, 880, phase=0.125),
            LidarSpec("trailer_rear_right", (-14.3, -1.25, 3.0), -150.0, _OUSTER32, 880,
                      phase=0.625),
        ),
        ego_front_m=3.5, ego_rear_m=-14.5, ego_half_width_m=1.3, default_speed_mps=23.0,
    ),
}
