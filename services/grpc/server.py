"""The HiMo gRPC server (grpc.aio), its lifecycle: :func:`start_grpc_server`, :class:`GrpcHandle`
(graceful stop) and the standalone ``main`` CLI.

It serves unary ``Undistort`` and bidirectional ``StreamUndistort``. A thin adapter: every result
is a :mod:`himo_lib.pipeline` call, computed in a bounded thread pool (``run_in_executor``) so the
event loop keeps serving health checks, credit and other streams. The contract (windows, credit,
resume, status codes) is in docs/grpc.md. The parts:

* :mod:`.limits` — :class:`Limits` (every limit keyword, defaults, checks) and :func:`server_options`.
* :mod:`.servicer` — :class:`HimoServicer`, the RPCs.
* :mod:`.session` — the stream session state machine and the session store.
* :mod:`.chunks` — reassembly of chunked stream frames, the server-wide partial-frame budget.
* :mod:`.cost` — the unary cost model (refusing work that cannot meet its deadline).
* :mod:`.errors` — :class:`~.errors.Abort` and the library-error → status translation.
* :mod:`.security` — :class:`ApiKeyInterceptor` and :func:`server_credentials` (TLS).

Their public names used elsewhere are importable from here too.

Embedding (the REST app calls this from its FastAPI lifespan, on the same asyncio loop)::

    handle = await start_grpc_server(50051, readiness=lambda: redis_ok() and worker_ok())
    ...
    await handle.stop(grace=10.0)

Standalone::

    python -m services.grpc.server --port 50051 [--estimator rigid] [--credit 4] [--grace 10]
        [--tls-cert PEM --tls-key PEM [--tls-client-ca PEM]] [--reflection]

    (API keys from HIMO_API_KEYS; TLS and reflection default to the HIMO_GRPC_* settings.)

Sessions (resume state): with ``session_redis_url`` (``HIMO_GRPC_SESSIONS=redis``, the default
when ``HIMO_REDIS_URL`` is set) they live in Redis (:mod:`.session_redis`) and a stream cut from
one replica resumes on any other sharing the Redis, with no gap and no duplicate. Without it they
live in this process's memory only: a session is then sticky to one server process, and a client
that reconnects to another replica, or to this one after a restart, gets NOT_FOUND.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import dataclasses
import logging
import os
import signal
import sys
import threading
import time
from typing import Callable, Optional

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1._async import HealthServicer
from grpc_reflection.v1alpha import reflection as _reflection

from himo_lib.errors import ConfigError, HimoError
from himo_lib.estimators import DEFAULT_ESTIMATOR, build_estimator

from . import wire
from ._gen.himo.v1 import himo_pb2_grpc
from .limits import Limits, server_options
from .security import ApiKeyInterceptor, server_credentials
from .servicer import HimoServicer
from .session import SessionStore

__all__ = ["start_grpc_server", "GrpcHandle", "Limits", "server_options", "SERVICE_NAME",
           "MAX_MESSAGE_BYTES", "ApiKeyInterceptor", "server_credentials", "HimoServicer", "main"]

log = logging.getLogger("himo.grpc")

SERVICE_NAME = wire.SERVICE_NAME
MAX_MESSAGE_BYTES = wire.MAX_MESSAGE_BYTES


# ----------------------------------------------------------------------------- handle
class GrpcHandle:
    """A running server: ``.port`` (bound port) and ``await .stop(grace)``."""

    def __init__(self, server: grpc.aio.Server, port: int, servicer: HimoServicer,
                 health: HealthServicer, pool: concurrent.futures.ThreadPoolExecutor,
                 aux_pool: concurrent.futures.ThreadPoolExecutor, tasks: list[asyncio.Task]) -> None:
        self.server = server
        self.port = port
        self.servicer = servicer
        self.health = health
        self._pool = pool
        self._aux_pool = aux_pool
        self._tasks = tasks
        self._stopped = False

    async def stop(self, grace: float = 10.0) -> None:
        """Graceful stop within ``grace`` seconds: health NOT_SERVING (permanently) → no new
        streams/calls → open streams get what is being computed, then UNAVAILABLE "draining" →
        ``server.stop`` lets in-flight unary calls finish for the rest of the grace."""
        if self._stopped:
            return
        self._stopped = True
        t0 = time.monotonic()
        await self.health.enter_graceful_shutdown()
        for t in self._tasks:
            t.cancel()
        await self.servicer.drain(budget_s=0.5 * grace)
        left = max(0.0, grace - (time.monotonic() - t0))
        await self.server.stop(left)
        for s in list(self.servicer.store.sessions.values()):
            self.servicer.store.drop(s)
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._aux_pool.shutdown(wait=False, cancel_futures=True)
        if self.servicer.durable is not None:
            try:
                await self.servicer.durable.close()
            except Exception as exc:  # Redis already gone: nothing to flush
                log.info("closing the session store: %r", exc)
        log.info("gRPC server on port %d stopped (%.2f s)", self.port, time.monotonic() - t0)

    async def wait_for_termination(self) -> None:
        await self.server.wait_for_termination()


async def _poll_readiness(health: HealthServicer, readiness: Callable[[], bool], interval: float,
                          pool: concurrent.futures.ThreadPoolExecutor, servicer: HimoServicer) -> None:
    loop = asyncio.get_running_loop()
    last = None
    while True:
        try:
            ok = bool(await asyncio.wait_for(loop.run_in_executor(pool, readiness), timeout=max(interval, 0.5)))
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a failing or hanging probe means not ready
            log.warning("readiness probe failed: %r", exc)
            ok = False
        servicer.ready = ok
        status = health_pb2.HealthCheckResponse.SERVING if ok else health_pb2.HealthCheckResponse.NOT_SERVING
        if status != last:
            for name in ("", SERVICE_NAME):
                await health.set(name, status)
            log.info("health: %s", "SERVING" if ok else "NOT_SERVING")
            last = status
        await asyncio.sleep(interval)


async def _janitor(store: SessionStore, interval: float) -> None:
    while True:
        await asyncio.sleep(interval)
        store.expire()


async def start_grpc_server(port: int, *, host: str = "0.0.0.0",
                            readiness: Callable[[], bool] = lambda: True,
                            default_estimator: str = DEFAULT_ESTIMATOR,
                            api_keys: tuple[str, ...] = (), tls_cert: Optional[str] = None,
                            tls_key: Optional[str] = None, tls_client_ca: Optional[str] = None,
                            reflection: bool = False, session_redis_url: Optional[str] = None,
                            **limits) -> GrpcHandle:
    """Start the HiMo gRPC server on the running asyncio loop and return its handle.

    Args:
        port: TCP port; 0 picks a free one (see ``handle.port``).
        host: interface to bind.
        readiness: sync callable, polled every ``readiness_poll_s`` (default 2 s) in a helper
            thread; its result sets grpc.health.v1 "" and "himo.v1.Himo" to SERVING/NOT_SERVING.
            An exception or a hang counts as not ready.
        default_estimator: used when a request names none; checked now (ConfigError if unknown).
        api_keys: non-empty = every RPC except grpc.health.v1.Health (and reflection, when
            enabled) needs metadata ``x-api-key: <key>`` or ``authorization: Bearer <key>``
            with one of these keys (else UNAUTHENTICATED). Settings.api_keys / HIMO_API_KEYS.
        tls_cert, tls_key: PEM files (certificate chain, private key); both set = TLS port
            (HIMO_GRPC_TLS_CERT / HIMO_GRPC_TLS_KEY), neither = plaintext.
        tls_client_ca: PEM CA bundle; set = mutual TLS, clients must present a certificate
            signed by it (HIMO_GRPC_TLS_CLIENT_CA).
        reflection: serve gRPC server reflection (HIMO_GRPC_REFLECTION; off by default).
        session_redis_url: keep stream sessions in this Redis (:mod:`.session_redis`), so that
            any replica sharing it resumes them; None = this process's memory
            (Settings.grpc_session_url: HIMO_GRPC_SESSIONS, HIMO_REDIS_URL). Readiness then
            also needs that Redis to answer.
        **limits: fields of :class:`Limits` (credit_window, max_streams, session_ttl_s, ...).
    Raises:
        ConfigError: unknown limit or estimator, invalid value, inconsistent or unreadable TLS
            files (the message names the HIMO_GRPC_TLS_* setting).
        OSError: the port cannot be bound.
    """
    known = {f.name for f in dataclasses.fields(Limits)}
    unknown = sorted(set(limits) - known)
    if unknown:
        raise ConfigError(f"unknown gRPC server limit(s) {unknown}; valid: {sorted(known)}")
    lim = Limits(**limits)
    lim.check()
    est = build_estimator(default_estimator)  # fail fast on a bad default
    if callable(getattr(est, "warmup", None)):
        est.warmup()  # its compiled kernels loaded before the first stream, not by it
    if isinstance(api_keys, (str, bytes)):
        raise ConfigError("api_keys must be a sequence of key strings, not one string")
    keys = tuple(k for k in (api_keys or ()) if k)
    creds = server_credentials(tls_cert, tls_key, tls_client_ca)  # before anything is started
    if lim.max_buffered_bytes < lim.max_frame_bytes:
        log.warning("max_buffered_bytes=%d is below max_frame_bytes=%d: the largest frames can "
                    "never be received", lim.max_buffered_bytes, lim.max_frame_bytes)
    durable = None
    if session_redis_url:
        import redis as _redis

        from .session_redis import RedisSessions

        durable = RedisSessions(session_redis_url, lim.session_ttl_s)
        probe = _redis.Redis.from_url(session_redis_url, socket_connect_timeout=2, socket_timeout=2)
        outer = readiness

        def readiness() -> bool:  # noqa: F811 - the caller's readiness, and the session store's
            return bool(probe.ping()) and outer()
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=lim.compute_workers, thread_name_prefix="himo-compute")
    aux_pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="himo-readiness")
    interceptors = [ApiKeyInterceptor(keys, allow_reflection=reflection)] if keys else []
    server = grpc.aio.server(options=server_options(lim), interceptors=interceptors)
    servicer = HimoServicer(lim, default_estimator, pool, durable)
    himo_pb2_grpc.add_HimoServicer_to_server(servicer, server)
    health = HealthServicer()
    for name in ("", SERVICE_NAME):
        await health.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
    health_pb2_grpc.add_HealthServicer_to_server(health, server)
    if reflection:
        _reflection.enable_server_reflection(
            (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
             _reflection.SERVICE_NAME), server)
    address = f"{host}:{port}"
    try:
        bound = server.add_secure_port(address, creds) if creds is not None else server.add_insecure_port(address)
    except RuntimeError as exc:  # grpc raises instead of returning 0 in some versions
        log.error("cannot bind %s: %s", address, exc)
        bound = 0
    if not bound:
        pool.shutdown(wait=False)
        aux_pool.shutdown(wait=False)
        raise OSError(f"cannot bind gRPC server to {host}:{port}")
    await server.start()
    loop = asyncio.get_running_loop()
    tasks = [loop.create_task(_poll_readiness(health, readiness, lim.readiness_poll_s, aux_pool, servicer)),
             loop.create_task(_janitor(servicer.store, max(0.5, min(30.0, lim.session_ttl_s / 4))))]
    transport = "plaintext" if creds is None else ("mutual TLS" if tls_client_ca else "TLS")
    log.info("gRPC server listening on %s:%d (%s, API keys %s, reflection %s, credit %d, estimator %s, "
             "sessions %s)", host, bound, transport, "required" if keys else "off", "on" if reflection else "off",
             lim.credit_window, default_estimator, "in Redis" if durable is not None else "in memory")
    if creds is None and keys:
        log.warning("gRPC port %d is plaintext but API keys are required: keys travel in clear text; "
                    "set HIMO_GRPC_TLS_CERT and HIMO_GRPC_TLS_KEY (or terminate TLS in front)", bound)
    return GrpcHandle(server, bound, servicer, health, pool, aux_pool, tasks)


# ----------------------------------------------------------------------------- standalone
def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.grpc.server",
                                 description="HiMo gRPC server (runs until SIGTERM/SIGINT).")
    ap.add_argument("--port", type=int, default=50051, help="TCP port (0 = any free port)")
    ap.add_argument("--host", default="0.0.0.0")
    ap.add_argument("--estimator", default=DEFAULT_ESTIMATOR, help="default estimator")
    ap.add_argument("--credit", type=int, default=wire.DEFAULT_CREDIT_WINDOW, help="credit window (frames)")
    ap.add_argument("--max-streams", type=int, default=Limits.max_streams)
    ap.add_argument("--workers", type=int, default=Limits.compute_workers, help="compute threads")
    ap.add_argument("--session-ttl", type=float, default=Limits.session_ttl_s, help="seconds")
    ap.add_argument("--grace", type=float, default=10.0, help="graceful-shutdown budget, seconds")
    ap.add_argument("--tls-cert", default=None, metavar="PEM",
                    help="server certificate chain (default: env HIMO_GRPC_TLS_CERT); with --tls-key = TLS")
    ap.add_argument("--tls-key", default=None, metavar="PEM",
                    help="private key of the certificate (default: env HIMO_GRPC_TLS_KEY)")
    ap.add_argument("--tls-client-ca", default=None, metavar="PEM",
                    help="CA bundle for client certificates = mutual TLS (default: env HIMO_GRPC_TLS_CLIENT_CA)")
    ap.add_argument("--reflection", action=argparse.BooleanOptionalAction, default=None,
                    help="serve gRPC server reflection (default: env HIMO_GRPC_REFLECTION, off)")
    ap.add_argument("--redis-url", default=None,
                    help="Redis of the stream sessions (default: env HIMO_REDIS_URL)")
    ap.add_argument("--sessions", choices=("auto", "memory", "redis"), default=None,
                    help="where stream sessions live (default: env HIMO_GRPC_SESSIONS, auto = redis when a "
                         "Redis URL is set: streams resume on any replica)")
    ap.add_argument("--ops-port", type=int, default=-1,
                    help="plain-HTTP /healthz, /readyz, /metrics on this port (probes, Prometheus, the "
                         "HPA on himo_grpc_active_streams); -1 = none, 0 = any free port")
    ap.add_argument("-v", "--verbose", action="store_true")
    ns = ap.parse_args(argv)
    from ..config import Settings  # API keys (HIMO_API_KEYS) only from the environment, never argv

    try:
        settings = Settings.from_env(grpc_tls_cert=ns.tls_cert, grpc_tls_key=ns.tls_key,
                                     grpc_tls_client_ca=ns.tls_client_ca, grpc_reflection=ns.reflection,
                                     redis_url=ns.redis_url, grpc_sessions=ns.sessions)
    except ValueError as exc:
        print(f"error: invalid environment setting: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO if ns.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    async def run() -> None:
        handle = await start_grpc_server(ns.port, host=ns.host, default_estimator=ns.estimator,
                                         credit_window=ns.credit, max_streams=ns.max_streams,
                                         compute_workers=ns.workers, session_ttl_s=ns.session_ttl,
                                         max_sessions=max(Limits.max_sessions, ns.max_streams),
                                         api_keys=settings.api_keys, tls_cert=settings.grpc_tls_cert,
                                         tls_key=settings.grpc_tls_key,
                                         tls_client_ca=settings.grpc_tls_client_ca,
                                         reflection=settings.grpc_reflection,
                                         session_redis_url=settings.grpc_session_url())
        print(f"himo gRPC listening on port {handle.port}", flush=True)
        ops = None
        if ns.ops_port >= 0:
            from .ops import OpsServer

            ops = OpsServer(ns.host, ns.ops_port, handle.servicer, lambda: handle.servicer.ready,
                            api_keys=settings.api_keys, protect=settings.protect_ops).start()
            print(f"himo ops (/healthz /readyz /metrics) on port {ops.port}", flush=True)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        await stop.wait()
        print("himo gRPC shutting down", flush=True)
        await handle.stop(ns.grace)
        if ops is not None:
            ops.stop()

    try:
        asyncio.run(run())
    except (HimoError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    sys.stdout.flush()
    sys.stderr.flush()
    # compute threads still inside library code would make the interpreter wait for them at
    # exit (ThreadPoolExecutor joins its threads); the grace is over, so do not wait.
    busy = [t for t in threading.enumerate() if t.name.startswith("himo-compute") and t.is_alive()]
    if busy:
        os._exit(0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
