"""Scene-flow estimators behind one interface, and their registry.

Adding an estimator = one module with a ``build(**cfg)`` factory + one line in :data:`REGISTRY`.
Modules are imported only when their estimator is requested, so heavy dependencies (torch,
onnxruntime) cost nothing to users of the others.
"""

from __future__ import annotations

import importlib

from ..errors import ConfigError
from .base import Estimator, FlowEstimate, FrameWindow, window

__all__ = ["REGISTRY", "DESCRIPTIONS", "DEFAULT_ESTIMATOR", "build_estimator", "available", "Estimator", "FlowEstimate",
           "FrameWindow", "window"]

#: name → "module:factory" (relative to this package).
REGISTRY: dict[str, str] = {
    "none": ".simple:build_none",
    "gt": ".simple:build_gt",
    "rigid": ".rigid:build",
    "rigid-da": ".rigid:build_da",
    "nsfp": ".nsfp:build",
    "file": ".fileflow:build",
    "seflowpp": ".seflowpp:build",
}

#: The estimator used when none is named (chosen by benchmarks/estimators.py; see docs/RESULTS.md).
DEFAULT_ESTIMATOR = "rigid"

DESCRIPTIONS: dict[str, str] = {
    "none": "ego-motion compensation only (no object motion correction; the baseline)",
    "gt": "oracle: the scene's ground-truth flow (needs GT in the input; for testing)",
    "rigid": ("fast training-free default: voxel clusters, time-aware velocity voting, "
              "outlier-count scoring and time-aware ICP with a yaw rate (SE(2) twist) against the "
              "neighbouring sweeps, static parts split off merged clusters, the previous frame's "
              "motions as a prior; reports each object's rigid motion"),
    "rigid-da": "'rigid' plus the distortion-aware intra-frame term (copies seen at different "
                "times within one sweep must coincide)",
    "file": ("bring your own flow: another model's per-frame flow read from the scene's HDF5 file "
             "(--flow-key KEY, e.g. seflowpp_best; full flow incl. ego motion unless --flow-kind residual)"),
    "nsfp": ("Neural Scene Flow Prior, optimised per frame (needs torch; no weights). On CPU it "
             "trains on a random subset of max_points=30000 points per cloud and is slow: "
             "3-8 min per simulated truck frame on 2 cores"),
    "seflowpp": ("SeFlow++ (DeFlow++ network, self-supervised): one forward pass per frame of a trained "
                 "model file (-O model=PATH or HIMO_MODEL; default the shipped compact model), ONNX Runtime "
                 "or torch (-O backend=onnx|torch); needs the torch extra"),
}


def available() -> list[str]:
    return list(REGISTRY)


def build_estimator(name: str, **cfg) -> Estimator:
    """Instantiate the estimator ``name`` with options ``cfg``; unknown names raise ConfigError."""
    spec = REGISTRY.get(name)
    if spec is None:
        raise ConfigError(f"unknown estimator {name!r}; choose one of: {', '.join(REGISTRY)}")
    module, _, factory = spec.partition(":")
    try:
        mod = importlib.import_module(module, __name__)
    except ImportError as exc:  # a missing optional dependency
        raise ConfigError(f"estimator {name!r} needs an optional dependency ({exc.name}); "
                          f"install it with: pip install 'himo[all]'") from exc
    return getattr(mod, factory)(**cfg)
