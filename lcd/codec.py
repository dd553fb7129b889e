"""Wire codecs shared by the server and the SDK: tensors, images, PLY clouds, intrinsics.

- :func:`to_tensor` / :func:`from_tensor`: numpy <-> the proto ``lcd.v1.Tensor``
  ``{dtype, shape, data}`` (little-endian, C order).
- :func:`encode_png` (zlib, no OpenCV needed: the SDK uses it), :func:`image_size` (the
  width and height in a PNG or JPEG header, read before anything is decoded, so an
  oversized image is refused cheaply), :func:`decode_image` and :func:`decode_depth_png`
  (OpenCV, server side); :func:`image_input` and :func:`depth_input` take either form a request may send
  (arrays or encoded bytes) and check it.
- :func:`encode_ply` / :func:`decode_ply`: coloured clouds (M, 6) as PLY, through ``plyfile``.
- :func:`intrinsics` (any accepted form -> :class:`lcd.geometry.Intrinsics`) and
  :func:`intrinsics_dict` (-> ``{fx, fy, cx, cy[, width, height]}``).

Every decoder raises :class:`~lcd.errors.InvalidInput` (or :class:`~lcd.errors.TooLarge`
past a limit) naming the field and what was wrong.
"""

from __future__ import annotations

import io
import math
import re
import struct
import zlib
from typing import Any

import numpy as np

from lcd import DEPTH_SCALE, arrays, checks
from lcd.errors import InvalidInput, TooLarge
from lcd.geometry import Intrinsics

# -------------------------------------------------------------------- tensors (proto)


def to_tensor(array: Any):
    """numpy array (or nested lists) -> ``lcd.v1.Tensor`` (little-endian, C order)."""
    from lcd.v1 import lcd_pb2

    a = np.asarray(array)
    if a.dtype == np.float64 and not isinstance(array, np.ndarray):
        a = a.astype(np.float32)
    if a.dtype.name not in arrays.DTYPES:
        raise InvalidInput(f"dtype {a.dtype.name} is not supported; use one of {', '.join(arrays.DTYPES)}")
    data = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    return lcd_pb2.Tensor(dtype=a.dtype.name, shape=list(a.shape), data=data.tobytes())


def from_tensor(tensor, name: str = "tensor") -> np.ndarray:
    """``lcd.v1.Tensor`` -> numpy array (native byte order); a malformed one is InvalidInput naming ``name``."""
    if not tensor.dtype:
        raise InvalidInput(f"{name}: missing (a Tensor needs dtype, shape and data)")
    try:
        return arrays.from_bytes(tensor.data, tensor.dtype, list(tensor.shape), name)
    except ValueError as exc:
        raise InvalidInput(str(exc)) from None


