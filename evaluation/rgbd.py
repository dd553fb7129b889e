"""``lcd eval localization --protocol rgbd-clouds``: RGB-D frames localized in maps of bare clouds (no images).

The service's pipeline, end to end, on one or more scans (rooms) pooled into one map:

1. **queries**: ``queries`` frames evenly spaced over each scan's range (finite poses); each one and its neighbours
   within ``exclude`` frames never enter the map;
2. **map**: every scan's other frames cut into submaps as ``lcd map build`` cuts them
   (:func:`lcd.scans.plan_submaps`), each fused (:func:`lcd.maps.build_submap`) and kept **as a bare cloud**: the LCD
   descriptors of its voxel grid and its registration cloud (``cloud_voxel``), no keyframes, no features, exactly what
   ``POST /submaps`` stores for a cloud; VLADs over the bundle's vocabulary, exact inner-product search;
3. **each query**: its colour image, depth and intrinsics through :func:`lcd.relocalize.relocalize` with
   - ``lcd``: the 2D-3D route (LCD 2D patches at the depth's footprint, PnP), retrieval by the image;
   - ``registration``: the depth cloud registered to each candidate (:mod:`lcd.rgbd`), with the candidates retrieved
     by the image, by the query's cloud, or both fused;
   - ``registration`` against the **oracle** submap (the one holding the keyframe nearest the true camera), with both
     hypothesis sources and with each alone (``lcd`` only, ``fpfh`` only): what matching costs apart from retrieval.

Scores per method as :func:`lcd.evaluation.localization.summarize` computes them, plus each retrieval's recall (the
oracle submap first, or among the candidates) and the right room's share at top 1.
"""

from __future__ import annotations

import copy
import sys
import time
from pathlib import Path

import numpy as np

from lcd.localize import pose_error
from lcd.maps import confs as map_confs
from lcd.relocalize import SEARCH_PATCH_PX, RGBDQuery, localize_in_map, retrieve, retrieve_rgbd
from lcd.rgbd import confs as rgbd_confs
from lcd.scans import open_scan, parse_frames, plan_submaps
from lcd.vlad import vlad
from lcd.evaluation.common import EvalError, format_table, frames_str, load_encoders, settings
from lcd.evaluation.localization import query_frames, summarize
from lcd.evaluation.relocalization import build_maps, oracle_submap

confs = {
    "default": {
        "queries": 10,
        "exclude": 10,
        "submap_frames": 30,  # lcd map build's defaults
        "overlap": 10,
        "keyframe_stride": 3,
        "candidates": 3,  # the service's LCD_LOCALIZE_CANDIDATES
        "voxel_size": map_confs["default"]["voxel_size"],
        "max_keypoints": map_confs["default"]["max_keypoints"],
        "max_patch_points": map_confs["default"]["max_patch_points"],
        "cloud_voxel": rgbd_confs["default"]["cloud_voxel"],  # the service's submap_cloud_voxel
        "grid_step": 32,
        "search_patch": SEARCH_PATCH_PX,  # the service's search_patch_px
        "query_keypoints": 1024,
        "enough_fitness": 0.8,  # the service's localize_enough_fitness
        "clusters": 64,
        "thresholds": ((0.25, 10.0), (0.1, 5.0), (0.05, 5.0)),
    },
}

RETRIEVED = ("image", "cloud", "fused")


def _log(quiet: bool, msg: str) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def cloud_maps(scans: list, enc, conf: dict, held: list[set[int]], seed: int = 0, quiet: bool = True):
    """Bare-cloud submaps of every scan minus its held frames: ({id: MapData}, {id: room index}, per room its plans and
    ids, VLADs (S, D), the dictionary)."""
    maps, room_of, plans_of, vlads = {}, {}, [], []
    centers = None
    for r, s in enumerate(scans):
        usable = [i for i in range(len(s)) if s.valid[i] and i not in held[r]]
        if not usable:
            raise EvalError(f"{s.name}: no frame is left for the map; ask for fewer --queries or a smaller --exclude")
        plans = plan_submaps(usable, conf["submap_frames"], conf["overlap"], conf["keyframe_stride"])
        room, _, room_vlads, centers = build_maps(s, enc, plans, conf, seed, quiet, features=False, centers=centers, prefix=f"{r}-{s.name}")
        ids = list(room)
        maps.update(room)
        room_of.update({sid: r for sid in ids})
        vlads += room_vlads
        plans_of.append((plans, ids))
    return maps, room_of, plans_of, np.stack(vlads), centers


