"""RGB-D scan readers: 3DMatch, Open3D/Redwood and TUM RGB-D layouts.

Every reader gives the same thing: a :class:`Scan` of frames with camera-to-world
poses in metres, loaded lazily one frame at a time.

Layouts (auto-detected by :func:`open_scan`):

- ``3dmatch``: ``frame-XXXXXX.color.jpg|png``, ``frame-XXXXXX.depth.png`` (uint16 mm),
  ``frame-XXXXXX.pose.txt`` (4x4) and ``camera-intrinsics.txt`` (3x3); also a root
  whose frames live in ``seq-*/`` folders.
- ``redwood``: ``image/`` (or ``color/``), ``depth/``, ``trajectory.log`` (a header
  line then four matrix rows per frame) and an intrinsics JSON: either
  ``{"fx", "fy", "cx", "cy", "width", "height", "depth_scale"}`` or Open3D's
  PinholeCameraIntrinsic ``{"width", "height", "intrinsic_matrix": column-major 9}``.
- ``tum``: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` (``ts tx ty tz qx qy qz qw``),
  depth scale 5000; frames are depth images associated with the nearest colour image
  and pose within 0.02 s. Intrinsics from ``camera.json`` or the freiburg1/2/3 name.

OpenCV is imported only to decode pixels: opening a scan (file lists, poses, intrinsics,
the image size from a PNG header) needs numpy alone, so the SDK's map builder
(``lcd map build``) reads scans without it.

Depth values 0 and 65535 are invalid and read as 0. Frames whose pose is not finite
(7-Scenes and TUM have some) stay in the scan with ``Scan.valid[i] == False``.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from lcd.geometry import Intrinsics, quaternion_to_matrix

LAYOUTS = ("3dmatch", "redwood", "tum")

# Depth PNG values that mean "no measurement" (Kinect v1 / 3DMatch write 65535 for saturation).
INVALID_DEPTH = (0, 65535)

# Published TUM RGB-D calibrations (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats).
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
TUM_DEPTH_SCALE = 5000.0
TUM_MAX_DT = 0.02  # seconds, association tolerance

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


class Scan:
    """A sequence of RGB-D frames with poses; images are decoded on demand.

    poses: (F, 4, 4) float64 camera-to-world; valid: (F,) bool, True where the pose is finite.
    """

    def __init__(
        self,
        root: Path,
        layout: str,
        intrinsics: Intrinsics,
        poses: np.ndarray,
        frame_names: list[str],
        color_paths: list[Path],
        depth_paths: list[Path],
        depth_scale: float,
    ):
        n = len(frame_names)
        if not (poses.shape == (n, 4, 4) and len(color_paths) == n and len(depth_paths) == n):
            raise ScanError(f"{root}: inconsistent frame lists ({n} names, {len(color_paths)} colour, {len(depth_paths)} depth, poses {poses.shape})")
        if n == 0:
            raise ScanError(f"{root}: the scan has no frames")
        self.root = Path(root)
        self.name = self.root.name
        self.layout = layout
        self.intrinsics = intrinsics
        self.poses = poses.astype(np.float64)
        self.frame_names = list(frame_names)
        self.color_paths = list(color_paths)
        self.depth_paths = list(depth_paths)
        self.depth_scale = float(depth_scale)
        self.valid = np.isfinite(self.poses).all(axis=(1, 2))

    def __len__(self) -> int:
        return len(self.frame_names)

    def __repr__(self) -> str:
        return f"Scan({self.name!r}, layout={self.layout!r}, frames={len(self)}, valid={int(self.valid.sum())}, {self.intrinsics.width}x{self.intrinsics.height})"

    def _check_index(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {self.name} with {len(self)} frames")
        return int(i) % len(self)

    def color(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame i."""
        i = self._check_index(i)
        return read_color(self.color_paths[i], self.intrinsics)

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 metres of frame i, 0 = invalid."""
        i = self._check_index(i)
        return read_depth(self.depth_paths[i], self.intrinsics, self.depth_scale)

    def frame(self, i: int) -> Frame:
        i = self._check_index(i)
        return Frame(i, self.frame_names[i], self.color(i), self.depth(i), self.poses[i].copy(), self.intrinsics)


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


def read_depth(path: Path, intr: Intrinsics | None = None, depth_scale: float = 1000.0) -> np.ndarray:
    """Decode a uint16 depth PNG to (H, W) float32 metres (0 and 65535 -> 0)."""
    path = Path(path)
    if not path.is_file():
        raise ScanError(f"missing depth image {path}")
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ScanError(f"cannot decode depth image {path} (corrupt or not an image)")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise ScanError(f"depth image {path} must be single-channel uint16, got {raw.dtype} with shape {raw.shape}")
    if intr is not None and raw.shape != (intr.height, intr.width):
        raise ScanError(f"depth image {path} is {raw.shape[1]}x{raw.shape[0]}, expected {intr.width}x{intr.height}")
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    depth[(raw == INVALID_DEPTH[0]) | (raw == INVALID_DEPTH[1])] = 0.0
    return depth


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG or JPEG from its header."""
    from lcd.codec import image_size

    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
            size = image_size(head)
            if size is None and len(head) == 1 << 16:  # a JPEG whose metadata comes before its frame header
                size = image_size(head + f.read())
    except OSError as exc:
        raise ScanError(f"cannot read depth image {path} ({exc.strerror or exc}) to read the image size") from None
    if size is None:
        raise ScanError(f"cannot read the image size of depth image {path} (corrupt, or not a PNG or JPEG)")
    return size[1], size[2]


