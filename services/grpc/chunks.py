"""Reassembly of a stream's chunked frames (``StreamRequest.chunk``) into library frames.

* :class:`BufferBudget` — the server-wide budget of bytes held in partially received frames
  (``Limits.max_buffered_bytes``, all streams together); a chunk that would go over it ends its
  stream with RESOURCE_EXHAUSTED.
* :class:`FrameAssembler` — one stream's frame in progress: :meth:`FrameAssembler.add` takes the
  chunks in order and returns ``(last chunk, payload)`` when a frame is complete;
  :meth:`FrameAssembler.check_between_frames` refuses an end of input inside a frame.
* :func:`decode_frame` — a complete payload (length, CRC-32, ``himo.v1.Frame``) as a validated
  :class:`~himo_lib.types.Frame`.

Every protocol error raises :class:`~.errors.Abort` with the status and message of docs/grpc.md.
"""

from __future__ import annotations

import logging
import zlib
from typing import Callable, Optional, Protocol

import grpc
from google.protobuf.message import DecodeError

from himo_lib.errors import HimoError
from himo_lib.types import Frame

from . import wire
from .errors import Abort, input_abort
from .wire import pb

__all__ = ["BufferBudget", "FrameAssembler", "check_first_chunk", "decode_frame", "decode_frame_bytes"]

log = logging.getLogger("himo.grpc")


class Holder(Protocol):
    """Whoever holds partial-frame bytes (a stream's attachment): ``buffered`` counts them."""

    buffered: int


class BufferBudget:
    """Bytes held in partially received frames, all streams together, against ``limit``.

    Only touched on the event loop, so no lock. Each holder's share is in ``holder.buffered`` so
    that whoever ends a stream can give its bytes back (:meth:`release`, idempotent)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.used = 0

    def reserve(self, holder: Holder, c: pb.FrameChunk) -> None:
        """Count a chunk's bytes against the server-wide budget of partial frames, or refuse it."""
        n = len(c.data)
        limit = self.limit
        if self.used + n > limit:
            log.warning("refusing a chunk of frame seq=%d (%d bytes): %d of %d bytes already buffered "
                        "in partial frames", c.seq, n, self.used, limit)
            raise Abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                        f"server busy: partially received frames of all streams already hold "
                        f"{self.used} bytes and this chunk of frame seq={c.seq} ({n} bytes) "
                        f"would exceed the server's buffer budget of {limit} bytes "
                        f"(max_buffered_bytes); retry later with backoff or send smaller frames")
        self.used += n
        holder.buffered += n

    def release(self, holder: Holder) -> None:
        """Give back a holder's partial-frame bytes (frame complete, stream ended). Idempotent."""
        self.used -= holder.buffered
        holder.buffered = 0


def check_first_chunk(c: pb.FrameChunk, max_frame_bytes: int) -> None:
    """The frame-level fields of a frame's first chunk: a chunk count, a size within the limit."""
    if c.chunk_count < 1:
        raise Abort(grpc.StatusCode.INVALID_ARGUMENT, "chunk.chunk_count: must be >= 1")
    if c.total_bytes > max_frame_bytes:
        raise Abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                    f"chunk.total_bytes: frame of {c.total_bytes} bytes is over the limit "
                    f"({max_frame_bytes})")


