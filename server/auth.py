"""Optional API keys: a bearer token on REST, the ``authorization`` metadata on gRPC.

``LCD_API_KEYS`` (comma-separated) and / or ``LCD_API_KEYS_FILE`` (one key a line, ``#``
comments) turn authentication on; with neither, every call is open (the default, for a
service on loopback). A call without a valid key gets 401 / UNAUTHENTICATED; keys are
compared in constant time (``hmac.compare_digest`` against every key) and never logged.
Liveness and readiness stay open (``/healthz``, ``/readyz``, ``/v2/health/*``, gRPC
``grpc.health.v1.Health``), so orchestrators can probe without a key.
"""

from __future__ import annotations

import hmac
from pathlib import Path
from typing import Iterable

import grpc

from lcd.errors import Unauthenticated

from .http_errors import error_bytes

OPEN_PATHS = ("/healthz", "/readyz", "/v2/health/live", "/v2/health/ready")
OPEN_GRPC_PREFIXES = ("/grpc.health.v1.Health/", "/inference.GRPCInferenceService/ServerLive", "/inference.GRPCInferenceService/ServerReady")


class Keys:
    """The accepted keys (empty: authentication is off)."""

    def __init__(self, keys: Iterable[str] = ()):
        self._keys = tuple(k.encode() for k in keys if k)

    @classmethod
    def from_settings(cls, inline: str, path: Path | None) -> "Keys":
        keys = [k.strip() for k in inline.split(",")] if inline else []
        if path is not None:
            keys += [line.strip() for line in Path(path).read_text().splitlines() if line.strip() and not line.lstrip().startswith("#")]
        return cls(keys)

    @property
    def enabled(self) -> bool:
        return bool(self._keys)

    def accepts(self, token: str | None) -> bool:
        """Whether ``token`` is one of the keys; every key is compared, so the time does not tell which one matched."""
        if not self._keys:
            return True
        given = (token or "").encode()
        ok = False
        for key in self._keys:
            ok |= hmac.compare_digest(given, key)
        return ok

    @staticmethod
    def bearer(header: str | None) -> str | None:
        """The token of an ``Authorization: Bearer <token>`` value."""
        if not header:
            return None
        scheme, _, token = header.partition(" ")
        return token.strip() if scheme.lower() == "bearer" else None


class RestAuth:
    """ASGI middleware: 401 with the error body unless the request carries a valid key (or its path is open)."""

    def __init__(self, app, keys: Keys, metrics=None, open_paths: tuple[str, ...] = (), open_prefixes: tuple[str, ...] = ()):
        self.app, self.keys, self.metrics = app, keys, metrics
        self.open_paths = frozenset(OPEN_PATHS + tuple(open_paths))
        self.open_prefixes = tuple(open_prefixes)

    async def __call__(self, scope, receive, send):
        path = scope.get("path", "")
        if scope["type"] != "http" or not self.keys.enabled or path in self.open_paths or (self.open_prefixes and path.startswith(self.open_prefixes)):
            return await self.app(scope, receive, send)
        header = next((v.decode("latin-1") for k, v in scope.get("headers", ()) if k == b"authorization"), None)
        if self.keys.accepts(Keys.bearer(header)):
            return await self.app(scope, receive, send)
        err = Unauthenticated("a valid API key is required: send 'Authorization: Bearer <key>'")
        body = error_bytes(err, scope.get("path", ""))
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), (b"www-authenticate", b"Bearer")]
        await send({"type": "http.response.start", "status": 401, "headers": headers})
        await send({"type": "http.response.body", "body": body})


class GrpcAuth(grpc.aio.ServerInterceptor):
    """UNAUTHENTICATED for a call without a valid ``authorization: Bearer <key>`` (health stays open)."""

    def __init__(self, keys: Keys):
        self.keys = keys

    async def intercept_service(self, continuation, details):
        handler = await continuation(details)
        if handler is None or not self.keys.enabled or details.method.startswith(OPEN_GRPC_PREFIXES):
            return handler
        metadata = dict(details.invocation_metadata or ())
        if self.keys.accepts(Keys.bearer(metadata.get("authorization"))):
            return handler
        message = "a valid API key is required: send the metadata 'authorization: Bearer <key>'"

        async def deny(request, context):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

        async def deny_stream(request_iterator, context):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)
            yield  # pragma: no cover - abort raises

        make = {
            (False, False): grpc.unary_unary_rpc_method_handler,
            (True, False): grpc.stream_unary_rpc_method_handler,
            (False, True): grpc.unary_stream_rpc_method_handler,
            (True, True): grpc.stream_stream_rpc_method_handler,
        }[(handler.request_streaming, handler.response_streaming)]
        fn = deny_stream if handler.response_streaming else deny
        return make(fn, request_deserializer=handler.request_deserializer, response_serializer=handler.response_serializer)
