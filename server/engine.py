"""onnxruntime sessions of a bundle under one thread budget.

All inference runs on ONE compute thread (``Engine.executor``), shared by the four
graphs: the cores are the bottleneck, so running two graphs at once would only
split them, and a single thread keeps ``ORT intra-op threads + FAISS threads <=
settings.threads`` true at every instant. The event loop never runs a session; it
awaits :meth:`Engine.arun`.

Sessions: sequential execution, no spin-waiting (a spinning pool burns the cores
the event loop needs for HTTP and base64 work between batches), CPU provider by
default and CUDA when ``settings.providers`` allows it and onnxruntime has it.

Chunking: :meth:`Engine.run` executes a batch as sub-batches of at most
``chunk_sizes[graph]`` rows. On CPUs a bigger batch is not always faster per
row: the point encoder's (N, 1024, 1024) activation leaves the cache, so 16 rows
at once run slower per patch than 1 at a time. The batcher can then still
coalesce up to ``max_batch_size`` patches (one queue hop, one wake-up) while
execution stays at the graph's most efficient size. :meth:`Engine.tune_chunks`
picks that size at warm-up by timing a few sizes within a small time budget
(``settings.chunk_tune_s``); ``settings.chunk_sizes`` fixes it per graph. Rows
are independent in all four graphs, so chunking changes no result beyond
float rounding (<= 1e-5, tested).
"""

from __future__ import annotations

import asyncio
import logging
import time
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
        # rows per execution; 0 = the whole batch (until tune_chunks or settings say otherwise)
        self.chunk_sizes: dict[str, int] = {name: settings.chunk_sizes.get(name, 0) for name in GRAPHS}
        self._fixed_chunks = set(settings.chunk_sizes)
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lcd-compute")
        log.info("engine: %s on %s, %d intra-op threads", bundle.name, ",".join(self.providers), self.threads)

    def run(self, name: str, batch: np.ndarray) -> np.ndarray:
        """Run graph ``name`` on ``batch`` (N, *item_in) float32 -> (N, *item_out) float32.

        Synchronous; call it from the compute thread (see :meth:`arun`).
        """
        item_in, item_out = self.item_shapes[name]
        if batch.ndim != len(item_in) + 1 or batch.shape[1:] != item_in:
            raise ValueError(f"{name}: expected a batch of shape (N, {', '.join(map(str, item_in))}), got {batch.shape}")
        batch = np.ascontiguousarray(batch, dtype=np.float32)
        n, chunk = len(batch), self.chunk_sizes[name]
        if chunk <= 0 or n <= chunk:
            return self._run_once(name, batch)
        out = np.empty((n, *item_out), dtype=np.float32)
        for a in range(0, n, chunk):
            out[a : a + chunk] = self._run_once(name, batch[a : a + chunk])
        return out

    def _run_once(self, name: str, batch: np.ndarray) -> np.ndarray:
        graph = self.bundle.graphs[name]
        (out,) = self.sessions[name].run([graph.output], {graph.input: batch})
        item_out = self.item_shapes[name][1]
        if out.shape != (batch.shape[0], *item_out):
            raise RuntimeError(f"{name}: graph returned shape {out.shape}, expected {(batch.shape[0], *item_out)}")
        return np.asarray(out, dtype=np.float32)

    async def arun(self, name: str, batch: np.ndarray) -> np.ndarray:
        """:meth:`run` on the compute thread, awaited from the event loop."""
        return await asyncio.get_running_loop().run_in_executor(self.executor, self.run, name, batch)

    def _example(self, name: str, n: int, rng: np.random.Generator) -> np.ndarray:
        x = rng.random((n, *self.item_shapes[name][0]), dtype=np.float32)
        if name.endswith("decoder"):
            x /= np.linalg.norm(x, axis=1, keepdims=True)
        return x

    def warmup(self, batch_sizes: tuple[int, ...] = (1, 16)) -> None:
        """Run every graph once per batch size so first requests do not pay allocation."""
        rng = np.random.default_rng(0)
        for name in self.item_shapes:
            for n in batch_sizes:
                self.run(name, self._example(name, n, rng))

    def tune_chunks(self, budget_s: float = 1.0, sizes: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64, 128, 256), max_size: int = 256) -> dict[str, int]:
        """Time each graph at growing batch sizes; its chunk size is the smallest near-fastest per row.

        Args:
            budget_s: seconds for all graphs together (split evenly). A graph first
                grows the size until its share is half spent or a size is clearly
                (> 25%) slower per row than the best so far (larger ones only get
                worse), then re-times the sizes it reached round-robin with the rest
                of its share: the minimum per size over rounds is robust to a
                neighbour's burst, which a one-shot timing on a shared machine is not.
            sizes: candidate sizes, increasing; those above ``max_size`` are skipped.
        Returns and sets ``chunk_sizes``: the smallest size within 5% of the fastest per
        row (smaller chunks also mean lower latency). Graphs fixed by
        ``settings.chunk_sizes`` keep theirs.
        """
        rng = np.random.default_rng(0)
        tunable = [g for g in self.item_shapes if g not in self._fixed_chunks]
        share = budget_s / max(1, len(tunable))
        for name in tunable:
            t_start = time.perf_counter()
            xs: dict[int, np.ndarray] = {}
            per_row: dict[int, float] = {}

            def time_one(n: int) -> None:
                t0 = time.perf_counter()
                self._run_once(name, xs[n])
                per_row[n] = min(per_row.get(n, float("inf")), (time.perf_counter() - t0) / n)

            for n in (s for s in sizes if s <= max_size):
                xs[n] = self._example(name, n, rng)
                self._run_once(name, xs[n])  # the first run at a size allocates: not timed
                time_one(n)
                if per_row[n] > 1.25 * min(per_row.values()) or time.perf_counter() - t_start > share / 2:
                    break
            while time.perf_counter() - t_start < share:
                for n in xs:
                    time_one(n)
            fastest = min(per_row.values())
            self.chunk_sizes[name] = min(n for n, t in per_row.items() if t <= 1.05 * fastest)
        log.info("engine: chunk sizes %s", self.chunk_sizes)
        return dict(self.chunk_sizes)

    def close(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)
