"""The default estimator of a past commit against the working tree, in one process (issue 13).

This machine's speed drifts by up to ~1.7× over minutes (other tenants of the host), so two runs of
``benchmarks/realtime.py`` a minute apart disagree by more than most changes gain. Here both
versions run in the same process on one pinned core, alternated scene by scene (the order swapped
every repetition), so drift hits both alike; the table gives each one's median s/frame and the
median of the per-repetition ratios. ``rigid`` with ``threads=1``, ground withheld on the simulated
scenes (fitted inside the estimator, as end to end), frames in order; the scene read, the
compensation and the first-call compile are not counted.

The base commit's ``himo_lib`` is extracted (``git archive``) as package ``himo_base`` into a
temporary folder (its numba kernels compile there once, ~1 min); the working tree's is imported
as ``himo_lib``. ``same flow`` compares the two versions' residual flow and dynamic masks bit for bit.

    python benchmarks/ab_estimator.py --base a352a54 [--reps 5] [--frames 5] [--data ../shared/data]
                                      [--scenes highway,real] [--new-options prior_icp_gates=0]
"""

from __future__ import annotations

import argparse
import importlib
import io
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

if hasattr(os, "sched_setaffinity"):  # one core, before numpy / numba start threads
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
AV2_LOG = "av2_sensor_test_logs/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def extract(rev: str, into: Path) -> None:
    """``himo_lib`` of commit ``rev`` as the package ``himo_base`` under ``into`` (its imports
    inside the package are relative, so the copy imports itself, not the working tree)."""
    blob = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev, "himo_lib"],
                          check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        tar.extractall(into, filter="data")
    (into / "himo_lib").rename(into / "himo_base")


def scenes_of(pkg: str, frames: int, data: Path) -> dict:
    sim = importlib.import_module(pkg + ".sim")
    types = importlib.import_module(pkg + ".types")
    out = {}
    for scenario in ("highway", "urban"):
        for rig in ("av2", "truck"):
            sc = sim.simulate(rig=rig, frames=frames, seed=0, scenario=scenario)
            out[f"sim {scenario} {rig}"] = types.Scene(
                frames=tuple(f.with_(ground_mask=None) for f in sc.frames), sensor_period_s=sc.sensor_period_s,
                scene_id=sc.scene_id, attrs=sc.attrs)
    if (data / AV2_LOG).is_dir():
        out["real AV2 log (map ground)"] = importlib.import_module(pkg + ".io.av2").read_av2_log(data / AV2_LOG)
    return out


def run(pkg: str, scene, options: dict | None = None) -> tuple[float, list]:
    est = importlib.import_module(pkg + ".estimators")
    e = est.build_estimator("rigid", threads=1, **(options or {}))
    flows = []
    t = time.perf_counter()
    for i in range(len(scene)):
        flows.append(e.estimate(est.window(scene, i)))
    return (time.perf_counter() - t) / len(scene), flows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", required=True, help="commit to compare the working tree with")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--scenes", default="", help="comma-separated words: only the scenes whose name holds one")
    ap.add_argument("--new-options", default="", help="key=value,... options of the working tree's `rigid` "
                    "(e.g. an option that restores the base's behaviour: the exact part of a change)")
    args = ap.parse_args()
    new_opts = {}
    for kv in filter(None, args.new_options.split(",")):
        key, _, value = kv.partition("=")
        new_opts[key.strip()] = json.loads(value)
    sys.path.insert(0, str(ROOT))
    tmp = Path(tempfile.mkdtemp(prefix="himo_ab_"))
    extract(args.base, tmp)
    sys.path.insert(0, str(tmp))
    pkgs = ("himo_base", "himo_lib")
    scenes = {p: scenes_of(p, args.frames, args.data) for p in pkgs}
    words = [w for w in args.scenes.split(",") if w]
    names = [n for n in scenes["himo_lib"] if not words or any(w in n for w in words)]
    if not names:
        ap.error(f"--scenes {args.scenes!r} matches none of {list(scenes['himo_lib'])}")
    same = {}
    for name in names:  # compile, warm the caches, compare the flows
        _, fb = run("himo_base", scenes["himo_base"][name])
        _, fn = run("himo_lib", scenes["himo_lib"][name], new_opts)
        same[name] = all(np.array_equal(a.residual_flow, b.residual_flow) and np.array_equal(a.dynamic, b.dynamic)
                         for a, b in zip(fb, fn))
    times: dict = {}
    for r in range(args.reps):
        for name in names:
            for p in (pkgs if r % 2 == 0 else pkgs[::-1]):
                times.setdefault((p, name), []).append(run(p, scenes[p][name], new_opts if p == "himo_lib" else None)[0])
    opts = f" with {args.new_options}" if new_opts else ""
    print(f"base {args.base} vs working tree{opts}; {args.reps} alternated repetitions, {args.frames} frames, one core, "
          f"`rigid` threads=1; date {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}\n")
    print("| data | base s/frame | new s/frame | new ÷ base | same flow |")
    print("|---|---|---|---|---|")
    for name in names:
        b, n = times[("himo_base", name)], times[("himo_lib", name)]
        ratio = statistics.median(y / x for x, y in zip(b, n))
        print(f"| {name} | {statistics.median(b):.3f} | {statistics.median(n):.3f} | {ratio:.2f} | "
              f"{'yes' if same[name] else 'no'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
