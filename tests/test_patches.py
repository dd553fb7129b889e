import cv2
import numpy as np
import pytest

from lcd.geometry import Intrinsics, backproject_pixels, rigid_inverse, transform
from lcd.patches import (
    CloudPatcher,
    cloud_from_frame,
    cube_corners,
    grid_keypoints,
    image_boxes,
    image_patches,
    point_patch_from_depth,
    point_patches_from_depth,
    resample_indices,
    voxel_keypoints,
)

INTR = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)


def random_cloud(rng, n: int, extent: float = 1.0) -> np.ndarray:
    return np.concatenate([rng.uniform(-extent / 2, extent / 2, (n, 3)), rng.uniform(0, 1, (n, 3))], axis=1)


def rows(a: np.ndarray, decimals: int = 5) -> set:
    return set(map(tuple, np.round(a, decimals)))


class TestCubeCorners:
    def test_extent(self):
        c = cube_corners(np.array([[1.0, 2.0, 3.0]]), 0.15)
        assert c.shape == (1, 8, 3)
        np.testing.assert_allclose(c.min(1), [[0.85, 1.85, 2.85]])
        np.testing.assert_allclose(c.max(1), [[1.15, 2.15, 3.15]])
        assert len(rows(c[0])) == 8


class TestResampleIndices:
    def test_subset_without_replacement(self):
        idx = resample_indices(5000, 1024, np.random.default_rng(0))
        assert idx.shape == (1024,) and len(np.unique(idx)) == 1024 and idx.max() < 5000

    def test_all_points_kept_when_few(self):
        idx = resample_indices(100, 1024, np.random.default_rng(0))
        assert idx.shape == (1024,) and set(idx.tolist()) == set(range(100))

    def test_exception(self):
        with pytest.raises(ValueError, match="empty"):
            resample_indices(0, 1024, np.random.default_rng(0))


def reference_patches(patcher, centers, rng, radius=0.15, num_points=1024, min_points=32, axes=None, max_points=None):
    """The patch-by-patch loop the vectorised CloudPatcher replaced (kept here as the reference)."""
    from lcd.patches import patch_axes, resample_indices

    R = patch_axes(axes, len(centers))
    out = np.zeros((len(centers), num_points, 6), np.float32)
    valid = np.zeros(len(centers), bool)
    r = radius if R is None else radius * np.sqrt(3.0) * (1 + 1e-9)
    balls = patcher.tree.query_ball_point(centers, r=r, p=np.inf if R is None else 2, return_sorted=True)
    for k, idx in enumerate(balls):
        idx = np.asarray(idx, np.int64)
        if R is not None and len(idx):
            idx = idx[(np.abs((patcher.cloud[idx, :3] - centers[k]) @ R[k]) <= radius).all(axis=1)]
        if max_points is not None and len(idx) > max_points:
            idx = np.sort(idx[rng.choice(len(idx), max_points, replace=False)])
        if len(idx) >= max(min_points, 1):
            points = patcher.cloud[idx]
            pick = resample_indices(len(points), num_points, rng)
            out[k] = points[pick].astype(np.float32)
            local = (points[pick, :3] - centers[k]) / radius
            out[k, :, :3] = (local if R is None else local @ R[k]).astype(np.float32)
            valid[k] = True
    return out, valid


