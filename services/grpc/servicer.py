"""The ``himo.v1.Himo`` servicer (:class:`HimoServicer`): requests translated to the library.

* ``Undistort`` (unary): admission, the frames and estimator from the request, the cost model's
  deadline check (:mod:`.cost`), then the library's frame loop
  (:func:`himo_lib.pipeline.estimate_flows` + :func:`~himo_lib.pipeline.compensate_frame`) in
  the compute pool, cancellation and the deadline checked before each frame.
* ``StreamUndistort`` (bidirectional): the header opens or resumes a session (:mod:`.session`),
  a reader task turns acks, chunks (:mod:`.chunks`) and end of input into session calls, each
  session's worker task computes its jobs with :func:`himo_lib.pipeline.undistort_frame` in the
  compute pool, and the handler writes results, credit and the end of stream.
* ``drain``: the streams' part of a graceful stop.

Every error leaves as an :class:`~.errors.Abort` turned into ``context.abort`` by the handler.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import threading
import time
from typing import Optional

import grpc

from himo_lib.errors import ConfigError, HimoError, InputError
from himo_lib.estimators import REGISTRY
from himo_lib.estimators.base import CarriesState
from himo_lib.pipeline import compensate_frame, estimate_flows, undistort_frame
from himo_lib.types import Scene

from ..models import OptionRefused, build_served, request_options
from . import wire
from ._gen.himo.v1 import himo_pb2_grpc
from .chunks import BufferBudget, FrameAssembler, decode_frame
from .cost import CostModel
from .errors import Abort, input_abort
from .limits import Limits
from .session import Attachment, Job, Session, SessionStore
from .wire import pb

__all__ = ["HimoServicer"]

log = logging.getLogger("himo.grpc")


class HimoServicer(himo_pb2_grpc.HimoServicer):
    """``himo.v1.Himo``: admission, the unary frame loop, and each stream's reader and writer.

    ``store`` holds the sessions, ``budget`` the bytes of partially received frames (its total
    is :attr:`buffered_bytes`), ``cost`` the unary cost model; ``drain`` is the first step of a
    graceful stop (:meth:`services.grpc.server.GrpcHandle.stop`)."""

    def __init__(self, limits: Limits, default_estimator: str,
                 pool: concurrent.futures.ThreadPoolExecutor, durable=None) -> None:
        self.limits = limits
        self.default_estimator = default_estimator
        self.pool = pool
        #: durable: :class:`~.session_redis.RedisSessions` (sessions resumable on any replica) or None
        self.store = SessionStore(limits, durable)
        self.durable = durable
        self.counts = self.store.counts
        self.ready = False  # the last readiness poll (grpc.health.v1 SERVING); the ops port's /readyz
        self.cost = CostModel()
        self.streams = 0
        self.unary = 0
        self.draining = False
        self.drain_deadline = 0.0
        self.open_streams: set[Attachment] = set()
        self.streams_idle = asyncio.Event()
        self.streams_idle.set()
        # bytes held in partially received frames, all streams together (Limits.max_buffered_bytes)
        self.budget = BufferBudget(limits.max_buffered_bytes)

    @property
    def buffered_bytes(self) -> int:
        """Bytes held in partially received frames now, all streams together."""
        return self.budget.used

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
        except Abort as exc:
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
            flows = {f.key: fl for i, (f, m) in enumerate(zip(frames, request.frames))
                     if (fl := wire.flow_from_proto(m, f.num_points, f"frames[{i}].")) is not None}
            if len(frames) < 2:
                raise InputError("frames", f"has {len(frames)} frame(s); Undistort needs at least 2",
                                 "send consecutive sweeps of the same log together")
            scene = Scene(frames=tuple(frames), sensor_period_s=period,
                          scene_id=request.scene_id or "scene")
            name = request.estimator or self.default_estimator
            try:
                opts = request_options(None, name, dict(request.options), frame_flow=True)
            except OptionRefused as exc:
                raise Abort(grpc.StatusCode.INVALID_ARGUMENT, f"options: {exc}") from None
            except ConfigError as exc:
                if name not in REGISTRY:
                    raise
                raise Abort(grpc.StatusCode.INVALID_ARGUMENT, f"options: {exc}") from None
            # seflowpp: the process's served model (HIMO_MODEL); file: the frames' own flow fields
            est = build_served(name, options=opts, frame_flows=flows)
        except HimoError as exc:
            raise input_abort(exc) from None
        remaining = context.time_remaining()
        deadline = None if remaining is None else time.monotonic() + remaining
        need = sum(self.cost.lower_bound(name, f.num_points) for f in frames)
        if remaining is not None and need > remaining:
            raise Abort(grpc.StatusCode.DEADLINE_EXCEEDED,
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
                raise Abort(grpc.StatusCode.CANCELLED, "cancelled by the client")
            if deadline is not None and \
                    time.monotonic() + self.cost.lower_bound(name, scene.frames[i].num_points) > deadline:
                raise Abort(grpc.StatusCode.DEADLINE_EXCEEDED,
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
            raise input_abort(exc) from None
        return outs, total

    # ------------------------------------------------------------------------- streaming
    async def StreamUndistort(self, request_iterator, context: grpc.aio.ServicerContext):
        await self._admit(context, self.streams, self.limits.max_streams, "streams")
        self.streams += 1
        self.streams_idle.clear()
        att = Attachment()
        self.open_streams.add(att)
        try:
            await self._stream(request_iterator, context, att)
        except Abort as exc:
            await context.abort(exc.code, exc.message)
        finally:
            self.budget.release(att)
            self.open_streams.discard(att)
            self.streams -= 1
            if self.streams == 0:
                self.streams_idle.set()

    async def _worker(self, s: Session) -> None:
        """Computes a session's answerable frames in order, whether or not a stream is attached."""
        loop = asyncio.get_running_loop()
        while True:
            job = await s.jobs.get()
            t_start = time.perf_counter()
            try:
                out, dt, carry = await loop.run_in_executor(self.pool, self._compute, s, job)
            except asyncio.CancelledError:
                raise
            except HimoError as exc:
                s.error = input_abort(exc)
            except Exception as exc:  # a bug: report INTERNAL, keep the server up
                log.exception("session %s: compute of seq %d failed", s.sid, job.seq)
                s.error = Abort(grpc.StatusCode.INTERNAL, f"compute of seq {job.seq} failed: {exc!r}")
            if s.error is None:
                res = pb.StreamResult(
                    seq=job.seq, mode=s.mode, frame=out, prev_seq=job.prev_seq, next_seq=job.next_seq,
                    timings=pb.Timings(queue_s=t_start - job.ready_at, compute_s=dt))
                await self._persist_result(s, job, res, carry)
            if s.error is not None:
                s.busy -= 1
                s.notify()
                return
            s.add_result(res)
            self.counts["results"] += 1
            s.busy -= 1
            s.touch()
            s.notify()

    def _compute(self, s: Session, job: Job):
        t0 = time.perf_counter()
        scene = Scene(frames=job.frames, sensor_period_s=s.period, scene_id=s.sid)
        res = undistort_frame(scene, job.index, s.estimator)
        dt = time.perf_counter() - t0
        # the estimator's state for the next frame (rigid's motion priors), kept with the result
        # in Redis so that another replica continues the session as this one would
        carry = None
        if self.durable is not None and isinstance(s.estimator, CarriesState):
            carry = s.estimator.carry_state(job.frames[job.index])
        return wire.output_to_proto(res, job.frames[job.index].timestamp_ns, dt), dt, carry

    # ------------------------------------------------------------------------- durability
    async def _persist(self, s: Session, **blobs) -> None:
        """One fenced write of the session's counters (and ``blobs``) to Redis; nothing without
        Redis. Another replica owning the session → ABORTED; Redis failing → UNAVAILABLE."""
        if self.durable is None:
            return
        from .session_redis import Fenced

        try:
            await self.durable.write(s, **blobs)
        except Fenced:
            self.store.drop(s)
            raise Abort(grpc.StatusCode.ABORTED,
                        f"session {s.sid!r} was taken over by a stream on another server") from None
        except Abort:
            raise
        except Exception as exc:
            raise self.store.unavailable(exc) from None

    async def _persist_result(self, s: Session, job: Job, res: pb.StreamResult, carry) -> None:
        """A result is in Redis before any stream sends it (a client never holds a result that
        another replica would not know of); the frames and estimator state no job needs any more
        are dropped with it."""
        if self.durable is None:
            return
        try:
            await self._persist(
                s, results={job.seq: res.SerializeToString()},
                carry={job.seq: carry} if carry is not None else None,
                counters={"highest_result": job.seq, "n_results": s.n_results + 1},
                # kept: the frames from the next job's previous neighbour on, and the estimator's
                # state after each of the last s results (frame t's priors come from frame t−s)
                drop_frames_below=min(s.scheduled_upto, job.seq) + 1 - s.stride,
                drop_carry_below=job.seq + 1 - s.stride)
        except Abort as exc:
            s.error = exc

    async def _stream(self, request_iterator, context, att: Attachment) -> None:
        it = request_iterator.__aiter__()
        try:
            first = await asyncio.wait_for(it.__anext__(), self.limits.stream_idle_timeout_s)
        except StopAsyncIteration:
            return  # the client closed before sending anything
        except asyncio.TimeoutError:
            raise Abort(grpc.StatusCode.DEADLINE_EXCEEDED, "no header received") from None
        kind = first.WhichOneof("msg")
        if kind != "header":
            raise Abort(grpc.StatusCode.FAILED_PRECONDITION,
                        f"header: the first message of a stream must be a StreamHeader (got {kind or 'nothing'})")
        s, resumed = await self.store.open(first.header, att, self.default_estimator, self._worker)
        reader = asyncio.get_running_loop().create_task(self._read(it, s, att))
        try:
            await context.write(s.credit_msg(resumed=resumed))
            last_credit = (s.highest_received, s.credit_until)
            while True:
                att.wake.clear()
                if att.taken_over:
                    raise Abort(grpc.StatusCode.ABORTED, f"session {s.sid!r} was taken over by a newer stream")
                if reader.done() and reader.exception() is not None:
                    exc = reader.exception()
                    if isinstance(exc, Abort):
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
                    raise Abort(grpc.StatusCode.UNAVAILABLE, "server draining; reconnect and resume "
                                + ("(the session continues on any replica)" if self.durable is not None
                                   else "(sessions are not carried over to other servers)"))
                if att.wake.is_set():
                    continue
                try:
                    await asyncio.wait_for(att.wake.wait(), timeout=self._poll_s())
                except asyncio.TimeoutError:
                    idle = time.monotonic() - att.last_client
                    if idle > self.limits.stream_idle_timeout_s and s.busy == 0 and not reader.done():
                        raise Abort(grpc.StatusCode.DEADLINE_EXCEEDED,
                                    f"stream idle for {idle:.0f} s; the session stays resumable") from None
        finally:
            reader.cancel()  # no chunk is counted after this (the task only resumes to be cancelled)
            self.budget.release(att)
            if s.attachment is att:
                s.attachment = None
            s.touch()

    def _poll_s(self) -> float:
        if self.draining:
            return 0.05
        return max(0.05, min(1.0, self.limits.stream_idle_timeout_s / 4))

    async def _read(self, it, s: Session, att: Attachment) -> None:
        try:
            await self._read_loop(it, s, att)
        finally:
            self.budget.release(att)
            att.notify()

    async def _read_loop(self, it, s: Session, att: Attachment) -> None:
        """Receive loop: acks, chunks → frames (validated), half-close → end of input."""
        frames = FrameAssembler(self.budget, att, self.limits.max_frame_bytes, admit=s.check_next_frame)
        async for req in it:
            att.last_client = time.monotonic()
            s.touch()
            kind = req.WhichOneof("msg")
            if kind == "ack":
                before = s.acked
                s.ack(att, req.ack.seq)
                if s.acked != before:
                    await self._persist(s, drop_results_below=s.acked + 1)
            elif kind == "chunk":
                done = frames.add(req.chunk)
                if done is not None:
                    c, payload = done
                    frame, flow = decode_frame(c, payload)
                    if flow is not None:
                        s.frame_flows[frame.key] = flow  # estimator 'file' reads it when the frame is estimated
                    s.accept(att, c.seq, frame, time.perf_counter())
                    self.counts["frames"] += 1
                    await self._persist(s, frames={c.seq: payload})
            elif kind == "end":
                frames.check_between_frames("end: sent inside")
                s.close_input(att)
                await self._persist(s)
            elif kind == "header":
                raise Abort(grpc.StatusCode.INVALID_ARGUMENT, "header: sent twice on one stream")
            else:
                raise Abort(grpc.StatusCode.INVALID_ARGUMENT, "StreamRequest: empty message (no header/chunk/ack)")
            att.notify()
        if s.input_done:
            return
        # A bare half-close. grpc.aio reports a client cancel or a cut connection as end of
        # stream first and cancels the handler a moment later; wait so that a broken stream is
        # not taken for the end of the session's input (this task is cancelled with the handler).
        await asyncio.sleep(self.limits.bare_eof_wait_s)
        frames.check_between_frames("chunk: the stream ended inside")
        s.close_input(att)
        await self._persist(s)
        att.notify()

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
