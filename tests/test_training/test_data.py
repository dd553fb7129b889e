"""Tests for lcd.training.data: the official-format h5 pair dataset and the split."""

from __future__ import annotations

import os

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from lcd.training.data import DataError, PairDataset, in_memory_limit, split_indices


def _write(path, n, seed, images_dtype=np.float32):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1, 1, size=(n, 1024, 6)).astype(np.float32)
    images = rng.uniform(0, 1, size=(n, 64, 64, 3)).astype(np.float32)
    if images_dtype == np.uint8:
        images = (images * 255).astype(np.uint8)
    with h5py.File(path, "w") as h5:
        h5.create_dataset("points", data=points, compression="gzip")
        h5.create_dataset("images", data=images, compression="gzip")
    return points, images


class TestPairDataset:
    @pytest.mark.parametrize("in_memory", [True, False])
    def test_items_in_file_order(self, tmp_path, in_memory):
        p0, i0 = _write(tmp_path / "a.h5", 3, 0)
        p1, i1 = _write(tmp_path / "b.h5", 2, 1)
        ds = PairDataset([tmp_path / "a.h5", tmp_path / "b.h5"], in_memory=in_memory)
        assert len(ds) == 5 and ds.in_memory is in_memory
        points, images = ds[3]
        assert points.dtype == images.dtype == torch.float32
        assert points.shape == (1024, 6) and images.shape == (64, 64, 3)
        np.testing.assert_array_equal(points.numpy(), p1[0])
        np.testing.assert_array_equal(ds[-1][1].numpy(), i1[1])
        np.testing.assert_array_equal(ds[2][0].numpy(), p0[2])

    def test_reads_into_memory_up_to_a_quarter_of_memory(self, tmp_path, monkeypatch):
        _write(tmp_path / "a.h5", 3, 0)
        physical = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        assert in_memory_limit() == max(2 << 30, physical // 4)
        assert PairDataset([tmp_path / "a.h5"]).in_memory is True
        monkeypatch.setattr("lcd.training.data.in_memory_limit", lambda: 100)  # bytes: fewer than one row
        assert PairDataset([tmp_path / "a.h5"]).in_memory is False

    def test_uint8_images_scaled(self, tmp_path):
        _, images = _write(tmp_path / "u.h5", 2, 0, images_dtype=np.uint8)
        np.testing.assert_allclose(PairDataset([tmp_path / "u.h5"])[1][1].numpy(), images[1] / 255.0, rtol=1e-6)

    def test_dataloader_workers_read_lazily(self, tmp_path):
        points, _ = _write(tmp_path / "a.h5", 6, 0)
        ds = PairDataset([tmp_path / "a.h5"], in_memory=False)
        batches = list(DataLoader(ds, batch_size=3, num_workers=2))
        np.testing.assert_array_equal(torch.cat([b[0] for b in batches]).numpy(), points)

    def test_exception(self, tmp_path):
        with pytest.raises(DataError, match="no such h5 file"):
            PairDataset([tmp_path / "missing.h5"])
        with h5py.File(tmp_path / "x.h5", "w") as h5:
            h5.create_dataset("points", data=np.zeros((2, 1024, 6), np.float32))
        with pytest.raises(DataError, match="no 'images' dataset"):
            PairDataset([tmp_path / "x.h5"])
        with h5py.File(tmp_path / "y.h5", "w") as h5:
            h5.create_dataset("points", data=np.zeros((2, 1024, 6), np.float32))
            h5.create_dataset("images", data=np.zeros((3, 64, 64, 3), np.float32))
        with pytest.raises(DataError, match="2 points but 3 images"):
            PairDataset([tmp_path / "y.h5"])
        _write(tmp_path / "z.h5", 2, 0)
        with pytest.raises(IndexError, match="pair 2 out of range for 2 pairs"):
            PairDataset([tmp_path / "z.h5"])[2]


class TestSplitIndices:
    def test_deterministic_disjoint_complete(self):
        train, val = split_indices(100, 0.1, seed=4)
        again = split_indices(100, 0.1, seed=4)
        assert np.array_equal(train, again[0]) and np.array_equal(val, again[1])
        assert len(val) == 10 and not set(train) & set(val) and sorted([*train, *val]) == list(range(100))
        assert not np.array_equal(val, split_indices(100, 0.1, seed=5)[1])

    def test_small_sets_keep_one_of_each(self):
        train, val = split_indices(3, 0.1, seed=0)
        assert len(val) == 1 and len(train) == 2

    def test_exception(self):
        with pytest.raises(ValueError, match=r"val_fraction must be in \[0, 1\)"):
            split_indices(10, 1.0, seed=0)
        with pytest.raises(DataError, match="empty"):
            split_indices(0, 0.1, seed=0)
