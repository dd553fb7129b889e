"""``lcd eval place-recognition``: 2D-3D place recognition, the LCD paper's retrieval experiment.

Protocol (one RGB-D scan with poses):

- Query frames: every ``query_every``-th usable frame (finite pose, inside ``--frames``),
  starting at ``query_offset``. They never enter a submap.
- Submaps: windows of ``submap_frames`` consecutive frame indices, one starting every
  ``submap_stride`` frames (the default 100 / 50 makes every frame part of two submaps;
  a last window is added so the scan's end is covered). A window's usable non-query
  frames are back-projected (every ``cloud_stride``-th pixel, depth up to ``max_depth``)
  into one coloured world cloud, voxel-downsampled to ``cloud_voxel`` (mean xyz and rgb
  per voxel).
- Submap descriptors with the service's own pipeline (:func:`lcd.describe.describe_map`):
  one keypoint per ``voxel_size`` voxel (at most ``max_keypoints``, seeded subsample), 3D
  patches of the cloud, the bundle's point encoder; VLAD (:mod:`lcd.vlad`) with a
  ``clusters``-word dictionary fitted on the first submap, as the service's store does.
- Query descriptors with the service's pipeline (:func:`lcd.describe.describe_grid`): 2D
  patches of ``patch_size`` px on a ``grid_step`` px grid (no depth), the patch encoder,
  VLAD, ranked by inner product (the store's exact search) for the top ``max_n`` submaps.
- Ground truth: a submap is a positive for a query when one of its frames lies within
  ``position_m`` (0.5 m) and ``angle_deg`` (30 degrees) of the query's pose. A query is
  correct at N when one of its N best submaps is a positive; recall@N is the share of
  correct queries among the queries that have a positive at all (the others are counted
  and left out). Chance: the expected recall@N of a uniformly random ranking,
  1 - C(S - P, N) / C(S, N) for a query with P positives among S submaps, averaged.
- Noise: the same queries again with Gaussian noise (sigma ``noise`` on [0, 1] colours,
  clipped, re-quantised to uint8 as a client would send them), seeded per frame.

The encoders are any object with ``patches(images (N, 64, 64, 3)) -> (N, D)``,
``points(points (N, 1024, 6)) -> (N, D)`` and ``name`` (by default the bundle's ONNX
graphs through :func:`lcd.evaluation.common.load_encoders`), so tests can plug in others;
:func:`encode_of` turns them into the pipelines' ``encode(graph, rows)``.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import lcd
from lcd.bundle import ModelSpec
from lcd.describe import describe_grid, describe_map
from lcd.scans import Scan, open_scan, parse_frames
from lcd.vlad import fit_dictionary, vlad
from lcd.evaluation.common import EvalError, load_encoders, format_table, frames_str, pyplot, save_figure, voxel_downsample, write_json

confs = {
    # submaps: 100-frame windows every 50 frames; queries: every 10th frame; service defaults for
    # the keypoint grid (0.15 m, <= 2048), the 64-word dictionary and the 2D search grid (64 px every 32 px)
    "default": {
        "submap_frames": 100, "submap_stride": 50, "query_every": 10, "query_offset": 5,
        "cloud_stride": 4, "cloud_voxel": 0.01, "max_depth": 4.0,
        "voxel_size": lcd.RADIUS, "max_keypoints": 2048, "clusters": 64,
        "grid_step": 32, "patch_size": 64, "max_n": 25, "noise": 0.1,
        "position_m": 0.5, "angle_deg": 30.0,
    },
}  # fmt: skip
TABLE_NS = (1, 5, 10, 25)


# --------------------------------------------------------------------------- frames and submaps
@dataclass
class Split:
    """Which frames are queries and which frames each submap fuses (frame indices of the scan)."""

    queries: np.ndarray
    windows: list[np.ndarray] = field(default_factory=list)
    starts: list[int] = field(default_factory=list)


def split_frames(usable: np.ndarray, submap_frames: int, submap_stride: int, query_every: int, query_offset: int = 0) -> Split:
    """Hold out every ``query_every``-th usable frame as a query; fuse the rest in windows.

    usable: (F,) sorted frame indices (finite poses, inside the frame range).
    Windows cover ``submap_frames`` consecutive indices, one every ``submap_stride``, from
    the first usable index, plus a last one ending at the last usable index if the
    stride left the end uncovered; windows left without frames are dropped.
    """
    usable = np.asarray(usable, np.int64)
    for value, name in ((submap_frames, "submap_frames"), (submap_stride, "submap_stride"), (query_every, "query_every")):
        if value < 1:
            raise EvalError(f"{name} must be >= 1, got {value}")
    if not 0 <= query_offset < query_every:
        raise EvalError(f"query_offset must be in [0, query_every), got {query_offset} with query_every {query_every}")
    if len(usable) < 2:
        raise EvalError(f"need at least 2 usable frames (finite pose, inside --frames), got {len(usable)}")
    is_query = (np.arange(len(usable)) % query_every) == query_offset
    queries, db = usable[is_query], usable[~is_query]
    first, last = int(usable[0]), int(usable[-1])
    starts = list(range(first, max(first, last - submap_frames + 1) + 1, submap_stride))
    if starts[-1] + submap_frames <= last:
        starts.append(last - submap_frames + 1)
    split = Split(queries=queries)
    for s in starts:
        members = db[(db >= s) & (db < s + submap_frames)]
        if len(members):
            split.windows.append(members)
            split.starts.append(s)
    if not len(queries) or not split.windows:
        raise EvalError(f"{len(usable)} usable frames give {len(queries)} queries and {len(split.windows)} submaps; need at least one of each")
    return split


def frame_cloud(frame, stride: int = 1, max_depth: float | None = None) -> np.ndarray:
    """:func:`lcd.patches.cloud_from_frame` computed on the kept pixels only, with elementwise
    arithmetic instead of an (N, 3) x (3, 3) BLAS product (which a busy machine's threaded
    OpenBLAS turns from milliseconds into a large share of a second per frame).

    Returns (M, 6) float32: world xyz in metres + rgb in [0, 1], the same points in the same order.
    """
    if stride < 1:
        raise EvalError(f"cloud stride must be >= 1, got {stride}")
    intr = frame.intrinsics
    z = frame.depth[::stride, ::stride].astype(np.float32)
    mask = z > 0
    if max_depth is not None:
        mask &= z <= max_depth
    vv, uu = np.nonzero(mask)
    zz = z[vv, uu]
    x = (uu * stride).astype(np.float32) - np.float32(intr.cx)
    y = (vv * stride).astype(np.float32) - np.float32(intr.cy)
    cam = (zz * (x / np.float32(intr.fx)), zz * (y / np.float32(intr.fy)), zz)
    T = np.asarray(frame.pose, np.float64)
    world = [T[i, 0] * cam[0] + T[i, 1] * cam[1] + T[i, 2] * cam[2] + T[i, 3] for i in range(3)]
    rgb = frame.color[::stride, ::stride][vv, uu].astype(np.float64) / 255.0
    return np.concatenate([np.stack(world, axis=1), rgb], axis=1).astype(np.float32)


def fuse_cloud(
    scan: Scan, frames: np.ndarray, cloud_stride: int = 4, cloud_voxel: float = 0.01, max_depth: float | None = 4.0, every: int = 10, cache: dict | None = None
) -> np.ndarray:
    """One voxel-downsampled world cloud (M, 6) float32 (xyz metres, rgb in [0, 1]) of several frames.

    Each frame's cloud is downsampled to ``cloud_voxel`` first (kept in ``cache``, frame
    index -> cloud, when given: overlapping windows share frames), the union again every
    ``every`` frames and at the end, so memory stays near the size of the result.
    """
    acc = np.zeros((0, 6), np.float32)
    batch = []
    for k, f in enumerate(frames):
        f = int(f)
        cloud = cache.get(f) if cache is not None else None
        if cloud is None:
            cloud = voxel_downsample(frame_cloud(scan.frame(f), stride=cloud_stride, max_depth=max_depth), cloud_voxel)
            if cache is not None:
                cache[f] = cloud
        batch.append(cloud)
        if len(batch) == every or k == len(frames) - 1:
            acc = voxel_downsample(np.concatenate([acc, *batch]), cloud_voxel)
            batch = []
    return acc


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angles (A, B) in degrees between rotations Ra (A, 3, 3) and Rb (B, 3, 3)."""
    trace = np.einsum("aij,bij->ab", Ra, Rb)  # trace(Ra^T Rb)
    return np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))


