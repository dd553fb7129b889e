"""``lcd eval tracking``: track a contiguous run of frames held out of the map, as the service's stream does.

1. **map**: the scan's other frames (the range ``--frames`` and ``exclude`` frames on each side
   of it left out) cut into submaps exactly as ``lcd map build`` cuts them and built as the
   service builds uploaded ones (:func:`lcd.evaluation.relocalization.build_maps`), searched by
   exact VLAD inner product (the store's flat index);
2. **track**: the held-out frames in order, colour and intrinsics only, through one
   :class:`lcd.track.Tracker` whose relocalization is :func:`lcd.relocalize.relocalize` with the
   service's defaults and whose local map is the submaps near the camera (their boxes), as a
   tracking session on the server has them;
3. **scores** against the scan's poses: ATE RMSE as the TUM RGB-D benchmark defines it (the
   estimated camera positions rigidly aligned to the true ones by Horn's method, then the
   root-mean-square position error; also reported without the alignment, since the map is in
   the scan's own frame), the share of all frames within (0.10 m, 5 deg) (a lost frame counts
   as a miss), relocalizations after the first frame, pose jumps (consecutive posed frames
   whose estimated motion differs from the true one by more than ``jump_m``), and the per-frame
   milliseconds (p50 / p95, tracked frames alone too) and frames per second of this process.

``lcd eval tracking`` writes ``tracking.json`` (each row with its ``true_pose``) and beside it ``tracking-errors.png``
(the frames' translation and rotation error CDFs) and ``tracking-trajectory.png`` (the trajectory by state over the
submaps' boxes and keyframes with the true one, and the per-frame position error; :mod:`lcd.plots`).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from lcd.localize import pose_error
from lcd.relocalize import relocalize
from lcd.rgbd import MapCache
from lcd.scans import open_scan, parse_frames, plan_submaps
from lcd.track import Tracker, near, pose_gap
from lcd.vlad import vlad
from lcd.geometry import rigid_inverse
from lcd.evaluation.common import EvalError, format_table, plot_error_cdf, plot_path, settings, write_json, write_plots
from lcd.evaluation.relocalization import build_maps, confs as reloc_confs

confs = {
    "default": {
        **{k: reloc_confs["default"][k] for k in ("submap_frames", "overlap", "keyframe_stride", "candidates", "voxel_size", "max_keypoints",
                                                   "max_patch_points", "query_keypoints", "patch_size", "scales", "grid_step", "search_patch",
                                                   "feature_ratio", "ratio", "reprojection_px", "iterations", "min_inliers", "enough_inliers", "sift_scale", "clusters")},  # fmt: skip
        "exclude": 0,  # frames on each side of the tracked range also left out of the map
        "method": "auto",
        "threshold": (0.10, 5.0),  # m, deg: a frame "within"
        "jump_m": 0.2,
        "depth": False,  # each frame carries its depth: tracked by colored ICP against the submaps' clouds
        "clouds_only": False,  # the submaps are bare clouds (no keyframes, no features), as POST /submaps with a cloud stores them
        "retrieval": "cloud",  # the service's localize_retrieval (frames with depth)
        "enough_fitness": 0.8,  # the service's localize_enough_fitness
        "tracker": {},  # overrides of lcd.track.confs["default"]
    },
}


def horn_align(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rigid motion (R (3, 3), t (3,)) that best maps points est (N, 3) onto gt (N, 3) in least squares
    (Horn 1987 / Umeyama 1991 without scale, as the TUM benchmark's ATE)."""
    mu_e, mu_g = est.mean(0), gt.mean(0)
    H = (est - mu_e).T @ (gt - mu_g)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, mu_g - R @ mu_e


def ate_rmse(est: np.ndarray, gt: np.ndarray, align: bool = True) -> float | None:
    """Absolute trajectory error (m, RMSE) of camera positions est (N, 3) against gt (N, 3); None below 3 positions."""
    if len(est) < 3:
        return None
    if align:
        R, t = horn_align(est, gt)
        est = est @ R.T + t
    return float(np.sqrt(np.mean(np.sum((est - gt) ** 2, axis=1))))