def evaluate_rgbd(scans: list[str | Path], model: str | Path, *, frames: slice | str | None = None, conf: dict | None = None, seed: int = 0,
                  threads: int | None = None, quiet: bool = True) -> dict:  # fmt: skip
    """The protocol of the module docstring; ``frames`` applies to the first scan (the others give all their frames).

    Returns ``{"scans", "frames", "conf", "submaps", "queries": [{"scan", "frame", "oracle", "retrieved": {kind: [[id, score]]},
    "methods": {name: row}}], "methods": {name: summarize(...)}, "retrieval": {kind: {"recall@1", "recall@k", "room@1"}},
    "order", "model", "seconds"}``.
    """
    t0 = time.perf_counter()
    conf = settings(confs["default"], conf)
    frames = parse_frames(frames) if isinstance(frames, str) else frames
    opened = [open_scan(p) for p in scans]
    enc = load_encoders(model, threads=threads)
    spec = enc.spec
    queries = [query_frames(s.valid, frames if r == 0 else None, conf["queries"]) for r, s in enumerate(opened)]
    held = [{i for q in qs for i in range(q - conf["exclude"], q + conf["exclude"] + 1)} for qs in queries]
    for r, s in enumerate(opened):  # outside --frames (first scan) nothing is held: the map is the whole scan minus the queries
        if r == 0 and frames is not None:
            idx = np.arange(len(s))
            held[0] |= set(range(len(s))) - set(idx[frames].tolist())
    t = time.perf_counter()
    maps, room_of, plans_of, database, centers = cloud_maps(opened, enc, conf, held, seed, quiet)
    t_map = time.perf_counter() - t
    ids = list(maps)

    def search(descriptors: np.ndarray, k: int) -> list[dict]:
        scores = database @ vlad(descriptors, centers)
        order = np.argsort(-scores, kind="stable")[:k]
        return [{"id": ids[i], "score": float(scores[i])} for i in order]

    names = ["lcd", *(f"registration ({k} retrieval)" for k in RETRIEVED), "registration (oracle retrieval)",
             "registration, lcd only (oracle)", "registration, fpfh only (oracle)"]  # fmt: skip
    rows: dict[str, list[dict]] = {n: [] for n in names}
    hits = {k: {"top1": 0, "topk": 0, "room1": 0} for k in RETRIEVED}
    per_query = []
    options = {"enough_fitness": conf["enough_fitness"], "max_keypoints": conf["query_keypoints"], "seed": seed}
    for r, s in enumerate(opened):
        plans, room_ids = plans_of[r]
        for q in queries[r]:
            frame = s.frame(q)
            depth = frame.depth
            oracle = room_ids[oracle_submap(frame.pose, plans, s.poses)]
            rgbd = RGBDQuery(enc, spec, frame.color, depth, frame.intrinsics, None, seed)
            cands = {"image": retrieve(enc, spec, frame.color, search, conf["candidates"], conf["grid_step"], conf["search_patch"])}
            for kind in ("cloud", "fused"):
                cands[kind] = retrieve_rgbd(enc, spec, frame.color, rgbd, search, conf["candidates"], kind, conf["grid_step"], conf["search_patch"])
            for kind, cs in cands.items():
                hits[kind]["top1"] += bool(cs) and cs[0][0] == oracle
                hits[kind]["topk"] += oracle in [c[0] for c in cs]
                hits[kind]["room1"] += bool(cs) and room_of[cs[0][0]] == r
            res = {}
            for name in names:
                tq = time.perf_counter()
                if name == "lcd":
                    loc = localize_in_map(enc, spec, frame.color, frame.intrinsics, cands["image"], maps.__getitem__, "lcd", depth=depth, **options)
                else:
                    q_rgbd = rgbd
                    if " only" in name:  # the same query features, one hypothesis source
                        q_rgbd = copy.copy(rgbd)
                        q_rgbd.conf = {**rgbd.conf, "sources": (name.split(", ")[1].split(" ")[0],)}
                    kind = name.split("(")[1].split(" ")[0]
                    tried = cands[kind] if kind in cands else [(oracle, None)]
                    loc = localize_in_map(enc, spec, frame.color, frame.intrinsics, tried, maps.__getitem__, "registration", depth=depth,
                                          rgbd=q_rgbd, **options)  # fmt: skip
                rot, trans = pose_error(loc.pose, frame.pose) if loc.success else (None, None)
                res[name] = {"success": bool(loc.success), "rotation_deg": rot, "translation_m": trans, "matches": loc.num_matches, "inliers": loc.num_inliers,
                             "match_precision": None, "fitness": loc.fitness, "inlier_rmse": loc.inlier_rmse, "reason": loc.reason, "submap": loc.submap_id,
                             "right_room": loc.submap_id is not None and room_of.get(loc.submap_id) == r, "seconds": time.perf_counter() - tq}  # fmt: skip
                rows[name].append(res[name])
            per_query.append({"scan": s.name, "frame": q, "oracle": oracle, "retrieved": {k: [[i, sc] for i, sc in v] for k, v in cands.items()},
                              "methods": res})  # fmt: skip
            _log(quiet, f"{s.name} frame {q}: " + ", ".join(f"{n}: {'ok' if x['success'] else 'fail'}" for n, x in res.items()))
    n = len(per_query)
    k = conf["candidates"]
    return {
        "scans": [str(p) for p in scans], "frames": frames_str(frames), "conf": {**conf, "thresholds": [list(x) for x in conf["thresholds"]]},
        "submaps": [{"id": sid, "room": room_of[sid], "points": len(maps[sid].cloud), "descriptors": len(maps[sid].descriptors)} for sid in ids],
        "queries": per_query, "methods": {name: summarize(x, conf["thresholds"]) for name, x in rows.items()},
        "retrieval": {kind: {"recall@1": h["top1"] / n, f"recall@{k}": h["topk"] / n, "room@1": h["room1"] / n} for kind, h in hits.items()},
        "order": names, "model": str(enc.bundle.root), "seconds": {"map": t_map, "total": time.perf_counter() - t0},
    }  # fmt: skip


