"""HiMo's evaluation: per-instance CDE and MPE, the reference aggregation, a per-object mean, and
the three-way scene-flow EPE (paper Sec. V-C Eqs. 6–7; reference-method.md §2.2–2.4, §7.1).

Per instance (an AV2 GT track of the CAR or OTHERS bucket, after the masks):

* ``MPE`` = mean over its points of ‖D_gt − D_est‖ (= ‖p'_gt − p'_est‖), metres.
* ``CDE`` = ½·(mean_a min_b ‖a − b‖ + mean_b min_a ‖b − a‖) between the GT-compensated points A
  and the estimate-compensated points B: **Euclidean, not squared**, the two directions averaged.
* D_gt uses the same formula as the estimate (:mod:`himo_lib.compensation`) with r_gt = flow − pose flow.

Masks: not ground; xy range ≤ 35 m; outside the ego box (strict); ``flow_is_valid`` on Scania-like
data only. Instances with < 10 points or mean GT speed below ``min_speed_mps`` are skipped.

Aggregation — **we follow the reference code, not the paper's Eqs. 6–7**. Read literally the
paper's equations divide a point-weighted mean by the number of clusters a second time, which no
published number matches; the leaderboard numbers come from the code's aggregation:

1. per (frame, bucket, velocity bin): point-weighted mean of the instances' values;
2. per (frame, bucket): unweighted nanmean over the velocity bins present, weight = the points of
   its instances;
3. per bucket: point-weighted mean over frames; "Total": point-weighted mean over all
   (frame, bucket) entries. "±" is the std over frames of the per-frame std across bins.

We also report ``per_object``: the plain point-weighted mean over all evaluated instances, which is
what a user usually means by "average error".
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Iterable, Mapping, Optional

import numpy as np
from scipy.spatial import cKDTree

from .categories import BUCKETS
from .compensation import correction_vectors
from .motion import next_T_cur, residual_from_full_flow
from .errors import ConfigError, InputError
from .types import Scene

__all__ = ["EvalConfig", "PRESETS", "get_preset", "InstanceScore", "chamfer_distance",
           "instance_scores", "aggregate_reference", "aggregate_per_object", "three_way_epe",
           "EvalReport", "evaluate_scene", "format_table", "alignment_shift"]

INF = float("inf")


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation masks and thresholds.

    Attributes:
        name: preset name, for reports.
        max_range_m: xy radius of evaluated points (a circle), metres.
        ego_box_min, ego_box_max: ego-vehicle box in the ego frame, metres; points strictly inside
            are removed.
        min_points: instances with fewer points are skipped.
        min_speed_mps: instances with lower mean GT speed are skipped.
        use_flow_is_valid: mask points whose GT flow is invalid (Scania: yes, AV2: no).
        velocity_bins_mps: bin edges on instance speed.
        target: what the estimate is scored against. ``"linear"`` (the reference's, the default):
            the GT flow through HiMo's linear form, ``p + r_gt/T·ΔT`` — exact for objects moving
            straight, and the target the paper's tables use. ``"exact"``: the scene's
            ``gt_undistorted`` (each surface point at the sweep's last firing time, from the exact
            rigid motion; the simulator writes it), which also scores turning objects correctly
            and is the target under which rotation-aware compensation can be judged.
    """

    name: str = "av2"
    max_range_m: float = 35.0
    ego_box_min: tuple[float, float, float] = (-1.5, -1.5, -2.0)
    ego_box_max: tuple[float, float, float] = (1.5, 1.5, 2.0)
    min_points: int = 10
    min_speed_mps: float = 3.0
    use_flow_is_valid: bool = False
    velocity_bins_mps: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0, INF)
    target: str = "linear"

    def with_(self, **kw) -> "EvalConfig":
        vals = asdict(self)
        vals.update({k: v for k, v in kw.items() if v is not None})
        return EvalConfig(**vals)


