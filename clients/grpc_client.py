"""gRPC client of the LCD service (``lcd.v1.LCD``): numpy in, numpy out.

Mirrors :mod:`lcd.client.http` method for method; both raise :class:`LCDError`.

    from lcd.client import LCDGrpcClient
    with LCDGrpcClient("localhost:50051") as client:
        d = client.describe_points(patches=patches)           # (N, 1024, 6) -> (N, D)
        for d in client.describe_points_stream(chunks):        # replies in chunk order
            ...

Each call's ``timeout`` becomes its gRPC deadline, which the server uses as the
request's deadline in its batcher. Calls that fail with UNAVAILABLE (queue full,
draining, unreachable) are retried with bounded exponential backoff; streams are not.
"""

from __future__ import annotations

import json
import threading
from collections import deque
from typing import Any, AsyncIterable, AsyncIterator, Iterable, Iterator

import grpc
import numpy as np

from lcd import arrays
from lcd.v1 import lcd_pb2, lcd_pb2_grpc

from . import inputs, retry
from .errors import LCDError
from .results import Localization

SERVICE_NAME = "lcd.v1.LCD"
_HEALTH_CHECK = "/grpc.health.v1.Health/Check"
_SERVING = 1
_CHANNEL_OPTIONS = [
    # the server enforces its own receive limit (RESOURCE_EXHAUSTED); replies such as
    # reconstructed point patches exceed gRPC's 4 MiB default
    ("grpc.max_send_message_length", -1),
    ("grpc.max_receive_message_length", -1),
]


# -- messages <-> numpy -----------------------------------------------------------------
def to_tensor(array: Any) -> lcd_pb2.Tensor:
    """numpy array (or nested lists) -> Tensor (little-endian, C order)."""
    array = inputs.as_array(array, "array")
    if array.dtype.name not in arrays.DTYPES:
        raise ValueError(f"dtype {array.dtype.name} is not supported; use one of {', '.join(arrays.DTYPES)}")
    data = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return lcd_pb2.Tensor(dtype=array.dtype.name, shape=list(array.shape), data=data.tobytes())


def from_tensor(tensor: lcd_pb2.Tensor) -> np.ndarray:
    """Tensor -> numpy array (native byte order)."""
    return arrays.from_bytes(tensor.data, tensor.dtype, list(tensor.shape), "reply")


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


def _health_request(service: str) -> bytes:
    # grpc.health.v1.HealthCheckRequest {string service = 1}, encoded by hand so the
    # SDK needs no grpcio-health-checking
    data = service.encode()
    if not data:
        return b""
    if len(data) > 127:
        raise ValueError("health service name too long")
    return b"\x0a" + bytes([len(data)]) + data


def _health_status(raw: bytes) -> int:
    # HealthCheckResponse {ServingStatus status = 1}: tag 0x08 then a varint
    if len(raw) >= 2 and raw[0] == 0x08:
        return raw[1]
    return 0  # UNKNOWN (also the encoding of an absent field)


# -- requests and replies (shared by the sync and async clients) ------------------------
def _set_image(request, image) -> None:
    """The request's ``image`` (encoded bytes or a file's) or ``image_array`` ((H, W, 3) uint8)."""
    data = inputs.read_bytes(image, "image")
    if data is not None:
        request.image = data
    else:
        request.image_array.CopyFrom(to_tensor(inputs.image_array(image)))


def _image_request(patches, image, keypoints, depth, intrinsics, depth_scale, patch_size) -> lcd_pb2.DescribeImageRequest:
    if (patches is None) == (image is None):
        raise ValueError("describe_image needs either patches=(N, 64, 64, 3) or image= with keypoints=")
    if patches is not None:
        return lcd_pb2.DescribeImageRequest(patches=to_tensor(patches))
    if keypoints is None:
        raise ValueError("describe_image(image=...) needs keypoints=(K, 2) pixel (x, y)")
    request = lcd_pb2.DescribeImageRequest(keypoints=to_tensor(inputs.as_array(keypoints, "keypoints")))
    _set_image(request, image)
    if depth is not None:
        data = inputs.read_bytes(depth, "depth")
        if data is not None:
            request.depth_png = data
        else:
            request.depth.CopyFrom(to_tensor(depth))
    if intrinsics is not None:
        request.intrinsics.CopyFrom(lcd_pb2.Intrinsics(**inputs.intrinsics_dict(intrinsics)))
    if depth_scale is not None:
        request.depth_scale = float(depth_scale)
    if patch_size is not None:
        request.patch_size = int(patch_size)
    return request


