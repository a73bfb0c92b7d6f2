"""Bird's-eye before/after plots of moving objects, coloured by LiDAR id (paper Fig. 2 / Fig. 6 style).

Moving objects are the GT instances moving faster than ``min_speed_mps`` when the scene has GT,
otherwise connected groups of points the estimator flagged dynamic.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import numpy as np

from .motion import next_T_cur, residual_from_full_flow
from .types import Scene, SceneResult

__all__ = ["moving_objects", "plot_result"]

log = logging.getLogger(__name__)

_COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf"]


def moving_objects(scene: Scene, index: int, dynamic: Optional[np.ndarray] = None, *,
                   min_speed_mps: float = 1.5, min_points: int = 10,
                   max_range_m: float = 40.0) -> list[np.ndarray]:
    """Point indices of each moving object of frame ``index``, fastest first."""
    f = scene.frames[index]
    ground = f.ground_mask if f.ground_mask is not None else np.zeros(f.num_points, bool)
    near = (np.hypot(f.points[:, 0], f.points[:, 1]) <= max_range_m) & ~ground
    objs: list[tuple[float, np.ndarray]] = []
    if f.gt is not None and f.gt.flow is not None:
        r = residual_from_full_flow(f, f.gt.flow, next_T_cur(scene, index))
        speed = np.linalg.norm(r, axis=1) / scene.sensor_period_s
        for inst in np.unique(f.gt.instance_id[near & (f.gt.instance_id > 0)]):
            sel = np.nonzero(near & (f.gt.instance_id == inst))[0]
            v = float(speed[sel].mean())
            if sel.size >= min_points and v >= min_speed_mps:
                objs.append((v, sel))
    elif dynamic is not None:
        from scipy.sparse.csgraph import connected_components
        from scipy.spatial import cKDTree

        idx = np.nonzero(near & dynamic)[0]
        if idx.size:
            pairs = cKDTree(f.points[idx]).query_pairs(0.5, output_type="ndarray")
            from scipy.sparse import coo_matrix

            g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(idx.size, idx.size))
            _, labels = connected_components(g, directed=False)
            for lab in np.unique(labels):
                sel = idx[labels == lab]
                if sel.size >= min_points:
                    objs.append((float(sel.size), sel))
    objs.sort(key=lambda t: -t[0])
    return [sel for _, sel in objs]


def _scatter(ax, pts, lidar_id, size=2.0):
    for k, lid in enumerate(np.unique(lidar_id)):
        m = lidar_id == lid
        ax.scatter(pts[m, 0], pts[m, 1], s=size, c=_COLOURS[int(lid) % len(_COLOURS)],
                   label=f"LiDAR {int(lid)}", linewidths=0)


def plot_result(scene: Scene, result: SceneResult, out_dir: str | Path, *,
                frames: Optional[list[int]] = None, max_objects: int = 6) -> list[Path]:
    """Write, per frame, ``<key>_bev.png`` (scene overview, before | after) and
    ``<key>_objects.png`` (the fastest objects zoomed, before above after). Returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    idxs = frames if frames is not None else range(len(scene))
    for i in idxs:
        f, r = scene.frames[i], result.frames[i]
        objs = moving_objects(scene, i, r.dynamic)[:max_objects]
        ground = f.ground_mask if f.ground_mask is not None else np.zeros(f.num_points, bool)
        near = np.hypot(f.points[:, 0], f.points[:, 1]) <= 40.0
        bg = np.nonzero(near & ~ground)[0][::3]
        moving = np.concatenate(objs) if objs else np.zeros(0, int)

        fig, axes = plt.subplots(1, 2, figsize=(14, 7), sharex=True, sharey=True)
        for ax, pts, title in ((axes[0], f.points, "before (ego-motion compensated only)"),
                               (axes[1], r.points_undistorted, f"after HiMo ({result.estimator})")):
            ax.scatter(pts[bg, 0], pts[bg, 1], s=0.3, c="0.75", linewidths=0)
            _scatter(ax, pts[moving], f.lidar_id[moving], size=1.5)
            ax.set_title(title)
            ax.set_aspect("equal")
            ax.set_xlabel("x (m, ego frame)")
        axes[0].set_ylabel("y (m)")
        axes[0].set_xlim(-40, 40)
        axes[0].set_ylim(-40, 40)
        if moving.size:
            axes[1].legend(loc="upper right", markerscale=5)
        fig.suptitle(f"{scene.scene_id} frame {f.key}: moving objects coloured by LiDAR")
        fig.tight_layout()
        p = out / f"{f.key}_bev.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

        if objs:
            fig, axes = plt.subplots(2, len(objs), figsize=(3.2 * len(objs), 6.4), squeeze=False)
            for k, sel in enumerate(objs):
                c = f.points[sel, :2].mean(axis=0)
                ext = max(3.0, float(np.abs(f.points[sel, :2] - c).max()) + 1.0)
                for row, pts, name in ((0, f.points, "before"), (1, r.points_undistorted, "after")):
                    ax = axes[row][k]
                    _scatter(ax, pts[sel], f.lidar_id[sel], size=3.0)
                    ax.set_xlim(c[0] - ext, c[0] + ext)
                    ax.set_ylim(c[1] - ext, c[1] + ext)
                    ax.set_aspect("equal")
                    ax.set_title(f"{name}, {sel.size} pts", fontsize=9)
                    ax.tick_params(labelsize=7)
            from matplotlib.lines import Line2D

            ids = np.unique(f.lidar_id[np.concatenate(objs)])
            handles = [Line2D([], [], marker="o", ls="", color=_COLOURS[int(i) % len(_COLOURS)],
                              label=f"LiDAR {int(i)}") for i in ids]
            fig.legend(handles=handles, loc="lower center", ncol=len(ids), fontsize=8)
            fig.suptitle(f"{scene.scene_id} frame {f.key}: fastest moving objects, before (top) / after (bottom)")
            fig.tight_layout(rect=(0, 0.05, 1, 1))
            p = out / f"{f.key}_objects.png"
            fig.savefig(p, dpi=110)
            plt.close(fig)
            written.append(p)
    return written
