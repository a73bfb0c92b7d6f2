"""A small synchronous Python client of the HiMo gRPC service.

* :func:`undistort` — unary: a whole scene in one call (small scenes: one message ≤ 64 MiB).
* :func:`stream_scene` — replay a scene over ``StreamUndistort`` as a vehicle would: yields one
  :class:`StreamedFrame` per frame, in order, honouring the server's credit window, and resumes
  automatically (same session id, last acknowledged seq) when the connection breaks
  (UNAVAILABLE).

Both use :func:`services.grpc.wire.client_channel_options` (64 MiB messages, 20 s keepalive).

Security: ``api_key=`` is sent as ``x-api-key`` metadata (servers with HIMO_API_KEYS require it);
``credentials=`` (from :func:`tls_credentials`) makes the channel TLS, with a client certificate
for servers that require mutual TLS.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
import uuid
from typing import Any, Iterator, Mapping, Optional, Sequence, Union

import grpc

from himo_lib.errors import InputError
from himo_lib.types import FrameResult, Scene, SceneResult

from . import wire
from ._gen.himo.v1 import himo_pb2_grpc
from .wire import pb

__all__ = ["undistort", "stream_scene", "StreamedFrame", "ProtocolError", "make_channel",
           "tls_credentials", "auth_metadata", "RETRYABLE"]

log = logging.getLogger("himo.grpc.client")

#: Status codes after which :func:`stream_scene` reconnects and resumes.
RETRYABLE = (grpc.StatusCode.UNAVAILABLE,)
_MODES = {"centred": pb.MODE_CENTRED, "centered": pb.MODE_CENTRED, "causal": pb.MODE_CAUSAL}


class ProtocolError(RuntimeError):
    """The server broke the stream contract (a gap or duplicate in the results)."""


@dataclasses.dataclass(frozen=True)
class StreamedFrame:
    """One streamed result.

    Attributes:
        seq: frame sequence number (index in the scene).
        result: the library's FrameResult for this frame, as computed by the server.
        timestamp_ns: the frame's timestamp.
        latency_s: client-measured time from the frame's first send to its result.
        capture_latency_s: with ``realtime``: time from when the frame was due (captured) to its
            result, so it also counts the time the frame waited on the vehicle for credit.
        compute_s / queue_s / server_s: server timings (library compute, queue wait, receive→send).
        prev_seq / next_seq: neighbours used by the server's window (-1 = none).
        attempt: 0 for the first connection, +1 per reconnect.
        estimator: the session's estimator as the server names it (its default resolved), "" from
            a server older than the field.
    """

    seq: int
    result: FrameResult
    timestamp_ns: int
    latency_s: float
    capture_latency_s: float
    compute_s: float
    queue_s: float
    server_s: float
    prev_seq: int
    next_seq: int
    attempt: int
    estimator: str = ""


def tls_credentials(ca: Optional[str] = None, cert: Optional[str] = None,
                    key: Optional[str] = None) -> grpc.ChannelCredentials:
    """TLS channel credentials from PEM file paths.

    Args:
        ca: CA bundle that signed the server's certificate (None = the system's default roots).
        cert, key: client certificate chain and its private key, for servers that require
            mutual TLS (HIMO_GRPC_TLS_CLIENT_CA); give both or neither.
    Raises:
        ValueError: only one of cert/key given.
        OSError: a file cannot be read.
    """
    if (cert is None) != (key is None):
        raise ValueError("a client certificate needs both its certificate (--tls-cert) and its "
                         "private key (--tls-key)")

    def read(path: Optional[str]) -> Optional[bytes]:
        if path is None:
            return None
        with open(path, "rb") as f:
            return f.read()

    return grpc.ssl_channel_credentials(root_certificates=read(ca), private_key=read(key),
                                        certificate_chain=read(cert))


def auth_metadata(api_key: Optional[str],
                  metadata: Optional[Sequence[tuple[str, str]]] = None) -> list[tuple[str, str]]:
    """``metadata`` plus ``("x-api-key", api_key)`` when a key is given."""
    md = list(metadata or ())
    if api_key:
        md.append(("x-api-key", api_key))
    return md


def make_channel(target: str, options: Optional[Sequence[tuple[str, int]]] = None, *,
                 credentials: Optional[grpc.ChannelCredentials] = None,
                 tls_server_name: Optional[str] = None) -> grpc.Channel:
    """A channel with the HiMo client settings (message size, keepalive): plaintext, or TLS with
    ``credentials`` (:func:`tls_credentials`). ``tls_server_name`` checks the server certificate
    against that name instead of the target's host (e.g. connecting by IP address)."""
    opts = list(options or wire.client_channel_options())
    if credentials is None:
        return grpc.insecure_channel(target, options=opts)
    if tls_server_name:
        opts.append(("grpc.ssl_target_name_override", tls_server_name))
    return grpc.secure_channel(target, credentials, options=opts)


