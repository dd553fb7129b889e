"""``lcd eval place-recognition``: 2D-3D place recognition over several scans, the LCD paper's retrieval experiment.

"Which of my stored submaps was this photo taken in?", with distractors: every scan's
submaps go into one database, and each query must find its own scan's submaps among
the others'. Protocol (one or more RGB-D scans with poses):

- Query frames: every ``query_every``-th usable frame of each scan (finite pose, inside
  that scan's frame range), starting at ``query_offset``. They never enter a submap.
- Submaps: windows of ``submap_frames`` consecutive frame indices, one starting every
  ``submap_stride`` frames (a last window is added so the scan's end is covered). A
  window's usable non-query frames are back-projected (every ``cloud_stride``-th pixel,
  depth up to ``max_depth``) into one coloured cloud in the scan's world frame,
  voxel-downsampled to ``cloud_voxel``.
- Submap descriptors with the service's own pipeline (:func:`lcd.describe.describe_map`,
  as ``POST /submaps``): one keypoint per ``voxel_size`` voxel (at most ``max_keypoints``),
  3D patches cut in the axes the model was trained in (``model.json`` ``point_axes``:
  the cloud's own axes for a world model; the camera of the window's middle frame for a
  camera model, given as the request's ``axes``), the bundle's point encoder.
- Query descriptors with the service's pipeline (:func:`lcd.describe.describe_grid`, as
  ``POST /submaps/search``): patches of each ``patch_size`` side on its grid (one side on ``grid_step``; several,
  as the service's default 96 and 192 px, each on ``max(grid_step, side / 4)``: :func:`lcd.describe.grid_scales`).
- VLAD (:mod:`lcd.vlad`, power and intra normalisation unless turned off) over one
  dictionary: the bundle's vocabulary (``lcd export vocabulary``) when it has one, else
  the old store rule (fitted on the first submap), and exact inner-product ranking.
- Ground truth: a submap is a positive for a query when it is from the query's scan and
  one of its frames lies within ``position_m`` (0.5 m) and ``angle_deg`` (30 degrees) of
  the query's pose. recall@N: the share of queries with a positive among their N best
  (queries without any positive are counted and left out). Chance: the expected recall@N
  of a uniformly random ranking, 1 - C(S - P, N) / C(S, N), averaged. Right scan: the
  share of queries whose best submap is from their own scan (chance: that scan's share
  of the submaps).
- Noise: the same queries with Gaussian noise (sigma ``noise`` on [0, 1] colours,
  clipped, re-quantised to uint8), seeded per frame. Oracle: each query ranked by the
  VLAD of its own frame's true 3D patches (the same pipeline on its depth): the ceiling
  of the pipeline for this model, where 2D and 3D descriptors agreed perfectly.

:func:`describe_scans` computes every descriptor once; :func:`score` ranks them for one
dictionary and VLAD options, so a study of dictionaries costs no re-encoding. The
encoders are any object with ``patches(images (N, 64, 64, 3)) -> (N, D)``,
``points(points (N, 1024, 6)) -> (N, D)`` and ``name`` (by default the bundle's ONNX
graphs through :func:`lcd.evaluation.common.load_encoders`), so tests can plug in others.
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
from lcd.relocalize import SEARCH_PATCH_PX
from lcd.scans import Scan, open_scan, parse_frames
from lcd.vlad import fit_dictionary, vlad
from lcd.evaluation.common import EvalError, load_encoders, format_table, frames_str, pyplot, save_figure, voxel_downsample, write_json, write_plots

confs = {
    # submaps: 100-frame windows every 50 frames; queries: every 10th frame; service defaults for
    # the keypoint grid (0.15 m, <= 2048), the 64-word dictionary and the 2D search grid (64 px every 32 px)
    "default": {
        "submap_frames": 100, "submap_stride": 50, "query_every": 10, "query_offset": 5,
        "cloud_stride": 4, "cloud_voxel": 0.01, "max_depth": 4.0,
        "voxel_size": lcd.RADIUS, "max_keypoints": 2048, "clusters": 64,
        "grid_step": 32, "patch_size": SEARCH_PATCH_PX, "max_n": 25, "noise": 0.1,
        "position_m": 0.5, "angle_deg": 30.0,
        "dictionary": "auto", "power_norm": True, "intra_norm": True, "oracle": True,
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


def cloud_descriptors(encoders, cloud: np.ndarray, voxel_size: float, max_keypoints: int, seed: int = 0, axes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A submap's point descriptors (L, D) and keypoints (L, 3) float32: :func:`lcd.describe.describe_map`, as ``POST /submaps``
    (``axes``: the patch axes in the cloud's frame, as the request's ``axes``)."""
    spec = _spec(encoders)
    if spec.descriptor_dim == 0:  # plugged-in encoders: learn D from one patch
        spec = ModelSpec(encoders.points(np.zeros((1, spec.num_points, 6), np.float32)).shape[1], spec.patch_size, spec.num_points, spec.radius)
    return describe_map(encode_of(encoders), spec, cloud, voxel_size, max_keypoints, axes=axes, seed=seed)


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
@dataclass
class Described:
    """Every descriptor the scores need, computed once (so dictionaries and VLAD options are cheap to compare).

    submap_desc: S arrays (K_s, D); submap_scan: (S,) scan index; query_scan / query_frame: (Q,);
    query_desc: {"clean", "noisy", "oracle"} -> Q arrays (L_q, D) (the oracle: the query frame's own
    3D patches, the pipeline's ceiling); positives: (Q, S) bool (same scan, within the pose thresholds).
    """

    scans: list[str]
    submaps: list[dict]
    submap_desc: list[np.ndarray]
    submap_scan: np.ndarray
    query_scan: np.ndarray
    query_frame: np.ndarray
    query_desc: dict[str, list[np.ndarray]]
    positives: np.ndarray
    point_axes: str = "world"
    seconds: dict = field(default_factory=dict)


