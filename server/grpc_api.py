"""gRPC transport: the ``lcd.v1.LCD`` service over :class:`~lcd.server.service.Service`.

Data flow: image or cloud -> patch extraction -> micro-batcher -> ONNX session -> unit
descriptors -> matching / FAISS -> reply. This module only translates: protobuf
messages <-> numpy arrays, the call's gRPC deadline -> the service's absolute
``time.monotonic()`` deadline, and :class:`~lcd.server.errors.ServiceError` -> its
``grpc_code`` (the one table in ``errors.py``). A cancelled call cancels the awaiting
coroutine, so the batcher drops its rows before they run.

API (used by ``app.py``)::

    grpc_server = create_grpc_server(service, settings)  # bound, not started
    grpc_server.port                  # the bound port (settings.grpc_port, or the free one when 0)
    await grpc_server.start()         # health NOT_SERVING until set_serving(True)
    await grpc_server.set_serving(True)   # once the models are warmed up
    await grpc_server.stop(grace)     # health NOT_SERVING, refuse new calls, let in-flight ones
                                      # finish for up to `grace` s, then cancel the rest
    grpc_server.server                # the underlying grpc.aio.Server

Besides ``lcd.v1.LCD`` the server answers ``grpc.health.v1.Health`` (overall "" and
"lcd.v1.LCD") and server reflection. Messages over ``settings.grpc_max_receive_bytes``
are refused by gRPC itself with RESOURCE_EXHAUSTED.
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import time
from typing import TYPE_CHECKING, Any, AsyncIterator, Callable

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from lcd import arrays
from lcd.v1 import lcd_pb2, lcd_pb2_grpc

from .errors import Internal, InvalidInput, ServiceError

if TYPE_CHECKING:
    from .service import Service
    from .settings import Settings

log = logging.getLogger("lcd.server")

SERVICE_NAME = lcd_pb2.DESCRIPTOR.services_by_name["LCD"].full_name  # "lcd.v1.LCD"
STREAM_WINDOW = 8  # chunks of one DescribePoints stream in flight at once


# -- messages <-> numpy -----------------------------------------------------------------
def to_tensor(array: np.ndarray) -> lcd_pb2.Tensor:
    """numpy array -> Tensor (little-endian, C order)."""
    array = np.asarray(array)
    data = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return lcd_pb2.Tensor(dtype=array.dtype.name, shape=list(array.shape), data=data.tobytes())


def from_tensor(tensor: lcd_pb2.Tensor, name: str) -> np.ndarray:
    """Tensor -> numpy array; a malformed one is InvalidInput naming the field."""
    if not tensor.dtype:
        raise InvalidInput(f"{name}: missing (a Tensor needs dtype, shape and data)")
    try:
        return arrays.from_bytes(tensor.data, tensor.dtype, list(tensor.shape), name)
    except (arrays.ArrayFormatError, ValueError) as exc:
        raise InvalidInput(str(exc)) from None


def _image(request, oneof: str, rpc: str):
    """The request's encoded ``image`` bytes (the service decodes them off the event loop) or ``image_array``."""
    which = request.WhichOneof(oneof)
    if which is None:
        raise InvalidInput(f"{rpc} needs image or image_array")
    return request.image if which == "image" else from_tensor(request.image_array, "image_array")


def _optional(message: Any, field: str) -> Any:
    return getattr(message, field) if message.HasField(field) else None


def _metadata(text: str, name: str) -> dict:
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidInput(f"{name} is not valid JSON ({exc})") from None
    if not isinstance(value, dict):
        raise InvalidInput(f"{name} must be a JSON object, got {type(value).__name__}")
    return value


def _submap(record: dict) -> lcd_pb2.Submap:
    return lcd_pb2.Submap(
        id=str(record.get("id", "")),
        metadata_json=json.dumps(record.get("metadata", {})),
        num_points=int(record.get("num_points", 0)),
        num_descriptors=int(record.get("num_descriptors", 0)),
        info_json=json.dumps(record, default=str),
    )


