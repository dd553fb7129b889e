"""Tests for lcd.localize: SIFT keypoints, 2D-3D matching, PnP + RANSAC, pose errors."""

from __future__ import annotations

import numpy as np
import pytest

from lcd.geometry import Intrinsics, project, rigid_inverse, transform
from lcd.localize import MatchedPose, PoseEstimate, detect_keypoints, estimate_pose, localize, match_2d3d, pose_error
from lcd.synthetic import _look_at

INTR = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)


def rotation_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def correspondences():
    """A camera looking into a cloud of 200 world points; the first 60 of the 200 pixels (30%) are random outliers."""
    rng = np.random.default_rng(0)
    T_wc = _look_at(np.array([0.3, -1.0, 1.2]), np.array([0.0, 1.5, 0.8]))
    cam = np.stack([rng.uniform(-1, 1, 200), rng.uniform(-0.8, 0.8, 200), rng.uniform(1.5, 4.0, 200)], axis=1)
    xyz = transform(T_wc, cam)
    uv, _ = project(cam, INTR)
    uv += rng.normal(0, 0.3, uv.shape)
    outlier = np.zeros(200, bool)
    outlier[:60] = True
    uv[outlier] = rng.uniform([0, 0], [320, 240], (60, 2))
    return T_wc, uv, xyz, outlier


class TestDetectKeypoints:
    def test_count_margin_and_uniqueness(self, synthetic_scene):
        img = synthetic_scene.colors[3]
        uv = detect_keypoints(img, max_keypoints=200, margin_px=20)
        assert uv.dtype == np.float32 and uv.shape == (200, 2)
        r = np.floor(uv + 0.5)
        assert r[:, 0].min() >= 20 and r[:, 0].max() < 320 - 20 and r[:, 1].min() >= 20 and r[:, 1].max() < 240 - 20
        assert len(np.unique(np.round(uv, 2), axis=0)) == len(uv)

    def test_strongest_first(self, synthetic_scene):
        img = synthetic_scene.colors[3]
        few, many = detect_keypoints(img, max_keypoints=50), detect_keypoints(img, max_keypoints=400)
        np.testing.assert_array_equal(few, many[:50])

    def test_blank_image_has_none(self):
        assert detect_keypoints(np.full((64, 64, 3), 128, np.uint8)).shape == (0, 2)

    def test_exception(self):
        with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
            detect_keypoints(np.zeros((10, 10), np.uint8))
        with pytest.raises(ValueError, match="uint8"):
            detect_keypoints(np.zeros((10, 10, 3), np.float32))


class TestMatch2d3d:
    def test_permutation_is_recovered(self):
        rng = np.random.default_rng(0)
        d3 = rng.normal(size=(50, 16)).astype(np.float32)
        perm = rng.permutation(50)[:30]
        m = match_2d3d(d3[perm] + 0.01 * rng.normal(size=(30, 16)), d3)
        assert m.dtype == np.int64 and m.shape == (30, 2)
        np.testing.assert_array_equal(m[:, 1], perm[m[:, 0]])

    def test_exception(self):
        with pytest.raises(ValueError, match="same descriptor size"):
            match_2d3d(np.zeros((3, 4)), np.zeros((3, 5)))


