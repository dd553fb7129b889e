"""A Triton model repository of an LCD bundle: ``lcd export triton --model BUNDLE --out DIR [--backend python]``.

What it writes (Triton's repository layout; only sub-folders are models, so Triton
ignores the top-level README)::

    DIR/README.md                  what this is and how to serve it
    DIR/<graph>/config.pbtxt       a ModelConfig in protobuf text format
    DIR/<graph>/1/model.onnx       a byte copy of the bundle's graph (sha256 checked)
    DIR/<graph>/1/model.py         --backend python only: runs model.onnx in onnxruntime (:data:`PYTHON_MODEL`)

The two backends share every other field of the config (:func:`model_config`): the
onnxruntime backend is what NVIDIA's NGC images ship; the python backend is what the
``nvidia-pytriton`` wheel's Triton 2.51 has, the server the tests start.

for each graph of :data:`lcd.bundle.GRAPHS`. Tensor dims exclude the batch dimension
(``max_batch_size > 0``: Triton prepends ``-1``)::

    patch_encoder  patches (64, 64, 3)  -> descriptors (D,)
    patch_decoder  descriptors (D,)     -> patches (64, 64, 3)
    point_encoder  points (1024, 6)     -> descriptors (D,)
    point_decoder  descriptors (D,)     -> points (1024, 6)

all TYPE_FP32; names come from ``model.json`` (``files[graph].input/output``) and are
checked against the ONNX graph, whose first dim must be dynamic.

The batching numbers are ``lcd serve``'s (:meth:`TritonConf.from_settings` reads them
from ``lcd.server.settings.Settings``), so Triton queues the way the service does:

    max_batch_size                 <- Settings.batch_size_for(graph)      rows (patches)
    max_queue_delay_microseconds   <- Settings.max_queue_delay_s * 1e6
    default_queue_policy           <- max_queue_size, default_timeout_s * 1e6, REJECT,
                                      allow_timeout_override (the client's timeout wins)
    instance_group count           <- Settings.inference_workers
    intra_op_thread_count          <- Settings.intra_op_threads (unset: 0, ORT picks
                                      the cores of the serving machine)

Where Triton differs (README of the written repository says it too): Triton's
``max_queue_size`` counts requests where ``lcd serve`` counts patches (the same number
never rejects earlier), Triton rejects a request larger than ``max_batch_size``
instead of splitting it, and it always waits the queue delay for a partial batch
(``lcd serve`` with ``dispatch_when_idle=false``). No ``preferred_batch_size``: Triton
advises it only where one size is much faster, and these graphs have no such size.

The config text is written by this module (no tritonclient at run time): fields in a
fixed order, so the same bundle and settings give byte-identical files.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from lcd.bundle import GRAPHS, Bundle, BundleError, load_bundle, sha256_file

VERSION = "1"  # Triton versions are numeric folders; one version per repository
MODEL_FILE = "model.onnx"
PYTHON_FILE = "model.py"
KINDS = {"cpu": "KIND_CPU", "gpu": "KIND_GPU"}
BACKENDS = ("onnxruntime", "python")  # Triton's onnxruntime backend (NGC images), or its python backend running onnxruntime

# The python backend's model: the bundle's graph in onnxruntime with the repository's thread settings
# (lcd.runtime.session_options: sequential, one inter-op thread, no spinning); every request of one
# execute() call goes through one session run, split back in order.
PYTHON_MODEL = '''"""Triton python-backend model of one graph of an LCD bundle, written by `lcd export triton --backend python`.

Runs model.onnx (next to this file) in onnxruntime: sequential execution, one inter-op thread, no
spin-waiting, and the intra-op threads of this model's config (parameter intra_op_thread_count, 0 =
onnxruntime's choice). All requests of one execute() call are concatenated along the batch axis and
run as one session run; the output rows go back to each request in order. The graph's sha256 is checked
against the config's lcd_graph_sha256 when the model loads.
"""

import hashlib
import json
import os
import site
import sys

# Triton's python backend stub embeds the system's libpython in isolated mode: sys.prefix is that of the
# `python3` found first on PATH (a venv's, or the one that installed onnxruntime), but its site-packages are
# not on sys.path (the frozen `site` of a distribution's libpython may look for dist-packages instead): add them.
_SITE = os.path.join(sys.prefix, "lib", "python%d.%d" % sys.version_info[:2], "site-packages")
if os.path.isdir(_SITE) and _SITE not in sys.path:
    site.addsitedir(_SITE)

import numpy as np  # noqa: E402
import onnxruntime as ort  # noqa: E402
import triton_python_backend_utils as pb_utils  # noqa: E402


class _Capsule:
    """np.from_dlpack takes an object with __dlpack__; the stub's Tensor.to_dlpack() hands out the capsule itself."""

    def __init__(self, capsule):
        self.capsule = capsule

    def __dlpack__(self, stream=None, **kwargs):
        return self.capsule

    def __dlpack_device__(self):
        return (1, 0)  # kDLCPU


