"""ARKitScenes captures (https://github.com/apple/ARKitScenes, DATA.md): a ``<video_id>_frames`` folder::

    lowres_wide/<video_id>_<ts>.png              colour, 256x192
    lowres_depth/<video_id>_<ts>.png             uint16 millimetres
    lowres_wide_intrinsics/<video_id>_<ts>.pincam  one line: w h fx fy cx cy
    lowres_wide.traj                             per line: ts rx ry rz tx ty tz

Conventions mapped: a ``.traj`` line is the WORLD-TO-CAMERA transform (rotation as an axis-angle vector in
radians, translation in metres) in OpenCV camera axes; it is inverted into our camera-to-world poses. The
trajectory runs at its own rate: each frame takes the pose nearest its timestamp within ``MAX_DT``, and a
frame with none is kept with ``valid`` False. Each frame has its own ``.pincam``; where they differ, a
frame is resampled into the first frame's camera. ``--scan`` takes the ``_frames`` folder or the video
folder holding it.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from lcd.geometry import Intrinsics

from .base import DEFAULT_MAX_WIDTH, FileScan, ScanError, check_pose, frame_camera

NAME = "arkitscenes"
MAX_DT = 0.05  # seconds between a frame and its pose (the trajectory is at 10-60 Hz)
_NAME_RE = re.compile(r"^(.+)_(\d+(?:\.\d+)?)\.png$")


def _frames_dir(root: Path) -> Path:
    if root.is_dir() and not (root / "lowres_wide").is_dir():
        inner = sorted(p for p in root.glob("*_frames") if (p / "lowres_wide").is_dir())
        if len(inner) == 1:
            return inner[0]
    return root


def detect(root: Path) -> bool:
    d = _frames_dir(root)
    return d.is_dir() and (d / "lowres_wide").is_dir() and (d / "lowres_wide.traj").is_file()


def axis_angle_to_matrix(r: np.ndarray) -> np.ndarray:
    """(3,) axis-angle (radians) -> (3, 3) rotation (Rodrigues' formula)."""
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * (Kx @ Kx)


def read_traj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """lowres_wide.traj -> (timestamps (P,), (P, 4, 4) camera-to-world)."""
    if not path.is_file():
        raise ScanError(f"missing trajectory {path}: an ARKitScenes capture needs its camera poses")
    stamps, poses = [], []
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 7:
            raise ScanError(f"{path} line {n}: expected 7 columns (ts rx ry rz tx ty tz), got {len(parts)}")
        try:
            v = np.array([float(x) for x in parts])
        except ValueError as exc:
            raise ScanError(f"{path} line {n}: {exc}") from None
        T = np.full((4, 4), np.nan)
        if np.isfinite(v).all():
            W = np.eye(4)
            W[:3, :3] = axis_angle_to_matrix(v[1:4])
            W[:3, 3] = v[4:7]
            T = np.linalg.inv(W)
        stamps.append(v[0])
        poses.append(check_pose(T, f"{path} line {n}"))
    if not stamps:
        raise ScanError(f"{path} has no poses")
    order = np.argsort(stamps, kind="stable")
    return np.asarray(stamps)[order], np.stack(poses)[order]


def read_pincam(path: Path) -> Intrinsics:
    try:
        w, h, fx, fy, cx, cy = (float(x) for x in path.read_text().split())
        return Intrinsics(fx, fy, cx, cy, int(w), int(h))
    except FileNotFoundError:
        raise ScanError(f"missing intrinsics {path}") from None
    except (ValueError, TypeError) as exc:
        raise ScanError(f"malformed intrinsics {path}: expected 'w h fx fy cx cy' ({exc})") from None


class ARKitScenesScan(FileScan):
    """A ``<video_id>_frames`` folder (see the module docstring)."""

    def __init__(self, root: Path, max_width: int | None = DEFAULT_MAX_WIDTH):
        entries = []
        for p in (root / "lowres_wide").iterdir():
            m = _NAME_RE.match(p.name)
            if m:
                entries.append((float(m.group(2)), p))
        if not entries:
            raise ScanError(f"{root / 'lowres_wide'}: no <video_id>_<timestamp>.png frames")
        entries.sort()
        stamps = np.array([t for t, _ in entries])
        t_pose, pose_list = read_traj(root / "lowres_wide.traj")
        idx = np.clip(np.searchsorted(t_pose, stamps), 1, len(t_pose) - 1) if len(t_pose) > 1 else np.zeros(len(stamps), int)
        if len(t_pose) > 1:
            idx = np.where(np.abs(stamps - t_pose[idx - 1]) <= np.abs(t_pose[idx] - stamps), idx - 1, idx)
        poses = np.where((np.abs(t_pose[idx] - stamps) <= MAX_DT)[:, None, None], pose_list[idx], np.nan)
        self._cams = [read_pincam(root / "lowres_wide_intrinsics" / (p.stem + ".pincam")) for _, p in entries]
        first = self._cams[0]
        super().__init__(root, NAME, frame_camera(first, max_width), poses, [p.stem for _, p in entries], [p for _, p in entries],
                         [root / "lowres_depth" / p.name for _, p in entries], 1000.0, timestamps=stamps, color_camera=first)  # fmt: skip
        if not self.depth_paths[0].is_file():
            raise ScanError(f"missing depth {self.depth_paths[0]} (lowres_depth/ has a PNG per lowres_wide/ frame)")

    def color_camera_of(self, i: int) -> Intrinsics:
        return self._cams[i]

    def depth_camera_of(self, i: int) -> Intrinsics:
        return self._cams[i]


def read(root: Path, max_width: int | None = DEFAULT_MAX_WIDTH, **options) -> ARKitScenesScan:
    return ARKitScenesScan(_frames_dir(root), max_width=max_width)
