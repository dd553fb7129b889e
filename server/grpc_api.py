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

Besides ``lcd.v1.LCD`` the server answers the Open Inference Protocol's
``inference.GRPCInferenceService`` (:mod:`lcd.server.oip.grpc_api`), ``grpc.health.v1.Health``
(overall "" and "lcd.v1.LCD") and server reflection (of ``lcd.v1.LCD`` and health). Messages over ``settings.grpc_max_receive_bytes``
are refused by gRPC itself with RESOURCE_EXHAUSTED.
"""

from __future__ import annotations

import asyncio
import json
import logging

from typing import TYPE_CHECKING, Any, AsyncIterator

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from lcd.codec import from_struct, from_tensor, to_struct, to_tensor
from lcd.v1 import lcd_pb2, lcd_pb2_grpc

from lcd.errors import InvalidInput, ServiceError

from . import rpc
from .auth import ANONYMOUS, Keys, grpc_caller, grpc_site
from .tracking import FrameIn, open_session

if TYPE_CHECKING:
    from .service import Service
    from .settings import Settings

log = logging.getLogger("lcd.server")

SERVICE_NAME = lcd_pb2.DESCRIPTOR.services_by_name["LCD"].full_name  # "lcd.v1.LCD"
STREAM_WINDOW = 8  # chunks of one DescribePoints stream in flight at once


# -- messages <-> numpy (the codec is lcd.codec, shared with the SDK) --------------------
def _image(request, oneof: str, rpc: str):
    """The request's encoded ``image`` bytes (the service decodes them off the event loop) or ``image_array``."""
    which = request.WhichOneof(oneof)
    if which is None:
        raise InvalidInput(f"{rpc} needs image or image_array")
    return request.image if which == "image" else from_tensor(request.image_array, "image_array")


def _optional(message: Any, field: str) -> Any:
    return getattr(message, field) if message.HasField(field) else None


def _tensor(message: Any, field: str) -> np.ndarray | None:
    return from_tensor(getattr(message, field), field) if message.HasField(field) else None


def _depth(request) -> Any:
    which = request.WhichOneof("depth_input")
    if which == "depth_png":
        return request.depth_png
    return from_tensor(request.depth, "depth") if which == "depth" else None


def _submap(record: dict) -> lcd_pb2.Submap:
    return lcd_pb2.Submap(
        id=str(record.get("id", "")), metadata=to_struct(record.get("metadata", {})), num_points=int(record.get("num_points", 0)),
        num_descriptors=int(record.get("num_descriptors", 0)), info=to_struct(json.loads(json.dumps(record, default=str))),
        site=str(record.get("site") or "default"),
    )  # fmt: skip


def _keyframe(kf: lcd_pb2.Keyframe, index: int) -> dict:
    """A keyframe as the service takes it: encoded bytes or arrays, pose, intrinsics."""
    name = f"keyframes[{index}]"
    color = {"color": lambda: kf.color, "color_array": lambda: from_tensor(kf.color_array, f"{name}.color_array")}.get(kf.WhichOneof("color_input"), lambda: None)()
    depth = {"depth_png": lambda: kf.depth_png, "depth": lambda: from_tensor(kf.depth, f"{name}.depth")}.get(kf.WhichOneof("depth_input"), lambda: None)()
    return {
        "color": color, "depth": depth, "pose": from_tensor(kf.pose, f"{name}.pose") if kf.HasField("pose") else None,
        "intrinsics": _intrinsics(kf.intrinsics) if kf.HasField("intrinsics") else None, "depth_scale": _optional(kf, "depth_scale"),
    }  # fmt: skip


def _track_config(config: lcd_pb2.TrackConfig) -> dict:
    out = {"intrinsics": _intrinsics(config.intrinsics) if config.HasField("intrinsics") else None, "submaps": list(config.submaps)}
    for field in ("method", "candidates"):
        if config.HasField(field):
            out[field] = getattr(config, field)
    out["site"] = config.site
    return out


def _track_frame(message: Any) -> FrameIn:
    """A TrackRequest after the config as a :class:`FrameIn` (an unreadable one carries its error)."""
    try:
        if isinstance(message, rpc.Malformed):
            raise InvalidInput(message.message)
        if message.WhichOneof("message") != "frame":
            raise InvalidInput("every Track message after the first (the TrackConfig) must be a TrackFrame")
        frame = message.frame
        return FrameIn(_image(frame, "image_input", "a TrackFrame"), _optional(frame, "timestamp"),
                       _intrinsics(frame.intrinsics) if frame.HasField("intrinsics") else None, depth=_depth(frame),
                       depth_scale=_optional(frame, "depth_scale"))  # fmt: skip
    except ServiceError as err:
        return FrameIn(error=err)


