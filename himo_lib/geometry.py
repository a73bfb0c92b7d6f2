"""Rigid-body helpers: SE(3) matrices, point transforms, pose flow and SE(3) interpolation.

Transforms are float64 4×4 matrices named ``target_T_source`` (they map source coordinates into
target coordinates); points are float32 (N, 3) and are transformed in float64.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["se3", "inv_se3", "transform_points", "pose_flow", "relative_pose",
           "interpolate_poses", "quat_to_matrix", "yaw_matrix"]


def se3(rotation: np.ndarray | None = None, translation=None) -> np.ndarray:
    """A 4×4 float64 transform from a 3×3 rotation and a translation (either may be None)."""
    t = np.eye(4)
    if rotation is not None:
        t[:3, :3] = rotation
    if translation is not None:
        t[:3, 3] = translation
    return t


def inv_se3(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (exact, no general matrix inverse)."""
    t = np.asarray(t, dtype=np.float64)
    out = np.eye(4)
    r = t[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def transform_points(t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``t`` (4×4) to (N, 3) points; computed in float64, returned as float32."""
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    return (p @ t[:3, :3].T + t[:3, 3]).astype(np.float32)


def relative_pose(world_T_a: np.ndarray, world_T_b: np.ndarray) -> np.ndarray:
    """``b_T_a = inv(world_T_b) @ world_T_a`` (maps a-coordinates into b-coordinates)."""
    return inv_se3(world_T_b) @ np.asarray(world_T_a, dtype=np.float64)


def pose_flow(points: np.ndarray, next_T_cur: np.ndarray) -> np.ndarray:
    """Flow that ego motion alone gives each point: ``next_T_cur · p − p`` (float32, metres).

    This is the reference's ``pose_flow`` (reference-method.md §1.4): subtracting it from a full
    flow leaves the residual (non-ego) flow.
    """
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(next_T_cur, dtype=np.float64)
    return (p @ t[:3, :3].T + t[:3, 3] - p).astype(np.float32)


def quat_to_matrix(qw, qx, qy, qz) -> np.ndarray:
    """Rotation matrices from scalar-first quaternions (arrays broadcast): (..., 3, 3)."""
    q = np.stack(np.broadcast_arrays(qx, qy, qz, qw), axis=-1).astype(np.float64)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def interpolate_poses(times: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """SE(3) interpolation of ``poses`` (M, 4, 4) given at increasing ``times`` (M,) at ``query`` (K,).

    Rotation by spherical linear interpolation, translation linearly (the usual decoupled SE(3)
    interpolation for de-skewing). Query times outside ``[times[0], times[-1]]`` are extrapolated
    at the velocity of the nearest interval. Returns (K, 4, 4) float64.
    """
    times = np.asarray(times, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    query = np.asarray(query, dtype=np.float64)
    if times.ndim != 1 or poses.shape != (times.size, 4, 4) or times.size < 2:
        raise ValueError("interpolate_poses needs >= 2 poses (M, 4, 4) with times (M,)")
    if np.any(np.diff(times) <= 0):
        raise ValueError("pose times must be strictly increasing")
    idx = np.clip(np.searchsorted(times, query, side="right") - 1, 0, times.size - 2)
    t0, t1 = times[idx], times[idx + 1]
    alpha = (query - t0) / (t1 - t0)
    out = np.zeros((query.size, 4, 4))
    out[:, 3, 3] = 1.0
    trans = poses[:, :3, 3]
    out[:, :3, 3] = trans[idx] + alpha[:, None] * (trans[idx + 1] - trans[idx])
    r0 = Rotation.from_matrix(poses[idx, :3, :3])
    r1 = Rotation.from_matrix(poses[idx + 1, :3, :3])
    delta = (r0.inv() * r1).as_rotvec()
    out[:, :3, :3] = (r0 * Rotation.from_rotvec(delta * alpha[:, None])).as_matrix()
    return out