def _read_matrix(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    if not path.is_file():
        raise ScanError(f"missing {what} {path}")
    try:
        values = [float(x) for x in path.read_text().split()]
    except ValueError as e:
        raise ScanError(f"malformed {what} {path}: {e}") from None
    if len(values) != shape[0] * shape[1]:
        raise ScanError(f"malformed {what} {path}: expected {shape[0]}x{shape[1]} numbers, got {len(values)}")
    return np.array(values).reshape(shape)


# ---------------------------------------------------------------- 3DMatch


_FRAME_RE = re.compile(r"^(frame-\d+)\.(color\.(?:jpg|png)|depth\.png|pose\.txt)$")


def _open_3dmatch(root: Path) -> Scan:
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
            poses.append(_read_matrix(files.get("pose", folder / f"{stem}.pose.txt"), (4, 4), "pose file"))
    if not names:
        raise ScanError(f"{root}: no frame-XXXXXX.depth.png / .color.jpg / .pose.txt files found (3DMatch layout)")
    K = _read_matrix(root / "camera-intrinsics.txt", (3, 3), "intrinsics file")
    width, height = _image_size(depths[0])
    try:
        intr = Intrinsics.from_matrix(K, width, height)
    except ValueError as e:
        raise ScanError(f"{root / 'camera-intrinsics.txt'}: {e}") from None
    return Scan(root, "3dmatch", intr, np.stack(poses), names, colors, depths, 1000.0)


# ---------------------------------------------------------------- Redwood / Open3D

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


def _find_json(root: Path) -> Path | None:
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


def _images_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_EXTS)


def _open_redwood(root: Path) -> Scan:
    color_dir = next((root / d for d in ("image", "color", "rgb") if (root / d).is_dir()), None)
    if color_dir is None or not (root / "depth").is_dir():
        raise ScanError(f"{root}: the Redwood layout needs image/ (or color/) and depth/ folders")
    colors, depths = _images_in(color_dir), _images_in(root / "depth")
    if [p.stem for p in colors] != [p.stem for p in depths] and len(colors) != len(depths):
        raise ScanError(f"{root}: {len(colors)} colour images in {color_dir.name}/ but {len(depths)} depth images in depth/")
    poses = read_trajectory_log(root / "trajectory.log")
    if len(poses) != len(depths):
        raise ScanError(f"{root / 'trajectory.log'} has {len(poses)} poses but depth/ has {len(depths)} images")
    json_path = _find_json(root)
    if json_path is None:
        raise ScanError(f"{root}: no intrinsics JSON (looked for {', '.join(_JSON_NAMES)})")
    intr, scale = read_intrinsics_json(json_path)
    return Scan(root, "redwood", intr, poses, [p.stem for p in depths], colors, depths, scale)


# ---------------------------------------------------------------- TUM RGB-D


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


def _open_tum(root: Path) -> Scan:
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
    json_path = _find_json(root)
    if json_path is not None:
        intr, scale = read_intrinsics_json(json_path, TUM_DEPTH_SCALE)
    else:
        key = next((k for k in TUM_INTRINSICS if k in root.name), None)
        if key is None:
            raise ScanError(f"{root}: TUM scans carry no intrinsics; add camera.json or name the folder after freiburg1/2/3")
        width, height = _image_size(depths[0])
        intr, scale = Intrinsics(*TUM_INTRINSICS[key], width, height), TUM_DEPTH_SCALE
    return Scan(root, "tum", intr, np.stack(poses), names, colors, depths, scale)


# ---------------------------------------------------------------- entry point


