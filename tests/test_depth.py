"""Tests for lcd.depth: patch plans, assembling decoded patches, interpolation, metrics, sampling."""

from __future__ import annotations

import numpy as np
import pytest

from lcd.depth import DepthPlan, assemble_depth, depth_metrics, grid_centers, interpolate_depth, plan_depth_patches, sample_sparse
from lcd.geometry import Intrinsics, backproject_pixels, transform
from lcd.patches import image_boxes, point_patches_from_depth

INTR = Intrinsics(100.0, 100.0, 31.5, 23.5, 64, 48)


@pytest.fixture(scope="module")
def frame(synthetic_scene):
    return synthetic_scene.frame(5)


@pytest.fixture(scope="module")
def samples(frame):
    return sample_sparse(frame.depth, 600, seed=0)


def truth_clouds(frame, plan, seed=0):
    """The frame's own 3D patches around each plan centre's surface point (what a perfect decoder returns)."""
    world = transform(frame.pose, backproject_pixels(plan.centers, plan.z, frame.intrinsics))
    return point_patches_from_depth(frame, world, np.random.default_rng(seed), require_inside=False)


def one_patch_plan(u, v, z):
    return DepthPlan(np.array([[u, v]], np.float32), np.array([z], np.float32), np.ones(1, np.float32), np.ones(1, bool), np.zeros((1, 64, 64, 3), np.float32))


class TestGridCenters:
    def test_regular_and_inside(self):
        c = grid_centers(48, 64, 4)
        assert c.shape == (16, 2) and c.dtype == np.float32
        np.testing.assert_allclose(np.unique(c[:, 0]), [7.5, 23.5, 39.5, 55.5])
        np.testing.assert_allclose(np.unique(c[:, 1]), [5.5, 17.5, 29.5, 41.5])

    def test_exception(self):
        with pytest.raises(ValueError, match="grid must be >= 1"):
            grid_centers(48, 64, 0)


class TestPlanDepthPatches:
    def test_footprint_is_the_training_rule(self, frame):
        # without snapping, at one constant depth every centre gets that depth and the cube's footprint at it
        intr = frame.intrinsics
        rng = np.random.default_rng(0)
        uv = rng.uniform([0, 0], [intr.width - 1, intr.height - 1], (300, 2))
        plan = plan_depth_patches(frame.color, uv, np.full(300, 2.0), intr, grid=10, snap=False)
        assert len(plan) == 100 and plan.patches.shape == (100, 64, 64, 3)
        np.testing.assert_allclose(plan.z, 2.0)
        boxes, valid = image_boxes(plan.centers, (intr.height, intr.width), plan.z, intr)
        np.testing.assert_array_equal(plan.valid, valid)
        side = (boxes[:, 2] - boxes[:, 0] + boxes[:, 3] - boxes[:, 1]) / 2 + 1
        np.testing.assert_allclose(plan.patch_px, side)
        # the 0.3 m cube at 2 m seen with f = 250 px near the optical axis: about 2 * 0.15 * 250 / 1.85 + 1 = 41.5 px;
        # off-axis footprints are wider (the cube's side faces show)
        assert 40 <= plan.patch_px.min() <= 43 and plan.patch_px.max() > 50
        assert 0 < valid.sum() < 100 and not plan.patches[~valid].any() and plan.patches[valid].max() > 0

    def test_median_of_k_nearest(self):
        img = np.zeros((48, 64, 3), np.uint8)
        uv = np.array([[31.5, 23.5], [30, 23], [33, 24], [31, 26], [60, 45]])
        z = np.array([1.0, 2.0, 3.0, 4.0, 9.0])
        plan = plan_depth_patches(img, uv, z, INTR, grid=1, k=3, snap=False)
        assert plan.z[0] == pytest.approx(2.0)

    def test_snap_centres_on_samples(self, frame, samples):
        uv, z = samples
        plan = plan_depth_patches(frame.color, uv, z, frame.intrinsics, grid=20)
        pairs = {(float(a), float(b)): float(c) for (a, b), c in zip(uv, z)}
        assert all(pairs[(float(a), float(b))] == pytest.approx(float(c)) for (a, b), c in zip(plan.centers, plan.z))
        # a sample taken by two grid cells is planned once
        valid_centres = plan.centers[plan.valid]
        assert len(np.unique(valid_centres, axis=0)) == len(valid_centres) > 100

    def test_exception(self, frame, samples):
        uv, z = samples
        with pytest.raises(ValueError, match="sparse_z must be depths in metres > 0"):
            plan_depth_patches(frame.color, uv, np.zeros(len(z)), frame.intrinsics)
        with pytest.raises(ValueError, match=r"sparse_uv must have shape \(S, 2\)"):
            plan_depth_patches(frame.color, z, z, frame.intrinsics)
        with pytest.raises(ValueError, match="sparse_uv is empty"):
            plan_depth_patches(frame.color, np.zeros((0, 2)), np.zeros(0), frame.intrinsics)
        with pytest.raises(ValueError, match="intrinsics say"):
            plan_depth_patches(frame.color[:100], uv, z, frame.intrinsics)


