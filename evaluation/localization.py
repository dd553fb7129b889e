"""``lcd eval localization``: camera localization of query images against 3D maps of other frames.

Per query frame q (``queries`` frames evenly spaced over the range, finite poses):

1. **Map** from other frames: the ``map_frames`` consecutive frames of the range centred
   on q (the window shifts to stay inside the range), minus q and its neighbours within
   ``exclude`` frames, every ``map_stride``-th frame. Their depth is back-projected with
   the poses (:func:`lcd.patches.cloud_from_frame`), fused and voxel-downsampled to
   ``map_voxel`` (mean xyz and colour per voxel): a coloured cloud in world coordinates.
   3D keypoints: the centroids of ``keypoint_voxel`` voxels of that cloud
   (:func:`lcd.patches.voxel_keypoints`), each with its 0.15 m patch of the map cloud
   (:class:`lcd.patches.CloudPatcher`) cut in the axes the model was trained in
   (:func:`map_axes`: the map's world axes for a world model; for a camera model, the
   axes of the map's middle frame's camera, as a client passes that pose as ``axes``).
2. **Query**: the colour image only. OpenCV SIFT locations (:func:`lcd.localize.detect_keypoints`);
   the query has no depth, so its 2D patches take the training footprint of the cube at
   the map's nominal depth (the median depth of the map frames, a property of the map,
   not of the query), ``patch_px`` pixels, times each of ``scales`` (the service's
   default, :data:`lcd.relocalize.DEFAULT_SCALES`; ``--scales 1`` for one footprint).
3. **Pose**: mutual nearest-neighbour matches (no ratio test by default) -> P3P RANSAC +
   SQPnP/LM refinement (:func:`lcd.localize.estimate_pose`), 8 px inliers.

Scores per method against the ground-truth pose (:func:`lcd.localize.pose_error`): the
fraction of queries localized within (0.25 m, 10 deg) (also (0.1 m, 5 deg) and
(0.05 m, 5 deg)); median rotation and translation errors over all queries, a failed
query counting as infinitely wrong, and over the localized-at-all queries; matches,
inliers, and match precision (matches whose 3D point reprojects within 8 px of the
2D keypoint under the ground-truth pose).

Methods: ``lcd`` (the model's 2D patch encoder vs its 3D point encoder); ``sift-map``
(no learning: each map frame's SIFT keypoints lifted with its depth and pose carry
their SIFT descriptors, one per 2 cm voxel, and the query's own SIFT keypoints and
descriptors are matched to them the same way); ``oracle`` (no descriptors: each of the query's LCD keypoints
paired with the map keypoint nearest to its true world point, from the query depth
and pose, within one keypoint voxel: the bound that the map keypoints' spacing and the
PnP stage allow). A method is any callable ``method(query, map) -> Described``, so
tests can plug in others.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from lcd.geometry import backproject_pixels, project, rigid_inverse, transform
from lcd.localize import detect_keypoints, estimate_pose, pose_error
from lcd.matching import match_descriptors
from lcd.describe import describe_cloud
from lcd.relocalize import DEFAULT_SCALES, check_scales, describe_at_scales
from lcd.patches import CloudPatcher, cloud_from_frame, footprint_px, voxel_keypoints
from lcd.scans import Frame, Scan, open_scan
from lcd.scans import parse_frames
from lcd.evaluation.common import (EvalError, settings, load_encoders, format_table, frames_str, plot_error_cdf, plot_path, plot_recall_at_k,
                                   voxel_downsample, write_json, write_plots)

confs = {
    "default": {
        "queries": 10,
        "map_frames": 50,  # window of consecutive frames around the query
        "exclude": 10,  # the query's neighbours within this many frames never enter its map
        "map_stride": 3,  # every 3rd frame of the window (7-Scenes runs at 30 Hz: neighbours are near-duplicates)
        "cloud_stride": 2,  # back-project every 2nd depth row and column
        "max_depth": 4.0,  # metres; farther Kinect depth is noise (as in the dataset builder)
        "map_voxel": 0.005,  # metres; about the pixel spacing of single-view training patches at 1.5-2 m
        "keypoint_voxel": 0.05,  # metres between 3D keypoints (a 2D keypoint is at most ~3.5 cm from one)
        "max_keypoints": 1024,  # query SIFT keypoints
        "scales": DEFAULT_SCALES,  # LCD: each query keypoint described at these multiples of the footprint (the service's default)
        "ratio": None,  # mutual NN only: with maps of ~5,000 keypoints a ratio of 0.9 leaves ~7 matches (0 of 10 localized), none leaves ~150 (10 of 10)
        "mutual": True,
        "reprojection_px": 8.0,
        "iterations": 10000,  # P3P RANSAC: cheap, and learned-descriptor matches have many outliers
        "confidence": 0.999,
        "min_inliers": 12,
        "thresholds": ((0.25, 10.0), (0.1, 5.0), (0.05, 5.0)),  # (metres, degrees); the first is the headline
    },
}


def _c(name):
    return confs["default"][name]


@dataclass
class Map:
    """A query's map: frames (indices used), cloud (N, 6) world xyz + rgb, keypoints (P, 3) world,
    patcher over the cloud, nominal_depth (metres, median depth of the map frames), frames_data (decoded Frames)."""

    frames: list[int]
    cloud: np.ndarray
    keypoints: np.ndarray
    patcher: CloudPatcher
    nominal_depth: float
    frames_data: list[Frame] = field(repr=False)
    axes: np.ndarray | None = None  # the patch axes of the map's 3D descriptors (None: its own, world)


@dataclass
class Described:
    """What a method hands to the matcher: uv (K, 2) query pixels with desc2d (K, D); xyz (P, 3) map points
    with desc3d (P, D); match: keyword arguments of :func:`lcd.matching.match_descriptors` (ratio, mutual, max_distance)."""

    uv: np.ndarray
    desc2d: np.ndarray
    xyz: np.ndarray
    desc3d: np.ndarray
    match: dict = field(default_factory=dict)


Method = Callable[[Frame, Map], Described]


def query_frames(valid: np.ndarray, frames: slice | None, queries: int) -> list[int]:
    """``queries`` frames evenly spaced over the range's frames with finite poses."""
    if queries < 1:
        raise EvalError(f"queries must be >= 1, got {queries}")
    idx = np.arange(len(valid))
    allowed = idx[frames] if frames is not None else idx
    allowed = allowed[valid[allowed]]
    if not len(allowed):
        raise EvalError("no frame with a finite pose in the range")
    pick = np.unique(np.linspace(0, len(allowed) - 1, min(queries, len(allowed))).round().astype(int))
    return [int(allowed[k]) for k in pick]