class TestVectorisedExtraction:
    """The vectorised CloudPatcher cuts the same patches as the loop it replaced, for the same seed."""

    def test_identical_to_the_loop(self):
        rng = np.random.default_rng(11)
        cloud = random_cloud(rng, 60_000, 1.0)
        centers = np.concatenate([rng.uniform(-0.45, 0.45, (300, 3)), [[5.0, 5.0, 5.0]]])  # the last one is empty
        patcher = CloudPatcher(cloud)
        got, ok = patcher.patches(centers, np.random.default_rng(3), chunk=64)
        want, ok_want = reference_patches(patcher, centers, np.random.default_rng(3))
        assert np.array_equal(ok, ok_want) and not ok[-1] and ok[:-1].sum() > 250
        np.testing.assert_array_equal(got, want)  # bit for bit

    def test_identical_with_a_cap_on_points(self):
        rng = np.random.default_rng(12)
        cloud = random_cloud(rng, 200_000, 0.5)  # ~10k points per cube
        centers = rng.uniform(-0.3, 0.3, (20, 3))
        patcher = CloudPatcher(cloud)
        got, _ = patcher.patches(centers, np.random.default_rng(4), max_points=2000)
        want, _ = reference_patches(patcher, centers, np.random.default_rng(4), max_points=2000)
        np.testing.assert_array_equal(got, want)

    def test_rotated_axes_match_the_loop(self):
        from lcd.geometry import random_rotations

        rng = np.random.default_rng(13)
        cloud = random_cloud(rng, 60_000, 1.0)
        centers = rng.uniform(-0.4, 0.4, (40, 3))
        axes = random_rotations(rng, 40, 90.0)
        patcher = CloudPatcher(cloud)
        got, ok = patcher.patches(centers, np.random.default_rng(5), axes=axes)
        want, ok_want = reference_patches(patcher, centers, np.random.default_rng(5), axes=axes)
        assert np.array_equal(ok, ok_want)
        np.testing.assert_allclose(got, want, atol=1e-6)  # the same points; a batched matmul may round differently

    def test_rotated_cube_membership(self):
        from lcd.geometry import random_rotations

        rng = np.random.default_rng(14)
        cloud = random_cloud(rng, 20_000)
        c = np.array([[0.05, -0.02, 0.1]])
        R = random_rotations(rng, 1, 60.0)[0]
        patches, ok = CloudPatcher(cloud).patches(c, rng, axes=R)
        local = (cloud[:, :3] - c) @ R / 0.15
        inside = cloud[(np.abs(local) <= 1.0).all(axis=1)]
        assert ok[0] and np.abs(patches[0, :, :3]).max() <= 1.0 + 1e-6
        back = patches[0, :, :3].astype(np.float64) * 0.15 @ R.T + c
        d = np.abs(back[:, None, :] - inside[None, :, :3]).max(axis=2).min(axis=1)
        assert d.max() < 1e-5  # every patch point is a cloud point inside the rotated cube


class TestCloudPatcher:
    def test_shape_dtype_range(self):
        rng = np.random.default_rng(0)
        patcher = CloudPatcher(random_cloud(rng, 50_000, 2.0))
        patches, valid = patcher.patches(rng.uniform(-0.5, 0.5, (10, 3)), rng)
        assert patches.shape == (10, 1024, 6) and patches.dtype == np.float32 and valid.dtype == bool
        assert valid.all()
        assert np.abs(patches[..., :3]).max() <= 1.0 and patches[..., 3:].min() >= 0 and patches[..., 3:].max() <= 1

    @pytest.mark.parametrize("n_cloud", [20_000, 200_000])  # about 540 and 5400 points per cube
    def test_cube_membership_brute_force(self, n_cloud):
        rng = np.random.default_rng(1)
        cloud = random_cloud(rng, n_cloud)
        centers = rng.uniform(-0.3, 0.3, (5, 3))
        patches, valid = CloudPatcher(cloud).patches(centers, rng)
        assert valid.all()
        for p, c in zip(patches, centers):
            inside = cloud[(np.abs(cloud[:, :3] - c) <= 0.15).all(axis=1)]
            want = np.concatenate([(inside[:, :3] - c) / 0.15, inside[:, 3:]], axis=1)
            got = rows(p)
            if len(inside) < 1024:  # every point, plus duplicates
                assert got == rows(want.astype(np.float32))
            else:  # a subset of distinct points
                assert len(got) == 1024 and got <= rows(want.astype(np.float32))

    def test_normalisation_inverts(self):
        rng = np.random.default_rng(2)
        cloud = random_cloud(rng, 30_000)
        center = np.array([0.1, -0.05, 0.2])
        patches, _ = CloudPatcher(cloud).patches(center[None], rng)
        world = patches[0, :, :3].astype(np.float64) * 0.15 + center
        dist, _ = CloudPatcher(cloud).tree.query(world)
        assert dist.max() < 1e-6

    def test_invalid_below_min_points(self):
        rng = np.random.default_rng(3)
        cloud = random_cloud(rng, 1000)
        patches, valid = CloudPatcher(cloud).patches(np.array([[0.0, 0, 0], [5.0, 5, 5]]), rng, min_points=10)
        assert valid.tolist() == [True, False] and not patches[1].any()
        _, valid = CloudPatcher(cloud).patches(np.zeros((1, 3)), rng, min_points=10_000)
        assert not valid[0]

    def test_deterministic_for_rng(self):
        cloud = random_cloud(np.random.default_rng(4), 40_000)
        centers = np.zeros((3, 3))
        a, _ = CloudPatcher(cloud).patches(centers, np.random.default_rng(7))
        b, _ = CloudPatcher(cloud).patches(centers, np.random.default_rng(7))
        assert np.array_equal(a, b)

    def test_exception(self):
        with pytest.raises(ValueError, match=r"cloud must have shape \(M, 6\)"):
            CloudPatcher(np.zeros((10, 3)))
        with pytest.raises(ValueError, match="divide by 255"):
            CloudPatcher(np.full((10, 6), 200.0))
        with pytest.raises(ValueError, match=r"centers must have shape \(K, 3\)"):
            CloudPatcher(random_cloud(np.random.default_rng(0), 10)).patches(np.zeros(3), np.random.default_rng(0))


