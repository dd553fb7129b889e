"""TUM RGB-D layout: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` (``ts tx ty tz qx qy qz qw``, camera-to-world,
OpenCV camera axes), depth scale 5000; frames are depth images associated with the nearest colour image and
pose within 0.02 s. Intrinsics from ``camera.json`` or the freiburg1/2/3 name.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lcd.geometry import Intrinsics, quaternion_to_matrix

from .base import FileScan, ScanError, image_size
from .redwood import find_json, read_intrinsics_json

NAME = "tum"

# Published TUM RGB-D calibrations (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats).
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
TUM_DEPTH_SCALE = 5000.0
TUM_MAX_DT = 0.02  # seconds, association tolerance


def detect(root: Path) -> bool:
    return root.is_dir() and (root / "rgb.txt").is_file() and (root / "depth.txt").is_file()


def _read_tum_list(path: Path, columns: int) -> tuple[np.ndarray, list[list[str]]]:
    if not path.is_file():
        raise ScanError(f"missing {path}")
    stamps, rows = [], []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < columns:
            raise ScanError(f"malformed {path} line {n}: expected {columns} columns, got {len(parts)}")
        try:
            stamps.append(float(parts[0]))
        except ValueError:
            raise ScanError(f"malformed {path} line {n}: bad timestamp {parts[0]!r}") from None
        rows.append(parts[1:columns])
    return np.array(stamps), rows


def _nearest(sorted_stamps: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    idx = np.clip(np.searchsorted(sorted_stamps, queries), 1, len(sorted_stamps) - 1)
    left, right = sorted_stamps[idx - 1], sorted_stamps[idx]
    idx = np.where(np.abs(queries - left) <= np.abs(right - queries), idx - 1, idx)
    return idx, np.abs(sorted_stamps[idx] - queries)


def read(root: Path, **options) -> FileScan:
    t_rgb, rgb = _read_tum_list(root / "rgb.txt", 2)
    t_depth, dep = _read_tum_list(root / "depth.txt", 2)
    t_gt, gt = _read_tum_list(root / "groundtruth.txt", 8)
    for t, name in ((t_rgb, "rgb.txt"), (t_depth, "depth.txt"), (t_gt, "groundtruth.txt")):
        if len(t) < 2:
            raise ScanError(f"{root / name} lists fewer than 2 entries")
    o_rgb, o_gt, o_depth = np.argsort(t_rgb, kind="stable"), np.argsort(t_gt, kind="stable"), np.argsort(t_depth, kind="stable")
    i_rgb, dt_rgb = _nearest(t_rgb[o_rgb], t_depth[o_depth])
    i_gt, dt_gt = _nearest(t_gt[o_gt], t_depth[o_depth])
    keep = (dt_rgb <= TUM_MAX_DT) & (dt_gt <= TUM_MAX_DT)
    if not keep.any():
        raise ScanError(f"{root}: no depth frame has a colour image and a pose within {TUM_MAX_DT} s")
    names, colors, depths, poses = [], [], [], []
    for k in np.flatnonzero(keep):
        d = o_depth[k]
        names.append(Path(dep[d][0]).stem)
        depths.append(root / dep[d][0])
        colors.append(root / rgb[o_rgb[i_rgb[k]]][0])
        row = gt[o_gt[i_gt[k]]]
        try:
            vals = np.array([float(x) for x in row])
        except ValueError:
            raise ScanError(f"malformed pose in {root / 'groundtruth.txt'} at t={t_gt[o_gt[i_gt[k]]]}") from None
        T = np.full((4, 4), np.nan)
        if np.isfinite(vals).all() and np.linalg.norm(vals[3:]) > 1e-12:
            T = np.eye(4)
            T[:3, :3] = quaternion_to_matrix(vals[3:])
            T[:3, 3] = vals[:3]
        poses.append(T)
    json_path = find_json(root)
    if json_path is not None:
        intr, scale = read_intrinsics_json(json_path, TUM_DEPTH_SCALE)
    else:
        key = next((k for k in TUM_INTRINSICS if k in root.name), None)
        if key is None:
            raise ScanError(f"{root}: TUM scans carry no intrinsics; add camera.json or name the folder after freiburg1/2/3")
        width, height = image_size(depths[0])
        intr, scale = Intrinsics(*TUM_INTRINSICS[key], width, height), TUM_DEPTH_SCALE
    stamps = [float(t_depth[o_depth[k]]) for k in np.flatnonzero(keep)]
    return FileScan(root, NAME, intr, np.stack(poses), names, colors, depths, scale, timestamps=np.array(stamps))


