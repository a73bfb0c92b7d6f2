"""The REST API (FastAPI): a thin translation from HTTP into :mod:`services.jobs` and ``himo_lib``.

Routes (OpenAPI at ``/docs``):

* ``POST /v1/undistort`` — body: a scene (``application/x-hdf5``, ``application/vnd.himo.arrays`` or
  small ``application/json``; see :mod:`himo_lib.wire`). Query: ``estimator``, ``sensor_hz``,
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
* ``GET /healthz`` (process only), ``GET /readyz`` (store, workers, estimator), ``GET /metrics``.

Errors are RFC 9457 ``application/problem+json`` with ``field`` and ``fix``; 413 over the body
limit, 401/403 when API keys are configured, 422 for invalid input, 503 + ``Retry-After`` when the
store is down or the queue is full. Bad input never yields a 500.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import logging
import math
import os
import re
import time
from pathlib import Path
from typing import Any, Literal, Optional

from fastapi import Depends, FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.concurrency import run_in_threadpool

from himo_lib import __version__, wire
from himo_lib.errors import ConfigError, HimoError, InputError
from himo_lib.estimators import DESCRIPTIONS, REGISTRY
from himo_lib.metrics import PRESETS

from ..config import QUEUE_AUTOLABEL, Settings
from ..decode import DecodeFailure, DecodeSandbox
from ..jobs.model import TASK_AUTOLABEL, TASK_UNDISTORT, TASKS, ItemView, digest, job_view, new_job, task_of
from ..worker.dispatch import make_dispatcher
from ..store import TERMINAL, BlobBudgetExceeded, IdempotencyConflict, open_store
from .metrics import ApiMetrics
from .schema import AUTOLABEL_LABEL_FNS, AUTOLABEL_PRESET_NAMES, RESULT, job_response, problems, scene_body

log = logging.getLogger("himo.api")

from kombu.exceptions import OperationalError as _BrokerDown
from redis.exceptions import RedisError as _StoreDown


class Problem(Exception):
    """An HTTP error with an RFC 9457 body."""

    def __init__(self, status: int, title: str, detail: str, *, field: Optional[str] = None,
                 fix: str = "", code: str = "", headers: Optional[dict] = None) -> None:
        super().__init__(detail)
        self.status, self.title, self.detail = status, title, detail
        self.field, self.fix, self.code, self.headers = field, fix, code or title.lower().replace(" ", "_"), headers


def _problem(p: Problem) -> JSONResponse:
    body = {"type": f"https://himo.dev/problems/{p.code}", "title": p.title, "status": p.status,
            "detail": p.detail, "code": p.code, "field": p.field, "fix": p.fix}
    return JSONResponse(body, status_code=p.status, media_type="application/problem+json", headers=p.headers)


class _BodyTooLarge(Exception):
    pass


class LimitsAndMetrics:
    """ASGI middleware: the body-size limit (Content-Length and streamed bytes) and request metrics."""

    def __init__(self, app, settings: Settings, metrics_ref: dict) -> None:
        self.app, self.settings, self.metrics_ref = app, settings, metrics_ref

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.settings.max_body_bytes
        too_large = Problem(413, "Payload too large", f"the request body exceeds the limit of {limit} bytes",
                            field="body", fix="send fewer frames per request, or use POST /v1/jobs with a "
                                              "server-side path for whole logs")
        headers = dict(scope.get("headers") or [])
        cl = headers.get(b"content-length")
        t0 = time.perf_counter()
        state = {"status": 500, "started": False}
        m: Optional[ApiMetrics] = self.metrics_ref.get("m")

        async def send_wrapper(msg):
            if msg["type"] == "http.response.start":
                state["status"], state["started"] = msg["status"], True
            await send(msg)

        async def finish(route: str):
            if m is not None:
                m.requests.labels(route, scope["method"], str(state["status"])).inc()
                m.latency.labels(route, scope["method"]).observe(time.perf_counter() - t0)

        if cl is not None and cl.isdigit() and int(cl) > limit:
            if m is not None:
                m.validation.labels("too_large").inc()
            await _problem(too_large)(scope, receive, send_wrapper)
            return await finish("body_limit")
        seen = 0

        async def receive_wrapper():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:
                    raise _BodyTooLarge()
            return msg

        gauge = m.in_flight.labels("all") if m is not None else None  # the route is known only after routing
        if gauge is not None:
            gauge.inc()
        try:
            await self.app(scope, receive_wrapper, send_wrapper)
        except _BodyTooLarge:
            if m is not None:
                m.validation.labels("too_large").inc()
            if not state["started"]:
                await _problem(too_large)(scope, receive, send_wrapper)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            if gauge is not None:
                gauge.dec()
            await finish(route)


ANONYMOUS = "anonymous"
EstimatorName = Literal[tuple(REGISTRY)]  # type: ignore[valid-type]  # unknown names: 422 before any work
PresetName = Literal[tuple(PRESETS)]  # type: ignore[valid-type]
TaskName = Literal[tuple(TASKS)]  # type: ignore[valid-type]
AutoLabelPresetName = Literal[tuple(AUTOLABEL_PRESET_NAMES)]  # type: ignore[valid-type]
LabelFnName = Literal[tuple(AUTOLABEL_LABEL_FNS)]  # type: ignore[valid-type]
_JOB_ID = re.compile(r"^[0-9a-f]{32}$")


def _owner(request: Request) -> str:
    return getattr(request.state, "owner", ANONYMOUS)


def content_disposition(filename: str) -> str:
    """``attachment`` with an ASCII-safe ``filename`` and the exact name as RFC 5987 ``filename*``:
    a quote, backslash, control or non-Latin-1 character in a scene name can neither break the
    header nor inject a second parameter."""
    from urllib.parse import quote

    safe = "".join(c if (c.isascii() and (c.isalnum() or c in "._-+")) else "_" for c in filename)[:150] or "result"
    return f"attachment; filename=\"{safe}\"; filename*=UTF-8''{quote(filename[:200], safe='')}"


def content_disposition_token(value: str) -> str:
    """A header-safe token (ASCII letters, digits and ``._-+``) of a short library-given name."""
    return "".join(c if (c.isascii() and (c.isalnum() or c in "._-+")) else "_" for c in value)[:64]


def owner_of(key: str) -> str:
    """The tenant id of an API key: a prefix of its SHA-256 (the key itself is never stored or logged)."""
    return "k" + hashlib.sha256(key.encode()).hexdigest()[:24]


class KeyLimiter:
    """Per-tenant token bucket (``rate`` requests/s, ``burst``) of this API process.

    Process-local: with R API replicas a tenant gets at most R x rate; the concurrency limit on
    jobs (``max_active_per_key``) is enforced the same way, per process.
    """

    def __init__(self, rate: float, burst: int) -> None:
        self.rate, self.burst = float(rate), max(1, int(burst))
        self._buckets: dict[str, tuple[float, float]] = {}

    def take(self, owner: str) -> Optional[float]:
        """None when allowed, else the seconds until a token is available."""
        if self.rate <= 0:
            return None
        now = time.monotonic()
        tokens, t = self._buckets.get(owner, (float(self.burst), now))
        tokens = min(float(self.burst), tokens + (now - t) * self.rate)
        if tokens >= 1.0:
            self._buckets[owner] = (tokens - 1.0, now)
            return None
        self._buckets[owner] = (tokens, now)
        if len(self._buckets) > 100_000:  # forget idle tenants (their buckets are full again anyway)
            self._buckets = {k: v for k, v in self._buckets.items() if now - v[1] < 60}
        return (1.0 - tokens) / self.rate


def _api_key_check(settings: Settings, limiter: Optional[KeyLimiter] = None, metrics_ref: Optional[dict] = None):
    hashes = [hashlib.sha256(k.encode()).digest() for k in settings.api_keys]
    owners = {h: "k" + h.hex()[:24] for h in hashes}

    def _limit(request: Request, owner: str) -> None:
        request.state.owner = owner
        wait = limiter.take(owner) if limiter is not None else None
        if wait is not None:
            m = (metrics_ref or {}).get("m")
            if m is not None:
                m.shed.labels("rate_limit").inc()
            raise Problem(429, "Too many requests", f"this API key is limited to {limiter.rate:g} requests/s "
                          f"(burst {limiter.burst})", field="X-API-Key", fix="retry after the Retry-After delay",
                          code="rate_limited", headers={"Retry-After": str(max(1, math.ceil(wait)))})

    async def check(request: Request) -> None:
        if not hashes:
            _limit(request, ANONYMOUS)
            return
        key = request.headers.get("x-api-key")
        auth = request.headers.get("authorization", "")
        if not key and auth.lower().startswith("bearer "):
            key = auth[7:].strip()
        if not key:
            raise Problem(401, "Unauthorized", "this service requires an API key", field="X-API-Key",
                          fix="send the header 'X-API-Key: <key>' or 'Authorization: Bearer <key>'",
                          headers={"WWW-Authenticate": 'Bearer realm="himo"'})
        h = hashlib.sha256(key.encode("utf-8", "surrogateescape")).digest()
        match = None
        for x in hashes:  # every key compared, in constant time
            if hmac.compare_digest(h, x):
                match = x
        if match is None:
            raise Problem(403, "Forbidden", "the API key is not valid for this service", field="X-API-Key",
                          fix="use a key listed in the server's HIMO_API_KEYS")
        _limit(request, owners[match])

    return check


def create_app(settings: Optional[Settings] = None, *, grpc_port: Optional[int] = None,
               grpc_host: str = "0.0.0.0") -> FastAPI:
    settings = settings or Settings.from_env()
    metrics_ref: dict = {}
    ctx: dict[str, Any] = {}

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        store = open_store(settings.redis_url)
        dispatcher = await run_in_threadpool(make_dispatcher, settings, store)
        decoder = DecodeSandbox(max(2, settings.embedded_workers), timeout_s=settings.decode_timeout_s,
                                memory_bytes=settings.decode_memory_bytes)
        ctx.update(store=store, dispatcher=dispatcher, ready_cache=(0.0, None), decoder=decoder)
        metrics_ref["m"] = ApiMetrics(store, dispatcher.queue_depth, settings.estimator, __version__)
        grpc_handle = None
        if grpc_port is not None:
            from ..grpc.server import start_grpc_server

            grpc_handle = await start_grpc_server(grpc_port, host=grpc_host,
                                                  readiness=lambda: readiness()[0],
                                                  default_estimator=settings.estimator,
                                                  api_keys=settings.api_keys, tls_cert=settings.grpc_tls_cert,
                                                  tls_key=settings.grpc_tls_key,
                                                  tls_client_ca=settings.grpc_tls_client_ca,
                                                  reflection=settings.grpc_reflection)
            ctx["grpc"] = grpc_handle
            log.info("gRPC listening on %s:%s", grpc_host, grpc_handle.port)
        log.info("himo API ready (%s mode, store=%s)", dispatcher.mode, store.kind)
        try:
            yield
        finally:
            ctx["draining"] = True
            if grpc_handle is not None:
                await grpc_handle.stop(10.0)
            dispatcher.shutdown()
            decoder.close()

    protect = settings.protect_ops and bool(settings.api_keys)
    app = FastAPI(title="HiMo", version=__version__, lifespan=lifespan,
                  docs_url=None if protect else "/docs", redoc_url=None,
                  openapi_url=None if protect else "/openapi.json",
                  description="Non-ego motion compensation of LiDAR point clouds (HiMo). "
                              "See the module docstring of services.api.app for encodings.")
    app.state.settings = settings
    app.state.ctx = ctx
    limiter = KeyLimiter(settings.rate_per_key, settings.rate_burst)
    auth = Depends(_api_key_check(settings, limiter, metrics_ref))
    ops_auth = Depends(_api_key_check(settings)) if protect else None  # ops routes: keys, no rate limit
    active: dict[str, set] = {}  # owner -> ids of its jobs not yet known final (this process)

    # ------------------------------------------------------------------ errors
    @app.exception_handler(Problem)
    async def _on_problem(request: Request, exc: Problem):
        return _problem(exc)

    @app.exception_handler(InputError)
    async def _on_input(request: Request, exc: InputError):
        m = metrics_ref.get("m")
        if m is not None:
            reason = (f"decode_{exc.reason}" if isinstance(exc, DecodeFailure)
                      else "format" if type(exc).__name__ == "FormatError" else "invalid")
            m.validation.labels(reason).inc()
        return _problem(Problem(422, "Invalid input", exc.problem, field=exc.field, fix=exc.fix,
                                code="invalid_input"))

    @app.exception_handler(ConfigError)
    async def _on_config(request: Request, exc: ConfigError):
        return _problem(Problem(422, "Invalid parameter", str(exc), code="invalid_parameter"))

    @app.exception_handler(RequestValidationError)
    async def _on_validation(request: Request, exc: RequestValidationError):
        errs = exc.errors()
        first = errs[0] if errs else {}
        field = ".".join(str(x) for x in first.get("loc", ()) if x not in ("query", "body", "header"))
        m = metrics_ref.get("m")
        if m is not None:
            m.validation.labels("parameter").inc()
        return _problem(Problem(422, "Invalid parameter", first.get("msg", "invalid request"), field=field or None,
                                fix="see /docs for the accepted values", code="invalid_parameter"))

    @app.exception_handler(_StoreDown)
    @app.exception_handler(_BrokerDown)
    async def _on_store_down(request: Request, exc: Exception):
        m = metrics_ref.get("m")
        if "OOM" in str(exc) or "OutOfMemory" in type(exc).__name__:
            if m is not None:
                m.shed.labels("store_full").inc()
            return _problem(Problem(503, "Service unavailable", "the job store is full (Redis maxmemory reached); "
                                    "jobs already accepted are kept and finish", fix="retry after the Retry-After delay",
                                    code="store_full", headers={"Retry-After": "30"}))
        if m is not None:
            m.shed.labels("store_down").inc()
        return _problem(Problem(503, "Service unavailable", f"the job store is unreachable ({type(exc).__name__})",
                                fix="retry after the Retry-After delay", code="store_unavailable",
                                headers={"Retry-After": "5"}))

    @app.exception_handler(StarletteHTTPException)
    async def _on_http(request: Request, exc: StarletteHTTPException):
        headers = dict(exc.headers or {})
        if exc.status_code == 405:  # every method of the path, not only the first route's
            path = request.url.path
            allowed = {m for r in app.router.routes if getattr(r, "methods", None)
                       and getattr(r, "path_regex", None) is not None and r.path_regex.match(path) for m in r.methods}
            headers["Allow"] = ", ".join(sorted(allowed))
        title = {404: "Not found", 405: "Method not allowed"}.get(exc.status_code, "HTTP error")
        return _problem(Problem(exc.status_code, title, str(exc.detail), headers=headers or None,
                                fix="see /docs for the routes" if exc.status_code in (404, 405) else ""))

    @app.exception_handler(Exception)
    async def _on_bug(request: Request, exc: Exception):  # a defect: never a traceback to the client
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        m = metrics_ref.get("m")
        if m is not None:
            m.validation.labels("internal").inc()
        return _problem(Problem(500, "Internal error", f"the server failed ({type(exc).__name__}); this is a bug",
                                fix="retry; report it with the time of the request", code="internal"))

    # ------------------------------------------------------------------ readiness
    def readiness() -> tuple[bool, dict]:
        t, cached = ctx.get("ready_cache", (0.0, None))
        if cached is not None and time.monotonic() - t < 1.0:
            return cached
        checks: dict[str, dict] = {}
        if ctx.get("draining"):
            checks["draining"] = {"ok": False, "detail": "shutting down"}
        store, disp = ctx.get("store"), ctx.get("dispatcher")
        if store is None:
            checks["startup"] = {"ok": False, "detail": "starting"}
        else:
            try:
                checks["store"] = {"ok": True, "detail": store.kind, "latency_s": round(store.ping(), 4)}
                checks.update(disp.ready())
            except Exception as exc:  # the type only: messages carry hosts and ports
                checks["store"] = {"ok": False, "detail": f"unreachable ({type(exc).__name__})"}
        ok = all(c["ok"] for c in checks.values() if c.get("required", True))
        out = (ok, checks)
        ctx["ready_cache"] = (time.monotonic(), out)
        return out

    app.state.readiness = readiness

    V1 = problems(401, 403, 422, 429, 500, 503)  # every /v1 route: keys, limits, parameters, store

    @app.get("/healthz", tags=["health"], summary="Liveness: the process answers (checks nothing external)")
    async def healthz():
        return {"status": "ok", "version": __version__}

    @app.get("/readyz", tags=["health"], summary="Readiness: store reachable, workers consuming, estimator loaded",
             responses={503: {"description": "not ready (Retry-After); the JSON lists each check",
                              "content": {"application/json": {}}}})
    async def readyz():
        ok, checks = await run_in_threadpool(readiness)
        return JSONResponse({"ready": ok, "mode": getattr(ctx.get("dispatcher"), "mode", None), "checks": checks},
                            status_code=200 if ok else 503, headers=None if ok else {"Retry-After": "5"})

    if protect:
        from fastapi.openapi.docs import get_swagger_ui_html

        @app.get("/openapi.json", include_in_schema=False, dependencies=[ops_auth])
        async def openapi_json():
            return JSONResponse(app.openapi())

        @app.get("/docs", include_in_schema=False, dependencies=[ops_auth])
        async def docs_page():
            return get_swagger_ui_html(openapi_url="/openapi.json", title="HiMo API")

    @app.get("/metrics", tags=["health"], summary="Prometheus metrics (API key needed when HIMO_PROTECT_OPS=1)",
             dependencies=[ops_auth] if protect else [],
             responses={200: {"content": {CONTENT_TYPE_LATEST.split(";")[0]: {}}, "description": "metrics"},
                        **(problems(401, 403) if protect else {})})
    async def prom():
        m = metrics_ref["m"]
        data = await run_in_threadpool(generate_latest, m.registry)
        return Response(data, media_type=CONTENT_TYPE_LATEST)

    @app.get("/v1/estimators", tags=["jobs"], dependencies=[auth], summary="Available estimators", responses=V1)
    async def estimators():
        return {"default": settings.estimator, "estimators": {k: DESCRIPTIONS.get(k, "") for k in REGISTRY}}

    # ------------------------------------------------------------------ submission
    def _params(estimator: Optional[str], sensor_hz: Optional[float], eval_preset: Optional[str],
                response_encoding: str, metrics: bool = True) -> dict:
        for name, v in (("estimator", estimator), ("eval_preset", eval_preset)):
            if v is not None and not isinstance(v, str):
                raise Problem(422, "Invalid parameter", f"{name} must be a string, got {type(v).__name__}",
                              field=name, fix=f"send one name, e.g. \"{name}\": \"{settings.estimator if name == 'estimator' else 'av2'}\"",
                              code="invalid_parameter")
        est = estimator or settings.estimator
        if est not in REGISTRY:
            raise Problem(422, "Invalid parameter", f"unknown estimator '{est}'", field="estimator",
                          fix=f"use one of {', '.join(REGISTRY)}", code="invalid_parameter")
        if eval_preset is not None and eval_preset not in PRESETS:
            raise Problem(422, "Invalid parameter", f"unknown eval_preset '{eval_preset}'", field="eval_preset",
                          fix=f"use one of {', '.join(PRESETS)}", code="invalid_parameter")
        return {"estimator": est, "sensor_period_s": (1.0 / sensor_hz) if sensor_hz else None,
                "eval_preset": eval_preset, "response_encoding": response_encoding, "metrics": bool(metrics)}

    def _autolabel_params(preset: Any, label_fn: Any, sensor_hz: Optional[float], unused: dict) -> dict:
        """The parameters of an autolabel job; 422 naming the field for an unknown preset or label
        function, or for an undistortion parameter sent with it (it would be silently ignored)."""
        for name, v in unused.items():
            if v is not None:
                raise Problem(422, "Invalid parameter", f"{name} does not apply to task=autolabel", field=name,
                              fix=f"leave {name} out: it is a parameter of task=undistort", code="invalid_parameter")
        for name, v, allowed in (("preset", preset, AUTOLABEL_PRESET_NAMES), ("label_fn", label_fn, AUTOLABEL_LABEL_FNS)):
            if v is not None and (not isinstance(v, str) or v not in allowed):
                raise Problem(422, "Invalid parameter", f"unknown {name} {v!r}", field=name,
                              fix=f"use one of {', '.join(allowed)}, or leave it out for the default",
                              code="invalid_parameter")
        return {"task": TASK_AUTOLABEL, "preset": preset, "label_fn": label_fn,
                "sensor_period_s": (1.0 / sensor_hz) if sensor_hz else None, "response_encoding": wire.HDF5}

    def _autolabel_only(**given: Any) -> None:
        """422 for an autolabel parameter on an undistortion job."""
        for name, v in given.items():
            if v is not None:
                raise Problem(422, "Invalid parameter", f"{name} applies to task=autolabel only", field=name,
                              fix="add task=autolabel, or leave it out", code="invalid_parameter")

    def _require_consumers(task: str) -> None:
        """503 + Retry-After for an autolabel job while no worker consumes its queue (it would
        wait, queued, until one does); the undistort queues are covered by /readyz."""
        if task != TASK_AUTOLABEL:
            return
        if ctx["dispatcher"].consumers(QUEUE_AUTOLABEL) == 0:
            metrics_ref["m"].shed.labels("no_workers").inc()
            raise Problem(503, "Service unavailable", f"no worker consumes the queue {QUEUE_AUTOLABEL}",
                          fix=f"retry later; operators: run a worker with --queues {QUEUE_AUTOLABEL} "
                              "(alone or with himo.cpu,himo.flow)", code="no_workers", headers={"Retry-After": "30"})

    def _encoding(request: Request) -> str:
        try:
            return wire.encoding_for(request.headers.get("content-type"))
        except InputError as exc:
            raise Problem(415, "Unsupported media type", exc.problem, field="Content-Type", fix=exc.fix) from exc

    def _response_encoding(request: Request, default: str) -> str:
        for part in request.headers.get("accept", "").split(","):
            ct = part.split(";")[0].strip().lower()
            if ct in wire.CONTENT_TYPES:
                return ct
        return default

    def _shed_if_full() -> None:
        depth = sum(ctx["dispatcher"].queue_depth().values())
        if depth >= settings.max_queued:
            metrics_ref["m"].shed.labels("queue").inc()
            raise Problem(503, "Service unavailable", f"{depth} jobs are waiting (limit {settings.max_queued})",
                          fix="retry after the Retry-After delay", code="queue_full", headers={"Retry-After": "10"})

    def _idem_key(request: Request) -> Optional[str]:
        idem = request.headers.get("idempotency-key")
        if idem is None:
            return None
        if not (1 <= len(idem) <= 200) or not all(33 <= ord(c) < 127 for c in idem):
            raise Problem(422, "Invalid parameter", "Idempotency-Key must be 1-200 printable ASCII characters",
                          field="Idempotency-Key", fix="use a UUID", code="invalid_parameter")
        return idem

    def _check_active(owner: str) -> None:
        """Per-tenant concurrency: jobs queued or running (429 beyond ``max_active_per_key``)."""
        limit = settings.max_active_per_key
        if limit <= 0:
            return
        mine = active.setdefault(owner, set())
        if len(mine) >= limit:
            store = ctx["store"]
            for jid in list(mine):
                if store.job_state(jid) in (None, *TERMINAL):
                    mine.discard(jid)
        if len(mine) >= limit:
            metrics_ref["m"].shed.labels("tenant_concurrency").inc()
            raise Problem(429, "Too many requests", f"this API key has {len(mine)} jobs queued or running "
                          f"(limit {limit})", field="X-API-Key", fix="wait for a job to finish, then retry",
                          code="too_many_jobs", headers={"Retry-After": "5"})

    def _create(kind: str, items: list[dict], params: dict, fingerprint: str, idem: Optional[str],
                owner: str = ANONYMOUS) -> tuple[dict, bool]:
        store, disp = ctx["store"], ctx["dispatcher"]
        _check_active(owner)
        job = new_job(kind=kind, items=items, params=params, fingerprint=fingerprint)
        job["owner"] = owner
        try:  # idempotency keys are scoped by tenant: B reusing A's key gets its own job
            job, created = store.create_job(job, settings.result_ttl_s,
                                            (f"{owner}:{idem}", fingerprint) if idem else None,
                                            blob_limit=settings.max_blob_bytes_per_job,
                                            blob_ttl_s=settings.blob_ttl_s)
        except IdempotencyConflict as exc:
            raise Problem(409, "Conflict", "this Idempotency-Key was already used for a different request",
                          field="Idempotency-Key", fix="use a new key for a new request") from exc
        except BlobBudgetExceeded as exc:
            raise Problem(413, "Payload too large", str(exc), field="body",
                          fix="send fewer frames per job (HIMO_MAX_BLOB_BYTES_PER_JOB)") from exc
        if created and settings.max_active_per_key > 0:
            active.setdefault(owner, set()).add(job["id"])
        if created or (job["state"] == "queued" and not job.get("dispatched")
                       and time.time() - float(job.get("created_at") or 0) > 2.0):
            # a replay of a request whose job was recorded but never dispatched (its first answer
            # was a 503) dispatches it now; a duplicate dispatch is harmless (stage leases, outputs
            # by key), a lost one is not
            try:
                disp.submit(job)
            except Exception:
                if created:
                    try:
                        store.delete_job(job["id"])  # not accepted: the client gets 503 and retries
                    except Exception:  # store down: the record stays undispatched; a retry dispatches it
                        log.warning("job %s recorded but not dispatched (store unreachable)", job["id"])
                raise
            try:
                store.update_job(job["id"], dispatched=True)
            except Exception:  # dispatched: the record's flag is only an optimisation for replays
                log.warning("job %s dispatched; could not mark it", job["id"])
        return job, created

    async def _accept_upload(request: Request, kind: str, params: dict, body: bytes, enc: str) -> tuple[dict, bool]:
        m = metrics_ref["m"]
        route = request.scope.get("route")
        m.payload.labels(getattr(route, "path", "?"), enc).observe(len(body))
        if enc == wire.JSON and len(body) > settings.max_json_bytes:
            m.validation.labels("too_large").inc()
            raise Problem(413, "Payload too large", f"JSON bodies are limited to {settings.max_json_bytes} bytes",
                          field="body", fix=f"send {wire.ARRAYS} or {wire.HDF5} for large scenes")
        period = params["sensor_period_s"]
        try:
            scene = await run_in_threadpool(ctx["decoder"].decode, body, enc, sensor_period_s=period)
        except (HimoError, Problem):
            raise
        except Exception as exc:  # an unknown decoder failure is still the input's: 422, counted, logged
            log.exception("decoding a %s upload failed unexpectedly", enc)
            raise DecodeFailure("internal", f"the body could not be decoded as {enc} ({type(exc).__name__})",
                                "check the file; the server logged the details") from exc
        if params.get("task") == TASK_AUTOLABEL:
            scene.require_frames(2, "autolabelling (DUFOMap and NND compare sweeps)")
        else:
            scene.require_frames(2, "scene-flow-based undistortion")
        await run_in_threadpool(_shed_if_full)
        await run_in_threadpool(_require_consumers, params.get("task") or TASK_UNDISTORT)
        key = hashlib.sha256(body).hexdigest()
        name = str(request.query_params.get("name") or scene.scene_id)[:200]
        item = {"name": name, "source": {"blob": key, "encoding": enc}, "frames": len(scene),
                "points": int(sum(f.num_points for f in scene.frames)), "digest": digest(key, period, name)}
        store = ctx["store"]
        await run_in_threadpool(store.put_blob, key, body, settings.blob_ttl_s)
        env = getattr(ctx["dispatcher"], "env", None)
        if env is not None:  # embedded: hand the validated scene to the in-process stages
            env.remember(item["digest"], scene)
        fingerprint = digest(key, params)
        return await run_in_threadpool(_create, kind, [item], params, fingerprint, _idem_key(request),
                                       _owner(request))

    def _base(request: Request) -> str:
        return str(request.base_url).rstrip("/")

    async def _wait_done(job_id: str, wait: float) -> Optional[dict]:
        store = ctx["store"]
        # woken by the job thread (embedded) or by the store's final-state message (Redis): a
        # poller that wakes every few ms slowed the job ~20 % on this 2-core machine (measured)
        await ctx["dispatcher"].wait_final(job_id, wait)
        return await run_in_threadpool(store.get_job, job_id)

    def _accepted(request: Request, job: dict, created: bool) -> JSONResponse:
        view = job_view(job, _base(request))
        return JSONResponse(view, status_code=202 if created else 200,
                            headers={"Location": f"/v1/jobs/{job['id']}", "Retry-After": "1"})

    async def _result_response(job: dict, item: int) -> Response:
        if job["state"] == "failed":
            err = job.get("error") or {}
            status = 500 if err.get("code") == "internal" else 422
            raise Problem(status, "Job failed", err.get("problem", "the job failed"), field=err.get("field"),
                          fix=err.get("fix", ""), code=err.get("code", "job_failed"))
        if job["state"] == "cancelled":
            raise Problem(409, "Job cancelled", "the job was cancelled; it has no result", code="cancelled")
        iv = ItemView(job, item)
        if job["state"] != "succeeded" and not iv.result:
            raise Problem(409, "Not ready", f"the job is {job['state']} (stage {job.get('stage')})",
                          fix=f"poll GET /v1/jobs/{job['id']} until state is succeeded", code="not_ready",
                          headers={"Retry-After": "1"})
        res, err = iv.result, iv.error
        if not res and err:  # one bad scene of a batch
            raise Problem(500 if err.get("code") == "internal" else 422, "Scene failed", err.get("problem", ""),
                          field=err.get("field"), fix=err.get("fix", ""), code=err.get("code", "item_failed"))
        if not res:
            raise Problem(404, "Not found", f"item {item} has no result", field="item")
        data = await run_in_threadpool(ctx["store"].get_blob, res["key"])
        if data is None:
            raise Problem(410, "Gone", "the result expired", fix=f"results are kept {settings.result_ttl_s} s")
        name = job["items"][item]["name"]
        if task_of(job) == TASK_AUTOLABEL:  # the labelled scene, as `himo autolabel` writes it
            al = iv.autolabel or {}
            headers = {"X-Himo-Job-Id": job["id"], "X-Himo-Task": TASK_AUTOLABEL,
                       "Content-Disposition": content_disposition(f"{name}.autolabel.h5")}
            preset = al.get("preset") or job["params"].get("preset")
            if isinstance(preset, str):
                headers["X-Himo-Autolabel-Preset"] = content_disposition_token(preset)
            return Response(data, media_type=res["content_type"], headers=headers)
        headers = {"X-Himo-Job-Id": job["id"], "X-Himo-Estimator": job["params"]["estimator"]}
        rep = iv.report
        if rep:
            tot = rep["after"]["reference"].get("Total") or {}
            for k in ("cde", "mpe"):
                if tot.get(k) is not None and math.isfinite(tot[k]):
                    headers[f"X-Himo-{k.upper()}-Total"] = f"{tot[k]:.6f}"
        ext = {wire.HDF5: "h5", wire.ARRAYS: "himo", wire.JSON: "json"}[res["content_type"]]
        headers["Content-Disposition"] = content_disposition(f"{name}.result.{ext}")
        return Response(data, media_type=res["content_type"], headers=headers)

    @app.post("/v1/undistort", tags=["undistort"], dependencies=[auth], status_code=200,
              summary="Undistort a scene; 200 with the result within `wait`, else 202 with the job URL",
              response_class=Response, openapi_extra=scene_body(with_source=False),
              responses={200: RESULT, 202: job_response("still running: poll the Location"),
                         **V1, **problems(409, 413, 415)})
    async def undistort(request: Request,
                        estimator: Optional[EstimatorName] = Query(None, description=f"one of {', '.join(REGISTRY)}"),
                        sensor_hz: Optional[float] = Query(None, ge=1, le=100, description="LiDAR rate (Hz); default from the scene"),
                        wait: float = Query(30.0, ge=0, le=settings.wait_max_s, description="seconds to wait for the result"),
                        eval_preset: Optional[PresetName] = Query(None, description=f"metrics preset: {', '.join(PRESETS)}"),
                        metrics: bool = Query(True, description="compute CDE/MPE when the scene has ground truth"),
                        name: Optional[str] = Query(None, max_length=200, description="scene name (result file name)")):
        enc = _encoding(request)
        if wait > settings.wait_max_s:
            raise Problem(422, "Invalid parameter", f"wait must be ≤ {settings.wait_max_s} s", field="wait")
        params = _params(estimator, sensor_hz, eval_preset, _response_encoding(request, enc), metrics)
        body = await request.body()
        job, created = await _accept_upload(request, "sync", params, body, enc)
        job = await _wait_done(job["id"], wait)
        if job is not None and job["state"] in TERMINAL:
            return await _result_response(job, 0)
        return _accepted(request, job, True)

    @app.post("/v1/jobs", tags=["jobs"], dependencies=[auth], status_code=202,
              summary="Submit a job: a scene upload, or JSON {source: path} of a file or directory of scenes",
              openapi_extra=scene_body(with_source=True),
              responses={200: job_response("the job an earlier request with this Idempotency-Key created", True),
                         202: job_response("accepted: poll the Location", True), **V1, **problems(409, 413, 415)})
    async def submit_job(request: Request,
                         estimator: Optional[EstimatorName] = Query(None),
                         sensor_hz: Optional[float] = Query(None, ge=1, le=100),
                         eval_preset: Optional[PresetName] = Query(None),
                         metrics: bool = Query(True),
                         name: Optional[str] = Query(None, max_length=200, description="scene name (result file name)"),
                         task: TaskName = Query(TASK_UNDISTORT, description="undistort (default), or autolabel: "
                                                "DUFOMap + cluster + NND labels; the result is the labelled scene (HDF5)"),
                         preset: Optional[AutoLabelPresetName] = Query(
                             None, description="task=autolabel: the dataset preset "
                                               f"({', '.join(AUTOLABEL_PRESET_NAMES)}); default: chosen for the scene"),
                         label_fn: Optional[LabelFnName] = Query(
                             None, description="task=autolabel: the label function "
                                               f"({', '.join(AUTOLABEL_LABEL_FNS)}); default: the preset's")):
        enc = _encoding(request)
        body = await request.body()
        if enc == wire.JSON:
            try:
                doc = json.loads(body) if body else None
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise Problem(422, "Invalid input", f"body is not valid JSON ({exc})", field="body") from exc
            if isinstance(doc, dict) and "source" in doc:
                return await _submit_path(request, doc)
        if task == TASK_AUTOLABEL:
            params = _autolabel_params(preset, label_fn, sensor_hz,
                                       {"estimator": estimator, "eval_preset": eval_preset})
        else:
            _autolabel_only(preset=preset, label_fn=label_fn)
            params = _params(estimator, sensor_hz, eval_preset, _response_encoding(request, enc), metrics)
        job, created = await _accept_upload(request, "batch", params, body, enc)
        return _accepted(request, job, created)

    async def _submit_path(request: Request, doc: dict) -> JSONResponse:
        allowed = {"source", "estimator", "sensor_hz", "eval_preset", "response_encoding", "task", "preset",
                   "label_fn"}
        extra = set(doc) - allowed
        if extra:
            raise Problem(422, "Invalid parameter", f"unknown field(s) {sorted(extra)}", field=sorted(extra)[0],
                          fix=f"allowed fields: {sorted(allowed)}")
        hz = doc.get("sensor_hz")
        if hz is not None and (not isinstance(hz, (int, float)) or isinstance(hz, bool) or not 1 <= hz <= 100):
            raise Problem(422, "Invalid parameter", f"sensor_hz must be a number in [1, 100], got {hz!r}",
                          field="sensor_hz", fix="give the LiDAR rate in Hz, e.g. 10")
        task = TASK_UNDISTORT if doc.get("task") is None else doc["task"]  # null = absent, as for every field
        if not isinstance(task, str) or task not in TASKS:
            raise Problem(422, "Invalid parameter", f"unknown task {task!r}", field="task",
                          fix=f"use one of {', '.join(TASKS)}")
        renc = doc.get("response_encoding") or wire.HDF5
        if not isinstance(renc, str) or renc not in wire.CONTENT_TYPES:
            raise Problem(422, "Invalid parameter", f"unknown response_encoding {renc!r}", field="response_encoding",
                          fix=f"use one of {', '.join(wire.CONTENT_TYPES)}")
        if task == TASK_AUTOLABEL:
            if renc != wire.HDF5:
                raise Problem(422, "Invalid parameter", "task=autolabel results are HDF5 only",
                              field="response_encoding", fix=f"leave it out, or send {wire.HDF5}")
            params = _autolabel_params(doc.get("preset"), doc.get("label_fn"), hz,
                                       {"estimator": doc.get("estimator"), "eval_preset": doc.get("eval_preset")})
        else:
            _autolabel_only(preset=doc.get("preset"), label_fn=doc.get("label_fn"))
            params = _params(doc.get("estimator"), hz, doc.get("eval_preset"), renc)
        items = await run_in_threadpool(_path_items, doc.get("source"), params["sensor_period_s"])
        await run_in_threadpool(_shed_if_full)
        await run_in_threadpool(_require_consumers, task)
        fingerprint = digest([it["digest"] for it in items], params)
        job, created = await run_in_threadpool(_create, "batch", items, params, fingerprint,
                                               _idem_key(request), _owner(request))
        return _accepted(request, job, created)

    def _path_items(source: Any, period: Optional[float]) -> list[dict]:
        if not isinstance(source, str) or not source:
            raise Problem(422, "Invalid parameter", "source must be a path or file:// URI", field="source",
                          fix='send one path as a string, e.g. "source": "/data/logs/x.h5"')
        if "\x00" in source or len(source) > 4096 or any(len(part) > 255 for part in source.split("/")):
            raise Problem(422, "Invalid parameter", "source holds a NUL byte or is too long (4096 bytes, "
                          "255 per path component)", field="source", fix="send a plain path under the data roots")
        if "://" in source and not source.startswith("file://"):
            raise Problem(422, "Invalid parameter", f"unsupported URI scheme in {source!r}", field="source",
                          fix="use a path or file:// URI under the server's HIMO_DATA_ROOTS")
        path = Path(source[7:] if source.startswith("file://") else source)
        if not settings.data_roots:
            raise Problem(403, "Forbidden", "server-side paths are disabled on this server", field="source",
                          fix="upload the scene, or ask the operator to set HIMO_DATA_ROOTS")
        roots = [Path(os.path.realpath(r)) for r in settings.data_roots]

        def inside(p: Path) -> Path:  # symlinks resolved, then checked: an escaping link is refused
            real = Path(os.path.realpath(p))
            if not any(real == r or r in real.parents for r in roots):
                raise Problem(403, "Forbidden", f"{source if p == path else p} resolves outside the allowed "
                              "data roots", field="source", fix=f"use a path under {', '.join(settings.data_roots)} "
                              "(symbolic links must stay inside them)")
            return real

        real = inside(path)
        if not real.exists():
            raise Problem(422, "Invalid input", f"{source} does not exist", field="source")
        from himo_lib.io import scene_kind

        def is_scene(p: Path) -> bool:
            if p.is_dir():
                return (p / "sensors" / "lidar").is_dir()
            return p.suffix.lower() in (".h5", ".hdf5", ".pcap", ".osf")

        if real.is_dir() and not (real / "sensors" / "lidar").is_dir():
            paths = sorted(inside(p) for p in real.iterdir() if is_scene(p))
            if not paths:
                raise Problem(422, "Invalid input", f"{source} holds no scenes (.h5, AV2 logs, .pcap/.osf)",
                              field="source")
            if len(paths) > 10000:
                raise Problem(422, "Invalid input", f"{len(paths)} scenes in one job (limit 10000)", field="source",
                              fix="split the directory")
        else:
            scene_kind(real)
            paths = [real]
        items = []
        for p in paths:
            st = p.stat()
            items.append({"name": p.stem if p.is_file() else p.name, "source": {"path": str(p)},
                          "frames": None, "points": None,
                          "digest": digest(str(p), st.st_size, st.st_mtime_ns, period)})
        return items

    async def _own_job(request: Request, job_id: str) -> dict:
        """The job if this tenant created it; another key's job is indistinguishable from none (404)."""
        job = None
        if _JOB_ID.match(job_id):
            job = await run_in_threadpool(ctx["store"].get_job, job_id)
        if job is None or job.get("owner", ANONYMOUS) != _owner(request):
            raise Problem(404, "Not found", f"no job {job_id[:64]} (unknown or expired)", field="job_id",
                          fix="use the id returned when the job was submitted, with the same API key")
        return job

    @app.get("/v1/jobs/{job_id}", tags=["jobs"], dependencies=[auth], operation_id="get_job", summary="Job state, stage, progress, timings, error",
             responses={200: job_response("the job"), **V1, **problems(404)})
    async def get_job(request: Request, job_id: str):
        return job_view(await _own_job(request, job_id), _base(request))

    @app.get("/v1/jobs/{job_id}/result", tags=["jobs"], dependencies=[auth], operation_id="get_result", summary="The result of a finished job",
             response_class=Response, responses={200: RESULT, **V1, **problems(404, 409, 410)})
    async def get_result(request: Request, job_id: str, item: Optional[int] = Query(None, ge=0)):
        job = await _own_job(request, job_id)
        n = len(job["items"])
        if item is None:
            if n > 1:
                raise Problem(422, "Invalid parameter", f"the job has {n} scenes", field="item",
                              fix=f"ask for one with ?item=0..{n - 1} (GET the job for their names)")
            item = 0
        if item >= n:
            raise Problem(404, "Not found", f"the job has no item {item} (items 0..{n - 1})", field="item",
                          fix=f"ask for ?item=0..{n - 1}")
        return await _result_response(job, item)

    @app.delete("/v1/jobs/{job_id}", tags=["jobs"], dependencies=[auth], operation_id="cancel_job", summary="Cancel a job",
                responses={200: job_response("the cancelled job"), **V1, **problems(404, 409)})
    async def cancel_job(request: Request, job_id: str):
        store = ctx["store"]
        job = await _own_job(request, job_id)
        ok = await run_in_threadpool(lambda: store.set_state(job_id, "cancelled", finished_at=time.time()))
        if not ok:
            raise Problem(409, "Conflict", f"the job is already {job['state']}", code="already_final")
        notify = getattr(ctx["dispatcher"], "notify", None)
        if notify is not None:
            notify(job_id)  # a request waiting on it answers now
        return job_view(await run_in_threadpool(store.get_job, job_id), _base(request))

    app.add_middleware(LimitsAndMetrics, settings=settings, metrics_ref=metrics_ref)
    return app
