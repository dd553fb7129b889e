"""Benchmark of the descriptor service against in-process onnxruntime; prints figures (not a test).

One run, one machine, in this order:

1. Reference: in-process onnxruntime with every core (``lcd.runtime.Model``, intra-op
   threads = cores, no spinning), each graph at batches 1, 16 and 256: patches/s and ms per
   batch; the best point-encoder rate is the reference of the served figures. The point
   encoder is measured again after the served rows and the better of the two is kept, so
   a slow phase of the machine during one measurement cannot flatter the ratios (the
   ``x ref`` column printed with the served rows uses the first; the goals use the best).
2. Served: a real ``lcd serve`` subprocess per thread-budget configuration (``--configs``:
   inference workers x intra-op threads), closed-loop clients (the async SDK, retries off)
   at concurrency 1, 8 and 32 over REST and gRPC, each request carrying 1 or 16 point
   patches: throughput, p50 / p99 latency, and the ratio to the reference.
3. The big fragment: a cloud of ``--fragment-points`` points with ``--fragment-keypoints``
   voxel keypoints (a fused synthetic room, or ``--fragment-scan`` frames of a real scan),
   described in-process (:func:`lcd.describe.describe_cloud` with the all-core model:
   extraction then encoding, each timed) and served (``/describe/points`` with the cloud and
   the keypoints, REST and gRPC), with the extraction rate of ``CloudPatcher`` alone.

    python benchmarks/bench_service.py [--model PATH] [--duration 5] [--configs 1x2 2x1 1x1]

Goals (speed issues): served point-patch throughput at concurrency 32 >= 0.85 of the reference
for REST and gRPC, >= 0.9 with 16 patches a request; the big-fragment request >= 0.85 of in-process extraction + encoding;
a single small request's p50 within 5 ms of the reference's batch-1 latency; extraction
>= 5000 patches/s.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np

GRAPHS = ("patch_encoder", "point_encoder", "patch_decoder", "point_decoder")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def inputs_for(name: str, n: int, spec, rng: np.random.Generator) -> np.ndarray:
    if name == "patch_encoder":
        return rng.random((n, spec.patch_size, spec.patch_size, 3), dtype=np.float32)
    if name == "point_encoder":
        x = rng.uniform(-1, 1, (n, spec.num_points, 6)).astype(np.float32)
        x[..., 3:] = (x[..., 3:] + 1) / 2
        return x
    d = rng.standard_normal((n, spec.descriptor_dim)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def process_cpu(pid: int) -> float:
    """CPU seconds (user + system) process ``pid`` and its live descendants used so far (Linux /proc; nan if ``pid`` is gone)."""
    pids, todo = [], [pid]
    while todo:
        p = todo.pop()
        pids.append(p)
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                todo += [int(c) for c in Path(f"/proc/{p}/task/{task}/children").read_text().split()]
        except OSError:
            pass
    ticks = []
    for p in pids:
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            ticks.append(int(fields[11]) + int(fields[12]))
        except (OSError, IndexError, ValueError):
            if p == pid:
                return float("nan")
    return sum(ticks) / os.sysconf("SC_CLK_TCK")


def cores() -> int:
    return len(os.sched_getaffinity(0))


def bench_reference(model_dir: Path, batches: list[int], min_seconds: float, graphs: tuple[str, ...] = GRAPHS) -> dict:
    """{graph: {batch: (patches/s, ms per batch)}} of in-process onnxruntime with every core."""
    from lcd.runtime import Model

    model = Model(model_dir, threads=cores())
    rng = np.random.default_rng(0)
    out = {}
    print(f"\n== reference: in-process onnxruntime, {cores()} intra-op threads (every core), whole batches")
    print(f"{'graph':<15}{'batch':>6}{'patches/s':>12}{'ms/batch':>11}")
    for name in graphs:
        out[name] = {}
        for b in batches:
            x = inputs_for(name, b, model.spec, rng)
            model.run(name, x)  # warm
            n, t0 = 0, time.perf_counter()
            while True:
                model.run(name, x)
                n += 1
                elapsed = time.perf_counter() - t0
                if elapsed >= min_seconds and n >= 3:
                    break
            out[name][b] = (n * b / elapsed, 1000 * elapsed / n)
            print(f"{name:<15}{b:>6}{out[name][b][0]:>12.1f}{out[name][b][1]:>11.2f}")
    return out


class Server:
    def __init__(self, model: Path, data_dir: Path, env: dict[str, str]):
        self.port, self.grpc_port = free_port(), free_port()
        cmd = [sys.executable, "-m", "lcd.cli", "serve", "--port", str(self.port), "--grpc-port", str(self.grpc_port), "--model", str(model), "--data-dir", str(data_dir)]
        clean = {k: v for k, v in os.environ.items() if not k.startswith("LCD_")}
        self.proc = subprocess.Popen(cmd, env={**clean, "LCD_LOG_LEVEL": "warning", **env}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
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


async def closed_loop(make_client, call, concurrency: int, duration: float) -> tuple[int, list[float], int, float]:
    """``concurrency`` workers each repeating ``call(client)`` for ``duration`` s: (calls, latencies s, errors, elapsed s)."""
    latencies: list[float] = []
    errors: Counter[str] = Counter()  # "Type: message" -> count, printed so a failed call says what it was
    clients = [make_client() for _ in range(concurrency)]
    for c in clients:  # connect and warm every client
        await call(c)
    t_end = time.perf_counter() + duration

    async def worker(client):
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            try:
                await call(client)
                latencies.append(time.perf_counter() - t0)
            except Exception as exc:  # counted and named, not hidden
                errors[f"{type(exc).__name__}: {str(exc)[:120]}"] += 1

    t0 = time.perf_counter()
    await asyncio.gather(*(worker(c) for c in clients))
    elapsed = time.perf_counter() - t0
    for c in clients:
        await c.close()
    for what, n in errors.items():
        print(f"  {n} failed call(s): {what}")
    return len(latencies), latencies, sum(errors.values()), elapsed


def transports(server: Server) -> dict:
    from lcd.client import AsyncLCDClient, AsyncLCDGrpcClient

    return {
        "REST": lambda: AsyncLCDClient(server.url, timeout=120, retries=0),
        "gRPC": lambda: AsyncLCDGrpcClient(f"127.0.0.1:{server.grpc_port}", timeout=120, retries=0),
    }


def bench_served(model: Path, config: str, concurrencies: list[int], sizes: list[int], duration: float, spec, reference: float, extra_env: dict) -> dict:
    workers, threads = (int(v) for v in config.split("x"))
    env = {"LCD_INFERENCE_WORKERS": str(workers), "LCD_INTRA_OP_THREADS": str(threads), **extra_env}
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        server = Server(model, Path(tmp), env)
        try:
            print(f"\n== served point_encoder, {workers} inference worker(s) x {threads} intra-op thread(s), {duration:.0f} s per point{', ' + str(extra_env) if extra_env else ''}")
            print(f"{'transport':<10}{'patches':>8}{'conc':>5}{'patches/s':>12}{'x ref':>7}{'p50 ms':>9}{'p99 ms':>9}{'errors':>8}{'client cpu':>12}{'server cpu':>12}")
            for n in sizes:
                x = inputs_for("point_encoder", n, spec, np.random.default_rng(1))
                for name, make in transports(server).items():
                    for c in concurrencies:
                        s0, c0, t0 = process_cpu(server.proc.pid), time.process_time(), time.perf_counter()
                        calls, lat, err, elapsed = asyncio.run(closed_loop(make, lambda cl: cl.describe_points(patches=x), c, duration))
                        wall = time.perf_counter() - t0  # includes the warm-up calls: CPU shares are slight overestimates
                        server_cpu, client_cpu = (process_cpu(server.proc.pid) - s0) / wall, (time.process_time() - c0) / wall
                        lat_ms = np.array(lat) * 1000 if lat else np.array([np.nan])
                        tput = calls * n / elapsed
                        results[(name, n, c)] = (tput, float(np.percentile(lat_ms, 50)), float(np.percentile(lat_ms, 99)), err, client_cpu, server_cpu)
                        print(f"{name:<10}{n:>8}{c:>5}{tput:>12.1f}{tput / reference:>7.2f}{results[(name, n, c)][1]:>9.2f}{results[(name, n, c)][2]:>9.2f}{err:>8}"
                              f"{100 * client_cpu:>11.0f}%{100 * server_cpu:>11.0f}%")
        finally:
            server.stop()
    return results


def fragment(points: int, keypoints: int, scan: Path | None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A fused cloud (points, 6) and about ``keypoints`` voxel keypoints of it."""
    from lcd.patches import cloud_from_frame, voxel_keypoints

    if scan is not None:
        from lcd.scans import open_scan

        sc = open_scan(scan)
        frames = [sc.frame(i) for i in range(0, min(len(sc), 50), 5) if sc.valid[i]]
    else:
        from lcd.synthetic import make_scene

        scene = make_scene(seed=seed, width=320, height=240, num_frames=12)
        frames = [scene.frame(i) for i in range(len(scene))]
    cloud = np.concatenate([cloud_from_frame(f, stride=1, max_depth=4.0) for f in frames])
    rng = np.random.default_rng(seed)
    cloud = cloud[rng.choice(len(cloud), min(points, len(cloud)), replace=False)]
    voxel = 0.05
    for _ in range(30):  # the voxel size that gives about the asked number of keypoints
        kp = voxel_keypoints(cloud, voxel)
        if abs(len(kp) - keypoints) < 0.05 * keypoints:
            break
        voxel *= (len(kp) / keypoints) ** (1 / 2)
    return cloud.astype(np.float32), kp.astype(np.float32)


