"""``lcd eval matching``: cross-domain 2D-3D patch matching on correspondences built as in training.

Pipeline: scan -> :func:`lcd.pairs.sample_pairs` (``pairs`` 2D-3D correspondences, the
training sampler and its seed; cross-view pairs whose 3D patches are cut in the model's
``point_axes``) -> each method's 2D and 3D descriptors -> metrics of :mod:`lcd.metrics`:

- top-1 accuracy 2D -> 3D and 3D -> 2D inside random pools of 256 and 1024 pairs
  (``pools`` pools per size, seeded, averaged; chance is 1 / pool size);
- FPR95 over all pairs: the distance threshold that accepts 95% of the N positive
  pairs, and the fraction of the N (N - 1) negative pairs it accepts;
- per pool size, the precision-recall curve of the 2D -> 3D nearest-neighbour matches
  of all its pools, thresholding the match distance, and its average precision (AP).

Methods: the model, the untrained network of the same architecture (baseline) and a
hand-crafted colour-histogram descriptor. A method is any callable
``describe(images (N, 64, 64, 3), points (N, 1024, 6)) -> (z_2d (N, D), z_3d (N, D))``,
so tests can plug in perfect and random descriptors.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Callable

import h5py
import numpy as np

from lcd.metrics import fpr95, pooled_top1, precision_recall
from lcd.evaluation.common import DEFAULT_BASELINE, EvalError, format_table, pyplot, save_figure, subsample_curve, write_json, write_plots
from lcd.pairs import BuildConf, confs as pair_confs, sample_pairs
from lcd.runtime import Model
from lcd.scans import frames_str, parse_frames

Describer = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]

confs = {
    # The setting: pools of 256 and 1024 pairs, 10 seeded pools each.
    "default": {"pairs": 2048, "pool_sizes": (256, 1024), "pools": 10, "histogram_bins": 4},
}


def load_correspondences(h5_path: str | Path) -> dict[str, np.ndarray]:
    """Read ``images`` (N, 64, 64, 3), ``points`` (N, 1024, 6), ``frame_i``, ``frame_j`` (N,) and ``world_point`` (N, 3)."""
    with h5py.File(h5_path, "r") as h5:
        missing = [k for k in ("images", "points") if k not in h5]
        if missing:
            raise EvalError(f"{h5_path} lacks the datasets {missing}")
        return {k: h5[k][:] for k in ("images", "points", "frame_i", "frame_j", "world_point") if k in h5}


def build_correspondences(
    scan: str | Path, pairs: int, seed: int = 0, frames: slice | str | None = None, conf: BuildConf | str = "default", workers: int | None = None,
    axes: str | None = None, min_distance: float | None = None, pairing: str | None = None, fuse_frames: int | None = None,
) -> dict[str, np.ndarray]:  # fmt: skip
    """Sample ``pairs`` correspondences from one scan exactly as ``lcd dataset build`` does (see :func:`load_correspondences`).

    axes / min_distance / pairing: replace the conf's 3D patch axes, camera baseline and
    pairing ("cross-view": the 2D patch from another frame; "same-frame": from the 3D patch's own);
    fuse_frames: 3D patches fused over this many neighbouring frames on each side (as maps hold them).
    """
    conf = pair_confs[conf] if isinstance(conf, str) else conf
    changes = {k: v for k, v in (("axes", axes), ("min_distance", min_distance), ("pairing", pairing), ("fuse_frames", fuse_frames)) if v is not None}
    data = sample_pairs([scan], pairs, seed=seed, conf=dataclasses.replace(conf, **changes), frames=frames, workers=workers)
    return {k: data[k] for k in ("images", "points", "frame_i", "frame_j", "world_point")}


def colour_histograms(rgb: np.ndarray, bins: int = 4) -> np.ndarray:
    """Joint RGB histograms, L2-normalised: rgb (N, P, 3) in [0, 1] -> (N, bins**3) float32."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise EvalError(f"rgb must have shape (N, P, 3), got {rgb.shape}")
    q = np.clip((rgb * bins).astype(np.int64), 0, bins - 1)
    code = (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]
    hist = np.zeros((len(rgb), bins**3), np.float64)
    np.add.at(hist, (np.repeat(np.arange(len(rgb)), rgb.shape[1]), code.ravel()), 1.0)
    hist /= np.maximum(np.linalg.norm(hist, axis=1, keepdims=True), 1e-12)
    return hist.astype(np.float32)


def histogram_describer(bins: int = 4) -> Describer:
    """The hand-crafted baseline: colour histogram of the 2D patch's pixels vs of the 3D patch's point colours."""

    def describe(images: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return colour_histograms(images.reshape(len(images), -1, 3), bins), colour_histograms(points[:, :, 3:6], bins)

    return describe


def centred(describe: Describer) -> Describer:
    """``describe`` with each domain's descriptors centred on that domain's mean over the pairs described, renormalised.

    A test-time adaptation that needs no labels: in a new room the 2D and the 3D descriptors may each sit off the
    shared space by a room-wide offset (a colour cast, a sensor's depth noise); this removes both offsets.
    """

    def describe_centred(images: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = []
        for z in describe(images, points):
            z = z - z.mean(axis=0)
            out.append((z / np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)).astype(np.float32))
        return out[0], out[1]

    return describe_centred


def onnx_describer(model: str | Path, batch: int = 64, threads: int | None = None) -> Describer:
    """A bundle's patch and point encoders (:class:`lcd.runtime.Model`)."""
    enc = Model(model, graphs=("patch_encoder", "point_encoder"), threads=threads, chunk_sizes={"patch_encoder": batch, "point_encoder": batch})

    def describe(images: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return enc.encode("patch_encoder", images), enc.encode("point_encoder", points)

    describe.bundle = enc.bundle
    return describe


def score_descriptors(z_2d: np.ndarray, z_3d: np.ndarray, pool_sizes=(256, 1024), pools: int = 10, seed: int = 0) -> dict:
    """All metrics of one method: z_2d, z_3d (N, D), row i of each the same patch.

    Returns ``{"top1_2d3d": {pool: acc}, "top1_3d2d": {...}, "top1_std": {...}, "fpr95",
    "ap": {pool: ap}, "pr": {pool: {"recall": [...], "precision": [...]}}}``; pool sizes
    above N are skipped (their entries are None).
    """
    z_2d, z_3d = np.asarray(z_2d), np.asarray(z_3d)
    if z_2d.ndim != 2 or z_2d.shape != z_3d.shape:
        raise EvalError(f"z_2d and z_3d must both be (N, D), got {z_2d.shape} and {z_3d.shape}")
    out: dict = {key: {} for key in ("top1_2d3d", "top1_3d2d", "top1_std", "ap", "pr")}
    for p in pool_sizes:
        if p > len(z_2d):
            for key in ("top1_2d3d", "top1_3d2d", "top1_std", "ap", "pr"):
                out[key][str(p)] = None
            continue
        r = pooled_top1(z_2d, z_3d, p, pools, seed)
        out["top1_2d3d"][str(p)], out["top1_3d2d"][str(p)] = r["2d3d"], r["3d2d"]
        out["top1_std"][str(p)] = {"2d3d": r["2d3d_std"], "3d2d": r["3d2d_std"]}
        recall, precision, ap = precision_recall(*r["nn"])
        rec, prec = subsample_curve(recall, precision)
        out["ap"][str(p)], out["pr"][str(p)] = ap, {"recall": rec, "precision": prec}
    out["fpr95"] = fpr95(z_2d, z_3d)
    return out


def evaluate_matching(
    scan: str | Path | None = None,
    model: str | Path | None = None,
    *,
    baseline_model: str | Path | None = DEFAULT_BASELINE,
    methods: dict[str, Describer] | None = None,
    data: dict[str, np.ndarray] | None = None,
    pairs: int = confs["default"]["pairs"],
    frames: slice | str | None = None,
    seed: int = 0,
    pool_sizes=confs["default"]["pool_sizes"],
    pools: int = confs["default"]["pools"],
    histogram_bins: int = confs["default"]["histogram_bins"],
    workers: int | None = None,
    min_distance: float | None = None,
    pairing: str | None = None,
    fuse_frames: int | None = None,
    centre: bool = False,
) -> dict:
    """Cross-domain matching scores of several descriptors on the same correspondences.

    scan: a scan folder (any layout :func:`lcd.scans.open_scan` reads), sampled with
    ``pairs``/``seed``/``frames``; or ``data`` (``images`` (N, 64, 64, 3), ``points``
    (N, 1024, 6)) given directly. model: a bundle folder; baseline_model: the untrained
    bundle (skipped when None or the same folder as model). methods: extra or replacing
    describers (name -> describe, see the module docstring); with methods given and
    model None only those run. centre: also the model's descriptors :func:`centred` per domain.
    Returns ``{"scan", "frames", "pairs", "seed", "pools", "pool_sizes", "methods":
    {name: score_descriptors(...) + {"kind", "seconds"}}, "order": [names], "seconds"}``.
    """
    t0 = time.perf_counter()
    if pools < 1 or not pool_sizes or min(pool_sizes) < 2:
        raise EvalError(f"need pools >= 1 and pool sizes >= 2, got pools={pools} and pool_sizes={list(pool_sizes)}")
    sampled = data is None
    if sampled:
        if scan is None:
            raise EvalError("evaluate_matching needs a scan folder or data")
        frames = parse_frames(frames) if isinstance(frames, str) else frames
        from lcd.bundle import load_bundle

        axes = load_bundle(model, verify=False).point_axes if model is not None else None
        data = build_correspondences(scan, pairs, seed=seed, frames=frames, workers=workers, axes=axes, min_distance=min_distance, pairing=pairing,
                                     fuse_frames=fuse_frames)  # fmt: skip
    images, points = data["images"], data["points"]
    if len(images) != len(points) or len(images) < 2:
        raise EvalError(f"need at least 2 correspondences with as many images as points, got {len(images)} and {len(points)}")
    t_build = time.perf_counter() - t0

    todo: dict[str, tuple[str, Describer]] = {}
    if model is not None:
        d = onnx_describer(model)
        todo[d.bundle.name] = ("model", d)
        if centre:
            todo[f"{d.bundle.name}, centred per domain"] = ("model", centred(d))
        if baseline_model is not None and Path(baseline_model).resolve() != Path(model).resolve():
            b = onnx_describer(baseline_model)
            todo[f"{b.bundle.name} (untrained baseline)" if b.bundle.name in todo else b.bundle.name] = ("baseline", b)
        todo[f"colour-histogram-{histogram_bins ** 3}"] = ("hand-crafted", histogram_describer(histogram_bins))
    for name, fn in (methods or {}).items():
        todo[name] = ("custom", fn)
    if not todo:
        raise EvalError("nothing to evaluate: give a model or methods")

    results = {}
    for name, (kind, describe) in todo.items():
        t = time.perf_counter()
        z_2d, z_3d = describe(images, points)
        results[name] = {"kind": kind, **score_descriptors(z_2d, z_3d, pool_sizes, pools, seed), "seconds": time.perf_counter() - t}
        if hasattr(describe, "bundle"):
            results[name]["model"] = str(describe.bundle.root)
    used_pairing = (pairing or pair_confs["default"].pairing) if sampled else None
    return {
        "scan": None if scan is None else str(scan),
        "frames": frames_str(parse_frames(frames) if isinstance(frames, str) else frames),
        "pairs": len(images),
        "pairing": used_pairing,
        "min_distance": (pair_confs["default"].min_distance if min_distance is None else min_distance) if used_pairing == "cross-view" else None,
        "fuse_frames": (fuse_frames or 0) if sampled else None,
        "seed": seed,
        "pools": pools,
        "pool_sizes": list(pool_sizes),
        "methods": results,
        "order": list(results),
        "seconds": {"build": t_build, "total": time.perf_counter() - t0},
    }


def table(result: dict) -> str:
    """The printed table of :func:`evaluate_matching`'s result."""
    sizes = [str(p) for p in result["pool_sizes"]]
    header = ["method"] + [f"2D->3D@{p}" for p in sizes] + [f"3D->2D@{p}" for p in sizes] + ["FPR95"] + [f"AP@{p}" for p in sizes]
    rows = []
    for name in result["order"]:
        m = result["methods"][name]
        rows.append([name] + [m["top1_2d3d"][p] for p in sizes] + [m["top1_3d2d"][p] for p in sizes] + [m["fpr95"]] + [m["ap"][p] for p in sizes])
    note = f"top-1 accuracy: mean of {result['pools']} random pools per size (seed {result['seed']}); FPR95 over all {result['pairs']} pairs; AP of 2D->3D NN matches"
    return format_table(header, rows) + "\n" + note


def plot_pr(result: dict, path: str | Path) -> Path:
    """PNG of every method's precision-recall curve, one panel per pool size."""
    plt = pyplot()
    sizes = [str(p) for p in result["pool_sizes"]]
    fig, axes = plt.subplots(1, len(sizes), figsize=(5 * len(sizes), 4.5), squeeze=False)
    for ax, p in zip(axes[0], sizes):
        for k, name in enumerate(result["order"]):
            m = result["methods"][name]
            if m["pr"][p]:
                ax.plot(m["pr"][p]["recall"], m["pr"][p]["precision"], color=f"C{k % 10}", label=f"{name} (AP {m['ap'][p]:.3f})")
        ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02), title=f"2D->3D NN matches, pools of {p}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return save_figure(fig, path)


def main(args: argparse.Namespace) -> dict:
    """``lcd eval matching``: evaluate, print the table, write matching.json and matching_pr.png."""
    baseline = None if args.baseline_model in (None, "", "none") else args.baseline_model
    result = evaluate_matching(
        args.scan, args.model, baseline_model=baseline, pairs=args.pairs, frames=args.frames, seed=args.seed,
        pool_sizes=tuple(args.pool_sizes), pools=args.pools, workers=args.workers, min_distance=args.min_distance, pairing=args.pairing,
        fuse_frames=args.fuse_frames, centre=args.centre,
    )  # fmt: skip
    out = Path(args.out)
    result["files"] = {"json": str(out / "matching.json"), "pr_plot": str(out / "matching_pr.png")}
    write_json(out / "matching.json", result)
    write_plots({out / "matching_pr.png": lambda p: plot_pr(result, p)})
    print(table(result))
    print(f"{result['pairs']} pairs from {args.scan} in {result['seconds']['total']:.1f} s; wrote {out / 'matching.json'} and {out / 'matching_pr.png'}")
    return result
