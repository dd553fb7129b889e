"""The SDK's side of the tracking stream: ``client.track(frames, intrinsics)`` on all four clients.

One session per call: the config goes first, then every frame, while the replies come back
as the server processes them (gRPC ``Track``; the ``/track`` WebSocket for the HTTP clients).
``window`` bounds the frames sent but not answered yet: at 2 (the default) the server always
has the next frame waiting and never drops one; None sends frames as fast as the iterable
yields them (a live camera), and the server drops the oldest waiting ones when it falls
behind (each result lists them in ``dropped``).
"""

from __future__ import annotations

import asyncio
import json
import threading
from typing import Any, AsyncIterator, Iterable, Iterator

import numpy as np

from lcd.codec import intrinsics_dict

from . import inputs
from .errors import LCDError
from .results import TrackResult, track_result

def config(intrinsics: Any, method: str | None, submaps: Any, candidates: int | None, site: str | None = None) -> dict:
    """The session's first message as a dict: intrinsics (checked here), method, submaps, candidates, site (None: the
    server's ``default``; the WebSocket puts it in the URL, ``/sites/{site}/track``)."""
    out: dict[str, Any] = {"intrinsics": intrinsics_dict(intrinsics)}
    if site is not None:
        out["site"] = str(site)
    if method is not None:
        out["method"] = str(method)
    if submaps:
        out["submaps"] = [str(s) for s in ([submaps] if isinstance(submaps, str) else submaps)]
    if candidates is not None:
        out["candidates"] = int(candidates)
    return out


FRAME_KEYS = ("image", "timestamp", "intrinsics", "depth", "depth_scale")


def frame(item: Any) -> dict:
    """One frame as a dict {image (encoded bytes or (H, W, 3) uint8), timestamp, intrinsics, depth (16-bit PNG bytes or
    None), depth_scale}; ``item`` is an image (array, bytes, a path), a (image, timestamp) pair or such a dict (its
    ``depth``: (H, W) float metres, uint16 raw units with ``depth_scale``, or 16-bit PNG bytes / a path)."""
    depth, scale = None, None
    if isinstance(item, dict):
        unknown = set(item) - set(FRAME_KEYS)
        if unknown:
            raise ValueError(f"a frame dict has {', '.join(FRAME_KEYS)}; not {sorted(unknown)}")
        image, timestamp, intr = item.get("image"), item.get("timestamp"), item.get("intrinsics")
        if item.get("depth") is not None:
            depth, scale = inputs.depth_png(item["depth"], item.get("depth_scale"))
    elif isinstance(item, tuple) and len(item) == 2:
        (image, timestamp), intr = item, None
    else:
        image, timestamp, intr = item, None, None
    data = inputs.read_bytes(image, "image")
    return {"image": data if data is not None else inputs.image_array(image), "timestamp": None if timestamp is None else float(timestamp),
            "intrinsics": None if intr is None else intrinsics_dict(intr), "depth": depth, "depth_scale": scale}  # fmt: skip


def _window(window: int | None) -> int | None:
    if window is not None and int(window) < 1:
        raise ValueError(f"window must be >= 1 or None, got {window}")
    return None if window is None else int(window)


class _Credit:
    """Frames in flight, at most ``window``: the sender takes one per frame, each reply gives back 1 + its dropped."""

    def __init__(self, window: int | None):
        self.window = window
        self.sem = threading.Semaphore(window) if window else None

    def take(self) -> None:
        if self.sem is not None:
            self.sem.acquire()

    def give(self, result: TrackResult) -> None:
        if self.sem is not None:
            for _ in range(1 + len(result.dropped)):
                self.sem.release()


class _ACredit(_Credit):
    def __init__(self, window: int | None):
        self.window = window
        self.sem = asyncio.Semaphore(window) if window else None

    async def take(self) -> None:  # type: ignore[override]
        if self.sem is not None:
            await self.sem.acquire()


# ------------------------------------------------------------------------------ gRPC
def _grpc_request(kind: str, body: dict):
    from lcd.codec import to_tensor
    from lcd.v1 import lcd_pb2

    if kind == "config":
        c = lcd_pb2.TrackConfig(intrinsics=lcd_pb2.Intrinsics(**body["intrinsics"]), submaps=body.get("submaps", []))
        for field in ("method", "candidates", "site"):
            if field in body:
                setattr(c, field, body[field])
        return lcd_pb2.TrackRequest(config=c)
    f = lcd_pb2.TrackFrame()
    if isinstance(body["image"], bytes):
        f.image = body["image"]
    else:
        f.image_array.CopyFrom(to_tensor(body["image"]))
    if body["timestamp"] is not None:
        f.timestamp = body["timestamp"]
    if body["intrinsics"] is not None:
        f.intrinsics.CopyFrom(lcd_pb2.Intrinsics(**body["intrinsics"]))
    if body.get("depth") is not None:
        f.depth_png = body["depth"]
        if body.get("depth_scale") is not None:
            f.depth_scale = body["depth_scale"]
    return lcd_pb2.TrackRequest(frame=f)


