"""lcd.maps: keyframes -> fused cloud, LCD descriptors in the middle keyframe's axes, SIFT features lifted to 3D."""

from __future__ import annotations

import re

import numpy as np
import pytest

from lcd.bundle import ModelSpec
from lcd.errors import InvalidInput
from lcdtest.helpers import fake_encode
from lcd.geometry import project, rigid_inverse, transform
from lcd.localize import sift_features
from lcd.maps import Keyframe, LiftedFeatures, build_submap, check_keyframe, fuse, lift_features, map_axes

SPEC = ModelSpec(descriptor_dim=4, point_axes="camera")




@pytest.fixture(scope="module")
def keyframes(synthetic_scene):
    s = synthetic_scene
    return [Keyframe(s.colors[i], s.depths[i], s.poses[i], s.intrinsics) for i in (4, 6, 8)]


def reference_fuse(keyframes, stride: int, max_depth: float, voxel: float) -> np.ndarray:
    """Brute force: every kept pixel back-projected one by one, then averaged per voxel in a dict."""
    cells: dict[tuple, list] = {}
    for kf in keyframes:
        K = kf.intrinsics
        for v in range(0, kf.depth.shape[0], stride):
            for u in range(0, kf.depth.shape[1], stride):
                z = float(kf.depth[v, u])
                if not 0 < z <= max_depth:
                    continue
                p = kf.pose @ np.array([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z, 1.0])
                cells.setdefault(tuple(np.floor(p[:3] / voxel).astype(int)), []).append(np.concatenate([p[:3], kf.color[v, u] / 255.0]))
    return np.array([np.mean(c, axis=0) for c in cells.values()])


class TestFuse:
    def test_equals_a_brute_force_fusion(self, keyframes):
        shift = np.eye(4)
        shift[:3, 3] = 0.00731  # the room's floor and walls sit on round coordinates, voxel boundaries: move them off
        moved = [Keyframe(kf.color, kf.depth, shift @ kf.pose, kf.intrinsics) for kf in keyframes]
        conf = {"cloud_stride": 8, "max_depth": 4.0, "cloud_voxel": 0.02}
        got = fuse(moved, conf)
        want = reference_fuse(moved, 8, 4.0, 0.02)
        assert got.dtype == np.float32 and got.shape == want.shape
        from scipy.spatial import cKDTree

        dist, idx = cKDTree(want[:, :3]).query(got[:, :3].astype(np.float64))
        assert dist.max() < 1e-5 and len(np.unique(idx)) == len(want)  # one to one
        np.testing.assert_allclose(got[:, 3:], want[idx, 3:], atol=1e-6)

    def test_max_depth_and_no_depth(self, keyframes):
        kf = keyframes[0]
        near = fuse([kf], {"max_depth": 1.5})
        cam = transform(rigid_inverse(kf.pose), near[:, :3].astype(np.float64))
        assert len(near) and cam[:, 2].max() <= 1.5 + 0.01
        empty = Keyframe(kf.color, np.zeros_like(kf.depth), kf.pose, kf.intrinsics)
        assert fuse([empty]).shape == (0, 6)


class TestMapAxes:
    def test_camera_model_takes_the_middle_keyframe(self, keyframes):
        np.testing.assert_array_equal(map_axes(keyframes, "camera"), keyframes[1].pose[:3, :3])
        assert map_axes(keyframes, "world") is None
        R = map_axes(keyframes, "gravity")
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)


class TestLiftFeatures:
    def test_each_feature_is_a_sift_keypoint_at_its_depth(self, keyframes):
        feats = lift_features(keyframes, {"feature_voxel": 0.0})
        assert isinstance(feats, LiftedFeatures) and feats.kind == "sift" and feats.descriptors.shape == (len(feats), 128)
        kf = keyframes[0]
        uv, desc = sift_features(kf.color, 2048)
        first = feats.xyz[: len(uv)]  # the first keyframe's come first, in SIFT order (every synthetic pixel has depth)
        proj, z = project(transform(rigid_inverse(kf.pose), first.astype(np.float64)), kf.intrinsics)
        np.testing.assert_allclose(proj, uv, atol=1e-3)
        r = np.floor(uv + 0.5).astype(int)
        np.testing.assert_allclose(z, kf.depth[r[:, 1], r[:, 0]], atol=1e-5)
        np.testing.assert_array_equal(feats.descriptors[: len(uv)], desc)

    def test_one_per_voxel(self, keyframes):
        feats = lift_features(keyframes, {"feature_voxel": 0.05})
        cells = np.floor(feats.xyz / 0.05).astype(np.int64)
        assert len(np.unique(cells, axis=0)) == len(feats) < len(lift_features(keyframes, {"feature_voxel": 0.0}))

    def test_exception(self, keyframes):
        with pytest.raises(ValueError, match="feature must be"):
            lift_features(keyframes, {"feature": "orb"})


