"""``rigid``: a fast, training-free, distortion-aware object-motion estimator for HiMo.

Pipeline per frame t (window t−1, t, t+1; paper Sec. IV; reference-method.md §6.3 for the
ICP-Flow baseline it improves on):

1. **Ground removal**: the input's mask, else :func:`himo_lib.ground.ground_mask_grid`.
2. **Clustering**: non-ground points within ``index_range_m`` are voxelised (``voxel_m``) and split
   into 26-connected voxel components (sparse: memory grows with the point count, never with the
   coordinate extent). The smeared or doubled copies of a moving object overlap,
   so they land in one cluster.
3. **Static screen**: a cluster whose points almost all have a point of *every* neighbour frame
   (ego motion removed) within ``static_screen_m`` is static and costs nothing more. Beyond
   ``far_field_m`` (50 m) a cluster without a motion prior needs ``far_evidence_frac`` (20 %) of
   such points: sparse far clusters with less were almost never moving when the search said so.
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

For cities (issue 10: slow, long and turning movers among parked cars, poles and buildings):

8. **Twist, not translation** (``yaw_rate=True``): each cluster's motion is an SE(2) twist — the
   velocity of its centre plus a yaw rate ω, velocity field ``u(x) = v + ω·J·(x − c)``. The ICP's
   residual stays linear in (vx, vy, ω), so each update is a 3×3 solve; a small ridge keeps ω at 0
   where the pairs cannot tell it, and ω is kept only when it explains the points better. The
   object's one-period motion is reported (:class:`~himo_lib.estimators.base.ObjectMotions`) for
   rotation-aware compensation; its residual flow is ``M·p − p``.
9. **Background out of the vote**: neighbour-frame points that lie on *another* frame-t cluster
   (a parked car, a wall) are left out of the velocity histogram; centre-to-centre offsets to
   similar-sized neighbour clusters are added as candidates (a car passing beside the sensor is
   sampled differently in each sweep, so point pairs rarely vote for its motion).
10. **Reverse static screen**: a cluster also counts as possibly moving when a neighbour-frame
    cluster touching it has points without a frame-t partner — the new front of an object that
    slides along its own visible side, whose frame-t points all have partners.
11. **Merged clusters**: a moving car touching a parked car or a pole is one voxel cluster; the
    half-voxel sub-clusters that "static" explains better than the motion are split off and the
    rest is fitted again; a cluster no motion explains is re-clustered at half the voxel size.
    A motion that leaves more than ``max_moving_cost`` of the cluster unexplained is refused.
    A cluster of more than ``separate_max_points`` points votes with a sample of them (every k-th,
    and every point of a part with few in the sample): the same CDE/MPE on every benchmark row.
    A tracked object (step 12) whose separation found nothing in frame t−1 and whose size has not
    changed (``tracked_size_slack``) is not separated again, for at most
    ``tracked_separation_every`` − 1 frames in a row.
12. **Motion prior from the sequence**: the objects found on frame t−1 (when frames are estimated
    in order, as every path of this project does) are carried into frame t by their own motion;
    the cluster each lands on gets that motion as a candidate, and a motion that agrees with it is
    kept unless "static" explains the cluster clearly better — so an object is not lost in the
    frames where two sweeps alone are ambiguous. Frames estimated alone simply have no prior.
    When the prior alone explains the cluster (exact score ≤ ``prior_shortcut_cost``, and better
    than static by ``accept_margin``) it is refined and accepted without the velocity search.
13. **Axis sweep** (``axis_sweep``): a car passing broadside close to the sensor slides along its
    own visible side, and each sweep samples a different part of it, so its point pairs vote along
    a ridge and its centre offsets are off; in the first frame of a scene no prior rescues it.
    Where static beats every candidate, the speeds ±1…±20 m/s along the cluster's long axis are
    scored exactly (one compiled call, on a crop of the regions that holds every point the score
    can reach), and the best, when it beats static, is refined and accepted like any candidate.
    Only for clusters within 30 m, at least 0.3 m wide and of 100 points or more.
14. **The lowest slab** (``ground_rescue_m``): the ground fit takes every point less than 0.2 m
    above the road, so a moving car's sills, bumpers and wheels kept no flow. Where this estimator
    fits the ground itself, a ground point standing ≥ ``ground_rescue_min_m`` (0.06 m) above the
    fitted surface whose nearest clustered point (≤ 0.3 m) is a moving object's moves with it.
    Simulation (4 seeds × 5 frames): urban av2 CDE/MPE −85/−87 % → −87/−89 %, urban truck
    −85/−89 % → −89/−93 %, highway a little better; still true at 5 cm range noise (31 of 6,851
    added points were road). The real AV2 log with its ground withheld: 66 points, no change
    (real cars stand on wheels, not on their whole length; the simulator's boxes reach the road).
15. **Neighbours ~0.1 s apart** (``min_baseline_s``, :meth:`RigidFlowEstimator.neighbour_stride`):
    the paper's window compares adjacent sweeps, 0.1 s apart at 10 Hz. At 20 Hz a 4.5 m/s car
    moves 0.22 m between adjacent sweeps, below ``inlier_m``, so "static" explains it as well as
    its motion and it stays uncorrected; the scene loop (:func:`himo_lib.pipeline.estimate_flows`)
    therefore hands this estimator t±2 at 15–20 Hz (t±3 at 25–30 Hz), and the motion priors come
    from that t−s frame. 20 Hz simulation, 3 seeds × 4 scenes: urban CDE −49…−89 % → −77…−94 %,
    highway unchanged or better, ~20 % more time in cities (more movers found); 10 Hz and below:
    bit for bit the same. The scale of the flow is unaffected: neighbours' real time offsets
    enter the votes, scores and ICP (step 4), and the flow is reported over one period T.

Speed (issue 10: ≤ 1 s/frame end to end at ~120k points on 2 CPU cores; docs/RESULTS.md "Speed"):
the inner loops — the exact score of step 5, the ICP of steps 6/8, gated nearest neighbours, the
votes of step 4, voxel components, the candidates' exact scores (one call per cluster) — are numba kernels with NumPy/SciPy twins
(:mod:`himo_lib.estimators._kernels`, ``HIMO_KERNELS=numpy``); the screens of steps 3 and 10 and
the "votable" masks of step 9 share one whole-frame grid query per neighbour frame; a cluster
without a prior whose quick score no candidate beats is static without exact scores
(``quick_static_reject``); and a frame's clusters are estimated on ``threads`` threads (default 2;
the kernels release the GIL: urban av2 rig 0.90 → 0.70 s/frame of flow on this 2-core machine),
their results put back in the single-thread order, so the output is the same bit for bit.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field, fields

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..errors import ConfigError
from ..geometry import inv_se3, transform_points
from ..ground import height_above_ground
from ..types import Frame
from . import _kernels as _k
from .base import FlowEstimate, FrameWindow, ObjectMotions

__all__ = ["RigidConfig", "RigidFlowEstimator", "Twist", "twist_transform", "build", "build_da"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RigidConfig:
    """Options of the ``rigid`` estimator; every one has a working default."""

    voxel_m: float = 0.6  #: clustering voxel edge, metres
    #: clusters' points farther (xy) get no object motion. 70 m: beyond it what the search moves is
    #: mostly static (simulation, 12 scenes: 16 % of the points it moved at 70–80 m truly move, 25 %
    #: on 12 others; the flow error there falls 14.7 → 9.3 cm without it; the real AV2 log: nothing
    #: found there), for 12–14 % of the search time (docs/RESULTS.md, thirteenth session; was 80 m)
    max_range_m: float = 70.0
    #: points within max(this, ``max_range_m`` + ``max_speed_mps``·0.3 s) (xy, and in height) are
    #: clustered and indexed: the regions of clusters near ``max_range_m`` hold what moves in from
    #: beyond, and the frame's index (whose order decides which points the searches sample) is the
    #: one the 80 m range had: the flow of clusters well inside 70 m is unchanged (tests; docs/RESULTS.md)
    index_range_m: float = 95.0
    #: a cluster whose centre is this far (xy) or farther, with no motion prior, is searched only
    #: when at least ``far_evidence_frac`` of its points (or of a neighbour-frame cluster touching
    #: it) have no partner within ``static_screen_m`` in a neighbour frame: at 50–70 m the clusters
    #: below 0.2 were 375 of the 3,683 searched in 32 simulated frames, and of the 72 the search
    #: moved 3 truly moved (64 points right, 6,421 wrong); nearer, such clusters are slow movers
    #: as often as not, and they stay searched (docs/RESULTS.md, thirteenth session)
    far_field_m: float = 50.0
    far_evidence_frac: float = 0.2
    min_cluster_points: int = 10
    max_speed_mps: float = 50.0
    min_speed_mps: float = 1.0  #: slower clusters are static
    static_screen_m: float = 0.3
    static_screen_frac: float = 0.01
    #: the reverse screen's fraction (0.2 halves the static clusters tried in cities but loses
    #: slow movers: urban truck rig MPE −84.7 % instead of −88.7 %)
    reverse_screen_frac: float = 0.01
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
    #: a cluster with no motion prior is static, without exact scores, when no candidate's quick
    #: (one-directional) score beats static's. Measured on seed-0 scenes: a fifth of the clusters
    #: tried in cities (−20 % time there), none of the movers the full search would find
    quick_static_reject: bool = True
    max_cluster_points: int = 600
    distortion_aware: bool = False  #: add the intra-frame term (``rigid-da``)
    intra_weight: float = 0.3
    intra_min_dt_frac: float = 0.2  #: early/late halves must be this fraction of T apart
    intra_in_score: bool = False  #: also vote/score with it when neighbour frames exist
    max_object_length_m: float = 25.0  #: longest road user + smear (a 18 m truck at 50 m/s)
    max_object_width_m: float = 6.0
    max_object_height_m: float = 5.5
    use_input_ground: bool = True
    prior_reach_m: float = 2.0  #: a frame t−1 object claims the frame-t cluster this close
    prior_agree_mps: float = 1.5  #: a motion this close to the prior agrees with it
    prior_slack: float = 0.02  #: an agreeing motion may explain this much less than static
    #: a cluster whose prior scores at most this (exact score; and beats static by
    #: ``accept_margin``) is refined from the prior without the velocity search (0 = always search)
    prior_shortcut_cost: float = 0.1
    match_candidates: int = 4  #: slowest centre-matching candidates per neighbour frame
    max_moving_cost: float = 0.5  #: a motion that leaves more of the cluster unexplained is no motion
    max_moving_cost_small: float = 0.3  #: the same for clusters of fewer than small_cluster_points
    small_cluster_points: int = 100  #: (a fragment of a car matches many wrong places)
    separate_margin_m: float = 0.05  #: distance gain that makes a point "static" or "moving"
    #: the static/moving vote of a cluster's half-voxel parts (step 11) from at most about this
    #: many of its points (every k-th; parts with few points in that sample: all of theirs): a
    #: 35k-point truck beside the sensor cost 0.1 s there (0 = every point)
    separate_max_points: int = 4000
    resplit_depth: int = 1  #: halve the voxel this often for clusters no motion explains
    #: motion evidence (points without a partner in a neighbour frame) a sub-cluster needs to be
    #: tried; 0.15 instead of 0.05: the same CDE/MPE on 4 seeds of every scene, 7–12 % faster
    resplit_min_far_frac: float = 0.15
    yaw_rate: bool = True  #: fit a yaw rate with the velocity (SE(2) twist), not a translation only
    max_yaw_rate_rps: float = 1.2  #: |ω| beyond this is clipped (road users turn at ≤ ~0.8 rad/s)
    min_yaw_rate_rps: float = 0.05  #: smaller fitted yaw rates are noise: translation only
    yaw_margin: float = 0.005  #: score a yaw rate must gain over translation alone to be kept
    #: where static beats every candidate, try velocities along the cluster's long axis (module
    #: doc, step 13): urban av2 rig MPE −87 % → −89 % (2 seeds), the other scenes unchanged
    axis_sweep: bool = True
    sweep_max_mps: float = 20.0  #: the sweep's speeds: ±step, ±2·step, … ±sweep_max_mps
    sweep_step_mps: float = 1.0
    sweep_samples: int = 80  #: cluster points scored per speed
    #: only clusters this close (xy) and at least this wide across their axis, of at least
    #: ``small_cluster_points``: far clusters are sparse, and a line (one scan ring on a facade)
    #: slides along itself at any speed (without these limits 14 of 16 swept "movers" were walls)
    sweep_max_range_m: float = 30.0
    sweep_min_width_m: float = 0.3
    #: step 14 (module doc): ground-fit points within this distance of a moving object's point,
    #: standing at least ``ground_rescue_min_m`` above the fitted surface, move with the object
    #: (0 = off). 0.06 m: above the road's noise around the fit where the fit is good, and below the
    #: sills and bumpers of cars; only where this estimator fits the ground (not with an input mask)
    ground_rescue_m: float = 0.3
    ground_rescue_min_m: float = 0.06
    #: threads that estimate a frame's clusters side by side and split its whole-frame
    #: neighbour queries (the kernels release the GIL); the result is the same for any count
    #: (tests). 1 = all on the calling thread: a worker given one core uses one
    threads: int = 2
    seed: int = 0
    #: neighbour frames about this far apart in time (t±s with s = round(min_baseline_s / T), at
    #: least 1; 0 = the adjacent ones). At 10 Hz and below nothing changes; at 20 Hz it takes t±2,
    #: so that a slow mover's motion between the frames compared exceeds ``inlier_m`` (4.5 m/s:
    #: 0.22 m in 0.05 s, 0.45 m in 0.1 s): 20 Hz urban CDE −49 % → −88 % (truck rig, seed 3),
    #: no 20 Hz row worse (docs/RESULTS.md). Streams do the same: a centred result waits for t+s
    #: (docs/grpc.md "Modes")
    min_baseline_s: float = 0.1
    #: step 11 for tracked objects: a cluster that claims a frame t−1 object (its prior) whose own
    #: separation found no static part, and whose point count is within ``tracked_size_slack`` of
    #: that object's, skips the separation (nothing new can have joined it), but at most
    #: ``tracked_separation_every`` − 1 frames in a row (0 or 1: never skipped). On the seed-0
    #: benchmark scenes the separations of 31–41 % of the moving clusters, −2…−8 % per frame, every
    #: CDE/MPE row equal or better (docs/RESULTS.md, eleventh session)
    tracked_separation_every: int = 3
    tracked_size_slack: float = 0.15

    def __post_init__(self) -> None:
        """Every number finite and not negative; sizes, counts and rates that divide or bound a
        search strictly positive. A bad value is a ConfigError naming it."""
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                continue
            if not np.isfinite(v) or v < 0 or (f.name in _POSITIVE and v <= 0):
                need = "> 0" if f.name in _POSITIVE else ">= 0"
                raise ConfigError(f"rigid: option {f.name}={v!r} must be a finite number {need} "
                                  f"(default {f.default})")
        if self.threads > _MAX_THREADS:
            raise ConfigError(f"rigid: option threads={self.threads} must be at most {_MAX_THREADS}")
        if self.min_baseline_s > 0.5:
            raise ConfigError(f"rigid: option min_baseline_s={self.min_baseline_s} must be at most 0.5 s "
                              "(neighbours farther apart leave too little of a moving object in common)")
        if self.min_speed_mps >= self.max_speed_mps:
            raise ConfigError(f"rigid: min_speed_mps={self.min_speed_mps} must be below "
                              f"max_speed_mps={self.max_speed_mps}")


_MAX_THREADS = 64

#: options of :class:`RigidConfig` that must be > 0 (the others >= 0)
_POSITIVE = {"voxel_m", "max_range_m", "index_range_m", "min_cluster_points", "max_speed_mps", "static_screen_m", "vote_samples",
             "vote_region_points", "vote_bin_mps", "vote_peaks", "cost_samples", "inlier_m", "icp_iters",
             "exact_candidates", "max_cluster_points", "max_object_length_m", "max_object_width_m",
             "max_object_height_m", "small_cluster_points", "sweep_max_mps", "sweep_step_mps", "sweep_samples",
             "max_yaw_rate_rps", "threads"}


@dataclass
class _FrameData:
    """Per-frame work shared by the (up to three) windows that use the frame, in its own ego frame."""

    frame: Frame
    points: np.ndarray  # (M, 3) float64 non-ground points within range
    times: np.ndarray  # (M,) float64 seconds after the frame's start
    tree: cKDTree
    labels: np.ndarray  # (M,) voxel-component label
    index: np.ndarray  # (M,) rows of these points in the frame
    #: rows of the ground points that stand clearly above the fitted surface, within range (the
    #: lowest slab of the objects standing on it; module doc, step 14); empty with an input mask
    low: np.ndarray = None
    #: the moving objects estimated on this frame, (centroid (3,), Twist), once it was estimated:
    #: the motion prior of the next frame (module doc, step 8)
    objects: list | None = None
    #: per object of ``objects``: (its points, frames since its step-11 separation ran, or −1
    #: when that separation found a static part): whether the next frame's cluster may skip it
    object_info: list | None = None
    #: gated nearest-neighbour indexes of ``points`` by gate (static screens, quick scores)
    grids: dict = field(default_factory=dict)
    #: threads of their whole-frame queries (the estimator's ``threads``)
    threads: int = 2

    #: fixed-radius queries of ``points`` in ``tree``'s order (the clusters' neighbour-frame regions)
    ball_index: _k.BallIndex | None = None
    #: ``points`` in another frame's axes and a partner there per point (:meth:`RigidFlowEstimator._partners`),
    #: by that frame's id: (frame, dst_T_src, points there, partner rows)
    partners: dict = None

    # The lazy members below are made by whichever cluster thread first needs them: each is built
    # whole before it is published (two threads may both build one; both copies are equal)
    def balls(self) -> _k.BallIndex:
        if self.ball_index is None:
            self.ball_index = _k.BallIndex(self.tree)
        return self.ball_index

    def grid(self, gate: float) -> _k.FrameGrid:
        found = self.grids.get(gate)
        if found is None:
            found = self.grids.setdefault(gate, _k.FrameGrid(self.points, gate, self.tree, threads=self.threads))
        return found


@dataclass
class _Neighbour:
    """One neighbour frame of a window, with the work every cluster of frame t shares."""

    data: _FrameData
    nb_T_cur: np.ndarray
    cur_T_nb: np.ndarray
    offset: float  # seconds from frame t's start to the neighbour's start
    #: (N, 3) float64 the neighbour's points in frame t's ego frame
    pts_cur: np.ndarray
    #: (N,) label of the nearest frame-t point within ``static_screen_m``, −1 where none: both the
    #: reverse static screen and every cluster's "votable" mask (module doc, steps 9–10) read it
    near_label: np.ndarray
    #: (points in frame t's axes, times from frame t's start, labels, near_label) in the order of
    #: the neighbour's KD-tree (:meth:`in_tree_order`), made at the first region
    tree_order: tuple | None = None

    def in_tree_order(self) -> tuple:
        if self.tree_order is None:
            self.tree_order = self.data.balls().region_arrays(self.pts_cur, self.data.times, self.offset,
                                                              self.data.labels, self.near_label)
        return self.tree_order

    def __iter__(self):  # unpacks as (data, nb_T_cur, cur_T_nb, offset)
        return iter((self.data, self.nb_T_cur, self.cur_T_nb, self.offset))


@dataclass
class _Region:
    """Neighbour-frame points near one cluster, in frame t's ego frame."""

    points: np.ndarray
    times: np.ndarray  # seconds after frame t's start
    labels: np.ndarray
    #: points that can be the object: no frame-t point of *another* cluster within
    #: ``static_screen_m`` (static background — walls, parked cars, poles — is left out of the vote)
    votable: np.ndarray | None = None


