"""``rigid``: a fast, training-free, distortion-aware object-motion estimator for HiMo.

Pipeline per frame t (window t−1, t, t+1; paper Sec. IV; reference-method.md §6.3 for the
ICP-Flow baseline it improves on):

1. **Ground removal**: the input's mask, else :func:`himo_lib.ground.ground_mask_grid`.
2. **Clustering**: non-ground points within ``max_range_m`` are voxelised (``voxel_m``) and split
   into 26-connected voxel components (sparse: memory grows with the point count, never with the
   coordinate extent). The smeared or doubled copies of a moving object overlap,
   so they land in one cluster.
3. **Static screen**: a cluster whose points almost all have a point of *every* neighbour frame
   (ego motion removed) within ``static_screen_m`` is static and costs nothing more.
4. **Time-aware velocity voting**: a pair (a in frame t fired at τ_a, b in a neighbour frame fired
   at τ_b, both in seconds from frame t's start) votes for u = (b − a)/(τ_b − τ_a). Per-point
   firing times are part of the vote, so the copies of a doubled object vote consistently.
   Speeds up to ``max_speed_mps`` (default 50 m/s; the reference ICP-Flow caps at 16.7 m/s).
5. **Scoring** a velocity v: all points are compensated to a common time, ``a' = a − v·τ_a`` and
   ``b' = b − v·τ_b``, and we count the points of the cluster and of the neighbour-frame clusters
   touching it that find no partner within ``inlier_m`` (both directions). Counting outliers
   rather than averaging distances matters on highways: a long wall or truck side matches itself
   when slid along its length, and averaged distances then even prefer "moving with the ego"
   (the scan pattern moves with the sensor); only the ends disambiguate, and only a count sees them.
6. **Time-aware ICP**: with the residual ``(a − b) − v·(τ_a − τ_b)`` linear in v, each iteration
   is a closed-form least-squares update (translation only over 0.1–0.2 s; vertical velocity 0).
7. **Distortion-aware term** (beyond the paper; ``distortion_aware=True``): with the right
   velocity, the copies of an object measured at different times *within* frame t (by different
   LiDARs, or at both ends of one rotation) coincide after compensation. Pairs between the early
   and late points of the cluster enter the votes, the score and the least squares. This also
   works with no neighbour frame at all.

A cluster is moving when the best velocity explains ``accept_margin`` more of its points than
"static" does; its points then get residual flow v·T (frame t's axes), all others zero.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass, fields

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..errors import ConfigError
from ..geometry import inv_se3, transform_points
from ..ground import ground_mask_grid
from ..types import Frame
from .base import FlowEstimate, FrameWindow

__all__ = ["RigidConfig", "RigidFlowEstimator", "build", "build_da"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RigidConfig:
    """Options of the ``rigid`` estimator; every one has a working default."""

    voxel_m: float = 0.6  #: clustering voxel edge, metres
    max_range_m: float = 80.0  #: points farther (xy) get no object motion; far above/below: ignored
    min_cluster_points: int = 10
    max_speed_mps: float = 50.0
    min_speed_mps: float = 1.0  #: slower clusters are static
    static_screen_m: float = 0.3
    static_screen_frac: float = 0.01
    vote_samples: int = 48
    vote_region_points: int = 1000
    vote_bin_mps: float = 0.5
    vote_peaks: int = 4
    cost_samples: int = 150
    inlier_m: float = 0.3  #: a point is explained when a partner lies this close
    tie_weight: float = 0.1  #: weight of the mean truncated distance that breaks ties of the count
    accept_margin: float = 0.02  #: fraction of points a motion must explain beyond "static"
    icp_iters: int = 5
    local_margin_m: float = 2.0
    exact_candidates: int = 2  #: candidates kept after the quick score for the exact one
    max_cluster_points: int = 600
    distortion_aware: bool = False  #: add the intra-frame term (``rigid-da``)
    intra_weight: float = 0.3
    intra_min_dt_frac: float = 0.2  #: early/late halves must be this fraction of T apart
    intra_in_score: bool = False  #: also vote/score with it when neighbour frames exist
    max_object_length_m: float = 25.0  #: longest road user + smear (a 18 m truck at 50 m/s)
    max_object_width_m: float = 6.0
    max_object_height_m: float = 5.5
    use_input_ground: bool = True
    seed: int = 0


@dataclass
class _FrameData:
    """Per-frame work shared by the (up to three) windows that use the frame, in its own ego frame."""

    frame: Frame
    points: np.ndarray  # (M, 3) float64 non-ground points within range
    times: np.ndarray  # (M,) float64 seconds after the frame's start
    tree: cKDTree
    labels: np.ndarray  # (M,) voxel-component label
    index: np.ndarray  # (M,) rows of these points in the frame


@dataclass
class _Region:
    """Neighbour-frame points near one cluster, in frame t's ego frame."""

    points: np.ndarray
    times: np.ndarray  # seconds after frame t's start
    labels: np.ndarray


