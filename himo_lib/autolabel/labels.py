"""The reference's label functions (OpenSceneFlow ``src/autolabel.py``; reference-method.md §3.2).

Label convention of the SeFlow losses, kept exactly:

* ``0`` — static / background (static-flow loss);
* ``1`` — "dynamic but no cluster": reserved by :func:`shift_cluster_id`, never produced by these
  functions;
* ``k ≥ 2`` — dynamic, cluster id k (dynamic Chamfer and cluster losses).

Both functions take one frame's per-point arrays and return ``(N,)`` int16.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from ..errors import InputError

__all__ = ["shift_cluster_id", "seflow_auto", "seflowpp_auto", "cluster_ratios", "blind_clusters",
           "INT16_MAX"]

INT16_MAX = int(np.iinfo(np.int16).max)


def shift_cluster_id(ids: np.ndarray) -> np.ndarray:
    """The reference's ``shiftClusterid``: 0 stays 0, every id k ≥ 1 becomes k + 1 (int16).

    Raises :class:`InputError` if an id would not fit int16 (more than 32,766 clusters in a
    frame; HDBSCAN with min_cluster_size 20 would need over 650k non-ground points).
    """
    a = np.asarray(ids)
    if a.size and int(a.min()) < 0:
        raise ValueError("cluster ids must be >= 0 (noise = 0)")
    out = np.where(a > 0, a.astype(np.int64) + 1, 0)
    if out.size and int(out.max()) > INT16_MAX:
        raise InputError("cluster", f"{int(a.max())} clusters in one frame do not fit the int16 labels",
                         "split the frame or raise the HDBSCAN min_cluster_size")
    return out.astype(np.int16)


def seflow_auto(dufo: np.ndarray, dufocluster: np.ndarray) -> np.ndarray:
    """SeFlow's DUFO-based labels: ``shift(dufocluster)``, then 0 wherever ``dufo == 0``.

    DUFO-dynamic points that HDBSCAN called noise (``dufocluster == 0``) therefore get 0 and the
    static loss, exactly as in the reference.
    """
    label = shift_cluster_id(dufocluster)
    label[np.asarray(dufo) == 0] = 0
    return label


def cluster_ratios(cluster: np.ndarray, dufo: np.ndarray, nnd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per HDBSCAN cluster id k (index k of the arrays; index 0 = noise): point count,
    r_dufo = fraction with ``dufo > 0`` and r_nnd = fraction with ``nnd > 0``."""
    c = np.asarray(cluster).astype(np.int64)
    size = int(c.max()) + 1 if c.size else 1
    count = np.bincount(c, minlength=size)
    n_dufo = np.bincount(c, weights=(np.asarray(dufo) > 0).astype(np.float64), minlength=size)
    n_nnd = np.bincount(c, weights=(np.asarray(nnd) > 0).astype(np.float64), minlength=size)
    with np.errstate(invalid="ignore", divide="ignore"):
        r_dufo = np.where(count > 0, n_dufo / np.maximum(count, 1), 0.0)
        r_nnd = np.where(count > 0, n_nnd / np.maximum(count, 1), 0.0)
    return count, r_dufo, r_nnd


def seflowpp_auto(dufo: np.ndarray, cluster: np.ndarray, nnd: np.ndarray, *, tau1: float = 0.05,
                  tau2: float = 0.30) -> np.ndarray:
    """SeFlow++'s labels (HiMo paper Eq. 5): a whole HDBSCAN cluster is dynamic iff
    ``min(r_dufo, r_nnd) > tau1`` and ``max(r_dufo, r_nnd) > tau2``.

    ``r_dufo`` / ``r_nnd`` are the fractions of the cluster's points with ``dufo > 0`` /
    ``nnd > 0``. Points of a dynamic cluster get its shifted id (k + 1 ≥ 2); noise (``cluster ==
    0``) and every other point get 0.

    **Boundary:** strict ``>`` as the reference code has it; the paper's Eq. 5 writes ``≥``. The
    ratios are the same float divisions as the reference's (count / size), so a cluster of 20
    points with exactly one DUFO point has r_dufo == 0.05 and is *not* above τ1 = 0.05.
    """
    c = np.asarray(cluster)
    count, r_dufo, r_nnd = cluster_ratios(c, dufo, nnd)
    lo, hi = np.minimum(r_dufo, r_nnd), np.maximum(r_dufo, r_nnd)
    dynamic = (lo > tau1) & (hi > tau2) & (count > 0)
    dynamic[0] = False  # noise is never a cluster
    shifted = shift_cluster_id(c)
    return np.where(dynamic[c.astype(np.int64)], shifted, 0).astype(np.int16)


def blind_clusters(cluster: np.ndarray, seen: np.ndarray, nnd_blind: np.ndarray, *, max_seen: float,
                   ratio: float, points: Optional[np.ndarray] = None,
                   max_range_m: float = float("inf")) -> np.ndarray:
    """Per cluster id (index 0 = noise, always False): True where the cluster is *blind* to
    DUFOMap and moving by NND alone.

    Blind: at most ``max_seen`` of its points have ``seen > 0`` (free space carved in front of
    them, see :meth:`himo_lib.autolabel.dufo.DufoRunner._probe`); moving: more than ``ratio`` of
    its points have ``nnd_blind > 0`` (NND at the blind rule's stricter distance); near: with
    ``points`` given, the cluster's centroid lies within ``max_range_m`` (xy) of the ego origin
    (farther away a sparse LiDAR samples a static surface so differently from sweep to sweep that
    NND alone is not trusted). Where DUFOMap could not carve, the missing ``dufo`` evidence says
    nothing, and the reference rule (which needs ``r_dufo > τ1``) can never fire.
    """
    c = np.asarray(cluster).astype(np.int64)
    size = int(c.max()) + 1 if c.size else 1
    count = np.maximum(np.bincount(c, minlength=size), 1)
    r_seen = np.bincount(c, weights=(np.asarray(seen) > 0).astype(np.float64), minlength=size) / count
    r_move = np.bincount(c, weights=(np.asarray(nnd_blind) > 0).astype(np.float64), minlength=size) / count
    out = (r_seen <= max_seen) & (r_move > ratio)
    if points is not None and np.isfinite(max_range_m):
        p = np.asarray(points, dtype=np.float64)
        cx = np.bincount(c, weights=p[:, 0], minlength=size) / count
        cy = np.bincount(c, weights=p[:, 1], minlength=size) / count
        out &= np.hypot(cx, cy) <= max_range_m
    out[0] = False
    return out

