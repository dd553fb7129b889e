"""``lcd eval depth``: sparse-to-dense depth from LCD's 2D -> 3D patch reconstruction, beside interpolation.

Per frame (``queries`` frames evenly spaced over the range, finite poses): ``samples``
random pixels with ground-truth depth (:func:`lcd.depth.sample_sparse`, seeded per
frame) are the only depth any method sees. Then:

- ``lcd`` (the model): :func:`lcd.depth.plan_depth_patches` (a ``grid`` x ``grid``
  grid of centres, each snapped to its nearest sample, 64x64 crops of the training
  footprint at that depth) -> the bundle's patch encoder -> its point decoder ->
  :func:`lcd.depth.assemble_depth`. The model's 3D patches are cut in world (map) axes,
  so the decoded patches are turned into camera axes with R_cw taken from the
  ground-truth pose: the method is given the camera orientation, which a gravity
  sensor or a tracker would supply in practice.
- ``oracle-patches`` (sanity bound of planning + assembly): the same plan, with each
  decoded patch replaced by the ground-truth 3D patch of the frame's own depth around
  the centre's surface point (:func:`lcd.patches.point_patches_from_depth`). What a
  perfect decoder would reach with this grid, footprint rule and z-buffer.
- ``nearest`` and ``linear``: :func:`lcd.depth.interpolate_depth` of the same samples.

Both patch methods fill holes within ``fill_px`` of a pixel with depth and then write
the samples' depths at their pixels (the interpolations are exact there too). Scores
(:func:`lcd.depth.depth_metrics`): REL, RMSE, MAE and delta < 1.25^k over the pixels
with ground truth where the method gives depth, the coverage of those pixels, and each
interpolation again on the pixels the model covered (``<name>@lcd-pixels``), so that
every method is also compared on one pixel set. Per-frame metrics are averaged over
the frames.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from lcd import NUM_POINTS
from lcd.depth import DepthPlan, assemble_depth, confs as depth_confs, depth_metrics, interpolate_depth, plan_depth_patches, sample_sparse
from lcd.geometry import backproject_pixels, transform
from lcd.patches import point_patches_from_depth
from lcd.scans import Frame, open_scan
from lcd.scans import parse_frames
from lcd.evaluation.localization import query_frames
from lcd.evaluation.common import EvalError, load_encoders, format_table, frames_str, pyplot, save_figure, write_json, write_plots

confs = {
    "default": {
        "queries": 10,
        "samples": depth_confs["default"]["samples"],
        "grid": depth_confs["default"]["grid"],
        "k": depth_confs["default"]["k"],
        "snap": depth_confs["default"]["snap"],
        "fill_px": depth_confs["default"]["fill_px"],
        "overwrite_samples": True,
    },
}
METRICS = ("rel", "rmse", "mae", "delta1", "delta2", "delta3", "coverage")


class LcdDepth:
    """The model's 2D encoder -> 3D decoder on a :class:`DepthPlan`: ``decode(plan) -> (G, num_points, 6)`` (zeros where invalid).

    One :class:`lcd.runtime.Model` with the two graphs, as the service runs them.
    """

    def __init__(self, model: str | Path, batch: int = 64, threads: int | None = None):
        from lcd.runtime import Model

        self.model = Model(model, graphs=("patch_encoder", "point_decoder"), threads=threads, chunk_sizes={"patch_encoder": batch, "point_decoder": 256})
        self.bundle = self.model.bundle

    def decode(self, plan: DepthPlan) -> np.ndarray:
        out = np.zeros((len(plan), self.bundle.num_points, 6), np.float32)
        g = np.flatnonzero(plan.valid)
        if len(g):
            out[g] = self.model.run("point_decoder", self.model.run("patch_encoder", plan.patches[g]))
        return out


def oracle_clouds(frame: Frame, plan: DepthPlan, radius: float = 0.15, seed: int = 0, axes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth 3D patches (G, 1024, 6) of the frame's depth around each plan centre's surface point, and valid (G,).

    axes: the patch axes in world (None: world axes), as the model cuts them.
    """
    world = transform(frame.pose, backproject_pixels(plan.centers, plan.z, frame.intrinsics))
    clouds = np.zeros((len(plan), NUM_POINTS, 6), np.float32)
    valid = np.zeros(len(plan), bool)
    g = np.flatnonzero(plan.valid)
    if len(g):
        clouds[g], valid[g] = point_patches_from_depth(frame, world[g], np.random.default_rng(seed), radius=radius, require_inside=False, axes=axes)
    return clouds, valid


