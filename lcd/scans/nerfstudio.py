"""nerfstudio ``transforms.json`` captures: Polycam and Record3D exports, nerfstudio's own ``ns-process-data``
(https://docs.nerf.studio/quickstart/data_conventions.html).

``--scan`` takes the ``transforms.json`` file or its folder. The file holds::

    fl_x, fl_y, cx, cy, w, h     the pinhole camera, at the top or per frame (per-frame values win)
    frames: [{file_path, depth_file_path, transform_matrix, [fl_x, ...]}]
    depth_unit_scale_factor      metres per depth unit (default 1e-3: millimetres)

Conventions mapped: ``transform_matrix`` is camera-to-world in OpenGL camera axes (x right, y up,
z backward), turned into OpenCV axes by ``T @ diag(1, -1, -1, 1)``. Paths are relative to the JSON's
folder. Depth is a 16-bit PNG or a ``.npy``, both times ``depth_unit_scale_factor`` (as nerfstudio reads them), at any size: its camera is
the frame's colour camera scaled to the depth's size. Distortion coefficients are not applied (Polycam's
``corrected_images`` and nerfstudio's processed images are undistorted already). Frames are taken in
file-name order; where frames' cameras differ, each frame is resampled into the first one's.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from lcd.geometry import Intrinsics

from .base import DEFAULT_MAX_WIDTH, GL_TO_CV, FileScan, ScanError, check_pose, frame_camera, image_size, scale_intrinsics

NAME = "nerfstudio"
_CAMERA_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h")


def _json_path(root: Path) -> Path:
    return root if root.is_file() else root / "transforms.json"


def detect(root: Path) -> bool:
    path = _json_path(root)
    if not path.is_file() or path.suffix.lower() != ".json":
        return False
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 20)
    except OSError:
        return False
    return b'"frames"' in head and b"transform_matrix" in head


def _natural(s: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


def _camera(entry: dict, top: dict, where: str) -> Intrinsics:
    vals = {}
    for k in _CAMERA_KEYS:
        v = entry.get(k, top.get(k))
        if v is None:
            if k == "fl_y":
                v = entry.get("fl_x", top.get("fl_x"))
            if v is None:
                raise ScanError(f"{where}: no {k} (the camera needs fl_x, fl_y, cx, cy, w, h at the top or in the frame)")
        vals[k] = v
    try:
        return Intrinsics(float(vals["fl_x"]), float(vals["fl_y"]), float(vals["cx"]), float(vals["cy"]), int(vals["w"]), int(vals["h"]))
    except (TypeError, ValueError) as exc:
        raise ScanError(f"{where}: bad camera: {exc}") from None


class NerfstudioScan(FileScan):
    """A transforms.json capture (see the module docstring)."""

    def __init__(self, path: Path, max_width: int | None = DEFAULT_MAX_WIDTH):
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            raise ScanError(f"cannot read {path}: {exc}") from None
        if not isinstance(data, dict) or not isinstance(data.get("frames"), list) or not data["frames"]:
            raise ScanError(f"{path}: needs a non-empty 'frames' list")
        base = path.parent
        try:
            factor = float(data.get("depth_unit_scale_factor", 1e-3))
        except (TypeError, ValueError):
            raise ScanError(f"{path}: depth_unit_scale_factor must be a number, got {data.get('depth_unit_scale_factor')!r}") from None
        if not np.isfinite(factor) or factor <= 0:
            raise ScanError(f"{path}: depth_unit_scale_factor must be > 0, got {factor}")
        frames = []
        for n, fr in enumerate(data["frames"]):
            where = f"{path} frames[{n}]"
            if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
                raise ScanError(f"{where}: each frame needs file_path and transform_matrix")
            if not fr.get("depth_file_path"):
                raise ScanError(f"{where} ({fr['file_path']}) has no depth_file_path: an RGB-D capture needs depth per frame "
                                "(Polycam: export with depth; ns-process-data: --use-depth)")  # fmt: skip
            try:
                T = np.asarray(fr["transform_matrix"], dtype=np.float64)
            except (TypeError, ValueError):
                raise ScanError(f"{where}: transform_matrix must be 4x4 numbers") from None
            if T.shape == (3, 4):
                T = np.vstack([T, [0, 0, 0, 1]])
            T = check_pose(T, f"{where} transform_matrix")
            frames.append((str(fr["file_path"]), str(fr["depth_file_path"]), T @ GL_TO_CV, _camera(fr, data, where)))
        frames.sort(key=lambda f: _natural(f[0]))
        self._color_cams = [f[3] for f in frames]
        depth_paths = [base / f[1] for f in frames]
        if not depth_paths[0].is_file():
            raise ScanError(f"missing depth image {depth_paths[0]} (named by {path})")
        if depth_paths[0].suffix == ".npy":
            try:
                dh, dw = np.load(depth_paths[0], mmap_mode="r").shape[:2]
            except (OSError, ValueError) as exc:
                raise ScanError(f"cannot read depth array {depth_paths[0]}: {exc}") from None
        else:
            dw, dh = image_size(depth_paths[0])
        self._depth_size = (dw, dh)
        first = self._color_cams[0]
        super().__init__(path, NAME, frame_camera(first, max_width), np.stack([f[2] for f in frames]), [Path(f[0]).stem for f in frames],
                         [base / f[0] for f in frames], depth_paths, 1.0 / factor, color_camera=first,
                         depth_camera=scale_intrinsics(first, dw, dh))  # fmt: skip
        self.name = path.parent.name if path.name == "transforms.json" else path.stem

    def color_camera_of(self, i: int) -> Intrinsics:
        return self._color_cams[i]

    def _read_depth(self, i: int) -> np.ndarray:
        path = self.depth_paths[i]
        if path.suffix != ".npy":
            return super()._read_depth(i)
        try:  # nerfstudio scales a .npy by depth_unit_scale_factor whatever its dtype
            d = np.load(path, allow_pickle=False).astype(np.float32) / np.float32(self.depth_scale)
        except FileNotFoundError:
            raise ScanError(f"missing depth array {path}") from None
        except (OSError, ValueError) as exc:
            raise ScanError(f"cannot read depth array {path}: {exc}") from None
        cam = self.depth_camera_of(i)
        if d.shape != (cam.height, cam.width):
            raise ScanError(f"depth array {path} is {d.shape[1::-1] if d.ndim >= 2 else d.shape}, expected {cam.width}x{cam.height}")
        return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)

    def depth_camera_of(self, i: int) -> Intrinsics:
        return scale_intrinsics(self._color_cams[i], *self._depth_size)


def read(root: Path, max_width: int | None = DEFAULT_MAX_WIDTH, **options) -> NerfstudioScan:
    path = _json_path(root)
    if not path.is_file():
        raise ScanError(f"missing {path}")
    return NerfstudioScan(path, max_width=max_width)
