"""Benchmark of RGB-D frames against a map of bare clouds, through a real ``lcd serve``; prints figures (not a test).

One run, one machine:

1. a real ``lcd serve`` on a fresh data folder; the map: each ``--scan`` (a room) minus its query frames
   (+-``--exclude``) cut into submaps of ``--submap-frames`` (``lcd map build``'s planner), each fused on the client
   into one coloured cloud and stored with ``POST /submaps`` **as a cloud** (no keyframes, no images), then padded to
   ``--size`` submaps with copies of the last room's under other ids (retrieval ranks among that many);
2. ``--queries`` frames of the first scan, each posted ``--repeats`` times to ``/localize`` with its image, depth and
   intrinsics (retrieval by the depth cloud, then registration: LCD 3D + FPFH hypotheses, colored ICP, verified):
   p50 / p99 latency and the share within (0.10 m, 5 deg) and (0.25 m, 10 deg); the same queries with ``method=lcd``
   (the 2D-3D route) once, for the comparison;
3. ``--track FRAMES`` of the first scan (held out of the map too) streamed with their depth over gRPC (``client.track``):
   the share within (0.10 m, 5 deg), frames per second of the stream, server ms p50 / p95;
4. the in-process baseline in the same run: the same registrations through :func:`lcd.relocalize.relocalize` on the same
   bare-cloud maps (all cores), so the served p50 can be read against it.

    python benchmarks/bench_rgbd.py --scan ../shared/data/apc-desk --scan ../shared/data/sun3d-studyroom/fragment-2 \\
        --queries 10 --exclude 1 --size 20 --track 5:45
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


def pct(x, q):
    return float(np.percentile(np.asarray(x, np.float64), q)) if len(x) else float("nan")


def within(errs, m, d):
    e = np.asarray(errs, np.float64).reshape(-1, 2)
    return float(np.mean((e[:, 1] < m) & (e[:, 0] < d))) if len(e) else float("nan")


def fused(scan, frames) -> np.ndarray:
    """The frames' depth fused into one world cloud (M, 6), as the service fuses keyframes (lcd.maps.fuse)."""
    from lcd.maps import Keyframe, fuse

    return fuse([Keyframe(scan.color(i), scan.depth(i), scan.poses[i], scan.intrinsics) for i in frames]).astype(np.float32)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scan", type=Path, action="append", required=True, help="a room (repeatable); the queries are the first one's")
    p.add_argument("--model", type=Path, default=REPO / "models" / "lcd-d256")
    p.add_argument("--queries", type=int, default=10, help="0: no localization stage (tracking only)")
    p.add_argument("--exclude", type=int, default=1, help="frames on each side of a query left out of the map")
    p.add_argument("--submap-frames", type=int, default=10)
    p.add_argument("--overlap", type=int, default=3)
    p.add_argument("--keyframe-stride", type=int, default=2)
    p.add_argument("--size", type=int, default=20, help="stored submaps after padding")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--track", default=None, help="a:b: frames of the first scan streamed with depth (held out of the map)")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()

    from lcd.client import LCDClient, LCDGrpcClient
    from lcd.evaluation.localization import query_frames
    from lcd.localize import pose_error
    from lcd.scans import open_scan, parse_frames, plan_submaps
    from lcdtest.servers import ServerProcess

    scans = [open_scan(x) for x in args.scan]
    first = scans[0]
    queries = query_frames(first.valid, None, args.queries) if args.queries else []
    held = {i for q in queries for i in range(q - args.exclude, q + args.exclude + 1)}
    tracked = list(range(len(first)))[parse_frames(args.track)] if args.track else []
    held |= set(tracked)
    print(f"machine: {platform.processor() or platform.machine()}, {len(__import__('os').sched_getaffinity(0))} cores; rooms "
          f"{[s.name for s in scans]}; queries {queries} (+-{args.exclude}); tracked {args.track}")  # fmt: skip
    result: dict = {"scans": [str(x) for x in args.scan], "queries": queries, "exclude": args.exclude, "track": args.track, "model": str(args.model)}
    tmp = Path(tempfile.mkdtemp(prefix="bench-rgbd-"))
    srv = ServerProcess(args.model, tmp / "data", tmp / "serve.log").wait_ready()
    try:
        clouds: dict[str, np.ndarray] = {}
        with LCDClient(srv.url, timeout=600.0) as c:
            t = time.perf_counter()
            for r, s in enumerate(scans):
                usable = [i for i in range(len(s)) if s.valid[i] and not (r == 0 and i in held)]
                for k, keys in enumerate(plan_submaps(usable, args.submap_frames, args.overlap, args.keyframe_stride)):
                    sid = f"{s.name}-{k:03d}"
                    clouds[sid] = fused(s, keys)
                    c.add_submap(sid, cloud=clouds[sid], metadata={"map": s.name, "frames": [keys[0], keys[-1]]})
            k, last = 0, [sid for sid in clouds if sid.startswith(scans[-1].name)]
            while len(clouds) < args.size:
                sid = f"pad-{k:03d}"
                clouds[sid] = clouds[last[k % len(last)]]
                c.add_submap(sid, cloud=clouds[sid], metadata={"map": f"pad-{k}"})
                k += 1
            result["map"] = {"submaps": len(clouds), "seconds": time.perf_counter() - t}
            print(f"map: {len(clouds)} bare-cloud submaps in {result['map']['seconds']:.1f} s")
            lat, errs, errs_lcd, fits = [], [], [], []
            if queries:
                f0 = first.frame(queries[0])
                c.localize(f0.color, first.intrinsics, depth=f0.depth)  # warm-up
            for q in queries:
                f = first.frame(q)
                for rep in range(args.repeats):
                    t = time.perf_counter()
                    loc = c.localize(f.color, first.intrinsics, depth=f.depth)
                    lat.append(time.perf_counter() - t)
                    if rep == 0:
                        errs.append(pose_error(loc.pose, f.pose) if loc.success else (np.inf, np.inf))
                        fits.append(loc.fitness)
                lcd = c.localize(f.color, first.intrinsics, depth=f.depth, method="lcd")
                errs_lcd.append(pose_error(lcd.pose, f.pose) if lcd.success else (np.inf, np.inf))
                print(f"  frame {q}: registration {errs[-1][1]:.3f} m / {errs[-1][0]:.2f} deg (fitness {fits[-1]}), "
                      f"{1000 * lat[-1]:.0f} ms; lcd 2D-3D {'ok' if lcd.success else 'no pose'}", flush=True)
        result["localize"] = {"p50_ms": 1000 * pct(lat, 50), "p99_ms": 1000 * pct(lat, 99), "requests": len(lat),
                              "within_0.1m_5deg": within(errs, 0.1, 5.0), "within_0.25m_10deg": within(errs, 0.25, 10.0),
                              "lcd_2d3d_within_0.1m_5deg": within(errs_lcd, 0.1, 5.0), "lcd_2d3d_within_0.25m_10deg": within(errs_lcd, 0.25, 10.0)}  # fmt: skip
        if queries:
            print(f"localize with depth, {len(clouds)} submaps: {json.dumps(result['localize'])}")
        if tracked:
            frames = [{"image": first.color(i), "depth": first.depth(i)} for i in tracked]
            with LCDGrpcClient(f"127.0.0.1:{srv.grpc_port}", timeout=120.0) as g:
                t = time.perf_counter()
                got = list(g.track(frames, first.intrinsics))
                wall = time.perf_counter() - t
            terr = [pose_error(r.pose, first.poses[i]) if r.pose is not None else (np.inf, np.inf) for r, i in zip(got, tracked)]
            tracked_ms = [r.server_ms for r in got if r.state == "tracking"]
            result["track"] = {"frames": len(got), "within_0.1m_5deg": within(terr, 0.1, 5.0), "fps": len(got) / wall,
                               "server_ms_p50": pct([r.server_ms for r in got], 50), "server_ms_p95": pct([r.server_ms for r in got], 95),
                               "tracked_ms_p50": pct(tracked_ms, 50), "tracked_ms_p95": pct(tracked_ms, 95),
                               "states": {s: sum(r.state == s for r in got) for s in ("relocalized", "tracking", "lost", "error")}}  # fmt: skip
            print(f"track with depth, {args.track}: {json.dumps(result['track'])}")
    finally:
        srv.stop()
    if queries:
        result["in_process"] = baseline(args.model, first, queries, clouds)
        print(f"in-process baseline (same maps, all cores): {json.dumps(result['in_process'])}")
    if args.out:
        args.out.write_text(json.dumps(result, indent=2))


