"""ASGI middleware of the REST app: arrival time, body limit, client disconnects, request metrics.

The body is read in full before the app runs (every endpoint needs all of it): a
declared Content-Length over ``max_request_bytes``, or a streamed body that grows past
it, is answered 413 without parsing anything, after the rest of it is read and dropped
(bounded: :class:`~lcd.server.http_errors.Drain`), so that clients that send before they
read get the 413 and not a reset. While the app runs, the middleware keeps
listening: a client that disconnects cancels its request, so its queued and unstarted
work is dropped (counted as status 499).
"""

from __future__ import annotations

import asyncio
import contextlib
import time

from lcd.errors import TooLarge

from ..telemetry import Metrics
from ..http_errors import Drain, refuse


class BodyLimitAndMetrics:
    def __init__(self, app, max_bytes: int, metrics: Metrics, service=None, drain: Drain | None = None):
        self.app = app
        self.max_bytes = max_bytes
        self.drain = drain
        self.metrics = metrics
        self.service = service  # counts in-flight requests for the drain

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.monotonic()
        scope.setdefault("state", {})["t0"] = t0
        status = {"code": 500}

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            body = await self._read_body(scope, receive)
            if body is None:  # client went away
                status["code"] = 499
                return
            if isinstance(body, TooLarge):
                await refuse(scope, receive, send_wrapper, body, self.drain)
                return
            if self.service is None:
                await self._run(scope, receive, send_wrapper, body, status)
            else:
                with self.service.track():
                    await self._run(scope, receive, send_wrapper, body, status)
        finally:
            route = scope.get("route")
            label = getattr(route, "path", None) or "unmatched"
            self.metrics.http_requests.labels(label, scope.get("method", ""), str(status["code"])).inc()
            self.metrics.http_latency.labels(label).observe(time.monotonic() - t0)

    async def _run(self, scope, receive, send, body: bytes, status: dict) -> None:
        """The app on the buffered body; a disconnect while it runs cancels it."""
        disconnected = asyncio.Event()
        delivered = False

        async def replay():
            nonlocal delivered
            if not delivered:
                delivered = True
                return {"type": "http.request", "body": body, "more_body": False}
            await disconnected.wait()
            return {"type": "http.disconnect"}

        app = asyncio.ensure_future(self.app(scope, replay, send))

        async def watch():
            while True:
                message = await receive()
                if message["type"] == "http.disconnect":
                    disconnected.set()
                    app.cancel()
                    return

        watcher = asyncio.ensure_future(watch())
        try:
            await app
        except asyncio.CancelledError:
            if not disconnected.is_set():
                raise  # the server itself is stopping this request
            status["code"] = 499
        finally:
            watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await watcher

    async def _read_body(self, scope, receive) -> bytes | TooLarge | None:
        limit = self.max_bytes
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = 0
                if declared > limit:
                    return TooLarge(f"request body of {declared} bytes exceeds the limit of {limit} bytes (max_request_bytes)")
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return None
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                return TooLarge(f"request body exceeds the limit of {limit} bytes (max_request_bytes)")
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)
