"""REST service benchmark: latency and throughput of POST /v1/undistort, and the service overhead.

Two parts, one run (all processes real, on loopback, on this machine):

1. **Overhead ratio**: one ~120k-point, 5-frame scene (simulated truck rig), HDF5 in and out,
   1 client, ``--repeats`` times. Library time = ``undistort_scene`` + ``evaluate_scene`` (after and
   before: the service computes both when the input has GT), in this process; the REST round trip
   includes upload, validation, the stage pipeline, the result file and the download. Also
   reported against ``undistort_scene`` alone. Target ≤ 1.3.
2. **Concurrency**: smaller scenes (``--small-frames`` frames at ``--small-scale`` of the columns)
   with 1, 4 and 16 concurrent clients; throughput (frames/s over the wall time) and p50/p99
   latency per request, for the embedded server and for Celery with 2 workers (1 process each).
3. **Scaling** (``--throughput-scenes N``, 0 = skip): N distinct scenes posted at once to Redis +
   1 Celery worker, then to Redis + 2 workers (each worker one process with
   ``HIMO_ESTIMATOR_OPTIONS=threads=1``, one core each, so the two runs get the same CPU per
   worker); frames/s over the wall time and the ratio 2 workers ÷ 1 worker (target ≥ 1.7),
   the median over ``--throughput-rounds`` rounds that alternate 1 and 2 workers.

    python benchmarks/service.py [--repeats 3] [--markdown docs/RESULTS.md]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from himo_lib.io import wire  # noqa: E402
from himo_lib.metrics import evaluate_scene, get_preset  # noqa: E402
from himo_lib.pipeline import undistort_scene  # noqa: E402
from himo_lib.sim import simulate  # noqa: E402
from himo_lib.types import Scene  # noqa: E402
from services.client import HimoClient  # noqa: E402
from services.devcluster import Cluster  # noqa: E402
from services.malloc import pretouch, tune  # noqa: E402


def pct(xs, q):
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


_CLIENTS: dict[str, HimoClient] = {}


def post(url: str, body: bytes, enc: str, metrics: bool = True) -> tuple[float, bytes]:
    """One POST /v1/undistort with the project's client (one pooled client per server, thread-safe)."""
    c = _CLIENTS.setdefault(url, HimoClient(url, timeout=900))
    t0 = time.perf_counter()
    data, _ = c.undistort(body, encoding=enc, accept=enc, wait=600, metrics=metrics)
    return time.perf_counter() - t0, data


def library_time(scene) -> tuple[float, float]:
    t0 = time.perf_counter()
    res = undistort_scene(scene, "rigid")
    t1 = time.perf_counter()
    cfg = get_preset(None, scene)
    evaluate_scene(scene, {f.key: f.comp_dis for f in res.frames}, {f.key: f.flow_est for f in res.frames}, cfg=cfg)
    evaluate_scene(scene, None, None, cfg=cfg)
    return t1 - t0, time.perf_counter() - t0


def unique(scene, tag: str, enc: str) -> bytes:
    """The scene with a distinct attribute: identical bytes would be answered from the result cache
    (outputs are content-addressed), which is a feature, not what we time here."""
    return wire.encode_scene(Scene(frames=scene.frames, sensor_period_s=scene.sensor_period_s,
                                   scene_id=scene.scene_id, attrs={**scene.attrs, "request": tag}), enc)


