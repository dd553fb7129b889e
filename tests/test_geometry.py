import numpy as np
import pytest

from lcd.geometry import (
    Intrinsics,
    backproject,
    backproject_pixels,
    in_image,
    matrix_to_quaternion,
    project,
    quaternion_to_matrix,
    rigid_inverse,
    transform,
)

INTR = Intrinsics(500.0, 480.0, 319.5, 239.5, 640, 480)


def random_pose(rng) -> np.ndarray:
    q = rng.normal(size=4)
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(q)
    T[:3, 3] = rng.normal(size=3)
    return T


class TestIntrinsics:
    def test_matrix(self):
        assert np.array_equal(INTR.K, [[500, 0, 319.5], [0, 480, 239.5], [0, 0, 1]])

    def test_from_matrix_roundtrip(self):
        assert Intrinsics.from_matrix(INTR.K, 640, 480) == INTR

    def test_exception(self):
        with pytest.raises(ValueError, match="shape"):
            Intrinsics.from_matrix(np.eye(4), 640, 480)
        with pytest.raises(ValueError, match="fx"):
            Intrinsics(0.0, 1.0, 0.0, 0.0, 10, 10)
        K = INTR.K.copy()
        K[0, 1] = 3.0
        with pytest.raises(ValueError, match="fx, 0, cx"):
            Intrinsics.from_matrix(K, 640, 480)


class TestBackproject:
    def test_pixel_centre_convention(self):
        depth = np.zeros((480, 640), np.float32)
        depth[239, 319] = 2.0
        pts = backproject(depth, INTR)
        assert pts.shape == (480, 640, 3) and pts.dtype == np.float32
        # pixel (319, 239) sits half a pixel left of and above the principal point (319.5, 239.5)
        np.testing.assert_allclose(pts[239, 319], [-0.5 * 2 / 500, -0.5 * 2 / 480, 2.0], rtol=1e-6)
        assert not pts[0, 0].any()

    def test_agrees_with_pixels(self):
        rng = np.random.default_rng(0)
        depth = rng.uniform(0.5, 4, (480, 640)).astype(np.float32)
        v, u = rng.integers(0, 480, 50), rng.integers(0, 640, 50)
        ref = backproject_pixels(np.stack([u, v], 1), depth[v, u], INTR)
        np.testing.assert_allclose(backproject(depth, INTR)[v, u], ref, rtol=1e-5, atol=1e-6)

    def test_exception(self):
        with pytest.raises(ValueError, match=r"\(480, 640\)"):
            backproject(np.zeros((10, 10)), INTR)


class TestProject:
    def test_inverse_of_backproject(self):
        rng = np.random.default_rng(1)
        uv = rng.uniform(0, 640, (100, 2))
        z = rng.uniform(0.3, 5, 100)
        uv2, z2 = project(backproject_pixels(uv, z, INTR), INTR)
        np.testing.assert_allclose(uv2, uv, atol=1e-9)
        np.testing.assert_allclose(z2, z)

    def test_behind_camera_is_nan(self):
        uv, z = project(np.array([[0.1, 0.2, -1.0], [0.0, 0.0, 0.0]]), INTR)
        assert np.isnan(uv).all() and not in_image(uv, 640, 480).any()

    def test_exception(self):
        with pytest.raises(ValueError, match=r"\(N, 3\)"):
            project(np.zeros((4, 2)), INTR)


class TestTransform:
    def test_rigid_inverse(self):
        rng = np.random.default_rng(2)
        T = random_pose(rng)
        p = rng.normal(size=(20, 3))
        np.testing.assert_allclose(transform(rigid_inverse(T), transform(T, p)), p, atol=1e-12)
        np.testing.assert_allclose(rigid_inverse(T) @ T, np.eye(4), atol=1e-12)

    def test_exception(self):
        with pytest.raises(ValueError, match=r"\(4, 4\)"):
            transform(np.eye(3), np.zeros((1, 3)))


class TestInImage:
    def test_nearest_pixel_rule(self):
        uv = np.array([[-0.49, 0.0], [-0.51, 0.0], [639.49, 479.49], [639.5, 0.0]])
        assert in_image(uv, 640, 480).tolist() == [True, False, True, False]


class TestQuaternion:
    def test_roundtrip(self):
        rng = np.random.default_rng(3)
        for _ in range(50):
            R = random_pose(rng)[:3, :3]
            np.testing.assert_allclose(quaternion_to_matrix(matrix_to_quaternion(R)), R, atol=1e-12)

    def test_known_rotation(self):
        # 90 degrees about z: x -> y
        q = np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
        np.testing.assert_allclose(quaternion_to_matrix(q) @ [1, 0, 0], [0, 1, 0], atol=1e-12)

    def test_exception(self):
        with pytest.raises(ValueError, match="non-zero"):
            quaternion_to_matrix(np.zeros(4))
