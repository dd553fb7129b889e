"""2D-3D correspondences sampled from RGB-D scans: the procedure of the LCD paper.

The sampler behind ``lcd dataset build`` (:mod:`lcd.training.build` writes its pairs
into h5 files) and ``lcd eval matching`` (which scores them in memory). Per pair:

1. pick a scan, a frame i with a finite pose and a pixel of frame i with valid depth
   (at most ``max_depth``); lift it to the world point q;
2. with ``pairing="cross-view"`` (the default), among the frames j whose camera is at
   least ``min_distance`` from camera i, keep those where q projects into the image
   with its whole 2D patch box inside; try up to ``candidate_frames`` of them in random
   order until one sees q (``|depth_j(u, v) - z_j(q)| < visibility`` at the nearest
   pixel: occluded points fail); with ``pairing="same-frame"`` j = i, as
   hkust-vgd/lcd ``scripts/sample_train.py`` does;
3. the 3D patch of q from frame i (:func:`lcd.patches.point_patch_from_depth`), cut and
   expressed in the ``axes`` of the conf ("world", "camera": frame i's camera, "gravity":
   that camera without roll and pitch); with ``fuse_frames`` the depth of neighbouring
   frames joins frame i's (:func:`lcd.patches.fused_point_patch`; for a cross-view pair only frames whose
   camera is at least ``min_distance`` from camera j, so the 3D side never sees from the 2D patch's viewpoint); and the 2D patch of q from frame j
   (:func:`lcd.patches.image_patches`) form row k.

A failed attempt starts over from step 1. Pair k draws everything from
``np.random.default_rng([seed, k])``, so the pairs are identical for any worker count.
:func:`iter_chunks` runs the sampler on a process pool over chunks of pair indices
(each worker with an LRU cache of decoded frames) and yields the chunks in order.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections import OrderedDict
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from lcd import NUM_POINTS, PATCH_SIZE, RADIUS
from lcd.geometry import backproject_pixels, estimate_down, gravity_axes, rigid_inverse, transform
from lcd.patches import cube_corners, depth_footprint, fused_point_patch, image_boxes, image_patches, point_patch_from_depth
from lcd.scans import Frame, Scan, open_scan, parse_frames  # noqa: F401  (parse_frames re-exported)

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
    # "cross-view": the 2D patch from another frame j >= min_distance away (the default);
    # "same-frame": from frame i itself, as hkust-vgd/lcd scripts/sample_train.py does.
    pairing: str = "cross-view"
    # Axes of the 3D patch (lcd.patches): "world" (the scan's), "camera" (frame i's camera:
    # the view the 3D patch was measured from), "gravity" (frame i's camera without roll
    # and pitch, gravity from lcd.geometry.estimate_down).
    axes: str = "world"
    # 3D patches fused over neighbouring frames (as a map fused from a run of frames holds them):
    # the depth of up to fuse_frames frames on each side of frame i, every fuse_stride-th, joins
    # frame i's in the cube, thinned to one point per fuse_voxel metres (lcd.patches.fused_point_patch).
    # 0: frame i's depth only (the official data).
    fuse_frames: int = 0
    fuse_stride: int = 3
    fuse_voxel: float = 0.005


PAIRINGS = ("cross-view", "same-frame")
AXES = ("world", "camera", "gravity")

confs = {
    # The first release's data: the 0.5 m minimum baseline, world axes.
    "default": BuildConf(),
    # Closer to hkust-vgd/lcd scripts/sample_train.py: same-frame pairs in the camera's axes.
    "official": BuildConf(min_distance=1.0, candidate_frames=5, pairing="same-frame", axes="camera"),
}


def check_conf(conf: BuildConf) -> BuildConf:
    if conf.pairing not in PAIRINGS:
        raise ValueError(f"pairing must be one of {PAIRINGS}, got {conf.pairing!r}")
    if conf.axes not in AXES:
        raise ValueError(f"axes must be one of {AXES}, got {conf.axes!r}")
    if conf.fuse_frames < 0 or conf.fuse_stride < 1 or conf.fuse_voxel < 0:
        raise ValueError(f"need fuse_frames >= 0, fuse_stride >= 1 and fuse_voxel >= 0, got {conf.fuse_frames}, {conf.fuse_stride}, {conf.fuse_voxel}")
    return conf


class BuildError(ValueError):
    """The scans cannot give the requested pairs (no frames, no baseline, nothing visible)."""


def allowed_frames(scan: Scan, frames: slice | None) -> np.ndarray:
    """Indices of the frames a build may use: finite pose and inside the frame range."""
    idx = np.arange(len(scan))
    if frames is not None:
        idx = idx[frames]
    return idx[scan.valid[idx]]


class Sampler:
    """Draws pairs from opened scans; one per process, with an LRU cache of decoded images."""

    def __init__(self, scan_paths: list[str], frames: slice | None, conf: BuildConf):
        self.conf = conf
        self.scans = [open_scan(p) for p in scan_paths]
        self.allowed = [allowed_frames(s, frames) for s in self.scans]
        self.down = [estimate_down(s.poses[a]) for s, a in zip(self.scans, self.allowed)]
        self.allowed_set = [set(int(i) for i in a) for a in self.allowed]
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

    def _frame(self, s: int, i: int) -> Frame:
        scan = self.scans[s]
        return Frame(i, scan.frame_names[i], self._cached("color", s, i), self._cached("depth", s, i), scan.poses[i], scan.intrinsics)

    def _neighbours(self, s: int, i: int, j: int) -> list[int]:
        """The allowed frames fused into frame i's 3D patch of a pair whose 2D patch is frame j's:
        i +- k * fuse_stride, k = 1 .. fuse_frames; for a cross-view pair only those whose camera is at least
        ``min_distance`` from camera j, so the 3D side never holds the query view's own depth and colour (or a
        near copy of them), as a map does not hold the photo being localized."""
        ok = self.allowed_set[s]
        step = self.conf.fuse_stride
        out = [n for k in range(1, self.conf.fuse_frames + 1) for n in (i - k * step, i + k * step) if n in ok]
        if self.conf.pairing == "same-frame" or not out:
            return out
        poses = self.scans[s].poses
        far = np.linalg.norm(poses[out, :3, 3] - poses[j, :3, 3], axis=1) >= self.conf.min_distance
        return [n for n, keep in zip(out, far) if keep]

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
            axes = patch_axes_for(conf.axes, scan.poses[i], self.down[s])
            # The 3D patch's footprint must fit frame i (official rule): a pose-only test, so before any decoding.
            corners = cube_corners(q[None], conf.radius, axes)[0]
            if conf.require_inside and not depth_footprint(rigid_inverse(scan.poses[i]), intr, corners)[1]:
                continue

            # Geometry first (poses only), then the depth test on the few survivors.
            if conf.pairing == "same-frame":
                far = np.array([i])
            else:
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
            if conf.fuse_frames:
                points, ok = fused_point_patch(
                    [frame_i, *(self._frame(s, n) for n in self._neighbours(s, i, j))], q, rng, radius=conf.radius,
                    num_points=conf.num_points, min_points=conf.min_points, axes=axes, voxel=conf.fuse_voxel,
                )  # fmt: skip
            else:
                points, ok = point_patch_from_depth(
                    frame_i, q, rng, radius=conf.radius, num_points=conf.num_points, min_points=conf.min_points,
                    require_inside=conf.require_inside, axes=axes,
                )  # fmt: skip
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
                "pose_i": scan.poses[i],
                "axes": axes,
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


def patch_axes_for(kind: str, pose: np.ndarray, down: np.ndarray) -> np.ndarray:
    """The (3, 3) axes-to-world rotation of a 3D patch measured by a camera (4, 4) camera-to-world."""
    if kind == "world":
        return np.eye(3)
    if kind == "camera":
        return np.asarray(pose, np.float64)[:3, :3].copy()
    if kind == "gravity":
        return gravity_axes(pose, down)
    raise ValueError(f"axes must be one of {AXES}, got {kind!r}")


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


_WORKER: "Sampler | None" = None


def _init_worker(scan_paths, frames, conf) -> None:
    import cv2

    global _WORKER
    cv2.setNumThreads(1)  # one process per core already
    _WORKER = Sampler(scan_paths, frames, conf)


def _run_chunk(task: tuple[int, int, int]) -> tuple[int, dict]:
    seed, start, stop = task
    return start, _WORKER.chunk(seed, start, stop)


def check_scans(scan_paths: list[str], frames: slice | None, conf: BuildConf) -> list[Scan]:
    """Open the scans and check each has two usable frames ``min_distance`` apart (BuildError otherwise)."""
    opened = [open_scan(p) for p in scan_paths]
    for scan in opened:
        allowed = allowed_frames(scan, frames)
        if len(allowed) < 2:
            raise BuildError(f"{scan.root}: only {len(allowed)} usable frames (finite pose, in range {frames})")
        cams = scan.poses[allowed, :3, 3]
        if conf.pairing == "cross-view" and np.linalg.norm(cams[:, None] - cams[None], axis=-1).max() < conf.min_distance:
            raise BuildError(f"{scan.root}: no two usable frames are {conf.min_distance} m apart")
    return opened


def resolve(scans: list[str | Path], pairs: int, conf: "BuildConf | str", frames: slice | str | None) -> tuple[BuildConf, slice | None, list[str]]:
    """Checked ``(conf, frames, absolute scan paths)`` of a sampling request."""
    conf = check_conf(confs[conf] if isinstance(conf, str) else conf)
    frames = parse_frames(frames) if isinstance(frames, str) else frames
    if pairs < 1:
        raise ValueError(f"pairs must be >= 1, got {pairs}")
    if not scans:
        raise ValueError("need at least one scan")
    return conf, frames, [str(Path(p).expanduser().resolve()) for p in scans]


def iter_chunks(
    scans: list[str | Path], pairs: int, seed: int = 0, conf: "BuildConf | str" = "default", frames: slice | str | None = None, workers: int | None = None
) -> Iterator[tuple[int, dict]]:
    """``(start, block)`` chunks of ``pairs`` correspondences, in order: block maps each field to its rows.

    conf: a BuildConf or a name in ``confs``; frames: a slice (or 'a:b') of frame indices
    applied to every scan; workers: processes (default: all cores; 1 runs in-process).
    Fields: points (n, P, 6), images (n, S, S, 3), scan (n,) int (index into ``scans``),
    frame_i, frame_j, world_point, pixel_i, pixel_j, depth_j, box_j, pose_j, intrinsics_j,
    pose_i, axes, tries.
    """
    conf, frames, scan_paths = resolve(scans, pairs, conf, frames)
    check_scans(scan_paths, frames, conf)
    workers = max(1, min(os.cpu_count() or 1, pairs // conf.chunk + 1) if workers is None else workers)
    tasks = [(seed, a, min(a + conf.chunk, pairs)) for a in range(0, pairs, conf.chunk)]
    if workers == 1:
        sampler = Sampler(scan_paths, frames, conf)
        for t in tasks:
            yield t[1], sampler.chunk(*t)
        return
    # An executor, not mp.Pool: a worker that dies raises BrokenProcessPool instead of
    # being respawned forever. Not fork: a child forked from a process whose OpenCV,
    # OpenMP or BLAS thread pools are running can deadlock in them (seen in
    # cv2.setNumThreads); forkserver children come from a fresh, single-threaded process.
    method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    pool = ProcessPoolExecutor(workers, mp.get_context(method), _init_worker, (scan_paths, frames, conf))
    try:
        yield from pool.map(_run_chunk, tasks)  # ordered, like Pool.imap
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def sample_pairs(scans: list[str | Path], pairs: int, seed: int = 0, conf: "BuildConf | str" = "default", frames: slice | str | None = None,
                 workers: int | None = None) -> dict[str, np.ndarray]:  # fmt: skip
    """All the fields of :func:`iter_chunks`, concatenated in memory."""
    blocks = [block for _, block in iter_chunks(scans, pairs, seed, conf, frames, workers)]
    return {k: np.concatenate([b[k] for b in blocks]) for k in blocks[0]}