class RigidFlowEstimator:
    """Cluster → static screen → time-aware voting → outlier-count scoring → time-aware ICP."""

    def __init__(self, cfg: RigidConfig, name: str = "rigid") -> None:
        self.cfg = cfg
        self.name = name
        self._cache: OrderedDict[int, _FrameData] = OrderedDict()
        self.stats = {"clusters": 0, "estimated": 0, "moving": 0}

    # ------------------------------------------------------------------ per frame
    def _data(self, frame: Frame) -> _FrameData:
        hit = self._cache.get(id(frame))
        if hit is not None and hit.frame is frame:
            self._cache.move_to_end(id(frame))
            return hit
        cfg = self.cfg
        if cfg.use_input_ground and frame.ground_mask is not None:
            ground = frame.ground_mask
        else:
            ground = ground_mask_grid(frame.points)
        p = frame.points
        reach = cfg.max_range_m + cfg.max_speed_mps * 0.3
        # a box, not a cylinder: points more than ``reach`` above/below the sensor (sky, garbage
        # such as z = 3 km, non-finite values of frames made with Frame.with_) are never
        # clustered, so they cannot cost memory or renumber the clusters of the normal points
        index = np.nonzero(~ground & (np.hypot(p[:, 0], p[:, 1]) <= reach)
                           & (np.abs(p[:, 2]) <= reach))[0]
        pts = p[index].astype(np.float64)
        data = _FrameData(frame=frame, points=pts, times=frame.lidar_dt_s[index].astype(np.float64),
                          tree=cKDTree(pts), labels=self._clusters(pts), index=index)
        self._cache[id(frame)] = data
        while len(self._cache) > 4:
            self._cache.popitem(last=False)
        return data

    def _clusters(self, pts: np.ndarray) -> np.ndarray:
        """26-connected voxel components: (M,) label per point, 1..K (see :func:`voxel_components`)."""
        return voxel_components(pts, self.cfg.voxel_m)

    # ------------------------------------------------------------------ estimate
    def estimate(self, window: FrameWindow) -> FlowEstimate:
        cfg = self.cfg
        cur = window.cur
        T = window.sensor_period_s
        residual = np.zeros((cur.num_points, 3), np.float32)
        dynamic = np.zeros(cur.num_points, bool)
        d0 = self._data(cur)
        inside = np.hypot(d0.points[:, 0], d0.points[:, 1]) <= cfg.max_range_m
        if not inside.any():
            return FlowEstimate(residual, dynamic)
        pts, times, labels = d0.points[inside], d0.times[inside], d0.labels[inside]
        rows = d0.index[inside]

        # neighbours: (data, nb_T_cur, cur_T_nb, time offset of the neighbour's start)
        nbs = []
        for nb, nb_T_cur in ((window.next, window.next_T_cur),
                             (window.prev, None if window.cur_T_prev is None else inv_se3(window.cur_T_prev))):
            if nb is not None and nb_T_cur is not None:
                nbs.append((self._data(nb), nb_T_cur, inv_se3(nb_T_cur),
                            (nb.timestamp_ns - cur.timestamp_ns) * 1e-9))

        k = int(labels.max()) if labels.size else 0
        counts = np.bincount(labels, minlength=k + 1)
        far_frac = np.zeros(k + 1)
        for dn, nb_T_cur, _, _ in nbs:
            d, _ = dn.tree.query(transform_points(nb_T_cur, pts), k=1,
                                 distance_upper_bound=cfg.static_screen_m)
            far = np.bincount(labels, weights=(~np.isfinite(d)).astype(float), minlength=k + 1)
            far_frac = np.maximum(far_frac, far / np.maximum(counts, 1))
        order = np.argsort(labels, kind="stable")
        bounds = np.searchsorted(labels[order], np.arange(k + 2))
        todo = [lab for lab in np.nonzero(counts >= cfg.min_cluster_points)[0]
                if not (nbs and far_frac[lab] <= cfg.static_screen_frac)]
        self.stats["clusters"] += int((counts >= cfg.min_cluster_points).sum())
        self.stats["estimated"] += len(todo)
        for lab in todo:
            members = order[bounds[lab]:bounds[lab + 1]]
            rng = np.random.default_rng((cfg.seed, int(lab)))
            v = self._cluster_velocity(pts[members], times[members], nbs, T, rng)
            if v is None:
                continue
            self.stats["moving"] += 1
            residual[rows[members]] = (v * T).astype(np.float32)
            dynamic[rows[members]] = True
        return FlowEstimate(residual, dynamic)

    # ------------------------------------------------------------------ per cluster
    def _regions(self, a: np.ndarray, ta: np.ndarray, nbs, T: float) -> list[_Region]:
        cfg = self.cfg
        centre = 0.5 * (a.min(axis=0) + a.max(axis=0))
        radius = 0.5 * float(np.linalg.norm(a.max(axis=0) - a.min(axis=0)))
        regions = []
        for dn, nb_T_cur, cur_T_nb, offset in nbs:
            # the object's points in the neighbour sweep fire at about the same phase, so half a
            # period of phase drift on top of the frame offset bounds how far it can have moved
            reach = radius + cfg.max_speed_mps * (abs(offset) + 0.5 * T) + cfg.inlier_m
            idx = dn.tree.query_ball_point(transform_points(nb_T_cur, centre[None])[0], reach)
            if len(idx) < cfg.min_cluster_points:
                continue
            idx = np.asarray(idx)
            regions.append(_Region(transform_points(cur_T_nb, dn.points[idx]).astype(np.float64),
                                   dn.times[idx] + offset, dn.labels[idx]))
        return regions

    def _cluster_velocity(self, a: np.ndarray, ta: np.ndarray, nbs, T: float,
                          rng: np.random.Generator) -> np.ndarray | None:
        """Velocity (3,) m/s of one cluster (points ``a`` fired at ``ta``), or None when static."""
        cfg = self.cfg
        if a.shape[0] > cfg.max_cluster_points:
            pick = rng.choice(a.shape[0], cfg.max_cluster_points, replace=False)
            a, ta = a[pick], ta[pick]
        if not self._vehicle_sized(a):
            return None
        regions = self._regions(a, ta, nbs, T)
        split = self._time_split(ta, T) if cfg.distortion_aware else None
        if not regions and split is None:
            return None
        # the cluster in each neighbour's own frame, to query its KD-tree without rebuilding one:
        # (tree, a in the neighbour frame, rotation cur→nb, cur_T_nb, times of its points, offset)
        views = [(dn.tree, transform_points(nb_T_cur, a).astype(np.float64), nb_T_cur[:3, :3],
                  cur_T_nb, dn, off) for dn, nb_T_cur, cur_T_nb, off in nbs]
        sub = rng.choice(a.shape[0], min(a.shape[0], cfg.cost_samples), replace=False)
        cands = self._vote(a, ta, regions, split, rng)
        # choose and accept on the inter-frame score when a neighbour frame exists: the intra-frame
        # score cannot tell "static" from "sliding along itself" and would only dilute it
        score_split = split if not regions or cfg.intra_in_score else None
        if len(cands) > cfg.exact_candidates + 1 and views:
            # cheap pre-selection: one-directional score on the neighbours' own KD-trees
            quick = [self._quick_cost(v, views, sub) for v in cands[1:]]
            keep = np.argsort(quick)[: cfg.exact_candidates] + 1
            cands = [cands[0]] + [cands[i] for i in keep]
        costs = [self._cost(v, a, ta, regions, score_split, sub) for v in cands]
        best = int(np.argmin(costs))
        if best == 0:  # "static" explains the cluster best
            return None
        v = self._refine(cands[best], a, ta, regions, split)
        if not cfg.min_speed_mps <= float(np.linalg.norm(v)) <= cfg.max_speed_mps:
            return None
        if costs[0] - self._cost(v, a, ta, regions, score_split, sub) < cfg.accept_margin:
            return None
        return v

    def _vehicle_sized(self, a: np.ndarray) -> bool:
        """Whether the cluster can be one (smeared) road user: long barriers, walls and buildings
        cannot. Their visible part is bounded by the sensor's field of view, which moves with the
        sensor, so geometry alone would call them "moving with the ego"."""
        cfg = self.cfg
        xy = a[:, :2] - a[:, :2].mean(axis=0)
        _, vecs = np.linalg.eigh(xy.T @ xy)
        proj = xy @ vecs
        minor, major = np.ptp(proj, axis=0)
        return major <= cfg.max_object_length_m and minor <= cfg.max_object_width_m \
            and float(np.ptp(a[:, 2])) <= cfg.max_object_height_m

    def _time_split(self, ta: np.ndarray, T: float):
        """(early, late) index arrays of a cluster's points, or None when they were measured at
        about the same time (then the intra-frame term carries no information)."""
        mid = float(np.median(ta))
        early, late = np.nonzero(ta < mid)[0], np.nonzero(ta >= mid)[0]
        need = max(3, self.cfg.min_cluster_points // 2)
        if early.size < need or late.size < need:
            return None
        if float(ta[late].mean() - ta[early].mean()) < self.cfg.intra_min_dt_frac * T:
            return None
        return early, late

    def _vote(self, a, ta, regions, split, rng) -> list[np.ndarray]:
        """Zero plus the top peaks of the time-aware velocity histogram (module doc, step 4)."""
        cfg = self.cfg
        vmax, b = cfg.max_speed_mps, cfg.vote_bin_mps
        nb = int(np.ceil(2 * vmax / b))
        hist = np.zeros(nb * nb)
        targets = [(r.points, r.times) for r in regions]
        if split is not None and (not regions or self.cfg.intra_in_score):
            targets.append((a, ta))
        s = rng.choice(a.shape[0], min(a.shape[0], cfg.vote_samples), replace=False)
        for pts, t in targets:
            if pts.shape[0] > cfg.vote_region_points:
                keep = rng.choice(pts.shape[0], cfg.vote_region_points, replace=False)
                pts, t = pts[keep], t[keep]
            dt = t[None, :] - ta[s][:, None]
            ok = np.abs(dt) > 0.01
            dt = np.where(ok, dt, 1.0)
            # x and y separately and one mask: no (S, M, 2) temporaries (3× faster, same bins)
            ux = (pts[None, :, 0] - a[s][:, None, 0]) / dt
            uy = (pts[None, :, 1] - a[s][:, None, 1]) / dt
            ok &= (np.abs(ux) < vmax) & (np.abs(uy) < vmax)
            if ok.any():
                ix = np.floor((ux[ok] + vmax) / b).astype(np.int64).clip(0, nb - 1)
                iy = np.floor((uy[ok] + vmax) / b).astype(np.int64).clip(0, nb - 1)
                hist += np.bincount(ix * nb + iy, minlength=nb * nb)
        hist = ndimage.uniform_filter(hist.reshape(nb, nb), size=3, mode="constant")
        peaks = (hist == ndimage.maximum_filter(hist, size=5, mode="constant")) & (hist > 0)
        pi, pj = np.nonzero(peaks)
        order = np.argsort(-hist[pi, pj])[: cfg.vote_peaks]
        return [np.zeros(3)] + [np.array([(pi[o] + 0.5) * b - vmax, (pj[o] + 0.5) * b - vmax, 0.0])
                                for o in order]

    def _score(self, d_list) -> float:
        """Outlier fraction plus the tie-breaking mean truncated distance, of distance arrays."""
        g = self.cfg.inlier_m
        out = np.mean([np.mean(~np.isfinite(d)) for d in d_list])
        dist = np.mean([np.mean(np.minimum(d, g)) for d in d_list]) / g
        return float(out + self.cfg.tie_weight * dist)

    @staticmethod
    def _predict(view, v: np.ndarray, rows) -> np.ndarray:
        """Where the cluster's points ``rows`` would be in the neighbour frame under velocity v.

        A point fired at τ_a is met in the neighbour sweep at about the same firing phase, i.e. at
        τ_a + offset, so it has moved v·offset; the error of that approximation is v times the
        firing-phase drift (milliseconds), well below the inlier radius."""
        _, a_nb, rot, _, _, off = view
        return a_nb[rows] + (rot @ v) * off

    def _quick_cost(self, v, views, sub) -> float:
        """One-directional outlier score of v against the neighbours' own KD-trees (no rebuild)."""
        g = self.cfg.inlier_m
        terms = []
        for view in views:
            d, _ = view[0].query(self._predict(view, v, sub), k=1, distance_upper_bound=g)
            terms.append(self._score([d]))
        return float(np.mean(terms))

    def _local(self, bp: np.ndarray, labels: np.ndarray, ap: np.ndarray) -> np.ndarray:
        """Rows of the neighbour-frame points that can belong to the object at ``ap``: the whole
        neighbour-frame clusters touching its box, cropped to the box grown by ``local_margin_m``.
        Whole clusters keep the object's *ends*, which fix its motion along a long side."""
        touch = _box_mask(bp, ap, self.cfg.inlier_m)
        if not touch.any():
            return np.zeros(0, np.int64)
        near = _box_mask(bp, ap, self.cfg.local_margin_m)
        return np.nonzero(near & np.isin(labels, np.unique(labels[touch])))[0]

    def _cost(self, v, a, ta, regions, split, sub) -> float:
        """Exact score of velocity v (module doc, step 5): both directions between the cluster and
        the neighbour-frame points that can belong to it, each compensated with its own firing
        time; lower is better, 0 = everything explained."""
        g = self.cfg.inlier_m
        ap = a - ta[:, None] * v
        terms = []
        for r in regions:
            bp = r.points - r.times[:, None] * v
            loc = self._local(bp, r.labels, ap)
            if loc.size == 0:
                terms.append(1.0 + self.cfg.tie_weight)
                continue
            bl = bp[loc]
            d_ab, _ = cKDTree(bl).query(ap[sub], k=1, distance_upper_bound=g)
            if bl.shape[0] > sub.size:
                bl = bl[np.linspace(0, bl.shape[0] - 1, sub.size).astype(np.int64)]
            d_ba, _ = cKDTree(ap).query(bl, k=1, distance_upper_bound=g)
            terms.append(self._score([d_ab, d_ba]))
        if split is not None:
            _, _, d = self._intra_pairs(ap, split, g)
            terms.append(self.cfg.intra_weight * self._score([d]))
        return float(np.mean(terms)) if terms else 1.0

    @staticmethod
    def _intra_pairs(ap: np.ndarray, split, gate: float):
        """Nearest neighbours between the early and the late points of the cluster: for every
        point i its nearest point j of the other half and the distance (inf beyond ``gate``)."""
        early, late = split
        d1, j1 = cKDTree(ap[late]).query(ap[early], k=1, distance_upper_bound=gate)
        d2, j2 = cKDTree(ap[early]).query(ap[late], k=1, distance_upper_bound=gate)
        i = np.concatenate([early, late])
        j = np.concatenate([late[np.minimum(j1, late.size - 1)], early[np.minimum(j2, early.size - 1)]])
        return i, j, np.concatenate([d1, d2])

    def _refine(self, v0, a, ta, regions, split) -> np.ndarray:
        """Time-aware ICP (module doc, step 6): closed-form velocity updates on NN pairs, both
        directions, with the neighbour-frame points that can belong to the object fixed at v0."""
        v = np.asarray(v0, dtype=np.float64).copy()
        ap = a - ta[:, None] * v
        locals_ = []
        for r in regions:
            loc = self._local(r.points - r.times[:, None] * v, r.labels, ap)
            if loc.size > self.cfg.max_cluster_points:
                loc = loc[np.linspace(0, loc.size - 1, self.cfg.max_cluster_points).astype(np.int64)]
            if loc.size:
                locals_.append((r.points[loc], r.times[loc]))
        for gate in np.linspace(1.0, self.cfg.inlier_m, self.cfg.icp_iters):
            ap = a - ta[:, None] * v
            a_tree = cKDTree(ap)
            pair_sets = []
            for pb, tb in locals_:
                bp = pb - tb[:, None] * v
                d, j = cKDTree(bp).query(ap, k=1, distance_upper_bound=gate)
                ok = np.isfinite(d)
                pair_sets.append((a[ok], ta[ok], pb[j[ok]], tb[j[ok]], 1.0))
                d, j = a_tree.query(bp, k=1, distance_upper_bound=gate)
                ok = np.isfinite(d)
                pair_sets.append((pb[ok], tb[ok], a[j[ok]], ta[j[ok]], 1.0))
            if split is not None:
                i, j, d = self._intra_pairs(ap, split, gate)
                ok = np.isfinite(d)
                pair_sets.append((a[i[ok]], ta[i[ok]], a[j[ok]], ta[j[ok]], self.cfg.intra_weight))
            num, den = np.zeros(2), 0.0
            for p, tp, q, tq, w in pair_sets:
                s = tp - tq  # residual (p − q) − v·s is linear in v
                num += w * (s[:, None] * (p[:, :2] - q[:, :2])).sum(axis=0)
                den += w * float((s * s).sum())
            if den <= 1e-12:
                break
            new = np.array([num[0] / den, num[1] / den, 0.0])
            done = np.linalg.norm(new - v) < 1e-3
            v = new
            if done:
                break
        return v


#: Voxel indices are clipped to ±this (±315 km at 0.6 m voxels): far beyond any valid point
#: (:data:`himo_lib.types.MAX_COORD_M`), and small enough that the linear voxel key of
#: :func:`voxel_components` cannot overflow int64 ((2**20 + 3)**3 < 2**63).
_VOXEL_INDEX_LIMIT = 2**19
#: The 13 "forward" offsets of the 26-neighbourhood; the other 13 are their mirror images.
_HALF_OFFSETS = np.array([o for o in np.ndindex(3, 3, 3)
                          if tuple(np.subtract(o, 1)) > (0, 0, 0)], np.int64) - 1


def voxel_components(pts: np.ndarray, voxel_m: float) -> np.ndarray:
    """26-connected components of the occupied ``voxel_m`` voxels: (M,) label per point, 1..K.

    Sparse: memory and time grow with the number of points, never with the coordinate extent (a
    dense grid over a cloud with one point 3 km up took 1.9 GB). Occupied voxels are sorted by a
    linear key in C (raster) order and joined to their occupied neighbours; connected components
    are then numbered in order of their first voxel, exactly like ``scipy.ndimage.label`` on the
    dense grid, so results are unchanged.
    """
    if pts.shape[0] == 0:
        return np.zeros(0, np.int64)
    ijk = np.clip(np.floor(pts / voxel_m), -_VOXEL_INDEX_LIMIT, _VOXEL_INDEX_LIMIT).astype(np.int64)
    ijk -= ijk.min(axis=0)
    dims = ijk.max(axis=0) + 3  # one voxel of padding on each side: neighbour keys never wrap
    key = ((ijk[:, 0] + 1) * dims[1] + (ijk[:, 1] + 1)) * dims[2] + (ijk[:, 2] + 1)
    occupied, inverse = np.unique(key, return_inverse=True)
    rows, cols = [], []
    for di, dj, dk in _HALF_OFFSETS:
        nkey = occupied + (di * dims[1] + dj) * dims[2] + dk
        pos = np.minimum(np.searchsorted(occupied, nkey), occupied.size - 1)
        hit = np.nonzero(occupied[pos] == nkey)[0]
        rows.append(hit)
        cols.append(pos[hit])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(r.size, np.int8), (r, c)), shape=(occupied.size, occupied.size))
    _, labels = connected_components(graph.tocsr(), directed=False)
    return labels[inverse.reshape(-1)].astype(np.int64) + 1


def _box_mask(points: np.ndarray, ref: np.ndarray, margin: float) -> np.ndarray:
    """Points inside the axis-aligned bounding box of ``ref`` grown by ``margin``."""
    lo = ref.min(axis=0) - margin
    hi = ref.max(axis=0) + margin
    return np.all((points >= lo) & (points <= hi), axis=1)


def _config(cfg: dict, **defaults) -> RigidConfig:
    names = {f.name for f in fields(RigidConfig)}
    unknown = set(cfg) - names
    if unknown:
        raise ConfigError(f"unknown option(s) {sorted(unknown)} for estimator 'rigid'; "
                          f"known: {', '.join(sorted(names))}")
    return RigidConfig(**{**defaults, **cfg})


def build(**cfg) -> RigidFlowEstimator:
    """``rigid`` (the default): inter-frame matching only; see the benchmark for why."""
    return RigidFlowEstimator(_config(cfg), name="rigid")


def build_da(**cfg) -> RigidFlowEstimator:
    """``rigid-da``: with the distortion-aware intra-frame term (module doc, step 7)."""
    return RigidFlowEstimator(_config(cfg, distortion_aware=True), name="rigid-da")
