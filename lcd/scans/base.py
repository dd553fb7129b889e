"""What every scan reader gives: a :class:`Scan` of RGB-D frames with camera-to-world poses, read one frame at a time.

A reader fills in the scan's frame list, poses and cameras and reads one frame's colour and depth
in the capture's own sizes (:meth:`Scan._read_color`, :meth:`Scan._read_depth`). This module makes
every frame consistent: where colour and depth come at different sizes or from different pinhole
cameras, both are resampled into one frame camera (``Scan.intrinsics``): the colour camera scaled to
at most ``max_width`` pixels wide. Colour is area-averaged (or bilinear where it is enlarged); depth
takes its nearest sample, never a blend of two surfaces. The two cameras must share their centre and
axes (true of every format read here: the apps and datasets register depth to the colour camera).

Scaling a camera by ``s`` keeps pixel centres on the pixel grid of :mod:`lcd.geometry`:
``fx' = s fx`` and ``cx' = s (cx + 0.5) - 0.5``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from lcd.geometry import Intrinsics

# Depth PNG values that mean "no measurement" (Kinect v1 / 3DMatch write 65535 for saturation).
INVALID_DEPTH = (0, 65535)
DEFAULT_MAX_WIDTH = 640  # pixels: phone video (1920x1440) is read at 640x480, like the research scans
_IMAGE_EXTS = (".jpg", ".jpeg", ".png")


class ScanError(ValueError):
    """A scan folder or one of its files is missing, malformed or corrupt (the message names the file)."""


@dataclass
class Frame:
    """One RGB-D frame.

    color: (H, W, 3) uint8 RGB; depth: (H, W) float32 metres, 0 = invalid;
    pose: (4, 4) float64 camera-to-world (non-finite when the scan flags the frame invalid).
    """

    index: int
    name: str
    color: np.ndarray
    depth: np.ndarray
    pose: np.ndarray
    intrinsics: Intrinsics


def scale_intrinsics(intr: Intrinsics, width: int, height: int) -> Intrinsics:
    """The same camera at another image size (the field of view kept)."""
    sx, sy = width / intr.width, height / intr.height
    return Intrinsics(intr.fx * sx, intr.fy * sy, sx * (intr.cx + 0.5) - 0.5, sy * (intr.cy + 0.5) - 0.5, int(width), int(height))


def frame_camera(color: Intrinsics, max_width: int | None = DEFAULT_MAX_WIDTH) -> Intrinsics:
    """The frame camera of a scan: the colour camera, scaled down to at most ``max_width`` pixels wide."""
    if max_width is None or color.width <= max_width:
        return color
    s = max_width / color.width
    return scale_intrinsics(color, max_width, max(1, int(round(color.height * s))))


def _source_grid(src: Intrinsics, dst: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """For each destination pixel centre, its (u, v) in the source image (shared centre and axes)."""
    u = (np.arange(dst.width) - dst.cx) * (src.fx / dst.fx) + src.cx
    v = (np.arange(dst.height) - dst.cy) * (src.fy / dst.fy) + src.cy
    return u, v


def _is_scaling(src: Intrinsics, dst: Intrinsics, tol: float = 1e-3) -> bool:
    """True when dst is src resized to its size (what cv2.resize does), so resize's filters apply."""
    s = scale_intrinsics(src, dst.width, dst.height)
    return np.allclose([s.fx, s.fy, s.cx, s.cy], [dst.fx, dst.fy, dst.cx, dst.cy], atol=tol)