def bench_fragment(model: Path, config: str, points: int, keypoints: int, scan: Path | None, repeats: int, chunk: int) -> dict:
    from lcd.describe import describe_cloud
    from lcd.patches import CloudPatcher
    from lcd.runtime import Model

    cloud, kp = fragment(points, keypoints, scan)
    # the reference encodes in its fastest batch size (one batch of thousands of patches thrashes memory)
    model_ = Model(model, graphs=("point_encoder",), threads=cores(), chunk_sizes={"point_encoder": chunk})
    spec = model_.spec
    print(f"\n== big fragment: {len(cloud)} points, {len(kp)} keypoints ({'scan ' + str(scan) if scan else 'a fused synthetic room'}); "
          f"the reference encodes in batches of {chunk}")
    best = {"extract": np.inf, "encode": np.inf, "total": np.inf}
    for _ in range(repeats):
        t0 = time.perf_counter()
        patcher = CloudPatcher(cloud)
        patches, valid = patcher.patches(kp, np.random.default_rng(0), radius=spec.radius, num_points=spec.num_points)
        t1 = time.perf_counter()
        model_.run("point_encoder", patches[valid])
        t2 = time.perf_counter()
        best["extract"], best["encode"] = min(best["extract"], t1 - t0), min(best["encode"], t2 - t1)
        t0 = time.perf_counter()
        describe_cloud(model_, spec, cloud, kp)
        best["total"] = min(best["total"], time.perf_counter() - t0)
    print(f"in-process (all cores): extraction {best['extract']:.2f} s ({len(kp) / best['extract']:.0f} patches/s), encoding {best['encode']:.2f} s "
          f"({valid.sum() / best['encode']:.0f} patches/s); describe_cloud end to end {best['total']:.2f} s")
    workers, threads = (int(v) for v in config.split("x"))
    served = {}
    with tempfile.TemporaryDirectory() as tmp:
        server = Server(model, Path(tmp), {"LCD_INFERENCE_WORKERS": str(workers), "LCD_INTRA_OP_THREADS": str(threads)})
        try:
            for name, make in transports(server).items():
                async def once():
                    c = make()
                    try:
                        await c.describe_points(cloud=cloud[:2000], keypoints=kp[:8])  # connect, warm
                        times = []
                        for _ in range(repeats):
                            t0 = time.perf_counter()
                            d, _, ok = await c.describe_points(cloud=cloud, keypoints=kp)
                            times.append(time.perf_counter() - t0)
                        return min(times), int(ok.sum())
                    finally:
                        await c.close()

                seconds, n_ok = asyncio.run(once())
                served[name] = seconds
                print(f"served {name} ({workers}x{threads}): {seconds:.2f} s ({len(kp) / seconds:.0f} keypoints/s, {n_ok} valid) = "
                      f"{best['extract'] + best['encode']:.2f} / {seconds:.2f} = {(best['extract'] + best['encode']) / seconds:.2f} of in-process extraction + encoding")
        finally:
            server.stop()
    return {"in_process": best, "served": served, "keypoints": len(kp), "points": len(cloud)}


