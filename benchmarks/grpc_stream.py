"""gRPC streaming benchmark: sustained frames/s and per-frame latency of ``StreamUndistort``.

A standalone server process (``python -m services.grpc.server``) on loopback; 1 and 4
concurrent vehicle streams replay a simulated truck scene (~118k points per frame) at the sensor
rate (10 Hz, ``--realtime`` pacing by frame timestamps), in centred and causal mode. Per
configuration it prints:

* sustained frames/s: all results of all streams / wall time from the first send to the last result;
* latency send→result (p50 / p99): client clock, from the frame's first chunk being handed to
  gRPC to its result arriving. Centred mode includes waiting for frame t+1 (one period at 10 Hz);
* capture→result (p50 / p99): from when the frame was *due* (captured by the vehicle) to its
  result. When the server cannot keep up, frames wait on the vehicle for credit, so this grows
  with the scene length while send→result stays bounded by the credit window;
* server compute p50: the library's own time per frame (``undistort_frame``), measured by the
  server in the same run; ``solo`` is the same library call measured in this process before the
  streams start (no contention);
* added latency p50 = per-frame (send→result − server compute): transport, (de)serialisation,
  queueing behind other frames and, in centred mode, the wait for the next frame.

A short unmeasured warm-up stream per mode runs first (connection set-up, server imports).

    python benchmarks/grpc_stream.py [--frames 10] [--streams 1,4] [--modes centred,causal]
                                     [--estimator rigid] [--credit 4] [--sessions memory,redis]
                                     [--markdown docs/grpc.md]

``--sessions memory,redis`` runs every configuration against a server whose sessions live in its
memory and one whose sessions live in Redis (resumable on any replica), in the same run.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from himo_lib.estimators import build_estimator  # noqa: E402
from himo_lib.pipeline import undistort_frame  # noqa: E402
from himo_lib.sim import simulate  # noqa: E402
from himo_lib.types import Scene  # noqa: E402
from services.grpc.client import stream_scene  # noqa: E402


def start_server(estimator: str, credit: int, workers: int, streams: int,
                 redis_url: str | None = None) -> tuple[subprocess.Popen, str]:
    """A standalone server; with ``redis_url`` its sessions live in Redis (HIMO_GRPC_SESSIONS=redis)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("HIMO_")}
    extra = ["--sessions", "redis", "--redis-url", redis_url] if redis_url else ["--sessions", "memory"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.grpc.server", "--port", "0", "--host", "127.0.0.1",
         "--estimator", estimator, "--credit", str(credit), "--workers", str(workers),
         "--max-streams", str(max(streams, 1)), *extra],
        cwd=REPO, stdout=subprocess.PIPE, text=True, env=env)
    line = proc.stdout.readline()
    if "listening on port" not in line:
        proc.kill()
        raise RuntimeError(f"server did not start: {line!r}")
    return proc, f"127.0.0.1:{int(line.split()[-1])}"


