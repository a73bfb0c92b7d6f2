"""The HiMo gRPC server (grpc.aio): unary ``Undistort`` and bidirectional ``StreamUndistort``.

A thin adapter: every result is a :func:`himo_lib.pipeline.undistort_frame` call, computed in a
bounded thread pool (``run_in_executor``) so the event loop keeps serving health checks, credit
and other streams. The contract (windows, credit, resume, status codes) is in docs/grpc.md.

Embedding (the REST app calls this from its FastAPI lifespan, on the same asyncio loop)::

    handle = await start_grpc_server(50051, readiness=lambda: redis_ok() and worker_ok())
    ...
    await handle.stop(grace=10.0)

Standalone::

    python -m services.grpc.server --port 50051 [--estimator rigid] [--credit 4] [--grace 10]
        [--tls-cert PEM --tls-key PEM [--tls-client-ca PEM]] [--reflection]

    (API keys from HIMO_API_KEYS; TLS and reflection default to the HIMO_GRPC_* settings.)

Sessions (resume state) live in this process's memory only: a session is **sticky to one server
process**. A client that reconnects to another replica, or to this one after a restart, gets
NOT_FOUND and must start a new session. Route a vehicle's stream to one replica (e.g. hash the
``x-himo-session`` metadata / session id at the load balancer).
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import dataclasses
import hashlib
import hmac
import logging
import os
import re
import signal
import sys
import threading
import time
import zlib
from collections import OrderedDict, deque
from typing import Callable, Optional

import grpc
from google.protobuf.message import DecodeError
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1._async import HealthServicer
from grpc_reflection.v1alpha import reflection as _reflection

from himo_lib.errors import ConfigError, HimoError, InputError
from himo_lib.estimators import DEFAULT_ESTIMATOR, build_estimator
from himo_lib.pipeline import compensate_frame, estimate_flows, undistort_frame
from himo_lib.types import SWEEP_TOLERANCE, Frame, Scene

from . import wire
from ._gen.himo.v1 import himo_pb2_grpc
from .wire import pb

__all__ = ["start_grpc_server", "GrpcHandle", "Limits", "server_options", "SERVICE_NAME",
           "MAX_MESSAGE_BYTES", "ApiKeyInterceptor", "server_credentials", "main"]

log = logging.getLogger("himo.grpc")

SERVICE_NAME = wire.SERVICE_NAME
MAX_MESSAGE_BYTES = wire.MAX_MESSAGE_BYTES
_SESSION_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")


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


class _Abort(Exception):
    """End the RPC with this status (raised anywhere, turned into context.abort in the handler)."""

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


def _input_abort(exc: HimoError) -> _Abort:
    return _Abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))


# ----------------------------------------------------------------------------- cost model
class _CostModel:
    """Lower bound of a frame's compute time from recent measurements, to refuse unary work that
    cannot finish before the deadline. Under t = a + b·N (a, b >= 0) a sample (N_i, t_i) gives
    t(N) >= t_i · min(1, N / N_i); the bound is the max over recent samples, so a refusal never
    happens for work the server could have done at its measured speed."""

    def __init__(self, keep: int = 32) -> None:
        self._samples: dict[str, deque] = {}
        self._keep = keep
        self._lock = threading.Lock()

    def add(self, estimator: str, n: int, seconds: float) -> None:
        with self._lock:
            self._samples.setdefault(estimator, deque(maxlen=self._keep)).append((max(int(n), 1), seconds))

    def lower_bound(self, estimator: str, n: int) -> float:
        with self._lock:
            samples = list(self._samples.get(estimator, ()))
        return 0.8 * max((t * min(1.0, n / ni) for ni, t in samples), default=0.0)


# ----------------------------------------------------------------------------- sessions
@dataclasses.dataclass
class _Job:
    seq: int
    frames: tuple[Frame, ...]
    index: int
    prev_seq: int
    next_seq: int
    ready_at: float


class _Attachment:
    """One stream attached to a session."""

    def __init__(self) -> None:
        self.wake = asyncio.Event()
        self.taken_over = False
        self.sent_upto = -1
        self.last_client = time.monotonic()
        self.buffered = 0  # bytes of this stream's partially received frame (server-wide budget)

    def notify(self) -> None:
        self.wake.set()


class _Session:
    def __init__(self, sid: str, mode: int, estimator_name: str, period: float, rig: str,
                 credit: int) -> None:
        self.sid = sid
        self.mode = pb.MODE_CAUSAL if mode == pb.MODE_CAUSAL else pb.MODE_CENTRED
        self.estimator_name = estimator_name
        self.estimator = build_estimator(estimator_name)  # ConfigError for unknown names
        self.period = period
        self.rig = rig
        self.credit = credit
        self.frames: dict[int, Frame] = {}  # context: last frames still needed by a window
        self.received_at: dict[int, float] = {}
        self.highest_received = -1
        self.scheduled_upto = -1  # last seq whose job is queued
        self.results: OrderedDict[int, pb.StreamResult] = OrderedDict()  # produced, not acked
        self.highest_result = -1
        self.acked = -1
        self.input_done = False
        self.error: Optional[_Abort] = None
        self.jobs: asyncio.Queue[_Job] = asyncio.Queue()
        self.busy = 0  # jobs queued or computing
        self.attachment: Optional[_Attachment] = None
        self.last_activity = time.monotonic()
        self.n_frames = 0
        self.n_results = 0
        self.worker: Optional[asyncio.Task] = None

    # --- state -------------------------------------------------------------------------
    @property
    def credit_until(self) -> int:
        return self.acked + self.credit

    @property
    def finished(self) -> bool:
        return self.input_done and self.busy == 0 and self.highest_result == self.highest_received

    def touch(self) -> None:
        self.last_activity = time.monotonic()

    def notify(self) -> None:
        if self.attachment is not None:
            self.attachment.notify()

    def credit_msg(self, resumed: bool = False) -> pb.StreamResponse:
        return pb.StreamResponse(credit=pb.Credit(
            session_id=self.sid, highest_received_seq=self.highest_received,
            next_expected_seq=self.highest_received + 1, acked_result_seq=self.acked,
            credit_until_seq=self.credit_until, credit_window=self.credit, resumed=resumed))

    def check_owner(self, att: _Attachment) -> None:
        if self.attachment is not att:
            raise _Abort(grpc.StatusCode.ABORTED, f"session {self.sid!r} was taken over by a newer stream")

    # --- client messages ---------------------------------------------------------------
    def ack(self, att: _Attachment, seq: int) -> None:
        self.check_owner(att)
        if seq > att.sent_upto:
            raise _Abort(grpc.StatusCode.INVALID_ARGUMENT,
                         f"ack.seq: {seq} acknowledges a result this stream has not sent "
                         f"(last sent {att.sent_upto})")
        self.drop_acked(seq)

    def drop_acked(self, seq: int) -> None:
        if seq <= self.acked:
            return
        self.acked = seq
        while self.results and next(iter(self.results)) <= seq:
            self.results.popitem(last=False)
        for s in [s for s in self.received_at if s <= seq]:
            del self.received_at[s]

    def accept(self, att: _Attachment, seq: int, frame: Frame, now: float) -> None:
        """A complete, validated frame (sequence and credit were checked at its first chunk)."""
        self.check_owner(att)
        if self.frames:
            last = self.frames[self.highest_received]
            if frame.timestamp_ns <= last.timestamp_ns:
                raise _Abort(grpc.StatusCode.INVALID_ARGUMENT,
                             f"frame[seq={seq}].timestamp_ns: {frame.timestamp_ns} is not after the "
                             f"previous frame's {last.timestamp_ns} (frames must be in strictly "
                             f"increasing time order)")
        mx = float(frame.lidar_dt_s.max())
        if mx > SWEEP_TOLERANCE * self.period:
            raise _Abort(grpc.StatusCode.INVALID_ARGUMENT,
                         f"frame[seq={seq}].lidar_dt: max {mx:.6g} s is longer than the sweep "
                         f"({self.period:g} s period); lidar_dt must be seconds after the sweep start")
        self.frames[seq] = frame
        self.received_at[seq] = now
        self.highest_received = seq
        self.n_frames += 1
        if self.mode == pb.MODE_CAUSAL:
            self._schedule(seq, with_next=False)
        elif seq - 1 in self.frames and self.scheduled_upto < seq - 1:
            self._schedule(seq - 1, with_next=True)
        self._prune()

    def close_input(self, att: _Attachment) -> None:
        self.check_owner(att)
        if self.input_done:
            return
        self.input_done = True
        if self.highest_received >= 0 and self.scheduled_upto < self.highest_received:
            self._schedule(self.highest_received, with_next=False)
        self._prune()

    # --- scheduling ----------------------------------------------------------------------
    def _schedule(self, seq: int, with_next: bool) -> None:
        prev = seq - 1 if seq - 1 in self.frames else -1
        nxt = seq + 1 if with_next else -1
        seqs = [s for s in (prev, seq, nxt) if s >= 0]
        job = _Job(seq=seq, frames=tuple(self.frames[s] for s in seqs), index=seqs.index(seq),
                   prev_seq=prev, next_seq=nxt, ready_at=time.perf_counter())
        self.scheduled_upto = seq
        self.busy += 1
        self.jobs.put_nowait(job)

    def _prune(self) -> None:
        # the next job needs frame scheduled_upto (as t-1) and everything after it
        keep_from = self.scheduled_upto
        for s in [s for s in self.frames if s < keep_from]:
            del self.frames[s]

    def add_result(self, res: pb.StreamResult) -> None:
        self.results[res.seq] = res
        self.highest_result = res.seq
        self.n_results += 1


class _SessionStore:
    def __init__(self, limits: Limits) -> None:
        self.limits = limits
        self.sessions: dict[str, _Session] = {}

    def evict_one(self) -> bool:
        detached = [s for s in self.sessions.values() if s.attachment is None]
        if not detached:
            return False
        victim = min(detached, key=lambda s: (not s.finished, s.last_activity))
        log.info("evicting session %s (store full)", victim.sid)
        self.drop(victim)
        return True

    def drop(self, s: _Session) -> None:
        self.sessions.pop(s.sid, None)
        if s.worker is not None:
            s.worker.cancel()

    def expire(self) -> None:
        now = time.monotonic()
        for s in list(self.sessions.values()):
            if s.attachment is None and now - s.last_activity > self.limits.session_ttl_s:
                log.info("session %s expired", s.sid)
                self.drop(s)


# ----------------------------------------------------------------------------- servicer
class HimoServicer(himo_pb2_grpc.HimoServicer):
    def __init__(self, limits: Limits, default_estimator: str,
                 pool: concurrent.futures.ThreadPoolExecutor) -> None:
        self.limits = limits
        self.default_estimator = default_estimator
        self.pool = pool
        self.store = _SessionStore(limits)
        self.cost = _CostModel()
        self.streams = 0
        self.unary = 0
        self.draining = False
        self.drain_deadline = 0.0
        self.open_streams: set[_Attachment] = set()
        self.streams_idle = asyncio.Event()
        self.streams_idle.set()
        # bytes held in partially received frames, all streams together (Limits.max_buffered_bytes);
        # only touched on the event loop, so no lock
        self.buffered_bytes = 0

    def _reserve(self, att: _Attachment, c: pb.FrameChunk) -> None:
        """Count a chunk's bytes against the server-wide budget of partial frames, or refuse it."""
        n = len(c.data)
        limit = self.limits.max_buffered_bytes
        if self.buffered_bytes + n > limit:
            log.warning("refusing a chunk of frame seq=%d (%d bytes): %d of %d bytes already buffered "
                        "in partial frames", c.seq, n, self.buffered_bytes, limit)
            raise _Abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                         f"server busy: partially received frames of all streams already hold "
                         f"{self.buffered_bytes} bytes and this chunk of frame seq={c.seq} ({n} bytes) "
                         f"would exceed the server's buffer budget of {limit} bytes "
                         f"(max_buffered_bytes); retry later with backoff or send smaller frames")
        self.buffered_bytes += n
        att.buffered += n

    def _release(self, att: _Attachment) -> None:
        """Give back a stream's partial-frame bytes (frame complete, stream ended). Idempotent."""
        self.buffered_bytes -= att.buffered
        att.buffered = 0

    async def _admit(self, context, in_use: int, limit: int, what: str) -> None:
        """Application-level admission (grpc.aio's maximum_concurrent_rpcs queues instead of refusing)."""
        if self.draining:
            await context.abort(grpc.StatusCode.UNAVAILABLE, "server draining; retry on another replica")
        if in_use >= limit:
            await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                                f"too many concurrent {what} (limit {limit}); retry with backoff")

    # ------------------------------------------------------------------------- unary
    async def Undistort(self, request: pb.UndistortRequest, context: grpc.aio.ServicerContext):
        await self._admit(context, self.unary, self.limits.max_unary, "Undistort calls")
        self.unary += 1
        cancel = threading.Event()
        try:
            return await self._undistort(request, context, cancel)
        except _Abort as exc:
            await context.abort(exc.code, exc.message)
        except asyncio.CancelledError:
            cancel.set()
            raise
        finally:
            self.unary -= 1

    async def _undistort(self, request, context, cancel: threading.Event) -> pb.UndistortResponse:
        try:
            period = wire.period_from(request.sensor_hz, request.sensor_period_s)
            frames = [wire.frame_from_proto(m, prefix=f"frames[{i}].") for i, m in enumerate(request.frames)]
            if len(frames) < 2:
                raise InputError("frames", f"has {len(frames)} frame(s); Undistort needs at least 2",
                                 "send consecutive sweeps of the same log together")
            scene = Scene(frames=tuple(frames), sensor_period_s=period,
                          scene_id=request.scene_id or "scene")
            name = request.estimator or self.default_estimator
            est = build_estimator(name)
        except HimoError as exc:
            raise _input_abort(exc) from None
        remaining = context.time_remaining()
        deadline = None if remaining is None else time.monotonic() + remaining
        need = sum(self.cost.lower_bound(name, f.num_points) for f in frames)
        if remaining is not None and need > remaining:
            raise _Abort(grpc.StatusCode.DEADLINE_EXCEEDED,
                         f"refused: {len(frames)} frames need at least {need:.2f} s with estimator "
                         f"{name!r}, the deadline leaves {remaining:.2f} s")
        loop = asyncio.get_running_loop()
        outs, total = await loop.run_in_executor(self.pool, self._run_scene, scene, est, name, deadline, cancel)
        return pb.UndistortResponse(scene_id=scene.scene_id, estimator=est.name,
                                    sensor_period_s=period, frames=outs, compute_s=total)

    def _run_scene(self, scene: Scene, est, name: str, deadline: Optional[float],
                   cancel: threading.Event):
        """The library's frame loop (:func:`himo_lib.pipeline.estimate_flows`); before each frame
        the client's cancellation and the deadline (the frame's cost lower bound) are checked."""
        outs, total = [], 0.0

        def check(i: int) -> None:
            if cancel.is_set():
                raise _Abort(grpc.StatusCode.CANCELLED, "cancelled by the client")
            if deadline is not None and \
                    time.monotonic() + self.cost.lower_bound(name, scene.frames[i].num_points) > deadline:
                raise _Abort(grpc.StatusCode.DEADLINE_EXCEEDED,
                             f"stopped at frame {i} of {len(scene)}: the rest cannot finish before the deadline")

        def on_frame(ff) -> None:
            nonlocal total
            f = scene.frames[ff.index]
            t0 = time.perf_counter()
            res = compensate_frame(f, ff.estimate, scene.sensor_period_s)
            dt = ff.seconds + time.perf_counter() - t0
            self.cost.add(name, f.num_points, dt)
            total += dt
            outs.append(wire.output_to_proto(res, f.timestamp_ns, dt))
            if ff.index + 1 < len(scene):
                check(ff.index + 1)

        if len(scene):
            check(0)
        try:
            estimate_flows(scene, est, on_frame=on_frame)
        except HimoError as exc:
            raise _input_abort(exc) from None
        return outs, total

    # ------------------------------------------------------------------------- streaming
    async def StreamUndistort(self, request_iterator, context: grpc.aio.ServicerContext):
        await self._admit(context, self.streams, self.limits.max_streams, "streams")
        self.streams += 1
        self.streams_idle.clear()
        att = _Attachment()
        self.open_streams.add(att)
        try:
            await self._stream(request_iterator, context, att)
        except _Abort as exc:
            await context.abort(exc.code, exc.message)
        finally:
            self._release(att)
            self.open_streams.discard(att)
            self.streams -= 1
            if self.streams == 0:
                self.streams_idle.set()

    def _open_session(self, h: pb.StreamHeader, att: _Attachment) -> tuple[_Session, bool]:
        sid = h.session_id
        if not sid:
            raise _Abort(grpc.StatusCode.INVALID_ARGUMENT, "header.session_id: is empty "
                         "(choose one per vehicle session, e.g. a UUID, to be able to resume)")
        if not _SESSION_ID.match(sid):
            raise _Abort(grpc.StatusCode.INVALID_ARGUMENT,
                         "header.session_id: must be 1..128 characters of [A-Za-z0-9._:-]")
        if h.encoding not in (pb.ENCODING_UNSPECIFIED, pb.ENCODING_RAW_LE):
            raise _Abort(grpc.StatusCode.INVALID_ARGUMENT, f"header.encoding: unknown value {h.encoding}")
        if h.mode not in (pb.MODE_UNSPECIFIED, pb.MODE_CENTRED, pb.MODE_CAUSAL):
            raise _Abort(grpc.StatusCode.INVALID_ARGUMENT, f"header.mode: unknown value {h.mode}")
        try:
            period = wire.period_from(h.sensor_hz, h.sensor_period_s, "header")
        except InputError as exc:
            raise _input_abort(exc) from None
        name = h.estimator or self.default_estimator
        mode = pb.MODE_CAUSAL if h.mode == pb.MODE_CAUSAL else pb.MODE_CENTRED
        s = self.store.sessions.get(sid)
        if h.resume:
            if s is None:
                raise _Abort(grpc.StatusCode.NOT_FOUND,
                             f"header.session_id: session {sid!r} is not held by this server (expired, "
                             "evicted, or opened on another server process); start a new session")
            for field, want, got in (("mode", wire.MODE_NAMES[s.mode], wire.MODE_NAMES[mode]),
                                     ("estimator", s.estimator_name, name)):
                if want != got:
                    raise _Abort(grpc.StatusCode.FAILED_PRECONDITION,
                                 f"header.{field}: session {sid!r} was opened with {want!r}, resume sent {got!r}")
            if abs(s.period - period) > 1e-12:
                raise _Abort(grpc.StatusCode.FAILED_PRECONDITION,
                             f"header.sensor_hz: session {sid!r} was opened with period {s.period!r} s")
            last = h.last_acked_seq
            if last < s.acked:
                raise _Abort(grpc.StatusCode.OUT_OF_RANGE,
                             f"header.last_acked_seq: {last} is behind the results already acknowledged "
                             f"and dropped ({s.acked}); they cannot be sent again")
            if last > s.highest_result:
                raise _Abort(grpc.StatusCode.OUT_OF_RANGE,
                             f"header.last_acked_seq: {last} is ahead of the last result produced "
                             f"({s.highest_result})")
            s.drop_acked(last)
            if s.attachment is not None:  # the old stream may not have noticed its connection died
                s.attachment.taken_over = True
                s.attachment.notify()
            s.attachment = att
            att.sent_upto = s.acked
            s.touch()
            return s, True
        if s is not None:
            raise _Abort(grpc.StatusCode.ALREADY_EXISTS,
                         f"header.session_id: session {sid!r} exists; send resume=true to continue it")
        if h.last_acked_seq not in (0, -1):
            raise _Abort(grpc.StatusCode.INVALID_ARGUMENT,
                         "header.last_acked_seq: must be -1 when opening a new session")
        while len(self.store.sessions) >= self.limits.max_sessions:
            if not self.store.evict_one():
                raise _Abort(grpc.StatusCode.RESOURCE_EXHAUSTED, "too many sessions; retry later")
        try:
            s = _Session(sid, mode, name, period, h.rig, self.limits.credit_window)
        except ConfigError as exc:
            raise _Abort(grpc.StatusCode.INVALID_ARGUMENT, f"header.estimator: {exc}") from None
        s.worker = asyncio.get_running_loop().create_task(self._worker(s), name=f"himo-session-{sid}")
        self.store.sessions[sid] = s
        s.attachment = att
        log.info("session %s opened (mode %s, estimator %s, T %.6g s, rig %r)", sid,
                 wire.MODE_NAMES[mode], name, period, h.rig)
        return s, False

    async def _worker(self, s: _Session) -> None:
        """Computes a session's answerable frames in order, whether or not a stream is attached."""
        loop = asyncio.get_running_loop()
        while True:
            job = await s.jobs.get()
            t_start = time.perf_counter()
            try:
                out, dt = await loop.run_in_executor(self.pool, self._compute, s, job)
            except asyncio.CancelledError:
                raise
            except HimoError as exc:
                s.error = _input_abort(exc)
            except Exception as exc:  # a bug: report INTERNAL, keep the server up
                log.exception("session %s: compute of seq %d failed", s.sid, job.seq)
                s.error = _Abort(grpc.StatusCode.INTERNAL, f"compute of seq {job.seq} failed: {exc!r}")
            if s.error is not None:
                s.busy -= 1
                s.notify()
                return
            s.add_result(pb.StreamResult(
                seq=job.seq, mode=s.mode, frame=out, prev_seq=job.prev_seq, next_seq=job.next_seq,
                timings=pb.Timings(queue_s=t_start - job.ready_at, compute_s=dt)))
            s.busy -= 1
            s.touch()
            s.notify()

    def _compute(self, s: _Session, job: _Job):
        t0 = time.perf_counter()
        scene = Scene(frames=job.frames, sensor_period_s=s.period, scene_id=s.sid)
        res = undistort_frame(scene, job.index, s.estimator)
        dt = time.perf_counter() - t0
        return wire.output_to_proto(res, job.frames[job.index].timestamp_ns, dt), dt

    async def _stream(self, request_iterator, context, att: _Attachment) -> None:
        it = request_iterator.__aiter__()
        try:
            first = await asyncio.wait_for(it.__anext__(), self.limits.stream_idle_timeout_s)
        except StopAsyncIteration:
            return  # the client closed before sending anything
        except asyncio.TimeoutError:
            raise _Abort(grpc.StatusCode.DEADLINE_EXCEEDED, "no header received") from None
        kind = first.WhichOneof("msg")
        if kind != "header":
            raise _Abort(grpc.StatusCode.FAILED_PRECONDITION,
                         f"header: the first message of a stream must be a StreamHeader (got {kind or 'nothing'})")
        s, resumed = self._open_session(first.header, att)
        reader = asyncio.get_running_loop().create_task(self._read(it, s, att))
        try:
            await context.write(s.credit_msg(resumed=resumed))
            last_credit = (s.highest_received, s.credit_until)
            while True:
                att.wake.clear()
                if att.taken_over:
                    raise _Abort(grpc.StatusCode.ABORTED, f"session {s.sid!r} was taken over by a newer stream")
                if reader.done() and reader.exception() is not None:
                    exc = reader.exception()
                    if isinstance(exc, _Abort):
                        raise exc
                    log.info("session %s: stream read failed (%r)", s.sid, exc)
                    return  # the connection is gone; the session stays resumable
                for seq in [q for q in s.results if q > att.sent_upto]:
                    res = s.results.get(seq)
                    if res is None:
                        continue
                    t_rx = s.received_at.get(seq)
                    res.timings.server_s = time.perf_counter() - t_rx if t_rx is not None else 0.0
                    att.sent_upto = seq
                    await context.write(pb.StreamResponse(result=res))
                if s.error is not None:
                    raise s.error
                cur = (s.highest_received, s.credit_until)
                if cur != last_credit and not self.draining:
                    last_credit = cur
                    await context.write(s.credit_msg())
                if s.finished and att.sent_upto >= s.highest_result:
                    await context.write(pb.StreamResponse(end=pb.EndOfStream(
                        session_id=s.sid, last_seq=s.highest_received, frames=s.n_frames,
                        results=s.n_results)))
                    return
                if self.draining and (s.busy == 0 or time.monotonic() >= self.drain_deadline):
                    raise _Abort(grpc.StatusCode.UNAVAILABLE,
                                 "server draining; reconnect (sessions are not carried over to other servers)")
                if att.wake.is_set():
                    continue
                try:
                    await asyncio.wait_for(att.wake.wait(), timeout=self._poll_s())
                except asyncio.TimeoutError:
                    idle = time.monotonic() - att.last_client
                    if idle > self.limits.stream_idle_timeout_s and s.busy == 0 and not reader.done():
                        raise _Abort(grpc.StatusCode.DEADLINE_EXCEEDED,
                                     f"stream idle for {idle:.0f} s; the session stays resumable") from None
        finally:
            reader.cancel()  # no chunk is counted after this (the task only resumes to be cancelled)
            self._release(att)
            if s.attachment is att:
                s.attachment = None
            s.touch()

    def _poll_s(self) -> float:
        if self.draining:
            return 0.05
        return max(0.05, min(1.0, self.limits.stream_idle_timeout_s / 4))

    async def _read(self, it, s: _Session, att: _Attachment) -> None:
        try:
            await self._read_loop(it, s, att)
        finally:
            self._release(att)
            att.notify()

    async def _read_loop(self, it, s: _Session, att: _Attachment) -> None:
        """Receive loop: acks, chunks → frames (validated), half-close → end of input."""
        buf: Optional[bytearray] = None
        cur: Optional[pb.FrameChunk] = None
        async for req in it:
            att.last_client = time.monotonic()
            s.touch()
            kind = req.WhichOneof("msg")
            if kind == "ack":
                s.ack(att, req.ack.seq)
            elif kind == "chunk":
                c = req.chunk
                if c.chunk_index == 0:
                    if buf is not None:
                        raise _Abort(grpc.StatusCode.INVALID_ARGUMENT,
                                     f"chunk.chunk_index: frame seq={cur.seq} ended after "
                                     f"{cur.chunk_index + 1} of {cur.chunk_count} chunks")
                    self._check_first_chunk(s, c)
                    self._reserve(att, c)
                    buf, cur = bytearray(c.data), c
                else:
                    if buf is None or c.seq != cur.seq or c.chunk_index != cur.chunk_index + 1 \
                            or c.chunk_count != cur.chunk_count or c.total_bytes != cur.total_bytes:
                        where = "no frame in progress" if buf is None else (
                            f"expected seq={cur.seq} chunk {cur.chunk_index + 1}/{cur.chunk_count} "
                            f"total_bytes={cur.total_bytes}")
                        raise _Abort(grpc.StatusCode.INVALID_ARGUMENT,
                                     f"chunk: got seq={c.seq} chunk {c.chunk_index}/{c.chunk_count} "
                                     f"total_bytes={c.total_bytes}; {where}")
                    if len(buf) + len(c.data) > cur.total_bytes:
                        raise _Abort(grpc.StatusCode.INVALID_ARGUMENT,
                                     f"chunk.total_bytes: frame seq={c.seq} has more than the announced "
                                     f"{cur.total_bytes} bytes")
                    self._reserve(att, c)
                    buf += c.data
                    cur = c
                if len(buf) > cur.total_bytes:
                    raise _Abort(grpc.StatusCode.INVALID_ARGUMENT,
                                 f"chunk.total_bytes: frame seq={c.seq} has more than the announced "
                                 f"{cur.total_bytes} bytes")
                if cur.chunk_index + 1 == cur.chunk_count:
                    payload, buf = bytes(buf), None
                    self._release(att)
                    self._complete_frame(s, att, cur, payload)
            elif kind == "end":
                if buf is not None:
                    raise _Abort(grpc.StatusCode.INVALID_ARGUMENT,
                                 f"end: sent inside frame seq={cur.seq} ({cur.chunk_index + 1} of "
                                 f"{cur.chunk_count} chunks)")
                s.close_input(att)
            elif kind == "header":
                raise _Abort(grpc.StatusCode.INVALID_ARGUMENT, "header: sent twice on one stream")
            else:
                raise _Abort(grpc.StatusCode.INVALID_ARGUMENT, "StreamRequest: empty message (no header/chunk/ack)")
            att.notify()
        if s.input_done:
            return
        # A bare half-close. grpc.aio reports a client cancel or a cut connection as end of
        # stream first and cancels the handler a moment later; wait so that a broken stream is
        # not taken for the end of the session's input (this task is cancelled with the handler).
        await asyncio.sleep(self.limits.bare_eof_wait_s)
        if buf is not None:
            raise _Abort(grpc.StatusCode.INVALID_ARGUMENT,
                         f"chunk: the stream ended inside frame seq={cur.seq} "
                         f"({cur.chunk_index + 1} of {cur.chunk_count} chunks)")
        s.close_input(att)
        att.notify()

    def _check_first_chunk(self, s: _Session, c: pb.FrameChunk) -> None:
        if s.input_done:
            raise _Abort(grpc.StatusCode.FAILED_PRECONDITION,
                         f"chunk.seq: session {s.sid!r} was already closed by the client; no more frames")
        want = s.highest_received + 1
        if c.seq < want:
            raise _Abort(grpc.StatusCode.INVALID_ARGUMENT,
                         f"chunk.seq: {c.seq} is a duplicate or out of order (expected {want}); "
                         "sequence numbers start at 0 and increase by 1")
        if c.seq > want:
            raise _Abort(grpc.StatusCode.INVALID_ARGUMENT,
                         f"chunk.seq: {c.seq} skips ahead (expected {want}); sequence numbers "
                         "start at 0 and increase by 1")
        if c.seq > s.credit_until:
            raise _Abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                         f"credit exceeded: frame seq={c.seq} sent, credit_until_seq is {s.credit_until} "
                         f"(window {s.credit}); wait for Credit messages and acknowledge results")
        if c.chunk_count < 1:
            raise _Abort(grpc.StatusCode.INVALID_ARGUMENT, "chunk.chunk_count: must be >= 1")
        if c.total_bytes > self.limits.max_frame_bytes:
            raise _Abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                         f"chunk.total_bytes: frame of {c.total_bytes} bytes is over the limit "
                         f"({self.limits.max_frame_bytes})")

    def _complete_frame(self, s: _Session, att: _Attachment, c: pb.FrameChunk, payload: bytes) -> None:
        if len(payload) != c.total_bytes:
            raise _Abort(grpc.StatusCode.INVALID_ARGUMENT,
                         f"chunk.total_bytes: frame seq={c.seq} has {len(payload)} bytes, "
                         f"total_bytes says {c.total_bytes}")
        if c.has_crc32 and (zlib.crc32(payload) & 0xFFFFFFFF) != c.crc32:
            raise _Abort(grpc.StatusCode.DATA_LOSS, f"chunk.crc32: frame seq={c.seq} fails its checksum")
        try:
            msg = pb.Frame.FromString(payload)
        except DecodeError as exc:
            raise _Abort(grpc.StatusCode.INVALID_ARGUMENT,
                         f"chunk.data: frame seq={c.seq} is not a serialized himo.v1.Frame ({exc})") from None
        try:
            frame = wire.frame_from_proto(msg, prefix=f"frame[seq={c.seq}].")
        except HimoError as exc:
            raise _input_abort(exc) from None
        s.accept(att, c.seq, frame, time.perf_counter())

    # ------------------------------------------------------------------------- drain
    async def drain(self, budget_s: float) -> None:
        """Stop granting credit, let attached streams deliver what is being computed (within
        ``budget_s``), then end them with UNAVAILABLE."""
        self.draining = True
        self.drain_deadline = time.monotonic() + max(0.0, budget_s)
        for att in list(self.open_streams):
            att.notify()
        try:
            await asyncio.wait_for(self.streams_idle.wait(), timeout=max(0.1, budget_s + 0.5))
        except asyncio.TimeoutError:
            log.warning("%d stream(s) still open after the drain budget", self.streams)


