"""Where ``rigid``'s per-cluster search spends its time: per method, in compiled kernels and in the
interpreter (issue 13: real time on one core).

Every numba kernel of :mod:`himo_lib.estimators._kernels` and the search's methods of
:class:`~himo_lib.estimators.rigid.RigidFlowEstimator` are wrapped with a timer for the run (the
process pinned to one core, ``threads=1``, ground withheld, frames in order, the first frame and
a warm-up pass not counted). A method's time includes its callees; "kernels" is the part spent
inside compiled kernels, "interpreter" the rest (Python and NumPy). The wrappers add ~0.3 µs a
call, so totals run a little above ``benchmarks/realtime.py``'s.

    python benchmarks/search_profile.py [--scenario urban] [--rig av2] [--frames 5] [--seed 0]
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import time
from pathlib import Path

if hasattr(os, "sched_setaffinity"):  # one core, before numpy / numba start threads
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from himo_lib.estimators import _kernels as K  # noqa: E402
from himo_lib.estimators import build_estimator, window  # noqa: E402
from himo_lib.estimators import rigid as R  # noqa: E402
from himo_lib.sim import simulate  # noqa: E402
from himo_lib.types import Scene  # noqa: E402

METHODS = ("_cluster_velocity", "_data", "_accept", "_refine", "_costs", "_vote", "_regions", "_quick_costs",
           "_axis_sweep", "_moving_part", "_resplit", "_match_candidates", "_vehicle_sized", "_partners",
           "_neighbour", "_reverse_screen", "_priors")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="urban")
    ap.add_argument("--rig", default="av2")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sc = simulate(rig=args.rig, frames=args.frames, seed=args.seed, scenario=args.scenario)
    scene = Scene(frames=tuple(f.with_(ground_mask=None) for f in sc.frames), sensor_period_s=sc.sensor_period_s,
                  scene_id=sc.scene_id, attrs=sc.attrs)
    warm = build_estimator("rigid", threads=1)
    for i in range(len(scene)):  # kernels loaded, caches filled
        warm.estimate(window(scene, i))

    in_kernels = [0.0]

    per_kernel, kernel_calls = collections.Counter(), collections.Counter()

    def kernel_timer(name, fn):
        def timed(*a, **kw):
            t = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                dt = time.perf_counter() - t
                in_kernels[0] += dt
                per_kernel[name] += dt
                kernel_calls[name] += 1
        return timed

    total, kernels, calls = collections.Counter(), collections.Counter(), collections.Counter()
    active: list[str] = []

    def method_timer(name, fn):
        def timed(*a, **kw):
            t, k = time.perf_counter(), in_kernels[0]
            active.append(name)
            try:
                return fn(*a, **kw)
            finally:
                active.pop()
                if name not in active:  # the outermost call of a recursive method only
                    total[name] += time.perf_counter() - t
                    kernels[name] += in_kernels[0] - k
                calls[name] += 1
        return timed

    saved = {}
    for name in dir(K):
        obj = getattr(K, name)
        if hasattr(obj, "py_func"):  # a numba dispatcher
            saved[(K, name)] = obj
            setattr(K, name, kernel_timer(name, obj))
    for name in METHODS:
        saved[(R.RigidFlowEstimator, name)] = getattr(R.RigidFlowEstimator, name)
        setattr(R.RigidFlowEstimator, name, method_timer(name, getattr(R.RigidFlowEstimator, name)))
    est = build_estimator("rigid", threads=1)
    # each search's outcome (what a faster path for one kind of cluster could save): the time of
    # every _cluster_velocity call (callees included) by how it ended
    outcome_t, outcome_n = collections.Counter(), collections.Counter()
    flags: dict = {}

    def accept_seen(fn):
        def seen(self, *a, **kw):
            m = fn(self, *a, **kw)
            flags["accepted" if m is not None else "refused"] = True
            return m
        return seen

    def by_outcome(fn):
        def classified(self, *a, **kw):
            flags.clear()
            shortcuts = est.stats.get("prior_shortcuts", 0)
            t = time.perf_counter()
            m, regions = fn(self, *a, **kw)
            dt = time.perf_counter() - t
            if m is not None:
                kind = "moving, from its prior (shortcut)" if est.stats.get("prior_shortcuts", 0) > shortcuts \
                    else "moving, searched"
            elif flags.get("refused"):
                kind = "static: a candidate refined and refused"
            elif regions:
                kind = "static: no candidate beat static"
            else:
                kind = "static: not searched (size, no region)"
            outcome_t[kind] += dt
            outcome_n[kind] += 1
            return m, regions
        return classified

    for name, wrap in (("_accept", accept_seen), ("_cluster_velocity", by_outcome)):
        if (R.RigidFlowEstimator, name) not in saved:
            saved[(R.RigidFlowEstimator, name)] = getattr(R.RigidFlowEstimator, name)
        setattr(R.RigidFlowEstimator, name, wrap(getattr(R.RigidFlowEstimator, name)))
    steps = collections.Counter()
    try:
        for i in range(len(scene)):
            if i == 1:  # frame 0 has no motion priors: not counted
                total.clear(), kernels.clear(), calls.clear(), steps.clear(), per_kernel.clear(), kernel_calls.clear()
                outcome_t.clear(), outcome_n.clear()
            est.estimate(window(scene, i))
            steps.update({k: v for k, v in est.last_timings.items() if k != "clusters_tried"})
    finally:
        for (owner, name), obj in saved.items():
            setattr(owner, name, obj)
    n = max(1, len(scene) - 1)
    print(f"`rigid` threads=1, one core; sim {args.scenario} {args.rig}, seed {args.seed}, frames 1–{len(scene) - 1}; "
          f"ms per frame. Steps: " + ", ".join(f"{k} {1e3 * v / n:.1f}" for k, v in steps.items()))
    print()
    print("| method (callees included) | total | kernels | interpreter | calls/frame |")
    print("|---|---|---|---|---|")
    for name, t in total.most_common():
        print(f"| `{name}` | {1e3 * t / n:.1f} | {1e3 * kernels[name] / n:.1f} | {1e3 * (t - kernels[name]) / n:.1f} | "
              f"{calls[name] / n:.0f} |")
    print()
    searched = sum(outcome_t.values()) or 1.0
    print("| cluster search ended as | searches/frame | ms/frame | ms/search | share |")
    print("|---|---|---|---|---|")
    for kind, t in outcome_t.most_common():
        print(f"| {kind} | {outcome_n[kind] / n:.1f} | {1e3 * t / n:.1f} | {1e3 * t / outcome_n[kind]:.2f} | "
              f"{100 * t / searched:.0f} % |")
    print()
    print("| kernel (called from Python) | ms/frame | calls/frame | µs/call |")
    print("|---|---|---|---|")
    for name, t in per_kernel.most_common(15):
        print(f"| `{name}` | {1e3 * t / n:.1f} | {kernel_calls[name] / n:.0f} | {1e6 * t / kernel_calls[name]:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
