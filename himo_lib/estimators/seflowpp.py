"""``seflowpp``: SeFlow++ — a trained DeFlow++ network, one forward pass per frame (issue 12).

The network (:mod:`himo_lib.models`; reference-method.md §5) sees three ground-removed clouds in
the ego frame of the sweep after frame t and predicts the residual flow of frame t's points
(:mod:`himo_lib.models.inputs` builds them, brings the prediction back into frame t's axes and
handles the edge windows: the first frame's history is a copy of frame t, the last frame is
time-mirrored and its prediction negated, i.e. the backward motion under constant velocity that
:class:`~himo_lib.estimators.base.FlowEstimate` asks for). Ground points and points outside the
network's range get zero residual flow, as the reference's ``seflowpp_best`` gives them pose flow
only (reference-method.md §1.2).

The model file (``.onnx`` run by ONNX Runtime, or ``.pt`` run by torch; ``backend="auto"`` picks by
the suffix) is loaded once per process and kept, per (path, backend, device, file version): a
service worker, a CLI run over many frames and the gRPC sessions of one process share it.

    himo undistort scene.h5 -o r.h5 -e seflowpp                       # the shipped compact model
    himo undistort scene.h5 -o r.h5 -e seflowpp -O model=my.onnx -O backend=onnx

``dynamic``: ‖residual flow over one period‖ > ``dynamic_threshold_m`` · T / 0.1 s. The threshold is
given per 0.1 s because that is how the reference states it (0.05 m per 0.1 s = 0.5 m/s, the
scene-flow v1 dynamic threshold, reference-method.md §7.1; :data:`~himo_lib.estimators.simple.DYNAMIC_SPEED_MPS`
of the other estimators): scaling by the sensor period keeps the same *speed* threshold on a 20 Hz
or 5 Hz rig, where a fixed distance per period would call slow objects static at 20 Hz and fast
noise dynamic at 5 Hz.
"""

from __future__ import annotations

import logging
import math
import os
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

import numpy as np

from ..errors import ConfigError
from .base import FlowEstimate, FrameWindow

if TYPE_CHECKING:  # pragma: no cover
    from ..models.infer import FlowModel

__all__ = ["SeFlowPPEstimator", "build", "load_cached", "default_model_path", "SHIPPED_MODEL", "BACKENDS",
           "OPTION_TYPES", "OPTION_DEFAULTS", "check_options"]

log = logging.getLogger(__name__)

#: the compact model shipped with the package (the default model)
SHIPPED_MODEL = Path(__file__).resolve().parents[1] / "models" / "weights" / "seflowpp-compact.onnx"
BACKENDS = ("auto", "onnx", "torch")
#: the period the threshold is stated over (module doc)
THRESHOLD_PERIOD_S = 0.1
DEFAULT_DYNAMIC_THRESHOLD_M = 0.05

#: the options of ``build`` (for ``himo options seflowpp`` and ``-O KEY=VALUE``)
OPTION_TYPES: dict[str, type] = {"model": str, "backend": str, "device": str, "dynamic_threshold_m": float}
OPTION_DEFAULTS: dict[str, Any] = {"model": None, "backend": "auto", "device": "auto",
                                   "dynamic_threshold_m": DEFAULT_DYNAMIC_THRESHOLD_M}

_cache_lock = threading.Lock()
_cache: dict[tuple, "FlowModel"] = {}


def default_model_path() -> Path:
    """The model used when none is named: ``HIMO_MODEL``, else the shipped compact model."""
    env = os.environ.get("HIMO_MODEL")
    return Path(env) if env else SHIPPED_MODEL


def _resolve(model: Optional[str | os.PathLike]) -> Path:
    path = Path(model) if model not in (None, "") else default_model_path()
    if not path.is_file():
        if model in (None, ""):
            raise ConfigError(f"seflowpp: no model file at {path}; pass --option model=PATH or set HIMO_MODEL")
        raise ConfigError(f"seflowpp: option model={str(model)!r}: no model file there; pass --option "
                          f"model=PATH of a .onnx or .pt model (himo export-onnx writes one)")
    return path


