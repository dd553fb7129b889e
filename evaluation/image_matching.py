"""``lcd eval image-matching``: LCD 2D descriptors vs SIFT vs ORB on the same keypoints of frame pairs.

Pipeline, per frame: OpenCV SIFT keypoints (the one detector for every descriptor) ->
keep those with valid depth whose LCD patch box (the 0.3 m cube's footprint at that
depth, :func:`lcd.patches.image_boxes`) and ORB patch fit the image -> each method's
descriptors of those keypoints. Per frame pair (a, b) at a frame gap of 10, 20, 30:
mutual nearest-neighbour matches (:func:`lcd.matching.match_descriptors`); a match
(i, j) is correct when keypoint i of frame a, lifted with its depth and the poses,
reprojects within 3 px of keypoint j in frame b. Precision = correct / matches,
summed over the pairs of a gap.

Descriptors: ``lcd`` (the model's patch encoder on 64x64 patches of the depth
footprint), ``sift`` (SIFT compute on the keypoints) and ``orb`` (ORB compute on the
same keypoints, at full resolution with octave 0 and ORB's 31 px patch; its 256 bits
are unpacked to 0/1 floats, whose squared L2 distance is the Hamming distance, so the
same matcher serves every method). A method is any callable
``describe(frame, keypoints) -> (K, D) float32``, so tests can plug in others.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from lcd.geometry import backproject_pixels, project, rigid_inverse, transform
from lcd.matching import match_descriptors
from lcd.patches import image_boxes, image_patches
from lcd.scans import Frame, open_scan
from lcd.scans import parse_frames
from lcd.evaluation.common import EvalError, load_encoders, format_table, frames_str, pyplot, save_figure, write_json, write_plots

confs = {
    "default": {
        "gaps": (10, 20, 30),
        "pairs_per_gap": 10,
        "max_keypoints": 1000,  # SIFT nfeatures: the strongest responses
        "max_depth": 4.0,  # metres; farther Kinect depth is too noisy to lift (as in the dataset builder)
        "threshold_px": 3.0,
        # also reported: 7-Scenes' depth is not registered to its colour, which puts correct matches ~3-4 px off
        "extra_thresholds_px": (5.0, 10.0),
        "orb_border": 32,  # ORB drops keypoints within 31 px of the border; keep every method on one set
    },
}


@dataclass
class Keypoints:
    """Keypoints of one frame: uv (K, 2) float64 pixels, depth (K,) float32 metres (> 0), cv (K,) cv2.KeyPoint."""

    uv: np.ndarray
    depth: np.ndarray
    cv: list

    def __len__(self) -> int:
        return len(self.uv)


Describer = Callable[[Frame, Keypoints], np.ndarray]


def detect_keypoints(frame: Frame, max_keypoints: int = 1000, max_depth: float = 4.0, border: int = 32, radius: float = 0.15) -> Keypoints:
    """SIFT keypoints of a frame that every descriptor can describe (valid depth, LCD box and ORB patch inside)."""
    gray = cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY)
    kps = cv2.SIFT_create(nfeatures=max_keypoints).detect(gray, None)
    intr = frame.intrinsics
    if not kps:
        return Keypoints(np.zeros((0, 2)), np.zeros(0, np.float32), [])
    uv = np.array([k.pt for k in kps], np.float64)
    r = np.floor(uv + 0.5).astype(np.int64)
    z = frame.depth[np.clip(r[:, 1], 0, intr.height - 1), np.clip(r[:, 0], 0, intr.width - 1)].astype(np.float32)
    ok = (z > 0) & (z <= max_depth)
    ok &= (uv[:, 0] >= border) & (uv[:, 0] < intr.width - border) & (uv[:, 1] >= border) & (uv[:, 1] < intr.height - border)
    _, box_ok = image_boxes(uv, (intr.height, intr.width), np.where(ok, z, 1.0), intr, radius=radius)
    keep = np.flatnonzero(ok & box_ok)
    return Keypoints(uv[keep], z[keep], [kps[i] for i in keep])


def sift_describer() -> Describer:
    sift = cv2.SIFT_create()

    def describe(frame: Frame, kps: Keypoints) -> np.ndarray:
        if not len(kps):
            return np.zeros((0, 128), np.float32)
        gray = cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY)
        out, desc = sift.compute(gray, list(kps.cv))
        if desc is None or len(out) != len(kps):
            raise EvalError(f"SIFT described {0 if desc is None else len(out)} of {len(kps)} keypoints")
        return desc.astype(np.float32)

    return describe


def orb_describer() -> Describer:
    orb = cv2.ORB_create()

    def describe(frame: Frame, kps: Keypoints) -> np.ndarray:
        if not len(kps):
            return np.zeros((0, 256), np.float32)
        gray = cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY)
        # SIFT packs its octave and layer into .octave; ORB reads it as its own pyramid level, so reset it.
        mine = [cv2.KeyPoint(k.pt[0], k.pt[1], 31.0, k.angle, k.response, 0, i) for i, k in enumerate(kps.cv)]
        out, desc = orb.compute(gray, mine)
        if desc is None or len(out) != len(kps) or [k.class_id for k in out] != list(range(len(kps))):
            raise EvalError(f"ORB described {0 if desc is None else len(out)} of {len(kps)} keypoints (border too small?)")
        return np.unpackbits(desc, axis=1).astype(np.float32)

    return describe


def lcd_describer(model: str | Path, batch: int = 64, threads: int | None = None) -> Describer:
    """The model's patch encoder on 64x64 patches of each keypoint's depth footprint."""
    enc = load_encoders(model, batch=batch, threads=threads)

    def describe(frame: Frame, kps: Keypoints) -> np.ndarray:
        if not len(kps):
            return np.zeros((0, enc.bundle.descriptor_dim), np.float32)
        patches, valid = image_patches(frame.color, kps.uv, kps.depth, frame.intrinsics, radius=enc.bundle.radius, out_size=enc.bundle.patch_size)
        if not valid.all():
            raise EvalError(f"{int((~valid).sum())} of {len(kps)} keypoints have no valid LCD patch")
        return enc.patches(patches)

    describe.bundle = enc.bundle
    return describe


def reproject(frame_a: Frame, frame_b: Frame, kps_a: Keypoints) -> np.ndarray:
    """Keypoints of frame a lifted with their depth and moved into frame b: (K, 2) pixels (NaN behind b)."""
    cam_a = backproject_pixels(kps_a.uv, kps_a.depth, frame_a.intrinsics)
    uv, _ = project(transform(rigid_inverse(frame_b.pose) @ frame_a.pose, cam_a), frame_b.intrinsics)
    return uv


def match_precision(uv_ab: np.ndarray, uv_b: np.ndarray, matches: np.ndarray, threshold_px: float = 3.0) -> tuple[int, int]:
    """(correct, total) of matches (L, 2) [i, j]: correct when |uv_ab[i] - uv_b[j]| < threshold_px.

    uv_ab: (Ka, 2) frame a's keypoints reprojected into b (NaN counts as wrong); uv_b: (Kb, 2).
    """
    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    if not len(matches):
        return 0, 0
    with np.errstate(invalid="ignore"):
        err = np.linalg.norm(uv_ab[matches[:, 0]] - uv_b[matches[:, 1]], axis=1)
        return int((err < threshold_px).sum()), len(matches)


def ground_truth_matches(uv_ab: np.ndarray, uv_b: np.ndarray, threshold_px: float = 3.0) -> np.ndarray:
    """The matches a perfect matcher could make: each keypoint of a with its nearest keypoint of b within the threshold.

    uv_ab: (Ka, 2) reprojected keypoints of a; uv_b: (Kb, 2). Returns (L, 2) int64 [i, j].
    """
    if not len(uv_ab) or not len(uv_b):
        return np.zeros((0, 2), np.int64)
    with np.errstate(invalid="ignore"):
        d = np.linalg.norm(uv_ab[:, None] - uv_b[None], axis=2)
    d = np.where(np.isfinite(d), d, np.inf)
    j = d.argmin(1)
    i = np.flatnonzero(d[np.arange(len(d)), j] < threshold_px)
    return np.stack([i, j[i]], axis=1).astype(np.int64)


def frame_pairs(valid: np.ndarray, frames: slice | None, gaps, pairs_per_gap: int) -> dict[int, list[tuple[int, int]]]:
    """Frame pairs (a, a + gap), both in the range with finite poses, ``pairs_per_gap`` evenly spaced starts per gap."""
    if pairs_per_gap < 1 or any(int(g) < 1 for g in gaps) or not len(gaps):
        raise EvalError(f"need gaps >= 1 and pairs_per_gap >= 1, got gaps={list(gaps)} and pairs_per_gap={pairs_per_gap}")
    idx = np.arange(len(valid))
    allowed = idx[frames] if frames is not None else idx
    allowed = set(int(i) for i in allowed[valid[allowed]])
    out = {}
    for g in gaps:
        starts = [a for a in sorted(allowed) if a + g in allowed]
        if not starts:
            raise EvalError(f"no frame pair {g} frames apart in the range (usable frames: {len(allowed)})")
        pick = np.unique(np.linspace(0, len(starts) - 1, min(pairs_per_gap, len(starts))).round().astype(int))
        out[int(g)] = [(starts[k], starts[k] + int(g)) for k in pick]
    return out


def evaluate_image_matching(
    scan: str | Path,
    model: str | Path | None = None,
    *,
    methods: dict[str, Describer] | None = None,
    match_options: dict[str, dict] | None = None,
    frames: slice | str | None = None,
    gaps=confs["default"]["gaps"],
    pairs_per_gap: int = confs["default"]["pairs_per_gap"],
    max_keypoints: int = confs["default"]["max_keypoints"],
    threshold_px: float = confs["default"]["threshold_px"],
    extra_thresholds_px=confs["default"]["extra_thresholds_px"],
    max_depth: float = confs["default"]["max_depth"],
) -> dict:
    """Precision of mutual nearest-neighbour matches per frame gap and method.

    scan: a scan folder; model: a bundle folder for the ``lcd`` method (with ``sift`` and
    ``orb``); methods: extra or replacing describers (name -> describe(frame, keypoints));
    match_options: name -> extra keyword arguments of
    :func:`lcd.matching.match_descriptors` for that method (``ratio``, ``max_distance``).
    Returns ``{"scan", "frames", "gaps": {gap: {"pairs": [[a, b], ...], "keypoints",
    "gt_matches", "methods": {name: {"precision", "precision_at": {px: precision},
    "matches", "correct", "per_pair"}}}}, "order", "threshold_px", "thresholds_px",
    "seconds"}``. "precision" and "correct" use threshold_px; "precision_at" adds
    extra_thresholds_px. "gt_matches" is the mean number of keypoints of a with a
    keypoint of b within threshold_px (what a perfect matcher could find).
    """
    t0 = time.perf_counter()
    thresholds = [float(threshold_px)] + [float(t) for t in extra_thresholds_px if float(t) != float(threshold_px)]
    if max_keypoints < 1 or not min(thresholds) > 0:
        raise EvalError(f"need max_keypoints >= 1 and thresholds > 0 px, got {max_keypoints} and {thresholds}")
    frames = parse_frames(frames) if isinstance(frames, str) else frames
    scan_obj = open_scan(scan)
    todo: dict[str, Describer] = {}
    if model is not None:
        d = lcd_describer(model)
        todo[d.bundle.name] = d
        todo["sift"], todo["orb"] = sift_describer(), orb_describer()
    todo.update(methods or {})
    if not todo:
        raise EvalError("nothing to evaluate: give a model or methods")
    pairs = frame_pairs(scan_obj.valid, frames, gaps, pairs_per_gap)

    cache: dict[int, tuple[Frame, Keypoints, dict[str, np.ndarray]]] = {}
    seconds = {name: 0.0 for name in todo}

    def described(i: int):
        if i not in cache:
            frame = scan_obj.frame(i)
            kps = detect_keypoints(frame, max_keypoints, max_depth)
            desc = {}
            for name, fn in todo.items():
                t = time.perf_counter()
                desc[name] = fn(frame, kps)
                seconds[name] += time.perf_counter() - t
                if desc[name].shape[0] != len(kps):
                    raise EvalError(f"method {name} returned {desc[name].shape[0]} descriptors for {len(kps)} keypoints")
            cache[i] = (frame, kps, desc)
        return cache[i]

    out_gaps = {}
    for g, plist in pairs.items():
        per = {name: [] for name in todo}
        n_kp, n_gt = [], []
        for a, b in plist:
            fa, ka, da = described(a)
            fb, kb, db = described(b)
            uv_ab = reproject(fa, fb, ka)
            n_kp.append((len(ka) + len(kb)) / 2)
            n_gt.append(len(ground_truth_matches(uv_ab, kb.uv, threshold_px)))
            for name in todo:
                m, _ = match_descriptors(da[name], db[name], mutual=True, **(match_options or {}).get(name, {}))
                counts = [match_precision(uv_ab, kb.uv, m, t) for t in thresholds]
                per[name].append(([c for c, _ in counts], len(m)))
        res = {}
        for name, rows in per.items():
            total = sum(t for _, t in rows)
            correct = [sum(c[k] for c, _ in rows) for k in range(len(thresholds))]
            res[name] = {
                "precision": correct[0] / total if total else None,
                "precision_at": {f"{t:g}": (c / total if total else None) for t, c in zip(thresholds, correct)},
                "matches": total / len(rows),
                "correct": correct[0] / len(rows),
                "per_pair": [{"correct": c[0], "correct_at": dict(zip((f"{t:g}" for t in thresholds), c)), "matches": t} for c, t in rows],
            }
        out_gaps[str(g)] = {"pairs": [list(p) for p in plist], "keypoints": float(np.mean(n_kp)), "gt_matches": float(np.mean(n_gt)), "methods": res}
    return {
        "scan": str(scan),
        "frames": frames_str(frames),
        "threshold_px": threshold_px,
        "thresholds_px": thresholds,
        "max_keypoints": max_keypoints,
        "gaps": out_gaps,
        "order": list(todo),
        "models": {name: str(fn.bundle.root) for name, fn in todo.items() if hasattr(fn, "bundle")},
        "seconds": {"describe": seconds, "frames": len(cache), "total": time.perf_counter() - t0},
    }


def table(result: dict) -> str:
    """The printed table of :func:`evaluate_image_matching`'s result: one row per gap and method."""
    rows = []
    for g, r in result["gaps"].items():
        for name in result["order"]:
            m = r["methods"][name]
            prec = [m["precision_at"][f"{t:g}"] for t in result["thresholds_px"]]
            rows.append([g, name, *prec, f"{m['matches']:.1f}", f"{m['correct']:.1f}", len(r["pairs"]), f"{r['keypoints']:.0f}", f"{r['gt_matches']:.1f}"])
    header = ["gap", "method", *(f"prec@{t:g}px" for t in result["thresholds_px"]), "matches/pair", f"correct@{result['threshold_px']:g}px/pair"]
    header += ["pairs", "keypoints", "gt-matchable"]
    note = "mutual NN matches; correct = keypoint lifted with depth + poses reprojects within the threshold; gt-matchable at the first threshold"
    return format_table(header, rows) + "\n" + note