def run_config(scene, target: str, mode: str, n_streams: int, estimator: str) -> dict:
    results: list[list] = [[] for _ in range(n_streams)]
    errors: list[BaseException] = []
    barrier = threading.Barrier(n_streams + 1)

    def one(k: int) -> None:
        try:
            barrier.wait()
            for it in stream_scene(scene, target, mode=mode, realtime=True, estimator=estimator,
                                   session_id=f"bench-{mode}-{n_streams}-{k}-{os.getpid()}-{time.time_ns()}"):
                results[k].append((it, time.perf_counter()))
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=one, args=(k,)) for k in range(n_streams)]
    for t in threads:
        t.start()
    barrier.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    wall = max(ts for r in results for _, ts in r) - t0
    items = [it for r in results for it, _ in r]
    lat = np.array([i.latency_s for i in items])
    cap = np.array([i.capture_latency_s for i in items])
    comp = np.array([i.compute_s for i in items])
    return {"mode": mode, "streams": n_streams, "frames": len(items), "fps": len(items) / wall,
            "lat50": np.percentile(lat, 50), "lat99": np.percentile(lat, 99),
            "cap50": np.percentile(cap, 50), "cap99": np.percentile(cap, 99),
            "comp50": np.percentile(comp, 50), "added50": np.percentile(lat - comp, 50),
            "wall": wall}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10, help="frames per stream")
    ap.add_argument("--streams", default="1,4", help="comma-separated concurrent stream counts")
    ap.add_argument("--modes", default="centred,causal")
    ap.add_argument("--estimator", default="rigid")
    ap.add_argument("--rig", default="truck", choices=["truck", "av2"])
    ap.add_argument("--sensor-hz", type=float, default=10.0)
    ap.add_argument("--credit", type=int, default=4)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 2, help="server compute threads")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sessions", default="memory",
                    help="comma-separated session stores to compare in one run: memory, redis")
    ap.add_argument("--redis-url", default="redis://127.0.0.1:6379/11", help="Redis of --sessions redis")
    ap.add_argument("--markdown", type=Path, default=None, help="append the table to this file")
    ns = ap.parse_args(argv)
    stores = ns.sessions.split(",")
    streams = [int(s) for s in ns.streams.split(",")]
    modes = ns.modes.split(",")

    t0 = time.perf_counter()
    scene = simulate(ns.rig, frames=ns.frames, seed=ns.seed, sensor_hz=ns.sensor_hz)
    npts = int(np.mean([f.num_points for f in scene.frames]))
    print(f"simulated {ns.frames} {ns.rig} frames ({npts} points/frame) in {time.perf_counter() - t0:.1f} s",
          file=sys.stderr)
    est = build_estimator(ns.estimator)
    solo = []
    for i in range(min(3, len(scene))):
        t1 = time.perf_counter()
        undistort_frame(scene, i, est)
        solo.append(time.perf_counter() - t1)
    solo50 = float(np.median(solo))

    rows = []
    for store in stores:
        proc, target = start_server(ns.estimator, ns.credit, ns.workers, max(streams),
                                    ns.redis_url if store == "redis" else None)
        try:
            # warm-up (not measured): first connection, imports and estimator caches in the server
            warm = Scene(frames=scene.frames[:2], sensor_period_s=scene.sensor_period_s)
            for mode in modes:
                list(stream_scene(warm, target, mode=mode, estimator=ns.estimator))
            for mode in modes:
                for n in streams:
                    print(f"running {store} {mode} x{n} ...", file=sys.stderr)
                    rows.append({**run_config(scene, target, mode, n, ns.estimator), "store": store})
        finally:
            proc.terminate()
            proc.wait(30)

    ms = lambda s: f"{s * 1e3:.0f}"  # noqa: E731
    lines = [
        f"gRPC StreamUndistort, estimator `{ns.estimator}`, {ns.rig} rig ({npts} points/frame), "
        f"{ns.frames} frames/stream sent at {ns.sensor_hz:g} Hz, credit {ns.credit}, "
        f"{ns.workers} server compute threads; {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()}. Library compute solo "
        f"(same run, no contention): p50 {ms(solo50)} ms/frame.",
        "",
        "| sessions | mode | streams | frames | sustained frames/s (all streams) | send→result p50 / p99 ms "
        "| capture→result p50 / p99 ms | server compute p50 ms | added latency p50 ms |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['store']} | {r['mode']} | {r['streams']} | {r['frames']} | {r['fps']:.2f} "
                     f"| {ms(r['lat50'])} / {ms(r['lat99'])} | {ms(r['cap50'])} / {ms(r['cap99'])} "
                     f"| {ms(r['comp50'])} | {ms(r['added50'])} |")
    table = "\n".join(lines)
    print(table)
    if ns.markdown is not None:
        with open(ns.markdown, "a") as f:
            f.write("\n" + table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
