"""REST transport (FastAPI): translates HTTP <-> :class:`~lcd.server.service.Service` calls.

Handlers only parse, call the service and wrap the reply. Errors: every
:class:`~lcd.server.errors.ServiceError` becomes its HTTP status with the body
``{"error": {"code": <gRPC code name>, "message": ...}}``; request validation
errors (bad JSON, unknown fields, bad NDArray) become 400 INVALID_ARGUMENT the
same way. Bodies over ``settings.max_request_bytes`` get 413 before any parsing.
A client deadline travels in the ``X-Request-Timeout`` header (seconds).

The describe routes (the hot path) reply with a :func:`_describe_reply` they
encoded themselves: the same JSON as their ``response_model`` (which still
documents them in OpenAPI), without FastAPI validating the reply model and
walking it again through its JSON encoder on every request.

NDArray in JSON: ``{"dtype", "shape", "b64"}`` (little-endian, C order; see
:mod:`lcd.arrays`), or nested lists for small arrays.
"""

from __future__ import annotations

import json
import logging
import math
import time
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, PlainSerializer, PlainValidator, ValidationError, ValidationInfo, WithJsonSchema
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException

from lcd import arrays

from .errors import InvalidInput, ServiceError, TooLarge, Unavailable, grpc_code_for_status
from .metrics import Metrics
from .service import Service
from .settings import Settings

log = logging.getLogger("lcd.server")

TIMEOUT_HEADER = "x-request-timeout"

