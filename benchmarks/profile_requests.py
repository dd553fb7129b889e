"""Where a small request's time goes in ``lcd serve``: py-spy under load, stacks grouped by stage; prints a table (not a test).

A real ``lcd serve`` on the bundle; ``--clients`` concurrent callers send 1-row point-encoder requests for
``--seconds`` over one transport at a time: the Open Inference Protocol on gRPC (tritonclient), ``lcd.v1``
gRPC (``DescribePoints``, the SDK) and REST (``POST /describe/points``, the SDK) and the Open Inference
Protocol on REST (tritonclient). Meanwhile ``py-spy record --format raw`` samples every thread of the server
(``--rate`` Hz, GIL or not, idle frames left out). Each sample is charged to the first stage its stack shows,
innermost frame first (:data:`STAGES`: inference, batcher, transports, (de)serialization, the event loop,
thread hand-offs); the table gives each stage's share of the busy samples and the throughput of the run.

    python benchmarks/profile_requests.py [--model models/lcd-d256] [--clients 32] [--seconds 8] [--rows 1]
                                          [--loads rest grpc] [--top 15]

``--rows`` sets the point patches of each request; ``--loads`` picks transports (oip-grpc, grpc, rest, oip-rest);
``--top`` also prints the busiest frames outside inference (self time) of each load.

Needs py-spy (``pip install py-spy``) and permission to attach (root, or ptrace allowed).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

# (stage, substrings of a frame "function (file:line)"): the first match from the innermost frame outwards wins
STAGES = [
    ("inference: onnxruntime session run", ("onnxruntime", "run_once", "InferenceSession")),
    ("tensor encode / decode (numpy, protobuf, base64, json)", ("lcd/codec.py", "lcd/arrays.py", "to_tensor", "from_tensor", "json/", "base64",
                                                                "SerializeToString", "FromString", "frombuffer", "tobytes")),
    ("batcher: queue, coalesce, split / reassemble", ("server/batcher.py",)),
    ("Open Inference Protocol translation", ("server/oip/",)),
    ("service: checks, limits, deadlines", ("server/service.py", "lcd/checks.py")),
    ("gRPC transport (grpc.aio, cython)", ("grpc/", "grpc_api.py", "server/rpc.py", "_cython")),
    ("HTTP transport (uvicorn, starlette, FastAPI, pydantic)", ("uvicorn", "starlette", "fastapi", "httptools", "pydantic", "server/rest/",
                                                               "server/auth.py", "h11")),
    ("thread hand-offs (executors, futures, locks)", ("concurrent/futures", "threading.py", "queue.py", "run_in_executor", "call_soon_threadsafe")),
    ("event loop (asyncio, uvloop)", ("asyncio/", "uvloop", "selectors.py")),
    ("metrics", ("prometheus_client", "server/telemetry.py")),
]


def stage_of(frames: list[str]) -> str:
    for frame in reversed(frames):
        for stage, keys in STAGES:
            if any(k in frame for k in keys):
                return stage
    return "other"


def breakdown(raw: Path) -> tuple[dict[str, float], int]:
    shares, total, _ = breakdown_with_leaves(raw)
    return shares, total


def breakdown_with_leaves(raw: Path) -> tuple[dict[str, float], int, collections.Counter]:
    """Stage shares, busy samples, and the innermost frame's samples of every stage but inference."""
    counts: collections.Counter = collections.Counter()
    leaves: collections.Counter = collections.Counter()
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if not stack or not n.isdigit():
            continue
        frames = stack.split(";")
        frames = frames[1:] if frames and frames[0].startswith(("process", "thread")) else frames
        stage = stage_of(frames)
        counts[stage] += int(n)
        if frames and not stage.startswith("inference"):
            leaves[frames[-1]] += int(n)
    total = sum(counts.values()) or 1
    return {k: v / total for k, v in counts.most_common()}, total, leaves


async def oip_grpc(url: str, clients: int, seconds: float, rows: int = 1) -> int:
    import tritonclient.grpc.aio as aio
    from tritonclient.grpc import InferInput

    x = np.random.default_rng(0).random((rows, 1024, 6), dtype=np.float32)
    c = aio.InferenceServerClient(url)
    inp = InferInput("points", [rows, 1024, 6], "FP32")
    inp.set_data_from_numpy(x)
    n, end = 0, time.perf_counter() + seconds

    async def one():
        nonlocal n
        while time.perf_counter() < end:
            await c.infer("point_encoder", [inp])
            n += 1

    await asyncio.gather(*(one() for _ in range(clients)))
    await c.close()
    return n


