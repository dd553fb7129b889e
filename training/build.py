"""Dataset builder: 2D-3D correspondences from RGB-D scans, in the official hkust-vgd/lcd h5 format.

The procedure of the LCD paper (and of the official ``scripts/sample_train.py``), per pair:

1. pick a scan, a frame i with a finite pose and a pixel of frame i with valid depth
   (at most ``max_depth``); lift it to the world point q;
2. among the frames j whose camera is at least ``min_distance`` from camera i, keep those
   where q projects into the image with its whole 2D patch box inside; try up to
   ``candidate_frames`` of them in random order until one sees q:
   ``|depth_j(u, v) - z_j(q)| < visibility`` at the nearest pixel (occluded points fail);
3. the 3D patch of q from frame i (:func:`lcd.patches.point_patch_from_depth`) and the
   2D patch of q from frame j (:func:`lcd.patches.image_patches`) form row k.

A failed attempt starts over from step 1. Pair k draws everything from
``np.random.default_rng([seed, k])``, so the file is identical for any worker count.
Workers (a process pool over chunks of pair indices, each with an LRU cache of decoded
frames) return chunks in order; the main process streams them into the h5 file, written
to a temporary name and renamed when complete.

File contents (row k of every dataset belongs to pair k):

- ``points`` (N, 1024, 6) float32: normalised xyz ((x - q) / radius, world axes) + rgb in [0, 1]
- ``images`` (N, 64, 64, 3) float32: RGB in [0, 1], NHWC
- extras: ``scan`` (N,) bytes, ``frame_i``, ``frame_j`` (N,) int32 (frame indices in the
  scan), ``world_point`` (N, 3) float32 (q), ``pixel_i`` (N, 2) float32, ``pixel_j`` (N, 2)
  float32 (q projected into j: the 2D patch centre), ``depth_j`` (N,) float32 (z of q in
  camera j), ``box_j`` (N, 4) int32 (inclusive crop box x0 y0 x1 y1 in frame j),
  ``pose_j`` (N, 4, 4) float32 (camera-to-world) and ``intrinsics_j`` (N, 4) float32
  (fx fy cx cy), so a file can be checked without its scans.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
from collections import OrderedDict
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import h5py
import numpy as np

from lcd import NUM_POINTS, PATCH_SIZE, RADIUS, __version__
from lcd.geometry import backproject_pixels, rigid_inverse, transform
from lcd.patches import cube_corners, depth_footprint, image_boxes, image_patches, point_patch_from_depth
from lcd.scans import Frame, Scan, open_scan


@dataclass(frozen=True)
class BuildConf:
    min_distance: float = 0.5  # metres between the cameras of frames i and j
    visibility: float = 0.03  # metres, |depth_j(u, v) - z_j(q)| must be below this
    radius: float = RADIUS  # metres, half side of the patch cube
    num_points: int = NUM_POINTS
    patch_size: int = PATCH_SIZE
    min_points: int = 32  # measured points a 3D patch needs
    max_depth: float = 4.0  # metres; farther depth is treated as invalid (Kinect noise), as officially
    require_inside: bool = True  # the 3D patch's cube must project inside frame i, so the view does not cut it
    candidate_frames: int = 8  # frames j checked for visibility per attempt
    max_tries: int = 500  # attempts per pair before the build gives up
    chunk: int = 64  # pairs per worker task and rows per h5 chunk
    cache_mb: int = 1024  # decoded images kept per worker (a 640x480 frame is 2.1 MB); random pairs revisit frames often
    compression_level: int = 4


confs = {
    # The project's release data: the 0.5 m minimum baseline.
    "default": BuildConf(),
    # Closer to hkust-vgd/lcd scripts/sample_train.py: 1 m baseline, 5 candidate frames.
    "official": BuildConf(min_distance=1.0, candidate_frames=5),
}


class BuildError(ValueError):
    """The scans cannot give the requested pairs (no frames, no baseline, nothing visible)."""


def parse_frames(spec: str | None) -> slice | None:
    """'a:b' or 'a:b:c' (a Python slice over frame indices) -> slice; None -> None."""
    if spec is None or spec == "":
        return None
    parts = spec.split(":")
    if len(parts) not in (2, 3):
        raise ValueError(f"--frames must look like a:b or a:b:c, got {spec!r}")
    try:
        return slice(*(int(p) if p.strip() else None for p in parts))
    except ValueError:
        raise ValueError(f"--frames must hold integers, got {spec!r}") from None


def _slice_str(frames: slice | None) -> str:
    if frames is None:
        return ""
    parts = [frames.start, frames.stop] + ([frames.step] if frames.step is not None else [])
    return ":".join("" if x is None else str(x) for x in parts)


def allowed_frames(scan: Scan, frames: slice | None) -> np.ndarray:
    """Indices of the frames a build may use: finite pose and inside the frame range."""
    idx = np.arange(len(scan))
    if frames is not None:
        idx = idx[frames]
    return idx[scan.valid[idx]]


class _Sampler:
    """Draws pairs from opened scans; one per process, with an LRU cache of decoded images."""

    def __init__(self, scan_paths: list[str], frames: slice | None, conf: BuildConf):
        self.conf = conf
        self.scans = [open_scan(p) for p in scan_paths]
        self.allowed = [allowed_frames(s, frames) for s in self.scans]
        self.cache: OrderedDict = OrderedDict()
        self.cache_bytes = 0

    def _cached(self, kind: str, s: int, i: int) -> np.ndarray:
        key = (kind, s, i)
        if key in self.cache:
            self.cache.move_to_end(key)
            return self.cache[key]
        if kind == "depth":
            img = self.scans[s].depth(i)
            img[img > self.conf.max_depth] = 0.0
        else:
            img = self.scans[s].color(i)
        self.cache[key] = img
        self.cache_bytes += img.nbytes
        while self.cache_bytes > self.conf.cache_mb * 2**20 and len(self.cache) > 1:
            self.cache_bytes -= self.cache.popitem(last=False)[1].nbytes
        return img

    def sample(self, seed: int, k: int) -> dict:
        """Pair k: a dict of the h5 row fields plus 'tries'."""
        conf = self.conf
        rng = np.random.default_rng([seed, k])
        for attempt in range(1, conf.max_tries + 1):
            s = int(rng.integers(len(self.scans)))
            scan, allowed = self.scans[s], self.allowed[s]
            intr = scan.intrinsics
            i = int(allowed[rng.integers(len(allowed))])
            depth_i = self._cached("depth", s, i)
            pixels = np.flatnonzero(depth_i)
            if not len(pixels):
                continue
            v_i, u_i = divmod(int(pixels[rng.integers(len(pixels))]), intr.width)
            z_i = float(depth_i[v_i, u_i])
            q = transform(scan.poses[i], backproject_pixels(np.array([[u_i, v_i]]), np.array([z_i]), intr))[0]
            # The 3D patch's footprint must fit frame i (official rule): a pose-only test, so before any decoding.
            if conf.require_inside and not depth_footprint(rigid_inverse(scan.poses[i]), intr, cube_corners(q[None], conf.radius)[0])[1]:
                continue

            # Geometry first (poses only), then the depth test on the few survivors.
            cams = scan.poses[allowed, :3, 3]
            far = allowed[(np.linalg.norm(cams - scan.poses[i, :3, 3], axis=1) >= conf.min_distance) & (allowed != i)]
            if not len(far):
                continue
            q_cam = np.einsum("fji,fj->fi", scan.poses[far, :3, :3], q[None] - scan.poses[far, :3, 3])
            z = q_cam[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = np.stack([intr.fx * q_cam[:, 0] / z + intr.cx, intr.fy * q_cam[:, 1] / z + intr.cy], axis=1)
            _, box_ok = image_boxes(uv, (intr.height, intr.width), z, intr, radius=conf.radius)
            cand = np.flatnonzero(box_ok)
            if not len(cand):
                continue
            found = None
            for c in cand[rng.permutation(len(cand))[: conf.candidate_frames]]:
                j = int(far[c])
                if visible(self._cached("depth", s, j), uv[c][None], z[c][None], conf.visibility)[0]:
                    found = (j, c)
                    break
            if found is None:
                continue
            j, c = found

            frame_i = Frame(i, scan.frame_names[i], self._cached("color", s, i), depth_i, scan.poses[i], intr)
            points, ok = point_patch_from_depth(
                frame_i, q, rng, radius=conf.radius, num_points=conf.num_points, min_points=conf.min_points, require_inside=conf.require_inside
            )
            if not ok:
                continue
            boxes, _ = image_boxes(uv[c][None], (intr.height, intr.width), z[c][None], intr, radius=conf.radius)
            images, ok2 = image_patches(
                self._cached("color", s, j), uv[c][None], z[c][None], intr, radius=conf.radius, out_size=conf.patch_size
            )
            if not ok2[0]:  # cannot happen: the box was checked above; kept as a guard
                continue
            return {
                "points": points,
                "images": images[0],
                "scan": s,
                "frame_i": i,
                "frame_j": j,
                "world_point": q,
                "pixel_i": (u_i, v_i),
                "pixel_j": uv[c],
                "depth_j": z[c],
                "box_j": boxes[0],
                "pose_j": scan.poses[j],
                "intrinsics_j": (intr.fx, intr.fy, intr.cx, intr.cy),
                "tries": attempt,
            }
        names = ", ".join(s.name for s in self.scans)
        raise BuildError(
            f"pair {k}: no valid pair after {conf.max_tries} attempts from {names} "
            f"(min_distance={conf.min_distance} m, visibility={conf.visibility} m, max_depth={conf.max_depth} m); "
            "the frames may not overlap at that baseline"
        )

    def chunk(self, seed: int, start: int, stop: int) -> dict:
        rows = [self.sample(seed, k) for k in range(start, stop)]
        return {key: np.stack([np.asarray(r[key]) for r in rows]) for key in rows[0]}


def visible(depth: np.ndarray, uv: np.ndarray, z: np.ndarray, threshold: float) -> np.ndarray:
    """The visibility test: measured depth at the nearest pixel agrees with the point's depth.

    depth: (H, W) metres (0 = invalid); uv: (K, 2) pixels; z: (K,) metres of the points in
    this camera. Returns (K,) bool; points outside the image or on invalid depth fail.
    """
    uv = np.asarray(uv, np.float64)
    z = np.asarray(z, np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2 or z.shape != (len(uv),):
        raise ValueError(f"uv must be (K, 2) and z (K,), got {uv.shape} and {z.shape}")
    h, w = depth.shape
    out = np.zeros(len(uv), bool)
    with np.errstate(invalid="ignore"):
        r = np.floor(uv + 0.5)
        inside = (r[:, 0] >= 0) & (r[:, 0] < w) & (r[:, 1] >= 0) & (r[:, 1] < h) & (z > 0)
    ri = r[inside].astype(np.int64)
    d = depth[ri[:, 1], ri[:, 0]]
    out[inside] = (d > 0) & (np.abs(d - z[inside]) < threshold)
    return out


_WORKER: _Sampler | None = None


def _init_worker(scan_paths, frames, conf) -> None:
    global _WORKER
    cv2.setNumThreads(1)  # one process per core already
    _WORKER = _Sampler(scan_paths, frames, conf)


def _run_chunk(task: tuple[int, int, int]) -> tuple[int, dict]:
    seed, start, stop = task
    return start, _WORKER.chunk(seed, start, stop)


_FIELDS = {  # name: (per-row shape, dtype)
    "frame_i": ((), np.int32),
    "frame_j": ((), np.int32),
    "world_point": ((3,), np.float32),
    "pixel_i": ((2,), np.float32),
    "pixel_j": ((2,), np.float32),
    "depth_j": ((), np.float32),
    "box_j": ((4,), np.int32),
    "pose_j": ((4, 4), np.float32),
    "intrinsics_j": ((4,), np.float32),
}


def build_dataset(
    scans: list[str | Path],
    out: str | Path,
    pairs: int,
    seed: int = 0,
    conf: BuildConf | str = "default",
    frames: slice | str | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> Path:
    """Sample ``pairs`` 2D-3D correspondences from the scans into an official-format h5 file; returns its path.

    conf: a BuildConf or a name in ``confs``; frames: a slice (or 'a:b') of frame indices
    applied to every scan; workers: processes (default: all cores; 1 runs in-process).
    """
    conf = confs[conf] if isinstance(conf, str) else conf
    frames = parse_frames(frames) if isinstance(frames, str) else frames
    if pairs < 1:
        raise ValueError(f"pairs must be >= 1, got {pairs}")
    if not scans:
        raise ValueError("need at least one scan")
    out = Path(out)
    scan_paths = [str(Path(p).expanduser().resolve()) for p in scans]
    opened = [open_scan(p) for p in scan_paths]
    for scan in opened:
        allowed = allowed_frames(scan, frames)
        if len(allowed) < 2:
            raise BuildError(f"{scan.root}: only {len(allowed)} usable frames (finite pose, in range {frames})")
        cams = scan.poses[allowed, :3, 3]
        if np.linalg.norm(cams[:, None] - cams[None], axis=-1).max() < conf.min_distance:
            raise BuildError(f"{scan.root}: no two usable frames are {conf.min_distance} m apart")
    workers = max(1, min(os.cpu_count() or 1, pairs // conf.chunk + 1) if workers is None else workers)
    tasks = [(seed, a, min(a + conf.chunk, pairs)) for a in range(0, pairs, conf.chunk)]

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    from tqdm import tqdm

    pool = None
    try:
        if workers > 1:
            # An executor, not mp.Pool: a worker that dies raises BrokenProcessPool instead of
            # being respawned forever. Not fork: a child forked from a process whose OpenCV,
            # OpenMP or BLAS thread pools are running can deadlock in them (seen in
            # cv2.setNumThreads); forkserver children come from a fresh, single-threaded process.
            method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
            pool = ProcessPoolExecutor(workers, mp.get_context(method), _init_worker, (scan_paths, frames, conf))
            results = pool.map(_run_chunk, tasks)  # ordered, like Pool.imap
        else:
            sampler = _Sampler(scan_paths, frames, conf)
            results = ((t[1], sampler.chunk(*t)) for t in tasks)
        names = [s.name for s in opened]
        tries = 0
        with h5py.File(tmp, "w") as h5, tqdm(total=pairs, unit="pair", disable=not progress, desc=f"building {out.name}") as bar:
            gz = dict(compression="gzip", compression_opts=conf.compression_level, shuffle=True)
            rows = min(conf.chunk, pairs)
            dsets = {
                "points": h5.create_dataset("points", (pairs, conf.num_points, 6), np.float32, chunks=(rows, conf.num_points, 6), **gz),
                "images": h5.create_dataset(
                    "images", (pairs, conf.patch_size, conf.patch_size, 3), np.float32, chunks=(rows, conf.patch_size, conf.patch_size, 3), **gz
                ),
            }
            width = max(len(n.encode()) for n in names)
            dsets["scan"] = h5.create_dataset("scan", (pairs,), f"S{width}", chunks=(rows,), **gz)
            for name, (shape, dtype) in _FIELDS.items():
                dsets[name] = h5.create_dataset(name, (pairs, *shape), dtype, chunks=(rows, *shape), **gz)
            for start, block in results:
                stop = start + len(block["points"])
                for name, ds in dsets.items():
                    if name == "scan":
                        ds[start:stop] = np.array([names[s].encode() for s in block["scan"]], dtype=f"S{width}")
                    else:
                        ds[start:stop] = block[name].astype(ds.dtype)
                tries += int(block["tries"].sum())
                bar.update(stop - start)
            attrs = {
                "creator": f"lcd-service {__version__} lcd.training.build",
                "format": "hkust-vgd/lcd: points (N, 1024, 6) float32, images (N, 64, 64, 3) float32",
                "seed": seed,
                "pairs": pairs,
                "min_distance": conf.min_distance,
                "visibility": conf.visibility,
                "radius": conf.radius,
                "num_points": conf.num_points,
                "patch_size": conf.patch_size,
                "frames": _slice_str(frames),
                "scans": json.dumps([{"name": s.name, "root": str(s.root), "layout": s.layout} for s in opened]),
                "conf": json.dumps(asdict(conf)),
                "mean_tries": tries / pairs,
            }
            h5.attrs.update(attrs)
        os.replace(tmp, out)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        if tmp.exists():
            tmp.unlink()
    return out


def main(args: argparse.Namespace) -> Path:
    """``lcd dataset build``."""
    conf = confs[getattr(args, "conf", None) or "default"]
    if getattr(args, "min_distance", None) is not None:
        conf = replace(conf, min_distance=args.min_distance)
    t0 = time.perf_counter()
    out = build_dataset(args.scan, args.out, args.pairs, args.seed, conf, frames=args.frames, workers=args.workers)
    dt = time.perf_counter() - t0
    with h5py.File(out, "r") as h5:
        mean_tries = float(h5.attrs["mean_tries"])
    print(f"wrote {args.pairs} pairs to {out} in {dt:.1f} s ({args.pairs / dt:.1f} pairs/s, {mean_tries:.2f} attempts per pair)")
    return out


# ---------------------------------------------------------------- contact sheet


def render_points(points: np.ndarray, size: int, row: dict | None = None, radius: float = RADIUS) -> np.ndarray:
    """Splat a 3D patch into a (size, size, 3) uint8 RGB image.

    points: (P, 6) normalised patch. With ``row`` (world_point, pose_j, intrinsics_j,
    box_j of the pair) the points are projected exactly as frame j saw them, into the
    2D patch's box, so both halves of a pair line up; without it a front view along +z.
    """
    img = np.full((size, size, 3), 40, np.uint8)
    xyz, rgb = points[:, :3].astype(np.float64), points[:, 3:]
    if row is not None:
        world = xyz * radius + row["world_point"]
        cam = transform(rigid_inverse(row["pose_j"].astype(np.float64)), world)
        fx, fy, cx, cy = row["intrinsics_j"]
        x0, y0, x1, y1 = row["box_j"]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = fx * cam[:, 0] / cam[:, 2] + cx
            v = fy * cam[:, 1] / cam[:, 2] + cy
        # the crop spans [x0 - 0.5, x1 + 0.5] in pixel-centre coordinates
        px = (u - (x0 - 0.5)) * size / (x1 - x0 + 1)
        py = (v - (y0 - 0.5)) * size / (y1 - y0 + 1)
        depth = cam[:, 2]
    else:
        px, py, depth = (xyz[:, 0] + 1) * size / 2, (xyz[:, 1] + 1) * size / 2, xyz[:, 2]
    keep = np.isfinite(px) & np.isfinite(py) & ((depth > 0) if row is not None else True)
    order = np.flatnonzero(keep)[np.argsort(-depth[keep])]  # far first, so near points overwrite
    s = max(1, size // 48)
    for k in order:
        x, y = int(np.floor(px[k])), int(np.floor(py[k]))
        if -s <= x < size + s and -s <= y < size + s:
            img[max(0, y - s) : y + s + 1, max(0, x - s) : x + s + 1] = np.clip(rgb[k] * 255, 0, 255).astype(np.uint8)
    return img


def render_sheet(data: str | Path, out: str | Path, count: int = 16, cell: int = 128, columns: int = 4) -> Path:
    """Save a PNG with ``count`` pairs from an h5 file: each 2D patch beside its 3D patch's splat."""
    data, out = Path(data), Path(out)
    with h5py.File(data, "r") as h5:
        if "points" not in h5 or "images" not in h5:
            raise ValueError(f"{data} lacks the official 'points' and 'images' datasets")
        n = min(count, len(h5["points"]))
        if n < 1:
            raise ValueError(f"{data} holds no pairs")
        idx = np.linspace(0, len(h5["points"]) - 1, n).round().astype(int)
        idx = np.unique(idx)
        points, images = h5["points"][idx], h5["images"][idx]
        extra = all(k in h5 for k in ("world_point", "pose_j", "intrinsics_j", "box_j"))
        rows = [{k: h5[k][i] for k in ("world_point", "pose_j", "intrinsics_j", "box_j")} if extra else None for i in idx]
        labels = [f"{i}: {h5['frame_i'][i]}>{h5['frame_j'][i]}" if "frame_i" in h5 else str(i) for i in idx]
        radius = float(h5.attrs.get("radius", RADIUS))
    gap, label_h = 8, 16
    rows_n = (len(idx) + columns - 1) // columns
    sheet = np.full((rows_n * (cell + label_h + gap) + gap, columns * (2 * cell + gap) + gap, 3), 255, np.uint8)
    for n_, (pts, img, row, label) in enumerate(zip(points, images, rows, labels)):
        r, c = divmod(n_, columns)
        y, x = gap + r * (cell + label_h + gap), gap + c * (2 * cell + gap)
        patch = cv2.resize(np.clip(img * 255, 0, 255).astype(np.uint8), (cell, cell), interpolation=cv2.INTER_NEAREST)
        sheet[y + label_h : y + label_h + cell, x : x + cell] = patch
        sheet[y + label_h : y + label_h + cell, x + cell : x + 2 * cell] = render_points(pts, cell, row, radius)
        cv2.putText(sheet, label, (x, y + label_h - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write {out}")
    return out


def sheet_main(args: argparse.Namespace) -> Path:
    """``lcd dataset sheet``."""
    out = render_sheet(args.data, args.out, args.count)
    print(f"wrote {out}")
    return out