# ------------------------------------------------------------------------------------ unary
def _options(options: Optional[Mapping[str, Any]]) -> dict[str, str]:
    """Estimator options as the proto's text map (JSON-style text for booleans)."""
    out = {}
    for k, v in (options or {}).items():
        out[str(k)] = ("true" if v else "false") if isinstance(v, bool) else str(v)
    return out


def undistort(scene: Scene, target: str, estimator: str = "", timeout: Optional[float] = 60.0, *,
              options: Optional[Mapping[str, Any]] = None, send_gt: Optional[bool] = None,
              flows: Optional[Mapping[str, Any]] = None, metadata: Optional[Sequence[tuple[str, str]]] = None,
              channel: Optional[grpc.Channel] = None, api_key: Optional[str] = None,
              credentials: Optional[grpc.ChannelCredentials] = None) -> SceneResult:
    """Undistort a whole scene with one ``Undistort`` call; equals ``undistort_scene`` on the server.

    ``options``: estimator options (``{"voxel_m": 0.5}``; checked on the server like
    ``himo undistort -O``). ``send_gt``: also send the ground-truth flow (None = only for the ``gt``
    estimator). ``flows``: frame key → another model's (N, 3) flow, sent as ``Frame.flow`` for
    estimator ``file`` (bring your own flow). ``api_key``: sent as ``x-api-key`` metadata. ``credentials``: TLS (:func:`tls_credentials`)
    for the channel made here (ignored with ``channel``).

    Raises:
        InputError: the request would exceed the 64 MiB message limit (use :func:`stream_scene`).
        grpc.RpcError: INVALID_ARGUMENT (bad frames, unknown estimator), DEADLINE_EXCEEDED,
            RESOURCE_EXHAUSTED (server busy), UNAUTHENTICATED (missing/wrong API key), UNAVAILABLE.
    """
    gt = (estimator == "gt") if send_gt is None else send_gt
    flows = flows or {}
    req = pb.UndistortRequest(frames=[wire.frame_to_proto(f, with_gt=gt, flow=flows.get(f.key)) for f in scene.frames],
                              estimator=estimator, sensor_hz=1.0 / scene.sensor_period_s,
                              sensor_period_s=scene.sensor_period_s, scene_id=scene.scene_id,
                              options=_options(options))
    size = req.ByteSize()
    if size > wire.MAX_MESSAGE_BYTES:
        raise InputError("frames", f"the request is {size / 2**20:.1f} MiB, over the "
                         f"{wire.MAX_MESSAGE_BYTES // 2**20} MiB message limit",
                         "send fewer frames per call or use stream_scene")
    own = channel is None
    ch = channel or make_channel(target, credentials=credentials)
    try:
        resp = himo_pb2_grpc.HimoStub(ch).Undistort(req, timeout=timeout,
                                                    metadata=auth_metadata(api_key, metadata))
    finally:
        if own:
            ch.close()
    frames = tuple(wire.output_from_proto(o) for o in resp.frames)
    per_frame = [o.compute_s for o in resp.frames]
    return SceneResult(scene_id=resp.scene_id, estimator=resp.estimator,
                       sensor_period_s=resp.sensor_period_s, frames=frames,
                       timings_s={"per_frame": per_frame, "total": resp.compute_s})


# ------------------------------------------------------------------------------------ stream
class _Sender:
    """Feeds the request iterator: frames when credit (and, in realtime, the clock) allows, and
    result acks as soon as the consumer took a result."""

    _END = object()

    def __init__(self, header: pb.StreamHeader) -> None:
        self.header = header
        self.out: queue.Queue = queue.Queue()
        self.cond = threading.Condition()
        self.grant = -1
        self.stopped = False

    def requests(self) -> Iterator[pb.StreamRequest]:
        yield pb.StreamRequest(header=self.header)
        while True:
            try:
                item = self.out.get(timeout=0.1)
            except queue.Empty:
                if self.stopped:
                    return
                continue
            if item is self._END:
                return  # half-close: end of input
            yield item

    def set_grant(self, until: int) -> None:
        with self.cond:
            if until > self.grant:
                self.grant = until
                self.cond.notify_all()

    def wait_credit(self, seq: int) -> bool:
        with self.cond:
            while not self.stopped and seq > self.grant:
                self.cond.wait(0.5)
            return not self.stopped

    def stop(self) -> None:
        with self.cond:
            self.stopped = True
            self.cond.notify_all()


