"""Ray casting of rolling-shutter LiDAR firings against the ground plane and moving boxes.

Every firing has its own time, origin and azimuth; the boxes are posed at that firing's time
(centre and yaw, CTRV motion of :class:`~.traffic.Boxes`), which is what produces non-ego motion
distortion (paper Sec. III). A box test is the slab method in
the box's own frame. :func:`cast_rays` culls boxes per group of consecutive firings by azimuth
sector and range; :func:`cast_rays_reference` is its slow, obviously-correct twin (every ray against
every box) used by the tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .traffic import Boxes, ctrv_offset

__all__ = ["RayBundle", "Hits", "ray_directions", "cast_rays", "cast_rays_reference"]

#: A ray must travel at least this far before a hit counts (also rejects origins inside a box).
_MIN_T_M = 1e-3


@dataclass(frozen=True, eq=False)
class RayBundle:
    """The rays of one LiDAR in one sweep: S firings (columns) × B beams, world frame.

    Attributes:
        time_s: (S,) float64 simulation time of each firing, seconds.
        origin_m: (S, 3) float64 LiDAR optical centre at that time, world frame.
        azimuth_rad: (S,) float64 world azimuth of the firing, continuous (unwrapped) along S.
        elevation_rad: (B,) float64 beam elevations (the LiDAR is mounted level).
    """

    time_s: np.ndarray
    origin_m: np.ndarray
    azimuth_rad: np.ndarray
    elevation_rad: np.ndarray


@dataclass(frozen=True, eq=False)
class Hits:
    """Nearest returns of a :class:`RayBundle`: H rays that hit something within range.

    Attributes:
        firing: (H,) int64 firing index s. beam: (H,) int64 beam index b.
        range_m: (H,) float64 distance from the origin to the hit.
        box: (H,) int64 index of the box hit, −1 for the ground plane.
    """

    firing: np.ndarray
    beam: np.ndarray
    range_m: np.ndarray
    box: np.ndarray


def ray_directions(azimuth_rad: np.ndarray, elevation_rad: np.ndarray) -> np.ndarray:
    """(S, B, 3) unit world directions of the rays of firings ``azimuth_rad`` (S,) × beams (B,)."""
    ce, se = np.cos(elevation_rad), np.sin(elevation_rad)
    ca, sa = np.cos(azimuth_rad), np.sin(azimuth_rad)
    d = np.empty((azimuth_rad.size, elevation_rad.size, 3))
    d[..., 0] = ca[:, None] * ce[None, :]
    d[..., 1] = sa[:, None] * ce[None, :]
    d[..., 2] = se[None, :]
    return d


def _ground_t(rays: RayBundle) -> np.ndarray:
    """(S, B) distance to the plane z = 0 (inf where the ray points up or level)."""
    dz = np.sin(rays.elevation_rad)
    oz = rays.origin_m[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dz[None, :] < 0, -oz[:, None] / dz[None, :], np.inf)
    return np.where(t > _MIN_T_M, t, np.inf)


def _slab(time_s, origin_m, azimuth_rad, elevation_rad, boxes: Boxes, idx: np.ndarray):
    """Entry distance (G, B, K) of rays (G firings × B beams) into boxes ``idx`` (K,); inf = miss.

    Each box is posed at each firing's own time: centre on its CTRV arc and yaw ``yaw + w·t``.
    """
    c = boxes.center_m[idx]
    v = boxes.velocity_mps[idx]
    yaw = boxes.yaw_rad[idx]
    w = boxes.yaw_rate_rps[idx]
    h = boxes.half_size_m[idx]
    if w.any():  # turning boxes: yaw and arc offset per (firing, box)
        disp = ctrv_offset(v[None], w[None], time_s[:, None])           # (G, K, 3)
        yaw_t = yaw[None] + w[None] * time_s[:, None]                   # (G, K)
    else:  # constant velocity (the highway): the same arithmetic as before yaw rates existed
        disp = v[None] * time_s[:, None, None]
        yaw_t = yaw[None]
    # ray origin relative to each box centre at the firing's own time: (G, K, 3)
    rel = origin_m[:, None, :] - c[None] - disp
    cy, sy = np.cos(yaw_t), np.sin(yaw_t)
    ox = cy * rel[..., 0] + sy * rel[..., 1]
    oy = -sy * rel[..., 0] + cy * rel[..., 1]
    oz = rel[..., 2]
    rel_az = azimuth_rad[:, None] - yaw_t  # ray azimuth in each box frame (G, K)
    ce = np.cos(elevation_rad)[None, :, None]
    se = np.sin(elevation_rad)[None, :, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        near = np.full((time_s.size, elevation_rad.size, idx.size), -np.inf)
        far = np.full_like(near, np.inf)
        for o, d, half in ((ox, ce * np.cos(rel_az)[:, None, :], h[:, 0]),
                           (oy, ce * np.sin(rel_az)[:, None, :], h[:, 1]),
                           (oz, np.broadcast_to(se, near.shape), h[:, 2])):
            inv = 1.0 / d
            t1 = (-half[None, None, :] - o[:, None, :]) * inv
            t2 = (half[None, None, :] - o[:, None, :]) * inv
            np.maximum(near, np.minimum(t1, t2), out=near)
            np.minimum(far, np.maximum(t1, t2), out=far)
        hit = (near <= far) & (near > _MIN_T_M)
    return np.where(hit, near, np.inf)


def _finish(t_best: np.ndarray, box_best: np.ndarray, max_range_m: float) -> Hits:
    ok = t_best <= max_range_m
    s, b = np.nonzero(ok)
    return Hits(firing=s, beam=b, range_m=t_best[s, b], box=box_best[s, b])


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def cast_rays(rays: RayBundle, boxes: Boxes, *, max_range_m: float, group: int = 32) -> Hits:
    """Nearest hit of every ray against the ground and ``boxes``; rays beyond range are dropped.

    Boxes are culled per group of ``group`` consecutive firings: a box is tested only if its
    footprint circle (padded by the relative motion within the group) overlaps the group's azimuth
    sector and lies within ``max_range_m``. The circle is centred on the box's CTRV centre at the
    group's mid time; it holds the box at every yaw, and an arc is no longer than the speed times the
    time, so the pad ``speed · Δt / 2`` also bounds turning boxes. Memory is bounded by
    ``group × B × K`` per step.
    """
    t_best = _ground_t(rays)
    box_best = np.full(t_best.shape, -1, dtype=np.int64)
    if boxes.size == 0:
        return _finish(t_best, box_best, max_range_m)
    radius = boxes.radius_xy_m
    speed = boxes.speed_mps
    n = rays.time_s.size
    for g0 in range(0, n, group):
        sl = slice(g0, min(n, g0 + group))
        ts, org, az = rays.time_s[sl], rays.origin_m[sl], rays.azimuth_rad[sl]
        t_mid = 0.5 * (ts[0] + ts[-1])
        o_mid = 0.5 * (org[0] + org[-1])
        az_mid = 0.5 * (az[0] + az[-1])
        az_half = 0.5 * abs(az[-1] - az[0]) + 1e-3
        # relative motion of box vs origin within half the group, plus slack for rotation
        pad = speed * 0.5 * (ts[-1] - ts[0]) + 0.5 * np.linalg.norm(org[-1] - org[0]) + 0.05
        rel = boxes.centers_at(t_mid)[:, :2] - o_mid[:2]
        rho = np.hypot(rel[:, 0], rel[:, 1])
        r = radius + pad
        with np.errstate(divide="ignore", invalid="ignore"):
            alpha = np.arcsin(np.clip(r / rho, 0.0, 1.0))
        dang = np.abs(_wrap(np.arctan2(rel[:, 1], rel[:, 0]) - az_mid))
        cand = ((rho <= r) | (dang <= az_half + alpha)) & (rho - r <= max_range_m)
        idx = np.flatnonzero(cand)
        if idx.size == 0:
            continue
        t_box = _slab(ts, org, az, rays.elevation_rad, boxes, idx)
        k = np.argmin(t_box, axis=2)
        tk = np.take_along_axis(t_box, k[..., None], axis=2)[..., 0]
        better = tk < t_best[sl]
        t_best[sl] = np.where(better, tk, t_best[sl])
        box_best[sl] = np.where(better, idx[k], box_best[sl])
    return _finish(t_best, box_best, max_range_m)


def cast_rays_reference(rays: RayBundle, boxes: Boxes, *, max_range_m: float) -> Hits:
    """Slow twin of :func:`cast_rays`: one firing at a time against every box, no culling."""
    t_best = _ground_t(rays)
    box_best = np.full(t_best.shape, -1, dtype=np.int64)
    all_idx = np.arange(boxes.size)
    for s in range(rays.time_s.size):
        if boxes.size == 0:
            break
        sl = slice(s, s + 1)
        t_box = _slab(rays.time_s[sl], rays.origin_m[sl], rays.azimuth_rad[sl],
                      rays.elevation_rad, boxes, all_idx)[0]  # (B, M)
        for b in range(rays.elevation_rad.size):
            k = int(np.argmin(t_box[b]))
            if t_box[b, k] < t_best[s, b]:
                t_best[s, b], box_best[s, b] = t_box[b, k], k
    return _finish(t_best, box_best, max_range_m)
