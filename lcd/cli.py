"""The ``lcd`` command line: one entry point, one subcommand per job.

Every handler imports its implementation lazily, so ``lcd serve`` and the client
commands work on an install without torch, and ``lcd --help`` is instant.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _dataset(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dataset", help="build 2D-3D correspondence datasets from RGB-D scans")
    dsub = p.add_subparsers(dest="dataset_command", required=True)
    b = dsub.add_parser("build", help="sample 2D-3D patch pairs from scans into an official-format h5")
    b.add_argument("--scan", action="append", required=True, type=Path, help="scan folder (3DMatch, Redwood or TUM layout); repeatable")
    b.add_argument("--out", required=True, type=Path, help="output .h5 file")
    b.add_argument("--pairs", type=int, required=True, help="number of correspondences to write")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--min-distance", type=float, default=None, help="minimum camera distance between frames i and j (m; default: the preset's, 0.5)")
    b.add_argument("--conf", default="default", choices=["default", "official"], help="sampling preset (lcd.training.build.confs)")
    b.add_argument("--frames", default=None, help="frame range to sample from, e.g. 0:450 (python slice, applies to every scan)")
    b.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    b.set_defaults(func=_run_dataset_build)
    s = dsub.add_parser("sheet", help="save a PNG contact sheet of pairs from an h5 file")
    s.add_argument("data", type=Path)
    s.add_argument("--out", required=True, type=Path)
    s.add_argument("--count", type=int, default=16)
    s.set_defaults(func=_run_dataset_sheet)


def _run_dataset_build(args: argparse.Namespace) -> None:
    from lcd.training import build

    build.main(args)


def _run_dataset_sheet(args: argparse.Namespace) -> None:
    from lcd.training import build

    build.sheet_main(args)


def _train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the LCD dual auto-encoder")
    p.add_argument("--data", nargs="+", required=True, type=Path, help="official-format h5 files")
    p.add_argument("--config", default="lcd-d256", help="preset: lcd-d256, lcd-d128, lcd-d64 (official), release-d256 (shipped model), tiny")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="override preset settings, e.g. lr=0.01 mining=all")
    p.add_argument("--out", required=True, type=Path, help="run folder (checkpoints, TensorBoard logs)")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None, help="DataLoader workers")
    p.add_argument("--val-data", nargs="*", type=Path, default=None, help="validation h5 files (default: a split of --data)")
    p.set_defaults(func=_run_train)


def _run_train(args: argparse.Namespace) -> None:
    from lcd.training import train

    train.main(args)


def _export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a checkpoint to four ONNX graphs + model.json")
    p.add_argument("--checkpoint", type=Path, default=None, help='{"patchnet", "pointnet"} .pth (ours or official)')
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--name", default=None, help="model name in model.json (default: the --out folder name)")
    p.add_argument("--opset", type=int, default=17)
    p.add_argument("--untrained", action="store_true", help="export a seeded random-weight placeholder instead")
    p.add_argument("--dim", type=int, default=256, help="descriptor size for --untrained")
    p.add_argument("--seed", type=int, default=0, help="torch.manual_seed for --untrained")
    p.set_defaults(func=_run_export)


def _run_export(args: argparse.Namespace) -> None:
    from lcd.training import export

    export.main(args)


def _quantize(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("quantize", help="int8 encoders (static QDQ) of a bundle, calibrated on training pairs")
    p.add_argument("--model", required=True, type=Path, help="fp32 bundle folder")
    p.add_argument("--calibration", required=True, nargs="+", type=Path, help="official-format h5 pairs (training split)")
    p.add_argument("--out", required=True, type=Path, help="new bundle folder (decoders are referenced, not copied)")
    p.add_argument("--count", type=int, default=512, help="calibration rows per encoder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--name", default=None, help="model name (default: the --out folder name)")
    p.set_defaults(func=_run_quantize)


def _run_quantize(args: argparse.Namespace) -> None:
    from lcd.training import quantize

    try:
        quantize.main(args)
    except ValueError as exc:
        raise SystemExit(f"lcd quantize: {exc}") from None


def _bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks that print measured figures")
    bsub = p.add_subparsers(dest="bench_command", required=True)
    t = bsub.add_parser("train-step", help="training-step throughput")
    t.add_argument("--batch", type=int, default=64)
    t.add_argument("--steps", type=int, default=10)
    t.add_argument("--config", default="lcd-d256")
    t.add_argument("--reference", action="store_true", help="also time the reference (official-style) loss math")
    t.set_defaults(func=_run_bench_train_step)
    e = bsub.add_parser("encoders", help="ONNX encoder throughput of model bundles (rows/s)")
    e.add_argument("--model", required=True, nargs="+", type=Path, help="bundle folders, e.g. models/lcd-d256 models/lcd-d256-int8")
    e.add_argument("--batch", type=int, default=64)
    e.add_argument("--repeats", type=int, default=10)
    e.add_argument("--threads", type=int, default=None, help="intra-op threads (default: onnxruntime's)")
    e.set_defaults(func=_run_bench_encoders)


def _run_bench_encoders(args: argparse.Namespace) -> None:
    from lcd.training.quantize import encoder_throughput

    print(f"{'model':<28} {'patch_encoder rows/s':>22} {'point_encoder rows/s':>22}   (batch {args.batch}, {args.repeats} calls)")
    for model in args.model:
        try:
            r = encoder_throughput(model, args.batch, args.repeats, args.threads)
        except ValueError as exc:
            raise SystemExit(f"lcd bench encoders: {exc}") from None
        print(f"{model.name:<28} {r['patch_encoder']:>22.1f} {r['point_encoder']:>22.1f}")


def _run_bench_train_step(args: argparse.Namespace) -> None:
    from lcd.training import bench

    bench.main(args)


def _serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="serve the descriptor service (REST + gRPC) on a model bundle")
    # defaults are None so that unset flags leave the LCD_* environment / built-in defaults in charge
    p.add_argument("--host", default=None, help="bind address (LCD_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="REST port (LCD_PORT, default 8000)")
    p.add_argument("--grpc-port", type=int, default=None, help="gRPC port (LCD_GRPC_PORT, default 50051)")
    p.add_argument("--model", type=Path, default=None, help="model bundle folder (LCD_MODEL, default models/lcd-d256)")
    p.add_argument("--data-dir", type=Path, default=None, help="submap store folder (LCD_DATA_DIR, default ./lcd-data)")
    p.set_defaults(func=_run_serve)


def _run_serve(args: argparse.Namespace) -> None:
    from lcd.server.app import main as serve_main
    from lcd.server.settings import Settings

    try:
        settings = Settings.from_overrides(host=args.host, port=args.port, grpc_port=args.grpc_port, model=args.model, data_dir=args.data_dir)
    except ValueError as exc:  # pydantic ValidationError: bad flag or LCD_* value
        raise SystemExit(f"lcd serve: invalid settings: {exc}") from None
    serve_main(settings)


def _client(sub: argparse._SubParsersAction) -> None:
    # client commands: talk to a running `lcd serve` through the SDK (lcd.client.cli)
    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--server", default=None, help="http://host:8000 (REST) or grpc://host:50051 (LCD_SERVER, default http://127.0.0.1:8000)")
        p.add_argument("--timeout", type=float, default=60.0, help="seconds per call")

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
    s.set_defaults(func=_run_client, client_command="submaps")

    lo = sub.add_parser("localize", help="camera pose of an image in a stored submap or a cloud, from a running server")
    lo.add_argument("image", type=Path, help="image (.png/.jpg) or (H, W, 3) uint8 .npy")
    lo.add_argument("--submap", default=None, help="id of a stored submap")
    lo.add_argument("--cloud", type=Path, default=None, help="the map as a .ply or (M, 6) .npy, instead of --submap")
    lo.add_argument("--intrinsics", required=True, help='JSON {"fx", "fy", "cx", "cy"} or a .json file')
    lo.add_argument("--depth", type=Path, default=None, help="16-bit depth PNG of the image: 2D patch footprints from depth")
    lo.add_argument("--depth-scale", type=float, default=None, help="depth units per metre (server default 1000)")
    lo.add_argument("--max-keypoints", type=int, default=None, help="SIFT keypoints (server default 1024)")
    lo.add_argument("--patch-size", type=int, default=None, help="2D patch footprint in pixels (server default 64)")
    lo.add_argument("--ratio", type=float, default=None, help="Lowe's ratio of the matches (server default 0.9)")
    lo.add_argument("--reprojection-px", type=float, default=None, help="RANSAC inlier threshold (server default 8)")
    lo.add_argument("--out", type=Path, default=None, help=".npz: pose (when found), uv, xyz, inliers")
    common(lo)
    lo.set_defaults(func=_run_client, client_command="localize")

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
    from lcd.client import cli as client_cli

    client_cli.main(args)


def _eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="the paper's evaluations on an RGB-D scan: tables, JSON and PNG plots")
    esub = p.add_subparsers(dest="eval_command", required=True)
    m = esub.add_parser("matching", help="2D-3D patch matching: top-1 accuracy at pool sizes, FPR95, precision-recall")
    m.add_argument("--scan", required=True, type=Path, help="scan folder (3DMatch, Redwood or TUM layout)")
    m.add_argument("--model", required=True, type=Path, help="model bundle folder")
    m.add_argument("--baseline-model", default=None, help="untrained bundle of the same architecture (default models/lcd-d256-untrained; 'none' to skip)")
    m.add_argument("--out", type=Path, default=Path("eval"), help="output folder for matching.json and matching_pr.png")
    m.add_argument("--frames", default=None, help="frame range, e.g. 500:600 (python slice)")
    m.add_argument("--pairs", type=int, default=2048, help="correspondences to sample")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--pool-sizes", type=int, nargs="+", default=[256, 1024])
    m.add_argument("--pools", type=int, default=10, help="random pools averaged per pool size")
    m.add_argument("--workers", type=int, default=None, help="dataset-builder processes (default: all cores)")
    m.set_defaults(func=_run_eval)
    im = esub.add_parser("image-matching", help="LCD 2D vs SIFT vs ORB descriptors on SIFT keypoints of frame pairs")
    im.add_argument("--scan", required=True, type=Path, help="scan folder (3DMatch, Redwood or TUM layout)")
    im.add_argument("--model", required=True, type=Path, help="model bundle folder")
    im.add_argument("--out", type=Path, default=Path("eval"), help="output folder for image_matching.json and image_matching.png")
    im.add_argument("--frames", default=None, help="frame range, e.g. 500:600 (python slice)")
    im.add_argument("--gaps", type=int, nargs="+", default=[10, 20, 30], help="frame differences of the pairs")
    im.add_argument("--pairs-per-gap", type=int, default=10)
    im.add_argument("--max-keypoints", type=int, default=1000, help="SIFT keypoints per frame (strongest)")
    im.add_argument("--threshold", type=float, default=3.0, help="reprojection error (px) of a correct match")
    im.add_argument("--extra-thresholds", type=float, nargs="*", default=[5.0, 10.0], help="also report precision at these errors (px)")
    im.set_defaults(func=_run_eval)
    for add in (_eval_registration, _eval_place_recognition, _eval_localization, _eval_depth):
        add(esub)


# Each evaluation's parser block below belongs to its own module (lcd.training.eval_*).
def _eval_registration(esub: argparse._SubParsersAction) -> None:
    """``lcd eval registration`` (lcd.training.eval_registration)."""
    r = esub.add_parser("registration", help="3DMatch-style fragment registration: LCD 3D vs FPFH descriptors through RANSAC")
    r.add_argument("--scan", required=True, type=Path, help="scan folder (3DMatch, Redwood or TUM layout)")
    r.add_argument("--model", required=True, type=Path, help="model bundle folder")
    r.add_argument("--baseline-model", default=None, help="untrained bundle of the same architecture (default models/lcd-d256-untrained; 'none' to skip)")
    r.add_argument("--out", type=Path, default=Path("eval"), help="output folder for registration.json and registration.png")
    r.add_argument("--frames", default=None, help="frame range, e.g. 0:600 (python slice)")
    r.add_argument("--fragment-frames", type=int, default=50, help="consecutive frames per fragment")
    r.add_argument("--frame-stride", type=int, default=5, help="fuse every n-th frame of a fragment")
    r.add_argument("--depth-stride", type=int, default=2, help="fuse every n-th depth row and column")
    r.add_argument("--voxel", type=float, default=0.05, help="keypoint / FPFH voxel (m); radii and the RANSAC threshold scale with it")
    r.add_argument("--max-keypoints", type=int, default=1000, help="keypoints per fragment (seeded random subset of the voxel cloud)")
    r.add_argument("--min-overlap", type=float, default=0.3, help="fragment pairs evaluated: overlap at least this")
    r.add_argument("--max-iterations", type=int, default=100_000, help="RANSAC hypotheses per pair at most")
    r.add_argument("--no-mutual", dest="mutual", action="store_false", help="RANSAC on all nearest-neighbour matches, not only mutual ones")
    r.add_argument("--seed", type=int, default=0)
    r.set_defaults(func=_run_eval)


def _eval_place_recognition(esub: argparse._SubParsersAction) -> None:
    """``lcd eval place-recognition`` (lcd.training.eval_place)."""
    p = esub.add_parser("place-recognition", help="2D-3D place recognition: query images vs fused 3D submaps (VLAD + FAISS), recall@N")
    p.add_argument("--scan", required=True, type=Path, help="scan folder (3DMatch, Redwood or TUM layout)")
    p.add_argument("--model", required=True, type=Path, help="model bundle folder")
    p.add_argument("--out", type=Path, default=Path("eval"), help="output folder for place_recognition.json and place_recognition.png")
    p.add_argument("--frames", default=None, help="frame range, e.g. 0:300 (python slice)")
    p.add_argument("--submap-frames", dest="submap_frames", type=int, default=None, help="consecutive frames per submap (default 100)")
    p.add_argument("--submap-stride", dest="submap_stride", type=int, default=None, help="frames between submap starts (default 50: each frame in two submaps)")
    p.add_argument("--query-every", dest="query_every", type=int, default=None, help="every N-th frame is a held-out query (default 10)")
    p.add_argument("--query-offset", dest="query_offset", type=int, default=None, help="position of the query inside each run of N frames (default 5)")
    p.add_argument("--noise", type=float, default=None, help="std of the Gaussian noise on [0, 1] query colours for the noisy run (default 0.1)")
    p.add_argument("--voxel-size", dest="voxel_size", type=float, default=None, help="submap keypoint grid in m (default 0.15, the service's)")
    p.add_argument("--max-keypoints", dest="max_keypoints", type=int, default=None, help="keypoints per submap (default 2048, the service's)")
    p.add_argument("--cloud-stride", dest="cloud_stride", type=int, default=None, help="back-project every N-th pixel (default 4)")
    p.add_argument("--cloud-voxel", dest="cloud_voxel", type=float, default=None, help="voxel size of the fused clouds in m (default 0.01)")
    p.add_argument("--clusters", type=int, default=None, help="VLAD dictionary words (default 64, the service's)")
    p.add_argument("--grid-step", dest="grid_step", type=int, default=None, help="query patch grid step in px (default 32, the service's)")
    p.add_argument("--patch-size", dest="patch_size", type=int, default=None, help="query patch side in px (default 64, the service's)")
    p.add_argument("--max-n", dest="max_n", type=int, default=None, help="largest N of recall@N (default 25, capped at the number of submaps)")
    p.add_argument("--position-m", dest="position_m", type=float, default=None, help="a submap is a hit with a frame this close to the query (default 0.5 m)")
    p.add_argument("--angle-deg", dest="angle_deg", type=float, default=None, help="... and at most this rotation away (default 30 degrees)")
    p.add_argument("--max-depth", dest="max_depth", type=float, default=None, help="depth beyond this (m) is left out of the submap clouds (default 4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default: its own)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=_run_eval)


def _eval_localization(esub: argparse._SubParsersAction) -> None:
    """``lcd eval localization`` (lcd.training.eval_localization)."""
    p = esub.add_parser("localization", help="camera localization of query images against 3D maps of other frames (PnP + RANSAC)")
    p.add_argument("--scan", required=True, type=Path, help="scan folder (3DMatch, Redwood or TUM layout)")
    p.add_argument("--model", required=True, type=Path, help="model bundle folder")
    p.add_argument("--out", type=Path, default=Path("eval"), help="output folder for localization.json and localization_cdf.png")
    p.add_argument("--frames", default=None, help="frame range of queries and maps, e.g. 500:600 (python slice)")
    p.add_argument("--queries", type=int, default=10, help="query frames, evenly spaced over the range")
    p.add_argument("--map-frames", type=int, default=50, help="window of consecutive frames around a query that its map comes from")
    p.add_argument("--exclude", type=int, default=10, help="the query's neighbours within this many frames stay out of its map")
    p.add_argument("--map-stride", type=int, default=3, help="every n-th frame of the window goes into the map")
    p.add_argument("--keypoint-voxel", type=float, default=0.05, help="spacing of the map's 3D keypoints (m)")
    p.add_argument("--max-keypoints", type=int, default=1024, help="query SIFT keypoints (strongest)")
    p.add_argument("--ratio", type=float, default=0.9, help="Lowe's ratio test of the matches (0: off)")
    p.add_argument("--reprojection", type=float, default=8.0, help="RANSAC inlier threshold (px)")
    p.add_argument("--no-baselines", action="store_true", help="skip the sift-map and oracle baselines")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_run_eval)


def _eval_depth(esub: argparse._SubParsersAction) -> None:
    """``lcd eval depth`` (lcd.training.eval_depth)."""
    p = esub.add_parser("depth", help="sparse-to-dense depth: LCD 2D -> 3D patch reconstruction vs nearest / linear interpolation")
    p.add_argument("--scan", required=True, type=Path, help="scan folder (3DMatch, Redwood or TUM layout)")
    p.add_argument("--model", required=True, type=Path, help="model bundle folder")
    p.add_argument("--out", type=Path, default=Path("eval"), help="output folder for depth.json and depth_frame.png")
    p.add_argument("--frames", default=None, help="frame range, e.g. 500:600 (python slice)")
    p.add_argument("--queries", type=int, default=10, help="frames, evenly spaced over the range")
    p.add_argument("--samples", type=int, default=2048, help="sparse depth samples per frame (random pixels with depth)")
    p.add_argument("--grid", type=int, default=50, help="patch centres: a grid x grid grid")
    p.add_argument("--fill-px", type=float, default=3.0, help="fill holes of the patch methods within this distance of a pixel with depth (0: off)")
    p.add_argument("--no-oracle", action="store_true", help="skip the ground-truth-patch sanity bound")
    p.add_argument("--plot-frame", type=int, default=None, help="frame of the PNG (default: the first query)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_run_eval)


# lcd eval NAME -> its module in lcd.training
_EVAL_MODULES = {
    "matching": "eval_matching",
    "image-matching": "eval_image_matching",
    "registration": "eval_registration",
    "place-recognition": "eval_place",
    "localization": "eval_localization",
    "depth": "eval_depth",
}


def _run_eval(args: argparse.Namespace) -> None:
    import importlib

    from lcd.training.evaluate import DEFAULT_BASELINE

    module = importlib.import_module(f"lcd.training.{_EVAL_MODULES[args.eval_command]}")
    if getattr(args, "baseline_model", "") is None:
        args.baseline_model = DEFAULT_BASELINE
    try:
        module.main(args)
    except ValueError as exc:  # bad scan, bundle or options: say what, without a traceback
        raise SystemExit(f"lcd eval {args.eval_command}: {exc}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lcd", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_dataset, _train, _export, _quantize, _bench, _serve, _client, _eval):
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main(sys.argv[1:])
