"""Tests for lcd.registration: fragments, FPFH, Kabsch / RANSAC and the 3DMatch criteria."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from lcd.geometry import backproject, transform
from lcd.registration import (
    Fragment,
    RegistrationError,
    estimate_normals,
    fpfh_features,
    fragment_runs,
    inlier_ratio,
    kabsch,
    make_fragments,
    overlap_mask,
    overlap_ratio,
    pair_features,
    ransac,
    registration_rmse,
    relative_pose,
    rotation_error_deg,
    select_keypoints,
    voxel_downsample,
)
from lcd.scans import open_scan


def rigid(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def wavy_surface(rng, n: int = 1500) -> np.ndarray:
    """(n, 3) random samples of a smooth curved sheet 1 m in front of the origin."""
    xy = rng.uniform(0, 1, (n, 2))
    return np.c_[xy, 1.0 + 0.15 * np.sin(4 * xy[:, 0]) * np.cos(3 * xy[:, 1])]


@pytest.fixture(scope="module")
def scan(synthetic_scan):
    return open_scan(synthetic_scan)


@pytest.fixture(scope="module")
def fragments(scan):
    # frames 0-9 of the sweep: two fragments of 5 frames, every 2nd fused
    return make_fragments(scan, slice(0, 10), fragment_frames=5, frame_stride=2, depth_stride=2)


class TestVoxelDownsample:
    def test_means_per_voxel(self):
        cloud = np.array([[0.01, 0.01, 0.01, 0.0], [0.03, 0.03, 0.03, 1.0], [0.11, 0.0, 0.0, 0.5]])
        out = voxel_downsample(cloud, 0.05)
        np.testing.assert_allclose(out, [[0.02, 0.02, 0.02, 0.5], [0.11, 0.0, 0.0, 0.5]])

    def test_exception(self):
        with pytest.raises(RegistrationError, match=r"\(M, C >= 3\)"):
            voxel_downsample(np.zeros((4, 2)), 0.05)
        with pytest.raises(RegistrationError, match="voxel must be > 0"):
            voxel_downsample(np.zeros((4, 3)), 0.0)


class TestFragmentRuns:
    def test_runs_of_consecutive_frames(self):
        runs = fragment_runs(600, None, 50, 5)
        assert len(runs) == 12 and runs[0] == list(range(0, 50, 5)) and runs[-1] == list(range(550, 600, 5))

    def test_range_and_trailing_run_dropped(self):
        assert fragment_runs(20, slice(3, 15), 5) == [[3, 4, 5, 6, 7], [8, 9, 10, 11, 12]]

    def test_exception(self):
        with pytest.raises(RegistrationError, match="fragment_frames >= 1"):
            fragment_runs(10, None, 0)


class TestMakeFragments:
    def test_local_frame_is_first_camera(self, scan, fragments):
        assert [f.frames for f in fragments] == [[0, 2, 4], [5, 7, 9]]
        f = fragments[0]
        assert f.cloud.shape[1] == 6 and f.cloud.dtype == np.float32 and f.points.shape[1] == 3
        assert f.cloud[:, 3:].min() >= 0 and f.cloud[:, 3:].max() <= 1
        np.testing.assert_allclose(f.pose, scan.poses[0])
        # frame 0 back-projected in its own camera axes lies on the fragment's (local) cloud
        cam = backproject(scan.depth(0), scan.intrinsics)[::7, ::7].reshape(-1, 3)
        d, _ = cKDTree(f.cloud[:, :3]).query(cam[cam[:, 2] <= 4.0])
        assert np.percentile(d, 95) < 0.02

    def test_ground_truth_aligns_fragments(self, fragments):
        a, b = fragments
        T = relative_pose(a, b)
        assert rotation_error_deg(T[:3, :3], np.eye(3)) > 5  # the fragments really are in different frames
        assert overlap_ratio(a.points, b.points, T) > 0.6
        assert overlap_ratio(a.points, b.points, np.eye(4)) < 0.3


class TestSelectKeypoints:
    def test_subset_deterministic(self, fragments):
        f = fragments[0]
        k1 = select_keypoints(f, 100, np.random.default_rng(3))
        k2 = select_keypoints(f, 100, np.random.default_rng(3))
        assert len(k1) == 100 and (np.diff(k1) > 0).all() and k1.max() < len(f.points)
        np.testing.assert_array_equal(k1, k2)

    def test_sparse_points_excluded(self):
        cloud = np.zeros((40, 6), np.float32)
        cloud[:, :3] = np.random.default_rng(0).uniform(-0.05, 0.05, (40, 3))
        cloud[-1, :3] = [5.0, 5.0, 5.0]  # a lone point: its patch would hold 1 point
        f = Fragment(0, [0], np.eye(4), cloud, np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 5.0]]))
        np.testing.assert_array_equal(select_keypoints(f, 10, np.random.default_rng(0)), [0])


class TestEstimateNormals:
    def test_plane_faces_viewpoint(self):
        rng = np.random.default_rng(0)
        plane = np.c_[rng.uniform(-1, 1, (500, 2)), np.full(500, 2.0)]
        n = estimate_normals(plane, radius=0.3)
        np.testing.assert_allclose(n, np.tile([0.0, 0.0, -1.0], (500, 1)), atol=1e-9)
        n_up = estimate_normals(plane, radius=0.3, viewpoint=np.array([0.0, 0.0, 5.0]))
        np.testing.assert_allclose(n_up[:, 2], 1.0, atol=1e-9)


class TestPairFeatures:
    def test_coplanar_pair_and_degenerate(self):
        p1, p2 = np.array([[0.0, 0.0, 0.0]]), np.array([[0.1, 0.0, 0.0]])
        n = np.array([[0.0, 0.0, 1.0]])
        np.testing.assert_allclose(pair_features(p1, n, p2, n), [[0.0, 0.0, 0.0, 0.1]], atol=1e-12)
        np.testing.assert_array_equal(pair_features(p1, n, p1, n), [[0.0, 0.0, 0.0, 0.0]])

    def test_symmetric(self):
        rng = np.random.default_rng(1)
        p1, p2 = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
        n1, n2 = (v / np.linalg.norm(v, axis=1, keepdims=True) for v in (rng.normal(size=(50, 3)), rng.normal(size=(50, 3))))
        np.testing.assert_allclose(pair_features(p1, n1, p2, n2), pair_features(p2, n2, p1, n1), atol=1e-12)


class TestFpfhFeatures:
    def test_rotation_invariance(self):
        P = wavy_surface(np.random.default_rng(0))
        T = rigid([0.3, -0.5, 0.8], [0.5, -1.0, 2.0])
        f = fpfh_features(P)
        f_moved = fpfh_features(transform(T, P), viewpoint=T[:3, 3])  # the sensor moves with the cloud
        assert f.shape == (1500, 33) and f.dtype == np.float32
        np.testing.assert_allclose(f_moved, f, atol=1e-3)

    def test_histogram_blocks(self):
        f = fpfh_features(wavy_surface(np.random.default_rng(1)))
        # SPFH blocks sum to 100 and the rescaled neighbour sum adds 100 more
        np.testing.assert_allclose(f.reshape(-1, 3, 11).sum(2), 200.0, rtol=1e-5)
        assert len(np.unique(f.round(2), axis=0)) > 0.9 * len(f)  # curved surface: distinct descriptors

    def test_isolated_point_is_zero(self):
        P = np.vstack([wavy_surface(np.random.default_rng(2), 300), [[10.0, 10.0, 10.0]]])
        assert not fpfh_features(P)[-1].any()


class TestKabsch:
    def test_recovers_transform(self):
        rng = np.random.default_rng(0)
        T = rigid([0.2, 1.0, -0.4], [1.0, 2.0, -3.0])
        src = rng.normal(size=(20, 3))
        np.testing.assert_allclose(kabsch(src, transform(T, src)), T, atol=1e-10)

    def test_planar_points_give_a_rotation(self):
        rng = np.random.default_rng(1)
        T = rigid([0.0, 0.0, 2.5], [0.1, 0.0, 0.0])
        src = np.c_[rng.normal(size=(10, 2)), np.zeros(10)]
        est = kabsch(src, transform(T, src))
        assert np.linalg.det(est[:3, :3]) == pytest.approx(1.0)
        np.testing.assert_allclose(est, T, atol=1e-10)

    def test_weights_ignore_zero_weight_outlier(self):
        rng = np.random.default_rng(2)
        T = rigid([0.5, 0.0, 0.0], [0.0, 1.0, 0.0])
        src = rng.normal(size=(10, 3))
        dst = transform(T, src)
        dst[0] += 5.0
        w = np.ones(10)
        w[0] = 0.0
        np.testing.assert_allclose(kabsch(src, dst, w), T, atol=1e-10)

    def test_exception(self):
        with pytest.raises(RegistrationError, match="at least 3"):
            kabsch(np.zeros((2, 3)), np.zeros((2, 3)))
        with pytest.raises(RegistrationError, match="same shape"):
            kabsch(np.zeros((4, 3)), np.zeros((5, 3)))


class TestRansac:
    @pytest.fixture(scope="class")
    def problem(self):
        rng = np.random.default_rng(0)
        T = rigid([0.3, -0.5, 0.8], [0.5, -1.0, 2.0])
        src = rng.uniform(-1, 1, (400, 3))
        dst = transform(T, src) + rng.normal(0, 0.005, (400, 3))
        outlier = rng.random(400) < 0.8
        dst[outlier] = rng.uniform(-3, 3, (int(outlier.sum()), 3))
        return src, dst, T, ~outlier

    def test_recovers_transform_with_outliers(self, problem):
        src, dst, T, inlier = problem
        r = ransac(src, dst, threshold=0.05, seed=0)
        assert r.success and r.transform[:3, :3] @ r.transform[:3, :3].T == pytest.approx(np.eye(3))
        assert rotation_error_deg(r.transform[:3, :3], T[:3, :3]) < 0.5
        assert np.linalg.norm(r.transform[:3, 3] - T[:3, 3]) < 0.01
        np.testing.assert_array_equal(r.inliers, inlier)
        assert r.iterations < 100_000  # the confidence criterion stopped it early

    def test_no_inlier_at_all(self, problem):
        """A best hypothesis without a single inlier (noise above the threshold) runs the budget out, no overflow."""
        src, dst, _, _ = problem
        r = ransac(src, dst + 1.0, threshold=1e-12, max_iterations=3000, seed=0)
        assert not r.success and r.iterations == 3000

    def test_deterministic_for_seed(self, problem):
        src, dst, _, _ = problem
        a, b = ransac(src, dst, 0.05, seed=7), ransac(src, dst, 0.05, seed=7)
        np.testing.assert_array_equal(a.transform, b.transform)
        assert a.iterations == b.iterations

    def test_too_few_correspondences(self):
        r = ransac(np.zeros((2, 3)), np.ones((2, 3)))
        assert not r.success and r.iterations == 0
        np.testing.assert_array_equal(r.transform, np.eye(4))

    def test_exception(self):
        with pytest.raises(RegistrationError, match="threshold > 0"):
            ransac(np.zeros((5, 3)), np.zeros((5, 3)), threshold=0.0)


class TestOverlapRatio:
    def test_full_none_and_partial(self):
        rng = np.random.default_rng(0)
        a = rng.uniform(0, 1, (2000, 3))
        T = rigid([0.1, 0.2, 0.3], [1.0, 0.0, 0.0])
        assert overlap_ratio(a, transform(T, a), T, 0.01) == 1.0
        assert overlap_ratio(a, a + 10.0, np.eye(4), 0.05) == 0.0
        half = a[a[:, 0] < 0.5]
        # every point of the half lies on the whole cloud: the larger direction counts
        assert overlap_ratio(half, a, np.eye(4), 0.01) == 1.0
        assert overlap_mask(a, half, np.eye(4), 1e-9).mean() == pytest.approx(len(half) / len(a))


class TestRegistrationRmse:
    def test_ground_truth_estimate_is_registered(self, fragments):
        a, b = fragments
        T = relative_pose(a, b)
        gt_points = a.points[overlap_mask(a.points, b.points, T)]
        assert registration_rmse(gt_points, T, T) == 0.0 < 0.2
        off = T.copy()
        off[:3, 3] += [0.3, 0.0, 0.0]
        assert registration_rmse(gt_points, off, T) == pytest.approx(0.3)

    def test_exception(self):
        with pytest.raises(RegistrationError, match=r"\(4, 4\)"):
            registration_rmse(np.zeros((3, 3)), np.eye(3), np.eye(4))


class TestInlierRatio:
    def test_perfect_and_random_matches(self, fragments):
        a, b = fragments
        T = relative_pose(a, b)
        ka = a.points[select_keypoints(a, 300, np.random.default_rng(0))]
        kb = b.points[select_keypoints(b, 300, np.random.default_rng(1))]
        # the perfect descriptor of a keypoint is its ground-truth position: NN matches are geometric NN
        d, j = cKDTree(kb).query(transform(T, ka))
        near = d < 0.1
        perfect = np.c_[np.arange(len(ka)), j]
        assert inlier_ratio(ka, kb, perfect[near], T) == 1.0
        assert inlier_ratio(ka, kb, perfect, T) == pytest.approx(near.mean()) and near.mean() > 0.05
        # random matches: near chance, the mean fraction of target keypoints within tau1 of a moved source keypoint
        chance = np.mean([len(x) for x in cKDTree(kb).query_ball_point(transform(T, ka), 0.1)]) / len(kb)
        rng = np.random.default_rng(2)
        ratios = [inlier_ratio(ka, kb, np.c_[np.arange(len(ka)), rng.integers(0, len(kb), len(ka))], T) for _ in range(20)]
        assert abs(np.mean(ratios) - chance) < 0.01 and max(ratios) < 0.05

    def test_exception(self):
        with pytest.raises(RegistrationError, match="outside the keypoints"):
            inlier_ratio(np.zeros((2, 3)), np.zeros((2, 3)), np.array([[0, 5]]), np.eye(4))
