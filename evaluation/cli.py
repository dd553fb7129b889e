"""``lcd`` commands of the evaluation subsystem (registered through the ``lcd.commands`` entry point)."""

from __future__ import annotations

import argparse
from pathlib import Path

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "lcd-d256"

def _eval(commands) -> None:
    esub = commands.group("eval", help="the paper's evaluations on an RGB-D scan: tables, JSON and PNG plots (PNGs need matplotlib: pip install 'lcd-service[viewer]')")
    m = esub.add_parser("matching", help="2D-3D patch matching: top-1 accuracy at pool sizes, FPR95, precision-recall")
    m.add_argument("--scan", required=True, type=Path, help="scan folder or capture file (any format of docs/guides/captures.md)")
    m.add_argument("--model", required=True, type=Path, help="model bundle folder")
    m.add_argument("--baseline-model", default=None, help="untrained bundle of the same architecture (default models/lcd-d256-untrained; 'none' to skip)")
    m.add_argument("--out", type=Path, default=Path("eval"), help="output folder for matching.json and matching_pr.png")
    m.add_argument("--frames", default=None, help="frame range, e.g. 500:600 (python slice)")
    m.add_argument("--pairs", type=int, default=2048, help="correspondences to sample")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--pool-sizes", type=int, nargs="+", default=[256, 1024])
    m.add_argument("--pools", type=int, default=10, help="random pools averaged per pool size")
    m.add_argument("--workers", type=int, default=None, help="dataset-builder processes (default: all cores)")
    m.add_argument("--pairing", choices=["cross-view", "same-frame"], default=None,
                   help="2D patch from another frame (cross-view, the default) or the 3D patch's own frame (as the release model's training pairs)")
    m.add_argument("--min-distance", type=float, default=None, help="cross-view: camera baseline of the pairs (m; default 0.5)")
    m.add_argument("--fuse-frames", type=int, default=None, help="3D patches fused from frame i and up to this many frames on each side, as a map holds them; a cross-view pair fuses only frames at least --min-distance from its 2D patch's camera (default 0)")
    m.add_argument("--centre", action="store_true",
                   help="also score the model's descriptors centred per domain (each domain's mean over the evaluated pairs subtracted, renormalised)")
    m.set_defaults(func=_run_eval)
    im = esub.add_parser("image-matching", help="LCD 2D vs SIFT vs ORB descriptors on SIFT keypoints of frame pairs")
    im.add_argument("--scan", required=True, type=Path, help="scan folder or capture file (any format of docs/guides/captures.md)")
    im.add_argument("--model", required=True, type=Path, help="model bundle folder")
    im.add_argument("--out", type=Path, default=Path("eval"), help="output folder for image_matching.json and image_matching.png")
    im.add_argument("--frames", default=None, help="frame range, e.g. 500:600 (python slice)")
    im.add_argument("--gaps", type=int, nargs="+", default=[10, 20, 30], help="frame differences of the pairs")
    im.add_argument("--pairs-per-gap", type=int, default=10)
    im.add_argument("--max-keypoints", type=int, default=1000, help="SIFT keypoints per frame (strongest)")
    im.add_argument("--threshold", type=float, default=3.0, help="reprojection error (px) of a correct match")
    im.add_argument("--extra-thresholds", type=float, nargs="*", default=[5.0, 10.0], help="also report precision at these errors (px)")
    im.set_defaults(func=_run_eval)
    for add in (_eval_registration, _eval_place_recognition, _eval_place_study, _eval_localization, _eval_depth, _eval_tracking):
        add(esub)