def _deadline(context: grpc.aio.ServicerContext) -> float | None:
    """The client's deadline as an absolute ``time.monotonic()`` value (None: the server default)."""
    remaining = context.time_remaining()
    return None if remaining is None else time.monotonic() + remaining


# -- error translation ------------------------------------------------------------------
async def _abort(context: grpc.aio.ServicerContext, err: ServiceError) -> None:
    trailing = ()
    retry_after = getattr(err, "retry_after", None)
    if retry_after is not None:
        trailing = (("retry-after", str(retry_after)),)
    await context.abort(getattr(grpc.StatusCode, err.grpc_code), err.message, trailing_metadata=trailing)


def _translate_error(exc: Exception) -> ServiceError:
    if isinstance(exc, ServiceError):
        return exc
    log.exception("unhandled error in a gRPC call", exc_info=exc)
    return Internal(f"internal error: {type(exc).__name__}")  # as REST: details go to the log, not the client


def _unary(method: Callable) -> Callable:
    """Wrap a unary handler: ServiceError -> abort with its code; count the call."""

    @functools.wraps(method)
    async def handler(self: "LCDServicer", request: Any, context: grpc.aio.ServicerContext) -> Any:
        code = "OK"
        try:
            return await method(self, request, context)
        except asyncio.CancelledError:  # the client went away: the awaited batcher request is dropped
            code = "CANCELLED"
            raise
        except Exception as exc:  # noqa: BLE001 - every failure becomes a status
            if _is_abort(exc):
                raise
            err = _translate_error(exc)
            code = err.grpc_code
            await _abort(context, err)
        finally:
            self._count(method.__name__, code)

    return handler


def _is_abort(exc: BaseException) -> bool:
    return isinstance(exc, grpc.aio.AbortError)  # raised by context.abort() itself


