"""onnxruntime sessions of a model bundle: the one inference wrapper of the project.

:class:`Model` holds one session per graph and runs batches in chunks; it is what
the evaluations call directly (``model.encode(graph, rows)``) and what the service's
engine runs on its compute thread. It is also an ``encode`` callable for the
pipelines (``lcd.describe``, ``lcd.localize``, ``lcd.depth``, ``lcd.places``)::

    model = Model(load_bundle("models/lcd-d256"), graphs=("patch_encoder", "point_encoder"))
    z = model.encode("point_encoder", patches)        # (N, 1024, 6) -> (N, D)

Sessions: sequential execution, no spin-waiting (a spinning pool burns the cores the
event loop needs between batches), CPU by default, CUDA when ``providers`` allows it
and onnxruntime has it.

Chunking: a batch runs as sub-batches of at most ``chunk_sizes[graph]`` rows. On CPUs
a bigger batch is not always faster per row: the point encoder's (N, 1024, 1024)
activation leaves the cache. :meth:`Model.tune_chunks` picks the size by timing.
Rows are independent in all four graphs, so chunking changes no result beyond float
rounding.
"""

from __future__ import annotations

import time
from concurrent.futures import Future
from typing import Sequence

import numpy as np

from lcd.bundle import GRAPHS, Bundle, load_bundle
from lcd.errors import InvalidInput


class RuntimeModelError(RuntimeError):
    """Sessions that cannot be created for this bundle / provider setting."""


def choose_providers(setting: str = "auto") -> list[str]:
    """onnxruntime providers for "auto" | "cpu" | "cuda": "auto" uses CUDA when this build has it."""
    import onnxruntime as ort

    available = ort.get_available_providers()
    has_cuda = "CUDAExecutionProvider" in available
    if setting == "cpu" or (setting == "auto" and not has_cuda):
        return ["CPUExecutionProvider"]
    if not has_cuda:
        raise RuntimeModelError(f"providers=cuda but this onnxruntime has only {available}; install onnxruntime-gpu or use providers=auto")
    return ["CUDAExecutionProvider", "CPUExecutionProvider"]


