"""Tests for lcd.icp: colored and point-to-plane ICP, normals and intensity gradients."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from lcd.geometry import rigid_inverse, transform
from lcd.icp import icp, normals_and_gradients, prepare_target, prepare_targets
from lcd.localize import pose_error
from lcd.patches import cloud_from_frame


def rigid(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def textured_plane(rng, n: int = 20000, size: float = 1.0) -> np.ndarray:
    """(n, 6) samples of the plane z = 1 with a checker-and-stripe texture: no geometry to slide against."""
    xy = rng.uniform(0, size, (n, 2))
    v = 0.5 + 0.25 * np.sin(2 * np.pi * xy[:, 0] / 0.11) + 0.2 * np.cos(2 * np.pi * xy[:, 1] / 0.07)
    return np.c_[xy, np.ones(n), np.repeat(np.clip(v, 0, 1)[:, None], 3, axis=1)]


@pytest.fixture(scope="module")
def world(scene):
    """Frame 0's world cloud and frame 1's camera-axes cloud with its true camera-to-world pose."""
    target = np.concatenate([cloud_from_frame(scene.frame(i), stride=1) for i in (0, 2)]).astype(np.float64)
    source = cloud_from_frame(scene.frame(1), stride=1).astype(np.float64)
    source[:, :3] = transform(rigid_inverse(scene.poses[1]), source[:, :3])
    return target, source, scene.poses[1]


class TestGradients:
    def test_plane_ramp(self):
        """An intensity ramp I = 0.5 + 0.3 x on a plane: the gradient is (0.3, 0, 0), the normal +-z."""
        rng = np.random.default_rng(0)
        p = np.c_[rng.uniform(0, 1, (4000, 2)), np.full(4000, 2.0)]
        intensity = 0.5 + 0.3 * p[:, 0]
        n, g = normals_and_gradients(p, intensity, cKDTree(p), 0.06, 30)
        inner = np.all((p[:, :2] > 0.1) & (p[:, :2] < 0.9), axis=1)
        assert np.allclose(np.abs(n[inner, 2]), 1.0, atol=1e-6)
        assert np.allclose(g[inner], [0.3, 0.0, 0.0], atol=1e-3)

    def test_few_neighbours(self):
        p = np.array([[0.0, 0, 0], [1.0, 0, 0]])
        n, g = normals_and_gradients(p, np.zeros(2), cKDTree(p), 0.1, 30)
        assert np.array_equal(n, [[0, 0, 1], [0, 0, 1]]) and not g.any()


class TestICP:
    @pytest.mark.parametrize("lam", [0.968, 1.0])
    def test_recovers_a_perturbed_pose(self, world, lam):
        target, source, T_true = world
        init = rigid([0.03, -0.05, 0.04], [0.04, -0.03, 0.05]) @ T_true
        targets = prepare_targets(target)
        r = icp(source, targets, init, {"lambda_geometric": lam})
        rot, trans = pose_error(r.transform, T_true)
        assert rot < 0.5 and trans < 0.01, (rot, trans)
        at_truth = icp(source, targets, T_true, {"iterations": 0})  # no step: the scores of the true pose
        assert at_truth.iterations == 0 and r.iterations > 0
        assert r.fitness >= at_truth.fitness - 0.02 and r.inlier_rmse <= at_truth.inlier_rmse + 0.001, (r, at_truth)

    def test_colour_pins_what_geometry_cannot(self):
        """A 3 cm slide along a textured plane: point-to-plane leaves it, colored ICP (Park et al.) undoes it."""
        rng = np.random.default_rng(1)
        target = textured_plane(rng)
        source = target[rng.choice(len(target), 8000, replace=False)].copy()
        slide = rigid([0, 0, 0], [0.03, 0.02, 0.0])
        source[:, :3] = transform(slide, source[:, :3])
        targets = prepare_targets(target, scales=(0.02, 0.01))
        errs = {}
        for lam in (1.0, 0.968):
            r = icp(source, targets, np.eye(4), {"lambda_geometric": lam, "iterations": (40, 30)})
            errs[lam] = np.linalg.norm((r.transform @ slide)[:3, 3])  # the residual slide
        assert errs[1.0] > 0.02 and errs[0.968] < 0.004, errs

    def test_far_away_has_no_fitness(self, world):
        target, source, T_true = world
        r = icp(source, prepare_targets(target), rigid([0, 0, 0], [5.0, 0, 0]) @ T_true)
        assert r.fitness == 0.0 and r.correspondences == 0 and r.inlier_rmse == np.inf

    def test_bounded_source(self, world):
        target, source, T_true = world
        r = icp(source, [prepare_target(target, 0.01)], T_true, {"max_source": 500, "iterations": 3})
        assert r.correspondences <= 500

    def test_bad_input(self, world):
        target, source, _ = world
        with pytest.raises(ValueError, match="at least one"):
            icp(source, [])
        with pytest.raises(ValueError, match=r"\(M, 6\)"):
            icp(source[:, :3], [prepare_target(target, 0.02)])
        with pytest.raises(ValueError, match="one count per scale"):
            icp(source, prepare_targets(target), conf={"iterations": (1, 2)})
