"""The REST error body of a :class:`~lcd.errors.ServiceError`, by path.

The LCD API answers ``{"error": {"code": <gRPC code name>, "message": ...}}``; the
Open Inference Protocol's paths (``/v2...``) answer ``{"error": <message>}``, the
shape tritonclient and KServe clients read. Both carry the same HTTP status (the
table in ``lcd/errors.py``); 503 adds ``Retry-After``. A refusal answered before the body is read
(401, 403, 413) drains the body first (:func:`refuse`).
"""

from __future__ import annotations

import asyncio
import json
import math
from dataclasses import dataclass
from typing import Any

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


@dataclass(frozen=True)
class Drain:
    """How much of an unread body a refusal reads and discards before it answers (nginx's lingering close):
    at most ``max_bytes``, within ``timeout_s``; ``counter`` (a Prometheus counter) counts the bytes drained."""

    max_bytes: int = 128 * 2**20
    timeout_s: float = 10.0
    counter: Any = None


async def drain(scope, receive, conf: Drain) -> bool:
    """Read and drop the rest of a request's body, in the server's own chunks (nothing is kept). True when the body
    ended (the connection can answer and stay usable); False past the bound or the time limit, or when the client
    waits for ``100 Continue`` (it has sent nothing, and will send nothing once refused)."""
    if any(k == b"expect" and v.lower() == b"100-continue" for k, v in scope.get("headers", ())):
        return False
    loop = asyncio.get_running_loop()
    end, total = loop.time() + conf.timeout_s, 0
    try:
        while total <= conf.max_bytes:
            left = end - loop.time()
            if left <= 0:
                return False
            message = await asyncio.wait_for(receive(), left)
            if message["type"] == "http.disconnect":
                return False
            total += len(message.get("body", b""))
            if not message.get("more_body", False):
                return True
        return False
    except asyncio.TimeoutError:
        return False
    finally:
        if conf.counter is not None and total:
            conf.counter.inc(total)


async def refuse(scope, receive, send, err: ServiceError, drain_conf: Drain | None, headers: list[tuple[bytes, bytes]] = ()) -> None:
    """Answer ``err`` to a request whose body was not read: drain it first (:func:`drain`), so that a client that sends
    its whole body before reading (urllib, embedded stacks) gets the status and not a reset; close unless it ended."""
    ended = await drain(scope, receive, drain_conf) if drain_conf is not None else False
    body = error_bytes(err, scope.get("path", ""))
    head = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), *headers, *error_headers(err)]
    if not ended:
        head.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": err.http_status, "headers": head})
    await send({"type": "http.response.body", "body": body})
