"""``rigid``: a fast, training-free, distortion-aware object-motion estimator for HiMo.

Pipeline per frame t (window t−1, t, t+1; paper Sec. IV and reference-method.md §6.3 for the
ICP-Flow baseline it improves on):

1. **Ground removal** (the input's mask, else :func:`himo_lib.ground.ground_mask_grid`).
2. **Clustering**: non-ground points of frame t within ``max_range_m`` are voxelised
   (``voxel_m``) and split into 26-connected voxel components. The smeared or doubled copies of a
   moving object overlap, so they land in one cluster.
3. **Static screen**: neighbour frames are moved into frame t's ego frame (ego motion removed);
   a cluster whose points almost all have a neighbour-frame point within ``static_screen_m`` is
   static (walls, rails, parked cars) and costs nothing more.
4. **Time-aware velocity voting**: every other cluster votes over candidate velocities. A pair
   (a in frame t at time τ_a, b in a neighbour frame at time τ_b) votes for u = (b − a)/(τ_b − τ_a)
   — per-point firing times included, so a doubled object votes consistently. The top peaks and
   zero are candidates; the best by a truncated Chamfer cost wins. Speeds up to
   ``max_speed_mps`` (default 50 m/s; the reference ICP-Flow silently caps at 16.7 m/s).
5. **Time-aware ICP**: all points are compensated to a common time with the candidate velocity,
   ``a' = a − v·τ_a`` and ``b' = b − v·τ_b``; nearest-neighbour pairs give residuals
   ``(a − b) − v·(τ_a − τ_b)``, *linear* in v, so each iteration is a closed-form least-squares
   update (no rotation: highway objects translate over 0.1–0.2 s).
6. **Distortion-aware term** (beyond the paper; ``distortion_aware=True``): with the right
   velocity, the copies of an object measured at different times *within* frame t (by different
   LiDARs, or at both ends of one rotation) coincide after compensation. Pairs between points of
   different LiDARs (or time halves) of the same cluster enter the same least-squares problem and
   the candidate cost. This needs no neighbour frame at all.

The residual flow is v·T for every point of a moving cluster (frame t's ego axes), zero elsewhere.
Vertical velocity is taken as zero (ground vehicles).
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..errors import ConfigError
from ..geometry import inv_se3, transform_points
from ..ground import ground_mask_grid
from ..types import Frame
from .base import FlowEstimate, FrameWindow

__all__ = ["RigidConfig", "RigidFlowEstimator", "build", "build_interframe"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RigidConfig:
    """Options of the ``rigid`` estimator (all have working defaults)."""

    voxel_m: float = 0.4
    max_range_m: float = 80.0
    min_cluster_points: int = 10
    max_speed_mps: float = 50.0
    min_speed_mps: float = 1.0
    static_screen_m: float = 0.3
    static_screen_frac: float = 0.01
    vote_samples: int = 64
    vote_region_points: int = 2000
    vote_bin_mps: float = 0.5
    vote_peaks: int = 4
    cost_samples: int = 400
    gate_m: float = 0.5
    icp_iters: int = 12
    max_cluster_points: int = 1500
    distortion_aware: bool = True
    intra_weight: float = 1.0
    intra_min_dt_frac: float = 0.2
    intra_neighbours: int = 12
    use_input_ground: bool = True
    workers: int = 2
    seed: int = 0


@dataclass
class _Cloud:
    """Non-ground points of a neighbour frame in frame t's ego frame, with times relative to t's start."""

    points: np.ndarray  # (M, 3) float64
    times: np.ndarray  # (M,) float64 seconds
    tree: cKDTree


class RigidFlowEstimator:
    """Cluster → static screen → time-aware voting → time-aware ICP (see module doc)."""

    def __init__(self, cfg: RigidConfig, name: str = "rigid") -> None:
        self.cfg = cfg
        self.name = name
        self._ground_cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self.stats = {"estimated": 0}

    # ------------------------------------------------------------------ helpers
    def _non_ground(self, frame: Frame) -> np.ndarray:
        key = id(frame)
        hit = self._ground_cache.get(key)
        if hit is not None and hit.shape[0] == frame.num_points:
            return hit
        if self.cfg.use_input_ground and frame.ground_mask is not None:
            ground = frame.ground_mask
        else:
            ground = ground_mask_grid(frame.points)
        p = frame.points
        keep = ~ground & (np.hypot(p[:, 0], p[:, 1]) <= self.cfg.max_range_m + self.cfg.max_speed_mps * 0.3)
        self._ground_cache[key] = keep
        while len(self._ground_cache) > 6:
            self._ground_cache.popitem(last=False)
        return keep

    def _cloud(self, frame: Frame, cur_T_frame: np.ndarray, offset_s: float) -> _Cloud:
        keep = self._non_ground(frame)
        pts = transform_points(cur_T_frame, frame.points[keep]).astype(np.float64)
        times = frame.lidar_dt_s[keep].astype(np.float64) + offset_s
        return _Cloud(pts, times, cKDTree(pts))

    def _clusters(self, pts: np.ndarray) -> tuple[np.ndarray, int]:
        """26-connected voxel components: (M,) label per point (1..K), K."""
        ijk = np.floor(pts / self.cfg.voxel_m).astype(np.int64)
        lo = ijk.min(axis=0)
        ijk -= lo
        shape = tuple(ijk.max(axis=0) + 1)
        grid = np.zeros(shape, bool)
        grid[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
        labels, k = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
        return labels[ijk[:, 0], ijk[:, 1], ijk[:, 2]], int(k)

    # ------------------------------------------------------------------ estimate
    def estimate(self, window: FrameWindow) -> FlowEstimate:
        cfg = self.cfg
        cur = window.cur
        n = cur.num_points
        T = window.sensor_period_s
        residual = np.zeros((n, 3), np.float32)
        dynamic = np.zeros(n, bool)
        keep = self._non_ground(cur) & (np.hypot(cur.points[:, 0], cur.points[:, 1]) <= cfg.max_range_m)
        idx_all = np.nonzero(keep)[0]
        if idx_all.size == 0:
            return FlowEstimate(residual, dynamic)
        pts = cur.points[idx_all].astype(np.float64)
        times = cur.lidar_dt_s[idx_all].astype(np.float64)
        lidar = cur.lidar_id[idx_all]

        clouds: list[_Cloud] = []
        if window.next is not None:
            off = (window.next.timestamp_ns - cur.timestamp_ns) * 1e-9
            clouds.append(self._cloud(window.next, inv_se3(window.next_T_cur), off))
        if window.prev is not None:
            off = (window.prev.timestamp_ns - cur.timestamp_ns) * 1e-9
            clouds.append(self._cloud(window.prev, window.cur_T_prev, off))

        labels, k = self._clusters(pts)
        # static screen: fraction of each cluster's points without a close point in some
        # neighbour frame (a moving object leaves such points in every neighbour frame; a long
        # truck side sliding along itself leaves them at one end in the next frame and at the
        # other end in the previous one)
        counts = np.bincount(labels, minlength=k + 1)
        far_frac = np.zeros(k + 1)
        for c in clouds:
            d, _ = c.tree.query(pts, k=1, distance_upper_bound=cfg.static_screen_m)
            far = np.bincount(labels, weights=(~np.isfinite(d)).astype(float), minlength=k + 1)
            far_frac = np.maximum(far_frac, far / np.maximum(counts, 1))
        order = np.argsort(labels, kind="stable")
        bounds = np.searchsorted(labels[order], np.arange(k + 2))
        todo = [lab for lab in range(1, k + 1) if counts[lab] >= cfg.min_cluster_points
                and not (clouds and far_frac[lab] <= cfg.static_screen_frac)]
        self.stats["estimated"] += len(todo)

        def solve(lab: int):
            members = order[bounds[lab]:bounds[lab + 1]]
            rng = np.random.default_rng((cfg.seed, lab))
            return members, self._cluster_velocity(pts[members], times[members], lidar[members],
                                                   clouds, T, rng)

        if cfg.workers > 1 and len(todo) > 1:
            with ThreadPoolExecutor(max_workers=cfg.workers) as pool:
                solved = list(pool.map(solve, todo))
        else:
            solved = [solve(lab) for lab in todo]
        for members, v in solved:
            if v is None:
                continue
            sel = idx_all[members]
            residual[sel] = (v * T).astype(np.float32)
            dynamic[sel] = True
        return FlowEstimate(residual, dynamic)

    # ------------------------------------------------------------------ per cluster
    def _cluster_velocity(self, a: np.ndarray, ta: np.ndarray, lid: np.ndarray, clouds: list[_Cloud],
                          T: float, rng: np.random.Generator) -> np.ndarray | None:
        cfg = self.cfg
        if a.shape[0] > cfg.max_cluster_points:
            pick = rng.choice(a.shape[0], cfg.max_cluster_points, replace=False)
            a, ta, lid = a[pick], ta[pick], lid[pick]
        centre = 0.5 * (a.min(axis=0) + a.max(axis=0))
        radius = 0.5 * float(np.linalg.norm(a.max(axis=0) - a.min(axis=0)))
        regions = []
        for c in clouds:
            span = float(np.abs(c.times - ta.mean()).max()) if c.times.size else T
            idx = c.tree.query_ball_point(centre, radius + cfg.max_speed_mps * span + cfg.gate_m)
            if len(idx) >= cfg.min_cluster_points:
                idx = np.asarray(idx)
                regions.append((c.points[idx], c.times[idx]))
        # intra > 0: the minimum time gap of an intra-frame pair (0 = no distortion-aware term)
        min_dt = cfg.intra_min_dt_frac * T
        intra = min_dt if cfg.distortion_aware and float(ta.max() - ta.min()) > min_dt else 0.0
        if not regions and not intra:
            return None
        cands = self._vote(a, ta, regions, intra, rng)
        sub = rng.choice(a.shape[0], min(a.shape[0], cfg.cost_samples), replace=False)
        costs = [self._cost(v, a, ta, regions, intra, sub) for v in cands]
        best = int(np.argmin(costs))
        if best == 0:  # "not moving" explains the cluster best: static, no refinement needed
            return None
        v = self._refine(cands[best], a, ta, regions, intra)
        c_best = self._cost(v, a, ta, regions, intra, sub)
        c_zero = costs[0]
        speed = float(np.linalg.norm(v))
        if speed < cfg.min_speed_mps or speed > cfg.max_speed_mps or c_best >= c_zero * 0.9:
            return None
        return v

    def _vote(self, a, ta, regions, intra, rng) -> list[np.ndarray]:
        cfg = self.cfg
        vmax, b = cfg.max_speed_mps, cfg.vote_bin_mps
        nb = int(np.ceil(2 * vmax / b))
        hist = np.zeros((nb, nb))
        s = rng.choice(a.shape[0], min(a.shape[0], cfg.vote_samples), replace=False)
        pairs = []
        for pts, t in regions + ([(a, ta)] if intra else []):
            if pts.shape[0] > cfg.vote_region_points:
                keep = rng.choice(pts.shape[0], cfg.vote_region_points, replace=False)
                pts, t = pts[keep], t[keep]
            pairs.append((pts, t))
        for pts, t in pairs:
            dt = t[None, :] - ta[s][:, None]
            ok = np.abs(dt) > 0.01
            with np.errstate(divide="ignore", invalid="ignore"):
                u = (pts[None, :, :2] - a[s][:, None, :2]) / dt[..., None]
            u = u[ok]
            u = u[(np.abs(u) < vmax).all(axis=1)]
            if u.size == 0:
                continue
            ij = np.floor((u + vmax) / b).astype(np.int64).clip(0, nb - 1)
            hist += np.bincount(ij[:, 0] * nb + ij[:, 1], minlength=nb * nb).reshape(nb, nb)
        hist = ndimage.uniform_filter(hist, size=3, mode="constant")
        peaks = (hist == ndimage.maximum_filter(hist, size=5, mode="constant")) & (hist > 0)
        pi, pj = np.nonzero(peaks)
        order = np.argsort(-hist[pi, pj])[: cfg.vote_peaks]
        cands = [np.zeros(3)]
        for o in order:
            cands.append(np.array([(pi[o] + 0.5) * b - vmax, (pj[o] + 0.5) * b - vmax, 0.0]))
        return cands

    def _cost(self, v, a, ta, regions, intra, sub) -> float:
        """Truncated mean NN distance after time compensation with v (inter + intra terms)."""
        gate = self.cfg.gate_m
        ap = a - ta[:, None] * v
        terms = []
        for pts, t in regions:
            bp = _crop(pts - t[:, None] * v, ap, gate)
            if bp.shape[0] == 0:
                terms.append(gate)
                continue
            d, _ = cKDTree(bp).query(ap[sub], k=1, distance_upper_bound=gate)
            terms.append(np.minimum(d, gate).mean())
        if intra:
            terms.append(self.cfg.intra_weight * self._intra_cost(ap, ta, gate, intra))
        return float(np.mean(terms)) if terms else gate

    def _intra_pairs(self, ap: np.ndarray, ta: np.ndarray, gate: float, min_dt: float):
        """For each point, its nearest neighbour *measured at a clearly different time* in the
        same cluster (another LiDAR, or the other end of a rotation): (has, partner, distance)."""
        n = ap.shape[0]
        k = min(self.cfg.intra_neighbours, n)
        d, j = cKDTree(ap).query(ap, k=k, distance_upper_bound=gate)
        if k == 1:
            d, j = d[:, None], j[:, None]
        valid = np.isfinite(d)
        jj = np.where(valid, j, 0)
        valid &= np.abs(ta[jj] - ta[:, None]) > min_dt
        first = valid.argmax(axis=1)
        rows = np.arange(n)
        return valid[rows, first], jj[rows, first], d[rows, first]

    def _intra_cost(self, ap, ta, gate, min_dt) -> float:
        has, _, d = self._intra_pairs(ap, ta, gate, min_dt)
        return float(np.where(has, d, gate).mean())

    def _refine(self, v0, a, ta, regions, intra) -> np.ndarray:
        """Time-aware ICP: closed-form least-squares velocity updates on NN pairs (module doc, 5–6)."""
        v = np.asarray(v0, dtype=np.float64).copy()
        gates = np.linspace(1.0, 0.3, self.cfg.icp_iters)
        for gate in gates:
            num = np.zeros(2)
            den = 0.0
            ap = a - ta[:, None] * v
            for pts, t in regions:
                bp = pts - t[:, None] * v
                inside = _crop_mask(bp, ap, gate)
                if not inside.any():
                    continue
                pts, t, bp = pts[inside], t[inside], bp[inside]
                d, j = cKDTree(bp).query(ap, k=1, distance_upper_bound=gate)
                ok = np.isfinite(d)
                if not ok.any():
                    continue
                s = ta[ok] - t[j[ok]]
                num += (s[:, None] * (a[ok, :2] - pts[j[ok], :2])).sum(axis=0)
                den += float((s * s).sum())
            if intra:
                w = self.cfg.intra_weight
                has, q, _ = self._intra_pairs(ap, ta, gate, intra)
                if has.any():
                    s = ta[has] - ta[q[has]]
                    num += w * (s[:, None] * (a[has, :2] - a[q[has], :2])).sum(axis=0)
                    den += w * float((s * s).sum())
            if den <= 1e-12:
                break
            new = np.array([num[0] / den, num[1] / den, 0.0])
            if np.linalg.norm(new - v) < 1e-3:
                v = new
                break
            v = new
        return v


def _crop_mask(points: np.ndarray, ref: np.ndarray, margin: float) -> np.ndarray:
    """Points inside the bounding box of ``ref`` grown by ``margin``."""
    lo = ref.min(axis=0) - margin
    hi = ref.max(axis=0) + margin
    return np.all((points >= lo) & (points <= hi), axis=1)


def _crop(points: np.ndarray, ref: np.ndarray, margin: float) -> np.ndarray:
    return points[_crop_mask(points, ref, margin)]


def _config(cfg: dict, **defaults) -> RigidConfig:
    names = {f.name for f in fields(RigidConfig)}
    unknown = set(cfg) - names
    if unknown:
        raise ConfigError(f"unknown option(s) {sorted(unknown)} for estimator 'rigid'; "
                          f"known: {', '.join(sorted(names))}")
    return RigidConfig(**{**defaults, **cfg})


def build(**cfg) -> RigidFlowEstimator:
    """``rigid``: inter-frame matching plus the intra-frame (distortion-aware) term."""
    return RigidFlowEstimator(_config(cfg), name="rigid")


def build_interframe(**cfg) -> RigidFlowEstimator:
    """``rigid-interframe``: the same without the distortion-aware term (ablation)."""
    return RigidFlowEstimator(_config(cfg, distortion_aware=False), name="rigid-interframe")