def _image_reply(reply: lcd_pb2.DescribeImageReply, with_keypoints: bool):
    descriptors = from_tensor(reply.descriptors)
    if with_keypoints:
        return descriptors, np.asarray(reply.valid, dtype=bool)
    return descriptors


def _points_request(patches=None, cloud=None, keypoints=None, voxel_size=None, radius=None) -> lcd_pb2.DescribePointsRequest:
    if (patches is None) == (cloud is None):
        raise ValueError("describe_points needs either patches=(N, 1024, 6) or cloud=(M, 6) with keypoints= or voxel_size=")
    if patches is not None:
        return lcd_pb2.DescribePointsRequest(patches=to_tensor(patches))
    ply = inputs.read_bytes(cloud, "cloud")
    request = lcd_pb2.DescribePointsRequest(cloud_ply=ply) if ply is not None else lcd_pb2.DescribePointsRequest(cloud=to_tensor(cloud))
    if keypoints is not None:
        request.keypoints.CopyFrom(to_tensor(keypoints))
    if voxel_size is not None:
        request.voxel_size = float(voxel_size)
    if radius is not None:
        request.radius = float(radius)
    return request


def _chunk_request(chunk: Any) -> tuple[lcd_pb2.DescribePointsRequest, bool]:
    """A stream item -> (request, is_cloud): an array of point patches, or a mapping
    {"cloud", "keypoints" | "voxel_size", "radius"}."""
    if isinstance(chunk, dict):
        unknown = set(chunk) - {"cloud", "keypoints", "voxel_size", "radius"}
        if unknown:
            raise ValueError(f"stream chunk: unknown keys {sorted(unknown)}; use cloud, keypoints, voxel_size, radius")
        return _points_request(**chunk), True
    return _points_request(patches=chunk), False


def _points_reply(reply: lcd_pb2.DescribePointsReply, is_cloud: bool):
    descriptors = from_tensor(reply.descriptors)
    if is_cloud:
        return descriptors, from_tensor(reply.keypoints)
    return descriptors


def _match_request(a, b, mutual, ratio, max_distance) -> lcd_pb2.MatchRequest:
    request = lcd_pb2.MatchRequest(a=to_tensor(a), b=to_tensor(b), mutual=bool(mutual))
    if ratio is not None:
        request.ratio = float(ratio)
    if max_distance is not None:
        request.max_distance = float(max_distance)
    return request


def _match_reply(reply: lcd_pb2.MatchReply) -> tuple[np.ndarray, np.ndarray]:
    return from_tensor(reply.matches), from_tensor(reply.distances)


def _submap_request(id: str, cloud, metadata) -> lcd_pb2.AddSubmapRequest:
    return lcd_pb2.AddSubmapRequest(id=str(id), cloud=to_tensor(cloud), metadata_json=json.dumps(metadata or {}))


def _submap(reply: lcd_pb2.Submap) -> dict:
    return json.loads(reply.info_json) if reply.info_json else {"id": reply.id, "metadata": json.loads(reply.metadata_json or "{}")}


def _search_request(image, k: int, patch_size: int | None, grid_step: int | None) -> lcd_pb2.SearchSubmapsRequest:
    request = lcd_pb2.SearchSubmapsRequest(k=int(k))
    _set_image(request, image)
    if patch_size is not None:
        request.patch_size = int(patch_size)
    if grid_step is not None:
        request.grid_step = int(grid_step)
    return request


def _hits(reply: lcd_pb2.SearchSubmapsReply) -> list[dict]:
    return [{"id": h.id, "score": float(h.score), "metadata": json.loads(h.metadata_json or "{}")} for h in reply.hits]


def _localize_request(image, intrinsics, submap_id, cloud, depth, depth_scale, max_keypoints, patch_size, ratio, reprojection_px) -> lcd_pb2.LocalizeRequest:
    if (submap_id is None) == (cloud is None):
        raise ValueError("localize needs exactly one of submap_id= (a stored submap) or cloud= ((M, 6) array, PLY bytes or path)")
    if intrinsics is None:
        raise ValueError("localize needs the image's intrinsics= (fx, fy, cx, cy)")
    request = lcd_pb2.LocalizeRequest(intrinsics=lcd_pb2.Intrinsics(**inputs.intrinsics_dict(intrinsics)))
    _set_image(request, image)
    if submap_id is not None:
        request.submap_id = str(submap_id)
    elif inputs.is_encoded(cloud):
        request.cloud_ply = inputs.read_bytes(cloud, "cloud")
    else:
        request.cloud.CopyFrom(to_tensor(cloud))
    if depth is not None:
        if inputs.is_encoded(depth):
            request.depth_png = inputs.read_bytes(depth, "depth")
        else:
            request.depth.CopyFrom(to_tensor(depth))
    for name, value, kind in (("depth_scale", depth_scale, float), ("max_keypoints", max_keypoints, int), ("patch_size", patch_size, int),
                              ("ratio", ratio, float), ("reprojection_px", reprojection_px, float)):
        if value is not None:
            setattr(request, name, kind(value))
    return request


