"""Dataset builder: 2D-3D correspondences from RGB-D scans, in the official hkust-vgd/lcd h5 format.

The sampling procedure is :mod:`lcd.pairs` (the paper's, with the pairing and 3D patch
axes of the conf); this module streams its chunks into an h5 file, written to a
temporary name and renamed when complete, renders contact sheets, and renders
synthetic rooms textured with real photographs (``lcd dataset synth``).

File contents (row k of every dataset belongs to pair k):

- ``points`` (N, 1024, 6) float32: normalised xyz (R^T (x - q) / radius in the patch axes R of
  ``conf.axes``) + rgb in [0, 1]
- ``images`` (N, 64, 64, 3) float32: RGB in [0, 1], NHWC
- extras: ``scan`` (N,) bytes, ``frame_i``, ``frame_j`` (N,) int32 (frame indices in the
  scan), ``world_point`` (N, 3) float32 (q), ``pixel_i`` (N, 2) float32, ``pixel_j`` (N, 2)
  float32 (q projected into j: the 2D patch centre), ``depth_j`` (N,) float32 (z of q in
  camera j), ``box_j`` (N, 4) int32 (inclusive crop box x0 y0 x1 y1 in frame j),
  ``pose_j`` (N, 4, 4) float32 (camera-to-world) and ``intrinsics_j`` (N, 4) float32
  (fx fy cx cy), ``pose_i`` (N, 4, 4) float32 (frame i's camera-to-world) and ``axes`` (N, 3, 3)
  float32 (R: the 3D patch's axes in world), so a file can be checked without its scans.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import h5py
import numpy as np

from lcd import RADIUS, __version__
from lcd.geometry import rigid_inverse, transform
from lcd.pairs import AXES, PAIRINGS, BuildConf, BuildError, allowed_frames, check_conf, check_scans, confs, iter_chunks, parse_frames, resolve  # noqa: F401
from lcd.scans import frames_str, open_scan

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
    "pose_i": ((4, 4), np.float32),
    "axes": ((3, 3), np.float32),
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
    conf, frames, scan_paths = resolve(scans, pairs, conf, frames)
    out = Path(out)
    opened = check_scans(scan_paths, frames, conf)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    from tqdm import tqdm

    results = iter_chunks(scan_paths, pairs, seed, conf, frames, workers)
    try:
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
                "pairing": conf.pairing,
                "axes": conf.axes,
                "visibility": conf.visibility,
                "radius": conf.radius,
                "num_points": conf.num_points,
                "patch_size": conf.patch_size,
                "frames": frames_str(frames) or "",
                "scans": json.dumps([{"name": s.name, "root": str(s.root), "layout": s.layout} for s in opened]),
                "conf": json.dumps(asdict(conf)),
                "mean_tries": tries / pairs,
            }
            h5.attrs.update(attrs)
        os.replace(tmp, out)
    finally:
        results.close()
        if tmp.exists():
            tmp.unlink()
    return out


def main(args: argparse.Namespace) -> Path:
    """``lcd dataset build``."""
    conf = confs[getattr(args, "conf", None) or "default"]
    for key in ("min_distance", "pairing", "axes", "fuse_frames", "fuse_stride"):
        if getattr(args, key, None) is not None:
            conf = replace(conf, **{key: getattr(args, key)})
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
        R = np.asarray(row.get("axes", np.eye(3)), np.float64)
        world = (xyz * radius) @ R.T + row["world_point"]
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
        keys = ("world_point", "pose_j", "intrinsics_j", "box_j") + (("axes",) if "axes" in h5 else ())
        rows = [{k: h5[k][i] for k in keys} if extra else None for i in idx]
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


# ---------------------------------------------------------------- synthetic rooms


def write_photo_rooms(
    photo_scans: list[str | Path], out: str | Path, rooms: int, frames_per_room: int = 40, seed: int = 0,
    photo_frames: slice | str | None = None, photo_stride: int = 10, width: int = 640, height: int = 480,
) -> list[Path]:
    """Render ``rooms`` random rooms textured with frames of ``photo_scans`` into ``out/room-NNN`` (3DMatch layout).

    Room k is :func:`lcd.synthetic.random_photo_scene` with seed ``[seed, k]``; the photos are
    every ``photo_stride``-th frame in ``photo_frames`` of each scan. Existing rooms are kept,
    so an interrupted run resumes. Returns the room folders.
    """
    from lcd.synthetic import random_photo_scene, write_scene

    frames = parse_frames(photo_frames) if isinstance(photo_frames, str) else photo_frames
    photos = []
    for path in photo_scans:
        scan = open_scan(path)
        photos += [scan.color(int(i)) for i in allowed_frames(scan, frames)[::photo_stride]]
    if not photos:
        raise BuildError(f"no photos in {photo_scans} (frames {photo_frames})")
    out = Path(out)
    folders = []
    for k in range(rooms):
        folder = out / f"room-{k:03d}"
        if not (folder / f"frame-{frames_per_room - 1:06d}.pose.txt").is_file():
            scene = random_photo_scene(int(np.random.default_rng([seed, k]).integers(2**31)), photos, width, height, frames_per_room)
            tmp = out / f".room-{k:03d}.tmp"
            write_scene(scene, tmp, "3dmatch")
            if folder.exists():
                import shutil

                shutil.rmtree(folder)
            os.replace(tmp, folder)
        folders.append(folder)
    return folders


def synth_main(args: argparse.Namespace) -> list[Path]:
    """``lcd dataset synth``."""
    t0 = time.perf_counter()
    folders = write_photo_rooms(
        args.photos, args.out, args.rooms, args.frames_per_room, args.seed, args.photo_frames, args.photo_stride,
    )  # fmt: skip
    print(f"wrote {len(folders)} rooms to {args.out} in {time.perf_counter() - t0:.1f} s")
    return folders
