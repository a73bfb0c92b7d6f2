"""The stream session state machine, in this process's memory.

* :class:`Session` — one vehicle session of ``StreamUndistort``: the frames still needed by a
  window, the scheduled jobs (:class:`Job`, one per answerable frame), the results produced and
  not yet acknowledged, credit, and the end of input. Its methods are the client messages
  (:meth:`Session.ack`, :meth:`Session.accept`, :meth:`Session.close_input`) and their checks.
* :class:`Attachment` — one stream attached to a session (a resume attaches a new one and
  takes the session over from the old).
* :class:`SessionStore` — the sessions of this server: :meth:`SessionStore.open` (a new
  session or a resume, from the stream's header), eviction when full, expiry after the TTL.

Nothing here computes: a session's jobs are run by the worker task the servicer starts for it.
Only touched on the event loop (no locks).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import re
import time
from collections import OrderedDict
from typing import Callable, Coroutine, Optional

import grpc

from himo_lib.errors import ConfigError, InputError
from himo_lib.estimators import REGISTRY
from himo_lib.estimators.base import neighbour_stride
from himo_lib.types import SWEEP_TOLERANCE, Frame

from ..models import OptionRefused, build_served, request_options
from . import wire
from .errors import Abort, input_abort
from .limits import Limits
from .wire import pb

__all__ = ["Job", "Attachment", "Session", "SessionStore", "SESSION_ID"]

log = logging.getLogger("himo.grpc")

SESSION_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")


@dataclasses.dataclass
class Job:
    """One frame to compute: ``frames`` are the frames its window spans, in order (t−s … t[+s],
    s = the session's :attr:`Session.stride`), ``index`` where t is in them."""

    seq: int
    frames: tuple[Frame, ...]
    index: int
    prev_seq: int
    next_seq: int
    ready_at: float


class Attachment:
    """One stream attached to a session."""

    def __init__(self) -> None:
        self.wake = asyncio.Event()
        self.taken_over = False
        self.sent_upto = -1
        self.last_client = time.monotonic()
        self.buffered = 0  # bytes of this stream's partially received frame (server-wide budget)

    def notify(self) -> None:
        self.wake.set()


class Session:
    """One stream session (see the module docstring); its id is the client's ``session_id``."""

    def __init__(self, sid: str, mode: int, estimator_name: str, period: float, rig: str,
                 credit: int, options: Optional[dict] = None) -> None:
        self.sid = sid
        self.mode = pb.MODE_CAUSAL if mode == pb.MODE_CAUSAL else pb.MODE_CENTRED
        self.estimator_name = estimator_name
        self.options = dict(options or {})
        # ConfigError for unknown names; seflowpp: the served model (HIMO_MODEL)
        self.frame_flows: dict = {}  # frame key → Frame.flow, for estimator 'file' (dropped once estimated)
        self.estimator = build_served(estimator_name, options=self.options, frame_flows=self.frame_flows)
        self.period = period
        #: frames between t and the neighbours its window compares it with: the estimator's own
        #: choice for this rate, as the library's scene loop takes it (rigid: 2 at 15–20 Hz, else 1),
        #: so that a stream's result t equals ``undistort_scene`` frame t at every rate
        self.stride = neighbour_stride(self.estimator, period)
        self.rig = rig
        self.credit = max(int(credit), self.stride + 1)  # centred: t is answered once t+s is in
        self.frames: dict[int, Frame] = {}  # context: last frames still needed by a window
        self.received_at: dict[int, float] = {}
        self.highest_received = -1
        self.scheduled_upto = -1  # last seq whose job is queued
        self.results: OrderedDict[int, pb.StreamResult] = OrderedDict()  # produced, not acked
        self.highest_result = -1
        self.acked = -1
        self.input_done = False
        self.error: Optional[Abort] = None
        self.jobs: asyncio.Queue[Job] = asyncio.Queue()
        self.busy = 0  # jobs queued or computing
        self.attachment: Optional[Attachment] = None
        self.last_activity = time.monotonic()
        self.n_frames = 0
        self.n_results = 0
        self.worker: Optional[asyncio.Task] = None
        #: the owner epoch of a session held in Redis (:mod:`.session_redis`); 0 = memory only
        self.epoch = 0
        self.from_redis = False  # rebuilt from Redis and not yet attached (counted as such)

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
            credit_until_seq=self.credit_until, credit_window=self.credit, resumed=resumed,
            estimator=self.estimator_name))

    def check_owner(self, att: Attachment) -> None:
        if self.attachment is not att:
            raise Abort(grpc.StatusCode.ABORTED, f"session {self.sid!r} was taken over by a newer stream")

    # --- client messages ---------------------------------------------------------------
    def check_next_frame(self, seq: int) -> None:
        """May a frame with this sequence number start now (input open, next in order, within
        credit)? Checked at the frame's first chunk."""
        if self.input_done:
            raise Abort(grpc.StatusCode.FAILED_PRECONDITION,
                        f"chunk.seq: session {self.sid!r} was already closed by the client; no more frames")
        want = self.highest_received + 1
        if seq < want:
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT,
                        f"chunk.seq: {seq} is a duplicate or out of order (expected {want}); "
                        "sequence numbers start at 0 and increase by 1")
        if seq > want:
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT,
                        f"chunk.seq: {seq} skips ahead (expected {want}); sequence numbers "
                        "start at 0 and increase by 1")
        if seq > self.credit_until:
            raise Abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                        f"credit exceeded: frame seq={seq} sent, credit_until_seq is {self.credit_until} "
                        f"(window {self.credit}); wait for Credit messages and acknowledge results")

    def ack(self, att: Attachment, seq: int) -> None:
        self.check_owner(att)
        if seq > att.sent_upto:
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT,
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

    def accept(self, att: Attachment, seq: int, frame: Frame, now: float) -> None:
        """A complete, validated frame (sequence and credit were checked at its first chunk)."""
        self.check_owner(att)
        if self.frames:
            last = self.frames[self.highest_received]
            if frame.timestamp_ns <= last.timestamp_ns:
                raise Abort(grpc.StatusCode.INVALID_ARGUMENT,
                            f"frame[seq={seq}].timestamp_ns: {frame.timestamp_ns} is not after the "
                            f"previous frame's {last.timestamp_ns} (frames must be in strictly "
                            f"increasing time order)")
        mx = float(frame.lidar_dt_s.max())
        if mx > SWEEP_TOLERANCE * self.period:
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT,
                        f"frame[seq={seq}].lidar_dt: max {mx:.6g} s is longer than the sweep "
                        f"({self.period:g} s period); lidar_dt must be seconds after the sweep start")
        self.frames[seq] = frame
        self.received_at[seq] = now
        self.highest_received = seq
        self.n_frames += 1
        if self.mode == pb.MODE_CAUSAL:
            self._schedule(seq)
        elif seq - self.stride in self.frames and self.scheduled_upto < seq - self.stride:
            self._schedule(seq - self.stride)  # its next neighbour, t+s, is in
        self._prune()

    def close_input(self, att: Attachment) -> None:
        self.check_owner(att)
        if self.input_done:
            return
        self.input_done = True
        for seq in range(self.scheduled_upto + 1, self.highest_received + 1):  # the last s frames
            self._schedule(seq)
        self._prune()

    # --- scheduling ----------------------------------------------------------------------
    def job_for(self, seq: int, ready_at: float, *, rebuilt: bool = False) -> Job:
        """Frame ``seq``'s job: the frames from its previous neighbour (t−s, nearer at the start)
        to its next (t+s in centred mode, nearer at the end; none in causal mode), every frame
        between included (the library composes the ego motion to t+s step by step), so that
        ``undistort_frame`` on them equals the whole scene's frame t (docs/grpc.md "Modes").

        ``rebuilt``: a session rebuilt from Redis that an older server wrote may hold only t−1 of
        the frames before t (it kept one frame back); the job then starts at the oldest frame held
        (logged: its window is narrower than an uninterrupted run's)."""
        lo = max(0, seq - self.stride)
        hi = min(self.highest_received, seq + self.stride) if self.mode == pb.MODE_CENTRED else seq
        if rebuilt and lo not in self.frames:
            held = [q for q in range(lo, seq) if q in self.frames]
            if held and all(q in self.frames for q in range(held[0], seq)):
                log.warning("session %s: frame %d's window starts at frame %d, not %d (the frames before "
                            "were not kept in Redis)", self.sid, seq, held[0], lo)
                lo = held[0]
        seqs = list(range(lo, hi + 1))
        missing = [q for q in seqs if q not in self.frames]
        if missing:
            raise RuntimeError(f"session {self.sid!r}: frames {missing} of job {seq} are not held")
        return Job(seq=seq, frames=tuple(self.frames[q] for q in seqs), index=seq - lo,
                   prev_seq=lo if seq > 0 else -1, next_seq=hi if hi > seq else -1, ready_at=ready_at)

    def _schedule(self, seq: int) -> None:
        job = self.job_for(seq, time.perf_counter())
        self.scheduled_upto = seq
        self.busy += 1
        self.jobs.put_nowait(job)

    def _prune(self) -> None:
        # the next job (scheduled_upto + 1) needs its previous neighbour, s frames back, and on
        keep_from = self.scheduled_upto + 1 - self.stride
        for s in [s for s in self.frames if s < keep_from]:
            del self.frames[s]

    def add_result(self, res: pb.StreamResult) -> None:
        self.frame_flows.pop(res.frame.key, None)  # its frame is estimated: 'file' reads it no more
        self.results[res.seq] = res
        self.highest_result = res.seq
        self.n_results += 1