def check_options(opts: dict) -> None:
    """Range checks of ``seflowpp`` options (ConfigError naming the option and what is allowed)."""
    b = opts.get("backend")
    if b is not None and b not in BACKENDS:
        raise ConfigError(f"option 'backend' of estimator 'seflowpp': {b!r}; choose one of {', '.join(BACKENDS)}")
    t = opts.get("dynamic_threshold_m")
    if t is not None and not (isinstance(t, (int, float)) and math.isfinite(t) and t > 0):
        raise ConfigError(f"option 'dynamic_threshold_m' of estimator 'seflowpp': {t!r} must be a positive "
                          f"number of metres per 0.1 s (default {DEFAULT_DYNAMIC_THRESHOLD_M})")
    d = opts.get("device")
    if d is not None and (not isinstance(d, str) or not d.strip()):
        raise ConfigError("option 'device' of estimator 'seflowpp': give auto, cpu or cuda")


def load_cached(model: Optional[str | os.PathLike] = None, backend: str = "auto", device: str = "auto") -> "FlowModel":
    """The loaded model file ``model`` (default :func:`default_model_path`), once per process per
    (path, backend, device, file size and mtime): a replaced file is loaded again.

    Raises:
        ConfigError: no file there, a file that is not a model, an unknown backend.
    """
    check_options({"backend": backend, "device": device})
    path = _resolve(model).resolve()
    st = path.stat()
    key = (str(path), backend, device, st.st_size, st.st_mtime_ns)
    with _cache_lock:
        fm = _cache.get(key)
        if fm is None:
            from ..models.infer import load_flow_model

            fm = load_flow_model(path, backend=backend, device=device)
            _cache[key] = fm
            log.info("seflowpp: loaded %s (%s backend)", path.name, fm.info.backend)
    return fm


class SeFlowPPEstimator:
    """Residual flow of frame t from a trained SeFlow++ network (module doc).

    Args:
        flow_model: a loaded :class:`himo_lib.models.infer.FlowModel` (``load_cached`` /
            ``load_flow_model``).
        dynamic_threshold_m: metres per 0.1 s above which a point is dynamic (module doc).
    """

    name = "seflowpp"

    def __init__(self, flow_model: "FlowModel", dynamic_threshold_m: float = DEFAULT_DYNAMIC_THRESHOLD_M) -> None:
        check_options({"dynamic_threshold_m": dynamic_threshold_m})
        self.flow_model = flow_model
        self.dynamic_threshold_m = float(dynamic_threshold_m)
        self._ground: dict[int, tuple[Any, np.ndarray]] = {}  # id(frame) -> (frame, mask): last 3 frames

    def _ground_of(self, frame) -> Optional[np.ndarray]:
        if frame is None:
            return None
        hit = self._ground.get(id(frame))
        if hit is not None and hit[0] is frame:
            return hit[1]
        from ..models.inputs import frame_ground

        g = frame_ground(frame)
        self._ground[id(frame)] = (frame, g)  # the frame is kept with it, so its id is not reused
        while len(self._ground) > 3:
            self._ground.pop(next(iter(self._ground)))
        return g

    def estimate(self, window: FrameWindow) -> FlowEstimate:
        """Frame t's residual flow, (N, 3) float32 metres over one period in frame t's axes (0 on
        ground and out-of-range points), ``dynamic`` (N,) bool; no object motions."""
        from ..models.inputs import network_inputs

        ground = (self._ground_of(window.prev), self._ground_of(window.cur), self._ground_of(window.next))
        inp = network_inputs(window, self.flow_model.config, ground=ground)
        n = window.cur.num_points
        if inp.pc0.shape[0] == 0:  # every point is ground or out of range
            return FlowEstimate(np.zeros((n, 3), np.float32), np.zeros(n, bool))
        flow = self.flow_model.predict(inp.pc0, inp.pc1, inp.pch1)
        residual = inp.residual_flow(flow)
        limit = self.dynamic_threshold_m * window.sensor_period_s / THRESHOLD_PERIOD_S
        dynamic = np.linalg.norm(residual, axis=1) > limit
        return FlowEstimate(residual, dynamic)


def build(model: Optional[str] = None, backend: str = "auto", device: str = "auto",
          dynamic_threshold_m: float = DEFAULT_DYNAMIC_THRESHOLD_M) -> SeFlowPPEstimator:
    """``seflowpp`` (options ``model`` = a .onnx/.pt file, default ``HIMO_MODEL`` or the shipped
    compact model; ``backend`` = auto|onnx|torch; ``device`` = auto|cpu|cuda;
    ``dynamic_threshold_m``). The model is loaded once per process (:func:`load_cached`)."""
    check_options({"backend": backend, "device": device, "dynamic_threshold_m": dynamic_threshold_m})
    return SeFlowPPEstimator(load_cached(model, backend=backend, device=device), dynamic_threshold_m)
