"""A torch Dataset over official-format LCD h5 files.

Each file holds matching 2D/3D patch pairs, as hkust-vgd/lcd's ``sample_train.py``
writes them::

    points: (N, 1024, 6) float32, xyz = (p - center) / radius, rgb in [0, 1]
    images: (N, 64, 64, 3) float32 RGB in [0, 1] (uint8 0-255 is accepted too)

Data sets up to a quarter of the machine's memory are read into memory once (shared
copy-on-write with DataLoader workers); larger ones are read row by row, each process
opening its own h5 handle. Row reads are slow: our files are gzip-chunked by 64 rows,
so every row read inflates its whole chunk (three such files ran training at half speed).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from lcd import NUM_POINTS, PATCH_SIZE

POINTS_SHAPE = (NUM_POINTS, 6)
IMAGES_SHAPE = (PATCH_SIZE, PATCH_SIZE, 3)


def in_memory_limit() -> int:
    """Bytes of pairs read into memory: a quarter of physical memory, at least 2 GiB."""
    try:
        physical = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # not every platform names these
        physical = 0
    return max(2 << 30, physical // 4)


class DataError(ValueError):
    """An h5 file is missing or not in the official LCD pair format."""


def inspect(path: str | Path) -> int:
    """Number of pairs in ``path``; raises :class:`DataError` unless it is official-format."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"no such h5 file: {path}")
    try:
        h5 = h5py.File(path, "r")
    except OSError as e:
        raise DataError(f"{path}: not a readable h5 file ({e})") from None
    with h5:
        for key, shape in (("points", POINTS_SHAPE), ("images", IMAGES_SHAPE)):
            if key not in h5:
                raise DataError(f"{path}: no {key!r} dataset (has {sorted(h5.keys())})")
            if h5[key].shape[1:] != shape:
                raise DataError(f"{path}: {key} has shape {h5[key].shape}, expected (N, {', '.join(map(str, shape))})")
        n_points, n_images = h5["points"].shape[0], h5["images"].shape[0]
        if n_points != n_images:
            raise DataError(f"{path}: {n_points} points but {n_images} images")
        if h5["images"].dtype not in (np.float32, np.uint8) or h5["points"].dtype != np.float32:
            raise DataError(f"{path}: expected float32 points and float32/uint8 images, got {h5['points'].dtype}, {h5['images'].dtype}")
        return n_points


def _images_to_float(images: np.ndarray) -> np.ndarray:
    if images.dtype == np.uint8:
        return images.astype(np.float32) / 255.0
    return np.asarray(images, dtype=np.float32)


class PairDataset(Dataset):
    """Pairs from one or more h5 files, in file order.

    ``dataset[i] -> (points (1024, 6) float32, images (64, 64, 3) float32)``, the
    official ``CrossTripletDataset`` item order.
    """

    def __init__(self, files: Sequence[str | Path], in_memory: bool | None = None):
        self.files = [Path(f) for f in files]
        if not self.files:
            raise DataError("no h5 files given")
        self.sizes = [inspect(f) for f in self.files]
        self.offsets = np.cumsum([0] + self.sizes)
        row_bytes = 4 * (np.prod(POINTS_SHAPE) + np.prod(IMAGES_SHAPE))
        if in_memory is None:
            in_memory = bool(self.offsets[-1] * row_bytes <= in_memory_limit())
        self.in_memory = in_memory
        self._arrays: list[tuple[np.ndarray, np.ndarray]] | None = None
        self._handles: dict[int, h5py.File] = {}
        self._pid = os.getpid()
        if in_memory:
            self._arrays = []
            for f in self.files:
                with h5py.File(f, "r") as h5:
                    self._arrays.append((h5["points"][()], _images_to_float(h5["images"][()])))

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def _locate(self, i: int) -> tuple[int, int]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"pair {i} out of range for {len(self)} pairs")
        i %= len(self)
        f = int(np.searchsorted(self.offsets, i, side="right") - 1)
        return f, i - int(self.offsets[f])

    def _file(self, f: int) -> h5py.File:
        # h5py handles must not cross a fork: each DataLoader worker opens its own.
        if self._pid != os.getpid():
            self._handles, self._pid = {}, os.getpid()
        if f not in self._handles:
            self._handles[f] = h5py.File(self.files[f], "r")
        return self._handles[f]

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        f, j = self._locate(int(i))
        if self._arrays is not None:
            points, images = self._arrays[f][0][j], self._arrays[f][1][j]
        else:
            h5 = self._file(f)
            points, images = h5["points"][j], _images_to_float(h5["images"][j])
        return torch.from_numpy(np.ascontiguousarray(points)), torch.from_numpy(np.ascontiguousarray(images))

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_handles"] = {}  # open h5 handles do not pickle (spawned workers)
        return state


def split_indices(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic ``(train, val)`` index split of ``range(n)``; ``val`` is non-empty when ``n >= 2``."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if n < 1:
        raise DataError("cannot split an empty data set")
    order = np.random.default_rng(seed).permutation(n)
    n_val = min(max(int(round(n * val_fraction)), 1 if val_fraction > 0 and n >= 2 else 0), n - 1)
    return np.sort(order[n_val:]), np.sort(order[:n_val])