def as_numpy(tensor):
    """A request tensor as numpy through DLPack (the stub's as_numpy() reads zeros under numpy 2)."""
    return np.from_dlpack(_Capsule(tensor.to_dlpack()))


def as_tensor(name, array):
    """An output tensor through DLPack (a pb_utils.Tensor made from a numpy 2 array goes out empty)."""
    return pb_utils.Tensor.from_dlpack(name, np.ascontiguousarray(array).__dlpack__())


class TritonPythonModel:
    def initialize(self, args):
        config = json.loads(args["model_config"])
        params = {k: v["string_value"] for k, v in config.get("parameters", {}).items()}
        self.input, self.output = config["input"][0]["name"], config["output"][0]["name"]
        path = os.path.join(args["model_repository"], args["model_version"], "model.onnx")
        with open(path, "rb") as f:
            digest = hashlib.sha256(f.read()).hexdigest()
        if params.get("lcd_graph_sha256") and digest != params["lcd_graph_sha256"]:
            raise pb_utils.TritonModelException(f"{path}: sha256 {digest} differs from the config's lcd_graph_sha256")
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(params.get("intra_op_thread_count", "0"))
        so.inter_op_num_threads = int(params.get("inter_op_thread_count", "1"))
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.add_session_config_entry("session.inter_op.allow_spinning", "0")
        so.log_severity_level = 3
        self.session = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])

    def execute(self, requests):
        arrays = [as_numpy(pb_utils.get_input_tensor_by_name(r, self.input)) for r in requests]
        try:
            batch = arrays[0] if len(arrays) == 1 else np.concatenate(arrays)
            out = self.session.run([self.output], {self.input: np.ascontiguousarray(batch, dtype=np.float32)})[0]
        except Exception as exc:  # every request of the batch gets the error
            return [pb_utils.InferenceResponse(error=pb_utils.TritonError(f"{type(exc).__name__}: {exc}")) for _ in requests]
        responses, start = [], 0
        for a in arrays:
            responses.append(pb_utils.InferenceResponse(output_tensors=[as_tensor(self.output, out[start : start + len(a)])]))
            start += len(a)
        return responses