# ----------------------------------------------------------------------------- security
_HEALTH_PREFIX = "/grpc.health.v1.Health/"
_REFLECTION_PREFIXES = (f"/{_reflection.SERVICE_NAME}/", "/grpc.reflection.v1.ServerReflection/")


class ApiKeyInterceptor(grpc.aio.ServerInterceptor):
    """API-key check of every RPC, the REST scheme: the key from metadata ``x-api-key`` (or
    ``authorization: Bearer <key>``) is hashed with sha256 and compared in constant time
    (``hmac.compare_digest``) with the digests of the configured keys. Missing or wrong:
    UNAUTHENTICATED. ``grpc.health.v1.Health`` (probes) and, when ``allow_reflection``, server
    reflection are exempt. Keys are never logged."""

    def __init__(self, api_keys, allow_reflection: bool = False) -> None:
        self._digests = tuple(hashlib.sha256(k.encode()).digest() for k in api_keys)
        self._exempt = (_HEALTH_PREFIX, *(_REFLECTION_PREFIXES if allow_reflection else ()))
        self.refused = 0

    @staticmethod
    def _key(metadata) -> Optional[str]:
        key = auth = None
        for k, v in metadata or ():
            k = k.lower()
            if isinstance(v, bytes):
                continue  # binary (-bin) metadata is never a key
            if k == "x-api-key" and key is None:
                key = v.strip()
            elif k == "authorization" and auth is None:
                auth = v.strip()
        if not key and auth and auth[:7].lower() == "bearer ":
            key = auth[7:].strip()
        return key or None

    def check(self, metadata) -> Optional[str]:
        """None when the metadata carries a valid key, else the UNAUTHENTICATED message."""
        key = self._key(metadata)
        if key is None:
            return ("missing API key: this server requires one; send the metadata 'x-api-key: <key>' "
                    "(or 'authorization: Bearer <key>'), e.g. himo stream --api-key / HIMO_API_KEY")
        digest = hashlib.sha256(key.encode()).digest()
        ok = False
        for d in self._digests:  # no early exit: the time does not depend on which key matched
            ok |= hmac.compare_digest(digest, d)
        if not ok:
            return ("invalid API key in metadata 'x-api-key': send a key listed in the server's "
                    "HIMO_API_KEYS")
        return None

    async def intercept_service(self, continuation, handler_call_details):
        method = handler_call_details.method or ""
        if method.startswith(self._exempt):
            return await continuation(handler_call_details)
        problem = self.check(handler_call_details.invocation_metadata)
        handler = await continuation(handler_call_details)
        if problem is None or handler is None:
            return handler
        self.refused += 1
        log.info("refused %s: %s", method, "missing API key" if problem.startswith("missing") else "invalid API key")
        return _refusal(handler, problem)


