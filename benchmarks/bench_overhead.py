"""A request's cost to the server besides inference: server CPU per call on a near-free model; prints figures (not a test).

The model is the test stand-in bundle with a point encoder that takes the mean point (microseconds a row), so
what a server spends on a call is its transport, parsing, checks, batching and hand-offs. Three servers get
the same ``tritonclient.grpc.aio`` load (``--clients`` callers, ``infer("point_encoder", (n, 1024, 6))`` back to
back for ``--seconds``, n = each of ``--rows``), alternating cell by cell, ``--repeats`` times:

- ``lcd serve``: its Open Inference Protocol endpoint (the gRPC port);
- Triton: the real ``tritonserver`` of the ``nvidia-pytriton`` wheel on ``lcd export triton --backend python``
  of the same bundle (C++ front end, dynamic batching, python backend running onnxruntime); ``--no-triton``
  leaves it out;
- ``grpc.aio`` alone: a bare ``grpc.aio`` server in its own process answering every ``ModelInfer`` with a
  fixed reply, no model, no checks, no batching: the floor of any Python ``grpc.aio`` front end.

- ``lcd serve``'s handler alone (``--handler``): the same calls in this process, straight into
  ``InferenceServicer.ModelInfer`` (parse the request bytes, checks, the batcher, the engine's compute thread,
  the reply serialized), no transport: what our own code costs a call; its CPU is this process's.

Printed per cell: calls/s and the server's CPU per call (user + system time of the server process and its
children over the cell, divided by the calls), medians over the repeats. CPU time per call moves less than
throughput with whatever else the machine runs, so it is the figure to compare.

    python benchmarks/bench_overhead.py [--clients 32] [--seconds 5] [--repeats 3] [--rows 1 16] [--no-triton] [--handler]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # lcdtest: the real servers of the test suite
sys.path.insert(0, str(REPO / "benchmarks"))


def bare_grpc_aio(port: int, dim: int) -> None:
    """A ``grpc.aio`` server whose ``ModelInfer`` returns a fixed reply (run in a child process)."""
    import grpc

    from lcd.oip import inference_pb2 as pb

    async def main() -> None:
        out = pb.ModelInferResponse.InferOutputTensor(name="descriptors", datatype="FP32", shape=[1, dim])
        reply = pb.ModelInferResponse(model_name="point_encoder", model_version="1", outputs=[out], raw_output_contents=[bytes(4 * dim)])

        async def infer(request, context):
            return reply

        handler = grpc.unary_unary_rpc_method_handler(infer, request_deserializer=pb.ModelInferRequest.FromString,
                                                      response_serializer=pb.ModelInferResponse.SerializeToString)  # fmt: skip
        server = grpc.aio.server(options=[("grpc.max_receive_message_length", 64 * 2**20)])
        server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler("inference.GRPCInferenceService", {"ModelInfer": handler}),))
        server.add_insecure_port(f"127.0.0.1:{port}")
        await server.start()
        await server.wait_for_termination()

    asyncio.run(main())


class BareProcess:
    """:func:`bare_grpc_aio` in a child process: ``grpc_url``, ``pid``, ``stop()``."""

    def __init__(self, dim: int):
        from lcdtest.servers import free_port

        port = free_port()
        self.grpc_url = f"127.0.0.1:{port}"
        self.proc = multiprocessing.get_context("spawn").Process(target=bare_grpc_aio, args=(port, dim), daemon=True)
        self.proc.start()
        self.pid = self.proc.pid

    def wait_ready(self, timeout: float = 30.0) -> "BareProcess":
        import grpc

        with grpc.insecure_channel(self.grpc_url) as channel:
            grpc.channel_ready_future(channel).result(timeout=timeout)
        return self

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.join(10)


async def handler_load(model: Path, data_dir: Path, rows: int, clients: int, seconds: float) -> tuple[float, float]:
    """``clients`` callers of ``InferenceServicer.ModelInfer`` in this process for ``seconds``; (calls/s, CPU us a call)."""
    from lcd.oip import inference_pb2 as pb
    from lcd.server.oip.grpc_api import InferenceServicer
    from lcd.server.service import Service
    from lcd.server.settings import Settings

    class Context:  # what ModelInfer asks of a grpc.aio context
        def time_remaining(self):
            return None

    service = Service(Settings(model=model, data_dir=data_dir, grpc_enabled=False))
    await service.start()
    servicer = InferenceServicer(service)
    x = np.random.default_rng(0).random((rows, 1024, 6), dtype=np.float32)
    data = pb.ModelInferRequest(
        model_name="point_encoder", inputs=[pb.ModelInferRequest.InferInputTensor(name="points", datatype="FP32", shape=list(x.shape))],
        outputs=[pb.ModelInferRequest.InferRequestedOutputTensor(name="descriptors")], raw_input_contents=[x.tobytes()],
    ).SerializeToString()  # fmt: skip
    calls = 0

    async def caller(t_end: float) -> None:
        nonlocal calls
        while time.perf_counter() < t_end:
            reply = await servicer.ModelInfer(pb.ModelInferRequest.FromString(data), Context())
            reply.SerializeToString()
            calls += 1

    try:
        await asyncio.gather(*(caller(time.perf_counter() + 0.5) for _ in range(clients)))  # warm-up
        calls, c0, t0 = 0, time.process_time(), time.perf_counter()
        await asyncio.gather(*(caller(time.perf_counter() + seconds) for _ in range(clients)))
        return calls / (time.perf_counter() - t0), (time.process_time() - c0) / max(calls, 1) * 1e6
    finally:
        await service.stop()



def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--clients", type=int, default=32)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rows", type=int, nargs="+", default=[1, 16], help="point patches a request")
    p.add_argument("--no-triton", action="store_true", help="leave the Triton peer out")
    p.add_argument("--handler", action="store_true", help="also time lcd serve's handler alone, in this process (no transport)")
    args = p.parse_args()

    from bench_service import process_cpu
    from bench_triton import load

    from lcdtest.servers import ServerProcess
    from lcdtest.standin import make_standin_bundle

    dim = 256
    tmp = Path(tempfile.mkdtemp(prefix="bench-overhead-"))
    model = make_standin_bundle(tmp / "standin", dim=dim, point_encoder="mean")
    servers: dict[str, tuple[object, str, int]] = {}  # name -> (process, gRPC address, pid)
    try:
        ours = ServerProcess(model, tmp / "data", tmp / "serve.log").wait_ready()
        servers["lcd serve"] = (ours, f"127.0.0.1:{ours.grpc_port}", ours.proc.pid)
        if not args.no_triton:
            from lcd.cli import main as cli
            from lcdtest import triton

            cli(["export", "triton", "--model", str(model), "--out", str(tmp / "repo"), "--backend", "python"])
            peer = triton.TritonProcess(triton.find(), tmp / "repo", tmp / "triton.log").wait_ready()
            servers["Triton"] = (peer, peer.grpc_url, peer.proc.pid)
        bare = BareProcess(dim).wait_ready()
        servers["grpc.aio alone"] = (bare, bare.grpc_url, bare.pid)
        print(f"{len(os.sched_getaffinity(0))} cores; near-free model (stand-in, mean-point encoder, d{dim}); "
              f"{args.clients} clients x {args.seconds:g} s, {args.repeats} repeats, alternating")  # fmt: skip
        cells: dict[tuple[str, int], list[tuple[float, float]]] = {}
        for rep in range(args.repeats):
            for rows in args.rows:
                for name in list(servers) if rep % 2 == 0 else list(servers)[::-1]:
                    _, url, pid = servers[name]
                    c0 = process_cpu(pid)
                    r = asyncio.run(load(url, rows, args.clients, args.seconds, seed=rep))
                    us = (process_cpu(pid) - c0) / max(r["requests"], 1) * 1e6
                    calls = r["patches_s"] / rows
                    cells.setdefault((name, rows), []).append((calls, us))
                    print(f"  repeat {rep + 1}, {rows} rows, {name}: {calls:.0f} calls/s, server CPU {us:.0f} us a call, {r['errors']} errors", flush=True)
                if args.handler:
                    calls, us = asyncio.run(handler_load(model, tmp / "data-handler", rows, args.clients, args.seconds))
                    cells.setdefault(("lcd serve's handler alone", rows), []).append((calls, us))
                    print(f"  repeat {rep + 1}, {rows} rows, lcd serve's handler alone: {calls:.0f} calls/s, CPU {us:.0f} us a call", flush=True)
    finally:
        for proc, _, _ in servers.values():
            proc.stop()
    print("\n| rows a request | server | calls/s | server CPU a call (us) |")
    print("|---|---|---|---|")
    for rows in args.rows:
        for name in [*servers, *(["lcd serve's handler alone"] if args.handler else [])]:
            v = cells[(name, rows)]
            print(f"| {rows} | {name} | {np.median([c for c, _ in v]):.0f} | {np.median([u for _, u in v]):.0f} |")


if __name__ == "__main__":
    main()