# --------------------------------------------------------------------------- NDArray field type
_NDARRAY_SCHEMA = {
    "title": "NDArray",
    "description": 'An array: {"dtype": "float32", "shape": [N, D], "b64": base64 of the little-endian C-order bytes}, or nested lists (small arrays).',
    "anyOf": [
        {
            "type": "object",
            "properties": {"dtype": {"type": "string", "enum": list(arrays.DTYPES)}, "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}}, "b64": {"type": "string"}},
            "required": ["dtype", "shape", "b64"],
            "additionalProperties": False,
        },
        {"type": "array"},
    ],
}


def _to_array(value: Any, info: ValidationInfo) -> np.ndarray:
    if isinstance(value, np.ndarray):
        return value
    return arrays.decode(value, info.field_name or "array")  # ArrayFormatError is a ValueError: pydantic reports it


NDArray = Annotated[np.ndarray, PlainValidator(_to_array), PlainSerializer(arrays.encode, when_used="json"), WithJsonSchema(_NDARRAY_SCHEMA)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)


# --------------------------------------------------------------------------- request / response models
class DescribeImageRequest(_Strict):
    """Either ``patches``, or ``image`` + ``keypoints`` + (``depth`` + ``intrinsics`` | ``patch_size``)."""

    patches: NDArray | None = Field(None, description="(N, 64, 64, 3) uint8, or float32 in [0, 1]")
    image: NDArray | None = Field(None, description="(H, W, 3) uint8 RGB")
    keypoints: NDArray | None = Field(None, description="(K, 2) pixel (x, y)")
    depth: NDArray | None = Field(None, description="(H, W) float32 metres, or uint16 raw units / depth_scale")
    intrinsics: dict[str, float] | list[float] | list[list[float]] | None = Field(None, description="{fx, fy, cx, cy}, [fx, fy, cx, cy] or 3x3")
    depth_scale: float = Field(1000.0, description="raw depth units per metre")
    patch_size: int | None = Field(None, description="patch footprint in pixels, instead of depth")


class DescribeImageResponse(_Strict):
    model: str
    descriptors: NDArray = Field(description="(N, D) float32 unit descriptors")
    valid: list[bool] | None = Field(None, description="(K,) with keypoints: False where no patch could be cut")


class DescribePointsRequest(_Strict):
    """Either ``patches``, or ``cloud`` + (``keypoints`` | ``voxel_size``)."""

    patches: NDArray | None = Field(None, description="(N, 1024, 6) float32: xyz / radius, rgb in [0, 1]")
    cloud: NDArray | None = Field(None, description="(M, 6) xyz metres + rgb in [0, 1]")
    keypoints: NDArray | None = Field(None, description="(K, 3) patch centres, metres")
    voxel_size: float | None = Field(None, description="metres; one keypoint per occupied voxel, instead of keypoints")
    radius: float | None = Field(None, description="cube half side, metres (default 0.15)")


class DescribePointsResponse(_Strict):
    model: str
    descriptors: NDArray = Field(description="(L, D) float32 unit descriptors")
    keypoints: NDArray | None = Field(None, description="(L, 3) float32 centres of the patches (with a cloud)")


class MatchRequest(_Strict):
    a: NDArray = Field(description="(N, D)")
    b: NDArray = Field(description="(M, D)")
    mutual: bool = True
    ratio: float | None = Field(None, description="Lowe's ratio in (0, 1]")
    max_distance: float | None = Field(None, description="L2 distance limit")


class MatchResponse(_Strict):
    matches: list[list[int]] = Field(description="[[i, j], ...]")
    distances: list[float]


class ReconstructRequest(_Strict):
    descriptors: NDArray = Field(description="(N, D)")
    domain: Literal["image", "points"]


class ReconstructResponse(_Strict):
    model: str
    patches: NDArray = Field(description="(N, 64, 64, 3) or (N, 1024, 6) float32")


class AddSubmapRequest(_Strict):
    id: str = Field(description="1-128 of [A-Za-z0-9._-]; an existing id is replaced")
    cloud: NDArray = Field(description="(M, 6) xyz metres + rgb in [0, 1]")
    metadata: dict[str, Any] = Field(default_factory=dict)


class Submap(BaseModel):
    id: str
    metadata: dict[str, Any]
    num_points: int
    num_descriptors: int
    voxel_size: float | None = None
    created: str | None = None


class SubmapList(BaseModel):
    submaps: list[Submap]
    index: dict[str, Any] = Field(description="the search index the store chose from its size: kind flat (exact) or ivf (PCA + IVF)")


class Deleted(BaseModel):
    id: str
    deleted: bool = True


class SearchRequest(_Strict):
    image: NDArray = Field(description="(H, W, 3) uint8 RGB")
    k: int = 5
    patch_size: int | None = None
    grid_step: int | None = None


class SearchHit(BaseModel):
    id: str
    score: float
    metadata: dict[str, Any]


IntrinsicsField = dict[str, float] | list[float] | list[list[float]]


class LocalizeRequest(_Strict):
    """``image`` + ``intrinsics`` + exactly one of ``submap_id`` or ``cloud``."""

    image: NDArray = Field(description="(H, W, 3) uint8 RGB")
    intrinsics: IntrinsicsField = Field(description="{fx, fy, cx, cy}, [fx, fy, cx, cy] or 3x3")
    submap_id: str | None = Field(None, description="a stored submap to localize in")
    cloud: NDArray | None = Field(None, description="(M, 6) xyz metres + rgb in [0, 1], instead of submap_id")
    depth: NDArray | None = Field(None, description="(H, W) float32 metres or uint16 raw units: the 2D patch footprint from depth, instead of patch_size")
    depth_scale: float = Field(1000.0, description="raw depth units per metre")
    max_keypoints: int | None = Field(None, description="SIFT keypoints of the image (server default 1024)")
    patch_size: int | None = Field(None, description="2D patch footprint in pixels (server default 64)")
    ratio: float | None = Field(None, description="Lowe's ratio of the 2D-3D matches, (0, 1] (server default 0.9)")
    reprojection_px: float | None = Field(None, description="RANSAC inlier threshold in pixels (server default 8)")


class LocalizeResponse(_Strict):
    """A localization that finds no pose is a 200 with ``success: false`` and a ``reason``."""

    model: str
    success: bool
    reason: str = Field(description='"ok", or why there is no pose')
    pose: list[list[float]] | None = Field(description="4x4 camera-to-world in the map's frame, or null")
    num_keypoints: int = Field(description="2D descriptors of the image")
    num_points: int = Field(description="3D descriptors of the map")
    num_matches: int
    num_inliers: int
    uv: NDArray = Field(description="(M, 2) float32 pixel (x, y) of each match")
    xyz: NDArray = Field(description="(M, 3) float32 map point of each match")
    inliers: list[bool] = Field(description="(M,) RANSAC inlier flag of each match")


class DepthCompleteRequest(_Strict):
    image: NDArray = Field(description="(H, W, 3) uint8 RGB")
    sparse_uv: NDArray = Field(description="(S, 2) pixel (x, y) of the depth samples")
    sparse_z: NDArray = Field(description="(S,) metres > 0")
    intrinsics: IntrinsicsField = Field(description="{fx, fy, cx, cy}, [fx, fy, cx, cy] or 3x3")
    grid: int | None = Field(None, description="the patch grid (server default 50, at most 100)")
    pose: NDArray | None = Field(None, description="(4, 4) camera-to-world; the decoded 3D patches are in map axes (identity when absent)")


class DepthCompleteResponse(_Strict):
    model: str
    depth: NDArray = Field(description="(H, W) float32 metres, 0 where unknown")


class Health(BaseModel):
    status: str


class Ready(BaseModel):
    ready: bool
    status: str
    model: str


# --------------------------------------------------------------------------- parsing helpers
def _validation_message(errors: list[dict]) -> str:
    parts = []
    for e in errors:
        loc = ".".join(str(x) for x in e.get("loc", ()) if x not in ("body",)) or "body"
        msg = str(e.get("msg", "invalid")).removeprefix("Value error, ").removeprefix(f"{loc}: ")
        if e.get("type") == "json_invalid":
            msg = f"body is not valid JSON ({e.get('ctx', {}).get('error', msg)})"
            loc = "body"
        parts.append(f"{loc}: {msg}")
    return "; ".join(parts)


def _parse_json(model: type[BaseModel], raw: bytes) -> BaseModel:
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        raise InvalidInput(_validation_message(exc.errors(include_url=False))) from None


def _describe_reply(model: str, descriptors: np.ndarray, **extra: Any) -> Response:
    """``{"model", "descriptors": NDArray, **extra}`` as JSON; ``extra`` values that are
    None are left out (``response_model_exclude_none``), arrays become NDArrays."""
    body = {"model": model, "descriptors": arrays.encode(descriptors)}
    for key, value in extra.items():
        if value is not None:
            body[key] = arrays.encode(value) if isinstance(value, np.ndarray) else value
    return Response(json.dumps(body, separators=(",", ":")).encode(), media_type="application/json")


def _deadline(request: Request) -> float | None:
    """Absolute monotonic deadline from ``X-Request-Timeout`` (seconds), counted from arrival."""
    value = request.headers.get(TIMEOUT_HEADER)
    if value is None:
        return None
    try:
        seconds = float(value)
    except ValueError:
        raise InvalidInput(f"X-Request-Timeout must be a number of seconds, got {value!r}") from None
    if not math.isfinite(seconds) or seconds <= 0:
        raise InvalidInput(f"X-Request-Timeout must be > 0 seconds, got {value!r}")
    return request.scope.get("state", {}).get("t0", time.monotonic()) + seconds


def _is_multipart(request: Request) -> bool:
    return request.headers.get("content-type", "").startswith("multipart/form-data")


async def _form(request: Request, settings: Settings, files: set[str], fields: set[str]) -> tuple[dict[str, bytes], dict[str, str]]:
    """Multipart parts -> (file parts as bytes, text fields); unknown parts are an error."""
    form = await request.form(max_files=len(files) + 1, max_fields=len(fields) + 8, max_part_size=settings.max_request_bytes)
    got_files, got_fields = {}, {}
    for key, value in form.multi_items():
        if key not in files | fields:
            raise InvalidInput(f"unknown form field {key!r}; expected {sorted(files | fields)}")
        if isinstance(value, UploadFile):
            got_files[key] = await value.read()
        elif key in files:  # a file part sent as text
            got_files[key] = value.encode()
        else:
            got_fields[key] = value
    return got_files, got_fields


def _json_field(fields: dict[str, str], name: str) -> Any:
    if name not in fields:
        return None
    try:
        return json.loads(fields[name])
    except json.JSONDecodeError as exc:
        raise InvalidInput(f"{name}: not valid JSON ({exc})") from None


def _number_field(fields: dict[str, str], name: str, kind: type = float) -> Any:
    if name not in fields:
        return None
    try:
        return kind(fields[name])
    except ValueError:
        raise InvalidInput(f"{name} must be {'an integer' if kind is int else 'a number'}, got {fields[name]!r}") from None


def _default(value: Any, default: Any) -> Any:
    return default if value is None else value


def _array_field(value: Any, name: str) -> np.ndarray | None:
    if value is None:
        return None
    try:
        return arrays.decode(value, name)
    except arrays.ArrayFormatError as exc:
        raise InvalidInput(str(exc)) from None


def _doc_body(model: type[BaseModel], multipart: dict[str, dict] | None = None) -> dict:
    """openapi_extra for a handler that reads JSON (and multipart) itself."""
    content: dict[str, Any] = {"application/json": {"schema": model.model_json_schema()}}
    if multipart:
        content["multipart/form-data"] = {"schema": {"type": "object", "properties": multipart}}
    return {"requestBody": {"required": True, "content": content}}


_FILE = {"type": "string", "format": "binary"}


# --------------------------------------------------------------------------- middleware
class BodyLimitAndMetrics:
    """ASGI middleware: stamps arrival time, enforces the body limit, counts requests.

    The body is read in full before the app runs (every endpoint needs all of
    it): a declared Content-Length over the limit, or a streamed body that grows
    past it, is answered 413 without parsing anything.
    """

    def __init__(self, app, max_bytes: int, metrics: Metrics):
        self.app = app
        self.max_bytes = max_bytes
        self.metrics = metrics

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
                return
            if isinstance(body, TooLarge):
                await self._send_error(send_wrapper, body)
                return
            sent = False

            async def replay():
                nonlocal sent
                if not sent:
                    sent = True
                    return {"type": "http.request", "body": body, "more_body": False}
                return await receive()

            await self.app(scope, replay, send_wrapper)
        finally:
            route = scope.get("route")
            label = getattr(route, "path", None) or "unmatched"
            self.metrics.http_requests.labels(label, scope.get("method", ""), str(status["code"])).inc()
            self.metrics.http_latency.labels(label).observe(time.monotonic() - t0)

    async def _read_body(self, scope, receive) -> bytes | TooLarge | None:
        limit = self.max_bytes
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = 0
                if declared > limit:
                    return TooLarge(f"request body of {declared} bytes exceeds the limit of {limit} bytes")
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return None
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                return TooLarge(f"request body exceeds the limit of {limit} bytes")
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)

    @staticmethod
    async def _send_error(send, err: ServiceError) -> None:
        body = json.dumps(err.to_dict()).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), (b"connection", b"close")]
        await send({"type": "http.response.start", "status": err.http_status, "headers": headers})
        await send({"type": "http.response.body", "body": body})