class TestAssembleDepth:
    def test_true_patches_reproduce_the_depth(self, frame, samples):
        intr = frame.intrinsics
        plan = plan_depth_patches(frame.color, *samples, intr, grid=25)
        clouds, ok = truth_clouds(frame, plan)
        plan.valid &= ok
        depth = assemble_depth(plan, clouds, intr, intr.height, intr.width, R_cw=frame.pose[:3, :3].T, fill_px=0)
        m = depth_metrics(depth, frame.depth)
        # every point comes from a pixel centre of this very depth map: exact where covered
        assert m["rel"] < 1e-6 and m["delta1"] == 1.0 and m["coverage"] > 0.7
        filled = depth_metrics(assemble_depth(plan, clouds, intr, intr.height, intr.width, R_cw=frame.pose[:3, :3].T, fill_px=3), frame.depth)
        assert filled["coverage"] > m["coverage"] and filled["rel"] < 0.01 and filled["delta1"] > 0.99
        # the patches are in world axes: leaving them there misplaces them
        unrotated = depth_metrics(assemble_depth(plan, clouds, intr, intr.height, intr.width, fill_px=0), frame.depth)
        assert unrotated["rel"] > 0.02

    def test_nearest_surface_wins(self):
        # two flat patches facing the camera, one at 1 m, one at 2 m, both through the image centre
        sq = np.stack(np.meshgrid(np.linspace(-1, 1, 32), np.linspace(-1, 1, 32)), -1).reshape(-1, 2)
        cloud = np.concatenate([sq, np.zeros((1024, 1))], axis=1)[None].astype(np.float32)
        near = assemble_depth(one_patch_plan(31.5, 23.5, 1.0), cloud, INTR, 48, 64, fill_px=0)
        far = assemble_depth(one_patch_plan(31.5, 23.5, 2.0), cloud, INTR, 48, 64, fill_px=0)
        both = DepthPlan(*(np.concatenate([getattr(one_patch_plan(31.5, 23.5, z), f) for z in (2.0, 1.0)]) for f in ("centers", "z", "patch_px", "valid", "patches")))
        d = assemble_depth(both, np.concatenate([cloud, cloud]), INTR, 48, 64, fill_px=0)
        assert d[23, 31] == pytest.approx(1.0) and set(np.unique(near)) == {0.0, 1.0} and set(np.unique(far)) == {0.0, 2.0}
        np.testing.assert_array_equal(d[near > 0], 1.0)
        np.testing.assert_array_equal(d[(far > 0) & (near == 0)], 2.0)

    def test_fill_and_sparse_overwrite(self):
        cloud = np.zeros((1, 4, 3), np.float32)  # every point at the centre: one pixel
        plan = one_patch_plan(31.0, 23.0, 1.5)
        d0 = assemble_depth(plan, cloud, INTR, 48, 64, fill_px=0)
        assert (d0 > 0).sum() == 1 and d0[23, 31] == pytest.approx(1.5)
        d2 = assemble_depth(plan, cloud, INTR, 48, 64, fill_px=2)
        assert (d2 > 0).sum() == 13 and np.unique(d2[d2 > 0]) == pytest.approx([1.5])  # the disc of radius 2 px
        d = assemble_depth(plan, cloud, INTR, 48, 64, fill_px=0, sparse_uv=np.array([[5.0, 6.0], [31.0, 23.0]]), sparse_z=np.array([3.0, 1.0]))
        assert d[6, 5] == 3.0 and d[23, 31] == 1.0

    def test_invalid_centres_are_ignored(self):
        plan = one_patch_plan(31.0, 23.0, 1.5)
        plan.valid[:] = False
        assert not assemble_depth(plan, np.full((1, 4, 3), np.nan, np.float32), INTR, 48, 64).any()

    def test_exception(self):
        plan = one_patch_plan(31.0, 23.0, 1.5)
        with pytest.raises(ValueError, match=r"clouds must have shape \(1, P, C >= 3\)"):
            assemble_depth(plan, np.zeros((2, 4, 3)), INTR, 48, 64)
        with pytest.raises(ValueError, match="rotation"):
            assemble_depth(plan, np.zeros((1, 4, 3)), INTR, 48, 64, R_cw=2 * np.eye(3))
        with pytest.raises(ValueError, match="differ from the intrinsics"):
            assemble_depth(plan, np.zeros((1, 4, 3)), INTR, 40, 64)
        with pytest.raises(ValueError, match="both sparse_uv and sparse_z"):
            assemble_depth(plan, np.zeros((1, 4, 3)), INTR, 48, 64, sparse_uv=np.zeros((1, 2)))