#: av2: the reference's AV2 ego box is in the up_lidar sensor frame; readers that keep the ego
#: frame record the sensor position so the box can be shifted (see :func:`get_preset`).
#: scania: the reference's Scania masks. highway: our simulated highway scenes (a truck-sized ego
#: box and the highway minimum speed of 1.5 m/s).
PRESETS: dict[str, EvalConfig] = {
    "av2": EvalConfig(),
    "scania": EvalConfig(name="scania", ego_box_min=(-9.5, -1.5, 0.0), ego_box_max=(5.0, 1.380002, 5.0),
                         min_speed_mps=1.5, use_flow_is_valid=True),
    "highway": EvalConfig(name="highway", ego_box_min=(-9.5, -1.5, 0.0), ego_box_max=(5.0, 1.380002, 5.0),
                          min_speed_mps=1.5, use_flow_is_valid=True),
}


def get_preset(name: Optional[str], scene: Optional[Scene] = None) -> EvalConfig:
    """The preset ``name``, or the scene's ``eval_preset`` attribute, else ``av2``."""
    if name is None and scene is not None:
        name = scene.attrs.get("eval_preset")
    name = name or "av2"
    if name not in PRESETS:
        raise ConfigError(f"unknown evaluation preset {name!r}; choose one of: {', '.join(PRESETS)}")
    cfg = PRESETS[name]
    offset = scene.attrs.get("ego_T_up_lidar_t") if scene is not None else None
    if name == "av2" and offset is not None:
        off = np.asarray(offset if not isinstance(offset, str) else eval_list(offset), dtype=float)
        cfg = cfg.with_(ego_box_min=tuple(np.add(cfg.ego_box_min, off)),
                        ego_box_max=tuple(np.add(cfg.ego_box_max, off)))
    return cfg


def eval_list(text: str) -> list[float]:
    """Parse a stored list attribute like ``"[1.35, 0.0, 1.9]"``."""
    return [float(x) for x in text.strip("[]() ").replace(",", " ").split()]


@dataclass(frozen=True)
class InstanceScore:
    """Scores of one evaluated instance in one frame (metres, m/s)."""

    frame: str
    instance_id: int
    bucket: str
    num_points: int
    speed_mps: float
    mean_range_m: float
    cde: float
    mpe: float


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """½·(mean NN distance a→b + mean NN distance b→a), Euclidean; NaN if either set is empty."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    d_ab, _ = cKDTree(b).query(a, k=1)
    d_ba, _ = cKDTree(a).query(b, k=1)
    return 0.5 * (float(d_ab.mean()) + float(d_ba.mean()))


def eval_mask(points: np.ndarray, ground: Optional[np.ndarray], valid: Optional[np.ndarray],
              cfg: EvalConfig) -> np.ndarray:
    """Points that enter the evaluation: not ground, within range, outside the ego box (strict)."""
    p = np.asarray(points, dtype=np.float64)
    m = np.hypot(p[:, 0], p[:, 1]) <= cfg.max_range_m
    lo, hi = np.asarray(cfg.ego_box_min), np.asarray(cfg.ego_box_max)
    m &= ~np.all((p > lo) & (p < hi), axis=1)
    if ground is not None:
        m &= ~ground
    if cfg.use_flow_is_valid and valid is not None:
        m &= valid
    return m


def _scored_frames(scene: Scene, estimates: Mapping[str, np.ndarray], name: str):
    """(frame, estimate, GT residual flow) of every frame with GT flow; the estimate (N, 3) float32
    is zero where ``estimates`` has none (the input as it is) and must match the frame's points."""
    for i, f in enumerate(scene.frames):
        if f.gt is None or f.gt.flow is None:
            continue
        est = estimates.get(f.key)
        est = np.zeros((f.num_points, 3), np.float32) if est is None else np.asarray(est, np.float32)
        if est.shape != (f.num_points, 3):
            raise InputError(f"{f.key}/{name}", f"has shape {est.shape} for {f.num_points} points",
                             "the result must come from the same scene")
        yield f, est, residual_from_full_flow(f, f.gt.flow, next_T_cur(scene, i))


