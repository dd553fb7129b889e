"""``lcd bench encoders``: rows per second of a bundle's two encoders in onnxruntime."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from lcd.runtime import Model


def encoder_throughput(model: str | Path, batch: int = 64, repeats: int = 10, threads: int | None = None, seed: int = 0) -> dict[str, float]:
    """Rows per second of each encoder of a bundle on random inputs (onnxruntime CPU).

    Returns ``{"patch_encoder": rows/s, "point_encoder": rows/s}`` over ``repeats``
    timed calls of ``batch`` rows after one untimed warm-up call.
    """
    enc = Model(model, graphs=("patch_encoder", "point_encoder"), threads=threads)
    rng = np.random.default_rng(seed)
    spec = enc.spec
    inputs = {
        "patch_encoder": rng.random((batch, spec.patch_size, spec.patch_size, 3), dtype=np.float32),
        "point_encoder": rng.uniform(-1, 1, (batch, spec.num_points, 6)).astype(np.float32),
    }
    out = {}
    for graph, x in inputs.items():
        enc.run(graph, x)
        t0 = time.perf_counter()
        for _ in range(repeats):
            enc.run(graph, x)
        out[graph] = batch * repeats / (time.perf_counter() - t0)
    return out
