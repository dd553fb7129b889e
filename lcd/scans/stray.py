"""Stray Scanner captures (iOS; https://github.com/strayrobots/scanner, docs/format.md).

A capture is a folder::

    rgb.mp4              colour video (HEVC from the app), decoded with OpenCV
    depth/NNNNNN.png     uint16 millimetres, 256x192 (LiDAR); older versions: NNNNNN.npy (uint16 mm)
    confidence/NNNNNN.png  0 / 1 / 2 per depth pixel, higher is surer (optional)
    camera_matrix.csv    3x3 K at the video's size, comma separated
    odometry.csv         header ``timestamp, frame, x, y, z, qx, qy, qz, qw[, fx, fy, cx, cy, ...]``

Conventions mapped: ``odometry.csv`` rows are camera-to-world poses in OpenCV camera axes (x right,
y down, z forward), position in metres and quaternion ``qx qy qz qw``; columns are read by their header
names, in any order. ``frame`` is the video frame number and the name of the depth and confidence files.
Rows written as ``nan`` (the app's no-LiDAR "low-res depth" mode) are frames without a pose.
Depth pixels whose confidence is below ``min_confidence`` (default 1) read as 0. The depth camera is
the colour camera scaled to the depth's size (the app registers depth to the video).

The video is decoded forward, one frame at a time; reading frames in order never seeks.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lcd.geometry import Intrinsics, quaternion_to_matrix

from .base import DEFAULT_MAX_WIDTH, Scan, ScanError, check_pose, frame_camera, image_size, read_depth, read_matrix, scale_intrinsics

NAME = "stray"
COLUMNS = ("timestamp", "frame", "x", "y", "z", "qx", "qy", "qz", "qw")


def detect(root: Path) -> bool:
    return root.is_dir() and (root / "rgb.mp4").is_file() and ((root / "odometry.csv").is_file() or (root / "depth").is_dir())


def read_odometry(path: Path) -> tuple[np.ndarray, list[int], np.ndarray]:
    """odometry.csv -> (timestamps (F,), frame numbers, (F, 4, 4) camera-to-world poses, NaN where the row has none)."""
    if not path.is_file():
        raise ScanError(f"missing odometry {path}: a Stray Scanner capture needs its camera poses")
    lines = [line for line in path.read_text(errors="replace").splitlines() if line.strip()]
    if not lines:
        raise ScanError(f"{path} is empty")
    header = [h.strip().lower() for h in lines[0].split(",")]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise ScanError(f"{path}: the header lacks {', '.join(missing)} (expected {', '.join(COLUMNS)}; got {', '.join(header)})")
    col = {c: header.index(c) for c in COLUMNS}
    stamps, frames, poses = [], [], []
    for n, line in enumerate(lines[1:], 2):
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < len(header):
            raise ScanError(f"{path} line {n}: {len(parts)} columns, the header has {len(header)}")
        try:
            vals = {c: float(parts[i]) for c, i in col.items()}
        except ValueError as exc:
            raise ScanError(f"{path} line {n}: {exc}") from None
        if not np.isfinite(vals["frame"]) or vals["frame"] < 0 or vals["frame"] != int(vals["frame"]):
            raise ScanError(f"{path} line {n}: frame must be a frame number, got {parts[col['frame']]!r}")
        q = np.array([vals["qx"], vals["qy"], vals["qz"], vals["qw"]])
        T = np.full((4, 4), np.nan)
        t = np.array([vals["x"], vals["y"], vals["z"]])
        if np.isfinite(q).all() and np.isfinite(t).all():
            if abs(np.linalg.norm(q) - 1.0) > 1e-2:
                raise ScanError(f"{path} line {n}: the quaternion (qx, qy, qz, qw) = {q.tolist()} is not a unit rotation")
            T = np.eye(4)
            T[:3, :3] = quaternion_to_matrix(q)
            T[:3, 3] = t
            T = check_pose(T, f"{path} line {n}")
        stamps.append(vals["timestamp"])
        frames.append(int(vals["frame"]))
        poses.append(T)
    if not frames:
        raise ScanError(f"{path} has a header and no rows")
    return np.array(stamps), frames, np.stack(poses)


def _video_size(path: Path) -> tuple[int, int, int]:
    import cv2

    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise ScanError(f"{path}: OpenCV cannot open it as a video (missing, corrupt, or a codec this OpenCV lacks)")
        w, h, n = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        cap.release()
    if w <= 0 or h <= 0:
        raise ScanError(f"{path}: the video reports no frame size")
    return w, h, n


class StrayScan(Scan):
    """A Stray Scanner capture (see the module docstring)."""

    def __init__(self, root: Path, max_width: int | None = DEFAULT_MAX_WIDTH, min_confidence: int = 1):
        video = root / "rgb.mp4"
        if not video.is_file():
            raise ScanError(f"missing colour video {video}")
        stamps, frames, poses = read_odometry(root / "odometry.csv")
        width, height, count = _video_size(video)
        if count > 0 and max(frames) >= count:
            raise ScanError(f"{root / 'odometry.csv'} names frame {max(frames)}, but {video} has {count} frames")
        K = read_matrix(root / "camera_matrix.csv", (3, 3), "camera matrix", delimiter=",")
        try:
            color = Intrinsics.from_matrix(K, width, height)
        except ValueError as e:
            raise ScanError(f"{root / 'camera_matrix.csv'}: {e}") from None
        self.depth_paths = []
        for f in frames:
            png, npy = root / "depth" / f"{f:06d}.png", root / "depth" / f"{f:06d}.npy"
            self.depth_paths.append(npy if not png.is_file() and npy.is_file() else png)
        first = self.depth_paths[0]
        if not first.is_file():
            raise ScanError(f"missing depth {first} (a Stray Scanner capture has depth/NNNNNN.png per frame)")
        if first.suffix == ".npy":
            try:
                dh, dw = np.load(first, mmap_mode="r").shape[:2]
            except (OSError, ValueError) as exc:
                raise ScanError(f"cannot read depth array {first}: {exc}") from None
        else:
            dw, dh = image_size(first)
        self.confidence_paths = [root / "confidence" / f"{f:06d}.png" for f in frames] if (root / "confidence").is_dir() else None
        if not 0 <= int(min_confidence) <= 2:
            raise ValueError(f"min_confidence must be 0, 1 or 2, got {min_confidence}")
        self.min_confidence = int(min_confidence)
        self.video = video
        self.video_frames = frames
        super().__init__(root, NAME, frame_camera(color, max_width), poses, [f"{f:06d}" for f in frames], timestamps=stamps,
                         color_camera=color, depth_camera=scale_intrinsics(color, dw, dh))  # fmt: skip
        self._cap = None
        self._next = 0  # the video frame the open capture decodes next
        self._last: tuple[int, np.ndarray] | None = None

    def _read_color(self, i: int) -> np.ndarray:
        import cv2

        want = self.video_frames[i]
        if self._last is not None and self._last[0] == want:
            return self._last[1]
        if self._cap is None or want < self._next or want > self._next + 64:
            if self._cap is None:
                self._cap = cv2.VideoCapture(str(self.video))
                self._next = 0
            if want != self._next:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, want)
                self._next = want
        bgr = None
        while self._next <= want:
            ok, bgr = self._cap.read()
            if not ok:
                self.close()
                raise ScanError(f"{self.video} ends before frame {want} (truncated or corrupt)")
            self._next += 1
        if bgr.shape[:2] != (self.color_camera.height, self.color_camera.width):
            raise ScanError(f"{self.video} frame {want} is {bgr.shape[1]}x{bgr.shape[0]}, expected {self.color_camera.width}x{self.color_camera.height}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        self._last = (want, rgb)
        return rgb

    def _read_depth(self, i: int) -> np.ndarray:
        depth = read_depth(self.depth_paths[i], self.depth_camera, 1000.0)
        if self.confidence_paths is not None and self.min_confidence > 0:
            path = self.confidence_paths[i]
            if path.is_file():
                import cv2

                conf = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
                if conf is None or conf.shape[:2] != depth.shape:
                    raise ScanError(f"confidence map {path} is unreadable or not {depth.shape[1]}x{depth.shape[0]}")
                depth = np.where((conf if conf.ndim == 2 else conf[..., 0]) >= self.min_confidence, depth, np.float32(0.0))
        return depth.astype(np.float32, copy=False)

    def close(self) -> None:
        if getattr(self, "_cap", None) is not None:
            self._cap.release()
        self._cap, self._next, self._last = None, 0, None


def read(root: Path, max_width: int | None = DEFAULT_MAX_WIDTH, min_confidence: int = 1, **options) -> StrayScan:
    return StrayScan(root, max_width=max_width, min_confidence=min_confidence)
