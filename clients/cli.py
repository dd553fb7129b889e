"""Client commands of the ``lcd`` CLI: talk to a running service through the SDK.

    lcd describe scene.png --keypoints kp.json --patch-size 32 --server http://127.0.0.1:8000 --out desc.npy
    lcd describe scene.png --keypoints kp.json --depth depth.png --intrinsics '{"fx": 525, "fy": 525, "cx": 319.5, "cy": 239.5}'
    lcd describe cloud.ply --voxel-size 0.3 --server grpc://127.0.0.1:50051 --out cloud.npz
    lcd describe patches.npy                     # (N, 64, 64, 3) image or (N, 1024, 6) point patches
    lcd match a.npy b.npy --ratio 0.9 --out matches.npz
    lcd submaps add room-1 room1.ply --metadata '{"floor": 1}'   |   list   |   get ID   |   delete ID
    lcd submaps search query.png --k 5
    lcd map build --scan scans/my-room --submap-frames 30 --overlap 10     # submaps of an RGB-D scan, with keyframes
    lcd map view --port 8080 --results where.json --follow live.jsonl    # the map, keyframes and poses in a 3D web view
    lcd localize query.png --intrinsics '{"fx": 525, "fy": 525, "cx": 319.5, "cy": 239.5}' --out pose.npz   # retrieval, then pose
    lcd localize query.png --submap room-1 --intrinsics K.json       # in one stored submap
    lcd localize query.png --intrinsics K.json --plot where.png --gt-pose T.txt   # a picture: matches + top view (viewer extra)
    lcd track --scan scans/my-room --frames 100:200 --out track.json --tum track.txt   # a pose per frame, streamed
    lcd track --video walk.mp4 --intrinsics K.json --fps 30 --server grpc://127.0.0.1:50051
    lcd track --scan scans/my-walk --plot track.png                 # the trajectory by state over the map (and the scan's truth)
    lcd complete-depth query.png --samples samples.npz --intrinsics K.json --grid 50 --out depth.png
    lcd map build --scan scans/lab --site lab          # submaps live in sites: every command that addresses them takes --site
    lcd sites list                                     # [{"site", "submaps", "loaded"}]
    lcd sites delete lab --yes                         # a site and every submap of it

``--server`` defaults to ``$LCD_SERVER``, else http://127.0.0.1:8000; ``grpc://`` picks gRPC (``grpcs://`` and
``https://``: TLS); ``--site`` defaults to ``$LCD_SITE``, else the server's ``default`` site; ``$LCD_API_KEY`` is sent
as the API key when set; ``$LCD_TLS_CA`` (the server's CA, PEM) and
``$LCD_TLS_CLIENT_CERT`` / ``$LCD_TLS_CLIENT_KEY`` (a client certificate for mutual TLS) configure TLS.
Results print as JSON on stdout; ``--out`` writes arrays (.npy: the descriptors / matches,
.npz: every array of the result). Errors print the server's status and message and exit 1.
The parsers are :func:`register`'s (the ``lcd.commands`` entry point of the SDK).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_SERVER = "http://127.0.0.1:8000"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _client(args: argparse.Namespace):
    from lcd.client import connect

    server = args.server or os.environ.get("LCD_SERVER") or DEFAULT_SERVER
    tls = {"ca": os.environ.get("LCD_TLS_CA") or None, "cert": os.environ.get("LCD_TLS_CLIENT_CERT") or None,
           "key": os.environ.get("LCD_TLS_CLIENT_KEY") or None}  # fmt: skip
    return connect(server, timeout=args.timeout, api_key=os.environ.get("LCD_API_KEY") or None, site=_site(args), **tls)


def _site(args: argparse.Namespace) -> str | None:
    """The site of a command: ``--site`` (``--site ''``: the server's default), else ``$LCD_SITE``, else None (the server's default)."""
    site = getattr(args, "site", None)
    return site if site is not None else os.environ.get("LCD_SITE") or None


def _load_array(path: Path, name: str) -> np.ndarray:
    """A .npy array, or a JSON list of numbers."""
    path = Path(path)
    if path.suffix == ".npy":
        return np.load(path, allow_pickle=False)
    try:
        return np.asarray(json.loads(path.read_text()), dtype=np.float32)
    except (json.JSONDecodeError, ValueError) as exc:
        raise SystemExit(f"lcd: {name} {path} is neither .npy nor a JSON list of numbers ({exc})") from None


def _json_arg(value: str | None, name: str) -> Any:
    """Inline JSON, or the path of a JSON file."""
    if value is None:
        return None
    text = Path(value).read_text() if not value.lstrip().startswith(("{", "[")) and Path(value).is_file() else value
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise SystemExit(f"lcd: {name} is not valid JSON ({exc})") from None


def _pose_arg(value: str | None, name: str) -> np.ndarray | None:
    """A (4, 4) pose: a .txt of 16 numbers (4 rows of 4), a .npy, a .json file or inline JSON."""
    if value is None:
        return None
    path = Path(value)
    try:
        T = np.loadtxt(path, ndmin=1) if path.suffix == ".txt" else np.load(path) if path.suffix == ".npy" else np.asarray(_json_arg(value, name), float)
    except (OSError, ValueError) as exc:
        raise SystemExit(f"lcd: {name} {value}: {exc}") from None
    if np.size(T) != 16 or not np.isfinite(T).all():
        raise SystemExit(f"lcd: {name} must be a 4x4 camera-to-world pose (16 finite numbers), got shape {np.shape(T)}")
    return np.asarray(T, np.float64).reshape(4, 4)


def _plots(args: argparse.Namespace):
    """:mod:`lcd.client.plots` when ``--plot`` is asked for (checked before any work: matplotlib is the viewer extra), else None."""
    if getattr(args, "plot", None) is None:
        return None
    from lcd.client import plots

    try:
        plots.require()
    except ImportError as exc:
        raise SystemExit(f"lcd {args.client_command} --plot: {exc}") from None
    return plots


def _write(out: Path | None, arrays: dict[str, np.ndarray], summary: dict) -> None:
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.suffix == ".npz":
            np.savez(out, **arrays)
        else:
            np.save(out, next(iter(arrays.values())))
        summary["out"] = str(out)
    print(json.dumps(summary))


def describe(args: argparse.Namespace) -> None:
    """``lcd describe INPUT``: descriptors of an image + keypoints, a cloud, or a .npy of patches."""
    path = Path(args.input)
    keypoints = _load_array(args.keypoints, "--keypoints") if args.keypoints else None
    with _client(args) as client:
        if path.suffix.lower() in IMAGE_SUFFIXES:
            if keypoints is None:
                raise SystemExit("lcd describe: an image needs --keypoints (JSON [[x, y], ...] or .npy)")
            descriptors, valid = client.describe_image(
                image=path, keypoints=keypoints, depth=args.depth, intrinsics=_json_arg(args.intrinsics, "--intrinsics"),
                depth_scale=args.depth_scale, patch_size=args.patch_size,
            )
            result = {"descriptors": descriptors, "valid": valid}
        elif path.suffix.lower() == ".ply" or (path.suffix == ".npy" and np.load(path, mmap_mode="r").ndim == 2):
            cloud = path if path.suffix.lower() == ".ply" else np.load(path)
            descriptors, used, valid = client.describe_points(cloud=cloud, keypoints=keypoints, voxel_size=args.voxel_size, radius=args.radius)
            result = {"descriptors": descriptors, "keypoints": used, "valid": valid}
        elif path.suffix == ".npy":
            patches = np.load(path)
            if patches.ndim == 4 and patches.shape[-1] == 3:
                result = {"descriptors": client.describe_image(patches=patches)}
            else:
                result = {"descriptors": client.describe_points(patches=patches)}
        else:
            raise SystemExit(f"lcd describe: {path} is not an image ({', '.join(IMAGE_SUFFIXES)}), a .ply cloud or a .npy array")
    summary = {"input": str(path), "descriptors": list(result["descriptors"].shape)}
    if "valid" in result:
        summary["valid"] = int(result["valid"].sum())
    if "keypoints" in result:
        summary["keypoints"] = len(result["keypoints"])
    _write(args.out, result, summary)


def match(args: argparse.Namespace) -> None:
    """``lcd match A B``: nearest-neighbour matches of two descriptor arrays (.npy)."""
    a, b = np.load(args.a), np.load(args.b)
    with _client(args) as client:
        matches, distances = client.match(a, b, mutual=args.mutual, ratio=args.ratio, max_distance=args.max_distance)
    summary = {"count": len(matches)}
    if args.out is None:
        summary.update(matches=matches.tolist(), distances=[round(float(d), 6) for d in distances])
    _write(args.out, {"matches": matches, "distances": distances}, summary)


def submaps(args: argparse.Namespace) -> None:
    """``lcd submaps add|list|get|delete|search``."""
    with _client(args) as client:
        if args.submaps_command == "add":
            path = Path(args.cloud)
            if path.suffix.lower() == ".ply":
                raise SystemExit("lcd submaps add: give the cloud as an (M, 6) .npy (the submap API takes arrays)")
            result: Any = client.add_submap(args.id, np.load(path), _json_arg(args.metadata, "--metadata") or {})
        elif args.submaps_command == "list":
            result = client.list_submaps()
        elif args.submaps_command == "get":
            result = client.get_submap(args.id)
        elif args.submaps_command == "delete":
            client.delete_submap(args.id)
            result = {"id": args.id, "deleted": True}
        else:
            image = Path(args.image)
            result = client.search_submaps(np.load(image) if image.suffix == ".npy" else image, k=args.k)
    print(json.dumps(result))


def sites(args: argparse.Namespace) -> None:
    """``lcd sites list|delete``: the sites of the server (those the key may use), or delete one with all its submaps."""
    with _client(args) as client:
        if args.sites_command == "list":
            print(json.dumps(client.list_sites()))
            return
        if not args.yes:
            held = next((s["submaps"] for s in client.list_sites() if s["site"] == args.name), 0)
            raise SystemExit(f"lcd sites delete: site {args.name!r} holds {held} submaps; deleting it removes them all: run again with --yes")
        print(json.dumps({"site": args.name, "deleted": client.delete_site(args.name, confirm=args.name)}))


def _image_arg(path: Path) -> Any:
    """An image file as a path (sent as it is), or an (H, W, 3) uint8 .npy as an array."""
    path = Path(path)
    return np.load(path) if path.suffix == ".npy" else path


def map_build(args: argparse.Namespace) -> None:
    """``lcd map build --scan DIR``: cut an RGB-D scan into submaps and upload them with their keyframes (``lcd map view``: :func:`map_view`)."""
    if args.map_command == "view":
        return map_view(args)
    with _client(args) as client:
        records = client.build_map(
            args.scan, args.name, frames=args.frames, exclude=args.exclude, submap_frames=args.submap_frames, overlap=args.overlap,
            keyframe_stride=args.keyframe_stride, metadata=_json_arg(args.metadata, "--metadata"), progress=not args.quiet,
        )  # fmt: skip
    print(json.dumps({"scan": str(args.scan), "submaps": len(records), "ids": [r["id"] for r in records],
                      "keyframes": sum(int(r.get("keyframes") or 0) for r in records),
                      "features": sum(int((r.get("features") or {}).get("count", 0)) for r in records)}))  # fmt: skip


def map_view(args: argparse.Namespace) -> None:
    """``lcd map view``: the stored map, keyframes and result poses in a 3D web view (:mod:`lcd.client.view`), until Ctrl-C."""
    from lcd.client import view

    view._viser()  # the clear message before connecting, when the viewer extra is missing
    missing = [str(p) for p in args.results if not p.is_file()]  # --follow may not exist yet: lcd track makes it
    if missing:
        raise SystemExit(f"lcd map view: no results file {', '.join(missing)}")
    with _client(args) as client:
        view.run(client, args.host, args.port, args.max_points, args.results, args.follow, map_name=args.map, interval=args.interval)


def _live(path: Path | None):
    """``lcd track --live FILE``: the file each result is appended to as one JSON line, flushed (a null context without)."""
    import contextlib

    if path is None:
        return contextlib.nullcontext()
    path.parent.mkdir(parents=True, exist_ok=True)
    return open(path, "w", buffering=1)


def localize(args: argparse.Namespace) -> None:
    """``lcd localize IMAGE --intrinsics K [--submap ID | --cloud C]``: the camera pose of an image in a map."""
    if args.submap is not None and args.cloud is not None:
        raise SystemExit("lcd localize: give --submap ID (a stored submap) or --cloud (.ply or (M, 6) .npy), not both (neither: retrieval)")
    intrinsics = _json_arg(args.intrinsics, "--intrinsics")
    if args.out is not None and Path(args.out).suffix != ".npz":
        raise SystemExit("lcd localize: --out must be a .npz (pose when found, uv, xyz, inliers)")
    cloud = None if args.cloud is None else (np.load(args.cloud) if Path(args.cloud).suffix == ".npy" else Path(args.cloud))
    plots, gt_pose = _plots(args), _pose_arg(args.gt_pose, "--gt-pose")
    with _client(args) as client:
        loc = client.localize(_image_arg(args.image), intrinsics, submap_id=args.submap, cloud=cloud, depth=args.depth, depth_scale=args.depth_scale,
                              max_keypoints=args.max_keypoints, patch_size=args.patch_size, ratio=args.ratio, reprojection_px=args.reprojection_px,
                              method=args.method, candidates=args.candidates, retrieval=args.retrieval)  # fmt: skip
        if plots is not None:
            from lcd.codec import decode_ply, intrinsics_dict

            try:
                K = intrinsics_dict(intrinsics)
            except (TypeError, ValueError):  # a 3x3 matrix: the frusta then take a 60 degree view
                K = None
            given = None if cloud is None else cloud if isinstance(cloud, np.ndarray) else decode_ply(Path(cloud).read_bytes())
            plot = plots.write_localization_png(args.plot, args.image, loc, client=client, intrinsics=K, gt_pose=gt_pose, cloud=given)
    summary = {"success": loc.success, "reason": loc.reason, "pose": None if loc.pose is None else loc.pose.tolist(), "submap_id": loc.submap_id,
               "method": loc.method, "num_inliers": loc.num_inliers, "num_matches": loc.num_matches, "num_keypoints": loc.num_keypoints,
               "num_points": loc.num_points, "candidates": list(loc.candidates)}  # fmt: skip
    if loc.thresholds is not None:
        summary.update(fitness=loc.fitness, inlier_rmse=loc.inlier_rmse, thresholds=loc.thresholds)
    if gt_pose is not None and loc.pose is not None:
        from lcd.client.plots import pose_error  # numpy only (lcd.localize's needs OpenCV, which the SDK does not)

        rot, trans = pose_error(loc.pose, gt_pose)
        summary.update(rotation_error_deg=round(rot, 4), translation_error_m=round(trans, 5))
    if plots is not None:
        summary["plot"] = str(plot)
    result = {"uv": loc.uv, "xyz": loc.xyz, "inliers": loc.inliers}
    if loc.pose is not None:
        result = {"pose": loc.pose, **result}
    _write(args.out, result, summary)


def _samples(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Depth samples: a .npz with uv (S, 2) and z (S,), or (S, 3) rows [u, v, z] in .npy / JSON."""
    path = Path(path)
    if path.suffix == ".npz":
        with np.load(path) as f:
            if not {"uv", "z"} <= set(f.files):
                raise SystemExit(f"lcd complete-depth: {path} needs arrays 'uv' (S, 2) and 'z' (S,), has {f.files}")
            return f["uv"].astype(np.float32), f["z"].astype(np.float32)
    rows = _load_array(path, "--samples")
    if rows.ndim != 2 or rows.shape[1] != 3:
        raise SystemExit(f"lcd complete-depth: --samples rows must be [u, v, z] (S, 3), got shape {rows.shape}")
    return rows[:, :2].astype(np.float32), rows[:, 2].astype(np.float32)


