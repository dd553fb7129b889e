"""``lcd eval localization --protocol retrieval``: where was this photo taken, in a map of the rest of the scan?

The service's own pipeline, end to end, on one scan:

1. **queries**: ``queries`` frames evenly spaced over the range (finite poses); each one and
   its neighbours within ``exclude`` frames never enter the map;
2. **map**: the other frames cut into submaps of consecutive frames exactly as ``lcd map
   build`` cuts them (:func:`lcd.scans.plan_submaps`: ``submap_frames``, ``overlap``,
   ``keyframe_stride``), each built as the service builds an uploaded one
   (:func:`lcd.maps.build_submap`: fused cloud, LCD descriptors on the service's voxel grid in
   the middle keyframe's axes, lifted SIFT), and its VLAD over the bundle's vocabulary (or a
   dictionary fitted on the first submap, the store's rule); search is exact inner product,
   as the store's flat index;
3. **each query**: its colour image and intrinsics only, through :func:`lcd.relocalize.retrieve`
   (the top ``candidates`` submaps) and :func:`lcd.relocalize.localize_in_map` with each
   method: ``auto``, ``features``, ``lcd``; and each method again with **oracle retrieval**
   (the one submap holding the keyframe nearest the query's true camera), which separates
   what retrieval costs from what matching costs.

Scores per method as :func:`lcd.evaluation.localization.summarize` computes them (the
fraction within (0.25 m, 10 deg) and tighter, median errors, matches, inliers, match
precision under the true pose), plus retrieval recall: the fraction of queries whose
top-1 / top-k submaps include the oracle's.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from lcd.maps import Keyframe, build_submap, confs as map_confs
from lcd.patches import voxel_mean
from lcd.rgbd import confs as rgbd_confs
from lcd.relocalize import DEFAULT_SCALES, SEARCH_PATCH_PX, MapData, localize_in_map, retrieve
from lcd.scans import open_scan, parse_frames, plan_submaps
from lcd.vlad import fit_dictionary, vlad
from lcd.evaluation.common import EvalError, settings, format_table, frames_str, load_encoders
from lcd.evaluation.localization import match_precision, query_frames, summarize
from lcd.localize import pose_error

confs = {
    "default": {
        "queries": 10,
        "exclude": 10,  # frames on each side of a query left out of the map, as the issue's protocol asks
        "submap_frames": 30,  # lcd map build's defaults
        "overlap": 10,
        "keyframe_stride": 3,
        "candidates": 3,  # the service's LCD_LOCALIZE_CANDIDATES
        "voxel_size": map_confs["default"]["voxel_size"],  # the service's submap_voxel_size
        "max_keypoints": map_confs["default"]["max_keypoints"],
        "max_patch_points": map_confs["default"]["max_patch_points"],  # the service's
        "query_keypoints": 1024,  # the service's localize_keypoints
        "patch_size": None,  # the service's default: each submap's own footprint (its nominal depth); a number fixes it
        "scales": DEFAULT_SCALES,  # the service's localize_scales: the footprint's multiples each query keypoint is described at
        "grid_step": 32,  # the service's search_grid_step_px
        "search_patch": SEARCH_PATCH_PX,  # the service's search_patch_px
        "feature_ratio": 0.9,  # the service's localize_feature_ratio
        "ratio": None,  # the service's localize_ratio 1.0: off
        "reprojection_px": 8.0,
        "iterations": 2000,  # the service's localize_iterations
        "min_inliers": 12,
        "enough_inliers": 50,  # the service's localize_enough_inliers: a candidate with this many ends the search
        "sift_scale": 0.5,  # the service's localize_sift_scale: the query's SIFT on the photo resized by this
        "clusters": 64,
        "thresholds": ((0.25, 10.0), (0.1, 5.0), (0.05, 5.0)),
    },
}


PHOTO_METHODS = ("auto", "features", "lcd")


def _log(quiet: bool, msg: str) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def oracle_submap(pose: np.ndarray, plans: list[list[int]], poses: np.ndarray) -> int:
    """Index of the submap holding the keyframe nearest the query's camera (position, then viewing direction as a tie-break)."""
    best, score = 0, np.inf
    for k, keys in enumerate(plans):
        d = np.linalg.norm(poses[keys, :3, 3] - pose[:3, 3], axis=1)
        cos = np.einsum("i,ki->k", pose[:3, 2], poses[keys, :3, 2])
        s = float(np.min(d + 0.1 * (1 - cos)))
        if s < score:
            best, score = k, s
    return best