def complete_frame(frame: Frame, conf: dict, lcd: LcdDepth | None, oracle: bool, seed: int) -> tuple[dict[str, np.ndarray], tuple[np.ndarray, np.ndarray], dict]:
    """All methods' dense depth for one frame: ({name: (H, W) metres}, (sample uv, sample z), {name: seconds})."""
    intr = frame.intrinsics
    h, w = intr.height, intr.width
    uv, z = sample_sparse(frame.depth, conf["samples"], seed=[seed, frame.index])
    preds, secs = {}, {}
    sparse = {"sparse_uv": uv, "sparse_z": z} if conf["overwrite_samples"] else {}
    radius = lcd.bundle.radius if lcd is not None else 0.15
    if lcd is not None or oracle:
        t = time.perf_counter()
        plan = plan_depth_patches(frame.color, uv, z, intr, grid=conf["grid"], radius=radius, k=conf["k"], snap=conf["snap"])
        t_plan = time.perf_counter() - t
        # a world-axes model needs the ground-truth orientation to turn its patches into camera axes; a camera-axes model does not
        camera_axes = lcd is not None and lcd.bundle.point_axes == "camera"
        R_cw = None if camera_axes else frame.pose[:3, :3].T
        if lcd is not None:
            t = time.perf_counter()
            clouds = lcd.decode(plan)
            preds["lcd"] = assemble_depth(plan, clouds, intr, h, w, radius=radius, R_cw=R_cw, fill_px=conf["fill_px"], **sparse)
            secs["lcd"] = t_plan + time.perf_counter() - t
        if oracle:
            t = time.perf_counter()
            clouds, ok = oracle_clouds(frame, plan, radius, seed, axes=frame.pose[:3, :3] if camera_axes else None)
            p = DepthPlan(plan.centers, plan.z, plan.patch_px, plan.valid & ok, plan.patches)
            preds["oracle-patches"] = assemble_depth(p, clouds, intr, h, w, radius=radius, R_cw=R_cw, fill_px=conf["fill_px"], **sparse)
            secs["oracle-patches"] = t_plan + time.perf_counter() - t
    for m in ("nearest", "linear"):
        t = time.perf_counter()
        preds[m] = interpolate_depth(uv, z, h, w, m)
        secs[m] = time.perf_counter() - t
    return preds, (uv, z), secs


def evaluate_depth(
    scan: str | Path,
    model: str | Path | None = None,
    *,
    frames: slice | str | None = None,
    conf: dict | None = None,
    oracle: bool = True,
    seed: int = 0,
    plot_frame: int | None = None,
) -> dict:
    """Sparse-to-dense depth scores of the model, the oracle patches and the interpolations.

    scan: a scan folder; model: a bundle folder (None: no ``lcd`` method); oracle: run
    ``oracle-patches``; conf: overrides of ``confs["default"]``; plot_frame: the frame
    whose depth maps are kept for the figure (default: the first query).
    Returns ``{"scan", "frames", "conf", "per_frame": [{"frame", "samples", "methods":
    {name: metrics}}], "methods": {name: mean metrics + "frames"}, "order", "models",
    "seconds", "plot": {...}}`` (``plot`` holds arrays: drop it before writing JSON).
    """
    t0 = time.perf_counter()
    conf = {**confs["default"], **(conf or {})}
    unknown = set(conf) - set(confs["default"])
    if unknown:
        raise EvalError(f"unknown settings {sorted(unknown)}; known: {sorted(confs['default'])}")
    if conf["samples"] < 1 or conf["grid"] < 1:
        raise EvalError(f"need samples >= 1 and grid >= 1, got {conf['samples']} and {conf['grid']}")
    frames = parse_frames(frames) if isinstance(frames, str) else frames
    scan_obj = open_scan(scan)
    lcd = LcdDepth(model) if model is not None else None
    queries = query_frames(scan_obj.valid, frames, conf["queries"])
    if plot_frame is not None and plot_frame not in queries:
        if not (0 <= plot_frame < len(scan_obj)) or not scan_obj.valid[plot_frame]:
            raise EvalError(f"plot frame {plot_frame} is not a frame of the scan with a finite pose")
        queries = sorted(set(queries) | {int(plot_frame)})
    plot_at = queries[0] if plot_frame is None else int(plot_frame)
    per_frame, seconds, plot = [], {}, {}
    for q in queries:
        frame = scan_obj.frame(q)
        preds, (uv, z), secs = complete_frame(frame, conf, lcd, oracle, seed)
        if not len(seconds):
            seconds = {name: 0.0 for name in preds}
        for name, s in secs.items():
            seconds[name] += s
        res = {name: depth_metrics(p, frame.depth) for name, p in preds.items()}
        if "lcd" in preds:
            covered = preds["lcd"] > 0
            for name in ("nearest", "linear"):
                res[f"{name}@lcd-pixels"] = depth_metrics(preds[name], frame.depth, mask=covered)
        per_frame.append({"frame": q, "samples": len(z), "methods": res})
        if q == plot_at:
            plot = {"frame": q, "color": frame.color, "gt": frame.depth, "uv": uv, "preds": preds}
    order = list(per_frame[0]["methods"])
    summary = {}
    for name in order:
        rows = [f["methods"][name] for f in per_frame]
        summary[name] = {"frames": len(rows), "pixels": float(np.mean([r["pixels"] for r in rows]))}
        for key in METRICS:
            vals = [r[key] for r in rows if r[key] is not None]
            summary[name][key] = float(np.mean(vals)) if vals else None
        if name in seconds:
            summary[name]["seconds"] = seconds[name]
    return {
        "scan": str(scan),
        "frames": frames_str(frames),
        "conf": conf,
        "per_frame": per_frame,
        "methods": summary,
        "order": order,
        "models": {"lcd": str(lcd.bundle.root)} if lcd is not None else {},
        "model_name": lcd.bundle.name if lcd is not None else None,
        "seconds": {"total": time.perf_counter() - t0},
        "plot": plot,
    }


