"""ASGI middleware and request limits of the REST API.

* :class:`LimitsAndMetrics`: the body-size limit (``HIMO_MAX_BODY_BYTES``, checked on
  ``Content-Length`` and on the bytes actually streamed: 413 problem+json) and the request metrics
  (count, latency and in-flight gauge per route), read from ``app.state``.
* :class:`KeyLimiter`: the per-tenant token bucket behind the 429 of :func:`services.api.deps.require_key`.
"""

from __future__ import annotations

import time
from typing import Any, Optional

from .metrics import ApiMetrics
from .problems import Problem, problem_response

__all__ = ["LimitsAndMetrics", "KeyLimiter"]


class _BodyTooLarge(Exception):
    pass


class LimitsAndMetrics:
    """ASGI middleware: the body-size limit (Content-Length and streamed bytes) and request metrics.

    ``state`` is the application's ``app.state``: its ``settings`` give the limit, its ``metrics``
    (set at startup; ``None`` before) count the requests.
    """

    def __init__(self, app, state: Any) -> None:
        self.app, self.state = app, state

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.state.settings.max_body_bytes
        too_large = Problem(413, "Payload too large", f"the request body exceeds the limit of {limit} bytes",
                            field="body", fix="send fewer frames per request, or use POST /v1/jobs with a "
                                              "server-side path for whole logs")
        headers = dict(scope.get("headers") or [])
        cl = headers.get(b"content-length")
        t0 = time.perf_counter()
        state = {"status": 500, "started": False}
        m: Optional[ApiMetrics] = getattr(self.state, "metrics", None)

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
            await problem_response(too_large)(scope, receive, send_wrapper)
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
                await problem_response(too_large)(scope, receive, send_wrapper)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            if gauge is not None:
                gauge.dec()
            await finish(route)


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
