"""Benchmark of live tracking: a held-out run of frames streamed to ``lcd serve``; prints measured figures (not a test).

One run, one machine:

1. a real ``lcd serve`` on a fresh data folder; ``lcd map build``'s SDK call on the scan without the
   ``--frames`` range (the frames the streams then track: the map never saw them);
2. **one client over gRPC**: the range played forward then backward (a continuous camera path) for
   ``--laps`` laps through ``client.track``, lockstep (``window=1``: each frame waits for the last
   reply, round trips) and pipelined (``window=2``, the SDK's default): the server's per-frame
   milliseconds from the replies (p50 / p95; tracked frames alone too), frames per second at the
   client, states; and the same over the ``/track`` WebSocket;
3. **``--sessions`` concurrent sessions** (threads, one gRPC client each), the same path each: the
   slowest session's frames per second;
4. **the in-process baseline**: the same frames through :class:`lcd.track.Tracker` in this process with
   the same map (:func:`lcd.evaluation.tracking.evaluate_tracking`), all cores: its milliseconds per
   frame are the floor the served figures are read against.

    python benchmarks/bench_track.py --scan ../shared/data/apc-desk --frames 5:45 [--laps 3] [--sessions 4]

Without ``--scan`` a synthetic room is rendered (640x480). Goals (issue 38): tracked frames p50 <= 50 ms and
p95 <= 100 ms at 640x480; >= 15 frames/s from one client; 4 sessions each >= 5 frames/s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # lcdtest.servers: a real lcd serve on free ports


def pct(x, q):
    return round(float(np.percentile(np.asarray(x, np.float64), q)), 2) if len(x) else None


def path_frames(scan, numbers: list[int], laps: int) -> list[bytes]:
    """The frames' encoded files, forward then backward, ``laps`` times (a continuous camera path)."""
    data = {i: Path(scan.color_paths[i]).read_bytes() for i in numbers}
    lap = numbers + numbers[-2:0:-1]
    return [data[i] for i in lap * laps]


def stream(client, frames: list[bytes], intr, window: int | None) -> dict:
    t = time.perf_counter()
    results = list(client.track(frames, intr, window=window, timeout=120))
    wall = time.perf_counter() - t
    ms = [r.server_ms for r in results]
    tracked = [r.server_ms for r in results if r.state == "tracking"]
    states = [r.state for r in results]
    return {"frames": len(frames), "answered": len(results), "fps": round(len(results) / wall, 2), "server_ms_p50": pct(ms, 50),
            "server_ms_p95": pct(ms, 95), "tracking_ms_p50": pct(tracked, 50), "tracking_ms_p95": pct(tracked, 95),
            **{s: states.count(s) for s in ("relocalized", "tracking", "lost", "error")}, "dropped": results[-1].dropped_total if results else 0}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scan", type=Path, default=None, help="an RGB-D scan with poses (default: a synthetic 640x480 room)")
    p.add_argument("--frames", default="15:45", help="the run of frames tracked (held out of the map)")
    p.add_argument("--model", type=Path, default=REPO / "models" / "lcd-d256")
    p.add_argument("--laps", type=int, default=3, help="forward-and-back passes over the run per stream")
    p.add_argument("--sessions", type=int, default=4, help="concurrent sessions of step 3")
    p.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    p.add_argument("--env", nargs="*", default=[], metavar="LCD_NAME=VALUE", help="settings of the server")
    args = p.parse_args()
    env = dict(kv.split("=", 1) for kv in args.env)

    from lcd.client import LCDClient, LCDGrpcClient
    from lcd.evaluation.tracking import evaluate_tracking
    from lcd.scans import open_scan, parse_frames
    from lcdtest.servers import ServerProcess

    tmp = Path(tempfile.mkdtemp(prefix="bench-track-"))
    if args.scan is None:
        from lcd.synthetic import make_scene, write_scene

        args.scan = write_scene(make_scene(seed=3, width=640, height=480, num_frames=60), tmp / "room")
    scan = open_scan(args.scan)
    sl = parse_frames(args.frames)
    numbers = [i for i in range(len(scan))[sl] if scan.valid[i]]
    intr = scan.intrinsics
    print(f"machine: {platform.processor() or platform.machine()}, {len(os.sched_getaffinity(0))} cores; scan {scan.name} "
          f"({intr.width}x{intr.height}), tracked frames {numbers[0]}:{numbers[-1] + 1} held out of the map")  # fmt: skip
    result: dict = {"scan": str(args.scan), "frames": args.frames, "model": str(args.model), "env": env}
    srv = ServerProcess(args.model, tmp / "data", tmp / "serve.log", env=env).wait_ready()
    try:
        with LCDClient(srv.url, timeout=300.0) as c:
            t = time.perf_counter()
            records = c.build_map(args.scan, "bench", exclude=f"{numbers[0]}:{numbers[-1] + 1}", progress=False)
            result["map"] = {"submaps": len(records), "seconds": round(time.perf_counter() - t, 1), "features": sum(r["features"]["count"] for r in records)}
        print(f"map: {json.dumps(result['map'])}")
        frames = path_frames(scan, numbers, args.laps)
        grpc_url = f"127.0.0.1:{srv.grpc_port}"
        with LCDGrpcClient(grpc_url) as g, LCDClient(srv.url) as h:
            list(g.track(frames[:2], intr))  # warm-up: a first relocalization loads the submaps
            for name, client, window in (("grpc, lockstep", g, 1), ("grpc, window 2", g, 2), ("websocket, window 2", h, 2)):
                result[name] = stream(client, frames, intr, window)
                print(f"one client, {name}: {json.dumps(result[name])}")
        per: list[dict] = [{} for _ in range(args.sessions)]

        def run(k: int) -> None:
            with LCDGrpcClient(grpc_url) as c:
                per[k] = stream(c, frames, intr, 2)

        threads = [threading.Thread(target=run, args=(k,)) for k in range(args.sessions)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        result["sessions"] = {"count": args.sessions, "fps_min": min(x["fps"] for x in per), "fps_each": [x["fps"] for x in per],
                              "server_ms_p50": pct([x["server_ms_p50"] for x in per], 50), "lost": sum(x["lost"] for x in per)}  # fmt: skip
        print(f"{args.sessions} sessions at once: {json.dumps(result['sessions'])}")
    finally:
        srv.stop()
    base = evaluate_tracking(args.scan, args.model, sl)
    s = base["summary"]
    result["in_process"] = {k: s[k] for k in ("ms_p50", "ms_p95", "tracking_ms_p50", "tracking_ms_p95", "fps", "within_0.1m_5deg", "ate_rmse_m")}
    print(f"in-process baseline (one pass, forward): {json.dumps(result['in_process'])}")
    if args.out:
        args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