def _eval_registration(esub: argparse._SubParsersAction) -> None:
    """``lcd eval registration`` (lcd.evaluation.registration)."""
    r = esub.add_parser("registration", help="3DMatch-style fragment registration: LCD 3D vs FPFH descriptors through RANSAC")
    r.add_argument("--scan", required=True, type=Path, help="scan folder or capture file (any format of docs/guides/captures.md)")
    r.add_argument("--model", required=True, type=Path, help="model bundle folder")
    r.add_argument("--baseline-model", default=None, help="untrained bundle of the same architecture (default models/lcd-d256-untrained; 'none' to skip)")
    r.add_argument("--out", type=Path, default=Path("eval"), help="output folder for registration.json, registration.png, registration-recall.png (recall against the RMSE threshold) and registration-errors.png (error CDFs)")
    r.add_argument("--frames", default=None, help="frame range, e.g. 0:600 (python slice)")
    r.add_argument("--fragment-frames", type=int, default=50, help="consecutive frames per fragment")
    r.add_argument("--frame-stride", type=int, default=5, help="fuse every n-th frame of a fragment")
    r.add_argument("--depth-stride", type=int, default=2, help="fuse every n-th depth row and column")
    r.add_argument("--voxel", type=float, default=0.05, help="keypoint / FPFH voxel (m); radii and the RANSAC threshold scale with it")
    r.add_argument("--max-keypoints", type=int, default=1000, help="keypoints per fragment (seeded random subset of the voxel cloud)")
    r.add_argument("--min-overlap", type=float, default=0.3, help="fragment pairs evaluated: overlap at least this")
    r.add_argument("--max-iterations", type=int, default=100_000, help="RANSAC hypotheses per pair at most")
    r.add_argument("--no-mutual", dest="mutual", action="store_false", help="RANSAC on all nearest-neighbour matches, not only mutual ones")
    r.add_argument("--patch-axes", choices=["fragment", "world"], default="fragment",
                   help="LCD 3D patches in each fragment's own axes (its first camera; default) or in the scan's world axes")
    r.add_argument("--seed", type=int, default=0)
    r.set_defaults(func=_run_eval)


def _eval_place_recognition(esub: argparse._SubParsersAction) -> None:
    """``lcd eval place-recognition`` (lcd.evaluation.place)."""
    p = esub.add_parser("place-recognition", help="2D-3D place recognition: query images vs fused 3D submaps (VLAD + FAISS), recall@N")
    p.add_argument("--scan", required=True, type=Path, nargs="+", help="scan folders or capture files (any format of docs/guides/captures.md): all their submaps in one database")
    p.add_argument("--model", required=True, type=Path, help="model bundle folder")
    p.add_argument("--out", type=Path, default=Path("eval"), help="output folder for place_recognition.json and place_recognition.png")
    p.add_argument("--frames", default=None, nargs="+", help="frame range for every scan (e.g. 0:300), or one per scan ('all': every frame)")
    p.add_argument("--dictionary", choices=["auto", "bundle", "first-submap"], default=None, help="VLAD dictionary (default auto: the bundle's vocabulary, else fitted on the first submap)")
    p.add_argument("--no-power-norm", dest="power_norm", action="store_const", const=False, default=None, help="VLAD without the signed square root")
    p.add_argument("--no-intra-norm", dest="intra_norm", action="store_const", const=False, default=None, help="VLAD without per-word normalisation")
    p.add_argument("--no-oracle", dest="oracle", action="store_const", const=False, default=None, help="skip the oracle ranking (the queries' own 3D patches)")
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
    p.add_argument("--patch-size", dest="patch_size", type=int, nargs="+", default=None, help="query patch sides in px, each on its grid (default 96 192 256, the service's; 64 was the release before)")
    p.add_argument("--max-n", dest="max_n", type=int, default=None, help="largest N of recall@N (default 25, capped at the number of submaps)")
    p.add_argument("--position-m", dest="position_m", type=float, default=None, help="a submap is a hit with a frame this close to the query (default 0.5 m)")
    p.add_argument("--angle-deg", dest="angle_deg", type=float, default=None, help="... and at most this rotation away (default 30 degrees)")
    p.add_argument("--max-depth", dest="max_depth", type=float, default=None, help="depth beyond this (m) is left out of the submap clouds (default 4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default: its own)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=_run_eval)


def _eval_place_study(esub: argparse._SubParsersAction) -> None:
    """``lcd eval place-study`` (lcd.evaluation.place_study)."""
    p = esub.add_parser("place-study", help="place recognition: dictionaries (2D+3D vs 3D, sizes), VLAD normalisations, grid steps and voxel sizes compared")
    p.add_argument("--scan", required=True, type=Path, nargs="+", help="scan folders: all their submaps in one database")
    p.add_argument("--model", required=True, type=Path, help="model bundle folder")
    p.add_argument("--vocabulary-data", required=True, type=Path, nargs="+", help="training h5 pair files the dictionaries are fitted on")
    p.add_argument("--out", type=Path, default=Path("eval"), help="output folder for place_study.json and place_study-recall.png")
    p.add_argument("--frames", default=None, nargs="+", help="frame range for every scan, or one per scan ('all': every frame)")
    p.add_argument("--words", type=int, nargs="+", default=[64, 128], help="dictionary sizes")
    p.add_argument("--grid-steps", type=int, nargs="+", default=[32], help="query patch grid steps (px)")
    p.add_argument("--voxel-sizes", type=float, nargs="+", default=[0.15], help="submap keypoint grids (m)")
    p.add_argument("--rows", type=int, default=4096, help="training pairs the dictionaries are fitted on")
    p.add_argument("--submap-frames", dest="submap_frames", type=int, default=None)
    p.add_argument("--submap-stride", dest="submap_stride", type=int, default=None)
    p.add_argument("--query-every", dest="query_every", type=int, default=None)
    p.add_argument("--query-offset", dest="query_offset", type=int, default=None)
    p.add_argument("--no-oracle", action="store_true", help="skip the oracle ranking")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_run_eval)


