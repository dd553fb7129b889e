"""gRPC transport of the SDK (``lcd.v1.LCD``): how a :class:`~lcd.client.calls.Call` goes on the wire and comes back.

    from lcd.client import LCDGrpcClient
    with LCDGrpcClient("localhost:50051") as client:
        d = client.describe_points(patches=patches)           # (N, 1024, 6) -> (N, D)
        for d in client.describe_points_stream(chunks):        # replies in chunk order
            ...

A call's site goes in its request's ``site`` field (left empty for the server's ``default``).
Each call's ``timeout`` becomes its gRPC deadline, which the server uses as the
request's deadline. Calls that fail with UNAVAILABLE (queue full, draining,
unreachable) are retried with bounded exponential backoff; streams are not. Health
uses the ``grpc.health.v1`` stubs of ``grpcio-health-checking``.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Any, AsyncIterable, AsyncIterator, Iterable, Iterator

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from lcd.codec import from_struct, from_tensor, to_struct, to_tensor
from lcd.v1 import lcd_pb2, lcd_pb2_grpc

from . import retry, track
from .calls import AsyncAPI, Call, SyncAPI, site_name, stream_chunk
from .errors import LCDError
from .http import _aiter
from .results import localization

SERVICE_NAME = "lcd.v1.LCD"
_CHANNEL_OPTIONS = [
    # the server enforces its own receive limit (RESOURCE_EXHAUSTED); replies such as
    # reconstructed point patches exceed gRPC's 4 MiB default
    ("grpc.max_send_message_length", -1),
    ("grpc.max_receive_message_length", -1),
]
# a call argument that is encoded bytes goes in the proto's bytes field instead
_BYTES_FIELD = {"image": "image", "cloud": "cloud_ply", "depth": "depth_png"}
_ARRAY_FIELD = {"image": "image_array"}
_RPC = {
    "describe_image": ("DescribeImage", lcd_pb2.DescribeImageRequest),
    "match": ("Match", lcd_pb2.MatchRequest),
    "reconstruct": ("Reconstruct", lcd_pb2.ReconstructRequest),
    "add_submap": ("AddSubmap", lcd_pb2.AddSubmapRequest),
    "list_submaps": ("ListSubmaps", lcd_pb2.ListSubmapsRequest),
    "get_submap": ("GetSubmap", lcd_pb2.GetSubmapRequest),
    "submap_cloud": ("GetSubmapCloud", lcd_pb2.GetSubmapCloudRequest),
    "submap_keyframes": ("GetSubmapKeyframes", lcd_pb2.GetSubmapKeyframesRequest),
    "delete_submap": ("DeleteSubmap", lcd_pb2.DeleteSubmapRequest),
    "search_submaps": ("SearchSubmaps", lcd_pb2.SearchSubmapsRequest),
    "localize": ("Localize", lcd_pb2.LocalizeRequest),
    "complete_depth": ("CompleteDepth", lcd_pb2.CompleteDepthRequest),
    "model_card": ("GetModel", lcd_pb2.GetModelRequest),
    "list_sites": ("ListSites", lcd_pb2.ListSitesRequest),
    "delete_site": ("DeleteSite", lcd_pb2.DeleteSiteRequest),
}


def message(call: Call, cls: type) -> Any:
    """The request message of a call: arrays -> Tensor, bytes -> the bytes field, dicts -> Struct / Intrinsics."""
    request = cls()
    for name, value in call.given().items():
        if isinstance(value, bytes):
            setattr(request, _BYTES_FIELD[name], value)
        elif isinstance(value, np.ndarray):
            getattr(request, _ARRAY_FIELD.get(name, name)).CopyFrom(to_tensor(value))
        elif name == "intrinsics":
            request.intrinsics.CopyFrom(lcd_pb2.Intrinsics(**value))
        elif name == "metadata":
            request.metadata.CopyFrom(to_struct(value))
        elif name == "keyframes":
            for kf in value:
                request.keyframes.add(color=kf["color"], depth_png=kf["depth"], pose=to_tensor(kf["pose"]), intrinsics=lcd_pb2.Intrinsics(**kf["intrinsics"]),
                                      depth_scale=kf["depth_scale"])  # fmt: skip
        else:
            setattr(request, name, value)
    return request


def encode(call: Call) -> tuple[str, Any]:
    """``(rpc name, request message)`` of a unary call; describe_points is one chunk of the stream."""
    if call.op == "describe_points":
        return "DescribePoints", message(call, lcd_pb2.DescribePointsRequest)
    rpc, cls = _RPC[call.op]
    return rpc, message(call, cls)


def _record(submap: lcd_pb2.Submap) -> dict:
    record = from_struct(submap.info) if submap.HasField("info") else {"id": submap.id, "metadata": from_struct(submap.metadata)}
    if submap.site and "site" not in record:
        record["site"] = submap.site
    return record


def decode(call: Call, reply: Any) -> Any:
    """The result of a call from its reply message (the same values as :func:`lcd.client.http.decode`)."""
    op = call.op
    if op in ("describe_image", "describe_points"):
        descriptors = from_tensor(reply.descriptors, "descriptors")
        if "patches" in call.args:
            return descriptors
        valid = np.asarray(reply.valid, dtype=bool)
        return (descriptors, valid) if op == "describe_image" else (descriptors, from_tensor(reply.keypoints, "keypoints"), valid)
    if op == "match":
        return from_tensor(reply.matches, "matches"), from_tensor(reply.distances, "distances")
    if op == "reconstruct":
        return from_tensor(reply.patches, "patches")
    if op in ("add_submap", "get_submap"):
        return _record(reply)
    if op == "list_submaps":
        return [_record(s) for s in reply.submaps]
    if op == "delete_submap":
        return None
    if op == "list_sites":
        return [{"site": s.site, "submaps": int(s.submaps), "loaded": bool(s.loaded)} for s in reply.sites]
    if op == "delete_site":
        return int(reply.deleted)
    if op == "search_submaps":
        return [{"id": h.id, "score": float(h.score), "metadata": from_struct(h.metadata)} for h in reply.hits]
    if op == "localize":
        fields = {f: getattr(reply, f) for f in ("success", "reason", "num_inliers", "num_matches", "num_keypoints", "num_points", "uv", "xyz", "inliers", "model")}
        def opt(m, name):
            return getattr(m, name) if m.HasField(name) else None

        candidates = [{"submap_id": c.submap_id, "score": opt(c, "score"), "method": c.method, "success": c.success, "reason": c.reason,
                       "num_matches": int(c.num_matches), "num_inliers": int(c.num_inliers), "fitness": opt(c, "fitness"),
                       "inlier_rmse": opt(c, "inlier_rmse")} for c in reply.candidates]  # fmt: skip
        th = reply.thresholds
        thresholds = ({"min_fitness": th.min_fitness, "max_rmse": th.max_rmse, "max_free_space": th.max_free_space,
                       "min_colour_correlation": th.min_colour_correlation} if reply.HasField("thresholds") else None)  # fmt: skip
        return localization({**fields, "pose": reply.pose if reply.HasField("pose") else None, "submap_id": reply.submap_id or None,
                             "method": reply.method or None, "candidates": candidates, "fitness": opt(reply, "fitness"),
                             "inlier_rmse": opt(reply, "inlier_rmse"), "thresholds": thresholds}, from_tensor)  # fmt: skip
    if op == "complete_depth":
        return from_tensor(reply.depth, "depth")
    if op == "submap_cloud":
        return from_tensor(reply.points, "points")
    if op == "submap_keyframes":
        return [{"pose": from_tensor(k.pose, "pose").astype(np.float64), "thumbnail": bytes(k.thumbnail),
                 "intrinsics": {"fx": k.intrinsics.fx, "fy": k.intrinsics.fy, "cx": k.intrinsics.cx, "cy": k.intrinsics.cy,
                                "width": k.intrinsics.width, "height": k.intrinsics.height}} for k in reply.keyframes]  # fmt: skip
    if op == "model_card":
        return from_struct(reply.card)
    raise ValueError(f"unknown call {op!r}")


def _error(exc: grpc.RpcError) -> LCDError:
    code = exc.code() if hasattr(exc, "code") else None
    name = code.name if code is not None else "UNKNOWN"
    details = (exc.details() if hasattr(exc, "details") else None) or str(exc)
    retry_after = None
    try:
        for key, value in exc.trailing_metadata() or ():
            if key == "retry-after":
                retry_after = float(value)
    except Exception:  # noqa: BLE001 - no trailers on transport errors
        pass
    return LCDError.from_grpc(name, details, retry_after)


def _target(url: str) -> str:
    for scheme in ("grpcs://", "grpc://", "https://", "http://"):
        if url.startswith(scheme):
            return url[len(scheme) :]
    return url


def _read(path) -> bytes | None:
    if path is None:
        return None
    with open(path, "rb") as f:
        return f.read()


def credentials(ca=None, cert=None, key=None):
    """``grpc.ssl_channel_credentials``: the server verified against ``ca`` (a PEM file; default: the system's CAs),
    and a client certificate ``cert`` + ``key`` (PEM files) for mutual TLS."""
    return grpc.ssl_channel_credentials(root_certificates=_read(ca), private_key=_read(key), certificate_chain=_read(cert))


class _Grpc:
    """What both gRPC clients share: the target, defaults, the API key metadata, the reply checks."""

    def _setup(self, url: str, timeout: float | None, retries: int | retry.Retry, options: list | None, api_key: str | None,
               ca=None, cert=None, key=None, site: str | None = None) -> None:  # fmt: skip
        self.url = url
        self.site = site_name(site)
        self.target = _target(url)
        self.tls = credentials(ca, cert, key) if url.startswith(("grpcs://", "https://")) or ca is not None or cert is not None else None
        self.timeout = timeout
        self.retry = retry.as_retry(retries)
        self.options = list(_CHANNEL_OPTIONS) + list(options or [])
        self.metadata = (("authorization", f"Bearer {api_key}"),) if api_key else None

    def _kw(self, timeout: float | None) -> dict:
        return {"timeout": self.timeout if timeout is None else timeout, "metadata": self.metadata}

    @staticmethod
    def _one(replies: list) -> Any:
        if len(replies) != 1:
            raise LCDError(500, "INTERNAL", f"expected one reply, got {len(replies)}")
        return replies[0]

    @staticmethod
    def _check_index(reply: Any, index: int) -> None:
        if reply.index != index:
            raise LCDError(500, "INTERNAL", f"reply {reply.index} arrived where {index} was expected")


class LCDGrpcClient(_Grpc, SyncAPI):
    """Blocking gRPC client.

    Args:
        url: ``"host:port"`` (``grpc://`` prefix allowed; ``grpcs://``: TLS).
        timeout: default seconds per call (its gRPC deadline); None for no deadline.
        retries: extra attempts on UNAVAILABLE (int), or a :class:`~lcd.client.retry.Retry`.
        options: extra gRPC channel options; api_key: sent as ``authorization`` metadata.
        ca: PEM file of the CA that signed the server's certificate (TLS; default: the system's CAs);
        cert, key: PEM files of a client certificate and its key, for mutual TLS.
        site: the default site of the calls that address submaps (each takes ``site=`` too); None: the server's ``default``.
    """

    def __init__(self, url: str = "localhost:50051", timeout: float | None = 30.0, retries: int | retry.Retry = 3,
                 options: list | None = None, api_key: str | None = None, ca=None, cert=None, key=None, site: str | None = None):  # fmt: skip
        self._setup(url, timeout, retries, options, api_key, ca, cert, key, site)
        if self.tls is not None:
            self.channel = grpc.secure_channel(self.target, self.tls, options=self.options)
        else:
            self.channel = grpc.insecure_channel(self.target, options=self.options)
        self.stub = lcd_pb2_grpc.LCDStub(self.channel)
        self.health_stub = health_pb2_grpc.HealthStub(self.channel)

    def _send(self, call: Call, timeout: float | None) -> Any:
        rpc, request = encode(call)
        try:
            if rpc == "DescribePoints":
                reply = self._one(list(self.stub.DescribePoints(iter([request]), **self._kw(timeout))))
            else:
                reply = getattr(self.stub, rpc)(request, **self._kw(timeout))
        except grpc.RpcError as exc:
            raise _error(exc) from None
        return decode(call, reply)

    def describe_points_stream(self, chunks: Iterable[Any], timeout: float | None = None) -> Iterator[Any]:
        """Stream chunks through one DescribePoints call; yields each chunk's result in order.

        chunks: arrays (N, 1024, 6) of point patches, or dicts {"cloud", "keypoints" |
        "voxel_size", "radius", "axes"}. Yields (N, D) arrays, or (descriptors, keypoints,
        valid) for dicts. ``timeout`` bounds the whole stream (default: none). Not retried.
        """
        calls: deque[Call] = deque()
        failure: list[BaseException] = []
        lock = threading.Lock()

        def requests():
            try:
                for chunk in chunks:
                    call = stream_chunk(chunk)
                    with lock:
                        calls.append(call)
                    yield encode(call)[1]
            except Exception as exc:  # noqa: BLE001 - raised on the caller's side below
                failure.append(exc)

        stream = self.stub.DescribePoints(requests(), timeout=timeout, metadata=self.metadata)
        try:
            for index, reply in enumerate(stream):
                self._check_index(reply, index)
                with lock:
                    call = calls.popleft()
                yield decode(call, reply)
        except grpc.RpcError as exc:
            if failure:
                raise failure[0]
            raise _error(exc) from None
        finally:
            stream.cancel()
        if failure:
            raise failure[0]

    def _track(self, conf, frames, window, timeout):
        return track.grpc_track(self, conf, frames, window, timeout)

    def _health(self, service: str, timeout: float | None) -> int | None:
        try:
            return self.health_stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=(self.timeout if timeout is None else timeout) or 5.0).status
        except grpc.RpcError:
            return None

    def health(self, timeout=None) -> bool:
        """True when the server answers (alive, ready or not)."""
        return self._health("", timeout) is not None

    def ready(self, timeout=None) -> bool:
        """True when the health service reports lcd.v1.LCD SERVING (models loaded and warmed)."""
        return self._health(SERVICE_NAME, timeout) == health_pb2.HealthCheckResponse.SERVING

    def close(self) -> None:
        self.channel.close()



class AsyncLCDGrpcClient(_Grpc, AsyncAPI):
    """asyncio gRPC client (``grpc.aio``); the methods of :class:`LCDGrpcClient`, awaitable."""

    def __init__(self, url: str = "localhost:50051", timeout: float | None = 30.0, retries: int | retry.Retry = 3,
                 options: list | None = None, api_key: str | None = None, ca=None, cert=None, key=None, site: str | None = None):  # fmt: skip
        self._setup(url, timeout, retries, options, api_key, ca, cert, key, site)
        if self.tls is not None:
            self.channel = grpc.aio.secure_channel(self.target, self.tls, options=self.options)
        else:
            self.channel = grpc.aio.insecure_channel(self.target, options=self.options)
        self.stub = lcd_pb2_grpc.LCDStub(self.channel)
        self.health_stub = health_pb2_grpc.HealthStub(self.channel)

    async def _send(self, call: Call, timeout: float | None) -> Any:
        rpc, request = encode(call)
        try:
            if rpc == "DescribePoints":
                reply = self._one([r async for r in self.stub.DescribePoints(iter([request]), **self._kw(timeout))])
            else:
                reply = await getattr(self.stub, rpc)(request, **self._kw(timeout))
        except grpc.RpcError as exc:
            raise _error(exc) from None
        return decode(call, reply)

    async def describe_points_stream(self, chunks: Iterable[Any] | AsyncIterable[Any], timeout: float | None = None) -> AsyncIterator[Any]:
        """See :meth:`LCDGrpcClient.describe_points_stream`; ``chunks`` may be an async iterable."""
        calls: deque[Call] = deque()
        failure: list[BaseException] = []

        async def requests():
            try:
                async for chunk in _aiter(chunks):
                    call = stream_chunk(chunk)
                    calls.append(call)
                    yield encode(call)[1]
            except Exception as exc:  # noqa: BLE001 - raised on the caller's side below
                failure.append(exc)

        stream = self.stub.DescribePoints(requests(), timeout=timeout, metadata=self.metadata)
        index = 0
        try:
            async for reply in stream:
                self._check_index(reply, index)
                yield decode(calls.popleft(), reply)
                index += 1
        except grpc.RpcError as exc:
            if failure:
                raise failure[0]
            raise _error(exc) from None
        finally:
            stream.cancel()
        if failure:
            raise failure[0]

    def _track(self, conf, frames, window, timeout):
        return track.agrpc_track(self, conf, frames, window, timeout)

    async def _health(self, service: str, timeout: float | None) -> int | None:
        try:
            reply = await self.health_stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=(self.timeout if timeout is None else timeout) or 5.0)
            return reply.status
        except grpc.RpcError:
            return None

    async def health(self, timeout=None) -> bool:
        return await self._health("", timeout) is not None

    async def ready(self, timeout=None) -> bool:
        return await self._health(SERVICE_NAME, timeout) == health_pb2.HealthCheckResponse.SERVING

    async def close(self) -> None:
        await self.channel.close()

