"""The REST error body of a :class:`~lcd.errors.ServiceError`, by path.

The LCD API answers ``{"error": {"code": <gRPC code name>, "message": ...}}``; the
Open Inference Protocol's paths (``/v2...``) answer ``{"error": <message>}``, the
shape tritonclient and KServe clients read. Both carry the same HTTP status (the
table in ``lcd/errors.py``); 503 adds ``Retry-After``.
"""

from __future__ import annotations

import json
import math

from lcd.errors import ServiceError, Unavailable

OIP_PREFIX = "/v2"


def is_oip(path: str) -> bool:
    return path == OIP_PREFIX or path.startswith(OIP_PREFIX + "/")


def error_body(err: ServiceError, path: str = "") -> dict:
    return {"error": err.message} if is_oip(path) else err.to_dict()


def error_headers(err: ServiceError) -> list[tuple[bytes, bytes]]:
    if isinstance(err, Unavailable):
        return [(b"retry-after", str(max(0, math.ceil(err.retry_after))).encode())]
    return []


def error_bytes(err: ServiceError, path: str = "") -> bytes:
    return json.dumps(error_body(err, path)).encode()
