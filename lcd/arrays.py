"""NDArray wire format shared by the REST API and the SDK (numpy only).

JSON form: ``{"dtype": "float32", "shape": [N, D], "b64": "<base64 of little-endian C-order bytes>"}``.
Nested lists (``[[0.1, 0.2], ...]``) are accepted on input for small arrays.

Base64 runs through ``pybase64`` (SIMD, about 50x the standard library on a 400 KB patch batch) where it is
installed, the standard library otherwise; :func:`dumps` writes a JSON body with its arrays' base64 spliced
in as bytes, without ``json.dumps`` scanning them for characters to escape.
"""

from __future__ import annotations

import binascii
import json
from typing import Any

import numpy as np

try:
    import pybase64 as _b64
except ImportError:  # pragma: no cover - a dependency; the standard library is the fallback
    import base64 as _b64

DTYPES = ("float32", "float64", "float16", "uint8", "uint16", "int32", "int64", "bool")


class ArrayFormatError(ValueError):
    """An NDArray payload that cannot be decoded; the message says what was wrong."""


def encode(array: np.ndarray) -> dict[str, Any]:
    """numpy array -> ``{"dtype", "shape", "b64"}`` (little-endian, C order)."""
    array = np.asarray(array)
    if array.dtype.name not in DTYPES:
        raise ArrayFormatError(f"dtype {array.dtype.name} is not supported; use one of {', '.join(DTYPES)}")
    return {"dtype": array.dtype.name, "shape": list(array.shape), "b64": _b64bytes(array).decode("ascii")}


def _b64bytes(array: np.ndarray) -> bytes:
    data = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return _b64.b64encode(memoryview(data.reshape(-1)).cast("B") if data.size else b"")


def dumps(body: dict[str, Any]) -> bytes:
    """JSON bytes of a flat object whose values may be numpy arrays (written as NDArrays).

    The same document as ``json.dumps({k: encode(v) ...})``, but each array's base64 is spliced in as
    bytes: base64 needs no escaping, and scanning a large string for it costs more than encoding it.
    """
    parts = [b"{"]
    for key, value in body.items():
        if len(parts) > 1:
            parts.append(b",")
        parts += [json.dumps(key).encode(), b":"]
        if isinstance(value, np.ndarray):
            if value.dtype.name not in DTYPES:
                raise ArrayFormatError(f"dtype {value.dtype.name} is not supported; use one of {', '.join(DTYPES)}")
            head = json.dumps({"dtype": value.dtype.name, "shape": list(value.shape)}, separators=(",", ":"))[:-1]
            parts += [head.encode(), b',"b64":"', _b64bytes(value), b'"}']
        else:
            parts.append(json.dumps(value, separators=(",", ":")).encode())
    parts.append(b"}")
    return b"".join(parts)  # one copy: concatenating large bytes pairwise costs more than encoding them


def decode(payload: Any, name: str = "array") -> np.ndarray:
    """``{"dtype", "shape", "b64"}`` or nested lists -> numpy array (native byte order).

    Raises:
        ArrayFormatError: naming ``name`` and what was wrong (bad base64, size mismatch, ...).
    """
    if isinstance(payload, (list, tuple)):
        try:
            array = np.asarray(payload)
        except ValueError as exc:  # ragged lists
            raise ArrayFormatError(f"{name}: nested lists are not a rectangular array ({exc})") from None
        if array.dtype == object or array.dtype.kind not in "biuf":
            raise ArrayFormatError(f"{name}: nested lists must hold numbers only")
        return array
    if not isinstance(payload, dict):
        raise ArrayFormatError(f"{name}: expected an NDArray object {{dtype, shape, b64}} or nested lists, got {type(payload).__name__}")
    unknown = set(payload) - {"dtype", "shape", "b64"}
    if unknown:
        raise ArrayFormatError(f"{name}: unknown fields {sorted(unknown)}; an NDArray has dtype, shape and b64")
    missing = {"dtype", "shape", "b64"} - set(payload)
    if missing:
        raise ArrayFormatError(f"{name}: missing fields {sorted(missing)}")
    dtype, shape, b64 = payload["dtype"], payload["shape"], payload["b64"]
    if dtype not in DTYPES:
        raise ArrayFormatError(f"{name}: dtype {dtype!r} is not supported; use one of {', '.join(DTYPES)}")
    if not isinstance(shape, (list, tuple)) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise ArrayFormatError(f"{name}: shape must be a list of non-negative integers, got {shape!r}")
    if not isinstance(b64, str):
        raise ArrayFormatError(f"{name}: b64 must be a base64 string")
    try:
        raw = _b64.b64decode(b64, validate=True)
    except (binascii.Error, ValueError):
        raise ArrayFormatError(f"{name}: b64 is not valid base64") from None
    return from_bytes(raw, dtype, shape, name)


def from_bytes(raw: bytes, dtype: str, shape: list[int] | tuple[int, ...], name: str = "array") -> np.ndarray:
    """Little-endian C-order bytes -> numpy array of ``shape``; checks the byte count."""
    if dtype not in DTYPES:
        raise ArrayFormatError(f"{name}: dtype {dtype!r} is not supported; use one of {', '.join(DTYPES)}")
    dt = np.dtype(dtype).newbyteorder("<")
    if not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise ArrayFormatError(f"{name}: shape must be a list of non-negative integers, got {list(shape)!r}")
    count = 1
    for s in shape:  # Python integers: a shape whose product passes int64 must not overflow
        count *= int(s)
    expected = count * dt.itemsize
    if len(raw) != expected:
        raise ArrayFormatError(f"{name}: {len(raw)} bytes do not fit shape {list(shape)} of {dtype} ({expected} bytes expected)")
    return np.frombuffer(raw, dtype=dt).reshape(shape).astype(dt.newbyteorder("="), copy=False)