def main() -> None:
    from lcd.bundle import load_bundle
    from lcd.server.settings import resolve_model_path

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, default=None, help="bundle folder (default: the shipped default bundle)")
    p.add_argument("--duration", type=float, default=5.0, help="seconds per served measurement")
    p.add_argument("--engine-seconds", type=float, default=2.0, help="minimum seconds per reference measurement")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256])
    p.add_argument("--concurrency", type=int, nargs="+", default=[1, 8, 32])
    p.add_argument("--request-patches", type=int, nargs="+", default=[1, 16])
    p.add_argument("--configs", nargs="+", default=["1x2", "2x1", "1x1"], help="server thread budgets, WORKERSxTHREADS (1x1: the old default on 2 cores)")
    p.add_argument("--fragment-points", type=int, default=107_000)
    p.add_argument("--fragment-keypoints", type=int, default=3350)
    p.add_argument("--fragment-scan", type=Path, default=None, help="fuse the fragment from this scan's first 50 frames instead")
    p.add_argument("--fragment-repeats", type=int, default=2)
    p.add_argument("--skip-served", action="store_true")
    p.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    p.add_argument("--server-env", action="append", default=[], metavar="LCD_X=V", help="more environment of the served process")
    args = p.parse_args()
    model = resolve_model_path(args.model)
    spec = load_bundle(model).spec
    print(f"model {model.name} (D={spec.descriptor_dim}) on {platform.processor() or platform.machine()}, {cores()} cores")
    ref = bench_reference(model, args.batches, args.engine_seconds)
    best = max(v[0] for v in ref["point_encoder"].values())
    figures = {"reference": {g: {str(b): v for b, v in d.items()} for g, d in ref.items()}, "served": {}}
    if not args.skip_served:
        for config in args.configs:
            served = bench_served(model, config, args.concurrency, args.request_patches, args.duration, spec, best, dict(kv.split("=", 1) for kv in args.server_env))
            figures["served"][config] = {f"{t} {n} {c}": v for (t, n, c), v in served.items()}
        # the reference again after the served rows, the best of the two kept: a slow phase of the machine during
        # the first measurement must not flatter the served ratios
        again = bench_reference(model, args.batches, args.engine_seconds, graphs=("point_encoder",))["point_encoder"]
        ref["point_encoder"] = {b: max(v, again[b]) for b, v in ref["point_encoder"].items()}
        figures["reference_after"] = {str(b): v for b, v in again.items()}
        best_after = max(v[0] for v in ref["point_encoder"].values())
        print(f"reference point_encoder: {best:.1f} before the served rows, {max(v[0] for v in again.values()):.1f} after; the goals use the best, {best_after:.1f}")
        best = best_after
        fastest = max(ref["point_encoder"], key=lambda b: ref["point_encoder"][b][0])
        frag = bench_fragment(model, args.configs[0], args.fragment_points, args.fragment_keypoints, args.fragment_scan, args.fragment_repeats, fastest)
        figures["fragment"] = frag
        print("\n== goals")
        b1 = ref["point_encoder"][1][1] if 1 in ref["point_encoder"] else float("nan")
        for config, served in figures["served"].items():
            for t in ("REST", "gRPC"):
                top = max(args.concurrency)
                for n in args.request_patches:
                    tput = served[f"{t} {n} {top}"][0]
                    print(f"{config} {t}: concurrency {top}, {n} patch(es)/request: {tput:.1f} patches/s = {tput / best:.2f} of the reference {best:.1f} (goal >= {0.9 if n >= 16 else 0.85})")
                if 1 in args.concurrency and 1 in args.request_patches:
                    p50 = served[f"{t} 1 1"][1]
                    print(f"{config} {t}: single-request p50 {p50:.2f} ms vs reference batch-1 {b1:.2f} ms: +{p50 - b1:.2f} ms (goal <= 5 ms)")
        inproc = frag["in_process"]["extract"] + frag["in_process"]["encode"]
        for t, s in frag["served"].items():
            print(f"big fragment {t}: {s:.2f} s served vs {inproc:.2f} s in-process extraction + encoding = {inproc / s:.2f} (goal >= 0.85)")
        print(f"extraction: {frag['keypoints'] / frag['in_process']['extract']:.0f} patches/s (goal >= 5000)")
    if args.out:
        args.out.write_text(json.dumps(figures, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()
