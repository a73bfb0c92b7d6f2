"""``file``: bring your own flow — another model's scene flow, read from the scene's HDF5 file.

OpenSceneFlow users run SeFlow++, DeFlow, … and write each frame's estimated flow into the scene
file under a result key (``<frame>/seflowpp_best``; reference-method.md §1.2). This estimator reads
that dataset so the model's output is compensated and scored like any other estimator's:

    himo undistort scene.h5 -o r.h5 --estimator file --flow-key seflowpp_best
    himo undistort scene.h5 -o r.h5 -e file:seflowpp_best            # the same

Convention (the reference's): the dataset is the **full** flow (ego motion included) over one
sensor period, (N, 3) in frame t's axes, one row per point of ``lidar`` in order; the residual is
``full − pose_flow`` (:func:`himo_lib.motion.residual_from_full_flow`). ``flow_kind="residual"``
takes it as residual flow as it is. A frame without the dataset gets the pose flow, i.e. no object
correction (the reference does the same where a model gave no output), with a warning; a dataset
of the wrong shape or with NaN/Inf is an :class:`~himo_lib.errors.InputError` naming it.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import ConfigError, InputError
from ..motion import residual_from_full_flow
from .base import FlowEstimate, FrameWindow
from .simple import DYNAMIC_SPEED_MPS

__all__ = ["FileFlowEstimator", "ArrayFlowEstimator", "build", "FLOW_KINDS"]

log = logging.getLogger(__name__)
FLOW_KINDS = ("full", "residual")


class FileFlowEstimator:
    """Per frame, the dataset ``<frame key>/<flow_key>`` of ``path`` as the frame's flow.

    ``path``: the scene's HDF5 file, or its bytes (the service reads an uploaded scene so)."""

    name = "file"

    def __init__(self, path: str | os.PathLike, flow_key: str, flow_kind: str = "full") -> None:
        if not flow_key or "/" in flow_key:
            raise ConfigError(f"file: flow_key={flow_key!r} must name one dataset of each frame group "
                              f"(e.g. seflowpp_best)")
        if flow_kind not in FLOW_KINDS:
            raise ConfigError(f"file: flow_kind={flow_kind!r}; choose one of {', '.join(FLOW_KINDS)}")
        self._image = bytes(path) if isinstance(path, (bytes, bytearray, memoryview)) else None
        self.path = Path("<the uploaded scene>") if self._image is not None else Path(path)
        if self._image is None and not self.path.is_file():
            raise ConfigError(f"file: path={str(path)!r} is not a file; give the scene's HDF5 file "
                              f"that holds the flow datasets")
        self.flow_key, self.flow_kind = flow_key, flow_kind
        self._file = None
        self._seen_any = False

    def _h5(self):
        if self._file is None:
            from ..io.h5 import _h5py

            try:
                import io

                src = io.BytesIO(self._image) if self._image is not None else self.path
                self._file = _h5py().File(src, "r")
            except Exception as exc:
                raise InputError(str(self.path), f"is not a readable HDF5 file ({exc})",
                                 "give the OpenSceneFlow scene file the model wrote its flow into") from exc
        return self._file

    def _read(self, key: str, n: int) -> Optional[np.ndarray]:
        """The dataset, read only once it is known to be a plain (n, 3) numeric array stored in this
        file: no link is followed (soft / external), no virtual or external storage, no filter the
        server does not decode (what :func:`himo_lib.io.h5.check_file` refuses for uploads), so a
        file cannot make this read another file or inflate past n × 3 numbers."""
        from ..io.h5 import _check_dataset, _h5py

        h5py = _h5py()
        f = self._h5()
        where = f"{key}/{self.flow_key}"
        for grp, name, path in ((f, key, key), (None, self.flow_key, where)):
            grp = f[key] if grp is None else grp
            if name not in grp:
                return None
            if grp.id.links.get_info(name.encode()).type != h5py.h5l.TYPE_HARD:
                raise InputError(path, "is a soft, external or user-defined link",
                                 "store the data itself in the file (h5repack dereferences links)")
        ds = f[key][self.flow_key]
        if not isinstance(ds, h5py.Dataset):
            raise InputError(where, "is a group, not a dataset", "write an (N, 3) float array")
        _check_dataset(h5py, ds, where)
        if ds.shape != (n, 3):
            raise InputError(where, f"has shape {ds.shape} / dtype {ds.dtype}; the frame has {n} points",
                             "write one (x, y, z) flow row per point of 'lidar', in its order")
        return np.asarray(ds[()])

    def _field(self, key: str) -> str:
        return f"{key}/{self.flow_key}"

    def _where(self) -> str:
        return f"dataset {self.flow_key!r} in {self.path}"

    def estimate(self, window: FrameWindow) -> FlowEstimate:
        return _estimate(self, window)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass


