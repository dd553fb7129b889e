"""Client-side input handling shared by the HTTP and gRPC clients (numpy and stdlib only).

Images go over the wire as PNG (encoded here with zlib, so the SDK needs no OpenCV or
Pillow) or as the caller's own encoded bytes; arrays keep their dtype.
"""

from __future__ import annotations

import os
import struct
import zlib
from typing import Any

import numpy as np

ImageLike = Any  # (H, W, 3) uint8 array | encoded PNG/JPEG bytes | path to an image file


def encode_png(array: np.ndarray, level: int = 1) -> bytes:
    """A PNG file of ``array``.

    array: (H, W, 3) uint8 (RGB), (H, W) uint8 (grey) or (H, W) uint16 (16-bit grey, e.g. depth).
    ``level`` is the zlib level; 1 is fast and the wire is not the bottleneck.
    """
    a = np.asarray(array)
    if a.ndim == 3 and a.shape[2] == 3 and a.dtype == np.uint8:
        color_type, bit_depth = 2, 8
    elif a.ndim == 2 and a.dtype == np.uint8:
        color_type, bit_depth = 0, 8
    elif a.ndim == 2 and a.dtype == np.uint16:
        color_type, bit_depth = 0, 16
        a = a.astype(">u2")  # PNG samples are big-endian
    else:
        raise ValueError(f"PNG needs (H, W, 3) uint8, (H, W) uint8 or (H, W) uint16; got {a.shape} {a.dtype}")
    height, width = a.shape[:2]
    if height == 0 or width == 0:
        raise ValueError(f"PNG needs a non-empty image, got shape {a.shape}")
    rows = np.ascontiguousarray(a).reshape(height, -1).view(np.uint8)
    # filter type 0 (None) in front of every row
    raw = np.concatenate([np.zeros((height, 1), np.uint8), rows], axis=1).tobytes()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, bit_depth, color_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, level)) + chunk(b"IEND", b"")


def encode_ply(cloud: np.ndarray) -> bytes:
    """A binary little-endian PLY file of a (M, 6) cloud: float x, y, z (metres) and float
    red, green, blue in [0, 1] (the server keeps float colours as they are)."""
    c = np.asarray(cloud)
    if c.ndim != 2 or c.shape[1] != 6 or c.dtype.kind not in "fiu":
        raise ValueError(f"cloud must be a (M, 6) numeric array (xyz + rgb in [0, 1]), got {c.shape} {c.dtype}")
    props = "".join(f"property float {n}\n" for n in ("x", "y", "z", "red", "green", "blue"))
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(c)}\n{props}end_header\n"
    return header.encode("ascii") + np.ascontiguousarray(c, dtype="<f4").tobytes()


def is_encoded(value: Any) -> bool:
    """True for encoded bytes or a file path (what :func:`read_bytes` reads), False for arrays and lists."""
    return isinstance(value, (bytes, bytearray, memoryview, str, os.PathLike))


def read_bytes(value: Any, name: str) -> bytes | None:
    """``bytes`` as given, a path's file contents, or None when ``value`` is an array."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value)
    if isinstance(value, (str, os.PathLike)):
        with open(value, "rb") as f:
            return f.read()
    if isinstance(value, np.ndarray):
        return None
    raise TypeError(f"{name} must be a numpy array, encoded bytes or a file path; got {type(value).__name__}")


def image_array(image: np.ndarray, name: str = "image") -> np.ndarray:
    """Check an image array: (H, W, 3) uint8."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"{name} must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    return image


def image_png(image: ImageLike, name: str = "image") -> bytes:
    """Encoded bytes of an image: files and bytes pass through, arrays become PNG."""
    data = read_bytes(image, name)
    return data if data is not None else encode_png(image_array(image, name))


def depth_png(depth: Any, depth_scale: float | None) -> tuple[bytes, float | None]:
    """16-bit PNG bytes and the depth scale (raw units per metre) for the REST upload.

    depth: (H, W) uint16 raw units (needs ``depth_scale``), (H, W) float metres (sent as
    millimetres unless ``depth_scale`` says otherwise), or encoded PNG bytes / a path.
    """
    data = read_bytes(depth, "depth")
    if data is not None:
        return data, depth_scale
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {d.shape}")
    if d.dtype == np.uint16:
        return encode_png(d), depth_scale
    if d.dtype.kind != "f":
        raise ValueError(f"depth must be uint16 raw units or float metres, got {d.dtype}")
    scale = 1000.0 if depth_scale is None else float(depth_scale)
    raw = np.nan_to_num(d.astype(np.float64) * scale, nan=0.0, posinf=0.0, neginf=0.0)
    if raw.min() < 0 or raw.max() > 65535:
        raise ValueError(f"depth * depth_scale must fit 16 bits (0..65535), got {raw.min():.1f}..{raw.max():.1f}")
    return encode_png(np.rint(raw).astype(np.uint16)), scale


def intrinsics_dict(intrinsics: Any) -> dict[str, float]:
    """``{"fx", "fy", "cx", "cy"[, "width", "height"]}`` from a dict, an object with those
    attributes (e.g. :class:`lcd.geometry.Intrinsics`) or a sequence in that order.
    Without width and height the server takes the image's size."""
    keys = ("fx", "fy", "cx", "cy", "width", "height")
    if isinstance(intrinsics, dict):
        missing = [k for k in keys[:4] if k not in intrinsics]
        if missing:
            raise ValueError(f"intrinsics is missing {missing}; expected fx, fy, cx, cy (width, height)")
        values = [intrinsics.get(k) for k in keys]
    elif all(hasattr(intrinsics, k) for k in keys[:4]):
        values = [getattr(intrinsics, k, None) for k in keys]
    elif isinstance(intrinsics, (list, tuple)) and len(intrinsics) in (4, 6):
        values = list(intrinsics) + [None] * (6 - len(intrinsics))
    else:
        raise TypeError(f"intrinsics must be a dict or an object with fx, fy, cx, cy (width, height), got {type(intrinsics).__name__}")
    out = {k: float(v) for k, v in zip(keys[:4], values[:4])}
    if values[4] is not None and values[5] is not None:
        out.update(width=int(values[4]), height=int(values[5]))
    return out


def as_array(value: Any, name: str, ndim: int | None = None) -> np.ndarray:
    """``value`` as a numpy array (dtype kept; Python lists become float32 / int64)."""
    array = np.asarray(value)
    if array.dtype == np.float64 and not isinstance(value, np.ndarray):
        array = array.astype(np.float32)
    if array.dtype == object:
        raise ValueError(f"{name} must be numeric, got {type(value).__name__}")
    if ndim is not None and array.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {array.shape}")
    return array