def table(result: dict) -> str:
    """The printed table of :func:`evaluate_rgbd`'s result."""
    ths = result["conf"]["thresholds"]
    keys = [f"{m:g}m_{d:g}deg" for m, d in ths]
    header = ["method", *(f"loc@{m:g}m,{d:g}deg" for m, d in ths), "med rot (deg)", "med trans (m)", "s / query"]
    rows = []
    for name in result["order"]:
        m = result["methods"][name]
        rows.append([name, *(m["localized"][k] for k in keys), m["median_rotation_deg"], m["median_translation_m"], f"{m['seconds'] / max(m['queries'], 1):.2f}"])
    r = result["retrieval"]
    note = (f"{len(result['queries'])} RGB-D queries (+-{result['conf']['exclude']} frames left out of the map); map of {len(result['submaps'])} "
            f"bare-cloud submaps from {len(result['scans'])} scan(s); retrieval: "
            + "; ".join(f"{kind} " + ", ".join(f"{a} {b:.2f}" for a, b in v.items()) for kind, v in r.items()))  # fmt: skip
    return format_table(header, rows) + "\n" + note


def plot_retrieval(result: dict, path: str | Path) -> Path:
    """PNG: recall@k of each retrieval (by the image, the query's cloud, both fused): the oracle submap among the top k."""
    from lcd.evaluation.common import plot_recall_at_k
    from lcd.evaluation.localization import retrieval_recall

    curves = {f"by the {kind}" if kind != "fused" else "fused": retrieval_recall(result["queries"], lambda q, k=kind: q["retrieved"][k]) for kind in RETRIEVED}
    return plot_recall_at_k(curves, path, f"retrieval: {len(result['queries'])} RGB-D queries, {len(result['submaps'])} submaps")


def main(args) -> dict:
    """``lcd eval localization --protocol rgbd-clouds``: evaluate, print the table, write rgbd_clouds.json and its plots
    (rgbd_clouds-errors.png: the error CDFs of every method; rgbd_clouds-retrieval.png: recall@k of each retrieval)."""
    from lcd.evaluation.common import plot_path, write_json, write_plots
    from lcd.evaluation.localization import plot_cdf

    conf = {"queries": args.queries, "exclude": args.exclude, "submap_frames": args.submap_frames, "overlap": args.overlap,
            "keyframe_stride": args.keyframe_stride, "candidates": args.candidates, "query_keypoints": args.max_keypoints}  # fmt: skip
    if args.submap_voxel is not None:
        conf["voxel_size"] = args.submap_voxel
    scans = [args.scan, *(getattr(args, "also_scan", None) or [])]
    result = evaluate_rgbd(scans, args.model, frames=args.frames, conf=conf, seed=args.seed, quiet=args.quiet)
    out = Path(args.out)
    result["files"] = {"json": str(out / "rgbd_clouds.json")}
    write_json(out / "rgbd_clouds.json", result)
    write_plots({plot_path(out / "rgbd_clouds.json", "errors"): lambda p: plot_cdf(result, p, f"RGB-D queries in bare clouds: {len(result['queries'])}"),
                 plot_path(out / "rgbd_clouds.json", "retrieval"): lambda p: plot_retrieval(result, p)})
    print(table(result))
    print(f"{len(result['queries'])} queries in {result['seconds']['total']:.1f} s (map {result['seconds']['map']:.1f} s); wrote {out / 'rgbd_clouds.json'}")
    return result