def _refusal(handler: grpc.RpcMethodHandler, message: str) -> grpc.RpcMethodHandler:
    """A handler that ends the call with UNAUTHENTICATED at once. It is a streaming handler
    whatever the method's shape, so the server neither waits for nor parses an unauthenticated
    request message (a unary request could be 64 MiB); on the wire the caller just gets the
    status, as from any handler."""

    async def refuse(request_iterator, context):
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

    def ignore(_: bytes) -> None:
        return None

    return grpc.stream_stream_rpc_method_handler(refuse, ignore, handler.response_serializer)


def _read_pem(path: str, setting: str, what: str) -> bytes:
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as exc:
        raise ConfigError(f"{setting}={path!r}: cannot read the {what} ({exc.strerror or exc}); "
                          f"point {setting} at a readable PEM file") from None
    if b"-----BEGIN " not in data:
        raise ConfigError(f"{setting}={path!r}: is not a PEM file (no '-----BEGIN' line); "
                          f"point {setting} at the PEM-encoded {what}")
    return data


def server_credentials(tls_cert: Optional[str], tls_key: Optional[str],
                       tls_client_ca: Optional[str] = None) -> Optional[grpc.ServerCredentials]:
    """TLS credentials from PEM file paths; None = plaintext (neither cert nor key given).

    ``tls_client_ca`` set = mutual TLS: clients must present a certificate signed by that CA.

    Raises:
        ConfigError: only one of cert/key, a client CA without a server certificate, or a file
            that cannot be read or is not PEM; the message names the HIMO_GRPC_TLS_* setting.
    """
    tls_cert, tls_key, tls_client_ca = tls_cert or None, tls_key or None, tls_client_ca or None
    if (tls_cert is None) != (tls_key is None):
        have, need = ("HIMO_GRPC_TLS_CERT", "HIMO_GRPC_TLS_KEY") if tls_cert else \
            ("HIMO_GRPC_TLS_KEY", "HIMO_GRPC_TLS_CERT")
        raise ConfigError(f"{have} is set but {need} is not: gRPC TLS needs both the certificate "
                          f"chain and its private key; set {need} too (or unset {have} for plaintext)")
    if tls_cert is None:
        if tls_client_ca is not None:
            raise ConfigError("HIMO_GRPC_TLS_CLIENT_CA is set but HIMO_GRPC_TLS_CERT/HIMO_GRPC_TLS_KEY "
                              "are not: mutual TLS needs a server certificate; set both (or unset "
                              "HIMO_GRPC_TLS_CLIENT_CA)")
        return None
    cert = _read_pem(tls_cert, "HIMO_GRPC_TLS_CERT", "server certificate chain")
    key = _read_pem(tls_key, "HIMO_GRPC_TLS_KEY", "private key")
    ca = None if tls_client_ca is None else _read_pem(tls_client_ca, "HIMO_GRPC_TLS_CLIENT_CA",
                                                       "client CA bundle")
    return grpc.ssl_server_credentials([(key, cert)], root_certificates=ca,
                                       require_client_auth=ca is not None)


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
        log.info("gRPC server on port %d stopped (%.2f s)", self.port, time.monotonic() - t0)

    async def wait_for_termination(self) -> None:
        await self.server.wait_for_termination()