# -------------------------------------------------------------------- images

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def encode_png(array: np.ndarray, level: int = 1) -> bytes:
    """A PNG file of ``array``: (H, W, 3) uint8 RGB, (H, W) uint8 grey or (H, W) uint16 (e.g. depth).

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
    raw = np.concatenate([np.zeros((height, 1), np.uint8), rows], axis=1).tobytes()  # filter 0 per row

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, bit_depth, color_type, 0, 0, 0)
    return _PNG_MAGIC + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, level)) + chunk(b"IEND", b"")


def image_size(data: bytes) -> tuple[str, int, int] | None:
    """``(format, width, height)`` from a PNG or JPEG header, or None when ``data`` is neither."""
    if data[:8] == _PNG_MAGIC and len(data) >= 24 and data[12:16] == b"IHDR":
        width, height = struct.unpack(">II", data[16:24])
        return "png", int(width), int(height)
    if data[:2] == b"\xff\xd8":
        i = 2
        while i + 4 <= len(data):
            if data[i] != 0xFF:
                i += 1
                continue
            marker = data[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
                i += 1 if marker == 0xFF else 2
                continue
            (length,) = struct.unpack(">H", data[i + 2 : i + 4])
            # start of frame (baseline, progressive, ...): precision, height, width
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                if i + 9 > len(data):
                    return None
                height, width = struct.unpack(">HH", data[i + 5 : i + 9])
                return "jpeg", int(width), int(height)
            i += 2 + length
    return None


def _check_header(data: bytes, name: str, max_pixels: int | None) -> tuple[str, int, int]:
    if not data:
        raise InvalidInput(f"{name}: the upload is empty")
    size = image_size(bytes(data[:1 << 16]))
    if size is None:
        raise InvalidInput(f"{name}: {len(data)} bytes are not a PNG or JPEG image")
    fmt, w, h = size
    if w < 1 or h < 1:
        raise InvalidInput(f"{name}: the {fmt} header says {w}x{h} pixels")
    if max_pixels is not None and w * h > max_pixels:
        raise TooLarge(f"{name}: a {w}x{h} image ({w * h} pixels) exceeds the limit of {max_pixels} pixels (max_image_pixels)")
    return size


def decode_image(data: bytes, name: str = "image", max_pixels: int | None = None) -> np.ndarray:
    """Encoded PNG/JPEG bytes -> (H, W, 3) uint8 RGB; the header is checked against ``max_pixels`` first."""
    import cv2

    _check_header(data, name, max_pixels)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise InvalidInput(f"{name}: {len(data)} bytes are not a decodable PNG or JPEG image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def depth_metres(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """Raw depth units -> float32 metres (raw / depth_scale)."""
    if isinstance(depth_scale, bool) or not isinstance(depth_scale, (int, float)) or not math.isfinite(depth_scale) or depth_scale <= 0:
        raise InvalidInput(f"depth_scale must be a finite number > 0 (raw units per metre, e.g. 1000), got {depth_scale!r}")
    return (np.asarray(depth).astype(np.float32) / np.float32(depth_scale)).astype(np.float32)


def decode_depth_png(data: bytes, depth_scale: float, name: str = "depth", max_pixels: int | None = None) -> np.ndarray:
    """16-bit PNG bytes (raw units) -> (H, W) float32 metres = raw / depth_scale."""
    import cv2

    fmt, _, _ = _check_header(data, name, max_pixels)
    if fmt != "png":
        raise InvalidInput(f"{name} must be a 16-bit PNG, got {fmt}")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InvalidInput(f"{name}: {len(data)} bytes are not a decodable PNG image")
    if img.ndim != 2 or img.dtype != np.uint16:
        raise InvalidInput(f"{name} must be a single-channel 16-bit PNG, got {img.dtype} with shape {img.shape}")
    return depth_metres(img, depth_scale)


ENCODED = (bytes, bytearray, memoryview)


def image_input(image: Any, name: str = "image", max_pixels: int | None = None, limit=checks.at_most) -> np.ndarray:
    """An image as a request sends it: PNG/JPEG bytes (the header checked against ``max_pixels`` before decoding)
    or an (H, W, 3) uint8 RGB array (``limit(pixels, max_pixels, what, "max_image_pixels")`` checks its size).
    Returns (H, W, 3) uint8 RGB."""
    if isinstance(image, ENCODED):
        return decode_image(bytes(image), name, max_pixels)
    image = checks.image(image, name)
    if max_pixels is not None:
        limit(image.shape[0] * image.shape[1], max_pixels, f"{name}: {image.shape[1]}x{image.shape[0]} pixels", "max_image_pixels")
    return image


def depth_input(depth: Any, height: int, width: int, depth_scale: float | None = None, max_pixels: int | None = None) -> np.ndarray:
    """Depth as a request sends it: an array (float metres, or uint16 raw units / ``depth_scale``) or 16-bit PNG
    bytes (raw units); ``depth_scale`` defaults to :data:`lcd.DEPTH_SCALE`. Returns (height, width) float32 metres."""
    scale = DEPTH_SCALE if depth_scale is None else depth_scale
    depth_metres(np.zeros(0, np.uint16), scale)  # a depth_scale that is not a number > 0 is refused whatever the depth's type
    if isinstance(depth, ENCODED):
        depth = decode_depth_png(bytes(depth), scale, "depth", max_pixels)
    depth = checks.array(depth, "depth", dtype=None)
    if depth.dtype == np.uint16:
        depth = depth_metres(depth, scale)
    return checks.array(depth, "depth", (height, width))


# -------------------------------------------------------------------- PLY

_VERTEX_COUNT = re.compile(rb"element\s+vertex\s+(\d+)")


def encode_ply(cloud: np.ndarray) -> bytes:
    """A binary little-endian PLY of a (M, 6) cloud: float x, y, z (metres) and float red, green, blue in [0, 1]."""
    from plyfile import PlyData, PlyElement

    c = np.asarray(cloud)
    if c.ndim != 2 or c.shape[1] != 6 or c.dtype.kind not in "fiu":
        raise ValueError(f"cloud must be a (M, 6) numeric array (xyz + rgb in [0, 1]), got {c.shape} {c.dtype}")
    vertex = np.empty(len(c), dtype=[(n, "<f4") for n in ("x", "y", "z", "red", "green", "blue")])
    for k, n in enumerate(vertex.dtype.names):
        vertex[n] = c[:, k]
    buf = io.BytesIO()
    PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<").write(buf)
    return buf.getvalue()


def decode_ply(data: bytes, name: str = "cloud", max_points: int | None = None) -> np.ndarray:
    """PLY bytes (ascii or binary; vertex x, y, z and optional red, green, blue) -> (M, 6) float32.

    Colours: integer properties are divided by 255, float ones kept; without colour the
    cloud is grey (0.5). Other elements (faces) are ignored. The vertex count in the
    header is checked against ``max_points`` before the body is read.
    """
    from plyfile import PlyData, PlyParseError

    data = bytes(data)
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise InvalidInput(f"{name}: not a PLY file (no 'ply' magic / 'end_header')")
    m = _VERTEX_COUNT.search(data[:end])
    if m is None:
        raise InvalidInput(f"{name}: PLY has no 'element vertex N'")
    if max_points is not None and int(m.group(1)) > max_points:
        raise TooLarge(f"{name}: {int(m.group(1))} points exceed the limit of {max_points} (max_cloud_points)")
    try:
        ply = PlyData.read(io.BytesIO(data))
        vertex = ply["vertex"].data
    except (PlyParseError, KeyError, ValueError, IndexError, EOFError, TypeError, struct.error) as exc:
        raise InvalidInput(f"{name}: cannot read the PLY ({type(exc).__name__}: {exc})") from None
    names = vertex.dtype.names or ()
    if not {"x", "y", "z"} <= set(names):
        raise InvalidInput(f"{name}: PLY vertices need x, y, z properties, got {list(names)}")
    xyz = np.stack([np.asarray(vertex[k], np.float64) for k in "xyz"], axis=1)
    if {"red", "green", "blue"} <= set(names):
        rgb = np.stack([np.asarray(vertex[k], np.float64) for k in ("red", "green", "blue")], axis=1)
        if vertex.dtype["red"].kind in "iu":
            rgb = rgb / 255.0
    else:
        rgb = np.full((len(xyz), 3), 0.5)
    return np.concatenate([xyz, rgb], axis=1).astype(np.float32)


# -------------------------------------------------------------------- intrinsics

_KEYS = ("fx", "fy", "cx", "cy", "width", "height")


def intrinsics(value: Any, width: int, height: int) -> Intrinsics:
    """Intrinsics from an object {fx, fy, cx, cy[, width, height]}, a list [fx, fy, cx, cy] or a 3x3 matrix.

    width / height default to the image's. Raises InvalidInput.
    """
    if isinstance(value, Intrinsics):
        return value
    if value is None:
        raise InvalidInput("intrinsics {fx, fy, cx, cy} of the image are required")
    try:
        if isinstance(value, dict):
            unknown = set(value) - set(_KEYS)
            if unknown:
                raise InvalidInput(f"intrinsics: unknown fields {sorted(unknown)}; expected fx, fy, cx, cy (width, height)")
            w, h = value.get("width") or width, value.get("height") or height
            return Intrinsics(float(value["fx"]), float(value["fy"]), float(value["cx"]), float(value["cy"]), int(w), int(h))
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape == (4,):
            return Intrinsics(*map(float, arr), width, height)
        if arr.shape == (3, 3):
            return Intrinsics.from_matrix(arr, width, height)
    except InvalidInput:
        raise
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise InvalidInput(f"intrinsics: {exc}") from None
    raise InvalidInput("intrinsics must be {fx, fy, cx, cy}, [fx, fy, cx, cy] or a 3x3 matrix")


def image_intrinsics(value: Any, width: int, height: int) -> Intrinsics:
    """:func:`intrinsics` that must describe a ``width`` x ``height`` image. Raises InvalidInput."""
    intr = intrinsics(value, width, height)
    if (intr.width, intr.height) != (width, height):
        raise InvalidInput(f"intrinsics are for a {intr.width}x{intr.height} image, the image is {width}x{height}")
    return intr


def intrinsics_dict(value: Any) -> dict[str, float]:
    """``{"fx", "fy", "cx", "cy"[, "width", "height"]}`` from a dict, an object with those
    attributes (e.g. :class:`lcd.geometry.Intrinsics`) or a sequence in that order.
    Without width and height the server takes the image's size."""
    if isinstance(value, dict):
        missing = [k for k in _KEYS[:4] if k not in value]
        if missing:
            raise ValueError(f"intrinsics is missing {missing}; expected fx, fy, cx, cy (width, height)")
        values = [value.get(k) for k in _KEYS]
    elif all(hasattr(value, k) for k in _KEYS[:4]):
        values = [getattr(value, k, None) for k in _KEYS]
    elif isinstance(value, (list, tuple)) and len(value) in (4, 6):
        values = list(value) + [None] * (6 - len(value))
    else:
        raise TypeError(f"intrinsics must be a dict or an object with fx, fy, cx, cy (width, height), got {type(value).__name__}")
    out = {k: float(v) for k, v in zip(_KEYS[:4], values[:4])}
    if values[4] is not None and values[5] is not None:
        out.update(width=int(values[4]), height=int(values[5]))
    return out


# -------------------------------------------------------------------- JSON objects (proto Struct)


def to_struct(value: dict | None):
    """A JSON object -> ``google.protobuf.Struct`` (numbers become doubles, as in JSON)."""
    from google.protobuf import struct_pb2

    s = struct_pb2.Struct()
    if value:
        try:
            s.update(value)
        except (ValueError, TypeError, AttributeError) as exc:
            raise InvalidInput(f"not a plain JSON object: {exc}") from None
    return s


def from_struct(struct) -> dict:
    """``google.protobuf.Struct`` -> dict; whole numbers come back as int."""
    from google.protobuf.json_format import MessageToDict

    def ints(v):
        if isinstance(v, float) and v.is_integer() and abs(v) < 2**53:
            return int(v)
        if isinstance(v, dict):
            return {k: ints(x) for k, x in v.items()}
        if isinstance(v, list):
            return [ints(x) for x in v]
        return v

    return ints(MessageToDict(struct))
