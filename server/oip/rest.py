"""The Open Inference Protocol (v2) over HTTP/REST: ``/v2/...`` routes on the LCD REST app.

=====================================================  =========================================
``GET  /v2``                                           server metadata (name, version, extensions)
``GET  /v2/health/live``, ``/v2/health/ready``         200, or 503 while loading or draining
``GET  /v2/models/{name}[/versions/{v}]``              model metadata (tensors, versions)
``GET  /v2/models/{name}[/versions/{v}]/ready``        200, or 503 while loading or draining
``POST /v2/models/{name}[/versions/{v}]/infer``        inference
=====================================================  =========================================

An inference request is JSON (``{"id", "parameters", "inputs": [{"name", "shape",
"datatype", "data"}], "outputs": [{"name", "parameters": {"binary_data": true}}]}``), or,
with the binary tensor data extension tritonclient uses, that JSON followed by the raw
tensor bytes: the ``Inference-Header-Content-Length`` header gives the JSON's length and
each binary input says its ``parameters.binary_data_size``. Outputs come back as JSON
``data`` or, when asked for (``binary_data`` on an output, or ``binary_data_output`` on
the request), as bytes after the JSON, with the same header on the response. A gzip or
deflate request body (``Content-Encoding``) is inflated up to ``max_request_bytes``.
The ``timeout`` request parameter (microseconds) and ``X-Request-Timeout`` bound the
call. Errors are ``{"error": "<message>"}`` with the status of the LCD error table.
"""

from __future__ import annotations

import json
import time
import zlib
from typing import Any

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field

from lcd import __version__
from lcd.errors import InvalidInput, TooLarge

from . import core

HEADER_LENGTH = "inference-header-content-length"
router = APIRouter(prefix="/v2", tags=["open inference protocol (v2)"])


# --------------------------------------------------------------------------- the documented shapes
class OipError(BaseModel):
    error: str = Field(description="what was wrong")


class ServerMetadata(BaseModel):
    name: str
    version: str
    extensions: list[str]


class TensorMetadata(BaseModel):
    name: str
    datatype: str
    shape: list[int] = Field(description="-1: any size (the batch dimension)")


class ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[TensorMetadata]
    outputs: list[TensorMetadata]


class Live(BaseModel):
    live: bool


class Ready(BaseModel):
    ready: bool


class ModelReady(BaseModel):
    name: str
    ready: bool


class InferInput(BaseModel):
    name: str
    shape: list[int]
    datatype: str = Field(description='"FP32" for every LCD graph')
    parameters: dict[str, Any] | None = Field(None, description='{"binary_data_size": bytes} when the data follows the JSON')
    data: list[Any] | None = Field(None, description="row-major values, flat or nested")


class RequestedOutput(BaseModel):
    name: str
    parameters: dict[str, Any] | None = Field(None, description='{"binary_data": true} for raw bytes after the JSON')


class InferRequest(BaseModel):
    id: str | None = None
    parameters: dict[str, Any] | None = Field(None, description='"timeout" (microseconds), "binary_data_output" (bool)')
    inputs: list[InferInput]
    outputs: list[RequestedOutput] | None = None