class _RegionList(list):
    """A cluster's regions, with their joined form for the exact scores made at the first one
    (``scored``: the same regions for every score of the cluster's search)."""

    scored = None


@dataclass(frozen=True)
class Twist:
    """A planar rigid motion with constant twist in frame t's ego frame: velocity field
    ``u(x) = v + ω·J·(x − c)`` (J = rotation by +90° about z; vertical velocity ``v[2]`` only).

    ``ω = 0`` is the translation-only model. Over the short times of a window (≤ 0.2 s at 10 Hz)
    a point seen at τ is compared at time 0 as ``x − τ·u(x)`` (first order; the second-order error
    ½·ω·|v|·τ² is 6 mm for a car at 10 m/s turning at 0.6 rad/s over 0.1 s)."""

    v: np.ndarray  # (3,) m/s, velocity of the point c
    w: float  # yaw rate, rad/s
    c: np.ndarray  # (3,) reference point (the cluster centre), metres

    def velocity(self, x: np.ndarray) -> np.ndarray:
        """(N, 3) velocity of the body points x."""
        u = np.broadcast_to(self.v, x.shape).copy()
        if self.w:
            u[:, 0] -= self.w * (x[:, 1] - self.c[1])
            u[:, 1] += self.w * (x[:, 0] - self.c[0])
        return u

    def at0(self, x: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Points seen at times t (s) moved back to time 0 under this motion."""
        return x - t[:, None] * self.velocity(x)

    @property
    def speed(self) -> float:
        return float(np.linalg.norm(self.v))


def twist_transform(m: Twist, dt: float) -> np.ndarray:
    """(4, 4) exact rigid transform of constant twist ``m`` over ``dt`` seconds: rotation by
    θ = ω·dt about z through the motion's centre of rotation (a straight translation when ω = 0)."""
    theta = m.w * dt
    c, s = np.cos(theta), np.sin(theta)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    if abs(theta) < 1e-9:
        sinc, cosc = 1.0, 0.0
    else:
        sinc, cosc = s / theta, (1.0 - c) / theta
    # x ↦ R(x − c) + c + dt·S(θ)·v with S(θ) = [[sinθ/θ, −(1−cosθ)/θ], [(1−cosθ)/θ, sinθ/θ]]
    vx, vy = dt * m.v[0], dt * m.v[1]
    shift = np.array([sinc * vx - cosc * vy, cosc * vx + sinc * vy])
    out[:2, 3] = m.c[:2] - out[:2, :2] @ m.c[:2] + shift
    out[2, 3] = dt * m.v[2]
    return out


class RigidFlowEstimator:
    """Cluster → static screen → time-aware voting → outlier-count scoring → time-aware ICP."""

    def __init__(self, cfg: RigidConfig, name: str = "rigid") -> None:
        self.cfg = cfg
        self.name = name
        self._cache: OrderedDict[int, _FrameData] = OrderedDict()
        self._stride_seen = 1
        self.stats = {"clusters": 0, "estimated": 0, "moving": 0}
        self.last_timings: dict = {}  # the last estimate()'s seconds per step (see estimate)
        self._stats_lock = threading.Lock()
        self._gates = np.linspace(1.0, cfg.inlier_m, cfg.icp_iters)  # the ICP's gates (_refine)

    def neighbour_stride(self, sensor_period_s: float) -> int:
        """Frames between t and the neighbours it is compared with (``min_baseline_s``): 1 at
        10 Hz and below, 2 at 15–20 Hz, 3 at 25–30 Hz."""
        b = self.cfg.min_baseline_s
        return max(1, int(math.floor(b / sensor_period_s + 0.5))) if b > 0 and sensor_period_s > 0 else 1

    def warmup(self) -> float:
        """Load the compiled kernels (from numba's disk cache; compile them if it is cold) with
        the argument types :meth:`estimate` uses, so that no request pays for it; seconds taken.
        Services call it when they build the estimator, before they report ready."""
        return _k.warmup()

    def _count(self, key: str, n: int = 1) -> None:
        with self._stats_lock:  # clusters may be estimated on several threads
            self.stats[key] = self.stats.get(key, 0) + n

    # ------------------------------------------------------------------ per frame
    def _data(self, frame: Frame) -> _FrameData:
        hit = self._cache.get(id(frame))
        if hit is not None and hit.frame is frame:
            self._cache.move_to_end(id(frame))
            return hit
        cfg = self.cfg
        p = frame.points
        low = np.zeros(0, np.int64)
        if cfg.use_input_ground and frame.ground_mask is not None:
            ground = frame.ground_mask
        else:
            height = height_above_ground(p)
            ground = height < GROUND_HEIGHT_M
            if cfg.ground_rescue_m > 0:
                low = np.nonzero(ground & (height >= cfg.ground_rescue_min_m)
                                 & (np.hypot(p[:, 0], p[:, 1]) <= cfg.max_range_m))[0]
        reach = max(cfg.index_range_m, cfg.max_range_m + cfg.max_speed_mps * 0.3)
        # a box, not a cylinder: points more than ``reach`` above/below the sensor (sky, garbage
        # such as z = 3 km, non-finite values of frames made with Frame.with_) are never
        # clustered, so they cannot cost memory or renumber the clusters of the normal points
        index = np.nonzero(~ground & (np.hypot(p[:, 0], p[:, 1]) <= reach)
                           & (np.abs(p[:, 2]) <= reach))[0]
        pts = p[index].astype(np.float64)
        data = _FrameData(frame=frame, points=pts, times=frame.lidar_dt_s[index].astype(np.float64),
                          tree=cKDTree(pts), labels=self._clusters(pts), index=index, low=low,
                          threads=cfg.threads)
        self._cache[id(frame)] = data
        # frame t−s (its objects are t's priors) was last used by the job of t−s, as its frame t;
        # the s − 1 jobs since then used at most 3s − 2 other frames (estimate() touches t−s first)
        while len(self._cache) > max(4, 3 * self._stride_seen):
            self._cache.popitem(last=False)
        return data

    # ------------------------------------------------------------------ state across frames
    #: one moving object of ``carry_state``: centroid (3), v (3), w, c (3), its points, frames since
    #: its step-11 separation ran (−1: it found a static part); float64, little endian
    _OBJECT_FIELDS = 12
    #: ``carry_state``'s first bytes (the format of 2026-12-24; before it: rows of the first 10
    #: fields without a header, still read, see :meth:`restore_state`)
    _STATE_MAGIC = b"HIMORG2\0"
    _LEGACY_FIELDS = 10

    def carry_state(self, frame: Frame) -> bytes | None:
        """The moving objects estimated on ``frame`` (the next frame's motion priors, step 8, and
        whether its clusters may skip step 11) as bytes: :data:`_STATE_MAGIC`, then ``(n, 12)``
        little-endian float64 rows ``centroid, v, w, c, points, since``; None when ``frame`` was not
        estimated by this estimator (see :class:`~.base.CarriesState`)."""
        hit = self._cache.get(id(frame))
        if hit is None or hit.frame is not frame or hit.objects is None:
            return None
        rows = np.zeros((len(hit.objects), self._OBJECT_FIELDS), "<f8")
        info = hit.object_info if hit.object_info is not None else [(0, -1)] * len(hit.objects)
        for i, ((centre, m), (n, since)) in enumerate(zip(hit.objects, info)):
            rows[i, 0:3], rows[i, 3:6], rows[i, 6], rows[i, 7:10] = centre, m.v, m.w, m.c
            rows[i, 10], rows[i, 11] = n, since
        return self._STATE_MAGIC + rows.tobytes()

    def restore_state(self, frame: Frame, data: bytes) -> None:
        """Seed the priors of the frame after ``frame`` with objects ``carry_state`` gave for it
        (a stream resumed by another process): the next estimate equals an uninterrupted run. A
        state of the earlier format (10 fields, no header: a session saved before an upgrade)
        gives the priors only; its next frame then runs every separation."""
        data = bytes(data)
        if data.startswith(self._STATE_MAGIC):
            body, fields_ = data[len(self._STATE_MAGIC):], self._OBJECT_FIELDS
        else:
            body, fields_ = data, self._LEGACY_FIELDS
        if len(body) % (8 * fields_):
            raise ValueError(f"rigid state: {len(body)} bytes is not a whole number of objects of {fields_} "
                             "float64 fields")
        rows = np.frombuffer(body, "<f8").reshape(-1, fields_).astype(np.float64)
        d = self._data(frame)
        d.objects = [(r[0:3].copy(), Twist(r[3:6].copy(), float(r[6]), r[7:10].copy())) for r in rows]
        d.object_info = [(int(r[10]), int(r[11])) for r in rows] if fields_ == self._OBJECT_FIELDS else None

    def _clusters(self, pts: np.ndarray) -> np.ndarray:
        """26-connected voxel components: (M,) label per point, 1..K (see :func:`voxel_components`)."""
        return voxel_components(pts, self.cfg.voxel_m)

    # ------------------------------------------------------------------ estimate
    def estimate(self, window: FrameWindow) -> FlowEstimate:
        cfg = self.cfg
        cur = window.cur
        T = window.sensor_period_s
        self._stride_seen = max(self._stride_seen, self.neighbour_stride(T))
        if window.prev is not None and id(window.prev) in self._cache:  # its objects: the priors; kept
            self._cache.move_to_end(id(window.prev))                   # while cur and next come in
        residual = np.zeros((cur.num_points, 3), np.float32)
        dynamic = np.zeros(cur.num_points, bool)
        t_start = time.perf_counter()
        d0 = self._data(cur)
        inside = np.hypot(d0.points[:, 0], d0.points[:, 1]) <= cfg.max_range_m
        if not inside.any():
            return FlowEstimate(residual, dynamic)
        pts, times, labels = d0.points[inside], d0.times[inside], d0.labels[inside]
        rows = d0.index[inside]

        # neighbours: (data, nb_T_cur, cur_T_nb, time offset of the neighbour's start); each
        # transform as the window gives it, so that the window of t±1 finds the same motion for
        # the same pair of frames and reuses its whole-frame queries (:meth:`_partners`)
        nbs = []
        pairs = []
        if window.next is not None and window.next_T_cur is not None:
            pairs.append((window.next, window.next_T_cur, inv_se3(window.next_T_cur)))
        if window.prev is not None and window.cur_T_prev is not None:
            pairs.append((window.prev, inv_se3(window.cur_T_prev), np.asarray(window.cur_T_prev, np.float64)))
        for nb, nb_T_cur, cur_T_nb in pairs:
            nbs.append(self._neighbour(d0, self._data(nb), nb_T_cur, cur_T_nb,
                                       (nb.timestamp_ns - cur.timestamp_ns) * 1e-9))

        t_nbs = time.perf_counter()
        k = int(labels.max()) if labels.size else 0
        prior_info: dict = {}
        priors = self._priors(window, d0, k, prior_info)
        counts = np.bincount(labels, minlength=k + 1)
        far_frac = np.zeros(k + 1)
        far_masks = []  # per neighbour: points with no partner there (ego motion removed)
        for dn, nb_T_cur, _, _ in nbs:
            far_masks.append(self._partners(d0, dn, nb_T_cur)[1][inside] >= dn.points.shape[0])
            far = np.bincount(labels, weights=far_masks[-1].astype(float), minlength=k + 1)
            far_frac = np.maximum(far_frac, far / np.maximum(counts, 1))
        # the other direction: a neighbour-frame cluster touching ours with points that have no
        # partner in frame t. An object sliding along its own visible side (a car passing
        # broadside) leaves every one of its frame-t points a partner; only its new front, in
        # the neighbour frame, has none
        reverse = self._reverse_screen(d0, nbs, k)
        order = np.argsort(labels, kind="stable")
        bounds = np.searchsorted(labels[order], np.arange(k + 2))
        todo = [lab for lab in np.nonzero(counts >= cfg.min_cluster_points)[0]
                if not (nbs and far_frac[lab] <= cfg.static_screen_frac
                        and reverse[lab] <= cfg.reverse_screen_frac)]
        if nbs and todo and cfg.far_field_m < cfg.max_range_m:
            # far clusters with little motion evidence (RigidConfig.far_field_m): static, unless tracked
            cx = np.bincount(labels, weights=pts[:, 0], minlength=k + 1) / np.maximum(counts, 1)
            cy = np.bincount(labels, weights=pts[:, 1], minlength=k + 1) / np.maximum(counts, 1)
            weak = (np.hypot(cx, cy) >= cfg.far_field_m) & (np.maximum(far_frac, reverse) < cfg.far_evidence_frac)
            kept = [lab for lab in todo if not weak[lab] or lab in priors]
            self._count("far_weak", len(todo) - len(kept))
            todo = kept
        self.stats["clusters"] += int((counts >= cfg.min_cluster_points).sum())
        self.stats["estimated"] += len(todo)
        cluster = np.full(cur.num_points, -1, np.int32)
        transforms, objects = [], []

        def solve(i: int, lab: int):
            """One frame-t cluster with its re-split parts, breadth first; returns (depth, path,
            rows, motion) per moving part. Clusters are independent (each job draws from its own
            seeded generator), so they may run on several threads."""
            out = []
            jobs = [(order[bounds[lab]:bounds[lab + 1]], 0, (i,))]
            while jobs:
                members, depth, path = jobs.pop(0)
                rng = np.random.default_rng((cfg.seed, lab, depth))
                own = (d0.tree, d0.labels, lab)
                prior = priors.get(lab)
                m, regions = self._cluster_velocity(pts[members], times[members], nbs, T, rng,
                                                    own=own, prior=prior)
                if m is None:
                    if depth < cfg.resplit_depth:
                        jobs += [(part, d, path + (j,)) for j, (part, _, d) in
                                 enumerate(self._resplit(pts, members, lab, depth, far_masks))]
                    continue
                info = prior_info.get(lab) if depth == 0 else None
                skip = (info is not None and 0 <= info[1] < cfg.tracked_separation_every - 1
                        and abs(members.size / max(info[0], 1) - 1.0) <= cfg.tracked_size_slack)
                if skip:  # a tracked object that nothing static has joined (RigidConfig)
                    self._count("separations_skipped")
                    since = info[1] + 1
                else:
                    keep = self._moving_part(m, pts[members], times[members], regions, depth)
                    since = 0 if keep is None else -1
                if not skip and keep is not None:  # part of the cluster is static background: fit the rest again
                    members = members[keep]
                    m, _ = self._cluster_velocity(pts[members], times[members], nbs, T, rng,
                                                  own=own, prior=prior)
                    if m is None:
                        continue
                out.append((depth, path, members, m, since))
            return out

        t_screens = time.perf_counter()
        parts = None
        if cfg.threads > 1 and len(todo) > 1:
            try:
                parts = list(_cluster_pool(cfg.threads).map(solve, range(len(todo)), todo))
            except RuntimeError as exc:  # the interpreter is exiting (a daemon job thread): no pool
                if "cannot schedule new futures" not in str(exc):
                    raise
        if parts is None:
            parts = [solve(i, lab) for i, lab in enumerate(todo)]
        # the order of a single breadth-first queue over all clusters (every depth-0 cluster in
        # label order, then their parts), whatever the threads' timing: the objects' order
        # decides which one claims a cluster as a prior in frame t+1
        found = sorted((r for part in parts for r in part), key=lambda r: (r[0], r[1]))
        owner = np.full(d0.points.shape[0], -1, np.int64)  # object per clustered point
        inside_rows = np.nonzero(inside)[0]
        object_info = []
        for _, _, members, m, since in found:
            self._count("moving")
            motion = twist_transform(m, T)
            p = pts[members]
            residual[rows[members]] = (p @ motion[:3, :3].T + motion[:3, 3] - p).astype(np.float32)
            dynamic[rows[members]] = True
            cluster[rows[members]] = len(transforms)
            owner[inside_rows[members]] = len(transforms)
            transforms.append(motion)
            objects.append((p.mean(axis=0), m))
            object_info.append((int(members.size), int(since)))
        t_clusters = time.perf_counter()
        if transforms and d0.low.size:
            self._rescue_low(cur, d0, owner, transforms, residual, dynamic, cluster)
        t_end = time.perf_counter()
        # where a frame's time goes (benchmarks/realtime.py): frame data + neighbour frames in
        # frame t's axes, screens and priors, the clusters, the lowest-slab rescue
        self.last_timings = {"data_neighbours": t_nbs - t_start, "screens": t_screens - t_nbs,
                             "clusters": t_clusters - t_screens, "rescue": t_end - t_clusters,
                             "clusters_tried": len(todo)}
        d0.objects = objects
        d0.object_info = object_info
        motions = ObjectMotions(cluster, np.asarray(transforms, np.float64).reshape(-1, 4, 4))
        return FlowEstimate(residual, dynamic, motions)

    def _rescue_low(self, cur: Frame, d0: _FrameData, owner: np.ndarray, transforms: list,
                    residual: np.ndarray, dynamic: np.ndarray, cluster: np.ndarray) -> None:
        """Step 14: a point the ground fit took that stands ``ground_rescue_min_m`` above the
        fitted surface and lies within ``ground_rescue_m`` of a moving object's point (its nearest
        clustered point) is that object's lowest slab (bumper, sill, wheels): it moves with it."""
        lp = cur.points[d0.low].astype(np.float64)
        d, j = d0.tree.query(lp, k=1, distance_upper_bound=self.cfg.ground_rescue_m)
        hit = np.nonzero(np.isfinite(d))[0]
        obj = owner[j[hit]]
        rows, obj = d0.low[hit[obj >= 0]], obj[obj >= 0]
        if not rows.size:
            return
        self._count("rescued", int(rows.size))
        motions = np.asarray(transforms, np.float64)[obj]  # (R, 4, 4)
        p = cur.points[rows].astype(np.float64)
        moved = np.einsum("rij,rj->ri", motions[:, :3, :3], p) + motions[:, :3, 3]
        residual[rows] = (moved - p).astype(np.float32)
        dynamic[rows] = True
        cluster[rows] = obj

    def _neighbour(self, d0: _FrameData, dn: _FrameData, nb_T_cur: np.ndarray, cur_T_nb: np.ndarray,
                   offset: float) -> _Neighbour:
        pts_cur, j = self._partners(dn, d0, cur_T_nb)
        near_label = np.full(pts_cur.shape[0], -1, np.int64)
        hit = j < d0.points.shape[0]
        near_label[hit] = d0.labels[j[hit]]
        return _Neighbour(dn, nb_T_cur, cur_T_nb, offset, pts_cur, near_label)

    #: partner queries kept per frame (its neighbours on either side, at one or two strides)
    _PARTNERS_KEPT = 4

    def _partners(self, src: _FrameData, dst: _FrameData, dst_T_src: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``src``'s points in ``dst``'s axes (float64) and, per point, the row of a ``dst`` point
        within ``static_screen_m`` of it (``len(dst.points)`` where there is none).

        Computed once per ordered pair of frames: the window of frame t asks for (t → t+1) for
        its static screen and (t+1 → t) for its neighbour's labels; the window of t+1 asks for the
        same two pairs the other way round (its screen against t, t's labels). So a scene or a
        centred stream makes two whole-frame queries per frame instead of four. Kept in ``src``'s
        frame data (which the frame cache bounds), keyed by the other frame, and reused only for
        a transform within :data:`_SAME_MOTION` of the one it was made with: window t's
        ``next_T_cur`` comes from the file's stored ego motion, window t+1's ``cur_T_prev`` from
        the poses, and in HDF5 scenes the two differ by ~3e-8 (float32 storage): 3 µm at 100 m,
        against the 0.3 m screen, and the answer of a frame's first window is kept for both."""
        if src.partners is None:
            src.partners = {}
        key = id(dst.frame)
        hit = src.partners.get(key)
        if hit is not None and hit[0] is dst.frame and np.allclose(hit[1], dst_T_src, rtol=0.0, atol=_SAME_MOTION):
            return hit[2], hit[3]
        pts = transform_points(dst_T_src, src.points).astype(np.float64)
        if not pts.shape[0] or not dst.points.shape[0]:
            j = np.full(pts.shape[0], dst.points.shape[0], np.int64)
        else:
            grid = dst.grid(self.cfg.static_screen_m)
            if self.cfg.static_screen_m <= self.cfg.voxel_m / 2:
                # points of different voxel clusters are more than voxel_m apart, so every dst
                # point within voxel_m / 2 of a src point is of one cluster: any of them gives the
                # nearest one's label (and the search stops at the first)
                j = grid.any_within(pts)
            else:
                j = grid.query(pts)[1]
        src.partners[key] = (dst.frame, np.array(dst_T_src, np.float64), pts, j)
        while len(src.partners) > self._PARTNERS_KEPT:
            src.partners.pop(next(iter(src.partners)))
        return pts, j

    def _priors(self, window: FrameWindow, d0: _FrameData, k: int, info: dict | None = None) -> dict[int, Twist]:
        """Motion priors per frame-t cluster from the objects estimated on frame t−1 (when this
        estimator did so, i.e. when frames are processed in order, as every path of this project
        does): each object's centre is carried forward by its own motion into frame t's ego frame
        and claims the cluster nearest to it (within ``prior_reach_m``)."""
        prev = window.prev
        if prev is None or window.cur_T_prev is None:
            return {}
        dp = self._cache.get(id(prev))
        if dp is None or dp.frame is not prev or not dp.objects or not d0.points.shape[0]:
            return {}
        dt = (window.cur.timestamp_ns - prev.timestamp_ns) * 1e-9
        rot = window.cur_T_prev[:3, :3]
        out: dict[int, Twist] = {}
        for idx, (centre, m) in enumerate(dp.objects):
            moved = twist_transform(m, dt)
            c_t = transform_points(window.cur_T_prev, (moved[:3, :3] @ centre + moved[:3, 3])[None])[0]
            d, j = d0.tree.query(c_t.astype(np.float64), k=1, distance_upper_bound=self.cfg.prior_reach_m)
            if not np.isfinite(d):
                continue
            lab = int(d0.labels[j])
            if lab <= k and lab not in out:
                out[lab] = Twist(rot @ m.v, m.w, c_t.astype(np.float64))
                if info is not None and dp.object_info is not None and idx < len(dp.object_info):
                    info[lab] = dp.object_info[idx]
        return out

    def _reverse_screen(self, d0: _FrameData, nbs, k: int) -> np.ndarray:
        """(k + 1,) per frame-t cluster: the largest fraction, over the neighbour-frame clusters
        touching it, of points without a frame-t partner within ``static_screen_m``."""
        out = np.zeros(k + 1)
        for nb in nbs:
            dn = nb.data
            if not dn.points.shape[0] or not d0.points.shape[0]:
                continue
            near = nb.near_label >= 0
            kn = int(dn.labels.max())
            cnt = np.bincount(dn.labels, minlength=kn + 1)
            far = np.bincount(dn.labels, weights=(~near).astype(float), minlength=kn + 1)
            frac = far / np.maximum(cnt, 1)
            cur_lab = nb.near_label[near]
            keep = cur_lab <= k
            np.maximum.at(out, cur_lab[keep], frac[dn.labels[near][keep]])
        return out

    def _moving_part(self, m: Twist, a: np.ndarray, ta: np.ndarray, regions: list[_Region],
                     depth: int) -> np.ndarray | None:
        """Rows of the cluster that move with m, when a sizeable part of it is static instead.

        A moving car that touches a parked car, a pole or a kerb-side tree is one voxel cluster;
        the union's best motion is the car's (or a compromise with a spurious yaw rate). Each
        point is explained by "static" or by m (distance to its nearest neighbour-frame point,
        each compensated under that hypothesis); the half-voxel sub-clusters that static explains
        better are removed. None when nothing (or too little) is static."""
        cfg = self.cfg
        if not regions or a.shape[0] < 2 * cfg.min_cluster_points:
            return None
        g = cfg.inlier_m
        sub = voxel_components(a, cfg.voxel_m / 2 ** (depth + 1))
        n = int(sub.max()) + 1
        rows = _vote_rows(sub, n, cfg.separate_max_points, cfg.min_cluster_points)
        q, tq, sq = (a, ta, sub) if rows is None else (a[rows], ta[rows], sub[rows])
        # each voter's nearest neighbour-frame point within 2·g, as seen and compensated under m
        d_static, d_moving = _k.separation(q, tq, self._joined(regions), m.v, m.w, m.c, 2 * g)
        d_static, d_moving = np.minimum(d_static, 2 * g), np.minimum(d_moving, 2 * g)
        static_better = d_static + cfg.separate_margin_m < d_moving
        moving_better = d_moving + cfg.separate_margin_m < d_static
        votes_static = np.bincount(sq, weights=static_better.astype(float), minlength=n)
        votes_moving = np.bincount(sq, weights=moving_better.astype(float), minlength=n)
        static_sub = votes_static > votes_moving
        keep = ~static_sub[sub]
        if keep.all() or (~keep).sum() < cfg.min_cluster_points or keep.sum() < cfg.min_cluster_points:
            return None
        return np.nonzero(keep)[0]

    def _resplit(self, pts: np.ndarray, members: np.ndarray, lab: int, depth: int,
                 far_masks: list[np.ndarray]) -> list[tuple[np.ndarray, int, int]]:
        """Sub-clusters of a cluster no motion explains, at half the voxel size: a moving car
        beside a parked one, a pole or a pedestrian is joined to it at ``voxel_m`` and the union
        moves no single way. Only sub-clusters with motion evidence (points without a partner in
        a neighbour frame) are returned."""
        cfg = self.cfg
        if members.size < 2 * cfg.min_cluster_points:
            return []
        sub = voxel_components(pts[members], cfg.voxel_m / 2 ** (depth + 1))
        if sub.max() < 2:
            return []
        out = []
        for s in range(1, int(sub.max()) + 1):
            part = members[sub == s]
            if part.size < cfg.min_cluster_points:
                continue
            if far_masks and max(float(f[part].mean()) for f in far_masks) <= cfg.resplit_min_far_frac:
                continue
            out.append((part, lab, depth + 1))
        return out

    # ------------------------------------------------------------------ per cluster
    def _regions(self, a: np.ndarray, ta: np.ndarray, nbs, T: float, own=None) -> list[_Region]:
        cfg = self.cfg
        lo, hi = _k.bounds(a)
        centre = 0.5 * (lo + hi)
        radius = 0.5 * float(np.linalg.norm(hi - lo))
        regions = []
        for nb in nbs:
            dn, nb_T_cur, offset = nb.data, nb.nb_T_cur, nb.offset
            # the object's points in the neighbour sweep fire at about the same phase, so half a
            # period of phase drift on top of the frame offset bounds how far it can have moved
            reach = radius + cfg.max_speed_mps * (abs(offset) + 0.5 * T) + cfg.inlier_m
            # in the KD-tree's order (:class:`_k.BallIndex`): the rows' order decides which points
            # the vote and the ICP subsample, and single city seeds at 5 Hz move by up to 11
            # points with any other (ascending rows: seed 4 CDE 84 → 73 %, docs/RESULTS.md)
            pos = dn.balls().positions(transform_points(nb_T_cur, centre[None])[0], reach)
            if pos.size < cfg.min_cluster_points:
                continue
            # the rows' values from copies in the tree's order: read front to back (as rows of
            # the frame-sized arrays they were cache misses, 80 µs a region)
            # votable: no frame-t point near, or only points of this very cluster
            regions.append(_Region(*_k.gather_region(pos, *nb.in_tree_order(), None if own is None else own[2])))
        return _RegionList(regions)

    def _cluster_velocity(self, a: np.ndarray, ta: np.ndarray, nbs, T: float,
                          rng: np.random.Generator, own=None,
                          prior: Twist | None = None) -> tuple[Twist | None, list[_Region]]:
        """Motion of one cluster (points ``a`` fired at ``ta``), or None when static, and the
        neighbour-frame regions it was matched against.

        ``own``: (frame t's KD-tree, its point labels, this cluster's label), to leave the static
        background of other clusters out of the velocity vote. ``prior``: the motion the object
        had in frame t−1 (:meth:`_priors`): one more candidate, and a motion that agrees with it
        is kept unless "static" explains the cluster clearly better — an object sliding along its
        own visible side is ambiguous in two sweeps but not in the sequence."""
        cfg = self.cfg
        n_all = a.shape[0]
        if a.shape[0] > cfg.max_cluster_points:
            pick = rng.choice(a.shape[0], cfg.max_cluster_points, replace=False)
            a, ta = a[pick], ta[pick]
        if not self._vehicle_sized(a):
            return None, []
        regions = self._regions(a, ta, nbs, T, own)
        split = self._time_split(ta, T) if cfg.distortion_aware else None
        if not regions and split is None:
            return None, regions
        sub = rng.choice(a.shape[0], min(a.shape[0], cfg.cost_samples), replace=False)
        # choose and accept on the inter-frame score when a neighbour frame exists: the intra-frame
        # score cannot tell "static" from "sliding along itself" and would only dilute it
        score_split = split if not regions or cfg.intra_in_score else None
        centre = a.mean(axis=0)
        agrees = lambda mm: prior is not None and float(np.linalg.norm(  # noqa: E731
            mm.v[:2] - prior.velocity(mm.c[None])[0, :2])) <= cfg.prior_agree_mps
        prior_here = None
        known = None  # (static's score, the prior's) when the shortcut below scored them already
        if prior is not None:
            # the prior's yaw rate about its own centre, re-expressed about this cluster's centre
            v_here = prior.velocity(centre[None])[0]
            prior_here = Twist(np.array([v_here[0], v_here[1], 0.0]), prior.w if cfg.yaw_rate else 0.0, centre)
            if cfg.prior_shortcut_cost > 0 and regions:
                # a tracked object whose motion of frame t−1 already explains it: refined from
                # there, without the search (step 12)
                c_static, c_prior = self._costs([Twist(np.zeros(3), 0.0, centre), prior_here], a, ta, regions,
                                                score_split, sub)
                known = (c_static, c_prior)
                if c_prior <= cfg.prior_shortcut_cost and c_prior + cfg.accept_margin <= c_static:
                    m = self._accept(prior_here, c_static, a, ta, n_all, regions, split, score_split, sub, agrees)
                    if m is not None:
                        self._count("prior_shortcuts")
                        return m, regions
        # the cluster in each neighbour's own frame, to query its KD-tree without rebuilding one:
        # (tree, a in the neighbour frame, rotation cur→nb, cur_T_nb, times of its points, offset)
        views = [(dn.grid(cfg.inlier_m), transform_points(nb_T_cur, a).astype(np.float64), nb_T_cur[:3, :3],
                  cur_T_nb, dn, off) for dn, nb_T_cur, cur_T_nb, off in nbs]
        cands = self._vote(a, ta, regions, split, rng) + self._match_candidates(a, ta, n_all, regions, centre)
        swept = False  # the axis sweep (a fallback, only where static would win) has been run
        if len(cands) > cfg.exact_candidates + 1 and views:
            # cheap pre-selection: one-directional score on the neighbours' own KD-trees
            quick = self._quick_costs(cands, views, sub)
            if cfg.quick_static_reject and prior is None and min(quick[1:]) >= quick[0]:
                # no candidate explains the cluster's points better than static: the sweep may
                sweep = self._axis_sweep(a, ta, regions, rng, centre) if cfg.axis_sweep and regions else None
                if sweep is None:
                    return None, regions
                swept, cands = True, [cands[0], sweep]
            else:
                keep = np.argsort(quick[1:])[: cfg.exact_candidates] + 1
                cands = [cands[0]] + [cands[i] for i in keep]
        twists = [Twist(v, 0.0, centre) for v in cands]
        if prior_here is not None:
            twists.append(prior_here)
        if known is not None and not cands[0].any():
            # static's and the prior's scores from the shortcut: each twist is scored on its own
            # (the same sample and regions), so the same numbers as scoring them again
            costs = [known[0]] + self._costs(twists[1:-1], a, ta, regions, score_split, sub) + [known[1]]
        else:
            costs = self._costs(twists, a, ta, regions, score_split, sub)
        best = int(np.argmin(costs))
        if best == 0 and prior is not None and costs[-1] <= costs[0] + cfg.prior_slack:
            best = len(costs) - 1  # static and the prior explain it equally: the sequence decides
        if best > 0:
            return self._accept(twists[best], costs[0], a, ta, n_all, regions, split, score_split,
                                sub, agrees), regions
        if swept or not cfg.axis_sweep or not regions:
            return None, regions  # "static" explains the cluster best
        # static explains it best of these candidates; but the object may slide along its own
        # visible side, where votes and centre offsets miss its motion
        sweep = self._axis_sweep(a, ta, regions, rng, centre)
        if sweep is None:
            return None, regions
        m = Twist(sweep, 0.0, centre)
        if self._cost(m, a, ta, regions, score_split, sub) >= costs[0]:
            return None, regions
        return self._accept(m, costs[0], a, ta, n_all, regions, split, score_split, sub, agrees), regions

    def _accept(self, m0: Twist, cost_static: float, a, ta, n_all: int, regions, split, score_split,
                sub, agrees) -> Twist | None:
        """The candidate m0 refined by the ICP, with a yaw rate only where it earns it, or None
        where it is too slow or fast, or explains too little beyond "static" (``cost_static``)."""
        cfg = self.cfg
        m = self._refine(m0, a, ta, regions, split)
        if not cfg.min_speed_mps <= m.speed <= cfg.max_speed_mps:
            return None
        if m.w:  # keep the yaw rate only where it explains the points better than translation
            flat = Twist(m.v, 0.0, m.c)
            cost, cost_flat = self._costs([m, flat], a, ta, regions, score_split, sub)  # one call
            if cost_flat - cost <= cfg.yaw_margin or abs(m.w) < cfg.min_yaw_rate_rps:
                m, cost = flat, cost_flat
        else:
            cost = self._costs([m], a, ta, regions, score_split, sub)[0]
        if agrees(m):
            if cost > cost_static + cfg.prior_slack:
                return None
        elif cost_static - cost < cfg.accept_margin or cost > (
                cfg.max_moving_cost if n_all >= cfg.small_cluster_points else cfg.max_moving_cost_small):
            return None
        return m

    def _axis_sweep(self, a, ta, regions, rng, centre=None) -> np.ndarray | None:
        """The best velocity along the cluster's long axis (both senses), by the exact score on a
        small sample, when it beats static's: the candidate for an object sliding along its own
        visible side, which votes (a ridge along the axis) and centre offsets (a different part
        seen in each sweep) miss."""
        cfg = self.cfg
        centre = a.mean(axis=0) if centre is None else centre  # (the caller's: the same mean of a)
        if a.shape[0] < cfg.small_cluster_points or np.hypot(centre[0], centre[1]) > cfg.sweep_max_range_m:
            return None
        xy = a[:, :2] - centre[:2]
        _, vecs = np.linalg.eigh(xy.T @ xy)
        if float(np.ptp(xy @ vecs[:, 0])) < cfg.sweep_min_width_m:
            return None  # a line (one scan ring on a wall) slides along itself at any speed
        axis = np.array([vecs[0, 1], vecs[1, 1], 0.0])
        steps = np.arange(cfg.sweep_step_mps, cfg.sweep_max_mps + 1e-9, cfg.sweep_step_mps)
        sub = rng.choice(a.shape[0], min(a.shape[0], cfg.sweep_samples), replace=False)
        # every region point that can come within the score's box under a velocity of the sweep
        # (moved by at most sweep_max·|τ| along the axis), so each score scans a crop only
        lo, hi = _k.bounds(a)
        crops = []
        for r in regions:
            reach = cfg.sweep_max_mps * (float(np.abs(r.times).max()) + float(np.abs(ta).max()))
            grow = cfg.local_margin_m + cfg.inlier_m + np.abs(axis) * reach
            crops.append(_k.box_crop(r.points, r.times, r.labels, lo - grow, hi + grow))
        self._count("sweeps")
        vels = np.concatenate([[0.0], steps, -steps])[:, None] * axis
        # coarse to fine: static, ±1 step and the even steps first, then the two odd steps
        # beside the best of those. The score along the axis has one valley (slow movers sit at
        # ±1–2 steps); on 235 sweeps of 16 simulated scenes (city and highway, both rigs, seeds
        # 0–3) this picked the full sweep's speed every time, with 23–25 scores instead of 41
        # (189 of 192 after the vote cut-off of 2026-12-24; every 4th speed first: 180 of 192)
        n = steps.size
        mult = np.concatenate([[0], np.arange(1, n + 1), np.arange(1, n + 1)])  # steps of each row
        costs = np.full(vels.shape[0], np.inf)
        first = np.nonzero((mult <= 1) | (mult % 2 == 0))[0]
        costs[first] = _k.sweep_costs(a, ta, sub, crops, vels[first], centre, cfg.inlier_m,
                                      cfg.local_margin_m, cfg.tie_weight)
        kc = int(np.argmin(costs))
        if mult[kc] >= 2:
            side = 1 if kc <= n else n + 1  # the row of +1 step on the best speed's side
            then = np.array([r for r in (side + mult[kc] - 2, side + mult[kc]) if r < side + n
                             and not np.isfinite(costs[r])], np.int64)
            if then.size:
                costs[then] = _k.sweep_costs(a, ta, sub, crops, vels[then], centre, cfg.inlier_m,
                                             cfg.local_margin_m, cfg.tie_weight)
        k = int(np.argmin(costs))
        best = vels[k] if costs[k] < costs[0] else None
        self._count("sweeps_found", int(best is not None))
        return best

    def _match_candidates(self, a: np.ndarray, ta: np.ndarray, n_all: int,
                          regions: list[_Region], centre: np.ndarray | None = None) -> list[np.ndarray]:
        """Velocities that carry the cluster's centre onto the centre of a similar-sized
        neighbour-frame cluster nearby (time-aware: mean firing times). Votes miss objects whose
        surface is sampled differently in each sweep (a car passing right beside the sensor);
        centre offsets of partial views are off by a fraction of a metre, which the ICP's 1 m
        first gate absorbs."""
        cfg = self.cfg
        out = []
        ca, tca = a.mean(axis=0) if centre is None else centre, float(ta.mean())
        lo, hi = max(cfg.min_cluster_points, 0.25 * n_all), 4.0 * n_all
        for r in regions:
            out += _k.match_candidates(r.points, r.times, r.labels, r.votable, ca, tca, lo, hi,
                                       cfg.min_speed_mps, cfg.max_speed_mps, cfg.match_candidates)
        return out

    def _vehicle_sized(self, a: np.ndarray) -> bool:
        """Whether the cluster can be one (smeared) road user: long barriers, walls and buildings
        cannot. Their visible part is bounded by the sensor's field of view, which moves with the
        sensor, so geometry alone would call them "moving with the ego"."""
        cfg = self.cfg
        major, minor, height = _k.extents(a)
        return major <= cfg.max_object_length_m and minor <= cfg.max_object_width_m \
            and height <= cfg.max_object_height_m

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
        # (points, times, the rows that vote or None for all): the votable rows are read in place
        targets = []
        for r in regions:
            rows = None if r.votable is None else np.flatnonzero(r.votable)
            targets.append((r.points, r.times, None if rows is None or rows.size < cfg.min_cluster_points else rows))
        if split is not None and (not regions or self.cfg.intra_in_score):
            targets.append((a, ta, None))
        s = rng.choice(a.shape[0], min(a.shape[0], cfg.vote_samples), replace=False)
        a_s, ta_s = a[s], ta[s]
        for pts, t, rows in targets:
            n = pts.shape[0] if rows is None else rows.size
            if n > cfg.vote_region_points:
                keep = rng.choice(n, cfg.vote_region_points, replace=False)
                rows = keep if rows is None else rows[keep]
            _k.vote_hist(a_s, ta_s, pts, t, vmax, b, nb, hist, rows=rows)
        pi, pj = _k.vote_candidates(hist, nb, cfg.vote_peaks, _VOTE_MIN)  # = strongest_peaks of the maxima
        return [np.zeros(3)] + [np.array([(i + 0.5) * b - vmax, (j + 0.5) * b - vmax, 0.0])
                                for i, j in zip(pi.tolist(), pj.tolist())]

    def _score(self, d_list) -> float:
        """Outlier fraction plus the tie-breaking mean truncated distance, of distance arrays."""
        return _k._score(d_list, self.cfg.inlier_m, self.cfg.tie_weight)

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
        return self._quick_costs([v], views, sub)[0]

    def _quick_costs(self, vs, views, sub) -> list[float]:
        """:meth:`_quick_cost` of every velocity in ``vs``, one KD-tree query per neighbour frame."""
        terms = np.zeros((len(vs), len(views)))
        for i, view in enumerate(views):
            _, a_nb, rot, _, _, off = view  # the predictions of _predict: a_nb[sub] + (rot @ v)·off
            terms[:, i] = view[0].quick_terms(a_nb[sub], np.stack([(rot @ v) * off for v in vs]),
                                              self.cfg.tie_weight)
        return [float(t) for t in terms.mean(axis=1)]

    def _local(self, bp: np.ndarray, labels: np.ndarray, ap: np.ndarray) -> np.ndarray:
        """Rows of the neighbour-frame points that can belong to the object at ``ap``: the whole
        neighbour-frame clusters touching its box, cropped to the box grown by ``local_margin_m``.
        Whole clusters keep the object's *ends*, which fix its motion along a long side."""
        return _k.local_rows(bp, labels, ap, self.cfg.inlier_m, self.cfg.local_margin_m)

    def _cost(self, m: Twist, a, ta, regions, split, sub) -> float:
        """Exact score of motion m (module doc, step 5): both directions between the cluster and
        the neighbour-frame points that can belong to it, each compensated with its own firing
        time; lower is better, 0 = everything explained."""
        cfg = self.cfg
        g = cfg.inlier_m
        ap = m.at0(a, ta)
        terms = []
        for r in regions:
            term = _k.cost_term(ap, sub, r.points, r.times, r.labels, m.v, m.w, m.c, g,
                                cfg.local_margin_m, cfg.tie_weight)
            terms.append(1.0 + cfg.tie_weight if term is None else term)
        if split is not None:
            _, _, d = self._intra_pairs(ap, split, g)
            terms.append(self.cfg.intra_weight * self._score([d]))
        return float(np.mean(terms)) if terms else 1.0

    def _costs(self, twists: list[Twist], a, ta, regions, split, sub) -> list[float]:
        """:meth:`_cost` of each twist (all about one centre): one compiled call for all of them
        when there is no intra-frame term (the same numbers, bit for bit)."""
        if split is not None or not twists or any(m.c is not twists[0].c for m in twists):
            return [self._cost(m, a, ta, regions, split, sub) for m in twists]
        motions = np.array([[m.v[0], m.v[1], m.v[2], m.w] for m in twists], np.float64)
        return [float(x) for x in _k.exact_costs(a, ta, sub, self._joined(regions), motions, twists[0].c,
                                                  self.cfg.inlier_m, self.cfg.local_margin_m,
                                                  self.cfg.tie_weight)]

    @staticmethod
    def _joined(regions) -> _k.JoinedRegions:
        """The regions as the kernels take them, joined once per cluster (kept on a _RegionList)."""
        scored = regions.scored if isinstance(regions, _RegionList) else None
        if scored is None:
            scored = _k.JoinedRegions((r.points, r.times, r.labels) for r in regions)
            if isinstance(regions, _RegionList):
                regions.scored = scored
        return scored

    @staticmethod
    def _intra_pairs(ap: np.ndarray, split, gate: float):
        """Nearest neighbours between the early and the late points of the cluster: for every
        point i its nearest point j of the other half and the distance (inf beyond ``gate``)."""
        early, late = split
        d1, j1 = _k.gated_nn(ap[early], ap[late], gate)
        d2, j2 = _k.gated_nn(ap[late], ap[early], gate)
        i = np.concatenate([early, late])
        j = np.concatenate([late[np.minimum(j1, late.size - 1)], early[np.minimum(j2, early.size - 1)]])
        return i, j, np.concatenate([d1, d2])

    def _refine(self, m0: Twist, a, ta, regions, split) -> Twist:
        """Time-aware ICP (module doc, step 6): closed-form least-squares updates of the motion on
        nearest-neighbour pairs, both directions, with the neighbour-frame points that can belong
        to the object fixed at m0.

        For a pair (p at τp, q at τq) the residual ``(p − q) − (τp − τq)·v − ω·J·w`` with
        ``w = τp·(p − c) − τq·(q − c)`` is linear in (vx, vy, ω): 3×3 normal equations (2×2 with
        ``yaw_rate=False``). A small ridge pulls ω to 0 where the pairs cannot tell it (a small or
        straight-sided cluster)."""
        cfg = self.cfg
        m = m0
        c = m0.c
        n_par = 3 if cfg.yaw_rate else 2
        gates = self._gates
        if split is None and _k.BACKEND == "numba" and regions:  # the whole loop below, compiled
            v, w = _k.icp_regions(a, ta, self._joined(regions), m0.v, m0.w, c, cfg.inlier_m, cfg.local_margin_m,
                                  cfg.max_cluster_points, gates, n_par, _YAW_RIDGE, cfg.max_yaw_rate_rps)
            return Twist(v, w, c)
        ap = m.at0(a, ta)
        locals_ = []
        for r in regions:
            loc = self._local(m.at0(r.points, r.times), r.labels, ap)
            if loc.size > cfg.max_cluster_points:
                loc = loc[np.linspace(0, loc.size - 1, cfg.max_cluster_points).astype(np.int64)]
            if loc.size:
                locals_.append((r.points[loc], r.times[loc]))
        if split is None and _k.BACKEND == "numba":  # the same loop, compiled
            v, w = _k.icp_refine(a, ta, locals_, m0.v, m0.w, c, gates, n_par, _YAW_RIDGE,
                                 cfg.max_yaw_rate_rps)
            return Twist(v, w, c)
        for gate in gates:
            ata, atb = np.zeros((3, 3)), np.zeros(3)
            for pb, tb in locals_:  # both directions' nearest pairs with each neighbour frame
                ata_r, atb_r = _k.icp_normal(a, ta, pb, tb, m.v, m.w, c, gate)
                ata += ata_r
                atb += atb_r
            pair_sets = []
            if split is not None:
                i, j, d = self._intra_pairs(m.at0(a, ta), split, gate)
                ok = np.isfinite(d)
                pair_sets.append((a[i[ok]], ta[i[ok]], a[j[ok]], ta[j[ok]], cfg.intra_weight))
            for p, tp, q, tq, wt in pair_sets:  # the intra-frame pairs (``rigid-da``)
                if not p.shape[0]:
                    continue
                s = tp - tq
                w = tp[:, None] * (p[:, :2] - c[:2]) - tq[:, None] * (q[:, :2] - c[:2])
                b = p[:, :2] - q[:, :2]
                # rows: x → [s, 0, −w_y], y → [0, s, w_x]
                ata[0, 0] += wt * float(s @ s)
                ata[1, 1] += wt * float(s @ s)
                ata[0, 2] += wt * float(-(s @ w[:, 1]))
                ata[1, 2] += wt * float(s @ w[:, 0])
                ata[2, 2] += wt * float((w * w).sum())
                atb[0] += wt * float(s @ b[:, 0])
                atb[1] += wt * float(s @ b[:, 1])
                atb[2] += wt * float(-(w[:, 1] @ b[:, 0]) + w[:, 0] @ b[:, 1])
            if ata[0, 0] <= 1e-12:
                break
            ata[2, 0], ata[2, 1] = ata[0, 2], ata[1, 2]
            if n_par == 3:
                ata[2, 2] += _YAW_RIDGE * ata[0, 0]
                sol = np.linalg.solve(ata, atb)
                w_new = float(np.clip(sol[2], -cfg.max_yaw_rate_rps, cfg.max_yaw_rate_rps))
            else:
                sol = atb[:2] / ata[0, 0]
                w_new = 0.0
            new = Twist(np.array([sol[0], sol[1], 0.0]), w_new, c)
            done = np.linalg.norm(new.v - m.v) < 1e-3 and abs(new.w - m.w) < 1e-3
            m = new
            if done:
                break
        return m


#: Two ego motions of one pair of frames closer than this (rotation entries; metres) are one motion
#: for :meth:`RigidFlowEstimator._partners`: 1e-6 moves a point 100 m away by 0.1 mm at most.
_SAME_MOTION = 1e-6

#: Smoothed vote a maximum needs to be a velocity candidate: half of one vote's 1/9 in the 3×3 mean
#: (above the running sums' rounding residue, far below any real peak)
_VOTE_MIN = 0.05

#: Ridge on ω in the ICP's normal equations, relative to the velocity terms' weight (m²·s² units
#: of ``Σ w²`` vs ``Σ s²``): negligible for a vehicle seen over metres, decisive for a clump of points.
_YAW_RIDGE = 0.05


#: Voxel indices are clipped to ±this (±315 km at 0.6 m voxels): far beyond any valid point
#: (:data:`himo_lib.types.MAX_COORD_M`), and small enough that the linear voxel key of
#: :func:`voxel_components` cannot overflow int64 ((2**20 + 3)**3 < 2**63).
_VOXEL_INDEX_LIMIT = 2**19
#: The 13 "forward" offsets of the 26-neighbourhood; the other 13 are their mirror images.
_HALF_OFFSETS = np.array([o for o in np.ndindex(3, 3, 3)
                          if tuple(np.subtract(o, 1)) > (0, 0, 0)], np.int64) - 1


_CLUSTER_POOLS: dict[int, "concurrent.futures.ThreadPoolExecutor"] = {}
_POOL_LOCK = threading.Lock()


#: points less than this above the fitted surface are ground (:func:`himo_lib.ground.ground_mask_grid`)
GROUND_HEIGHT_M = 0.2


def _cluster_pool(threads: int):
    """A process-wide pool per thread count (not the kernels' pool: a cluster's whole-frame query
    submits to that one, and waiting on it from its own threads could deadlock)."""
    with _POOL_LOCK:
        pool = _CLUSTER_POOLS.get(threads)
        if pool is None:
            import concurrent.futures
            pool = _CLUSTER_POOLS[threads] = concurrent.futures.ThreadPoolExecutor(
                threads, thread_name_prefix="himo-clusters")
        return pool


def _forget_cluster_pools() -> None:
    """In a forked child (a Celery prefork worker) the parent's pool threads do not exist."""
    _CLUSTER_POOLS.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_cluster_pools)


def strongest_peaks(vals: np.ndarray, k: int) -> np.ndarray:
    """Rows of the ``k`` largest smoothed votes ``vals`` (the histogram's local maxima in row-major
    order) of at least :data:`_VOTE_MIN`, largest first, equal values in their listed order.

    The running sums of the smoothing leave a rounding residue (~1e-17) behind every run of votes
    along a row, and its plateaus are "maxima" too: ~70 % of the ~2,200 listed in a city vote. And
    with NumPy's default (introsort) order the 4th candidate of 31 % of city votes, tied with the
    5th, depended on the order of the whole list (docs/RESULTS.md, tenth session)."""
    return _k.strongest_peaks(vals, k, _VOTE_MIN)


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
    fast = _k.voxel_labels(pts, voxel_m, _VOXEL_INDEX_LIMIT, _HALF_OFFSETS)
    if fast is not None:  # the same keys, components and numbering, in one compiled call
        return fast
    ijk = np.clip(np.floor(pts / voxel_m), -_VOXEL_INDEX_LIMIT, _VOXEL_INDEX_LIMIT).astype(np.int64)
    ijk -= ijk.min(axis=0)
    dims = ijk.max(axis=0) + 3  # one voxel of padding on each side: neighbour keys never wrap
    key = ((ijk[:, 0] + 1) * dims[1] + (ijk[:, 1] + 1)) * dims[2] + (ijk[:, 2] + 1)
    occupied, inverse = np.unique(key, return_inverse=True)
    labels = _k.components(occupied, (_HALF_OFFSETS[:, 0] * dims[1] + _HALF_OFFSETS[:, 1]) * dims[2]
                           + _HALF_OFFSETS[:, 2])
    if labels is not None:  # compiled union-find, the same numbering
        return labels[inverse.reshape(-1)] + 1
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


def _vote_rows(parts: np.ndarray, n_parts: int, cap: int, small: int) -> np.ndarray | None:
    """Rows of a cluster that vote for its parts (labels ``parts`` in 0..n_parts−1) in
    :meth:`RigidFlowEstimator._moving_part`: None (every row) up to ``cap`` rows (0 = no cap), else
    every k-th row plus every row of a part with fewer than ``small`` rows in that sample, so a
    small part is decided by all of its points and a large one by a sample of a few hundred or more."""
    n = parts.shape[0]
    if not cap or n <= cap:
        return None
    pick = np.zeros(n, bool)
    pick[::-(-n // cap)] = True
    sampled = np.bincount(parts[pick], minlength=n_parts)
    pick |= sampled[parts] < small
    return np.nonzero(pick)[0]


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
