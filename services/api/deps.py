"""FastAPI dependencies of the REST API: the shared state of the process, read from ``app.state``.

:func:`services.api.app.create_app` puts on ``app.state``: ``settings``, ``keys`` (the
:class:`ApiKeys` check), ``limiter`` (:class:`~services.api.middleware.KeyLimiter`) and ``active``
(per-tenant ids of jobs not yet known final); its lifespan adds ``store``, ``dispatcher``,
``decoder`` and ``metrics``. The providers here hand them to the routes:

* :func:`get_settings`, :func:`get_store`, :func:`get_dispatcher`, :func:`get_metrics`,
  :func:`get_limiter`, :func:`get_keys`, and :func:`get_services` (all of it as one :class:`Services`);
* :func:`require_key`: the API-key check and per-tenant rate limit of every ``/v1`` route (401,
  403, 429); :func:`require_ops_key`: the key check alone, for the ops routes under
  ``HIMO_PROTECT_OPS``. Both record the tenant on ``request.state.owner`` (:func:`owner`).
"""

from __future__ import annotations

import hashlib
import hmac
import math
from dataclasses import dataclass
from typing import Optional, Protocol, Sequence

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader

from ..config import Settings
from ..decode import DecodeSandbox
from ..store import Store
from .metrics import ApiMetrics
from .middleware import KeyLimiter
from .problems import Problem

__all__ = ["ANONYMOUS", "ApiKeys", "Dispatcher", "Services", "get_dispatcher", "get_keys", "get_limiter",
           "get_metrics", "get_services", "get_settings", "get_store", "owner", "owner_of", "require_key",
           "require_ops_key"]

#: the tenant of every request when no API keys are configured
ANONYMOUS = "anonymous"


class Dispatcher(Protocol):
    """What the API needs of a job dispatcher (:mod:`services.worker.dispatch`: Celery or embedded)."""

    mode: str

    def queue_depth(self) -> dict[str, int]: ...

    def consumers(self, queue: str) -> int: ...

    def ready(self) -> dict: ...

    async def wait_final(self, job_id: str, timeout: float) -> None: ...

    def submit(self, job: dict) -> None: ...

    def shutdown(self) -> None: ...


@dataclass(frozen=True)
class Services:
    """The started process state a request works with (see the module docstring)."""

    settings: Settings
    store: Store
    dispatcher: Dispatcher
    decoder: DecodeSandbox
    metrics: ApiMetrics
    active: dict[str, set]  # owner -> ids of its jobs not yet known final (this process)


def owner_of(key: str) -> str:
    """The tenant id of an API key: a prefix of its SHA-256 (the key itself is never stored or logged)."""
    return "k" + hashlib.sha256(key.encode()).hexdigest()[:24]


def owner(request: Request) -> str:
    """The tenant of the request (set by :func:`require_key`), :data:`ANONYMOUS` without keys."""
    return getattr(request.state, "owner", ANONYMOUS)


class ApiKeys:
    """The configured API keys, as SHA-256 digests, and the tenant id of each."""

    def __init__(self, keys: Sequence[str]) -> None:
        self.hashes = [hashlib.sha256(k.encode()).digest() for k in keys]
        self.owners = {h: "k" + h.hex()[:24] for h in self.hashes}

    def identify(self, request: Request) -> str:
        """The tenant of the request's key (``X-API-Key`` or ``Authorization: Bearer``); 401 without
        one, 403 for a key not listed; :data:`ANONYMOUS` when no keys are configured."""
        if not self.hashes:
            return ANONYMOUS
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
        for x in self.hashes:  # every key compared, in constant time
            if hmac.compare_digest(h, x):
                match = x
        if match is None:
            raise Problem(403, "Forbidden", "the API key is not valid for this service", field="X-API-Key",
                          fix="use a key listed in the server's HIMO_API_KEYS")
        return self.owners[match]


# Providers are ``async def``: FastAPI would run plain functions in its thread pool.

async def get_settings(request: Request) -> Settings:
    """The server's settings."""
    return request.app.state.settings


async def get_store(request: Request) -> Store:
    """The job store (set at startup)."""
    return request.app.state.store


async def get_dispatcher(request: Request) -> Dispatcher:
    """The job dispatcher, Celery or embedded (set at startup)."""
    return request.app.state.dispatcher


async def get_metrics(request: Request) -> Optional[ApiMetrics]:
    """The process's metrics (None before startup)."""
    return request.app.state.metrics


async def get_limiter(request: Request) -> KeyLimiter:
    """The per-tenant rate limiter of this process."""
    return request.app.state.limiter


async def get_keys(request: Request) -> ApiKeys:
    """The configured API keys."""
    return request.app.state.keys


async def get_services(request: Request) -> Services:
    """Settings, store, dispatcher, decoder, metrics and tenant job sets as one :class:`Services`."""
    st = request.app.state
    return Services(settings=st.settings, store=st.store, dispatcher=st.dispatcher, decoder=st.decoder,
                    metrics=st.metrics, active=st.active)


#: the API-key security scheme of the OpenAPI document (what Swagger UI's "Authorize" fills in);
#: checking stays :meth:`ApiKeys.identify`'s (auto_error off: a deployment without keys is open)
API_KEY_SCHEME = APIKeyHeader(name="X-API-Key", scheme_name="ApiKey", auto_error=False,
                              description="Required when the deployment sets HIMO_API_KEYS "
                                          "(401 without, 403 for an unknown key); jobs are owned per key.")


async def require_key(request: Request, keys: ApiKeys = Depends(get_keys),
                      limiter: KeyLimiter = Depends(get_limiter),
                      m: Optional[ApiMetrics] = Depends(get_metrics),
                      _documented: Optional[str] = Security(API_KEY_SCHEME)) -> None:
    """The API key (when configured) and the tenant's rate limit: 401, 403, or 429 + Retry-After."""
    request.state.owner = tenant = keys.identify(request)
    wait = limiter.take(tenant)
    if wait is not None:
        if m is not None:
            m.shed.labels("rate_limit").inc()
        raise Problem(429, "Too many requests", f"this API key is limited to {limiter.rate:g} requests/s "
                      f"(burst {limiter.burst})", field="X-API-Key", fix="retry after the Retry-After delay",
                      code="rate_limited", headers={"Retry-After": str(max(1, math.ceil(wait)))})


async def require_ops_key(request: Request, keys: ApiKeys = Depends(get_keys),
                          _documented: Optional[str] = Security(API_KEY_SCHEME)) -> None:
    """The API key of an ops route (``/metrics``, ``/docs``, ``/openapi.json`` under
    ``HIMO_PROTECT_OPS``): 401 or 403, no rate limit."""
    request.state.owner = keys.identify(request)
