"""Errors with their HTTP status and gRPC code: one table, used by the domain code and both transports.

Each class carries its HTTP status and its gRPC status code *name* (a
``grpc.StatusCode`` member name, mapped as in ``google/rpc/code.proto``), so REST
and gRPC translate the same exception and this module needs no grpc import.
Domain code (``lcd.checks`` and the pipelines) raises :class:`InvalidInput`, a
``ValueError``, so numpy callers can catch it as one and the service passes it on
unchanged.

=================  ====  ===================  ==================================
class              HTTP  gRPC                 when
=================  ====  ===================  ==================================
InvalidInput       400   INVALID_ARGUMENT     bad shape, dtype, value, encoding
NotFound           404   NOT_FOUND            unknown submap id
TooLarge           413   RESOURCE_EXHAUSTED   body or request over a limit
Unauthenticated    401   UNAUTHENTICATED      no or wrong API key
PermissionDenied   403   PERMISSION_DENIED    a read key on a write (submap add, delete)
Unavailable        503   UNAVAILABLE          queue full, not ready, draining
DeadlineExceeded   504   DEADLINE_EXCEEDED    deadline passed before the result
Cancelled          499   CANCELLED            the caller went away
Internal           500   INTERNAL             a bug or a failed inference
=================  ====  ===================  ==================================
"""

from __future__ import annotations

# the HTTP <-> gRPC table for statuses the web framework raises itself (404 route, 405 method, ...)
from lcd.status import HTTP_TO_GRPC, grpc_code_for_status  # noqa: F401  (re-exported)


class ServiceError(Exception):
    """Base class: ``http_status``, ``grpc_code`` (StatusCode name) and ``message``."""

    http_status = 500
    grpc_code = "INTERNAL"

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message

    def to_dict(self) -> dict:
        """The REST error body: ``{"error": {"code": grpc_code, "message": message}}``."""
        return {"error": {"code": self.grpc_code, "message": self.message}}


class InvalidInput(ServiceError, ValueError):
    http_status = 400
    grpc_code = "INVALID_ARGUMENT"


class NotFound(ServiceError, KeyError):
    http_status = 404
    grpc_code = "NOT_FOUND"

    def __str__(self) -> str:  # KeyError would repr() the message
        return self.message


class TooLarge(ServiceError):
    http_status = 413
    grpc_code = "RESOURCE_EXHAUSTED"


class Unavailable(ServiceError):
    """Retry later; ``retry_after`` seconds is a hint (REST ``Retry-After``)."""

    http_status = 503
    grpc_code = "UNAVAILABLE"

    def __init__(self, message: str, retry_after: float = 1.0):
        super().__init__(message)
        self.retry_after = retry_after


class Unauthenticated(ServiceError):
    http_status = 401
    grpc_code = "UNAUTHENTICATED"


class PermissionDenied(ServiceError):
    """The key is valid but its role may not make this call (a ``read`` key on a submap write)."""

    http_status = 403
    grpc_code = "PERMISSION_DENIED"


class DeadlineExceeded(ServiceError):
    """Not a ``TimeoutError``: code that catches timeouts must not re-catch (and re-count) this one."""

    http_status = 504
    grpc_code = "DEADLINE_EXCEEDED"


class Cancelled(ServiceError):
    """The caller cancelled or disconnected; its unstarted work is dropped."""

    http_status = 499
    grpc_code = "CANCELLED"


class Internal(ServiceError):
    http_status = 500
    grpc_code = "INTERNAL"


ERRORS: tuple[type[ServiceError], ...] = (InvalidInput, NotFound, TooLarge, Unauthenticated, Unavailable, DeadlineExceeded, Cancelled, Internal)