def _track_reply(reply: dict) -> lcd_pb2.TrackReply:
    out = lcd_pb2.TrackReply(
        index=reply["index"], state=reply["state"], num_inliers=reply["num_inliers"], num_matches=reply["num_matches"], reason=reply["reason"],
        submap_id=reply["submap_id"] or "", server_ms=reply["server_ms"], dropped=reply["dropped"], dropped_total=reply["dropped_total"],
        error_code=reply["error_code"], session=reply["session"],
    )  # fmt: skip
    if reply["pose"] is not None:
        out.pose.CopyFrom(to_tensor(np.asarray(reply["pose"], np.float64)))
    if reply["timestamp"] is not None:
        out.timestamp = reply["timestamp"]
    if reply.get("fitness") is not None:
        out.fitness = reply["fitness"]
    return out


def _intrinsics(message: lcd_pb2.Intrinsics) -> dict:
    """{fx, fy, cx, cy[, width, height]}: a zero width/height means the image's size."""
    out = {"fx": message.fx, "fy": message.fy, "cx": message.cx, "cy": message.cy}
    if message.width or message.height:
        out.update(width=message.width, height=message.height)
    return out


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

    @rpc.unary
    async def DescribeImage(self, request: lcd_pb2.DescribeImageRequest, context) -> lcd_pb2.DescribeImageReply:
        deadline = rpc.deadline(context)
        which = request.WhichOneof("input")
        if which == "patches":
            descriptors = await self.service.describe_image_patches(from_tensor(request.patches, "patches"), deadline=deadline)
            return lcd_pb2.DescribeImageReply(model=self._model, descriptors=to_tensor(descriptors))
        if which is None:
            raise InvalidInput("DescribeImage needs patches, image or image_array")
        image = _image(request, "input", "DescribeImage")
        if not request.HasField("keypoints"):
            raise InvalidInput("keypoints (K, 2) are required with an image")
        descriptors, valid = await self.service.describe_image(
            image, from_tensor(request.keypoints, "keypoints"), depth=_depth(request),
            intrinsics=_intrinsics(request.intrinsics) if request.HasField("intrinsics") else None,
            patch_size=_optional(request, "patch_size"), depth_scale=_optional(request, "depth_scale"), deadline=deadline,
        )  # fmt: skip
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
        cloud = request.cloud_ply if which == "cloud_ply" else from_tensor(request.cloud, "cloud")
        descriptors, keypoints, valid = await self.service.describe_cloud(
            cloud, _tensor(request, "keypoints"), voxel_size=_optional(request, "voxel_size"), radius=_optional(request, "radius"),
            axes=_tensor(request, "axes"), deadline=deadline,
        )  # fmt: skip
        return lcd_pb2.DescribePointsReply(model=self._model, descriptors=to_tensor(descriptors), keypoints=to_tensor(keypoints),
                                           valid=np.asarray(valid, bool).tolist(), index=index)  # fmt: skip

    async def DescribePoints(self, request_iterator: AsyncIterator[lcd_pb2.DescribePointsRequest], context) -> AsyncIterator[lcd_pb2.DescribePointsReply]:
        """Up to ``window`` chunks run at once (so the batcher can coalesce them); replies
        leave in request order. The first failing chunk ends the stream with its status."""
        with self.service.track():
            async for reply in self._describe_stream(request_iterator, context):
                yield reply

    async def _describe_stream(self, request_iterator, context) -> AsyncIterator[lcd_pb2.DescribePointsReply]:
        deadline = rpc.deadline(context)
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
                    err = rpc.translate_error(exc)
                    code = err.grpc_code
                    await rpc.abort(context, err)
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

    @rpc.unary
    async def Match(self, request: lcd_pb2.MatchRequest, context) -> lcd_pb2.MatchReply:
        matches, distances = await self.service.amatch(
            from_tensor(request.a, "a"), from_tensor(request.b, "b"), mutual=_optional(request, "mutual"), ratio=_optional(request, "ratio"),
            max_distance=_optional(request, "max_distance"), deadline=rpc.deadline(context),
        )  # fmt: skip
        return lcd_pb2.MatchReply(matches=to_tensor(np.asarray(matches, np.int64)), distances=to_tensor(np.asarray(distances, np.float32)))

    @rpc.unary
    async def Reconstruct(self, request: lcd_pb2.ReconstructRequest, context) -> lcd_pb2.ReconstructReply:
        patches = await self.service.reconstruct(from_tensor(request.descriptors, "descriptors"), request.domain, deadline=rpc.deadline(context))
        return lcd_pb2.ReconstructReply(model=self._model, patches=to_tensor(patches))

    def _site(self, request: Any, context) -> str:
        """The request's site, checked against its key (PERMISSION_DENIED naming it)."""
        return grpc_site(self.service.keys, context, request.site, self.service.metrics)

    @rpc.unary
    async def AddSubmap(self, request: lcd_pb2.AddSubmapRequest, context) -> lcd_pb2.Submap:
        site = self._site(request, context)
        keyframes = [_keyframe(kf, i) for i, kf in enumerate(request.keyframes)] or None
        cloud = from_tensor(request.cloud, "cloud") if request.HasField("cloud") or keyframes is None else None
        record = await self.service.add_submap(
            request.id, cloud, from_struct(request.metadata), axes=_tensor(request, "axes"), deadline=rpc.deadline(context), keyframes=keyframes,
            writer=grpc_caller(context), site=site,
        )
        return _submap(record)

    @rpc.unary
    async def ListSubmaps(self, request: lcd_pb2.ListSubmapsRequest, context) -> lcd_pb2.ListSubmapsReply:
        site = self._site(request, context)
        return lcd_pb2.ListSubmapsReply(submaps=[_submap(r) for r in await self.service.list_submaps(site)])

    @rpc.unary
    async def GetSubmap(self, request: lcd_pb2.GetSubmapRequest, context) -> lcd_pb2.Submap:
        site = self._site(request, context)
        return _submap(await self.service.get_submap(request.id, site))

    @rpc.unary
    async def DeleteSubmap(self, request: lcd_pb2.DeleteSubmapRequest, context) -> lcd_pb2.DeleteSubmapReply:
        await self.service.delete_submap(request.id, self._site(request, context))
        return lcd_pb2.DeleteSubmapReply()

    @rpc.unary
    async def ListSites(self, request: lcd_pb2.ListSitesRequest, context) -> lcd_pb2.ListSitesReply:
        metadata = dict(context.invocation_metadata() or ())
        principal = self.service.keys.identify(Keys.bearer(metadata.get("authorization"))) or ANONYMOUS
        sites = await self.service.list_sites(principal.sites)
        return lcd_pb2.ListSitesReply(sites=[lcd_pb2.SiteInfo(**s) for s in sites])

    @rpc.unary
    async def DeleteSite(self, request: lcd_pb2.DeleteSiteRequest, context) -> lcd_pb2.DeleteSiteReply:
        site = self._site(request, context)
        return lcd_pb2.DeleteSiteReply(site=site, deleted=await self.service.delete_site(site, request.confirm))

    @rpc.unary
    async def GetSubmapCloud(self, request: lcd_pb2.GetSubmapCloudRequest, context) -> lcd_pb2.SubmapCloud:
        points, total = await self.service.submap_cloud(request.id, _optional(request, "max_points"), self._site(request, context))
        return lcd_pb2.SubmapCloud(id=request.id, total=total, points=to_tensor(points))

    @rpc.unary
    async def GetSubmapKeyframes(self, request: lcd_pb2.GetSubmapKeyframesRequest, context) -> lcd_pb2.SubmapKeyframes:
        views = await self.service.submap_keyframes(request.id, self._site(request, context))
        return lcd_pb2.SubmapKeyframes(id=request.id, keyframes=[
            lcd_pb2.KeyframeView(pose=to_tensor(v["pose"]), intrinsics=lcd_pb2.Intrinsics(**v["intrinsics"]), thumbnail=v["thumbnail"]) for v in views
        ])  # fmt: skip

    @rpc.unary
    async def SearchSubmaps(self, request: lcd_pb2.SearchSubmapsRequest, context) -> lcd_pb2.SearchSubmapsReply:
        site = self._site(request, context)
        hits = await self.service.search_submaps(
            _image(request, "input", "SearchSubmaps"), _optional(request, "k"), patch_size=_optional(request, "patch_size"),
            grid_step=_optional(request, "grid_step"), deadline=rpc.deadline(context), site=site,
        )  # fmt: skip
        return lcd_pb2.SearchSubmapsReply(hits=[lcd_pb2.SearchHit(id=str(h["id"]), score=float(h["score"]), metadata=to_struct(h.get("metadata", {}))) for h in hits])

    @rpc.unary
    async def Localize(self, request: lcd_pb2.LocalizeRequest, context) -> lcd_pb2.LocalizeReply:
        which_map = request.WhichOneof("map")
        site = self._site(request, context)
        cloud = {"cloud": lambda: from_tensor(request.cloud, "cloud"), "cloud_ply": lambda: request.cloud_ply}.get(which_map, lambda: None)()
        loc = await self.service.localize(
            _image(request, "image_input", "Localize"), _intrinsics(request.intrinsics) if request.HasField("intrinsics") else None,
            submap_id=request.submap_id if which_map == "submap_id" else None, cloud=cloud, axes=_tensor(request, "axes"),
            max_keypoints=_optional(request, "max_keypoints"), patch_size=_optional(request, "patch_size"), ratio=_optional(request, "ratio"),
            reprojection_px=_optional(request, "reprojection_px"), depth=_depth(request), depth_scale=_optional(request, "depth_scale"),
            method=_optional(request, "method"), candidates=_optional(request, "candidates"), deadline=rpc.deadline(context),
            retrieval=_optional(request, "retrieval"), site=site,
        )  # fmt: skip
        reply = lcd_pb2.LocalizeReply(
            model=self._model, success=loc.success, reason=loc.reason, num_keypoints=loc.num_keypoints, num_points=loc.num_points,
            num_matches=loc.num_matches, num_inliers=loc.num_inliers, uv=to_tensor(loc.uv), xyz=to_tensor(loc.xyz), inliers=to_tensor(loc.inliers),
            submap_id=loc.submap_id or "", method=loc.method or "",
            candidates=[lcd_pb2.LocalizeCandidate(**{k: v for k, v in c.as_dict().items() if v is not None}) for c in loc.candidates],
            fitness=loc.fitness, inlier_rmse=loc.inlier_rmse,
        )  # fmt: skip
        if loc.thresholds is not None:
            reply.thresholds.CopyFrom(lcd_pb2.RegistrationThresholds(**loc.thresholds))
        if loc.pose is not None:
            reply.pose.CopyFrom(to_tensor(loc.pose))
        return reply

    @rpc.unary
    async def CompleteDepth(self, request: lcd_pb2.CompleteDepthRequest, context) -> lcd_pb2.CompleteDepthReply:
        image = _image(request, "image_input", "CompleteDepth")
        for field in ("sparse_uv", "sparse_z"):
            if not request.HasField(field):
                raise InvalidInput(f"CompleteDepth needs {field}")
        depth = await self.service.complete_depth(
            image, from_tensor(request.sparse_uv, "sparse_uv"), from_tensor(request.sparse_z, "sparse_z"),
            _intrinsics(request.intrinsics) if request.HasField("intrinsics") else None, grid=_optional(request, "grid"),
            pose=_tensor(request, "pose"), deadline=rpc.deadline(context),
        )  # fmt: skip
        return lcd_pb2.CompleteDepthReply(model=self._model, depth=to_tensor(depth))

    async def Track(self, request_iterator: AsyncIterator[Any], context) -> AsyncIterator[lcd_pb2.TrackReply]:
        """A tracking session (:mod:`lcd.server.tracking`): the first message configures it, each later one is a
        frame; replies come as frames are processed. A frame that cannot be read is answered with state "error"
        and the stream goes on; a bad first message, a full server or an idle stream ends it with its status."""
        code, session, reader = "OK", None, None
        try:
            with self.service.track():
                first = await anext(aiter(request_iterator), None)
                if first is None:
                    return
                if isinstance(first, rpc.Malformed):
                    raise InvalidInput(first.message)
                if first.WhichOneof("message") != "config":
                    raise InvalidInput("the first message of a Track stream must be a TrackConfig (the camera's intrinsics)")
                config = _track_config(first.config)
                config["site"] = grpc_site(self.service.keys, context, config["site"], self.service.metrics)
                session = await open_session(self.service, config)

                async def read() -> None:
                    try:
                        async for message in request_iterator:
                            session.put(_track_frame(message))
                    finally:
                        session.end()

                reader = asyncio.ensure_future(read())
                async for reply in session.replies():
                    yield _track_reply(reply)
        except asyncio.CancelledError:
            code = "CANCELLED"
            raise
        except Exception as exc:  # noqa: BLE001 - every failure becomes a status
            if rpc.is_abort(exc):
                raise
            err = rpc.translate_error(exc)
            code = err.grpc_code
            await rpc.abort(context, err)
        finally:
            if reader is not None:
                reader.cancel()
            if session is not None:
                session.close()
            self._count("Track", code)

    @rpc.unary
    async def GetModel(self, request: lcd_pb2.GetModelRequest, context) -> lcd_pb2.ModelCard:
        card = self.service.card
        return lcd_pb2.ModelCard(
            name=str(card.get("name", "")), descriptor_dim=int(card.get("descriptor_dim", 0)), trained=bool(card.get("trained", False)),
            card=to_struct(json.loads(json.dumps(card, default=str))),
        )  # fmt: skip