class TestInterpolateDepth:
    @pytest.mark.parametrize("method", ["nearest", "linear"])
    def test_exact_at_samples(self, frame, samples, method):
        uv, z = samples
        d = interpolate_depth(uv, z, frame.intrinsics.height, frame.intrinsics.width, method)
        assert d.shape == frame.depth.shape and d.dtype == np.float32
        np.testing.assert_allclose(d[uv[:, 1].astype(int), uv[:, 0].astype(int)], z, rtol=1e-6)

    def test_linear_reproduces_a_linear_field(self):
        rng = np.random.default_rng(0)
        uv = np.concatenate([[[0, 0], [63, 0], [0, 47], [63, 47]], rng.uniform([0, 0], [63, 47], (30, 2))])
        f = lambda u, v: 1.0 + 0.01 * u + 0.02 * v  # noqa: E731
        d = interpolate_depth(uv, f(uv[:, 0], uv[:, 1]), 48, 64, "linear")
        vv, uu = np.mgrid[0:48, 0:64]
        np.testing.assert_allclose(d, f(uu, vv), rtol=1e-5)

    def test_nearest_outside_the_hull_and_for_collinear_samples(self):
        uv = np.array([[10.0, 10.0], [20.0, 10.0], [10.0, 20.0]])
        d = interpolate_depth(uv, np.array([1.0, 2.0, 3.0]), 48, 64, "linear")
        assert d[0, 0] == 1.0 and d[47, 63] == 2.0 or d[47, 63] == 3.0
        line = interpolate_depth(np.array([[1.0, 1.0], [5.0, 5.0], [9.0, 9.0]]), np.array([1.0, 2.0, 3.0]), 12, 12, "linear")
        assert line[0, 0] == 1.0 and line[11, 11] == 3.0

    def test_exception(self):
        with pytest.raises(ValueError, match="'nearest' or 'linear'"):
            interpolate_depth(np.zeros((3, 2)), np.ones(3), 4, 4, "cubic")
        with pytest.raises(ValueError, match="sparse_z must have shape"):
            interpolate_depth(np.zeros((3, 2)), np.ones(2), 4, 4)


class TestDepthMetrics:
    def test_perfect(self, frame):
        m = depth_metrics(frame.depth, frame.depth)
        assert m["rel"] == 0.0 and m["rmse"] == 0.0 and m["delta1"] == m["delta2"] == m["delta3"] == 1.0
        assert m["coverage"] == 1.0 and m["pixels"] == frame.depth.size

    def test_known_errors(self):
        gt = np.full((4, 4), 2.0)
        m = depth_metrics(gt * 1.1, gt)
        assert m["rel"] == pytest.approx(0.1) and m["rmse"] == pytest.approx(0.2) and m["delta1"] == 1.0
        m = depth_metrics(gt * 1.3, gt)
        assert m["delta1"] == 0.0 and m["delta2"] == 1.0
        m = depth_metrics(gt / 1.3, gt)
        assert m["delta1"] == 0.0 and m["delta2"] == 1.0

    def test_unknown_pixels_and_mask(self):
        gt = np.full((4, 4), 2.0)
        gt[0] = 0.0  # no ground truth: never scored
        pred = np.full((4, 4), 2.0)
        pred[1] = 0.0  # no prediction: lowers the coverage only
        m = depth_metrics(pred, gt)
        assert m["pixels"] == 8 and m["coverage"] == pytest.approx(8 / 12) and m["rel"] == 0.0
        mask = np.zeros((4, 4), bool)
        mask[3] = True
        assert depth_metrics(pred, gt, mask)["pixels"] == 4
        none = depth_metrics(np.zeros((4, 4)), gt)
        assert none["rel"] is None and none["coverage"] == 0.0

    def test_exception(self):
        with pytest.raises(ValueError, match="one shape"):
            depth_metrics(np.zeros((4, 4)), np.zeros((4, 5)))
        with pytest.raises(ValueError, match="mask must have shape"):
            depth_metrics(np.zeros((4, 4)), np.zeros((4, 4)), np.zeros(3, bool))


class TestSampleSparse:
    def test_valid_unique_and_seeded(self):
        depth = np.zeros((30, 40), np.float32)
        depth[5:25, 10:30] = np.arange(400).reshape(20, 20) / 100 + 1
        uv, z = sample_sparse(depth, 100, seed=1)
        assert uv.shape == (100, 2) and z.shape == (100,) and uv.dtype == np.float32
        np.testing.assert_array_equal(depth[uv[:, 1].astype(int), uv[:, 0].astype(int)], z)
        assert len(np.unique(uv, axis=0)) == 100 and (z > 0).all()
        np.testing.assert_array_equal(sample_sparse(depth, 100, seed=1)[0], uv)
        assert len(sample_sparse(depth, 1000)[0]) == 400

    def test_exception(self):
        with pytest.raises(ValueError, match="no valid pixels"):
            sample_sparse(np.zeros((4, 4)))
        with pytest.raises(ValueError, match=r"\(H, W\)"):
            sample_sparse(np.zeros(4))
