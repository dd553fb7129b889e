"""HTTP status <-> gRPC status code names: the one table of both transports and the SDK.

The error classes (``lcd.errors``) carry one pair each; this table
also covers statuses raised by the web framework itself (404 route, 405 method, ...).
It lives here, not in the server, because the SDK (which cannot import the server)
maps the same way. Code names are ``grpc.StatusCode`` member names, mapped as in
``google/rpc/code.proto``; no grpc import is needed.
"""

from __future__ import annotations

GRPC_TO_HTTP = {
    "OK": 200,
    "INVALID_ARGUMENT": 400,
    "NOT_FOUND": 404,
    "RESOURCE_EXHAUSTED": 413,
    "UNAVAILABLE": 503,
    "DEADLINE_EXCEEDED": 504,
    "INTERNAL": 500,
    "UNKNOWN": 500,
    "CANCELLED": 499,
    "UNIMPLEMENTED": 501,
    "FAILED_PRECONDITION": 400,
    "OUT_OF_RANGE": 400,
    "ALREADY_EXISTS": 409,
    "PERMISSION_DENIED": 403,
    "UNAUTHENTICATED": 401,
    "ABORTED": 409,
    "DATA_LOSS": 500,
}
HTTP_TO_GRPC = {
    400: "INVALID_ARGUMENT",
    401: "UNAUTHENTICATED",
    403: "PERMISSION_DENIED",
    404: "NOT_FOUND",
    405: "UNIMPLEMENTED",
    409: "ALREADY_EXISTS",
    413: "RESOURCE_EXHAUSTED",
    415: "INVALID_ARGUMENT",
    422: "INVALID_ARGUMENT",
    429: "RESOURCE_EXHAUSTED",
    499: "CANCELLED",
    500: "INTERNAL",
    501: "UNIMPLEMENTED",
    503: "UNAVAILABLE",
    504: "DEADLINE_EXCEEDED",
}


def grpc_code_for_status(status: int) -> str:
    """gRPC code name for an HTTP status, as the server maps it (``UNKNOWN`` when there is no clear one)."""
    if status in HTTP_TO_GRPC:
        return HTTP_TO_GRPC[status]
    return "INVALID_ARGUMENT" if 400 <= status < 500 else "UNKNOWN"