def instance_scores(scene: Scene, comp_dis_est: Mapping[str, np.ndarray], cfg: EvalConfig) -> list[InstanceScore]:
    """Per-instance CDE / MPE for every frame of ``scene`` that has GT flow.

    ``comp_dis_est`` maps frame key → (N, 3) estimated correction D; a missing frame is scored as
    uncorrected (D = 0, the distortion baseline).
    """
    T = scene.sensor_period_s
    out: list[InstanceScore] = []
    for f, d_est, r_gt in _scored_frames(scene, comp_dis_est, "comp_dis"):
        gt = f.gt
        if cfg.target == "exact":
            if gt.undistorted is None:
                raise InputError(f"{f.key}/gt_undistorted", "is missing, and the 'exact' target needs it",
                                 "use the default 'linear' target, or a simulated scene")
            d_gt = np.asarray(gt.undistorted, np.float64) - f.points.astype(np.float64)
        elif cfg.target == "linear":
            d_gt = correction_vectors(r_gt, f.lidar_dt_s, T)
        else:
            raise ConfigError(f"target={cfg.target!r}: choose 'linear' or 'exact'")
        mask = eval_mask(f.points, f.ground_mask, gt.flow_is_valid, cfg)
        for bucket, cats in BUCKETS.items():
            in_bucket = mask & np.isin(gt.category, list(cats)) & (gt.instance_id != 0)
            for inst in np.unique(gt.instance_id[in_bucket]):
                sel = np.nonzero(in_bucket & (gt.instance_id == inst))[0]
                if sel.size < cfg.min_points:
                    continue
                speed = float(np.linalg.norm(r_gt[sel], axis=1).mean()) / T
                if speed < cfg.min_speed_mps:
                    continue
                p = f.points[sel].astype(np.float64)
                a = p + d_gt[sel]
                b = p + d_est[sel]
                out.append(InstanceScore(
                    frame=f.key, instance_id=int(inst), bucket=bucket, num_points=int(sel.size),
                    speed_mps=speed, mean_range_m=float(np.linalg.norm(p, axis=1).mean()),
                    cde=chamfer_distance(a, b), mpe=float(np.linalg.norm(a - b, axis=1).mean())))
    return out


def _bin_index(speed: float, edges: tuple[float, ...]) -> int:
    for k in range(len(edges) - 1):
        if edges[k] <= speed < edges[k + 1]:
            return k
    return len(edges) - 2


def _empty(entries_key: str) -> dict:
    return {"cde": None, "mpe": None, "cde_std": None, "mpe_std": None, entries_key: 0,
            "objects": 0, "points": 0}


def aggregate_reference(scores: Iterable[InstanceScore], cfg: EvalConfig = EvalConfig()) -> dict:
    """The reference's headline aggregation (module doc, steps 1–3); buckets CAR, OTHERS, Total.

    Each bucket holds ``cde``, ``mpe`` (metres, None when nothing was evaluated), ``cde_std`` /
    ``mpe_std`` (the reference's "±"), ``entries`` ((frame, bucket) pairs, the reference's
    "# Objs"), ``objects`` and ``points``.
    """
    scores = list(scores)
    # (frame, bucket) -> bin -> list of scores
    groups: dict[tuple[str, str], dict[int, list[InstanceScore]]] = {}
    for s in scores:
        groups.setdefault((s.frame, s.bucket), {}).setdefault(
            _bin_index(s.speed_mps, cfg.velocity_bins_mps), []).append(s)
    entries = []  # (bucket, weight, cde, mpe, cde_std_bins, mpe_std_bins, n_objects)
    for (frame, bucket), bins in groups.items():
        cde_bins, mpe_bins, weight, nobj = [], [], 0, 0
        for members in bins.values():
            w = np.array([m.num_points for m in members], float)
            cde_bins.append(float(np.average([m.cde for m in members], weights=w)))
            mpe_bins.append(float(np.average([m.mpe for m in members], weights=w)))
            weight += int(w.sum())
            nobj += len(members)
        entries.append((bucket, weight, float(np.nanmean(cde_bins)), float(np.nanmean(mpe_bins)),
                        float(np.std(cde_bins)), float(np.std(mpe_bins)), nobj))
    out = {}
    for bucket in [*BUCKETS, "Total"]:
        sel = [e for e in entries if bucket == "Total" or e[0] == bucket]
        if not sel:
            out[bucket] = _empty("entries")
            continue
        w = np.array([e[1] for e in sel], float)
        out[bucket] = {
            "cde": float(np.average([e[2] for e in sel], weights=w)),
            "mpe": float(np.average([e[3] for e in sel], weights=w)),
            "cde_std": float(np.std([e[4] for e in sel])),
            "mpe_std": float(np.std([e[5] for e in sel])),
            "entries": len(sel), "objects": int(sum(e[6] for e in sel)), "points": int(w.sum()),
        }
    return out


