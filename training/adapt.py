"""Fit a bundle to one room from the RGB-D scan its map is built from: ``lcd adapt``.

``lcd adapt --scan DIR --model models/lcd-d256 --out models/my-room [--minutes 15] [--device cpu]``

The pipeline (:func:`adapt`), every stage printed as it runs:

1. **Split** (:func:`split_frames`): the scan's usable frames (finite pose) in order. A ``holdout``
   fraction of them is held out in ``blocks`` runs spread evenly over the whole scan (not its tail:
   a scan's end may look nothing like its middle), about ``gap`` of them are left unused beside the
   runs (at least one on each side) so that no held-out frame neighbours a training frame, and the rest trains. Bad scans (too
   few frames, no depth, no poses) stop here, before anything is built.
2. **Pairs**: same-frame pairs of the training frames (the release's training data: the 2D patch
   of the 3D patch's own frame, 3D patches in the bundle's axes); same-frame and cross-view pairs
   (the 2D patch from a frame at least ``min_distance`` away) of the held-out frames.
3. **Before**: the base bundle on the held-out pairs (top-1 at a pool of 256, FPR95, beside the
   colour histogram) and, with ``queries`` > 0, the localization of that many held-out frames
   against window maps of the scan (``lcd eval localization``'s protocol, LCD 2D-3D only).
4. **Fine-tune** (:func:`lcd.training.train.train`) from the bundle for what the time budget leaves
   (the after stage is reserved as long as the before stage took). The held-out pairs validate each
   epoch, the judged set first, and its best checkpoint is the candidate.
5. **After**: the candidate's four graphs, with a vocabulary refitted on the training pairs when the
   base ships one, scored as in 3.
6. **Keep** the fine-tuned graphs only when no figure gets worse beyond its interval and at least
   one improves beyond it (:func:`compare`, :func:`decide`): same-frame and cross-view top-1 of the
   base and the candidate on the same held-out pools, the difference with a 95% interval from a
   bootstrap over the held-out frames (pairs of one frame move together). Otherwise the base is
   kept, and the record says which figure decided. ``out`` is a complete bundle either way: four
   graphs, the vocabulary, ``model.json`` with an ``adaptation`` record and a ``README.md`` model
   card (base model and its sha256, scan, frames, steps, before and after, the decision).

The held-out frames choose between before and after, so they are a validation set: figures on frames
adaptation never touched need frames outside ``frames`` (``lcd adapt --frames 0:400``, then
``lcd eval`` on 400:).
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from lcd.bundle import BundleError, load_bundle, sha256_file
from lcd.evaluation.common import EvalError, write_json
from lcd.evaluation.localization import evaluate_localization
from lcd.evaluation.matching import evaluate_matching, load_correspondences
from lcd.pairs import BuildConf, BuildError, allowed_frames
from lcd.scans import Scan, ScanError, frames_str, open_scan, parse_frames
from lcd.training.build import build_dataset
from lcd.training.export import export
from lcd.training.from_onnx import load_bundle as load_networks
from lcd.training.train import CHECKPOINT_BEST, RUN, resolve_conf, resolve_device, train

RECIPE = {"lr": 1e-4, "color_jitter": 0.2, "white_balance": 0.1}  # over the preset; lr: 1e-4 beat 3e-5 in the study (docs/guides/adapt.md), white balance: u7
CARD, RECORD = "README.md", "adaptation.json"
POOL = 256  # top-1 pool of the held-out figures (as the model card's)


class AdaptError(ValueError):
    """The scan, the bundle or the settings cannot be adapted on; the message says what to change."""


@dataclass(frozen=True)
class AdaptConf:
    """Settings of one ``lcd adapt`` run (the command's flags)."""

    minutes: float = 15.0  # the whole run's wall-clock budget (pairs, evaluation, training, export)
    max_steps: int | None = None  # also stop training after this many steps
    frames: str | None = None  # frames of the scan to use at all, 'a:b[:c]'; the rest stay untouched
    holdout: float = 0.2  # fraction of the usable frames held out, in `blocks` runs spread over the scan
    gap: float = 0.05  # fraction of the frames left unused, shared between the two sides of every held-out run (at least 1 frame a side)
    blocks: int = 4  # held-out runs
    bootstrap: int = 2000  # resamples of the held-out frames for the before / after intervals
    min_frames: int = 8  # usable frames a scan needs
    pairs: int = 6000  # training pairs
    val_pairs: int = 1000  # held-out pairs of each pairing
    min_distance: float = 0.2  # metres between the cameras of a held-out cross-view pair
    queries: int = 3  # held-out frames localized before and after (0: none; each costs about a minute on 2 cores)
    localization: dict[str, Any] = field(default_factory=dict)  # over lcd eval localization's conf (map_frames, keypoint_voxel, ...)
    config: str = "release-d256"  # training preset (lcd.training.train.confs)
    overrides: dict[str, Any] = field(default_factory=dict)  # over RECIPE (lcd adapt --set KEY=VALUE)
    seed: int = 0
    device: str = "cpu"
    workers: int | None = None  # pair-building processes
    name: str | None = None  # model name (default: the out folder's)

    def check(self) -> "AdaptConf":
        if not self.minutes > 0:
            raise AdaptError(f"--minutes must be > 0, got {self.minutes}")
        if self.max_steps is not None and self.max_steps < 1:
            raise AdaptError(f"--max-steps must be >= 1, got {self.max_steps}")
        if not 0 < self.holdout < 1 or not 0 <= self.gap < 1 or self.holdout + self.gap >= 1:
            raise AdaptError(f"need 0 < holdout < 1, 0 <= gap < 1 and holdout + gap < 1, got {self.holdout} and {self.gap}")
        if self.blocks < 1 or self.bootstrap < 100:
            raise AdaptError(f"need blocks >= 1 and bootstrap >= 100, got {self.blocks} and {self.bootstrap}")
        if self.min_frames < 4:
            raise AdaptError(f"min_frames must be >= 4, got {self.min_frames}")
        if self.pairs < 2 or self.val_pairs < 2:
            raise AdaptError(f"need at least 2 training and 2 held-out pairs, got {self.pairs} and {self.val_pairs}")
        if self.queries < 0:
            raise AdaptError(f"--queries must be >= 0, got {self.queries}")
        try:
            parse_frames(self.frames)
            resolve_conf(self.config, {**RECIPE, **self.overrides})
            resolve_device(self.device)  # --device cuda on a machine without one: now, not after the pairs
        except ValueError as exc:
            raise AdaptError(str(exc)) from None
        return self


@dataclass(frozen=True)
class Split:
    """The frames of a scan ``lcd adapt`` trains on and holds out: (F,) int arrays of usable frame indices."""

    train: np.ndarray
    held_out: np.ndarray
    unused: int  # usable frames left out beside the held-out runs
    blocks: int  # held-out runs

    @property
    def train_frames(self) -> list[int]:
        return [int(i) for i in self.train]

    @property
    def held_out_frames(self) -> list[int]:
        return [int(i) for i in self.held_out]

    def record(self) -> dict[str, Any]:
        return {"train": frames_str(self.train), "held_out": frames_str(self.held_out), "train_frames": len(self.train),
                "held_out_frames": len(self.held_out), "unused": self.unused, "blocks": self.blocks}  # fmt: skip


def split_frames(scan: Scan, frames: slice | None, holdout: float, gap: float, min_frames: int, blocks: int = 4) -> Split:
    """The scan's usable frames in ``frames``: ``holdout`` of them held out in ``blocks`` runs spread evenly over the
    scan, about ``gap`` of them left unused beside the runs (shared between their sides), the rest for training.

    At least 2 frames are held out and 1 left unused beside each run; AdaptError when fewer than ``min_frames``
    frames are usable (finite pose in range) or fewer than 2 would train.
    """
    usable = allowed_frames(scan, frames)
    where = f" in frames {frames_str(frames)}" if frames is not None else ""
    if scan.valid.sum() == 0:
        raise AdaptError(f"{scan.root}: no frame has a pose (all {len(scan)} are invalid); adapt needs a scan with camera poses")
    if len(usable) < min_frames:
        raise AdaptError(f"{scan.root}: {len(usable)} usable frames (finite pose){where}; adapt needs at least {min_frames}")
    n = len(usable)
    n_hold = max(2, int(round(holdout * n)))
    runs = max(1, min(blocks, n_hold))
    n_gap = max(1, int(round(gap * n / (2 * runs))))  # per side of a run: about `gap` of the frames unused in all
    sizes = [n_hold // runs + (k < n_hold % runs) for k in range(runs)]
    held = np.zeros(n, bool)
    for k, size in enumerate(sizes):  # run k centred at (k + 1/2) / runs of the way through the scan
        start = int(np.clip(round((k + 0.5) * n / runs - size / 2), 0, n - size))
        held[start : start + size] = True
    near = np.convolve(held.astype(int), np.ones(2 * n_gap + 1, int), mode="same") > 0
    train = ~near
    if train.sum() < 2:
        raise AdaptError(f"{scan.root}: {n} usable frames{where} leave {int(train.sum())} to train after {n_hold} held out in {runs} runs and "
                         f"{int((near & ~held).sum())} unused beside them; lower --holdout or --blocks")  # fmt: skip
    return Split(usable[train].astype(int), usable[held].astype(int), int((near & ~held).sum()), runs)


def paired_hits(model_a: Path, model_b: Path, rows: dict, pool: int, pools: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2D->3D top-1 hits of two bundles on the same random pools of the held-out pairs: (hits_a, hits_b, frame of each query).

    hits: (pools * pool,) bool, one per query of every pool (the pools of :func:`lcd.metrics.pooled_top1` for the seed).
    """
    from lcd.evaluation.matching import onnx_describer
    from lcd.metrics import pooled_top1

    out = []
    for model in (model_a, model_b):
        z2, z3 = onnx_describer(model)(rows["images"], rows["points"])
        out.append(np.asarray(pooled_top1(z2, z3, pool, pools, seed)["nn"][1], bool).ravel())  # pools x pool, in pool order
    rng = np.random.default_rng([seed, pool])  # the pools pooled_top1 drew
    ids = np.concatenate([rng.choice(len(rows["images"]), pool, replace=False) for _ in range(pools)])
    frame = np.asarray(rows.get("frame_j", rows.get("frame_i", np.arange(len(rows["images"])))))[ids]
    return out[0], out[1], frame


def compare(before: np.ndarray, after: np.ndarray, frames: np.ndarray, resamples: int = 2000, seed: int = 0) -> dict[str, Any]:
    """After minus before of a top-1 on the same queries, with its 95% interval from a bootstrap over the frames the
    queries come from (a frame's pairs move together: they share its view, its lighting, its blur)."""
    groups = np.unique(frames, return_inverse=True)[1]
    k = groups.max() + 1
    n_g, hit_b, hit_a = np.bincount(groups, minlength=k), np.bincount(groups, before, k), np.bincount(groups, after, k)
    w = np.random.default_rng(seed).multinomial(k, np.full(k, 1.0 / k), size=resamples)  # each frame drawn w times
    diffs = (w @ hit_a - w @ hit_b) / np.maximum(w @ n_g, 1)
    lo, hi = np.percentile(diffs, [2.5, 97.5])
    return {"before": round(float(before.mean()), 4), "after": round(float(after.mean()), 4), "change": round(float(after.mean() - before.mean()), 4),
            "interval": [round(float(lo), 4), round(float(hi), 4)], "queries": int(len(before)), "frames": int(k)}  # fmt: skip


def decide(comparisons: dict[str, dict]) -> tuple[bool, str]:
    """Keep the fine-tuned graphs? Only when no figure is worse beyond its interval and at least one is better beyond it."""
    worse = [p for p, c in comparisons.items() if c["interval"][1] < 0]
    better = [p for p, c in comparisons.items() if c["interval"][0] > 0]

    def say(p):
        c = comparisons[p]
        return f"{p} {c['before']:.3f} -> {c['after']:.3f} ({c['change']:+.3f}, 95% [{c['interval'][0]:+.3f}, {c['interval'][1]:+.3f}])"

    if worse:
        return False, "worse beyond its interval: " + "; ".join(say(p) for p in worse)
    if not better:
        return False, "no figure better beyond its interval: " + "; ".join(say(p) for p in comparisons)
    return True, "better: " + "; ".join(say(p) for p in better) + "".join(f"; not worse: {say(p)}" for p in comparisons if p not in better)


def check_depth(scan: Scan, frames: list[int], samples: int = 6, min_fraction: float = 0.01) -> float:
    """The largest fraction of valid depth pixels among ``samples`` frames spread over ``frames``.

    AdaptError when a depth image is missing or unreadable, or none of them has ``min_fraction``.
    """
    pick = [frames[k] for k in np.unique(np.linspace(0, len(frames) - 1, min(samples, len(frames))).round().astype(int))]
    best = 0.0
    for i in pick:
        try:
            depth = scan.depth(i)
        except ScanError as exc:
            raise AdaptError(f"{scan.root}: frame {i} has no usable depth ({exc}); adapt needs an RGB-D scan") from None
        best = max(best, float((depth > 0).mean()))
    if best < min_fraction:
        raise AdaptError(f"{scan.root}: the depth images are empty (at most {best:.1%} valid pixels in frames {pick}); adapt needs an RGB-D scan")
    return best


def _say(text: str) -> None:
    print(f"lcd adapt: {text}", file=sys.stderr, flush=True)


def _figures(model: Path, data: dict[str, dict], scan: Path, split: Split, conf: AdaptConf) -> dict[str, Any]:
    """Held-out figures of one bundle: per pairing top-1 (2D->3D) at the pool, FPR95 and the colour histogram's top-1; localization."""
    out: dict[str, Any] = {}
    for pairing, rows in data.items():
        pool = min(POOL, len(rows["images"]))
        res = evaluate_matching(model=model, data=rows, baseline_model=None, pool_sizes=(pool,), seed=conf.seed)
        name, hist = res["order"][0], res["order"][-1]
        out[pairing] = {"top1": res["methods"][name]["top1_2d3d"][str(pool)], "fpr95": res["methods"][name]["fpr95"],
                        "histogram_top1": res["methods"][hist]["top1_2d3d"][str(pool)], "pool": pool, "pairs": len(rows["images"])}  # fmt: skip
    if conf.queries:
        res = evaluate_localization(scan, model, baselines=False, conf={**conf.localization, "queries": conf.queries}, query_range=split.held_out,
                                    seed=conf.seed)  # fmt: skip
        summary = res["methods"][res["order"][0]]
        out["localization"] = {"localized": round(summary["localized"]["0.25m_10deg"] * summary["queries"]), "queries": summary["queries"],
                               "median_rotation_deg": summary["median_rotation_deg"], "median_translation_m": summary["median_translation_m"]}  # fmt: skip
    return out


def _line(figures: dict[str, Any]) -> str:
    parts = [f"{p} top-1 {f['top1']:.3f} (histogram {f['histogram_top1']:.3f})" for p, f in figures.items() if p != "localization"]
    if "localization" in figures:
        parts.append(f"localized {figures['localization']['localized']} / {figures['localization']['queries']}")
    return ", ".join(parts)


def _copy_bundle(src: Path, dst: Path) -> None:
    """The base bundle's graphs and vocabulary, flattened into ``dst`` (a bundle may reference files elsewhere)."""
    bundle = load_bundle(src)
    card = dict(bundle.card)
    files = {}
    for name, graph in bundle.graphs.items():
        shutil.copyfile(graph.path, dst / f"{name}.onnx")
        files[name] = {**card["files"][name], "path": f"{name}.onnx"}
    card["files"] = files
    if card.get("vocabulary"):
        shutil.copyfile(bundle.root / card["vocabulary"]["path"], dst / "vocabulary.npy")
        card["vocabulary"] = {**card["vocabulary"], "path": "vocabulary.npy"}
    (dst / "model.json").write_text(json.dumps(card, indent=2) + "\n")


def adapt(scan: str | Path, model: str | Path, out: str | Path, conf: AdaptConf | None = None, overwrite: bool = False) -> dict[str, Any]:
    """Fine-tune the bundle ``model`` on the scan and write the better of it and the result to ``out``.

    Returns the adaptation record (also ``out/model.json``'s ``adaptation``): ``{"base", "scan",
    "split", "pairs", "judged", "before", "after", "kept", "steps", "seconds", ...}``.
    Raises AdaptError before any training for a bad scan, bundle, output folder or setting.
    """
    t0 = time.monotonic()
    conf = (conf or AdaptConf()).check()
    budget = conf.minutes * 60
    scan_path, model, out = Path(scan).expanduser().resolve(), Path(model), Path(out)
    try:
        base = load_bundle(model)
    except BundleError as exc:
        raise AdaptError(f"--model {model}: {exc}") from None
    try:  # the trainer's start: its torch networks load back from the graphs (an int8 bundle's do not)
        load_networks(base)
    except ValueError as exc:
        raise AdaptError(f"--model {model}: cannot be fine-tuned: {exc}") from None
    if out.resolve() == base.root:
        raise AdaptError(f"--out {out} is the base bundle itself; write the adapted bundle to another folder")
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not overwrite:
        raise AdaptError(f"--out {out} exists and is not empty; give --overwrite to replace it")
    try:
        scan_obj = open_scan(scan_path)
        split = split_frames(scan_obj, parse_frames(conf.frames), conf.holdout, conf.gap, conf.min_frames, conf.blocks)
    except ScanError as exc:
        raise AdaptError(f"--scan {scan_path}: {exc} (adapt needs an RGB-D scan with depth and camera poses)") from None
    depth_fraction = check_depth(scan_obj, split.train_frames + split.held_out_frames)
    _say(f"{scan_obj.name}: {len(scan_obj)} frames; training on {frames_str(split.train)} ({len(split.train_frames)} frames), "
         f"{split.unused} unused, held out {frames_str(split.held_out)} ({len(split.held_out_frames)} frames in {split.blocks} runs)")  # fmt: skip

    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.adapt-", dir=out.parent))
    try:
        return _run(scan_path, scan_obj, base, out, work, split, conf, t0, budget, overwrite, depth_fraction)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _pairs(scan_path: Path, scan_obj: Scan, split: Split, base, conf: AdaptConf, work: Path) -> tuple[Path, dict[str, dict], dict[str, str]]:
    """The training h5, the held-out correspondences by pairing, and why a pairing is missing."""
    same = BuildConf(pairing="same-frame", axes=base.point_axes)
    try:
        train_h5 = build_dataset([scan_path], work / "train.h5", conf.pairs, seed=conf.seed, conf=same, frames=split.train, workers=conf.workers)
    except (BuildError, ValueError) as exc:
        raise AdaptError(f"the training frames {frames_str(split.train)} give no pairs: {exc}") from None
    held, missing = {}, {}
    for pairing, build in (("cross-view", replace(same, pairing="cross-view", min_distance=conf.min_distance)), ("same-frame", same)):
        try:
            h5 = build_dataset([scan_path], work / f"held-out-{pairing}.h5", conf.val_pairs, seed=conf.seed + 1, conf=build, frames=split.held_out,
                               workers=conf.workers)  # fmt: skip
        except (BuildError, ValueError) as exc:
            missing[pairing] = str(exc)
            if pairing == "cross-view":
                cams = scan_obj.poses[split.held_out_frames, :3, 3]
                spread = float(np.linalg.norm(cams[:, None] - cams[None], axis=-1).max())
                missing[pairing] += f" (the held-out cameras are at most {spread:.2f} m apart: a larger --holdout or a smaller --min-distance gives some)"
            _say(f"no held-out {pairing} pairs: {missing[pairing]}")
            continue
        held[pairing] = {"h5": h5, "rows": load_correspondences(h5)}
    if not held:
        raise AdaptError(f"the held-out frames {frames_str(split.held_out)} give no pairs: {missing}")
    return train_h5, held, missing


def _run(scan_path: Path, scan_obj: Scan, base, out: Path, work: Path, split: Split, conf: AdaptConf, t0: float, budget: float, overwrite: bool,
         depth_fraction: float) -> dict:  # fmt: skip
    train_h5, held, missing = _pairs(scan_path, scan_obj, split, base, conf, work)
    judged = "cross-view" if "cross-view" in held else "same-frame"
    rows = {p: h["rows"] for p, h in held.items()}
    counts = ", ".join(f"{len(r['images'])} {p}" for p, r in rows.items())
    _say(f"{conf.pairs} training pairs, held out {counts} ({time.monotonic() - t0:.0f} s)")

    t = time.monotonic()
    try:
        before = _figures(base.root, rows, scan_path, split, conf)
    except EvalError as exc:
        raise AdaptError(f"evaluating the base on the held-out frames: {exc}") from None
    t_eval = time.monotonic() - t
    _say(f"before: {_line(before)} ({t_eval:.0f} s)")

    reserve = t_eval + 60.0  # the after stage: the same evaluation, plus export and vocabulary (~40 s for D=256 here)
    seconds = budget - (time.monotonic() - t0) - reserve
    if seconds < 1:
        raise AdaptError(f"the budget of {conf.minutes:g} min is spent before training ({time.monotonic() - t0:.0f} s on pairs and evaluation, "
                         f"{reserve:.0f} s kept for the after stage); raise --minutes or lower --pairs, --val-pairs or --queries")  # fmt: skip
    order = [judged] + [p for p in held if p != judged]
    _say(f"fine-tuning {base.name} for up to {seconds / 60:.1f} min" + (f" or {conf.max_steps} steps" if conf.max_steps else "")
         + f" on {conf.device} (held-out validation: {', '.join(order)})")  # fmt: skip
    run_dir = work / "run"
    overrides = {**RECIPE, **conf.overrides, "init": str(base.root), "descriptor_dim": base.descriptor_dim}
    train(conf.config, [train_h5], run_dir, max_steps=conf.max_steps, seed=conf.seed, val_data=[held[p]["h5"] for p in order],
          overrides=overrides, device=conf.device, max_seconds=seconds)  # fmt: skip
    run = json.loads((run_dir / RUN).read_text())

    candidate = work / "candidate"
    export(run_dir / CHECKPOINT_BEST, candidate, name=conf.name or out.name)
    vocabulary = base.card.get("vocabulary")
    if vocabulary:
        from lcd.vocabulary import fit_vocabulary, write_vocabulary

        centers, info = fit_vocabulary(candidate, [train_h5], vocabulary.get("words", 64), vocabulary.get("domains", "both"),
                                       min(int(vocabulary.get("rows", 4096)), conf.pairs), conf.seed)  # fmt: skip
        write_vocabulary(candidate, centers, info)
    after = _figures(candidate, rows, scan_path, split, conf)
    _say(f"after {run['steps']} steps: {_line(after)}")

    comparisons = {}
    for pairing, r in rows.items():  # the same pools for both: a paired comparison, the interval over the held-out frames
        pool = min(POOL, len(r["images"]))
        hits_b, hits_a, frame = paired_hits(base.root, candidate, r, pool, 10, conf.seed)
        comparisons[pairing] = compare(hits_b, hits_a, frame, conf.bootstrap, conf.seed)
    keep, why = decide(comparisons)
    kept = "adapted" if keep else "base"
    record = {
        "base": {"name": base.name, "path": str(base.root), "sha256": sha256_file(base.root / "model.json"),
                 "graphs_sha256": {n: g.sha256 for n, g in base.graphs.items()}},  # fmt: skip
        "scan": {"path": str(scan_path), "name": scan_obj.name, "layout": scan_obj.layout, "frames": len(scan_obj), "used": conf.frames,
                 "depth_fraction": round(depth_fraction, 3)},  # fmt: skip
        "split": split.record(),
        "pairs": {"train": conf.pairs, "held_out": {p: len(r["images"]) for p, r in rows.items()}, "missing": missing,
                  "min_distance": conf.min_distance},  # fmt: skip
        "recipe": {"config": conf.config, **{k: v for k, v in overrides.items() if k not in ("init", "descriptor_dim")}},
        "steps": run["steps"],
        "best_step": (run.get("best_metrics") or {}).get("step"),
        "train_seconds": run["wall_time_s"],
        "device": conf.device,
        "judged": judged,
        "before": before,
        "after": after,
        "comparison": comparisons,
        "kept": kept,
        "decision": why,
        "minutes": conf.minutes,
        "bootstrap": conf.bootstrap,
    }
    stage = work / "bundle"
    stage.mkdir()
    if kept == "adapted":
        for f in candidate.iterdir():
            shutil.copyfile(f, stage / f.name)
    else:
        _copy_bundle(base.root, stage)
    card_path = stage / "model.json"
    card = json.loads(card_path.read_text())
    card["name"] = conf.name or out.name
    card["description"] = (f"{base.name} adapted to the scan {scan_obj.name} by lcd adapt ({run['steps']} steps); "
                           f"kept: {'the fine-tuned graphs' if kept == 'adapted' else 'the base graphs'} ({why})")  # fmt: skip
    record["seconds"] = round(time.monotonic() - t0, 1)
    card["adaptation"] = record
    card_path.write_text(json.dumps(card, indent=2) + "\n")
    write_json(stage / RECORD, record)
    (stage / CARD).write_text(model_card(card))
    load_bundle(stage)  # the bundle the service will load: every file and sha256 in place
    if out.exists():
        if not overwrite and any(out.iterdir()):
            raise AdaptError(f"--out {out} was written to while adapting; nothing replaced")
        shutil.rmtree(out)
    stage.rename(out)
    _say(f"kept the {'fine-tuned' if kept == 'adapted' else 'base'} graphs ({why}); "
         f"wrote {out} in {record['seconds'] / 60:.1f} min; serve it: lcd serve --model {out}")  # fmt: skip
    return record


def _cell(figures: dict[str, Any], pairing: str) -> str:
    f = figures.get(pairing)
    return "—" if f is None else f"{f['top1']:.3f} / {f['fpr95']:.3f}"


def _localized(f: dict[str, Any]) -> str:
    text = f"{f['localized']} / {f['queries']}"
    if f.get("median_rotation_deg") is not None:
        text += f" (median {f['median_rotation_deg']:.2f}° / {f['median_translation_m']:.3f} m)"
    return text


def model_card(card: dict[str, Any]) -> str:
    """The README.md of an adapted bundle, from its model.json (``adaptation`` record)."""
    a = card["adaptation"]
    loc = lambda f: "—" if "localization" not in f else _localized(f["localization"])  # noqa: E731
    hist = {p: f"{a['before'][p]['histogram_top1']:.3f}" for p in ("same-frame", "cross-view") if p in a["before"]}
    rows = [
        f"| before ({a['base']['name']}) | {_cell(a['before'], 'same-frame')} | {_cell(a['before'], 'cross-view')} | {loc(a['before'])} |",
        f"| after ({a['steps']} steps) | {_cell(a['after'], 'same-frame')} | {_cell(a['after'], 'cross-view')} | {loc(a['after'])} |",
        f"| colour histogram | {hist.get('same-frame', '—')} | {hist.get('cross-view', '—')} | |",
    ]
    kept = ("the fine-tuned graphs" if a["kept"] == "adapted" else "the base graphs") + f" ({a['decision']})"
    cmp_rows = [f"| {p} | {c['before']:.3f} | {c['after']:.3f} | {c['change']:+.3f} | [{c['interval'][0]:+.3f}, {c['interval'][1]:+.3f}] | {c['queries']} queries, {c['frames']} frames |"
                for p, c in a["comparison"].items()]  # fmt: skip
    missing = "\n" + "".join(f"\n- No held-out {p} pairs: {why}" for p, why in a["pairs"]["missing"].items()) if a["pairs"]["missing"] else ""
    held = ", ".join(f"{n} {p}" for p, n in a["pairs"]["held_out"].items())
    if "cross-view" in a["pairs"]["held_out"]:
        held += f" (cross-view: cameras ≥ {a['pairs']['min_distance']:g} m apart)"
    return f"""# Model card: {card['name']} (an adapted bundle)

Written by `lcd adapt`. **Kept: {kept}.**

| | |
|---|---|
| **Base model** | `{a['base']['name']}` at `{a['base']['path']}`, model.json sha256 `{a['base']['sha256']}` |
| **Scan** | `{a['scan']['path']}` ({a['scan']['layout']} layout, {a['scan']['frames']} frames{', frames ' + a['scan']['used'] if a['scan']['used'] else ''}) |
| **Frames** | training {a['split']['train']} ({a['split']['train_frames']} frames), {a['split']['unused']} unused, held out {a['split']['held_out']} ({a['split']['held_out_frames']} frames) |
| **Pairs** | {a['pairs']['train']} same-frame training pairs; held out: {held} |
| **Training** | {a['steps']} steps from the base ({a['train_seconds'] / 60:.1f} min on {a['device']}; best held-out checkpoint at step {a['best_step']}), preset `{a['recipe']['config']}`, {', '.join(f'{k}={v}' for k, v in a['recipe'].items() if k != 'config')} |
| **Kept when** | neither held-out 2D→3D top-1 (same-frame, cross-view) is worse beyond its 95% interval and at least one is better beyond it; else the base |

## Held-out figures

2D→3D top-1 / FPR95 on the held-out frames (same-frame: the 2D patch from the 3D patch's own frame; cross-view: from
another held-out frame); localization: held-out frames within 0.25 m / 10° against window maps of the scan (LCD
2D-3D matches only).

| | same-frame | cross-view | localization |
|---|---|---|---|
{chr(10).join(rows)}

The decision: after minus before on the same pools (a pool of up to {POOL}, 10 pools), the interval from
{a['bootstrap']} resamples of the held-out frames.

| held out | before | after | change | 95% interval | of |
|---|---|---|---|---|---|
{chr(10).join(cmp_rows)}

The held-out frames chose between before and after, so these figures are a validation, not a test: measure frames
outside the ones adaptation used (`lcd eval matching --frames ...`) for figures it never touched.{missing}

Serve it: `lcd serve --model <this folder>`.
"""
