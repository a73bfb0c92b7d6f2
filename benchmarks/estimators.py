"""Estimator benchmark: HiMo compensation quality and speed per estimator, in one run.

For each estimator, on (a) simulated highway scenes of both rigs (several seeds, traffic at
15–40 m/s, trucks up to 18 m) and (b) the real Argoverse 2 log in ../shared/data, it prints
CDE / MPE (CAR, OTHERS, Total; the reference aggregation over all frames of all seeds), their
reduction versus ego-motion only, the three-way EPE, the median seconds per frame and the points
per frame. Ratios (e.g. rigid vs nsfp speed) are measured in the same run.

End-to-end time per frame = reading the scene file (its share per frame) + ground removal (the
ground mask is withheld from the estimator, so it fits its own) + flow + compensation.

    python benchmarks/estimators.py [--seeds 3] [--frames 5] [--estimators none,rigid,rigid-da,nsfp]
                                    [--markdown benchmarks/RESULTS.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from himo_lib.compensation import compensate_points
from himo_lib.estimators import build_estimator, window
from himo_lib.io.h5 import read_scene, write_scene
from himo_lib.metrics import aggregate_reference, evaluate_scene, get_preset
from himo_lib.types import FrameResult, Scene

AV2_LOG = "av2_sensor_test_logs/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def strip_ground(scene: Scene) -> Scene:
    return Scene(frames=tuple(f.with_(ground_mask=None) for f in scene.frames),
                 sensor_period_s=scene.sensor_period_s, scene_id=scene.scene_id, attrs=scene.attrs)


def run_estimator(name: str, scene_path: Path, withhold_ground: bool) -> tuple[dict, list[float]]:
    """Undistort the scene file end to end; returns per-frame results and per-frame seconds."""
    t0 = time.perf_counter()
    scene = read_scene(scene_path)
    read_s = (time.perf_counter() - t0) / len(scene)
    if withhold_ground:
        scene = strip_ground(scene)
    est = build_estimator(name)
    results, times = {}, []
    for i in range(len(scene)):
        t0 = time.perf_counter()
        out = est.estimate(window(scene, i))
        f = scene.frames[i]
        pts, d = compensate_points(f.points, out.residual_flow, f.lidar_dt_s, scene.sensor_period_s)
        times.append(time.perf_counter() - t0 + read_s)
        results[f.key] = FrameResult(f.key, pts, d, out.residual_flow, out.dynamic)
    return results, times


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--rigs", default="av2,truck")
    ap.add_argument("--estimators", default="none,rigid,rigid-da,nsfp")
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    ap.add_argument("--markdown", type=Path, default=None, help="also write the table to this file")
    args = ap.parse_args()
    names = args.estimators.split(",")
    from himo_lib.sim import simulate

    datasets = []  # (label, [(scene, path)], withhold_ground)
    tmp = Path(tempfile.mkdtemp(prefix="himo_bench_"))
    for rig in args.rigs.split(","):
        items = []
        for seed in range(args.seeds):
            sc = simulate(rig=rig, frames=args.frames, seed=seed)
            path = write_scene(sc, tmp / f"{rig}_{seed}.h5")
            items.append((read_scene(path), path))
        datasets.append((f"sim {rig} ({args.seeds} seeds × {args.frames} frames)", items, True))
    log = args.data / AV2_LOG
    if log.is_dir():
        from himo_lib.io.av2 import read_av2_log

        sc = read_av2_log(log)
        path = write_scene(sc, tmp / "av2_real.h5")
        datasets.append(("real AV2 log (2 sweeps, map ground)", [(read_scene(path), path)], False))
    else:
        print(f"(real AV2 log not found at {log}: skipped)", file=sys.stderr)

    rows = []
    for label, items, withhold in datasets:
        baseline = None
        for name in names:
            scores, epe_rows, times, npts = [], [], [], []
            for scene, path in items:
                res, t = run_estimator(name, path, withhold)
                times += t
                npts += [f.num_points for f in scene.frames]
                cfg = get_preset(None, scene)
                rep = evaluate_scene(scene, {k: r.comp_dis for k, r in res.items()},
                                     {k: r.flow_est for k, r in res.items()}, cfg=cfg)
                scores += [dataclasses.replace(s, frame=f"{scene.scene_id}/{s.frame}") for s in rep.instances]
                epe_rows.append((rep.epe["frames"], rep.epe["reference"]))
            agg = aggregate_reference(scores, cfg)
            w = np.array([n for n, _ in epe_rows], float)
            epe = {k: float(np.average([r[k] for _, r in epe_rows], weights=w)) for k in ("three_way", "FD", "FS", "BS")}
            row = {"data": label, "estimator": name, "agg": agg, "epe": epe,
                   "s_per_frame": float(np.median(times)), "points": int(np.median(npts))}
            if name == "none":
                baseline = agg
            row["red"] = {m: (1 - agg["Total"][m] / baseline["Total"][m]) if baseline and agg["Total"][m] is not None
                          and baseline["Total"][m] else None for m in ("cde", "mpe")}
            rows.append(row)
            print(f"done: {label} / {name} ({row['s_per_frame']:.2f} s/frame)", file=sys.stderr, flush=True)

    table = format_rows(rows)
    print(table)
    if args.markdown:
        head = (f"Command: `python benchmarks/estimators.py --seeds {args.seeds} --frames {args.frames} "
                f"--estimators {args.estimators}`  \nMachine: {platform.processor() or platform.machine()}, "
                f"{__import__('os').cpu_count()} cores, Python {platform.python_version()}; "
                f"date {time.strftime('%Y-%m-%d')}\n\n")
        args.markdown.write_text(head + table + "\n")
    return 0


def _f(v, pct=False):
    if v is None:
        return "-"
    return f"{100 * v:.0f}%" if pct else f"{v:.3f}"


def format_rows(rows: list[dict]) -> str:
    out = ["| data | estimator | CDE Total | CDE CAR | CDE OTHERS | MPE Total | MPE CAR | MPE OTHERS | "
           "CDE ↓ | MPE ↓ | EPE 3-way (FD / FS / BS) m | s/frame (median) | points/frame |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        a = r["agg"]
        e = r["epe"]
        out.append(f"| {r['data']} | {r['estimator']} | {_f(a['Total']['cde'])} | {_f(a['CAR']['cde'])} | "
                   f"{_f(a['OTHERS']['cde'])} | {_f(a['Total']['mpe'])} | {_f(a['CAR']['mpe'])} | "
                   f"{_f(a['OTHERS']['mpe'])} | {_f(r['red']['cde'], True)} | {_f(r['red']['mpe'], True)} | "
                   f"{e['three_way']:.3f} ({e['FD']:.3f} / {e['FS']:.3f} / {e['BS']:.3f}) | "
                   f"{r['s_per_frame']:.2f} | {r['points']} |")
    return "\n".join(out)


if __name__ == "__main__":
    sys.exit(main())
