"""The model a deployment serves: the SeFlow++ file behind estimator ``seflowpp`` (issue 12).

Which file: ``HIMO_MODEL``, else the shipped compact model when it is installed
(:meth:`services.config.Settings.model_path`); how it runs: ``HIMO_MODEL_BACKEND`` (auto|onnx|torch).

* :func:`load_served` loads it once per process through the estimator's own per-process cache
  (:func:`himo_lib.estimators.seflowpp.load_cached`), so the worker environment, the API's
  ``/v1/models`` and the gRPC sessions of one process share one loaded network. A Celery pool child
  calls it from ``worker_process_init`` (before it takes a task); the embedded runner when the API
  starts.
* :func:`check_served` is the start-up check of ``himo serve`` / ``himo worker``: when the deployment
  is configured to serve seflowpp (``HIMO_ESTIMATOR=seflowpp`` or ``HIMO_MODEL`` set) a missing or
  corrupt file is a :class:`~himo_lib.errors.ConfigError` (one line, exit status 2), not a worker
  that crash-loops with tracebacks. A shipped model that is merely present and does not load is
  skipped with a warning (the deployment then serves no model; seflowpp requests get 422).
* :meth:`ServedModel.public` is what ``GET /v1/models`` shows: never the server's full path.

torch / ONNX Runtime are imported only when a model is loaded (by :mod:`himo_lib.models`), never by
importing this module.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

from himo_lib.errors import ConfigError

from .config import Settings

__all__ = ["SEFLOWPP", "ServedModel", "load_served", "check_served", "served_options", "build_served",
           "OptionRefused", "check_request_options", "request_options"]

log = logging.getLogger("himo.models")

#: the estimator that runs the served model
SEFLOWPP = "seflowpp"

_lock = threading.Lock()
#: (path, backend) -> the ServedModel of this process (None: tried and skipped)
_served: dict[tuple[str, str], Optional["ServedModel"]] = {}


@dataclass(frozen=True, eq=False)
class ServedModel:
    """A loaded model file and the estimator options that select it.

    Attributes:
        estimator: the estimator that runs it (``seflowpp``).
        flow_model: the loaded :class:`himo_lib.models.infer.FlowModel`.
        options: ``{"model": path, "backend": ...}``: what a worker passes to the estimator so that
            requests naming ``seflowpp`` without options run this model.
    """

    estimator: str
    flow_model: Any
    options: dict

    @property
    def backend(self) -> str:
        """The backend it runs on (``onnx`` or ``torch``; ``auto`` resolved)."""
        return str(self.flow_model.info.backend)

    @property
    def version(self) -> str:
        """The sha256 of the model file."""
        return str(self.flow_model.info.version)

    def public(self) -> dict:
        """Name, version (sha256 of the file), preset, parameters, trained_on, backend, device and the
        file's basename: what ``GET /v1/models`` lists (no server paths)."""
        d = dict(self.flow_model.info.to_dict())
        path = d.pop("path", None)
        d["file"] = Path(str(path)).name if path else None
        d["estimator"] = self.estimator
        return d

    def heartbeat(self) -> dict:
        """What a worker reports in its heartbeat: enough to tell which model it serves."""
        return {"estimator": self.estimator, "name": str(self.flow_model.info.name), "version": self.version,
                "backend": self.backend}


def load_served(settings: Settings, strict: Optional[bool] = None) -> Optional[ServedModel]:
    """The model this deployment serves, loaded once per process; None when it serves none.

    ``strict`` (default :meth:`Settings.serves_model_strictly`): a file that does not load raises
    :class:`ConfigError` naming it; otherwise it is logged and skipped (None)."""
    path = settings.model_path()
    if path is None:
        return None
    strict = settings.serves_model_strictly() if strict is None else strict
    key = (str(Path(path).resolve()), settings.model_backend)
    with _lock:
        if key in _served and (_served[key] is not None or not strict):
            return _served[key]
    from himo_lib.estimators.seflowpp import load_cached

    try:
        fm = load_cached(path, backend=settings.model_backend)
    except ConfigError as exc:
        if strict:
            raise ConfigError(f"HIMO_MODEL={path}: {exc}") from exc
        log.warning("the shipped model %s does not load (%s): serving no seflowpp model", path, exc)
        served = None
    except ImportError as exc:  # the torch extra is not installed
        msg = (f"HIMO_MODEL={path}: serving a model needs the torch extra ({exc.name} is missing); "
               f"pip install 'himo[all]'")
        if strict:
            raise ConfigError(msg) from exc
        log.warning("%s: serving no seflowpp model", msg)
        served = None
    else:
        served = ServedModel(SEFLOWPP, fm, {"model": path, "backend": settings.model_backend})
        log.info("serving model %s (%s, %s backend, sha256 %s)", Path(path).name, fm.info.preset,
                 fm.info.backend, str(fm.info.version)[:12])
    with _lock:
        _served[key] = served
    return served


def check_served(settings: Settings) -> Optional[ServedModel]:
    """The start-up check of ``himo serve`` / ``himo worker``: load the served model (see
    :func:`load_served`); :class:`ConfigError` when the deployment is configured to serve seflowpp
    and its file is missing or does not load."""
    return load_served(settings)


def served_options(settings: Settings, name: str, options: Optional[dict] = None) -> dict:
    """The options to build estimator ``name`` with in a process of ``settings``: for ``seflowpp``
    the served model's file and backend under the request's own options, else ``options``."""
    options = dict(options or {})
    if name != SEFLOWPP:
        return options
    served = load_served(settings)
    if served is None:
        return options
    return {**served.options, **options}