def add_servicer(servicer: LCDServicer, server: grpc.aio.Server) -> None:
    """Register ``lcd.v1.LCD`` like the generated ``add_LCDServicer_to_server``, with parsers that never raise."""
    service = lcd_pb2.DESCRIPTOR.services_by_name["LCD"]
    handlers = {}
    for method in service.methods:
        req_cls = getattr(lcd_pb2, method.input_type.name)
        rep_cls = getattr(lcd_pb2, method.output_type.name)
        impl = getattr(servicer, method.name)
        kwargs = {"request_deserializer": rpc.safe_parser(req_cls), "response_serializer": rep_cls.SerializeToString}
        if method.name == "Track":  # a malformed frame is that frame's error reply, not the stream's end: the handler reads them
            handlers[method.name] = grpc.stream_stream_rpc_method_handler(impl, **kwargs)
        elif method.client_streaming and method.server_streaming:
            handlers[method.name] = grpc.stream_stream_rpc_method_handler(rpc.streaming(impl), **kwargs)
        else:
            handlers[method.name] = grpc.unary_unary_rpc_method_handler(rpc.checked(impl), **kwargs)
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(service.full_name, handlers),))
    server.add_registered_method_handlers(service.full_name, handlers)


# -- the server -------------------------------------------------------------------------
class GrpcServer:
    """A bound (not yet started) ``grpc.aio.Server`` with its health servicer; see the module docstring."""

    def __init__(self, server: grpc.aio.Server, health_servicer: health.aio.HealthServicer, port: int):
        self.server = server
        self.health = health_servicer
        self.port = port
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


