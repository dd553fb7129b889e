import numpy as np
import pytest

from lcd.geometry import backproject_pixels, project, rigid_inverse, transform
from lcd.synthetic import make_scene, write_scene


class TestMakeScene:
    def test_shapes(self, synthetic_scene):
        s = synthetic_scene
        assert s.colors.shape == (20, 240, 320, 3) and s.colors.dtype == np.uint8
        assert s.depths.shape == (20, 240, 320) and s.depths.dtype == np.float32
        assert s.poses.shape == (20, 4, 4) and (s.depths > 0).all()
        np.testing.assert_allclose(s.poses[:, :3, :3] @ s.poses[:, :3, :3].transpose(0, 2, 1), np.broadcast_to(np.eye(3), (20, 3, 3)), atol=1e-12)

    def test_deterministic(self, synthetic_scene):
        again = make_scene(seed=0, width=80, height=60, num_frames=3)
        same = make_scene(seed=0, width=80, height=60, num_frames=3)
        other = make_scene(seed=1, width=80, height=60, num_frames=3)
        assert np.array_equal(again.colors, same.colors) and np.array_equal(again.depths, same.depths)
        assert not np.array_equal(again.colors, other.colors)
        np.testing.assert_array_equal(again.depths, other.depths)  # the seed changes textures, not geometry

    def test_depth_is_geometric(self, synthetic_scene):
        # the centre ray of every camera ends on a room surface or a box at the rendered depth
        s = synthetic_scene
        for i in range(0, 20, 5):
            h, w = s.depths[i].shape
            uv = np.array([[w // 2, h // 2]], float)
            p = transform(s.poses[i], backproject_pixels(uv, s.depths[i][h // 2, w // 2 : w // 2 + 1], s.intrinsics))[0]
            on_room = np.isclose(p, s.room).any()
            on_box = any(((b[0] - 1e-6 <= p) & (p <= b[1] + 1e-6)).all() for b in s.boxes)
            assert on_room or on_box

    def test_textures_are_detailed(self, synthetic_scene):
        # high-frequency detail: neighbouring pixels differ, so patches are distinctive
        c = synthetic_scene.colors[0].astype(float)
        assert np.abs(np.diff(c, axis=1)).mean() > 10

    def test_baselines_and_overlap(self, synthetic_scene):
        s = synthetic_scene
        t = s.poses[:, :3, 3]
        dist = np.linalg.norm(t[:, None] - t[None], axis=-1)
        assert dist.max() > 2.0 and (dist >= 0.5).sum() > 100
        # frames more than 0.5 m apart see common surfaces: much of frame i is visible in frame j
        h, w = s.depths[0].shape
        vv, uu = np.mgrid[0:h:4, 0:w:4]
        uv = np.stack([uu.ravel(), vv.ravel()], 1).astype(float)
        for i, j in [(0, 10), (5, 15), (10, 19)]:
            q = transform(s.poses[i], backproject_pixels(uv, s.depths[i][vv.ravel(), uu.ravel()], s.intrinsics))
            uvj, z = project(transform(rigid_inverse(s.poses[j]), q), s.intrinsics)
            inside = (uvj[:, 0] >= 0) & (uvj[:, 0] < w) & (uvj[:, 1] >= 0) & (uvj[:, 1] < h)
            seen = np.abs(s.first_hit_depth(j, q[inside]) - z[inside]) < 1e-4
            assert dist[i, j] > 0.5 and seen.sum() > 0.3 * len(uv)

    def test_boxes_occlude_the_wall(self, synthetic_scene):
        # some far-wall point seen in frame 0 is hidden behind a box in another frame
        s = synthetic_scene
        h, w = s.depths[0].shape
        vv, uu = np.mgrid[0:h:4, 0:w:4]
        uv = np.stack([uu.ravel(), vv.ravel()], 1).astype(float)
        q = transform(s.poses[0], backproject_pixels(uv, s.depths[0][vv.ravel(), uu.ravel()], s.intrinsics))
        wall = np.isclose(q[:, 1], s.room[1, 1])
        hidden = 0
        for j in range(1, 20):
            uvj, z = project(transform(rigid_inverse(s.poses[j]), q[wall]), s.intrinsics)
            inside = (uvj[:, 0] >= 0) & (uvj[:, 0] < w) & (uvj[:, 1] >= 0) & (uvj[:, 1] < h)
            hidden += int((s.first_hit_depth(j, q[wall][inside]) < z[inside] - 0.5).sum())
        assert hidden > 100

    def test_exception(self):
        with pytest.raises(ValueError, match="num_frames"):
            make_scene(num_frames=1)


class TestWriteScene:
    def test_layouts(self, tmp_path):
        s = make_scene(seed=0, width=32, height=24, num_frames=2)
        assert (write_scene(s, tmp_path / "a") / "frame-000001.pose.txt").is_file()
        assert (write_scene(s, tmp_path / "b", "redwood") / "trajectory.log").is_file()
        assert (write_scene(s, tmp_path / "c", "tum") / "groundtruth.txt").is_file()

    def test_exception(self, tmp_path):
        with pytest.raises(ValueError, match="layout"):
            write_scene(make_scene(width=32, height=24, num_frames=2), tmp_path, "kitti")
