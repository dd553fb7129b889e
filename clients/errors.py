"""The one exception type of the SDK, raised by the HTTP and the gRPC clients alike."""

from __future__ import annotations

from lcd.status import GRPC_TO_HTTP, HTTP_TO_GRPC, grpc_code_for_status  # noqa: F401  (re-exported)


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