async def sdk(make, clients: int, seconds: float, rows: int = 1) -> int:
    x = np.random.default_rng(0).random((rows, 1024, 6), dtype=np.float32)
    c = make()
    n, end = 0, time.perf_counter() + seconds

    async def one():
        nonlocal n
        while time.perf_counter() < end:
            await c.describe_points(patches=x)
            n += 1

    await asyncio.gather(*(one() for _ in range(clients)))
    await c.close()
    return n


async def oip_rest(url: str, clients: int, seconds: float, rows: int = 1) -> int:
    import httpx

    from lcd import arrays

    x = np.random.default_rng(0).random((rows, 1024, 6), dtype=np.float32)
    body = {"inputs": [{"name": "points", "shape": [rows, 1024, 6], "datatype": "FP32", "data": x.ravel().tolist()}]}
    n, end = 0, time.perf_counter() + seconds
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=httpx.Limits(max_connections=clients)) as c:

        async def one():
            nonlocal n
            while time.perf_counter() < end:
                (await c.post("/v2/models/point_encoder/infer", json=body)).raise_for_status()
                n += 1

        await asyncio.gather(*(one() for _ in range(clients)))
    del arrays
    return n


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, default=REPO / "models" / "lcd-d256")
    p.add_argument("--clients", type=int, default=32)
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--rate", type=int, default=200, help="py-spy samples per second")
    p.add_argument("--rows", type=int, default=1, help="point patches a request")
    p.add_argument("--loads", nargs="+", choices=["oip-grpc", "grpc", "rest", "oip-rest"], default=["oip-grpc", "grpc", "rest", "oip-rest"])
    p.add_argument("--top", type=int, default=0, help="also print this many busiest frames outside inference")
    p.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE", help="extra LCD_* settings of lcd serve")
    args = p.parse_args()

    from lcd.client import AsyncLCDClient, AsyncLCDGrpcClient
    from lcdtest.servers import ServerProcess

    tmp = Path(tempfile.mkdtemp(prefix="profile-"))
    srv = ServerProcess(args.model, tmp / "data", tmp / "serve.log", dict(kv.split("=", 1) for kv in args.env)).wait_ready()
    grpc_url = f"127.0.0.1:{srv.grpc_port}"
    r = args.rows
    every = {
        "oip-grpc": ("OIP gRPC (tritonclient)", lambda: oip_grpc(grpc_url, args.clients, args.seconds, r)),
        "grpc": ("lcd.v1 gRPC (SDK)", lambda: sdk(lambda: AsyncLCDGrpcClient(grpc_url, retries=0), args.clients, args.seconds, r)),
        "rest": ("REST /describe/points (SDK)", lambda: sdk(lambda: AsyncLCDClient(srv.url, retries=0), args.clients, args.seconds, r)),
        "oip-rest": ("OIP REST (JSON)", lambda: oip_rest(srv.url, args.clients, args.seconds, r)),
    }
    loads = dict(every[k] for k in args.loads)
    results = {}
    try:
        for name, load in loads.items():
            asyncio.run(load())  # warm-up round, not recorded
            raw = tmp / f"{len(results)}.txt"
            spy = subprocess.Popen(["py-spy", "record", "--format", "raw", "--rate", str(args.rate), "--duration", str(int(args.seconds)), "--nonblocking",
                                    "--threads", "-o", str(raw), "--pid", str(srv.proc.pid)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
            t0 = time.perf_counter()
            n = asyncio.run(load())
            wall = time.perf_counter() - t0
            spy.wait(60)
            shares, samples, leaves = breakdown_with_leaves(raw) if raw.exists() else ({}, 0, collections.Counter())
            results[name] = (n / wall, shares, samples)
            print(f"{name}: {n / wall:.0f} requests/s ({n * r / wall:.0f} patches/s), {samples} busy samples", flush=True)
            for frame, k in leaves.most_common(args.top):
                print(f"    {k / max(samples, 1):6.1%}  {frame}")
    finally:
        srv.stop()
    stages = [s for s, _ in STAGES] + ["other"]
    print("\n| stage (share of the server's busy samples) | " + " | ".join(results) + " |")
    print("|---|" + "---|" * len(results))
    print(f"| requests / s ({r} point patches each) | " + " | ".join(f"{r[0]:.0f}" for r in results.values()) + " |")
    for stage in stages:
        print(f"| {stage} | " + " | ".join(f"{r[1].get(stage, 0.0):.0%}" for r in results.values()) + " |")


if __name__ == "__main__":
    main()