def aggregate_per_object(scores: Iterable[InstanceScore]) -> dict:
    """Point-weighted mean over all evaluated instances, per bucket and in total.

    ``cde_std``/``mpe_std`` are the point-weighted standard deviations across instances.
    """
    scores = list(scores)
    out = {}
    for bucket in [*BUCKETS, "Total"]:
        sel = [s for s in scores if bucket == "Total" or s.bucket == bucket]
        if not sel:
            out[bucket] = _empty("entries")
            continue
        w = np.array([s.num_points for s in sel], float)
        cde = np.array([s.cde for s in sel])
        mpe = np.array([s.mpe for s in sel])
        mc, mm = np.average(cde, weights=w), np.average(mpe, weights=w)
        out[bucket] = {
            "cde": float(mc), "mpe": float(mm),
            "cde_std": float(math.sqrt(np.average((cde - mc) ** 2, weights=w))),
            "mpe_std": float(math.sqrt(np.average((mpe - mm) ** 2, weights=w))),
            "entries": len({s.frame for s in sel}), "objects": len(sel), "points": int(w.sum()),
        }
    return out


def three_way_epe(scene: Scene, residual_est: Mapping[str, np.ndarray], cfg: EvalConfig) -> dict:
    """Three-way scene-flow EPE (reference-method.md §7.1), metres.

    Full flows (residual + pose flow) are compared on non-ground points within ``max_range_m``
    whose GT flow is valid. Dynamic = ‖GT residual‖ ≥ 0.5 m/s · T. BS = background static,
    FS = foreground (any category) static, FD = foreground dynamic. ``reference`` = plain mean of
    the per-frame values with an empty class counting 0 (the reference's, biased low);
    ``weighted`` = pooled over all points (the official AV2 way). ``three_way`` = mean(FD, FS, BS).
    Also the dynamic IoU of the estimate's dynamic mask, pooled.
    """
    T = scene.sensor_period_s
    thr = 0.5 * T
    per_frame = []
    pooled = {k: [0.0, 0] for k in ("FD", "FS", "BS")}
    tp = fp = fn = 0
    for f, r_est, r_gt in _scored_frames(scene, residual_est, "flow_est"):
        gt = f.gt
        p = f.points
        m = np.hypot(p[:, 0], p[:, 1]) <= cfg.max_range_m
        if f.ground_mask is not None:
            m &= ~f.ground_mask
        m &= gt.flow_is_valid
        # full flows share the same pose flow, so the full-flow error equals the residual error
        err = np.linalg.norm(np.asarray(r_est, np.float64) - r_gt, axis=1)
        dyn = np.linalg.norm(r_gt, axis=1) >= thr
        dyn_est = np.linalg.norm(r_est, axis=1) >= thr
        fg = gt.category > 0
        classes = {"FD": m & fg & dyn, "FS": m & fg & ~dyn, "BS": m & ~fg & ~dyn}
        row = {}
        for k, sel in classes.items():
            row[k] = float(err[sel].mean()) if sel.any() else 0.0
            pooled[k][0] += float(err[sel].sum())
            pooled[k][1] += int(sel.sum())
        per_frame.append(row)
        tp += int((m & dyn & dyn_est).sum())
        fp += int((m & ~dyn & dyn_est).sum())
        fn += int((m & dyn & ~dyn_est).sum())
    if not per_frame:
        return {"frames": 0}
    ref = {k: float(np.mean([r[k] for r in per_frame])) for k in ("FD", "FS", "BS")}
    ref["three_way"] = float(np.mean([ref["FD"], ref["FS"], ref["BS"]]))
    wtd = {k: (v[0] / v[1] if v[1] else None) for k, v in pooled.items()}
    present = [v for v in wtd.values() if v is not None]
    wtd["three_way"] = float(np.mean(present)) if present else None
    return {"frames": len(per_frame), "reference": ref, "weighted": wtd,
            "points": {k: v[1] for k, v in pooled.items()},
            "dynamic_iou": (tp / (tp + fp + fn)) if (tp + fp + fn) else None}