class ArrayFlowEstimator:
    """``file`` for inputs that carry the flow beside each frame rather than in an HDF5 file (the
    gRPC ``Frame.flow`` field): ``flows`` maps frame key → (N, 3) flow, filled as frames arrive."""

    name = "file"

    def __init__(self, flows: dict, flow_kind: str = "full", source: str = "the frame's flow field") -> None:
        if flow_kind not in FLOW_KINDS:
            raise ConfigError(f"file: flow_kind={flow_kind!r}; choose one of {', '.join(FLOW_KINDS)}")
        self.flows, self.flow_kind, self.source = flows, flow_kind, source
        self._seen_any = False

    def _read(self, key: str, n: int) -> Optional[np.ndarray]:
        v = self.flows.get(key)
        return None if v is None else np.asarray(v)

    def _field(self, key: str) -> str:
        return f"frame {key}: flow"

    def _where(self) -> str:
        return self.source

    def estimate(self, window: FrameWindow) -> FlowEstimate:
        return _estimate(self, window)


def _estimate(est, window: FrameWindow) -> FlowEstimate:
    """The frame's flow from ``est._read(key)``: checked, turned into residual flow (``full``) or
    taken as it is (``residual``); pose flow only, with a warning, where the frame has none."""
    f = window.cur
    n = f.num_points
    flow = est._read(f.key, n)
    if flow is None:
        log.warning("frame %s has no flow in %s: pose flow only (no object correction)", f.key, est._where())
        return FlowEstimate(np.zeros((n, 3), np.float32), np.zeros(n, bool))
    field = est._field(f.key)
    if flow.ndim != 2 or flow.shape != (n, 3) or flow.dtype.kind not in "fiu":
        raise InputError(field, f"has shape {flow.shape} / dtype {flow.dtype}; the frame has {n} points",
                         "write one (x, y, z) flow row per point of 'lidar', in its order")
    if not np.all(np.isfinite(flow)):
        raise InputError(field, f"has {int((~np.isfinite(flow)).any(axis=1).sum())} rows with NaN/Inf",
                         "write a finite flow for every point (zeros where the model has none)")
    if est.flow_kind == "full":
        r = residual_from_full_flow(f, flow, window.next_T_cur)
    else:
        r = flow.astype(np.float32)
    dynamic = np.linalg.norm(r, axis=1) / window.sensor_period_s >= DYNAMIC_SPEED_MPS
    return FlowEstimate(r, dynamic)


def build(**cfg) -> FileFlowEstimator:
    """``file`` (options ``path``, ``flow_key``, ``flow_kind``)."""
    unknown = set(cfg) - {"path", "flow_key", "flow_kind"}
    if unknown:
        raise ConfigError(f"file: unknown option(s) {sorted(unknown)}; known: flow_key, flow_kind, path")
    if not cfg.get("path") or not cfg.get("flow_key"):
        raise ConfigError("estimator 'file' needs path= (the scene's HDF5 file) and flow_key= (the dataset, "
                          "e.g. seflowpp_best); on the CLI: --estimator file --flow-key KEY")
    return FileFlowEstimator(cfg["path"], cfg["flow_key"], cfg.get("flow_kind", "full"))
