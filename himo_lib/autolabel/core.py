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

Every array has one row per input point, in the input's order. The labels are deterministic: the
same scene and config give byte-identical arrays (DUFOMap's set operations do not depend on thread
timing, hdbscan runs with a fixed job count, the KD-tree is exact).

Ground: ``frame.ground_mask`` when the frame has one, else :func:`himo_lib.ground.ground_mask_grid`
on the ego-frame points (the reference runs linefit there).

Cost (measured on a shared 2-core VM, CPU seconds per frame, which contention does not inflate;
wall time was 1.5-2.5x that under load): simulated av2 rig (96k points, 70k non-ground) DUFOMap
0.66 s, ``cluster`` 8.4 s, ``dufocluster`` 1.8 s (24k DUFO points), NND 0.6 s; the real AV2 sweep
(99k points, 82k non-ground) DUFOMap 0.8 s, ``cluster`` 8.0 s, NND 0.4 s. HDBSCAN on all
non-ground points dominates, as in the reference (1.6 s per 85k-point frame on its desktop).
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Union

import numpy as np

from ..errors import InputError
from ..ground import ground_mask_grid
from ..types import Scene
from .cluster import cluster_labels, dufocluster_labels
from .config import AutoLabelConfig, get_autolabel_preset
from .dufo import DufoRunner, plan_windows
from .labels import seflow_auto, seflowpp_auto
from .nnd import nnd_labels, other_T_frame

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
    frame), ``windows`` (number of DUFOMap maps) and ``origins`` (where the sensor origins came
    from).
    """

    scene_id: str
    config: AutoLabelConfig
    frames: tuple[FrameLabels, ...]
    timings_s: dict = field(default_factory=dict)


def apply_label_fn(config: AutoLabelConfig, dufo: np.ndarray, cluster: np.ndarray,
                   dufocluster: np.ndarray, nnd: np.ndarray) -> np.ndarray:
    """``label`` of one frame with the configured label function."""
    if config.label_fn == "seflow_auto":
        return seflow_auto(dufo, dufocluster)
    return seflowpp_auto(dufo, cluster, nnd, tau1=config.tau1, tau2=config.tau2)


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
                    on_frame: Optional[Callable[[int, int], None]] = None) -> AutoLabels:
    """Auto-label every frame of ``scene`` as SeFlow++'s ``process.py`` does (see the module doc).

    Args:
        scene: at least two frames with their poses.
        config: an :class:`AutoLabelConfig`, a preset name, or None for
            :func:`get_autolabel_preset` ``(None, scene)``.
        progress: show a tqdm bar over frames.
        on_frame: called as ``on_frame(frames_done, frames_total)`` each time a frame's labels
            are complete (frames complete window by window, in order).

    Memory: DUFOMap holds the evidence of at most ``config.window_frames`` frames at a time (see
    :mod:`himo_lib.autolabel.dufo`); clustering and NND work on one frame (and its neighbour).

    Raises:
        InputError: fewer than two frames, or bad ``lidar_origins_m``.
        ConfigError: an unknown preset or label function.
    """
    t_start = time.perf_counter()
    if not isinstance(config, AutoLabelConfig):
        config = get_autolabel_preset(config, scene)
    _check_scene(scene)
    n = len(scene)
    ground = _ground(scene)
    runner = DufoRunner(scene, config, ground)
    tau, upper = config.nnd_thresholds(scene.sensor_period_s)
    stages = [dict(dufomap=0.0, cluster=0.0, nnd=0.0, label=0.0) for _ in range(n)]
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
        cl = cluster_labels(f.points, ground[i], config)
        dcl = dufocluster_labels(f.points, dufo, config)
        t1 = time.perf_counter()
        j, t = other_T_frame(scene.frames, i)
        nn = nnd_labels(f.points, scene.frames[j].points, t, tau=tau, upper=upper, ground=ground[i])
        t2 = time.perf_counter()
        label = apply_label_fn(config, dufo, cl, dcl, nn)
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
    for i in range(n):
        stages[i]["dufomap"] = float(runner.frame_seconds[i])
    per_frame = [float(sum(s.values())) for s in stages]
    timings = {
        "per_frame": per_frame,
        "dufomap": float(sum(s["dufomap"] for s in stages)),
        "cluster": float(sum(s["cluster"] for s in stages)),
        "nnd": float(sum(s["nnd"] for s in stages)),
        "label": float(sum(s["label"] for s in stages)),
        "total": time.perf_counter() - t_start,
        "per_frame_stages": stages,
        "windows": len(windows),
        "origins": runner.origin_source,
    }
    return AutoLabels(scene_id=scene.scene_id, config=config,
                      frames=tuple(r for r in results if r is not None), timings_s=timings)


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
