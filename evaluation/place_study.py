"""``lcd eval place-study``: which VLAD choices make place recognition work, on the multi-room protocol.

For each query grid step and submap voxel size asked for, every descriptor of the
protocol (:func:`lcd.evaluation.place.describe_scans`) is computed once; then each
dictionary is scored with each normalisation (:func:`lcd.evaluation.place.score`):

- dictionaries: fitted on the training pairs (``--vocabulary-data``, as ``lcd export
  vocabulary`` does) on 2D + 3D descriptors or on 3D only, with each ``--words`` size;
  the old store rule (fitted on the first submap, 64 words) for comparison;
- normalisation: power (signed square root) and intra (per word) on or off.

It prints one row per combination (recall@1/5/10, clean and noisy, the right-scan share,
the oracle's recall@1) sorted by the protocol's goals, and writes ``place_study.json`` and ``place_study-recall.png``
(recall@N of clean queries, one line per combination, the chance level dashed).
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

from lcd.evaluation.common import format_table, load_encoders, plot_path, plot_recall_at_k, write_json, write_plots
from lcd.evaluation.place import confs, describe_scans, score
from lcd.vlad import fit_dictionary

NORMS = {"power+intra": (True, True), "power": (True, False), "intra": (False, True), "none": (False, False)}


def dictionaries(encoders, described, vocabulary_data: list[Path], words: list[int], rows: int, seed: int) -> dict[str, tuple]:
    """name -> (centers, description) of every dictionary compared."""
    from lcd.vocabulary import fit_vocabulary

    out = {}
    for domains, c in itertools.product(("both", "points"), words):
        centers, info = fit_vocabulary(encoders, vocabulary_data, words=c, domains=domains, rows=rows, seed=seed)
        out[f"train {'2D+3D' if domains == 'both' else '3D'} {c}"] = (centers, info)
    first = described.submap_desc[0]
    if len(first) >= 64:
        out["first submap 64"] = (fit_dictionary(first, 64, seed), {"words": 64, "domains": "points", "fitted_on": "the first submap"})
    return out


def run_study(scans, model, frames, vocabulary_data, words=(64, 128), grid_steps=(32,), voxel_sizes=(0.15,), rows=4096, seed=0,
              threads=None, progress=False, **overrides) -> dict:  # fmt: skip
    encoders = load_encoders(model, threads=threads)
    say = (lambda m: print(m, file=sys.stderr, flush=True)) if progress else (lambda m: None)
    results = []
    for grid_step, voxel_size in itertools.product(grid_steps, voxel_sizes):
        t = time.perf_counter()
        conf = {**confs["default"], **overrides, "grid_step": grid_step, "voxel_size": voxel_size}
        described = describe_scans(scans, encoders, frames, conf, seed, say)
        say(f"described grid {grid_step} px, voxel {voxel_size} m in {time.perf_counter() - t:.0f} s")
        for name, (centers, info) in dictionaries(encoders, described, vocabulary_data, list(words), rows, seed).items():
            for norm, (power, intra) in NORMS.items():
                s = score(described, centers, conf["max_n"], power, intra)
                results.append({"grid_step": grid_step, "voxel_size": voxel_size, "dictionary": name, "norm": norm, "info": info,
                                "recall": s["recall"], "right_scan": s["right_scan"], "per_scan": s["per_scan"]})  # fmt: skip
    return {"scans": [str(s) for s in scans], "model": str(model), "frames": frames, "conf": {**confs["default"], **overrides}, "results": results}


def study_table(study: dict) -> str:
    def at(curve, n):
        return curve[n - 1] if n <= len(curve) else None

    rows = []
    for r in sorted(study["results"], key=lambda r: (-r["right_scan"]["clean"], -r["recall"]["clean"][0])):
        rc, rn = r["recall"]["clean"], r["recall"]["noisy"]
        rows.append([r["grid_step"], r["voxel_size"], r["dictionary"], r["norm"], at(rc, 1), at(rc, 5), at(rn, 10), r["right_scan"]["clean"],
                     r["right_scan"]["noisy"], at(r["recall"].get("oracle", [None]), 1)])  # fmt: skip
    chance = study["results"][0]
    head = ["grid px", "voxel m", "dictionary", "norm", "r@1", "r@5", "noisy r@10", "right scan", "right scan noisy", "oracle r@1"]
    note = f"chance: r@1 {chance['recall']['chance'][0]:.3f}, r@5 {at(chance['recall']['chance'], 5)}, right scan {chance['right_scan']['chance']:.3f}"
    return format_table(head, rows) + "\n" + note


def plot_study(study: dict, path: str | Path) -> Path:
    """PNG: recall@N of clean queries for every combination of the study (and chance)."""
    curves = {f"{r['dictionary']}, {r['norm']}, grid {r['grid_step']} px, voxel {r['voxel_size']:g} m": r["recall"]["clean"] for r in study["results"]}
    if study["results"]:
        curves["chance"] = study["results"][0]["recall"]["chance"]
    return plot_recall_at_k(curves, path, f"place study: {len(study['results'])} combinations", xlabel="N (top-N submaps)")


def main(args: argparse.Namespace) -> dict:
    frames = args.frames if args.frames else None
    if isinstance(frames, list):
        frames = [None if f in ("all", ":") else f for f in frames]
        frames = frames[0] if len(frames) == 1 else frames
    overrides = {k: getattr(args, k) for k in ("submap_frames", "submap_stride", "query_every", "query_offset") if getattr(args, k, None) is not None}
    overrides["oracle"] = not args.no_oracle
    study = run_study(list(args.scan), args.model, frames, list(args.vocabulary_data), args.words, args.grid_steps, args.voxel_sizes, args.rows,
                      args.seed, args.threads, not args.quiet, **overrides)  # fmt: skip
    out = Path(args.out)
    write_json(out / "place_study.json", study)
    write_plots({plot_path(out / "place_study.json", "recall"): lambda p: plot_study(study, p)})
    print(study_table(study))
    print(f"wrote {out / 'place_study.json'}")
    return study