def table(result: dict) -> str:
    """The printed table of :func:`evaluate_depth`'s result."""
    rows = []
    for name in result["order"]:
        s = result["methods"][name]
        label = f"lcd ({result['model_name']})" if name == "lcd" and result.get("model_name") else name
        rows.append([label, s["rel"], s["rmse"], s["mae"], s["delta1"], s["delta2"], s["delta3"], s["coverage"]])
    header = ["method", "REL", "RMSE (m)", "MAE (m)", "d<1.25", "d<1.25^2", "d<1.25^3", "coverage"]
    c = result["conf"]
    note = (
        f"{len(result['per_frame'])} frames, {c['samples']} depth samples each; means of per-frame metrics over the pixels with ground truth "
        f"that the method fills (coverage: their fraction); @lcd-pixels: on the pixels the model filled; grid {c['grid']}x{c['grid']}"
    )
    return format_table(header, rows) + "\n" + note


def plot_depth(result: dict, path: str | Path) -> Path:
    """PNG of the plotted frame: input (colour + samples), ground truth, each method's depth, the model's error."""
    plot = result["plot"]
    if not plot:
        raise EvalError("the result holds no frame to plot")
    plt = pyplot()
    preds = plot["preds"]
    names = [n for n in ("lcd", "oracle-patches", "linear", "nearest") if n in preds]
    panels = 2 + len(names) + (1 if "lcd" in preds else 0)
    cols = 3
    fig, axes = plt.subplots((panels + cols - 1) // cols, cols, figsize=(4.2 * cols, 3.4 * ((panels + cols - 1) // cols)), squeeze=False)
    axes = axes.ravel()
    gt = plot["gt"]
    vmax = float(np.percentile(gt[gt > 0], 99)) if (gt > 0).any() else 1.0
    axes[0].imshow(plot["color"])
    axes[0].scatter(plot["uv"][:, 0], plot["uv"][:, 1], s=1.5, c="yellow", linewidths=0)
    axes[0].set_title(f"input: frame {plot['frame']} + {len(plot['uv'])} samples")

    def show(ax, d, title):
        im = ax.imshow(np.where(d > 0, d, np.nan), cmap="viridis", vmin=0, vmax=vmax)
        ax.set_title(title)
        return im

    im = show(axes[1], gt, "ground truth")
    fig.colorbar(im, ax=axes[1], fraction=0.046, label="m")
    k = 2
    for name in names:
        m = depth_metrics(preds[name], gt)
        rel = "-" if m["rel"] is None else f"{m['rel']:.3f}"
        show(axes[k], preds[name], f"{name}: REL {rel}, cover {m['coverage']:.2f}")
        k += 1
    if "lcd" in preds:
        p = preds["lcd"]
        err = np.where((p > 0) & (gt > 0), np.abs(p - gt), np.nan)
        im = axes[k].imshow(err, cmap="magma", vmin=0, vmax=0.5)
        axes[k].set_title("|lcd - ground truth|")
        fig.colorbar(im, ax=axes[k], fraction=0.046, label="m")
        k += 1
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes[k:]:
        ax.axis("off")
    return save_figure(fig, path)


def main(args: argparse.Namespace) -> dict:
    """``lcd eval depth``: evaluate, print the table, write depth.json and depth_frame.png."""
    conf = {"queries": args.queries, "samples": args.samples, "grid": args.grid, "fill_px": args.fill_px}
    result = evaluate_depth(args.scan, args.model, frames=args.frames, conf=conf, oracle=not args.no_oracle, seed=args.seed, plot_frame=args.plot_frame)
    out = Path(args.out)
    result["files"] = {"json": str(out / "depth.json"), "plot": str(out / "depth_frame.png")}
    write_plots({out / "depth_frame.png": lambda p: plot_depth(result, p)})
    write_json(out / "depth.json", {**{k: v for k, v in result.items() if k != "plot"}, "plot_frame": result["plot"]["frame"]})
    print(table(result))
    print(f"{len(result['per_frame'])} frames of {args.scan} in {result['seconds']['total']:.1f} s; wrote {out / 'depth.json'} and {out / 'depth_frame.png'}")
    return result