def score(rows: list[dict], gt: dict[int, np.ndarray], conf: dict, seconds: float) -> dict:
    """The figures of one tracked run (see the module docstring): rows [{frame, state, pose (4, 4) or None, ms}]."""
    posed = [r for r in rows if r["pose"] is not None]
    est = np.array([r["pose"][:3, 3] for r in posed]).reshape(-1, 3)
    true = np.array([gt[r["frame"]][:3, 3] for r in posed]).reshape(-1, 3)
    m, d = conf["threshold"]
    within = 0
    for r in posed:
        rot, trans = pose_error(r["pose"], gt[r["frame"]])
        r["rotation_deg"], r["translation_m"] = rot, trans
        within += bool(trans <= m and rot <= d)
    jumps = 0
    for a, b in zip(posed, posed[1:]):
        moved = rigid_inverse(a["pose"]) @ b["pose"]
        truly = rigid_inverse(gt[a["frame"]]) @ gt[b["frame"]]
        jumps += pose_gap(moved, truly)[0] > conf["jump_m"]
    ms = [r["ms"] for r in rows]
    tracked = [r["ms"] for r in rows if r["state"] == "tracking"]
    states = [r["state"] for r in rows]
    pct = lambda v, q: round(float(np.percentile(v, q)), 2) if v else None  # noqa: E731
    return {
        "frames": len(rows), "with_pose": len(posed), f"within_{m:g}m_{d:g}deg": within / max(1, len(rows)),
        "ate_rmse_m": ate_rmse(est, true), "ate_rmse_unaligned_m": ate_rmse(est, true, align=False),
        "relocalizations_after_first": sum(s == "relocalized" for s in states[1:]), "lost": states.count("lost"), "tracking": states.count("tracking"),
        "jumps": int(jumps), "ms_p50": pct(ms, 50), "ms_p95": pct(ms, 95), "tracking_ms_p50": pct(tracked, 50), "tracking_ms_p95": pct(tracked, 95),
        "fps": round(len(rows) / seconds, 2) if seconds > 0 else None,
    }  # fmt: skip


def evaluate_tracking(scan: str | Path, model: str | Path, frames: slice | str, *, conf: dict | None = None, seed: int = 0, threads: int | None = None,
                      quiet: bool = True) -> dict:  # fmt: skip
    """Map the scan without ``frames`` (a contiguous range), then track those frames (see the module docstring).

    Returns ``{"scan", "frames", "conf", "submaps", "summary", "rows": [{frame, state, num_inliers, reason, ms,
    rotation_deg, translation_m, true_pose}], "model", "seconds"}``."""
    from lcd.evaluation.common import load_encoders

    t0 = time.perf_counter()
    conf = settings(confs["default"], conf)
    frames = parse_frames(frames) if isinstance(frames, str) else frames
    s = open_scan(scan)
    idx = np.arange(len(s))
    tracked = [int(i) for i in idx[frames] if s.valid[i]] if frames is not None else []
    if len(tracked) < 2:
        raise EvalError(f"--frames {frames} holds {len(tracked)} frames with a pose: give a range of consecutive frames to track, e.g. 100:160")
    lo, hi = tracked[0] - conf["exclude"], tracked[-1] + conf["exclude"]
    usable = [int(i) for i in idx if s.valid[i] and not lo <= i <= hi]
    if not usable:
        raise EvalError("no frame is left for the map")
    enc = load_encoders(model, threads=threads)
    plans = plan_submaps(usable, conf["submap_frames"], conf["overlap"], conf["keyframe_stride"])
    t = time.perf_counter()
    maps, info, vlads, centers = build_maps(s, enc, plans, conf, seed, quiet, features=not conf["clouds_only"])
    t_map = time.perf_counter() - t
    ids, database = list(maps), np.stack(vlads)
    if conf["clouds_only"]:  # what POST /submaps stores for a cloud: no features, no keyframe cameras (the box decides what is near)
        for x in info:
            x.pop("cameras", None)
    records = {x["id"]: x for x in info}

    def search(descriptors: np.ndarray, k: int) -> list[dict]:
        scores = database @ vlad(descriptors, centers)
        return [{"id": ids[i], "score": float(scores[i])} for i in np.argsort(-scores, kind="stable")[:k]]

    options = {"method": conf["method"], "max_keypoints": conf["query_keypoints"], "patch_size": conf["patch_size"], "scales": conf["scales"],
               "ratio": conf["ratio"], "feature_ratio": conf["feature_ratio"], "reprojection_px": conf["reprojection_px"],
               "iterations": conf["iterations"], "min_inliers": conf["min_inliers"], "enough_inliers": conf["enough_inliers"],
               "sift_scale": conf["sift_scale"], "seed": seed, "enough_fitness": conf["enough_fitness"], "map_cache": MapCache(1 << 30)}  # fmt: skip

    def reloc(encode, image, intrinsics, depth=None):
        return relocalize(encode, enc.spec, image, intrinsics, search, maps.__getitem__, conf["candidates"], grid_step=conf["grid_step"],
                          search_patch=conf["search_patch"], depth=depth, retrieval=conf["retrieval"], **options)  # fmt: skip

    tracker = Tracker(s.intrinsics, reloc, maps.__getitem__, lambda sid, T: near(records, T, tracker.conf["near_m"]), conf["tracker"],
                      map_cache=options["map_cache"])  # fmt: skip
    rows, gt = [], {}
    t = time.perf_counter()
    for n, i in enumerate(tracked):
        gt[i] = s.poses[i]
        color, depth = s.color(i), s.depth(i) if conf["depth"] else None  # read before the clock: a camera hands frames over decoded
        r = tracker.step(color, encode=enc, index=i - tracked[0], depth=depth)
        rows.append({"frame": i, "state": r.state, "pose": r.pose, "num_inliers": r.num_inliers, "reason": r.reason, "submap": r.submap_id, "ms": r.ms,
                     "fitness": r.fitness})  # fmt: skip
        if not quiet:
            print(f"frame {i} ({n + 1}/{len(tracked)}): {r.state}, {r.num_inliers} inliers, {r.ms:.0f} ms", file=sys.stderr, flush=True)
    t_track = time.perf_counter() - t
    summary = score(rows, gt, conf, sum(r["ms"] for r in rows) / 1000.0)
    for r in rows:
        r["pose"] = None if r["pose"] is None else np.asarray(r["pose"]).tolist()
        r["true_pose"] = np.asarray(gt[r["frame"]]).tolist()  # the scan's, for the plots
    return {"scan": str(scan), "frames": f"{tracked[0]}:{tracked[-1] + 1}", "conf": conf, "submaps": info, "summary": summary, "rows": rows,
            "model": str(enc.bundle.root), "seconds": {"map": t_map, "track": t_track, "total": time.perf_counter() - t0}}  # fmt: skip


