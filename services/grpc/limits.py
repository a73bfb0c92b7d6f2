"""The gRPC server's limits: :class:`Limits` (every keyword of
:func:`services.grpc.server.start_grpc_server` that bounds work, memory or connections, with its
default and its consistency check) and :func:`server_options`, the server's explicit channel
arguments derived from them. Defaults come from :mod:`.wire` where the client shares them."""

from __future__ import annotations

import dataclasses
import os

from himo_lib.errors import ConfigError

from . import wire

__all__ = ["Limits", "server_options"]


@dataclasses.dataclass(frozen=True)
class Limits:
    """Server limits; every one is a keyword of :func:`start_grpc_server`.

    Attributes:
        credit_window: frames a stream may have outstanding (sent, result not acknowledged); >= 2
            (centred mode holds frame t until t+1 arrives).
        max_streams: concurrent StreamUndistort calls; more get RESOURCE_EXHAUSTED.
        max_unary: concurrent Undistort calls; more get RESOURCE_EXHAUSTED.
        max_sessions: sessions kept in memory (attached or waiting for a resume).
        session_ttl_s: a session with no stream attached is dropped after this many seconds.
        stream_idle_timeout_s: a stream with no client message, nothing to compute and nothing
            to send for this long ends with DEADLINE_EXCEEDED (the session stays resumable).
        compute_workers: threads of the compute pool (default: CPU count).
        max_message_bytes: grpc.max_receive/send_message_length.
        max_frame_bytes: largest serialized stream frame (sum of its chunks).
        max_buffered_bytes: server-wide budget of bytes held in partially received stream frames
            (all streams together); a chunk that would go over it ends its stream with
            RESOURCE_EXHAUSTED. A frame's bytes are released when it completes or its stream ends.
        readiness_poll_s: how often the readiness callable is polled.
        keepalive_time_ms ... max_connection_age_grace_ms: HTTP/2 settings (see wire.py).
        max_concurrent_streams: HTTP/2 streams per connection.
        bare_eof_wait_s: a half-close without EndOfInput counts as end of input only if the
            stream is not cancelled within this time.
    """

    credit_window: int = wire.DEFAULT_CREDIT_WINDOW
    max_streams: int = 16
    max_unary: int = 4
    max_sessions: int = 64
    session_ttl_s: float = 300.0
    stream_idle_timeout_s: float = 120.0
    compute_workers: int = max(1, os.cpu_count() or 2)
    max_message_bytes: int = wire.MAX_MESSAGE_BYTES
    max_frame_bytes: int = wire.MAX_FRAME_BYTES
    max_buffered_bytes: int = 512 * 1024 * 1024
    readiness_poll_s: float = 2.0
    keepalive_time_ms: int = wire.SERVER_KEEPALIVE_TIME_MS
    keepalive_timeout_ms: int = wire.SERVER_KEEPALIVE_TIMEOUT_MS
    keepalive_permit_without_calls: int = 1
    min_recv_ping_interval_without_data_ms: int = wire.SERVER_MIN_RECV_PING_INTERVAL_MS
    max_ping_strikes: int = wire.SERVER_MAX_PING_STRIKES
    max_connection_age_ms: int = wire.MAX_CONNECTION_AGE_MS
    max_connection_age_grace_ms: int = wire.MAX_CONNECTION_AGE_GRACE_MS
    max_concurrent_streams: int = 100
    bare_eof_wait_s: float = 0.25

    def check(self) -> None:
        if self.credit_window < 2:
            raise ConfigError(f"credit_window={self.credit_window} must be >= 2 "
                              "(centred mode holds frame t until t+1 arrives)")
        for name in ("max_streams", "max_unary", "max_sessions", "compute_workers", "max_buffered_bytes"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}={getattr(self, name)} must be >= 1")
        if self.max_sessions < self.max_streams:
            raise ConfigError("max_sessions must be >= max_streams")


def server_options(limits: Limits) -> list[tuple[str, int]]:
    """The explicit channel arguments of the server (none left at gRPC's defaults)."""
    return [
        ("grpc.max_receive_message_length", limits.max_message_bytes),
        ("grpc.max_send_message_length", limits.max_message_bytes),
        ("grpc.max_concurrent_streams", limits.max_concurrent_streams),
        ("grpc.keepalive_time_ms", limits.keepalive_time_ms),
        ("grpc.keepalive_timeout_ms", limits.keepalive_timeout_ms),
        ("grpc.keepalive_permit_without_calls", limits.keepalive_permit_without_calls),
        ("grpc.http2.min_recv_ping_interval_without_data_ms", limits.min_recv_ping_interval_without_data_ms),
        ("grpc.http2.max_ping_strikes", limits.max_ping_strikes),
        ("grpc.max_connection_age_ms", limits.max_connection_age_ms),
        ("grpc.max_connection_age_grace_ms", limits.max_connection_age_grace_ms),
        ("grpc.so_reuseport", 0),
    ]
