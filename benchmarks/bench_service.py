"""Benchmark of the descriptor service; prints figures (not a test).

1. In-process engine: patches/s and ms per batch of each graph at batch 1, 16, 256
   (onnxruntime sessions exactly as the server creates them: same thread budget,
   same warm-up chunk tuning, so a batch runs as the server would run it; the
   chosen chunk sizes are printed; ``--no-chunks`` measures whole batches).
2. Served: a real ``lcd serve`` subprocess on free loopback ports; closed-loop clients
   (the async SDK, retries off) at concurrency 1, 8, 32 over REST and gRPC, each
   request carrying ``--request-patches`` point patches: throughput (patches/s) and
   p50 / p99 request latency. The clients share the machine's cores with the
   server, so the CPU each side used is printed too (% of one core).

    python benchmarks/bench_service.py [--model PATH] [--duration 8] [--request-patches 1]

Goals (issue 3): at concurrency 32 the served point-patch throughput >= 85% of the
engine's best; p50 of a single request within 5 ms of the engine's batch-1 latency.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

GRAPH_INPUTS = {"patch_encoder": "image", "point_encoder": "points", "patch_decoder": "desc", "point_decoder": "desc"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def inputs_for(name: str, n: int, card: dict, rng: np.random.Generator) -> np.ndarray:
    if name == "patch_encoder":
        return rng.random((n, card["patch_size"], card["patch_size"], 3), dtype=np.float32)
    if name == "point_encoder":
        x = rng.uniform(-1, 1, (n, card["num_points"], 6)).astype(np.float32)
        x[..., 3:] = (x[..., 3:] + 1) / 2
        return x
    d = rng.standard_normal((n, card["descriptor_dim"])).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def bench_engine(model: Path, batches: list[int], min_seconds: float, chunks: bool = True) -> dict:
    """{graph: {batch: (patches/s, ms per batch)}} for the in-process engine."""
    from lcd.bundle import load_bundle
    from lcd.server.engine import Engine
    from lcd.server.settings import Settings

    settings = Settings(model=model)
    engine = Engine(load_bundle(model), settings)
    if chunks and settings.chunk_tune_s > 0:
        engine.tune_chunks(settings.chunk_tune_s, max_size=settings.max_batch_size)
    rng = np.random.default_rng(0)
    out = {}
    print(f"\n== in-process engine ({engine.threads} ORT intra-op threads of {settings.threads} cores, {','.join(engine.providers)}), "
          f"chunk sizes {engine.chunk_sizes if chunks else 'off (whole batches)'}")
    print(f"{'graph':<15}{'batch':>6}{'patches/s':>12}{'ms/batch':>11}")
    for name in GRAPH_INPUTS:
        out[name] = {}
        for b in batches:
            x = inputs_for(name, b, engine.bundle.card, rng)
            engine.run(name, x)  # warm
            n, t0 = 0, time.perf_counter()
            while True:
                engine.run(name, x)
                n += 1
                elapsed = time.perf_counter() - t0
                if elapsed >= min_seconds and n >= 3:
                    break
            out[name][b] = (n * b / elapsed, 1000 * elapsed / n)
            print(f"{name:<15}{b:>6}{out[name][b][0]:>12.1f}{out[name][b][1]:>11.2f}")
    engine.close()
    return out


class Server:
    def __init__(self, model: Path, data_dir: Path, env: dict[str, str]):
        self.port, self.grpc_port = free_port(), free_port()
        cmd = [sys.executable, "-m", "lcd.cli", "serve", "--port", str(self.port), "--grpc-port", str(self.grpc_port), "--model", str(model), "--data-dir", str(data_dir)]
        self.proc = subprocess.Popen(cmd, env={**os.environ, "LCD_LOG_LEVEL": "warning", **env}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.url = f"http://127.0.0.1:{self.port}"
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end:
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            if self.proc.poll() is not None:
                raise RuntimeError("lcd serve exited")
            time.sleep(0.1)
        raise RuntimeError("lcd serve not ready")

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(60)


async def closed_loop(make_client, x: np.ndarray, concurrency: int, duration: float) -> tuple[float, list[float], int]:
    """``concurrency`` workers each sending ``x`` back to back for ``duration`` s.

    Returns (patches/s, latencies in s, errors).
    """
    latencies: list[float] = []
    errors = 0
    clients = [make_client() for _ in range(concurrency)]
    for c in clients:  # connect and warm every client
        await c.describe_points(patches=x)
    t_end = time.perf_counter() + duration

    async def worker(client):
        nonlocal errors
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            try:
                await client.describe_points(patches=x)
                latencies.append(time.perf_counter() - t0)
            except Exception:  # counted, not hidden
                errors += 1

    t0, cpu0 = time.perf_counter(), time.process_time()
    await asyncio.gather(*(worker(c) for c in clients))
    elapsed = time.perf_counter() - t0
    CPU["client"] = (time.process_time() - cpu0) / elapsed
    for c in clients:
        await c.close()
    return len(latencies) * len(x) / elapsed, latencies, errors


CPU: dict[str, float] = {}  # the client's CPU of the last closed_loop, in cores


def process_cpu(pid: int) -> float:
    """CPU seconds (user + system) process ``pid`` used so far (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def bench_served(model: Path, concurrencies: list[int], duration: float, request_patches: int, card: dict, env: dict[str, str]) -> dict:
    from lcd.client import AsyncLCDClient, AsyncLCDGrpcClient

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        server = Server(model, Path(tmp), env)
        try:
            x = inputs_for("point_encoder", request_patches, card, np.random.default_rng(1))
            transports = {
                "REST": lambda: AsyncLCDClient(server.url, timeout=60, retries=0),
                "gRPC": lambda: AsyncLCDGrpcClient(f"127.0.0.1:{server.grpc_port}", timeout=60, retries=0),
            }
            print(f"\n== served point_encoder, {request_patches} patch(es) per request, {duration:.0f} s per point, server env {env or 'default (batch 256, delay 2 ms)'}")
            print(f"{'transport':<10}{'conc':>5}{'patches/s':>12}{'p50 ms':>9}{'p99 ms':>9}{'errors':>8}{'client cpu':>12}{'server cpu':>12}")
            for name, make in transports.items():
                for c in concurrencies:
                    s0, t0 = process_cpu(server.proc.pid), time.perf_counter()
                    tput, lat, err = asyncio.run(closed_loop(make, x, c, duration))
                    server_cpu = (process_cpu(server.proc.pid) - s0) / (time.perf_counter() - t0)  # includes warm-up calls: a slight overestimate
                    lat_ms = np.array(lat) * 1000 if lat else np.array([np.nan])
                    results[(name, c)] = (tput, float(np.percentile(lat_ms, 50)), float(np.percentile(lat_ms, 99)), err)
                    print(f"{name:<10}{c:>5}{tput:>12.1f}{results[(name, c)][1]:>9.2f}{results[(name, c)][2]:>9.2f}{err:>8}"
                          f"{100 * CPU['client']:>11.0f}%{100 * server_cpu:>11.0f}%")
            with httpx.Client(base_url=server.url) as client:
                text = client.get("/metrics").text
            count = _sample(text, 'lcd_inference_count_total{model="point_encoder"}')
            execs = _sample(text, 'lcd_inference_exec_count_total{model="point_encoder"}')
            print(f"server: {count:.0f} point patches in {execs:.0f} executions (mean batch {count / max(execs, 1):.1f})")
        finally:
            server.stop()
    return results


def _sample(text: str, series: str) -> float:
    for line in text.splitlines():
        if line.startswith(series + " "):
            return float(line.split()[-1])
    return 0.0


def main() -> None:
    from lcd.server.settings import resolve_model_path

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, default=None, help="bundle folder (default: the shipped default bundle)")
    p.add_argument("--duration", type=float, default=8.0, help="seconds per served measurement")
    p.add_argument("--engine-seconds", type=float, default=2.0, help="minimum seconds per engine measurement")
    p.add_argument("--request-patches", type=int, default=1, help="point patches per served request")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256])
    p.add_argument("--concurrency", type=int, nargs="+", default=[1, 8, 32])
    p.add_argument("--skip-served", action="store_true")
    p.add_argument("--no-chunks", action="store_true", help="engine: run whole batches (no warm-up chunk tuning)")
    p.add_argument("--server-env", action="append", default=[], metavar="LCD_X=V", help="environment of the served process, e.g. LCD_MAX_BATCH_SIZES={\"point_encoder\":4}")
    args = p.parse_args()
    model = resolve_model_path(args.model)
    import json

    card = json.loads((model / "model.json").read_text())
    print(f"model {card['name']} (D={card['descriptor_dim']}, trained={card.get('trained')}) on {platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    engine = bench_engine(model, args.batches, args.engine_seconds, chunks=not args.no_chunks)
    if args.skip_served:
        return
    env = dict(kv.split("=", 1) for kv in args.server_env)
    served = bench_served(model, args.concurrency, args.duration, args.request_patches, card, env)
    best = max(v[0] for v in engine["point_encoder"].values())
    b1_ms = engine["point_encoder"][1][1] if 1 in engine["point_encoder"] else float("nan")
    print("\n== goals")
    for name in ("REST", "gRPC"):
        top = max(c for t, c in served if t == name)
        tput, p50 = served[(name, top)][0], served[(name, 1)][1] if (name, 1) in served else float("nan")
        print(f"{name}: concurrency {top} throughput {tput:.1f} patches/s = {100 * tput / best:.0f}% of the engine's best {best:.1f} (goal >= 85%); "
              f"single-request p50 {p50:.2f} ms vs engine batch-1 {b1_ms:.2f} ms: +{p50 - b1_ms:.2f} ms (goal <= 5 ms)")


if __name__ == "__main__":
    main()