def _eval_localization(esub: argparse._SubParsersAction) -> None:
    """``lcd eval localization`` (lcd.evaluation.localization)."""
    p = esub.add_parser("localization", help="camera localization of query images against 3D maps of other frames (PnP + RANSAC)")
    p.add_argument("--scan", required=True, type=Path, help="scan folder or capture file (any format of docs/guides/captures.md)")
    p.add_argument("--model", required=True, type=Path, help="model bundle folder")
    p.add_argument("--out", type=Path, default=Path("eval"), help="output folder for localization.json and localization_cdf.png (retrieval: relocalization.json, relocalization_cdf.png and "
                                                                 "relocalization-retrieval.png; rgbd-clouds: rgbd_clouds.json, rgbd_clouds-errors.png and rgbd_clouds-retrieval.png)")
    p.add_argument("--frames", default=None, help="frame range of queries and maps, e.g. 500:600 (python slice)")
    p.add_argument("--query-frames", default=None, help="draw the queries from this range instead (maps still from --frames), e.g. 40:50: frames lcd adapt never used")
    p.add_argument("--queries", type=int, default=10, help="query frames, evenly spaced over the range")
    p.add_argument("--map-frames", type=int, default=50, help="window of consecutive frames around a query that its map comes from")
    p.add_argument("--exclude", type=int, default=10, help="the query's neighbours within this many frames stay out of its map")
    p.add_argument("--map-stride", type=int, default=3, help="every n-th frame of the window goes into the map")
    p.add_argument("--keypoint-voxel", type=float, default=0.05, help="spacing of the map's 3D keypoints (m)")
    p.add_argument("--max-keypoints", type=int, default=1024, help="query SIFT keypoints (strongest)")
    p.add_argument("--ratio", type=float, default=0.0, help="Lowe's ratio test of the matches (default 0: off, mutual nearest neighbours only)")
    p.add_argument("--scales", default=None, help="LCD: multiples of the query footprint each keypoint is described at, e.g. 0.7,1,1.4 "
                                                  "(default: the service's, lcd.relocalize.DEFAULT_SCALES; 1: one footprint)")
    p.add_argument("--reprojection", type=float, default=8.0, help="RANSAC inlier threshold (px)")
    p.add_argument("--no-baselines", action="store_true", help="skip the sift-map and oracle baselines")
    p.add_argument("--protocol", choices=["window", "retrieval", "rgbd-clouds"], default="window",
                   help="window: each query against a map of the frames around it; retrieval: the service's pipeline, a map of the whole scan "
                        "minus the queries (lcd map build's submaps), each query localized by retrieval, methods auto / features / lcd; "
                        "rgbd-clouds: RGB-D queries against bare-cloud submaps (no images), the 2D-3D route and registration by each retrieval")
    p.add_argument("--also-scan", type=Path, action="append", default=None,
                   help="rgbd-clouds: another room pooled into the same map, its queries scored too (repeatable)")
    p.add_argument("--submap-frames", type=int, default=30, help="retrieval: consecutive frames per submap (lcd map build's default)")
    p.add_argument("--overlap", type=int, default=10, help="retrieval: frames two neighbouring submaps share")
    p.add_argument("--keyframe-stride", type=int, default=3, help="retrieval: every n-th frame of a submap is a keyframe")
    p.add_argument("--candidates", type=int, default=3, help="retrieval: submaps tried per query (the service's default)")
    p.add_argument("--submap-voxel", type=float, default=None, help="retrieval: the submaps' LCD keypoint grid (m; default 0.15, the service's)")
    p.add_argument("--quiet", action="store_true", help="retrieval: no progress lines on stderr")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_run_eval)


