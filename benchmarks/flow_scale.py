"""How much of the true motion a flow model recovers: the projection of the estimated residual flow
on the true residual flow, ``(f · g) / |g|²``, over moving points (|g| > 0.5 m per sweep, within
35 m, valid ground truth, frames 1–3 of 5-frame simulated highway scenes). 1.0 = the full motion,
0 = none; printed as the 10th / 50th / 90th percentile, and the median over fast points (> 2.5 m
per sweep, i.e. > 25 m/s at 10 Hz).

    python benchmarks/flow_scale.py MODEL.onnx [MODEL2.onnx ...] [--seeds 0,1] [--rigs av2,truck]
                                    [--fill-outside-m 0.5,0]

``--fill-outside-m``: the ``seflowpp`` option (0 = the reference's zero flow outside the network's
range), one row per value.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from himo_lib.estimators import build_estimator  # noqa: E402
from himo_lib.motion import residual_from_full_flow  # noqa: E402
from himo_lib.pipeline import undistort_scene  # noqa: E402
from himo_lib.sim import simulate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="+", type=Path)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--rigs", default="av2,truck")
    ap.add_argument("--fill-outside-m", default=None,
                    help="comma-separated values of the seflowpp option (default: the estimator's)")
    args = ap.parse_args()
    fills = [None] if args.fill_outside_m is None else [float(v) for v in args.fill_outside_m.split(",")]
    print("| rig | seed | model | fill_outside_m | moving points | ratio p10 / p50 / p90 | fast points | fast median |")
    print("|---|---|---|---|---|---|---|---|")
    for rig in args.rigs.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            scene = simulate(rig, frames=5, seed=seed, scenario="highway")
            for model, fill in ((m, fo) for m in args.models for fo in fills):
                opts = {} if fill is None else {"fill_outside_m": fill}
                est = build_estimator("seflowpp", model=str(model), **opts)
                res = undistort_scene(scene, est)
                ratios, fast = [], []
                for i in (1, 2, 3):
                    f = scene.frames[i]
                    g = residual_from_full_flow(f, f.gt.flow, f.ego_next_T_ego).astype(np.float64)
                    e = res.frames[i].flow_est.astype(np.float64)
                    n = np.linalg.norm(g, axis=1)
                    m = (n > 0.5) & (np.linalg.norm(f.points[:, :2], axis=1) < 35) & f.gt.flow_is_valid
                    r = (e[m] * g[m]).sum(1) / n[m] ** 2
                    ratios.append(r)
                    fast.append(r[n[m] > 2.5])
                r, fr = np.concatenate(ratios), np.concatenate(fast)
                p10, p50, p90 = np.percentile(r, [10, 50, 90]) if r.size else (np.nan,) * 3
                print(f"| {rig} | {seed} | {model.name} | {est.fill_outside_m:g} | {r.size} | {p10:.2f} / {p50:.2f} / {p90:.2f} | {fr.size} | "
                      f"{np.median(fr) if fr.size else float('nan'):.2f} |", flush=True)


if __name__ == "__main__":
    main()
