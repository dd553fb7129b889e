"""``lcd eval registration``: 3DMatch-style geometric registration of scan fragments.

Pipeline (the geometry is :mod:`lcd.registration`):

1. fragments: runs of ``fragment_frames`` (50) consecutive frames of the range, every
   ``frame_stride``-th frame fused (depth subsampled by ``depth_stride``) in world
   coordinates, then moved into the frame of the run's first camera; a dense cloud
   (1 cm voxels) for 3D patches and a ``voxel`` (5 cm) cloud for the rest;
2. pairs: every fragment pair whose overlap (:func:`lcd.registration.overlap_ratio`,
   radius one voxel) is >= ``min_overlap`` (30%);
3. keypoints: up to ``max_keypoints`` seeded random points of each 5 cm cloud (whose
   0.15 m patch has enough points), the same for every method;
4. per method, descriptors of the keypoints; per pair (i -> j): nearest-neighbour
   matches i -> j give the inlier ratio (matches within tau1 = 0.1 m under the ground
   truth) and feature-match recall counts the pairs above tau2 = 0.05; mutual
   nearest-neighbour matches go through RANSAC (threshold 2 voxels, seeded per pair),
   and the pair is registered when the RMSE of the ground-truth correspondences of i
   under the estimate vs the ground truth is < 0.2 m (registration recall).

Methods: the model's point encoder on 3D patches cut around the keypoints in the
fragment's local axes (as the 3DMatch fragments are; LCD is not rotation invariant,
so it pays for the rotation between fragments), the untrained bundle of the same
architecture (baseline, when it is a different folder) and FPFH (33-D, normals 2 voxels,
features 5 voxels, as Open3D's global-registration tutorial). A method is any callable
``describe(fragment, keypoints) -> (K, D)`` with keypoints (K,) indices into
``fragment.points``, so tests can plug in perfect and random descriptors.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Callable

import numpy as np

from lcd.matching import match_descriptors
from lcd.patches import CloudPatcher
from lcd.registration import (
    Fragment,
    fpfh_features,
    inlier_ratio,
    make_fragments,
    overlap_mask,
    overlap_ratio,
    ransac,
    registration_rmse,
    relative_pose,
    rotation_error_deg,
    select_keypoints,
)
from lcd.registration import confs as geometry_confs
from lcd.scans import Scan, open_scan
from lcd.scans import parse_frames
from lcd.evaluation.common import (DEFAULT_BASELINE, EvalError, load_encoders, format_table, frames_str, plot_error_cdf, plot_path, pyplot, save_figure,
                                   write_json, write_plots)

Describer = Callable[[Fragment, np.ndarray], np.ndarray]

_G = geometry_confs["3dmatch"]
confs = {
    # 600 frames -> 12 fragments of 50; every 5th frame and every 2nd depth row/column
    # fused keeps a 7-Scenes run at a few minutes on 2 cores. Radii scale with voxel.
    "default": {
        "fragment_frames": 50,
        "frame_stride": 5,
        "depth_stride": 2,
        "max_depth": 4.0,
        "cloud_voxel": 0.01,
        "voxel": _G["voxel"],
        "max_keypoints": 1000,
        "min_overlap": _G["min_overlap"],
        "normal_radius_voxels": 2.0,
        "feature_radius_voxels": 5.0,
        "ransac_threshold_voxels": 2.0,
        "overlap_radius_voxels": 1.0,
        "max_iterations": _G["max_iterations"],
        "confidence": _G["confidence"],
        "edge_ratio": _G["edge_ratio"],
        "mutual": True,
        "rmse_threshold": _G["rmse_threshold"],
        "tau1": _G["tau1"],
        "tau2": _G["tau2"],
    },
}
_D = confs["default"]


def fpfh_describer(voxel: float = _D["voxel"]) -> Describer:
    """FPFH of each fragment's voxel cloud (normals towards the fragment's first camera), rows of the keypoints."""

    def describe(fragment: Fragment, keypoints: np.ndarray) -> np.ndarray:
        f = fpfh_features(
            fragment.points, radius=_D["feature_radius_voxels"] * voxel, max_nn=_G["feature_max_nn"],
            normal_radius=_D["normal_radius_voxels"] * voxel, normal_max_nn=_G["normal_max_nn"],
        )  # fmt: skip
        return f[keypoints]

    return describe


PATCH_AXES = ("fragment", "world")


def lcd_describer(model: str | Path, batch: int = 64, threads: int | None = None, seed: int = 0, axes: str = "fragment") -> Describer:
    """A bundle's point encoder on (1024, 6) patches of the dense cloud around the keypoints (seeded resampling), cut in
    ``axes``: "fragment", its own axes (its first camera's: what a camera-axes model was trained on), or "world", the
    scan's world axes (a fragment given in a map frame, described without the ``axes`` a submap request can carry)."""
    if axes not in PATCH_AXES:
        raise EvalError(f"patch axes must be one of {', '.join(PATCH_AXES)}, got {axes!r}")
    enc = load_encoders(model, batch=batch, threads=threads)

    def describe(fragment: Fragment, keypoints: np.ndarray) -> np.ndarray:
        if not len(keypoints):
            return np.zeros((0, enc.bundle.descriptor_dim), np.float32)
        rng = np.random.default_rng([seed, fragment.index])
        R = np.asarray(fragment.pose[:3, :3], np.float64).T if axes == "world" else None  # the world's axes, in the fragment's frame
        patches, valid = CloudPatcher(fragment.cloud).patches(fragment.points[keypoints], rng, radius=enc.bundle.radius, num_points=enc.bundle.num_points, axes=R)
        if not valid.all() and R is None:  # the keypoints were chosen for their patches in the fragment's axes
            raise EvalError(f"fragment {fragment.index}: {int((~valid).sum())} of {len(keypoints)} keypoints have no valid 3D patch")
        out = enc.points(patches)
        out[~valid] = 0.0  # a turned cube may hold too few points: a zero descriptor, which matches nothing well
        return out

    describe.bundle = enc.bundle
    return describe


def fragment_pairs(fragments: list[Fragment], min_overlap: float = _D["min_overlap"], radius: float = _D["voxel"]) -> tuple[list[dict], int]:
    """Pairs (i < j) with overlap >= min_overlap and the number of candidate pairs.

    Each pair is ``{"i", "j", "overlap", "consecutive", "identity_rmse"}``; identity_rmse
    is the RMSE criterion of the identity estimate (a pair below 0.2 m would count as
    registered without any matching).
    """
    pairs, candidates = [], 0
    for a in range(len(fragments)):
        for b in range(a + 1, len(fragments)):
            candidates += 1
            fa, fb = fragments[a], fragments[b]
            T = relative_pose(fa, fb)
            ov = overlap_ratio(fa.points, fb.points, T, radius)
            if ov >= min_overlap:
                # how far the identity is from the truth: a pair it would register says nothing about a descriptor
                gt = overlap_mask(fa.points, fb.points, T, radius)
                rmse0 = registration_rmse(fa.points[gt] if gt.any() else fa.points, np.eye(4), T)
                pairs.append({"i": a, "j": b, "overlap": ov, "consecutive": b == a + 1, "identity_rmse": rmse0})
    return pairs, candidates


def evaluate_pair(
    source: Fragment,
    target: Fragment,
    kp_source: np.ndarray,
    kp_target: np.ndarray,
    desc_source: np.ndarray,
    desc_target: np.ndarray,
    *,
    voxel: float = _D["voxel"],
    seed: int = 0,
    mutual: bool = _D["mutual"],
    max_iterations: int = _D["max_iterations"],
    confidence: float = _D["confidence"],
    edge_ratio: float | None = _D["edge_ratio"],
    tau1: float = _D["tau1"],
    rmse_threshold: float = _D["rmse_threshold"],
) -> dict:
    """Register source onto target with one method's descriptors (K, D) of keypoints (K,) indices.

    Returns ``{"inlier_ratio", "matches", "ransac_inliers", "rmse", "registered",
    "rotation_error_deg", "translation_error_m", "iterations", "transform"}``;
    inlier_ratio is over the NN matches of every source keypoint, RANSAC uses the
    mutual NN matches (all NN matches with mutual False).
    """
    T_gt = relative_pose(source, target)
    ps, pt = source.points[kp_source], target.points[kp_target]
    nn, _ = match_descriptors(desc_source, desc_target, mutual=False)
    putative = match_descriptors(desc_source, desc_target, mutual=True)[0] if mutual else nn
    res = ransac(ps[putative[:, 0]], pt[putative[:, 1]], _D["ransac_threshold_voxels"] * voxel, max_iterations, confidence, edge_ratio,
                 seed=[seed, source.index, target.index])  # fmt: skip
    gt = overlap_mask(source.points, target.points, T_gt, _D["overlap_radius_voxels"] * voxel)
    rmse = registration_rmse(source.points[gt] if gt.any() else source.points, res.transform, T_gt)
    return {
        "inlier_ratio": inlier_ratio(ps, pt, nn, T_gt, tau1),
        "matches": len(putative),
        "ransac_inliers": res.num_inliers,
        "rmse": rmse,
        "registered": bool(rmse < rmse_threshold),
        "rotation_error_deg": rotation_error_deg(res.transform[:3, :3], T_gt[:3, :3]),
        "translation_error_m": float(np.linalg.norm(res.transform[:3, 3] - T_gt[:3, 3])),
        "iterations": res.iterations,
        "transform": res.transform.tolist(),
    }


def _summary(per_pair: list[dict], pairs: list[dict], tau2: float) -> dict:
    reg = np.array([p["registered"] for p in per_pair], bool)
    ir = np.array([p["inlier_ratio"] for p in per_pair])
    nonconsec = np.array([not p["consecutive"] for p in pairs], bool)
    return {
        "registration_recall": float(reg.mean()),
        "registration_recall_nonconsecutive": float(reg[nonconsec].mean()) if nonconsec.any() else None,
        "feature_match_recall": float((ir > tau2).mean()),
        "mean_inlier_ratio": float(ir.mean()),
        "registered": int(reg.sum()),
        "mean_matches": float(np.mean([p["matches"] for p in per_pair])),
        "mean_ransac_inliers": float(np.mean([p["ransac_inliers"] for p in per_pair])),
        "median_rotation_error_deg": float(np.median([p["rotation_error_deg"] for p in per_pair if p["registered"]])) if reg.any() else None,
        "median_translation_error_m": float(np.median([p["translation_error_m"] for p in per_pair if p["registered"]])) if reg.any() else None,
    }


def evaluate_registration(
    scan: str | Path | Scan,
    model: str | Path | None = None,
    *,
    baseline_model: str | Path | None = DEFAULT_BASELINE,
    methods: dict[str, Describer] | None = None,
    fpfh: bool = True,
    frames: slice | str | None = None,
    fragment_frames: int = _D["fragment_frames"],
    frame_stride: int = _D["frame_stride"],
    depth_stride: int = _D["depth_stride"],
    max_depth: float | None = _D["max_depth"],
    cloud_voxel: float = _D["cloud_voxel"],
    voxel: float = _D["voxel"],
    max_keypoints: int = _D["max_keypoints"],
    min_overlap: float = _D["min_overlap"],
    mutual: bool = _D["mutual"],
    max_iterations: int = _D["max_iterations"],
    confidence: float = _D["confidence"],
    seed: int = 0,
    patch_axes: str = "fragment",
) -> dict:
    """Registration recall and feature-match recall of several descriptors on the same fragments, pairs and keypoints.

    scan: a scan folder (any layout :func:`lcd.scans.open_scan` reads) or a Scan;
    model: a bundle folder; baseline_model: the untrained bundle (skipped when None or
    the same folder as model); methods: extra describers (name -> describe, see the
    module docstring); fpfh: also run FPFH. Radii and the RANSAC threshold scale with
    voxel (see ``confs``); tau1, tau2 and the 0.2 m RMSE are the benchmark's.
    Returns ``{"scan", "frames", "settings", "fragments": [{"index", "frames",
    "points", "dense_points", "keypoints"}], "pairs": [{"i", "j", "overlap",
    "consecutive", "identity_rmse"}], "candidate_pairs", "methods": {name: {"kind", summary...,
    "per_pair": [evaluate_pair(...)], "seconds"}}, "order", "seconds"}``.
    """
    t0 = time.perf_counter()
    if not 0 < min_overlap <= 1 or max_keypoints < 3:
        raise EvalError(f"need 0 < min_overlap <= 1 and max_keypoints >= 3, got {min_overlap} and {max_keypoints}")
    frames = parse_frames(frames) if isinstance(frames, str) else frames
    scan_obj = scan if isinstance(scan, Scan) else open_scan(scan)

    todo: dict[str, tuple[str, Describer]] = {}
    if model is not None:
        d = lcd_describer(model, seed=seed, axes=patch_axes)
        todo[d.bundle.name] = ("model", d)
        if baseline_model is not None and Path(baseline_model).resolve() != Path(model).resolve():
            b = lcd_describer(baseline_model, seed=seed, axes=patch_axes)
            todo[f"{b.bundle.name} (untrained baseline)" if b.bundle.name in todo else b.bundle.name] = ("baseline", b)
    if fpfh:
        todo["fpfh"] = ("hand-crafted", fpfh_describer(voxel))
    for name, fn in (methods or {}).items():
        todo[name] = ("custom", fn)
    if not todo:
        raise EvalError("nothing to evaluate: give a model, fpfh=True or methods")

    fragments = make_fragments(scan_obj, frames, fragment_frames, frame_stride, depth_stride, max_depth, cloud_voxel, voxel)
    if len(fragments) < 2:
        n = len(np.arange(len(scan_obj))[frames]) if frames is not None else len(scan_obj)
        raise EvalError(f"need at least 2 fragments of {fragment_frames} frames, got {len(fragments)} from {n} frames in the range")
    t_fuse = time.perf_counter() - t0
    pairs, candidates = fragment_pairs(fragments, min_overlap, _D["overlap_radius_voxels"] * voxel)
    if not pairs:
        raise EvalError(f"no fragment pair of the {len(fragments)} fragments overlaps by >= {min_overlap:.0%}")
    keypoints = [select_keypoints(f, max_keypoints, np.random.default_rng([seed, f.index])) for f in fragments]
    for f, kp in zip(fragments, keypoints):
        if len(kp) < 3:
            raise EvalError(f"fragment {f.index} has {len(kp)} usable keypoints (its cloud is too sparse for 3D patches)")
    t_prep = time.perf_counter() - t0

    results = {}
    for name, (kind, describe) in todo.items():
        t = time.perf_counter()
        desc = []
        for f, kp in zip(fragments, keypoints):
            z = np.asarray(describe(f, kp))
            if z.ndim != 2 or len(z) != len(kp):
                raise EvalError(f"method {name} returned descriptors of shape {z.shape} for {len(kp)} keypoints")
            desc.append(z)
        t_desc = time.perf_counter() - t
        per_pair = []
        for p in pairs:
            i, j = p["i"], p["j"]
            r = evaluate_pair(fragments[i], fragments[j], keypoints[i], keypoints[j], desc[i], desc[j], voxel=voxel, seed=seed,
                              mutual=mutual, max_iterations=max_iterations, confidence=confidence)  # fmt: skip
            per_pair.append({"i": i, "j": j, **r})
        results[name] = {"kind": kind, **_summary(per_pair, pairs, _D["tau2"]), "descriptor_dim": int(desc[0].shape[1]), "per_pair": per_pair,
                         "seconds": {"describe": t_desc, "register": time.perf_counter() - t - t_desc}}  # fmt: skip
        if hasattr(describe, "bundle"):
            results[name]["model"] = str(describe.bundle.root)
    return {
        "scan": str(scan_obj.root),
        "frames": frames_str(frames),
        "settings": {"fragment_frames": fragment_frames, "frame_stride": frame_stride, "depth_stride": depth_stride, "max_depth": max_depth,
                     "cloud_voxel": cloud_voxel, "voxel": voxel, "max_keypoints": max_keypoints, "min_overlap": min_overlap,
                     "overlap_radius": _D["overlap_radius_voxels"] * voxel, "ransac_threshold": _D["ransac_threshold_voxels"] * voxel,
                     "max_iterations": max_iterations, "confidence": confidence, "mutual": mutual, "seed": seed, "patch_axes": patch_axes,
                     "rmse_threshold": _D["rmse_threshold"], "tau1": _D["tau1"], "tau2": _D["tau2"]},  # fmt: skip
        "fragments": [{"index": f.index, "frames": [f.frames[0], f.frames[-1]], "fused_frames": len(f.frames), "points": len(f.points),
                       "dense_points": len(f.cloud), "keypoints": len(kp)} for f, kp in zip(fragments, keypoints)],  # fmt: skip
        "pairs": pairs,
        "candidate_pairs": candidates,
        "methods": results,
        "order": list(results),
        "seconds": {"fuse": t_fuse, "pairs_and_keypoints": t_prep - t_fuse, "total": time.perf_counter() - t0},
    }


def table(result: dict) -> str:
    """The printed table of :func:`evaluate_registration`'s result."""
    header = ["method", "RR", "RR non-consec.", "FMR", "inlier ratio", "matches/pair", "RANSAC inliers", "rot err (deg)", "trans err (m)", "describe s", "register s"]
    rows = []
    for name in result["order"]:
        m = result["methods"][name]
        rows.append([name, m["registration_recall"], m["registration_recall_nonconsecutive"], m["feature_match_recall"], m["mean_inlier_ratio"],
                     f"{m['mean_matches']:.0f}", f"{m['mean_ransac_inliers']:.0f}", m["median_rotation_error_deg"], m["median_translation_error_m"],
                     f"{m['seconds']['describe']:.1f}", f"{m['seconds']['register']:.1f}"])  # fmt: skip
    s = result["settings"]
    kp = np.mean([f["keypoints"] for f in result["fragments"]])
    ident = sum(p["identity_rmse"] < s["rmse_threshold"] for p in result["pairs"])
    note = (
        f"{len(result['fragments'])} fragments of {s['fragment_frames']} frames (every {s['frame_stride']}th fused), "
        f"{len(result['pairs'])} of {result['candidate_pairs']} pairs overlap >= {s['min_overlap']:.0%} (the identity registers {ident}); {kp:.0f} keypoints/fragment "
        f"({s['voxel']:g} m voxels)\nRR: RANSAC ({'mutual ' if s['mutual'] else ''}NN matches, {s['ransac_threshold']:g} m) registers the pair "
        f"(RMSE of ground-truth correspondences < {s['rmse_threshold']:g} m); FMR: inlier ratio of NN matches at {s['tau1']:g} m > {s['tau2']:g}; "
        "errors: medians over registered pairs"
    )
    return format_table(header, rows) + "\n" + note


def plot_registration(result: dict, path: str | Path) -> Path:
    """PNG: registration and feature-match recall per method, and each pair's inlier ratio against its overlap."""
    plt = pyplot()
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4.5))
    names = result["order"]
    x = np.arange(len(names))
    for k, (key, label) in enumerate((("registration_recall", "registration recall"), ("feature_match_recall", "feature-match recall"))):
        vals = [result["methods"][n][key] for n in names]
        bars = ax0.bar(x + (k - 0.5) * 0.38, vals, 0.38, label=label, color=f"C{k}")
        ax0.bar_label(bars, fmt="%.2f", fontsize=8)
    ax0.set(xticks=x, ylim=(0, 1.1), ylabel="fraction of pairs", title=f"{len(result['pairs'])} fragment pairs with >= {result['settings']['min_overlap']:.0%} overlap")
    ax0.set_xticklabels(names, rotation=15, fontsize=8)
    ax0.legend(fontsize=8)
    ax0.grid(alpha=0.3, axis="y")
    overlap = [p["overlap"] for p in result["pairs"]]
    for k, n in enumerate(names):
        ir = [p["inlier_ratio"] for p in result["methods"][n]["per_pair"]]
        reg = np.array([p["registered"] for p in result["methods"][n]["per_pair"]], bool)
        ax1.scatter(np.array(overlap)[reg], np.array(ir)[reg], color=f"C{k % 10}", marker="o", s=22, label=f"{n} (registered)")
        ax1.scatter(np.array(overlap)[~reg], np.array(ir)[~reg], color=f"C{k % 10}", marker="x", s=22, label=f"{n} (failed)")
    ax1.axhline(result["settings"]["tau2"], color="k", ls="--", lw=1, label=f"tau2 = {result['settings']['tau2']:g}")
    ax1.set(xlabel="overlap", ylabel=f"inlier ratio of NN matches (tau1 = {result['settings']['tau1']:g} m)", title="per pair", ylim=(0, None))
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=7, loc="upper left")
    return save_figure(fig, path)