def _localization(reply: lcd_pb2.LocalizeReply) -> Localization:
    return Localization(
        success=bool(reply.success), reason=reply.reason, pose=from_tensor(reply.pose) if reply.HasField("pose") else None,
        num_inliers=int(reply.num_inliers), num_matches=int(reply.num_matches), num_keypoints=int(reply.num_keypoints),
        num_points=int(reply.num_points), uv=from_tensor(reply.uv), xyz=from_tensor(reply.xyz),
        inliers=from_tensor(reply.inliers).astype(bool).reshape(-1), model=reply.model,
    )


def _depth_request(image, sparse_uv, sparse_z, intrinsics, grid, pose) -> lcd_pb2.CompleteDepthRequest:
    if intrinsics is None:
        raise ValueError("complete_depth needs the image's intrinsics= (fx, fy, cx, cy)")
    request = lcd_pb2.CompleteDepthRequest(sparse_uv=to_tensor(sparse_uv), sparse_z=to_tensor(sparse_z),
                                           intrinsics=lcd_pb2.Intrinsics(**inputs.intrinsics_dict(intrinsics)))
    _set_image(request, image)
    if grid is not None:
        request.grid = int(grid)
    if pose is not None:
        request.pose.CopyFrom(to_tensor(np.asarray(pose, np.float64)))
    return request


def _target(url: str) -> str:
    for scheme in ("grpc://", "http://"):
        if url.startswith(scheme):
            return url[len(scheme) :]
    return url


class _Base:
    def __init__(self, url: str, timeout: float | None, retries: int | retry.Retry, options: list | None):
        self.url = url
        self.target = _target(url)
        self.timeout = timeout
        self.retry = retry.as_retry(retries)
        self.options = list(_CHANNEL_OPTIONS) + list(options or [])

    def _timeout(self, timeout: float | None) -> float | None:
        return self.timeout if timeout is None else timeout


