"""``lcd serve`` against a real NVIDIA Triton on the same load, in one run, alternating; prints figures (not a test).

The peer: Triton 2.51 (the ``nvidia-pytriton`` wheel's ``tritonserver``, found or downloaded as
``tests/lcdtest/triton.py`` does) on the repository ``lcd export triton --backend python`` writes
of the bundle (python backend running onnxruntime, dynamic batching with the service's numbers).
Ours: ``lcd serve`` on the same bundle, its Open Inference Protocol gRPC endpoint (the same port as
``lcd.v1.LCD``). The load: ``--clients`` concurrent tritonclient gRPC (``tritonclient.grpc.aio``)
callers, each sending ``infer("point_encoder", points (n, 1024, 6))`` back to back for
``--seconds``, with n = 1 and 16 rows a request; every (server, n) cell runs ``--repeats`` times,
the servers alternating cell by cell so that both see the same machine. Printed per cell: the
median over repeats of patches/s, p50 and p99 latency, the run-to-run spread, and the ratio ours /
Triton's; also in-process onnxruntime on the same rows (all cores, the best of batches 1-256) as the reference.

    python benchmarks/bench_triton.py [--model models/lcd-d256] [--clients 32] [--seconds 10] [--repeats 3] [--rows 1 16]

Goals (the Triton and speed issues): ours >= 1.0x Triton at 1 row a request and >= 1.1x at 16, p50 no
higher than Triton's, and a run-to-run spread of the served figure <= 5%.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # lcdtest: the real servers of the test suite


async def load(url: str, rows: int, clients: int, seconds: float, seed: int = 0) -> dict:
    """Closed-loop gRPC load; returns {"patches_s", "p50_ms", "p99_ms", "requests", "errors"}."""
    import tritonclient.grpc.aio as aio
    from tritonclient.grpc import InferInput, InferRequestedOutput

    x = np.random.default_rng(seed).random((rows, 1024, 6), dtype=np.float32)
    lat: list[float] = []
    errors = 0
    client = aio.InferenceServerClient(url)
    inp = InferInput("points", list(x.shape), "FP32")
    inp.set_data_from_numpy(x)
    out = [InferRequestedOutput("descriptors")]
    for _ in range(3):  # warm-up
        await client.infer("point_encoder", [inp], outputs=out)
    t_end = time.perf_counter() + seconds

    async def caller():
        nonlocal errors
        while time.perf_counter() < t_end:
            t = time.perf_counter()
            try:
                await client.infer("point_encoder", [inp], outputs=out)
                lat.append(time.perf_counter() - t)
            except Exception:  # noqa: BLE001 - counted, the load goes on
                errors += 1

    t0 = time.perf_counter()
    await asyncio.gather(*(caller() for _ in range(clients)))
    wall = time.perf_counter() - t0
    await client.close()
    a = np.asarray(lat) * 1000
    return {"patches_s": len(lat) * rows / wall, "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "requests": len(lat), "errors": errors}  # fmt: skip


def in_process(model: Path, batches=(1, 4, 16, 64, 256), seconds: float = 2.0) -> dict[int, float]:
    """Point-encoder rows/s of in-process onnxruntime, all cores (lcd.runtime.Model), at each batch size."""
    from lcd.runtime import Model

    m = Model(model, graphs=("point_encoder",))
    out = {}
    for batch in batches:
        x = np.random.default_rng(0).random((batch, 1024, 6), dtype=np.float32)
        m.encode("point_encoder", x)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            m.encode("point_encoder", x)
            n += batch
        out[batch] = n / (time.perf_counter() - t0)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, default=REPO / "models" / "lcd-d256")
    p.add_argument("--clients", type=int, default=32)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rows", type=int, nargs="+", default=[1, 16], help="point patches a request")
    p.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE",
                   help="extra LCD_* settings of both servers: lcd serve's, and the Triton export's (LCD_INFERENCE_WORKERS -> instance_group count, "
                        "LCD_INTRA_OP_THREADS -> intra_op_thread_count)")
    p.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = p.parse_args()

    from lcd.cli import main as cli
    from lcdtest import triton
    from lcdtest.servers import ServerProcess

    tmp = Path(tempfile.mkdtemp(prefix="bench-triton-"))
    repo = tmp / "repo"
    env = dict(kv.split("=", 1) for kv in args.env)
    os.environ.update(env)  # the export reads the same settings as lcd serve: both servers get the same instances and threads
    cli(["export", "triton", "--model", str(args.model), "--out", str(repo), "--backend", "python"])
    install = triton.find()
    peer = triton.TritonProcess(install, repo, tmp / "triton.log").wait_ready()
    ours = ServerProcess(args.model, tmp / "data", tmp / "serve.log", env).wait_ready()
    urls = {"triton": peer.grpc_url, "lcd serve": f"127.0.0.1:{ours.grpc_port}"}
    print(f"machine: {platform.processor() or platform.machine()}, {len(os.sched_getaffinity(0))} cores; model {args.model.name}; "
          f"{args.clients} clients x {args.seconds:g} s, {args.repeats} repeats, alternating; settings of both: {env or 'defaults'}")  # fmt: skip
    cells: dict[str, list[dict]] = {}
    try:
        for rep in range(args.repeats):
            for rows in args.rows:
                for name in (("triton", "lcd serve") if rep % 2 == 0 else ("lcd serve", "triton")):
                    r = asyncio.run(load(urls[name], rows, args.clients, args.seconds, seed=rep))
                    cells.setdefault(f"{name}|{rows}", []).append(r)
                    print(f"  repeat {rep + 1}, {rows} rows, {name}: {r['patches_s']:.0f} patches/s, p50 {r['p50_ms']:.1f} ms, p99 {r['p99_ms']:.1f} ms, "
                          f"{r['errors']} errors", flush=True)  # fmt: skip
    finally:
        ours.stop()
        peer.stop()
    rates = in_process(args.model)
    ceiling = max(rates.values())
    print("\nin-process onnxruntime, point encoder, all cores: " + ", ".join(f"batch {b}: {r:.0f}" for b, r in rates.items())
          + f" patches/s (best {ceiling:.0f}: the reference)\n")
    print("| rows a request | Triton patches/s | lcd serve patches/s | ratio | Triton p50 / p99 ms | lcd serve p50 / p99 ms | spread (Triton, ours) | ours / in-process |")
    print("|---|---|---|---|---|---|---|---|")
    summary = {"in_process": rates, "ceiling_patches_s": ceiling, "cells": cells}
    for rows in args.rows:
        t, o = cells[f"triton|{rows}"], cells[f"lcd serve|{rows}"]

        def med(x, k):
            return float(np.median([c[k] for c in x]))

        def spread(x):
            v = [c["patches_s"] for c in x]
            return (max(v) - min(v)) / np.median(v)

        tp, op = med(t, "patches_s"), med(o, "patches_s")
        summary[str(rows)] = {"triton": tp, "ours": op, "ratio": op / tp, "spread_triton": spread(t), "spread_ours": spread(o)}
        print(f"| {rows} | {tp:.0f} | {op:.0f} | **{op / tp:.2f}** | {med(t, 'p50_ms'):.1f} / {med(t, 'p99_ms'):.1f} | {med(o, 'p50_ms'):.1f} / {med(o, 'p99_ms'):.1f} "
              f"| {spread(t):.1%}, {spread(o):.1%} | {op / ceiling:.2f} |")  # fmt: skip
    if args.out:
        args.out.write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
