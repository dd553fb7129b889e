"""Benchmark of "where was this photo taken?": map building and ``POST /localize`` by retrieval; prints figures (not a test).

One run, one machine:

1. a real ``lcd serve`` on a fresh data folder; ``lcd map build``'s SDK call on the first
   ``--map-frames`` frames of ``--scan`` minus the query frames (+-``--exclude``): wall time
   and submaps (goal: a 200-frame scan in <= 2 minutes);
2. ``--queries`` held-out frames, each posted ``--repeats`` times to ``/localize`` with only the
   image and its intrinsics (retrieval, then a pose in each of the top 3 submaps): p50 / p99
   latency and success within (0.25 m, 10 deg), with the map as built;
3. the store padded to ``--sizes`` submaps (copies of the built ones under other ids, written
   through the service's own :class:`~lcd.server.submaps.FolderStore` while the server is
   stopped, so its retrieval ranks among that many), the server restarted on it, and step 2 again
   (goal: p50 <= 1 s with 20 submaps on this 2-core machine).

    python benchmarks/bench_localize.py --scan ../shared/data/7scenes-redkitchen [--map-frames 200] [--sizes 20 200]

Without ``--scan`` a synthetic room is rendered (320x240). In-process stages of one query
(SIFT, grid descriptors, VLAD search, matching and PnP) are timed too, so the served p50 can
be read against them.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # lcdtest.servers: a real lcd serve on free ports


def percentile(x, q):
    return float(np.percentile(np.asarray(x, np.float64), q)) if len(x) else float("nan")


def localize_all(url: str, scan, queries: list[int], repeats: int, method: str | None = None) -> dict:
    """Each query ``repeats`` times through ``POST /localize`` (image + intrinsics only): latency and, from the first
    answer of each, success within (0.25 m, 10 deg) and the median errors (a failure counts as infinite)."""
    from lcd.client import LCDClient
    from lcd.localize import pose_error

    lat, rots, trans = [], [], []
    with LCDClient(url, timeout=120.0, retries=0) as c:
        c.localize(scan.color_paths[queries[0]], scan.intrinsics, method=method)  # warm-up: sessions, page cache
        for q in queries:
            for r in range(repeats):
                t = time.perf_counter()
                loc = c.localize(scan.color_paths[q], scan.intrinsics, method=method)
                lat.append(time.perf_counter() - t)
                if r == 0:
                    rot, tr = pose_error(loc.pose, scan.poses[q]) if loc.success else (np.inf, np.inf)
                    rots.append(rot)
                    trans.append(tr)
    rots, trans = np.asarray(rots), np.asarray(trans)
    return {"method": method or "auto", "p50_ms": 1000 * percentile(lat, 50), "p99_ms": 1000 * percentile(lat, 99), "requests": len(lat),
            "localized": float(np.mean((rots < 10.0) & (trans < 0.25))), "median_rotation_deg": float(np.median(rots)),
            "median_translation_m": float(np.median(trans))}  # fmt: skip


def pad_store(data_dir: Path, model: Path, size: int) -> int:
    """Copy the built submaps under new ids until the folder store holds ``size``; returns the count."""
    from lcd.bundle import load_bundle
    from lcd.server.settings import Settings
    from lcd.server.submaps import open_store

    bundle = load_bundle(model)
    settings = Settings(data_dir=data_dir, model=model)
    model_id = {"model": bundle.name, "point_encoder_sha256": bundle.graphs["point_encoder"].sha256}
    store = open_store(settings, bundle.descriptor_dim, model_id, bundle.vocabulary)
    originals = [r for r in store.list() if not r["id"].startswith("pad-")]
    k = 0
    while len(store) < size:
        src = originals[k % len(originals)]
        data = store.map_data(src["id"])
        store.add(f"pad-{k:05d}", data.descriptors, data.xyz, {**src["metadata"], "copy_of": src["id"]}, src["num_points"], {"voxel_size": src.get("voxel_size")}, data.features)
        k += 1
    n = len(store)
    store.close()
    return n


def stage_times(model: Path, scan, query: int) -> dict:
    """In-process seconds of one query's stages (the served request runs the same functions)."""
    from lcd.describe import describe_grid
    from lcd.localize import sift_features
    from lcd.runtime import Model

    enc = Model(model, graphs=("patch_encoder", "point_encoder"))
    img = scan.color(query)
    out = {}
    t = time.perf_counter()
    sift_features(img, 1024)
    out["sift_s"] = time.perf_counter() - t
    t = time.perf_counter()
    describe_grid(enc, enc.spec, img, 32, 64)
    out["grid_descriptors_s"] = time.perf_counter() - t
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scan", type=Path, default=None, help="an RGB-D scan with poses (default: a synthetic room)")
    p.add_argument("--model", type=Path, default=REPO / "models" / "lcd-d256")
    p.add_argument("--map-frames", type=int, default=300, help="the first N frames of the scan are mapped, minus the queries and their neighbours")
    p.add_argument("--queries", type=int, default=5)
    p.add_argument("--exclude", type=int, default=10, help="frames on each side of a query left out of the map")
    p.add_argument("--repeats", type=int, default=3, help="requests per query")
    p.add_argument("--sizes", type=int, nargs="+", default=[20, 200], help="stored submaps the store is padded to")
    p.add_argument("--lcd", action="store_true", help="also localize each query with method=lcd (LCD 2D-3D descriptors only)")
    p.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    p.add_argument("--env", nargs="*", default=[], metavar="LCD_NAME=VALUE", help="settings of the server, e.g. LCD_LOCALIZE_SCALES=[1.0]")
    args = p.parse_args()
    env = dict(kv.split("=", 1) for kv in args.env)
    if any(not k.startswith("LCD_") for k in env):
        p.error(f"--env takes LCD_NAME=VALUE pairs, got {args.env}")

    from lcd.client import LCDClient
    from lcd.scans import open_scan
    from lcdtest.servers import ServerProcess

    tmp = Path(tempfile.mkdtemp(prefix="bench-localize-"))
    if args.scan is None:
        from lcd.synthetic import make_scene, write_scene

        args.scan = write_scene(make_scene(seed=3, width=320, height=240, num_frames=args.map_frames), tmp / "room")
    scan = open_scan(args.scan)
    n = min(args.map_frames, len(scan))
    valid = [i for i in range(n) if scan.valid[i]]
    queries = [valid[int(k)] for k in np.linspace(args.exclude, len(valid) - 1 - args.exclude, args.queries).round()]
    exclude = ",".join(f"{max(q - args.exclude, 0)}:{q + args.exclude + 1}" for q in queries)
    print(f"machine: {platform.processor() or platform.machine()}, {len(__import__('os').sched_getaffinity(0))} cores; scan {scan.name} "
          f"({scan.layout}, {scan.intrinsics.width}x{scan.intrinsics.height}), frames 0:{n}, queries {queries}")  # fmt: skip
    result: dict = {"scan": str(args.scan), "frames": n, "queries": queries, "exclude": args.exclude, "model": str(args.model), "env": env}
    data = tmp / "data"
    srv = ServerProcess(args.model, data, tmp / "serve.log", env=env).wait_ready()
    try:
        with LCDClient(srv.url, timeout=300.0) as c:
            t = time.perf_counter()
            records = c.build_map(args.scan, "bench", frames=f"0:{n}", exclude=exclude, progress=True)
            build = time.perf_counter() - t
        result["build"] = {"seconds": build, "submaps": len(records), "keyframes": sum(r["keyframes"] for r in records),
                           "features": sum(r["features"]["count"] for r in records), "descriptors": sum(r["num_descriptors"] for r in records)}  # fmt: skip
        mapped = len(valid) - len({i for q in queries for i in range(q - args.exclude, q + args.exclude + 1)} & set(valid))
        result["build"]["frames"] = mapped
        print(f"map build: {mapped} frames of 0:{n} -> {len(records)} submaps ({result['build']['keyframes']} keyframes) in {build:.1f} s")
        result[str(len(records))] = localize_all(srv.url, scan, queries, args.repeats)
        print(f"localize, {len(records)} submaps (as built): {json.dumps(result[str(len(records))])}")
        if args.lcd:
            result["lcd"] = localize_all(srv.url, scan, queries, 1, method="lcd")
            print(f"localize, LCD only (method lcd), {len(records)} submaps: {json.dumps(result['lcd'])}")
    finally:
        srv.stop()
    for size in args.sizes:
        stored = pad_store(data, args.model, size)
        srv = ServerProcess(args.model, data, tmp / "serve.log", env=env).wait_ready()
        try:
            result[str(stored)] = localize_all(srv.url, scan, queries, args.repeats)
            print(f"localize, {stored} submaps: {json.dumps(result[str(stored)])}")
        finally:
            srv.stop()
    result["stages"] = stage_times(args.model, scan, queries[0])
    print(f"in-process stages of one query: {json.dumps({k: round(v, 3) for k, v in result['stages'].items()})}")
    if args.out:
        args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
