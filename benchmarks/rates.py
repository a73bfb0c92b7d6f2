"""`rigid` at other frame rates: neighbours ~0.1 s apart (``min_baseline_s``) against adjacent ones.

For each rate, scene and seed: a simulated scene, ``undistort_scene`` with ``rigid`` as it ships
(``min_baseline_s=0.1``: t±2 at 15–20 Hz, t±3 at 25–30 Hz, t±1 at 12.5 Hz and below) and with
``min_baseline_s=0`` (the paper's adjacent frames), in the same run; CDE and MPE reductions versus
ego-motion only (reference aggregation, the scene's preset) and seconds per frame (both
configurations interleaved on the same scene: compare the times within a row only).

    python benchmarks/rates.py [--hz 20,30] [--seeds 0,1,3] [--frames 6] [--markdown OUT.md]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from himo_lib.estimators import build_estimator  # noqa: E402
from himo_lib.metrics import evaluate_scene, get_preset  # noqa: E402
from himo_lib.pipeline import undistort_scene  # noqa: E402
from himo_lib.sim import simulate  # noqa: E402

CASES = ("highway:av2", "highway:truck", "urban:av2", "urban:truck")


def reductions(scene, result, base) -> tuple[float, float]:
    cfg = get_preset(None, scene)
    rep = evaluate_scene(scene, {f.key: f.comp_dis for f in result.frames},
                         {f.key: f.flow_est for f in result.frames}, cfg=cfg).reference["Total"]
    return 1 - rep["cde"] / base["cde"], 1 - rep["mpe"] / base["mpe"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hz", default="20", help="comma-separated LiDAR rates")
    ap.add_argument("--seeds", default="0,1,3")
    ap.add_argument("--cases", default=",".join(CASES), help="scenario:rig,...")
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--markdown", type=Path, default=None)
    ap.add_argument("--estimator", default="rigid", help="rigid or rigid@key=value@... (an ablation)")
    args = ap.parse_args()
    from himo_lib.estimators.options import parse_options

    est_name, *est_opts = args.estimator.split("@")
    est_options = parse_options(est_name, est_opts)
    rows = []
    for hz in (float(h) for h in args.hz.split(",")):
        for case in args.cases.split(","):
            scen, rig = case.split(":")
            for seed in (int(s) for s in args.seeds.split(",")):
                scene = simulate(rig, frames=args.frames, seed=seed, sensor_hz=hz, scenario=scen)
                base = evaluate_scene(scene, None, None, cfg=get_preset(None, scene)).reference["Total"]
                out = {}
                for name, b in (("adjacent", 0.0), ("shipped", None)):
                    est = build_estimator(est_name, **est_options, **({} if b is None else {"min_baseline_s": b}))
                    t0 = time.perf_counter()
                    res = undistort_scene(scene, est)
                    out[name] = (*reductions(scene, res, base), (time.perf_counter() - t0) / len(scene),
                                 est.neighbour_stride(scene.sensor_period_s))
                rows.append((hz, case, seed, out))
                a, s = out["adjacent"], out["shipped"]
                print(f"{hz:g} Hz {case} seed {seed}: adjacent CDE {a[0]:.0%} MPE {a[1]:.0%} {a[2]:.2f} s/f | "
                      f"shipped (t±{s[3]}) CDE {s[0]:.0%} MPE {s[1]:.0%} {s[2]:.2f} s/f", flush=True)
    spec = "" if args.estimator == "rigid" else f" --estimator {args.estimator}"
    lines = ["", f"`python benchmarks/rates.py --hz {args.hz} --seeds {args.seeds} --frames {args.frames}{spec}`, "
                 f"{time.strftime('%Y-%m-%d')}, {platform.machine()}; reductions vs ego-motion only.", "",
             "| rate | scene | seed | adjacent (t±1) CDE ↓ / MPE ↓ | shipped CDE ↓ / MPE ↓ | window | s/frame adjacent / shipped |",
             "|---|---|---|---|---|---|---|"]
    for hz, case, seed, out in rows:
        a, s = out["adjacent"], out["shipped"]
        lines.append(f"| {hz:g} Hz | {case.replace(':', ' ')} | {seed} | {a[0]:.0%} / {a[1]:.0%} | "
                     f"**{s[0]:.0%} / {s[1]:.0%}** | t±{s[3]} | {a[2]:.2f} / {s[2]:.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.markdown:
        with open(args.markdown, "a") as f:
            f.write(text)


if __name__ == "__main__":
    main()