class FrameAssembler:
    """One stream's frame in progress (one frame at a time, chunks in order).

    Args:
        budget: the server-wide budget every chunk's bytes are counted against.
        holder: the stream's share of the budget (released when a frame completes).
        max_frame_bytes: largest ``total_bytes`` a frame may announce.
        admit: called with a frame's ``seq`` at its first chunk, before anything else is
            checked or buffered; raises :class:`Abort` when the frame may not start (sequence,
            credit, closed input).
    """

    def __init__(self, budget: BufferBudget, holder: Holder, max_frame_bytes: int,
                 admit: Callable[[int], None]) -> None:
        self._budget = budget
        self._holder = holder
        self._max_frame_bytes = max_frame_bytes
        self._admit = admit
        self._buf: Optional[bytearray] = None
        self._cur: Optional[pb.FrameChunk] = None

    @property
    def in_progress(self) -> bool:
        return self._buf is not None

    def add(self, c: pb.FrameChunk) -> Optional[tuple[pb.FrameChunk, bytes]]:
        """Take the next chunk; ``(last chunk, payload)`` when it completes its frame, else None."""
        buf, cur = self._buf, self._cur
        if c.chunk_index == 0:
            if buf is not None:
                raise Abort(grpc.StatusCode.INVALID_ARGUMENT,
                            f"chunk.chunk_index: frame seq={cur.seq} ended after "
                            f"{cur.chunk_index + 1} of {cur.chunk_count} chunks")
            self._admit(c.seq)
            check_first_chunk(c, self._max_frame_bytes)
            self._budget.reserve(self._holder, c)
            buf, cur = bytearray(c.data), c
        else:
            if buf is None or c.seq != cur.seq or c.chunk_index != cur.chunk_index + 1 \
                    or c.chunk_count != cur.chunk_count or c.total_bytes != cur.total_bytes:
                where = "no frame in progress" if buf is None else (
                    f"expected seq={cur.seq} chunk {cur.chunk_index + 1}/{cur.chunk_count} "
                    f"total_bytes={cur.total_bytes}")
                raise Abort(grpc.StatusCode.INVALID_ARGUMENT,
                            f"chunk: got seq={c.seq} chunk {c.chunk_index}/{c.chunk_count} "
                            f"total_bytes={c.total_bytes}; {where}")
            if len(buf) + len(c.data) > cur.total_bytes:
                raise Abort(grpc.StatusCode.INVALID_ARGUMENT,
                            f"chunk.total_bytes: frame seq={c.seq} has more than the announced "
                            f"{cur.total_bytes} bytes")
            self._budget.reserve(self._holder, c)
            buf += c.data
            cur = c
        self._buf, self._cur = buf, cur
        if len(buf) > cur.total_bytes:
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT,
                        f"chunk.total_bytes: frame seq={c.seq} has more than the announced "
                        f"{cur.total_bytes} bytes")
        if cur.chunk_index + 1 == cur.chunk_count:
            payload, self._buf = bytes(buf), None
            self._budget.release(self._holder)
            return cur, payload
        return None

    def check_between_frames(self, where: str) -> None:
        """Refuse an end of input inside a frame; ``where`` starts the message (e.g. ``"end: sent
        inside"``), which goes on with the frame and how many of its chunks arrived."""
        if self._buf is not None:
            cur = self._cur
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT,
                        f"{where} frame seq={cur.seq} ({cur.chunk_index + 1} of {cur.chunk_count} chunks)")


def decode_frame(c: pb.FrameChunk, payload: bytes):
    """A complete frame's payload (``c`` its last chunk) checked against the announced length and
    CRC-32, parsed as ``himo.v1.Frame`` and validated as a library frame."""
    if len(payload) != c.total_bytes:
        raise Abort(grpc.StatusCode.INVALID_ARGUMENT,
                    f"chunk.total_bytes: frame seq={c.seq} has {len(payload)} bytes, "
                    f"total_bytes says {c.total_bytes}")
    if c.has_crc32 and (zlib.crc32(payload) & 0xFFFFFFFF) != c.crc32:
        raise Abort(grpc.StatusCode.DATA_LOSS, f"chunk.crc32: frame seq={c.seq} fails its checksum")
    return decode_frame_bytes(c.seq, payload)


def decode_frame_bytes(seq: int, payload: bytes):
    """``(Frame, flow or None)`` of a serialized ``himo.v1.Frame`` (a stream frame, or one kept in
    the session store), validated as a library frame."""
    try:
        msg = pb.Frame.FromString(payload)
    except DecodeError as exc:
        raise Abort(grpc.StatusCode.INVALID_ARGUMENT,
                    f"chunk.data: frame seq={seq} is not a serialized himo.v1.Frame ({exc})") from None
    try:
        frame = wire.frame_from_proto(msg, prefix=f"frame[seq={seq}].")
        return frame, wire.flow_from_proto(msg, frame.num_points, prefix=f"frame[seq={seq}].")
    except HimoError as exc:
        raise input_abort(exc) from None
