"""Loading a model file (``.pt`` or ``.onnx``) for inference, with torch or ONNX Runtime.

What the estimator and the workers use::

    model = load_flow_model("compact.onnx")        # backend/device "auto"
    flow = model.predict(pc0, pc1, pch1)           # (N0, 3) float32 residual flow, metres / period
    model.info.to_dict()                           # name, version (sha256), backend, device …

Inputs of :meth:`FlowModel.predict` are (N, 3) float32/float64 numpy arrays, all in pc1's ego
frame, ground removed (the caller does both); points outside the model's ``point_cloud_range`` or
non-finite get exactly 0. ``.onnx`` files carry their config and meta as JSON in the model's
``metadata_props`` (written by :func:`himo_lib.models.export.export_onnx`), so the ONNX path
needs onnxruntime and numpy only; torch is imported only by the torch backend.
"""

from __future__ import annotations

import abc
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, InputError
from .config import ModelConfig

__all__ = ["ModelInfo", "FlowModel", "TorchFlowModel", "OnnxFlowModel", "load_flow_model",
           "ONNX_META_CONFIG", "ONNX_META_META", "ONNX_META_FORMAT", "ONNX_META_PARAMETERS",
           "ONNX_INPUTS", "ONNX_OUTPUT"]

ONNX_META_FORMAT = "himo.format"
ONNX_META_CONFIG = "himo.config"
ONNX_META_META = "himo.meta"
ONNX_META_PARAMETERS = "himo.parameters"
ONNX_INPUTS = ("pc0", "pc1", "pch1")
ONNX_OUTPUT = "flow"

_BACKENDS = ("auto", "torch", "onnx")
_DEVICES = ("auto", "cpu", "cuda")


@dataclass(frozen=True)
class ModelInfo:
    """What ran: ``version`` is the sha256 of the model file ("unsaved" for in-memory models),
    ``backend`` "onnx" or "torch", ``device`` the torch device or the ORT execution provider."""

    name: str
    version: str
    preset: str
    parameters: int
    trained_on: str
    backend: str
    device: str
    path: str

    def to_dict(self) -> dict:
        return asdict(self)


def _as_points(name: str, a: Any) -> np.ndarray:
    arr = np.asarray(a)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(name, f"shape {arr.shape} is not (N, 3)", "pass xyz only, one row per point")
    if arr.dtype not in (np.float32, np.float64):
        raise InputError(name, f"dtype {arr.dtype} is not float32/float64", "pass float xyz in metres")
    return np.ascontiguousarray(arr, dtype=np.float32)


class FlowModel(abc.ABC):
    """A loaded flow network: ``.config``, ``.info`` and :meth:`predict`."""

    config: ModelConfig
    info: ModelInfo

    def predict(self, pc0: np.ndarray, pc1: np.ndarray, pch1: np.ndarray) -> np.ndarray:
        """Residual flow (N0, 3) float32 in metres per sensor period for every pc0 point.

        pc0, pc1, pch1: (N, 3) float32/float64, pc1's ego frame, ground removed. Points outside
        ``config.point_cloud_range`` (or non-finite) get 0.
        """
        a0, a1, ah = (_as_points(n, v) for n, v in zip(ONNX_INPUTS, (pc0, pc1, pch1)))
        if a0.shape[0] == 0:
            return np.zeros((0, 3), np.float32)
        out = np.asarray(self._predict(a0, a1, ah), dtype=np.float32)
        if out.shape != a0.shape:  # pragma: no cover  (a broken model file)
            raise ConfigError(f"model {self.info.name!r} returned shape {out.shape} for "
                              f"{a0.shape[0]} points")
        return out

    @abc.abstractmethod
    def _predict(self, pc0: np.ndarray, pc1: np.ndarray, pch1: np.ndarray) -> np.ndarray:
        """Backend call on validated float32 (N, 3) arrays, N0 ≥ 1."""


def _torch_device(device: str):
    import torch

    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device 'cuda' asked for, but torch sees no CUDA device "
                          "(fix: use device 'cpu' or 'auto')")
    return torch.device("cuda" if device in ("auto", "cuda") and torch.cuda.is_available()
                        else "cpu")


class TorchFlowModel(FlowModel):
    """A :class:`~himo_lib.models.deflowpp.DeFlowPP` run in eager PyTorch."""

    def __init__(self, module: Any, info: ModelInfo) -> None:
        self.module = module
        self.config = module.config
        self.info = info

    @classmethod
    def from_module(cls, module: Any, *, name: str = "in-memory") -> "TorchFlowModel":
        """Wrap an in-memory model (e.g. for validation during training): no file, version
        "unsaved". The module's train/eval mode is restored after each prediction."""
        from .deflowpp import DeFlowPP, parameter_count

        if not isinstance(module, DeFlowPP):
            raise ConfigError(f"from_module: expected a DeFlowPP, got {type(module).__name__}")
        dev = next(module.parameters()).device
        info = ModelInfo(name=name, version="unsaved", preset=module.config.preset,
                         parameters=parameter_count(module), trained_on="", backend="torch",
                         device=str(dev), path="")
        return cls(module, info)

    def _predict(self, pc0, pc1, pch1):
        import torch

        dev = next(self.module.parameters()).device
        was_training = self.module.training
        self.module.eval()
        try:
            with torch.inference_mode():
                t = [torch.from_numpy(a).to(dev) for a in (pc0, pc1, pch1)]
                return self.module(*t).cpu().numpy()
        finally:
            self.module.train(was_training)