def _eval_tracking(esub: argparse._SubParsersAction) -> None:
    """``lcd eval tracking`` (lcd.evaluation.tracking)."""
    p = esub.add_parser("tracking", help="live tracking: a run of frames held out of the map, tracked frame by frame (ATE, share within 0.10 m / 5 deg, ms)")
    p.add_argument("--scan", required=True, type=Path, help="scan folder or capture file (any format of docs/guides/captures.md)")
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="model bundle folder (default: the shipped models/lcd-d256)")
    p.add_argument("--frames", required=True, help="the consecutive frames to track, e.g. 100:160; the map is the rest of the scan")
    p.add_argument("--exclude", type=int, default=0, help="frames on each side of the range also left out of the map")
    p.add_argument("--method", choices=["auto", "features", "lcd", "registration"], default="auto", help="relocalization method (the service's default auto)")
    p.add_argument("--candidates", type=int, default=3, help="submaps tried at each relocalization (the service's default)")
    p.add_argument("--submap-voxel", type=float, default=None, help="the submaps' LCD keypoint grid (m; default 0.15, the service's)")
    p.add_argument("--depth", action="store_true", help="each frame carries its depth: tracked by colored ICP against the submaps' clouds")
    p.add_argument("--clouds-only", action="store_true", help="the submaps are bare clouds (no keyframes or features), as POST /submaps stores a cloud")
    p.add_argument("--out", type=Path, default=Path("eval"), help="output folder for tracking.json, tracking-errors.png (error CDFs) and tracking-trajectory.png (top view, per-frame error)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_run_eval)


def _eval_depth(esub: argparse._SubParsersAction) -> None:
    """``lcd eval depth`` (lcd.evaluation.depth)."""
    p = esub.add_parser("depth", help="sparse-to-dense depth: LCD 2D -> 3D patch reconstruction vs nearest / linear interpolation")
    p.add_argument("--scan", required=True, type=Path, help="scan folder or capture file (any format of docs/guides/captures.md)")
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


# lcd eval NAME -> its module in lcd.evaluation
_EVAL_MODULES = {
    "matching": "matching",
    "image-matching": "image_matching",
    "registration": "registration",
    "place-recognition": "place",
    "place-study": "place_study",
    "localization": "localization",
    "depth": "depth",
    "tracking": "tracking",
}


def _run_eval(args: argparse.Namespace) -> None:
    import importlib

    from lcd.evaluation.common import DEFAULT_BASELINE

    module = importlib.import_module(f"lcd.evaluation.{_EVAL_MODULES[args.eval_command]}")
    if getattr(args, "baseline_model", "") is None:
        args.baseline_model = DEFAULT_BASELINE
    try:
        module.main(args)
    except ValueError as exc:  # bad scan, bundle or options: say what, without a traceback
        raise SystemExit(f"lcd eval {args.eval_command}: {exc}") from None




def _bench(commands) -> None:
    e = commands.group("bench", help="benchmarks that print measured figures").add_parser("encoders", help="ONNX encoder throughput of model bundles (rows/s)")
    e.add_argument("--model", required=True, nargs="+", type=Path, help="bundle folders, e.g. models/lcd-d256 models/lcd-d256-int8")
    e.add_argument("--batch", type=int, default=64)
    e.add_argument("--repeats", type=int, default=10)
    e.add_argument("--threads", type=int, default=None, help="intra-op threads (default: onnxruntime's)")
    e.set_defaults(func=_run_bench_encoders)


def _run_bench_encoders(args: argparse.Namespace) -> None:
    from lcd.evaluation.bench import encoder_throughput

    print(f"{'model':<28} {'patch_encoder rows/s':>22} {'point_encoder rows/s':>22}   (batch {args.batch}, {args.repeats} calls)")
    for model in args.model:
        try:
            r = encoder_throughput(model, args.batch, args.repeats, args.threads)
        except ValueError as exc:
            raise SystemExit(f"lcd bench encoders: {exc}") from None
        print(f"{model.name:<28} {r['patch_encoder']:>22.1f} {r['point_encoder']:>22.1f}")


def register(commands) -> None:
    """The evaluation subsystem's commands: eval, bench encoders."""
    _eval(commands)
    _bench(commands)
