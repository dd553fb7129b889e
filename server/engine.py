"""onnxruntime sessions of a bundle under one thread budget.

All inference runs on ONE compute thread (``Engine.executor``), shared by the four
graphs: the cores are the bottleneck, so running two graphs at once would only
split them, and a single thread keeps ``ORT intra-op threads + FAISS threads <=
settings.threads`` true at every instant. The event loop never runs a session; it
awaits :meth:`Engine.arun`.

Sessions: sequential execution, no spin-waiting (a spinning pool burns the cores
the event loop needs for HTTP and base64 work between batches), CPU provider by
default and CUDA when ``settings.providers`` allows it and onnxruntime has it.
"""

from __future__ import annotations

import asyncio
import logging
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import onnxruntime as ort

from .bundle import GRAPHS, Bundle
from .settings import Settings

log = logging.getLogger("lcd.server")


class EngineError(RuntimeError):
    """Sessions that cannot be created for this bundle / provider setting."""


def choose_providers(setting: str) -> list[str]:
    """onnxruntime providers for ``settings.providers`` ("auto" | "cpu" | "cuda").

    "auto" uses CUDA when this onnxruntime build has it (onnxruntime-gpu), else CPU;
    "cuda" insists on it.
    """
    available = ort.get_available_providers()
    has_cuda = "CUDAExecutionProvider" in available
    if setting == "cpu" or (setting == "auto" and not has_cuda):
        return ["CPUExecutionProvider"]
    if not has_cuda:
        raise EngineError(f"providers=cuda but this onnxruntime has only {available}; install onnxruntime-gpu or use providers=auto")
    return ["CUDAExecutionProvider", "CPUExecutionProvider"]


def session_options(threads: int) -> ort.SessionOptions:
    """Options of every session: ``threads`` intra-op threads, sequential, no spinning."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3
    return so


class Engine:
    """The four sessions of a bundle.

    Args:
        bundle: a verified :class:`~lcd.server.bundle.Bundle`.
        settings: uses ``threads``/``faiss_threads`` (via ``ort_threads``) and ``providers``.

    Item shapes (one row of a batch; the batch dimension N is dynamic):
        patch_encoder: (64, 64, 3) float32 -> (D,); patch_decoder: (D,) -> (64, 64, 3);
        point_encoder: (1024, 6) float32 -> (D,); point_decoder: (D,) -> (1024, 6).
    """

    def __init__(self, bundle: Bundle, settings: Settings):
        self.bundle = bundle
        self.threads = settings.ort_threads
        self.providers = choose_providers(settings.providers)
        d, p, n = bundle.descriptor_dim, bundle.patch_size, bundle.num_points
        self.item_shapes = {
            "patch_encoder": ((p, p, 3), (d,)),
            "patch_decoder": ((d,), (p, p, 3)),
            "point_encoder": ((n, 6), (d,)),
            "point_decoder": ((d,), (n, 6)),
        }
        self.sessions: dict[str, ort.InferenceSession] = {}
        for name in GRAPHS:
            graph = bundle.graphs[name]
            try:
                sess = ort.InferenceSession(str(graph.path), sess_options=session_options(self.threads), providers=self.providers)
            except Exception as exc:  # onnxruntime raises its own exception types
                raise EngineError(f"{name}: onnxruntime cannot load {graph.path}: {exc}") from None
            inputs = [i.name for i in sess.get_inputs()]
            outputs = [o.name for o in sess.get_outputs()]
            if graph.input not in inputs or graph.output not in outputs:
                raise EngineError(f"{name}: model.json names input {graph.input!r} / output {graph.output!r}, the graph has {inputs} / {outputs}")
            self.sessions[name] = sess
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lcd-compute")
        log.info("engine: %s on %s, %d intra-op threads", bundle.name, ",".join(self.providers), self.threads)

    def run(self, name: str, batch: np.ndarray) -> np.ndarray:
        """Run graph ``name`` on ``batch`` (N, *item_in) float32 -> (N, *item_out) float32.

        Synchronous; call it from the compute thread (see :meth:`arun`).
        """
        item_in, item_out = self.item_shapes[name]
        if batch.ndim != len(item_in) + 1 or batch.shape[1:] != item_in:
            raise ValueError(f"{name}: expected a batch of shape (N, {', '.join(map(str, item_in))}), got {batch.shape}")
        graph = self.bundle.graphs[name]
        batch = np.ascontiguousarray(batch, dtype=np.float32)
        (out,) = self.sessions[name].run([graph.output], {graph.input: batch})
        if out.shape != (batch.shape[0], *item_out):
            raise RuntimeError(f"{name}: graph returned shape {out.shape}, expected {(batch.shape[0], *item_out)}")
        return np.asarray(out, dtype=np.float32)

    async def arun(self, name: str, batch: np.ndarray) -> np.ndarray:
        """:meth:`run` on the compute thread, awaited from the event loop."""
        return await asyncio.get_running_loop().run_in_executor(self.executor, self.run, name, batch)

    def warmup(self, batch_sizes: tuple[int, ...] = (1, 16)) -> None:
        """Run every graph once per batch size so first requests do not pay allocation."""
        rng = np.random.default_rng(0)
        for name, (item_in, _) in self.item_shapes.items():
            for n in batch_sizes:
                x = rng.random((n, *item_in), dtype=np.float32)
                if name.endswith("decoder"):
                    x /= np.linalg.norm(x, axis=1, keepdims=True)
                self.run(name, x)

    def close(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)
