"""Input checks, once, at the boundary: shapes, dtypes, finiteness, ranges.

Every public entry point (the service, the pipelines, the numpy domain functions)
checks its arguments with these few functions, so a bad input gets the same clear
:class:`~lcd.errors.InvalidInput` (a ``ValueError``: HTTP 400, gRPC INVALID_ARGUMENT)
wherever it enters, saying what was expected and what came::

    x = checks.array(x, "keypoints", shape=("K", 2), dtype="float")   # -> float32, finite
    k = checks.integer(k, "k", 1, 1000)
    r = checks.number(ratio, "ratio", lo=0, hi=1, lo_open=True)
"""

from __future__ import annotations

import json
import math
from typing import Any, Sequence

import numpy as np

from lcd.errors import InvalidInput, TooLarge  # noqa: F401  (checks.InvalidInput)

Shape = Sequence[int | str | None]  # ints are exact sizes; names (or None) are free dimensions

_CASTS = {"float": np.float32, "float32": np.float32, "float64": np.float64}


def shape_str(shape: Shape) -> str:
    """``(3, "N")`` -> ``"(3, N)"``."""
    return "(" + ", ".join("?" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def array(
    x: Any,
    name: str,
    shape: Shape | None = None,
    dtype: str | None = "float",
    *,
    finite: bool = True,
    nonempty: bool = True,
    lo: float | None = None,
    hi: float | None = None,
    allow_lists: bool = False,
) -> np.ndarray:
    """``x`` checked as an array.

    shape: the expected shape (ints exact, names free); dtype: ``"float"`` / ``"float32"``
    (any numeric input, returned as float32), ``"float64"``, ``"uint8"`` / ``"uint16"`` /
    ``"bool"`` (exactly that dtype), ``"numeric"`` (any number type, unchanged) or None
    (anything); finite: no NaN or Inf; nonempty: at least one element along the first
    axis; lo / hi: every value within [lo, hi]. Nested lists count as arrays only with
    ``allow_lists``.
    """
    if not isinstance(x, np.ndarray):
        if not (allow_lists and isinstance(x, (list, tuple))):
            raise InvalidInput(f"{name} must be an array, got {type(x).__name__}")
        try:
            x = np.asarray(x)
        except ValueError:
            raise InvalidInput(f"{name} must be a rectangular array of numbers") from None
    if shape is not None:
        ok = x.ndim == len(shape) and all(not isinstance(e, int) or e == s for e, s in zip(shape, x.shape))
        if not ok:
            raise InvalidInput(f"{name} must have shape {shape_str(shape)}, got {shape_str(x.shape)}")
    if nonempty and (x.ndim == 0 or x.size == 0):
        raise InvalidInput(f"{name} is empty (shape {shape_str(x.shape)})")
    if dtype is not None:
        if dtype in _CASTS or dtype == "numeric":
            if x.dtype.kind not in "fiu" or x.dtype == np.bool_:
                raise InvalidInput(f"{name} must be a numeric array, got dtype {x.dtype}")
            if dtype in _CASTS:
                x = x.astype(_CASTS[dtype], copy=False)
        elif x.dtype != np.dtype(dtype):
            raise InvalidInput(f"{name} must have dtype {dtype}, got {x.dtype}")
    if finite and x.dtype.kind == "f" and x.size and not np.isfinite(x).all():
        raise InvalidInput(f"{name} contains NaN or Inf")
    if (lo is not None or hi is not None) and x.size:
        mn, mx = float(x.min()), float(x.max())
        if (lo is not None and mn < lo) or (hi is not None and mx > hi):
            raise InvalidInput(f"{name} must lie in [{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}], got values in [{mn:.4g}, {mx:.4g}]")
    return x


def at_most(value: int | float, cap: int | float, what: str, setting: str, note: str = "") -> None:
    """TooLarge (413 / RESOURCE_EXHAUSTED) naming the setting and its ``LCD_*`` variable when ``value`` exceeds ``cap``."""
    if value > cap:
        raise TooLarge(f"{what}: over the limit of {cap:g}{note} (setting {setting}, environment LCD_{setting.upper()})")


def number(x: Any, name: str, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False) -> float:
    """A finite real number (not a bool) within the bounds; returns a float."""
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)) or not math.isfinite(float(x)):
        raise InvalidInput(f"{name} must be a finite number, got {x!r}")
    v = float(x)
    bad_lo = lo is not None and (v <= lo if lo_open else v < lo)
    bad_hi = hi is not None and (v >= hi if hi_open else v > hi)
    if bad_lo or bad_hi:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        raise InvalidInput(f"{name} must be in {left}{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}{right}, got {x!r}")
    return v