def complete_depth(args: argparse.Namespace) -> None:
    """``lcd complete-depth IMAGE --samples S --intrinsics K``: dense depth from sparse samples."""
    from lcd import codec

    uv, z = _samples(args.samples)
    intrinsics = _json_arg(args.intrinsics, "--intrinsics")
    pose = None if args.pose is None else _load_array(args.pose, "--pose")
    with _client(args) as client:
        depth = client.complete_depth(_image_arg(args.image), uv, z, intrinsics, grid=args.grid, pose=pose)
    summary: dict[str, Any] = {"shape": list(depth.shape), "known": round(float((depth > 0).mean()), 6),
                               "min": float(depth[depth > 0].min()) if depth.any() else 0.0, "max": float(depth.max())}
    if args.out is not None and Path(args.out).suffix.lower() == ".png":  # 16-bit millimetres, as RGB-D datasets store depth
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(codec.encode_png(np.clip(np.rint(depth * 1000.0), 0, 65535).astype(np.uint16)))
        summary["out"] = str(out)
        print(json.dumps(summary))
        return
    _write(args.out, {"depth": depth}, summary)


def _percentile(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 2) if values else None


def track(args: argparse.Namespace) -> None:
    """``lcd track --scan DIR | --video FILE | --images DIR``: stream the frames in order, write one pose per frame."""
    import time

    from lcd.client.track import image_files, scan_frames
    from lcd.scans import video_frames
    from lcd.geometry import matrix_to_quaternion
    from lcd.scans import open_scan, parse_frames

    sources = [x for x in (args.scan, args.video, args.images) if x is not None]
    plots = _plots(args)
    if len(sources) != 1:
        raise SystemExit("lcd track: give one of --scan DIR (an RGB-D scan), --video FILE or --images DIR (with --intrinsics)")
    frames = parse_frames(args.frames)
    scan = None
    if args.scan is not None:
        scan = open_scan(args.scan, args.layout)
        numbers, intrinsics, items = scan_frames(scan, frames, depth=args.depth)
        if args.intrinsics is not None:
            raise SystemExit("lcd track: --intrinsics goes with --video / --images; a scan has its own")
    else:
        if args.intrinsics is None:
            raise SystemExit("lcd track: --video and --images need --intrinsics (JSON {fx, fy, cx, cy, width, height} or a .json file)")
        if args.depth:
            raise SystemExit("lcd track: --depth goes with --scan (its depth frames)")
        intrinsics = _json_arg(args.intrinsics, "--intrinsics")
        if args.video is not None:
            numbers = []  # filled as the video is decoded

            def decoded():
                for i, image, stamp in video_frames(args.video, frames):
                    numbers.append(i)
                    yield {"image": image, "timestamp": stamp}

            items = decoded()
        else:
            files = image_files(args.images, frames)
            numbers, items = list(range(len(files)))[frames] if frames is not None else list(range(len(files))), ({"image": f} for f in files)
    pace = 1.0 / args.fps if args.fps else 0.0
    sent: list[float] = []

    def paced():
        for item in items:
            if pace and sent:
                time.sleep(max(0.0, sent[-1] + pace - time.perf_counter()))
            if args.fps and item.get("timestamp") is None:
                item = {**item, "timestamp": len(sent) * pace}
            sent.append(time.perf_counter())
            yield item

    rows: dict[int, dict] = {}
    total = len(numbers) if scan is not None or args.images is not None else None
    from tqdm import tqdm

    t0 = time.perf_counter()
    session, used = None, []
    with _client(args) as client, tqdm(total=total, unit="frame", disable=args.quiet, file=sys.stderr) as bar, _live(args.live) as live:
        for r in client.track(paced(), intrinsics, method=args.method, candidates=args.candidates, window=None if args.fps else args.window,
                              timeout=args.timeout):  # fmt: skip
            now = time.perf_counter()
            session = r.session
            for d in r.dropped:
                rows[d] = {"frame": numbers[d], "state": "dropped", "pose": None, "server_ms": None, "round_trip_ms": None, "received_at": None}
            rows[r.index] = {"frame": numbers[r.index], "state": r.state, "pose": None if r.pose is None else r.pose.tolist(), "num_inliers": r.num_inliers,
                             "reason": r.reason, "server_ms": round(r.server_ms, 2), "round_trip_ms": round(1000.0 * (now - sent[r.index]), 2),
                             "received_at": time.time()}  # fmt: skip
            bar.update(1 + len(r.dropped))
            for i in (*r.dropped, r.index) if live is not None else ():  # lcd map view --follow reads them as they come
                live.write(json.dumps({"index": i, **rows[i]}) + "\n")
            bar.set_postfix(state=r.state, refresh=False)
            if r.submap_id and r.submap_id not in used:
                used.append(r.submap_id)
        wall = time.perf_counter() - t0
        if plots is not None:  # the map drawn: the submaps the poses were in, fetched while the client is open
            gt = None
            if scan is not None:
                gt = np.asarray(scan.poses, np.float64)[[rows[i]["frame"] for i in sorted(rows)]]
                gt[~np.asarray(scan.valid, bool)[[rows[i]["frame"] for i in sorted(rows)]]] = np.nan
            plot = plots.write_track_png(args.plot, [rows[i] for i in sorted(rows)], client=client, submaps=used, gt_poses=gt,
                                         title=f"lcd track {scan.name if scan is not None else Path(sources[0]).name} ({scan.layout if scan is not None else 'frames'})")  # fmt: skip
    out = [rows[i] for i in sorted(rows)]
    states = [r["state"] for r in out]
    served = [r["server_ms"] for r in out if r["server_ms"] is not None]
    trips = [r["round_trip_ms"] for r in out if r["round_trip_ms"] is not None]
    tracked = [r["server_ms"] for r in out if r["state"] == "tracking"]
    summary = {"source": str(sources[0]), "frames": len(out), "with_pose": sum(r["pose"] is not None for r in out),
               **{k: states.count(k) for k in ("relocalized", "tracking", "lost", "error", "dropped")}, "session": session,
               "fps": round(len(served) / wall, 2) if wall > 0 else None, "server_ms_p50": _percentile(served, 50), "server_ms_p95": _percentile(served, 95),
               "tracking_ms_p50": _percentile(tracked, 50), "tracking_ms_p95": _percentile(tracked, 95),
               "round_trip_ms_p50": _percentile(trips, 50), "round_trip_ms_p95": _percentile(trips, 95)}  # fmt: skip
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"frames": out, "summary": summary}))
        summary["out"] = str(args.out)
    if args.tum is not None:  # timestamp tx ty tz qx qy qz qw: the scan's timestamps where it has them, else the frame numbers
        lines = []
        for r in out:
            if r["pose"] is not None:
                T = np.asarray(r["pose"])
                stamp = scan.timestamp(r["frame"]) if scan is not None else None
                stamp = float(r["frame"]) if stamp is None else stamp
                lines.append(" ".join(f"{v:.6f}" for v in [stamp, *T[:3, 3], *matrix_to_quaternion(T[:3, :3])]))
        args.tum.parent.mkdir(parents=True, exist_ok=True)
        args.tum.write_text("# timestamp tx ty tz qx qy qz qw (camera-to-world)\n" + "\n".join(lines) + ("\n" if lines else ""))
        summary["tum"] = str(args.tum)
    if plots is not None:
        summary["plot"] = str(plot)
    print(json.dumps(summary))


