"""Soak: mixed REST + gRPC load on every endpoint of a real ``lcd serve`` for some minutes.

    python benchmarks/soak.py --minutes 10 [--model models/lcd-d256] [--workers 4] [--out soak]

Starts its own server (free loopback ports, a temporary data folder), then ``--workers``
threads per transport loop over every operation through the SDK (describe image patches,
image + keypoints, point patches, a cloud; match; reconstruct both domains; add, get, list,
search and delete submaps; localize; complete depth). It prints throughput, p50 / p99
latency per operation, error counts by status, the server's RSS over time, and writes
``soak.json`` and ``soak.png`` (RSS and throughput against time) to ``--out``.
Goal (reliability issue): RSS growth < 50 MB after the first minute, no 5xx.
This is a benchmark that prints measured figures, not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def scene_inputs(seed: int = 0) -> dict:
    from lcd.patches import cloud_from_frame
    from lcd.synthetic import make_scene

    scene = make_scene(seed=seed, width=160, height=120, num_frames=4)
    cloud = cloud_from_frame(scene.frame(1))
    centre = cloud[len(cloud) // 2, :3]
    part = cloud[np.linalg.norm(cloud[:, :3] - centre, axis=1) < 1.0]
    rng = np.random.default_rng(seed)
    depth = scene.depths[2]
    uv = np.stack([rng.uniform(5, 155, 300), rng.uniform(5, 115, 300)], 1).astype(np.float32)
    z = depth[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)].astype(np.float32)
    return {"scene": scene, "cloud": part, "uv": uv, "z": z, "rng": rng}


def operations(c, inputs: dict, tag: str):
    """(name, thunk) pairs covering every endpoint; submap ids are unique per worker."""
    scene, cloud, rng = inputs["scene"], inputs["cloud"], inputs["rng"]
    intr = scene.intrinsics
    counter = {"n": 0}

    def add_search_delete():
        counter["n"] += 1
        sid = f"{tag}-{counter['n']}"
        c.add_submap(sid, cloud, {"n": counter["n"]})
        c.get_submap(sid)
        c.list_submaps()
        c.search_submaps(scene.colors[1], k=3)
        c.delete_submap(sid)

    patches = rng.integers(0, 256, (8, 64, 64, 3), dtype=np.uint8)
    points = np.concatenate([rng.uniform(-1, 1, (8, 1024, 3)), rng.uniform(0, 1, (8, 1024, 3))], axis=2).astype(np.float32)
    return [
        ("describe image patches", lambda: c.describe_image(patches=patches)),
        ("describe image keypoints", lambda: c.describe_image(image=scene.colors[0], keypoints=inputs["uv"][:32], patch_size=32)),
        ("describe point patches", lambda: c.describe_points(patches=points)),
        ("describe cloud", lambda: c.describe_points(cloud=cloud, voxel_size=0.3)),
        ("match", lambda: c.match(rng.normal(size=(200, 16)).astype(np.float32), rng.normal(size=(300, 16)).astype(np.float32))),
        ("reconstruct", lambda: (c.reconstruct(c.describe_points(patches=points[:2]), "image"), c.reconstruct(c.describe_points(patches=points[:2]), "points"))),
        ("submaps", add_search_delete),
        ("localize", lambda: c.localize(scene.colors[1], intr, cloud=cloud, max_keypoints=128)),
        ("complete depth", lambda: c.complete_depth(scene.colors[2], inputs["uv"], inputs["z"], intr, grid=10)),
    ]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "lcd-d256")
    ap.add_argument("--workers", type=int, default=2, help="threads per transport")
    ap.add_argument("--sample-s", type=float, default=5.0, help="RSS sampling period")
    ap.add_argument("--out", type=Path, default=Path("soak"))
    args = ap.parse_args(argv)

    from lcd.client import LCDClient, LCDError, LCDGrpcClient

    port, grpc_port = free_port(), free_port()
    data = Path(tempfile.mkdtemp(prefix="lcd-soak-"))
    env = {k: v for k, v in os.environ.items() if not k.startswith("LCD_")} | {"LCD_LOG_LEVEL": "warning"}
    cmd = [sys.executable, "-m", "lcd.cli", "serve", "--port", str(port), "--grpc-port", str(grpc_port), "--model", str(args.model), "--data-dir", str(data)]
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT)
    url = f"http://127.0.0.1:{port}"
    with LCDClient(url, timeout=120) as probe:
        t_end = time.monotonic() + 120
        while not probe.ready() and time.monotonic() < t_end:
            time.sleep(0.2)
        # the first submap of a store fits the VLAD dictionary: give it one with enough descriptors
        probe.add_submap("soak-anchor", scene_inputs()["cloud"])

    stats: dict[str, list[float]] = defaultdict(list)
    errors: dict[str, int] = defaultdict(int)
    done_times: list[float] = []
    lock = threading.Lock()
    stop = threading.Event()
    t0 = time.monotonic()

    def worker(make, tag):
        with make() as c:
            ops = operations(c, scene_inputs(hash(tag) % 1000), tag)
            k = 0
            while not stop.is_set():
                name, fn = ops[k % len(ops)]
                k += 1
                t = time.monotonic()
                try:
                    fn()
                    status = "200"
                except LCDError as e:
                    status = str(e.status)
                with lock:
                    stats[name].append(time.monotonic() - t)
                    done_times.append(time.monotonic() - t0)
                    if status != "200":
                        errors[status] += 1

    threads = []
    for i in range(args.workers):
        threads.append(threading.Thread(target=worker, args=(lambda: LCDClient(url, timeout=120), f"http{i}")))
        threads.append(threading.Thread(target=worker, args=(lambda: LCDGrpcClient(f"127.0.0.1:{grpc_port}", timeout=120), f"grpc{i}")))
    for t in threads:
        t.start()
    samples = []
    try:
        while time.monotonic() - t0 < args.minutes * 60:
            samples.append((time.monotonic() - t0, rss_mib(proc.pid)))
            time.sleep(args.sample_s)
    finally:
        stop.set()
        for t in threads:
            t.join(300)
        samples.append((time.monotonic() - t0, rss_mib(proc.pid)))
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(120)
    elapsed = time.monotonic() - t0

    after_minute = [r for t, r in samples if t >= 60] or [samples[-1][1]]
    result = {
        "minutes": args.minutes, "workers_per_transport": args.workers, "model": str(args.model), "exit_code": code,
        "requests": sum(len(v) for v in stats.values()), "requests_per_s": sum(len(v) for v in stats.values()) / elapsed,
        "errors_by_status": dict(errors), "server_errors_5xx": sum(n for s, n in errors.items() if s.startswith("5")),
        "rss_mib": {"start": samples[0][1], "after_first_minute": after_minute[0], "max": max(r for _, r in samples), "end": samples[-1][1],
                    "growth_after_first_minute": after_minute[-1] - after_minute[0]},
        "latency_ms": {k: {"n": len(v), "p50": 1000 * float(np.percentile(v, 50)), "p99": 1000 * float(np.percentile(v, 99))} for k, v in sorted(stats.items())},
        "rss_samples": samples,
    }  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "soak.json").write_text(json.dumps(result, indent=2) + "\n")
    plot(result, done_times, args.out / "soak.png")
    print(f"soak: {args.minutes:g} min, {args.workers} workers per transport, model {args.model.name}")
    print(f"requests: {result['requests']} ({result['requests_per_s']:.1f}/s); errors by status: {dict(errors) or 'none'}; 5xx: {result['server_errors_5xx']}")
    r = result["rss_mib"]
    print(f"RSS MiB: start {r['start']:.0f}, after 1 min {r['after_first_minute']:.0f}, max {r['max']:.0f}, end {r['end']:.0f}; growth after the first minute {r['growth_after_first_minute']:+.1f} MiB")
    print(f"{'operation':<26} {'n':>6} {'p50 ms':>9} {'p99 ms':>9}")
    for k, v in result["latency_ms"].items():
        print(f"{k:<26} {v['n']:>6} {v['p50']:>9.1f} {v['p99']:>9.1f}")
    print(f"server exit code {code}; wrote {args.out / 'soak.json'} and {args.out / 'soak.png'}")
    return result


def plot(result: dict, done_times: list[float], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    t, r = zip(*result["rss_samples"])
    a.plot(np.array(t) / 60, r)
    a.set(ylabel="server RSS (MiB)", title="soak: RSS and throughput")
    a.grid(alpha=0.3)
    if done_times:
        edges = np.arange(0, max(done_times) + 10, 10)
        counts, _ = np.histogram(done_times, edges)
        b.plot(edges[1:] / 60, counts / 10.0)
    b.set(xlabel="minutes", ylabel="requests / s (10 s bins)")
    b.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
