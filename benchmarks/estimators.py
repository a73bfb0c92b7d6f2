"""Estimator benchmark: HiMo compensation quality and speed per estimator, in one run.

For each estimator, on (a) simulated scenes of both rigs and both scenarios (several seeds):
``highway`` (traffic at 15–40 m/s, trucks up to 18 m) and ``urban`` (city blocks: cars 3–15 m/s
turning at up to 0.6 rad/s, 8–12 m buses/trucks at 4–11 m/s, parked cars, cyclists, pedestrians,
the ego on a curve), and (b) the real Argoverse 2 log in ../shared/data, it prints CDE / MPE (CAR,
OTHERS, Total; the reference aggregation over all frames of all seeds), their reduction versus
ego-motion only, the three-way EPE, the median seconds per frame and the points per frame.

Compensation: an estimator that reports object motions (``rigid``, ``gt``) is run twice, with the
paper's linear form (``name``, the default) and with rotation-aware compensation
(``name/rotation-aware``).
Targets: the reference's (``linear``: GT flow through the linear form) for the main columns, and,
on simulated scenes, the exact one (``gt_undistorted``: the surface point at the sweep's end under
the true rigid motion) in the "exact" columns; "turning" = the same, only objects whose GT yaw rate
is ≥ 0.2 rad/s (per-object mean CDE / MPE, metres).

End-to-end time per frame = reading the scene file (its share per frame) + ground removal (the
ground mask is withheld from the estimator, so it fits its own) + flow + compensation.

    python benchmarks/estimators.py [--seeds 3] [--frames 5] [--scenarios highway,urban]
                                    [--rigs av2,truck] [--estimators none,rigid,gt]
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

from himo_lib.compensation import next_T_cur, residual_from_full_flow
from himo_lib.estimators import build_estimator
from himo_lib.estimators.simple import fit_rigid
from himo_lib.io.h5 import read_scene, write_scene
from himo_lib.metrics import aggregate_reference, evaluate_scene, get_preset, instance_scores
from himo_lib.pipeline import FrameFlow, compensate_frame, estimate_flows
from himo_lib.types import Scene

AV2_LOG = "av2_sensor_test_logs/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
#: GT yaw rate from which an object counts as turning, rad/s.
TURNING_RPS = 0.2


def strip_ground(scene: Scene) -> Scene:
    return Scene(frames=tuple(f.with_(ground_mask=None) for f in scene.frames),
                 sensor_period_s=scene.sensor_period_s, scene_id=scene.scene_id, attrs=scene.attrs)


def run_estimator(name: str, scene_path: Path, withhold_ground: bool) -> tuple[dict, dict, list[float]]:
    """Undistort the scene file end to end; returns per-frame results with rotation-aware and with
    linear compensation (the same object when the estimator reports no motions) and the per-frame
    seconds (of the rotation-aware path, the default)."""
    t0 = time.perf_counter()
    scene = read_scene(scene_path)
    read_s = (time.perf_counter() - t0) / len(scene)
    if withhold_ground:
        scene = strip_ground(scene)
    base, options = _parse_estimator(name)
    est = build_estimator(base, **options)
    rot, lin, times = {}, {}, []

    def on_frame(ff: FrameFlow) -> None:  # the library's frame loop; time = flow + compensation
        f = scene.frames[ff.index]
        t0 = time.perf_counter()
        rot[f.key] = compensate_frame(f, ff.estimate, scene.sensor_period_s, rotation_aware=True)
        times.append(ff.seconds + time.perf_counter() - t0 + read_s)
        if ff.estimate.motion is not None:
            lin[f.key] = compensate_frame(f, ff.estimate, scene.sensor_period_s, rotation_aware=False)

    estimate_flows(scene, est, on_frame=on_frame)
    return rot, lin, times


def _parse_estimator(spec: str) -> tuple[str, dict]:
    """``name`` or ``name@key=value@key=value`` (an ablation: ``rigid@resplit_depth=0``), typed and
    checked like ``himo undistort --option``."""
    from himo_lib.estimators.options import parse_options

    name, *opts = spec.split("@")
    return name, parse_options(name, opts)


def yaw_rates(scene: Scene) -> dict[tuple[str, int], float]:
    """(frame key, instance) → |GT yaw rate| rad/s (Kabsch fit of p ↦ p + r_gt per instance)."""
    out = {}
    for i, f in enumerate(scene.frames):
        if f.gt is None or f.gt.flow is None:
            continue
        r = residual_from_full_flow(f, f.gt.flow, next_T_cur(scene, i))
        for k in np.unique(f.gt.instance_id[f.gt.instance_id > 0]):
            rows = np.nonzero(f.gt.instance_id == k)[0]
            if rows.size >= 3:
                m = fit_rigid(f.points[rows], f.points[rows].astype(np.float64) + r[rows])
                out[(f.key, int(k))] = abs(float(np.arctan2(m[1, 0], m[0, 0]))) / scene.sensor_period_s
    return out


def _mean(xs):
    return float(np.mean(xs)) if xs else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--rigs", default="av2,truck")
    ap.add_argument("--scenarios", default="highway,urban")
    ap.add_argument("--estimators", default="none,rigid,gt")
    ap.add_argument("--no-real", action="store_true", help="skip the real AV2 log")
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    ap.add_argument("--markdown", type=Path, default=None, help="also write the table to this file")
    args = ap.parse_args()
    names = args.estimators.split(",")
    from himo_lib.sim import simulate

    datasets = []  # (label, [(scene, path)], withhold_ground)
    tmp = Path(tempfile.mkdtemp(prefix="himo_bench_"))
    for scenario in args.scenarios.split(","):
        for rig in args.rigs.split(","):
            items = []
            for seed in range(args.seeds):
                sc = simulate(rig=rig, frames=args.frames, seed=seed, scenario=scenario)
                path = write_scene(sc, tmp / f"{scenario}_{rig}_{seed}.h5")
                items.append((read_scene(path), path))
            datasets.append((f"sim {scenario} {rig} ({args.seeds} seeds × {args.frames} frames)", items, True))
    log = args.data / AV2_LOG
    if log.is_dir() and not args.no_real:
        from himo_lib.io.av2 import read_av2_log

        sc = read_av2_log(log)
        path = write_scene(sc, tmp / "av2_real.h5")
        datasets.append(("real AV2 log (2 sweeps, map ground)", [(read_scene(path), path)], False))
    elif not args.no_real:
        print(f"(real AV2 log not found at {log}: skipped)", file=sys.stderr)

    rows = []
    for label, items, withhold in datasets:
        baseline, baseline_exact = None, None
        turning = {}
        for scene, _ in items:
            turning.update({(scene.scene_id, k, i): w for (k, i), w in yaw_rates(scene).items()})
        for name in names:
            acc: dict[str, dict] = {}
            times, npts = [], []
            for scene, path in items:
                rot, lin, t = run_estimator(name, path, withhold)
                times += t
                npts += [f.num_points for f in scene.frames]
                cfg = get_preset(None, scene)
                exact_ok = all(f.gt is None or f.gt.undistorted is not None for f in scene.frames)
                variants = ((f"{name}/rotation-aware", rot), (name, lin)) if lin else ((name, rot),)
                for variant, res in variants:
                    if not res:
                        continue
                    a = acc.setdefault(variant, {"scores": [], "exact": [], "epe": [], "exact_ok": exact_ok})
                    a["exact_ok"] = a["exact_ok"] and exact_ok
                    rep = evaluate_scene(scene, {k: r.comp_dis for k, r in res.items()},
                                         {k: r.flow_est for k, r in res.items()}, cfg=cfg)
                    a["scores"] += [dataclasses.replace(s, frame=f"{scene.scene_id}/{s.frame}") for s in rep.instances]
                    a["epe"].append((rep.epe["frames"], rep.epe["reference"]))
                    if exact_ok:
                        ex = instance_scores(scene, {k: r.comp_dis for k, r in res.items()}, cfg.with_(target="exact"))
                        a["exact"] += [(scene.scene_id, s) for s in ex]  # frame keys repeat across seeds
            for variant, a in acc.items():
                agg = aggregate_reference(a["scores"], cfg)
                w = np.array([n for n, _ in a["epe"]], float)
                epe = {k: float(np.average([r[k] for _, r in a["epe"]], weights=w)) for k in ("three_way", "FD", "FS", "BS")}
                row = {"data": label, "estimator": variant, "agg": agg, "epe": epe,
                       "s_per_frame": float(np.median(times)), "points": int(np.median(npts))}
                exact = aggregate_reference([dataclasses.replace(s, frame=f"{sid}/{s.frame}") for sid, s in a["exact"]],
                                            cfg) if a["exact"] else None
                if variant == "none":
                    baseline, baseline_exact = agg, exact
                row["red"] = _reductions(agg, baseline)
                row["exact_red"] = _reductions(exact, baseline_exact) if exact else None
                turn = [s for sid, s in a["exact"] if turning.get((sid, s.frame, s.instance_id), 0.0) >= TURNING_RPS]
                row["turning"] = ({"n": len(turn), "cde": _mean([s.cde for s in turn]),
                                   "mpe": _mean([s.mpe for s in turn])} if a["exact"] else None)
                rows.append(row)
                print(f"done: {label} / {variant} ({row['s_per_frame']:.2f} s/frame)", file=sys.stderr, flush=True)

    table = format_rows(rows)
    print(table)
    if args.markdown:
        head = (f"Command: `python benchmarks/estimators.py --seeds {args.seeds} --frames {args.frames} "
                f"--scenarios {args.scenarios} --rigs {args.rigs} --estimators {args.estimators}`  \n"
                f"Machine: {platform.processor() or platform.machine()}, "
                f"{__import__('os').cpu_count()} cores, Python {platform.python_version()}; "
                f"date {time.strftime('%Y-%m-%d')}\n\n")
        args.markdown.write_text(head + table + "\n")
    return 0


def _reductions(agg, base) -> dict:
    return {m: (1 - agg["Total"][m] / base["Total"][m]) if base and agg["Total"][m] is not None
            and base["Total"][m] else None for m in ("cde", "mpe")}


def _f(v, pct=False):
    if v is None:
        return "-"
    return f"{100 * v:.0f}%" if pct else f"{v:.3f}"


def format_rows(rows: list[dict]) -> str:
    out = ["| data | estimator | CDE Total | CDE CAR | CDE OTHERS | MPE Total | MPE CAR | MPE OTHERS | "
           "CDE ↓ | MPE ↓ | exact: CDE ↓ / MPE ↓ | turning: n, CDE / MPE m | EPE 3-way (FD / FS / BS) m | "
           "s/frame (median) | points/frame |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        a = r["agg"]
        e = r["epe"]
        ex = r.get("exact_red")
        tu = r.get("turning")
        ex_s = f"{_f(ex['cde'], True)} / {_f(ex['mpe'], True)}" if ex else "-"
        tu_s = f"{tu['n']}, {_f(tu['cde'])} / {_f(tu['mpe'])}" if tu and tu["n"] else "-"
        out.append(f"| {r['data']} | {r['estimator']} | {_f(a['Total']['cde'])} | {_f(a['CAR']['cde'])} | "
                   f"{_f(a['OTHERS']['cde'])} | {_f(a['Total']['mpe'])} | {_f(a['CAR']['mpe'])} | "
                   f"{_f(a['OTHERS']['mpe'])} | {_f(r['red']['cde'], True)} | {_f(r['red']['mpe'], True)} | "
                   f"{ex_s} | {tu_s} | "
                   f"{e['three_way']:.3f} ({e['FD']:.3f} / {e['FS']:.3f} / {e['BS']:.3f}) | "
                   f"{r['s_per_frame']:.2f} | {r['points']} |")
    return "\n".join(out)


if __name__ == "__main__":
    sys.exit(main())