def positives(query_poses: np.ndarray, submap_poses: list[np.ndarray], position_m: float = 0.5, angle_deg: float = 30.0) -> np.ndarray:
    """(Q, S) bool: submap s holds a frame within position_m metres and angle_deg degrees of query q.

    query_poses: (Q, 4, 4) camera-to-world; submap_poses: S arrays (F_s, 4, 4).
    """
    query_poses = np.asarray(query_poses, np.float64)
    if query_poses.ndim != 3 or query_poses.shape[1:] != (4, 4):
        raise EvalError(f"query_poses must have shape (Q, 4, 4), got {query_poses.shape}")
    out = np.zeros((len(query_poses), len(submap_poses)), bool)
    for s, poses in enumerate(submap_poses):
        poses = np.asarray(poses, np.float64)
        dist = np.linalg.norm(query_poses[:, None, :3, 3] - poses[None, :, :3, 3], axis=2)
        ang = rotation_angle_deg(query_poses[:, :3, :3], poses[:, :3, :3])
        out[:, s] = ((dist <= position_m) & (ang <= angle_deg)).any(axis=1)
    return out


# --------------------------------------------------------------------------- metrics
def recall_at_n(ranked_positive: np.ndarray) -> np.ndarray:
    """Recall@N for N = 1..K: ranked_positive (Q, K) bool, entry [q, r] = the r-th ranked submap of query q is a positive.

    Returns (K,) float64: the share of queries with a positive among their first N.
    """
    r = np.asarray(ranked_positive, bool)
    if r.ndim != 2 or r.shape[0] == 0 or r.shape[1] == 0:
        raise EvalError(f"ranked_positive must have shape (Q >= 1, K >= 1), got {r.shape}")
    return np.logical_or.accumulate(r, axis=1).mean(axis=0)