class TestEstimatePose:
    def test_recovers_pose_with_outliers(self, correspondences):
        T_wc, uv, xyz, outlier = correspondences
        est = estimate_pose(uv, xyz, INTR)
        assert isinstance(est, PoseEstimate) and est.success and est.reason == "ok"
        rot, trans = pose_error(est.T_wc, T_wc)
        assert rot < 0.1 and trans < 0.005
        np.testing.assert_array_equal(est.inliers, ~outlier)
        assert est.num_inliers == 140

    @pytest.mark.parametrize("solver", ["ap3p", "epnp", "sqpnp"])
    def test_other_solvers(self, correspondences, solver):
        T_wc, uv, xyz, _ = correspondences
        est = estimate_pose(uv, xyz, INTR, solver=solver)
        assert est.success and pose_error(est.T_wc, T_wc)[1] < 0.005

    def test_deterministic_for_a_seed(self, correspondences):
        _, uv, xyz, _ = correspondences
        a, b = estimate_pose(uv, xyz, INTR, seed=3, refine=False), estimate_pose(uv, xyz, INTR, seed=3, refine=False)
        np.testing.assert_array_equal(a.T_wc, b.T_wc)

    def test_too_few_matches_fail(self, correspondences):
        _, uv, xyz, outlier = correspondences
        est = estimate_pose(uv[~outlier][:8], xyz[~outlier][:8], INTR)
        assert not est.success and est.T_wc is None and "too few matches" in est.reason
        assert est.inliers.shape == (8,) and not est.inliers.any() and est.num_inliers == 0
        empty = estimate_pose(np.zeros((0, 2)), np.zeros((0, 3)), INTR)
        assert not empty.success

    def test_pure_outliers_fail(self):
        rng = np.random.default_rng(1)
        uv = rng.uniform([0, 0], [320, 240], (100, 2))
        xyz = rng.uniform(-2, 2, (100, 3)) + [0, 0, 5]
        est = estimate_pose(uv, xyz, INTR, min_inliers=30)
        assert not est.success and est.T_wc is None

    def test_exception(self, correspondences):
        _, uv, xyz, _ = correspondences
        with pytest.raises(ValueError, match=r"uv must have shape \(N, 2\)"):
            estimate_pose(xyz, xyz, INTR)
        with pytest.raises(ValueError, match="same number of rows"):
            estimate_pose(uv[:10], xyz[:11], INTR)
        with pytest.raises(ValueError, match="NaN"):
            estimate_pose(np.full((20, 2), np.nan), xyz[:20], INTR)
        with pytest.raises(ValueError, match="solver"):
            estimate_pose(uv, xyz, INTR, solver="dlt")
        with pytest.raises(ValueError, match="reprojection_px"):
            estimate_pose(uv, xyz, INTR, reprojection_px=0)


class TestLocalize:
    def test_descriptor_matches_give_the_pose(self, correspondences):
        T_wc, uv, xyz, outlier = correspondences
        rng = np.random.default_rng(2)
        # map: the 140 true points plus 100 distractors; descriptors: random codes, queries carry their point's code
        inl = np.flatnonzero(~outlier)
        map_xyz = np.concatenate([xyz[inl], rng.uniform(-1, 1, (100, 3)) + [0, 1.5, 1]])
        desc3d = rng.normal(size=(240, 32))
        desc2d = desc3d[:140] + 0.01 * rng.normal(size=(140, 32))
        loc = localize(desc2d, uv[inl], desc3d, map_xyz, INTR)
        assert isinstance(loc, MatchedPose) and loc.success
        assert loc.matches.shape == (140, 2) and (loc.matches[:, 0] == loc.matches[:, 1]).all()
        assert loc.inliers.shape == (140,) and pose_error(loc.T_wc, T_wc)[1] < 0.005

    def test_exception(self):
        with pytest.raises(ValueError, match=r"desc2d must have shape \(3, D\)"):
            localize(np.zeros((4, 8)), np.zeros((3, 2)), np.zeros((5, 8)), np.zeros((5, 3)), INTR)
        with pytest.raises(ValueError, match=r"desc3d must have shape \(5, D\)"):
            localize(np.zeros((3, 8)), np.zeros((3, 2)), np.zeros((4, 8)), np.zeros((5, 3)), INTR)


class TestPoseError:
    def test_known_offsets(self):
        T = _look_at(np.array([1.0, 0.0, 1.0]), np.array([0.0, 2.0, 1.0]))
        assert pose_error(T, T) == pytest.approx((0.0, 0.0), abs=1e-6)
        S = T.copy()
        S[:3, :3] = rotation_z(30.0) @ T[:3, :3]
        S[:3, 3] += [0.3, 0.4, 0.0]
        rot, trans = pose_error(S, T)
        assert rot == pytest.approx(30.0) and trans == pytest.approx(0.5)
        assert pose_error(rigid_inverse(rigid_inverse(S)), T) == pytest.approx((rot, trans))

    def test_exception(self):
        with pytest.raises(ValueError, match=r"\(4, 4\)"):
            pose_error(np.eye(3), np.eye(4))