def _address(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host and not host.startswith("[") else f"{host}:{port}"


def create_grpc_server(service: "Service", settings: "Settings", tls=None) -> GrpcServer:
    """The gRPC server of ``service``, bound to ``settings.host:settings.grpc_port``, not started.

    Args:
        service: the :class:`~lcd.server.service.Service` REST uses too.
        settings: uses ``host``, ``grpc_port`` (0 picks a free port, see ``.port``) and
            ``grpc_max_receive_bytes``.
        tls: a :class:`lcd.server.tls.TLS` (TLS, mutual with a client CA), or None for plain text.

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
    from .auth import GrpcAuth

    # no keys configured (none given, no keys file to reload): no interceptor, one coroutine hop less on every call
    interceptors = [GrpcAuth(service.keys, service.metrics)] if service.keys.configured else []
    server = grpc.aio.server(options=options, maximum_concurrent_rpcs=settings.grpc_max_concurrent_rpcs, interceptors=interceptors)
    servicer = LCDServicer(service)
    add_servicer(servicer, server)
    from .oip.grpc_api import InferenceServicer, add_inference_servicer

    add_inference_servicer(InferenceServicer(service), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection((SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
    address = _address(settings.host, settings.grpc_port)
    try:
        port = server.add_secure_port(address, tls.grpc_credentials()) if tls is not None else server.add_insecure_port(address)
    except RuntimeError as exc:
        raise RuntimeError(f"cannot bind gRPC to {address}: {exc}") from None
    if port == 0:
        raise RuntimeError(f"cannot bind gRPC to {address}")
    return GrpcServer(server, health_servicer, port)
