"""The one exception type of the SDK, raised by the HTTP and the gRPC clients alike."""

from __future__ import annotations

# The server's error table (lcd.server.errors), seen from the client: gRPC status code
# name <-> HTTP status. The SDK cannot import the server, so tests check this copy
# against the server's table.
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


class LCDError(Exception):
    """A failed call: the server's (or the transport's) status and message.

    Attributes:
        status: HTTP status (gRPC errors carry the status REST would give, e.g. 503).
        code: gRPC status code name (HTTP errors carry the code gRPC would give, e.g. "UNAVAILABLE").
        message: the server's message, saying what was wrong.
        retry_after: seconds the server asked to wait (503 / UNAVAILABLE), or None.
    """

    def __init__(self, status: int, code: str, message: str, retry_after: float | None = None) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status = int(status)
        self.code = str(code)
        self.message = str(message)
        self.retry_after = retry_after

    @classmethod
    def from_http(cls, status: int, message: str, code: str | None = None, retry_after: float | None = None) -> "LCDError":
        return cls(status, code or grpc_code_for_status(int(status)), message, retry_after)

    @classmethod
    def from_grpc(cls, code: str, message: str, retry_after: float | None = None) -> "LCDError":
        return cls(GRPC_TO_HTTP.get(code, 500), code, message, retry_after)

    @property
    def retryable(self) -> bool:
        """Only an overloaded, draining or unreachable server (503 / UNAVAILABLE) is worth asking again."""
        return self.status == 503

    def __reduce__(self):  # keep pickling (e.g. across processes) working with the custom __init__
        return (type(self), (self.status, self.code, self.message, self.retry_after))