'''


class TritonExportError(ValueError):
    """A bundle or setting that cannot become a Triton repository; the message says which and why."""


@dataclass(frozen=True)
class TritonConf:
    """The numbers of every ``config.pbtxt``.

    Attributes:
        max_batch_sizes: graph -> rows per batch (Triton ``max_batch_size``).
        max_queue_delay_us: dynamic-batching delay (µs).
        max_queue_size: queued requests before Triton rejects.
        default_timeout_us: queue timeout of requests that bring none (µs).
        instances: model instances per graph (``instance_group.count``).
        kind: "cpu" or "gpu".
        intra_op_threads: ORT threads per instance; 0 = onnxruntime's choice.
    """

    max_batch_sizes: Mapping[str, int]
    max_queue_delay_us: int
    max_queue_size: int
    default_timeout_us: int
    instances: int = 1
    kind: str = "cpu"
    intra_op_threads: int = 0

    def __post_init__(self):
        if set(self.max_batch_sizes) != set(GRAPHS) or min(self.max_batch_sizes.values()) < 1:
            raise TritonExportError(f"max_batch_sizes must give every graph ({', '.join(GRAPHS)}) a size >= 1, got {dict(self.max_batch_sizes)}")
        if self.kind not in KINDS:
            raise TritonExportError(f"kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        for name in ("max_queue_delay_us", "default_timeout_us", "intra_op_threads"):
            if getattr(self, name) < 0:
                raise TritonExportError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("max_queue_size", "instances"):
            if getattr(self, name) < 1:
                raise TritonExportError(f"{name} must be >= 1, got {getattr(self, name)}")

    @classmethod
    def from_settings(cls, settings: Any, max_batch_size: int | None = None, instances: int | None = None, kind: str = "cpu") -> "TritonConf":
        """The numbers of ``lcd serve``: ``settings`` is an ``lcd.server.settings.Settings``.

        Only its attributes are read.
        ``max_batch_size`` / ``instances`` (CLI flags) override the settings when given.
        """
        return cls(
            max_batch_sizes={g: int(max_batch_size or settings.batch_size_for(g)) for g in GRAPHS},
            max_queue_delay_us=round(settings.max_queue_delay_s * 1e6),
            max_queue_size=int(settings.max_queue_size),
            default_timeout_us=round(settings.default_timeout_s * 1e6),
            instances=int(instances or settings.inference_workers),
            kind=kind,
            intra_op_threads=int(settings.intra_op_threads or 0),
        )


# --- protobuf text format -------------------------------------------------------------


class Enum(str):
    """An enum value: written bare (``KIND_CPU``), not quoted."""


class Blocks(list):
    """A repeated message written as one ``name { ... }`` block per item (Triton's style for maps)."""


def quote(text: str) -> str:
    """A text-format string literal: printable ASCII as is, quotes and backslashes escaped, other bytes octal."""
    out = []
    for byte in text.encode("utf-8"):
        char = chr(byte)
        if char in '"\\':
            out.append("\\" + char)
        elif 0x20 <= byte < 0x7F:
            out.append(char)
        else:
            out.append(f"\\{byte:03o}")
    return '"' + "".join(out) + '"'


def _scalar(value: Any) -> str:
    if isinstance(value, Enum):
        return str(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return quote(value)
    raise TypeError(f"no text-format scalar for {value!r}")


def to_pbtxt(message: Mapping[str, Any], indent: int = 0) -> str:
    """Protobuf text format of ``message`` (a dict: field -> scalar, list, dict or :class:`Blocks`), in dict order."""
    pad, lines = "  " * indent, []
    for name, value in message.items():
        if isinstance(value, Mapping):
            lines += [f"{pad}{name} {{", to_pbtxt(value, indent + 1), f"{pad}}}"]
        elif isinstance(value, Blocks):
            for item in value:
                lines += [f"{pad}{name} {{", to_pbtxt(item, indent + 1), f"{pad}}}"]
        elif isinstance(value, list) and value and isinstance(value[0], Mapping):
            lines.append(f"{pad}{name} [")
            for i, item in enumerate(value):
                lines += [f"{pad}  {{", to_pbtxt(item, indent + 2), f"{pad}  }}" + ("," if i < len(value) - 1 else "")]
            lines.append(f"{pad}]")
        elif isinstance(value, list):
            lines.append(f"{pad}{name}: [ {', '.join(_scalar(v) for v in value)} ]")
        else:
            lines.append(f"{pad}{name}: {_scalar(value)}")
    return "\n".join(line for line in lines if line)


# --- the repository --------------------------------------------------------------------


def _tensor(name: str, dims: tuple[int, ...]) -> dict[str, Any]:
    return {"name": name, "data_type": Enum("TYPE_FP32"), "dims": list(dims)}


def model_config(bundle: Bundle, graph: str, conf: TritonConf, backend: str = "onnxruntime") -> dict[str, Any]:
    """The ModelConfig of one graph, as the dict :func:`to_pbtxt` writes: the same names, tensors, batching,
    instance groups and parameters for either backend; only how Triton runs the graph differs."""
    if backend not in BACKENDS:
        raise TritonExportError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    g = bundle.graphs[graph]
    in_shape, out_shape = bundle.spec.item_shapes()[graph]
    params = {
        # onnxruntime backend options (mirror lcd.runtime.session_options: sequential, one inter-op thread)
        "execution_mode": "0",
        "inter_op_thread_count": "1",
        "intra_op_thread_count": str(conf.intra_op_threads),
        # provenance; backends ignore keys they do not know
        "lcd_bundle": bundle.name,
        "lcd_descriptor_dim": str(bundle.descriptor_dim),
        "lcd_format": str(bundle.card.get("format")),
        "lcd_graph_sha256": g.sha256,
    }
    runs = {"platform": "onnxruntime_onnx", "backend": "onnxruntime", "default_model_filename": MODEL_FILE}
    if backend == "python":
        runs = {"backend": "python"}  # model.py beside model.onnx in the version folder
    return {
        "name": graph,
        **runs,
        "version_policy": {"latest": {"num_versions": 1}},
        "max_batch_size": conf.max_batch_sizes[graph],
        "input": [_tensor(g.input, in_shape)],
        "output": [_tensor(g.output, out_shape)],
        "dynamic_batching": {
            "max_queue_delay_microseconds": conf.max_queue_delay_us,
            "default_queue_policy": {
                "timeout_action": Enum("REJECT"),
                "default_timeout_microseconds": conf.default_timeout_us,
                "allow_timeout_override": True,
                "max_queue_size": conf.max_queue_size,
            },
        },
        "instance_group": [{"count": conf.instances, "kind": Enum(KINDS[conf.kind])}],
        "parameters": Blocks({"key": k, "value": {"string_value": v}} for k, v in sorted(params.items())),
    }


def check_graph(bundle: Bundle, graph: str) -> None:
    """The ONNX file has one input and one output with model.json's names, float32, a dynamic
    first (batch) dim and the spec's item dims, and no external data (only model.onnx is copied).

    Raises:
        TritonExportError: naming the file and what differs.
    """
    import onnx

    g = bundle.graphs[graph]
    model = onnx.load(str(g.path), load_external_data=False)
    external = [t.name for t in model.graph.initializer if t.data_location == onnx.TensorProto.EXTERNAL]
    if external:
        raise TritonExportError(f"{g.path}: initializers {external[:3]} live in external files; Triton's model.onnx must hold its weights")
    initializers = {t.name for t in model.graph.initializer}
    inputs = [v for v in model.graph.input if v.name not in initializers]
    in_shape, out_shape = bundle.spec.item_shapes()[graph]
    for kind, values, name, shape in (("input", inputs, g.input, in_shape), ("output", list(model.graph.output), g.output, out_shape)):
        if [v.name for v in values] != [name]:
            raise TritonExportError(f"{g.path}: {kind}s are {[v.name for v in values]}, model.json says [{name!r}]")
        tensor = values[0].type.tensor_type
        if tensor.elem_type != onnx.TensorProto.FLOAT:
            raise TritonExportError(f"{g.path}: {kind} {name!r} is {onnx.TensorProto.DataType.Name(tensor.elem_type)}, not FLOAT")
        dims = list(tensor.shape.dim)
        if not dims or dims[0].HasField("dim_value"):
            first = f"fixed at {dims[0].dim_value}" if dims else "missing"
            raise TritonExportError(f"{g.path}: {kind} {name!r} has no dynamic batch dim (first dim {first}); Triton batches along it")
        item = tuple(d.dim_value if d.HasField("dim_value") else -1 for d in dims[1:])
        if item != tuple(shape):
            raise TritonExportError(f"{g.path}: {kind} {name!r} has item dims {item}, the bundle spec says {tuple(shape)}")


def readme(bundle: Bundle, conf: TritonConf, backend: str = "onnxruntime") -> str:
    """The repository's README.md (deterministic: no paths, no dates)."""
    how = ("each a Triton model on the onnxruntime backend" if backend == "onnxruntime" else
           "each a Triton model on the python backend: `<model>/1/model.py` runs the graph in onnxruntime "
           "(the Python that runs Triton's python backend stub needs numpy and onnxruntime)")  # fmt: skip
    shapes = bundle.spec.item_shapes()
    rows = "\n".join(
        f"| `{g}` | `{bundle.graphs[g].input}` {list(shapes[g][0])} | `{bundle.graphs[g].output}` {list(shapes[g][1])} "
        f"| {conf.max_batch_sizes[g]} | `{bundle.graphs[g].sha256[:16]}…` |"
        for g in GRAPHS
    )
    return f"""# Triton model repository: {bundle.name}

Written by `lcd export triton` from the LCD bundle `{bundle.name}` (D = {bundle.descriptor_dim}, format
`{bundle.card.get("format")}`): the four ONNX graphs of the bundle, {how}.
`<model>/1/model.onnx` is a byte copy of the bundle's graph (its sha256 is in `config.pbtxt`, parameter
`lcd_graph_sha256`). Triton reads only the sub-folders; this file is for people.

| model | input (per row) | output (per row) | max_batch_size | sha256 |
|---|---|---|---|---|
{rows}

All tensors are FP32 with a leading batch dimension. Encoder outputs are unit L2 descriptors; patches are
64×64 RGB in [0, 1] (NHWC); points are xyz = (p − centre) / radius in [−1, 1] plus rgb in [0, 1].

## Serve it

```bash
tritonserver --model-repository=$PWD          # or, with NVIDIA's image:
docker run --rm -p 8000:8000 -p 8001:8001 -p 8002:8002 -v $PWD:/models \\
    nvcr.io/nvidia/tritonserver:<yy.mm>-py3 tritonserver --model-repository=/models
```

REST on 8000, gRPC on 8001, metrics on 8002 (KServe Open Inference Protocol v2). With `tritonclient`:

```python
import numpy as np, tritonclient.http as http
client = http.InferenceServerClient("localhost:8000")
x = http.InferInput("{bundle.graphs['patch_encoder'].input}", [2, 64, 64, 3], "FP32"); x.set_data_from_numpy(np.random.rand(2, 64, 64, 3).astype(np.float32))
z = client.infer("patch_encoder", [x]).as_numpy("{bundle.graphs['patch_encoder'].output}")    # (2, {bundle.descriptor_dim})
```

On Kubernetes with KServe: copy this folder to object storage and point `storageUri` of
`deploy/kubernetes/inferenceservice.yaml` (in the LCD repository) at it.

## Batching

The numbers are `lcd serve`'s settings at export time: dynamic batching with a queue delay of
{conf.max_queue_delay_us} µs, a queue of at most {conf.max_queue_size} requests (REJECT beyond), a queue timeout of
{conf.default_timeout_us} µs unless the request sets its own, {conf.instances} instance(s) per model on
{KINDS[conf.kind]}. Differences from `lcd serve`: Triton counts its queue in requests (the service counts patches),
rejects a request with more rows than `max_batch_size` (the service splits it), and always waits the delay for a
partial batch (the service's `LCD_DISPATCH_WHEN_IDLE=false`). Regenerate with other numbers:
`lcd export triton --model <bundle> --out <folder> [--max-batch-size N] [--instances N] [--kind cpu|gpu]`
(the `LCD_*` environment variables are read too).

Checked by the LCD test suite: every `config.pbtxt` of both variants parses as Triton's `ModelConfig`, every
`model.onnx` runs in onnxruntime with the config's shapes, and the python-backend variant is served by a real Triton
2.51 server (the `nvidia-pytriton` wheel's) and answers tritonclient over HTTP and gRPC with the service's numbers.
"""


def write_repository(model: str | Path, out: str | Path, conf: TritonConf, overwrite: bool = False, backend: str = "onnxruntime") -> Path:
    """Write the Triton repository of bundle ``model`` into ``out``; return ``out``.

    backend: "onnxruntime" (Triton's onnxruntime backend, as NGC images ship it) or "python"
    (Triton's python backend: each version folder also holds :data:`PYTHON_MODEL` as ``model.py``,
    which runs the graph in onnxruntime; the server's Python needs numpy and onnxruntime).

    The bundle is loaded with sha256 verification, every graph checked (:func:`check_graph`),
    and every copy's sha256 compared with ``model.json``. The folder is built next to ``out``
    and renamed into place, so ``out`` is never half-written.

    Raises:
        TritonExportError: bad bundle or graph, or ``out`` exists (not empty) and not ``overwrite``.
    """
    out = Path(out)
    if backend not in BACKENDS:
        raise TritonExportError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    try:
        bundle = load_bundle(model)
    except BundleError as exc:
        raise TritonExportError(str(exc)) from None
    if out.exists() and not overwrite and (not out.is_dir() or any(out.iterdir())):
        raise TritonExportError(f"{out} exists and is not empty (pass --overwrite to replace it)")
    for graph in GRAPHS:
        check_graph(bundle, graph)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        for graph in GRAPHS:
            g = bundle.graphs[graph]
            (tmp / graph / VERSION).mkdir(parents=True)
            copy = tmp / graph / VERSION / MODEL_FILE
            shutil.copyfile(g.path, copy)
            if sha256_file(copy) != g.sha256.lower():
                raise TritonExportError(f"{graph}: the copy {copy} does not match model.json's sha256 {g.sha256}")
            if backend == "python":
                (tmp / graph / VERSION / PYTHON_FILE).write_text(PYTHON_MODEL)
            (tmp / graph / "config.pbtxt").write_text(to_pbtxt(model_config(bundle, graph, conf, backend)) + "\n")
        (tmp / "README.md").write_text(readme(bundle, conf, backend))
        if out.is_dir():
            shutil.rmtree(out)
        elif out.exists():
            out.unlink()
        tmp.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out