def build_maps(s, enc, plans: list[list[int]], conf: dict, seed: int = 0, quiet: bool = True, *, features: bool = True,
               centers: np.ndarray | None = None, prefix: str | None = None):  # fmt: skip
    """The submaps of ``plans`` (keyframe lists of scan ``s``) as the service builds uploaded ones: (maps {id: MapData},
    info [{"id", "keyframes", "points", "descriptors", "features", "bounds", "cameras"}], VLADs (S, D), the VLAD dictionary).

    features: lift the keyframes' SIFT (False: bare clouds, as ``POST /submaps`` stores a cloud); centers: the VLAD
    dictionary of maps built before (None: the bundle's, else fitted on the first submap, the store's rule); prefix: of
    the ids (default the scan's name). Each submap keeps its cloud at ``conf["cloud_voxel"]`` (the service's 1 cm)."""
    maps: dict[str, MapData] = {}
    info, vlads = [], []
    centers = enc.bundle.vocabulary if centers is None else centers
    voxel = conf.get("cloud_voxel", rgbd_confs["default"]["cloud_voxel"])
    for k, keys in enumerate(plans):
        kfs = [Keyframe(s.color(i), s.depth(i), s.poses[i], s.intrinsics) for i in keys]
        sub = build_submap(enc, enc.spec, kfs, conf["voxel_size"], conf["max_keypoints"], seed=seed, max_patch_points=conf["max_patch_points"],
                           features=features)  # fmt: skip
        sid = f"{prefix or s.name}-{k:03d}"
        if centers is None:  # the store's rule: a dictionary fitted once on the first submap
            centers = fit_dictionary(sub.descriptors, conf["clusters"], seed)
        # the cloud an RGB-D query registers to, as the service stores it (submap_cloud_voxel)
        maps[sid] = MapData(sub.descriptors, sub.keypoints, sub.features, sub.nominal_depth, voxel_mean(sub.cloud, voxel).astype(np.float32))
        vlads.append(vlad(sub.descriptors, centers))
        xyz = sub.cloud[:, :3]
        n_features = len(sub.features) if sub.features is not None else 0
        info.append({"id": sid, "keyframes": keys, "points": len(sub.cloud), "descriptors": len(sub.descriptors), "features": n_features,
                     "bounds": [xyz.min(0).tolist(), xyz.max(0).tolist()], "cameras": [np.r_[s.poses[i][:3, 3], s.poses[i][:3, 2]].tolist() for i in keys]})  # fmt: skip
        _log(quiet, f"{s.name}: submap {k + 1}/{len(plans)}, frames {keys[0]}..{keys[-1]}, {len(sub.descriptors)} descriptors, {n_features} features")
    return maps, info, vlads, centers


