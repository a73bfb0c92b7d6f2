"""BlobResponse: a large result goes out in slices, with the same headers and bytes as a Response."""

from __future__ import annotations

import asyncio
import os

import pytest
from fastapi.responses import Response

from services.api.responses import SLICE_BYTES, BlobResponse


def _sent(resp, method: str = "GET") -> list[dict]:
    msgs: list[dict] = []

    async def receive():  # pragma: no cover - a response never reads
        return {"type": "http.disconnect"}

    async def send(msg):
        msgs.append(msg)

    asyncio.run(resp({"type": "http", "method": method}, receive, send))
    return msgs


@pytest.mark.parametrize("size", [0, 10, SLICE_BYTES, SLICE_BYTES + 1, 3 * SLICE_BYTES + 12345])
def test_the_slices_join_to_the_body_with_the_headers_of_a_response(size):
    body = os.urandom(size)
    msgs = _sent(BlobResponse(body, media_type="application/x-hdf5", headers={"X-A": "1"}))
    plain = _sent(Response(body, media_type="application/x-hdf5", headers={"X-A": "1"}))
    assert msgs[0] == plain[0]  # status and headers (Content-Length included) as a Response sends them
    assert (b"content-length", str(size).encode()) in msgs[0]["headers"]
    parts = msgs[1:]
    assert all(p["type"] == "http.response.body" for p in parts)
    assert all(isinstance(p["body"], bytes) for p in parts)  # bytes, as the ASGI spec has them
    assert b"".join(p["body"] for p in parts) == body
    assert [bool(p.get("more_body")) for p in parts] == [True] * (len(parts) - 1) + [False]
    assert all(len(p["body"]) <= SLICE_BYTES for p in parts)
    assert len(parts) == max(1, -(-size // SLICE_BYTES))


def test_head_sends_one_message_as_a_response_does():
    body = os.urandom(2 * SLICE_BYTES + 1)
    assert len(_sent(BlobResponse(body), "HEAD")) == 2