def concurrency(url: str, scene, frames: int, clients: int, requests: int) -> dict:
    lat = []
    bodies = [unique(scene, f"c{clients}-{k}-{time.time()}", wire.ARRAYS) for k in range(requests)]

    def one(k):
        dt, _c = post(url, bodies[k], wire.ARRAYS)
        lat.append(dt)

    t0 = time.perf_counter()
    with ThreadPoolExecutor(clients) as ex:
        list(ex.map(one, range(requests)))
    wall = time.perf_counter() - t0
    return {"clients": clients, "requests": requests, "fps": requests * frames / wall,
            "p50": pct(lat, 50), "p99": pct(lat, 99), "wall": wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--small-frames", type=int, default=2)
    ap.add_argument("--small-scale", type=float, default=0.25)
    ap.add_argument("--clients", default="1,4,16")
    ap.add_argument("--markdown", type=Path, default=None)
    ap.add_argument("--modes", default="embedded,celery-2-workers,celery-2-workers-unfused")
    ap.add_argument("--throughput-scenes", type=int, default=8,
                    help="scenes posted at once for the 1- vs 2-worker scaling (0 = skip)")
    ap.add_argument("--throughput-frames", type=int, default=3)
    ap.add_argument("--throughput-scale", type=float, default=0.5, help="column scale of those scenes")
    ap.add_argument("--throughput-rounds", type=int, default=3,
                    help="rounds of 1 then 2 workers; the ratio is the median of the rounds' ratios")
    args = ap.parse_args()
    clients = [int(c) for c in args.clients.split(",")]
    # the library's side runs with the allocator the servers use (services/malloc.py): the ratio is
    # the service's overhead, not an allocator difference (the library's own time is the same either way)
    tune(True)
    pretouch(256)  # as himo serve and each worker child do at start

    big = simulate("truck", frames=5, seed=0)
    big_h5 = wire.encode_scene(big, wire.HDF5)
    npts = int(np.mean([f.num_points for f in big.frames]))
    small = simulate("av2", frames=args.small_frames, seed=1, column_scale=args.small_scale)
    spts = int(np.mean([f.num_points for f in small.frames]))
    print(f"big scene: 5 frames × {npts} points, HDF5 {len(big_h5) / 1e6:.1f} MB; "
          f"small scene: {args.small_frames} frames × {spts} points", flush=True)

    rows_over, rows_conc = [], []
    tmp = Path(tempfile.mkdtemp(prefix="himo-bench-"))
    modes = {"embedded": {}, "celery-2-workers": {},
             # the same without fused stages (each stage its own task, wherever it lands)
             "celery-2-workers-unfused": {"HIMO_FUSE_STAGES": "0"}}
    for mode in [m for m in modes if m in args.modes.split(",")]:
        c = Cluster(tmp / mode, env={"HIMO_ESTIMATOR": "rigid", "HIMO_EMBEDDED_WORKERS": "2", **modes[mode]},
                    embedded=(mode == "embedded"))
        try:
            if mode != "embedded":
                c.redis.start()
            c.start_api()
            if mode != "embedded":
                c.start_worker("a")
                c.start_worker("b")
            c.ready(2)
            with ThreadPoolExecutor(2) as ex:  # warm-up (imports, first-call caches), one per worker
                list(ex.map(lambda k: post(c.url, unique(small, f"warm-{mode}-{k}", wire.ARRAYS), wire.ARRAYS),
                            range(2)))
            rt, rtm, lu, lue = [], [], [], []
            for k in range(args.repeats):
                u, ue = library_time(big)  # interleaved with the REST runs: same machine state
                lu.append(u)
                lue.append(ue)
                dt, _ = post(c.url, unique(big, f"{mode}-{k}", wire.HDF5), wire.HDF5, metrics=False)
                dtm, _ = post(c.url, unique(big, f"{mode}-m{k}", wire.HDF5), wire.HDF5, metrics=True)
                rt.append(dt)
                rtm.append(dtm)
                print(f"  {mode} repeat {k}: REST {dt:.2f} s (with metrics {dtm:.2f} s), library {u:.2f} s "
                      f"(+eval {ue:.2f} s)", flush=True)
            med = statistics.median
            # the ratio of each interleaved pair, then the median: robust to the machine's drift
            rows_over.append((mode, med(rt), med(lu), med([a / b for a, b in zip(rt, lu)]),
                              med(rtm), med(lue), med([a / b for a, b in zip(rtm, lue)])))
            for n in clients:
                res = concurrency(c.url, small, args.small_frames, n, max(8, 2 * n))
                res["mode"] = mode
                rows_conc.append(res)
                print(f"  {mode} {n} clients: {res['fps']:.2f} frames/s, p50 {res['p50']:.2f} s, "
                      f"p99 {res['p99']:.2f} s", flush=True)
        finally:
            c.stop()

    rows_tp, pairs = [], []
    if args.throughput_scenes > 0:
        mid = simulate("truck", frames=args.throughput_frames, seed=2, column_scale=args.throughput_scale)
        mpts = int(np.mean([f.num_points for f in mid.frames]))
        walls: dict[int, list[float]] = {1: [], 2: []}
        # rounds alternate 1 and 2 workers (a fresh cluster each), and the ratio is the median of
        # the rounds' paired ratios: one timing per worker count swung the ratio from 1.5 to 2.5
        for rnd in range(args.throughput_rounds):
            for nw in (1, 2):
                c = Cluster(tmp / f"tp{nw}-{rnd}", env={"HIMO_ESTIMATOR": "rigid", "HIMO_ESTIMATOR_OPTIONS": "threads=1"})
                try:
                    c.redis.start()
                    c.start_api()
                    for w in range(nw):
                        c.start_worker("ab"[w])
                    c.ready(nw)
                    post(c.url, unique(small, f"warm-tp{nw}-{rnd}", wire.ARRAYS), wire.ARRAYS)
                    bodies = [unique(mid, f"tp{nw}-{rnd}-{k}", wire.ARRAYS) for k in range(args.throughput_scenes)]
                    t0 = time.perf_counter()
                    with ThreadPoolExecutor(len(bodies)) as ex:
                        list(ex.map(lambda b: post(c.url, b, wire.ARRAYS, metrics=False), bodies))
                    wall = time.perf_counter() - t0
                    walls[nw].append(wall)
                    print(f"  scaling round {rnd}: {nw} worker(s), {len(bodies)} scenes: {wall:.1f} s, "
                          f"{len(bodies) * len(mid) / wall:.2f} frames/s", flush=True)
                finally:
                    c.stop()
            pairs.append(walls[1][-1] / walls[2][-1])
        for nw in (1, 2):
            wall = statistics.median(walls[nw])
            rows_tp.append((nw, args.throughput_scenes, wall, args.throughput_scenes * len(mid) / wall))

    lines = ["", f"### REST service (`python benchmarks/service.py --repeats {args.repeats}`), "
                 f"{time.strftime('%Y-%m-%d')}, 2-core CPU, estimator rigid", "",
             f"Overhead: 5-frame truck-rig scene, {npts} points/frame, HDF5 {len(big_h5) / 1e6:.1f} MB in; "
             f"medians of {args.repeats}; each repeat runs the library, then the REST calls.", "",
             "Ratios are the median over repeats of REST ÷ library of the same repeat.", "",
             "| server | REST, metrics=false (s) | library undistort_scene (s) | **ratio** | "
             "REST with CDE/MPE (s) | library undistort + 2× evaluate (s) | ratio |", "|---|---|---|---|---|---|---|"]
    for mode, rt, u, ratio, rtm, ue, ratio_m in rows_over:
        lines.append(f"| {mode} | {rt:.2f} | {u:.2f} | **{ratio:.2f}** | {rtm:.2f} | {ue:.2f} | {ratio_m:.2f} |")
    lines += ["", f"Concurrency: {args.small_frames}-frame scenes of {spts} points/frame (binary arrays), "
                  "each client sends its requests back to back.", "",
              "| server | clients | requests | frames/s | p50 latency (s) | p99 latency (s) |", "|---|---|---|---|---|---|"]
    for r in rows_conc:
        lines.append(f"| {r['mode']} | {r['clients']} | {r['requests']} | {r['fps']:.2f} | {r['p50']:.2f} | {r['p99']:.2f} |")
    if rows_tp:
        base = rows_tp[0][3]
        lines += ["", f"Scaling: {args.throughput_scenes} distinct {args.throughput_frames}-frame truck scenes of "
                      f"{mpts} points/frame (binary arrays) posted at once; each worker one process, "
                      "`rigid` threads=1; medians over rounds.", "",
                  "| Celery workers | scenes | wall (s) | frames/s | ÷ 1 worker (medians) |", "|---|---|---|---|---|"]
        for nw, n, wall, fps in rows_tp:
            lines.append(f"| {nw} | {n} | {wall:.1f} | {fps:.2f} | {fps / base:.2f} |")
        lines += ["", f"2 workers ÷ 1 worker, median of {len(pairs)} paired rounds: "
                      f"**{statistics.median(pairs):.2f}** (rounds: {', '.join(f'{p:.2f}' for p in pairs)})"]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.markdown:
        with open(args.markdown, "a") as f:
            f.write(text)


if __name__ == "__main__":
    main()