def detect_layout(root: Path) -> str:
    """'3dmatch', 'redwood' or 'tum' from the files in root; ScanError if none fits."""
    root = Path(root)
    if not root.is_dir():
        raise ScanError(f"scan folder {root} does not exist")
    if (root / "camera-intrinsics.txt").is_file() or any(root.glob("frame-*.pose.txt")):
        return "3dmatch"
    if (root / "trajectory.log").is_file():
        return "redwood"
    if (root / "rgb.txt").is_file() and (root / "depth.txt").is_file():
        return "tum"
    raise ScanError(
        f"{root}: unknown scan layout; expected camera-intrinsics.txt + frame-*.pose.txt (3DMatch), "
        "trajectory.log + image/ + depth/ (Redwood) or rgb.txt + depth.txt + groundtruth.txt (TUM)"
    )


def open_scan(path: str | Path, layout: str | None = None) -> Scan:
    """Open a scan folder, auto-detecting its layout unless given (one of LAYOUTS)."""
    root = Path(path).expanduser().resolve()
    layout = layout or detect_layout(root)
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if not root.is_dir():
        raise ScanError(f"scan folder {root} does not exist")
    return {"3dmatch": _open_3dmatch, "redwood": _open_redwood, "tum": _open_tum}[layout](root)


def parse_frames(spec: str | None) -> slice | None:
    """'a:b' or 'a:b:c' (a Python slice over frame indices) -> slice; None or '' -> None."""
    if spec is None or spec == "":
        return None
    if isinstance(spec, slice):
        return spec
    parts = spec.split(":")
    if len(parts) not in (2, 3):
        raise ValueError(f"--frames must look like a:b or a:b:c, got {spec!r}")
    try:
        return slice(*(int(p) if p.strip() else None for p in parts))
    except ValueError:
        raise ValueError(f"--frames must hold integers, got {spec!r}") from None


def frames_str(frames: slice | None) -> str | None:
    """A frame slice as the 'a:b' text of ``--frames`` (None stays None)."""
    if frames is None:
        return None
    parts = [frames.start, frames.stop] + ([frames.step] if frames.step is not None else [])
    return ":".join("" if x is None else str(x) for x in parts)


def parse_frame_set(spec: str | None, count: int) -> set[int]:
    """Frame indices of a comma-separated list of slices and indices (``"90:111,200,300:321"``) of a scan of ``count`` frames."""
    out: set[int] = set()
    if not spec:
        return out
    idx = np.arange(count)
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        if ":" in part:
            out.update(int(i) for i in idx[parse_frames(part)])
        else:
            try:
                i = int(part)
            except ValueError:
                raise ValueError(f"not a frame index or range: {part!r} (use e.g. 90:111,200)") from None
            if not -count <= i < count:
                raise ValueError(f"frame {i} out of range for a scan of {count} frames")
            out.add(i % count)
    return out


def plan_submaps(frames: list[int] | np.ndarray, submap_frames: int = 30, overlap: int = 10, keyframe_stride: int = 3) -> list[list[int]]:
    """Cut a scan's usable frames (sorted indices) into submaps of consecutive frames; returns each one's keyframes.

    Runs of ``submap_frames`` usable frames, each starting ``submap_frames - overlap`` frames
    after the last, the last run ending at the last frame (so every frame is in a submap);
    every ``keyframe_stride``-th frame of a run is one of its keyframes (the run's last
    frame too, so a submap spans its whole run). A scan shorter than one run is one submap.
    """
    if submap_frames < 1 or not 0 <= overlap < submap_frames or keyframe_stride < 1:
        raise ValueError(f"need submap_frames >= 1, 0 <= overlap < submap_frames and keyframe_stride >= 1; got {submap_frames}, {overlap}, {keyframe_stride}")
    frames = [int(i) for i in frames]
    if not frames:
        return []
    step = submap_frames - overlap
    starts = list(range(0, max(len(frames) - submap_frames, 0) + 1, step))
    if starts[-1] + submap_frames < len(frames):
        starts.append(len(frames) - submap_frames)
    out = []
    for s in starts:
        run = frames[s : s + submap_frames]
        keys = run[::keyframe_stride]
        if keys[-1] != run[-1]:
            keys.append(run[-1])
        out.append(keys)
    return out


def video_frames(path, frames: slice | None = None) -> Iterator[tuple[int, np.ndarray, float | None]]:
    """(frame number, (H, W, 3) uint8 RGB, timestamp s from the container's frame rate) of a video file, decoded
    with OpenCV one at a time; ``frames`` picks a slice of the frame numbers."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"{path}: OpenCV cannot open it as a video")
    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    start, stop, step = (frames.start or 0, frames.stop, frames.step or 1) if frames is not None else (0, None, 1)
    i = 0
    try:
        while stop is None or i < stop:
            ok, bgr = cap.read()
            if not ok:
                break
            if i >= start and (i - start) % step == 0:
                yield i, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), (i / fps if fps > 0 else None)
            i += 1
    finally:
        cap.release()
