"""The operations port of a gRPC-only server (``himo serve --no-rest --ops-port 9090``).

A gRPC pod serving TLS cannot be probed by the kubelet's native gRPC probe, and Prometheus
scrapes HTTP: this small plain-HTTP server (stdlib, one daemon thread, GET only) answers

* ``/healthz`` — 200 while the process runs (liveness);
* ``/readyz`` — 200 when grpc.health.v1 says SERVING (the readiness callable: Redis answers),
  503 otherwise, and 503 while draining;
* ``/metrics`` — Prometheus text: ``himo_grpc_active_streams`` (what the HorizontalPodAutoscaler
  of deploy/k8s/grpc.yaml scales on), sessions held, frames, results, resumes from Redis and
  the session store's writes and bytes. With ``api_keys`` and ``protect`` (HIMO_PROTECT_OPS)
  ``/metrics`` needs ``X-API-Key`` or ``Authorization: Bearer`` like the REST API's.

Bind it to the pod network only; it carries no data, only counts.
"""

from __future__ import annotations

import hmac
import logging
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Callable, Optional

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

__all__ = ["OpsServer", "StreamCollector"]

log = logging.getLogger("himo.grpc")


class StreamCollector:
    """Prometheus collector over a :class:`~.servicer.HimoServicer`'s counts (read at scrape time)."""

    def __init__(self, servicer) -> None:
        self.servicer = servicer

    def collect(self):
        sv = self.servicer
        g = GaugeMetricFamily("himo_grpc_active_streams", "StreamUndistort calls open on this server")
        g.add_metric([], sv.streams)
        yield g
        g = GaugeMetricFamily("himo_grpc_unary_in_flight", "Undistort calls being served")
        g.add_metric([], sv.unary)
        yield g
        g = GaugeMetricFamily("himo_grpc_sessions", "stream sessions held by this process")
        g.add_metric([], len(sv.store.sessions))
        yield g
        g = GaugeMetricFamily("himo_grpc_stream_limit", "the most concurrent streams (HIMO limit max_streams)")
        g.add_metric([], sv.limits.max_streams)
        yield g
        c = CounterMetricFamily("himo_grpc_stream_frames", "stream frames received")
        c.add_metric([], sv.counts["frames"])
        yield c
        c = CounterMetricFamily("himo_grpc_stream_results", "stream results computed")
        c.add_metric([], sv.counts["results"])
        yield c
        c = CounterMetricFamily("himo_grpc_session_resumes", "sessions resumed, by where they came from",
                                labels=["source"])
        c.add_metric(["memory"], sv.counts["resumed_memory"])
        c.add_metric(["redis"], sv.counts["resumed_redis"])
        yield c
        if sv.durable is not None:
            c = CounterMetricFamily("himo_grpc_session_store_writes", "fenced writes to the Redis session store")
            c.add_metric([], sv.durable.writes)
            yield c
            c = CounterMetricFamily("himo_grpc_session_store_bytes", "blob bytes written to the Redis session store")
            c.add_metric([], sv.durable.bytes_written)
            yield c


class OpsServer:
    """``/healthz``, ``/readyz``, ``/metrics`` on ``host:port`` (0 = a free port, see ``.port``)."""

    def __init__(self, host: str, port: int, servicer, ready: Callable[[], bool],
                 api_keys: tuple[str, ...] = (), protect: bool = False) -> None:
        registry = CollectorRegistry()
        registry.register(StreamCollector(servicer))
        keys = tuple(k.encode() for k in api_keys if k)
        guard = protect and bool(keys)

        def authorised(headers) -> bool:
            got = headers.get("X-API-Key") or ""
            auth = headers.get("Authorization") or ""
            if auth.lower().startswith("bearer "):
                got = got or auth[7:].strip()
            return any(hmac.compare_digest(got.encode(), k) for k in keys)

        class Handler(BaseHTTPRequestHandler):
            server_version = "himo-ops"

            def log_message(self, fmt, *args) -> None:  # probes every few seconds: not worth a line
                pass

            def _send(self, code: int, body: bytes, ctype: str = "text/plain; charset=utf-8") -> None:
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self) -> None:  # noqa: N802 - http.server's name
                path = self.path.split("?", 1)[0]
                if path == "/healthz":
                    self._send(200, b"ok\n")
                elif path == "/readyz":
                    ok = not servicer.draining and ready()
                    self._send(200 if ok else 503, b"ready\n" if ok else b"not ready\n")
                elif path == "/metrics":
                    if guard and not authorised(self.headers):
                        self._send(401, b"metrics need an API key (X-API-Key or Authorization: Bearer)\n")
                        return
                    self._send(200, generate_latest(registry), "text/plain; version=0.0.4; charset=utf-8")
                else:
                    self._send(404, b"not found: /healthz, /readyz, /metrics\n")

        self.httpd = ThreadingHTTPServer((host, port), Handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self._thread: Optional[threading.Thread] = None

    def start(self) -> "OpsServer":
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="himo-ops", daemon=True)
        self._thread.start()
        log.info("ops port %d: /healthz /readyz /metrics", self.port)
        return self

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
