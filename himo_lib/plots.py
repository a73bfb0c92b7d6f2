"""Bird's-eye before/after plots of moving objects, coloured by LiDAR (paper Fig. 2 / Fig. 6 style).

Moving objects are the GT instances moving faster than ``min_speed_mps`` when the scene has GT,
otherwise connected groups of points the estimator flagged dynamic (``dynamic_est``, or
‖flow_est‖ ≥ 0.5 m/s · T where the file has no mask).

Per frame two PNGs: ``<key>_bev.png`` (the scene within 40 m, before | after) and
``<key>_objects.png`` (the fastest objects zoomed, before above after). Each object panel names the
object (GT instance id and class, or the estimate's cluster number and "no GT"), its speed and, with
GT, its Chamfer distance error (CDE) before → after HiMo. The CDE is
:func:`himo_lib.metrics.chamfer_distance` against the evaluation's default ``linear`` target
(``p + r_gt/T·ΔT``, as :func:`himo_lib.metrics.instance_scores`), over all the object's plotted
points: ``himo eval`` additionally drops points outside its range/ego box and objects outside its
CAR/OTHERS classes, so its per-object numbers can differ slightly or be absent.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from .categories import CATEGORIES
from .compensation import correction_vectors
from .ground import ensure_ground_mask
from .metrics import chamfer_distance
from .motion import next_T_cur, residual_from_full_flow
from .types import Scene, SceneResult
from .views import dynamic_est, lidar_hex, lidar_names, scene_label, select_frames

__all__ = ["moving_objects", "object_summaries", "ObjectSummary", "plot_result"]

log = logging.getLogger(__name__)

#: Half-width of the bird's-eye overview, metres.
BEV_RANGE_M = 40.0


def moving_objects(scene: Scene, index: int, dynamic: Optional[np.ndarray] = None, *,
                   min_speed_mps: float = 1.5, min_points: int = 10,
                   max_range_m: float = BEV_RANGE_M) -> list[np.ndarray]:
    """Point indices (int arrays) of each moving object of frame ``index``, fastest (GT) or
    largest (estimate) first; ground points and points beyond ``max_range_m`` (xy) are left out."""
    f = scene.frames[index]
    ground = ensure_ground_mask(f)  # fitted when the file has none (raw Ouster scans)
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
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components
        from scipy.spatial import cKDTree

        idx = np.nonzero(near & dynamic)[0]
        if idx.size:
            # link points closer than ~0.5 m: cluster the occupied 0.25 m cells (far fewer than the
            # points of a dense object, whose point pairs would number millions), then map back
            cell = 0.25
            cells, inv = np.unique(np.floor(f.points[idx] / cell).astype(np.int64), axis=0,
                                   return_inverse=True)
            inv = inv.reshape(-1)
            pairs = cKDTree((cells + 0.5) * cell).query_pairs(0.5 + 1e-6, output_type="ndarray")
            g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(cells),) * 2)
            _, cell_labels = connected_components(g, directed=False)
            labels = cell_labels[inv]
            for lab in np.unique(labels):
                sel = idx[labels == lab]
                if sel.size >= min_points:
                    objs.append((float(sel.size), sel))
    objs.sort(key=lambda t: -t[0])
    return [sel for _, sel in objs]


@dataclass(frozen=True)
class ObjectSummary:
    """What an object panel says about one object.

    Attributes:
        points: (M,) int64 point indices of the object in its frame.
        label: ``"id 12"`` (GT instance id) or ``"cluster 3"`` (estimate, no GT).
        category: GT class name (``"REGULAR_VEHICLE"``) or ``"no GT"``.
        speed_mps: mean speed of the object's points, m/s: GT residual flow / T with GT, else the
            estimated residual flow ``flow_est`` / T.
        speed_source: ``"GT"`` or ``"est."``.
        cde_before_m / cde_after_m: CDE (metres) of the input and of HiMo's output against the
            linear GT target; None without GT.
    """

    points: np.ndarray
    label: str
    category: str
    speed_mps: float
    speed_source: str
    cde_before_m: Optional[float]
    cde_after_m: Optional[float]


def object_summaries(scene: Scene, result: SceneResult, index: int,
                     objects: list[np.ndarray]) -> list[ObjectSummary]:
    """Id, class, speed and CDE before → after of each object (point index array) of frame ``index``."""
    f, r = scene.frames[index], result.frames[index]
    T = scene.sensor_period_s
    out: list[ObjectSummary] = []
    has_gt = f.gt is not None and f.gt.flow is not None
    if has_gt:
        r_gt = residual_from_full_flow(f, f.gt.flow, next_T_cur(scene, index))
        d_gt = correction_vectors(r_gt, f.lidar_dt_s, T)
    for k, sel in enumerate(objects):
        sel = np.asarray(sel, np.int64)
        if has_gt:
            inst = np.bincount(f.gt.instance_id[sel].clip(0)).argmax()
            cat = np.bincount(f.gt.category[sel]).argmax()
            p = f.points[sel].astype(np.float64)
            target = p + d_gt[sel]
            out.append(ObjectSummary(
                points=sel, label=f"id {int(inst)}", category=CATEGORIES[int(cat)] if cat < len(CATEGORIES) else str(cat),
                speed_mps=float(np.linalg.norm(r_gt[sel], axis=1).mean()) / T, speed_source="GT",
                cde_before_m=chamfer_distance(target, p),
                cde_after_m=chamfer_distance(target, r.points_undistorted[sel].astype(np.float64))))
        else:
            out.append(ObjectSummary(
                points=sel, label=f"cluster {k + 1}", category="no GT",
                speed_mps=float(np.linalg.norm(r.flow_est[sel], axis=1).mean()) / T,
                speed_source="est.", cde_before_m=None, cde_after_m=None))
    return out


def _scatter(ax, pts: np.ndarray, lidar_id: np.ndarray, names: dict[int, str], size: float = 2.0) -> None:
    for lid in np.unique(lidar_id):
        m = lidar_id == lid
        ax.scatter(pts[m, 0], pts[m, 1], s=size, c=lidar_hex(int(lid)),
                   label=f"{names.get(int(lid), f'LiDAR {int(lid)}')} LiDAR", linewidths=0)


def _limits(*clouds: np.ndarray, margin: float, min_half: float = 0.0) -> tuple[tuple[float, float], tuple[float, float]]:
    """Equal-aspect square xy limits containing every cloud (each (M, 2+)), with a margin."""
    xy = np.concatenate([c[:, :2] for c in clouds if len(c)]) if any(len(c) for c in clouds) \
        else np.zeros((1, 2))
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    c = (lo + hi) / 2
    half = max(float((hi - lo).max()) / 2 + margin, min_half)
    return (c[0] - half, c[0] + half), (c[1] - half, c[1] + half)


def _lidar_legend(fig, ids, names, **kw) -> None:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], marker="o", ls="", color=lidar_hex(int(i)),
                      label=f"{names.get(int(i), f'LiDAR {int(i)}')} LiDAR") for i in ids]
    handles.append(Line2D([], [], marker="o", ls="", color="0.75", label="static / other"))
    fig.legend(handles=handles, ncol=len(handles), fontsize=8, frameon=False, **kw)


def plot_result(scene: Scene, result: SceneResult, out_dir: str | Path, *,
                frames: Optional[list[int]] = None, max_objects: int = 6) -> list[Path]:
    """Write, per frame, ``<key>_bev.png`` (scene overview, before | after) and
    ``<key>_objects.png`` (the fastest objects zoomed, before above after; only when the frame
    has moving objects). Returns the paths in write order.

    Args:
        frames: frame indices (negative ones count from the end); default every frame.
        max_objects: at most this many object panels.
    Raises:
        InputError: a frame index out of range.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    idxs = list(range(len(scene))) if frames is None else \
        select_frames(None, len(scene), extra=frames, field="frames")
    out.mkdir(parents=True, exist_ok=True)
    names = lidar_names(scene)
    written: list[Path] = []
    for i in idxs:
        f, r = scene.frames[i], result.frames[i]
        objs = moving_objects(scene, i, dynamic_est(result, i))[:max_objects]
        info = object_summaries(scene, result, i, objs)
        has_gt = f.gt is not None and f.gt.flow is not None
        ground = ensure_ground_mask(f)
        near = np.hypot(f.points[:, 0], f.points[:, 1]) <= BEV_RANGE_M
        bg = np.nonzero(near & ~ground)[0][::3]
        moving = np.concatenate(objs) if objs else np.zeros(0, np.int64)
        after = r.points_undistorted
        stamp = f"{scene_label(scene)} · frame {i} (key {f.key}) · {result.estimator}"

        # ---- overview: both panels share limits that contain both clouds
        fig, axes = plt.subplots(1, 2, figsize=(13, 6.8), sharex=True, sharey=True, layout="constrained")
        xlim, ylim = _limits(f.points[bg], after[bg], f.points[moving], after[moving], margin=1.0)
        for ax, pts, title in ((axes[0], f.points, "before: ego-motion compensated only"),
                               (axes[1], after, f"after HiMo ({result.estimator})")):
            ax.scatter(pts[bg, 0], pts[bg, 1], s=0.3, c="0.75", linewidths=0)
            _scatter(ax, pts[moving], f.lidar_id[moving], names, size=1.5)
            ax.set_title(title, fontsize=10)
            ax.set_aspect("equal")
            ax.set_xlim(*xlim)
            ax.set_ylim(*ylim)
            ax.set_xlabel("x (m, ego frame, forward)")
            ax.grid(alpha=0.2)
        axes[0].set_ylabel("y (m, ego frame, left)")
        for s in info[:9]:
            c = f.points[s.points, :2].mean(axis=0)
            axes[0].annotate(s.label, c, fontsize=7, xytext=(4, 4), textcoords="offset points")
        what = "GT moving objects" if has_gt else "estimated dynamic clusters (no GT)"
        fig.suptitle(f"{stamp}\n{len(objs)} {what} coloured by LiDAR; static points grey (every 3rd, "
                     f"non-ground, ≤ {BEV_RANGE_M:g} m)", fontsize=10)
        _lidar_legend(fig, np.unique(f.lidar_id), names, loc="outside lower center")
        p = out / f"{f.key}_bev.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        written.append(p)

        if not objs:
            continue
        # ---- zoomed objects: one column per object, before above after, limits contain both clouds
        n = len(objs)
        # fixed margins, not the constrained layout: with equal-aspect panels it let the top row's
        # tick labels run into the bottom row's titles
        fig, axes = plt.subplots(2, n, figsize=(max(3.0 * n, 6.0), 7.4), squeeze=False)
        fig.subplots_adjust(left=0.7 / max(3.0 * n, 6.0), right=0.99, top=0.85, bottom=0.13,
                            wspace=0.3, hspace=0.42)
        for k, s in enumerate(info):
            sel = s.points
            xlim, ylim = _limits(f.points[sel], after[sel], margin=0.7, min_half=2.5)
            cde = "" if s.cde_before_m is None else \
                f"CDE {s.cde_before_m:.3f} → {s.cde_after_m:.3f} m"
            for row, pts, name in ((0, f.points, "before"), (1, after, "after")):
                ax = axes[row][k]
                _scatter(ax, pts[sel], f.lidar_id[sel], names, size=3.0)
                ax.set_xlim(*xlim)
                ax.set_ylim(*ylim)
                ax.set_aspect("equal")  # square limits in a near-square cell
                ax.tick_params(labelsize=7)
                ax.grid(alpha=0.2)
                if row == 1:
                    ax.set_xlabel("x (m, ego frame)", fontsize=8)
                if k == 0:
                    ax.set_ylabel(f"{name}\ny (m)", fontsize=9)
            axes[0][k].set_title(f"{s.label} · {s.category}\n{s.speed_mps:.1f} m/s ({s.speed_source}) · "
                                 f"{sel.size} pts", fontsize=8)
            axes[1][k].set_title(cde if cde else "no GT: no CDE", fontsize=8)
        head = ("fastest GT moving objects" if has_gt else "largest estimated dynamic clusters (no GT)")
        tail = "; CDE = Chamfer distance to the GT-undistorted object" if has_gt else ""
        fig.suptitle(f"{stamp}\n{head}: before (top) / after HiMo (bottom){tail}", fontsize=9)
        _lidar_legend(fig, np.unique(f.lidar_id[moving]), names, loc="lower center")
        p = out / f"{f.key}_objects.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        written.append(p)
    return written