# --------------------------------------------------------------------------- the app
def error_response(err: ServiceError) -> JSONResponse:
    headers = {}
    if isinstance(err, Unavailable):
        headers["Retry-After"] = str(max(0, math.ceil(err.retry_after)))
    return JSONResponse(err.to_dict(), status_code=err.http_status, headers=headers)


def create_app(service: Service, settings: Settings) -> FastAPI:
    """The FastAPI app over ``service`` (which may still be loading: /readyz says so)."""
    app = FastAPI(
        title="LCD descriptor service",
        version="1",
        description="Learned cross-domain descriptors for 2D image patches and 3D point patches. "
        "Data flow: image or cloud -> patch extraction -> micro-batcher -> ONNX session -> unit descriptors -> matching / FAISS -> response.",
    )
    app.add_middleware(BodyLimitAndMetrics, max_bytes=settings.max_request_bytes, metrics=service.metrics)

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError):
        return error_response(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        return error_response(InvalidInput(_validation_message(list(exc.errors()))))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        body = {"error": {"code": grpc_code_for_status(exc.status_code), "message": str(exc.detail)}}
        return JSONResponse(body, status_code=exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        log.exception("unhandled error on %s", request.url.path, exc_info=exc)
        return JSONResponse({"error": {"code": "INTERNAL", "message": f"internal error: {type(exc).__name__}"}}, status_code=500)

    # -- health and introspection ------------------------------------------------------
    @app.get("/healthz", response_model=Health)
    async def healthz():
        """Liveness: the process answers."""
        return {"status": "ok"}

    @app.get("/readyz", response_model=Ready, responses={503: {"model": Ready}})
    async def readyz():
        """Readiness: 200 once the models are loaded and warmed up, 503 before and while draining."""
        status = "draining" if service.draining else ("ready" if service.ready else "loading")
        body = {"ready": status == "ready", "status": status, "model": service.model_name}
        return JSONResponse(body, status_code=200 if status == "ready" else 503)

    @app.get("/metrics", response_class=Response)
    async def metrics():
        """Prometheus metrics (text exposition format)."""
        return Response(service.metrics.render(), media_type=service.metrics.content_type)

    @app.get("/models", response_model=dict[str, Any])
    async def models():
        """The model card: model.json of the served bundle."""
        return service.card

    # -- descriptors -------------------------------------------------------------------
    @app.post(
        "/describe/image",
        response_model=DescribeImageResponse,
        response_model_exclude_none=True,
        openapi_extra=_doc_body(
            DescribeImageRequest,
            {"image": _FILE, "keypoints": {"type": "string", "description": "JSON [[x, y], ...]"}, "depth": _FILE,
             "intrinsics": {"type": "string", "description": "JSON {fx, fy, cx, cy}"}, "depth_scale": {"type": "number"}, "patch_size": {"type": "integer"}},
        ),
    )
    async def describe_image(request: Request):
        """Descriptors of image patches, or of patches around keypoints of an image (JSON or multipart)."""
        deadline = _deadline(request)
        if _is_multipart(request):
            files, fields = await _form(request, settings, {"image", "depth"}, {"keypoints", "intrinsics", "depth_scale", "patch_size"})
            if "image" not in files:
                raise InvalidInput("multipart describe/image needs an 'image' file (PNG or JPEG)")
            req = {"image": files["image"], "keypoints": _array_field(_json_field(fields, "keypoints"), "keypoints"), "depth": files.get("depth"),
                   "intrinsics": _json_field(fields, "intrinsics"), "depth_scale": _default(_number_field(fields, "depth_scale"), 1000.0),
                   "patch_size": _number_field(fields, "patch_size", int)}
        else:
            body = _parse_json(DescribeImageRequest, await request.body())
            if (body.patches is None) == (body.image is None):
                raise InvalidInput("give either 'patches' or 'image' (+ 'keypoints')")
            if body.patches is not None:
                extra = [k for k in ("keypoints", "depth", "intrinsics", "patch_size") if getattr(body, k) is not None]
                if extra:
                    raise InvalidInput(f"{extra} only go with 'image', not with 'patches'")
                descriptors = await service.describe_image_patches(body.patches, deadline)
                return _describe_reply(service.model_name, descriptors)
            req = body.model_dump(exclude={"patches"})
        if req["keypoints"] is None:
            raise InvalidInput("'keypoints' [[x, y], ...] are required with an image")
        descriptors, valid = await service.describe_image(deadline=deadline, **req)
        return _describe_reply(service.model_name, descriptors, valid=valid.tolist())

    @app.post(
        "/describe/points",
        response_model=DescribePointsResponse,
        response_model_exclude_none=True,
        openapi_extra=_doc_body(
            DescribePointsRequest,
            {"cloud": {**_FILE, "description": "PLY"}, "keypoints": {"type": "string", "description": "JSON [[x, y, z], ...]"},
             "voxel_size": {"type": "number"}, "radius": {"type": "number"}},
        ),
    )
    async def describe_points(request: Request):
        """Descriptors of point patches, or of cube patches of a cloud (JSON, or a PLY upload)."""
        deadline = _deadline(request)
        if _is_multipart(request):
            files, fields = await _form(request, settings, {"cloud"}, {"keypoints", "voxel_size", "radius"})
            if "cloud" not in files:
                raise InvalidInput("multipart describe/points needs a 'cloud' file (PLY)")
            body = DescribePointsRequest.model_construct(
                patches=None, cloud=files["cloud"], keypoints=_array_field(_json_field(fields, "keypoints"), "keypoints"),
                voxel_size=_number_field(fields, "voxel_size"), radius=_number_field(fields, "radius"),
            )
        else:
            body = _parse_json(DescribePointsRequest, await request.body())
        if (body.patches is None) == (body.cloud is None):
            raise InvalidInput("give either 'patches' or 'cloud' (+ 'keypoints' or 'voxel_size')")
        if body.patches is not None:
            extra = [k for k in ("keypoints", "voxel_size", "radius") if getattr(body, k) is not None]
            if extra:
                raise InvalidInput(f"{extra} only go with 'cloud', not with 'patches'")
            return _describe_reply(service.model_name, await service.describe_point_patches(body.patches, deadline))
        descriptors, keypoints = await service.describe_cloud(body.cloud, body.keypoints, body.voxel_size, body.radius, deadline)
        return _describe_reply(service.model_name, descriptors, keypoints=keypoints)

    @app.post("/match", response_model=MatchResponse)
    async def match(body: MatchRequest, request: Request):
        """Nearest-neighbour matches of descriptors a in b (mutual check, ratio test, distance limit)."""
        matches, distances = await service.amatch(body.a, body.b, body.mutual, body.ratio, body.max_distance, _deadline(request))
        return {"matches": matches.tolist(), "distances": distances.tolist()}

    @app.post("/reconstruct", response_model=ReconstructResponse)
    async def reconstruct(body: ReconstructRequest, request: Request):
        """Decode descriptors to image patches or point patches (either domain from any descriptor)."""
        patches = await service.reconstruct(body.descriptors, body.domain, _deadline(request))
        return {"model": service.model_name, "patches": patches}

    # -- submaps -----------------------------------------------------------------------
    @app.post("/submaps", response_model=Submap)
    async def add_submap(body: AddSubmapRequest, request: Request):
        """Store a 3D submap: voxel-grid point descriptors -> VLAD -> FAISS index, persisted."""
        return await service.add_submap(body.id, body.cloud, body.metadata, _deadline(request))

    @app.get("/submaps", response_model=SubmapList)
    async def list_submaps():
        """All stored submaps, and the search index in use."""
        return {"submaps": service.list_submaps(), "index": service.submap_index()}

    @app.get("/submaps/{submap_id}", response_model=Submap, responses={404: {"description": "unknown id"}})
    async def get_submap(submap_id: str):
        """One stored submap."""
        return service.get_submap(submap_id)

    @app.delete("/submaps/{submap_id}", response_model=Deleted, responses={404: {"description": "unknown id"}})
    async def delete_submap(submap_id: str):
        """Delete a stored submap."""
        await service.delete_submap(submap_id)
        return {"id": submap_id, "deleted": True}

    @app.post(
        "/submaps/search",
        response_model=list[SearchHit],
        openapi_extra=_doc_body(SearchRequest, {"image": _FILE, "k": {"type": "integer"}, "patch_size": {"type": "integer"}, "grid_step": {"type": "integer"}}),
    )
    async def search_submaps(request: Request):
        """Submaps most similar to an image: grid descriptors -> VLAD -> inner-product search."""
        deadline = _deadline(request)
        if _is_multipart(request):
            files, fields = await _form(request, settings, {"image"}, {"k", "patch_size", "grid_step"})
            if "image" not in files:
                raise InvalidInput("multipart submaps/search needs an 'image' file (PNG or JPEG)")
            image, k = files["image"], _default(_number_field(fields, "k", int), 5)
            patch_size, grid_step = _number_field(fields, "patch_size", int), _number_field(fields, "grid_step", int)
        else:
            body = _parse_json(SearchRequest, await request.body())
            image, k, patch_size, grid_step = body.image, body.k, body.patch_size, body.grid_step
        return await service.search_submaps(image, k, deadline, patch_size=patch_size, grid_step=grid_step)

    # -- localization and depth ---------------------------------------------------------
    @app.post(
        "/localize",
        response_model=LocalizeResponse,
        openapi_extra=_doc_body(
            LocalizeRequest,
            {"image": _FILE, "intrinsics": {"type": "string", "description": "JSON {fx, fy, cx, cy}"}, "submap_id": {"type": "string"},
             "cloud": {**_FILE, "description": "PLY, instead of submap_id"}, "depth": {**_FILE, "description": "16-bit PNG"},
             "depth_scale": {"type": "number"}, "max_keypoints": {"type": "integer"}, "patch_size": {"type": "integer"},
             "ratio": {"type": "number"}, "reprojection_px": {"type": "number"}},
        ),
    )
    async def localize(request: Request):
        """Camera pose of an image in a stored submap or a given cloud: SIFT keypoints -> 2D descriptors ->
        2D-3D matches -> PnP + RANSAC. No pose found is ``success: false`` with a reason (200)."""
        deadline = _deadline(request)
        if _is_multipart(request):
            files, fields = await _form(request, settings, {"image", "cloud", "depth"},
                                        {"intrinsics", "submap_id", "depth_scale", "max_keypoints", "patch_size", "ratio", "reprojection_px"})
            if "image" not in files:
                raise InvalidInput("multipart localize needs an 'image' file (PNG or JPEG)")
            req = {"image": files["image"], "intrinsics": _json_field(fields, "intrinsics"), "submap_id": fields.get("submap_id"),
                   "cloud": files.get("cloud"), "depth": files.get("depth"), "depth_scale": _default(_number_field(fields, "depth_scale"), 1000.0),
                   "max_keypoints": _number_field(fields, "max_keypoints", int), "patch_size": _number_field(fields, "patch_size", int),
                   "ratio": _number_field(fields, "ratio"), "reprojection_px": _number_field(fields, "reprojection_px")}
        else:
            req = dict(_parse_json(LocalizeRequest, await request.body()))
        result = await service.localize(deadline=deadline, **req)
        pose = result["pose"]
        return {**result, "model": service.model_name, "pose": None if pose is None else pose.tolist(), "inliers": result["inliers"].tolist()}

    @app.post(
        "/depth/complete",
        response_model=DepthCompleteResponse,
        openapi_extra=_doc_body(
            DepthCompleteRequest,
            {"image": _FILE, "sparse_uv": {"type": "string", "description": "JSON [[x, y], ...]"}, "sparse_z": {"type": "string", "description": "JSON [z, ...] metres"},
             "intrinsics": {"type": "string", "description": "JSON {fx, fy, cx, cy}"}, "grid": {"type": "integer"},
             "pose": {"type": "string", "description": "JSON 4x4 camera-to-world"}},
        ),
    )
    async def complete_depth(request: Request):
        """Dense depth of an image from sparse depth samples: image patches -> 2D encoder -> 3D decoder ->
        decoded point patches placed at their depth. Reply (H, W) float32 metres, 0 where unknown."""
        deadline = _deadline(request)
        if _is_multipart(request):
            files, fields = await _form(request, settings, {"image"}, {"sparse_uv", "sparse_z", "intrinsics", "grid", "pose"})
            if "image" not in files:
                raise InvalidInput("multipart depth/complete needs an 'image' file (PNG or JPEG)")
            for name in ("sparse_uv", "sparse_z"):
                if name not in fields:
                    raise InvalidInput(f"multipart depth/complete needs '{name}' (JSON)")
            req = {"image": files["image"], "sparse_uv": _array_field(_json_field(fields, "sparse_uv"), "sparse_uv"),
                   "sparse_z": _array_field(_json_field(fields, "sparse_z"), "sparse_z"), "intrinsics": _json_field(fields, "intrinsics"),
                   "grid": _number_field(fields, "grid", int), "pose": _array_field(_json_field(fields, "pose"), "pose")}
        else:
            req = dict(_parse_json(DepthCompleteRequest, await request.body()))
        depth = await service.complete_depth(deadline=deadline, **req)
        return {"model": service.model_name, "depth": depth}

    return app