async def _poll_readiness(health: HealthServicer, readiness: Callable[[], bool], interval: float,
                          pool: concurrent.futures.ThreadPoolExecutor) -> None:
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
        status = health_pb2.HealthCheckResponse.SERVING if ok else health_pb2.HealthCheckResponse.NOT_SERVING
        if status != last:
            for name in ("", SERVICE_NAME):
                await health.set(name, status)
            log.info("health: %s", "SERVING" if ok else "NOT_SERVING")
            last = status
        await asyncio.sleep(interval)


async def _janitor(store: _SessionStore, interval: float) -> None:
    while True:
        await asyncio.sleep(interval)
        store.expire()


async def start_grpc_server(port: int, *, host: str = "0.0.0.0",
                            readiness: Callable[[], bool] = lambda: True,
                            default_estimator: str = DEFAULT_ESTIMATOR,
                            api_keys: tuple[str, ...] = (), tls_cert: Optional[str] = None,
                            tls_key: Optional[str] = None, tls_client_ca: Optional[str] = None,
                            reflection: bool = False, **limits) -> GrpcHandle:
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
    build_estimator(default_estimator)  # fail fast on a bad default
    if isinstance(api_keys, (str, bytes)):
        raise ConfigError("api_keys must be a sequence of key strings, not one string")
    keys = tuple(k for k in (api_keys or ()) if k)
    creds = server_credentials(tls_cert, tls_key, tls_client_ca)  # before anything is started
    if lim.max_buffered_bytes < lim.max_frame_bytes:
        log.warning("max_buffered_bytes=%d is below max_frame_bytes=%d: the largest frames can "
                    "never be received", lim.max_buffered_bytes, lim.max_frame_bytes)
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=lim.compute_workers, thread_name_prefix="himo-compute")
    aux_pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="himo-readiness")
    interceptors = [ApiKeyInterceptor(keys, allow_reflection=reflection)] if keys else []
    server = grpc.aio.server(options=server_options(lim), interceptors=interceptors)
    servicer = HimoServicer(lim, default_estimator, pool)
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
    tasks = [loop.create_task(_poll_readiness(health, readiness, lim.readiness_poll_s, aux_pool)),
             loop.create_task(_janitor(servicer.store, max(0.5, min(30.0, lim.session_ttl_s / 4))))]
    transport = "plaintext" if creds is None else ("mutual TLS" if tls_client_ca else "TLS")
    log.info("gRPC server listening on %s:%d (%s, API keys %s, reflection %s, credit %d, estimator %s)",
             host, bound, transport, "required" if keys else "off", "on" if reflection else "off",
             lim.credit_window, default_estimator)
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
    ap.add_argument("-v", "--verbose", action="store_true")
    ns = ap.parse_args(argv)
    from ..config import Settings  # API keys (HIMO_API_KEYS) only from the environment, never argv

    try:
        settings = Settings.from_env(grpc_tls_cert=ns.tls_cert, grpc_tls_key=ns.tls_key,
                                     grpc_tls_client_ca=ns.tls_client_ca, grpc_reflection=ns.reflection)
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
                                         reflection=settings.grpc_reflection)
        print(f"himo gRPC listening on port {handle.port}", flush=True)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        await stop.wait()
        print("himo gRPC shutting down", flush=True)
        await handle.stop(ns.grace)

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