class SessionStore:
    """The sessions held by this server process, by id (at most ``limits.max_sessions``); with
    ``durable`` (:class:`~.session_redis.RedisSessions`) their durable part lives in Redis and a
    session opened on another replica can be resumed here."""

    def __init__(self, limits: Limits, durable=None) -> None:
        self.limits = limits
        self.sessions: dict[str, Session] = {}
        self.durable = durable
        #: what /metrics of the ops port counts (services/grpc/ops.py)
        self.counts = {"frames": 0, "results": 0, "resumed_memory": 0, "resumed_redis": 0}

    @staticmethod
    def _check_header(h: pb.StreamHeader, default_estimator: str) -> tuple[int, float, str, dict]:
        """The header's (mode, period, estimator, options), or :class:`Abort` naming the field."""
        sid = h.session_id
        if not sid:
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT, "header.session_id: is empty "
                        "(choose one per vehicle session, e.g. a UUID, to be able to resume)")
        if not SESSION_ID.match(sid):
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT,
                        "header.session_id: must be 1..128 characters of [A-Za-z0-9._:-]")
        if h.encoding not in (pb.ENCODING_UNSPECIFIED, pb.ENCODING_RAW_LE):
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT, f"header.encoding: unknown value {h.encoding}")
        if h.mode not in (pb.MODE_UNSPECIFIED, pb.MODE_CENTRED, pb.MODE_CAUSAL):
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT, f"header.mode: unknown value {h.mode}")
        try:
            period = wire.period_from(h.sensor_hz, h.sensor_period_s, "header")
        except InputError as exc:
            raise input_abort(exc) from None
        name = h.estimator or default_estimator
        mode = pb.MODE_CAUSAL if h.mode == pb.MODE_CAUSAL else pb.MODE_CENTRED
        try:
            options = request_options(None, name, dict(h.options), frame_flow=True)
        except OptionRefused as exc:
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT, f"header.options: {exc}") from None
        except ConfigError as exc:
            field = "header.estimator" if name not in REGISTRY else "header.options"
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT, f"{field}: {exc}") from None
        return mode, period, name, options

    @staticmethod
    def _check_same(sid: str, held: tuple[int, str, dict, float], mode: int, name: str, options: dict,
                    period: float) -> None:
        """A resume must send the header the session was opened with."""
        h_mode, h_name, h_options, h_period = held
        for field, want, got in (("mode", wire.MODE_NAMES[h_mode], wire.MODE_NAMES[mode]),
                                 ("estimator", h_name, name), ("options", h_options, options)):
            if want != got:
                raise Abort(grpc.StatusCode.FAILED_PRECONDITION,
                            f"header.{field}: session {sid!r} was opened with {want!r}, resume sent {got!r}")
        if abs(h_period - period) > 1e-12:
            raise Abort(grpc.StatusCode.FAILED_PRECONDITION,
                        f"header.sensor_hz: session {sid!r} was opened with period {h_period!r} s")

    async def open(self, h: pb.StreamHeader, att: Attachment, default_estimator: str,
                   run: Callable[[Session], Coroutine]) -> tuple[Session, bool]:
        """The session a stream's header names, attached to ``att``: a new one (its worker task
        ``run(session)`` started) or, with ``resume``, the held one, taken over from any stream
        still attached — with Redis, also one another replica held (rebuilt from Redis, its
        unanswered frames computed here). Returns ``(session, resumed)``; a header that is
        invalid or does not match the session raises :class:`Abort` with the status of docs/grpc.md."""
        mode, period, name, options = self._check_header(h, default_estimator)
        sid = h.session_id
        s = self.sessions.get(sid)
        if h.resume:
            if self.durable is not None:
                s = await self._take_over(sid, s, mode, period, name, options, run)
            if s is None:
                raise Abort(grpc.StatusCode.NOT_FOUND,
                            f"header.session_id: session {sid!r} is not held by this server (expired, "
                            "evicted, or opened on another server process); start a new session")
            self._check_same(sid, (s.mode, s.estimator_name, s.options, s.period), mode, name, options, period)
            last = h.last_acked_seq
            if last < s.acked:
                raise Abort(grpc.StatusCode.OUT_OF_RANGE,
                            f"header.last_acked_seq: {last} is behind the results already acknowledged "
                            f"and dropped ({s.acked}); they cannot be sent again")
            if last > s.highest_result:
                raise Abort(grpc.StatusCode.OUT_OF_RANGE,
                            f"header.last_acked_seq: {last} is ahead of the last result produced "
                            f"({s.highest_result})")
            s.drop_acked(last)
            if s.attachment is not None:  # the old stream may not have noticed its connection died
                s.attachment.taken_over = True
                s.attachment.notify()
            s.attachment = att
            att.sent_upto = s.acked
            s.touch()
            self.counts["resumed_redis" if s.from_redis else "resumed_memory"] += 1
            s.from_redis = False
            return s, True
        if s is not None:
            raise Abort(grpc.StatusCode.ALREADY_EXISTS,
                        f"header.session_id: session {sid!r} exists; send resume=true to continue it")
        if h.last_acked_seq not in (0, -1):
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT,
                        "header.last_acked_seq: must be -1 when opening a new session")
        self._make_room()
        try:
            s = Session(sid, mode, name, period, h.rig, self.limits.credit_window, options)
        except ConfigError as exc:
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT, f"header.estimator: {exc}") from None
        if self.durable is not None:
            try:
                created = await self.durable.create(s)
            except Exception as exc:  # Redis unreachable: a session that could not resume anywhere
                raise self.unavailable(exc) from None
            if not created:
                raise Abort(grpc.StatusCode.ALREADY_EXISTS,
                            f"header.session_id: session {sid!r} exists (on this or another replica); "
                            "send resume=true to continue it")
        self._start(s, run)
        s.attachment = att
        log.info("session %s opened (mode %s, estimator %s, T %.6g s, rig %r%s)", sid,
                 wire.MODE_NAMES[mode], name, period, h.rig, ", in Redis" if self.durable else "")
        return s, False

    async def _take_over(self, sid: str, s: Optional[Session], mode: int, period: float, name: str,
                         options: dict, run) -> Optional[Session]:
        """Resume with Redis: become the session's owner; keep the session held here when this
        replica still owns it, else rebuild it from Redis. None when Redis has no such session."""
        try:
            meta = await self.durable.meta(sid)
        except Exception as exc:
            raise self.unavailable(exc) from None
        if meta is None:
            if s is not None:
                self.drop(s)
            return None
        held = (int(meta["mode"]), meta["estimator"], json.loads(meta["options"]), float(meta["period"]))
        self._check_same(sid, held, mode, name, options, period)  # before fencing its owner out
        mine = s.epoch if s is not None and s.error is None else 0
        try:
            snap = await self.durable.take_over(sid, mine=mine)
        except Exception as exc:
            raise self.unavailable(exc) from None
        if snap is None:
            return None
        if snap == "kept":  # nobody else held it since: keep the warm session (and its estimator)
            return s
        if s is not None:
            self.drop(s)  # another replica held it meanwhile: what is here is stale
        self._make_room()
        try:
            s = self.durable.rebuild(sid, snap)
        except ConfigError as exc:
            raise Abort(grpc.StatusCode.FAILED_PRECONDITION,
                        f"header.estimator: this server cannot run session {sid!r}'s estimator: {exc}") from None
        self._start(s, run)
        s.from_redis = True
        log.info("session %s resumed from Redis (epoch %d): %d frame(s) to compute again, %d result(s) "
                 "to send again", sid, s.epoch, s.busy, len(s.results))
        return s

    @staticmethod
    def unavailable(exc: Exception) -> Abort:
        log.warning("session store (Redis) failed: %r", exc)
        return Abort(grpc.StatusCode.UNAVAILABLE, f"the session store (Redis) is unavailable ({exc}); "
                     "reconnect and resume")

    def _make_room(self) -> None:
        while len(self.sessions) >= self.limits.max_sessions:
            if not self.evict_one():
                raise Abort(grpc.StatusCode.RESOURCE_EXHAUSTED, "too many sessions; retry later")

    def _start(self, s: Session, run) -> None:
        s.worker = asyncio.get_running_loop().create_task(run(s), name=f"himo-session-{s.sid}")
        self.sessions[s.sid] = s

    def evict_one(self) -> bool:
        """Drop the detached session least worth keeping (finished first, then least recently
        active); False when every session has a stream attached."""
        detached = [s for s in self.sessions.values() if s.attachment is None]
        if not detached:
            return False
        victim = min(detached, key=lambda s: (not s.finished, s.last_activity))
        log.info("evicting session %s (store full)", victim.sid)
        self.drop(victim)
        return True

    def drop(self, s: Session) -> None:
        """Forget a session (here: Redis keeps its durable part) and cancel its worker task."""
        if self.sessions.get(s.sid) is s:
            del self.sessions[s.sid]
        if s.worker is not None:
            s.worker.cancel()

    def expire(self) -> None:
        """Drop the sessions detached for longer than ``limits.session_ttl_s``."""
        now = time.monotonic()
        for s in list(self.sessions.values()):
            if s.attachment is None and now - s.last_activity > self.limits.session_ttl_s:
                log.info("session %s expired", s.sid)
                self.drop(s)