class TestBuildSubmap:
    def test_smoke(self, keyframes):
        sub = build_submap(fake_encode, SPEC, keyframes, voxel_size=0.3, max_keypoints=50)
        assert sub.cloud.shape[1] == 6 and 0 < len(sub.descriptors) == len(sub.keypoints) <= 50
        np.testing.assert_array_equal(sub.axes, keyframes[1].pose[:3, :3])
        assert len(sub.features) > 100
        depths = np.concatenate([kf.depth[::2, ::2].ravel() for kf in keyframes])
        assert sub.nominal_depth == pytest.approx(float(np.median(depths[(depths > 0) & (depths <= 4.0)])))
        assert build_submap(fake_encode, SPEC, keyframes, 0.3, features=False).features is None

    def test_exception(self, keyframes):
        kf = keyframes[0]
        with pytest.raises(ValueError, match="at least one keyframe"):
            build_submap(fake_encode, SPEC, [], 0.3)
        with pytest.raises(ValueError, match="no valid depth"):
            build_submap(fake_encode, SPEC, [Keyframe(kf.color, np.zeros_like(kf.depth), kf.pose, kf.intrinsics)], 0.3)
        with pytest.raises(ValueError, match="over the limit of 10"):
            build_submap(fake_encode, SPEC, keyframes, 0.3, max_points=10)
        with pytest.raises(ValueError, match="intrinsics are for a"):
            check_keyframe(Keyframe(kf.color[:, :100], kf.depth[:, :100], kf.pose, kf.intrinsics))
        with pytest.raises(ValueError, match="depth"):
            check_keyframe(Keyframe(kf.color, -kf.depth, kf.pose, kf.intrinsics))
        with pytest.raises(ValueError, match="pose"):
            check_keyframe(Keyframe(kf.color, kf.depth, np.ones((4, 4)), kf.intrinsics))


class TestDecodeKeyframes:
    """An upload's keyframes as the service receives them: encoded bytes or arrays give the same Keyframes."""

    def test_bytes_and_arrays_agree(self, synthetic_scene):
        from lcd.codec import encode_png
        from lcd.maps import decode_keyframes

        s = synthetic_scene
        raw = np.round(s.depths[4] * 1000).astype(np.uint16)
        upload = [{"color": s.colors[4], "depth": raw, "pose": s.poses[4], "intrinsics": [s.intrinsics.fx, s.intrinsics.fy, s.intrinsics.cx, s.intrinsics.cy]},
                  {"color": encode_png(s.colors[4]), "depth": encode_png(raw), "pose": s.poses[4].tolist(),
                   "intrinsics": {"fx": s.intrinsics.fx, "fy": s.intrinsics.fy, "cx": s.intrinsics.cx, "cy": s.intrinsics.cy}}]  # fmt: skip
        a, b = decode_keyframes(upload, max_keyframes=2, max_pixels=10**7)
        np.testing.assert_array_equal(a.color, b.color)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_allclose(a.depth, raw / np.float32(1000), rtol=1e-6)
        assert a.intrinsics == b.intrinsics and a.depth.dtype == np.float32

    @pytest.mark.parametrize("cap, message", [({"max_keyframes": 1}, "2 keyframes: over the limit of 1 (setting submap_max_keyframes"),
                                              ({"max_pixels": 100}, "keyframe pixels (up to keyframes[0]): over the limit of 100 (setting submap_max_keyframe_pixels")])  # fmt: skip
    def test_caps_name_their_setting(self, synthetic_scene, cap, message):
        from lcd.errors import TooLarge
        from lcd.maps import decode_keyframes

        s = synthetic_scene
        kf = {"color": s.colors[4], "depth": s.depths[4], "pose": s.poses[4], "intrinsics": [s.intrinsics.fx, s.intrinsics.fy, s.intrinsics.cx, s.intrinsics.cy]}
        with pytest.raises(TooLarge, match=re.escape(message)):
            decode_keyframes([kf, kf], **{"max_keyframes": 2, "max_pixels": 10**7, **cap})

    def test_bad_uploads(self, synthetic_scene):
        from lcd.maps import decode_keyframes

        with pytest.raises(InvalidInput, match="non-empty list"):
            decode_keyframes([], 2, 10**7)
        with pytest.raises(InvalidInput, match=r"keyframes\[0\]: missing \['depth', 'pose', 'intrinsics'\]"):
            decode_keyframes([{"color": synthetic_scene.colors[4]}], 2, 10**7)
