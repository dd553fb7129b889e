"""lcd.describe: the descriptor pipelines, with plain ``encode`` callables (no server, no model)."""

from __future__ import annotations

from concurrent.futures import Future

import numpy as np
import pytest

from lcd.bundle import ModelSpec
from lcdtest.helpers import fake_encode
from lcd.describe import check_axes, describe_cloud, describe_grid, describe_image, describe_map, grid_scales, grid_size
from lcd.patches import CloudPatcher, grid_keypoints, image_patches

SPEC = ModelSpec(descriptor_dim=4)




class Recorder:
    """An encode with ``submit``: futures resolved only when the pipeline asks for them, every event logged."""

    def __init__(self):
        self.events: list[str] = []
        self.n = 0

    def __call__(self, graph, rows):
        return fake_encode(graph, rows)

    def submit(self, graph, rows):
        k = self.n
        self.n += 1
        self.events.append(f"submit {k}")
        rec = self

        class Lazy(Future):
            def result(self, timeout=None):
                rec.events.append(f"result {k}")
                return fake_encode(graph, rows)

        return Lazy()


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (30_000, 3))
    return np.concatenate([pts, rng.uniform(0, 1, (30_000, 3))], axis=1).astype(np.float32)


class TestDescribeCloud:
    def test_one_row_per_keypoint(self, cloud):
        kp = np.concatenate([cloud[:50, :3], [[9.0, 9.0, 9.0]]])
        d, k, ok = describe_cloud(fake_encode, SPEC, cloud, kp)
        assert d.shape == (51, 4) and k.shape == (51, 3) and ok.shape == (51,)
        assert ok[:50].all() and not ok[50] and not d[50].any()
        patches, valid = CloudPatcher(cloud).patches(kp.astype(np.float64), np.random.default_rng(0))
        np.testing.assert_allclose(d[valid], fake_encode("point_encoder", patches[valid]), atol=1e-6)

    def test_pipelined_chunks_keep_order(self, cloud):
        """Chunk k + 1 is cut and submitted before chunk k's result is collected; rows come back in keypoint order."""
        kp = cloud[:40, :3]
        rec = Recorder()
        d, _, ok = describe_cloud(rec, SPEC, cloud, kp, chunk=8)
        assert rec.events[:3] == ["submit 0", "submit 1", "submit 2"]  # the first chunk waits for nothing
        assert rec.events.index("submit 1") < rec.events.index("result 0")
        assert sorted(e for e in rec.events if e.startswith("result")) == [f"result {k}" for k in range(5)]
        want, _, ok_want = describe_cloud(fake_encode, SPEC, cloud, kp)  # blocking encode, one chunk
        np.testing.assert_array_equal(ok, ok_want)
        np.testing.assert_allclose(d, want, atol=1e-6)

    def test_voxel_keypoints_capped(self, cloud):
        d, k, ok = describe_cloud(fake_encode, SPEC, cloud, voxel_size=0.2, max_keypoints=30)
        assert len(d) == len(k) == 30
        d2, xyz = describe_map(fake_encode, SPEC, cloud, 0.2, max_keypoints=30)
        np.testing.assert_array_equal(xyz, k[ok])

    def test_axes(self, cloud):
        R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        a, _, _ = describe_cloud(fake_encode, SPEC, cloud, cloud[:5, :3], axes=R)
        pose = np.eye(4)
        pose[:3, :3] = R
        b, _, _ = describe_cloud(fake_encode, SPEC, cloud, cloud[:5, :3], axes=check_axes(pose))
        np.testing.assert_array_equal(a, b)

    def test_exception(self, cloud):
        with pytest.raises(ValueError, match="exactly one of keypoints or voxel_size"):
            describe_cloud(fake_encode, SPEC, cloud)
        with pytest.raises(ValueError, match="rgb must lie in"):
            describe_cloud(fake_encode, SPEC, cloud * 3, voxel_size=0.3)
        with pytest.raises(ValueError, match="rotation"):
            check_axes(np.ones((3, 3)))


class TestDescribeImage:
    def test_patch_size(self):
        image = (np.random.default_rng(1).random((60, 80, 3)) * 255).astype(np.uint8)
        kp = np.array([[40.0, 30.0], [1.0, 1.0]], np.float32)
        d, ok = describe_image(fake_encode, SPEC, image, kp, patch_size=16)
        assert ok.tolist() == [True, False] and not d[1].any()
        patches, _ = image_patches(image, kp[:1], patch_size_px=16)
        np.testing.assert_allclose(d[0], fake_encode("patch_encoder", patches)[0], atol=1e-6)

    def test_grid(self):
        image = np.zeros((64, 96, 3), np.uint8)
        d = describe_grid(fake_encode, SPEC, image, 16, 32)
        assert len(d) == grid_size(64, 96, 16, 32) == len(grid_keypoints(64, 96, 16, margin_px=16))

    def test_several_sides_each_on_its_grid(self):
        image = (np.random.default_rng(2).random((120, 160, 3)) * 255).astype(np.uint8)
        assert grid_scales(32, 64) == [(64, 32)] and grid_scales(32, (96, 192, 256)) == [(96, 32), (192, 48), (256, 64)]
        # one set: each side's patches on its own grid; 192 and 256 px do not fit a 160 x 120 photo and are left out
        d = describe_grid(fake_encode, SPEC, image, 32, (48, 96, 192, 256))
        parts = [describe_grid(fake_encode, SPEC, image, 32, 48), describe_grid(fake_encode, SPEC, image, 32, 96)]
        np.testing.assert_allclose(d, np.concatenate(parts), atol=1e-6)
        assert len(d) == grid_size(120, 160, 32, (48, 96, 192, 256)) == sum(len(p) for p in parts)
        with pytest.raises(ValueError, match="too small for 192 px"):
            describe_grid(fake_encode, SPEC, image, 32, (192, 256))
        with pytest.raises(ValueError, match="at least one side"):
            grid_scales(32, ())

    def test_exception(self):
        image = np.zeros((8, 8, 3), np.uint8)
        with pytest.raises(ValueError, match="exactly one of depth or patch_size"):
            describe_image(fake_encode, SPEC, image, np.zeros((1, 2), np.float32))
        with pytest.raises(ValueError, match="too small"):
            describe_grid(fake_encode, SPEC, image, 4, 64)
