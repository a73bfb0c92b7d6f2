"""`rigid` by range: where its object motions help and where they hurt, beyond the metrics' 35 m.

CDE and MPE (reference-method.md §2.2) only look at points within 35 m of the sensor, so a change
of ``rigid``'s far field (``max_range_m``) is invisible to them. This benchmark scores every point
of simulated scenes against the simulator's true residual flow, per range band (xy distance):

- *moving* points: true residual speed above ``min_speed_mps`` (1 m/s);
- TP / FP / FN: points the estimator moved that truly move / are static / truly moving points it
  left static;
- EPE: mean |estimated − true residual flow| over all non-ground points of the band (cm), what the
  undistortion inherits (D = V·ΔT is this error scaled by ΔT/T ≤ 1);
- search share: the fraction of the frames' cluster-search time spent on clusters whose centre
  lies in the band.

Each option set (``--variants``, ``;``-separated, ``default`` = as shipped) runs the same scenes in
one process, frames in order, one core, ground withheld (the estimator fits its own); frame 0 has
no motion prior and counts like the others.

    python benchmarks/far_field.py [--seeds 0,1,2] [--frames 5] [--variants "default;max_range_m=70"]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

if hasattr(os, "sched_setaffinity"):  # one core, before numpy / numba start threads
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from himo_lib.compensation import next_T_cur, residual_from_full_flow  # noqa: E402
from himo_lib.estimators import build_estimator, window  # noqa: E402
from himo_lib.estimators import rigid as R  # noqa: E402
from himo_lib.estimators.options import parse_options  # noqa: E402
from himo_lib.ground import height_above_ground  # noqa: E402
from himo_lib.sim import simulate  # noqa: E402
from himo_lib.types import Scene  # noqa: E402

AV2_LOG = "av2_sensor_test_logs/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
BANDS = ((0, 35), (35, 50), (50, 60), (60, 70), (70, 80), (80, 1e9))


def band_of(r: np.ndarray) -> np.ndarray:
    out = np.full(r.shape, -1)
    for k, (lo, hi) in enumerate(BANDS):
        out[(r >= lo) & (r < hi)] = k
    return out


def run(scene: Scene, options: dict, acc: dict) -> list[float]:
    """Estimate every frame; add per-band counts to ``acc``; returns the seconds of each frame."""
    est = build_estimator("rigid", threads=1, **options)
    search_t = np.zeros(len(BANDS))
    orig = R.RigidFlowEstimator._cluster_velocity

    def timed(self, a, ta, *args, **kw):  # the search time by the cluster's range band
        t0 = time.perf_counter()
        try:
            return orig(self, a, ta, *args, **kw)
        finally:
            b = band_of(np.array([np.hypot(*a[:, :2].mean(axis=0))]))[0]
            search_t[b] += time.perf_counter() - t0

    R.RigidFlowEstimator._cluster_velocity = timed
    times = []
    try:
        for i, f in enumerate(scene.frames):
            t0 = time.perf_counter()
            fe = est.estimate(window(scene, i, est.neighbour_stride(scene.sensor_period_s)))
            times.append(time.perf_counter() - t0)
            if f.gt is None or f.gt.flow is None:
                continue
            true = residual_from_full_flow(f, f.gt.flow, next_T_cur(scene, i)).astype(np.float64)
            moving = np.linalg.norm(true[:, :2], axis=1) / scene.sensor_period_s > est.cfg.min_speed_mps
            if f.ground_mask is not None:  # (the real log: its map's ground, which the estimator uses)
                keep = ~f.ground_mask & f.gt.flow_is_valid
            else:  # the estimator's own ground fit
                keep = (height_above_ground(f.points) >= R.GROUND_HEIGHT_M) & f.gt.flow_is_valid
            b = band_of(np.hypot(f.points[:, 0], f.points[:, 1]))
            err = np.linalg.norm(fe.residual_flow.astype(np.float64) - true, axis=1)
            for k in range(len(BANDS)):
                m = keep & (b == k)
                acc["points"][k] += int(m.sum())
                acc["moving"][k] += int((m & moving).sum())
                acc["tp"][k] += int((m & moving & fe.dynamic).sum())
                acc["fp"][k] += int((m & ~moving & fe.dynamic).sum())
                acc["fn"][k] += int((m & moving & ~fe.dynamic).sum())
                acc["err"][k] += float(err[m].sum())
    finally:
        R.RigidFlowEstimator._cluster_velocity = orig
    acc["search"] += search_t
    return times


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--cases", default="highway:av2,highway:truck,urban:av2,urban:truck")
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data",
                    help="where the real AV2 log is (scored too when present: its labelled sweep)")
    ap.add_argument("--variants", default="default;max_range_m=70",
                    help="';'-separated option sets of `rigid` (key=value,...; 'default' = as shipped)")
    args = ap.parse_args()
    variants = []
    for spec in args.variants.split(";"):
        spec = spec.strip()
        opts = {} if spec in ("", "default") else parse_options("rigid", [kv for kv in spec.split(",") if kv])
        variants.append((spec or "default", opts))
    scenes = []
    for case in args.cases.split(","):
        scen, rig = case.split(":")
        for seed in (int(s) for s in args.seeds.split(",")):
            sc = simulate(rig, frames=args.frames, seed=seed, scenario=scen)
            scenes.append(Scene(frames=tuple(f.with_(ground_mask=None) for f in sc.frames),
                                sensor_period_s=sc.sensor_period_s, scene_id=sc.scene_id, attrs=sc.attrs))
    sets = {"sim": scenes}
    log = args.data / AV2_LOG
    if log.is_dir():
        from himo_lib.io.av2 import read_av2_log

        sets["real AV2"] = [read_av2_log(log)]
    else:
        print(f"no real AV2 log at {log}: simulated scenes only", file=sys.stderr)
    results = {}
    for name, opts in variants:
        for data, group in sets.items():
            acc = {key: np.zeros(len(BANDS)) for key in ("points", "moving", "tp", "fp", "fn", "err", "search")}
            secs = [t for sc in group for t in run(sc, opts, acc)]
            results[(name, data)] = (acc, float(np.median(secs)))
        print(f"done: {name}", file=sys.stderr, flush=True)
    print(f"`rigid` by range band; {args.cases}, seeds {args.seeds}, {args.frames} frames each, ground withheld, "
          f"one core, threads=1; {platform.machine()}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}\n")
    print("| variant | data | band m | points | truly moving | moved right (TP) | moved wrong (FP) | missed (FN) | "
          "precision | EPE cm | search share |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for (name, data), (acc, secs) in results.items():
        share = acc["search"] / max(acc["search"].sum(), 1e-12)
        for k, (lo, hi) in enumerate(BANDS):
            if not acc["points"][k]:
                continue
            moved = acc["tp"][k] + acc["fp"][k]
            prec = f"{acc['tp'][k] / moved:.0%}" if moved else "–"
            band = f"{lo}–{hi:g}" if hi < 1e9 else f"≥ {lo}"
            print(f"| {name} | {data} | {band} | {acc['points'][k]:.0f} | {acc['moving'][k]:.0f} | {acc['tp'][k]:.0f} | "
                  f"{acc['fp'][k]:.0f} | {acc['fn'][k]:.0f} | {prec} | {100 * acc['err'][k] / acc['points'][k]:.2f} | "
                  f"{share[k]:.0%} |")
    print()
    print("| variant | data | estimator s/frame (median over every frame; the search timed per cluster) |")
    print("|---|---|---|")
    for (name, data), (_, secs) in results.items():
        print(f"| {name} | {data} | {secs:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