@dataclass
class EvalReport:
    """Everything ``himo eval`` prints; ``to_json()`` is its JSON form."""

    config: EvalConfig
    reference: dict
    per_object: dict
    epe: dict
    instances: list[InstanceScore] = field(default_factory=list)
    label: str = ""

    def to_json(self, *, with_instances: bool = False) -> dict:
        out = {"label": self.label, "preset": self.config.name, "config": asdict(self.config),
               "reference": self.reference, "per_object": self.per_object, "epe": self.epe}
        out["config"]["velocity_bins_mps"] = [None if math.isinf(x) else x
                                              for x in self.config.velocity_bins_mps]
        if with_instances:
            out["instances"] = [asdict(s) for s in self.instances]
        return out


def evaluate_scene(scene: Scene, comp_dis_est: Optional[Mapping[str, np.ndarray]] = None,
                   residual_est: Optional[Mapping[str, np.ndarray]] = None, *,
                   cfg: Optional[EvalConfig] = None, label: str = "") -> EvalReport:
    """Score a scene: with no estimate, the input as it is (the distortion baseline)."""
    if not any(f.gt is not None and f.gt.flow is not None for f in scene.frames):
        raise InputError("flow", "the scene has no ground-truth flow to evaluate against",
                         "evaluate a scene with GT (simulated, or AV2 with annotations)")
    cfg = cfg or get_preset(None, scene)
    scores = instance_scores(scene, comp_dis_est or {}, cfg)
    return EvalReport(config=cfg, reference=aggregate_reference(scores, cfg),
                      per_object=aggregate_per_object(scores),
                      epe=three_way_epe(scene, residual_est or {}, cfg), instances=scores, label=label)


def _fmt(v: Optional[float], std: Optional[float] = None) -> str:
    if v is None:
        return "   -   "
    return f"{v:.3f}" + (f" ± {std:.2f}" if std is not None else "")


def format_table(reports: list[EvalReport], aggregation: str = "reference") -> str:
    """The paper's table (Tables I/II layout): CDE and MPE for Total, CAR, OTHERS, one row per report.

    A reduction versus the first row is shown in brackets, as the paper's blue numbers.
    """
    w = max([30] + [len(r.label) + 1 for r in reports])
    head = (f"{'':<{w}}| {'CDE (m)':^43} | {'MPE (m)':^43}\n"
            f"{'':<{w}}| {'Total':<13}{'CAR':<15}{'OTHERS':<15} | {'Total':<13}{'CAR':<15}{'OTHERS':<15}")
    lines = [head, "-" * len(head.splitlines()[1])]
    base = getattr(reports[0], aggregation) if reports else None
    for rep in reports:
        agg = getattr(rep, aggregation)
        cells = []
        for metric in ("cde", "mpe"):
            tot = agg["Total"][metric]
            red = ""
            if rep is not reports[0] and base and base["Total"][metric] and tot is not None:
                red = f" ↓{100 * (1 - tot / base['Total'][metric]):.0f}%"
            car, oth = agg["CAR"], agg["OTHERS"]
            cells.append(f"{_fmt(tot) + red:<13}{_fmt(car[metric], car[metric + '_std']):<15}"
                         f"{_fmt(oth[metric], oth[metric + '_std']):<15}")
        lines.append(f"{rep.label:<{w}}| {cells[0]} | {cells[1]}")
    if reports:
        r = getattr(reports[0], aggregation)
        lines.append(f"({aggregation} aggregation, preset {reports[0].config.name}; evaluated: "
                     f"CAR {r['CAR']['objects']} objects, OTHERS {r['OTHERS']['objects']} objects, "
                     f"{r['Total']['points']} points)")
    return "\n".join(lines)


def alignment_shift(a: np.ndarray, b: np.ndarray, direction: np.ndarray, *, max_shift_m: float = 1.0,
                    step_m: float = 0.01) -> float:
    """The shift s along ``direction`` that best registers cloud ``b`` onto ``a`` (mean NN distance).

    Measures how far apart two copies of one object are (e.g. the points of two LiDARs that saw it
    at different times): about v·Δt before compensation, about 0 after. Plain centroid differences
    do not measure this, because the copies cover different parts of the object.
    """
    u = np.asarray(direction, dtype=np.float64)
    u = u / np.linalg.norm(u)
    tree = cKDTree(np.asarray(a, dtype=np.float64))
    b = np.asarray(b, dtype=np.float64)
    shifts = np.arange(-max_shift_m, max_shift_m + step_m / 2, step_m)
    cost = [tree.query(b + s * u)[0].mean() for s in shifts]
    return float(shifts[int(np.argmin(cost))])
