"""What every gRPC servicer of the service shares: deadlines, error translation, parsers that never raise.

Used by ``lcd.v1.LCD`` (:mod:`lcd.server.grpc_api`) and the Open Inference Protocol's
``inference.GRPCInferenceService`` (:mod:`lcd.server.oip.grpc_api`), so neither imports the other.

- :func:`deadline`: the call's gRPC deadline as the service's absolute ``time.monotonic()`` one;
- :func:`unary`: a handler wrapper: :class:`~lcd.errors.ServiceError` -> abort with its code (the one
  table of ``lcd/errors.py``), anything else -> INTERNAL with the details in the log; the call counted
  through ``self._count(method, code)`` and tracked in flight (``self.service.track()``);
- :func:`safe_parser`, :func:`checked`, :func:`streaming`: a request that is not a valid protobuf message
  becomes INVALID_ARGUMENT naming its type, never INTERNAL.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import time
from typing import Any, AsyncIterator, Callable

import grpc

from lcd.errors import Internal, InvalidInput, ServiceError

log = logging.getLogger("lcd.server")


def deadline(context: grpc.aio.ServicerContext) -> float | None:
    """The client's deadline as an absolute ``time.monotonic()`` value (None: the server default)."""
    remaining = context.time_remaining()
    return None if remaining is None else time.monotonic() + remaining


async def abort(context: grpc.aio.ServicerContext, err: ServiceError) -> None:
    trailing = ()
    retry_after = getattr(err, "retry_after", None)
    if retry_after is not None:
        trailing = (("retry-after", str(retry_after)),)
    await context.abort(getattr(grpc.StatusCode, err.grpc_code), err.message, trailing_metadata=trailing)


def translate_error(exc: Exception) -> ServiceError:
    if isinstance(exc, ServiceError):
        return exc
    log.exception("unhandled error in a gRPC call", exc_info=exc)
    return Internal(f"internal error: {type(exc).__name__}")  # as REST: details go to the log, not the client


def unary(method: Callable) -> Callable:
    """Wrap a unary handler: ServiceError -> abort with its code; count the call."""

    audited = method.__name__ in ("AddSubmap", "DeleteSubmap", "DeleteSite")  # the audit trail of submap writes (lcd.server.auth)

    @functools.wraps(method)
    async def handler(self: Any, request: Any, context: grpc.aio.ServicerContext) -> Any:
        code = "OK"
        try:
            with self.service.track():
                return await method(self, request, context)
        except asyncio.CancelledError:  # the client went away: the awaited batcher request is dropped
            code = "CANCELLED"
            raise
        except Exception as exc:  # noqa: BLE001 - every failure becomes a status
            if is_abort(exc):
                raise
            err = translate_error(exc)
            code = err.grpc_code
            await abort(context, err)
        finally:
            self._count(method.__name__, code)
            if audited:
                from .auth import audit, grpc_caller

                audit("grpc", f"/lcd.v1.LCD/{method.__name__}", getattr(request, "id", None) or None, grpc_caller(context), context.peer(), code,
                      getattr(request, "site", None) or "default")  # fmt: skip
                self.service.metrics.submap_writes.labels(f"/lcd.v1.LCD/{method.__name__}", code).inc()

    return handler


def is_abort(exc: BaseException) -> bool:
    return isinstance(exc, grpc.aio.AbortError)  # raised by context.abort() itself


class Malformed:
    """What a request that is not a valid protobuf message decodes to (the handler then says so)."""

    def __init__(self, kind: str, error: Exception):
        self.message = f"the request is not a valid {kind} message ({type(error).__name__}: {error})"


def safe_parser(cls):
    def parse(data: bytes):
        try:
            return cls.FromString(data)
        except Exception as exc:  # noqa: BLE001 - DecodeError, RuntimeWarning on deep nesting, ...
            return Malformed(cls.DESCRIPTOR.full_name, exc)

    return parse


def checked(handler: Callable) -> Callable:
    """A unary handler that answers a Malformed request with INVALID_ARGUMENT."""

    @functools.wraps(handler)
    async def run(request, context):
        if isinstance(request, Malformed):
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.message)
        return await handler(request, context)

    return run


async def parsed(request_iterator) -> AsyncIterator:
    async for request in request_iterator:
        if isinstance(request, Malformed):
            raise InvalidInput(request.message)  # the stream reports it in order, naming the chunk
        yield request


def streaming(handler: Callable) -> Callable:
    @functools.wraps(handler)
    async def run(request_iterator, context):
        async for reply in handler(parsed(request_iterator), context):
            yield reply

    return run