def _grpc_result(reply) -> TrackResult:
    from lcd.codec import from_tensor

    return track_result({
        "index": reply.index, "state": reply.state, "pose": from_tensor(reply.pose, "pose") if reply.HasField("pose") else None,
        "num_inliers": reply.num_inliers, "num_matches": reply.num_matches, "reason": reply.reason, "submap_id": reply.submap_id or None,
        "server_ms": reply.server_ms, "timestamp": reply.timestamp if reply.HasField("timestamp") else None, "dropped": list(reply.dropped),
        "dropped_total": reply.dropped_total, "error_code": reply.error_code or None, "session": reply.session,
        "fitness": reply.fitness if reply.HasField("fitness") else None,
    })  # fmt: skip


def grpc_track(client, conf: dict, frames: Iterable[Any], window: int | None, timeout: float | None) -> Iterator[TrackResult]:
    import grpc

    from .grpc_client import _error

    credit, failure = _Credit(_window(window)), []

    def requests():
        yield _grpc_request("config", conf)
        try:
            for item in frames:
                body = frame(item)
                credit.take()
                yield _grpc_request("frame", body)
        except Exception as exc:  # noqa: BLE001 - raised on the caller's side below
            failure.append(exc)

    stream = client.stub.Track(requests(), timeout=timeout, metadata=client.metadata)
    try:
        for reply in stream:
            result = _grpc_result(reply)
            credit.give(result)
            yield result
    except grpc.RpcError as exc:
        if failure:
            raise failure[0] from None
        raise _error(exc) from None
    finally:
        stream.cancel()
    if failure:
        raise failure[0]


async def agrpc_track(client, conf: dict, frames, window: int | None, timeout: float | None) -> AsyncIterator[TrackResult]:
    import grpc

    from .grpc_client import _error
    from .http import _aiter

    credit, failure = _ACredit(_window(window)), []

    async def requests():
        yield _grpc_request("config", conf)
        try:
            async for item in _aiter(frames):
                body = frame(item)
                await credit.take()
                yield _grpc_request("frame", body)
        except Exception as exc:  # noqa: BLE001
            failure.append(exc)

    stream = client.stub.Track(requests(), timeout=timeout, metadata=client.metadata)
    try:
        async for reply in stream:
            result = _grpc_result(reply)
            credit.give(result)
            yield result
    except grpc.RpcError as exc:
        if failure:
            raise failure[0] from None
        raise _error(exc) from None
    finally:
        stream.cancel()
    if failure:
        raise failure[0]


# ------------------------------------------------------------------------------ WebSocket
def ws_url(base: str, site: str | None = None) -> str:
    """The /track WebSocket of an HTTP base URL; of a site: ``/sites/{site}/track``."""
    from .http import segment

    root = "wss://" + base[len("https://"):] if base.startswith("https://") else "ws://" + base[len("http://"):]
    return root + ("" if site is None else f"/sites/{segment(site)}") + "/track"


def _ws_messages(body: dict) -> list[Any]:
    """A frame as WebSocket messages: its fields as JSON text when it has any, then the encoded image (and its depth PNG)."""
    out: list[Any] = []
    meta = {k: body[k] for k in ("timestamp", "intrinsics", "depth_scale") if body.get(k) is not None}
    if body.get("depth") is not None:
        meta["depth"] = True
    if meta:
        out.append(json.dumps(meta))
    image = body["image"]
    out.append(image if isinstance(image, bytes) else inputs.encode_png(image))
    if body.get("depth") is not None:
        out.append(body["depth"])
    return out


def _ws_reply(text: str | bytes) -> TrackResult:
    data = json.loads(text)
    if "error" in data:
        err = data["error"]
        raise LCDError.from_grpc(str(err.get("code", "UNKNOWN")), str(err.get("message", "")))
    if data.get("pose") is not None:
        data["pose"] = np.asarray(data["pose"], np.float64)
    return track_result(data)


def _ws_closed(exc: Exception) -> LCDError:
    rcvd = getattr(exc, "rcvd", None)
    code = getattr(rcvd, "code", None)
    reason = getattr(rcvd, "reason", "") or str(exc)
    if code is not None and 4000 <= code < 5000:
        return LCDError.from_http(code - 4000, reason)
    if code == 1009:  # the server's WebSocket message limit (LCD_MAX_REQUEST_BYTES)
        return LCDError(413, "RESOURCE_EXHAUSTED", f"a frame was larger than the server takes (its LCD_MAX_REQUEST_BYTES): {reason}")
    return LCDError(503, "UNAVAILABLE", f"the /track WebSocket closed: {reason}")


def _ws_end(exc: Exception, failure: list[BaseException]) -> BaseException | None:
    """What a closed socket means: None when the server ended the stream (1000), else the error to raise (the
    sender's own failure first)."""
    if failure:
        return failure[0]
    rcvd = getattr(exc, "rcvd", None)
    if rcvd is not None and rcvd.code == 1000:
        return None
    return _ws_closed(exc)


