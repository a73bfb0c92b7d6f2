"""Rigid-body helpers: SE(3) matrices, point transforms, pose flow and SE(3) interpolation.

Transforms are float64 4×4 matrices named ``target_T_source`` (they map source coordinates into
target coordinates); points are float32 (N, 3) and are transformed in float64.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["se3", "inv_se3", "transform_points", "pose_flow", "relative_pose",
           "interpolate_poses", "quat_to_matrix", "yaw_matrix", "se3_log", "se3_exp", "se3_power",
           "screw_points"]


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


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _left_jacobian(phi: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobian V(φ) = I + (1−cos θ)/θ² [φ]× + (θ − sin θ)/θ³ [φ]×² (series near 0)."""
    theta = float(np.linalg.norm(phi))
    k = _skew(phi)
    if theta < 1e-6:
        return np.eye(3) + 0.5 * k + k @ k / 6.0
    return (np.eye(3) + (1.0 - np.cos(theta)) / theta**2 * k
            + (theta - np.sin(theta)) / theta**3 * (k @ k))


def se3_log(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Twist (φ, ρ) of a rigid transform: ``t = exp([φ, ρ])`` with rotation vector φ (rad) and
    ρ = V(φ)⁻¹ · translation. Rotation angles must be below π (true for any motion over one sweep)."""
    from scipy.spatial.transform import Rotation

    phi = Rotation.from_matrix(np.asarray(t, np.float64)[:3, :3]).as_rotvec()
    rho = np.linalg.solve(_left_jacobian(phi), np.asarray(t, np.float64)[:3, 3])
    return phi, rho


def se3_exp(phi: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform of the twist (φ, ρ): rotation exp([φ]×), translation V(φ)·ρ."""
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(np.asarray(phi, np.float64)).as_matrix()
    out[:3, 3] = _left_jacobian(np.asarray(phi, np.float64)) @ np.asarray(rho, np.float64)
    return out


def se3_power(t: np.ndarray, s: float) -> np.ndarray:
    """``t^s`` on the screw (geodesic) of SE(3): the motion a body under constant twist makes in
    ``s`` times the time it took to make ``t`` (s = 0 → identity, 1 → t, 0.5 → half-way)."""
    phi, rho = se3_log(t)
    return se3_exp(s * phi, s * rho)


def screw_points(points: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Each point moved by ``t^s_i`` (its own fraction ``s_i`` of the rigid motion ``t``, along the
    screw): (N, 3) float64. Vectorised Rodrigues for R(s_i φ) and the left Jacobian V(s_i φ)."""
    p = np.asarray(points, np.float64)
    s = np.asarray(s, np.float64)
    phi, rho = se3_log(t)
    theta = float(np.linalg.norm(phi))
    if theta < 1e-9:  # pure translation: V = I
        return p + s[:, None] * rho[None, :]
    axis = phi / theta
    a = s * theta  # (N,) angle of each point's partial rotation
    k = _skew(axis)
    k2 = k @ k
    sin_a, cos_a = np.sin(a), np.cos(a)
    # R(a)·p = p + sin a · K p + (1 − cos a) · K² p
    kp, k2p = p @ k.T, p @ k2.T
    rotated = p + sin_a[:, None] * kp + (1.0 - cos_a)[:, None] * k2p
    # V(a·axis)·(s ρ) = s ρ + (1 − cos a)/a · K (s ρ) + (a − sin a)/a · K² (s ρ); with s ρ per point
    with np.errstate(divide="ignore", invalid="ignore"):
        c1 = np.where(a > 1e-9, (1.0 - cos_a) / a, 0.5 * a)
        c2 = np.where(a > 1e-9, (a - sin_a) / a, a * a / 6.0)
    srho = s[:, None] * rho[None, :]
    trans = srho + c1[:, None] * (srho @ k.T) + c2[:, None] * (srho @ k2.T)
    return rotated + trans
