"""ONNX export of a model file with a built-in parity check (reference-method.md §5.3).

:func:`export_onnx` traces :class:`~himo_lib.models.deflowpp.DeFlowPP` with the TorchScript
exporter (``dynamo=False``), dynamic point counts on all three inputs, writes the config and meta
as JSON ``metadata_props`` (read back by :func:`himo_lib.models.infer.load_flow_model`), checks the
graph for ScatterElements without ``reduction=add`` (the ``index_add_`` pitfall: last write wins,
silently wrong) and then runs ONNX Runtime on sample windows and compares with eager torch.
"""

from __future__ import annotations

import json
import os
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..errors import ConfigError, InputError
from .deflowpp import DeFlowPP, parameter_count
from .files import file_mode, file_sha256, load_model
from .infer import (ONNX_INPUTS, ONNX_META_CONFIG, ONNX_META_FORMAT, ONNX_META_META,
                    ONNX_META_PARAMETERS, ONNX_OUTPUT)

__all__ = ["ParityReport", "SampleParity", "export_onnx", "export_module", "sim_windows", "scene_windows",
           "check_scatter_reductions"]

ONNX_FORMAT = "himo-seflowpp-onnx/1"


@dataclass(frozen=True)
class SampleParity:
    """One sample window: pc0 point count and max |Δflow| (metres) between ORT and torch."""

    name: str
    points: int
    max_abs_m: float


@dataclass
class ParityReport:
    """Result of :func:`export_onnx`: ``ok`` when every sample is within ``tolerance_m``."""

    output: str
    opset: int
    tolerance_m: float
    samples: list[SampleParity] = field(default_factory=list)
    provider: str = "CPUExecutionProvider"

    @property
    def max_abs_m(self) -> float:
        return max((s.max_abs_m for s in self.samples), default=0.0)

    @property
    def ok(self) -> bool:
        return bool(self.samples) and self.max_abs_m <= self.tolerance_m

    def table(self) -> str:
        """Plain-text table: sample, points, max |Δ| m."""
        w = max([len("sample")] + [len(s.name) for s in self.samples])
        rows = [f"{'sample':<{w}} {'points':>8} {'max |Δ| m':>12}"]
        rows += [f"{s.name:<{w}} {s.points:>8d} {s.max_abs_m:>12.3e}" for s in self.samples]
        verdict = "OK" if self.ok else "FAIL"
        rows.append(f"max {self.max_abs_m:.3e} m, tolerance {self.tolerance_m:.1e} m: {verdict}")
        return "\n".join(rows)


def scene_windows(scene, indices: Sequence[int] | None = None, *, max_points: int | None = None,
                  seed: int = 0) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """3-frame windows (pch1 = i−1, pc0 = i, pc1 = i+1; at i = 0 pch1 is a copy of pc0, as the
    reference's loader clamps it) of a :class:`~himo_lib.types.Scene`, as
    the network wants them: ground removed (the frames' ``ground_mask``, kept as is when a frame
    has none), pc0 and pch1 moved into pc1's ego frame with ``ego_next_T_ego``.

    indices: the pc0 frames (default: every frame with both neighbours; [0] for a 2-frame scene). ``max_points`` keeps a
    seeded random subset of each frame (small test windows). Returns [(name, pc0, pc1, pch1)],
    float32 (N, 3) metres.
    """
    frames = scene.frames
    if len(frames) < 2:
        raise InputError("scene.frames", f"{len(frames)} frame(s); a window needs pc0 and pc1",
                         "pass a scene with at least 2 frames")
    if indices is None:
        indices = range(1, len(frames) - 1) if len(frames) >= 3 else [0]
    rng = np.random.default_rng(seed)

    def ground_free(k: int) -> np.ndarray:
        f = frames[k]
        pts = f.points[~f.ground_mask] if f.ground_mask is not None else f.points
        if max_points is not None and len(pts) > max_points:
            pts = pts[np.sort(rng.choice(len(pts), max_points, replace=False))]
        return np.asarray(pts, np.float64)

    def move(pts: np.ndarray, t: np.ndarray) -> np.ndarray:
        return (pts @ t[:3, :3].T + t[:3, 3]).astype(np.float32)

    out = []
    for i in indices:
        if not 0 <= i <= len(frames) - 2:
            raise InputError("indices", f"frame {i} has no next frame", f"use 0 … {len(frames) - 2}")
        t10 = np.asarray(frames[i].ego_next_T_ego, np.float64)        # T(1 ← 0)
        pc0 = move(ground_free(i), t10)
        pc1 = ground_free(i + 1).astype(np.float32)
        if i == 0:  # the reference clamps the past index at a scene's start: pch1 = pc0
            pch1 = pc0.copy()
        else:
            t0h = np.asarray(frames[i - 1].ego_next_T_ego, np.float64)    # T(0 ← h)
            pch1 = move(ground_free(i - 1), t10 @ t0h)
        out.append((f"{scene.scene_id}/{i}", pc0, pc1, pch1))
    return out


def sim_windows(n: int = 2, *, seed: int = 0, rig: str = "av2", scenario: str = "highway",
                max_points: int | None = None) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """``n`` windows of a small simulated scene (``n + 2`` frames), see :func:`scene_windows`."""
    from ..sim import simulate

    scene = simulate(rig, frames=n + 2, seed=seed, scenario=scenario)
    return scene_windows(scene, max_points=max_points, seed=seed)


