"""The gRPC server's security: :class:`ApiKeyInterceptor` (the API-key check of every RPC, the
REST scheme; health and, when enabled, reflection exempt) and :func:`server_credentials` (TLS or
mutual TLS from PEM files named by the HIMO_GRPC_TLS_* settings; plaintext when none is set)."""

from __future__ import annotations

import hashlib
import hmac
import logging
from typing import Optional

import grpc
from grpc_reflection.v1alpha import reflection as _reflection

from himo_lib.errors import ConfigError

__all__ = ["ApiKeyInterceptor", "server_credentials"]

log = logging.getLogger("himo.grpc")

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
