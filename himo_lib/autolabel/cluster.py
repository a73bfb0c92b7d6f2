"""HDBSCAN instance clusters: ``cluster`` (all non-ground points) and ``dufocluster`` (DUFO-dynamic
points), as the reference's ``process.py`` computes them (reference-method.md §3.1 steps 4-5).

Library: PyPI ``hdbscan`` (the reference's), not ``fast_hdbscan``. Measured on the real AV2 sweep
in ../shared/data (81,856 non-ground points, 2 shared cores):

==========================================  =========  ===========================================
implementation                              time       notes
==========================================  =========  ===========================================
``hdbscan`` (boruvka_kdtree, 1 job)         5.5-5.7 s  deterministic; has ``alpha`` (the reference
                                                       uses α = 1.1)
``hdbscan`` (4 jobs)                        5.0-6.2 s  deterministic per job count, but the labels
                                                       differ from the 1-job ones (4.6 % of ids)
``fast_hdbscan`` 0.3.4 (default)            4.9 s      + ~40 s numba JIT per process; *not*
                                                       reproducible run to run; no ``alpha``
``fast_hdbscan`` (``reproducible=True``)    52 s       reproducible, 10x slower
==========================================  =========  ===========================================

``hdbscan`` gives the reference's semantics (including α, which divides the pairwise distances
but not the core distances, so it cannot be emulated by scaling the input) and byte-identical
labels with a fixed ``core_dist_n_jobs`` (``AutoLabelConfig.hdbscan_jobs`` = 1), at about the
speed of the fast alternative. No range restriction is applied: like the reference we cluster
every non-ground point of the frame.

Ids: HDBSCAN's labels + 1, so noise = 0 and clusters are 1..K; points not clustered (ground, or
not DUFO-dynamic) are 0. Frames with too few points to cluster get all zeros (the reference's fix
for frames without clusters, OpenSceneFlow #8).
"""

from __future__ import annotations

import warnings

import numpy as np

from .config import AutoLabelConfig

__all__ = ["hdbscan_labels", "cluster_labels", "dufocluster_labels"]


def hdbscan_labels(points: np.ndarray, *, min_cluster_size: int, epsilon: float, alpha: float = 1.0,
                   jobs: int = 1) -> np.ndarray:
    """HDBSCAN labels + 1 (noise 0) of ``points`` (M, 3), int64; all zeros when M ≤ min_cluster_size.

    Points are clustered in float64, in the given order (the result depends on nothing else).
    """
    p = np.ascontiguousarray(points, dtype=np.float64)
    m = p.shape[0]
    if m <= min_cluster_size:  # hdbscan needs more points than its min_samples (= min_cluster_size)
        return np.zeros(m, dtype=np.int64)
    import hdbscan

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # sklearn/numpy deprecation chatter from hdbscan
        model = hdbscan.HDBSCAN(min_cluster_size=min_cluster_size, cluster_selection_epsilon=epsilon,
                                alpha=alpha, core_dist_n_jobs=jobs)
        lab = model.fit_predict(p)
    return np.asarray(lab, dtype=np.int64) + 1


def cluster_labels(points: np.ndarray, ground: np.ndarray, config: AutoLabelConfig) -> np.ndarray:
    """``cluster`` (N,) int16: HDBSCAN(min 20, ε 0.7, α 1.1) on the non-ground points, + 1; ground 0."""
    out = np.zeros(points.shape[0], dtype=np.int64)
    sel = np.nonzero(~ground)[0]
    out[sel] = hdbscan_labels(points[sel], min_cluster_size=config.cluster_min_size,
                              epsilon=config.cluster_epsilon_m, alpha=config.cluster_alpha,
                              jobs=config.hdbscan_jobs)
    return _int16(out)


def dufocluster_labels(points: np.ndarray, dufo: np.ndarray, config: AutoLabelConfig) -> np.ndarray:
    """``dufocluster`` (N,) int16: HDBSCAN(min 20, ε 0.7) on the ``dufo == 1`` points, + 1, when the
    frame has at least ``dufocluster_min_points`` of them; 0 elsewhere."""
    out = np.zeros(points.shape[0], dtype=np.int64)
    sel = np.nonzero(dufo == 1)[0]
    if sel.size >= config.dufocluster_min_points:
        out[sel] = hdbscan_labels(points[sel], min_cluster_size=config.dufocluster_min_size,
                                  epsilon=config.dufocluster_epsilon_m, jobs=config.hdbscan_jobs)
    return _int16(out)


def _int16(ids: np.ndarray) -> np.ndarray:
    from .labels import INT16_MAX
    from ..errors import InputError

    if ids.size and int(ids.max()) > INT16_MAX - 1:  # shift_cluster_id adds 1 later
        raise InputError("cluster", f"{int(ids.max())} clusters in one frame do not fit int16",
                         "split the frame or raise the HDBSCAN min_cluster_size")
    return ids.astype(np.int16)
