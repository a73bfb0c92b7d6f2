"""DeFlow++ inference latency (issue 12): seconds per window of the ``compact`` and ``full``
networks, ONNX Runtime and eager torch, on CPU (and on CUDA when present).

Window: three consecutive frames of a simulated AV2-rig **urban** scene (``himo_lib.sim``),
pc0 and pch1 moved into pc1's frame. The network's input is ground-removed; to reach the
``--points`` target per frame (default 120k, about an AV2 sweep) the non-ground points are
topped up with ground points (the simulated rig gives ~95k non-ground of ~111k per frame; the
cost depends on the count, not on what the points are). The table states the counts used.

Each row: median of ``--runs`` (≥ 5) timed forward passes after ``--warmup`` untimed ones,
wall time and process CPU time (all threads; the load-robust figure on a shared machine), weights random (latency does not depend on them). Threads: torch
``set_num_threads(os.cpu_count())``, ORT ``intra_op_num_threads = os.cpu_count()``.

    .venv/bin/python benchmarks/models.py                 # all rows
    .venv/bin/python benchmarks/models.py --presets compact --runs 7
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from himo_lib.models.config import get_preset  # noqa: E402
from himo_lib.models.deflowpp import DeFlowPP, parameter_count  # noqa: E402
from himo_lib.models.export import export_module  # noqa: E402
from himo_lib.models.files import save_model  # noqa: E402
from himo_lib.models.infer import TorchFlowModel, load_flow_model  # noqa: E402
from himo_lib.sim import simulate  # noqa: E402


def window(points: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pc0, pc1, pch1) float32, pc1's frame, ~``points`` per frame (see the module docstring)."""
    scene = simulate("av2", frames=3, seed=seed, scenario="urban")
    rng = np.random.default_rng(seed)

    def pick(f) -> np.ndarray:
        ng = np.flatnonzero(~f.ground_mask)
        g = np.flatnonzero(f.ground_mask)
        if len(ng) >= points:
            idx = rng.choice(ng, points, replace=False)
        else:
            idx = np.concatenate([ng, rng.choice(g, min(len(g), points - len(ng)), replace=False)])
        return f.points[np.sort(idx)].astype(np.float64)

    def move(p, t):
        return (p @ t[:3, :3].T + t[:3, 3]).astype(np.float32)

    fh, f0, f1 = scene.frames
    t10 = np.asarray(f0.ego_next_T_ego, np.float64)
    t0h = np.asarray(fh.ego_next_T_ego, np.float64)
    return move(pick(f0), t10), pick(f1).astype(np.float32), move(pick(fh), t10 @ t0h)


def time_it(fn, warmup: int, runs: int) -> tuple[float, float]:
    """(median wall s, median process CPU s) of ``runs`` calls after ``warmup`` ones. CPU time
    (all threads of this process) is the load-robust figure on a shared machine: wall time there
    also counts the time other processes hold the cores."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(runs):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return statistics.median(wall), statistics.median(cpu)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["compact", "full"])
    ap.add_argument("--points", type=int, default=120_000)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--no-torch", action="store_true", help="skip the eager torch rows")
    args = ap.parse_args(argv)
    if args.runs < 5:
        ap.error("--runs must be ≥ 5 (the table reports medians)")
    threads = os.cpu_count() or 1
    torch.set_num_threads(threads)
    pc0, pc1, pch1 = window(args.points)
    print(f"window: pc0 {len(pc0)}, pc1 {len(pc1)}, pch1 {len(pch1)} points "
          f"(simulated AV2-rig urban scene); threads {threads}; torch {torch.__version__}")
    import onnxruntime as ort

    print(f"onnxruntime {ort.__version__}, providers {ort.get_available_providers()}; "
          f"median of {args.runs} after {args.warmup} warm-up")
    rows = []
    cuda = torch.cuda.is_available()
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets:
            torch.manual_seed(0)
            model = DeFlowPP(get_preset(preset)).eval()
            pt = save_model(Path(tmp) / f"{preset}.pt", model)
            onnx_path = export_module(model, Path(tmp) / f"{preset}.onnx")
            size = os.path.getsize(onnx_path) / 1e6
            n = parameter_count(model)
            devices = ["cpu"] + (["cuda"] if "CUDAExecutionProvider" in
                                 ort.get_available_providers() else [])
            for dev in devices:
                fm = load_flow_model(onnx_path, backend="onnx", device=dev, threads=threads)
                s, c = time_it(lambda: fm.predict(pc0, pc1, pch1), args.warmup, args.runs)
                rows.append((preset, f"onnx {fm.info.device}", s, c, n, size))
                print(f"  {preset:<8} {rows[-1][1]:<28} {s:8.3f} s (cpu {c:.3f} s)", flush=True)
            if args.no_torch:
                continue
            for dev in ["cpu"] + (["cuda"] if cuda else []):
                fm = (TorchFlowModel.from_module(model.to(dev)) if dev == "cuda"
                      else load_flow_model(pt, backend="torch", device="cpu"))

                def run(fm=fm):
                    fm.predict(pc0, pc1, pch1)
                    if dev == "cuda":
                        torch.cuda.synchronize()

                s, c = time_it(run, args.warmup, args.runs)
                rows.append((preset, f"torch {dev}", s, c, n, size))
                print(f"  {preset:<8} {rows[-1][1]:<28} {s:8.3f} s (cpu {c:.3f} s)", flush=True)
    print()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average (1 min) at the end: {load:.2f} on {threads} cores")
    print("| preset | backend / device | wall s / window | CPU s / window | parameters | ONNX MB |")
    print("| --- | --- | ---: | ---: | ---: | ---: |")
    for preset, backend, s, c, n, size in rows:
        print(f"| {preset} | {backend} | {s:.3f} | {c:.3f} | {n:,} | {size:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