# -- the service ------------------------------------------------------------------------
class LCDServicer(lcd_pb2_grpc.LCDServicer):
    """``lcd.v1.LCD`` handlers; each translates and calls one :class:`Service` method."""

    def __init__(self, service: "Service", window: int = STREAM_WINDOW):
        self.service = service
        self.window = window

    @property
    def _model(self) -> str:
        return self.service.model_name

    def _count(self, method: str, code: str) -> None:
        metrics = getattr(self.service, "metrics", None)
        if metrics is not None and hasattr(metrics, "grpc_requests"):
            metrics.grpc_requests.labels(method=method, code=code).inc()

    @_unary
    async def DescribeImage(self, request: lcd_pb2.DescribeImageRequest, context) -> lcd_pb2.DescribeImageReply:
        deadline = _deadline(context)
        which = request.WhichOneof("input")
        if which == "patches":
            descriptors = await self.service.describe_image_patches(from_tensor(request.patches, "patches"), deadline=deadline)
            return lcd_pb2.DescribeImageReply(model=self._model, descriptors=to_tensor(descriptors))
        if which is None:
            raise InvalidInput("DescribeImage needs patches, image or image_array")
        # encoded bytes go to the service as they are: it decodes them off the event loop
        image = request.image if which == "image" else from_tensor(request.image_array, "image_array")
        if not request.HasField("keypoints"):
            raise InvalidInput("keypoints (K, 2) are required with an image")
        keypoints = from_tensor(request.keypoints, "keypoints")
        which_depth = request.WhichOneof("depth_input")
        depth = None
        if which_depth == "depth_png":
            depth = request.depth_png
        elif which_depth == "depth":
            depth = from_tensor(request.depth, "depth")
        kwargs = {}
        if request.HasField("depth_scale"):
            kwargs["depth_scale"] = request.depth_scale
        intrinsics = _intrinsics(request.intrinsics) if request.HasField("intrinsics") else None
        descriptors, valid = await self.service.describe_image(
            image, keypoints, depth=depth, intrinsics=intrinsics, patch_size=_optional(request, "patch_size"), deadline=deadline, **kwargs
        )
        return lcd_pb2.DescribeImageReply(model=self._model, descriptors=to_tensor(descriptors), valid=np.asarray(valid, bool).tolist())

    async def _describe_chunk(self, request: lcd_pb2.DescribePointsRequest, index: int, deadline: float | None) -> lcd_pb2.DescribePointsReply:
        try:
            return await self._describe_one(request, index, deadline)
        except ServiceError as err:
            err.message = f"chunk {index}: {err.message}"  # which chunk of the stream failed
            raise

    async def _describe_one(self, request: lcd_pb2.DescribePointsRequest, index: int, deadline: float | None) -> lcd_pb2.DescribePointsReply:
        which = request.WhichOneof("input")
        if which == "patches":
            descriptors = await self.service.describe_point_patches(from_tensor(request.patches, "patches"), deadline=deadline)
            return lcd_pb2.DescribePointsReply(model=self._model, descriptors=to_tensor(descriptors), index=index)
        if which is None:
            raise InvalidInput("DescribePoints needs patches, cloud or cloud_ply")
        keypoints = from_tensor(request.keypoints, "keypoints") if request.HasField("keypoints") else None
        kwargs = {}
        if request.HasField("radius"):
            kwargs["radius"] = request.radius
        descriptors, used = await self.service.describe_cloud(
            request.cloud_ply if which == "cloud_ply" else from_tensor(request.cloud, "cloud"), keypoints, voxel_size=_optional(request, "voxel_size"), deadline=deadline, **kwargs
        )
        return lcd_pb2.DescribePointsReply(model=self._model, descriptors=to_tensor(descriptors), keypoints=to_tensor(used), index=index)

    async def DescribePoints(self, request_iterator: AsyncIterator[lcd_pb2.DescribePointsRequest], context) -> AsyncIterator[lcd_pb2.DescribePointsReply]:
        """Up to ``window`` chunks run at once (so the batcher can coalesce them); replies
        leave in request order. The first failing chunk ends the stream with its status."""
        deadline = _deadline(context)
        window: asyncio.Queue = asyncio.Queue(maxsize=self.window)
        code = "OK"

        async def produce() -> None:
            index = 0
            try:
                async for request in request_iterator:
                    await window.put(asyncio.ensure_future(self._describe_chunk(request, index, deadline)))
                    index += 1
            except Exception as exc:  # noqa: BLE001 - reading the stream failed; report it in order
                future = asyncio.get_running_loop().create_future()
                future.set_exception(exc)
                await window.put(future)
            await window.put(None)

        producer = asyncio.ensure_future(produce())
        try:
            while True:
                task = await window.get()
                if task is None:
                    break
                try:
                    reply = await task
                except asyncio.CancelledError:
                    raise
                except Exception as exc:  # noqa: BLE001
                    err = _translate_error(exc)
                    code = err.grpc_code
                    await _abort(context, err)
                yield reply
        except asyncio.CancelledError:
            code = "CANCELLED"
            raise
        finally:
            producer.cancel()
            while not window.empty():
                task = window.get_nowait()
                if task is None:
                    continue
                if task.done():
                    if not task.cancelled():
                        task.exception()  # mark it retrieved: the stream already ended with the first error
                else:
                    task.cancel()
            self._count("DescribePoints", code)

    @_unary
    async def Match(self, request: lcd_pb2.MatchRequest, context) -> lcd_pb2.MatchReply:
        a = from_tensor(request.a, "a")
        b = from_tensor(request.b, "b")
        mutual = request.mutual if request.HasField("mutual") else True
        matches, distances = await self.service.amatch(a, b, mutual=mutual, ratio=_optional(request, "ratio"), max_distance=_optional(request, "max_distance"))
        return lcd_pb2.MatchReply(matches=to_tensor(np.asarray(matches, np.int64)), distances=to_tensor(np.asarray(distances, np.float32)))

    @_unary
    async def Reconstruct(self, request: lcd_pb2.ReconstructRequest, context) -> lcd_pb2.ReconstructReply:
        patches = await self.service.reconstruct(from_tensor(request.descriptors, "descriptors"), request.domain, deadline=_deadline(context))
        return lcd_pb2.ReconstructReply(model=self._model, patches=to_tensor(patches))

    @_unary
    async def AddSubmap(self, request: lcd_pb2.AddSubmapRequest, context) -> lcd_pb2.Submap:
        record = await self.service.add_submap(
            request.id, from_tensor(request.cloud, "cloud"), _metadata(request.metadata_json, "metadata_json"), deadline=_deadline(context)
        )
        return _submap(record)

    @_unary
    async def ListSubmaps(self, request: lcd_pb2.ListSubmapsRequest, context) -> lcd_pb2.ListSubmapsReply:
        return lcd_pb2.ListSubmapsReply(submaps=[_submap(r) for r in self.service.list_submaps()])

    @_unary
    async def GetSubmap(self, request: lcd_pb2.GetSubmapRequest, context) -> lcd_pb2.Submap:
        return _submap(self.service.get_submap(request.id))

    @_unary
    async def DeleteSubmap(self, request: lcd_pb2.DeleteSubmapRequest, context) -> lcd_pb2.DeleteSubmapReply:
        await self.service.delete_submap(request.id)
        return lcd_pb2.DeleteSubmapReply()

    @_unary
    async def SearchSubmaps(self, request: lcd_pb2.SearchSubmapsRequest, context) -> lcd_pb2.SearchSubmapsReply:
        image = _image(request, "input", "SearchSubmaps")
        hits = await self.service.search_submaps(
            image, request.k or 5, deadline=_deadline(context), patch_size=_optional(request, "patch_size"), grid_step=_optional(request, "grid_step")
        )
        return lcd_pb2.SearchSubmapsReply(
            hits=[lcd_pb2.SearchHit(id=str(h["id"]), score=float(h["score"]), metadata_json=json.dumps(h.get("metadata", {}))) for h in hits]
        )

    @_unary
    async def Localize(self, request: lcd_pb2.LocalizeRequest, context) -> lcd_pb2.LocalizeReply:
        image = _image(request, "image_input", "Localize")
        which_map = request.WhichOneof("map")
        submap_id = request.submap_id if which_map == "submap_id" else None
        cloud = None
        if which_map == "cloud":
            cloud = from_tensor(request.cloud, "cloud")
        elif which_map == "cloud_ply":
            cloud = request.cloud_ply
        which_depth = request.WhichOneof("depth_input")
        depth = request.depth_png if which_depth == "depth_png" else (from_tensor(request.depth, "depth") if which_depth == "depth" else None)
        kwargs = {"depth_scale": request.depth_scale} if request.HasField("depth_scale") else {}
        result = await self.service.localize(
            image, _intrinsics(request.intrinsics) if request.HasField("intrinsics") else None, submap_id=submap_id, cloud=cloud,
            max_keypoints=_optional(request, "max_keypoints"), patch_size=_optional(request, "patch_size"), ratio=_optional(request, "ratio"),
            reprojection_px=_optional(request, "reprojection_px"), depth=depth, deadline=_deadline(context), **kwargs,
        )
        reply = lcd_pb2.LocalizeReply(
            model=self._model, success=bool(result["success"]), reason=str(result["reason"]),
            num_keypoints=int(result["num_keypoints"]), num_points=int(result["num_points"]), num_matches=int(result["num_matches"]),
            num_inliers=int(result["num_inliers"]), uv=to_tensor(result["uv"]), xyz=to_tensor(result["xyz"]), inliers=to_tensor(result["inliers"]),
        )
        if result["pose"] is not None:
            reply.pose.CopyFrom(to_tensor(result["pose"]))
        return reply

    @_unary
    async def CompleteDepth(self, request: lcd_pb2.CompleteDepthRequest, context) -> lcd_pb2.CompleteDepthReply:
        image = _image(request, "image_input", "CompleteDepth")
        for field in ("sparse_uv", "sparse_z"):
            if not request.HasField(field):
                raise InvalidInput(f"CompleteDepth needs {field}")
        depth = await self.service.complete_depth(
            image, from_tensor(request.sparse_uv, "sparse_uv"), from_tensor(request.sparse_z, "sparse_z"),
            _intrinsics(request.intrinsics) if request.HasField("intrinsics") else None, grid=_optional(request, "grid"),
            pose=from_tensor(request.pose, "pose") if request.HasField("pose") else None, deadline=_deadline(context),
        )
        return lcd_pb2.CompleteDepthReply(model=self._model, depth=to_tensor(depth))

    @_unary
    async def GetModel(self, request: lcd_pb2.GetModelRequest, context) -> lcd_pb2.ModelCard:
        card = self.service.card
        return lcd_pb2.ModelCard(
            name=str(card.get("name", "")),
            descriptor_dim=int(card.get("descriptor_dim", 0)),
            trained=bool(card.get("trained", False)),
            card_json=json.dumps(card, default=str),
        )