COMMANDS = {"describe": describe, "match": match, "submaps": submaps, "map": map_build, "localize": localize, "complete-depth": complete_depth, "track": track,
            "sites": sites}


def main(args: argparse.Namespace) -> None:
    """Run the client command of parsed ``args`` (``args.client_command``); LCDError -> exit 1."""
    from lcd.client import LCDError

    try:
        COMMANDS[args.client_command](args)
    except LCDError as err:
        print(f"lcd {args.client_command}: {err}", file=sys.stderr)
        raise SystemExit(1) from None
    except (OSError, ValueError) as exc:
        print(f"lcd {args.client_command}: {exc}", file=sys.stderr)
        raise SystemExit(1) from None


# --------------------------------------------------------------------------- parsers
def register(commands) -> None:
    """The client commands: talk to a running ``lcd serve`` through the SDK."""
    sub = commands.sub
    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--server", default=None, help="http://host:8000 (REST) or grpc://host:50051 (LCD_SERVER, default http://127.0.0.1:8000)")
        p.add_argument("--timeout", type=float, default=60.0, help="seconds per call")

    def site(p: argparse.ArgumentParser) -> None:
        p.add_argument("--site", default=None, help="the site (a namespace of submaps) to use (LCD_SITE, default: the server's default site)")

    d = sub.add_parser("describe", help="descriptors from a running server: image + keypoints, cloud (.ply / (M, 6) .npy) or patches .npy")
    d.add_argument("input", type=Path, help="image (.png/.jpg), cloud (.ply or (M, 6) .npy), or patches .npy ((N, 64, 64, 3) or (N, 1024, 6))")
    d.add_argument("--keypoints", type=Path, default=None, help="JSON [[x, y], ...] for an image, [[x, y, z], ...] for a cloud, or .npy")
    d.add_argument("--depth", type=Path, default=None, help="16-bit depth PNG of the image (with --intrinsics)")
    d.add_argument("--intrinsics", default=None, help='JSON {"fx", "fy", "cx", "cy"} or a .json file')
    d.add_argument("--depth-scale", type=float, default=None, help="depth units per metre (server default 1000)")
    d.add_argument("--patch-size", type=int, default=None, help="patch footprint in pixels, instead of depth")
    d.add_argument("--voxel-size", type=float, default=None, help="cloud: one keypoint per voxel of this size (m), instead of --keypoints")
    d.add_argument("--radius", type=float, default=None, help="cloud: patch radius in metres (default 0.15)")
    d.add_argument("--out", type=Path, default=None, help=".npy (descriptors) or .npz (descriptors + valid / keypoints)")
    common(d)
    d.set_defaults(func=_run_client, client_command="describe")

    m = sub.add_parser("match", help="match two descriptor arrays (.npy) on a running server")
    m.add_argument("a", type=Path)
    m.add_argument("b", type=Path)
    m.add_argument("--no-mutual", dest="mutual", action="store_false", help="keep matches that are not mutual nearest neighbours")
    m.add_argument("--ratio", type=float, default=None, help="Lowe's ratio test")
    m.add_argument("--max-distance", type=float, default=None)
    m.add_argument("--out", type=Path, default=None, help=".npy (matches) or .npz (matches + distances)")
    common(m)
    m.set_defaults(func=_run_client, client_command="match")

    s = sub.add_parser("submaps", help="store, list and search 3D submaps on a running server")
    ssub = s.add_subparsers(dest="submaps_command", required=True)
    a = ssub.add_parser("add", help="store a submap from an (M, 6) .npy cloud")
    a.add_argument("id")
    a.add_argument("cloud", type=Path)
    a.add_argument("--metadata", default=None, help="JSON object or a .json file")
    ssub.add_parser("list", help="all stored submaps")
    for name in ("get", "delete"):
        ssub.add_parser(name, help=f"{name} one submap").add_argument("id")
    q = ssub.add_parser("search", help="submaps most similar to an image (.png/.jpg or (H, W, 3) .npy)")
    q.add_argument("image", type=Path)
    q.add_argument("--k", type=int, default=5)
    for p in ssub.choices.values():
        common(p)
        site(p)
    s.set_defaults(func=_run_client, client_command="submaps")

    st = sub.add_parser("sites", help="the sites (namespaces of submaps) of a running server")
    stsub = st.add_subparsers(dest="sites_command", required=True)
    stl = stsub.add_parser("list", help="the sites that hold submaps (those the API key may use): site, submaps, loaded")
    std = stsub.add_parser("delete", help="delete a site and every submap of it (a write key); needs --yes")
    std.add_argument("name", help="the site's name")
    std.add_argument("--yes", action="store_true", help="really delete the site and all of its submaps")
    common(stl)
    common(std)
    st.set_defaults(func=_run_client, client_command="sites")

    mp = sub.add_parser("map", help="maps of RGB-D scans on a running server")
    msub = mp.add_subparsers(dest="map_command", required=True)
    mb = msub.add_parser("build", help="cut an RGB-D scan or capture (any format of lcd.scans: research layouts, Stray, Record3D, nerfstudio, ScanNet, ARKitScenes) into submaps and upload them with their keyframes")
    mb.add_argument("--scan", required=True, type=Path, help="scan folder with colour, depth and poses")
    mb.add_argument("--name", default=None, help="map name: the submap id prefix (default: the scan folder's name); a rebuild under it replaces its submaps")
    mb.add_argument("--frames", default=None, help="frame range to map, e.g. 0:200")
    mb.add_argument("--exclude", default=None, help="frames left out, e.g. held-out queries: 90:111,200")
    mb.add_argument("--submap-frames", type=int, default=30, help="consecutive frames per submap (default 30)")
    mb.add_argument("--overlap", type=int, default=10, help="frames two neighbouring submaps share (default 10)")
    mb.add_argument("--keyframe-stride", type=int, default=3, help="every n-th frame of a submap is uploaded as a keyframe (default 3)")
    mb.add_argument("--metadata", default=None, help="JSON object (or a .json file) stored with every submap")
    mb.add_argument("--quiet", action="store_true", help="no progress bar")
    common(mb)
    site(mb)
    mv = msub.add_parser("view", help="the stored map in a 3D web view (viser, offline; the viewer extra): submap clouds, keyframes with their "
                                      "thumbnails, and the poses of lcd localize / lcd track results")
    mv.add_argument("--host", default="127.0.0.1", help="address the web view listens on (default 127.0.0.1)")
    mv.add_argument("--port", type=int, default=8080, help="port of the web view (default 8080)")
    mv.add_argument("--max-points", type=int, default=200_000, help="points of all submap clouds together, split over the submaps (default 200000)")
    mv.add_argument("--map", default=None, help="only the submaps of this map (its lcd map build --name)")
    mv.add_argument("--results", type=Path, nargs="+", action="extend", default=[], metavar="FILE",
                    help="results to draw: lcd localize's JSON (its stdout) or --out .npz, lcd track --out JSON or --live JSON lines")
    mv.add_argument("--follow", type=Path, default=None, metavar="FILE", help="a growing lcd track --live FILE (or --out FILE), re-read every --interval s and drawn live")
    mv.add_argument("--interval", type=float, default=1.0, help="seconds between reads of --follow (default 1)")
    common(mv)
    site(mv)
    mp.set_defaults(func=_run_client, client_command="map")

    lo = sub.add_parser("localize", help="camera pose of an image: retrieval over the stored submaps, one submap, or a cloud, from a running server")
    lo.add_argument("image", type=Path, help="image (.png/.jpg) or (H, W, 3) uint8 .npy")
    lo.add_argument("--submap", default=None, help="id of a stored submap (default: the best submaps by retrieval)")
    lo.add_argument("--method", choices=["auto", "features", "lcd", "registration"], default=None,
                    help="auto (server default): keyframe features where a submap has them; elsewhere registration with --depth, LCD without")
    lo.add_argument("--retrieval", choices=["image", "cloud", "fused"], default=None, help="with --depth: candidates by the image, the depth cloud, or both (server default cloud)")
    lo.add_argument("--candidates", type=int, default=None, help="retrieval: submaps tried (server default 3)")
    lo.add_argument("--cloud", type=Path, default=None, help="the map as a .ply or (M, 6) .npy, instead of --submap")
    lo.add_argument("--intrinsics", required=True, help='JSON {"fx", "fy", "cx", "cy"} or a .json file')
    lo.add_argument("--depth", type=Path, default=None, help="16-bit depth PNG of the image, registered to it: the frame's cloud is registered to "
                                                             "submaps stored as clouds (and sets the LCD 2D footprints)")
    lo.add_argument("--depth-scale", type=float, default=None, help="depth units per metre (server default 1000)")
    lo.add_argument("--max-keypoints", type=int, default=None, help="SIFT keypoints (server default 1024)")
    lo.add_argument("--patch-size", type=int, default=None, help="2D patch footprint in pixels (server default 64)")
    lo.add_argument("--ratio", type=float, default=None, help="Lowe's ratio of the matches (server default 1.0: off)")
    lo.add_argument("--reprojection-px", type=float, default=None, help="RANSAC inlier threshold (server default 8)")
    lo.add_argument("--out", type=Path, default=None, help=".npz: pose (when found), uv, xyz, inliers")
    lo.add_argument("--plot", type=Path, default=None, help="FILE.png: the photo with its matches (inliers green, outliers red) beside a top view of the "
                                                            "map with the camera (needs matplotlib: pip install 'lcd-service[viewer]')")
    lo.add_argument("--gt-pose", default=None, help="the true (4, 4) camera-to-world pose (.txt, .npy, .json or inline JSON): drawn with --plot, "
                                                    "its error reported")
    common(lo)
    site(lo)
    lo.set_defaults(func=_run_client, client_command="localize")

    tr = sub.add_parser("track", help="a pose for every frame of a camera stream: stream a scan, a video or an image folder to a running server")
    tr.add_argument("--scan", type=Path, default=None, help="an RGB-D scan folder: its colour frames and intrinsics (and with --depth its depth; "
                                                            "never its poses)")
    tr.add_argument("--depth", action="store_true", help="--scan: send each frame's depth too (tracked by colored ICP against the submaps' clouds)")
    tr.add_argument("--video", type=Path, default=None, help="a video file (decoded with OpenCV), with --intrinsics")
    tr.add_argument("--images", type=Path, default=None, help="a folder of .png / .jpg frames in name order, with --intrinsics")
    tr.add_argument("--intrinsics", default=None, help='--video / --images: JSON {"fx", "fy", "cx", "cy", "width", "height"} or a .json file')
    tr.add_argument("--frames", default=None, help="frame range a:b (the scan's frame numbers, as everywhere else)")
    tr.add_argument("--fps", type=float, default=None, help="send at this rate, as a live camera (frames the server cannot keep up with are dropped); "
                                                             "default: as fast as the server answers")  # fmt: skip
    tr.add_argument("--window", type=int, default=2, help="without --fps: frames sent and not yet answered (default 2: none dropped)")
    tr.add_argument("--method", choices=["auto", "features", "lcd", "registration"], default=None, help="how frames are relocalized (server default auto)")
    tr.add_argument("--candidates", type=int, default=None, help="retrieval at relocalization: submaps tried (server default 3)")
    tr.add_argument("--out", type=Path, default=None, help="FILE.json: {frames: [{frame, state, pose, server_ms, round_trip_ms, received_at}], summary}")
    tr.add_argument("--live", type=Path, default=None, help="FILE.jsonl: one JSON line per result ({index, frame, state, pose, ...}) as it arrives "
                                                           "(lcd map view --follow FILE draws them live; --out is written at the end)")
    tr.add_argument("--tum", type=Path, default=None, help="also a TUM trajectory file (timestamp tx ty tz qx qy qz qw) of the frames with a pose")
    tr.add_argument("--plot", type=Path, default=None, help="FILE.png: the trajectory by state over a top view of the map; with --scan its true "
                                                            "trajectory and the per-frame position error (needs matplotlib: pip install 'lcd-service[viewer]')")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    common(tr)
    site(tr)
    tr.set_defaults(func=_run_client, client_command="track")

    cd = sub.add_parser("complete-depth", help="dense depth of an image from sparse depth samples, from a running server")
    cd.add_argument("image", type=Path, help="image (.png/.jpg) or (H, W, 3) uint8 .npy")
    cd.add_argument("--samples", required=True, type=Path, help=".npz with uv (S, 2) and z (S,), or [u, v, z] rows (.npy / JSON)")
    cd.add_argument("--intrinsics", required=True, help='JSON {"fx", "fy", "cx", "cy"} or a .json file')
    cd.add_argument("--grid", type=int, default=None, help="grid x grid patches (server default 50)")
    cd.add_argument("--pose", type=Path, default=None, help="(4, 4) camera-to-world .npy / JSON: the decoded patches are in map axes")
    cd.add_argument("--out", type=Path, default=None, help=".npy (float32 metres), .npz, or .png (16-bit millimetres)")
    common(cd)
    cd.set_defaults(func=_run_client, client_command="complete-depth")


def _run_client(args: argparse.Namespace) -> None:
    main(args)
