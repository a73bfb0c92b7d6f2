"""Nearest-neighbour-distance dynamic labels ``nnd`` (the reference's ``run_nnd``; reference-method.md
§3.1 step 6; paper Sec. IV-A, after Najibi et al. 2022).

Frame t is moved rigidly into frame t+1's ego frame (frame t−1's for the last frame of the scene),
and each point's distance d to its nearest neighbour in the **whole** other cloud (ground included)
is measured. ``nnd = 1`` iff ``τ_d ≤ d < max`` (defaults 0.14 / 4.4 m av2, 0.32 / 4.4 m scania and
highway; see :meth:`AutoLabelConfig.nnd_thresholds` for the sensor-period rule).

The reference uses its CUDA Chamfer kernel; we use scipy's cKDTree (exact Euclidean NN, single
thread, deterministic). The rigid move uses ``ego_next_T_ego`` when the frame has it (the
reference's ``ego_motion``), else ``inv(pose_{t+1}) · pose_t``.

Deviation: ground points are set to 0, as for ``dufo``. This cannot change any label (clusters
exclude ground) nor training (the loader drops ground points); it keeps the dynamic counts
meaningful.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import inv_se3
from ..types import Frame

__all__ = ["nnd_distances", "nnd_labels", "other_T_frame", "local_spacing"]


def other_T_frame(frames: tuple[Frame, ...], i: int) -> tuple[int, np.ndarray]:
    """The neighbour frame used for frame ``i`` (i+1, or i−1 for the last) and T(neighbour ← i)."""
    if len(frames) < 2:
        raise ValueError("nnd needs two frames")
    f = frames[i]
    if i + 1 < len(frames):
        j = i + 1
        t = f.ego_next_T_ego if f.ego_next_T_ego is not None else \
            inv_se3(frames[j].world_T_ego) @ f.world_T_ego
    else:
        j = i - 1
        t = inv_se3(frames[j].world_T_ego) @ f.world_T_ego
    return j, np.asarray(t, dtype=np.float64)


def nnd_distances(points: np.ndarray, other: np.ndarray, other_T_points: np.ndarray, *,
                  upper: float, tree: Optional[cKDTree] = None, return_index: bool = False):
    """(N,) float64 NN distance of ``points`` moved by ``other_T_points`` to ``other``; ``inf``
    where it is ≥ ``upper`` (the query stops there). With ``return_index`` also the (N,) index
    of the neighbour in ``other`` (``len(other)`` where there is none)."""
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(other_T_points, dtype=np.float64)
    moved = p @ t[:3, :3].T + t[:3, 3]
    if tree is None:
        tree = cKDTree(np.asarray(other, dtype=np.float64))
    d, k = tree.query(moved, k=1, distance_upper_bound=upper, workers=1)
    return (d, k) if return_index else d


def local_spacing(tree: cKDTree, index: np.ndarray, k: int) -> np.ndarray:
    """Distance from each point ``index`` of the tree's cloud to its ``k``-th nearest other point
    (the cloud's local sampling gap there; ``inf`` when the cloud has ≤ k points)."""
    idx = np.asarray(index, dtype=np.int64)
    if idx.size == 0:
        return np.zeros(0)
    d, _ = tree.query(tree.data[idx], k=k + 1, workers=1)
    return np.asarray(d, dtype=np.float64).reshape(idx.size, -1)[:, -1]


def nnd_labels(points: np.ndarray, other: np.ndarray, other_T_points: np.ndarray, *, tau: float,
               upper: float, ground: Optional[np.ndarray] = None) -> np.ndarray:
    """(N,) uint8: 1 iff ``tau <= d < upper`` (d from :func:`nnd_distances`); ground points 0."""
    d = nnd_distances(points, other, other_T_points, upper=upper)
    lab = ((d >= tau) & (d < upper)).astype(np.uint8)
    if ground is not None:
        lab[ground] = 0
    return lab