def resample_color(rgb: np.ndarray, src: Intrinsics, dst: Intrinsics) -> np.ndarray:
    """(H, W, 3) uint8 colour of camera ``src`` seen by camera ``dst``."""
    if (src.width, src.height) == (dst.width, dst.height) and _is_scaling(src, dst):
        return rgb
    import cv2

    if _is_scaling(src, dst):
        shrink = dst.width < src.width
        return cv2.resize(rgb, (dst.width, dst.height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    u, v = _source_grid(src, dst)
    mx, my = np.meshgrid(u.astype(np.float32), v.astype(np.float32))
    return cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def resample_depth(depth: np.ndarray, src: Intrinsics, dst: Intrinsics) -> np.ndarray:
    """(H, W) float32 metres of camera ``src`` seen by camera ``dst``: nearest sample, 0 outside the source."""
    if (src.width, src.height) == (dst.width, dst.height) and _is_scaling(src, dst):
        return depth
    u, v = _source_grid(src, dst)
    iu, iv = np.floor(u + 0.5).astype(np.int64), np.floor(v + 0.5).astype(np.int64)
    ok_u, ok_v = (iu >= 0) & (iu < src.width), (iv >= 0) & (iv < src.height)
    out = depth[np.clip(iv, 0, src.height - 1)][:, np.clip(iu, 0, src.width - 1)].astype(np.float32, copy=True)
    out[~ok_v] = 0.0
    out[:, ~ok_u] = 0.0
    return out


def check_pose(T: np.ndarray, where: str, tol: float = 1e-3) -> np.ndarray:
    """A (4, 4) camera-to-world pose; non-finite stays (the frame is flagged invalid), a non-rotation is a ScanError."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ScanError(f"{where}: a pose must be 4x4, got {T.shape}")
    if not np.isfinite(T).all():
        return np.full((4, 4), np.nan)
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol or np.linalg.det(R) < 0:
        raise ScanError(f"{where}: the pose's rotation is not a rotation (|R^T R - I| = {err:.3g}, det {np.linalg.det(R):.3g})")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-6:
        raise ScanError(f"{where}: a pose's last row must be 0 0 0 1, got {T[3].tolist()}")
    return T


# OpenGL / ARKit / nerfstudio cameras look down -z with y up; ours (OpenCV) look down +z with y down.
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


class Scan:
    """A sequence of RGB-D frames with poses; each frame is read and decoded when asked for.

    poses: (F, 4, 4) float64 camera-to-world in OpenCV camera axes; valid: (F,) bool, True where the pose
    is finite; intrinsics: the frame camera every :meth:`color` and :meth:`depth` is in; timestamps:
    (F,) float64 seconds where the capture records them, else None. A reader subclasses it and
    implements ``_read_color`` / ``_read_depth`` in the capture's own cameras (``color_camera`` and
    ``depth_camera``, both the frame camera unless given).
    """

    def __init__(
        self, root: Path, layout: str, intrinsics: Intrinsics, poses: np.ndarray, frame_names: list[str], *, depth_scale: float = 1000.0,
        timestamps: np.ndarray | None = None, color_camera: Intrinsics | None = None, depth_camera: Intrinsics | None = None,
    ):  # fmt: skip
        n = len(frame_names)
        poses = np.asarray(poses, dtype=np.float64)
        if poses.shape != (n, 4, 4):
            raise ScanError(f"{root}: inconsistent frame lists ({n} names, poses {poses.shape})")
        if n == 0:
            raise ScanError(f"{root}: the scan has no frames")
        self.root = Path(root)
        self.name = self.root.stem if self.root.is_file() else self.root.name
        self.layout = layout
        self.intrinsics = intrinsics
        self.color_camera = color_camera or intrinsics
        self.depth_camera = depth_camera or intrinsics
        self.poses = poses
        self.frame_names = list(frame_names)
        self.depth_scale = float(depth_scale)
        self.timestamps = None if timestamps is None else np.asarray(timestamps, dtype=np.float64)
        self.valid = np.isfinite(self.poses).all(axis=(1, 2))

    def __len__(self) -> int:
        return len(self.frame_names)

    def __repr__(self) -> str:
        return f"Scan({self.name!r}, layout={self.layout!r}, frames={len(self)}, valid={int(self.valid.sum())}, {self.intrinsics.width}x{self.intrinsics.height})"

    def __fspath__(self) -> str:  # a scan stands where its path did (reports, Path(scan), open_scan(scan))
        return str(self.root)

    def __str__(self) -> str:
        return str(self.root)

    def _check_index(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {self.name} with {len(self)} frames")
        return int(i) % len(self)

    def _read_color(self, i: int) -> np.ndarray:  # pragma: no cover - each reader's
        raise NotImplementedError

    def _read_depth(self, i: int) -> np.ndarray:  # pragma: no cover - each reader's
        raise NotImplementedError

    def color_camera_of(self, i: int) -> Intrinsics:
        """The camera frame i's colour was taken with (a capture with per-frame intrinsics overrides it)."""
        return self.color_camera

    def depth_camera_of(self, i: int) -> Intrinsics:
        return self.depth_camera

    def color(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame i, in the frame camera."""
        i = self._check_index(i)
        return resample_color(self._read_color(i), self.color_camera_of(i), self.intrinsics)

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 metres of frame i, 0 = invalid, in the frame camera."""
        i = self._check_index(i)
        return resample_depth(self._read_depth(i), self.depth_camera_of(i), self.intrinsics)

    def frame(self, i: int) -> Frame:
        i = self._check_index(i)
        return Frame(i, self.frame_names[i], self.color(i), self.depth(i), self.poses[i].copy(), self.intrinsics)

    def frames(self, indices=None) -> Iterator[Frame]:
        """The frames (all, or ``indices`` in the order given), one decoded at a time: a long capture is never in memory at once."""
        for i in range(len(self)) if indices is None else indices:
            yield self.frame(int(i))

    def color_file(self, i: int) -> Path | None:
        """Frame i's own encoded colour file (JPEG / PNG) when it already is the frame image, else None (decode with :meth:`color`)."""
        return None

    def depth_file(self, i: int) -> Path | None:
        """Frame i's own 16-bit depth PNG (``depth_scale`` units a metre) when it already is the frame depth, else None."""
        return None

    def color_jpeg(self, i: int, quality: int = 95) -> bytes:
        """Frame i's colour in the frame camera as JPEG bytes (what an upload sends of a frame that is not a file)."""
        import cv2

        ok, data = cv2.imencode(".jpg", cv2.cvtColor(self.color(i), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        if not ok:
            raise ScanError(f"{self.root}: cannot encode frame {i} as JPEG")
        return data.tobytes()

    def timestamp(self, i: int) -> float | None:
        """Frame i's capture time in seconds, where the capture records one."""
        return None if self.timestamps is None else float(self.timestamps[self._check_index(i)])

    def close(self) -> None:
        """Release open files (a video, an archive); the scan reopens them when read again."""

    def __getstate__(self) -> dict:  # open handles stay behind: a scan crosses process boundaries as its lists
        self.close()
        return self.__dict__.copy()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_color(path: Path, intr: Intrinsics | None = None) -> np.ndarray:
    """Decode a colour image to (H, W, 3) uint8 RGB; ScanError names a missing or corrupt file."""
    path = Path(path)
    if not path.is_file():
        raise ScanError(f"missing colour image {path}")
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ScanError(f"cannot decode colour image {path} (corrupt or not an image)")
    if intr is not None and img.shape[:2] != (intr.height, intr.width):
        raise ScanError(f"colour image {path} is {img.shape[1]}x{img.shape[0]}, expected {intr.width}x{intr.height}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_color(data: bytes, where: str, intr: Intrinsics | None = None) -> np.ndarray:
    """Decode JPEG / PNG bytes to (H, W, 3) uint8 RGB; ScanError names ``where``."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if img is None:
        raise ScanError(f"cannot decode the colour image {where} (corrupt or not a JPEG / PNG)")
    if intr is not None and img.shape[:2] != (intr.height, intr.width):
        raise ScanError(f"colour image {where} is {img.shape[1]}x{img.shape[0]}, expected {intr.width}x{intr.height}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def raw_depth(raw: np.ndarray, where: str, intr: Intrinsics | None, depth_scale: float) -> np.ndarray:
    """uint16 raw depth -> (H, W) float32 metres (0 and 65535 -> 0), checked against the camera's size."""
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise ScanError(f"depth image {where} must be single-channel uint16, got {raw.dtype} with shape {raw.shape}")
    if intr is not None and raw.shape != (intr.height, intr.width):
        raise ScanError(f"depth image {where} is {raw.shape[1]}x{raw.shape[0]}, expected {intr.width}x{intr.height}")
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    depth[(raw == INVALID_DEPTH[0]) | (raw == INVALID_DEPTH[1])] = 0.0
    return depth


def read_depth(path: Path, intr: Intrinsics | None = None, depth_scale: float = 1000.0) -> np.ndarray:
    """Decode a uint16 depth PNG, or a .npy of uint16 raw units or float metres, to (H, W) float32 metres (0 and 65535 -> 0)."""
    path = Path(path)
    if not path.is_file():
        raise ScanError(f"missing depth image {path}")
    if path.suffix == ".npy":
        try:
            raw = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise ScanError(f"cannot read depth array {path}: {exc}") from None
        if raw.ndim == 2 and raw.dtype.kind == "f":  # metres already
            if intr is not None and raw.shape != (intr.height, intr.width):
                raise ScanError(f"depth array {path} is {raw.shape[1]}x{raw.shape[0]}, expected {intr.width}x{intr.height}")
            d = raw.astype(np.float32)
            return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
        return raw_depth(raw, str(path), intr, depth_scale)
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ScanError(f"cannot decode depth image {path} (corrupt or not an image)")
    return raw_depth(raw, str(path), intr, depth_scale)


def image_size(path: Path, what: str = "depth image") -> tuple[int, int]:
    """(width, height) of a PNG or JPEG from its header."""
    from lcd.codec import image_size as header_size

    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
            size = header_size(head)
            if size is None and len(head) == 1 << 16:  # a JPEG whose metadata comes before its frame header
                size = header_size(head + f.read())
    except OSError as exc:
        raise ScanError(f"cannot read {what} {path} ({exc.strerror or exc}) to read the image size") from None
    if size is None:
        raise ScanError(f"cannot read the image size of {what} {path} (corrupt, or not a PNG or JPEG)")
    return size[1], size[2]


def read_matrix(path: Path, shape: tuple[int, int], what: str, delimiter: str | None = None) -> np.ndarray:
    if not path.is_file():
        raise ScanError(f"missing {what} {path}")
    try:
        text = path.read_text()
        values = [float(x) for x in (text.replace(delimiter, " ") if delimiter else text).split()]
    except (ValueError, UnicodeDecodeError) as e:
        raise ScanError(f"malformed {what} {path}: {e}") from None
    if len(values) != shape[0] * shape[1]:
        raise ScanError(f"malformed {what} {path}: expected {shape[0]}x{shape[1]} numbers, got {len(values)}")
    return np.array(values).reshape(shape)


def images_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_EXTS)


class FileScan(Scan):
    """A scan whose every frame is a colour file and a depth file (3DMatch, Redwood, TUM, nerfstudio, ARKitScenes)."""

    def __init__(self, root: Path, layout: str, intrinsics: Intrinsics, poses: np.ndarray, frame_names: list[str], color_paths: list[Path],
                 depth_paths: list[Path], depth_scale: float, **kwargs):  # fmt: skip
        if not (len(color_paths) == len(frame_names) and len(depth_paths) == len(frame_names)):
            raise ScanError(f"{root}: inconsistent frame lists ({len(frame_names)} names, {len(color_paths)} colour, {len(depth_paths)} depth)")
        super().__init__(root, layout, intrinsics, poses, frame_names, depth_scale=depth_scale, **kwargs)
        self.color_paths = list(color_paths)
        self.depth_paths = list(depth_paths)

    def _read_color(self, i: int) -> np.ndarray:
        return read_color(self.color_paths[i], self.color_camera_of(i))

    def _read_depth(self, i: int) -> np.ndarray:
        return read_depth(self.depth_paths[i], self.depth_camera_of(i), self.depth_scale)

    def color_file(self, i: int) -> Path | None:
        i = self._check_index(i)
        return self.color_paths[i] if self.color_camera_of(i) == self.intrinsics else None

    def depth_file(self, i: int) -> Path | None:
        i = self._check_index(i)
        p = self.depth_paths[i]
        return p if self.depth_camera_of(i) == self.intrinsics and p.suffix.lower() == ".png" else None
