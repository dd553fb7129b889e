"""Open3D / Redwood layout: ``image/`` (or ``color/``), ``depth/`` (uint16 PNG), ``trajectory.log`` (a header line
then four matrix rows per frame: camera-to-world, OpenCV camera axes) and an intrinsics JSON: either
``{"fx", "fy", "cx", "cy", "width", "height", "depth_scale"}`` or Open3D's PinholeCameraIntrinsic
``{"width", "height", "intrinsic_matrix": column-major 9}``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lcd.geometry import Intrinsics

from .base import FileScan, ScanError, images_in

NAME = "redwood"


def detect(root: Path) -> bool:
    return root.is_dir() and (root / "trajectory.log").is_file()


_JSON_NAMES = ("camera.json", "intrinsic.json", "intrinsics.json", "camera_intrinsic.json")


def read_intrinsics_json(path: Path, default_depth_scale: float = 1000.0) -> tuple[Intrinsics, float]:
    """Intrinsics and depth scale from ``camera.json`` or an Open3D PinholeCameraIntrinsic JSON."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ScanError(f"cannot read intrinsics JSON {path}: {e}") from None
    try:
        scale = float(data.get("depth_scale", default_depth_scale))
        if "intrinsic_matrix" in data:
            m = [float(x) for x in data["intrinsic_matrix"]]
            if len(m) != 9:
                raise ValueError(f"intrinsic_matrix needs 9 numbers, got {len(m)}")
            K = np.array(m).reshape(3, 3).T  # Open3D stores the matrix column-major
            return Intrinsics.from_matrix(K, int(data["width"]), int(data["height"])), scale
        return Intrinsics(float(data["fx"]), float(data["fy"]), float(data["cx"]), float(data["cy"]), int(data["width"]), int(data["height"])), scale
    except (KeyError, TypeError, ValueError) as e:
        raise ScanError(f"intrinsics JSON {path} needs fx, fy, cx, cy, width, height or width, height, intrinsic_matrix: {e!r}") from None


def find_json(root: Path) -> Path | None:
    for name in _JSON_NAMES:
        if (root / name).is_file():
            return root / name
    return None


def read_trajectory_log(path: Path) -> np.ndarray:
    """Open3D trajectory.log -> (F, 4, 4) camera-to-world poses."""
    if not path.is_file():
        raise ScanError(f"missing trajectory {path}")
    lines = [(n, line) for n, line in enumerate(path.read_text().splitlines(), 1) if line.strip()]
    if len(lines) % 5:
        raise ScanError(f"malformed trajectory {path}: {len(lines)} non-empty lines is not a multiple of 5 (header + 4 rows per frame)")
    poses = []
    for k in range(0, len(lines), 5):
        try:
            rows = [[float(x) for x in line.split()] for _, line in lines[k + 1 : k + 5]]
            T = np.array(rows)
        except ValueError:
            T = np.zeros(0)
        if T.shape != (4, 4):
            raise ScanError(f"malformed trajectory {path}: the matrix after line {lines[k][0]} is not 4 rows of 4 numbers")
        poses.append(T)
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def read(root: Path, **options) -> FileScan:
    color_dir = next((root / d for d in ("image", "color", "rgb") if (root / d).is_dir()), None)
    if color_dir is None or not (root / "depth").is_dir():
        raise ScanError(f"{root}: the Redwood layout needs image/ (or color/) and depth/ folders")
    colors, depths = images_in(color_dir), images_in(root / "depth")
    if [p.stem for p in colors] != [p.stem for p in depths] and len(colors) != len(depths):
        raise ScanError(f"{root}: {len(colors)} colour images in {color_dir.name}/ but {len(depths)} depth images in depth/")
    poses = read_trajectory_log(root / "trajectory.log")
    if len(poses) != len(depths):
        raise ScanError(f"{root / 'trajectory.log'} has {len(poses)} poses but depth/ has {len(depths)} images")
    json_path = find_json(root)
    if json_path is None:
        raise ScanError(f"{root}: no intrinsics JSON (looked for {', '.join(_JSON_NAMES)})")
    intr, scale = read_intrinsics_json(json_path)
    return FileScan(root, NAME, intr, poses, [p.stem for p in depths], colors, depths, scale)