def table(result: dict) -> str:
    s = result["summary"]
    within = next(k for k in s if k.startswith("within_"))
    header = ["frames", within, "ATE RMSE (m)", "relocalizations", "lost", "jumps", "ms p50", "ms p95", "tracked ms p50", "tracked ms p95", "fps"]
    row = [s["frames"], s[within], s["ate_rmse_m"], s["relocalizations_after_first"], s["lost"], s["jumps"], s["ms_p50"], s["ms_p95"],
           s["tracking_ms_p50"], s["tracking_ms_p95"], s["fps"]]  # fmt: skip
    return format_table(header, [row]) + f"\nframes {result['frames']} of {result['scan']} held out of a map of {len(result['submaps'])} submaps"


def plot_trajectory(result: dict, path: str | Path) -> Path:
    """PNG: the tracked trajectory by state over a top view of the map (the submaps' boxes and keyframes) with the true
    one, and each frame's position error (:func:`lcd.plots.trajectory_figure`)."""
    from lcd import plots

    rows = result["rows"]
    cams = [c for s in result["submaps"] for c in (s.get("cameras") or ())]
    fig = plots.trajectory_figure([r["pose"] for r in rows], [r["state"] for r in rows], [r["frame"] for r in rows],
                                  gt_poses=np.array([r["true_pose"] for r in rows], np.float64), cameras=np.array(cams) if cams else None,
                                  bounds=[s["bounds"] for s in result["submaps"] if s.get("bounds")],
                                  title=f"lcd eval tracking: frames {result['frames']} of {result['scan']}")  # fmt: skip
    return plots.save_png(fig, path)


def main(args) -> None:
    conf = {"exclude": args.exclude, "method": args.method, "candidates": args.candidates, "depth": bool(getattr(args, "depth", False)),
            "clouds_only": bool(getattr(args, "clouds_only", False))}  # fmt: skip
    if args.submap_voxel is not None:
        conf["voxel_size"] = args.submap_voxel
    result = evaluate_tracking(args.scan, args.model, args.frames, conf=conf, seed=args.seed, quiet=args.quiet)
    args.out.mkdir(parents=True, exist_ok=True)
    path = write_json(args.out / "tracking.json", result)
    title = f"tracking: {len(result['rows'])} frames"
    write_plots({plot_path(path, "errors"): lambda p: plot_error_cdf({"tracking": result["rows"]}, p, result["conf"]["threshold"], title, unit="frames"),
                 plot_path(path, "trajectory"): lambda p: plot_trajectory(result, p)})  # fmt: skip
    print(table(result))
    print(f"wrote {path}")