def positive(x: Any, name: str, hi: float | None = None) -> float:
    """A finite number > 0 (and <= hi)."""
    return number(x, name, 0.0, hi, lo_open=True)


def integer(x: Any, name: str, lo: int | None = None, hi: int | None = None) -> int:
    """An integer (not a bool) in [lo, hi]."""
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)):
        raise InvalidInput(f"{name} must be an integer, got {x!r}")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise InvalidInput(f"{name} must be an integer in [{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}], got {x!r}")
    return int(x)


def one_of(x: Any, name: str, choices: Sequence[Any]) -> Any:
    if x not in choices:
        options = " or ".join(", ".join(map(repr, choices)).rsplit(", ", 1))
        raise InvalidInput(f"{name} must be {options}, got {x!r}")
    return x


def exactly_one(**options: Any) -> str:
    """The name of the one option that is not None; InvalidInput unless exactly one is."""
    given = [k for k, v in options.items() if v is not None]
    if len(given) != 1:
        names = " or ".join(options)
        raise InvalidInput(f"give exactly one of {names}" + (f", not {' and '.join(given)}" if given else ""))
    return given[0]


def rotation(R: Any, name: str = "rotation", tol: float = 1e-3) -> np.ndarray:
    """A (3, 3) proper rotation (orthonormal, det +1) -> float64."""
    R = array(R, name, shape=(3, 3), dtype="float64", allow_lists=True)
    if np.abs(R.T @ R - np.eye(3)).max() > tol or np.linalg.det(R) <= 0:
        raise InvalidInput(f"{name} must be a proper rotation (orthonormal columns, det +1)")
    return R


def pose(T: Any, name: str = "pose", tol: float = 1e-3) -> np.ndarray:
    """A (4, 4) rigid transform (rotation, translation, last row 0 0 0 1) -> float64."""
    T = array(T, name, shape=(4, 4), dtype="float64", allow_lists=True)
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-6:
        raise InvalidInput(f"{name} must be a rigid 4x4 transform with last row 0 0 0 1")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > tol or np.linalg.det(R) <= 0:
        raise InvalidInput(f"{name} must be a rigid 4x4 transform: its rotation is not orthonormal with det +1")
    return T


def cloud(x: Any, name: str = "cloud", dtype: str = "numeric") -> np.ndarray:
    """A coloured cloud (M, 6): xyz metres, rgb in [0, 1] (dtype kept unless ``dtype="float"``: float32)."""
    x = array(x, name, shape=("M", 6), dtype=dtype)
    lo, hi = float(x[:, 3:].min()), float(x[:, 3:].max())
    if lo < 0.0 or hi > 1.0:
        raise InvalidInput(f"{name} rgb must lie in [0, 1], got [{lo:.4g}, {hi:.4g}] (uint8 colours? divide by 255)")
    return x


def image(x: Any, name: str = "image") -> np.ndarray:
    """An (H, W, 3) uint8 RGB image."""
    x = array(x, name, dtype=None, nonempty=False)
    if x.ndim != 3 or x.shape[2] != 3:
        raise InvalidInput(f"{name} must have shape (H, W, 3) RGB, got {shape_str(x.shape)}")
    if x.size == 0:
        raise InvalidInput(f"{name} is empty (shape {shape_str(x.shape)})")
    if x.dtype != np.uint8:
        raise InvalidInput(f"{name} must be uint8 RGB, got dtype {x.dtype}")
    return x


def json_object(x: Any, name: str, max_bytes: int) -> dict:
    """A plain-JSON object (None: {}) of at most ``max_bytes`` bytes serialised; InvalidInput otherwise."""
    x = {} if x is None else x
    if not isinstance(x, dict):
        raise InvalidInput(f"{name} must be a JSON object, got {type(x).__name__}")
    try:
        size = len(json.dumps(x, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise InvalidInput(f"{name} must be plain JSON: {exc}") from None
    if size > max_bytes:
        raise InvalidInput(f"{name} is {size} bytes of JSON; the limit is {max_bytes}")
    return x


def unit_patches(x: Any, name: str, size: int) -> np.ndarray:
    """Image patches (N, size, size, 3) as float32 in [0, 1]: uint8 scaled by 1/255, floats checked in range."""
    x = array(x, name, ("N", size, size, 3), dtype=None)
    if x.dtype == np.uint8:
        return x.astype(np.float32) * np.float32(1.0 / 255.0)
    if x.dtype.kind != "f":
        raise InvalidInput(f"{name} must be uint8, or float32 in [0, 1]; got dtype {x.dtype}")
    return array(x, name, lo=0.0, hi=1.0)
