"""What a worker process (a Celery child, or the embedded runner) keeps between tasks.

The served model (``HIMO_MODEL``, estimator ``seflowpp``) is loaded once, when the environment is
made — in a Celery pool child that is ``worker_process_init``, before it takes its first task; in
embedded mode the API's start — and every request naming ``seflowpp`` without options runs it
(:func:`services.models.served_options`).
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any, Optional

from himo_lib.io import wire
from himo_lib.errors import ConfigError, InputError
from himo_lib.estimators import build_estimator
from himo_lib.types import Scene

from ..config import Settings
from ..models import ServedModel, load_served, served_options
from ..store import Store
from .model import TASK_UNDISTORT, task_of

__all__ = ["WorkerEnv"]

log = logging.getLogger("himo.jobs")


def _nbytes(v: Any) -> int:
    """Bytes held by a blob-cache entry: a blob, or a stage's per-frame arrays."""
    if isinstance(v, (bytes, bytearray, memoryview)):
        return len(v)
    if isinstance(v, (list, tuple)):
        return sum(getattr(a, "nbytes", 0) for d in v if isinstance(d, dict) for a in d.values())
    return 0


class WorkerEnv:
    """What a worker process (a Celery child, or the embedded runner) keeps between tasks."""

    def __init__(self, settings: Settings, store: Store) -> None:
        self.settings = settings
        self.store = store
        self._local = threading.local()  # one estimator instance per thread: their caches are not thread-safe
        self._loaded: set[str] = set()
        self._scenes: "OrderedDict[str, Scene]" = OrderedDict()
        # blobs this process wrote or read recently (inputs, stage arrays): when the next stage of a
        # chain lands on the same worker it skips the Redis round trip; bounded by count
        self._blobs: "OrderedDict[str, Any]" = OrderedDict()
        self._lock = threading.Lock()
        self.worker_id = f"{socket.gethostname()}:{os.getpid()}"
        #: the served model, loaded now (None: none served, or it did not load: ``model_error`` says why;
        #: ``himo serve``/``himo worker`` refuse to start on that, this keeps a test's or embedding
        #: process alive and not ready instead)
        self.model: Optional[ServedModel] = None
        self.model_error: Optional[str] = None
        try:
            self.model = load_served(settings)
        except ConfigError as exc:
            self.model_error = str(exc)
            log.error("served model not loaded: %s", exc)

    def estimator(self, name: str, options: Optional[dict] = None):
        """This thread's instance of estimator ``name`` with ``options`` (one per distinct options)."""
        ests = getattr(self._local, "estimators", None)
        if ests is None:
            ests = self._local.estimators = {}
        key = (name, json.dumps(options or {}, sort_keys=True))
        est = ests.get(key)
        if est is None:
            est = build_estimator(name, **served_options(self.settings, name, options))
            warm = getattr(est, "warmup", None)
            if callable(warm):  # compiled kernels loaded now, not by the first request (~0.4 s)
                warm()
            ests[key] = est
            with self._lock:
                self._loaded.add(name)
        return est

    @property
    def loaded_estimators(self) -> list[str]:
        return sorted(self._loaded)

    def remember(self, key: str, scene: Scene) -> None:
        """Seed the scene cache (embedded mode: the API already decoded and validated it)."""
        with self._lock:
            self._scenes[key] = scene
            while len(self._scenes) > 2:
                self._scenes.popitem(last=False)

    #: bounds of the per-process blob cache: entries, and bytes (the newest entry is always kept)
    CACHE_ENTRIES = 8
    CACHE_BYTES = 64 << 20

    def cached(self, key: str, value: Any = None) -> Any:
        """Get (``value`` None) or put an entry of the per-process blob cache (LRU, at most
        :data:`CACHE_ENTRIES` entries and :data:`CACHE_BYTES` bytes).

        Why a byte bound: with 8 entries of 30 MB uploads the cache held ~240 MB, so each of a
        worker's first eight large requests needed fresh memory, and a first touch costs 4–17 µs
        a page on the benchmark machine: the input's LZ4 unpack took 0.15–0.25 s with ~14,800 page
        faults instead of ~10 ms (traced worker, 5 × 117k points). Bounded by bytes, the memory
        freed by the request before serves the next."""
        with self._lock:
            if value is None:
                v = self._blobs.get(key)
                if v is not None:
                    self._blobs.move_to_end(key)
                return v
            self._blobs[key] = value
            self._blobs.move_to_end(key)
            total = sum(_nbytes(v) for v in self._blobs.values())
            while len(self._blobs) > 1 and (len(self._blobs) > self.CACHE_ENTRIES or total > self.CACHE_BYTES):
                _k, old = self._blobs.popitem(last=False)
                total -= _nbytes(old)
            return value

    def input_bytes(self, item: dict) -> Optional[bytes]:
        src = item["source"]
        if "blob" in src:
            data = self.cached(src["blob"])
            if data is None:
                data = self.store.get_blob(src["blob"])
                if data is None:
                    raise InputError("input", "the uploaded scene expired before it was processed",
                                     f"resubmit, or raise HIMO_BLOB_TTL_S (now {self.settings.blob_ttl_s} s)")
                self.cached(src["blob"], data)
            return data
        p = Path(src["path"])
        return p.read_bytes() if p.suffix.lower() in (".h5", ".hdf5") else None

    def scene(self, job: dict, i: int) -> Scene:
        item = job["items"][i]
        key = item["digest"]
        with self._lock:
            if key in self._scenes:
                self._scenes.move_to_end(key)
                return self._scenes[key]
        period = job["params"].get("sensor_period_s")
        src = item["source"]
        if "blob" in src:
            # an upload the API's sandbox located (src["layout"]): views of the bytes, no libhdf5
            # here (~25 ms of a 30 MB scene); the frames are validated either way
            scene = wire.decode_scene(self.input_bytes(item), src["encoding"], sensor_period_s=period,
                                      scene_id=item["name"], layout=src.get("layout"))
        else:
            from himo_lib.io import load_scene

            scene = load_scene(src["path"], sensor_period_s=period, poses=src.get("poses"), meta=src.get("meta"))
        if task_of(job) == TASK_UNDISTORT:  # autolabel_scene checks its own input (InputError)
            scene.require_frames(2, "scene-flow-based undistortion")
        self.remember(key, scene)
        return scene