def plot_precision(result: dict, path: str | Path) -> Path:
    """PNG: precision against frame gap, one line per method."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.5, 4.5))
    gaps = list(result["gaps"])
    styles = ["-", "--", ":", "-."]
    for k, name in enumerate(result["order"]):
        colour = f"C{k % 10}"
        for n, t in enumerate(result["thresholds_px"]):
            ys = [result["gaps"][g]["methods"][name]["precision_at"][f"{t:g}"] for g in gaps]
            ax.plot([int(g) for g in gaps], [np.nan if y is None else y for y in ys], styles[n % 4], color=colour, marker="o" if n == 0 else None,
                    label=f"{name} @{t:g} px")  # fmt: skip
    ax.set(xlabel="frame gap", ylabel="match precision", ylim=(0, 1.02), xticks=[int(g) for g in gaps], title="mutual NN matches: precision at reprojection thresholds")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))  # outside: the lines fill the axes
    return save_figure(fig, path)


def main(args: argparse.Namespace) -> dict:
    """``lcd eval image-matching``: evaluate, print the table, write image_matching.json and image_matching.png."""
    result = evaluate_image_matching(
        args.scan, args.model, frames=args.frames, gaps=tuple(args.gaps), pairs_per_gap=args.pairs_per_gap,
        max_keypoints=args.max_keypoints, threshold_px=args.threshold, extra_thresholds_px=tuple(args.extra_thresholds),
    )  # fmt: skip
    out = Path(args.out)
    result["files"] = {"json": str(out / "image_matching.json"), "plot": str(out / "image_matching.png")}
    write_json(out / "image_matching.json", result)
    write_plots({out / "image_matching.png": lambda p: plot_precision(result, p)})
    print(table(result))
    print(f"{result['seconds']['frames']} frames of {args.scan} in {result['seconds']['total']:.1f} s; wrote {out / 'image_matching.json'} and {out / 'image_matching.png'}")
    return result