def _intrinsics(message: lcd_pb2.Intrinsics) -> dict:
    """{fx, fy, cx, cy[, width, height]}: a zero width/height means the image's size."""
    out = {"fx": message.fx, "fy": message.fy, "cx": message.cx, "cy": message.cy}
    if message.width or message.height:
        out.update(width=message.width, height=message.height)
    return out


# -- the server -------------------------------------------------------------------------
class GrpcServer:
    """A bound (not yet started) ``grpc.aio.Server`` with its health servicer; see the module docstring."""

    def __init__(self, server: grpc.aio.Server, health_servicer: health.aio.HealthServicer, port: int, servicer: LCDServicer):
        self.server = server
        self.health = health_servicer
        self.port = port
        self.servicer = servicer
        self.serving = False

    async def start(self) -> None:
        await self.set_serving(self.serving)
        await self.server.start()

    async def set_serving(self, serving: bool) -> None:
        """Health of "" and "lcd.v1.LCD": SERVING once warmed up, NOT_SERVING otherwise."""
        self.serving = bool(serving)
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", SERVICE_NAME):
            await self.health.set(name, status)

    async def stop(self, grace: float | None) -> None:
        """Drain: NOT_SERVING for good, new calls refused, in-flight calls get ``grace`` s."""
        self.serving = False
        await self.health.enter_graceful_shutdown()
        await self.server.stop(grace)

    async def wait_for_termination(self, timeout: float | None = None) -> bool:
        return await self.server.wait_for_termination(timeout)


