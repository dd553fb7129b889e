"""The OIP model table and the checks of one inference call (transport-independent).

A call names a model (a graph) and its version, gives one input tensor and may name
the outputs it wants. What it may carry is checked here, before any work, and the
error says what was wrong: an unknown model or version (NOT_FOUND), a wrong input
name, datatype or shape, a byte count that does not match the shape, non-finite
values (INVALID_ARGUMENT); the batch size is bounded by ``max_keypoints`` like every
other endpoint (RESOURCE_EXHAUSTED).
"""

from __future__ import annotations

import math

from dataclasses import dataclass

import numpy as np

from lcd.bundle import GRAPHS, Bundle
from lcd.errors import InvalidInput, NotFound

PLATFORM = "onnxruntime_onnx"
EXTENSIONS = ("binary_tensor_data",)
TIMEOUT_PARAMETER = "timeout"  # request parameter: the deadline in microseconds (tritonclient's)

# OIP datatype <-> numpy (the wire is little-endian, row-major)
DATATYPES: dict[str, np.dtype] = {
    "BOOL": np.dtype(bool), "UINT8": np.dtype("<u1"), "UINT16": np.dtype("<u2"), "UINT32": np.dtype("<u4"),
    "UINT64": np.dtype("<u8"), "INT8": np.dtype("<i1"), "INT16": np.dtype("<i2"), "INT32": np.dtype("<i4"),
    "INT64": np.dtype("<i8"), "FP16": np.dtype("<f2"), "FP32": np.dtype("<f4"), "FP64": np.dtype("<f8"),
}  # fmt: skip


@dataclass(frozen=True)
class TensorSpec:
    """One tensor of a graph: its name, OIP datatype and item shape (without the batch dimension)."""

    name: str
    datatype: str
    item_shape: tuple[int, ...]

    def metadata(self) -> dict:
        """``{"name", "datatype", "shape"}`` with -1 for the batch dimension."""
        return {"name": self.name, "datatype": self.datatype, "shape": [-1, *self.item_shape]}


@dataclass(frozen=True)
class ModelEntry:
    """One served graph: its OIP name, version and tensors."""

    name: str
    version: str
    input: TensorSpec
    output: TensorSpec

    def metadata(self) -> dict:
        return {"name": self.name, "versions": [self.version], "platform": PLATFORM,
                "inputs": [self.input.metadata()], "outputs": [self.output.metadata()]}  # fmt: skip


_last_table: tuple[Bundle | None, dict[str, ModelEntry]] = (None, {})


def model_table(bundle: Bundle) -> dict[str, ModelEntry]:
    """The OIP models of a bundle: graph name -> entry (version = the bundle name); read-only.

    Built once per bundle (every inference call asks for it; building it is ~16 us, 0.6% of a core at 370 calls/s).
    """
    global _last_table
    cached, table = _last_table
    if cached is bundle:
        return table
    shapes = bundle.spec.item_shapes()
    table = {}
    for name in GRAPHS:
        graph = bundle.graphs[name]
        item_in, item_out = shapes[name]
        table[name] = ModelEntry(name, bundle.name, TensorSpec(graph.input, "FP32", item_in), TensorSpec(graph.output, "FP32", item_out))
    _last_table = (bundle, table)
    return table


def find_model(table: dict[str, ModelEntry], name: str, version: str | None) -> ModelEntry:
    """The entry of ``name`` at ``version`` ("" or None: the served one); NotFound names what is served."""
    entry = table.get(name)
    if entry is None:
        raise NotFound(f"no model {name!r}; this server serves {', '.join(sorted(table))}")
    if version and version != entry.version:
        raise NotFound(f"model {name!r} has no version {version!r}; the served version is {entry.version!r}")
    return entry


def check_shape(shape: object, what: str) -> tuple[int, ...]:
    """A tensor shape: a list of non-negative integers."""
    if not isinstance(shape, (list, tuple)) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise InvalidInput(f"{what}: shape must be a list of non-negative integers, got {shape!r}")
    return tuple(int(s) for s in shape)


def check_input(entry: ModelEntry, name: str, datatype: str, shape: tuple[int, ...]) -> int:
    """Check one input's declaration against the model before its data is read; returns the element count.

    Raises InvalidInput for a wrong name, datatype or shape; the batch size limit is the
    service's (:meth:`~lcd.server.service.Service.run_graph`), checked by the caller first.
    """
    spec = entry.input
    if name != spec.name:
        raise InvalidInput(f"model {entry.name!r} has one input, {spec.name!r}; got {name!r}")
    if datatype != spec.datatype:
        raise InvalidInput(f"input {name!r} of model {entry.name!r} is {spec.datatype}; got datatype {datatype!r}")
    if len(shape) != 1 + len(spec.item_shape) or tuple(shape[1:]) != spec.item_shape:
        raise InvalidInput(f"input {name!r} of model {entry.name!r} has shape [-1, {', '.join(map(str, spec.item_shape))}]; got {list(shape)}")
    if shape[0] == 0:
        raise InvalidInput(f"input {name!r}: the batch dimension is 0; send at least one row")
    return math.prod(shape)


def check_outputs(entry: ModelEntry, names: list[str]) -> None:
    """Requested outputs must be the model's (an empty list: all of them)."""
    for name in names:
        if name != entry.output.name:
            raise InvalidInput(f"model {entry.name!r} has one output, {entry.output.name!r}; got a request for {name!r}")


def from_raw(data: bytes | memoryview, datatype: str, shape: tuple[int, ...], what: str) -> np.ndarray:
    """A raw little-endian row-major buffer as an array of ``shape``; its size must match exactly."""
    dtype = DATATYPES[datatype]
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise InvalidInput(f"{what}: {len(data)} bytes of data for shape {list(shape)} {datatype} ({expected} bytes)")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def from_values(values: object, datatype: str, shape: tuple[int, ...], what: str) -> np.ndarray:
    """JSON / typed-contents values (flat or nested, row-major) as an array of ``shape``."""
    try:
        x = np.asarray(values, dtype=DATATYPES[datatype])
    except (TypeError, ValueError, OverflowError):
        raise InvalidInput(f"{what}: data must be a flat or nested list of numbers for {datatype}") from None
    if x.size != math.prod(shape):
        raise InvalidInput(f"{what}: {x.size} values for shape {list(shape)} ({math.prod(shape)} values)")
    return x.reshape(shape)


def as_rows(x: np.ndarray) -> np.ndarray:
    """The input rows as C-contiguous float32 (a view when they already are); NaN and Inf are refused by
    :meth:`~lcd.server.service.Service.run_graph`, which checks every graph's rows once."""
    return np.ascontiguousarray(x, dtype=np.float32)


def timeout_s(value: object) -> float | None:
    """The ``timeout`` request parameter (microseconds) in seconds; None when absent or 0 (as Triton: no timeout)."""
    if value is None or (value == 0 and not isinstance(value, bool)):
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
        raise InvalidInput(f"parameter {TIMEOUT_PARAMETER!r} must be a non-negative number of microseconds, got {value!r}")
    return float(value) / 1e6
