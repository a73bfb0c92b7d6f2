"""Where should stream frames be computed: in the gRPC replica, or on the Celery workers?

The same frames, ~120k points each, estimated in order with ``rigid`` (one cluster thread, so the
two placements get the same CPU), measured in one run (medians over frames):

* ``replica``: what a gRPC replica does — one estimator per session, each frame's data
  (ground fit, clusters, KD-tree) computed once and reused by the three windows it is in, motion
  priors carried from frame to frame; plus, with ``--redis-url``, the session store's writes of
  the frame and the result (claim-check blobs) that make the stream resumable on another replica;
* ``worker task``: what one Celery task per frame would have to do — the frames of the window
  (t−1, t, t+1) serialised and put in Redis, read back on the worker, a fresh estimator (the
  frame data of all three frames computed again, no prior from frame t−1: the results
  *differ* from the replica's and the library's unless the state is shipped too), the result
  serialised through Redis back to the replica. Celery's own broker round trip (~ms) is not
  counted: this is a lower bound of that placement.

It also prints how far the task's flow is from the in-order run (max |Δflow|): the priors matter.

    python benchmarks/stream_placement.py [--frames 6] [--rig truck] [--redis-url redis://127.0.0.1:6379/11]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from himo_lib.estimators import build_estimator, window  # noqa: E402
from himo_lib.pipeline import compensate_frame  # noqa: E402
from himo_lib.sim import simulate  # noqa: E402
from services.grpc import wire  # noqa: E402
from services.grpc.chunks import decode_frame_bytes  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--rig", default="truck", choices=["truck", "av2"])
    ap.add_argument("--scenario", default="highway", choices=["highway", "urban"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--redis-url", default=None, help="Redis for the blob round trips (default: none measured)")
    ap.add_argument("--markdown", type=Path, default=None, help="append the table to this file")
    ns = ap.parse_args(argv)
    scene = simulate(ns.rig, frames=ns.frames, seed=ns.seed, scenario=ns.scenario)
    npts = int(np.mean([f.num_points for f in scene.frames]))
    r = None
    if ns.redis_url:
        import redis

        r = redis.Redis.from_url(ns.redis_url)
        r.ping()
    payloads = [wire.frame_to_proto(f, with_gt=False).SerializeToString() for f in scene.frames]

    # replica: one estimator, frames in order (the stream path: undistort_frame per window)
    est = build_estimator("rigid", threads=1)
    rep_compute, rep_store, rep_flows = [], [], []
    for i in range(len(scene)):
        t0 = time.perf_counter()
        fe = est.estimate(window(scene, i))
        res = compensate_frame(scene.frames[i], fe, scene.sensor_period_s)
        rep_compute.append(time.perf_counter() - t0)
        rep_flows.append(fe.residual_flow)
        out = wire.output_to_proto(res, scene.frames[i].timestamp_ns, 0.0).SerializeToString()
        if r is not None:  # the session store: the frame on arrival, the result before it is sent
            t1 = time.perf_counter()
            r.hset("bench:placement:frames", str(i), payloads[i])
            r.hset("bench:placement:results", str(i), out)
            rep_store.append(time.perf_counter() - t1)

    # worker task per frame: window through Redis, a fresh estimator, the result back
    task_compute, task_io, dflow = [], [], []
    for i in range(len(scene)):
        seqs = [q for q in (i - 1, i, i + 1) if 0 <= q < len(scene)]
        t0 = time.perf_counter()
        if r is not None:
            for q in seqs:
                r.set(f"bench:placement:in:{q}", payloads[q])
            blobs = [r.get(f"bench:placement:in:{q}") for q in seqs]
        else:
            blobs = [payloads[q] for q in seqs]
        frames = [decode_frame_bytes(q, b)[0] for q, b in zip(seqs, blobs)]
        t1 = time.perf_counter()
        from himo_lib.types import Scene

        sub = Scene(frames=tuple(frames), sensor_period_s=scene.sensor_period_s)
        k = seqs.index(i)
        fresh = build_estimator("rigid", threads=1)
        fe = fresh.estimate(window(sub, k))
        res = compensate_frame(frames[k], fe, scene.sensor_period_s)
        t2 = time.perf_counter()
        out = wire.output_to_proto(res, frames[k].timestamp_ns, 0.0).SerializeToString()
        if r is not None:
            r.set("bench:placement:out", out)
            wire.output_from_proto(wire.pb.FrameOutput.FromString(r.get("bench:placement:out")))
        t3 = time.perf_counter()
        task_compute.append(t2 - t1)
        task_io.append((t1 - t0) + (t3 - t2))
        dflow.append(float(np.abs(fe.residual_flow - rep_flows[i]).max()))
    if r is not None:
        r.delete("bench:placement:frames", "bench:placement:results", "bench:placement:out",
                 *[f"bench:placement:in:{q}" for q in range(len(scene))])

    med = lambda xs: statistics.median(xs) if xs else float("nan")  # noqa: E731
    ms = lambda s: f"{s * 1e3:.0f}"  # noqa: E731
    rep_total = med(rep_compute) + (med(rep_store) if rep_store else 0.0)
    task_total = med(task_compute) + med(task_io)
    lines = [
        f"Stream frame placement, `rigid` threads=1, {ns.rig} {ns.scenario} ({npts} points/frame, "
        f"{len(scene)} frames, seed {ns.seed}); blobs through {'Redis ' + ns.redis_url if r else 'memory only'}; "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; "
        f"{time.strftime('%Y-%m-%d')}. Medians over frames, ms/frame.",
        "",
        "| placement | compute | blobs (Redis, (de)serialise) | total | ÷ replica | max \\|Δflow\\| vs in-order run |",
        "|---|---:|---:|---:|---:|---:|",
        f"| gRPC replica (frame data reused, priors carried; session store) | {ms(med(rep_compute))} "
        f"| {ms(med(rep_store)) if rep_store else '—'} | {ms(rep_total)} | 1.00 | 0 |",
        f"| one worker task per frame (3 frames in, fresh estimator, result out) | {ms(med(task_compute))} "
        f"| {ms(med(task_io))} | {ms(task_total)} | {task_total / rep_total:.2f} | {max(dflow):.2f} m |",
    ]
    table = "\n".join(lines)
    print(table)
    if ns.markdown is not None:
        with open(ns.markdown, "a") as f:
            f.write("\n" + table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