def stream_scene(scene: Scene, target: Union[str, Sequence[str]], mode: str = "centred", realtime: bool = False,
                 session_id: Optional[str] = None, *, estimator: str = "",
                 options: Optional[Mapping[str, Any]] = None, rig: str = "",
                 last_acked_seq: int = -1, resume: Optional[bool] = None,
                 chunk_bytes: int = wire.DEFAULT_CHUNK_BYTES, crc: bool = True, speed: float = 1.0,
                 max_reconnects: int = 5, reconnect_delay_s: float = 0.2,
                 connect_timeout_s: float = 10.0, send_gt: Optional[bool] = None,
                 flows: Optional[Mapping[str, Any]] = None,
                 metadata: Optional[Sequence[tuple[str, str]]] = None, api_key: Optional[str] = None,
                 credentials: Optional[grpc.ChannelCredentials] = None,
                 tls_server_name: Optional[str] = None) -> Iterator[StreamedFrame]:
    """Stream ``scene`` frame by frame and yield every result once, in order.

    Args:
        scene: frames in time order; frame i is sent with seq i.
        target: ``host:port``, or several: reconnects go to the next one in turn (replicas that
            share their sessions through Redis resume the stream; docs/grpc.md).
        mode: ``"centred"`` (result t after frame t+1 arrived; window t−1, t, t+1) or ``"causal"``
            (result t immediately; window t−1, t).
        realtime: send frame i when it is due, ``(ts_i − ts_0) / speed`` after the start (a
            vehicle replay); otherwise as fast as credit allows.
        session_id: reuse to resume an earlier session (with ``resume=True`` and
            ``last_acked_seq``); default a new UUID.
        estimator: empty = the server's default.
        options: estimator options (checked on the server like ``himo undistort -O``).
        last_acked_seq: the last result the caller already holds (resume only).
        resume: None = ``last_acked_seq >= 0``; True continues an existing session.
        chunk_bytes / crc: chunk size of serialized frames and their crc32 check.
        max_reconnects: reconnect-and-resume attempts after UNAVAILABLE before giving up.
        send_gt: also send the ground-truth flow (None = only for the ``gt`` estimator).
        flows: frame key → another model's (N, 3) flow (``Frame.flow``) for estimator ``file``.
        api_key: sent as ``x-api-key`` metadata on every (re)connect.
        credentials / tls_server_name: TLS, see :func:`make_channel` / :func:`tls_credentials`.
    Raises:
        grpc.RpcError: a non-retryable status (INVALID_ARGUMENT, RESOURCE_EXHAUSTED, NOT_FOUND,
            UNAUTHENTICATED, ...), or UNAVAILABLE after ``max_reconnects`` reconnects (also
            when the server cannot be reached, e.g. a TLS handshake failure).
        ProtocolError: the server sent a duplicate or skipped a result.
    """
    if mode not in _MODES:
        raise ValueError(f"mode must be 'centred' or 'causal', not {mode!r}")
    sid = session_id or uuid.uuid4().hex
    targets = [target] if isinstance(target, str) else list(target)
    if not targets:
        raise ValueError("target: give at least one host:port")
    gt = (estimator == "gt") if send_gt is None else send_gt
    state = {"last": int(last_acked_seq), "confirmed": bool(last_acked_seq >= 0 if resume is None else resume)}
    n = len(scene.frames)
    payloads: dict[int, bytes] = {}
    first_send: dict[int, float] = {}
    ts0 = scene.frames[0].timestamp_ns
    t_start = time.perf_counter()

    def due(seq: int) -> float:
        return t_start + (scene.frames[seq].timestamp_ns - ts0) * 1e-9 / max(speed, 1e-9)

    def payload(seq: int) -> bytes:
        if seq not in payloads:
            payloads[seq] = wire.frame_to_proto(scene.frames[seq], with_gt=gt,
                                                flow=(flows or {}).get(scene.frames[seq].key)).SerializeToString()
            for old in [s for s in payloads if s < seq - 8]:
                del payloads[old]
        return payloads[seq]

    attempt = 0
    while True:
        header = pb.StreamHeader(
            session_id=sid, rig=rig or str(scene.attrs.get("rig", "")),
            sensor_hz=1.0 / scene.sensor_period_s, sensor_period_s=scene.sensor_period_s,
            estimator=estimator, options=_options(options), encoding=pb.ENCODING_RAW_LE, mode=_MODES[mode],
            resume=state["confirmed"], last_acked_seq=state["last"] if state["confirmed"] else -1)
        sender = _Sender(header)
        here = targets[attempt % len(targets)]
        channel = make_channel(here, credentials=credentials, tls_server_name=tls_server_name)
        call = None
        thread = None
        got_end = False
        try:
            try:
                grpc.channel_ready_future(channel).result(timeout=connect_timeout_s)
            except grpc.FutureTimeoutError:
                raise _Unavailable(f"cannot connect to {here} within {connect_timeout_s} s") from None
            md = auth_metadata(api_key, [*(metadata or ()), ("x-himo-session", sid)])  # session: for affine LBs
            call = himo_pb2_grpc.HimoStub(channel).StreamUndistort(sender.requests(), metadata=md)

            def send_frames(start: int) -> None:
                for seq in range(start, n):
                    if not sender.wait_credit(seq):
                        return
                    if realtime:
                        delay = due(seq) - time.perf_counter()
                        if delay > 0:
                            time.sleep(delay)
                    for chunk in wire.chunk_frame(seq, payload(seq), chunk_bytes, crc=crc):
                        sender.out.put(pb.StreamRequest(chunk=chunk))
                    first_send.setdefault(seq, time.perf_counter())
                sender.out.put(pb.StreamRequest(end=pb.EndOfInput()))
                sender.out.put(_Sender._END)

            for resp in call:
                kind = resp.WhichOneof("msg")
                if kind == "credit":
                    c = resp.credit
                    sender.set_grant(c.credit_until_seq)
                    state["estimator"] = c.estimator or state.get("estimator", "")
                    if thread is None:
                        state["confirmed"] = True
                        thread = threading.Thread(target=send_frames, args=(c.next_expected_seq,),
                                                  name=f"himo-send-{sid[:8]}", daemon=True)
                        thread.start()
                elif kind == "result":
                    r = resp.result
                    if r.seq != state["last"] + 1:
                        raise ProtocolError(f"result seq {r.seq} after {state['last']} "
                                            f"({'duplicate' if r.seq <= state['last'] else 'gap'})")
                    now = time.perf_counter()
                    t_sent = first_send.get(r.seq)
                    item = StreamedFrame(
                        seq=r.seq, result=wire.output_from_proto(r.frame), timestamp_ns=r.frame.timestamp_ns,
                        latency_s=(now - t_sent) if t_sent is not None else float("nan"),
                        capture_latency_s=(now - due(r.seq)) if realtime else float("nan"),
                        compute_s=r.timings.compute_s, queue_s=r.timings.queue_s,
                        server_s=r.timings.server_s, prev_seq=r.prev_seq, next_seq=r.next_seq,
                        attempt=attempt, estimator=state.get("estimator", ""))
                    state["last"] = r.seq
                    first_send.pop(r.seq - 1, None)
                    yield item
                    sender.out.put(pb.StreamRequest(ack=pb.ResultAck(seq=r.seq)))
                elif kind == "end":
                    if state["last"] != n - 1:
                        raise ProtocolError(f"end of stream after result {state['last']} of {n}")
                    got_end = True  # keep reading: the call then completes with status OK
            if not got_end:
                raise ProtocolError("the stream ended without EndOfStream")
            call = None  # completed normally: nothing to cancel
            return
        except grpc.RpcError as exc:
            code = exc.code()
            if code == grpc.StatusCode.ALREADY_EXISTS and not state["confirmed"] and attempt > 0:
                state["confirmed"] = True  # our header did arrive before the connection broke
            elif code not in RETRYABLE or attempt >= max_reconnects:
                raise
            attempt += 1
            detail = exc.details()
            log.warning("stream %s: %s (%s); reconnect %d/%d to %s after result %d", sid, code.name,
                        detail, attempt, max_reconnects, targets[attempt % len(targets)], state["last"])
            time.sleep(reconnect_delay_s * min(2 ** (attempt - 1), 16))
        finally:
            # cancel first: a request iterator that simply ended would half-close the stream,
            # which the server takes as "no more frames" (end of the session's input)
            if call is not None:
                call.cancel()
            sender.stop()
            channel.close()


class _Unavailable(grpc.RpcError):
    """The server could not be reached (raised like the RpcError gRPC would give)."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self._message = message

    def code(self) -> grpc.StatusCode:
        return grpc.StatusCode.UNAVAILABLE

    def details(self) -> str:
        return self._message