def plot_recall_curve(result: dict, path: str | Path) -> Path:
    """PNG: registration recall against the RMSE threshold (the share of pairs whose ground-truth correspondences land
    within it after the estimated motion), one line per method; the benchmark's threshold dotted."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    limit = result["settings"]["rmse_threshold"]
    taus = np.linspace(0.0, 2.5 * limit, 101)
    for k, n in enumerate(result["order"]):
        rmse = np.array([p["rmse"] for p in result["methods"][n]["per_pair"]], np.float64)
        ax.plot(taus, [(rmse < t).mean() for t in taus], color=f"C{k % 10}", label=f"{n} ({result['methods'][n]['registration_recall']:.2f} at {limit:g} m)")
    ax.axvline(limit, color="0.5", ls=":", lw=1)
    ax.set(xlabel="RMSE threshold (m)", ylabel="registration recall", xlim=(0, taus[-1]), ylim=(0, 1.02),
           title=f"{len(result['pairs'])} fragment pairs: recall against the threshold")  # fmt: skip
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return save_figure(fig, path)


def plot_errors(result: dict, path: str | Path) -> Path:
    """PNG: CDFs of every pair's rotation and translation error after RANSAC (registered or not), one line per method."""
    rows = {n: [{"translation_m": p["translation_error_m"], "rotation_deg": p["rotation_error_deg"]} for p in result["methods"][n]["per_pair"]]
            for n in result["order"]}  # fmt: skip
    return plot_error_cdf(rows, path, (result["settings"]["rmse_threshold"], 5.0), f"registration errors: {len(result['pairs'])} pairs", unit="pairs")