class OptionRefused(ConfigError):
    """A request's estimator option (or estimator) this server will not run: ``key`` is the option
    (None: the estimator itself), ``problem`` and ``fix`` what the transports show."""

    def __init__(self, key: Optional[str], problem: str, fix: str) -> None:
        self.key, self.problem, self.fix = key, problem, fix
        super().__init__(f"{problem} (fix: {fix})")


def check_request_options(settings: Settings, name: str, opts: dict, *, scene_file: bool = False,
                          frame_flow: bool = False) -> None:
    """What a request may not choose (REST and gRPC alike): for ``file``, the option ``path`` (it
    would read server files) and any request without an HDF5 scene of its own (``scene_file``: the
    flow datasets live in it) or without ``flow_key``; for ``seflowpp`` the option ``model`` (the server runs the model it serves, ``GET /v1/models``),
    a ``backend``/``device`` other than the served model's (workers load one model once), and any
    request when no model is served; ``threads`` of any estimator (the operator's resources). Raises :class:`OptionRefused`."""
    if name == "file":  # another model's flow, read from the scene file the request itself sends
        if "path" in opts:
            raise OptionRefused("path", "option 'path' of estimator 'file' is not accepted over the API: the flow "
                                "is read from the scene the request sends, never from a file it names",
                                "leave path out and send the HDF5 scene that holds the flow datasets")
        if frame_flow:  # gRPC: each Frame carries its flow (Frame.flow); there is no file to key into
            if "flow_key" in opts:
                raise OptionRefused("flow_key", "option 'flow_key' names a dataset of an HDF5 scene file; over gRPC "
                                    "each Frame carries its flow in Frame.flow", "leave flow_key out")
            return
        if not scene_file:
            raise OptionRefused(None, "estimator 'file' reads each frame's flow dataset from an HDF5 scene file, "
                                "and this request carries none",
                                "send the scene as application/x-hdf5 over REST (upload, or a server-side .h5 "
                                "source), or run it locally: himo undistort SCENE.h5 -o OUT.h5 -e file:KEY")
        if not opts.get("flow_key"):
            raise OptionRefused("flow_key", "estimator 'file' needs option flow_key (the dataset of each frame "
                                "group, e.g. seflowpp_best)", "add option flow_key=KEY")
        return
    if "threads" in opts:  # rigid's: how many cores one request may take is the operator's choice
        raise OptionRefused("threads", f"option 'threads' of estimator {name!r} is not accepted over the API: "
                            "the server decides how many threads a frame takes",
                            "leave threads out (it changes the speed, never the result)")
    if name != SEFLOWPP:
        return
    if "model" in opts:
        raise OptionRefused("model", "option 'model' of estimator 'seflowpp' is not accepted over the API: the "
                            "server runs the model it serves, never a file a request names",
                            "leave model out (GET /v1/models lists the served model), or run your own file "
                            "locally: himo undistort SCENE.h5 -o OUT.h5 -e seflowpp -O model=PATH")
    try:
        served, why = load_served(settings), "this deployment serves no seflowpp model"
    except ConfigError:  # configured but not loadable (himo serve refuses to start on it; /readyz names it)
        served, why = None, "this deployment's seflowpp model did not load (GET /readyz says why)"
    if served is None:
        raise OptionRefused(None, why, "use another estimator (GET /v1/estimators), or ask the operator to "
                                       "set HIMO_MODEL")
    device = str(served.flow_model.info.device).lower()  # a torch device or an ORT execution provider
    device = "cuda" if "cuda" in device else "cpu"
    for key, loaded in (("backend", served.backend), ("device", device)):
        v = opts.get(key)
        if v is not None and v not in ("auto", loaded):
            raise OptionRefused(key, f"option {key!r} of estimator 'seflowpp': {v!r} is not loaded on this "
                                f"server (it runs its model with {key} {loaded!r})",
                                f"leave {key} out, or use {key}={loaded}")


def request_options(settings: Optional[Settings], name: str, options, **where) -> dict:
    """A request's estimator options (``KEY=VALUE`` texts, a mapping of texts, or typed JSON
    values), typed and checked (:func:`himo_lib.estimators.options.parse_options`), then
    :func:`check_request_options`. ConfigError / OptionRefused naming the option."""
    from himo_lib.estimators import REGISTRY
    from himo_lib.estimators.options import parse_options

    if name not in REGISTRY:
        raise ConfigError(f"unknown estimator {name!r}; choose one of: {', '.join(REGISTRY)}")
    if isinstance(options, dict) and all(isinstance(v, str) for v in options.values()):
        options = [f"{k}={v}" for k, v in sorted(options.items())]
    opts = parse_options(name, options or None)
    settings = settings or Settings.from_env()
    check_request_options(settings, name, opts, **where)
    return {**settings.default_options(name), **opts}  # HIMO_ESTIMATOR_OPTIONS, the request's own win


def build_served(name: str, settings: Optional[Settings] = None, options: Optional[dict] = None,
                 frame_flows: Optional[dict] = None):
    """``build_estimator(name, **options)``; for ``seflowpp`` with the served model of ``settings``
    (default: the environment's, HIMO_MODEL / HIMO_MODEL_BACKEND) under the request's options, so
    the gRPC sessions of a process run the copy its workers loaded. ConfigError for an unknown name
    or a model that is not there."""
    from himo_lib.estimators import build_estimator

    if name == "file" and frame_flows is not None:  # gRPC: the flows the frames carry (key → (N, 3))
        from himo_lib.estimators.fileflow import ArrayFlowEstimator

        return ArrayFlowEstimator(frame_flows, (options or {}).get("flow_kind", "full"))
    if name != SEFLOWPP:
        return build_estimator(name, **(options or {}))
    return build_estimator(name, **served_options(settings or Settings.from_env(), name, options))
