"""HiMo compensation (paper Sec. III-B, Eqs. 1–2; reference-method.md §2.1).

For every point p of a sweep with firing time ``lidar_dt`` (seconds after the sweep start):

    r(p)  = F_est(p) − pose_flow(p)                 residual (non-ego) flow over one period
    ΔT(p) = max_over_frame(lidar_dt) − lidar_dt(p)   time to the sweep's last point, ≥ 0
    D(p)  = r(p) / T_sensor · ΔT(p)                  correction vector (Eq. 1 with V = F / T, Eq. 2)
    p'    = p + D(p)

Every point moves forward in time to the sweep's latest observation. Conventions kept from the
reference implementation, and where we differ:

* The max in ΔT is over **all points of the frame** (all LiDARs, ground included), never a
  per-LiDAR or per-object max. The paper says "the last point in this LiDAR scan"; the reference
  code uses the frame-wide max and we follow the code, because for a multi-LiDAR rig the copies of
  an object seen by different LiDARs must be moved to one common time to coincide.
* T_sensor is the scene's measured sensor period (``Scene.sensor_period_s``), **not** the
  reference's hard-coded 0.1 s: the reference's flow is "one frame interval" and V = F / T is only
  right with the true interval (AV2 sweeps are 100.2 ms apart; other rigs run at 20 Hz).
* r is a displacement in the next frame's axes applied in the current frame's axes; the small
  ego-rotation mismatch is ignored, as in the reference.

**Rotation-aware compensation (beyond the paper).** ``D = r/T·ΔT`` moves every point of a turning
object along the chord of its one-period motion, scaled linearly. When the estimator also reports
each object's rigid motion over one period ``M_k`` (a 4×4 transform in frame t's ego axes,
:class:`himo_lib.estimators.base.ObjectMotions`), :func:`compensate_points` with ``motion=`` moves
each point by ``M_k^(ΔT/T)``, the motion interpolated along its screw (constant-twist motion, exact
for a car on a circular arc), so ``p' = M_k^(ΔT/T)·p`` and ``D = p' − p`` (``comp_dis`` keeps its
meaning, so leaderboard files are unchanged). Points outside every object keep the linear form.
The metrics' ``reference`` mode assumes the linear form; :func:`correction_vectors` stays it.
"""

from __future__ import annotations

import numpy as np

from .geometry import screw_points
from .motion import next_T_cur, residual_from_full_flow  # noqa: F401  (re-exported: public here too)

__all__ = ["time_to_last_point", "correction_vectors", "rigid_correction_vectors", "compensate_points",
           "next_T_cur", "residual_from_full_flow"]


def time_to_last_point(lidar_dt_s: np.ndarray) -> np.ndarray:
    """ΔT(p) = max(lidar_dt) − lidar_dt(p) over the whole frame; (N,) float32 seconds, ≥ 0."""
    dt = np.asarray(lidar_dt_s, dtype=np.float64)
    return (dt.max() - dt).astype(np.float32)


def correction_vectors(residual_flow: np.ndarray, lidar_dt_s: np.ndarray,
                       sensor_period_s: float) -> np.ndarray:
    """D = r / T · ΔT (paper Eqs. 1–2); (N, 3) float32 metres.

    Args:
        residual_flow: (N, 3) residual (non-ego) flow over one sensor period, metres.
        lidar_dt_s: (N,) firing time after the sweep start, seconds.
        sensor_period_s: T_sensor, seconds.
    """
    r = np.asarray(residual_flow, dtype=np.float64)
    dT = time_to_last_point(lidar_dt_s).astype(np.float64)
    return (r * (dT / float(sensor_period_s))[:, None]).astype(np.float32)


def rigid_correction_vectors(points: np.ndarray, residual_flow: np.ndarray, lidar_dt_s: np.ndarray,
                             sensor_period_s: float, cluster: np.ndarray,
                             transforms: np.ndarray) -> np.ndarray:
    """Rotation-aware D (module doc): ``M_k^(ΔT/T)·p − p`` on the points of object k, the linear
    ``r/T·ΔT`` elsewhere; (N, 3) float32 metres.

    Args:
        points: (N, 3) frame t's points.
        residual_flow, lidar_dt_s, sensor_period_s: as :func:`correction_vectors`.
        cluster: (N,) int, the object of each point (index into ``transforms``), −1 = none.
        transforms: (K, 4, 4) each object's rigid motion over one sensor period, frame t's axes.
    """
    d = correction_vectors(residual_flow, lidar_dt_s, sensor_period_s)
    cluster = np.asarray(cluster)
    transforms = np.asarray(transforms, np.float64).reshape(-1, 4, 4)
    if not transforms.shape[0]:
        return d
    frac = time_to_last_point(lidar_dt_s).astype(np.float64) / float(sensor_period_s)
    p = np.asarray(points, np.float64)
    order = np.argsort(cluster, kind="stable")
    bounds = np.searchsorted(cluster[order], np.arange(transforms.shape[0] + 1))
    for k in range(transforms.shape[0]):
        rows = order[bounds[k]:bounds[k + 1]]
        if rows.size:
            d[rows] = (screw_points(p[rows], frac[rows], transforms[k]) - p[rows]).astype(np.float32)
    return d


def compensate_points(points: np.ndarray, residual_flow: np.ndarray, lidar_dt_s: np.ndarray,
                      sensor_period_s: float, *, motion=None) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted points ``p + D`` and ``D`` itself, both (N, 3) float32.

    ``motion``: None for HiMo's linear ``D = r/T·ΔT``; else a pair ``(cluster, transforms)`` (or an
    :class:`~himo_lib.estimators.base.ObjectMotions`) for the rotation-aware form
    (:func:`rigid_correction_vectors`).
    """
    if motion is None:
        d = correction_vectors(residual_flow, lidar_dt_s, sensor_period_s)
    else:
        cluster, transforms = (motion.cluster, motion.transforms) if hasattr(motion, "cluster") else motion
        d = rigid_correction_vectors(points, residual_flow, lidar_dt_s, sensor_period_s, cluster, transforms)
    return (np.asarray(points, dtype=np.float32) + d).astype(np.float32), d
