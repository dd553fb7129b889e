"""Client-side input handling shared by the HTTP and gRPC clients (numpy and stdlib only).

Images go over the wire as the caller's own encoded bytes (a file or bytes) or as arrays
that keep their dtype; PNG and PLY encoding is :mod:`lcd.codec` (zlib and plyfile: the
SDK needs no OpenCV).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from lcd.codec import encode_png, encode_ply, intrinsics_dict  # noqa: F401  (re-exported: the SDK's encoders)

ImageLike = Any  # (H, W, 3) uint8 array | encoded PNG/JPEG bytes | path to an image file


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
