"""How the gRPC server ends an RPC with a status: :class:`Abort` (raised anywhere below a handler,
turned into ``context.abort(code, message)`` by the handler) and :func:`input_abort`, the
translation of the library's :class:`~himo_lib.errors.HimoError` (bad input) to
INVALID_ARGUMENT with the library's message."""

from __future__ import annotations

import grpc

from himo_lib.errors import HimoError

__all__ = ["Abort", "input_abort"]


class Abort(Exception):
    """End the RPC with this status (raised anywhere, turned into context.abort in the handler)."""

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


def input_abort(exc: HimoError) -> Abort:
    """A library input error as INVALID_ARGUMENT, its message unchanged."""
    return Abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