def ws_track(client, conf: dict, frames: Iterable[Any], window: int | None, timeout: float | None) -> Iterator[TrackResult]:
    from websockets.exceptions import ConnectionClosed, InvalidHandshake
    from websockets.sync.client import connect

    conf = dict(conf)
    url = ws_url(client.url, conf.pop("site", None))
    ssl = client.ssl_context if url.startswith("wss://") else None
    try:
        opened = connect(url, additional_headers=client.headers, ssl=ssl, max_size=None, compression=None, open_timeout=client._probe_timeout(None))
    except (OSError, InvalidHandshake) as exc:
        raise LCDError(503, "UNAVAILABLE", f"cannot open {url}: {exc}") from None
    credit, failure, stop = _Credit(_window(window)), [], threading.Event()
    with opened as ws:

        def send() -> None:
            try:
                for item in frames:
                    body = frame(item)
                    credit.take()
                    if stop.is_set():
                        return
                    for message in _ws_messages(body):
                        ws.send(message)
                ws.send(json.dumps({"end": True}))
            except ConnectionClosed:
                pass
            except Exception as exc:  # noqa: BLE001 - raised on the caller's side
                failure.append(exc)
                ws.close()

        sender = threading.Thread(target=send, name="lcd-track-send", daemon=True)
        try:
            ws.send(json.dumps(conf))
            sender.start()
            while True:
                try:
                    text = ws.recv(timeout=timeout)
                except TimeoutError:
                    raise LCDError(504, "DEADLINE_EXCEEDED", f"no tracking reply within {timeout} s") from None
                except ConnectionClosed as exc:
                    err = _ws_end(exc, failure)
                    if err is None:
                        return
                    raise err from None
                result = _ws_reply(text)
                credit.give(result)
                yield result
        finally:
            stop.set()
            if credit.sem is not None:
                credit.sem.release()


async def aws_track(client, conf: dict, frames, window: int | None, timeout: float | None) -> AsyncIterator[TrackResult]:
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed, InvalidHandshake

    from .http import _aiter

    conf = dict(conf)
    url = ws_url(client.url, conf.pop("site", None))
    ssl = client.ssl_context if url.startswith("wss://") else None
    try:
        ws = await connect(url, additional_headers=client.headers, ssl=ssl, max_size=None, compression=None, open_timeout=client._probe_timeout(None))
    except (OSError, InvalidHandshake) as exc:
        raise LCDError(503, "UNAVAILABLE", f"cannot open {url}: {exc}") from None
    credit, failure = _ACredit(_window(window)), []

    async def send() -> None:
        try:
            async for item in _aiter(frames):
                body = frame(item)
                await credit.take()
                for message in _ws_messages(body):
                    await ws.send(message)
            await ws.send(json.dumps({"end": True}))
        except ConnectionClosed:
            pass
        except Exception as exc:  # noqa: BLE001
            failure.append(exc)
            await ws.close()

    sender = None
    try:
        await ws.send(json.dumps(conf))
        sender = asyncio.ensure_future(send())
        while True:
            try:
                text = await asyncio.wait_for(ws.recv(), timeout)
            except TimeoutError:
                raise LCDError(504, "DEADLINE_EXCEEDED", f"no tracking reply within {timeout} s") from None
            except ConnectionClosed as exc:
                err = _ws_end(exc, failure)
                if err is None:
                    return
                raise err from None
            result = _ws_reply(text)
            credit.give(result)
            yield result
    finally:
        if sender is not None:
            sender.cancel()
        await ws.close()


# ------------------------------------------------------------------------------ frame sources (lcd track)
def scan_frames(scan, frames: slice | None = None, depth: bool = False) -> tuple[list[int], Any, Iterator[dict]]:
    """A scan's frames as the stream sends them: (frame numbers, intrinsics, frames). A frame whose colour is a file
    of the frame camera's size goes as the file's own bytes (no decoding here); others are decoded (a video, an
    archive) and resized. depth: each frame carries its depth too (a 16-bit PNG in millimetres)."""
    from lcd.codec import image_size

    numbers = list(range(len(scan)))[frames] if frames is not None else list(range(len(scan)))
    intr = scan.intrinsics
    size = (intr.width, intr.height)

    def gen():
        for i in numbers:
            path = scan.color_file(i)
            data = open(path, "rb").read() if path is not None else None
            head = image_size(data) if data is not None else None
            out = {"image": data if head is not None and head[1:] == size else scan.color(i), "timestamp": scan.timestamp(i), "intrinsics": None}
            if depth:
                out["depth"], out["depth_scale"] = inputs.depth_png(scan.depth(i), 1000.0)
            yield out

    return numbers, intr, gen()


def image_files(folder, frames: slice | None = None) -> list:
    """The PNG / JPEG files of a folder in name order (the frame numbers are their places in it)."""
    from pathlib import Path

    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not files:
        raise ValueError(f"{folder}: no .png / .jpg images")
    return files[frames] if frames is not None else files