def _address(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host and not host.startswith("[") else f"{host}:{port}"


def create_grpc_server(service: "Service", settings: "Settings") -> GrpcServer:
    """The gRPC server of ``service``, bound to ``settings.host:settings.grpc_port``, not started.

    Args:
        service: the :class:`~lcd.server.service.Service` REST uses too.
        settings: uses ``host``, ``grpc_port`` (0 picks a free port, see ``.port``) and
            ``grpc_max_receive_bytes``.

    Returns:
        :class:`GrpcServer`; health reports NOT_SERVING until ``await set_serving(True)``.

    Raises:
        RuntimeError: the address cannot be bound (e.g. the port is taken).
    """
    options = [
        ("grpc.max_receive_message_length", int(settings.grpc_max_receive_bytes)),
        ("grpc.max_send_message_length", -1),
        # fail loudly on a taken port instead of sharing it with another process
        ("grpc.so_reuseport", 0),
    ]
    server = grpc.aio.server(options=options)
    servicer = LCDServicer(service)
    lcd_pb2_grpc.add_LCDServicer_to_server(servicer, server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection((SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
    address = _address(settings.host, settings.grpc_port)
    try:
        port = server.add_insecure_port(address)
    except RuntimeError as exc:
        raise RuntimeError(f"cannot bind gRPC to {address}: {exc}") from None
    if port == 0:
        raise RuntimeError(f"cannot bind gRPC to {address}")
    return GrpcServer(server, health_servicer, port, servicer)