def session_options(threads: int | None):
    """Options of every session: ``threads`` intra-op threads (None: onnxruntime's choice), sequential, no spinning."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    if threads is not None:
        so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3
    return so


class Model:
    """Sessions of a bundle's graphs.

    Args:
        bundle: a :class:`~lcd.bundle.Bundle` or a bundle folder.
        graphs: which graphs to load (default all four).
        threads: intra-op threads per session (None: onnxruntime's default, all cores).
        providers: "auto", "cpu" or "cuda".
        chunk_sizes: rows per execution per graph (0 or missing: the whole batch).
    """

    def __init__(self, bundle: Bundle | str, graphs: Sequence[str] = GRAPHS, threads: int | None = None, providers: str = "cpu",
                 chunk_sizes: dict[str, int] | None = None):
        import onnxruntime as ort

        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
        self.spec = self.bundle.spec
        self.threads = threads
        self.providers = choose_providers(providers)
        self.item_shapes = {g: s for g, s in self.spec.item_shapes().items() if g in graphs}
        self.sessions = {}
        for name in graphs:
            graph = self.bundle.graphs[name]
            try:
                sess = ort.InferenceSession(str(graph.path), sess_options=session_options(threads), providers=self.providers)
            except Exception as exc:  # onnxruntime raises its own exception types
                raise RuntimeModelError(f"{name}: onnxruntime cannot load {graph.path}: {exc}") from None
            inputs = [i.name for i in sess.get_inputs()]
            outputs = [o.name for o in sess.get_outputs()]
            if graph.input not in inputs or graph.output not in outputs:
                raise RuntimeModelError(f"{name}: model.json names input {graph.input!r} / output {graph.output!r}, the graph has {inputs} / {outputs}")
            self.sessions[name] = sess
        self.chunk_sizes = {name: int((chunk_sizes or {}).get(name, 0)) for name in graphs}

    @property
    def name(self) -> str:
        return self.bundle.name

    def run(self, name: str, batch: np.ndarray) -> np.ndarray:
        """Graph ``name`` on ``batch`` (N, *item_in) float32 -> (N, *item_out) float32, in chunks."""
        if name not in self.sessions:
            raise InvalidInput(f"graph {name!r} is not loaded; loaded: {sorted(self.sessions)}")
        item_in, item_out = self.item_shapes[name]
        if batch.ndim != len(item_in) + 1 or batch.shape[1:] != item_in:
            raise InvalidInput(f"{name}: expected a batch of shape (N, {', '.join(map(str, item_in))}), got {batch.shape}")
        batch = np.ascontiguousarray(batch, dtype=np.float32)
        n, chunk = len(batch), self.chunk_sizes[name]
        if chunk <= 0 or n <= chunk:
            return self.run_once(name, batch)
        out = np.empty((n, *item_out), dtype=np.float32)
        for a in range(0, n, chunk):
            out[a : a + chunk] = self.run_once(name, batch[a : a + chunk])
        return out

    encode = run  # the pipelines' encode(graph, rows) callable

    def patches(self, images: np.ndarray) -> np.ndarray:
        """images (N, P, P, 3) float32 RGB in [0, 1] -> (N, D) float32 descriptors."""
        return self.run("patch_encoder", images)

    def points(self, points: np.ndarray) -> np.ndarray:
        """points (N, NP, 6) float32 normalised patches -> (N, D) float32 descriptors."""
        return self.run("point_encoder", points)

    def __call__(self, name: str, batch: np.ndarray) -> np.ndarray:
        return self.run(name, batch)

    def submit(self, name: str, batch: np.ndarray) -> Future:
        """:meth:`run` as a completed future (the pipelines' non-blocking form)."""
        f: Future = Future()
        try:
            f.set_result(self.run(name, batch))
        except Exception as exc:  # noqa: BLE001 - delivered through the future
            f.set_exception(exc)
        return f

    def run_once(self, name: str, batch: np.ndarray) -> np.ndarray:
        graph = self.bundle.graphs[name]
        if len(batch) == 0:
            return np.zeros((0, *self.item_shapes[name][1]), np.float32)
        (out,) = self.sessions[name].run([graph.output], {graph.input: batch})
        item_out = self.item_shapes[name][1]
        if out.shape != (batch.shape[0], *item_out):
            raise RuntimeError(f"{name}: graph returned shape {out.shape}, expected {(batch.shape[0], *item_out)}")
        return np.asarray(out, dtype=np.float32)

    def example(self, name: str, n: int, rng: np.random.Generator) -> np.ndarray:
        """n random valid rows for graph ``name`` (unit rows for the decoders)."""
        x = rng.random((n, *self.item_shapes[name][0]), dtype=np.float32)
        if name.endswith("decoder"):
            x /= np.linalg.norm(x, axis=1, keepdims=True)
        return x

    def warmup(self, batch_sizes: Sequence[int] = (1, 16)) -> None:
        """Run every graph once per batch size so first requests do not pay allocation."""
        rng = np.random.default_rng(0)
        for name in self.sessions:
            for n in batch_sizes:
                self.run(name, self.example(name, n, rng))

    def tune_chunks(self, budget_s: float = 1.0, sizes: Sequence[int] = (1, 2, 4, 8, 16, 32, 64, 128, 256), max_size: int = 256,
                    fixed: Sequence[str] = ()) -> dict[str, int]:
        """Time each graph at growing batch sizes; its chunk size is the smallest near-fastest per row.

        Args:
            budget_s: seconds for all graphs together (split evenly). A graph first grows
                the size until its share is half spent or a size is clearly (> 25%) slower
                per row than the best so far, then re-times the sizes it reached round-robin
                with the rest of its share: the minimum per size over rounds is robust to a
                neighbour's burst, which a one-shot timing on a shared machine is not.
            sizes: candidate sizes, increasing; those above ``max_size`` are skipped.
            fixed: graphs whose chunk size is set and must not change.
        Returns and sets ``chunk_sizes``: the smallest size within 5% of the fastest per row.
        """
        rng = np.random.default_rng(0)
        tunable = [g for g in self.sessions if g not in fixed]
        share = budget_s / max(1, len(tunable))
        for name in tunable:
            t_start = time.perf_counter()
            xs: dict[int, np.ndarray] = {}
            per_row: dict[int, float] = {}

            def time_one(n: int) -> None:
                t0 = time.perf_counter()
                self.run_once(name, xs[n])
                per_row[n] = min(per_row.get(n, float("inf")), (time.perf_counter() - t0) / n)

            for n in (s for s in sizes if s <= max_size):
                xs[n] = self.example(name, n, rng)
                self.run_once(name, xs[n])  # the first run at a size allocates: not timed
                time_one(n)
                if per_row[n] > 1.25 * min(per_row.values()) or time.perf_counter() - t_start > share / 2:
                    break
            while time.perf_counter() - t_start < share:
                for n in xs:
                    time_one(n)
            fastest = min(per_row.values())
            self.chunk_sizes[name] = min(n for n, t in per_row.items() if t <= 1.05 * fastest)
        return dict(self.chunk_sizes)