def check_scatter_reductions(model_proto) -> None:
    """ConfigError when the graph has a ScatterElements/ScatterND without ``reduction=add``
    (``index_add_`` exports like that and silently keeps the last write)."""
    bad = []
    for node in model_proto.graph.node:
        if node.op_type in ("ScatterElements", "ScatterND"):
            red = next((a.s.decode() for a in node.attribute if a.name == "reduction"), "none")
            if red != "add":
                bad.append(f"{node.op_type}({node.name}, reduction={red})")
    if bad:
        raise ConfigError("ONNX graph has scatters without reduction=add (an index_add_-style "
                          f"pitfall, silently wrong): {', '.join(bad)}")


def _dummy_inputs(model: DeFlowPP) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(0)
    r = torch.tensor(model.config.point_cloud_range)
    lo, hi = r[:3], r[3:]
    return tuple(torch.rand(n, 3, generator=g) * (hi - lo) + lo for n in (64, 80, 72))


def export_module(model: DeFlowPP, output: str | os.PathLike, *, opset: int = 17,
                  meta: dict | None = None) -> Path:
    """Write the ONNX graph of ``model`` (eval mode) with himo metadata; atomic (tmp + rename)."""
    import onnx

    if opset < 16:
        raise ConfigError(f"opset {opset}: ScatterElements with reduction=add needs opset ≥ 16 "
                          "(fix: --opset 17)")
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    dyn = {name: {0: f"n_{name}"} for name in ONNX_INPUTS}
    dyn[ONNX_OUTPUT] = {0: "n_pc0"}
    fd, tmp = tempfile.mkstemp(prefix=f".{output.name}.", suffix=".tmp", dir=output.parent)
    os.close(fd)
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # the TorchScript exporter's deprecation notices are not actionable for users
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("ignore", FutureWarning)
            torch.onnx.export(model, _dummy_inputs(model), tmp, input_names=list(ONNX_INPUTS),
                              output_names=[ONNX_OUTPUT], dynamic_axes=dyn, opset_version=opset,
                              do_constant_folding=True, dynamo=False)
        proto = onnx.load(tmp)
        check_scatter_reductions(proto)
        props = {ONNX_META_FORMAT: ONNX_FORMAT,
                 ONNX_META_CONFIG: json.dumps(model.config.to_dict()),
                 ONNX_META_META: json.dumps(meta or {}),
                 ONNX_META_PARAMETERS: str(parameter_count(model))}
        del proto.metadata_props[:]
        for k, v in props.items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = k, v
        onnx.save(proto, tmp)
        os.chmod(tmp, file_mode())  # mkstemp makes 0600; workers run as another user
        os.replace(tmp, output)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return output


def parity(model: DeFlowPP, onnx_path: str | os.PathLike,
           samples: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray]],
           tolerance_m: float, opset: int = 17) -> ParityReport:
    """Run ORT (CPU) and eager torch on ``samples`` and compare (max |Δflow| per sample, m)."""
    from .infer import load_flow_model

    ort_model = load_flow_model(onnx_path, backend="onnx", device="cpu")
    report = ParityReport(output=str(onnx_path), opset=opset, tolerance_m=tolerance_m,
                          provider=ort_model.info.device)
    model = model.eval()
    for k, sample in enumerate(samples):
        if len(sample) == 3:
            name, (pc0, pc1, pch1) = f"sample{k}", sample
        elif len(sample) == 4:
            name, pc0, pc1, pch1 = sample
        else:
            raise InputError(f"samples[{k}]", f"has {len(sample)} items",
                             "pass (pc0, pc1, pch1) or (name, pc0, pc1, pch1)")
        got = ort_model.predict(pc0, pc1, pch1)
        with torch.no_grad():
            ref = model(*(torch.from_numpy(np.ascontiguousarray(a, np.float32))
                          for a in (pc0, pc1, pch1))).numpy()
        diff = float(np.max(np.abs(got - ref))) if len(ref) else 0.0
        if not np.isfinite(diff):
            diff = float("inf")
        report.samples.append(SampleParity(str(name), int(len(pc0)), diff))
    return report


def export_onnx(model_path: str | os.PathLike, output: str | os.PathLike, *, opset: int = 17,
                samples: list | None = None, tolerance_m: float = 1e-4) -> ParityReport:
    """Export the model file ``model_path`` (.pt) to ``output`` (.onnx) and check parity.

    samples: [(pc0, pc1, pch1)] or [(name, pc0, pc1, pch1)] float (N, 3) windows in pc1's frame,
    ground removed; default: two windows of a small simulated AV2 scene (:func:`sim_windows`).
    Returns the :class:`ParityReport`; ``report.ok`` is False when a sample exceeds
    ``tolerance_m`` metres (the file is still written, so it can be inspected).
    """
    if not (isinstance(tolerance_m, (int, float)) and tolerance_m >= 0):
        raise ConfigError(f"tolerance {tolerance_m!r} must be a number ≥ 0 (metres)")
    model_path = Path(model_path)
    if model_path.suffix.lower() == ".onnx":
        raise ConfigError(f"{str(model_path)!r} is already an ONNX file (fix: pass the .pt "
                          "model file)")
    model, meta = load_model(model_path)
    meta = dict(meta)
    meta.setdefault("name", model_path.stem)
    meta["exported_from"] = {"file": model_path.name, "sha256": file_sha256(model_path)}
    out = export_module(model, output, opset=opset, meta=meta)
    if samples is None:
        samples = sim_windows(2, max_points=20000)
    return parity(model, out, samples, float(tolerance_m), opset)
