"""The ``/track`` WebSocket: the gRPC ``Track`` stream for browsers and phones (:mod:`lcd.server.tracking`).

Messages (client -> server):

1. a text message, the config: ``{"intrinsics": {fx, fy, cx, cy, width, height}, "method"?, "submaps"?,
   "candidates"?, "site"?, "api_key"?}`` (``api_key`` where the client cannot send an ``Authorization`` header, as
   browsers cannot on a WebSocket; ``site``: whose submaps, ``default`` unless the path is ``/sites/{site}/track``,
   which it must then agree with);
2. per frame, one binary message: the JPEG or PNG bytes; a text message before it,
   ``{"timestamp": s, "intrinsics": {...}, "depth": true, "depth_scale": 1000}``, applies to the next frame only
   (with ``"depth": true`` the frame is two binary messages: the image, then its depth as a 16-bit PNG);
3. ``{"end": true}`` (or closing the socket): no more frames; the waiting ones are still answered.

Server -> client: one text message per processed frame, the JSON of a ``TrackReply`` (``pose`` a 4x4 list or
null). A stream that cannot go on (a bad config, no key, a full server, an idle stream) gets
``{"error": {"code", "message"}}`` and is closed with code 4000 + the HTTP status (4400, 4401, 4403, 4404, 4503, 4504).
A message that is not valid JSON, a frame that cannot be read or one over ``max_request_bytes`` is answered like any
frame (state ``error``); a message over twice that closes the socket (1009).
"""

from __future__ import annotations

import asyncio
import json

from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect

from lcd.errors import InvalidInput, ServiceError, TooLarge

from ..auth import Keys, check, check_site_use
from ..tracking import FrameIn, open_session
from ..http_errors import error_body

router = APIRouter()

FRAME_FIELDS = ("timestamp", "intrinsics", "depth", "depth_scale")


def close_code(err: ServiceError) -> int:
    return 4000 + err.http_status


def _frame_meta(text: str) -> tuple[dict | None, ServiceError | None, bool]:
    """A text message between frames: (the next frame's fields, an error, whether it ends the input)."""
    try:
        data = json.loads(text)
    except ValueError as exc:
        return None, InvalidInput(f"a text message must be a JSON object: {exc}"), False
    if not isinstance(data, dict):
        return None, InvalidInput("a text message must be a JSON object"), False
    if data.get("end") is True:
        return None, None, True
    unknown = set(data) - set(FRAME_FIELDS)
    if unknown:
        return None, InvalidInput(f"unknown frame fields {sorted(unknown)}; known: {', '.join(FRAME_FIELDS)} (the image is the next binary message)"), False
    if "depth" in data and not isinstance(data["depth"], bool):
        return None, InvalidInput("depth must be true (the image's depth PNG follows it) or false"), False
    return data, None, False


@router.websocket("/track")
async def track(websocket: WebSocket) -> None:
    service = websocket.app.state.service
    await websocket.accept()
    session = None
    try:
        try:
            config = await asyncio.wait_for(websocket.receive_text(), service.settings.track_idle_timeout_s)
        except TimeoutError:
            raise InvalidInput(f"no config message within {service.settings.track_idle_timeout_s:g} s (setting track_idle_timeout_s)") from None
        except KeyError:  # a binary message first
            raise InvalidInput("the first message of /track must be a text message: the JSON config") from None
        try:
            config = json.loads(config)
        except ValueError as exc:
            raise InvalidInput(f"the config is not JSON: {exc}") from None
        if not isinstance(config, dict):
            raise InvalidInput("the config must be a JSON object {intrinsics, method, submaps, candidates}")
        token = config.pop("api_key", None) or Keys.bearer(websocket.headers.get("authorization"))
        metrics = service.metrics if service.keys.enabled else None
        principal = check(service.keys, token, write=False, metrics=metrics)
        in_path = websocket.path_params.get("site")
        if in_path is not None and config.get("site") not in (None, "", in_path):
            raise InvalidInput(f"the config names site {config['site']!r} on the stream of site {in_path!r}")
        config["site"] = check_site_use(principal, in_path or config.get("site"), metrics)
        session = await open_session(service, config)
    except WebSocketDisconnect:
        return
    except ServiceError as err:
        await _fail(websocket, err)
        return

    limit = service.settings.max_request_bytes

    async def read() -> None:
        meta: dict | None = None
        image: tuple[bytes, dict] | None = None  # a frame's image waiting for its depth message
        try:
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    raise WebSocketDisconnect(message.get("code", 1000))
                if message.get("bytes") is not None:
                    data = message["bytes"]
                    if image is not None:  # the depth of the frame before
                        (color, fields), image = image, None
                    else:
                        meta, fields, color = None, meta or {}, data
                        if fields.get("depth"):  # wait for its depth (also when over the limit: the depth message is that frame's)
                            image = (data, fields)
                            continue
                    size = len(color) + (len(data) if color is not data else 0)
                    if size > limit:
                        service.metrics.limit_rejections.labels("max_request_bytes").inc()
                        session.put(FrameIn(error=TooLarge(f"a frame of {size} bytes is over the limit of {limit} (setting max_request_bytes)")))
                    else:
                        depth = data if color is not data else None
                        session.put(FrameIn(color, fields.get("timestamp"), fields.get("intrinsics"), depth=depth, depth_scale=fields.get("depth_scale")))
                    continue
                if image is not None:
                    image = None
                    session.put(FrameIn(error=InvalidInput("a frame sent with depth: true needs its depth PNG as the next binary message, got text")))
                fields, err, end = _frame_meta(message.get("text") or "")
                if end:
                    break
                if err is not None:
                    session.put(FrameIn(error=err))
                else:
                    meta = fields
        finally:
            session.end()

    reader = asyncio.ensure_future(read())
    try:
        with service.track():
            replies = session.replies().__aiter__()
            while True:
                next_reply = asyncio.ensure_future(replies.__anext__())
                # a disconnect ends the session at once, not after the frames still waiting
                await asyncio.wait({next_reply, reader}, return_when=asyncio.FIRST_COMPLETED)
                if reader.done() and not next_reply.done() and reader.exception() is not None:
                    next_reply.cancel()  # the client went away
                    return
                try:
                    reply = await next_reply
                except StopAsyncIteration:
                    break
                pose = reply["pose"]
                await websocket.send_text(json.dumps({**reply, "pose": None if pose is None else pose.tolist()}))
        await websocket.close(1000)
    except WebSocketDisconnect:
        return
    except ServiceError as err:
        await _fail(websocket, err)
    finally:
        reader.cancel()
        if reader.done() and not reader.cancelled():
            reader.exception()  # retrieved: a disconnect is how a stream often ends
        session.close()


async def _fail(websocket: WebSocket, err: ServiceError) -> None:
    """The error as the last message, then the close code that names its status."""
    try:
        await websocket.send_text(json.dumps(error_body(err, "/track")))
        await websocket.close(close_code(err), err.message[:120])
    except (WebSocketDisconnect, RuntimeError):
        pass