def chance_recall(num_positives: np.ndarray, num_submaps: int, max_n: int) -> np.ndarray:
    """Expected recall@N (N = 1..max_n) of a uniformly random ranking of num_submaps submaps.

    num_positives: (Q,) positives per query (each in [1, num_submaps]). For P positives the
    chance that none is among the first N is prod_{i<N} (S - P - i) / (S - i).
    """
    p = np.asarray(num_positives, np.float64)
    s = int(num_submaps)
    if p.ndim != 1 or not len(p) or p.min() < 1 or p.max() > s or not 1 <= max_n <= s:
        raise EvalError(f"need 1 <= positives <= {s} submaps for every query and 1 <= max_n <= {s}, got positives in [{p.min() if len(p) else None}, {p.max() if len(p) else None}] and max_n {max_n}")
    i = np.arange(max_n, dtype=np.float64)
    miss = np.cumprod(np.clip((s - p[:, None] - i[None]) / (s - i[None]), 0.0, 1.0), axis=1)
    return (1.0 - miss).mean(axis=0)


def add_noise(color: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Gaussian noise of std ``sigma`` on an (H, W, 3) uint8 image seen as [0, 1]; clipped, back to uint8."""
    x = color.astype(np.float32) / 255.0 + rng.normal(0.0, sigma, color.shape).astype(np.float32)
    return np.round(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


# --------------------------------------------------------------------------- descriptors
def _spec(encoders) -> ModelSpec:
    """The model facts the pipelines need: the bundle's, or the defaults for plugged-in encoders."""
    bundle = getattr(encoders, "bundle", None)
    return bundle.spec if bundle is not None else ModelSpec(0, lcd.PATCH_SIZE, lcd.NUM_POINTS, lcd.RADIUS)


def encode_of(encoders):
    """The pipelines' ``encode(graph, rows)`` over an object with ``patches`` / ``points``."""
    methods = {"patch_encoder": encoders.patches, "point_encoder": encoders.points}

    def encode(graph: str, rows: np.ndarray) -> np.ndarray:
        return np.asarray(methods[graph](rows), np.float32)

    return encode


def cloud_descriptors(encoders, cloud: np.ndarray, voxel_size: float, max_keypoints: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A submap's point descriptors (L, D) and keypoints (L, 3) float32: :func:`lcd.describe.describe_map`, as ``POST /submaps``."""
    spec = _spec(encoders)
    if spec.descriptor_dim == 0:  # plugged-in encoders: learn D from one patch
        spec = ModelSpec(encoders.points(np.zeros((1, spec.num_points, 6), np.float32)).shape[1], spec.patch_size, spec.num_points, spec.radius)
    return describe_map(encode_of(encoders), spec, cloud, voxel_size, max_keypoints, seed=seed)


def image_descriptors(encoders, color: np.ndarray, grid_step: int, patch_size: int) -> np.ndarray:
    """A query image's descriptors (K, D): :func:`lcd.describe.describe_grid`, as ``POST /submaps/search``."""
    spec = _spec(encoders)
    if spec.descriptor_dim == 0:
        spec = ModelSpec(encoders.patches(np.zeros((1, spec.patch_size, spec.patch_size, 3), np.float32)).shape[1], spec.patch_size, spec.num_points, spec.radius)
    try:
        return describe_grid(encode_of(encoders), spec, color, grid_step, patch_size)
    except ValueError as exc:
        raise EvalError(str(exc)) from None


# --------------------------------------------------------------------------- the evaluation
def evaluate_place_recognition(
    scan: str | Path | Scan,
    model: str | Path | None = None,
    *,
    encoders=None,
    frames: slice | str | None = None,
    seed: int = 0,
    threads: int | None = None,
    progress: bool = False,
    **overrides,
) -> dict:
    """Recall@N of 2D-3D place recognition on one scan (see the module docstring).

    scan: a scan folder or an opened :class:`lcd.scans.Scan`; model: a bundle folder, or
    ``encoders`` given directly; overrides: keys of ``confs["default"]``.
    Returns ``{"scan", "frames", "model", "conf", "submaps": [...], "queries": {...}, "ns",
    "recall": {"clean", "noisy", "chance"} (lists over N = 1..K), "index", "seconds"}``.
    """
    t0 = time.perf_counter()
    import faiss

    threads_before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)  # as the service (faiss_threads = 1): one query at a time gains nothing from more
    try:
        return _evaluate(scan, model, encoders, frames, seed, threads, progress, overrides, t0)
    finally:
        faiss.omp_set_num_threads(threads_before)


def _evaluate(scan, model, encoders, frames, seed, threads, progress, overrides, t0) -> dict:
    bad = sorted(set(overrides) - set(confs["default"]))
    if bad:
        raise EvalError(f"unknown settings {bad}; known: {sorted(confs['default'])}")
    conf = {**confs["default"], **overrides}
    if conf["noise"] < 0 or conf["max_n"] < 1:
        raise EvalError(f"need noise >= 0 and max_n >= 1, got {conf['noise']} and {conf['max_n']}")
    if encoders is None:
        if model is None:
            raise EvalError("evaluate_place_recognition needs a model bundle or encoders")
        encoders = load_encoders(model, threads=threads)
    sc = scan if isinstance(scan, Scan) else open_scan(scan)
    frames = parse_frames(frames) if isinstance(frames, str) else frames
    idx = np.arange(len(sc))
    if frames is not None:
        idx = idx[frames]
    split = split_frames(idx[sc.valid[idx]], conf["submap_frames"], conf["submap_stride"], conf["query_every"], conf["query_offset"])
    say = (lambda msg: print(msg, file=sys.stderr, flush=True)) if progress else (lambda msg: None)

    submaps = []
    centers, vlads = None, []
    cache: dict[int, np.ndarray] = {}
    for k, (start, members) in enumerate(zip(split.starts, split.windows)):
        t = time.perf_counter()
        sid = f"submap-{start:06d}"
        cloud = fuse_cloud(sc, members, conf["cloud_stride"], conf["cloud_voxel"], conf["max_depth"], cache=cache)
        later = split.starts[k + 1] if k + 1 < len(split.starts) else np.inf
        for f in [f for f in cache if f < later]:  # no later window holds these frames
            del cache[f]
        desc, _ = cloud_descriptors(encoders, cloud, conf["voxel_size"], conf["max_keypoints"], seed) if len(cloud) else (np.zeros((0, 0)), None)
        if len(desc) == 0:
            raise EvalError(f"{sid} (frames {members[0]}..{members[-1]}) has no 3D patch with enough points (valid depth within {conf['max_depth']} m?)")
        info = {"id": sid, "first_frame": int(members[0]), "last_frame": int(members[-1]), "num_frames": len(members), "num_points": len(cloud), "num_descriptors": len(desc)}
        if centers is None:  # the store's rule: the dictionary comes from the first submap
            if len(desc) < conf["clusters"]:
                raise EvalError(f"the first submap has {len(desc)} descriptors; the {conf['clusters']}-word VLAD dictionary needs at least that many (lower voxel_size or clusters)")
            centers = fit_dictionary(desc, conf["clusters"], seed)
        vlads.append(vlad(desc, centers))
        info["seconds"] = time.perf_counter() - t
        submaps.append(info)
        say(f"submap {k + 1}/{len(split.windows)} {sid}: {len(members)} frames, {len(cloud)} points, {len(desc)} descriptors ({info['seconds']:.1f} s)")
    t_submaps = time.perf_counter() - t0

    ids = [s["id"] for s in submaps]
    database = np.stack(vlads)  # (S, C * D): exact inner-product search, as the store below its IVF threshold
    pos = positives(sc.poses[split.queries], [sc.poses[w] for w in split.windows], conf["position_m"], conf["angle_deg"])
    k_max = min(conf["max_n"], len(ids))
    ranked = {"clean": [], "noisy": []}
    t = time.perf_counter()
    for q, f in enumerate(split.queries):
        color = sc.color(int(f))
        images = {"clean": color, "noisy": add_noise(color, conf["noise"], np.random.default_rng([seed, int(f)]))}
        for kind, image in images.items():
            scores = database @ vlad(image_descriptors(encoders, image, conf["grid_step"], conf["patch_size"]), centers)
            best = np.argsort(-scores, kind="stable")[:k_max]
            ranked[kind].append(pos[q, best])
        if progress and (q + 1) % 10 == 0:
            say(f"queries {q + 1}/{len(split.queries)} ({time.perf_counter() - t:.1f} s)")
    t_queries = time.perf_counter() - t
    index_info = {"kind": "flat", "size": len(ids), "dim": int(database.shape[1])}

    has_pos = pos.any(axis=1)
    if not has_pos.any():
        raise EvalError(f"no query has a submap within {conf['position_m']} m and {conf['angle_deg']} degrees; the protocol cannot score this scan")
    recall = {kind: recall_at_n(np.stack(rows)[has_pos]) for kind, rows in ranked.items()}
    recall["chance"] = chance_recall(pos.sum(axis=1)[has_pos], len(ids), k_max)

    def first_rank(rows):
        return [int(np.argmax(r)) + 1 if r.any() else None for r in rows]

    return {
        "scan": str(sc.root),
        "frames": frames_str(frames),
        "model": str(getattr(getattr(encoders, "bundle", None), "root", getattr(encoders, "name", ""))),
        "model_name": str(getattr(encoders, "name", "")),
        "conf": conf,
        "seed": seed,
        "submaps": submaps,
        "num_submaps": len(ids),
        "queries": {
            "frames": split.queries.tolist(),
            "num_positives": pos.sum(axis=1).tolist(),
            "evaluated": int(has_pos.sum()),
            "without_positive": int((~has_pos).sum()),
            "first_positive_rank": {kind: first_rank(rows) for kind, rows in ranked.items()},
        },
        "ns": list(range(1, k_max + 1)),
        "recall": {kind: v.tolist() for kind, v in recall.items()},
        "index": index_info,
        "seconds": {"submaps": t_submaps, "queries": t_queries, "total": time.perf_counter() - t0},
    }


def recall_row(result: dict, kind: str, ns=TABLE_NS) -> list:
    """recall@N of one curve at the table's N (None where N exceeds the number of submaps)."""
    curve = result["recall"][kind]
    return [curve[n - 1] if n <= len(curve) else None for n in ns]


def table(result: dict) -> str:
    """The printed table of :func:`evaluate_place_recognition`'s result."""
    sigma = result["conf"]["noise"]
    rows = [["clean queries"] + recall_row(result, "clean"), [f"noisy queries (sigma {sigma:g})"] + recall_row(result, "noisy"), ["chance (random ranking)"] + recall_row(result, "chance")]
    q = result["queries"]
    note = (
        f"{q['evaluated']} queries ({q['without_positive']} without a positive left out) against {result['num_submaps']} submaps "
        f"({result['conf']['submap_frames']} frames every {result['conf']['submap_stride']}); a hit is a submap with a frame within "
        f"{result['conf']['position_m']:g} m and {result['conf']['angle_deg']:g} deg; '-': N above the number of submaps; index: {result['index']['kind']}"
    )
    return format_table(["queries", *(f"recall@{n}" for n in TABLE_NS)], rows) + "\n" + note


def plot_recall(result: dict, path: str | Path) -> Path:
    """PNG of recall@N for clean and noisy queries and the chance level."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ns = result["ns"]
    styles = {"clean": ("C0", "-", "clean queries"), "noisy": ("C1", "-", f"noisy queries (sigma {result['conf']['noise']:g})"), "chance": ("0.5", "--", "chance")}
    for kind, (color, ls, label) in styles.items():
        ax.plot(ns, result["recall"][kind], color=color, linestyle=ls, marker="o" if len(ns) <= 30 else None, markersize=3, label=label)
    ax.set(xlabel="N (top-N submaps)", ylabel="recall@N", ylim=(0, 1.02), xlim=(1, max(ns[-1], 2)),
           title=f"2D-3D place recognition: {result['model_name']}, {result['num_submaps']} submaps")  # fmt: skip
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return save_figure(fig, path)


def main(args: argparse.Namespace) -> dict:
    """``lcd eval place-recognition``: evaluate, print the table, write place_recognition.json and place_recognition.png."""
    overrides = {k: getattr(args, k) for k in confs["default"] if getattr(args, k, None) is not None}
    result = evaluate_place_recognition(args.scan, args.model, frames=args.frames, seed=args.seed, threads=args.threads, progress=not args.quiet, **overrides)
    out = Path(args.out)
    result["files"] = {"json": str(out / "place_recognition.json"), "plot": str(out / "place_recognition.png")}
    write_json(out / "place_recognition.json", result)
    plot_recall(result, out / "place_recognition.png")
    print(table(result))
    s = result["seconds"]
    print(f"{result['num_submaps']} submaps and {len(result['queries']['frames'])} queries from {args.scan} in {s['total']:.1f} s "
          f"(submaps {s['submaps']:.1f} s, queries {s['queries']:.1f} s); wrote {out / 'place_recognition.json'} and {out / 'place_recognition.png'}")  # fmt: skip
    return result