def _scan_label(sc: Scan, taken: set[str]) -> str:
    label = Path(sc.root).name or "scan"
    base, k = label, 2
    while label in taken:
        label, k = f"{base}-{k}", k + 1
    taken.add(label)
    return label


def _axes(kind: str, pose: np.ndarray, down: np.ndarray | None) -> np.ndarray | None:
    """The patch axes of a submap or an oracle query cut around a camera: None (the cloud's own) for world models."""
    if kind == "world":
        return None
    from lcd.pairs import patch_axes_for

    return patch_axes_for(kind, pose, down)


def describe_scans(scans, encoders, frames=None, conf: dict | None = None, seed: int = 0, say=lambda msg: None) -> Described:
    """Submaps and queries of every scan, described with the service's pipelines (see the module docstring).

    scans: scan folders or opened :class:`lcd.scans.Scan`; frames: None, one range for every scan,
    or one per scan (a slice, "a:b" or None).
    """
    conf = {**confs["default"], **(conf or {})}
    scans = [sc if isinstance(sc, Scan) else open_scan(sc) for sc in scans]
    if not isinstance(frames, (list, tuple)):
        frames = [frames] * len(scans)
    if len(frames) != len(scans):
        raise EvalError(f"give one frame range, or one per scan: {len(frames)} ranges for {len(scans)} scans")
    kind = _spec(encoders).point_axes
    labels: set[str] = set()
    kinds = ("clean", "noisy", "oracle") if conf["oracle"] else ("clean", "noisy")
    out = Described([], [], [], np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), {k: [] for k in kinds}, np.zeros((0, 0), bool), kind)
    submap_scan, query_scan, query_frame, windows_poses, query_poses = [], [], [], [], []
    t0 = time.perf_counter()
    for si, (sc, fr) in enumerate(zip(scans, frames)):
        label = _scan_label(sc, labels)
        out.scans.append(str(sc.root))
        fr = parse_frames(fr) if isinstance(fr, str) else fr
        idx = np.arange(len(sc))
        if fr is not None:
            idx = idx[fr]
        split = split_frames(idx[sc.valid[idx]], conf["submap_frames"], conf["submap_stride"], conf["query_every"], conf["query_offset"])
        down = None
        if kind == "gravity":
            from lcd.geometry import estimate_down

            down = estimate_down(sc.poses[sc.valid])
        cache: dict[int, np.ndarray] = {}
        for k, (start, members) in enumerate(zip(split.starts, split.windows)):
            t = time.perf_counter()
            sid = f"submap-{start:06d}" if len(scans) == 1 else f"{label}/submap-{start:06d}"
            cloud = fuse_cloud(sc, members, conf["cloud_stride"], conf["cloud_voxel"], conf["max_depth"], cache=cache)
            later = split.starts[k + 1] if k + 1 < len(split.starts) else np.inf
            for f in [f for f in cache if f < later]:  # no later window holds these frames
                del cache[f]
            reference = int(members[len(members) // 2])  # the submap's patch axes: its middle frame's camera (camera / gravity models)
            axes = _axes(kind, sc.poses[reference], down)
            desc, _ = cloud_descriptors(encoders, cloud, conf["voxel_size"], conf["max_keypoints"], seed, axes=axes) if len(cloud) else (np.zeros((0, 0)), None)
            if len(desc) == 0:
                raise EvalError(f"{sid} of {sc.root} (frames {members[0]}..{members[-1]}) has no 3D patch with enough points (valid depth within {conf['max_depth']} m?)")
            out.submaps.append({"id": sid, "scan": label, "first_frame": int(members[0]), "last_frame": int(members[-1]), "num_frames": len(members),
                                "axes_frame": reference, "num_points": len(cloud), "num_descriptors": len(desc), "seconds": time.perf_counter() - t})  # fmt: skip
            out.submap_desc.append(desc)
            submap_scan.append(si)
            windows_poses.append(sc.poses[members])
            say(f"{label}: submap {k + 1}/{len(split.windows)} {sid}: {len(members)} frames, {len(cloud)} points, {len(desc)} descriptors ({time.perf_counter() - t:.1f} s)")
        t = time.perf_counter()
        for q, f in enumerate(split.queries):
            frame = sc.frame(int(f))
            color = frame.color
            out.query_desc["clean"].append(image_descriptors(encoders, color, conf["grid_step"], conf["patch_size"]))
            noisy = add_noise(color, conf["noise"], np.random.default_rng([seed, si, int(f)]))
            out.query_desc["noisy"].append(image_descriptors(encoders, noisy, conf["grid_step"], conf["patch_size"]))
            if conf["oracle"]:
                own = voxel_downsample(frame_cloud(frame, stride=conf["cloud_stride"], max_depth=conf["max_depth"]), conf["cloud_voxel"])
                oracle = cloud_descriptors(encoders, own, conf["voxel_size"], conf["max_keypoints"], seed, axes=_axes(kind, sc.poses[int(f)], down))[0] if len(own) else np.zeros((0, 0))
                out.query_desc["oracle"].append(oracle)
            query_scan.append(si)
            query_frame.append(int(f))
            query_poses.append(sc.poses[int(f)])
            if (q + 1) % 10 == 0:
                say(f"{label}: queries {q + 1}/{len(split.queries)} ({time.perf_counter() - t:.1f} s)")
    out.submap_scan, out.query_scan, out.query_frame = np.array(submap_scan), np.array(query_scan), np.array(query_frame)
    pos = positives(np.stack(query_poses), windows_poses, conf["position_m"], conf["angle_deg"])
    out.positives = pos & (out.query_scan[:, None] == out.submap_scan[None, :])  # a submap of another scan is never a hit
    out.seconds = {"describe": time.perf_counter() - t0}
    return out


def choose_dictionary(described: Described, encoders, conf: dict, seed: int = 0) -> tuple[np.ndarray, str]:
    """The VLAD dictionary and where it came from: the bundle's vocabulary ("bundle"), or the store's
    old rule, fitted on the first submap ("first-submap"); "auto" takes the bundle's when there is one."""
    choice = conf["dictionary"]
    bundle = getattr(encoders, "bundle", None)
    vocabulary = bundle.vocabulary if bundle is not None else None
    if choice not in ("auto", "bundle", "first-submap"):
        raise EvalError(f"dictionary must be auto, bundle or first-submap, got {choice!r}")
    if choice == "bundle" and vocabulary is None:
        raise EvalError("dictionary 'bundle': the model has no vocabulary (lcd export vocabulary)")
    if vocabulary is not None and choice != "first-submap":
        return vocabulary, "bundle vocabulary"
    first = described.submap_desc[0]
    if len(first) < conf["clusters"]:
        raise EvalError(f"the first submap has {len(first)} descriptors; the {conf['clusters']}-word VLAD dictionary needs at least that many (lower voxel_size or clusters)")
    return fit_dictionary(first, conf["clusters"], seed), "fitted on the first submap"


def score(described: Described, centers: np.ndarray, max_n: int = 25, power: bool = True, intra: bool = True) -> dict:
    """Recall@N (clean, noisy, oracle, chance), the right-scan fraction and a per-scan breakdown for one dictionary."""
    d = described
    database = np.stack([vlad(x, centers, power, intra) for x in d.submap_desc])  # (S, C * D): exact inner product, as the store
    S = len(database)
    k_max = min(max_n, S)
    has_pos = d.positives.any(axis=1)
    if not has_pos.any():
        raise EvalError("no query has a submap within the pose thresholds; the protocol cannot score these scans")
    out: dict = {"ns": list(range(1, k_max + 1)), "recall": {}, "right_scan": {}, "first_positive_rank": {}, "per_scan": []}
    tops = {}
    for kind, descs in d.query_desc.items():
        ranked, top = [], []
        for q, x in enumerate(descs):
            if len(x) == 0:  # an oracle query frame without a 3D patch: ranked last
                ranked.append(np.zeros(k_max, bool))
                top.append(-1)
                continue
            order = np.argsort(-(database @ vlad(x, centers, power, intra)), kind="stable")[:k_max]
            ranked.append(d.positives[q, order])
            top.append(int(order[0]))
        ranked = np.stack(ranked)
        tops[kind] = np.array(top)
        out["recall"][kind] = recall_at_n(ranked[has_pos]).tolist()
        out["right_scan"][kind] = float(np.mean(d.submap_scan[np.maximum(tops[kind], 0)] == d.query_scan) if len(top) else 0.0)
        out["first_positive_rank"][kind] = [int(np.argmax(r)) + 1 if r.any() else None for r in ranked]
    out["recall"]["chance"] = chance_recall(d.positives.sum(axis=1)[has_pos], S, k_max).tolist()
    share = np.array([np.mean(d.submap_scan == s) for s in range(len(d.scans))])
    out["right_scan"]["chance"] = float(share[d.query_scan].mean())
    for s, root in enumerate(d.scans):
        mine = (d.query_scan == s) & has_pos
        row = {"scan": root, "queries": int((d.query_scan == s).sum()), "evaluated": int(mine.sum()), "submaps": int((d.submap_scan == s).sum())}
        for kind in d.query_desc:
            rows = [r for r, m in zip(out["first_positive_rank"][kind], mine) if m]
            row[f"recall@1_{kind}"] = float(np.mean([r == 1 for r in rows])) if rows else None
            row[f"right_scan_{kind}"] = float(np.mean(d.submap_scan[np.maximum(tops[kind][d.query_scan == s], 0)] == s)) if row["queries"] else None
        out["per_scan"].append(row)
    out["evaluated"], out["without_positive"] = int(has_pos.sum()), int((~has_pos).sum())
    return out


def evaluate_place_recognition(
    scans,
    model: str | Path | None = None,
    *,
    encoders=None,
    frames=None,
    seed: int = 0,
    threads: int | None = None,
    progress: bool = False,
    centers: np.ndarray | None = None,
    **overrides,
) -> dict:
    """Recall@N of 2D-3D place recognition over one or several scans (see the module docstring).

    scans: a scan (folder or opened :class:`lcd.scans.Scan`) or a list of them; model: a bundle
    folder, or ``encoders`` given directly; frames: one range for all scans or one per scan;
    centers: a VLAD dictionary to use instead of ``conf["dictionary"]``'s; overrides: keys of
    ``confs["default"]``.
    Returns ``{"scans", "frames", "model", "conf", "submaps": [...], "queries": {...}, "ns",
    "recall": {"clean", "noisy", "oracle", "chance"}, "right_scan": {...}, "per_scan": [...],
    "dictionary", "index", "seconds"}``.
    """
    t0 = time.perf_counter()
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
    single = not isinstance(scans, (list, tuple))
    scans = [scans] if single else list(scans)
    say = (lambda msg: print(msg, file=sys.stderr, flush=True)) if progress else (lambda msg: None)
    import faiss

    threads_before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)  # as the service (faiss_threads = 1)
    try:
        described = describe_scans(scans, encoders, frames, conf, seed, say)
        if centers is None:
            centers, source = choose_dictionary(described, encoders, conf, seed)
        else:
            source = "given"
        centers = np.asarray(centers, np.float32)
        t = time.perf_counter()
        scored = score(described, centers, conf["max_n"], conf["power_norm"], conf["intra_norm"])
    finally:
        faiss.omp_set_num_threads(threads_before)
    frames_list = frames if isinstance(frames, (list, tuple)) else [frames] * len(scans)
    return {
        "scans": described.scans,
        "scan": described.scans[0] if single else None,
        "frames": [frames_str(parse_frames(f) if isinstance(f, str) else f) for f in frames_list],
        "model": str(getattr(getattr(encoders, "bundle", None), "root", getattr(encoders, "name", ""))),
        "model_name": str(getattr(encoders, "name", "")),
        "point_axes": described.point_axes,
        "conf": conf,
        "seed": seed,
        "dictionary": {"source": source, "words": int(len(centers)), "power_norm": conf["power_norm"], "intra_norm": conf["intra_norm"]},
        "submaps": described.submaps,
        "num_submaps": len(described.submaps),
        "queries": {
            "frames": described.query_frame.tolist(),
            "scans": described.query_scan.tolist(),
            "num_positives": described.positives.sum(axis=1).tolist(),
            "evaluated": scored["evaluated"],
            "without_positive": scored["without_positive"],
            "first_positive_rank": scored["first_positive_rank"],
        },
        "ns": scored["ns"],
        "recall": scored["recall"],
        "right_scan": scored["right_scan"],
        "per_scan": scored["per_scan"],
        "index": {"kind": "flat", "size": len(described.submaps), "dim": int(len(centers) * centers.shape[1])},
        "seconds": {**described.seconds, "score": time.perf_counter() - t, "total": time.perf_counter() - t0},
    }


def recall_row(result: dict, kind: str, ns=TABLE_NS) -> list:
    """recall@N of one curve at the table's N (None where N exceeds the number of submaps)."""
    curve = result["recall"][kind]
    return [curve[n - 1] if n <= len(curve) else None for n in ns]


KINDS = {"clean": "clean queries", "noisy": "noisy queries (sigma {sigma:g})", "oracle": "oracle (the query's own 3D patches)", "chance": "chance (random ranking)"}


def table(result: dict) -> str:
    """The printed tables of :func:`evaluate_place_recognition`'s result: recall@N and the right-scan share, then per scan."""
    sigma = result["conf"]["noise"]
    rows = [[KINDS[k].format(sigma=sigma)] + recall_row(result, k) + [result["right_scan"][k]] for k in KINDS if k in result["recall"]]
    q = result["queries"]
    c = result["conf"]
    note = (
        f"{q['evaluated']} queries ({q['without_positive']} without a positive left out) against {result['num_submaps']} submaps of "
        f"{len(result['scans'])} scan(s) ({c['submap_frames']} frames every {c['submap_stride']}); a hit is a submap of the query's scan with a frame within "
        f"{c['position_m']:g} m and {c['angle_deg']:g} deg; 'right scan': the top hit is from the query's scan; "
        f"dictionary: {result['dictionary']['words']} words, {result['dictionary']['source']}; '-': N above the number of submaps"
    )
    text = format_table(["queries", *(f"recall@{n}" for n in TABLE_NS), "right scan"], rows) + "\n" + note
    if len(result["scans"]) > 1:
        per = [[Path(r["scan"]).name, r["submaps"], r["queries"], r["recall@1_clean"], r["right_scan_clean"], r["recall@1_noisy"], r.get("recall@1_oracle")] for r in result["per_scan"]]
        text += "\n\n" + format_table(["scan", "submaps", "queries", "recall@1", "right scan", "recall@1 noisy", "recall@1 oracle"], per)
    return text


def plot_recall(result: dict, path: str | Path) -> Path:
    """PNG of recall@N for clean, noisy and oracle queries and the chance level."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ns = result["ns"]
    styles = {"clean": ("C0", "-"), "noisy": ("C1", "-"), "oracle": ("C2", ":"), "chance": ("0.5", "--")}
    for kind, (color, ls) in styles.items():
        if kind in result["recall"]:
            ax.plot(ns, result["recall"][kind], color=color, linestyle=ls, marker="o" if len(ns) <= 30 else None, markersize=3,
                    label=KINDS[kind].format(sigma=result["conf"]["noise"]))  # fmt: skip
    ax.set(xlabel="N (top-N submaps)", ylabel="recall@N", ylim=(0, 1.02), xlim=(1, max(ns[-1], 2)),
           title=f"2D-3D place recognition: {result['model_name']}, {result['num_submaps']} submaps of {len(result['scans'])} scan(s)")  # fmt: skip
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return save_figure(fig, path)


def main(args: argparse.Namespace) -> dict:
    """``lcd eval place-recognition``: evaluate, print the tables, write place_recognition.json and place_recognition.png."""
    overrides = {k: getattr(args, k) for k in confs["default"] if getattr(args, k, None) is not None}
    frames = args.frames if args.frames else None
    if isinstance(frames, list):
        frames = [None if f in ("all", ":") else f for f in frames]
        frames = frames[0] if len(frames) == 1 else frames
    result = evaluate_place_recognition(list(args.scan), args.model, frames=frames, seed=args.seed, threads=args.threads, progress=not args.quiet, **overrides)
    out = Path(args.out)
    result["files"] = {"json": str(out / "place_recognition.json"), "plot": str(out / "place_recognition.png")}
    write_json(out / "place_recognition.json", result)
    write_plots({out / "place_recognition.png": lambda p: plot_recall(result, p)})
    print(table(result))
    s = result["seconds"]
    print(f"{result['num_submaps']} submaps and {len(result['queries']['frames'])} queries from {len(result['scans'])} scan(s) in {s['total']:.1f} s; "
          f"wrote {out / 'place_recognition.json'} and {out / 'place_recognition.png'}")  # fmt: skip
    return result
