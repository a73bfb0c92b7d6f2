"""HTTP/1.1 protocol for uvicorn with limits against slow and oversized clients.

uvicorn's default parser (httptools) has no limit on header size, and neither parser has a
deadline for a request's headers: a client that dribbles one header byte every few seconds
(slowloris) holds its connection forever, and 300 of them were held in a review. This protocol
(h11, which bounds header bytes by ``h11_max_incomplete_event_size``) adds two deadlines:

* **headers**: a connection has ``header_timeout_s`` from its start (or from the end of the
  previous response on a kept-alive connection) to send a complete request line and headers;
* **body**: while a body is being received, at most ``header_timeout_s`` may pass between two
  reads of data.

On expiry the connection is closed (the request, if one started, sees ``http.disconnect``). No
thread or worker is held by a slow client: uvicorn serves connections on the event loop.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Optional

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

__all__ = ["GuardedH11Protocol", "guarded_protocol", "MAX_HEADER_BYTES"]

log = logging.getLogger("himo.api")

#: the largest request line + headers accepted (h11 answers 400 above it)
MAX_HEADER_BYTES = 64 << 10


class GuardedH11Protocol(H11Protocol):
    header_timeout_s: float = 15.0

    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._himo_timer: Optional[asyncio.TimerHandle] = None
        self._arm()

    def _arm(self) -> None:
        self._disarm()
        self._himo_timer = self.loop.call_later(self.header_timeout_s, self._expired)

    def _disarm(self) -> None:
        t = getattr(self, "_himo_timer", None)
        if t is not None:
            t.cancel()
            self._himo_timer = None

    def _expired(self) -> None:
        self._himo_timer = None
        state = self.conn.their_state
        if state in (h11.IDLE, h11.SEND_BODY) and not self.transport.is_closing():
            log.info("closing a slow client connection (%s) after %.0f s", 
                     "headers" if state is h11.IDLE else "body", self.header_timeout_s)
            self.transport.close()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        state = self.conn.their_state
        if state is h11.SEND_BODY:
            self._arm()  # body data keeps coming: a fresh inter-read deadline
        elif state is not h11.IDLE:
            self._disarm()  # headers (and body) complete

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm()  # a kept-alive connection must send its next headers in time

    def connection_lost(self, exc) -> None:
        self._disarm()
        super().connection_lost(exc)


def guarded_protocol(header_timeout_s: float) -> type:
    """A protocol class with ``header_timeout_s`` (uvicorn takes the class as ``http=``)."""
    return type("HimoH11Protocol", (GuardedH11Protocol,), {"header_timeout_s": float(header_timeout_s)})
