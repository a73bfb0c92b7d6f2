"""``autolabel_scene``: the SeFlow++ auto-labeller over a scene, and ``write_labeled_scene``.

Per frame (reference-method.md §1.2 datasets, §3):

=================  ======  =====================================================================
dataset            dtype   meaning
=================  ======  =====================================================================
``dufo``           uint8   1 = DUFOMap dynamic, 0 = static; ground 0 (:mod:`.dufo`)
``cluster``        int16   HDBSCAN on the non-ground points + 1; 0 = noise or ground (:mod:`.cluster`)
``dufocluster``    int16   HDBSCAN on the ``dufo == 1`` points + 1; 0 = noise or not dynamic
``nnd``            uint8   1 = NN distance to the next frame in [τ_d, max) (:mod:`.nnd`)
``label``          int16   the label function's output: 0 static, ≥ 2 dynamic cluster id (:mod:`.labels`)
=================  ======  =====================================================================

``label`` is the label function's output refined at the scene level where the config asks for it
(the default does; :meth:`AutoLabelConfig.reference_equivalent` does not): the temporal cluster
vote, the blind rule and noise inheritance of :mod:`.temporal` (see :func:`_refine`).

Every array has one row per input point, in the input's order. The labels are deterministic: the
same scene and config give byte-identical arrays (DUFOMap single-threaded by default: with
several threads dufomap 1.1.1 is not; hdbscan runs with a fixed job count; the KD-trees are exact
and every scene-level pass runs in a fixed order).

Ground: ``frame.ground_mask`` when the frame has one, else :func:`himo_lib.ground.ground_mask_grid`
on the ego-frame points (the reference runs linefit there).

Cost (``benchmarks/autolabel.py``, median wall seconds per frame on a shared 2-core VM at load
~3, defaults): simulated av2 rig highway (96k points, 69k non-ground) DUFOMap 0.74, ``cluster``
5.9, ``dufocluster`` 2.0, NND 0.78, label function + scene-level refinements 0.19, total 9.6;
truck rig city (154k points, 98k non-ground) 1.21 / 7.7 / 0.6 / 0.48 / 0.17, total 10.4; the real
AV2 sweep (99k points, 82k non-ground) 0.71 / 6.1 / 0.0 / 0.21 / 0.10, total 7.1. The deviations
cost ~0.1-0.4 s of DUFOMap (single thread, 8 origin slices, probes) and ~0.2 s of refinements
per frame. HDBSCAN on all non-ground points dominates, as in the reference (1.6 s per 85k-point
frame on its desktop).
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Optional, Sequence, Union

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from ..ground import ground_mask_grid
from ..types import Scene
from .cluster import cluster_labels, dufocluster_labels
from .config import AutoLabelConfig, get_autolabel_preset
from .dufo import DufoRunner, plan_windows
from .labels import blind_clusters, seflow_auto, seflowpp_auto, shift_cluster_id
from .nnd import local_spacing, nnd_distances, other_T_frame
from .temporal import inherit_noise, persistent_clusters, temporal_vote

__all__ = ["FrameLabels", "AutoLabels", "autolabel_scene", "write_labeled_scene", "LABEL_DATASETS",
           "apply_label_fn"]

log = logging.getLogger(__name__)

#: Per-frame datasets of a labelled file and their dtypes.
LABEL_DATASETS: dict[str, np.dtype] = {
    "dufo": np.dtype(np.uint8), "cluster": np.dtype(np.int16), "dufocluster": np.dtype(np.int16),
    "nnd": np.dtype(np.uint8), "label": np.dtype(np.int16),
}


@dataclass(frozen=True, eq=False)
class FrameLabels:
    """Auto-labels of one frame; every array is (N,) in the frame's point order.

    Attributes:
        key: the frame's key (its group name in an OpenSceneFlow file).
        dufo: uint8, 1 = DUFOMap dynamic (ground 0).
        cluster: int16, HDBSCAN id + 1 on non-ground points (0 = noise / ground).
        dufocluster: int16, HDBSCAN id + 1 on DUFO-dynamic points (0 = noise / static).
        nnd: uint8, 1 = nearest-neighbour dynamic (ground 0).
        label: int16, the configured label function's output (0 static, ≥ 2 dynamic cluster).
    """

    key: str
    dufo: np.ndarray
    cluster: np.ndarray
    dufocluster: np.ndarray
    nnd: np.ndarray
    label: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        """The five datasets by name (:data:`LABEL_DATASETS` order)."""
        return {name: getattr(self, name) for name in LABEL_DATASETS}

    def counts(self) -> dict[str, int]:
        """Dynamic-point counts: ``dufo``, ``nnd``, ``label`` (> 0) and the number of clusters."""
        return {"points": int(self.label.shape[0]), "dufo": int(np.count_nonzero(self.dufo)),
                "nnd": int(np.count_nonzero(self.nnd)), "label": int(np.count_nonzero(self.label)),
                "clusters": int(self.cluster.max()) if self.cluster.size else 0,
                "dynamic_clusters": int(np.unique(self.label[self.label > 0]).size)}


@dataclass(frozen=True, eq=False)
class AutoLabels:
    """Auto-labels of a scene: one :class:`FrameLabels` per input frame, in order.

    ``timings_s``: ``per_frame`` (list of seconds per frame: its DUFOMap share, clustering, NND and
    label function), ``dufomap``, ``cluster`` (both HDBSCAN passes), ``nnd`` and ``total`` (wall
    time of :func:`autolabel_scene`), plus ``per_frame_stages`` (one dict of the stage seconds per
    frame; ``label`` includes the frame's share of the scene-level refinements),
    ``per_frame_hdbscan`` (the ``cluster`` and ``dufocluster`` HDBSCAN seconds of each frame),
    ``windows`` (number of DUFOMap maps) and ``origins`` (where the sensor origins came from).
    """

    scene_id: str
    config: AutoLabelConfig
    frames: tuple[FrameLabels, ...]
    timings_s: dict = field(default_factory=dict)


def apply_label_fn(config: AutoLabelConfig, dufo: np.ndarray, cluster: np.ndarray,
                   dufocluster: np.ndarray, nnd: np.ndarray, *, seen: Optional[np.ndarray] = None,
                   nnd_blind: Optional[np.ndarray] = None,
                   points: Optional[np.ndarray] = None) -> np.ndarray:
    """``label`` of one frame with the configured label function.

    With ``seflowpp_auto``, ``config.blind_nnd_ratio > 0`` and both ``seen`` (the DUFOMap probe
    labels) and ``nnd_blind`` (NND at ``blind_nnd_tau_m``) given, clusters that are blind to
    DUFOMap and move by NND (:func:`~himo_lib.autolabel.labels.blind_clusters`) are dynamic too
    (the range limit ``blind_max_range_m`` applies when the frame's ``points`` are given).
    """
    label = _reference_label(config, dufo, cluster, dufocluster, nnd)
    return _add_blind(config, label, cluster, seen, nnd_blind, points)


def _reference_label(config: AutoLabelConfig, dufo, cluster, dufocluster, nnd) -> np.ndarray:
    if config.label_fn == "seflow_auto":
        return seflow_auto(dufo, dufocluster)
    return seflowpp_auto(dufo, cluster, nnd, tau1=config.tau1, tau2=config.tau2)


def _add_blind(config: AutoLabelConfig, label: np.ndarray, cluster, seen, nnd_blind,
               points: Optional[np.ndarray] = None) -> np.ndarray:
    """``label`` plus the blind rule's clusters (a copy; unchanged when the rule is off)."""
    label = np.array(label, dtype=np.int16)
    if config.label_fn != "seflowpp_auto" or config.blind_nnd_ratio <= 0 or seen is None \
            or nnd_blind is None:
        return label
    blind = blind_clusters(cluster, seen, nnd_blind, max_seen=config.blind_max_seen,
                           ratio=config.blind_nnd_ratio, points=points,
                           max_range_m=config.blind_max_range_m)
    c = np.asarray(cluster).astype(np.int64)
    add = blind[c] & (label == 0)
    label[add] = shift_cluster_id(c[add])
    return label


def _ground(scene: Scene) -> list[np.ndarray]:
    out = []
    for f in scene.frames:
        g = f.ground_mask if f.ground_mask is not None else ground_mask_grid(f.points)
        out.append(np.asarray(g, dtype=bool))
    return out


def _check_scene(scene: Scene) -> None:
    scene.require_frames(2, "the auto-labeller (DUFOMap over a sequence and NND to the next sweep)")
    poses = [f.world_T_ego for f in scene.frames]
    if all(np.allclose(p, poses[0]) for p in poses[1:]):
        log.warning("%s: every frame has the same pose; the auto-labeller assumes a static sensor "
                    "(give real poses if the vehicle moves)", scene.scene_id)


def autolabel_scene(scene: Scene, config: Union[AutoLabelConfig, str, None] = None, *,
                    progress: bool = False,
                    on_frame: Optional[Callable[[int, int], None]] = None,
                    clusters: Optional[Sequence[np.ndarray]] = None) -> AutoLabels:
    """Auto-label every frame of ``scene`` as SeFlow++'s ``process.py`` does (see the module doc).

    Args:
        scene: at least two frames with their poses.
        config: an :class:`AutoLabelConfig`, a preset name, or None for
            :func:`get_autolabel_preset` ``(None, scene)``.
        progress: show a tqdm bar over frames.
        on_frame: called as ``on_frame(frames_done, frames_total)`` each time a frame's
            per-frame stages are complete (frames complete window by window, in order; the
            scene-level refinements of :mod:`.temporal`, when on, run after the last frame).
        clusters: the ``cluster`` arrays of this scene from an earlier run with the same HDBSCAN
            settings (``cluster_*``, ``hdbscan_jobs``; they depend on nothing else), one (N,)
            int16 array per frame: the dominant stage is skipped. Benchmarks use it to compare
            settings that differ only downstream of the clustering.

    Memory: DUFOMap holds the evidence of at most ``config.window_frames`` frames at a time (see
    :mod:`himo_lib.autolabel.dufo`); clustering and NND work on one frame (and its neighbour).

    Raises:
        InputError: fewer than two frames, bad ``lidar_origins_m``, or ``clusters`` that do
            not fit the scene.
        ConfigError: an unknown preset or label function.
    """
    t_start = time.perf_counter()
    if not isinstance(config, AutoLabelConfig):
        config = get_autolabel_preset(config, scene)
    _check_scene(scene)
    n = len(scene)
    ground = _ground(scene)
    if clusters is not None:
        clusters = list(clusters)
        if len(clusters) != n or any(np.asarray(c).shape != (f.num_points,) or np.asarray(c).dtype != np.int16
                                     for c, f in zip(clusters, scene.frames)):
            raise InputError("clusters", "must be one (N,) int16 array per frame of the scene",
                             "pass the cluster arrays of an earlier run on the same scene")
    runner = DufoRunner(scene, config, ground)
    tau, upper = config.nnd_thresholds(scene.sensor_period_s)
    tau_blind = config.blind_nnd_threshold(scene.sensor_period_s)
    blind_on = config.blind_nnd_ratio > 0 and config.label_fn == "seflowpp_auto"
    refine = blind_on or config.temporal_radius_m > 0 or config.noise_inherit_m > 0
    pending: dict[int, tuple] = {}
    stages = [dict(dufomap=0.0, cluster=0.0, nnd=0.0, label=0.0) for _ in range(n)]
    hdbscan_s = [dict(cluster=0.0, dufocluster=0.0) for _ in range(n)]
    results: list[Optional[FrameLabels]] = [None] * n
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc=f"autolabel {scene.scene_id[:16]}", unit="frame")
    done = 0

    def finish(i: int, dufo: np.ndarray) -> None:
        nonlocal done
        f = scene.frames[i]
        t0 = time.perf_counter()
        cl = cluster_labels(f.points, ground[i], config) if clusters is None else clusters[i]
        tc = time.perf_counter()
        dcl = dufocluster_labels(f.points, dufo, config)
        t1 = time.perf_counter()
        hdbscan_s[i].update(cluster=tc - t0, dufocluster=t1 - tc)
        j, t = other_T_frame(scene.frames, i)
        other = np.asarray(scene.frames[j].points, dtype=np.float64)
        tree = cKDTree(other)
        d, k = nnd_distances(f.points, other, t, upper=upper, tree=tree, return_index=True)
        nn = ((d >= tau) & (d < upper) & ~ground[i]).astype(np.uint8)
        nnb = _nnd_blind(config, d, k, tree, tau_blind, upper, ground[i]) if blind_on else None
        t2 = time.perf_counter()
        label = _reference_label(config, dufo, cl, dcl, nn)
        if refine:  # the scene pass needs the reference rule's labels and the blind rule's inputs
            pending[i] = (label, runner.seen.pop(i, None), nnb)
        t3 = time.perf_counter()
        stages[i].update(cluster=t1 - t0, nnd=t2 - t1, label=t3 - t2)
        results[i] = FrameLabels(key=f.key, dufo=dufo, cluster=cl, dufocluster=dcl, nnd=nn, label=label)
        done += 1
        if bar is not None:
            bar.update(1)
        if on_frame is not None:
            on_frame(done, n)

    windows = plan_windows(n, config.window_frames)
    try:
        for win in windows:
            runner.segment_window(win, on_frame=finish)
    finally:
        if bar is not None:
            bar.close()
    t0 = time.perf_counter()
    if refine:
        results = _refine(scene, config, ground, results, pending)
    share = (time.perf_counter() - t0) / n
    for i in range(n):
        stages[i]["dufomap"] = float(runner.frame_seconds[i])
        stages[i]["label"] += share
    per_frame = [float(sum(s.values())) for s in stages]
    timings = {
        "per_frame": per_frame,
        "dufomap": float(sum(s["dufomap"] for s in stages)),
        "cluster": float(sum(s["cluster"] for s in stages)),
        "nnd": float(sum(s["nnd"] for s in stages)),
        "label": float(sum(s["label"] for s in stages)),
        "total": time.perf_counter() - t_start,
        "per_frame_stages": stages,
        "per_frame_hdbscan": hdbscan_s,
        "windows": len(windows),
        "origins": runner.origin_source,
    }
    return AutoLabels(scene_id=scene.scene_id, config=config,
                      frames=tuple(r for r in results if r is not None), timings_s=timings)


def _nnd_blind(config: AutoLabelConfig, d: np.ndarray, k: np.ndarray, tree, tau_blind: float,
               upper: float, ground: np.ndarray) -> np.ndarray:
    """The blind rule's NND (bool): ``d ≥ max(τ_b, κ · s)`` below the upper cut, ground False,
    where s is the other sweep's sampling gap at the matched point (distance to its
    ``blind_spacing_k``-th neighbour) and κ = ``blind_spacing_factor`` (0 = the fixed τ_b)."""
    out = (d >= tau_blind) & (d < upper) & ~ground
    if config.blind_spacing_factor > 0:
        idx = np.flatnonzero(out)
        gap = local_spacing(tree, k[idx], config.blind_spacing_k)
        out[idx[d[idx] < config.blind_spacing_factor * gap]] = False
    return out


def _refine(scene: Scene, config: AutoLabelConfig, ground: list[np.ndarray], results: list,
            pending: dict[int, tuple]) -> list:
    """The scene-level deviations from the reference (:mod:`.temporal`), in this order:

    1. the temporal cluster vote on the reference rule's labels (the votes come only from
       DUFOMap-backed decisions, so a blind-rule mistake is never spread through time);
    2. the blind rule's clusters added (:func:`_add_blind`);
    3. HDBSCAN noise points inherit their nearest clustered neighbour's label.
    """
    labels = [pending[i][0] for i in range(len(results))]
    clusters = [r.cluster for r in results]

    def vote(labels):
        if config.temporal_radius_m <= 0:
            return labels
        return temporal_vote(scene, ground, clusters, labels, [r.dufo for r in results],
                             [r.nnd for r in results], config)

    if not config.temporal_votes_blind:
        labels = vote(labels)
    if config.label_fn == "seflowpp_auto" and config.blind_nnd_ratio > 0:
        cand = [blind_clusters(r.cluster, pending[i][1], pending[i][2], max_seen=config.blind_max_seen,
                               ratio=config.blind_nnd_ratio, points=scene.frames[i].points,
                               max_range_m=config.blind_max_range_m)
                for i, r in enumerate(results)]
        cand = persistent_clusters(scene, ground, clusters, cand, config.blind_persist_m,
                                   config.blind_persist_fraction)
        for i, (r, m) in enumerate(zip(results, cand)):
            c = np.asarray(r.cluster).astype(np.int64)
            add = m[c] & (labels[i] == 0)
            labels[i] = labels[i].copy()
            labels[i][add] = shift_cluster_id(c[add])
    if config.temporal_votes_blind:
        labels = vote(labels)
    if config.noise_inherit_m > 0:
        labels = [inherit_noise(f.points, g, r.cluster, lab, config.noise_inherit_m)
                  for f, g, r, lab in zip(scene.frames, ground, results, labels)]
    return [replace(r, label=lab) for r, lab in zip(results, labels)]


def write_labeled_scene(scene: Scene, labels: AutoLabels, path: Union[str, os.PathLike]) -> Path:
    """Write ``scene`` (:func:`himo_lib.io.h5.write_scene`) plus each frame's ``dufo``, ``cluster``,
    ``dufocluster``, ``nnd`` and ``label`` datasets (dtypes of :data:`LABEL_DATASETS`), atomically:
    everything goes to ``<path>.tmp`` first, which is renamed onto ``path`` at the end.

    Attributes recorded: root ``autolabel_config`` (JSON of the config), ``autolabel_label_fn``,
    ``autolabel_preset``, ``autolabel_timings_s`` (JSON: stage totals, median per frame, windows,
    origin source); per frame group ``autolabel_cost_s`` (that frame's seconds). The file stays a
    plain OpenSceneFlow scene: :func:`~himo_lib.io.h5.read_scene` reads it (ignoring the labels)
    and its hostile-file check accepts it.

    Raises:
        InputError: the labels do not belong to the scene (frame keys or point counts differ).
    """
    from ..io.h5 import _h5py, write_scene

    if len(labels.frames) != len(scene.frames):
        raise InputError("labels", f"has {len(labels.frames)} frames for a scene of {len(scene.frames)}",
                         "label the scene you write")
    for f, fl in zip(scene.frames, labels.frames):
        if fl.key != f.key:
            raise InputError(f"labels[{fl.key}]", f"frame key differs from the scene's {f.key!r}",
                             "label the scene you write")
        for name, dtype in LABEL_DATASETS.items():
            arr = getattr(fl, name)
            if arr.shape != (f.num_points,) or arr.dtype != dtype:
                raise InputError(f"labels[{f.key}].{name}",
                                 f"has shape {arr.shape} dtype {arr.dtype}; expected ({f.num_points},) {dtype}",
                                 "label the scene you write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        write_scene(scene, tmp)  # itself writes <tmp>.tmp then renames onto tmp
        per_frame = labels.timings_s.get("per_frame") or [float("nan")] * len(scene)
        summary = {k: labels.timings_s[k] for k in ("dufomap", "cluster", "nnd", "label", "total",
                                                    "windows", "origins") if k in labels.timings_s}
        summary["per_frame_median"] = float(np.median(per_frame)) if per_frame else None
        h5py = _h5py()
        with h5py.File(tmp, "r+") as h:
            h.attrs["autolabel_config"] = labels.config.to_json()
            h.attrs["autolabel_preset"] = labels.config.name
            h.attrs["autolabel_label_fn"] = labels.config.label_fn
            h.attrs["autolabel_timings_s"] = json.dumps(summary, sort_keys=True)
            for fl, cost in zip(labels.frames, per_frame):
                g = h[fl.key]
                for name, arr in fl.arrays().items():
                    if name in g:
                        del g[name]
                    g.create_dataset(name, data=arr)
                g.attrs["autolabel_cost_s"] = float(cost)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
