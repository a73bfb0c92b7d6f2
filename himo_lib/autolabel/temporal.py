"""Scene-level refinements of the per-frame labels (deviations from the reference, each an option
of :class:`~himo_lib.autolabel.config.AutoLabelConfig`; off = the reference's labels exactly).

**Temporal cluster vote** (``temporal_radius_m > 0``). The reference decides every HDBSCAN
cluster from its own frame's evidence. Two failure modes cost it whole objects (measured on the
simulator, see ``docs/autolabel-results.md``): DUFOMap cannot call a position dynamic that was
never seen empty, which happens at the *ends* of a sequence (a vehicle alongside or behind the
ego in the first frames, one pulling away in the last), and NND misses objects that slide along
their own surface (the long side of a lorry). The same object is usually labelled dynamic in the
neighbouring frames. So, after the per-frame labels, a cluster ``c`` of frame ``i`` that is not
dynamic becomes dynamic when

* its points, moved rigidly into frame ``j = i ± 1`` with the ego motion, find a clustered
  non-ground point of frame ``j`` within ``temporal_radius_m`` for at least
  ``temporal_min_matched`` of them, and more than ``temporal_min_vote`` of those matches lie in
  clusters labelled dynamic in frame ``j``; and
* it has motion evidence of its own: ``max(r_dufo, r_nnd) > temporal_min_ratio`` (the
  seflowpp rule's ratios; the reference rule asks for ``min > τ1`` *and* ``max > τ2``).

A static object's points find *themselves* in the neighbouring frame (it has not moved), so they
vote static; a moving object's points find the same object, whose surface overlaps its earlier
position for any object longer than its motion in one period. The decisions run as one backward
sweep (frame n−2 down to 0, each frame looking at frame i+1 as already updated) and one forward
sweep (1 to n−1, looking at i−1), so an object labelled in the middle of a sequence carries its
label through the frames where its own evidence was too weak. Fixed order, exact KD-tree
queries: the result is deterministic.

**Blind-rule persistence** (:func:`persistent_clusters`, ``blind_persist_m > 0``). The blind
rule (:func:`himo_lib.autolabel.labels.blind_clusters`: a cluster DUFOMap could not see into,
moving by NND) is only trusted for a candidate that is a candidate again near the same place in
the previous or next frame: a static guard rail seen by a sparse LiDAR has large NND distances
in one sweep and small ones in the next, a moving object's evidence repeats.

Order (:func:`himo_lib.autolabel.core._refine`): the temporal vote on the reference rule's
labels, then the persistent blind clusters added, then noise inheritance. The vote never uses
the blind rule's decisions, so a blind-rule mistake is not spread through time.

**Noise inheritance** (``noise_inherit_m > 0``). HDBSCAN leaves some points of every object as
noise (``cluster == 0``); the label functions give them 0 (static). A non-ground noise point
whose nearest *clustered* point of the same frame lies within ``noise_inherit_m`` takes that
point's label (dynamic id or 0).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import inv_se3
from ..types import Scene
from .config import AutoLabelConfig
from .labels import cluster_ratios, shift_cluster_id

__all__ = ["temporal_vote", "inherit_noise", "persistent_clusters"]


def _move(points: np.ndarray, t: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    return p @ t[:3, :3].T + t[:3, 3]


def temporal_vote(scene: Scene, ground: Sequence[np.ndarray], clusters: Sequence[np.ndarray],
                  labels: Sequence[np.ndarray], dufo: Sequence[np.ndarray],
                  nnd: Sequence[np.ndarray], config: AutoLabelConfig) -> list[np.ndarray]:
    """The labels after the temporal cluster vote (see the module docstring); int16 arrays.

    ``clusters`` are the ``cluster`` arrays (HDBSCAN id + 1, noise 0) and ``labels`` the label
    function's output, one per frame. With ``temporal_radius_m == 0`` the labels come back
    unchanged (copies).
    """
    out = [np.asarray(l, dtype=np.int16).copy() for l in labels]
    n = len(scene)
    r = float(config.temporal_radius_m)
    if r <= 0 or n < 2:
        return out
    frames = scene.frames
    # per frame: clustered non-ground points (indices), KD-tree built lazily, own-evidence ratios
    sel = [np.flatnonzero((np.asarray(c) > 0) & ~np.asarray(g)) for c, g in zip(clusters, ground)]
    trees: list = [None] * n
    evidence = []
    for c, d, m in zip(clusters, dufo, nnd):
        _, r_d, r_n = cluster_ratios(c, d, m)
        evidence.append(np.maximum(r_d, r_n) > config.temporal_min_ratio)

    def tree(j: int):
        if trees[j] is None:
            trees[j] = cKDTree(np.asarray(frames[j].points, dtype=np.float64)[sel[j]])
        return trees[j]

    def update(i: int, j: int) -> None:
        c = np.asarray(clusters[i]).astype(np.int64)
        lab = out[i]
        cand = sel[i][(lab[sel[i]] == 0) & evidence[i][c[sel[i]]]]
        if cand.size == 0 or sel[j].size == 0:
            return
        t = inv_se3(frames[j].world_T_ego) @ frames[i].world_T_ego
        d, k = tree(j).query(_move(frames[i].points[cand], t), k=1, distance_upper_bound=r, workers=1)
        hit = np.isfinite(d)
        size = int(c.max()) + 1
        matched = np.bincount(c[cand[hit]], minlength=size)
        dyn = out[j][sel[j][k[hit]]] > 0
        voted = np.bincount(c[cand[hit]], weights=dyn.astype(np.float64), minlength=size)
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.where(matched > 0, voted / np.maximum(matched, 1), 0.0)
        flip = (matched >= config.temporal_min_matched) & (frac > config.temporal_min_vote)
        flip[0] = False
        if flip.any():
            pts = np.flatnonzero(flip[c] & (lab == 0) & ~np.asarray(ground[i]))
            lab[pts] = shift_cluster_id(c[pts])

    for i in range(n - 2, -1, -1):
        update(i, i + 1)
    for i in range(1, n):
        update(i, i - 1)
    return out


def inherit_noise(points: np.ndarray, ground: np.ndarray, cluster: np.ndarray, label: np.ndarray,
                  radius_m: float) -> np.ndarray:
    """``label`` with every non-ground HDBSCAN noise point given the label of the nearest
    clustered point of the frame when that lies within ``radius_m`` (int16 copy)."""
    out = np.asarray(label, dtype=np.int16).copy()
    if radius_m <= 0:
        return out
    c = np.asarray(cluster)
    g = np.asarray(ground, dtype=bool)
    noise = np.flatnonzero((c == 0) & ~g)
    clustered = np.flatnonzero((c > 0) & ~g)
    if noise.size == 0 or clustered.size == 0:
        return out
    p = np.asarray(points, dtype=np.float64)
    d, k = cKDTree(p[clustered]).query(p[noise], k=1, distance_upper_bound=radius_m, workers=1)
    hit = np.isfinite(d)
    out[noise[hit]] = out[clustered[k[hit]]]
    return out


def persistent_clusters(scene: Scene, ground: Sequence[np.ndarray], clusters: Sequence[np.ndarray],
                        candidates: Sequence[np.ndarray], radius_m: float,
                        min_fraction: float) -> list[np.ndarray]:
    """Per frame, a per-cluster-id mask: the ``candidates`` (per-cluster masks) that are also
    candidates in a neighbouring frame.

    A candidate cluster of frame i persists when more than ``min_fraction`` of its points, moved
    rigidly into frame i−1 or i+1 with the ego motion, have a point of a candidate cluster of that
    frame within ``radius_m``. Sampling artefacts of static structures (a guard rail seen by a
    sparse LiDAR has large NND distances in one sweep and small ones in the next) rarely repeat at
    the same place; a moving object's evidence does. ``radius_m == 0`` returns the candidates.
    """
    out = [np.asarray(m, dtype=bool).copy() for m in candidates]
    n = len(scene)
    if radius_m <= 0 or n < 2:
        return out
    frames = scene.frames
    cand_pts = []
    for c, m, g in zip(clusters, candidates, ground):
        c = np.asarray(c).astype(np.int64)
        cand_pts.append(np.flatnonzero(np.asarray(m, dtype=bool)[c] & ~np.asarray(g)))
    trees = [cKDTree(np.asarray(f.points, dtype=np.float64)[idx]) if idx.size else None
             for f, idx in zip(frames, cand_pts)]
    for i in range(n):
        idx = cand_pts[i]
        if idx.size == 0:
            continue
        c = np.asarray(clusters[i]).astype(np.int64)
        size = out[i].size
        count = np.bincount(c[idx], minlength=size)
        best = np.zeros(size)
        for j in (i - 1, i + 1):
            if not 0 <= j < n or trees[j] is None:
                continue
            t = inv_se3(frames[j].world_T_ego) @ frames[i].world_T_ego
            d, _ = trees[j].query(_move(frames[i].points[idx], t), k=1, distance_upper_bound=radius_m,
                                  workers=1)
            near = np.bincount(c[idx], weights=np.isfinite(d).astype(np.float64), minlength=size)
            with np.errstate(invalid="ignore", divide="ignore"):
                best = np.maximum(best, np.where(count > 0, near / np.maximum(count, 1), 0.0))
        out[i] &= best > min_fraction
    return out