def baseline(model: Path, scan, queries: list[int], clouds: dict[str, np.ndarray]) -> dict:
    """The same registrations in process: the service's relocalize on the same bare-cloud maps, every default the
    service's (a VLAD store of the same clouds' LCD descriptors)."""
    from lcd.evaluation.common import load_encoders
    from lcd.describe import describe_map
    from lcd.localize import pose_error
    from lcd.patches import voxel_mean
    from lcd.relocalize import MapData, relocalize
    from lcd.rgbd import MapCache
    from lcd.vlad import vlad

    enc = load_encoders(model)
    maps, vlads = {}, []
    for sid, cloud in clouds.items():
        desc, xyz = describe_map(enc, enc.spec, cloud, 0.15, 2048, max_patch_points=16384)
        maps[sid] = MapData(desc, xyz, None, None, voxel_mean(cloud, 0.01).astype(np.float32))
        vlads.append(vlad(desc, enc.bundle.vocabulary))
    ids, db = list(maps), np.stack(vlads)

    def search(d, k):
        s = db @ vlad(d, enc.bundle.vocabulary)
        return [{"id": ids[i], "score": float(s[i])} for i in np.argsort(-s)[:k]]

    cache, lat, errs = MapCache(1 << 30), [], []
    for q in [queries[0], *queries]:  # the first twice: its maps' preparation is the warm-up
        f = scan.frame(q)
        t = time.perf_counter()
        loc = relocalize(enc, enc.spec, f.color, scan.intrinsics, search, maps.__getitem__, 3, depth=f.depth, retrieval="cloud",
                         enough_fitness=0.8, map_cache=cache)  # fmt: skip
        lat.append(time.perf_counter() - t)
        errs.append(pose_error(loc.pose, f.pose) if loc.success else (np.inf, np.inf))
    lat, errs = lat[1:], errs[1:]
    return {"p50_ms": 1000 * pct(lat, 50), "p99_ms": 1000 * pct(lat, 99), "within_0.1m_5deg": within(errs, 0.1, 5.0)}


if __name__ == "__main__":
    main()
