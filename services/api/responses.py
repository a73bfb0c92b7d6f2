"""A large body sent in slices: :class:`BlobResponse`.

Why: a result file is 20–60 MB. Handed to the server as one ``http.response.body`` message,
asyncio's socket transport sends what the socket takes at once, then copies the rest twice
(``data[n:]`` and its write buffer, each a fresh 50 MB allocation: page faults on top of the
copy). Measured on this machine with py-spy: ~0.1 s of every 52 MB response (issue 11). Sent as
1 MiB slices with ``more_body``, each slice is copied while it is hot in the cache, and the server's flow control (it waits for the socket to drain above its high-water mark)
keeps the transport's buffer small. ``Content-Length`` is set as for any ``Response``: clients
see the same headers and bytes.
"""

from __future__ import annotations

from fastapi.responses import Response

__all__ = ["BlobResponse", "SLICE_BYTES"]

#: bytes per ``http.response.body`` message
SLICE_BYTES = 1 << 20


class BlobResponse(Response):
    """A :class:`~starlette.responses.Response` whose body goes out in :data:`SLICE_BYTES` slices."""

    async def __call__(self, scope, receive, send) -> None:
        body = self.body
        if len(body) <= SLICE_BYTES or scope.get("method") == "HEAD":
            return await super().__call__(scope, receive, send)
        await send({"type": "http.response.start", "status": self.status_code, "headers": self.raw_headers})
        view = memoryview(body)
        n = len(view)
        for start in range(0, n, SLICE_BYTES):
            end = min(start + SLICE_BYTES, n)
            # bytes, as the ASGI spec has it (a slice of 1 MiB: copied while hot in the cache)
            await send({"type": "http.response.body", "body": bytes(view[start:end]), "more_body": end < n})
        if self.background is not None:
            await self.background()