# -- sync -------------------------------------------------------------------------------
class LCDGrpcClient(_Base):
    """Blocking gRPC client.

    Args:
        url: ``"host:port"`` (``grpc://`` prefix allowed).
        timeout: default seconds per call (its gRPC deadline); None for no deadline.
        retries: extra attempts on UNAVAILABLE (int), or a :class:`~lcd.client.retry.Retry`.
        options: extra gRPC channel options.
    """

    def __init__(self, url: str = "localhost:50051", timeout: float | None = 30.0, retries: int | retry.Retry = 3, options: list | None = None):
        super().__init__(url, timeout, retries, options)
        self.channel = grpc.insecure_channel(self.target, options=self.options)
        self.stub = lcd_pb2_grpc.LCDStub(self.channel)
        self._health = self.channel.unary_unary(_HEALTH_CHECK, request_serializer=None, response_deserializer=None)

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> "LCDGrpcClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(self, method: str, request: Any, timeout: float | None) -> Any:
        rpc = getattr(self.stub, method)

        def once():
            try:
                return rpc(request, timeout=self._timeout(timeout))
            except grpc.RpcError as exc:
                raise _error(exc) from None

        return retry.call(self.retry, once)

    def describe_image(self, patches=None, *, image=None, keypoints=None, depth=None, intrinsics=None, depth_scale=None, patch_size=None, timeout=None):
        """Descriptors of image patches, or of patches around image keypoints.

        Args:
            patches: (N, 64, 64, 3) uint8, or float32 in [0, 1].
            image: (H, W, 3) uint8 RGB, encoded PNG/JPEG bytes, or a file path; with keypoints.
            keypoints: (K, 2) pixel (x, y).
            depth: (H, W) float32 metres or uint16 raw units, or 16-bit PNG bytes / path; with intrinsics.
            intrinsics: dict or object with fx, fy, cx, cy, width, height.
            depth_scale: raw depth units per metre (server default 1000).
            patch_size: patch footprint in pixels, instead of depth.
        Returns:
            (N, D) float32 for patches; (descriptors (K, D) float32, valid (K,) bool) for an image.
        """
        request = _image_request(patches, image, keypoints, depth, intrinsics, depth_scale, patch_size)
        return _image_reply(self._call("DescribeImage", request, timeout), patches is None)

    def describe_points(self, patches=None, *, cloud=None, keypoints=None, voxel_size=None, radius=None, timeout=None):
        """Descriptors of point patches, or of cube patches of a cloud (one-chunk stream).

        Args:
            patches: (N, 1024, 6) float32, xyz normalised by the radius, rgb in [0, 1].
            cloud: (M, 6) float32 xyz metres + rgb in [0, 1] (or PLY bytes / path); with
                keypoints (K, 3) or voxel_size (m).
            radius: cube half side in metres (server default 0.15).
        Returns:
            (N, D) float32 for patches; (descriptors (L, D), keypoints (L, 3)) for a cloud.
        """
        request = _points_request(patches, cloud, keypoints, voxel_size, radius)

        def once():
            try:
                replies = list(self.stub.DescribePoints(iter([request]), timeout=self._timeout(timeout)))
            except grpc.RpcError as exc:
                raise _error(exc) from None
            if len(replies) != 1:
                raise LCDError(500, "INTERNAL", f"expected one reply, got {len(replies)}")
            return replies[0]

        return _points_reply(retry.call(self.retry, once), cloud is not None)

    def describe_points_stream(self, chunks: Iterable[Any], timeout: float | None = None) -> Iterator[Any]:
        """Stream chunks through one DescribePoints call; yields each chunk's result in order.

        chunks: arrays (N, 1024, 6) of point patches, or dicts {"cloud", "keypoints" |
        "voxel_size", "radius"}. Yields (N, D) arrays, or (descriptors, keypoints) for dicts.
        ``timeout`` bounds the whole stream (default: none). Not retried.
        """
        kinds: deque[bool] = deque()
        failure: list[BaseException] = []
        lock = threading.Lock()

        def requests():
            try:
                for chunk in chunks:
                    request, is_cloud = _chunk_request(chunk)
                    with lock:
                        kinds.append(is_cloud)
                    yield request
            except Exception as exc:  # noqa: BLE001 - raised on the caller's side below
                failure.append(exc)

        call = self.stub.DescribePoints(requests(), timeout=timeout)
        index = 0
        try:
            for reply in call:
                if reply.index != index:
                    raise LCDError(500, "INTERNAL", f"reply {reply.index} arrived where {index} was expected")
                with lock:
                    is_cloud = kinds.popleft()
                yield _points_reply(reply, is_cloud)
                index += 1
        except grpc.RpcError as exc:
            if failure:
                raise failure[0]
            raise _error(exc) from None
        finally:
            call.cancel()
        if failure:
            raise failure[0]

    def match(self, a, b, mutual: bool = True, ratio: float | None = None, max_distance: float | None = None, timeout=None) -> tuple[np.ndarray, np.ndarray]:
        """Nearest-neighbour matches of a (N, D) in b (M, D): matches (L, 2) int64, distances (L,) float32."""
        return _match_reply(self._call("Match", _match_request(a, b, mutual, ratio, max_distance), timeout))

    def reconstruct(self, descriptors, domain: str, timeout=None) -> np.ndarray:
        """Decode (N, D) descriptors to "image" patches (N, 64, 64, 3) or "points" patches (N, 1024, 6)."""
        reply = self._call("Reconstruct", lcd_pb2.ReconstructRequest(descriptors=to_tensor(descriptors), domain=domain), timeout)
        return from_tensor(reply.patches)

    def add_submap(self, id: str, cloud, metadata: dict | None = None, timeout=None) -> dict:
        """Store a submap of a (M, 6) cloud; returns its record (id, metadata, num_points, num_descriptors, ...)."""
        return _submap(self._call("AddSubmap", _submap_request(id, cloud, metadata), timeout))

    def list_submaps(self, timeout=None) -> list[dict]:
        return [_submap(s) for s in self._call("ListSubmaps", lcd_pb2.ListSubmapsRequest(), timeout).submaps]

    def get_submap(self, id: str, timeout=None) -> dict:
        return _submap(self._call("GetSubmap", lcd_pb2.GetSubmapRequest(id=id), timeout))

    def delete_submap(self, id: str, timeout=None) -> None:
        self._call("DeleteSubmap", lcd_pb2.DeleteSubmapRequest(id=id), timeout)

    def search_submaps(self, image, k: int = 5, patch_size: int | None = None, grid_step: int | None = None, timeout=None) -> list[dict]:
        """Submaps most similar to an image ((H, W, 3) uint8, bytes or path), best first:
        [{"id", "score", "metadata"}]. patch_size / grid_step: the image grid (server defaults)."""
        return _hits(self._call("SearchSubmaps", _search_request(image, k, patch_size, grid_step), timeout))

    def localize(self, image, intrinsics, *, submap_id: str | None = None, cloud=None, depth=None, depth_scale: float | None = None,
                 max_keypoints: int | None = None, patch_size: int | None = None, ratio: float | None = None,
                 reprojection_px: float | None = None, timeout=None) -> Localization:
        """The camera pose of an image in a stored submap or a given cloud; see :meth:`lcd.client.LCDClient.localize`."""
        request = _localize_request(image, intrinsics, submap_id, cloud, depth, depth_scale, max_keypoints, patch_size, ratio, reprojection_px)
        return _localization(self._call("Localize", request, timeout))

    def complete_depth(self, image, sparse_uv, sparse_z, intrinsics, *, grid: int | None = None, pose=None, timeout=None) -> np.ndarray:
        """Dense (H, W) float32 depth (0 = unknown) from sparse samples; see :meth:`lcd.client.LCDClient.complete_depth`."""
        return from_tensor(self._call("CompleteDepth", _depth_request(image, sparse_uv, sparse_z, intrinsics, grid, pose), timeout).depth)

    def model_card(self, timeout=None) -> dict:
        """The served model's card (model.json)."""
        return json.loads(self._call("GetModel", lcd_pb2.GetModelRequest(), timeout).card_json)

    def _health_status(self, service: str, timeout: float | None) -> int | None:
        try:
            raw = self._health(_health_request(service), timeout=self._timeout(timeout) or 5.0)
        except grpc.RpcError:
            return None
        return _health_status(raw)

    def health(self, timeout=None) -> bool:
        """True when the server answers (alive, ready or not)."""
        return self._health_status("", timeout) is not None

    def ready(self, timeout=None) -> bool:
        """True when the health service reports lcd.v1.LCD SERVING (models loaded and warmed)."""
        return self._health_status(SERVICE_NAME, timeout) == _SERVING