class InferOutput(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    parameters: dict[str, Any] | None = None
    data: list[float] | None = None


class InferResponse(BaseModel):
    model_name: str
    model_version: str
    id: str | None = None
    outputs: list[InferOutput]


def _errors(*statuses: int) -> dict[int | str, dict]:
    return {s: {"model": OipError, "description": "error"} for s in statuses}


# --------------------------------------------------------------------------- health and metadata
def _service(request: Request):
    return request.app.state.service


def _table(service) -> dict[str, core.ModelEntry]:
    service._check_ready()
    return core.model_table(service.bundle)


@router.get("", response_model=ServerMetadata)
async def server_metadata():
    """Server metadata: name, version and the protocol extensions served."""
    return {"name": "lcd", "version": __version__, "extensions": list(core.EXTENSIONS)}


@router.get("/health/live", response_model=Live)
async def server_live():
    """Liveness: 200 while the process answers."""
    return {"live": True}


@router.get("/health/ready", response_model=Ready, responses={503: {"model": Ready, "description": "loading or draining"}})
async def server_ready(request: Request):
    """Readiness: 200 once the models are loaded and warmed up, 503 before and while draining."""
    service = _service(request)
    return JSONResponse({"ready": bool(service.ready)}, status_code=200 if service.ready else 503)


def _metadata(request: Request, name: str, version: str | None) -> dict:
    return core.find_model(_table(_service(request)), name, version).metadata()


def _ready(request: Request, name: str, version: str | None) -> JSONResponse:
    service = _service(request)
    if service.ready:
        core.find_model(_table(service), name, version)
    return JSONResponse({"name": name, "ready": bool(service.ready)}, status_code=200 if service.ready else 503)


@router.get("/models/{name}", response_model=ModelMetadata, responses=_errors(404, 503))
async def model_metadata(name: str, request: Request):
    """A model's metadata: its versions, platform and tensors."""
    return _metadata(request, name, None)


@router.get("/models/{name}/versions/{version}", response_model=ModelMetadata, responses=_errors(404, 503))
async def model_version_metadata(name: str, version: str, request: Request):
    """The metadata of one version of a model."""
    return _metadata(request, name, version)


@router.get("/models/{name}/ready", response_model=ModelReady, responses={**_errors(404), 503: {"model": ModelReady, "description": "loading or draining"}})
async def model_ready(name: str, request: Request):
    """A model's readiness: 200 when it can infer, 503 while loading or draining."""
    return _ready(request, name, None)


@router.get("/models/{name}/versions/{version}/ready", response_model=ModelReady, responses={**_errors(404), 503: {"model": ModelReady, "description": "loading or draining"}})
async def model_version_ready(name: str, version: str, request: Request):
    """The readiness of one version of a model."""
    return _ready(request, name, version)


# --------------------------------------------------------------------------- inference
REQUEST_MODELS = (InferRequest,)  # their $defs go into components.schemas (lcd.server.rest.schema)
INFER_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": InferRequest.model_json_schema(ref_template="#/components/schemas/{model}")},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary", "description": "the JSON request (Inference-Header-Content-Length bytes), then the binary tensors"}},
        },
    },
    "responses": {"200": {"content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}}},
}


def _inflate(body: bytes, encoding: str | None, limit: int) -> bytes:
    """The request body, inflated (gzip / deflate) up to ``limit`` bytes."""
    if not encoding or encoding.strip().lower() == "identity":
        return body
    wbits = {"gzip": 16 + zlib.MAX_WBITS, "deflate": zlib.MAX_WBITS}.get(encoding.strip().lower())
    if wbits is None:
        raise InvalidInput(f"Content-Encoding {encoding!r} is not supported; send gzip, deflate or none")
    inflater = zlib.decompressobj(wbits)
    try:
        out = inflater.decompress(body, limit + 1)
    except zlib.error as exc:
        raise InvalidInput(f"the {encoding} request body does not inflate: {exc}") from None
    if len(out) > limit or inflater.unconsumed_tail:
        raise TooLarge(f"the inflated request body exceeds the limit of {limit} bytes (max_request_bytes)")
    return out


def _split(body: bytes, header: str | None) -> tuple[bytes, memoryview]:
    """The JSON part and the binary part of a request body."""
    if header is None:
        return body, memoryview(b"")
    try:
        n = int(header)
    except ValueError:
        raise InvalidInput(f"Inference-Header-Content-Length must be an integer, got {header!r}") from None
    if not 0 <= n <= len(body):
        raise InvalidInput(f"Inference-Header-Content-Length is {n}, the body has {len(body)} bytes")
    return body[:n], memoryview(body)[n:]


def _object(x: Any, what: str) -> dict:
    if x is None:
        return {}
    if not isinstance(x, dict):
        raise InvalidInput(f"{what} must be a JSON object, got {type(x).__name__}")
    return x


def _list(x: Any, what: str) -> list:
    if not isinstance(x, list):
        raise InvalidInput(f"{what} must be a JSON list, got {type(x).__name__}")
    return x


def _read_input(entry: core.ModelEntry, service, doc: dict, binary: memoryview) -> np.ndarray:
    """The one input tensor of the request, from JSON ``data`` or the binary part."""
    inputs = _list(doc.get("inputs"), "inputs")
    if len(inputs) != 1:
        raise InvalidInput(f"model {entry.name!r} takes one input ({entry.input.name!r}); got {len(inputs)}")
    tensor = _object(inputs[0], "inputs[0]")
    name, datatype = tensor.get("name"), tensor.get("datatype")
    if not isinstance(name, str) or not isinstance(datatype, str):
        raise InvalidInput("inputs[0] needs a string 'name' and 'datatype'")
    shape = core.check_shape(tensor.get("shape"), f"input {name!r}")
    core.check_input(entry, name, datatype, shape)
    service.check_rows(shape[0])
    size = _object(tensor.get("parameters"), f"input {name!r} parameters").get("binary_data_size")
    if size is not None:
        if isinstance(size, bool) or not isinstance(size, int) or size < 0:
            raise InvalidInput(f"input {name!r}: binary_data_size must be a non-negative integer, got {size!r}")
        if "data" in tensor:
            raise InvalidInput(f"input {name!r} has both 'data' and binary_data_size; give one")
        if size != len(binary):
            raise InvalidInput(f"input {name!r}: binary_data_size is {size}, the binary part of the body has {len(binary)} bytes")
        x = core.from_raw(binary, datatype, shape, f"input {name!r}")
    else:
        if len(binary):
            raise InvalidInput(f"the body has {len(binary)} binary bytes after the JSON, but no input declares binary_data_size")
        if "data" not in tensor:
            raise InvalidInput(f"input {name!r} has no 'data' and no binary_data_size")
        x = core.from_values(_list(tensor["data"], f"input {name!r} data"), datatype, shape, f"input {name!r}")
    return core.as_rows(x)


def _wants_binary(entry: core.ModelEntry, doc: dict, params: dict) -> bool:
    """Whether the output goes back as raw bytes: the request's binary_data_output, or the output's binary_data."""
    binary = params.get("binary_data_output", False)
    outputs = doc.get("outputs")
    if outputs is not None:
        names = []
        for i, out in enumerate(_list(outputs, "outputs")):
            out = _object(out, f"outputs[{i}]")
            if not isinstance(out.get("name"), str):
                raise InvalidInput(f"outputs[{i}] needs a string 'name'")
            names.append(out["name"])
            flag = _object(out.get("parameters"), f"outputs[{i}] parameters").get("binary_data")
            if flag is not None:
                binary = flag
        core.check_outputs(entry, names)
    if not isinstance(binary, bool):
        raise InvalidInput(f"binary_data / binary_data_output must be true or false, got {binary!r}")
    return binary


def _deadline(request: Request, params: dict) -> float | None:
    from ..rest.body import deadline_of  # the X-Request-Timeout header, as every LCD route

    deadline = deadline_of(request)
    timeout = core.timeout_s(params.get(core.TIMEOUT_PARAMETER))
    if timeout is not None:
        by_parameter = request.scope.get("state", {}).get("t0", time.monotonic()) + timeout
        deadline = by_parameter if deadline is None else min(deadline, by_parameter)
    return deadline


async def _infer(request: Request, name: str, version: str | None) -> Response:
    service = _service(request)
    entry = core.find_model(_table(service), name, version)
    body = _inflate(await request.body(), request.headers.get("content-encoding"), service.settings.max_request_bytes)
    head, binary = _split(body, request.headers.get(HEADER_LENGTH))
    try:
        doc = json.loads(head)
    except (ValueError, UnicodeDecodeError) as exc:
        raise InvalidInput(f"the inference request is not JSON: {exc}") from None
    doc = _object(doc, "the inference request")
    params = _object(doc.get("parameters"), "parameters")
    request_id = doc.get("id")
    if request_id is not None and not isinstance(request_id, str):
        raise InvalidInput(f"id must be a string, got {type(request_id).__name__}")
    binary_out = _wants_binary(entry, doc, params)
    rows = _read_input(entry, service, doc, binary)
    y = await service.run_graph(entry.name, rows, _deadline(request, params), name=f"input {entry.input.name!r}")
    out: dict[str, Any] = {"name": entry.output.name, "datatype": entry.output.datatype, "shape": list(y.shape)}
    reply: dict[str, Any] = {"model_name": entry.name, "model_version": entry.version}
    if request_id:
        reply["id"] = request_id
    reply["outputs"] = [out]
    if not binary_out:
        out["data"] = y.ravel().tolist()
        return Response(json.dumps(reply, separators=(",", ":")).encode(), media_type="application/json")
    raw = np.ascontiguousarray(y, dtype="<f4").tobytes()
    out["parameters"] = {"binary_data_size": len(raw)}
    head = json.dumps(reply, separators=(",", ":")).encode()
    return Response(head + raw, media_type="application/octet-stream", headers={"Inference-Header-Content-Length": str(len(head))})


_INFER = {"response_model": InferResponse, "responses": _errors(400, 404, 413, 503, 504), "openapi_extra": INFER_DOC}


@router.post("/models/{name}/infer", **_INFER)
async def model_infer(name: str, request: Request):
    """Run a model (one graph of the bundle) through its micro-batcher."""
    return await _infer(request, name, None)


@router.post("/models/{name}/versions/{version}/infer", **_INFER)
async def model_version_infer(name: str, version: str, request: Request):
    """Run one version of a model."""
    return await _infer(request, name, version)