class TestCloudFromFrame:
    def test_points_on_surfaces(self, synthetic_scene):
        frame = synthetic_scene.frame(3)
        cloud = cloud_from_frame(frame)
        h, w = frame.depth.shape
        assert cloud.shape == (h * w, 6) and cloud.dtype == np.float32
        np.testing.assert_allclose(cloud[:, 3:], frame.color.reshape(-1, 3) / 255.0, atol=1e-6)
        # every point lies at the depth the scene ray-casts along its own ray
        pts = cloud[::97, :3].astype(np.float64)
        z = transform(rigid_inverse(frame.pose), pts)[:, 2]
        np.testing.assert_allclose(synthetic_scene.first_hit_depth(3, pts), z, atol=1e-4)

    def test_stride(self, synthetic_scene):
        cloud = cloud_from_frame(synthetic_scene.frame(0), stride=4)
        assert cloud.shape == (60 * 80, 6)


class TestPointPatchesFromDepth:
    def lifted(self, frame, pixels):
        uv = np.array(pixels, np.float64)
        z = frame.depth[uv[:, 1].astype(int), uv[:, 0].astype(int)]
        return transform(frame.pose, backproject_pixels(uv, z, frame.intrinsics))

    def test_all_view_points_in_cube(self, synthetic_scene):
        frame = synthetic_scene.frame(5)
        centers = self.lifted(frame, [[160, 120], [100, 150], [220, 60]])
        # more slots than points: every point of the cube appears, so the set is comparable
        patches, valid = point_patches_from_depth(frame, centers, np.random.default_rng(0), num_points=20_000)
        assert valid.all()
        h, w = frame.depth.shape
        vv, uu = np.mgrid[:h, :w]
        world = transform(frame.pose, backproject_pixels(np.stack([uu.ravel(), vv.ravel()], 1), frame.depth.ravel(), frame.intrinsics))
        rgb = frame.color.reshape(-1, 3) / 255.0
        for p, c in zip(patches, centers):
            inside = (np.abs(world - c) <= 0.15).all(axis=1)
            want = np.concatenate([(world[inside] - c) / 0.15, rgb[inside]], axis=1).astype(np.float32)
            assert rows(p) == rows(want)

    def test_agrees_with_cloud_patcher(self, synthetic_scene):
        frame = synthetic_scene.frame(5)
        centers = self.lifted(frame, [[160, 120], [100, 150]])
        a, _ = point_patches_from_depth(frame, centers, np.random.default_rng(0), num_points=20_000)
        b, _ = CloudPatcher(cloud_from_frame(frame)).patches(centers, np.random.default_rng(0), num_points=20_000)
        for pa, pb in zip(a, b):
            na, nb = len(rows(pa, 4)), len(rows(pb, 4))
            assert abs(na - nb) <= 0.01 * na  # float32 cloud vs float64 lift: only boundary points may differ

    def test_shape_and_single(self, synthetic_scene):
        frame = synthetic_scene.frame(5)
        c = self.lifted(frame, [[160, 120]])[0]
        patch, ok = point_patch_from_depth(frame, c, np.random.default_rng(0))
        assert ok and patch.shape == (1024, 6) and patch.dtype == np.float32
        assert np.abs(patch[:, :3]).max() <= 1.0 and 0 <= patch[:, 3:].min() and patch[:, 3:].max() <= 1

    def test_footprint_leaving_image_is_invalid(self, synthetic_scene):
        frame = synthetic_scene.frame(5)
        c = self.lifted(frame, [[2, 120]])[0]
        patch, ok = point_patch_from_depth(frame, c, np.random.default_rng(0))
        assert not ok and not patch.any()
        _, ok = point_patch_from_depth(frame, c, np.random.default_rng(0), require_inside=False)
        assert ok  # the truncated patch, when asked for

    def test_exception(self, synthetic_scene):
        frame = synthetic_scene.frame(0)
        frame.pose = np.full((4, 4), np.nan)
        with pytest.raises(ValueError, match="non-finite pose"):
            point_patches_from_depth(frame, np.zeros((1, 3)), np.random.default_rng(0))
        with pytest.raises(ValueError, match=r"center_world must have shape \(3,\)"):
            point_patch_from_depth(synthetic_scene.frame(0), np.zeros(2), np.random.default_rng(0))


