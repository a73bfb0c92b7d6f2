"""The ops routes: ``GET /healthz`` (liveness), ``GET /readyz`` (readiness: store, workers,
estimator; cached for 1 s) and ``GET /metrics`` (Prometheus; key-protected under ``HIMO_PROTECT_OPS``).

:func:`readiness` is also what the gRPC health service follows (see :mod:`services.api.app`).
"""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.concurrency import run_in_threadpool

from himo_lib import __version__

from ...config import Settings
from ..deps import get_metrics, require_ops_key
from ..metrics import ApiMetrics
from ..schema import problems

__all__ = ["build_router", "readiness"]


def readiness(state: Any) -> tuple[bool, dict]:
    """``(ready, checks)`` of the process whose ``app.state`` is ``state``; each check ``{"ok",
    "detail", ...}`` (``"required": False``: reported, not needed). Cached for 1 s."""
    t, cached = getattr(state, "ready_cache", (0.0, None))
    if cached is not None and time.monotonic() - t < 1.0:
        return cached
    checks: dict[str, dict] = {}
    if getattr(state, "draining", False):
        checks["draining"] = {"ok": False, "detail": "shutting down"}
    store, disp = getattr(state, "store", None), getattr(state, "dispatcher", None)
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
    state.ready_cache = (time.monotonic(), out)
    return out


def build_router(settings: Settings) -> APIRouter:
    """The ops routes; with ``protect_ops`` and API keys, ``/metrics`` needs a key (no rate limit;
    the docs pages: :mod:`.docs`)."""
    protect = settings.protect_ops and bool(settings.api_keys)
    ops_auth = Depends(require_ops_key)
    router = APIRouter()

    @router.get("/healthz", tags=["health"], summary="Liveness: the process answers (checks nothing external)")
    async def healthz():
        return {"status": "ok", "version": __version__}

    @router.get("/readyz", tags=["health"], summary="Readiness: store reachable, workers consuming, estimator loaded",
                responses={503: {"description": "not ready (Retry-After); the JSON lists each check",
                                 "content": {"application/json": {}}}})
    async def readyz(request: Request):
        state = request.app.state
        ok, checks = await run_in_threadpool(readiness, state)
        return JSONResponse({"ready": ok, "mode": getattr(getattr(state, "dispatcher", None), "mode", None),
                             "checks": checks},
                            status_code=200 if ok else 503, headers=None if ok else {"Retry-After": "5"})

    @router.get("/metrics", tags=["health"], summary="Prometheus metrics (API key needed when HIMO_PROTECT_OPS=1)",
                dependencies=[ops_auth] if protect else [],
                responses={200: {"content": {CONTENT_TYPE_LATEST.split(";")[0]: {}}, "description": "metrics"},
                           **(problems(401, 403) if protect else {})})
    async def prom(m: ApiMetrics = Depends(get_metrics)):
        data = await run_in_threadpool(generate_latest, m.registry)
        return Response(data, media_type=CONTENT_TYPE_LATEST)

    return router
