"""Record3D captures (iOS; https://record3d.app): a ``.r3d`` file, or the app's "EXR + JPG" export folder.

A ``.r3d`` is a zip::

    metadata        JSON: w, h (colour size), dw, dh (depth size), K (3x3 colour intrinsics, 9 numbers
                    column-major), fps, poses: one [qx, qy, qz, qw, tx, ty, tz] per frame
    rgbd/N.jpg      colour, N = 0, 1, ...
    rgbd/N.depth    LZFSE-compressed float32 metres, dh x dw row-major
    rgbd/N.conf     LZFSE-compressed uint8 confidence 0 / 1 / 2 (optional)

The export folder holds ``metadata.json`` (the same JSON), ``rgb/N.jpg``, ``depth/N.exr`` (float32
metres) and optionally ``confidence/N.png``.

Conventions mapped: poses are camera-to-world in ARKit's (OpenGL) camera axes, x right, y up,
z backward; they are turned into OpenCV axes (x right, y down, z forward) by ``T @ diag(1, -1, -1, 1)``.
The depth camera is the colour camera scaled to (dw, dh); older files without dw / dh take the depth
size from the first depth frame's length and the colour's aspect. Depth pixels whose confidence is
below ``min_confidence`` (default 1) read as 0. Frames are read from the archive one at a time.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from lcd.geometry import Intrinsics, quaternion_to_matrix

from .base import DEFAULT_MAX_WIDTH, GL_TO_CV, Scan, ScanError, check_pose, decode_color, frame_camera, read_color, scale_intrinsics

NAME = "record3d"


def detect(root: Path) -> bool:
    if root.is_file():
        return root.suffix.lower() == ".r3d"
    return root.is_dir() and (root / "metadata.json").is_file() and (root / "rgb").is_dir() and (root / "depth").is_dir()


def lzfse_decompress(data: bytes, where: str) -> bytes:
    try:
        import lzfse
    except ImportError:
        try:
            import liblzfse as lzfse
        except ImportError:
            raise ScanError(f"{where}: reading Record3D depth needs an LZFSE binding: pip install lzfse") from None
    try:
        return lzfse.decompress(data)
    except Exception as exc:  # the bindings raise their own error types
        raise ScanError(f"{where}: not LZFSE data or truncated ({exc})") from None


def parse_metadata(meta: dict, where: str) -> tuple[Intrinsics, tuple[int, int] | None, np.ndarray, float]:
    """(colour camera, (dw, dh) or None, (F, 4, 4) camera-to-world poses in OpenCV axes, fps) of a metadata dict."""
    if not isinstance(meta, dict):
        raise ScanError(f"{where}: the metadata must be a JSON object")
    try:
        w, h = int(meta["w"]), int(meta["h"])
        K = np.asarray([float(x) for x in meta["K"]], dtype=np.float64)
        raw = meta["poses"]
    except (KeyError, TypeError, ValueError) as exc:
        raise ScanError(f"{where}: the metadata needs w, h, K (9 numbers) and poses: {exc!r}") from None
    if K.shape != (9,):
        raise ScanError(f"{where}: K must hold 9 numbers, got {K.size}")
    try:
        color = Intrinsics.from_matrix(K.reshape(3, 3).T, w, h)  # column-major
    except ValueError as exc:
        raise ScanError(f"{where}: K {exc}") from None
    depth_size = (int(meta["dw"]), int(meta["dh"])) if "dw" in meta and "dh" in meta else None
    if not isinstance(raw, list) or not raw:
        raise ScanError(f"{where}: poses must be a non-empty list")
    poses = []
    for n, p in enumerate(raw):
        try:
            v = np.asarray([float(x) for x in p], dtype=np.float64)
        except (TypeError, ValueError):
            v = np.zeros(0)
        if v.shape != (7,):
            raise ScanError(f"{where}: pose {n} must be [qx, qy, qz, qw, tx, ty, tz], got {p!r}"[:300])
        T = np.full((4, 4), np.nan)
        if np.isfinite(v).all():
            if abs(np.linalg.norm(v[:4]) - 1.0) > 1e-2:
                raise ScanError(f"{where}: pose {n}'s quaternion {v[:4].tolist()} is not a unit rotation")
            T = np.eye(4)
            T[:3, :3] = quaternion_to_matrix(v[:4])
            T[:3, 3] = v[4:]
            T = check_pose(T, f"{where} pose {n}") @ GL_TO_CV
        poses.append(T)
    fps = float(meta.get("fps") or 0.0)
    return color, depth_size, np.stack(poses), fps


class Record3DScan(Scan):
    """A ``.r3d`` file or its EXR + JPG export (see the module docstring)."""

    def __init__(self, root: Path, max_width: int | None = DEFAULT_MAX_WIDTH, min_confidence: int = 1):
        self.archive = root.is_file()
        self._zip = None
        if not 0 <= int(min_confidence) <= 2:
            raise ValueError(f"min_confidence must be 0, 1 or 2, got {min_confidence}")
        self.min_confidence = int(min_confidence)
        if self.archive:
            try:
                with zipfile.ZipFile(root) as z:
                    self._members = set(z.namelist())
                    if "metadata" not in self._members:
                        raise ScanError(f"{root}: no 'metadata' member (not a Record3D .r3d capture?)")
                    meta_where = f"{root}:metadata"
                    try:
                        meta = json.loads(z.read("metadata"))
                    except ValueError as exc:
                        raise ScanError(f"{meta_where}: not JSON ({exc})") from None
            except zipfile.BadZipFile as exc:
                raise ScanError(f"{root}: not a zip archive ({exc}); a .r3d file is a zip") from None
            except OSError as exc:
                raise ScanError(f"cannot read {root}: {exc.strerror or exc}") from None
        else:
            meta_where = str(root / "metadata.json")
            try:
                meta = json.loads((root / "metadata.json").read_text())
            except (OSError, ValueError) as exc:
                raise ScanError(f"{meta_where}: {exc}") from None
        color, depth_size, poses, fps = parse_metadata(meta, meta_where)
        n = len(poses)
        if self.archive:
            missing = [m for i in range(n) for m in (f"rgbd/{i}.jpg", f"rgbd/{i}.depth") if m not in self._members]
            if missing:
                raise ScanError(f"{root}: {len(missing)} frame members missing, first {missing[0]} ({n} poses in the metadata)")
        else:
            for i in (0, n - 1):
                for p in (root / "rgb" / f"{i}.jpg", root / "depth" / f"{i}.exr"):
                    if not p.is_file():
                        raise ScanError(f"missing {p} ({n} poses in {meta_where})")
        if depth_size is None:
            depth_size = self._infer_depth_size(root, color)
        super().__init__(root, NAME, frame_camera(color, max_width), poses, [str(i) for i in range(n)],
                         timestamps=np.arange(n) / fps if fps > 0 else None, color_camera=color,
                         depth_camera=scale_intrinsics(color, *depth_size))  # fmt: skip

    def _member(self, name: str) -> bytes:
        if self._zip is None:
            self._zip = zipfile.ZipFile(self.root)
        try:
            return self._zip.read(name)
        except KeyError:
            raise ScanError(f"{self.root}: no member {name}") from None
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise ScanError(f"{self.root}: member {name} is corrupt ({exc})") from None

    def _infer_depth_size(self, root: Path, color: Intrinsics) -> tuple[int, int]:
        if not self.archive:
            d = _read_exr(root / "depth" / "0.exr")
            return d.shape[1], d.shape[0]
        count = len(lzfse_decompress(self._member("rgbd/0.depth"), f"{root}:rgbd/0.depth")) // 4
        dh = int(round(np.sqrt(count * color.height / color.width)))
        if dh <= 0 or count % dh:
            raise ScanError(f"{root}: the metadata has no dw / dh and {count} depth values do not fit the colour's aspect")
        return count // dh, dh

    def _read_color(self, i: int) -> np.ndarray:
        if self.archive:
            return decode_color(self._member(f"rgbd/{i}.jpg"), f"{self.root}:rgbd/{i}.jpg", self.color_camera)
        return read_color(self.root / "rgb" / f"{i}.jpg", self.color_camera)

    def _read_depth(self, i: int) -> np.ndarray:
        cam = self.depth_camera
        if self.archive:
            where = f"{self.root}:rgbd/{i}.depth"
            raw = lzfse_decompress(self._member(f"rgbd/{i}.depth"), where)
            if len(raw) != 4 * cam.width * cam.height:
                raise ScanError(f"{where}: {len(raw)} bytes, expected {cam.width}x{cam.height} float32 ({4 * cam.width * cam.height})")
            depth = np.frombuffer(raw, dtype="<f4").reshape(cam.height, cam.width).copy()
            conf = None
            if self.min_confidence > 0 and f"rgbd/{i}.conf" in self._members:
                c = lzfse_decompress(self._member(f"rgbd/{i}.conf"), f"{self.root}:rgbd/{i}.conf")
                if len(c) != cam.width * cam.height:
                    raise ScanError(f"{self.root}:rgbd/{i}.conf: {len(c)} bytes, expected {cam.width * cam.height}")
                conf = np.frombuffer(c, np.uint8).reshape(cam.height, cam.width)
        else:
            where = str(self.root / "depth" / f"{i}.exr")
            depth = _read_exr(self.root / "depth" / f"{i}.exr")
            if depth.shape != (cam.height, cam.width):
                raise ScanError(f"{where} is {depth.shape[1]}x{depth.shape[0]}, expected {cam.width}x{cam.height}")
            conf = None
            cpath = self.root / "confidence" / f"{i}.png"
            if self.min_confidence > 0 and cpath.is_file():
                import cv2

                conf = cv2.imread(str(cpath), cv2.IMREAD_UNCHANGED)
                if conf is None or conf.shape[:2] != depth.shape:
                    raise ScanError(f"confidence map {cpath} is unreadable or not {cam.width}x{cam.height}")
                conf = conf if conf.ndim == 2 else conf[..., 0]
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
        if conf is not None:
            depth[conf < self.min_confidence] = 0.0
        return depth

    def close(self) -> None:
        if getattr(self, "_zip", None) is not None:
            self._zip.close()
        self._zip = None


def _read_exr(path: Path) -> np.ndarray:
    """(H, W) float32 of a one-channel EXR (the channel Y, else R, else the first) with the OpenEXR bindings."""
    if not path.is_file():
        raise ScanError(f"missing depth {path}")
    try:
        import OpenEXR
    except ImportError:
        raise ScanError(f"{path}: reading Record3D's EXR depth needs the OpenEXR bindings: pip install openexr") from None
    try:
        with OpenEXR.File(str(path)) as f:
            channels = f.channels()
            name = next((c for c in ("Y", "R", "Z", "depth") if c in channels), None) or next(iter(channels), None)
            if name is None:
                raise ScanError(f"{path}: an EXR without channels")
            d = np.asarray(channels[name].pixels)
    except ScanError:
        raise
    except Exception as exc:  # OpenEXR raises its own error types for a corrupt file
        raise ScanError(f"cannot decode depth {path} (corrupt, or not an EXR: {exc})") from None
    if d.ndim == 3:
        d = d[..., 0]
    return d.astype(np.float32)


def read(root: Path, max_width: int | None = DEFAULT_MAX_WIDTH, min_confidence: int = 1, **options) -> Record3DScan:
    return Record3DScan(root, max_width=max_width, min_confidence=min_confidence)