class TestImageBoxes:
    def test_box_geometry_straight_ahead(self):
        boxes, valid = image_boxes(np.array([[320.0, 240.0]]), (480, 640), np.array([1.5]), INTR)
        # near face at z = 1.35: half side 500 * 0.15 / 1.35 = 55.6 px
        assert valid[0] and boxes[0].tolist() == [264, 184, 376, 296]

    def test_centre_offset_bound(self):
        # The box of the 8 projected corners is not centred on the keypoint off-axis; the
        # offset is at most fx * r^2 (z + |x|) / (z (z^2 - r^2)) (perspective), plus rounding.
        rng = np.random.default_rng(0)
        uv = rng.uniform([150, 150], [490, 330], (200, 2))
        z = rng.uniform(0.8, 4.0, 200)
        boxes, valid = image_boxes(uv, (480, 640), z, INTR)
        assert valid.all()
        centre = (boxes[:, :2] + boxes[:, 2:]) / 2
        x = np.abs(uv - [320, 240]) * z[:, None] / 500
        bound = 500 * 0.15**2 * (z[:, None] + x) / (z[:, None] * (z[:, None] ** 2 - 0.15**2)) + 1.0
        assert (np.abs(centre - uv) <= bound).all()
        assert ((boxes[:, :2] <= uv) & (uv <= boxes[:, 2:])).all()

    def test_invalid_at_border_not_clamped(self):
        boxes, valid = image_boxes(np.array([[30.0, 240.0], [320.0, 470.0], [320.0, 240.0]]), (480, 640), np.array([1.5, 1.5, 1.5]), INTR)
        assert valid.tolist() == [False, False, True]
        assert boxes[0, 0] < 0 and boxes[1, 3] >= 480  # reported as they are, not clamped

    def test_behind_camera(self):
        _, valid = image_boxes(np.array([[320.0, 240.0]] * 2), (480, 640), np.array([0.1, np.nan]), INTR)
        assert not valid.any()  # the near face would be behind the camera / no depth

    def test_patch_size_px(self):
        boxes, valid = image_boxes(np.array([[100.0, 50.0], [10.0, 50.0]]), (480, 640), patch_size_px=32)
        assert valid.tolist() == [True, False]
        assert boxes[0].tolist() == [85, 35, 116, 66] and boxes[0, 2] - boxes[0, 0] + 1 == 32

    def test_exception(self):
        with pytest.raises(ValueError, match="intrinsics"):
            image_boxes(np.zeros((1, 2)), (480, 640), np.ones(1))
        with pytest.raises(ValueError, match="patch_size_px"):
            image_boxes(np.zeros((1, 2)), (480, 640))
        with pytest.raises(ValueError, match=r"depth must have shape \(2,\)"):
            image_boxes(np.zeros((2, 2)), (480, 640), np.ones(3), INTR)


