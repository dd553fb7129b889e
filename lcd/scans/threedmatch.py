"""3DMatch / 7-Scenes layout: ``frame-XXXXXX.color.jpg|png``, ``frame-XXXXXX.depth.png`` (uint16 mm),
``frame-XXXXXX.pose.txt`` (4x4 camera-to-world, OpenCV camera axes) and ``camera-intrinsics.txt`` (3x3);
also a root whose frames live in ``seq-*/`` folders.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from lcd.geometry import Intrinsics

from .base import FileScan, ScanError, image_size, read_matrix

NAME = "3dmatch"


def detect(root: Path) -> bool:
    return root.is_dir() and ((root / "camera-intrinsics.txt").is_file() or any(root.glob("frame-*.pose.txt")))


_FRAME_RE = re.compile(r"^(frame-\d+)\.(color\.(?:jpg|png)|depth\.png|pose\.txt)$")


def read(root: Path, **options) -> FileScan:
    folders = [root]
    if not any(_FRAME_RE.match(p.name) for p in root.iterdir()):
        folders = sorted(p for p in root.glob("seq-*") if p.is_dir())
    names, colors, depths, poses = [], [], [], []
    for folder in folders:
        stems: dict[str, dict[str, Path]] = {}
        for p in folder.iterdir():
            m = _FRAME_RE.match(p.name)
            if m:
                kind = m.group(2).split(".")[0]
                stems.setdefault(m.group(1), {})[kind] = p
        for stem in sorted(stems):
            files = stems[stem]
            names.append(stem if folder == root else f"{folder.name}/{stem}")
            colors.append(files.get("color", folder / f"{stem}.color.jpg"))
            depths.append(files.get("depth", folder / f"{stem}.depth.png"))
            poses.append(read_matrix(files.get("pose", folder / f"{stem}.pose.txt"), (4, 4), "pose file"))
    if not names:
        raise ScanError(f"{root}: no frame-XXXXXX.depth.png / .color.jpg / .pose.txt files found (3DMatch layout)")
    K = read_matrix(root / "camera-intrinsics.txt", (3, 3), "intrinsics file")
    width, height = image_size(depths[0])
    try:
        intr = Intrinsics.from_matrix(K, width, height)
    except ValueError as e:
        raise ScanError(f"{root / 'camera-intrinsics.txt'}: {e}") from None
    return FileScan(root, NAME, intr, np.stack(poses), names, colors, depths, 1000.0)


