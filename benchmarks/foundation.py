"""Foundation checks (prints markdown tables; the output is recorded in docs/RESULTS.md).

0. Simulated highway scenes of both rigs: the distortion baseline and the GT oracle.

1. Ground masks vs AV2's own ``is_ground_0`` labels: the map-based mask of the reader and the grid
   fit used for inputs without a mask.
2. Object flow derived from the tracked boxes vs AV2's ``flow_labels.feather``.
3. The 8.2 m/s car seen twice (track d5bc0f50…): CDE / MPE before and after ground-truth
   compensation, the separation of its two LiDAR copies, and a before/after plot.

4. The Ouster OS-1-128 scans: how far SE(3) de-skewing moves the raw points.

    python benchmarks/foundation.py [--data ../shared/data] [--plots out/foundation]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from himo_lib.geometry import pose_flow
from himo_lib.ground import ground_mask_grid
from himo_lib.io.av2 import read_av2_log
from himo_lib.metrics import alignment_shift, evaluate_scene, get_preset
from himo_lib.pipeline import undistort_scene
from himo_lib.plots import plot_result

LOG = "av2_sensor_test_logs/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
CAR = "d5bc0f50"


def prec_rec(pred: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    tp = float((pred & truth).sum())
    return tp / max(pred.sum(), 1), tp / max(truth.sum(), 1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    ap.add_argument("--plots", type=Path, default=Path("out/foundation"))
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--frames", type=int, default=5)
    args = ap.parse_args()
    simulated(args.seeds, args.frames)
    log_dir = args.data / LOG
    if not log_dir.is_dir():
        print(f"AV2 log not found at {log_dir}; pass --data", file=sys.stderr)
        return 2
    import pyarrow.feather as feather

    labels = feather.read_table(log_dir / "flow_labels.feather").to_pandas()
    scene = read_av2_log(log_dir)
    f = scene.frames[0]
    is_ground = labels["is_ground_0"].to_numpy()
    dynamic = labels["dynamic"].to_numpy()

    print("## Ground masks vs AV2 is_ground_0 (sweep 0)\n")
    print("| mask | precision | recall | precision ≤35 m | recall ≤35 m |\n|---|---|---|---|---|")
    near = np.hypot(f.points[:, 0], f.points[:, 1]) <= 35
    for name, m in (("reader (HD-map raster)", f.ground_mask), ("grid fit (no map)", ground_mask_grid(f.points))):
        p, r = prec_rec(m, is_ground)
        pn, rn = prec_rec(m & near, is_ground & near)
        print(f"| {name} | {p:.4f} | {r:.4f} | {pn:.4f} | {rn:.4f} |")

    print("\n## Box-derived flow vs flow_labels.feather (full flow incl. ego motion, sweep 0)\n")
    lab_flow = labels[["flow_tx_m", "flow_ty_m", "flow_tz_m"]].to_numpy(np.float64)
    diff = np.linalg.norm(f.gt.flow - lab_flow, axis=1)
    cat_ok = (f.gt.category[dynamic] == labels["classes"].to_numpy()[dynamic]).mean()
    print("| points | count | median ‖Δ‖ (m) | 95th pct (m) | max (m) |\n|---|---|---|---|---|")
    for name, sel in (("dynamic", dynamic), ("static", ~dynamic)):
        d = diff[sel]
        print(f"| {name} | {sel.sum()} | {np.median(d):.4f} | {np.percentile(d, 95):.4f} | {d.max():.4f} |")
    print(f"\ncategory agreement on dynamic points: {100 * cat_ok:.2f} %")

    print("\n## The 8.2 m/s car seen twice (track d5bc0f50…), ground-truth compensation\n")
    inst = 1 + next(i for i, u in enumerate(scene.attrs["track_uuids"]) if u.startswith(CAR))
    result = undistort_scene(scene, "gt")
    cfg = get_preset(None, scene)
    before = evaluate_scene(scene, cfg=cfg)
    after = evaluate_scene(scene, {r.key: r.comp_dis for r in result.frames}, cfg=cfg)
    sel = f.gt.instance_id == inst
    residual = (f.gt.flow - pose_flow(f.points, f.ego_next_T_ego))[sel]
    v = residual.mean(axis=0) / scene.sensor_period_s
    p, q = f.points[sel], result.frames[0].points_undistorted[sel]
    up, down = f.lidar_id[sel] == 1, f.lidar_id[sel] == 2
    sep_b = alignment_shift(p[up], p[down], v)
    sep_a = alignment_shift(q[up], q[down], v)
    sb = next(s for s in before.instances if s.frame == f.key and s.instance_id == inst)
    sa = next(s for s in after.instances if s.frame == f.key and s.instance_id == inst)
    print(f"speed {np.linalg.norm(v):.2f} m/s, {sel.sum()} points ({up.sum()} up-LiDAR at "
          f"{1e3 * f.lidar_dt_s[sel][up].min():.0f}-{1e3 * f.lidar_dt_s[sel][up].max():.0f} ms, {down.sum()} "
          f"down-LiDAR at {1e3 * f.lidar_dt_s[sel][down].min():.0f}-{1e3 * f.lidar_dt_s[sel][down].max():.0f} ms)\n")
    print("| | CDE (m) | MPE (m) | copy separation (m) |\n|---|---|---|---|")
    print(f"| before (ego-motion only) | {sb.cde:.3f} | {sb.mpe:.3f} | {sep_b:.2f} |")
    print(f"| after (HiMo, GT flow) | {sa.cde:.3f} | {sa.mpe:.3f} | {sep_a:.2f} |")
    print(f"\nwhole log, {cfg.name} preset: CDE {before.reference['Total']['cde']:.3f} → "
          f"{after.reference['Total']['cde']:.3f} m, MPE {before.reference['Total']['mpe']:.3f} → "
          f"{after.reference['Total']['mpe']:.3f} m ({before.reference['Total']['objects']} objects)")
    paths = plot_result(scene, result, args.plots, frames=[0])
    print(f"\nplots: {', '.join(str(x) for x in paths)}")
    ouster(args.data)
    return 0


def simulated(seeds: int, frames: int) -> None:
    import time

    from himo_lib.sim import simulate

    print(f"## Simulated highway scenes ({frames} frames, seeds 0..{seeds - 1}, highway preset)\n")
    print("| rig | seed | points/frame | sim s/frame | objects | CDE raw (m) | MPE raw (m) | CDE gt (m) | MPE gt (m) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for rig in ("av2", "truck"):
        for seed in range(seeds):
            t0 = time.perf_counter()
            sc = simulate(rig=rig, frames=frames, seed=seed)
            t_sim = (time.perf_counter() - t0) / frames
            res = undistort_scene(sc, "gt")
            raw = evaluate_scene(sc).reference["Total"]
            gt = evaluate_scene(sc, {r.key: r.comp_dis for r in res.frames}).reference["Total"]
            npts = int(np.median([fr.num_points for fr in sc.frames]))
            print(f"| {rig} | {seed} | {npts} | {t_sim:.2f} | {raw['objects']} | {raw['cde']:.3f} | "
                  f"{raw['mpe']:.3f} | {gt['cde']:.4f} | {gt['mpe']:.4f} |")
    print()


def ouster(data: Path) -> None:
    from himo_lib.io import load_scene

    src = data / "ouster_os1_128_3scans" / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"
    try:
        sc = load_scene(src)
    except Exception as exc:  # ouster-sdk missing: say so, the other checks still count
        print(f"\n(Ouster check skipped: {exc})")
        return
    from himo_lib.io import ouster_siblings
    from himo_lib.io.raw import read_ouster

    meta, _ = ouster_siblings(src)
    raw = read_ouster(src, meta_path=meta, poses_path=None)  # identity poses: no de-skew
    print("\n## Ouster OS-1-128: SE(3) de-skew of the raw scans (KITTI poses at scan middle)\n")
    print("| scan | points | lidar_dt span (s) | median shift (m) | 99th pct (m) | max ≤20 m (m) |")
    print("|---|---|---|---|---|---|")
    for k, (a, b) in enumerate(zip(raw.frames, sc.frames)):
        d = np.linalg.norm(a.points.astype(np.float64) - b.points, axis=1)
        near = np.linalg.norm(a.points, axis=1) <= 20
        print(f"| {k} | {a.num_points} | {float(a.lidar_dt_s.max() - a.lidar_dt_s.min()):.4f} | "
              f"{np.median(d):.3f} | {np.percentile(d, 99):.3f} | {d[near].max():.3f} |")


if __name__ == "__main__":
    sys.exit(main())