class OnnxFlowModel(FlowModel):
    """An exported ``.onnx`` network run in ONNX Runtime."""

    def __init__(self, session: Any, config: ModelConfig, info: ModelInfo) -> None:
        self.session = session
        self.config = config
        self.info = info

    def _predict(self, pc0, pc1, pch1):
        return self.session.run([ONNX_OUTPUT], dict(zip(ONNX_INPUTS, (pc0, pc1, pch1))))[0]


def _load_torch(path: Path, device: str) -> TorchFlowModel:
    from .deflowpp import parameter_count
    from .files import file_sha256, load_model

    dev = _torch_device(device)
    module, meta = load_model(path, map_location="cpu")
    module.to(dev)
    info = ModelInfo(name=str(meta.get("name") or path.stem), version=file_sha256(path),
                     preset=module.config.preset, parameters=parameter_count(module),
                     trained_on=str(meta.get("trained_on") or ""), backend="torch",
                     device=str(dev), path=str(path))
    return TorchFlowModel(module, info)


def _load_onnx(path: Path, device: str, threads: int | None) -> OnnxFlowModel:
    try:
        import onnxruntime as ort
    except ImportError:
        raise ConfigError("backend 'onnx' needs onnxruntime (fix: pip install 'himo[torch]' or "
                          "onnxruntime)") from None
    from .files import file_sha256

    if not path.is_file():
        raise ConfigError(f"model file {str(path)!r} does not exist (fix: check the path, or "
                          "export one with himo export-onnx)")
    available = ort.get_available_providers()
    if device == "cuda" and "CUDAExecutionProvider" not in available:
        raise ConfigError("device 'cuda' asked for, but onnxruntime has no "
                          f"CUDAExecutionProvider (available: {', '.join(available)}) "
                          "(fix: install onnxruntime-gpu, or use device 'cpu'/'auto')")
    providers = ["CPUExecutionProvider"]
    if device in ("auto", "cuda") and "CUDAExecutionProvider" in available:
        providers.insert(0, "CUDAExecutionProvider")
    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    if threads:
        opts.intra_op_num_threads = int(threads)
    try:
        session = ort.InferenceSession(str(path), sess_options=opts, providers=providers)
    except Exception as exc:  # noqa: BLE001  (ORT raises its own exception types)
        msg = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"model file {str(path)!r} is not a readable ONNX model: {msg}") from None
    props = session.get_modelmeta().custom_metadata_map
    if ONNX_META_CONFIG not in props:
        raise ConfigError(f"model file {str(path)!r} has no {ONNX_META_CONFIG!r} metadata: not "
                          "exported by himo (fix: export it with himo export-onnx)")
    try:
        config = ModelConfig.from_dict(json.loads(props[ONNX_META_CONFIG]))
        meta = json.loads(props.get(ONNX_META_META, "{}")) or {}
        parameters = int(props.get(ONNX_META_PARAMETERS, "0"))
    except (ValueError, TypeError, ConfigError) as exc:
        raise ConfigError(f"model file {str(path)!r}: bad himo metadata: {exc}") from None
    names = [i.name for i in session.get_inputs()]
    if names != list(ONNX_INPUTS):
        raise ConfigError(f"model file {str(path)!r}: inputs {names} are not {list(ONNX_INPUTS)}")
    info = ModelInfo(name=str(meta.get("name") or path.stem), version=file_sha256(path),
                     preset=config.preset, parameters=parameters,
                     trained_on=str(meta.get("trained_on") or ""), backend="onnx",
                     device=session.get_providers()[0], path=str(path))
    return OnnxFlowModel(session, config, info)


def load_flow_model(path: str | os.PathLike, *, backend: str = "auto", device: str = "auto",
                    threads: int | None = None) -> FlowModel:
    """Load ``path`` for inference.

    backend: "auto" (by suffix: ``.pt`` → torch, ``.onnx`` → ONNX Runtime), "torch" or "onnx".
    device:  "auto" (CUDA when available), "cpu" or "cuda" (ConfigError when not available).
    threads: ONNX Runtime intra-op threads (None: its default, the physical cores).
    A missing or corrupt file, or a backend that does not fit the file → ConfigError with a fix.
    """
    if backend not in _BACKENDS:
        raise ConfigError(f"backend {backend!r} is not one of {', '.join(_BACKENDS)}")
    if device not in _DEVICES:
        raise ConfigError(f"device {device!r} is not one of {', '.join(_DEVICES)}")
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".pt", ".onnx"):
        raise ConfigError(f"model file {str(path)!r}: unknown suffix {path.suffix!r} "
                          "(fix: a .pt model file or an .onnx export)")
    if backend == "torch" and suffix == ".onnx":
        raise ConfigError(f"backend 'torch' cannot run {str(path)!r} (an ONNX export) "
                          "(fix: use backend 'onnx', or pass the .pt model file)")
    if backend == "onnx" and suffix == ".pt":
        raise ConfigError(f"backend 'onnx' cannot run {str(path)!r} (a torch model file) "
                          "(fix: export it with himo export-onnx, or use backend 'torch')")
    if suffix == ".pt":
        try:
            import torch  # noqa: F401
        except ImportError:
            raise ConfigError("a .pt model needs torch (fix: pip install 'himo[torch]', or use "
                              "an .onnx export)") from None
        return _load_torch(path, device)
    return _load_onnx(path, device, threads)
