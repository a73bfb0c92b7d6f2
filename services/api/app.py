"""The REST API (FastAPI): a thin translation from HTTP into :mod:`services.jobs` and ``himo_lib``.

Routes (OpenAPI at ``/docs``):

* ``POST /v1/undistort`` — body: a scene (``application/x-hdf5``, ``application/vnd.himo.arrays`` or
  small ``application/json``; see :mod:`himo_lib.io.wire`). Query: ``estimator``, ``sensor_hz``,
  ``wait`` (s), ``eval_preset``. ``200`` with the result when it finishes within ``wait`` (in the
  ``Accept`` encoding, default the request's), else ``202`` + ``Location`` of the job. With ground
  truth in the input the CDE/MPE report (before/after, reference aggregation and per object) is
  in the result — HDF5 root attribute ``himo_report``, the binary header's ``report``, the JSON
  ``report`` field — and its totals in the headers ``X-Himo-CDE-Total`` / ``X-Himo-MPE-Total``.
* ``POST /v1/jobs`` — a scene upload as above, or JSON ``{"source": "/data/log.h5" | "file:///data/dir",
  ...}`` naming a file or a directory of scenes under ``HIMO_DATA_ROOTS``; ``Idempotency-Key``
  returns the same job for the same request (409 for a different one). ``GET /v1/jobs/{id}``,
  ``GET /v1/jobs/{id}/result[?item=i]``, ``DELETE /v1/jobs/{id}`` (cancel).
  ``task=autolabel`` (query, or the JSON field ``task``) with ``preset`` (``av2|scania|highway``;
  default: the library's choice for the scene) and ``label_fn`` labels the scene instead
  (:mod:`himo_lib.autolabel`); its result is the labelled scene as HDF5, the file ``himo autolabel
  SCENE -o OUT.h5`` writes. The job view shows per-frame progress and the labelling's timings.
* ``GET /v1/models`` — the trained models the deployment serves (``HIMO_MODEL``, estimator
  ``seflowpp``): name, version (sha256 of the file), preset, parameters, trained_on, backend, file
  basename. A request may not name a model file (``option=model=...`` is 422).
* ``GET /healthz`` (process only), ``GET /readyz`` (store, workers, estimator, served model), ``GET /metrics``.

Errors are RFC 9457 ``application/problem+json`` with ``field`` and ``fix``; 413 over the body
limit, 401/403 when API keys are configured, 422 for invalid input, 503 + ``Retry-After`` when the
store is down or the queue is full. Bad input never yields a 500.

Layout: this module builds the app (:func:`create_app`: state, lifespan, middleware, handlers,
routers); the routes are in :mod:`services.api.routes`, their dependencies (state on
``app.state``, API keys) in :mod:`services.api.deps`, the problem type and exception handlers in
:mod:`services.api.problems`, the middleware and rate limiter in :mod:`services.api.middleware`,
and the request-to-job helpers in :mod:`services.api.sources`.
"""

from __future__ import annotations

import contextlib
import logging
from typing import Optional

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from himo_lib import __version__

from ..config import Settings
from ..decode import DecodeSandbox
from ..store import open_store
from ..worker.dispatch import make_dispatcher
from .deps import ApiKeys, owner_of
from .metrics import ApiMetrics
from .middleware import KeyLimiter, LimitsAndMetrics
from .problems import Problem, install_handlers
from .routes import routers
from .routes.health import readiness
from .sources import content_disposition, content_disposition_token

__all__ = ["create_app", "owner_of", "content_disposition", "content_disposition_token", "Problem"]

log = logging.getLogger("himo.api")


def create_app(settings: Optional[Settings] = None, *, grpc_port: Optional[int] = None,
               grpc_host: str = "0.0.0.0") -> FastAPI:
    """The REST app; with ``grpc_port`` its lifespan also serves gRPC (health tied to readiness).

    ``app.state`` holds the process state the routes read through :mod:`services.api.deps`:
    ``settings``, ``keys``, ``limiter`` and ``active`` from here; ``store``, ``dispatcher``,
    ``decoder``, ``metrics`` (and ``grpc``, the gRPC server's handle) once started.
    """
    settings = settings or Settings.from_env()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        st = app.state
        store = open_store(settings.redis_url)
        dispatcher = await run_in_threadpool(make_dispatcher, settings, store)
        decoder = DecodeSandbox(max(2, settings.embedded_workers), timeout_s=settings.decode_timeout_s,
                                memory_bytes=settings.decode_memory_bytes)
        st.store, st.dispatcher, st.decoder, st.ready_cache = store, dispatcher, decoder, (0.0, None)
        st.metrics = ApiMetrics(store, dispatcher.queue_depth, settings.estimator, __version__,
                                model=getattr(dispatcher, "model", None))
        grpc_handle = None
        if grpc_port is not None:
            from ..grpc.server import start_grpc_server

            grpc_handle = await start_grpc_server(grpc_port, host=grpc_host,
                                                  readiness=lambda: readiness(st)[0],
                                                  default_estimator=settings.estimator,
                                                  api_keys=settings.api_keys, tls_cert=settings.grpc_tls_cert,
                                                  tls_key=settings.grpc_tls_key,
                                                  tls_client_ca=settings.grpc_tls_client_ca,
                                                  reflection=settings.grpc_reflection,
                                                  session_redis_url=settings.grpc_session_url())
            st.grpc = grpc_handle
            log.info("gRPC listening on %s:%s", grpc_host, grpc_handle.port)
        if hasattr(dispatcher, "start_reconciler"):  # Celery mode: re-send items whose task was lost
            dispatcher.start_reconciler()
        log.info("himo API ready (%s mode, store=%s)", dispatcher.mode, store.kind)
        try:
            yield
        finally:
            st.draining = True
            if grpc_handle is not None:
                await grpc_handle.stop(10.0)
            dispatcher.shutdown()
            decoder.close()

    app = FastAPI(title="HiMo", version=__version__, lifespan=lifespan,
                  docs_url=None, redoc_url=None,  # served by routes/docs.py, with local assets
                  openapi_url=None,
                  description="Non-ego motion compensation of LiDAR point clouds (HiMo). "
                              "See the module docstring of services.api.app for encodings.")
    st = app.state
    st.settings = settings
    st.keys = ApiKeys(settings.api_keys)
    st.limiter = KeyLimiter(settings.rate_per_key, settings.rate_burst)
    st.active = {}  # owner -> ids of its jobs not yet known final (this process)
    st.store = st.dispatcher = st.decoder = st.metrics = st.grpc = None  # set by the lifespan
    st.readiness = lambda: readiness(st)

    install_handlers(app)
    for router in routers(settings):
        app.include_router(router)
    app.add_middleware(LimitsAndMetrics, state=st)
    return app