def main(args: argparse.Namespace) -> dict:
    """``lcd eval registration``: evaluate, print the table, write registration.json and its plots (registration.png;
    registration-recall.png: recall against the RMSE threshold; registration-errors.png: the pairs' error CDFs)."""
    baseline = None if args.baseline_model in (None, "", "none") else args.baseline_model
    result = evaluate_registration(
        args.scan, args.model, baseline_model=baseline, frames=args.frames, fragment_frames=args.fragment_frames,
        frame_stride=args.frame_stride, depth_stride=args.depth_stride, voxel=args.voxel, max_keypoints=args.max_keypoints,
        min_overlap=args.min_overlap, mutual=args.mutual, max_iterations=args.max_iterations, seed=args.seed, patch_axes=args.patch_axes,
    )  # fmt: skip
    out = Path(args.out)
    result["files"] = {"json": str(out / "registration.json"), "plot": str(out / "registration.png")}
    write_json(out / "registration.json", result)
    json_path = out / "registration.json"
    write_plots({out / "registration.png": lambda p: plot_registration(result, p), plot_path(json_path, "recall"): lambda p: plot_recall_curve(result, p),
                 plot_path(json_path, "errors"): lambda p: plot_errors(result, p)})  # fmt: skip
    print(table(result))
    print(f"{len(result['fragments'])} fragments of {args.scan} in {result['seconds']['total']:.1f} s; wrote {out / 'registration.json'} and {out / 'registration.png'}")
    return result