# -- async ------------------------------------------------------------------------------
class AsyncLCDGrpcClient(_Base):
    """asyncio gRPC client (``grpc.aio``); same methods as :class:`LCDGrpcClient`, awaitable."""

    def __init__(self, url: str = "localhost:50051", timeout: float | None = 30.0, retries: int | retry.Retry = 3, options: list | None = None):
        super().__init__(url, timeout, retries, options)
        self.channel = grpc.aio.insecure_channel(self.target, options=self.options)
        self.stub = lcd_pb2_grpc.LCDStub(self.channel)
        self._health = self.channel.unary_unary(_HEALTH_CHECK, request_serializer=None, response_deserializer=None)

    async def close(self) -> None:
        await self.channel.close()

    async def __aenter__(self) -> "AsyncLCDGrpcClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def _call(self, method: str, request: Any, timeout: float | None) -> Any:
        rpc = getattr(self.stub, method)

        async def once():
            try:
                return await rpc(request, timeout=self._timeout(timeout))
            except grpc.RpcError as exc:
                raise _error(exc) from None

        return await retry.acall(self.retry, once)

    async def describe_image(self, patches=None, *, image=None, keypoints=None, depth=None, intrinsics=None, depth_scale=None, patch_size=None, timeout=None):
        """See :meth:`LCDGrpcClient.describe_image`."""
        request = _image_request(patches, image, keypoints, depth, intrinsics, depth_scale, patch_size)
        return _image_reply(await self._call("DescribeImage", request, timeout), patches is None)

    async def describe_points(self, patches=None, *, cloud=None, keypoints=None, voxel_size=None, radius=None, timeout=None):
        """See :meth:`LCDGrpcClient.describe_points`."""
        request = _points_request(patches, cloud, keypoints, voxel_size, radius)

        async def once():
            try:
                call = self.stub.DescribePoints(iter([request]), timeout=self._timeout(timeout))
                replies = [reply async for reply in call]
            except grpc.RpcError as exc:
                raise _error(exc) from None
            if len(replies) != 1:
                raise LCDError(500, "INTERNAL", f"expected one reply, got {len(replies)}")
            return replies[0]

        return _points_reply(await retry.acall(self.retry, once), cloud is not None)

    async def describe_points_stream(self, chunks: Iterable[Any] | AsyncIterable[Any], timeout: float | None = None) -> AsyncIterator[Any]:
        """See :meth:`LCDGrpcClient.describe_points_stream`; ``chunks`` may be an async iterable."""
        kinds: deque[bool] = deque()
        failure: list[BaseException] = []

        async def requests():
            try:
                if hasattr(chunks, "__aiter__"):
                    async for chunk in chunks:
                        request, is_cloud = _chunk_request(chunk)
                        kinds.append(is_cloud)
                        yield request
                else:
                    for chunk in chunks:
                        request, is_cloud = _chunk_request(chunk)
                        kinds.append(is_cloud)
                        yield request
            except Exception as exc:  # noqa: BLE001 - raised on the caller's side below
                failure.append(exc)

        call = self.stub.DescribePoints(requests(), timeout=timeout)
        index = 0
        try:
            async for reply in call:
                if reply.index != index:
                    raise LCDError(500, "INTERNAL", f"reply {reply.index} arrived where {index} was expected")
                yield _points_reply(reply, kinds.popleft())
                index += 1
        except grpc.RpcError as exc:
            if failure:
                raise failure[0]
            raise _error(exc) from None
        finally:
            call.cancel()
        if failure:
            raise failure[0]

    async def match(self, a, b, mutual: bool = True, ratio: float | None = None, max_distance: float | None = None, timeout=None):
        return _match_reply(await self._call("Match", _match_request(a, b, mutual, ratio, max_distance), timeout))

    async def reconstruct(self, descriptors, domain: str, timeout=None) -> np.ndarray:
        reply = await self._call("Reconstruct", lcd_pb2.ReconstructRequest(descriptors=to_tensor(descriptors), domain=domain), timeout)
        return from_tensor(reply.patches)

    async def add_submap(self, id: str, cloud, metadata: dict | None = None, timeout=None) -> dict:
        return _submap(await self._call("AddSubmap", _submap_request(id, cloud, metadata), timeout))

    async def list_submaps(self, timeout=None) -> list[dict]:
        return [_submap(s) for s in (await self._call("ListSubmaps", lcd_pb2.ListSubmapsRequest(), timeout)).submaps]

    async def get_submap(self, id: str, timeout=None) -> dict:
        return _submap(await self._call("GetSubmap", lcd_pb2.GetSubmapRequest(id=id), timeout))

    async def delete_submap(self, id: str, timeout=None) -> None:
        await self._call("DeleteSubmap", lcd_pb2.DeleteSubmapRequest(id=id), timeout)

    async def search_submaps(self, image, k: int = 5, patch_size: int | None = None, grid_step: int | None = None, timeout=None) -> list[dict]:
        return _hits(await self._call("SearchSubmaps", _search_request(image, k, patch_size, grid_step), timeout))

    async def localize(self, image, intrinsics, *, submap_id: str | None = None, cloud=None, depth=None, depth_scale: float | None = None,
                       max_keypoints: int | None = None, patch_size: int | None = None, ratio: float | None = None,
                       reprojection_px: float | None = None, timeout=None) -> Localization:
        """See :meth:`LCDGrpcClient.localize`."""
        request = _localize_request(image, intrinsics, submap_id, cloud, depth, depth_scale, max_keypoints, patch_size, ratio, reprojection_px)
        return _localization(await self._call("Localize", request, timeout))

    async def complete_depth(self, image, sparse_uv, sparse_z, intrinsics, *, grid: int | None = None, pose=None, timeout=None) -> np.ndarray:
        """See :meth:`LCDGrpcClient.complete_depth`."""
        return from_tensor((await self._call("CompleteDepth", _depth_request(image, sparse_uv, sparse_z, intrinsics, grid, pose), timeout)).depth)

    async def model_card(self, timeout=None) -> dict:
        return json.loads((await self._call("GetModel", lcd_pb2.GetModelRequest(), timeout)).card_json)

    async def _health_status(self, service: str, timeout: float | None) -> int | None:
        try:
            raw = await self._health(_health_request(service), timeout=self._timeout(timeout) or 5.0)
        except grpc.RpcError:
            return None
        return _health_status(raw)

    async def health(self, timeout=None) -> bool:
        return await self._health_status("", timeout) is not None

    async def ready(self, timeout=None) -> bool:
        return await self._health_status(SERVICE_NAME, timeout) == _SERVING