def map_frames_for(q: int, allowed: np.ndarray, map_frames: int, exclude: int, stride: int) -> list[int]:
    """The frames of q's map: a window of map_frames consecutive allowed indices around q (shifted to fit
    inside [allowed.min(), allowed.max()]), without |i - q| <= exclude, every stride-th frame from the window start."""
    if map_frames < 1 or exclude < 0 or stride < 1:
        raise EvalError(f"need map_frames >= 1, exclude >= 0 and map_stride >= 1, got {map_frames}, {exclude}, {stride}")
    lo, hi = int(allowed.min()), int(allowed.max()) + 1
    start = min(max(q - map_frames // 2, lo), max(hi - map_frames, lo))
    ok = set(int(i) for i in allowed)
    return [i for i in range(start, min(start + map_frames, hi), stride) if i in ok and abs(i - q) > exclude]


def build_map(scan: Scan, frame_ids: list[int], conf: dict) -> Map:
    """Fuse frame_ids' depth into a voxel-downsampled coloured world cloud with voxel keypoints (see the module docstring)."""
    if not frame_ids:
        raise EvalError("a map needs at least one frame (the range is too short for map_frames / exclude?)")
    frames = [scan.frame(i) for i in frame_ids]
    cloud = np.concatenate([cloud_from_frame(f, stride=conf["cloud_stride"], max_depth=conf["max_depth"]) for f in frames])
    if not len(cloud):
        raise EvalError(f"map frames {frame_ids[0]}..{frame_ids[-1]} have no valid depth")
    cloud = voxel_downsample(cloud, conf["map_voxel"])
    depths = np.concatenate([f.depth[(f.depth > 0) & (f.depth <= conf["max_depth"])] for f in frames])
    return Map(
        frames=list(frame_ids), cloud=cloud, keypoints=voxel_keypoints(cloud, conf["keypoint_voxel"]), patcher=CloudPatcher(cloud),
        nominal_depth=float(np.median(depths)), frames_data=frames,
    )  # fmt: skip


def map_axes(mp: Map, point_axes: str) -> np.ndarray | None:
    """The patch axes of a map's 3D descriptors: the map's own, or, for a model that cuts its patches in a
    camera's (or a gravity-aligned camera's) axes, those of the map's middle frame (:func:`lcd.maps.map_axes`,
    as the service cuts a submap of keyframes): a map fused from other frames, given to the service with that
    camera's pose as ``axes``."""
    if mp.axes is not None or point_axes == "world":
        return mp.axes
    from lcd.maps import map_axes as keyframe_axes

    return keyframe_axes(mp.frames_data, point_axes)


def fixed_patch_px(intrinsics, depth: float, radius: float = 0.15) -> int:
    """Side in pixels of the training footprint of the image centre at depth (:func:`lcd.patches.footprint_px`)."""
    return footprint_px(intrinsics, depth, radius)


def query_keypoints(query: Frame, patch_px: int, max_keypoints: int) -> np.ndarray:
    """SIFT keypoints whose fixed-size patch fits the image: (K, 2) float64."""
    return detect_keypoints(query.color, max_keypoints, margin_px=(patch_px + 1) // 2).astype(np.float64)


def lcd_method(model: str | Path, conf: dict | None = None, batch: int = 64, threads: int | None = None) -> Method:
    """The model: 2D patch descriptors of the query's SIFT keypoints vs 3D point descriptors of the map keypoints."""
    conf = {**confs["default"], **(conf or {})}
    scales = check_scales(conf["scales"])
    enc = load_encoders(model, batch=batch, threads=threads)

    def method(query: Frame, mp: Map) -> Described:
        # the service's pipelines (lcd.describe), as POST /localize runs them
        spec = enc.spec
        px = fixed_patch_px(query.intrinsics, mp.nominal_depth, spec.radius)
        uv = query_keypoints(query, px, conf["max_keypoints"])
        uv, desc2d = describe_at_scales(enc, spec, query.color, uv, px, scales)
        desc3d, xyz, valid = describe_cloud(enc, spec, mp.cloud, mp.keypoints, axes=map_axes(mp, spec.point_axes), patcher=mp.patcher)
        return Described(uv.astype(np.float64), desc2d, xyz[valid], desc3d[valid])

    method.bundle = enc.bundle
    return method


def sift_map_method(conf: dict | None = None) -> Method:
    """Classical structure-based baseline: SIFT descriptors of map-frame keypoints lifted to 3D vs the query's SIFT."""
    conf = {**confs["default"], **(conf or {})}
    sift = cv2.SIFT_create(nfeatures=conf["max_keypoints"])

    def detect(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        kps, desc = sift.detectAndCompute(cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY), None)
        if desc is None or not kps:
            return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
        return np.array([k.pt for k in kps], np.float64), desc.astype(np.float32)

    def method(query: Frame, mp: Map) -> Described:
        xyz, d3 = [], []
        for f in mp.frames_data:
            uv, desc = detect(f)
            r = np.floor(uv + 0.5).astype(np.int64)
            z = f.depth[r[:, 1], r[:, 0]] if len(r) else np.zeros(0)
            ok = (z > 0) & (z <= conf["max_depth"])
            xyz.append(transform(f.pose, backproject_pixels(uv[ok], z[ok], f.intrinsics)))
            d3.append(desc[ok])
        xyz, d3 = np.concatenate(xyz), np.concatenate(d3)
        # one descriptor per 2 cm voxel: a point seen by several map frames would otherwise fail the ratio test
        _, first = np.unique(np.floor(xyz / 0.02).astype(np.int64), axis=0, return_index=True)
        first = np.sort(first)
        uv, d2 = detect(query)
        return Described(uv, d2, xyz[first], d3[first])

    return method


def oracle_method(conf: dict | None = None, radius: float = 0.15) -> Method:
    """No descriptors: each LCD query keypoint with the map keypoint nearest its true world point (query depth + pose)."""
    conf = {**confs["default"], **(conf or {})}

    def method(query: Frame, mp: Map) -> Described:
        px = fixed_patch_px(query.intrinsics, mp.nominal_depth, radius)
        uv = query_keypoints(query, px, conf["max_keypoints"])
        r = np.floor(uv + 0.5).astype(np.int64)
        z = query.depth[r[:, 1], r[:, 0]].astype(np.float64) if len(r) else np.zeros(0)
        ok = (z > 0) & (z <= conf["max_depth"])
        world = transform(query.pose, backproject_pixels(uv[ok], z[ok], query.intrinsics))
        # world coordinates as descriptors: the nearest map keypoint, accepted within one keypoint voxel
        return Described(uv[ok], world, mp.keypoints, mp.keypoints.copy(), {"ratio": None, "mutual": False, "max_distance": conf["keypoint_voxel"]})

    return method


def match_precision(uv: np.ndarray, xyz: np.ndarray, query: Frame, threshold_px: float) -> float | None:
    """Fraction of correspondences uv (M, 2) <-> xyz (M, 3) whose point reprojects within threshold_px under the true pose."""
    if not len(uv):
        return None
    proj, _ = project(transform(rigid_inverse(query.pose), xyz), query.intrinsics)
    with np.errstate(invalid="ignore"):
        return float(np.mean(np.linalg.norm(proj - uv, axis=1) < threshold_px))


def localize_query(query: Frame, mp: Map, method: Method, conf: dict, seed: int = 0) -> dict:
    """Run one method on one query: {"success", "rotation_deg", "translation_m", "matches", "inliers",
    "match_precision", "keypoints_2d", "keypoints_3d", "reason", "seconds"} (errors None when no pose)."""
    t = time.perf_counter()
    d = method(query, mp)
    if len(d.uv) != len(d.desc2d) or len(d.xyz) != len(d.desc3d):
        raise EvalError(f"a method returned {len(d.uv)} 2D keypoints with {len(d.desc2d)} descriptors and {len(d.xyz)} 3D with {len(d.desc3d)}")
    opts = {"ratio": conf["ratio"], "mutual": conf["mutual"], **d.match}
    matches, _ = match_descriptors(d.desc2d, d.desc3d, **opts)
    uv, xyz = d.uv[matches[:, 0]], d.xyz[matches[:, 1]]
    est = estimate_pose(
        uv, xyz, query.intrinsics, reprojection_px=conf["reprojection_px"], iterations=conf["iterations"],
        confidence=conf["confidence"], min_inliers=conf["min_inliers"], seed=seed,
    )  # fmt: skip
    rot, trans = pose_error(est.T_wc, query.pose) if est.success else (None, None)
    return {
        "success": est.success, "rotation_deg": rot, "translation_m": trans, "matches": len(matches), "inliers": est.num_inliers,
        "match_precision": match_precision(uv, xyz, query, conf["reprojection_px"]), "keypoints_2d": len(d.uv),
        "keypoints_3d": len(d.xyz), "reason": est.reason, "seconds": time.perf_counter() - t,
    }  # fmt: skip


def summarize(rows: list[dict], thresholds) -> dict:
    """Aggregate one method's per-query rows (see :func:`localize_query`)."""
    n = len(rows)
    rot = np.array([np.inf if r["rotation_deg"] is None else r["rotation_deg"] for r in rows])
    trans = np.array([np.inf if r["translation_m"] is None else r["translation_m"] for r in rows])
    found = np.isfinite(trans)

    def med(x):
        v = float(np.median(x)) if len(x) else None
        return None if v is None or not np.isfinite(v) else v

    prec = [r["match_precision"] for r in rows if r["match_precision"] is not None]
    return {
        "queries": n,
        "localized": {f"{m:g}m_{d:g}deg": float(np.mean((trans < m) & (rot < d))) for m, d in thresholds},
        "pose_found": float(found.mean()),
        # failures count as infinitely wrong (None when more than half failed)
        "median_rotation_deg": med(rot),
        "median_translation_m": med(trans),
        "median_rotation_deg_found": med(rot[found]),
        "median_translation_m_found": med(trans[found]),
        "matches": float(np.mean([r["matches"] for r in rows])),
        "inliers": float(np.mean([r["inliers"] for r in rows])),
        "match_precision": float(np.mean(prec)) if prec else None,
        "seconds": float(sum(r["seconds"] for r in rows)),
    }


def evaluate_localization(
    scan: str | Path,
    model: str | Path | None = None,
    *,
    methods: dict[str, Method] | None = None,
    frames: slice | str | None = None,
    conf: dict | None = None,
    baselines: bool = True,
    seed: int = 0,
    query_range: slice | str | None = None,
) -> dict:
    """Localize query frames against maps of other frames, for each method.

    scan: a scan folder; model: a bundle folder for the ``lcd`` method; baselines: also
    run ``sift-map`` and ``oracle`` (only with a model); methods: extra or replacing
    methods (name -> method(query, map)); conf: overrides of ``confs["default"]``;
    query_range: the frames queries are drawn from (default ``frames``, which the maps come from).
    Returns ``{"scan", "frames", "conf", "queries": [{"frame", "map_frames", "map_points",
    "map_keypoints", "nominal_depth", "methods": {name: row}}], "methods": {name:
    summarize(...)}, "order", "models", "seconds"}``.
    """
    t0 = time.perf_counter()
    conf = settings(confs["default"], conf)
    frames = parse_frames(frames) if isinstance(frames, str) else frames
    scan_obj = open_scan(scan)
    todo: dict[str, Method] = {}
    if model is not None:
        m = lcd_method(model, conf)
        todo[m.bundle.name] = m
        if baselines:
            todo["sift-map"], todo["oracle"] = sift_map_method(conf), oracle_method(conf, m.bundle.radius)
    todo.update(methods or {})
    if not todo:
        raise EvalError("nothing to evaluate: give a model or methods")
    idx = np.arange(len(scan_obj))
    allowed = (idx[frames] if frames is not None else idx)
    allowed = allowed[scan_obj.valid[allowed]]
    query_range = parse_frames(query_range) if isinstance(query_range, str) else query_range
    queries = query_frames(scan_obj.valid, frames if query_range is None else query_range, conf["queries"])
    per_query, rows = [], {name: [] for name in todo}
    t_map = 0.0
    for q in queries:
        t = time.perf_counter()
        mp = build_map(scan_obj, map_frames_for(q, allowed, conf["map_frames"], conf["exclude"], conf["map_stride"]), conf)
        t_map += time.perf_counter() - t
        query = scan_obj.frame(q)
        res = {name: localize_query(query, mp, fn, conf, seed=seed) for name, fn in todo.items()}
        for name, r in res.items():
            rows[name].append(r)
        per_query.append({"frame": q, "map_frames": mp.frames, "map_points": len(mp.cloud), "map_keypoints": len(mp.keypoints),
                          "nominal_depth": mp.nominal_depth, "methods": res})  # fmt: skip
    return {
        "scan": str(scan),
        "frames": frames_str(frames),
        "conf": {**conf, "thresholds": [list(t) for t in conf["thresholds"]]},
        "queries": per_query,
        "methods": {name: summarize(r, conf["thresholds"]) for name, r in rows.items()},
        "order": list(todo),
        "models": {name: str(fn.bundle.root) for name, fn in todo.items() if hasattr(fn, "bundle")},
        "seconds": {"maps": t_map, "total": time.perf_counter() - t0},
    }


def table(result: dict) -> str:
    """The printed table of :func:`evaluate_localization`'s result."""
    ths = result["conf"]["thresholds"]
    keys = [f"{m:g}m_{d:g}deg" for m, d in ths]
    header = ["method", *(f"loc@{m:g}m,{d:g}deg" for m, d in ths), "pose found", "med rot (deg)", "med trans (m)", "matches", "inliers", "match prec"]
    rows = []
    for name in result["order"]:
        s = result["methods"][name]
        rows.append([name, *(s["localized"][k] for k in keys), s["pose_found"], s["median_rotation_deg"], s["median_translation_m"],
                     f"{s['matches']:.1f}", f"{s['inliers']:.1f}", s["match_precision"]])  # fmt: skip
    q = result["queries"]
    note = (
        f"{len(q)} queries; medians over all queries with failures as infinite ('-': more than half failed); "
        f"match prec: matches within {result['conf']['reprojection_px']:g} px under the true pose; "
        f"maps of {np.mean([len(x['map_frames']) for x in q]):.1f} frames, {np.mean([x['map_keypoints'] for x in q]):.0f} keypoints"
    )
    return format_table(header, rows) + "\n" + note


def plot_cdf(result: dict, path: str | Path, title: str | None = None) -> Path:
    """PNG: cumulative distribution of translation and rotation errors over the queries (log axes), one line per method."""
    rows = {name: [q["methods"][name] for q in result["queries"]] for name in result["order"]}
    return plot_error_cdf(rows, path, result["conf"]["thresholds"][0], title or f"localization: {len(result['queries'])} queries")


def retrieval_recall(queries: list[dict], retrieved=lambda q: q["retrieved"]) -> list[float]:
    """recall@k, k = 1..K, of retrieval by query rows with ``oracle`` (the right submap) and ``retrieved`` [[id, score], ...]."""
    lists = [[c[0] for c in retrieved(q)] for q in queries]
    K = max((len(x) for x in lists), default=0)
    return [float(np.mean([q["oracle"] in x[:k] for q, x in zip(queries, lists)])) for k in range(1, K + 1)]


def plot_retrieval(result: dict, path: str | Path) -> Path:
    """PNG: recall@k of the retrieval protocol's candidates (the oracle submap, the one holding the keyframe nearest the
    true camera, among the top k retrieved), k up to the candidates tried."""
    return plot_recall_at_k({"image retrieval (VLAD)": retrieval_recall(result["queries"])}, path,
                            f"retrieval: {len(result['queries'])} queries, {len(result['submaps'])} submaps")  # fmt: skip


def parse_scales(text: str) -> tuple[float, ...]:
    """``--scales 0.7,1,1.4`` -> (0.7, 1.0, 1.4), checked (:func:`lcd.relocalize.check_scales`)."""
    try:
        return check_scales([float(x) for x in str(text).split(",") if x.strip()])
    except ValueError as exc:
        raise EvalError(f"--scales: {exc}") from None


def main(args: argparse.Namespace) -> dict:
    """``lcd eval localization``: evaluate, print the table, write localization.json and localization_cdf.png."""
    if getattr(args, "also_scan", None) and getattr(args, "protocol", "window") != "rgbd-clouds":
        raise EvalError("--also-scan belongs to --protocol rgbd-clouds")
    if getattr(args, "protocol", "window") == "rgbd-clouds":
        if getattr(args, "query_frames", None):
            raise EvalError("--query-frames belongs to the window protocol; --protocol rgbd-clouds draws its queries from --frames")
        from lcd.evaluation import rgbd

        return rgbd.main(args)
    if getattr(args, "protocol", "window") == "retrieval":
        if getattr(args, "query_frames", None):
            raise EvalError("--query-frames belongs to the window protocol; --protocol retrieval draws its queries from --frames")
        return _main_retrieval(args)
    conf = {"queries": args.queries, "map_frames": args.map_frames, "exclude": args.exclude, "map_stride": args.map_stride,
            "keypoint_voxel": args.keypoint_voxel, "max_keypoints": args.max_keypoints, "reprojection_px": args.reprojection,
            "ratio": args.ratio if args.ratio > 0 else None}  # fmt: skip
    if args.scales is not None:
        conf["scales"] = parse_scales(args.scales)
    result = evaluate_localization(args.scan, args.model, frames=args.frames, conf=conf, baselines=not args.no_baselines, seed=args.seed,
                                   query_range=getattr(args, "query_frames", None))  # fmt: skip
    out = Path(args.out)
    result["files"] = {"json": str(out / "localization.json"), "plot": str(out / "localization_cdf.png")}
    write_json(out / "localization.json", result)
    write_plots({out / "localization_cdf.png": lambda p: plot_cdf(result, p)})
    print(table(result))
    print(f"{len(result['queries'])} queries of {args.scan} in {result['seconds']['total']:.1f} s; wrote {out / 'localization.json'} and {out / 'localization_cdf.png'}")
    return result


def _main_retrieval(args: argparse.Namespace) -> dict:
    """``lcd eval localization --protocol retrieval`` (:mod:`lcd.evaluation.relocalization`): relocalization.json + the CDF plot."""
    from lcd.evaluation import relocalization

    conf = {"queries": args.queries, "exclude": args.exclude, "submap_frames": args.submap_frames, "overlap": args.overlap,
            "keyframe_stride": args.keyframe_stride, "candidates": args.candidates, "query_keypoints": args.max_keypoints,
            "reprojection_px": args.reprojection, "ratio": args.ratio if args.ratio > 0 else None}  # fmt: skip
    if args.scales is not None:
        conf["scales"] = parse_scales(args.scales)
    if args.submap_voxel is not None:
        conf["voxel_size"] = args.submap_voxel
    result = relocalization.evaluate_relocalization(args.scan, args.model, frames=args.frames, conf=conf, seed=args.seed, quiet=args.quiet)
    out = Path(args.out)
    result["files"] = {"json": str(out / "relocalization.json"), "plot": str(out / "relocalization_cdf.png")}
    write_json(out / "relocalization.json", result)
    write_plots({out / "relocalization_cdf.png": lambda p: plot_cdf(result, p),
                 plot_path(out / "relocalization.json", "retrieval"): lambda p: plot_retrieval(result, p)})
    print(relocalization.table(result))
    print(f"{len(result['queries'])} queries of {args.scan} in {result['seconds']['total']:.1f} s (map {result['seconds']['map']:.1f} s); "
          f"wrote {out / 'relocalization.json'} and {out / 'relocalization_cdf.png'}")  # fmt: skip
    return result