class TestImagePatches:
    def test_shape_and_content(self):
        rng = np.random.default_rng(0)
        img = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        uv = np.array([[320.0, 240.0], [5.0, 5.0]])
        patches, valid = image_patches(img, uv, np.array([1.5, 1.5]), INTR)
        assert patches.shape == (2, 64, 64, 3) and patches.dtype == np.float32 and valid.tolist() == [True, False]
        assert not patches[1].any()
        want = cv2.resize(img[184:297, 264:377], (64, 64), interpolation=cv2.INTER_AREA) / 255.0
        np.testing.assert_allclose(patches[0], want, atol=1e-6)

    def test_enlarging_uses_linear(self):
        rng = np.random.default_rng(1)
        img = rng.integers(0, 256, (100, 100, 3), dtype=np.uint8)
        patches, valid = image_patches(img, np.array([[50.0, 50.0]]), patch_size_px=16)
        # 16 pixels centred on 50 cover the centres 42.5 ... 57.5: rounded, pixels 43 ... 58
        want = cv2.resize(img[43:59, 43:59], (64, 64), interpolation=cv2.INTER_LINEAR) / 255.0
        assert valid[0]
        np.testing.assert_allclose(patches[0], want, atol=1e-6)

    def test_out_size(self):
        img = np.zeros((100, 100, 3), np.uint8)
        patches, _ = image_patches(img, np.array([[50.0, 50.0]]), patch_size_px=20, out_size=32)
        assert patches.shape == (1, 32, 32, 3)

    def test_exception(self):
        with pytest.raises(ValueError, match="uint8"):
            image_patches(np.zeros((480, 640, 3), np.float32), np.zeros((1, 2)), patch_size_px=8)
        with pytest.raises(ValueError, match=r"color must have shape \(H, W, 3\)"):
            image_patches(np.zeros((480, 640), np.uint8), np.zeros((1, 2)), patch_size_px=8)
        with pytest.raises(ValueError, match="intrinsics say 640x480"):
            image_patches(np.zeros((100, 100, 3), np.uint8), np.zeros((1, 2)), np.ones(1), INTR)


class TestVoxelKeypoints:
    def test_one_centroid_per_voxel(self):
        rng = np.random.default_rng(0)
        centres = np.array([[0.05, 0.05, 0.05], [0.35, 0.05, 0.05], [0.05, 0.25, 0.15]])
        pts = np.repeat(centres, 50, axis=0) + rng.uniform(-0.03, 0.03, (150, 3))
        kp = voxel_keypoints(np.concatenate([pts, rng.uniform(0, 1, (150, 3))], 1), 0.1)
        assert kp.shape == (3, 3)
        want = np.stack([pts[k * 50 : (k + 1) * 50].mean(0) for k in range(3)])
        assert rows(kp, 9) == rows(want, 9)

    def test_empty_and_exception(self):
        assert voxel_keypoints(np.zeros((0, 3)), 0.1).shape == (0, 3)
        with pytest.raises(ValueError, match="voxel_size"):
            voxel_keypoints(np.zeros((5, 3)), 0.0)
        with pytest.raises(ValueError, match=r"\(M, 3\) or \(M, 6\)"):
            voxel_keypoints(np.zeros((5, 4)), 0.1)


class TestGridKeypoints:
    def test_layout(self):
        kp = grid_keypoints(100, 200, 20)
        # u in [10, 189], v in [10, 89]: a patch of side 2 * margin stays inside the image
        assert kp.shape == (9 * 4, 2)
        assert kp[0].tolist() == [10, 10] and kp[1].tolist() == [30, 10] and kp[-1].tolist() == [170, 70]

    def test_margin(self):
        kp = grid_keypoints(100, 200, 20, margin_px=32)
        assert kp[:, 0].min() == 32 and kp[:, 0].max() <= 200 - 32 and kp[:, 1].min() == 32

    def test_exception(self):
        with pytest.raises(ValueError, match="step_px"):
            grid_keypoints(10, 10, 0)


