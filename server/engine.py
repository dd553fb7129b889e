"""The service's inference engine: :class:`lcd.runtime.Model` s on compute threads.

``settings.inference_workers`` compute threads (``Engine.executor``), each with its own
sessions of the four graphs (``settings.ort_threads`` intra-op threads each, no
spin-waiting), so up to that many batches run at once; the batchers hand them
batches. The event loop never runs a session; it awaits :meth:`Engine.arun`. FAISS
work of the submap store runs on the same threads. Chunking and its warm-up tuning
are the runtime's (``settings.chunk_sizes`` / ``settings.chunk_tune_s``).
"""

from __future__ import annotations

import asyncio
import logging
import queue
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from lcd.bundle import Bundle
from lcd.runtime import Model, RuntimeModelError, choose_providers, session_options  # noqa: F401  (re-exported)

from .settings import Settings

log = logging.getLogger("lcd.server")

EngineError = RuntimeModelError


class Engine:
    """The four sessions of a bundle and the compute thread that runs them.

    Args:
        bundle: a verified :class:`~lcd.bundle.Bundle`.
        settings: uses ``threads``/``faiss_threads`` (via ``ort_threads``), ``providers`` and ``chunk_sizes``.
    """

    def __init__(self, bundle: Bundle, settings: Settings):
        self.bundle = bundle
        self.threads = settings.ort_threads
        self.workers = settings.inference_workers
        self.models = [Model(bundle, threads=self.threads, providers=settings.providers, chunk_sizes=settings.chunk_sizes) for _ in range(self.workers)]
        self.model = self.models[0]
        self.providers = self.model.providers
        self.item_shapes = self.model.item_shapes
        self.sessions = self.model.sessions
        self.chunk_sizes = self.model.chunk_sizes
        for m in self.models[1:]:
            m.chunk_sizes = self.chunk_sizes  # one tuning for every worker
        self._fixed_chunks = tuple(settings.chunk_sizes)
        self._free: queue.SimpleQueue = queue.SimpleQueue()
        for m in self.models:
            self._free.put(m)
        self.executor = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="lcd-compute")
        log.info("engine: %s on %s, %d inference worker(s) x %d intra-op threads", bundle.name, ",".join(self.providers), self.workers, self.threads)

    def run(self, name: str, batch: np.ndarray) -> np.ndarray:
        """Graph ``name`` on ``batch`` (N, *item_in) -> (N, *item_out) float32, on a free worker's sessions; call it on a compute thread."""
        model = self._free.get()
        try:
            return model.run(name, batch)
        finally:
            self._free.put(model)

    async def arun(self, name: str, batch: np.ndarray) -> np.ndarray:
        """:meth:`run` on the compute thread, awaited from the event loop."""
        return await asyncio.get_running_loop().run_in_executor(self.executor, self.run, name, batch)

    def warmup(self, batch_sizes: tuple[int, ...] = (1, 16)) -> None:
        self.model.warmup(batch_sizes)

    def tune_chunks(self, budget_s: float = 1.0, max_size: int = 256, sizes: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64, 128, 256)) -> dict[str, int]:
        sizes = self.model.tune_chunks(budget_s, sizes=sizes, max_size=max_size, fixed=self._fixed_chunks)
        log.info("engine: chunk sizes %s", sizes)
        return sizes

    def close(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)