def evaluate_relocalization(scan: str | Path, model: str | Path, *, frames: slice | str | None = None, conf: dict | None = None, seed: int = 0,
                            threads: int | None = None, quiet: bool = True) -> dict:  # fmt: skip
    """Build the map of a scan minus its query frames, then localize each query by retrieval (see the module docstring).

    Returns ``{"scan", "frames", "conf", "submaps": [{"id", "keyframes", "points", "descriptors", "features"}],
    "queries": [{"frame", "oracle", "retrieved": [[id, score]], "methods": {name: row}}],
    "methods": {name: summarize(...)}, "retrieval": {"recall@1", "recall@k"}, "order", "model", "seconds"}``.
    """
    t0 = time.perf_counter()
    conf = settings(confs["default"], conf)
    frames = parse_frames(frames) if isinstance(frames, str) else frames
    s = open_scan(scan)
    enc = load_encoders(model, threads=threads)
    spec = enc.spec
    queries = query_frames(s.valid, frames, conf["queries"])
    idx = np.arange(len(s))
    allowed = (idx[frames] if frames is not None else idx)
    allowed = [int(i) for i in allowed if s.valid[i]]
    held = {i for q in queries for i in range(q - conf["exclude"], q + conf["exclude"] + 1)}
    usable = [i for i in allowed if i not in held]
    if not usable:
        raise EvalError(f"no frame is left for the map: {len(queries)} queries with +-{conf['exclude']} frames cover the whole range; "
                        "ask for fewer --queries or a smaller --exclude")  # fmt: skip
    plans = plan_submaps(usable, conf["submap_frames"], conf["overlap"], conf["keyframe_stride"])
    t = time.perf_counter()
    maps, info, vlads, centers = build_maps(s, enc, plans, conf, seed, quiet)
    t_map = time.perf_counter() - t
    ids = list(maps)
    database = np.stack(vlads)

    def search(descriptors: np.ndarray, k: int) -> list[dict]:
        scores = database @ vlad(descriptors, centers)
        order = np.argsort(-scores, kind="stable")[:k]
        return [{"id": ids[i], "score": float(scores[i])} for i in order]

    # a photo's methods (a query with depth: --protocol rgbd-clouds, lcd.evaluation.rgbd)
    names = [*PHOTO_METHODS, *(f"{m} (oracle retrieval)" for m in ("features", "lcd"))]
    rows: dict[str, list[dict]] = {n: [] for n in names}
    per_query, hit1, hitk = [], 0, 0
    pnp = {"iterations": conf["iterations"], "min_inliers": conf["min_inliers"], "reprojection_px": conf["reprojection_px"], "seed": seed}
    for n_q, q in enumerate(queries):
        frame = s.frame(q)
        cands = retrieve(enc, spec, frame.color, search, conf["candidates"], conf["grid_step"], conf["search_patch"])
        oracle = ids[oracle_submap(frame.pose, plans, s.poses)]
        hit1 += cands[0][0] == oracle
        hitk += oracle in [c[0] for c in cands]
        res = {}
        for name in names:
            method = name.split(" ")[0]
            tried = [(oracle, None)] if "oracle" in name else cands
            tq = time.perf_counter()
            loc = localize_in_map(enc, spec, frame.color, frame.intrinsics, tried, maps.__getitem__, method, max_keypoints=conf["query_keypoints"],
                                  patch_size=conf["patch_size"], scales=conf["scales"], ratio=conf["ratio"], feature_ratio=conf["feature_ratio"],
                                  enough_inliers=conf["enough_inliers"], sift_scale=conf["sift_scale"], **pnp)  # fmt: skip
            rot, trans = pose_error(loc.pose, frame.pose) if loc.success else (None, None)
            res[name] = {
                "success": bool(loc.success), "rotation_deg": rot, "translation_m": trans, "matches": loc.num_matches, "inliers": loc.num_inliers,
                "match_precision": match_precision(loc.uv.astype(np.float64), loc.xyz.astype(np.float64), frame, conf["reprojection_px"]),
                "keypoints_2d": loc.num_keypoints, "keypoints_3d": loc.num_points, "reason": loc.reason, "submap": loc.submap_id,
                "method": loc.method, "seconds": time.perf_counter() - tq,
            }  # fmt: skip
            rows[name].append(res[name])
        per_query.append({"frame": q, "oracle": oracle, "retrieved": [[i, sc] for i, sc in cands], "methods": res})
        _log(quiet, f"query {n_q + 1}/{len(queries)} (frame {q}): " + ", ".join(f"{n}: {'ok' if r['success'] else 'fail'}" for n, r in res.items()))
    return {
        "scan": str(scan), "frames": frames_str(frames), "conf": {**conf, "thresholds": [list(x) for x in conf["thresholds"]]},
        "submaps": info, "queries": per_query, "methods": {n: summarize(r, conf["thresholds"]) for n, r in rows.items()},
        "retrieval": {"recall@1": hit1 / len(queries), f"recall@{conf['candidates']}": hitk / len(queries)},
        "order": names, "model": str(enc.bundle.root), "seconds": {"map": t_map, "total": time.perf_counter() - t0},
    }  # fmt: skip


def table(result: dict) -> str:
    """The printed table of :func:`evaluate_relocalization`'s result."""
    ths = result["conf"]["thresholds"]
    keys = [f"{m:g}m_{d:g}deg" for m, d in ths]
    header = ["method", *(f"loc@{m:g}m,{d:g}deg" for m, d in ths), "med rot (deg)", "med trans (m)", "matches", "inliers", "match prec"]
    rows = []
    for name in result["order"]:
        m = result["methods"][name]
        rows.append([name, *(m["localized"][k] for k in keys), m["median_rotation_deg"], m["median_translation_m"], f"{m['matches']:.1f}",
                     f"{m['inliers']:.1f}", m["match_precision"]])  # fmt: skip
    r = result["retrieval"]
    subs = result["submaps"]
    note = (f"{len(result['queries'])} queries (+-{result['conf']['exclude']} frames left out of the map); map of {len(subs)} submaps, "
            f"{np.mean([len(x['keyframes']) for x in subs]):.1f} keyframes each; retrieval: " + ", ".join(f"{k} {v:.2f}" for k, v in r.items())
            + " (the oracle submap among the retrieved ones)")  # fmt: skip
    return format_table(header, rows) + "\n" + note
