"""The Open Inference Protocol (v2) over gRPC: ``inference.GRPCInferenceService`` on the gRPC port.

``ServerLive``, ``ServerReady``, ``ModelReady``, ``ServerMetadata``, ``ModelMetadata`` and
``ModelInfer`` (the input in ``raw_input_contents`` or typed ``contents``; the output always
in ``raw_output_contents``, as Triton answers). Other methods of the protocol answer
UNIMPLEMENTED. Errors use the LCD table's gRPC codes (``lcd/errors.py``); the deadline
is the call's, or the ``timeout`` request parameter (microseconds) when earlier.
The messages are :mod:`lcd.oip.inference_pb2` (a private descriptor pool; see its codegen).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import grpc
import numpy as np

from lcd import __version__
from lcd.errors import InvalidInput
from lcd.oip import inference_pb2 as pb

from ..rpc import checked as _checked, deadline as _deadline, safe_parser as _safe_parser, unary as _unary
from . import core

if TYPE_CHECKING:
    from ..service import Service

SERVICE_NAME = "inference.GRPCInferenceService"
METHODS = {  # method -> (request, response)
    "ServerLive": (pb.ServerLiveRequest, pb.ServerLiveResponse),
    "ServerReady": (pb.ServerReadyRequest, pb.ServerReadyResponse),
    "ModelReady": (pb.ModelReadyRequest, pb.ModelReadyResponse),
    "ServerMetadata": (pb.ServerMetadataRequest, pb.ServerMetadataResponse),
    "ModelMetadata": (pb.ModelMetadataRequest, pb.ModelMetadataResponse),
    "ModelInfer": (pb.ModelInferRequest, pb.ModelInferResponse),
}


def _parameter(p: pb.InferParameter):
    which = p.WhichOneof("parameter_choice")
    return None if which is None else getattr(p, which)


def _tensor_metadata(t: dict) -> pb.ModelMetadataResponse.TensorMetadata:
    return pb.ModelMetadataResponse.TensorMetadata(name=t["name"], datatype=t["datatype"], shape=t["shape"])


class InferenceServicer:
    """``inference.GRPCInferenceService`` handlers over :class:`~lcd.server.service.Service`."""

    def __init__(self, service: "Service"):
        self.service = service

    def _count(self, method: str, code: str) -> None:
        metrics = self.service.metrics
        metrics.child(metrics.grpc_requests, f"inference.{method}", code).inc()

    def _table(self) -> dict[str, core.ModelEntry]:
        self.service._check_ready()
        return core.model_table(self.service.bundle)

    @_unary
    async def ServerLive(self, request, context) -> pb.ServerLiveResponse:
        return pb.ServerLiveResponse(live=True)

    @_unary
    async def ServerReady(self, request, context) -> pb.ServerReadyResponse:
        return pb.ServerReadyResponse(ready=bool(self.service.ready))

    @_unary
    async def ModelReady(self, request, context) -> pb.ModelReadyResponse:
        if not self.service.ready:
            return pb.ModelReadyResponse(ready=False)
        core.find_model(self._table(), request.name, request.version)
        return pb.ModelReadyResponse(ready=True)

    @_unary
    async def ServerMetadata(self, request, context) -> pb.ServerMetadataResponse:
        return pb.ServerMetadataResponse(name="lcd", version=__version__, extensions=list(core.EXTENSIONS))

    @_unary
    async def ModelMetadata(self, request, context) -> pb.ModelMetadataResponse:
        meta = core.find_model(self._table(), request.name, request.version).metadata()
        return pb.ModelMetadataResponse(
            name=meta["name"], versions=meta["versions"], platform=meta["platform"],
            inputs=[_tensor_metadata(t) for t in meta["inputs"]], outputs=[_tensor_metadata(t) for t in meta["outputs"]],
        )  # fmt: skip

    @_unary
    async def ModelInfer(self, request: pb.ModelInferRequest, context) -> pb.ModelInferResponse:
        entry = core.find_model(self._table(), request.model_name, request.model_version)
        params = {k: _parameter(v) for k, v in request.parameters.items()}
        if len(request.inputs) != 1:
            raise InvalidInput(f"model {entry.name!r} takes one input ({entry.input.name!r}); got {len(request.inputs)}")
        tensor = request.inputs[0]
        shape = core.check_shape(list(tensor.shape), f"input {tensor.name!r}")
        core.check_input(entry, tensor.name, tensor.datatype, shape)
        self.service.check_rows(shape[0])
        core.check_outputs(entry, [o.name for o in request.outputs])
        what = f"input {tensor.name!r}"
        if request.raw_input_contents:
            if len(request.raw_input_contents) != 1:
                raise InvalidInput(f"raw_input_contents has {len(request.raw_input_contents)} buffers for 1 input")
            if tensor.HasField("contents"):
                raise InvalidInput(f"{what} has both contents and raw_input_contents; give one")
            x = core.from_raw(request.raw_input_contents[0], tensor.datatype, shape, what)
        else:
            x = core.from_values(np.asarray(tensor.contents.fp32_contents, np.float32), tensor.datatype, shape, what)
        rows = core.as_rows(x)
        deadline = _deadline(context)
        timeout = core.timeout_s(params.get(core.TIMEOUT_PARAMETER))
        if timeout is not None:
            by_parameter = time.monotonic() + timeout
            deadline = by_parameter if deadline is None else min(deadline, by_parameter)
        y = await self.service.run_graph(entry.name, rows, deadline, name=what)
        out = pb.ModelInferResponse.InferOutputTensor(name=entry.output.name, datatype=entry.output.datatype, shape=list(y.shape))
        return pb.ModelInferResponse(
            model_name=entry.name, model_version=entry.version, id=request.id, outputs=[out],
            raw_output_contents=[np.ascontiguousarray(y, dtype="<f4").tobytes()],
        )  # fmt: skip


def add_inference_servicer(servicer: InferenceServicer, server: grpc.aio.Server) -> None:
    """Register the six methods with parsers that never raise (a bad message is INVALID_ARGUMENT)."""
    handlers = {
        name: grpc.unary_unary_rpc_method_handler(_checked(getattr(servicer, name)), request_deserializer=_safe_parser(req),
                                                  response_serializer=rep.SerializeToString)  # fmt: skip
        for name, (req, rep) in METHODS.items()
    }
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))
    server.add_registered_method_handlers(SERVICE_NAME, handlers)