class TestFusedPointPatch:
    """3D patches fused over several frames (lcd.patches.fused_point_patch): the depth of every frame, thinned to one point per voxel."""

    def test_more_frames_fill_the_cube_and_thinning_bounds_density(self, synthetic_scene):
        from lcd.patches import fused_point_patch, point_patch_from_depth
        from lcd.scans import Frame

        s = synthetic_scene
        frames = [Frame(i, str(i), s.colors[i], s.depths[i], s.poses[i], s.intrinsics) for i in (6, 4, 8)]
        v, u = 120, 160
        q = transform(s.poses[6], backproject_pixels(np.array([[u, v]]), np.array([s.depths[6][v, u]]), s.intrinsics))[0]
        R = s.poses[6][:3, :3]
        one, ok1 = point_patch_from_depth(frames[0], q, np.random.default_rng(0), axes=R)
        fused, ok3 = fused_point_patch(frames, q, np.random.default_rng(0), axes=R, voxel=0.005)
        assert ok1 and ok3 and fused.shape == one.shape == (1024, 6)
        assert np.abs(fused[:, :3]).max() <= 1.0 + 1e-6  # inside the cube, in frame 6's axes
        thin, _ = fused_point_patch(frames, q, np.random.default_rng(0), axes=R, voxel=0.05)
        assert len(np.unique(thin[:, :3], axis=0)) < len(np.unique(fused[:, :3], axis=0))  # 5 cm voxels keep fewer points

    def test_the_first_frame_must_see_the_whole_cube(self, synthetic_scene):
        from lcd.patches import fused_point_patch
        from lcd.scans import Frame

        s = synthetic_scene
        f = Frame(0, "0", s.colors[0], s.depths[0], s.poses[0], s.intrinsics)
        v, u = 2, 2  # at the image corner the cube leaves the image
        q = transform(s.poses[0], backproject_pixels(np.array([[u, v]]), np.array([s.depths[0][v, u]]), s.intrinsics))[0]
        patch, ok = fused_point_patch([f], q, np.random.default_rng(0), axes=s.poses[0][:3, :3])
        assert not ok and not patch.any()

    def test_the_builder_fuses_neighbours(self, synthetic_scan):
        from lcd.pairs import BuildConf, sample_pairs

        conf = BuildConf(pairing="same-frame", axes="camera", fuse_frames=2, fuse_stride=2)
        a = sample_pairs([synthetic_scan], 8, seed=0, conf=conf, workers=1)
        b = sample_pairs([synthetic_scan], 8, seed=0, conf=conf, workers=1)
        np.testing.assert_array_equal(a["points"], b["points"])  # deterministic for a seed
        plain = sample_pairs([synthetic_scan], 8, seed=0, conf=BuildConf(pairing="same-frame", axes="camera"), workers=1)
        np.testing.assert_array_equal(a["images"], plain["images"])  # the 2D side is unchanged
        assert not np.array_equal(a["points"], plain["points"])
        with pytest.raises(ValueError, match="fuse_frames"):
            sample_pairs([synthetic_scan], 1, conf=BuildConf(fuse_frames=-1), workers=1)

    def test_cross_view_fusion_leaves_out_the_query_view(self, synthetic_scan):
        """A cross-view pair's fused 3D patch holds no depth from within min_distance of the 2D patch's camera
        (a map does not hold the photo being localized); same-frame fusion keeps every neighbour."""
        from lcd.pairs import BuildConf, Sampler

        conf = BuildConf(pairing="cross-view", axes="camera", fuse_frames=3, fuse_stride=1, min_distance=0.05)
        sampler = Sampler([str(synthetic_scan)], None, conf)
        poses = sampler.scans[0].poses
        n = len(poses)
        checked = 0
        for i in range(n):
            for j in range(n):
                if np.linalg.norm(poses[i, :3, 3] - poses[j, :3, 3]) < conf.min_distance:
                    continue
                fused = sampler._neighbours(0, i, j)
                assert j not in fused
                assert all(np.linalg.norm(poses[f, :3, 3] - poses[j, :3, 3]) >= conf.min_distance for f in fused)
                checked += 1
        assert checked
        same = Sampler([str(synthetic_scan)], None, BuildConf(pairing="same-frame", axes="camera", fuse_frames=3, fuse_stride=1))
        assert same._neighbours(0, 3, 3) == [m for k in (1, 2, 3) for m in (3 - k, 3 + k) if 0 <= m < n]
