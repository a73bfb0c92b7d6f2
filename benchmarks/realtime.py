"""Where the default estimator's time goes on one core (issue 13: real time at 10 Hz on a CPU).

Per scene (simulated highway / urban of both rigs, and the real AV2 log when present), frames
estimated in order as every path of the project does, the process pinned to one core
(``os.sched_setaffinity``: every thread of the process — the kernels' pool, the cluster threads —
shares that core) and ``rigid`` with ``threads=1``. Per frame, in seconds (median over frames):

- ``read``: the scene file's read, its share per frame;
- ``ground``: the grid ground fit (:func:`himo_lib.ground.height_above_ground`);
- ``index``: the rest of the per-frame data (clustering, KD-tree; the ground fit subtracted);
- ``flow``: ``estimate()`` once the frame data exist (screens, per-cluster motion, priors);
- ``comp``: the linear compensation;
- ``total``, ``points/s``, and ``÷ NN``: total over one SciPy KD-tree nearest-neighbour pass between
  the frame and the next at the same points (tree build + query, one thread), measured in the same
  run — the yardstick the issue names.

    python benchmarks/realtime.py [--frames 5] [--seed 0] [--no-real] [--markdown OUT.md]
                                  [--estimator rigid@key=value@...]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

# one core for the whole process, before numpy / numba / SciPy start any thread (threads inherit it)
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from himo_lib.estimators import build_estimator, window  # noqa: E402
from himo_lib.ground import height_above_ground  # noqa: E402
from himo_lib.io.h5 import read_scene, write_scene  # noqa: E402
from himo_lib.pipeline import compensate_frame  # noqa: E402
from himo_lib.types import Scene  # noqa: E402

AV2_LOG = "av2_sensor_test_logs/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def _without_ground(scene: Scene) -> Scene:
    return Scene(frames=tuple(f.with_(ground_mask=None) for f in scene.frames), sensor_period_s=scene.sensor_period_s,
                 scene_id=scene.scene_id, attrs=scene.attrs)


def _estimator(spec: str):
    """``rigid`` or ``rigid@key=value@...`` (an ablation, as in benchmarks/estimators.py), threads=1."""
    from himo_lib.estimators.options import parse_options

    name, *opts = spec.split("@")
    return build_estimator(name, **{**parse_options(name, opts), "threads": 1})


def profile(path: Path, withhold_ground: bool, spec: str = "rigid") -> dict:
    t0 = time.perf_counter()
    scene = read_scene(path)
    read_s = (time.perf_counter() - t0) / len(scene)
    if withhold_ground:
        scene = _without_ground(scene)
    est = _estimator(spec)
    build: dict[int, float] = {}  # per-frame data (ground fit included), built once per frame

    def data(j: int) -> None:
        if j < len(scene) and j not in build:
            t = time.perf_counter()
            est._data(scene.frames[j])  # what estimate() builds as the frame arrives
            build[j] = time.perf_counter() - t

    rows = []
    for i, f in enumerate(scene.frames):
        t = time.perf_counter()
        if f.ground_mask is None:
            height_above_ground(f.points)  # timed apart, to split the per-frame data's cost
        ground = time.perf_counter() - t
        data(i)
        data(i + 1)
        t = time.perf_counter()
        fe = est.estimate(window(scene, i))
        flow = time.perf_counter() - t
        t = time.perf_counter()
        compensate_frame(f, fe, scene.sensor_period_s)
        comp = time.perf_counter() - t
        lt = est.last_timings
        rows.append({"ground": ground, "index": max(0.0, build[i] - ground), "flow": flow, "comp": comp,
                     "neighbours": lt.get("data_neighbours", 0.0), "screens": lt.get("screens", 0.0),
                     "clusters": lt.get("clusters", 0.0), "rescue": lt.get("rescue", 0.0),
                     "tried": lt.get("clusters_tried", 0)})
    nn = []
    for a, b in zip(scene.frames[:-1], scene.frames[1:]):
        t = time.perf_counter()
        cKDTree(b.points.astype(np.float64)).query(a.points.astype(np.float64), k=1, workers=1)
        nn.append(time.perf_counter() - t)
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    totals = [read_s + r["ground"] + r["index"] + r["flow"] + r["comp"] for r in rows]
    pts = statistics.median(f.num_points for f in scene.frames)
    total = statistics.median(totals)
    return {"read": read_s, **med, "total": total, "nn": statistics.median(nn), "points": pts,
            "pps": pts / total}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("HIMO_SHARED_DATA", "../shared/data")))
    ap.add_argument("--markdown", type=Path)
    ap.add_argument("--estimator", default="rigid", help="rigid or rigid@key=value@... (threads is 1)")
    args = ap.parse_args()
    from himo_lib.sim import simulate

    tmp = Path(tempfile.mkdtemp(prefix="himo_rt_"))
    cases = []
    for scenario in ("highway", "urban"):
        for rig in ("av2", "truck"):
            sc = simulate(rig=rig, frames=args.frames, seed=args.seed, scenario=scenario)
            cases.append((f"sim {scenario} {rig}", write_scene(sc, tmp / f"{scenario}_{rig}.h5"), True))
    log = args.data / AV2_LOG
    if log.is_dir() and not args.no_real:
        from himo_lib.io.av2 import read_av2_log

        cases.append(("real AV2 log (map ground)", write_scene(read_av2_log(log), tmp / "av2.h5"), False))
    profile(cases[0][1], True, args.estimator)  # warm-up: kernels loaded, caches filled
    lines = ["| data | points/frame | read | ground | index | flow (neighbours / screens / clusters / rescue) | "
             "clusters tried | comp | total s/frame | ÷ NN pass | NN pass s | points/s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, path, withhold in cases:
        r = profile(path, withhold, args.estimator)
        lines.append(f"| {label} | {r['points']:.0f} | {r['read']:.3f} | {r['ground']:.3f} | {r['index']:.3f} | "
                     f"{r['flow']:.3f} ({r['neighbours']:.3f} / {r['screens']:.3f} / {r['clusters']:.3f} / "
                     f"{r['rescue']:.3f}) | {r['tried']:.0f} | {r['comp']:.3f} | **{r['total']:.3f}** | {r['total'] / r['nn']:.1f} | "
                     f"{r['nn']:.3f} | {r['pps']:,.0f} |")
        print(f"done: {label}", file=sys.stderr, flush=True)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"
    head = (f"Machine: {platform.machine()}, pinned to {cores} core(s) of {os.cpu_count()}, Python "
            f"{platform.python_version()}; {args.frames} frames, seed {args.seed}; `{args.estimator}` threads=1, ground withheld "
            f"on simulated scenes; date {time.strftime('%Y-%m-%d')}")
    text = head + "\n\n" + "\n".join(lines) + "\n"
    print(text)
    if args.markdown:
        args.markdown.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
