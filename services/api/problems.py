"""RFC 9457 problem details of the REST API: the :class:`Problem` error, its
``application/problem+json`` response (:func:`problem_response`) and the exception handlers that
turn every failure into one (:func:`install_handlers`).

Every error a route, a dependency or the middleware raises is a :class:`Problem`; the handlers map
the other exceptions: :class:`~himo_lib.errors.InputError` and request validation to 422,
:class:`~himo_lib.errors.ConfigError` to 422, the job store or broker down (or full) to 503 +
``Retry-After``, Starlette's 404/405 (with ``Allow`` listing every method of the path) and anything
else to 500 without a traceback. Handlers count what they see in ``app.state.metrics`` (the
:class:`~services.api.metrics.ApiMetrics` of the process, ``None`` before startup).
"""

from __future__ import annotations

import logging
from typing import Optional

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from kombu.exceptions import OperationalError as _BrokerDown
from redis.exceptions import RedisError as _StoreDown
from starlette.exceptions import HTTPException as StarletteHTTPException

from himo_lib.errors import ConfigError, InputError

from ..decode import DecodeFailure

__all__ = ["Problem", "problem_response", "install_handlers"]

log = logging.getLogger("himo.api")


class Problem(Exception):
    """An HTTP error with an RFC 9457 body."""

    def __init__(self, status: int, title: str, detail: str, *, field: Optional[str] = None,
                 fix: str = "", code: str = "", headers: Optional[dict] = None) -> None:
        super().__init__(detail)
        self.status, self.title, self.detail = status, title, detail
        self.field, self.fix, self.code, self.headers = field, fix, code or title.lower().replace(" ", "_"), headers


def problem_response(p: Problem) -> JSONResponse:
    """The ``application/problem+json`` response of ``p`` (with its headers)."""
    body = {"type": f"https://himo.dev/problems/{p.code}", "title": p.title, "status": p.status,
            "detail": p.detail, "code": p.code, "field": p.field, "fix": p.fix}
    return JSONResponse(body, status_code=p.status, media_type="application/problem+json", headers=p.headers)


def _metrics(request: Request):
    return getattr(request.app.state, "metrics", None)


def _routes(app: FastAPI):
    """Every route of ``app``, those of included routers too: FastAPI >= 0.16x keeps an included
    router as one entry of ``app.router.routes``; older versions copy its routes there."""
    try:
        from fastapi.routing import iter_route_contexts
    except ImportError:
        return app.router.routes
    return iter_route_contexts(app.router.routes)


async def _on_problem(request: Request, exc: Problem):
    return problem_response(exc)


async def _on_input(request: Request, exc: InputError):
    m = _metrics(request)
    if m is not None:
        reason = (f"decode_{exc.reason}" if isinstance(exc, DecodeFailure)
                  else "format" if type(exc).__name__ == "FormatError" else "invalid")
        m.validation.labels(reason).inc()
    return problem_response(Problem(422, "Invalid input", exc.problem, field=exc.field, fix=exc.fix,
                                    code="invalid_input"))


async def _on_config(request: Request, exc: ConfigError):
    return problem_response(Problem(422, "Invalid parameter", str(exc), code="invalid_parameter"))


async def _on_validation(request: Request, exc: RequestValidationError):
    errs = exc.errors()
    first = errs[0] if errs else {}
    field = ".".join(str(x) for x in first.get("loc", ()) if x not in ("query", "body", "header"))
    m = _metrics(request)
    if m is not None:
        m.validation.labels("parameter").inc()
    return problem_response(Problem(422, "Invalid parameter", first.get("msg", "invalid request"),
                                    field=field or None, fix="see /docs for the accepted values",
                                    code="invalid_parameter"))


async def _on_store_down(request: Request, exc: Exception):
    m = _metrics(request)
    if "OOM" in str(exc) or "OutOfMemory" in type(exc).__name__:
        if m is not None:
            m.shed.labels("store_full").inc()
        return problem_response(Problem(503, "Service unavailable", "the job store is full (Redis maxmemory "
                                        "reached); jobs already accepted are kept and finish",
                                        fix="retry after the Retry-After delay", code="store_full",
                                        headers={"Retry-After": "30"}))
    if m is not None:
        m.shed.labels("store_down").inc()
    return problem_response(Problem(503, "Service unavailable", f"the job store is unreachable ({type(exc).__name__})",
                                    fix="retry after the Retry-After delay", code="store_unavailable",
                                    headers={"Retry-After": "5"}))


async def _on_http(request: Request, exc: StarletteHTTPException):
    headers = dict(exc.headers or {})
    if exc.status_code == 405:  # every method of the path, not only the first route's
        path = request.url.path
        allowed = {m for r in _routes(request.app) if getattr(r, "methods", None)
                   and getattr(r, "path_regex", None) is not None and r.path_regex.match(path) for m in r.methods}
        headers["Allow"] = ", ".join(sorted(allowed))
    title = {404: "Not found", 405: "Method not allowed"}.get(exc.status_code, "HTTP error")
    return problem_response(Problem(exc.status_code, title, str(exc.detail), headers=headers or None,
                                    fix="see /docs for the routes" if exc.status_code in (404, 405) else ""))


async def _on_bug(request: Request, exc: Exception):  # a defect: never a traceback to the client
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    m = _metrics(request)
    if m is not None:
        m.validation.labels("internal").inc()
    return problem_response(Problem(500, "Internal error", f"the server failed ({type(exc).__name__}); this is a bug",
                                    fix="retry; report it with the time of the request", code="internal"))


def install_handlers(app: FastAPI) -> None:
    """Register the problem+json exception handlers on ``app``."""
    app.add_exception_handler(Problem, _on_problem)
    app.add_exception_handler(InputError, _on_input)
    app.add_exception_handler(ConfigError, _on_config)
    app.add_exception_handler(RequestValidationError, _on_validation)
    app.add_exception_handler(_BrokerDown, _on_store_down)
    app.add_exception_handler(_StoreDown, _on_store_down)
    app.add_exception_handler(StarletteHTTPException, _on_http)
    app.add_exception_handler(Exception, _on_bug)
