"""ScanNet ``.sens`` files (version 4; the format of ScanNet's ``SensorData``, https://github.com/ScanNet/ScanNet).

Little-endian, in order::

    uint32 version (4); uint64 n + n bytes sensor name
    intrinsic_color, extrinsic_color, intrinsic_depth, extrinsic_depth   16 float32 each (4x4, row-major)
    int32 color compression (1 PNG, 2 JPEG); int32 depth compression (0 raw uint16, 1 zlib uint16)
    uint32 color width, color height, depth width, depth height; float32 depth_shift; uint64 frame count
    per frame: camera_to_world 16 float32 (row-major), uint64 colour and depth timestamps,
               uint64 colour bytes, uint64 depth bytes, then the colour and depth data
    (an IMU section follows the frames; it is not read)

Conventions mapped: camera-to-world poses in OpenCV camera axes; depth in metres is the raw value over
``depth_shift`` (1000 in ScanNet). Colour (1296x968) and depth (640x480) have their own pinhole
cameras, sharing centre and axes (ScanNet registers depth to colour): both are resampled into the frame
camera, the colour camera scaled to ``max_width``. Frames whose pose is not finite (ScanNet writes
-inf where tracking was lost) are kept with ``valid`` False, so every pipeline skips them.

Opening reads only the frame headers (seeking over the data); each frame is read when asked for.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from lcd.geometry import Intrinsics

from .base import DEFAULT_MAX_WIDTH, Scan, ScanError, check_pose, decode_color, frame_camera, raw_depth

NAME = "scannet"
_FRAME_HEAD = struct.Struct("<16f4Q")


def detect(root: Path) -> bool:
    return root.is_file() and root.suffix.lower() == ".sens"


def _camera(M: np.ndarray, w: int, h: int, what: str, where: Path) -> Intrinsics:
    try:
        return Intrinsics.from_matrix(M[:3, :3], w, h)
    except ValueError as exc:
        raise ScanError(f"{where}: the {what} intrinsics are not a pinhole matrix ({exc})") from None


class ScanNetScan(Scan):
    """A ``.sens`` file (see the module docstring)."""

    def __init__(self, path: Path, max_width: int | None = DEFAULT_MAX_WIDTH):
        self._file = None
        size = path.stat().st_size
        with open(path, "rb") as f:

            def take(n: int, what: str) -> bytes:
                data = f.read(n)
                if len(data) != n:
                    raise ScanError(f"{path}: truncated in the {what} (offset {f.tell()} of {size} bytes)")
                return data

            (version,) = struct.unpack("<I", take(4, "header"))
            if version != 4:
                raise ScanError(f"{path}: .sens version {version}; only version 4 (ScanNet's) is read")
            (name_len,) = struct.unpack("<Q", take(8, "header"))
            if name_len > 4096:
                raise ScanError(f"{path}: a sensor name of {name_len} bytes: not a .sens file")
            take(name_len, "header")
            mats = np.frombuffer(take(4 * 64, "header"), dtype="<f4").astype(np.float64).reshape(4, 4, 4)
            ccomp, dcomp, cw, ch, dw, dh, shift, count = struct.unpack("<iiIIIIfQ", take(4 * 7 + 8, "header"))
            if ccomp not in (1, 2):
                raise ScanError(f"{path}: colour compression {ccomp}; PNG (1) and JPEG (2) are read")
            if dcomp not in (0, 1):
                raise ScanError(f"{path}: depth compression {dcomp}; raw (0) and zlib (1) uint16 are read")
            if not (np.isfinite(shift) and shift > 0):
                raise ScanError(f"{path}: depth_shift must be > 0, got {shift}")
            if count == 0:
                raise ScanError(f"{path}: no frames")
            self._depth_compressed = dcomp == 1
            color, depth = _camera(mats[0], cw, ch, "colour", path), _camera(mats[2], dw, dh, "depth", path)
            poses, self._offsets = [], []
            for k in range(count):
                head = _FRAME_HEAD.unpack(take(_FRAME_HEAD.size, f"header of frame {k} (the file says {count} frames)"))
                csize, dsize = head[18], head[19]
                start = f.tell()
                if start + csize + dsize > size:
                    raise ScanError(f"{path}: truncated in frame {k} of {count} (its data ends at byte {start + csize + dsize}, the file has {size})")
                T = np.asarray(head[:16], dtype=np.float64).reshape(4, 4)
                poses.append(check_pose(T, f"{path} frame {k}"))
                self._offsets.append((start, csize, dsize))
                f.seek(csize + dsize, 1)
        super().__init__(path, NAME, frame_camera(color, max_width), np.stack(poses), [f"{k:06d}" for k in range(count)], depth_scale=shift,
                         color_camera=color, depth_camera=depth)  # fmt: skip

    def _read(self, i: int) -> tuple[bytes, bytes]:
        if self._file is None:
            self._file = open(self.root, "rb")
        start, csize, dsize = self._offsets[i]
        self._file.seek(start)
        data = self._file.read(csize + dsize)
        if len(data) != csize + dsize:
            raise ScanError(f"{self.root}: frame {i} is cut short (the file changed since it was opened)")
        return data[:csize], data[csize:]

    def _read_color(self, i: int) -> np.ndarray:
        return decode_color(self._read(i)[0], f"{self.root} frame {i}", self.color_camera)

    def _read_depth(self, i: int) -> np.ndarray:
        data = self._read(i)[1]
        if self._depth_compressed:
            try:
                data = zlib.decompress(data)
            except zlib.error as exc:
                raise ScanError(f"{self.root} frame {i}: the depth is not zlib data ({exc})") from None
        cam = self.depth_camera
        if len(data) != 2 * cam.width * cam.height:
            raise ScanError(f"{self.root} frame {i}: {len(data)} depth bytes, expected {cam.width}x{cam.height} uint16")
        raw = np.frombuffer(data, dtype="<u2").reshape(cam.height, cam.width)
        return raw_depth(raw, f"{self.root} frame {i}", cam, self.depth_scale)

    def close(self) -> None:
        if getattr(self, "_file", None) is not None:
            self._file.close()
        self._file = None


def read(root: Path, max_width: int | None = DEFAULT_MAX_WIDTH, **options) -> ScanNetScan:
    return ScanNetScan(root, max_width=max_width)
